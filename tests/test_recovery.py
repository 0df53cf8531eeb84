"""Protective and emergency stops in the middle of a sim run: the tree halts, the run loop recovers only with the
operator's confirmation (and after the unlock delay), and an emergency stop ends the run with its cause. The
back-out motion of a recovery, the backends' pacing and the tree log on scripted devices."""

from __future__ import annotations

import numpy as np
import pytest

import sim_backend.backend as sb
from behaviours.recovery import BackOutOfBin, run_until_done
from cell.config import CellConfig
from cell.operator import OperatorCommands
from cell.run import CellRunner
from cell.tree_log import TreeLogger
from cell.types import OutcomeKind, RobotState, SafetyStatus
from tests.fakes import ScriptedArm, ScriptedCamera, ScriptedGripper, scripted_backend

pytestmark = pytest.mark.sim


def _runner(tmp_path, operator, interactive=False):
    cfg = CellConfig().with_overrides(sim={"objects": 3, "seed": 3}, cycle={"max_cycles": 6},
                                      logging={"directory": str(tmp_path)})
    return CellRunner(cfg, "geometric", echo=lambda *_: None, operator=operator, interactive=interactive)


def _stop_once_when_moving(status: SafetyStatus):
    state = {"done": False, "at_tick": None}

    def hook(runner):
        names = [b.name for b in runner.root.iterate() if b.status.value == "RUNNING"]
        if not state["done"] and "Approach" in names:
            runner.backend.arm.inner.safety_stop(status, "test: contact force exceeded")
            state["done"], state["at_tick"] = True, runner.tick_count
    return hook, state


def test_protective_stop_recovers_after_confirmation(tmp_path, monkeypatch):
    monkeypatch.setattr(sb, "PROTECTIVE_UNLOCK_S", 0.3)
    runner = _runner(tmp_path, OperatorCommands(auto_confirm=True))
    hook, state = _stop_once_when_moving(SafetyStatus.PROTECTIVE_STOP)
    runner.tick_hooks.append(hook)
    try:
        reason = runner.run()
        safety_after = runner.backend.arm.state().safety
    finally:
        runner.close()
    assert state["done"]
    kinds = [o.kind for o in runner.stats.outcomes]
    assert kinds[0] is OutcomeKind.FAULT and "protective_stop" in runner.stats.outcomes[0].reason
    assert runner.recoveries == 1
    assert OutcomeKind.PICKED in kinds[1:], (kinds, reason)
    assert safety_after is SafetyStatus.NORMAL


def test_protective_stop_without_an_operator_ends_the_run_with_the_fix(tmp_path):
    runner = _runner(tmp_path, OperatorCommands())
    hook, _ = _stop_once_when_moving(SafetyStatus.PROTECTIVE_STOP)
    runner.tick_hooks.append(hook)
    try:
        reason = runner.run()
    finally:
        runner.close()
    assert reason.startswith("fault:") and "--confirm-recovery" in reason
    assert runner.recoveries == 0 and len(runner.stats.outcomes) == 1


def test_console_confirmation_is_waited_for(tmp_path, monkeypatch):
    monkeypatch.setattr(sb, "PROTECTIVE_UNLOCK_S", 0.0)
    op = OperatorCommands()
    runner = _runner(tmp_path, op, interactive=True)
    hook, _ = _stop_once_when_moving(SafetyStatus.PROTECTIVE_STOP)
    waited = {"polls": 0}

    def confirm_later(r):
        # Called while the run loop waits: confirm only after a few polls (the operator looked at the cell).
        if r.backend.arm.state().safety is SafetyStatus.PROTECTIVE_STOP:
            waited["polls"] += 1
            if waited["polls"] == 5:
                op.confirm_recovery()
    runner.tick_hooks += [hook, confirm_later]
    try:
        runner.run()
    finally:
        runner.close()
    assert waited["polls"] >= 5 and runner.recoveries == 1


def test_emergency_stop_ends_the_run(tmp_path):
    runner = _runner(tmp_path, OperatorCommands(auto_confirm=True))
    hook, _ = _stop_once_when_moving(SafetyStatus.EMERGENCY_STOP)
    runner.tick_hooks.append(hook)
    try:
        reason = runner.run()
    finally:
        runner.close()
    assert reason.startswith("fault:") and "emergency_stop" in reason
    assert runner.recoveries == 0


def test_abort_stops_motion_and_ends_the_run(tmp_path):
    op = OperatorCommands()
    runner = _runner(tmp_path, op)

    def abort_when_moving(r):
        if any(b.name == "Pre-grasp" and b.status.value == "RUNNING" for b in r.root.iterate()):
            op.abort()
    runner.tick_hooks.append(abort_when_moving)
    try:
        reason = runner.run()
        moving = runner.backend.arm.poll().status.value
    finally:
        runner.close()
    assert reason == "aborted by the operator"
    assert runner.stats.outcomes[-1].kind is OutcomeKind.ABORTED
    assert moving != "running"


# -- the back-out motion and the tree log, on scripted devices ---------------------------------------------------
class _ArmAt(ScriptedArm):
    """A scripted arm whose TCP stands at ``T`` (the back-out reads it once, at its start)."""

    def __init__(self, T, polls_per_move=3):
        super().__init__(polls_per_move=polls_per_move)
        self.T = T

    def state(self):
        return RobotState(joints=self.q, T_base_tcp=self.T, safety=self.safety)


def _tcp_in_bin(cfg, dz):
    g = cfg.bin.geometry()
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (g.center[0] + 0.05, g.center[1] - 0.03, g.center[2] + g.wall_height + dz)
    return T


def test_back_out_of_bin_moves_straight_up_to_the_lift_height_above_the_walls():
    cfg = CellConfig()
    g, m = cfg.bin.geometry(), cfg.motion
    T = _tcp_in_bin(cfg, 0.02)
    arm = _ArmAt(T)
    ok, why = run_until_done(BackOutOfBin(arm, cfg, OperatorCommands()))
    assert ok and why == ""
    (kind, goal), = arm.moves
    want = T.copy()
    want[2, 3] = g.center[2] + g.wall_height + m.lift_height
    assert kind == "linear" and np.array_equal(goal, want) and arm.stops == 0


def test_back_out_of_bin_does_nothing_above_the_lift_height_or_beside_the_bin():
    cfg = CellConfig()
    high = _tcp_in_bin(cfg, cfg.motion.lift_height + 0.01)
    beside = _tcp_in_bin(cfg, 0.02)
    beside[0, 3] += cfg.bin.geometry().size_x
    for T in (high, beside):
        arm = _ArmAt(T)
        assert run_until_done(BackOutOfBin(arm, cfg, OperatorCommands())) == (True, "")
        assert arm.moves == []


def test_back_out_of_bin_stops_the_arm_on_abort_and_on_timeout():
    cfg = CellConfig()
    op = OperatorCommands()
    op.abort()
    arm = _ArmAt(_tcp_in_bin(cfg, 0.02), polls_per_move=10)
    assert run_until_done(BackOutOfBin(arm, cfg, op)) == (False, "aborted by the operator while backing out")
    assert arm.stops == 1
    arm = _ArmAt(_tcp_in_bin(cfg, 0.02), polls_per_move=10**9)
    ok, why = run_until_done(BackOutOfBin(arm, cfg, OperatorCommands(), timeout_s=0.0))
    assert not ok and why == "backing out of the bin did not finish in 0 s" and arm.stops == 1


def test_only_a_real_time_backend_paces_its_ticks_and_a_sim_backend_closes_its_world():
    from sim_backend.backend import SimBackend

    class World:
        closed = 0

        def close(self):
            self.closed += 1

    real = scripted_backend()
    assert real.tick_period_s(50.0) == pytest.approx(0.02) and real.poll_pause_s(0.005) == 0.005
    world = World()
    sim = SimBackend(camera=ScriptedCamera(), arm=ScriptedArm(), gripper=ScriptedGripper(), world=world)
    assert sim.tick_period_s(50.0) == 0.0 and sim.poll_pause_s(0.005) == 0.0
    sim.close()
    real.close()
    assert world.closed == 1


class _Recorder:
    def __init__(self, fail=False):
        self.fail, self.trees, self.robots = fail, [], 0

    def log_tree(self, snap):
        if self.fail:
            raise OSError("disk full")
        self.trees.append(snap)

    def log_robot(self, arm_state, gripper_state):
        self.robots += 1


def _logged_tree(recorder):
    import py_trees

    from behaviours.tree import init_blackboard

    py_trees.blackboard.Blackboard.clear()
    init_blackboard()
    tree = py_trees.trees.BehaviourTree(py_trees.behaviours.Success("ok"))
    log = TreeLogger(recorder, scripted_backend())
    tree.add_post_tick_handler(log)
    return tree, log


def test_tree_log_logs_changes_and_every_fifth_robot_state():
    rec = _Recorder()
    tree, log = _logged_tree(rec)
    for _ in range(10):
        tree.tick()
        log.raise_failure()
    assert rec.trees == [(("ok", "SUCCESS", "success"),)]  # logged once: the tree did not change after the first tick
    assert rec.robots == 3  # the change (tick 1), ticks 5 and 10


def test_a_log_that_cannot_be_written_is_raised_after_the_tick_not_inside_the_tree():
    tree, log = _logged_tree(_Recorder(fail=True))
    tree.tick()  # the tree itself is not told
    with pytest.raises(OSError, match="disk full"):
        log.raise_failure()
    log.raise_failure()  # raised once
