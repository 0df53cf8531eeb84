"""Motion safety: every move is checked against the configured workspace before any arm (sim or real) sees it.

A move is refused, with the reason, when its target or the path to it leaves

- the workspace box (base frame) for the TCP and the wrist/elbow frames,
- the minimum TCP height above the bin floor, or a link frame below the floor plane,
- the joint limits.

Joint moves are checked along the joint-space straight line (how ``movej`` interpolates), linear moves along the
TCP's straight line and slerped orientation (how ``movel`` interpolates), both sampled every ``step`` metres of TCP
travel or ``step_rad`` of joint travel. :class:`SafeArm` wraps any :class:`cell.interfaces.Arm` with these checks,
so a refused move never reaches the device: its ``poll()`` reports FAILED with the reason.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from cell.errors import CellError
from cell.interfaces import Arm
from cell.types import MotionProgress, MotionStatus, RobotState, check_transform
from planning import kinematics
from planning.kinematics import NOMINAL_UR10, Kinematics


#: Largest joint change allowed between two samples of a straight line (rad): more means a singularity.
MAX_JOINT_STEP = 0.5


class SafetyViolation(CellError):
    """A commanded motion would leave the configured workspace, joint limits or minimum height."""


@dataclass(frozen=True, eq=False)
class Workspace:
    """Where the arm may go. All in the base frame, metres and radians."""

    lower: np.ndarray          # (3,) box corner for TCP and link frames
    upper: np.ndarray          # (3,)
    floor_z: float             # bin floor height
    min_tcp_height: float      # TCP at least this far above floor_z
    joint_lower: np.ndarray    # (6,)
    joint_upper: np.ndarray    # (6,)
    tcp_offset: float          # flange to TCP along tool z (the gripper's d)
    step: float = 0.01         # path sampling, m of TCP travel
    step_rad: float = 0.02     # path sampling, rad of the largest joint's travel
    kin: Kinematics = NOMINAL_UR10   # the arm's kinematic model (SafeArm takes the connected arm's)

    @classmethod
    def from_config(cls, cfg) -> "Workspace":
        s = cfg.safety
        return cls(lower=np.asarray(s.workspace_lower, float), upper=np.asarray(s.workspace_upper, float),
                   floor_z=float(cfg.bin.center[2]), min_tcp_height=float(s.min_tcp_height_above_floor),
                   joint_lower=np.asarray(cfg.motion.joint_lower, float),
                   joint_upper=np.asarray(cfg.motion.joint_upper, float), tcp_offset=float(cfg.gripper.d),
                   kin=cfg.robot.kinematics())

    # -- single configurations -------------------------------------------------------------------------------
    def tcp_of(self, q: np.ndarray) -> np.ndarray:
        return self.kin.fk(q) @ kinematics.T_flange_tcp(self.tcp_offset)

    def check_joints(self, q: np.ndarray, where: str = "target") -> None:
        q = np.asarray(q, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise SafetyViolation(f"{where}: joints must be 6 finite angles (rad), got {q!r}")
        bad = np.flatnonzero((q < self.joint_lower - 1e-9) | (q > self.joint_upper + 1e-9))
        if bad.size:
            j = int(bad[0])
            raise SafetyViolation(
                f"{where}: joint {j + 1} at {q[j]:.3f} rad is outside its limits "
                f"[{self.joint_lower[j]:.3f}, {self.joint_upper[j]:.3f}] (motion.joint_lower/joint_upper)")
        frames = self.kin.fk_all(q)
        # Elbow, wrists and flange (frames 3..6) stay in the box and above the floor plane.
        for i in range(3, 7):
            self._check_point(frames[i][:3, 3], f"{where}: link frame {i}", min_z=self.floor_z)
        self.check_tcp(frames[-1] @ kinematics.T_flange_tcp(self.tcp_offset), where)

    def check_tcp(self, T_base_tcp: np.ndarray, where: str = "target") -> None:
        try:
            T = check_transform(T_base_tcp, f"{where} TCP pose")
        except CellError as err:
            raise SafetyViolation(str(err)) from None
        self._check_point(T[:3, 3], f"{where}: TCP", min_z=self.floor_z + self.min_tcp_height)

    def _check_point(self, p: np.ndarray, what: str, min_z: float) -> None:
        out = np.flatnonzero((p < self.lower - 1e-9) | (p > self.upper + 1e-9))
        if out.size:
            a = int(out[0])
            raise SafetyViolation(
                f"{what} at {np.round(p, 3).tolist()} m leaves the workspace box along {'xyz'[a]} "
                f"[{self.lower[a]:.3f}, {self.upper[a]:.3f}] m (safety.workspace_lower/workspace_upper)")
        if p[2] < min_z - 1e-9:
            raise SafetyViolation(
                f"{what} at z = {p[2]:.3f} m is below the minimum height {min_z:.3f} m "
                f"(bin floor {self.floor_z:.3f} m + safety.min_tcp_height_above_floor for the TCP)")

    # -- paths ---------------------------------------------------------------------------------------------------
    def check_joint_move(self, q_from: np.ndarray, q_to: np.ndarray) -> None:
        """The joint-space straight line from ``q_from`` to ``q_to``, target first (the clearest reason)."""
        self.check_joints(q_to, "joint move target")
        q0, q1 = np.asarray(q_from, float), np.asarray(q_to, float)
        span = float(np.max(np.abs(q1 - q0))) if q0.shape == (6,) else 0.0
        n = max(2, int(math.ceil(span / self.step_rad)) + 1)
        for u in np.linspace(0.0, 1.0, n)[1:-1]:
            self.check_joints(q0 + u * (q1 - q0), f"joint move path at {u:.0%}")

    def check_linear_move(self, T_from: np.ndarray, T_to: np.ndarray, q_from: np.ndarray | None = None) -> None:
        """The TCP's straight line (and slerped orientation) from ``T_from`` to ``T_to``. With ``q_from`` (the
        arm's joints now) the arm itself is followed along the line too: inverse kinematics nearest the previous
        sample, each configuration's joints and elbow/wrist frames checked, and a jump of the configuration
        (a singularity or branch change on the way) refused."""
        self.check_tcp(T_to, "linear move target")
        T0 = check_transform(T_from, "linear move start TCP pose")
        T1 = np.asarray(T_to, float)
        dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        n = max(2, int(math.ceil(dist / self.step)) + 1)
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])))
        q_prev = None if q_from is None else np.asarray(q_from, float)
        T_tcp_flange = np.linalg.inv(kinematics.T_flange_tcp(self.tcp_offset))
        for u in np.linspace(0.0, 1.0, n)[1:]:
            T = np.eye(4)
            T[:3, :3] = slerp([u]).as_matrix()[0]
            T[:3, 3] = T0[:3, 3] + u * (T1[:3, 3] - T0[:3, 3])
            where = "linear move target" if u == 1.0 else f"linear move path at {u:.0%}"
            if u < 1.0:
                self.check_tcp(T, where)
            if q_prev is None:
                continue
            q = self.kin.ik(T @ T_tcp_flange, q_prev, self.joint_lower, self.joint_upper)
            if q is None:
                raise SafetyViolation(f"{where}: no joint solution within the limits for this TCP pose")
            if float(np.max(np.abs(q - q_prev))) > MAX_JOINT_STEP:
                raise SafetyViolation(
                    f"{where}: the arm would swing {float(np.max(np.abs(q - q_prev))):.2f} rad between two path "
                    "samples 1 cm apart (a singularity or a change of configuration on the line)")
            self.check_joints(q, where)
            q_prev = q


class SafeArm(Arm):
    """Any arm behind the workspace checks. A refused move is not sent; ``poll()`` then reports FAILED with the
    reason until the next move. Everything else passes through to the wrapped arm."""

    def __init__(self, arm: Arm, workspace: Workspace):
        self.inner, self.workspace = arm, workspace
        self.name = getattr(arm, "name", "arm")
        self._refused: MotionProgress | None = None
        self.refusals: list[str] = []

    def __getattr__(self, item):  # backend-specific extras (e.g. the emulator's fault hooks)
        return getattr(self.inner, item)

    def connect(self) -> None:
        self.inner.connect()
        # A real arm knows its model only once its controller has said what it is.
        kin = getattr(self.inner, "kinematics", None)
        if isinstance(kin, Kinematics) and kin is not self.workspace.kin:
            self.workspace = replace(self.workspace, kin=kin)

    @property
    def kinematics(self) -> Kinematics:
        return getattr(self.inner, "kinematics", self.workspace.kin)

    def kinematics_check(self):
        return self.inner.kinematics_check()

    def disconnect(self) -> None:
        self.inner.disconnect()

    def _refuse(self, err: SafetyViolation) -> None:
        msg = f"refused by the safety check: {err}"
        self.refusals.append(msg)
        self._refused = MotionProgress(MotionStatus.FAILED, msg)
        import structlog

        structlog.get_logger("binpick").warning("motion_refused", reason=str(err))

    def move_joints(self, q: np.ndarray, speed: float, accel: float) -> None:
        try:
            self.workspace.check_joint_move(self.inner.state().joints, q)
        except SafetyViolation as err:
            return self._refuse(err)
        except CellError as err:  # the arm's state is unreadable: nothing is safe to start
            return self._refuse(SafetyViolation(f"arm state unreadable before the move: {err}"))
        self._refused = None
        self.inner.move_joints(q, speed, accel)

    def move_linear(self, T_base_tcp: np.ndarray, speed: float, accel: float) -> None:
        try:
            st = self.inner.state()
            self.workspace.check_linear_move(st.T_base_tcp, T_base_tcp, q_from=st.joints)
        except SafetyViolation as err:
            return self._refuse(err)
        except CellError as err:
            return self._refuse(SafetyViolation(f"arm state unreadable before the move: {err}"))
        self._refused = None
        self.inner.move_linear(T_base_tcp, speed, accel)

    def poll(self) -> MotionProgress:
        if self._refused is not None:
            return self._refused
        return self.inner.poll()

    def stop(self) -> None:
        self.inner.stop()

    def state(self) -> RobotState:
        return self.inner.state()

    def recover(self) -> None:
        self.inner.recover()

    def info(self) -> dict[str, str]:
        return self.inner.info()

    def reconnecting(self) -> bool:
        return self.inner.reconnecting()
