"""The workspace checks every move passes before it reaches an arm (cell/safety.py)."""

from __future__ import annotations

import numpy as np
import pytest

from cell.config import CellConfig
from cell.interfaces import Arm
from cell.safety import SafeArm, SafetyViolation, Workspace
from cell.types import MotionProgress, MotionStatus, RobotState
from planning import kinematics

HOME = np.array((1.571, -1.5, 1.5, -1.571, -1.571, 0.0))


class RecordingArm(Arm):
    """An arm that remembers what reached it."""

    name = "recording arm"

    def __init__(self, q=HOME, d=0.125):
        self.q, self.d = np.asarray(q, float), d
        self.sent: list[tuple[str, np.ndarray]] = []

    def move_joints(self, q, speed, accel):
        self.sent.append(("joints", np.asarray(q)))

    def move_linear(self, T, speed, accel):
        self.sent.append(("linear", np.asarray(T)))

    def poll(self):
        return MotionProgress(MotionStatus.SUCCEEDED)

    def stop(self):
        pass

    def state(self):
        return RobotState(self.q, kinematics.fk(self.q) @ kinematics.T_flange_tcp(self.d))


@pytest.fixture
def ws():
    return Workspace.from_config(CellConfig())


def test_home_and_bin_poses_are_inside(ws):
    ws.check_joints(HOME)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # pointing down
    T[:3, 3] = (0.7, 0.0, 0.03)
    ws.check_tcp(T)


def test_target_below_the_floor_is_refused_and_never_sent(ws):
    arm = SafeArm(RecordingArm(), ws)
    T = arm.state().T_base_tcp.copy()
    T[2, 3] = ws.floor_z + 0.001  # 1 mm above the floor: under the 5 mm minimum
    arm.move_linear(T, 0.1, 1.0)
    p = arm.poll()
    assert p.status is MotionStatus.FAILED and "minimum height" in p.message
    assert arm.inner.sent == []


def test_path_leaving_the_box_is_refused_even_when_both_ends_are_inside(ws):
    # Both ends inside the box; the straight line between them passes a corner outside a narrowed box.
    narrow = Workspace(lower=np.array([-0.4, -1.2, -0.05]), upper=np.array([1.3, 0.6, 1.45]), floor_z=0.0,
                       min_tcp_height=0.005, joint_lower=ws.joint_lower, joint_upper=ws.joint_upper,
                       tcp_offset=ws.tcp_offset)
    T0, T1 = np.eye(4), np.eye(4)
    T0[:3, 3] = (0.2, -1.1, 0.5)
    T1[:3, 3] = (1.2, 0.5, 0.5)
    narrow.check_tcp(T0)
    narrow.check_tcp(T1)
    narrow.check_linear_move(T0, T1)  # a straight line between inside points of a box stays inside
    # A joint move, though, sweeps an arc: a big base rotation at full reach leaves a box cut at y = 0.6.
    q0 = np.array([0.0, -0.3, 0.3, -1.571, -1.571, 0.0])
    q1 = q0.copy()
    q1[0] = np.pi
    with pytest.raises(SafetyViolation, match="path|target"):
        narrow.check_joint_move(q0, q1)


def test_joint_limit_names_the_joint_and_the_fix(ws):
    q = HOME.copy()
    q[2] = 3.5
    with pytest.raises(SafetyViolation, match=r"joint 3 .*motion.joint_lower"):
        ws.check_joint_move(HOME, q)


def test_nan_target_is_refused(ws):
    arm = SafeArm(RecordingArm(), ws)
    arm.move_joints(np.array([np.nan] * 6), 1.0, 1.0)
    assert arm.poll().status is MotionStatus.FAILED
    assert arm.inner.sent == []
    T = np.full((4, 4), np.nan)
    arm.move_linear(T, 1.0, 1.0)
    assert arm.poll().status is MotionStatus.FAILED and arm.inner.sent == []


def test_allowed_move_passes_through(ws):
    arm = SafeArm(RecordingArm(), ws)
    T = arm.state().T_base_tcp.copy()
    T[2, 3] -= 0.05
    arm.move_linear(T, 0.1, 1.0)
    assert arm.poll().status is MotionStatus.SUCCEEDED
    assert len(arm.inner.sent) == 1


def test_bad_workspace_config_names_the_field():
    from cell.config import parse_config
    from cell.errors import ConfigError

    with pytest.raises(ConfigError, match="workspace_lower"):
        parse_config({"safety": {"workspace_lower": [2.0, -1.0, 0.0]}})


def test_a_straight_line_the_arm_cannot_follow_is_refused(ws):
    """Both ends inside the box, but the line runs over the base where the UR10 has no solution: refused with
    the reason, nothing sent."""
    arm = SafeArm(RecordingArm(), ws)
    T = arm.state().T_base_tcp.copy()
    T[:3, 3] = (0.0, 0.0, 1.0)
    arm.move_linear(T, 0.1, 1.0)
    p = arm.poll()
    assert p.status is MotionStatus.FAILED and ("no joint solution" in p.message or "swing" in p.message)
    assert arm.inner.sent == []
