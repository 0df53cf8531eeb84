"""Typed, frozen records passed between modules.

Conventions (see DESIGN.md §3): SI units; the world frame is the robot base; ``T_a_b`` is the 4x4 pose of
frame ``b`` expressed in frame ``a``. Camera frames follow the OpenCV convention (x right, y down, z forward
along the optical axis). Depth images are metric (metres, float32) with 0 meaning "no return".
"""

from __future__ import annotations

import enum
import functools
import math
from dataclasses import dataclass, field

import numpy as np

from cell.errors import InputError


def _freeze(a: np.ndarray) -> np.ndarray:
    """``a`` itself, made read-only."""
    a.setflags(write=False)
    return a


def _as_readonly(a, dtype=None) -> np.ndarray:
    """A read-only copy of ``a`` (as ``dtype`` when given)."""
    return _freeze(np.array(a, dtype=dtype, copy=True))


def check_transform(T: np.ndarray, name: str) -> np.ndarray:
    """``T`` as a float 4x4 array, or :class:`InputError` naming ``name`` if it is not a finite rigid transform."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"{name} must be a finite 4x4 homogeneous transform, got shape {T.shape}")
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or not np.isclose(np.linalg.det(R), 1.0, atol=1e-5):
        raise InputError(f"{name} has a rotation block that is not a proper rotation matrix")
    if not np.allclose(T[3], [0, 0, 0, 1]):
        raise InputError(f"{name} must have last row [0, 0, 0, 1]")
    return T


# --------------------------------------------------------------------------------------------------------------
# Camera


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of a depth image (pixels). ``K`` gives the 3x3 matrix."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise InputError(f"image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise InputError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> "CameraIntrinsics":
        sx, sy = width / self.width, height / self.height
        return CameraIntrinsics(width, height, self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy)

    def project(self, points_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (N, 3), m -> image coordinates ``u = fx x / z + cx``, ``v = fy y / z + cy``
        (float64, pixels; ``(u, v) = (col, row)``). Only points in front of the camera (z > 0) have a pixel:
        the caller checks z (a point at z = 0 gives inf, without a warning)."""
        p = np.asarray(points_camera, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx * p[:, 0] / p[:, 2] + self.cx
            v = self.fy * p[:, 1] / p[:, 2] + self.cy
        return u, v

    def project_base(self, points_base: np.ndarray, T_base_camera: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Base-frame points (N, 3), m -> ``(u, v, z)``: :meth:`project` of ``R^T (p - t)`` and the points'
        depth z along the optical axis (m). As for :meth:`project`, the caller checks z > 0."""
        T = check_transform(T_base_camera, "T_base_camera")
        R, t = T[:3, :3], T[:3, 3]
        cam = (np.asarray(points_base, dtype=np.float64) - t) @ R  # R^T (p - t) for each row
        u, v = self.project(cam)
        return u, v, cam[:, 2]


@dataclass(frozen=True, eq=False)
class RGBDFrame:
    """One aligned capture: colour (HxWx3 uint8 RGB), metric depth (HxW float32, 0 = invalid), the intrinsics
    of both (depth is aligned to colour), and the camera pose in the robot base frame at capture time."""

    color: np.ndarray
    depth: np.ndarray
    intrinsics: CameraIntrinsics
    T_base_camera: np.ndarray
    stamp_s: float
    frame_id: int = 0

    def __post_init__(self) -> None:
        h, w = self.intrinsics.height, self.intrinsics.width
        depth = np.asarray(self.depth)
        color = np.asarray(self.color)
        if depth.shape != (h, w):
            raise InputError(f"depth image is {depth.shape}, intrinsics say {(h, w)}")
        if color.shape != (h, w, 3):
            raise InputError(f"colour image is {color.shape}, expected {(h, w, 3)} (depth aligned to colour)")
        object.__setattr__(self, "depth", _as_readonly(depth.astype(np.float32, copy=False)))
        object.__setattr__(self, "color", _as_readonly(color.astype(np.uint8, copy=False)))
        object.__setattr__(self, "T_base_camera", _as_readonly(check_transform(self.T_base_camera, "T_base_camera")))

    @property
    def valid_fraction(self) -> float:
        d = self.depth
        return float(np.count_nonzero(np.isfinite(d) & (d > 0)) / d.size)


# --------------------------------------------------------------------------------------------------------------
# Scene geometry


@dataclass(frozen=True)
class BinGeometry:
    """The pick bin in the base frame: the centre of its floor's top surface, inner floor size, wall height,
    the half sizes of the safe rectangle of the approach-region filter (paper eqs. 6-8) on its top plane, and
    the walls' thickness."""

    center: tuple[float, float, float]
    size_x: float
    size_y: float
    wall_height: float
    x_limit: float
    y_limit: float
    wall_thickness: float = 0.01

    def wall_boxes(self) -> np.ndarray:
        """The four walls as axis-aligned boxes (4, 2, 3): each wall's lower and upper corner, floor to top."""
        cx, cy, cz = self.center
        hx, hy, t = self.size_x / 2, self.size_y / 2, self.wall_thickness
        z0, z1 = cz, self.top_z
        return np.array([
            [[cx + hx, cy - hy - t, z0], [cx + hx + t, cy + hy + t, z1]],
            [[cx - hx - t, cy - hy - t, z0], [cx - hx, cy + hy + t, z1]],
            [[cx - hx, cy + hy, z0], [cx + hx, cy + hy + t, z1]],
            [[cx - hx, cy - hy - t, z0], [cx + hx, cy - hy, z1]],
        ])

    @property
    def floor_z(self) -> float:
        return float(self.center[2])

    @property
    def top_z(self) -> float:
        """Height ``h`` of the bin's top plane (eq. 6-8)."""
        return float(self.center[2] + self.wall_height)

    def contains_xy(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        xy = np.atleast_2d(xy)
        return (np.abs(xy[:, 0] - self.center[0]) <= self.size_x / 2 - margin) & (
            np.abs(xy[:, 1] - self.center[1]) <= self.size_y / 2 - margin
        )


# --------------------------------------------------------------------------------------------------------------
# Planning results


@dataclass(frozen=True)
class PGATile:
    """A square tile of the depth image (pixel box, half-open ``[row0, row1) x [col0, col1)``) and its score
    as a Potential Grasp Area: ``score`` in [0, 1] (rule: saturating count of couples; network: confidence)."""

    index: int
    row0: int
    col0: int
    row1: int
    col1: int
    score: float
    n_couples: int = 0

    @property
    def is_pga(self) -> bool:
        return self.score >= 0.5


@dataclass(frozen=True, eq=False)
class Grasp:
    """An antipodal grasp ``g = (p, w, a, b)`` in the base frame.

    - ``contact`` p: the first contact point (the one the camera sees), m.
    - ``width`` w: distance between the two contacts, m.
    - ``approach`` a: unit vector **from the gripper toward the object** (the gripper's tool z axis).
    - ``baseline`` b: unit vector from the first contact across the object to the second.
    - ``opening``: the pads' opening for the approach, m; None: the gripper's
      :meth:`~cell.config.GripperConfig.pregrasp_opening` of ``width`` (the swept-gripper check widens it where
      it finds room, :func:`planning.collision.widen_openings`).

    Convention for pose (1): the grasp frame sits at the grasp centre ``p + (w/2)·b`` (midway between the
    fingertip pads, which is where the TCP is configured), with rotation (2) ``R = [b, a×b, a]``. The gripper
    base (flange side) is then at ``centre − d·a`` where ``d`` is the distance from the finger baseline to the
    gripper base (see :meth:`base_position`).
    """

    contact: np.ndarray
    width: float
    approach: np.ndarray
    baseline: np.ndarray
    score: float = 1.0
    tile_index: int = -1
    opening: float | None = None

    def __post_init__(self) -> None:
        # Planners make hundreds of grasps per frame: the checks use array methods, not numpy's wrappers.
        for name in ("contact", "approach", "baseline"):
            v = _as_readonly(getattr(self, name), float)
            if v.shape != (3,) or not np.isfinite(v).all():
                raise InputError(f"grasp {name} must be a finite 3-vector, got {v!r}")
            object.__setattr__(self, name, v)
        if not (math.isfinite(self.width) and self.width >= 0):
            raise InputError(f"grasp width must be finite and >= 0, got {self.width}")
        if self.opening is not None and not (math.isfinite(self.opening) and self.opening >= self.width):
            raise InputError(f"grasp opening must be finite and at least its width {self.width}, got {self.opening}")
        for name in ("approach", "baseline"):
            v = getattr(self, name)
            n = math.sqrt(float(v @ v))
            if abs(n - 1.0) > 1e-6:
                raise InputError(f"grasp {name} must be unit length, got norm {n:.6f}")
        if abs(float(self.approach @ self.baseline)) > 1e-6:
            raise InputError("grasp approach must be perpendicular to its baseline")

    # Computed once (the fields are frozen) and read-only: selection, ranking and the clearance check read them
    # for every candidate.
    @functools.cached_property
    def center(self) -> np.ndarray:
        return _freeze(self.contact + 0.5 * self.width * self.baseline)

    @functools.cached_property
    def rotation(self) -> np.ndarray:
        a, b = self.approach, self.baseline
        return _freeze(np.column_stack([b, np.cross(a, b), a]))

    @property
    def T_base_grasp(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.rotation
        T[:3, 3] = self.center
        return T

    def base_position(self, d: float) -> np.ndarray:
        """Position of the gripper base for finger-baseline-to-base distance ``d`` (eq. 1 with our sign)."""
        return self.center - d * self.approach


@dataclass(frozen=True)
class PlanTimings:
    """Wall time of each planner stage, seconds."""

    cloud_s: float = 0.0
    pga_s: float = 0.0
    contacts_s: float = 0.0
    grasps_s: float = 0.0

    @property
    def total_s(self) -> float:
        return self.cloud_s + self.pga_s + self.contacts_s + self.grasps_s


@dataclass(frozen=True, eq=False)
class PlanResult:
    """What a planner returns: grasps ranked best first (already filtered by the approach region), the tiles
    it scored, how many raw candidates it found before filtering, and per-stage timings. ``reason`` says why
    ``grasps`` is empty when it is."""

    grasps: tuple[Grasp, ...]
    tiles: tuple[PGATile, ...] = ()
    selected_tiles: tuple[int, ...] = ()
    candidates: tuple[Grasp, ...] = ()
    timings: PlanTimings = field(default_factory=PlanTimings)
    reason: str = ""
    bin_empty: bool = False


# --------------------------------------------------------------------------------------------------------------
# Devices


class RobotMode(enum.Enum):
    RUNNING = "running"
    IDLE = "idle"
    DISCONNECTED = "disconnected"
    POWER_OFF = "power_off"   # real arm: powered off or booting (cell/real/ur_arm.py)


class SafetyStatus(enum.Enum):
    NORMAL = "normal"
    PROTECTIVE_STOP = "protective_stop"
    EMERGENCY_STOP = "emergency_stop"
    FAULT = "fault"


@dataclass(frozen=True, eq=False)
class RobotState:
    joints: np.ndarray
    T_base_tcp: np.ndarray
    mode: RobotMode = RobotMode.RUNNING
    safety: SafetyStatus = SafetyStatus.NORMAL
    message: str = ""

    @property
    def faulted(self) -> bool:
        return self.safety is not SafetyStatus.NORMAL or self.mode is RobotMode.DISCONNECTED


class MotionStatus(enum.Enum):
    IDLE = "idle"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"


@dataclass(frozen=True)
class MotionProgress:
    status: MotionStatus
    message: str = ""


@dataclass(frozen=True)
class GripperState:
    width: float
    object_detected: bool
    busy: bool
    force: float = 0.0


# --------------------------------------------------------------------------------------------------------------
# Outcomes


class OutcomeKind(enum.Enum):
    PICKED = "picked"
    MISSED = "missed"
    DROPPED = "dropped"
    COLLISION = "collision"
    NO_GRASP = "no_grasp"
    UNREACHABLE = "unreachable"
    FAULT = "fault"
    BIN_EMPTY = "bin_empty"
    ABORTED = "aborted"


class StopKind(enum.Enum):
    """Why a run ended, as a stable key (the summary's ``stop_kind``); :data:`cell.run.EXIT_CODES` maps each to
    the command's exit code."""

    BIN_EMPTY = "bin_empty"              # the bin is empty
    MAX_CYCLES = "max_cycles"            # cycle.max_cycles / --max-cycles reached
    NO_GRASP_LIMIT = "no_grasp_limit"    # cycle.no_grasp_limit captures in a row found no grasp
    FAILURE_LIMIT = "failure_limit"      # cycle.max_consecutive_failures failed cycles in a row
    OPERATOR_STOP = "operator_stop"      # the operator's stop (after the cycle)
    OPERATOR_ABORT = "operator_abort"    # the operator's abort (motion stopped at once)
    FAULT = "fault"                      # a fault the run could not recover from (not a safety stop)
    SAFETY_STOP = "safety_stop"          # a protective, emergency or safeguard stop the run did not recover from
    LOGGING_FAILED = "logging_failed"    # the run log could not be written
    INTERRUPTED = "interrupted"          # Ctrl-C


@dataclass(frozen=True)
class RunEnd:
    """How a run ended: its kind and the reason in words."""

    kind: StopKind
    reason: str


@dataclass(frozen=True)
class CycleTimings:
    capture_s: float = 0.0
    plan: PlanTimings = field(default_factory=PlanTimings)
    motion_s: float = 0.0
    cycle_s: float = 0.0
    sim_s: float = 0.0


@dataclass(frozen=True, eq=False)
class PickOutcome:
    """How one pick cycle ended. ``attempts`` counts grasps actually executed (0 when nothing was tried);
    ``collision`` is True when an executed attempt touched the bin or a non-target object before closing
    (known to a sim backend only; None on a real cell)."""

    cycle: int
    kind: OutcomeKind
    reason: str
    attempts: int = 0
    grasp: Grasp | None = None
    collision: bool | None = None
    timings: CycleTimings = field(default_factory=CycleTimings)


@dataclass(frozen=True, eq=False)
class PGAStage:
    """Result of step 1: every tile with its score, the top-k kept for step 2, and the bin's cloud (base frame,
    cropped to the bin) that step 2 uses for free-space checks. ``bin_empty`` when nothing stands above the
    floor; ``reason`` says why ``selected`` is empty when it is."""

    tiles: tuple[PGATile, ...]
    selected: tuple[PGATile, ...]
    bin_points: np.ndarray
    cloud_s: float = 0.0
    pga_s: float = 0.0
    bin_empty: bool = False
    reason: str = ""


@dataclass(frozen=True, eq=False)
class ContactStage:
    """Result of step 2: grasp candidates reconstructed from the contacts found in the selected tiles.
    ``searched``: the tiles step 2 looked in when a planner goes past the selected ones (empty: the selected).
    ``contacts_s`` is the contact search (``PlanTimings.contacts_s``); ``grasps_s`` is step 2's share of the
    grasps stage (``PlanTimings.grasps_s``, to which the selection pipeline adds its own time): the
    reconstruction of the grasps, and a planner's own selection within step 2."""

    candidates: tuple[Grasp, ...]
    contacts_s: float = 0.0
    reason: str = ""
    searched: tuple[int, ...] = ()
    #: The candidates are already ranked best first by the planner (an external planner's own order): the
    #: selection keeps that order instead of ranking highest first.
    keep_order: bool = False
    #: The searches step 2 made, in order, for the cycle's feedback and reason (e.g. "top 2 PGAs",
    #: "6 further PGAs", "rim couples without O-PointNet in 60 tiles").
    steps: tuple[str, ...] = ()
    grasps_s: float = 0.0
