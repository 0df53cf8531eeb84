"""The whole cell on the REAL backend: the unmodified tree, URArm (ur-rtde clients), RealSenseCamera
(pyrealsense2 playback) and OnRobotGripper (pymodbus), against the protocol emulators and a RealSense recording
of a sim scene made at test time. Protocol-emulator tests, not hardware tests (see README "Real cell")."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from cell.config import CellConfig
from cell.run import CellRunner, main
from cell.types import OutcomeKind
from tests.emulators.onrobot_modbus import RGEmulator
from tests.emulators.ur_controller import URControllerEmulator

pytestmark = [pytest.mark.emulated, pytest.mark.slow]

UR_HOST, RG_HOST, RG_PORT = "127.0.0.70", "127.0.0.71", 15030
KIN_LINE = re.compile(r"^kinematics: model (\S+), TCP deviation (\d+\.\d) mm, (\d+\.\d\d) deg$", re.M)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    from cell.real.recording import write_recording
    from sim_backend.recording import render_sim_frames

    path = tmp_path_factory.mktemp("rec") / "scene.db3"
    # A seeded sim scene of 4 objects; the geometric planner finds grasps in it.
    write_recording(path, render_sim_frames(objects=4, seed=3, frames=3), source={"objects": 4, "seed": 3})
    return path


@pytest.fixture(scope="module")
def devices():
    with URControllerEmulator(UR_HOST) as ur, RGEmulator(RG_HOST, RG_PORT, model="rg2") as rg:
        yield ur, rg


def _moves(rep: dict) -> int:
    return sum(entry.startswith("move") for entry in rep["log"])


def _stops(rep: dict) -> int:
    return sum(entry in ("stopj", "stopl") for entry in rep["log"])


def _cfg_file(tmp_path, recording, ur_host: str = UR_HOST, robot: str = "", extra: str = "") -> str:
    path = tmp_path / "cell.toml"
    path.write_text(
        f'backend = "real"\n{extra}[robot]\nhost = "{ur_host}"\nfrequency = 125.0\n{robot}'
        f'[gripper]\nmodel = "onrobot_rg2"\nhost = "{RG_HOST}"\nport = {RG_PORT}\n'
        f'[camera]\nrecording = "{recording}"\nloop_recording = true\n'
        f'[logging]\ndirectory = "{tmp_path / "logs"}"\n')
    return str(path)


def _cfg(recording, tmp_path) -> CellConfig:
    return CellConfig.model_validate({
            "backend": "real",
            "robot": {"host": UR_HOST, "frequency": 125.0},
            "gripper": {"model": "onrobot_rg2", "host": RG_HOST, "port": RG_PORT},
            "camera": {"recording": str(recording)},
            "cycle": {"max_cycles": 1},
            "logging": {"directory": str(tmp_path / "logs")},
        })


def test_dry_run_against_the_emulators_prints_every_device(devices, recording, tmp_path, capsys):
    cfg_file = tmp_path / "cell.toml"
    cfg_file.write_text(
        f'backend = "real"\n[robot]\nhost = "{UR_HOST}"\nfrequency = 125.0\n'
        f'[gripper]\nmodel = "onrobot_rg2"\nhost = "{RG_HOST}"\nport = {RG_PORT}\n'
        f'[camera]\nrecording = "{recording}"\n')
    ur, _ = devices
    before = ur.report()
    code = main(["--config", str(cfg_file), "--dry-run"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert "nothing was moved" in out
    assert "UR10" in out and "20185500123" in out          # the controller's model and serial, read over ur-rtde
    assert "onrobot" in out.lower()                          # the gripper answered over Modbus
    assert "640x480" in out                                  # the camera's stream profile from the recording
    assert "[FAIL]" not in out
    assert _moves(ur.report()) == _moves(before)
    # The emulated UR10e, taken from what its controller reports (robot.model = auto), proved by one line.
    lines = KIN_LINE.findall(out)
    assert len(lines) == 1 and lines[0][0] == "UR10e" and float(lines[0][1]) < 1.0, out
    assert out.count("kinematics: model") == 1
    # What the dry run wrote to the controller, and that it left no control script running.
    assert "wrote to the controller: TCP offset [0.0, 0.0, 0.125" in out and "payload 1.00 kg" in out
    assert "control script stopped again" in out and ur.report()["runtime_state"] == 1


def test_dry_run_with_the_cb3_ur10_forced_on_the_ur10e_fails_naming_the_kinematics(devices, recording, tmp_path,
                                                                                    capsys):
    code = main(["--config", _cfg_file(tmp_path, recording, robot='model = "ur10"\n'), "--dry-run"])
    out = capsys.readouterr().out
    assert code == 1, out
    (model, mm, _deg), = KIN_LINE.findall(out)
    assert model == "UR10" and float(mm) > 5.0
    fails = [ln for ln in out.splitlines() if "[FAIL]" in ln]
    assert any("kinematics" in ln and "robot.model" in ln and "TCP offset" in ln and "robot.calibration" in ln
               for ln in fails), out
    assert any('set robot.model = "ur10e"' in ln for ln in fails), out     # naming both arms
    # A run with the same config refuses to start, with the same message (bad input: exit 2).
    code = main(["--config", _cfg_file(tmp_path, recording, robot='model = "ur10"\n'), "--max-cycles", "1"])
    err = capsys.readouterr().err
    assert code == 2 and "kinematics: model UR10, TCP deviation" in err and "robot.calibration" in err, err
    assert 'set robot.model = "ur10e"' in err


def test_a_run_ends_at_the_park_pose_with_exit_0_and_no_stray_stops(devices, recording, tmp_path):
    ur, rg = devices
    rg.hold_object(0.04)
    park = [1.3, -1.5, 1.5, -1.571, -1.571, 0.0]
    summary = tmp_path / "s.json"
    before = ur.report()
    code = main(["--config", _cfg_file(tmp_path, recording, extra=f"[motion]\npark_joints = {park}\n"),
                 "--max-cycles", "1", "--planner", "geometric", "--quiet", "--summary", str(summary)])
    s = json.loads(summary.read_text())
    assert code == 0 and s["stop_kind"] == "max_cycles", s["stop_reason"]
    assert s["picked"] == 1 and s["parked"] is True, s["park"]
    rep = ur.report()
    np.testing.assert_allclose(rep["q"], park, atol=1e-3)           # the run left the arm at its park pose
    assert _stops(rep) == _stops(before)                            # and never stopped an arm that was still


def test_latched_emergency_stop_at_start_is_named_by_the_run_and_the_dry_run(devices, recording, tmp_path, capsys):
    with URControllerEmulator("127.0.0.72", start_safety="emergency") as ur:
        cfg = _cfg_file(tmp_path, recording, ur_host="127.0.0.72")
        code = main(["--config", cfg, "--max-cycles", "1"])
        err = capsys.readouterr().err
        assert code == 3 and "emergency stop" in err and "release the emergency stop button" in err, err
        assert "did not accept the TCP offset" not in err
        code = main(["--config", cfg, "--dry-run"])
        out = capsys.readouterr().out
        assert code == 1 and "[FAIL] arm: no stop latched on the controller" in out and "ROBOT_EMERGENCY_STOP" in out
        assert _moves(ur.report()) == 0 and ur.report()["scripts"] == 0


def test_protective_stop_without_recovery_ends_the_run_with_exit_3_and_the_arm_left_where_it_stopped(
        devices, recording, tmp_path):
    home = CellConfig().motion.home_joints
    start = (home[0] + 0.4, *home[1:])    # away from home: the first move takes long enough to be stopped
    with URControllerEmulator("127.0.0.73", q_start=start) as ur:
        ur.protective_stop_during_next_move("emulated: collision on the way home")
        summary = tmp_path / "s.json"
        code = main(["--config", _cfg_file(tmp_path, recording, ur_host="127.0.0.73"), "--max-cycles", "2",
                     "--quiet", "--summary", str(summary)])
        s = json.loads(summary.read_text())
        assert code == 3 and s["stop_kind"] == "safety_stop", s
        assert "PROTECTIVE_STOP" in s["stop_reason"] and "--confirm-recovery" in s["stop_reason"]
        assert s["parked"] is False and "stays where it stopped" in s["park"]
        assert _moves(ur.report()) == 1     # the one move the stop ended; nothing after it


def test_one_full_pick_cycle_on_the_real_backend(devices, recording, tmp_path):
    ur, rg = devices
    rg.hold_object(0.04)  # the fingers stall on a 40 mm object: the gripper reports it held
    runner = CellRunner(_cfg(recording, tmp_path), "geometric", echo=lambda *_: None)
    try:
        outcome = runner.run_cycle(1)
    finally:
        runner.close()
    assert outcome.kind is OutcomeKind.PICKED, outcome.reason
    assert outcome.attempts == 1 and outcome.grasp is not None
    assert runner.backend.arm.kinematics.model.name == "UR10e"   # planned with the emulated arm's own model
    # Home, pre-grasp, approach, lift, place: each went through the emulated controller.
    assert _moves(ur.report()) >= 5


def test_lost_link_mid_cycle_reconnects_and_the_run_goes_on(devices, recording, tmp_path):
    """The RTDE link drops during the pre-grasp move: that cycle ends as a fault, URArm reconnects in the
    background, the run loop waits for it, backs out, and the next cycle re-homes, re-captures and picks."""
    ur, rg = devices
    rg.hold_object(0.04)
    cfg = _cfg(recording, tmp_path).with_overrides(
        cycle={"max_cycles": 2}, robot={"reconnect_backoff_s": 0.5, "reconnect_attempts": 10},
        camera={"loop_recording": True})
    runner = CellRunner(cfg, "geometric", echo=lambda *_: None)
    dropped = {"done": False}

    def drop_when_moving(r):
        if not dropped["done"] and any(b.name == "Pre-grasp" and b.status.value == "RUNNING"
                                       for b in r.root.iterate()):
            ur.drop_connection(3.0)
            dropped["done"] = True
    runner.tick_hooks.append(drop_when_moving)
    try:
        reason = runner.run()
    finally:
        runner.close()
    kinds = [o.kind for o in runner.stats.outcomes]
    assert dropped["done"] and kinds[0] is OutcomeKind.FAULT, kinds
    assert runner.recoveries == 1, reason
    assert kinds[1] is OutcomeKind.PICKED, (kinds, reason)
