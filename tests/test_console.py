"""The operator console against a headless sim run: keys go through a real pipe and the console's key thread,
the tree reacts at its safe points, and the screen (rendered to text) shows what happened."""

from __future__ import annotations

import io
import os
import time
from types import SimpleNamespace

import numpy as np
import pytest
from rich.console import Console

import sim_backend.backend as sb
from behaviours.gates import SafePoint
from cell.config import CellConfig
from cell.console import OperatorConsole
from cell.operator import OperatorCommands
from cell.run import CellRunner, main
from cell.types import MotionStatus, OutcomeKind, SafetyStatus

MOTIONS = ("Go home", "Pre-grasp", "Approach", "Lift", "Retreat", "To place bin")


def _runner(tmp_path, operator=None, interactive=False, max_cycles=4):
    cfg = CellConfig().with_overrides(sim={"objects": 3, "seed": 3}, cycle={"max_cycles": max_cycles},
                                      logging={"directory": str(tmp_path)})
    return CellRunner(cfg, "geometric", echo=lambda *_: None, operator=operator or OperatorCommands(),
                      interactive=interactive)


def _console(runner):
    r, w = os.pipe()
    con = OperatorConsole(runner, console=Console(file=io.StringIO(), width=150, color_system=None), key_fd=r)
    return con, w


def _press(w, key: str, until, timeout_s: float = 3.0) -> None:
    """Write a key into the console's input pipe and wait until its thread has acted on it."""
    os.write(w, key.encode())
    t_end = time.monotonic() + timeout_s
    while not until():
        assert time.monotonic() < t_end, f"key {key!r} had no effect"
        time.sleep(0.005)


def _running(runner) -> list[str]:
    return [b.name for b in runner.root.iterate() if b.status.name == "RUNNING"]


def test_keys_map_to_commands_and_a_confirmation_needs_a_protective_stop():
    op = OperatorCommands()
    con = OperatorConsole(SimpleNamespace(operator=op, tick_hooks=[]), key_fd=None)
    assert "nothing to confirm" in con.handle_key("c")
    assert not op.view().recovery_confirmed  # no stale yes for a later stop
    con.handle_key("p")
    assert op.paused
    con.handle_key("r")
    assert not op.paused
    assert "unknown key" in con.handle_key("x")
    con.handle_key("s")
    assert op.stop_requested and not op.abort_requested
    con.handle_key("a")
    assert op.abort_requested


def test_a_gate_is_open_without_an_operator_and_holds_without_spinning_when_paused():
    import py_trees

    py_trees.blackboard.Blackboard.clear()
    gate = SafePoint("Go home", idle_s=0.02)
    gate.tick_once()
    assert gate.status.name == "SUCCESS"  # a tree ticked on its own (unit tests) is never held
    op = OperatorCommands()
    bb = py_trees.blackboard.Client(name="t", namespace="/cell")
    bb.register_key("operator", access=py_trees.common.Access.WRITE)
    bb.operator = op
    op.pause()
    t0 = time.perf_counter()
    for _ in range(10):
        gate.tick_once()
        assert gate.status.name == "RUNNING"
    assert time.perf_counter() - t0 >= 10 * 0.02 * 0.8  # slept in each tick: no busy spin
    op.resume()
    gate.tick_once()
    assert gate.status.name == "SUCCESS"
    op.abort()  # an abort requested mid-tick: the gate starts nothing before the run loop stops the tree
    gate.tick_once()
    assert gate.status.name == "RUNNING"


@pytest.mark.sim
def test_pause_holds_at_a_safe_point_resume_continues_stop_ends_after_the_cycle(tmp_path):
    runner = _runner(tmp_path)
    con, w = _console(runner)
    op = runner.operator
    seen: dict = {"phase": "wait", "held": [], "screens": {}}

    def driver(r):
        names = _running(r)
        if seen["phase"] == "wait" and "Approach" in names:
            _press(w, "p", lambda: op.paused)
            seen["phase"] = "pausing"
        elif seen["phase"] == "pausing" and any(n.startswith("Safe point:") for n in names):
            seen["phase"] = "held"
            seen["t_held"] = time.perf_counter()
            seen["ticks_held"] = r.tick_count
            seen["q_held"] = np.array(r.backend.arm.state().joints)
            seen["sim_held"] = r.backend.oracle.sim_time_s()
            seen["screens"]["paused"] = con.text()
        elif seen["phase"] == "held":
            seen["held"].append((tuple(names), np.array(r.backend.arm.state().joints),
                                 r.backend.oracle.sim_time_s()))
            if time.perf_counter() - seen["t_held"] > 0.6:
                seen["tick_rate"] = (r.tick_count - seen["ticks_held"]) / (time.perf_counter() - seen["t_held"])
                _press(w, "r", lambda: not op.paused)
                seen["phase"] = "resumed"
        elif seen["phase"] == "resumed" and "To place bin" in names:
            _press(w, "s", lambda: op.stop_requested)
            seen["phase"] = "stopping"

    runner.tick_hooks.append(driver)
    try:
        with con:
            reason = runner.run()
        final = con.text()
    finally:
        runner.close()
    # Paused after the approach had started: the move in progress (and the grasp) finished, then the cycle held
    # at the safe point before the next movement.
    paused = seen["screens"]["paused"]
    assert "PAUSED (held at 'Safe point: To place bin')" in paused
    assert "▶ Safe point: To place bin  running" in paused and "✔ Approach" in paused and "✔ Lift" in paused
    assert len(seen["held"]) >= 5
    for names, q, sim_t in seen["held"]:
        assert not set(names) & set(MOTIONS), names  # no motion runs while paused
        assert "Safe point: To place bin" in names
        np.testing.assert_allclose(q, seen["q_held"], atol=1e-9)  # the arm stays still
        assert sim_t == seen["sim_held"]
    assert seen["tick_rate"] < 40  # a paused gate sleeps in its tick (IDLE_S = 0.05 s), it does not spin
    # Resumed: the cycle went on and picked; the stop pressed during transport ended the run after that cycle.
    assert reason == "stopped by the operator"
    assert [o.kind for o in runner.stats.outcomes] == [OutcomeKind.PICKED]
    for text in ("picks         1", "attempts      1", "success rate  100.0%", "cycle         1 (1 done)",
                 "STOP REQUESTED", "✔ Delivered", "last grasp    score"):
        assert text in final, text


@pytest.mark.sim
def test_protective_stop_shows_a_banner_confirm_recovers_abort_stops_now(tmp_path, monkeypatch):
    monkeypatch.setattr(sb, "PROTECTIVE_UNLOCK_S", 0.0)
    runner = _runner(tmp_path, interactive=True)
    con, w = _console(runner)
    op = runner.operator
    arm = runner.backend.arm.inner  # the SimArm behind SafeArm
    seen: dict = {"phase": "start"}

    def driver(r):
        names = _running(r)
        if seen["phase"] == "start":
            # A confirmation pressed before any stop is ignored (it must not approve a later stop).
            os.write(w, b"c")
            t_end = time.monotonic() + 3
            while "nothing to confirm" not in con.text() and time.monotonic() < t_end:
                time.sleep(0.005)
            seen["early_c"] = op.view().recovery_confirmed
            seen["phase"] = "wait"
        elif seen["phase"] == "wait" and "Approach" in names:
            arm.safety_stop(SafetyStatus.PROTECTIVE_STOP, "test: contact force exceeded")
            seen["phase"] = "stopped"
        elif seen["phase"] == "stopped" and len(r.stats.outcomes) == 1:
            # The run loop waits for the operator (hooks keep being called); the screen says why and how.
            seen["banner"] = con.text()
            _press(w, "c", lambda: op.view().recovery_confirmed)  # the run loop unlocks once the hook returns
            seen["phase"] = "recovered"
        elif seen["phase"] == "recovered" and "Pre-grasp" in names:
            seen["after"] = con.text()
            _press(w, "a", lambda: op.abort_requested)
            seen["phase"] = "aborting"

    runner.tick_hooks.append(driver)
    try:
        with con:
            reason = runner.run()
        final = con.text()
        arm_after = runner.backend.arm.poll().status
        q0 = np.array(runner.backend.arm.state().joints)
        runner.backend.world.step(60)
        q1 = np.array(runner.backend.arm.state().joints)
    finally:
        runner.close()
    assert seen["early_c"] is False
    banner = seen["banner"]
    assert "PROTECTIVE STOP: test: contact force exceeded" in banner and "press c to confirm recovery" in banner
    assert "safety protective_stop" in banner
    assert "last failure  cycle 1 fault: robot running/protective_stop" in banner
    assert "PROTECTIVE STOP" not in seen["after"] and "safety normal" in seen["after"]
    assert runner.recoveries == 1
    kinds = [o.kind for o in runner.stats.outcomes]
    assert kinds == [OutcomeKind.FAULT, OutcomeKind.ABORTED], kinds
    assert reason == "aborted by the operator"
    assert arm_after is not MotionStatus.RUNNING  # the pre-grasp move was stopped, not finished
    np.testing.assert_allclose(q1, q0, atol=2e-3)  # and the arm holds where it stopped
    assert "ABORTING" in final and "cycle 2 aborted" in final


@pytest.mark.sim
def test_run_command_with_console_flag_draws_the_view_headless(tmp_path, capsys):
    code = main(["--backend", "sim", "--objects", "2", "--seed", "1", "--max-cycles", "1", "--console",
                 "--log-dir", str(tmp_path)])
    captured = capsys.readouterr()
    assert code == 0
    # pytest's stdin is not a terminal: the console says keys are off, still draws, and the run completes.
    assert "keys are not read" in captured.err
    for text in ("behaviour tree", "✔ Go home", "picks", "[p] pause at next safe point", "summary"):
        assert text in captured.out, text
