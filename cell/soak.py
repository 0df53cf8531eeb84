"""``python -m cell.soak --cycles N [--seed S] [--summary FILE]``: a long unattended sim run with injected faults.

The sim cell picks for N cycles. The bin is refilled with seeded objects when it is empty (or when the cell
ends a run on a no-grasp or failure streak: then the scene is swapped, as an operator would). Faults drawn from
the recoverable set (``--fault-rate``, ``--faults``; docs/faults.md) are injected and recovered; faults that stop
the cell safely by design (e-stop, lost connection, camera timeout ...) count as safe stops, after which the soak
clears them and goes on, as an operator restarting the cell would. The soak itself never ends early: a crash of
the loop is a bug and the command exits non-zero with the traceback.

Reported: cycles, outcomes, faults injected / recovered / safe stops, refills, RSS at start, middle and end
(plus samples), MCAP bytes per cycle (logs rotate, see ``--rotate-mb``), wall time.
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

from cell.config import ConfigFlag
from cell.errors import CellError, ConfigError
from cell.types import OutcomeKind
from planning.planner import DEFAULT_PLANNER


def rss_mb() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 1e6


@dataclass
class SoakStats:
    cycles: int = 0
    outcomes: dict[str, int] = field(default_factory=dict)
    faults_injected: dict[str, int] = field(default_factory=dict)
    faults_recovered: int = 0      # the cell went on by itself (recoverable faults, protective stops)
    safe_stops: list[str] = field(default_factory=list)  # the cell stopped safely; the soak restarted it
    refills: int = 0
    scene_swaps: int = 0
    rss_samples: list[tuple[int, float]] = field(default_factory=list)

    def sample(self, cycle: int) -> None:
        self.rss_samples.append((cycle, round(rss_mb(), 1)))


#: What a soak sets whatever its options (a --set may change it).
SOAK_SETTINGS = (("cycle.max_recoveries", 10000), ("logging.level", "warning"))

#: The options and the config field each one sets (after --set; an option given wins, one left out takes the
#: value of a --set of its key, else its default).
SOAK_FLAGS = (
    ConfigFlag("objects", "sim.objects"),
    ConfigFlag("seed", "sim.seed"),
    ConfigFlag("cycles", "cycle.max_cycles", to_config=lambda v: max(v, 1)),
    ConfigFlag("log_dir", "logging.directory", to_config=str, from_config=Path),
    ConfigFlag("no_images", "logging.record_images", to_config=lambda v: not v, from_config=lambda v: not v),
    ConfigFlag("rotate_mb", "logging.rotate_mb"),
    ConfigFlag("fault_rate", "faults.rate"),
    ConfigFlag("faults", "faults.pool", to_config=lambda v: tuple(v) if v else (), from_config=lambda v: list(v)),
    ConfigFlag("seed", "faults.seed", follows_set=False),
    # Free-space joint moves at the UR10's usual top speed, coarser polling; grasp motions unchanged.
    ConfigFlag("fast", "motion.joint_speed", to_config=lambda v: 3.0 if v else None, follows_set=False),
    ConfigFlag("fast", "motion.joint_accel", to_config=lambda v: 8.0 if v else None, follows_set=False),
    ConfigFlag("fast", "sim.poll_dt", to_config=lambda v: 0.1 if v else None, follows_set=False),
)


def build_config(args: argparse.Namespace):
    """The soak's config: the file (``--config``), :data:`SOAK_SETTINGS`, ``--set``, then :data:`SOAK_FLAGS`."""
    from cell.config import (flag_overrides, flags_from_overrides, load_config, parse_config, parse_overrides,
                             set_fields)

    overrides = parse_overrides(getattr(args, "set", None))
    flags_from_overrides(args, getattr(args, "given_options", set()), SOAK_FLAGS, overrides)
    data = load_config(args.config).model_dump()
    set_fields(data, SOAK_SETTINGS)
    set_fields(data, overrides)
    set_fields(data, flag_overrides(args, SOAK_FLAGS))
    return parse_config(data, "cell.soak options")


def run_soak(args: argparse.Namespace, echo=print) -> dict:
    from cell.logs import configure_logging
    from cell.operator import OperatorCommands
    from cell.recorder import RotatingRecorder
    from cell.run import CellRunner
    from sim_backend.backend import make_sim_backend
    from sim_backend.faults import FAULTS, FaultInjector, ObjectPool

    if args.cycles < 1:
        raise ConfigError("--cycles must be at least 1")
    cfg = build_config(args)
    live = None
    if getattr(args, "live", None) is not None:
        from cell.live import start_live

        live = start_live(args.live, record_images=cfg.logging.record_images)
    stats = SoakStats()
    stats.sample(0)
    t0 = time.perf_counter()
    injector = FaultInjector.from_config(cfg.faults, seed=args.seed)
    rec = RotatingRecorder.open_run(Path(cfg.logging.directory), prefix="soak", metadata={
        "backend": "sim", "soak_cycles": str(args.cycles), "seed": str(args.seed), "config": cfg.model_dump_json()},
        record_images=cfg.logging.record_images, rotate_mb=cfg.logging.rotate_mb, live=live)
    configure_logging(cfg.logging.level, rec)
    log = structlog.get_logger("binpick")
    backend = injector.wrap(make_sim_backend(cfg, np.random.default_rng(args.seed)))
    runner = CellRunner(cfg, args.planner, echo=lambda *_: None, recorder=rec, backend=backend,
                        operator=OperatorCommands(auto_confirm=True))
    injector.attach(runner)
    injector.command_log.keep = 2000  # the soak needs no full command history (bounded memory)
    pool = ObjectPool(backend, size=max(args.pool, args.objects))
    stop_reason = f"completed {args.cycles} cycles"
    no_grasp = consecutive = 0
    seen_events = 0
    try:
        for cycle in range(1, args.cycles + 1):
            o = runner.run_cycle(cycle)
            stats.cycles = cycle
            stats.outcomes[o.kind.value] = stats.outcomes.get(o.kind.value, 0) + 1
            new = injector.events[seen_events:]
            seen_events = len(injector.events)
            for e in new:
                stats.faults_injected[e.name] = stats.faults_injected.get(e.name, 0) + 1
            note = ""
            if o.kind is OutcomeKind.FAULT:
                recovered, why = runner.recover_from_fault(o.reason)
                if recovered:
                    stats.faults_recovered += 1
                    note = "recovered"
                else:
                    # Stopped safely with its cause; the operator clears it and restarts the cell.
                    stats.safe_stops.append(f"cycle {cycle}: {why}")
                    injector.clear_device_faults()
                    note = "safe stop, restarted"
                no_grasp = consecutive = 0
            else:
                stats.faults_recovered += sum(FAULTS[e.name].recoverable for e in new)
            if o.kind is OutcomeKind.PICKED:
                no_grasp = consecutive = 0
            elif o.kind not in (OutcomeKind.FAULT, OutcomeKind.BIN_EMPTY):
                consecutive += 1
                no_grasp = no_grasp + 1 if o.kind is OutcomeKind.NO_GRASP else 0
            if o.kind is OutcomeKind.BIN_EMPTY:
                stats.refills += 1
                pool.refill(args.objects)
                note = "refilled"
            elif no_grasp >= cfg.cycle.no_grasp_limit or consecutive >= cfg.cycle.max_consecutive_failures:
                # The cell would end its run here; swap the scene (what is left is not pickable) and go on.
                stats.scene_swaps += 1
                pool.clear()
                pool.refill(args.objects)
                no_grasp = consecutive = 0
                note = "scene swapped"
            elif o.kind is OutcomeKind.PICKED:
                pool.park_delivered()
            if rec.failure:
                stop_reason = f"logging failed: {rec.failure}"
                break
            if cycle == 1 or cycle % args.sample_every == 0 or cycle == args.cycles // 2:
                stats.sample(cycle)
                if args.summary is not None:  # a progress summary: a long soak stopped early still reports
                    part = summarize(stats, rec, time.perf_counter() - t0, f"running (cycle {cycle})", args)
                    _write_json(args.summary, part)
            if not args.quiet:
                echo(f"soak {cycle:5d}  {o.kind.value:<11s} {', '.join(e.name for e in new) or '-':<22s} "
                     f"{note:<22s} rss={stats.rss_samples[-1][1]:.0f} MB  wall={o.timings.cycle_s:5.2f}s")
    except KeyboardInterrupt:
        stop_reason = f"interrupted (Ctrl-C) after {stats.cycles} cycles"
        runner._safe_stop()
    except Exception as err:  # noqa: BLE001 - a crash of the soak loop is a bug: report it with the summary
        stop_reason = f"crashed: {type(err).__name__}: {err}"
        log.error("soak_crashed", error=stop_reason, traceback=traceback.format_exc())
        traceback.print_exc()
    stats.sample(stats.cycles)
    wall = time.perf_counter() - t0
    summary = summarize(stats, rec, wall, stop_reason, args)
    rec.close(summary)
    summary["mcap_bytes_total"] = rec.bytes_written()
    summary["mcap_bytes_per_cycle"] = summary["mcap_bytes_total"] / max(stats.cycles, 1)
    runner.close()
    if live is not None:
        live.close()
    return summary


def summarize(stats: SoakStats, rec, wall: float, stop_reason: str, args) -> dict:
    before = stats.rss_samples[0][1]
    samples = stats.rss_samples[1:] or stats.rss_samples  # from the end of cycle 1 (after set-up)
    mid = min(samples, key=lambda s: abs(s[0] - stats.cycles / 2))
    # Growth over the second half (after warm-up): the figure that says whether memory is bounded.
    half = [s for s in samples if s[0] >= stats.cycles / 2]
    slope = None
    if len(half) >= 3 and half[-1][0] - half[0][0] >= 100:  # a slope over fewer cycles is noise
        x = np.array([s[0] for s in half], float)
        y = np.array([s[1] for s in half], float)
        slope = float(np.polyfit(x, y, 1)[0]) * 1000.0
    total = rec.bytes_written()
    return {
        "cycles": stats.cycles, "requested_cycles": args.cycles, "seed": args.seed, "objects": args.objects,
        "outcomes": stats.outcomes, "picked": stats.outcomes.get("picked", 0),
        "faults_injected": stats.faults_injected, "faults_injected_total": sum(stats.faults_injected.values()),
        "faults_recovered": stats.faults_recovered, "safe_stops": len(stats.safe_stops),
        "safe_stop_causes": stats.safe_stops[:50], "refills": stats.refills, "scene_swaps": stats.scene_swaps,
        "rss_mb_before_setup": before, "rss_mb_start": samples[0][1], "rss_mb_mid": mid[1],
        "rss_mb_mid_cycle": mid[0], "rss_mb_end": samples[-1][1],
        "rss_mb_per_1000_cycles_second_half": slope, "rss_samples": samples,
        "mcap_files": len(rec.paths), "mcap_first": str(rec.paths[0]), "mcap_bytes_total": total,
        "mcap_bytes_per_cycle": total / max(stats.cycles, 1),
        "wall_s": round(wall, 1), "wall_s_per_cycle": round(wall / max(stats.cycles, 1), 3),
        "fault_rate": args.fault_rate, "stop_reason": stop_reason,
    }


def _write_json(path: Path, data: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True, default=float))
    tmp.replace(path)  # atomic: a reader never sees half a file


def format_summary(s: dict) -> str:
    lines = ["soak summary",
             f"  cycles             {s['cycles']} of {s['requested_cycles']} (seed {s['seed']}, {s['objects']} objects "
             f"per fill)",
             f"  outcomes           {', '.join(f'{k} {v}' for k, v in sorted(s['outcomes'].items()))}",
             f"  faults injected    {s['faults_injected_total']} "
             f"({', '.join(f'{k} {v}' for k, v in sorted(s['faults_injected'].items())) or 'none'})",
             f"  faults recovered   {s['faults_recovered']}; safe stops (restarted) {s['safe_stops']}",
             f"  refills            {s['refills']}; scene swaps {s['scene_swaps']}",
             f"  RSS                after cycle 1 {s['rss_mb_start']:.1f} MB, cycle {s['rss_mb_mid_cycle']} "
             f"{s['rss_mb_mid']:.1f} MB, end {s['rss_mb_end']:.1f} MB"
             + (f" (second half: {s['rss_mb_per_1000_cycles_second_half']:+.1f} MB / 1000 cycles)"
                if s['rss_mb_per_1000_cycles_second_half'] is not None else ""),
             f"  MCAP               {s['mcap_bytes_per_cycle'] / 1e3:.1f} kB/cycle, {s['mcap_files']} file(s), "
             f"{s['mcap_bytes_total'] / 1e6:.1f} MB total, first {s['mcap_first']}",
             f"  wall               {s['wall_s']:.0f} s ({s['wall_s_per_cycle']:.2f} s/cycle)",
             f"  stopped because    {s['stop_reason']}"]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    from cell.cli_style import add_set, parser
    from cell.run import add_live_argument

    p = parser("python -m cell.soak", __doc__.splitlines()[0])
    p.add_argument("--cycles", type=int, required=True, help="pick cycles to run (at least 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of scenes, refills, noise and fault draws")
    p.add_argument("--summary", type=Path, default=None, help="write the summary as JSON here")
    p.add_argument("--objects", type=int, default=4, help="objects per (re)fill of the bin")
    p.add_argument("--pool", type=int, default=24,
                   help="sim bodies ever loaded; refills re-drop parked ones beyond that (pybullet never frees a "
                        "loaded URDF's memory)")
    p.add_argument("--fault-rate", type=float, default=0.05, help="probability per cycle of one injected fault")
    p.add_argument("--faults", nargs="*", default=None,
                   help="faults drawn by the rate (default: every recoverable one, docs/faults.md)")
    p.add_argument("--planner", default=DEFAULT_PLANNER, help="grasp planner (as cell.run --planner)")
    p.add_argument("--config", type=Path, default=None, help="TOML config (its [sim], [cycle] ... apply)")
    p.add_argument("--log-dir", type=Path, default=Path("logs"), help="MCAP folder")
    p.add_argument("--rotate-mb", type=float, default=100.0, help="start a new MCAP file past this size, MB")
    p.add_argument("--no-images", action="store_true", help="log no depth/colour images (smaller logs)")
    p.add_argument("--sample-every", type=int, default=50, help="RSS sample every this many cycles")
    p.add_argument("--fast", action="store_true",
                   help="joint moves at 3 rad/s, 8 rad/s^2 and 0.1 s motion polls (approach, close, lift unchanged)")
    p.add_argument("--quiet", action="store_true", help="no per-cycle lines")
    add_set(p)
    add_live_argument(p)
    return p


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The parsed options; ``given_options``: the destinations the command line gave (see :data:`SOAK_FLAGS`)."""
    from cell.cli_style import parse_given

    args, given = parse_given(build_parser(), argv)
    args.given_options = given
    return args


def main(argv: list[str] | None = None) -> int:
    from perception.cpu import passive_openmp_waits

    passive_openmp_waits()  # as the cell runs (perception/cpu.py)
    args = parse_args(argv)
    try:
        s = run_soak(args)
    except CellError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(format_summary(s))
    if args.summary is not None:
        _write_json(args.summary, s)
    return 0 if s["cycles"] == args.cycles else 1


if __name__ == "__main__":
    sys.exit(main())
