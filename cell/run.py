"""``python -m cell.run``: run the pick cell (sim by default) until the bin is empty or nothing is graspable.

Prints one line per cycle and a final summary; every cycle is recorded to an MCAP file under ``logs/``. A run
that ended safely leaves the arm at its park pose; the exit code says how the run ended (:data:`EXIT_CODES`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import structlog

from cell import metrics
from cell.config import CellConfig, ConfigFlag, flags_from_overrides, load_config, parse_overrides
from cell.errors import CellError, ConfigError, LatchedStopError
from cell.tree_log import TreeLogger, plan_timings
from cell.types import CycleTimings, OutcomeKind, PickOutcome, RunEnd, StopKind
from planning.planner import DEFAULT_PLANNER, planner_names

#: A cycle that has not finished after this many ticks is stopped as a hung tree.
MAX_TICKS_PER_CYCLE = 20000
SUMMARY_KEYS = ("objects", "picked", "attempts", "cycles", "success_rate", "collision_free_rate", "completion",
                "cycle_time_mean_s", "plan_time_p50_s", "mcap", "stop_kind", "stop_reason")

#: Exit codes of a run (the same for sim and real); the dry run has its own 0 / 1 / 2 (cell/dryrun.py).
EXIT_OK, EXIT_CHECK_FAILED, EXIT_BAD_INPUT, EXIT_FAULT, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
EXIT_CODES: dict[StopKind, int] = {
    StopKind.BIN_EMPTY: EXIT_OK, StopKind.MAX_CYCLES: EXIT_OK, StopKind.NO_GRASP_LIMIT: EXIT_OK,
    StopKind.FAILURE_LIMIT: EXIT_OK, StopKind.OPERATOR_STOP: EXIT_OK, StopKind.OPERATOR_ABORT: EXIT_OK,
    StopKind.FAULT: EXIT_FAULT, StopKind.SAFETY_STOP: EXIT_FAULT, StopKind.LOGGING_FAILED: EXIT_FAULT,
    StopKind.INTERRUPTED: EXIT_INTERRUPTED,
}
EXIT_HELP = """\
exit codes (the same for --backend sim and real):
  0    the run ended as asked: bin empty, --max-cycles reached, cycle.no_grasp_limit or
       cycle.max_consecutive_failures reached, the operator's stop or abort
       (stop_kind bin_empty, max_cycles, no_grasp_limit, failure_limit, operator_stop, operator_abort);
       with --dry-run: every device answered and every check passed
  1    --dry-run only: a check failed (each [FAIL] line names what to fix)
  2    bad input or an unreachable device: an unknown option value, a bad or missing config file, a device
       that does not answer, a config that does not fit the arm (robot.model, TCP offset, robot.calibration)
  3    the run ended on a fault or a safety stop: a protective stop without recovery, an emergency or
       safeguard stop, a stop already latched when the cell connected, a lost link that did not come back,
       a move the safety check refused, a hung cycle, an internal error, a log that could not be written
       (stop_kind fault, safety_stop, logging_failed)
  130  interrupted (Ctrl-C)
The --summary JSON carries the stop as stop_kind (the keys above) and stop_reason (words)."""


@dataclass
class RunStats:
    objects: int | None
    outcomes: list[PickOutcome] = field(default_factory=list)
    collisions: list[bool] = field(default_factory=list)
    recoveries: int = 0

    def add(self, o: PickOutcome, attempt_collisions: list[bool | None]) -> None:
        self.outcomes.append(o)
        self.collisions.extend(c for c in attempt_collisions if c is not None)

    def summary(self, mcap: str, stop_reason: str, stop_kind: StopKind | None = None) -> dict:
        """The run's figures (:mod:`cell.metrics`); completion counts the picked cycles as the objects removed."""
        picked = sum(o.kind is OutcomeKind.PICKED for o in self.outcomes)
        attempts = sum(o.attempts for o in self.outcomes)
        worked = [o for o in self.outcomes if o.kind is not OutcomeKind.BIN_EMPTY]
        cyc = [o.timings.cycle_s for o in worked]
        sim = [o.timings.sim_s for o in worked]
        plans = [o.timings.plan for o in worked if o.timings.plan.total_s > 0]
        stages = {st: metrics.percentiles([getattr(p, st) for p in plans])
                  for st in ("cloud_s", "pga_s", "contacts_s", "grasps_s", "total_s")}
        kinds: dict[str, int] = {}
        for o in self.outcomes:
            kinds[o.kind.value] = kinds.get(o.kind.value, 0) + 1
        return {
            "objects": self.objects,
            "picked": picked,
            "attempts": attempts,
            "cycles": len(self.outcomes),
            "success_rate": metrics.success_rate(picked, attempts),
            "collision_free_rate": metrics.collision_free_rate(self.collisions),
            "completion": metrics.completion(picked, self.objects),
            "cycle_time_mean_s": metrics.mean(cyc),
            "plan_time_p50_s": stages["total_s"]["p50"],
            "mcap": mcap,
            "sim_cycle_time_mean_s": metrics.mean(sim),
            "capture_time_mean_s": metrics.mean([o.timings.capture_s for o in worked]),
            "plan_stages_s": stages,
            "outcomes": kinds,
            "stop_reason": stop_reason,
            "stop_kind": stop_kind.value if stop_kind is not None else None,
            "recoveries": self.recoveries,
            "collisions": int(sum(self.collisions)),
            "collision_checked_attempts": len(self.collisions),
            "retried_attempts": sum(max(o.attempts - 1, 0) for o in self.outcomes),
        }


#: The convenience flags and the config field each one sets (after --set; a flag given wins).
RUN_FLAGS = (
    ConfigFlag("backend", "backend"),
    ConfigFlag("objects", "sim.objects"),
    ConfigFlag("seed", "sim.seed"),
    ConfigFlag("gui", "sim.gui", to_config=lambda v: True if v else None),
    ConfigFlag("max_cycles", "cycle.max_cycles"),
    ConfigFlag("log_dir", "logging.directory"),
    ConfigFlag("no_depth_noise", "camera.depth_noise", to_config=lambda v: False if v else None,
               from_config=lambda v: not v),
    ConfigFlag("objects_dir", "sim.objects_dir", to_config=lambda v: str(Path(v).resolve()) if v else None),
)


def build_config(args: argparse.Namespace) -> CellConfig:
    """The run's config: the file (``--config``), then ``--set``, then the flags of :data:`RUN_FLAGS`."""
    from cell.config import flag_overrides, parse_config, set_fields

    overrides = parse_overrides(getattr(args, "set", None))
    flags_from_overrides(args, getattr(args, "given_options", set()), RUN_FLAGS, overrides)
    cfg = load_config(args.config)
    data = cfg.model_dump()
    # Paths in a config file are relative to that file, not to wherever the command was started.
    if args.config is not None and args.log_dir is None and not Path(cfg.logging.directory).is_absolute():
        data["logging"]["directory"] = str((Path(args.config).resolve().parent / cfg.logging.directory))
    if args.config is not None and cfg.sim.objects_dir and not Path(cfg.sim.objects_dir).is_absolute():
        data["sim"]["objects_dir"] = str(Path(args.config).resolve().parent / cfg.sim.objects_dir)
    set_fields(data, overrides)
    set_fields(data, flag_overrides(args, RUN_FLAGS))
    return parse_config(data, "command line")


class CellRunner:
    """One run of the cell: builds its backend, planner and tree, ticks the tree cycle by cycle, classifies each
    cycle's outcome and applies the run's termination rules. What it logs of the tree is
    :class:`cell.tree_log.TreeLogger`'s (a post-tick handler); recovery after a fault is
    :class:`cell.recovery.FaultRecovery`'s."""

    def __init__(self, cfg: CellConfig, planner_name: str = DEFAULT_PLANNER, echo=print, recorder=None,
                 backend=None, planner_timeout_s: float = 30.0, operator=None, interactive: bool = False,
                 on_step=None):
        """``on_step(text)``: told what is being set up, step by step (the console's start screen)."""
        import py_trees

        from behaviours.tree import CYCLE_KEYS
        from cell.operator import OperatorCommands
        from cell.recovery import FaultRecovery

        self.cfg, self.echo = cfg, echo
        step = on_step if on_step is not None else (lambda _text: None)
        self.backend, self.planner, self.root = _build_cell(cfg, planner_name, backend, planner_timeout_s, step)
        self.tree = py_trees.trees.BehaviourTree(self.root)
        self.bb = py_trees.blackboard.Client(name="runner", namespace="/cell")
        for k in CYCLE_KEYS:
            self.bb.register_key(k, access=py_trees.common.Access.READ)
        #: Commands from the console/CLI; the tree reads them from the blackboard key ``/cell/operator``.
        self.operator = operator if operator is not None else OperatorCommands()
        op_bb = py_trees.blackboard.Client(name="operator", namespace="/cell")
        op_bb.register_key("operator", access=py_trees.common.Access.WRITE)
        op_bb.operator = self.operator
        #: Called after every tick with the runner (the console redraws from it).
        self.tick_hooks: list = []
        #: How the last :meth:`run` ended.
        self.end: RunEnd | None = None
        self.recorder = recorder
        self.tree_log: TreeLogger | None = None
        if recorder is not None:
            self.tree_log = TreeLogger(recorder, self.backend)
            self.tree.add_post_tick_handler(self.tree_log)
        self.recovery = FaultRecovery(self.backend, cfg, self.operator, idle=self._idle, echo=echo,
                                      interactive=interactive)
        step("connecting to the camera, arm and gripper")
        self.backend.connect()   # refuses an arm whose kinematics do not match the model (cell.interfaces)
        check = self.backend.arm.kinematics_check()
        if check is not None:
            self.echo(check.line + (f" (warning: {check.advice})" if check.level == "warn" else ""))
        oracle = self.backend.oracle
        self.stats = RunStats(objects=oracle.objects_in_bin() if oracle is not None else None)
        self.tick_count = 0

    @property
    def interactive(self) -> bool:
        """True when someone can answer a recovery question (a console); otherwise only --confirm-recovery does."""
        return self.recovery.interactive

    @interactive.setter
    def interactive(self, value: bool) -> None:
        self.recovery.interactive = value

    @property
    def recoveries(self) -> int:
        """Recoveries from protective stops and lost connections so far."""
        return self.recovery.count

    # -- cycles ------------------------------------------------------------------------------------------
    def run_cycle(self, cycle: int) -> PickOutcome:
        from py_trees.common import Status

        placed_before = self.backend.oracle.objects_placed() if self.backend.oracle is not None else 0
        t0 = time.perf_counter()
        ticks = 0
        hung = False
        crashed = ""
        aborted = False
        # A simulator's motions advance its physics per poll; a real cell's happen in real time, so its tree is
        # ticked at a fixed rate instead of spinning.
        period = self.backend.tick_period_s(self.cfg.cycle.tick_hz)
        next_tick = time.perf_counter()
        paused_s = 0.0
        if self.tree_log is not None:
            self.tree_log.cycle = cycle
        while True:
            t_it = time.perf_counter()
            if self.operator.abort_requested:
                self.root.stop(Status.INVALID)  # every running motion behaviour stops its device
                self._safe_stop()
                aborted = True
                break
            try:
                self.tree.tick()
            except Exception as err:  # noqa: BLE001 - a bug must stop the cell safely, not kill it mid-motion
                crashed = f"internal error in the tree: {type(err).__name__}: {err}"
                log = structlog.get_logger("binpick")
                log.error("tree_crashed", error=crashed, traceback=traceback.format_exc())
                self._safe_stop()
                break
            self.tick_count += 1
            if not self.operator.paused:  # a tree held at a safe point by a pause is not hung
                ticks += 1
            if period:
                next_tick += period
                delay = next_tick - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                else:
                    next_tick = time.perf_counter()  # late: do not try to catch up with a burst of ticks
            if self.tree_log is not None:
                self.tree_log.raise_failure()  # a log that could not be written is the caller's, not the tree's
            for hook in self.tick_hooks:
                hook(self)
            if self.root.status != Status.RUNNING:
                break
            if self.operator.paused:  # time held at a safe point does not count toward the timeout
                paused_s += time.perf_counter() - t_it
            if (period == 0.0 and ticks >= MAX_TICKS_PER_CYCLE) or (
                    time.perf_counter() - t0 - paused_s > self.cfg.cycle.timeout_s):
                self.root.stop(Status.INVALID)
                self._safe_stop()
                hung = True
                break
        bb = self.bb
        timing = bb.timing
        wall = time.perf_counter() - (timing.start if timing is not None else t0)
        sim_s = (self.backend.oracle.sim_time_s() - timing.sim_start) if (self.backend.oracle and timing) else 0.0
        attempts = bb.attempts or ()
        grasp = attempts[-1].grasp if attempts else (bb.ranked[0] if bb.ranked else None)
        if aborted:
            kind, reason = OutcomeKind.ABORTED, "aborted by the operator: motion stopped"
        elif crashed:
            kind, reason = OutcomeKind.FAULT, crashed
        elif hung:
            kind, reason = OutcomeKind.FAULT, (f"cycle did not finish in {MAX_TICKS_PER_CYCLE} ticks" if not period
                                               else f"cycle did not finish in {self.cfg.cycle.timeout_s:.0f} s "
                                                    "(cycle.timeout_s)")
        elif self.root.status == Status.SUCCESS and bb.delivered:
            kind, reason = OutcomeKind.PICKED, "delivered to the place bin"
            if self.backend.oracle is not None:
                if self.backend.oracle.objects_placed() <= placed_before:
                    kind, reason = OutcomeKind.DROPPED, "released, but nothing arrived in the place bin"
        elif bb.failure is not None:
            kind, reason = bb.failure.kind, bb.failure.reason
        else:
            kind, reason = OutcomeKind.FAULT, "cycle ended without an outcome"
        collisions = [a.collision for a in attempts]
        outcome = PickOutcome(
            cycle=cycle, kind=kind, reason=reason, attempts=len(attempts), grasp=grasp,
            collision=(any(c for c in collisions if c is not None) if any(c is not None for c in collisions)
                       else None),
            timings=CycleTimings(capture_s=timing.capture_s if timing else 0.0, plan=plan_timings(bb),
                                 motion_s=timing.motion_s if timing else 0.0, cycle_s=wall, sim_s=sim_s))
        self.stats.add(outcome, collisions)
        if self.recorder is not None:
            self.recorder.log_outcome(outcome)
        return outcome

    def _safe_stop(self) -> None:
        """Stop the arm; never raises (used on the way out of an error)."""
        try:
            self.backend.arm.stop()
        except Exception:  # noqa: BLE001
            pass

    def _ended(self, kind: StopKind, reason: str) -> str:
        self.end = RunEnd(kind, reason)
        return reason

    def _fault_kind(self) -> StopKind:
        """A fault that ended the run: a safety stop when the arm is in one, else a fault."""
        from cell.types import SafetyStatus

        try:
            safety = self.backend.arm.state().safety
        except CellError:
            return StopKind.FAULT
        return StopKind.SAFETY_STOP if safety in (SafetyStatus.PROTECTIVE_STOP, SafetyStatus.EMERGENCY_STOP) \
            else StopKind.FAULT

    def run(self) -> str:
        """Cycles until a termination rule fires; returns the reason (and sets :attr:`end`)."""
        cfg = self.cfg.cycle
        consecutive = 0
        no_grasp = 0
        self.end = None
        for cycle in range(1, cfg.max_cycles + 1):
            if self.operator.stop_requested:
                return self._ended(StopKind.OPERATOR_STOP, "stopped by the operator")
            while self.operator.paused and not (self.operator.abort_requested or self.operator.stop_requested):
                self._idle(0.1)  # paused between cycles: nothing moves
            if self.operator.abort_requested:
                return self._ended(StopKind.OPERATOR_ABORT, "aborted by the operator")
            o = self.run_cycle(cycle)
            t = o.timings
            structlog.get_logger("binpick").debug(
                "cycle_end", cycle=cycle, outcome=o.kind.value, reason=o.reason, attempts=o.attempts,
                cycle_s=round(t.cycle_s, 3), plan_s=round(t.plan.total_s, 3))
            self.echo(f"cycle {cycle:3d}  {o.kind.value:<11s} attempts={o.attempts}  "
                      f"wall={t.cycle_s:5.2f}s sim={t.sim_s:5.2f}s  capture={t.capture_s:.3f}s "
                      f"plan={t.plan.total_s:.3f}s (cloud {t.plan.cloud_s:.3f} pga {t.plan.pga_s:.3f} "
                      f"contacts {t.plan.contacts_s:.3f} grasps {t.plan.grasps_s:.3f})  {o.reason}")
            log_failure = getattr(self.recorder, "failure", None)  # RotatingRecorder: the log cannot be written
            if log_failure:
                return self._ended(StopKind.LOGGING_FAILED,
                                   f"logging failed, stopped safely between cycles: {log_failure}")
            if o.kind is OutcomeKind.BIN_EMPTY:
                return self._ended(StopKind.BIN_EMPTY, "bin empty")
            if o.kind is OutcomeKind.ABORTED:
                return self._ended(StopKind.OPERATOR_ABORT, "aborted by the operator")
            if o.kind is OutcomeKind.FAULT:
                recovered, why = self.recover_from_fault(o.reason)
                if not recovered:
                    return self._ended(self._fault_kind(), f"fault: {why}")
                consecutive, no_grasp = 0, 0
                continue
            if o.kind is OutcomeKind.PICKED:
                consecutive, no_grasp = 0, 0
                continue
            consecutive += 1
            no_grasp = no_grasp + 1 if o.kind is OutcomeKind.NO_GRASP else 0
            if no_grasp >= cfg.no_grasp_limit:
                return self._ended(StopKind.NO_GRASP_LIMIT, f"no grasp found in {no_grasp} consecutive captures")
            if consecutive >= cfg.max_consecutive_failures:
                return self._ended(StopKind.FAILURE_LIMIT, f"{consecutive} consecutive failed cycles")
        return self._ended(StopKind.MAX_CYCLES, f"reached max cycles ({cfg.max_cycles})")

    # -- the end of a run ------------------------------------------------------------------------------------
    def park(self, timeout_s: float = 120.0) -> tuple[bool, str]:
        """Move the arm to ``motion.park_joints`` (default ``motion.home_joints``) through the safety checks,
        out of the bin first, when the run ended safely. Not after an operator's abort, and not while the arm
        is in a protective or emergency stop, faulted or disconnected: then it stays where it stopped.
        Returns (parked, what happened)."""
        from cell.types import MotionStatus

        arm, m = self.backend.arm, self.cfg.motion
        where = "motion.park_joints" if m.park_joints is not None else "motion.home_joints"
        end = self.end
        if end is not None and end.kind in (StopKind.OPERATOR_ABORT, StopKind.INTERRUPTED):
            return False, "not parked: the run was aborted, the arm stays where it stopped"
        try:
            st = arm.state()
        except CellError as err:
            return False, f"not parked: the arm's state is unreadable ({err})"
        if st.faulted:
            return False, (f"not parked: the arm is {st.mode.value}/{st.safety.value} "
                           f"({st.message or 'stopped'}); it stays where it stopped")
        q_park = np.asarray(m.park, dtype=float)
        if float(np.max(np.abs(np.asarray(st.joints) - q_park))) <= 1e-3:
            return True, f"parked: the arm is at {where}"
        ok, why = self.recovery.back_out_of_bin()
        if not ok:
            return False, f"not parked: {why}"
        arm.move_joints(q_park, m.joint_speed, m.joint_accel)
        t_end = time.monotonic() + timeout_s
        pause = self.backend.poll_pause_s(0.005)
        while True:
            p = arm.poll()
            if p.status is MotionStatus.SUCCEEDED:
                return True, f"parked: the arm moved to {where}"
            if p.status is not MotionStatus.RUNNING:
                return False, f"not parked: the move to {where} failed: {p.message}"
            if time.monotonic() > t_end or self.operator.abort_requested:
                arm.stop()
                return False, f"not parked: the move to {where} did not finish in {timeout_s:.0f} s"
            if pause:
                time.sleep(pause)

    def _idle(self, seconds: float) -> None:
        """Wait for an operator command or ``seconds``, then let the tick hooks (the console) see the cell."""
        self.operator.wait(seconds)
        for hook in self.tick_hooks:
            hook(self)

    # -- recovery ------------------------------------------------------------------------------------------
    def recover_from_fault(self, reason: str) -> tuple[bool, str]:
        """After a FAULT cycle: :meth:`cell.recovery.FaultRecovery.recover` (a protective stop unlocked once the
        operator confirms, or a lost connection the arm re-established; then the arm backs out of the bin).
        Returns (recovered, reason)."""
        try:
            return self.recovery.recover(reason)
        finally:
            self.stats.recoveries = self.recovery.count

    def close(self) -> None:
        """Release the backend: its devices, and a simulator's world."""
        self.backend.close()


def _build_cell(cfg: CellConfig, planner_name: str, backend, planner_timeout_s: float, step):
    """The run's backend (``backend``, put behind the safety checks, or the configured one), planner (a plan-only
    planner behind a timeout guard) and behaviour tree on a fresh blackboard: (backend, planner, root)."""
    import py_trees

    from behaviours.tree import build_tree, init_blackboard
    from cell.factory import guard_backend, make_backend
    from planning.planner import GuardedPlanner, as_staged, make_planner

    step("building the sim world (pybullet: bin, objects, UR10, gripper, camera)" if cfg.backend == "sim"
         else "opening the real devices' drivers")
    backend = (guard_backend(backend, cfg) if backend is not None
               else make_backend(cfg, np.random.default_rng(cfg.sim.seed)))
    step(f"loading the planner '{planner_name}' (network weights)")
    planner = make_planner(planner_name, cfg)
    warm_up = getattr(planner, "warm_up", None)
    if callable(warm_up):   # the first cycle's plan then costs what every other cycle's does
        step(f"warming up the planner '{planner_name}' (imports, first network passes)")
        warm_up()
    if not (callable(getattr(planner, "find_pgas", None)) and callable(getattr(planner, "detect_contacts", None))):
        planner = GuardedPlanner(planner, planner_timeout_s)  # a plan-only (e.g. external) planner
    planner = as_staged(planner)
    py_trees.blackboard.Blackboard.clear()
    init_blackboard()
    return backend, planner, build_tree(backend, planner, cfg)


def format_summary(s: dict) -> str:
    def f(v, pct=False):
        if v is None:
            return metrics.NA
        return metrics.percent(v) if pct else (f"{v:.3f}" if isinstance(v, float) else str(v))

    return "\n".join([
        "summary",
        f"  objects            {f(s['objects'])}",
        f"  picked             {f(s['picked'])}",
        f"  attempts           {f(s['attempts'])}",
        f"  cycles             {f(s['cycles'])}",
        f"  success rate       {f(s['success_rate'], True)}" + (
            f"  ({s['picked']} picked of {s['attempts']} attempts"
            + (f"; {s['retried_attempts']} failed and retried within their cycle" if s.get("retried_attempts")
               else "") + ")" if s["attempts"] else ""),
        f"  collision-free     {f(s['collision_free_rate'], True)}" + (
            f"  ({s['collisions']} of {s['collision_checked_attempts']} attempts touched the bin or another object "
            "before the gripper closed)" if s.get("collision_checked_attempts") else
            "  (no attempt checked; measured in sim only)" if s["collision_free_rate"] is None else ""),
        f"  completion         {f(s['completion'], True)}" + (
            f"  ({s['picked']} of {s['objects']} objects)" if s["objects"] else ""),
        f"  mean cycle (wall)  {f(s['cycle_time_mean_s'])} s",
        f"  mean cycle (sim)   {f(s['sim_cycle_time_mean_s'])} s",
        f"  plan p50           {f(s['plan_time_p50_s'])} s",
        f"  stopped because    {s['stop_reason']} ({s.get('stop_kind') or 'n/a'})",
        f"  mcap               {s['mcap']}",
    ])


#: What each figure of the summary means (shown under --help and in docs/commands.md).
SUMMARY_HELP = """\
the summary's figures (defined in cell/metrics.py; n/a where there is nothing to measure):
  picked          cycles that delivered an object to the place bin
  attempts        grasps tried (a cycle may try several candidates: a failed one is backed off and the next tried)
  success rate    picked / attempts; a failed attempt retried within its cycle lowers it even when every cycle
                  ended picked (the post-mortem lists those attempts)
  collision-free  attempts whose gripper and arm touched neither the bin nor another object before the gripper
                  closed / attempts whose contacts were checked (sim only; n/a on a real cell)
  completion      picked / objects in the bin at start: objects removed / objects placed (sim only)
  mean cycle      wall time of a cycle, capture to release (sim: also the simulated time)
  plan p50        median over the cycles that planned of the planner's wall time from the captured frame to
                  the checked grasps (the stages of each cycle's plan=...; docs/benchmarks.md, Planning time)
"""


def build_parser() -> argparse.ArgumentParser:
    from cell.cli_style import add_set, parser

    p = parser("python -m cell.run", __doc__.splitlines()[0], epilog=SUMMARY_HELP + "\n" + EXIT_HELP)
    p.add_argument("--backend", choices=None, default=None,
                   help="sim: the pybullet twin; real: the devices of --config (needs --config). Default: the "
                        "config's backend, sim without a config")
    p.add_argument("--config", type=Path, default=None,
                   help="TOML config file (see cell.example.toml); paths in it are relative to the file")
    p.add_argument("--objects", type=int, default=None, help="sim: objects dropped into the bin (default: the "
                                                             "config's sim.objects)")
    p.add_argument("--seed", type=int, default=None, help="sim: seed of the scene and the noise (default: the "
                                                          "config's sim.seed)")
    p.add_argument("--objects-dir", default=None, metavar="DIR",
                   help="sim: drop your own parts instead of the built-in objects: a folder of STL/OBJ/PLY meshes "
                        "or URDFs, with an optional objects.toml (scale, density, friction; docs/own-objects.md) "
                        "(default: the built-in objects)")
    p.add_argument("--max-cycles", type=int, default=None, help="stop after this many cycles (default: the "
                                                                "config's cycle.max_cycles)")
    p.add_argument("--planner", default=DEFAULT_PLANNER, help=f"{', '.join(planner_names())} or module:callable")
    p.add_argument("--summary", type=Path, default=None, help="write the final summary as JSON here (default: "
                                                              "not written)")
    p.add_argument("--log-dir", default=None, help="directory of the MCAP files (default: the config's "
                                                   "logging.directory, logs/)")
    p.add_argument("--no-depth-noise", action="store_true", help="sim: perfect depth")
    p.add_argument("--gui", action="store_true", help="sim: open pybullet's viewer (needs a display)")
    p.add_argument("--quiet", action="store_true", help="no per-cycle lines")
    p.add_argument("--console", action="store_true",
                   help="the operator console: live tree and counters; keys p pause, r resume, s stop after the "
                        "cycle, a abort, c confirm recovery (docs/operations.md)")
    p.add_argument("--dry-run", action="store_true",
                   help="commissioning: connect to every device, print states and versions, check the config "
                        "against them, move nothing")
    p.add_argument("--confirm-recovery", action="store_true",
                   help="recover from protective stops without asking (unattended sim runs; on a real cell only "
                        "when the integrator's risk assessment allows it)")
    p.add_argument("--fault", action="append", default=[], metavar="NAME[@CYCLE]",
                   help="sim: inject a fault at that cycle (cycle 1 when not given); repeatable; names in "
                        "docs/faults.md")
    p.add_argument("--show-tree", action="store_true",
                   help="print the behaviour tree (py_trees' own drawing) and exit; connects to nothing")
    add_set(p)
    add_live_argument(p)
    return p


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The parsed options; ``given_options``: the destinations the command line gave (see :data:`RUN_FLAGS`)."""
    from cell.cli_style import parse_given

    args, given = parse_given(build_parser(), argv)
    args.given_options = given
    return args


def add_live_argument(p: argparse.ArgumentParser) -> None:
    from cell.live import DEFAULT_ADDRESS

    p.add_argument("--live", nargs="?", const=DEFAULT_ADDRESS, default=None, metavar="HOST:PORT",
                   help=f"serve the run live to Foxglove (read-only WebSocket, the MCAP's topics); without a value "
                        f"{DEFAULT_ADDRESS} (this machine only); another address only when given, e.g. "
                        f"0.0.0.0:8765 (docs/live-view.md). Default: no live view")


def _start_loading(cfg: CellConfig):
    """The console's start screen (what is loading), instead of a blank terminal while the cell sets up."""
    import os

    from cell.console import LoadingScreen

    if cfg.backend == "sim":
        # pybullet prints its build time on import (C stderr): keep it off the console's screen.
        saved = os.dup(2)
        try:
            sys.stderr.flush()
            with open(os.devnull, "wb") as null:
                os.dup2(null.fileno(), 2)
                import pybullet  # noqa: F401
        finally:
            os.dup2(saved, 2)
            os.close(saved)
    return LoadingScreen().start()


def draw_tree(cfg: CellConfig) -> str:
    """The cell's behaviour tree drawn by py_trees (``unicode_tree``), built without devices or planner."""
    import py_trees

    from behaviours.tree import build_tree, init_blackboard
    from cell.interfaces import Backend

    py_trees.blackboard.Blackboard.clear()
    init_blackboard()
    # The tree only keeps references to the devices and the planner; building it calls neither.
    root = build_tree(Backend(camera=None, arm=None, gripper=None), None, cfg)
    legend = ("legend: [-] sequence, {-} sequence with memory (resumes at its running child), {o} selector with "
              "memory, -^- decorator (Try candidates: retry), --> behaviour")
    return py_trees.display.unicode_tree(root, show_status=False).rstrip() + "\n\n" + legend


def _fault_injector(cfg: CellConfig, faults: list[str]):
    """The sim fault injector of the config's ``[faults]`` section plus ``--fault`` options, or None."""
    fc = cfg.faults
    if not (faults or fc.inject or fc.rate > 0):
        return None
    if cfg.backend != "sim":
        raise ConfigError("fault injection (--fault, [faults]) is for the sim backend only; on a real cell use "
                          "the emulator tests (tests/emulators/)")
    from sim_backend.faults import FaultInjector

    return FaultInjector.from_config(fc, faults, seed=cfg.sim.seed)


def _faulty_backend(cfg: CellConfig, injector):
    if injector is None:
        return None  # CellRunner builds the configured backend
    from sim_backend.backend import make_sim_backend

    return injector.wrap(make_sim_backend(cfg, np.random.default_rng(cfg.sim.seed)))


def main(argv: list[str] | None = None) -> int:
    from perception.cpu import passive_openmp_waits

    passive_openmp_waits()  # before torch loads: its waiting threads sleep instead of spinning (perception/cpu.py)
    args = parse_args(argv)
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        # Ctrl-C always ends the run cleanly (arm stopped, log closed with its summary), even when the cell
        # was started from a shell or tool that left SIGINT ignored.
        signal.signal(signal.SIGINT, signal.default_int_handler)
    from cell.logs import configure_logging

    runner = None
    rec = None
    live = None
    summary = None
    code = 0
    try:
        overrides = parse_overrides(args.set)
        flags_from_overrides(args, args.given_options, RUN_FLAGS, overrides)  # --set backend=real: --backend real
        if args.backend is not None and args.backend not in ("sim", "real"):
            raise ConfigError(f"unknown backend {args.backend!r}; choose 'sim' or 'real'")
        if args.backend == "real" and args.config is None:
            raise ConfigError("--backend real needs the cell's config file. Fix: copy cell.real.example.toml to "
                              "cell.toml, fill in the robot's address, camera and gripper, check it with "
                              "--config cell.toml --dry-run, then run with --backend real --config cell.toml")
        cfg = build_config(args)
        if args.show_tree:
            print(draw_tree(cfg))
            return 0
        configure_logging(cfg.logging.level)
        if args.dry_run:
            from cell.dryrun import dry_run

            return dry_run(cfg)
        from cell.recorder import RotatingRecorder

        injector = _fault_injector(cfg, args.fault)  # None unless faults are asked for (sim only)
        if args.live is not None:
            from cell.live import start_live

            live = start_live(args.live, record_images=cfg.logging.record_images)
        rec = RotatingRecorder.open_run(Path(cfg.logging.directory), metadata={
            "backend": cfg.backend, "planner": args.planner, "seed": str(cfg.sim.seed),
            "objects": str(cfg.sim.objects), "config": cfg.model_dump_json()},
            record_images=cfg.logging.record_images, rotate_mb=cfg.logging.rotate_mb,
            rotate_cycles=cfg.logging.rotate_cycles,
            open_file=injector.open_file if injector is not None else None, live=live)
        log = configure_logging(cfg.logging.level, rec)
        echo = (lambda *_: None) if args.quiet else (lambda *a: print(*a, flush=True))  # lines as they happen
        from cell.operator import OperatorCommands

        loading = _start_loading(cfg) if args.console else None
        try:
            runner = CellRunner(cfg, args.planner, echo=echo, recorder=rec,
                                operator=OperatorCommands(auto_confirm=args.confirm_recovery),
                                interactive=args.console, backend=_faulty_backend(cfg, injector),
                                on_step=loading.step if loading is not None else None)
        finally:
            if loading is not None:
                loading.stop()
        if injector is not None:
            injector.attach(runner)
        log.info("run_start", backend=cfg.backend, objects=runner.stats.objects, mcap=str(rec.path))
        if args.console:
            from cell.console import run_with_console

            reason = run_with_console(runner)  # the operator console (cell/console.py)
        else:
            reason = runner.run()
        end = runner.end or RunEnd(StopKind.FAULT, reason)
        parked, park_text = runner.park()
        echo(park_text)
        summary = runner.stats.summary(str(rec.path), reason, end.kind)
        summary["parked"], summary["park"] = parked, park_text
        summary["mcap_files"] = [str(p) for p in rec.paths]
        if injector is not None:
            summary["faults_injected"] = [f"{e.name}@{e.cycle}" for e in injector.events]
        log.info("run_end", reason=reason, stop_kind=end.kind.value, parked=parked, picked=summary["picked"],
                 attempts=summary["attempts"])
        code = EXIT_CODES[end.kind]
        if rec.failure and code == EXIT_OK:
            code = EXIT_FAULT
    except KeyboardInterrupt:
        print("\ninterrupted: closing the log cleanly", file=sys.stderr)
        if runner is not None:
            runner._safe_stop()  # Ctrl-C may land mid-motion
        if runner is not None and rec is not None:
            summary = runner.stats.summary(str(rec.path), "interrupted (Ctrl-C)", StopKind.INTERRUPTED)
        code = EXIT_INTERRUPTED
    except LatchedStopError as err:
        print(f"error: {err}", file=sys.stderr)
        code = EXIT_FAULT
    except CellError as err:
        print(f"error: {err}", file=sys.stderr)
        code = EXIT_BAD_INPUT
    finally:
        # Whatever happened, the log is finished (summary and index) and the devices are released.
        if rec is not None:
            rec.close(summary)
            configure_logging(cfg.logging.level)  # events after the run no longer go into its closed MCAP
        if runner is not None:
            runner.close()
        if live is not None:
            live.close()
    if summary is not None:
        print(format_summary(summary))
        if args.summary is not None:
            args.summary.parent.mkdir(parents=True, exist_ok=True)
            args.summary.write_text(json.dumps(summary, indent=2, sort_keys=True, default=float))
    return code


if __name__ == "__main__":
    sys.exit(main())
