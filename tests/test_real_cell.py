"""The whole cell on the REAL backend: the unmodified tree, URArm (ur-rtde clients), RealSenseCamera
(pyrealsense2 playback) and OnRobotGripper (pymodbus), against the protocol emulators and a RealSense recording
of a sim scene made at test time. Protocol-emulator tests, not hardware tests (see README "Real cell")."""

from __future__ import annotations

import pytest

from cell.config import CellConfig
from cell.run import CellRunner, main
from cell.types import OutcomeKind
from tests.emulators.onrobot_modbus import RGEmulator
from tests.emulators.ur_controller import URControllerEmulator

pytestmark = [pytest.mark.emulated, pytest.mark.slow]

UR_HOST, RG_HOST, RG_PORT = "127.0.0.70", "127.0.0.71", 15030


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    from cell.real.recording import render_sim_frames, write_recording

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
