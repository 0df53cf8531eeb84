"""Pick waypoints and their joint solutions: pregrasp -> (straight approach) -> grasp -> (straight lift) -> lift.

The TCP is the pad centre (``T_flange_tcp(gripper.d)``); at the grasp it sits at the grasp centre with tool
z = approach ``a`` and tool x = baseline ``b`` (the closing axis), i.e. ``T_base_tcp = grasp.T_base_grasp``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from cell.config import GripperConfig, MotionConfig
from cell.errors import InputError, UnreachableError
from cell.types import BinGeometry, Grasp
from planning import kinematics as kin

__all__ = ["PickPlan", "plan_pick", "linear_path", "PATH_STEP", "MAX_JOINT_STEP"]

#: Spacing of the IK-checked points along the straight approach and lift segments, m.
PATH_STEP = 0.02
#: Largest change of any joint between neighbouring checked points, rad (more = singularity/branch flip).
MAX_JOINT_STEP = 0.5

_RZ_PI = np.diag([-1.0, -1.0, 1.0, 1.0])  # rotation by pi about the tool z axis
#: Spacing of the points along each link's axis that are kept clear of the bin's walls, m.
LINK_SAMPLE_STEP = 0.02


def link_points(frames: list[np.ndarray], radii) -> tuple[np.ndarray, np.ndarray]:
    """Points along the arm's links at the joints of ``frames`` (``fk_all``), each with the radius of the ball
    about it that its link fills: link i as the DH model draws it (the sim twin's shape), a cylinder from frame
    i-1 along its z axis, then to frame i. On a real UR the upper arm and forearm sit off that line; the wrist
    links lie on it. The joints' housings round the links' ends; at the flange the balls stop a radius short and
    a ring of points (radius 0) marks the wrist's edge, so that they do not reach into the gripper below it."""
    pts, rs = [], []
    for i in range(6):
        A, z, C = frames[i][:3, 3], frames[i][:3, 2], frames[i + 1][:3, 3]
        B = A + z * float((C - A) @ z)
        r = float(radii[i])
        segments = [(P, Q) for P, Q in ((A, B), (B, C)) if np.linalg.norm(Q - P) > 1e-9] or [(A, C)]
        for k, (P, Q) in enumerate(segments):
            length = float(np.linalg.norm(Q - P))
            if i == 5 and k == len(segments) - 1 and length > r:   # the wrist's end face at the flange
                Q = Q - (Q - P) * (r / length)
                length -= r
            n = max(1, math.ceil(length / LINK_SAMPLE_STEP))
            pts.append(P + np.linspace(0.0, 1.0, n + 1)[:, None] * (Q - P))
            rs.append(np.full(n + 1, r))
    x, y = frames[6][:3, 0], frames[6][:3, 1]
    ang = np.linspace(0.0, 2 * np.pi, 12, endpoint=False)[:, None]
    pts.append(frames[6][:3, 3] + float(radii[5]) * (np.cos(ang) * x + np.sin(ang) * y))
    rs.append(np.zeros(len(ang)))
    return np.concatenate(pts), np.concatenate(rs)


def links_clear_of(boxes: np.ndarray, frames: list[np.ndarray], radii, clearance: float) -> bool:
    """Whether every link keeps more than ``clearance`` (m) from each of ``boxes`` ((k, 2, 3): axis-aligned
    boxes' lower and upper corners, e.g. ``BinGeometry.wall_boxes()``) at the joints of ``frames``."""
    p, r = link_points(frames, radii)
    q = p[:, None, :]
    gap = np.linalg.norm(q - np.clip(q, boxes[None, :, 0], boxes[None, :, 1]), axis=2)
    return bool(np.all(gap > (r + clearance)[:, None]))


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class PickPlan:
    """Waypoints of one pick (TCP poses in the base frame) and the joint solutions that reach them.

    ``grasp`` is the grasp as selected. Fingers close along ``b``, so ``(p, w, a, b)`` and its mirror
    ``(p + w b, w, a, -b)`` are the same physical grasp; ``flipped`` is True when the mirror was used, and then
    ``T_base_grasp = grasp.T_base_grasp @ Rz(pi)`` (tool x = -b). ``q_grasp`` is reached from ``q_pregrasp``
    by a straight TCP line and ``q_lift`` from ``q_grasp`` likewise (both checked). All arrays are read-only.
    """

    grasp: Grasp
    T_base_pregrasp: np.ndarray
    T_base_grasp: np.ndarray
    T_base_lift: np.ndarray
    q_pregrasp: np.ndarray
    q_grasp: np.ndarray
    q_lift: np.ndarray
    flipped: bool = False

    def __post_init__(self) -> None:
        for name in ("T_base_pregrasp", "T_base_grasp", "T_base_lift"):
            T = np.asarray(getattr(self, name), dtype=float)
            if T.shape != (4, 4):
                raise InputError(f"PickPlan.{name} must be 4x4, got {T.shape}")
            object.__setattr__(self, name, _ro(T))
        for name in ("q_pregrasp", "q_grasp", "q_lift"):
            q = np.asarray(getattr(self, name), dtype=float)
            if q.shape != (6,):
                raise InputError(f"PickPlan.{name} must have 6 joints, got {q.shape}")
            object.__setattr__(self, name, _ro(q))


def linear_path(T_from: np.ndarray, T_to: np.ndarray, step: float,
                angle_step: float | None = None) -> list[np.ndarray]:
    """Poses along the straight line ``T_from -> T_to``: positions interpolated linearly, rotations by slerp
    (geodesic), ``n + 1`` poses including both ends with ``n = ceil(distance / step)`` (at least 1), raised to
    ``ceil(angle / angle_step)`` when ``angle_step`` is given. The ends are returned exactly as passed."""
    T0 = np.asarray(T_from, dtype=float)
    T1 = np.asarray(T_to, dtype=float)
    if T0.shape != (4, 4) or T1.shape != (4, 4) or not (np.all(np.isfinite(T0)) and np.all(np.isfinite(T1))):
        raise InputError("linear_path needs two finite 4x4 transforms")
    if not (step > 0 and math.isfinite(step)):
        raise InputError(f"linear_path step must be a positive length, got {step}")
    p0, p1 = T0[:3, 3], T1[:3, 3]
    rots = Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]]))
    n = max(1, math.ceil(float(np.linalg.norm(p1 - p0)) / step - 1e-9))
    if angle_step is not None:
        if not angle_step > 0:
            raise InputError(f"linear_path angle_step must be positive, got {angle_step}")
        angle = float((rots[0].inv() * rots[1]).magnitude())
        n = max(n, math.ceil(angle / angle_step - 1e-9))
    s = np.linspace(0.0, 1.0, n + 1)
    R = Slerp([0.0, 1.0], rots)(s).as_matrix()
    out = []
    for i, si in enumerate(s):
        if i == 0:
            out.append(T0.copy())
        elif i == n:
            out.append(T1.copy())
        else:
            T = np.eye(4)
            T[:3, :3] = R[i]
            T[:3, 3] = (1.0 - si) * p0 + si * p1
            out.append(T)
    return out


@dataclass(frozen=True)
class _Solver:
    lower: np.ndarray
    upper: np.ndarray
    T_tcp_flange: np.ndarray
    min_link_z: float
    max_joint_step: float
    kin: kin.Kinematics = kin.NOMINAL_UR10
    walls: np.ndarray | None = None       # BinGeometry.wall_boxes(): what the links keep clear of
    clearance: float = 0.0

    def accept(self, q: np.ndarray) -> bool:
        # The elbow, wrist 1 and wrist 2 (origins of DH frames 2-4) must stay above min_link_z: this rules out
        # the "reach under the table" branches that the closest-solution rule would otherwise pick.
        frames = self.kin.fk_all(q)
        if not all(frames[i][2, 3] >= self.min_link_z for i in (2, 3, 4)):
            return False
        # A wrist that reaches over a wall into the bin for a tilted grasp beside it would hit the wall.
        return self.walls is None or links_clear_of(self.walls, frames, self.kin.model.link_radii_m, self.clearance)

    def solve(self, T_base_tcp: np.ndarray, seed: np.ndarray) -> np.ndarray | None:
        return self.kin.ik(T_base_tcp @ self.T_tcp_flange, seed, self.lower, self.upper, accept=self.accept)

    def branches(self, T_base_tcp: np.ndarray, seed: np.ndarray) -> np.ndarray:
        return self.kin.ik_solutions(T_base_tcp @ self.T_tcp_flange, seed, self.lower, self.upper,
                                     accept=self.accept)

    def unreachable(self, what: str, T: np.ndarray) -> UnreachableError:
        p = np.round(T[:3, 3], 4).tolist()
        return UnreachableError(
            f"{what} at TCP position {p} has no {self.kin.model.name} IK solution within the joint limits with "
            f"the elbow and wrist above z = {self.min_link_z:.3f} m"
            + (f" and the links {1000 * self.clearance:.0f} mm clear of the bin's walls" if self.walls is not None
               else "")
            + "; the grasp is out of the arm's reach from here")

    def walk(self, path: list[np.ndarray], q0: np.ndarray, name: str) -> np.ndarray:
        q_prev = q0
        for i, T in enumerate(path[1:], start=1):
            q = self.solve(T, q_prev)
            if q is None:
                raise self.unreachable(f"{name} segment, point {i}/{len(path) - 1}", T)
            jump = np.abs(q - q_prev)
            j = int(np.argmax(jump))
            if jump[j] > self.max_joint_step:
                raise UnreachableError(
                    f"{name} segment, point {i}/{len(path) - 1} at TCP position {np.round(T[:3, 3], 4).tolist()}: "
                    f"joint {j + 1} jumps {jump[j]:.2f} rad (> {self.max_joint_step} rad) between neighbouring "
                    "points; the straight line passes a singularity or a joint limit")
            q_prev = q
        return q_prev


def _plan_one(T_grasp: np.ndarray, seed: np.ndarray, motion: MotionConfig, bin: BinGeometry,
              solver: _Solver, step: float) -> tuple[np.ndarray, ...]:
    a = T_grasp[:3, 2]
    T_pre = T_grasp.copy()
    # Back off along -a by pregrasp_distance, and farther if that is not yet above the bin's rim: the fingers
    # then enter the bin only along the approach line the region filter (6)-(8) checked.
    back = motion.pregrasp_distance
    if a[2] < -1e-6:
        back = max(back, (bin.top_z + motion.pregrasp_above_rim - float(T_grasp[2, 3])) / -a[2])
    T_pre[:3, 3] = T_grasp[:3, 3] - back * a
    T_lift = T_grasp.copy()
    T_lift[2, 3] = max(bin.top_z, float(T_grasp[2, 3])) + motion.lift_height

    pre_branches = solver.branches(T_pre, seed)
    if len(pre_branches) == 0:
        raise solver.unreachable("pregrasp waypoint", T_pre)
    if solver.solve(T_grasp, seed) is None:
        raise solver.unreachable("grasp waypoint", T_grasp)
    if solver.solve(T_lift, seed) is None:
        raise solver.unreachable("lift waypoint", T_lift)
    # The pregrasp branch nearest the seed whose straight approach and lift are continuous; a nearer branch
    # can be one that would have to switch elbow or shoulder half-way (a joint jump), so try them in order.
    first_error: UnreachableError | None = None
    for q_pre in pre_branches:
        try:
            q_grasp = solver.walk(linear_path(T_pre, T_grasp, step), q_pre, "approach (pregrasp -> grasp)")
            q_lift = solver.walk(linear_path(T_grasp, T_lift, step), q_grasp, "lift (grasp -> lift)")
        except UnreachableError as err:
            first_error = first_error or err
            continue
        return T_pre, T_lift, q_pre, q_grasp, q_lift
    assert first_error is not None
    raise UnreachableError(f"{first_error} (on every one of the {len(pre_branches)} IK branches of the pregrasp)")

def plan_pick(
    grasp: Grasp,
    q_seed: np.ndarray,
    motion: MotionConfig,
    gripper: GripperConfig,
    bin: BinGeometry,
    *,
    min_link_z: float | None = None,
    step: float = PATH_STEP,
    max_joint_step: float = MAX_JOINT_STEP,
    kinematics: kin.Kinematics | None = None,
) -> PickPlan:
    """Waypoints and joint solutions for ``grasp`` starting from joints ``q_seed``.

    - grasp: ``T_base_tcp = grasp.T_base_grasp`` (TCP at the grasp centre, tool z = ``a``, tool x = ``b``);
    - pregrasp: the same pose backed off by ``motion.pregrasp_distance`` along ``-a``;
    - lift: the grasp pose raised straight up to ``bin.top_z + motion.lift_height`` (to ``centre z +
      lift_height`` if the centre is above the bin's top plane), same orientation.

    Joints come from ``kinematics.ik`` (the arm's model; default the nominal UR10) on the flange target
    ``T_tcp @ inv(T_flange_tcp(d))``
    within ``motion.joint_lower/upper``: the pregrasp branch closest to ``q_seed`` from which every point of
    the straight approach and lift lines (``step`` apart, each solved from the previous one) is reachable with
    no joint moving more than ``max_joint_step`` between neighbours (farther branches are tried in order when
    a nearer one fails). Solutions with the elbow or wrist (DH frames 2-4) below
    ``min_link_z`` (default: ``bin.floor_z``), or with a link (:func:`link_points`) within
    ``motion.arm_bin_clearance`` of the bin's walls, are not used. Both finger orderings (``b`` and ``-b``, i.e. tool
    turned by pi about ``a``) are planned; the one whose pregrasp joints are closer to ``q_seed`` (the same
    arm, so in effect the wrist-3 rotation closer to the seed) wins, the unflipped one on a tie.

    Raises :class:`UnreachableError` naming the waypoint or segment that failed.
    """
    seed = np.asarray(q_seed, dtype=float)
    if seed.shape != (6,) or not np.all(np.isfinite(seed)):
        raise InputError(f"q_seed must be 6 finite joint angles, got {q_seed!r}")
    solver = _Solver(
        lower=np.asarray(motion.joint_lower, dtype=float),
        upper=np.asarray(motion.joint_upper, dtype=float),
        T_tcp_flange=np.linalg.inv(kin.T_flange_tcp(gripper.d)),
        min_link_z=bin.floor_z if min_link_z is None else float(min_link_z),
        max_joint_step=float(max_joint_step),
        kin=kinematics if kinematics is not None else kin.NOMINAL_UR10,
        walls=bin.wall_boxes(),
        clearance=float(motion.arm_bin_clearance),
    )
    w = np.asarray(kin.DEFAULT_JOINT_WEIGHTS)
    best: tuple[float, PickPlan] | None = None
    first_error: UnreachableError | None = None
    for flipped in (False, True):
        T_g = grasp.T_base_grasp @ _RZ_PI if flipped else grasp.T_base_grasp
        try:
            T_pre, T_lift, q_pre, q_grasp, q_lift = _plan_one(T_g, seed, motion, bin, solver, step)
        except UnreachableError as err:
            first_error = first_error or err
            continue
        cost = float(np.sqrt(np.sum(w * (q_pre - seed) ** 2)))
        plan = PickPlan(grasp, T_pre, T_g, T_lift, q_pre, q_grasp, q_lift, flipped=flipped)
        if best is None or cost < best[0] - 1e-9:
            best = (cost, plan)
    if best is None:
        assert first_error is not None
        raise UnreachableError(f"{first_error} (tried both finger orderings, b and -b)")
    return best[1]


#: How far beyond the bin's walls (m) a TCP still counts as over the bin when backing out of it.
OVER_BIN_MARGIN = 0.05


def back_out_pose(T_base_tcp: np.ndarray, bin: BinGeometry, lift_height: float) -> np.ndarray | None:
    """The pose straight above ``T_base_tcp`` at ``lift_height`` above the bin's walls, when the TCP is over the
    bin (its walls plus :data:`OVER_BIN_MARGIN`) and below that height; None when it is clear already (a joint
    move home can start from where it is)."""
    T = np.asarray(T_base_tcp, dtype=float)
    c = np.asarray(bin.center, dtype=float)
    top = bin.top_z
    over = (abs(T[0, 3] - c[0]) <= bin.size_x / 2 + OVER_BIN_MARGIN
            and abs(T[1, 3] - c[1]) <= bin.size_y / 2 + OVER_BIN_MARGIN)
    if not over or T[2, 3] >= top + lift_height - 1e-3:
        return None
    goal = T.copy()
    goal[2, 3] = top + lift_height
    return goal
