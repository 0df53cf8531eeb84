"""Injected faults (docs/faults.md): for each, the cell recovers and goes on, or stops safely with the cause; and
no motion reaches the arm after a fault until the recovery path commands it (sim_backend.faults.CommandLog)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import sim_backend.backend as sb
from cell.config import CellConfig
from cell.mcap_read import read_log
from cell.operator import OperatorCommands
from cell.run import CellRunner, main
from cell.types import OutcomeKind, RobotMode, SafetyStatus
from sim_backend.backend import make_sim_backend
from sim_backend.faults import FAULTS, FaultInjector, parse_fault

pytestmark = [pytest.mark.faults, pytest.mark.sim]


def _run(tmp_path, faults, objects=3, seed=3, cycles=2, confirm=True, **cycle_kw):
    cfg = CellConfig().with_overrides(sim={"objects": objects, "seed": seed},
                                      cycle={"max_cycles": cycles, **cycle_kw},
                                      logging={"directory": str(tmp_path)})
    inj = FaultInjector(schedule=[parse_fault(f) for f in faults])
    backend = inj.wrap(make_sim_backend(cfg, np.random.default_rng(seed)))
    runner = CellRunner(cfg, "geometric", echo=lambda *_: None, backend=backend,
                        operator=OperatorCommands(auto_confirm=confirm))
    inj.attach(runner)
    try:
        reason = runner.run()
        inj.final_state = runner.backend.arm.state()
    finally:
        runner.close()
    return runner, inj, reason


def _moves_between(inj, start_seq, end_kind=None):
    """Moves that reached the arm from ``start_seq`` up to the first command of ``end_kind`` (or the end)."""
    out = []
    for c in inj.command_log.commands[start_seq:]:
        if end_kind is not None and c.kind == end_kind:
            break
        if c.kind.startswith("move"):
            out.append(c)
    return out


def _event(inj, name):
    (e,) = [e for e in inj.events if e.name == name]
    return e


def test_every_fault_has_a_row_in_the_docs():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[1] / "docs" / "faults.md").read_text()
    for name in FAULTS:
        assert f"`{name}`" in doc, name
    for name in ("weights_missing", "weights_corrupt", "config_bad", "config_half_written", "logs_unwritable",
                 "rtde_connection_lost"):
        assert f"`{name}`" in doc, name


def test_fault_names_are_checked():
    from cell.errors import ConfigError

    assert parse_fault("protective_stop@4") == ("protective_stop", 4)
    assert parse_fault("zero_depth") == ("zero_depth", 1)
    with pytest.raises(ConfigError, match="unknown fault 'nope'.*protective_stop"):
        parse_fault("nope@2")
    with pytest.raises(ConfigError, match="integer"):
        parse_fault("zero_depth@x")


# -- camera -----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("fault, needle", [("camera_timeout", "frame timeout"),
                                           ("wrong_resolution", "wrong resolution")])
def test_camera_failure_stops_safely_with_the_cause(tmp_path, fault, needle):
    runner, inj, reason = _run(tmp_path, [fault], objects=2, cycles=3)
    assert reason.startswith("fault:") and needle in reason
    assert [o.kind for o in runner.stats.outcomes] == [OutcomeKind.FAULT]
    e = _event(inj, fault)
    assert _moves_between(inj, e.seq) == []  # nothing moved after the bad capture


def test_bad_depth_frames_end_their_cycle_and_the_cell_goes_on(tmp_path):
    # Cycle 2's capture loses 3 frames, then the 4th gets NaN/zero patches.
    runner, inj, reason = _run(tmp_path, ["zero_depth@1", "nan_patches@2", "dropped_frames@2"], objects=3,
                               cycles=2, no_grasp_limit=3)
    kinds = [o.kind for o in runner.stats.outcomes]
    assert len(kinds) == 2, reason
    o1 = runner.stats.outcomes[0]
    assert o1.kind is OutcomeKind.NO_GRASP and "valid pixels" in o1.reason and o1.attempts == 0
    # After the all-zero frame only the next cycle's home move came, no move into the bin.
    e = _event(inj, "zero_depth")
    assert all(c.cycle >= 2 for c in _moves_between(inj, e.seq))
    assert OutcomeKind.FAULT not in kinds
    # The patched frame is planned on what is left (or gives no grasp); dropped frames are skipped over.
    assert {ev.name for ev in inj.events} == {"zero_depth", "nan_patches", "dropped_frames"}
    cam = runner.backend.camera
    assert len(cam.dropped) == 3 and np.all(np.diff(cam.dropped) == 1)


# -- arm ----------------------------------------------------------------------------------------------------------

def test_protective_stop_no_motion_until_recovery_then_goes_on(tmp_path, monkeypatch):
    monkeypatch.setattr(sb, "PROTECTIVE_UNLOCK_S", 0.2)
    runner, inj, reason = _run(tmp_path, ["protective_stop@1"], cycles=2)
    e = _event(inj, "protective_stop")
    assert _moves_between(inj, e.seq, end_kind="recover") == []
    kinds = [c.kind for c in inj.command_log.commands[e.seq:]]
    assert "recover" in kinds and any(k.startswith("move") for k in kinds[kinds.index("recover"):])
    assert runner.recoveries == 1 and runner.stats.outcomes[0].kind is OutcomeKind.FAULT
    assert len(runner.stats.outcomes) == 2 and runner.stats.outcomes[1].kind is not OutcomeKind.FAULT


@pytest.mark.parametrize("fault, needle", [("emergency_stop", "emergency_stop"), ("disconnect", "disconnected")])
def test_stop_or_lost_connection_ends_the_run_and_nothing_moves(tmp_path, fault, needle):
    runner, inj, reason = _run(tmp_path, [fault], cycles=3)
    assert reason.startswith("fault:") and needle in reason, reason
    assert runner.recoveries == 0 and len(runner.stats.outcomes) == 1
    e = _event(inj, fault)
    assert _moves_between(inj, e.seq) == [] and "recover" not in [c.kind for c in inj.command_log.commands]
    st = inj.final_state
    assert st.mode is RobotMode.DISCONNECTED if fault == "disconnect" else st.safety is SafetyStatus.EMERGENCY_STOP


def test_ik_failure_fails_the_attempt_and_the_cell_goes_on(tmp_path):
    runner, inj, reason = _run(tmp_path, ["ik_failure"], cycles=2)
    assert _event(inj, "ik_failure").cycle == 1
    o = runner.stats.outcomes[0]
    assert o.kind is not OutcomeKind.FAULT and o.attempts >= 1
    assert o.kind is not OutcomeKind.PICKED or o.attempts >= 2  # the refused approach failed its attempt
    assert len(runner.stats.outcomes) == 2 and not reason.startswith("fault")


def test_target_outside_the_workspace_never_reaches_the_arm(tmp_path):
    runner, inj, reason = _run(tmp_path, ["outside_workspace"], cycles=2)
    e = _event(inj, "outside_workspace")
    floor = runner.cfg.bin.center[2]
    refusals = runner.backend.arm.refusals
    assert any("minimum height" in r for r in refusals), refusals
    for c in inj.command_log.commands:
        if c.kind == "move_linear":
            assert c.target[2, 3] >= floor + runner.cfg.safety.min_tcp_height_above_floor - 1e-9
    o = runner.stats.outcomes[0]
    assert e.cycle == 1 and o.kind is not OutcomeKind.FAULT
    assert o.kind is not OutcomeKind.PICKED or o.attempts >= 2  # the refused attempt failed, a retry may pick
    assert len(runner.stats.outcomes) == 2


# -- gripper -------------------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_gripper_faults_fail_the_attempt_and_the_cell_goes_on(tmp_path):
    runner, inj, reason = _run(tmp_path, ["drop_in_transport@1", "gripper_false_empty@2", "gripper_no_close@3"],
                               objects=4, seed=3, cycles=5, max_consecutive_failures=5, no_grasp_limit=3)
    fired = {e.name: e.cycle for e in inj.events}
    assert set(fired) == {"gripper_no_close", "gripper_false_empty", "drop_in_transport"}, (fired, reason)
    assert not reason.startswith("fault")
    by_cycle = {o.cycle: o for o in runner.stats.outcomes}
    # Fingers that never closed, or an object reported absent: that attempt is a miss; a later attempt of the
    # same cycle (the retry) may pick.
    for name in ("gripper_no_close", "gripper_false_empty"):
        o = by_cycle[fired[name]]
        assert o.kind is not OutcomeKind.PICKED or o.attempts >= 2, (name, o)
    assert by_cycle[fired["drop_in_transport"]].kind is OutcomeKind.DROPPED
    assert runner.backend.gripper.lied  # the object was between the fingers while the gripper said empty


# -- scene -----------------------------------------------------------------------------------------------------------

def test_empty_bin_at_start_stops_without_entering_the_bin(tmp_path):
    runner, inj, reason = _run(tmp_path, ["empty_bin"], cycles=3)
    assert reason == "bin empty" and runner.stats.outcomes[0].kind is OutcomeKind.BIN_EMPTY
    home = np.asarray(runner.cfg.motion.home_joints)
    for c in inj.command_log.commands:
        assert c.kind != "move_linear"
        if c.kind == "move_joints":
            assert np.allclose(c.target, home)


def test_knocked_out_object_makes_a_miss_and_the_cell_goes_on(tmp_path):
    runner, inj, reason = _run(tmp_path, ["knock_out"], objects=3, cycles=2)
    e = _event(inj, "knock_out")
    o = runner.stats.outcomes[e.cycle - 1]
    assert o.kind is not OutcomeKind.PICKED or o.attempts > 1  # the targeted object was gone
    assert runner.stats.outcomes[0].kind is not OutcomeKind.FAULT and len(runner.stats.outcomes) == 2


def test_ungraspable_objects_end_the_run_with_the_cause(tmp_path):
    runner, inj, reason = _run(tmp_path, ["ungraspable"], objects=2, cycles=6)
    assert _event(inj, "ungraspable").cycle == 1
    assert "no grasp found" in reason or "consecutive failed cycles" in reason, reason
    assert OutcomeKind.PICKED not in [o.kind for o in runner.stats.outcomes]


# -- files -------------------------------------------------------------------------------------------------------------

def _main(capsys, argv):
    code = main(argv)
    cap = capsys.readouterr()
    assert "Traceback" not in cap.err
    return code, cap.out, cap.err


@pytest.mark.parametrize("content, needle", [
    (None, "does not exist"),
    (b"\x00not a torch file at all", "not readable"),
])
def test_missing_or_corrupt_weights_give_a_message_not_a_traceback(tmp_path, capsys, content, needle):
    w = tmp_path / "pgas.pt"
    if content is not None:
        w.write_bytes(content)
    cfg = tmp_path / "cell.toml"
    cfg.write_text(f'[perception]\npga_model = "{w}"\n[sim]\nobjects = 1\n')
    code, out, err = _main(capsys, ["--config", str(cfg), "--planner", "learned", "--log-dir", str(tmp_path / "l")])
    assert code == 2 and needle in err and str(w) in err


@pytest.mark.parametrize("text, needle", [
    ('[motion]\njoint_speed = -1\n', "motion.joint_speed"),
    ('[motion]\njoint_speed = 1.0\n[sim]\nobjects = 4\nseed = ', "not valid TOML"),  # cut off mid-write
])
def test_bad_or_half_written_config_gives_a_message(tmp_path, capsys, text, needle):
    cfg = tmp_path / "cell.toml"
    cfg.write_text(text)
    code, out, err = _main(capsys, ["--config", str(cfg), "--log-dir", str(tmp_path / "l")])
    assert code == 2 and needle in err and not list(tmp_path.rglob("*.mcap"))


def test_unwritable_logs_folder_gives_a_message(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the logs folder should be")
    code, out, err = _main(capsys, ["--objects", "1", "--log-dir", str(blocker / "logs")])
    assert code == 2 and "cannot create the MCAP run log" in err and "Fix:" in err


def test_full_disk_during_logging_stops_safely_with_the_cause(tmp_path, capsys):
    summary = tmp_path / "s.json"
    code, out, err = _main(capsys, ["--objects", "3", "--seed", "3", "--max-cycles", "4", "--fault", "disk_full@2",
                                    "--log-dir", str(tmp_path / "logs"), "--summary", str(summary)])
    s = json.loads(summary.read_text())
    assert code == 3 and s["stop_kind"] == "logging_failed"   # a fault ended the run
    assert s["stop_reason"].startswith("logging failed") and "No space left" in s["stop_reason"]
    assert s["cycles"] == 2  # the cycle in which the disk filled was finished, then the run stopped
    assert "logging failed" in out
    log = read_log(s["mcap"])
    cycles = [m.data["cycle"] for m in log.messages if m.topic == "/cycle/summary"]
    assert cycles == [1] and log.truncated  # readable up to the last cycle that was written


def test_the_fault_wrappers_pass_the_arms_model_through():
    from cell.factory import guard_backend

    cfg = CellConfig().with_overrides(sim={"objects": 0}, robot={"model": "ur10e"})
    inj = FaultInjector(schedule=[parse_fault("protective_stop@1")])
    backend = guard_backend(inj.wrap(make_sim_backend(cfg, np.random.default_rng(0))), cfg)
    try:
        backend.connect()
        assert backend.arm.kinematics.model.name == "UR10e"           # the planner's model
        assert backend.arm.workspace.kin.model.name == "UR10e"        # the safety checks'
        assert backend.arm.kinematics_check().model == "UR10e"
    finally:
        backend.world.close()
