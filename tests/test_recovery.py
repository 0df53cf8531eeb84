"""Protective and emergency stops in the middle of a sim run: the tree halts, the run loop recovers only with the
operator's confirmation (and after the unlock delay), and an emergency stop ends the run with its cause."""

from __future__ import annotations

import pytest

import sim_backend.backend as sb
from cell.config import CellConfig
from cell.operator import OperatorCommands
from cell.run import CellRunner
from cell.types import OutcomeKind, SafetyStatus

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
