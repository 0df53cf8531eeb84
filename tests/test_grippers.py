"""The OnRobot RG and Robotiq 2F drivers, unmodified, against their protocol emulators on loopback addresses
(127.0.0.50-59: Modbus TCP, 127.0.0.60-69: the URCap socket). Protocol-emulator tests, not hardware tests."""

from __future__ import annotations

import socket
import time

import pytest

from cell.config import parse_config
from cell.errors import ConfigError, GripperError, InputError
from cell.real import make_gripper
from cell.types import MotionStatus
from tests.emulators.onrobot_modbus import BIT_S1_PUSHED, BIT_S1_TRIGGERED, CTRL_GRIP_OFFSET, CTRL_STOP, RGEmulator
from tests.emulators.robotiq_socket import URCapEmulator

pytestmark = pytest.mark.emulated

RG_HOST, RG_PORT = "127.0.0.50", 15020
RQ_HOST, RQ_PORT = "127.0.0.60", 63352


def cfg_for(model: str, host: str, port: int, **gripper):
    stroke = {"onrobot_rg2": 0.110, "onrobot_rg6": 0.160, "robotiq_2f85": 0.085, "robotiq_2f140": 0.140}[model]
    g = {"model": model, "host": host, "port": port, "max_width": min(stroke, 0.110), "force": 20.0,
         "timeout_s": 0.5, "motion_timeout_s": 2.0, "activation_timeout_s": 2.0, **gripper}
    return parse_config({"backend": "real", "gripper": g})


def run(gripper, timeout_s: float = 3.0):
    """Poll a started motion to its end, as the tree's GripperAction does (one poll per tick)."""
    deadline = time.monotonic() + timeout_s
    while True:
        p = gripper.poll()
        if p.status is not MotionStatus.RUNNING:
            return p
        assert time.monotonic() < deadline, "the motion never ended"
        time.sleep(0.005)


def assert_port_closed(host: str, port: int) -> None:
    with pytest.raises(OSError):
        socket.create_connection((host, port), timeout=0.5).close()


# ---- OnRobot RG2 / RG6 over Modbus TCP -------------------------------------------------------------------------


@pytest.fixture
def rg2():
    emu = RGEmulator(RG_HOST, RG_PORT, model="rg2", start_width_mm=50.0, speed_mm_s=200.0).start()
    g = make_gripper(cfg_for("onrobot_rg2", RG_HOST, RG_PORT), arm=None)
    g.connect()
    yield emu, g
    g.disconnect()
    emu.stop()
    assert not emu.running
    assert_port_closed(RG_HOST, RG_PORT)


def test_rg2_opens_to_a_width_the_fingers_reach(rg2):
    emu, g = rg2
    g.open(0.080)
    assert g.poll().status is MotionStatus.RUNNING  # non-blocking: the fingers are still on their way
    assert run(g).status is MotionStatus.SUCCEEDED
    assert emu.width_m == pytest.approx(0.080, abs=1e-4)
    st = g.state()
    assert st.width == pytest.approx(0.080, abs=1e-4)
    assert not st.busy and not st.object_detected
    assert emu.commands[-1] == (200, 800, CTRL_GRIP_OFFSET)  # 20 N and 80 mm in 1/10 units, grip with offset


def test_rg2_closes_on_an_object_and_detects_it(rg2):
    emu, g = rg2
    g.open()
    run(g)
    emu.hold_object(0.0323)
    g.close(force=15.0)
    assert run(g).status is MotionStatus.SUCCEEDED
    st = g.state()
    assert st.object_detected
    assert st.width == pytest.approx(0.0323, abs=1e-4)
    assert st.force == pytest.approx(15.0)
    assert emu.commands[-1] == (150, 0, CTRL_GRIP_OFFSET)


def test_rg2_closes_on_nothing(rg2):
    emu, g = rg2
    g.close()
    assert run(g).status is MotionStatus.SUCCEEDED
    st = g.state()
    assert not st.object_detected and st.width == pytest.approx(0.0, abs=1e-4) and st.force == 0.0


def test_rg2_command_while_busy_stops_first(rg2):
    emu, g = rg2
    g.open()  # 50 -> 110 mm
    g.close()  # sent while the fingers move: the RG would ignore a grip now, so the driver stops first
    assert run(g).status is MotionStatus.SUCCEEDED
    assert emu.width_m == pytest.approx(0.0, abs=1e-4)
    assert [c[2] for c in emu.commands] == [CTRL_GRIP_OFFSET, CTRL_STOP, CTRL_GRIP_OFFSET]
    assert not emu.ignored


def test_rg_stale_status_after_a_command_is_not_taken_for_the_end():
    # The device acts 50 ms after a command; until then it still reports the last grip (not busy, grip detected).
    with RGEmulator(RG_HOST, RG_PORT + 4, start_width_mm=100.0, latency_s=0.05) as emu:
        g = make_gripper(cfg_for("onrobot_rg2", RG_HOST, RG_PORT + 4), arm=None)
        g.connect()
        emu.hold_object(0.040)
        g.close()
        run(g)
        assert g.state().object_detected
        g.open(0.090)
        assert run(g).status is MotionStatus.SUCCEEDED
        assert emu.width_m == pytest.approx(0.090, abs=1e-4)
        assert not g.state().object_detected
        g.disconnect()


@pytest.mark.parametrize("model, stroke_mm, max_force_n", [("rg2", 110, 40), ("rg6", 160, 120)])
def test_rg_widths_and_forces_are_clipped_to_the_model(model, stroke_mm, max_force_n):
    with RGEmulator(RG_HOST, RG_PORT + 1, model=model, speed_mm_s=2000.0) as emu:
        g = make_gripper(cfg_for(f"onrobot_{model}", RG_HOST, RG_PORT + 1, force=max_force_n), arm=None)
        g.connect()
        g.open(0.5)
        run(g)
        assert emu.commands[-1][:2] == (max_force_n * 10, stroke_mm * 10)
        assert g.state().width == pytest.approx(stroke_mm / 1000.0, abs=1e-4)
        g.close(force=500.0)
        run(g)
        assert emu.commands[-1][:2] == (max_force_n * 10, 0)
        g.open(-0.2)
        run(g)
        assert emu.commands[-1][1] == 0
        g.disconnect()


def test_rg_nan_width_fails_without_moving(rg2):
    emu, g = rg2
    n = len(emu.commands)
    g.open(float("nan"))
    p = g.poll()
    assert p.status is MotionStatus.FAILED and "finite width" in p.message
    assert len(emu.commands) == n and emu.width_m == pytest.approx(0.050)


def test_rg_safety_fault_during_a_motion_fails_it_clearly(rg2):
    emu, g = rg2
    g.open()
    emu.safety_fault()
    p = run(g)
    assert p.status is MotionStatus.FAILED
    assert "safety circuit 1 triggered" in p.message and f"{RG_HOST}:{RG_PORT}" in p.message
    assert "power-cycle" in p.message
    g.close()  # a new command on a faulted RG fails at once, without sending anything
    n = len(emu.commands)
    assert g.poll().status is MotionStatus.FAILED and len(emu.commands) == n


def test_rg_fault_in_the_tree_is_a_fault_outcome_not_a_crash(rg2):
    import py_trees
    from py_trees.common import Status

    from behaviours.act import GripperAction
    from behaviours.common import NAMESPACE
    from cell.types import OutcomeKind

    emu, g = rg2
    py_trees.blackboard.Blackboard.clear()
    setter = py_trees.blackboard.Client(name="test", namespace=NAMESPACE)
    setter.register_key("failure", access=py_trees.common.Access.WRITE)
    setter.failure = None
    close = GripperAction("Close", g, close=True)
    close.tick_once()
    assert close.status is Status.RUNNING
    emu.safety_fault()
    deadline = time.monotonic() + 2.0
    while close.status is Status.RUNNING and time.monotonic() < deadline:
        close.tick_once()
    assert close.status is Status.FAILURE
    assert setter.failure.kind is OutcomeKind.FAULT and "safety circuit 1 triggered" in setter.failure.reason


def test_rg_safety_fault_at_connect_raises():
    with RGEmulator(RG_HOST, RG_PORT + 2) as emu:
        emu.safety_fault(BIT_S1_PUSHED | BIT_S1_TRIGGERED)
        g = make_gripper(cfg_for("onrobot_rg2", RG_HOST, RG_PORT + 2), arm=None)
        with pytest.raises(GripperError, match=r"safety fault: safety circuit 1 triggered, switch 1 pushed"):
            g.connect()


def test_rg_no_server_names_host_and_port():
    g = make_gripper(cfg_for("onrobot_rg6", "127.0.0.51", 15029), arm=None)
    with pytest.raises(GripperError) as err:
        g.connect()
    msg = str(err.value)
    assert "127.0.0.51:15029" in msg and "no Modbus TCP connection" in msg and "gripper.host" in msg


def test_rg_wrong_unit_id_is_refused_with_the_fix():
    with RGEmulator(RG_HOST, RG_PORT + 3, unit=65):
        g = make_gripper(cfg_for("onrobot_rg2", RG_HOST, RG_PORT + 3, modbus_unit=66), arm=None)
        with pytest.raises(GripperError, match=r"unit id is 66 \(gripper.modbus_unit\)"):
            g.connect()


def test_rg_config_wider_than_the_stroke_is_a_config_error():
    cfg = parse_config({"gripper": {"model": "onrobot_rg2", "max_width": 0.12}})
    with pytest.raises(ConfigError, match="gripper.max_width"):
        make_gripper(cfg, arm=None)


# ---- Robotiq 2F-85 / 2F-140 through the URCap socket ----------------------------------------------------------


@pytest.fixture
def f85():
    emu = URCapEmulator(RQ_HOST, RQ_PORT, stroke_m=0.085).start()
    g = make_gripper(cfg_for("robotiq_2f85", RQ_HOST, RQ_PORT), arm=None)
    g.connect()
    yield emu, g
    g.disconnect()
    emu.stop()
    assert not emu.running
    assert_port_closed(RQ_HOST, RQ_PORT)


def test_robotiq_activates_on_connect_once(f85):
    emu, g = f85
    assert emu.v["STA"] == 3 and emu.activations == 1
    assert emu.log.index("SET ACT 0") < emu.log.index("SET ACT 1")  # reset, then activate
    again = make_gripper(cfg_for("robotiq_2f85", RQ_HOST, RQ_PORT), arm=None)
    again.connect()  # already active, no fault: no second activation (it would move the fingers)
    assert emu.activations == 1
    again.disconnect()


def test_robotiq_opens_to_a_width(f85):
    emu, g = f85
    g.open(0.050)
    assert run(g).status is MotionStatus.SUCCEEDED
    expected = 0.085 * (1 - round(255 * (1 - 0.050 / 0.085)) / 255)  # one position count is 0.33 mm
    assert emu.width_m == pytest.approx(expected, abs=1e-6)
    st = g.state()
    assert st.width == pytest.approx(0.050, abs=0.085 / 255) and not st.object_detected and not st.busy
    assert "SET FOR 0" in emu.log  # 20 N is the 2F-85's lowest force
    assert "SET SPE 255" in emu.log and "SET GTO 1" in emu.log


def test_robotiq_closes_on_an_object_and_detects_it(f85):
    emu, g = f85
    g.open()
    run(g)
    emu.hold_object(0.030)
    g.close(force=127.5)
    assert run(g).status is MotionStatus.SUCCEEDED
    st = g.state()
    assert st.object_detected and st.force == pytest.approx(127.5)
    assert st.width == pytest.approx(0.030, abs=0.085 / 255)
    assert emu.v["OBJ"] == 2 and "SET FOR 128" in emu.log and "SET POS 255" in emu.log


def test_robotiq_closes_on_nothing(f85):
    emu, g = f85
    g.close()
    assert run(g).status is MotionStatus.SUCCEEDED
    st = g.state()
    assert not st.object_detected and st.width == pytest.approx(0.0) and emu.v["OBJ"] == 3


def test_robotiq_nan_width_fails_without_moving(f85):
    emu, g = f85
    n = len(emu.log)
    g.open(float("nan"))
    p = g.poll()
    assert p.status is MotionStatus.FAILED and "finite width" in p.message
    assert len(emu.log) == n
    with pytest.raises(InputError):
        g.width_to_pos(float("inf"))


def test_robotiq_stale_object_status_is_not_taken_for_the_end():
    # The fingers start 50 ms after a request; until then OBJ still says "stopped on an object" (2).
    with URCapEmulator("127.0.0.64", RQ_PORT, latency_s=0.05) as emu:
        g = make_gripper(cfg_for("robotiq_2f85", "127.0.0.64", RQ_PORT), arm=None)
        g.connect()
        emu.hold_object(0.030)
        g.close()
        run(g)
        assert g.state().object_detected
        g.open(0.080)
        assert run(g).status is MotionStatus.SUCCEEDED
        assert emu.width_m == pytest.approx(0.080, abs=0.085 / 255)
        assert not g.state().object_detected
        g.disconnect()


def test_robotiq_fault_during_a_motion_fails_it_clearly(f85):
    emu, g = f85
    g.close()
    emu.fault(0x0E)
    p = run(g)
    assert p.status is MotionStatus.FAILED
    assert "fault 0x0E" in p.message and "overcurrent" in p.message and f"{RQ_HOST}:{RQ_PORT}" in p.message


def test_robotiq_sticky_fault_fails_activation():
    with URCapEmulator("127.0.0.61", RQ_PORT) as emu:
        emu.fault(0x0D, sticky=True)
        g = make_gripper(cfg_for("robotiq_2f85", "127.0.0.61", RQ_PORT), arm=None)
        with pytest.raises(GripperError, match=r"fault 0x0D: activation fault.*during activation"):
            g.connect()


def test_robotiq_no_server_names_host_and_port():
    g = make_gripper(cfg_for("robotiq_2f140", "127.0.0.62", RQ_PORT), arm=None)
    with pytest.raises(GripperError) as err:
        g.connect()
    msg = str(err.value)
    assert f"127.0.0.62:{RQ_PORT}" in msg and "cannot connect" in msg and "URCap" in msg


def test_robotiq_replies_with_a_line_end_work_too():
    with URCapEmulator("127.0.0.65", RQ_PORT, reply_end="\n") as emu:
        g = make_gripper(cfg_for("robotiq_2f85", "127.0.0.65", RQ_PORT), arm=None)
        g.connect()
        g.open(0.040)
        assert run(g).status is MotionStatus.SUCCEEDED
        assert emu.width_m == pytest.approx(0.040, abs=0.085 / 255)
        g.disconnect()


def test_robotiq_2f140_maps_positions_to_its_stroke():
    with URCapEmulator("127.0.0.63", RQ_PORT, stroke_m=0.140) as emu:
        g = make_gripper(cfg_for("robotiq_2f140", "127.0.0.63", RQ_PORT), arm=None)
        assert (g.width_to_pos(0.140), g.width_to_pos(0.0), g.width_to_pos(0.070)) == (0, 255, 128)
        assert g.width_to_pos(0.5) == 0 and g.width_to_pos(-1.0) == 255
        g.connect()
        g.open()  # default: gripper.max_width (110 mm here), not the full 140 mm stroke
        run(g)
        assert emu.width_m == pytest.approx(0.110, abs=0.140 / 255)
        assert g.state().width == pytest.approx(0.110, abs=0.140 / 255)
        g.disconnect()


def test_robotiq_config_wider_than_the_stroke_is_a_config_error():
    cfg = parse_config({"gripper": {"model": "robotiq_2f85", "max_width": 0.110}})
    with pytest.raises(ConfigError, match=r"gripper.max_width 0.110 m is wider than the Robotiq 2F-85"):
        make_gripper(cfg, arm=None)
