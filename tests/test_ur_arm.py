"""The real UR10 backend (cell/real/ur_arm.py) and the tool-IO gripper, unmodified, through the unmodified
ur-rtde clients, against the UR controller protocol emulator (tests/emulators/ur_controller.py).

These are protocol-emulator tests, not hardware tests: they show that the backend speaks ur-rtde correctly and
handles the controller's states (protective stop and its 5 s rule, emergency stop, lost link); they cannot show
how a real controller times its replies. One emulator (its own process, its own loopback address) serves the
tests of a group; each group opens one arm, so the number of connects stays small.
"""

from __future__ import annotations

import math
import os
import signal
import time

import numpy as np
import pytest

from cell.config import CellConfig
from cell.errors import ArmError, DeviceError
from cell.real import rtde_process
from cell.real.io_gripper import DigitalIOGripper
from cell.real.ur_arm import URArm, pose_to_ur, ur_to_pose
from cell.types import MotionStatus, RobotMode, SafetyStatus
from planning import kinematics
from tests.emulators.ur_controller import URControllerEmulator

pytestmark = pytest.mark.emulated

HOST_MAIN, HOST_LINK = "127.0.0.21", "127.0.0.22"


def _cfg(host: str, **robot) -> CellConfig:
    """The arm's config; robot.model stays auto (the emulator's arm) unless given."""
    # stale_data_s: this 2-core test machine is shared and loaded; a real controller streams without pauses.
    r = {"host": host, "frequency": 125.0, "reconnect_backoff_s": 0.2, "reconnect_attempts": 3,
         "io_object_input": 0, "stale_data_s": 0.6, **robot}
    return CellConfig().with_overrides(robot=r, gripper={"model": "digital_io"})


def _wait(dev, timeout_s: float = 10.0, every=None):
    t_end = time.monotonic() + timeout_s
    while True:
        p = dev.poll()
        if every is not None:
            every()
        if p.status is not MotionStatus.RUNNING or time.monotonic() > t_end:
            return p
        time.sleep(0.01)


@pytest.fixture(scope="module")
def emu():
    # A stop's safety mode reaches the receive stream 0.2 s after the control stream shows the script halted,
    # as two RTDE streams of a loaded controller can: the backend must still report the stop by its name.
    with URControllerEmulator(HOST_MAIN, safety_report_lag_s=0.2) as e:
        yield e


@pytest.fixture(scope="module")
def arm(emu):
    a = URArm(_cfg(HOST_MAIN))
    a.connect()
    yield a
    a.disconnect()   # before the emulator goes (a client whose peer vanished can abort the process)


def test_pose_conversion_round_trip():
    rng = np.random.default_rng(4)
    for _ in range(20):
        T = kinematics.fk(rng.uniform(-3, 3, 6))
        np.testing.assert_allclose(ur_to_pose(pose_to_ur(T)), T, atol=1e-12)


def test_connect_sets_tcp_payload_and_reports_info(arm, emu):
    info = arm.info()
    assert info["serial_number"] == "20185500123"
    assert info["robot_model"] == "UR10"
    assert info["polyscope_version"].startswith("5.11.1")
    rep = emu.report()
    # The TCP offset the controller got is the gripper's d along tool z; the payload is the configured one.
    np.testing.assert_allclose(rep["tcp_offset"], [0, 0, arm.cfg.gripper.d, 0, 0, 0], atol=1e-12)
    assert rep["payload"] == pytest.approx(arm.cfg.robot.payload)
    # The command ids the emulator implements are the ones in the script this ur-rtde uploaded.
    assert rep["scripts"] >= 1 and rep["script_problems"] == []
    st = arm.state()
    assert st.mode is RobotMode.RUNNING and st.safety is SafetyStatus.NORMAL and not st.faulted
    np.testing.assert_allclose(st.joints, rep["q"], atol=1e-9)
    # The emulator is a UR10e (its own kinematics); with robot.model = auto the cell computes with the same arm.
    assert arm.kinematics.model.key == "ur10e"
    np.testing.assert_allclose(st.T_base_tcp,
                               arm.kinematics.fk(st.joints) @ kinematics.T_flange_tcp(arm.cfg.gripper.d), atol=1e-6)


def test_joint_move_is_clipped_and_reaches_its_target(arm, emu):
    q0 = arm.state().joints
    target = q0 + np.array([0.4, -0.1, 0.15, 0.0, 0.2, -0.3])
    t0 = time.monotonic()
    arm.move_joints(target, speed=50.0, accel=500.0)   # the SDK rejects > 3.14 rad/s: only clipping gets through
    assert arm.poll().status is MotionStatus.RUNNING
    p = _wait(arm)
    took = time.monotonic() - t0
    assert p.status is MotionStatus.SUCCEEDED, p.message
    # The receive client may be one data package behind the control client that reported the end.
    assert _until(lambda: np.allclose(arm.state().joints, target, rtol=0, atol=1e-6))
    np.testing.assert_allclose(emu.report()["q"], target, atol=1e-6)
    assert took >= 0.4 / arm.cfg.robot.max_joint_speed   # the largest joint travel at the clipped speed


def test_linear_move_follows_a_straight_line(arm, emu):
    T0 = arm.state().T_base_tcp
    goal = T0.copy()
    goal[:3, 3] += [0.06, -0.04, -0.10]
    c, s_ = math.cos(0.2), math.sin(0.2)   # and turn 0.2 rad about tool x: the axis-angle path end to end
    goal[:3, :3] = T0[:3, :3] @ np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]])
    seen = []
    arm.move_linear(goal, speed=0.2, accel=1.0)
    p = _wait(arm, every=lambda: seen.append(arm.state().T_base_tcp[:3, 3]))
    assert p.status is MotionStatus.SUCCEEDED, p.message
    assert _until(lambda: np.allclose(arm.state().T_base_tcp[:3, 3], goal[:3, 3], rtol=0, atol=1e-4))
    T1 = arm.state().T_base_tcp
    np.testing.assert_allclose(T1[:3, 3], goal[:3, 3], atol=1e-4)
    np.testing.assert_allclose(T1[:3, :3], goal[:3, :3], atol=1e-4)
    np.testing.assert_allclose(ur_to_pose(emu.report()["tcp_pose"]), goal, atol=1e-4)
    d = goal[:3, 3] - T0[:3, 3]
    u = d / np.linalg.norm(d)
    off_line = [np.linalg.norm((x - T0[:3, 3]) - ((x - T0[:3, 3]) @ u) * u) for x in seen]
    assert len(seen) > 5 and max(off_line) < 2e-3


def test_stop_during_a_move_holds_short_of_the_target(arm, emu):
    q0 = arm.state().joints
    target = q0 + np.array([-1.2, 0, 0, 0, 0, 0])
    arm.move_joints(target, speed=0.5, accel=2.0)
    time.sleep(0.5)
    assert arm.poll().status is MotionStatus.RUNNING
    arm.stop()
    p = arm.poll()
    assert p.status is MotionStatus.FAILED and "stopped" in p.message
    rep = emu.wait_for(lambda r: not r["moving"], timeout_s=3.0)
    assert not rep["moving"]
    assert _until(lambda: np.allclose(arm.state().joints, rep["q"], rtol=0, atol=1e-9))   # client caught up
    q = arm.state().joints
    travelled = abs(q[0] - q0[0])
    assert 0.05 < travelled < 1.0   # it moved, then stopped well before 1.2 rad
    time.sleep(0.1)
    np.testing.assert_allclose(arm.state().joints, q, atol=1e-9)   # and holds


def test_no_stop_is_sent_to_an_arm_that_is_still(arm, emu):
    def stops():
        return sum(e in ("stopj", "stopl") for e in emu.report()["log"])

    q0 = arm.state().joints
    arm.move_joints(q0 + np.array([0.05, 0, 0, 0, 0, 0]), speed=1.0, accel=4.0)
    assert _wait(arm).status is MotionStatus.SUCCEEDED
    n = stops()
    arm.stop()   # the move is over: nothing to stop
    time.sleep(0.1)
    assert stops() == n
    arm.move_joints(q0, speed=0.3, accel=1.0)
    time.sleep(0.1)
    arm.stop()   # this one runs: it is stopped
    assert emu.wait_for(lambda r: sum(e in ("stopj", "stopl") for e in r["log"]) == n + 1, timeout_s=2.0)
    assert arm.poll().status is MotionStatus.FAILED
    _until(lambda: not emu.report()["moving"])


def test_tool_io_gripper_drives_the_outputs_and_reads_the_object_input(arm, emu):
    g = DigitalIOGripper(arm.cfg, arm)
    g.close()
    assert g.state().busy
    assert _wait(g).status is MotionStatus.SUCCEEDED
    assert emu.report()["tool_outputs"] == [False, True]
    assert g.is_closed() is True
    st = g.state()
    assert math.isnan(st.width) and not st.object_detected
    emu.set_tool_input(0, True)
    assert _until(lambda: g.state().object_detected)
    g.open()
    assert _wait(g).status is MotionStatus.SUCCEEDED
    assert emu.report()["tool_outputs"] == [True, False]
    assert g.is_closed() is False and not g.state().object_detected   # open: no object claimed
    emu.set_tool_input(0, False)


def _until(pred, timeout_s: float = 2.0) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if pred():
            return True
        time.sleep(0.01)
    return False


def test_protective_stop_during_a_move_then_the_5_s_rule_then_recovery(arm, emu):
    q0 = arm.state().joints
    emu.protective_stop_during_next_move("emulated: collision with the bin wall")
    arm.move_joints(q0 + np.array([0.6, 0, 0, 0, 0, 0]), speed=0.5, accel=2.0)
    p = _wait(arm)
    t_stop = time.monotonic()
    assert p.status is MotionStatus.FAILED and "PROTECTIVE_STOP" in p.message
    st = arm.state()
    assert st.safety is SafetyStatus.PROTECTIVE_STOP and st.faulted and "5 s" in st.message
    with pytest.raises(ArmError, match="refused to unlock"):
        arm.recover()
    # A move is refused while stopped (the control script is not running).
    arm.move_joints(q0, 0.5, 2.0)
    assert arm.poll().status is MotionStatus.FAILED
    time.sleep(max(0.0, 5.1 - (time.monotonic() - t_stop)))
    arm.recover()
    st = arm.state()
    assert st.safety is SafetyStatus.NORMAL and not st.faulted
    rep = emu.report()
    assert "protective stop unlocked" in rep["log"] and rep["scripts"] >= 2   # the control script came back
    np.testing.assert_allclose(rep["tcp_offset"][2], arm.cfg.gripper.d)     # with the TCP set again
    arm.move_joints(q0, 1.0, 2.0)
    assert _wait(arm).status is MotionStatus.SUCCEEDED
    assert _until(lambda: np.allclose(arm.state().joints, q0, rtol=0, atol=1e-6))


def test_a_script_stopped_without_a_safety_stop_is_reported_as_stopped_and_recovered(arm, emu):
    # Someone presses stop on the pendant (here: the dashboard's `stop`) during a move; the safety mode stays
    # normal, so after the backend's short wait for a late safety mode the move fails as a stopped script.
    import socket

    q0 = arm.state().joints
    arm.move_joints(q0 + np.array([0.5, 0, 0, 0, 0, 0]), speed=0.2, accel=1.0)   # ~3 s: still moving at the stop
    time.sleep(0.2)
    assert arm.poll().status is MotionStatus.RUNNING
    with socket.create_connection((HOST_MAIN, 29999), timeout=5.0) as s:
        s.recv(1024)   # the dashboard's banner
        s.sendall(b"stop\n")
        assert b"Stopped" in s.recv(1024)
    t_stop = time.monotonic()
    p = _wait(arm)
    assert p.status is MotionStatus.FAILED and "control script stopped" in p.message, p.message
    assert "recover()" in p.message and time.monotonic() - t_stop >= 0.5   # the grace was waited, not skipped
    assert arm.state().safety is SafetyStatus.NORMAL
    arm.recover()
    arm.move_joints(q0, 1.0, 2.0)
    assert _wait(arm).status is MotionStatus.SUCCEEDED


def test_emergency_stop_is_reported_and_recover_refuses_with_the_reason(arm, emu):
    # Last test of this emulator: an emergency stop cannot be cleared from software.
    emu.emergency_stop()
    assert _until(lambda: arm.state().safety is SafetyStatus.EMERGENCY_STOP)
    st = arm.state()
    assert st.faulted and "emergency stop" in st.message.lower()
    with pytest.raises(ArmError, match="cannot be cleared from software.*release the emergency stop"):
        arm.recover()
    arm.move_joints(st.joints, 0.5, 1.0)
    p = arm.poll()
    assert p.status is MotionStatus.FAILED and "EMERGENCY_STOP" in p.message


@pytest.mark.slow
def test_lost_link_is_reported_repaired_and_a_dead_controller_ends_with_the_cause():
    with URControllerEmulator(HOST_LINK) as e:
        a = URArm(_cfg(HOST_LINK, reconnect_attempts=2))
        a.connect()
        try:
            q0 = a.state().joints
            e.drop_connection(3.0)
            t0 = time.monotonic()
            # Reported from the silence of the data within a fraction of a second (the SDK itself needs 2.5 s).
            assert _until(lambda: a.state().mode is RobotMode.DISCONNECTED, timeout_s=6.0)
            assert time.monotonic() - t0 < 2.0
            st = a.state()
            assert st.faulted and "lost" in st.message
            t1 = time.monotonic()
            a.move_joints(q0, 0.5, 1.0)                          # never blocks, never raises: it fails
            a.stop()
            assert a.poll().status is MotionStatus.FAILED and time.monotonic() - t1 < 0.5
            assert _until(lambda: a.state().mode is RobotMode.RUNNING, timeout_s=10.0)
            a.move_joints(q0 + np.array([0.2, 0, 0, 0, 0, 0]), 1.0, 2.0)
            assert _wait(a).status is MotionStatus.SUCCEEDED
            # Now the controller dies for good: after the reconnect attempts, a clear error with the cause.
            e.kill_rtde()
            err = None
            t_end = time.monotonic() + 20.0
            while err is None and time.monotonic() < t_end:
                try:
                    a.state()
                except ArmError as exc:
                    err = exc
                time.sleep(0.05)
            assert err is not None, "no ArmError after the reconnect attempts"
            assert "2 reconnect attempts failed" in str(err) and HOST_LINK in str(err)
            with pytest.raises(ArmError, match="reconnect attempts failed"):
                a.state()   # and it stays that way
        finally:
            a.disconnect()


@pytest.mark.parametrize("fault, cause", [("crash", "SIGSEGV"), ("hang", "did not answer")])
def test_a_crashed_or_hung_sdk_process_is_a_lost_link_that_is_repaired(fault, cause, monkeypatch):
    """The SDK runs in a process of its own: its crash (or a call that never returns) is a lost link for the
    cell, repaired with a new process, never the end of the cell's own."""
    monkeypatch.setattr(rtde_process, "CALL_TIMEOUT_S", 1.0)
    host = {"crash": "127.0.0.36", "hang": "127.0.0.37"}[fault]
    with URControllerEmulator(host):
        a = URArm(_cfg(host))
        a.connect()
        try:
            pid = a.sdk_pid
            assert pid is not None and pid != os.getpid()
            q0 = a.state().joints
            os.kill(pid, signal.SIGSEGV if fault == "crash" else signal.SIGSTOP)
            st = a.state()   # the first read after the fault sees it (a hung call waits CALL_TIMEOUT_S)
            assert st.mode is RobotMode.DISCONNECTED and st.faulted and cause in st.message, st.message
            a.move_joints(q0, 0.5, 1.0)   # while it is repaired, a move fails at once
            assert a.poll().status is MotionStatus.FAILED
            assert _until(lambda: a.state().mode is RobotMode.RUNNING, timeout_s=10.0)
            assert a.sdk_pid not in (None, pid)
            with pytest.raises(ProcessLookupError):   # the old process is gone (a stopped one was killed)
                _wait_gone(pid)
            a.move_joints(q0 + np.array([0.1, 0, 0, 0, 0, 0]), 1.0, 2.0)
            assert _wait(a).status is MotionStatus.SUCCEEDED
        finally:
            a.disconnect()
    assert a.sdk_pid is None


def _wait_gone(pid: int, timeout_s: float = 10.0) -> None:
    """Raise ProcessLookupError once ``pid`` no longer exists (reaped), or return after ``timeout_s``."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        os.kill(pid, 0)
        time.sleep(0.05)


def test_missing_sdk_names_the_install_command(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "rtde_control", None)   # import rtde_control -> ImportError
    with pytest.raises(DeviceError, match=r"pip install -e \.\[real\]"):
        URArm(_cfg("127.0.0.29")).connect()


def test_unreachable_controller_names_the_host_and_the_fix():
    arm = URArm(_cfg("127.0.0.29"))   # nothing listens there
    t0 = time.monotonic()
    with pytest.raises(ArmError, match=r"127\.0\.0\.29.*robot\.host.*remote control"):
        arm.connect()
    assert time.monotonic() - t0 < 5.0
    with pytest.raises(ArmError, match="not connected"):
        arm.state()
    arm.move_joints(np.zeros(6), 1.0, 1.0)   # bad state never crashes a tick: the move just fails
    assert arm.poll().status is MotionStatus.FAILED


def test_e_series_not_in_remote_control_is_refused_with_the_fix():
    with URControllerEmulator("127.0.0.23", remote_control=False):
        arm = URArm(_cfg("127.0.0.23"))
        with pytest.raises(ArmError, match="(?i)remote control"):
            arm.connect()
        arm.disconnect()


def test_cb3_controller_connects_without_the_e_series_queries():
    with URControllerEmulator("127.0.0.24", robot="ur10", version=(3, 15, 7, 106331),
                              polyscope="URSoftware 3.15.7.106331 (Sep 21 2021)") as e:
        arm = URArm(_cfg("127.0.0.24"))
        arm.connect()
        try:
            info = arm.info()
            assert info["polyscope_version"].startswith("3.15.7")
            assert info["serial_number"].startswith("unavailable")   # PolyScope < 5.6 has no serial query
            assert "CB3" in info["controller"]
            assert arm.kinematics.model.key == "ur10"   # a UR10 on a 3.x controller: the CB3 UR10
            q = arm.state().joints + np.array([0, 0, 0, 0, 0, 0.3])
            arm.move_joints(q, 1.0, 2.0)
            assert _wait(arm).status is MotionStatus.SUCCEEDED
            np.testing.assert_allclose(e.report()["q"], q, atol=1e-6)
        finally:
            arm.disconnect()


class _ToolIO:
    """Stands in for URArm's tool IO: outputs as commanded, unless ``stuck`` (a miswired or unpowered tool)."""

    def __init__(self, stuck: bool = False):
        self.out, self.stuck, self.calls = {0: False, 1: False}, stuck, []

    def set_tool_output(self, n, level):
        self.calls.append((n, level))
        if not self.stuck:
            self.out[n] = level

    def tool_output(self, n):
        return self.out[n]

    def tool_input(self, n):
        return False


def test_single_output_gripper_and_outputs_that_do_not_follow():
    cfg = _cfg("127.0.0.29", io_close_output=None, io_actuation_s=0.0)
    io = _ToolIO()
    g = DigitalIOGripper(cfg, io)
    g.open()
    assert _wait(g).status is MotionStatus.SUCCEEDED and io.out[0] is True
    g.close()
    assert _wait(g).status is MotionStatus.SUCCEEDED and io.out[0] is False and io.calls[-1] == (0, False)
    assert all(n == 0 for n, _ in io.calls)   # output 1 is never touched
    stuck = DigitalIOGripper(_cfg("127.0.0.29", io_actuation_s=0.0), _ToolIO(stuck=True))
    stuck.close()
    p = _wait(stuck, timeout_s=3.0)
    assert p.status is MotionStatus.FAILED and "tool outputs" in p.message


# -- the kinematic model, proved at connect ------------------------------------------------------------------

#: Calibration deltas of the emulated arm below: enough that the nominal UR10e model misses its TCP by more
#: than the 5 mm limit (joint offsets of a few mrad on a 1.3 m arm), with the parallel-axis d offsets.
BIG_DELTAS = {"a": (0.0, 0.0004, -0.0003, 0.0001, 0.0, 0.0), "d": (0.0002, 0.0893, -0.1721, 0.0834, 0.0003, 0.0),
              "alpha": (0.0011, -0.0004, 0.0006, 0.0, 0.0008, 0.0), "theta": (0.004, -0.005, 0.006, -0.002, 0.003, 0.0)}


def test_the_wrong_model_shows_as_a_deviation_and_is_refused_naming_both():
    from cell.errors import KinematicsError
    from cell.interfaces import Backend
    from tests.fakes import ScriptedCamera

    with URControllerEmulator("127.0.0.31"):   # a UR10e
        right = URArm(_cfg("127.0.0.31"))      # robot.model = auto
        right.connect()
        try:
            chk = right.kinematics_check()
            assert right.kinematics.model.name == "UR10e" and chk.level == "ok" and chk.deviation_m < 1e-6
            assert chk.line.startswith("kinematics: model UR10e, TCP deviation 0.0 mm")
        finally:
            right.disconnect()
        wrong = URArm(_cfg("127.0.0.31", model="ur10"))
        wrong.connect()   # the arm connects, so that a dry run can show the deviation ...
        try:
            chk = wrong.kinematics_check()
            assert chk.level == "fail" and chk.deviation_m > 0.025
            assert "ur10" in chk.mismatch and "UR10e" in chk.mismatch
        finally:
            wrong.disconnect()
        # ... and a run refuses it at connect, naming both arms and the kinematics, with nothing left connected.
        arm = URArm(_cfg("127.0.0.31", model="ur10"))
        backend = Backend(camera=ScriptedCamera(), arm=arm, gripper=DigitalIOGripper(arm.cfg, arm), kind="real")
        with pytest.raises(KinematicsError, match=r"(?s)kinematics: model UR10, TCP deviation 3\d\.\d mm.*UR10e"):
            backend.connect()
        assert arm._clients is None


def test_calibration_deltas_pass_the_check_only_when_configured():
    from planning.kinematics import T_flange_tcp

    cal = {"delta_" + k: list(v) for k, v in BIG_DELTAS.items()}
    with URControllerEmulator("127.0.0.32", dh_deltas=BIG_DELTAS) as e:
        nominal = URArm(_cfg("127.0.0.32"))
        nominal.connect()
        try:
            chk = nominal.kinematics_check()
            assert chk.level == "fail" and chk.deviation_m > 0.005 and "robot.calibration" in chk.advice
        finally:
            nominal.disconnect()
        arm = URArm(_cfg("127.0.0.32", calibration=cal))
        arm.connect()
        try:
            chk = arm.kinematics_check()
            assert chk.level == "ok" and chk.calibrated and chk.deviation_m < 1e-6
            # IK onto the calibrated arm: a joint move to the IK of a pose puts the controller's TCP on it.
            T_tcp = T_flange_tcp(arm.cfg.gripper.d)
            goal = arm.state().T_base_tcp.copy()
            goal[:3, 3] += [0.05, -0.04, -0.06]
            lo, hi = np.asarray(arm.cfg.motion.joint_lower), np.asarray(arm.cfg.motion.joint_upper)
            q = arm.kinematics.ik(goal @ np.linalg.inv(T_tcp), arm.state().joints, lo, hi)
            q_nominal = kinematics.kinematics_for("ur10e").ik(goal @ np.linalg.inv(T_tcp), q, lo, hi)
            miss = np.linalg.norm((arm.kinematics.fk(q_nominal) @ T_tcp)[:3, 3] - goal[:3, 3])
            assert miss > 0.001   # the nominal model's answer would miss by millimetres
            arm.move_joints(q, 1.0, 2.0)
            assert _wait(arm).status is MotionStatus.SUCCEEDED
            np.testing.assert_allclose(ur_to_pose(e.report()["tcp_pose"])[:3, 3], goal[:3, 3], atol=1e-6)
        finally:
            arm.disconnect()


@pytest.mark.parametrize("stop, name, advice, host", [
    ("protective", "PROTECTIVE_STOP", "unlock the protective stop on the teach pendant", "127.0.0.33"),
    ("emergency", "ROBOT_EMERGENCY_STOP", "release the emergency stop button", "127.0.0.34"),
    ("safeguard", "SAFEGUARD_STOP", "close the safeguard", "127.0.0.35"),
])
def test_a_stop_latched_before_connect_is_named_and_kept_until_cleared(stop, name, advice, host):
    import socket

    from cell.errors import LatchedStopError

    def dashboard(*lines):
        with socket.create_connection((host, 29999), timeout=5.0) as s:
            s.recv(1024)
            for ln in lines:
                s.sendall(ln.encode() + b"\n")
                s.recv(1024)

    with URControllerEmulator(host, start_safety=stop, unlock_delay_s=0.2) as e:
        for _ in range(2):   # the pendant keeps the stop: refused again on the second try
            arm = URArm(_cfg(host))
            with pytest.raises(LatchedStopError, match=f"{name}.*latched.*{advice}") as err:
                arm.connect()
            assert err.value.safety == name and "did not accept the TCP offset" not in str(err.value)
            rep = e.report()
            assert rep["scripts"] == 0 and rep["tcp_offset"] == [0.0] * 6   # nothing written
        {"protective": lambda: dashboard("close safety popup", "unlock protective stop"),
         "emergency": lambda: (e.release_emergency_stop(), dashboard("power on", "brake release")),
         "safeguard": e.reset_safeguard}[stop]()
        arm = URArm(_cfg(host))
        arm.connect()   # cleared on the pendant: the cell connects
        try:
            assert not arm.state().faulted and arm.kinematics_check().ok
        finally:
            arm.disconnect()
