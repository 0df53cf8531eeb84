"""Eye-to-hand calibration: a camera fixed above the bin, a ChArUco board carried by the gripper.

Two steps, both on OpenCV and no device code:

1. :func:`detect_board` finds the ChArUco corners in one colour image (``cv2.aruco.CharucoDetector``), matches
   them to the board's 3D corners (``CharucoBoard.matchImagePoints``) and solves the board's pose in the camera,
   ``T_camera_board`` (``cv2.solvePnP`` with the planar IPPE start, then ``cv2.solvePnPRefineLM``).
2. :func:`solve_eye_to_hand` takes the pairs (robot ``T_base_tcp``, ``T_camera_board``) and solves the closed
   loop ``T_base_camera @ T_camera_board_i = T_base_tcp_i @ T_tcp_board`` for both unknowns with
   ``cv2.calibrateRobotWorldHandEye``. In OpenCV's names (an eye-in-hand camera looking at a fixed "world"
   target) the eye-to-hand set-up maps as: OpenCV's camera = our camera, its world = our board, its base = our
   TCP, its gripper = our robot base. So ``T_camera_board`` goes in as "world to camera", ``T_base_tcp`` as
   "base to gripper", and the answers come back as ``T_camera_base`` ("gripper to camera") and ``T_board_tcp``
   ("base to world").

Bad data is refused with a :class:`HandEyeError` whose ``reason`` is one of :data:`REASONS` and whose message
says what to do: too few poses, a board not seen (or seen with too few corners), degenerate motion (rotations
about fewer than two distinct axes, or too small), residuals over the threshold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from cell.errors import InputError
from cell.types import CameraIntrinsics, check_transform

#: Why calibration data was refused (``HandEyeError.reason``).
REASONS = ("too_few_poses", "board_not_seen", "too_few_corners", "degenerate_motion", "residuals_too_high",
           "bad_input")

#: OpenCV's robot-world/hand-eye methods by name.
METHODS = ("shah", "li")


class HandEyeError(InputError):
    """Calibration data that cannot give a trustworthy ``T_base_camera``; ``reason`` is one of :data:`REASONS`
    and ``pose`` the index of the offending pose when there is one."""

    def __init__(self, reason: str, message: str, pose: int | None = None):
        super().__init__(message)
        self.reason = reason
        self.pose = pose


# --------------------------------------------------------------------------------------------------------------
# The board


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: ``squares_x`` x ``squares_y`` chessboard squares of ``square_length`` m, an ArUco marker of
    ``marker_length`` m in each white square, markers from the OpenCV dictionary ``dictionary`` (e.g.
    ``DICT_4X4_50``). The board frame is OpenCV's: origin at the first square's outer corner, x along the
    ``squares_x`` side, y along the ``squares_y`` side, z into the board (away from a camera that sees it)."""

    squares_x: int = 6
    squares_y: int = 4
    square_length: float = 0.04
    marker_length: float = 0.03
    dictionary: str = "DICT_4X4_50"

    def __post_init__(self) -> None:
        if self.squares_x < 2 or self.squares_y < 2:
            raise InputError(f"a ChArUco board needs at least 2 x 2 squares, got {self.squares_x} x "
                             f"{self.squares_y}; set calibration.squares_x/squares_y")
        if not (0 < self.marker_length < self.square_length):
            raise InputError(f"marker length {self.marker_length} m must be positive and below the square length "
                             f"{self.square_length} m; set calibration.marker_length")

    @property
    def size(self) -> tuple[float, float]:
        """Board extent (x, y) in metres, without the white margin."""
        return self.squares_x * self.square_length, self.squares_y * self.square_length

    @property
    def center(self) -> np.ndarray:
        """The board's centre in the board frame, m."""
        w, h = self.size
        return np.array([w / 2, h / 2, 0.0])

    @property
    def corner_count(self) -> int:
        """ChArUco (inner chessboard) corners on the board."""
        return (self.squares_x - 1) * (self.squares_y - 1)

    def cv_dictionary(self):
        import cv2

        code = getattr(cv2.aruco, self.dictionary, None)
        if not isinstance(code, int) or not self.dictionary.startswith("DICT_"):
            raise InputError(f"unknown ArUco dictionary {self.dictionary!r}; use an OpenCV name such as "
                             "DICT_4X4_50 or DICT_5X5_100 (calibration.dictionary)")
        return cv2.aruco.getPredefinedDictionary(code)

    def cv_board(self):
        import cv2

        dictionary = self.cv_dictionary()
        need = (self.squares_x * self.squares_y) // 2
        if dictionary.bytesList.shape[0] < need:
            raise InputError(f"dictionary {self.dictionary} has {dictionary.bytesList.shape[0]} markers, the board "
                             f"needs {need}; pick a larger dictionary (e.g. DICT_4X4_100) or fewer squares")
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_length, self.marker_length,
                                      dictionary)

    def image(self, px_per_square: int, margin_px: int = 0):
        """The board as a printable grey image (uint8, rows = y), ``px_per_square`` pixels per square plus a
        white margin of ``margin_px`` on every side."""
        w = self.squares_x * px_per_square + 2 * margin_px
        h = self.squares_y * px_per_square + 2 * margin_px
        return self.cv_board().generateImage((w, h), marginSize=margin_px, borderBits=1)


# --------------------------------------------------------------------------------------------------------------
# Detection


@dataclass(frozen=True, eq=False)
class BoardObservation:
    """The board seen in one image: its pose in the camera and how well the corners fit it."""

    T_camera_board: np.ndarray
    corners: int                       # ChArUco corners used
    reprojection_px: float             # RMS reprojection error of those corners
    image_points: np.ndarray = field(repr=False)   # (n, 2) pixels
    object_points: np.ndarray = field(repr=False)  # (n, 3) board frame, m


def _gray(color: np.ndarray) -> np.ndarray:
    import cv2

    img = np.asarray(color)
    if img.ndim == 2:
        return np.ascontiguousarray(img.astype(np.uint8))
    if img.ndim == 3 and img.shape[2] in (3, 4):
        code = cv2.COLOR_RGB2GRAY if img.shape[2] == 3 else cv2.COLOR_RGBA2GRAY
        return cv2.cvtColor(np.ascontiguousarray(img.astype(np.uint8)), code)
    raise InputError(f"colour image must be HxW, HxWx3 or HxWx4, got shape {img.shape}; pass the frame's "
                     "colour image")


def detect_board(color: np.ndarray, intrinsics: CameraIntrinsics, spec: BoardSpec, min_corners: int = 6,
                 distortion: np.ndarray | None = None, pose: int | None = None) -> BoardObservation:
    """``T_camera_board`` of the ChArUco board in ``color`` (RGB or grey), with ``intrinsics`` of that image.

    Raises :class:`HandEyeError` ``board_not_seen`` when no marker of the board is found and ``too_few_corners``
    when fewer than ``min_corners`` ChArUco corners are (or they are collinear)."""
    import cv2

    where = f"pose {pose}: " if pose is not None else ""
    gray = _gray(color)
    if gray.shape != (intrinsics.height, intrinsics.width):
        raise HandEyeError("bad_input", f"{where}image is {gray.shape[1]}x{gray.shape[0]} but the intrinsics are "
                           f"for {intrinsics.width}x{intrinsics.height}; use the intrinsics of the colour stream",
                           pose)
    board = spec.cv_board()
    K = intrinsics.K
    dist = np.zeros(5) if distortion is None else np.asarray(distortion, dtype=float)
    params = cv2.aruco.CharucoParameters()
    params.cameraMatrix = K
    params.distCoeffs = dist
    detector = cv2.aruco.CharucoDetector(board, params)
    try:
        ch_corners, ch_ids, _, marker_ids = detector.detectBoard(gray)
    except cv2.error as err:
        raise HandEyeError("bad_input", f"{where}OpenCV could not search the image for the board ({err}); pass an "
                           "8-bit colour or grey image", pose) from None
    n_markers = 0 if marker_ids is None else len(marker_ids)
    n = 0 if ch_ids is None else len(ch_ids)
    if n_markers == 0:
        raise HandEyeError("board_not_seen", f"{where}no marker of the {spec.squares_x}x{spec.squares_y} "
                           f"{spec.dictionary} ChArUco board is visible; move the board fully into the camera's "
                           "view, remove what hides it, light it evenly, or check calibration.dictionary", pose)
    if n < min_corners:
        raise HandEyeError("too_few_corners", f"{where}only {n} of the board's {spec.corner_count} ChArUco corners "
                           f"were found ({n_markers} markers), {min_corners} needed; bring the whole board into "
                           "view, tilt it less or move it closer to the camera", pose)
    if board.checkCharucoCornersCollinear(ch_ids):
        raise HandEyeError("too_few_corners", f"{where}the {n} ChArUco corners found lie on one line, which fixes "
                           "no pose; bring more of the board into view", pose)
    obj, img = board.matchImagePoints(ch_corners, ch_ids)
    obj = obj.reshape(-1, 3).astype(np.float64)
    img = img.reshape(-1, 2).astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise HandEyeError("too_few_corners", f"{where}solvePnP found no board pose from {n} corners; bring more of "
                           "the board into view", pose)
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.ravel()
    return BoardObservation(T_camera_board=T, corners=n, reprojection_px=rms, image_points=img, object_points=obj)


# --------------------------------------------------------------------------------------------------------------
# Solving


@dataclass(frozen=True, eq=False)
class HandEyeSample:
    """One calibration pose: where the robot says its TCP is, and where the camera sees the board; with the
    matched corners (board frame, pixels) when the pose came from an image, for the reprojection refinement."""

    T_base_tcp: np.ndarray
    T_camera_board: np.ndarray
    object_points: np.ndarray | None = None   # (n, 3) m
    image_points: np.ndarray | None = None    # (n, 2) px

    @classmethod
    def from_observation(cls, T_base_tcp: np.ndarray, obs: BoardObservation) -> "HandEyeSample":
        return cls(np.asarray(T_base_tcp, dtype=float), obs.T_camera_board, obs.object_points, obs.image_points)


@dataclass(frozen=True)
class HandEyeLimits:
    """What calibration data must satisfy (see :class:`cell.config.CalibrationConfig` for the defaults' reasons)."""

    min_poses: int = 6
    min_rotation_deg: float = 5.0            # a relative rotation smaller than this carries no axis
    min_axis_separation_deg: float = 15.0    # two rotation axes at least this far apart
    max_translation_mm: float = 5.0          # per-pose closed-loop residual limits
    max_rotation_deg: float = 2.0


@dataclass(frozen=True)
class PoseResidual:
    """How far pose ``index`` is from closing the loop ``T_base_camera T_camera_board = T_base_tcp T_tcp_board``:
    the distance between the two chains' positions of one board point (the board's centre when
    :func:`solve_eye_to_hand` is given it, else the board frame's origin) and the angle between their
    orientations."""

    index: int
    translation_mm: float
    rotation_deg: float
    reprojection_px: float | None = None   # RMS of the corners projected through the solved loop


@dataclass(frozen=True, eq=False)
class HandEyeResult:
    T_base_camera: np.ndarray
    T_tcp_board: np.ndarray
    residuals: tuple[PoseResidual, ...]
    method: str
    poses: int
    refined: bool = False

    @property
    def rms_translation_mm(self) -> float:
        return float(np.sqrt(np.mean([r.translation_mm ** 2 for r in self.residuals])))

    @property
    def rms_rotation_deg(self) -> float:
        return float(np.sqrt(np.mean([r.rotation_deg ** 2 for r in self.residuals])))

    @property
    def max_translation_mm(self) -> float:
        return max(r.translation_mm for r in self.residuals)

    @property
    def max_rotation_deg(self) -> float:
        return max(r.rotation_deg for r in self.residuals)


def transform_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation deg) between two poses of the same frame."""
    D = np.linalg.inv(T_a) @ T_b
    return float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])), float(np.degrees(Rotation.from_matrix(D[:3, :3]).magnitude()))


def check_motion(T_base_tcp: list[np.ndarray], limits: HandEyeLimits) -> None:
    """Refuse (``degenerate_motion``) a pose set whose relative rotations (every pair of poses) are all smaller
    than ``limits.min_rotation_deg``, or whose rotation axes all lie near one line (none deviates from their
    principal line by half of ``limits.min_axis_separation_deg``): such data leaves the hand-eye transform
    undetermined (its translation along the one axis, or all of it for pure translations)."""
    rots = Rotation.from_matrix(np.stack([np.asarray(T, dtype=float)[:3, :3] for T in T_base_tcp]))
    rel = [(rots[k].inv() * rots[k + 1:]).as_rotvec().reshape(-1, 3) for k in range(len(rots) - 1)]
    rv = np.concatenate(rel) if rel else np.zeros((0, 3))
    ang = np.linalg.norm(rv, axis=1)
    biggest = float(np.degrees(ang.max())) if ang.size else 0.0
    keep = ang >= math.radians(limits.min_rotation_deg)
    if not np.any(keep):
        raise HandEyeError("degenerate_motion", f"the TCP hardly rotates between poses (largest relative rotation "
                           f"{biggest:.2f} deg < {limits.min_rotation_deg} deg): pure translations cannot fix the "
                           "hand-eye transform; tilt the board about at least two different axes (raise "
                           "calibration.tilt_deg)")
    A = rv[keep] / ang[keep, None]
    # The axes' principal line (sign-free: the largest right singular vector), and how far any axis leaves it.
    u = np.linalg.svd(A, full_matrices=False)[2][0]
    off = float(np.degrees(np.arcsin(np.clip(np.linalg.norm(np.cross(A, u), axis=1).max(), 0.0, 1.0))))
    if off < limits.min_axis_separation_deg / 2:
        raise HandEyeError("degenerate_motion", f"every rotation between poses is about nearly one axis (all axes "
                           f"within {off:.1f} deg of one line, {limits.min_axis_separation_deg / 2:.1f} deg needed): "
                           "the hand-eye transform is undetermined along it; tilt the board about a second axis "
                           "too")


def _project(K, dist, T_camera_board, obj):
    import cv2

    rvec = cv2.Rodrigues(T_camera_board[:3, :3])[0]
    proj, _ = cv2.projectPoints(obj, rvec, T_camera_board[:3, 3].reshape(3, 1), K, dist)
    return proj.reshape(-1, 2)


def _residuals(samples, T_base_camera, T_tcp_board, K=None, dist=None, labels=None,
               point=None) -> tuple[PoseResidual, ...]:
    out = []
    T_camera_base = np.linalg.inv(T_base_camera)
    labels = list(range(len(samples))) if labels is None else list(labels)
    c = np.append(np.zeros(3) if point is None else np.asarray(point, dtype=float), 1.0)
    for i, s in zip(labels, samples):
        A, B = s.T_base_tcp @ T_tcp_board, T_base_camera @ s.T_camera_board
        _, r = transform_error(A, B)
        t = float(np.linalg.norm((A @ c - B @ c)[:3]))
        px = None
        if K is not None and s.object_points is not None:
            d = _project(K, dist, T_camera_base @ s.T_base_tcp @ T_tcp_board, s.object_points) - s.image_points
            px = float(np.sqrt(np.mean(np.sum(d ** 2, axis=1))))
        out.append(PoseResidual(i, 1000.0 * t, r, px))
    return tuple(out)


def _pose_vec(T: np.ndarray) -> np.ndarray:
    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


def _vec_pose(v: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(v[:3]).as_matrix()
    T[:3, 3] = v[3:6]
    return T


def refine_on_corners(samples: list[HandEyeSample], T_base_camera: np.ndarray, T_tcp_board: np.ndarray,
                      K: np.ndarray, dist: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Both unknowns refined together (``scipy.optimize.least_squares``) on the pixel error of every corner
    projected through the loop ``T_camera_base T_base_tcp_i T_tcp_board``: one fit over all images instead of
    one noisy PnP per image. Starts from (and never ends worse than) the closed-form solution."""
    from scipy.optimize import least_squares

    dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=float)
    use = [s for s in samples if s.object_points is not None and s.image_points is not None]

    def fun(x):
        T_cb, T_tb = _vec_pose(x[:6]), _vec_pose(x[6:])
        return np.concatenate([(_project(K, dist, T_cb @ s.T_base_tcp @ T_tb, s.object_points)
                                - s.image_points).ravel() for s in use])

    x0 = np.concatenate([_pose_vec(np.linalg.inv(T_base_camera)), _pose_vec(T_tcp_board)])
    sol = least_squares(fun, x0, method="lm", x_scale="jac")
    if not sol.success or np.sum(sol.fun ** 2) > np.sum(fun(x0) ** 2):
        return T_base_camera, T_tcp_board
    return _rigid(np.linalg.inv(_vec_pose(sol.x[:6]))), _vec_pose(sol.x[6:])


def solve_eye_to_hand(samples: list[HandEyeSample], limits: HandEyeLimits = HandEyeLimits(),
                      method: str = "shah", intrinsics: CameraIntrinsics | None = None, refine: bool = True,
                      distortion: np.ndarray | None = None, labels: list[int] | None = None,
                      board_point: np.ndarray | None = None) -> HandEyeResult:
    """``T_base_camera`` and ``T_tcp_board`` from robot/board pose pairs, with per-pose residuals.

    OpenCV's closed form (``method``), then, when ``refine`` and the samples carry their corners and
    ``intrinsics`` are given, :func:`refine_on_corners`. Raises :class:`HandEyeError`: ``too_few_poses``,
    ``degenerate_motion``, ``residuals_too_high`` (the worst pose is named: re-take or drop it), ``bad_input``
    (a pose is not a rigid transform). ``labels`` name the samples in residuals and messages (default: their
    positions in ``samples``); ``board_point`` is where on the board (board frame, m) translation residuals are
    measured, e.g. :attr:`BoardSpec.center`: at a corner, each image's PnP rotation noise adds lever-arm mm."""
    import cv2

    if method not in METHODS:
        raise HandEyeError("bad_input", f"unknown hand-eye method {method!r}; use one of {', '.join(METHODS)}")
    samples = list(samples)
    labels = list(range(len(samples))) if labels is None else [int(v) for v in labels]
    if len(labels) != len(samples):
        raise HandEyeError("bad_input", f"{len(labels)} labels for {len(samples)} samples; pass one label per sample")
    need = max(3, limits.min_poses)
    if len(samples) < need:
        raise HandEyeError("too_few_poses", f"{len(samples)} usable poses, at least {need} needed; capture more "
                           "poses (--poses) or fix the poses whose board was not seen")
    try:
        for i, s in enumerate(samples):
            check_transform(s.T_base_tcp, f"pose {labels[i]} T_base_tcp")
            check_transform(s.T_camera_board, f"pose {labels[i]} T_camera_board")
    except InputError as err:
        raise HandEyeError("bad_input", f"{err}; pass rigid 4x4 transforms (metres)") from None
    check_motion([s.T_base_tcp for s in samples], limits)
    R_board_cam = [s.T_camera_board[:3, :3] for s in samples]
    t_board_cam = [s.T_camera_board[:3, 3].reshape(3, 1) for s in samples]
    R_tcp = [s.T_base_tcp[:3, :3] for s in samples]
    t_tcp = [s.T_base_tcp[:3, 3].reshape(3, 1) for s in samples]
    flag = {"shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH, "li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI}[method]
    try:
        R_bt, t_bt, R_cb, t_cb = cv2.calibrateRobotWorldHandEye(R_board_cam, t_board_cam, R_tcp, t_tcp,
                                                                method=flag)
    except cv2.error as err:
        raise HandEyeError("bad_input", f"OpenCV's hand-eye solver failed ({err}); re-take the poses") from None
    T_board_tcp = np.eye(4)
    T_board_tcp[:3, :3], T_board_tcp[:3, 3] = R_bt, np.ravel(t_bt)
    T_camera_base = np.eye(4)
    T_camera_base[:3, :3], T_camera_base[:3, 3] = R_cb, np.ravel(t_cb)
    T_base_camera = _rigid(np.linalg.inv(T_camera_base))
    T_tcp_board = _rigid(np.linalg.inv(T_board_tcp))
    K = intrinsics.K if intrinsics is not None else None
    dist = np.zeros(5) if distortion is None else np.asarray(distortion, dtype=float)
    refined = bool(refine and K is not None and all(s.object_points is not None for s in samples))
    if refined:
        T_base_camera, T_tcp_board = refine_on_corners(samples, T_base_camera, T_tcp_board, K, dist)
    res = _residuals(samples, T_base_camera, T_tcp_board, K, dist, labels, board_point)
    result = HandEyeResult(T_base_camera, T_tcp_board, res, method, len(samples), refined)
    worst = max(res, key=lambda r: r.translation_mm / limits.max_translation_mm
                + r.rotation_deg / limits.max_rotation_deg)
    if worst.translation_mm > limits.max_translation_mm or worst.rotation_deg > limits.max_rotation_deg:
        err = HandEyeError("residuals_too_high", f"pose {worst.index} does not close the loop: "
                           f"{worst.translation_mm:.2f} mm / {worst.rotation_deg:.3f} deg (limits "
                           f"{limits.max_translation_mm} mm / {limits.max_rotation_deg} deg); check that the board "
                           "is rigidly mounted, flat, printed at scale and that the arm was still at capture, then "
                           "re-take or drop that pose", worst.index)
        err.result = result  # type: ignore[attr-defined]  # so the caller can still print what was found
        raise err
    return result


def _rigid(T: np.ndarray) -> np.ndarray:
    """``T`` with its rotation block re-orthonormalised (solver output carries float noise)."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = R, T[:3, 3]
    return out
