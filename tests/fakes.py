"""Scripted devices and planner for tree tests: each motion takes a fixed number of polls."""

from __future__ import annotations

import numpy as np

from cell.interfaces import Arm, Backend, Camera, Gripper
from cell.types import (CameraIntrinsics, ContactStage, GripperState, Grasp, MotionProgress, MotionStatus,
                        PGAStage, PGATile, RGBDFrame, RobotState, SafetyStatus)
from planning.kinematics import T_flange_tcp, fk


class ScriptedCamera(Camera):
    def __init__(self):
        self.captures = 0
        self.fail_next = False

    def capture(self, timeout_s: float = 2.0) -> RGBDFrame:
        from cell.errors import CameraError

        if self.fail_next:
            raise CameraError("sim camera: frame timeout after 2.0 s")
        self.captures += 1
        K = CameraIntrinsics(64, 48, 50.0, 50.0, 31.5, 23.5)
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = (0.7, 0.0, 1.0)
        return RGBDFrame(color=np.zeros((48, 64, 3), np.uint8), depth=np.full((48, 64), 1.0, np.float32),
                         intrinsics=K, T_base_camera=T, stamp_s=0.0, frame_id=self.captures)


class ScriptedArm(Arm):
    def __init__(self, polls_per_move: int = 3, home=None):
        self.polls_per_move = polls_per_move
        self.q = np.asarray(home if home is not None else (1.571, -1.5, 1.5, -1.571, -1.571, 0.0), float)
        self.moves: list[tuple[str, object]] = []
        self.stops = 0
        self._left = 0
        self._status = MotionProgress(MotionStatus.IDLE)
        self.safety = SafetyStatus.NORMAL

    def move_joints(self, q, speed, accel):
        self.moves.append(("joints", np.asarray(q)))
        self._left = self.polls_per_move
        self._status = MotionProgress(MotionStatus.RUNNING)

    def move_linear(self, T, speed, accel):
        self.moves.append(("linear", np.asarray(T)))
        self._left = self.polls_per_move
        self._status = MotionProgress(MotionStatus.RUNNING)

    def poll(self):
        if self._status.status is MotionStatus.RUNNING:
            self._left -= 1
            if self._left <= 0:
                self._status = MotionProgress(MotionStatus.SUCCEEDED)
        return self._status

    def stop(self):
        self.stops += 1
        self._status = MotionProgress(MotionStatus.FAILED, "stopped")

    def state(self):
        return RobotState(joints=self.q, T_base_tcp=fk(self.q) @ T_flange_tcp(0.125), safety=self.safety)


class ScriptedGripper(Gripper):
    """Closes onto an object on the attempts listed in ``holds`` (1-based), else closes empty."""

    def __init__(self, holds=(1,), drop_in_transport=False):
        self.holds = set(holds)
        self.closes = 0
        self.closed = False
        self.holding = False
        self.drop_in_transport = drop_in_transport
        self._left = 0
        self.openings: list[float | None] = []

    def open(self, width=None):
        self.openings.append(width)
        self.closed, self.holding = False, False
        self._left = 1

    def close(self, force=None):
        self.closes += 1
        self.closed = True
        self.holding = self.closes in self.holds
        self._left = 1

    def poll(self):
        if self._left > 0:
            self._left -= 1
            return MotionProgress(MotionStatus.RUNNING)
        return MotionProgress(MotionStatus.SUCCEEDED)

    def state(self):
        width = (0.05 if self.holding else 0.0) if self.closed else self.max_width
        return GripperState(width=width, object_detected=self.closed and self.holding, busy=self._left > 0)


def reachable_grasp(x: float = 0.7, y: float = 0.0, z: float = 0.05, score: float = 1.0) -> Grasp:
    b = np.array([1.0, 0.0, 0.0])
    return Grasp(contact=np.array([x - 0.02, y, z]), width=0.04, approach=np.array([0.0, 0.0, -1.0]),
                 baseline=b, score=score)


class ScriptedPlanner:
    name = "scripted"

    def __init__(self, candidates=None, empty=False):
        self.candidates = tuple(candidates if candidates is not None else
                                (reachable_grasp(z=0.05), reachable_grasp(y=0.05, z=0.04)))
        self.empty = empty
        self.calls = 0

    def find_pgas(self, frame, bin):
        self.calls += 1
        tile = PGATile(0, 0, 0, 10, 10, 0.9, 9)
        if self.empty:
            return PGAStage((tile,), (), np.zeros((0, 3), np.float32), bin_empty=True, reason="bin is empty")
        return PGAStage((tile,), (tile,), np.zeros((0, 3), np.float32))

    def detect_contacts(self, frame, bin, pgas):
        return ContactStage(self.candidates)

    def plan(self, frame, bin):  # pragma: no cover - the tree uses the stages
        raise NotImplementedError


def scripted_backend(**gripper_kw) -> Backend:
    return Backend(camera=ScriptedCamera(), arm=ScriptedArm(), gripper=ScriptedGripper(**gripper_kw),
                   oracle=None, kind="scripted")
