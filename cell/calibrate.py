"""Eye-to-hand calibration of the camera above the bin: ``python -m cell.calibrate``.

The gripper carries a ChArUco board (``[calibration]`` in the config describes it); the arm shows it to the fixed
camera in a set of tool-up poses around ``calibration.center``; each pose's colour image gives
``T_camera_board`` and the arm's state gives ``T_base_tcp``; :mod:`cell.handeye` solves ``T_base_camera`` (and
the board's mount ``T_tcp_board``) and reports each pose's closed-loop residual. ``--write`` stores
``camera.T_base_camera`` in the TOML config, keeping the rest of the file as it was.

Every move goes through the backend's arm, which :func:`cell.factory.make_backend` puts behind the workspace
checks of :mod:`cell.safety`; moves are started and polled to completion. In the sim the board is a textured
plate on the flange (``sim_backend/charuco.py``), attached only by this command, and the result is compared
with the sim camera's true pose. See docs/calibration.md for the procedure on a real cell.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
from scipy.spatial.transform import Rotation

from cell.config import CalibrationConfig, CellConfig, ConfigFlag, load_config, parse_config
from cell.errors import ArmError, CameraError, CellError, ConfigError
from cell.handeye import (BoardObservation, BoardSpec, HandEyeError, HandEyeLimits, HandEyeResult, HandEyeSample,
                          detect_board, solve_eye_to_hand, transform_error)
from cell.interfaces import Backend
from cell.types import CameraIntrinsics, MotionStatus

#: The arm may move this little (m) between the two state reads around a capture.
STILL_M = 0.0005
#: An arm reporting no motion has arrived when every joint is this close to the target (rad).
ARRIVED_RAD = 0.01


def board_spec(cal: CalibrationConfig) -> BoardSpec:
    return BoardSpec(cal.squares_x, cal.squares_y, cal.square_length, cal.marker_length, cal.dictionary)


def limits_of(cal: CalibrationConfig) -> HandEyeLimits:
    return HandEyeLimits(min_poses=cal.min_poses, min_rotation_deg=cal.min_rotation_deg,
                         min_axis_separation_deg=cal.min_axis_separation_deg,
                         max_translation_mm=cal.max_translation_residual_mm,
                         max_rotation_deg=cal.max_rotation_residual_deg)


def calibration_poses(cal: CalibrationConfig, n: int | None = None) -> list[np.ndarray]:
    """``n`` (default ``cal.poses``) TCP poses ``T_base_tcp`` around ``cal.center``, the tool's z axis pointing
    up at the camera, tilted by up to ``cal.tilt_deg`` about horizontal axes that turn by the golden angle from
    pose to pose (so any few of them span two axes), turned by up to ``cal.spin_deg`` about the tool axis, and
    offset by up to ``cal.spread`` (half that in height). Deterministic: the same config gives the same poses."""
    n = cal.poses if n is None else int(n)
    golden = math.pi * (3.0 - math.sqrt(5.0))
    c = np.asarray(cal.center, dtype=float)
    out = []
    for k in range(n):
        phi = k * golden
        tilt = math.radians(cal.tilt_deg) * (1.0 if k % 2 == 0 else 0.6)
        spin = math.radians(cal.spin_deg) * math.cos(2.0 * phi + 0.5)
        R = (Rotation.from_rotvec(tilt * np.array([math.cos(phi), math.sin(phi), 0.0]))
             * Rotation.from_rotvec([0.0, 0.0, spin]))
        r = cal.spread * (0.5 + 0.5 * ((k * 0.618034) % 1.0))
        T = np.eye(4)
        T[:3, :3] = R.as_matrix()
        T[:3, 3] = c + np.array([r * math.cos(phi + math.pi), r * math.sin(phi + math.pi),
                                 0.5 * cal.spread * math.sin(3.0 * phi)])
        out.append(T)
    return out


@dataclass(frozen=True, eq=False)
class PoseCapture:
    """One pose of the run: the commanded target, and either the robot pose with the board seen, or why not."""

    index: int
    target: np.ndarray
    T_base_tcp: np.ndarray | None = None
    observation: BoardObservation | None = None
    skipped: str | None = None   # the reason, when the pose gave no sample
    intrinsics: CameraIntrinsics | None = None


@dataclass(frozen=True, eq=False)
class CalibrationRun:
    captures: tuple[PoseCapture, ...]
    result: HandEyeResult | None
    error: HandEyeError | None = None
    T_base_camera_truth: np.ndarray | None = None   # sim only
    image_size: tuple[int, int] = (0, 0)
    samples: tuple[HandEyeSample, ...] = field(default=(), repr=False)

    @property
    def used(self) -> list[PoseCapture]:
        return [c for c in self.captures if c.observation is not None]


def _wait(arm, q: np.ndarray, what: str, timeout_s: float, poll_sleep: float) -> None:
    t0 = time.monotonic()
    while True:
        p = arm.poll()
        if p.status is MotionStatus.SUCCEEDED:
            return
        if p.status is MotionStatus.FAILED:
            raise ArmError(f"{what} failed: {p.message}")
        if p.status is MotionStatus.IDLE:  # no motion under way: fine only if the arm is where it was sent
            err = float(np.max(np.abs(np.asarray(arm.state().joints) - q)))
            if err <= ARRIVED_RAD:
                return
            raise ArmError(f"{what}: the arm reports no motion and is {err:.3f} rad from the target; check that "
                           "the arm is in remote control and its program runs")
        if time.monotonic() - t0 > timeout_s:
            arm.stop()
            raise ArmError(f"{what} did not finish in {timeout_s:.0f} s; the arm was stopped. Check that it is not "
                           "blocked, or raise calibration.move_timeout_s")
        if poll_sleep:
            time.sleep(poll_sleep)


def _move_joints(backend: Backend, cfg: CellConfig, q: np.ndarray, what: str) -> str | None:
    """Move and wait; returns the safety check's reason when the move was refused (the arm did not move)."""
    arm, cal = backend.arm, cfg.calibration
    refusals = getattr(arm, "refusals", None)
    before = len(refusals) if refusals is not None else 0
    arm.move_joints(q, cal.speed, cfg.motion.joint_accel)
    if refusals is not None and len(refusals) > before:
        return refusals[-1]
    _wait(arm, np.asarray(q, dtype=float), what, cal.move_timeout_s, backend.poll_pause_s(0.01))
    return None


def _capture(camera, timeout_s: float):
    """A colour frame; a camera that refuses frames without ``T_base_camera`` (the RealSense one before it is
    calibrated) offers ``capture_uncalibrated``, which is used then: calibration needs only colour and
    intrinsics."""
    grab = getattr(camera, "capture_uncalibrated", None) or camera.capture
    return grab(timeout_s=timeout_s)


def _uncalibrated_camera(backend: Backend, cfg: CellConfig) -> None:
    """On a real cell, a camera that may connect before ``camera.T_base_camera`` exists."""
    if backend.kind != "real":
        return
    try:
        from cell.real.realsense import RealSenseCamera
    except ImportError:
        return
    if isinstance(backend.camera, RealSenseCamera) and getattr(backend.camera, "require_pose", False):
        backend.camera = RealSenseCamera(cfg, require_pose=False)


def collect(backend: Backend, cfg: CellConfig, targets: list[np.ndarray],
            echo: Callable[[str], None] = print) -> list[PoseCapture]:
    """Show the board in each target pose, capture and detect it. A pose that cannot be reached, is refused by
    the safety check, or whose image shows too little of the board is skipped with its reason; an arm or camera
    failure aborts (after stopping the arm). The arm returns to ``motion.home_joints`` at the end."""
    from planning import kinematics

    cal = cfg.calibration
    spec = board_spec(cal)
    T_tcp_flange = np.linalg.inv(kinematics.T_flange_tcp(cfg.gripper.d))
    lower, upper = np.asarray(cfg.motion.joint_lower), np.asarray(cfg.motion.joint_upper)
    out: list[PoseCapture] = []
    try:
        for i, T in enumerate(targets):
            q_now = backend.arm.state().joints
            q = backend.arm.kinematics.ik(T @ T_tcp_flange, q_now, lower, upper)
            if q is None:
                out.append(PoseCapture(i, T, skipped="no inverse-kinematics solution within the joint limits"))
                echo(f"pose {i:2d}  skipped: unreachable (move calibration.center or reduce spread/tilt_deg)")
                continue
            refused = _move_joints(backend, cfg, q, f"move to calibration pose {i}")
            if refused is not None:
                out.append(PoseCapture(i, T, skipped=refused))
                echo(f"pose {i:2d}  skipped: {refused}")
                continue
            if backend.realtime and cal.settle_s > 0:
                time.sleep(cal.settle_s)
            before = backend.arm.state().T_base_tcp
            frame = _capture(backend.camera, cfg.camera.timeout_s)
            T_base_tcp = np.asarray(backend.arm.state().T_base_tcp, dtype=float)
            moved = float(np.linalg.norm(T_base_tcp[:3, 3] - np.asarray(before)[:3, 3]))
            if moved > STILL_M:
                out.append(PoseCapture(i, T, skipped=f"the arm moved {moved * 1000:.1f} mm during the capture"))
                echo(f"pose {i:2d}  skipped: arm not still (raise calibration.settle_s)")
                continue
            try:
                obs = detect_board(frame.color, frame.intrinsics, spec, cal.min_corners)
            except HandEyeError as err:
                out.append(PoseCapture(i, T, T_base_tcp, skipped=f"{err.reason}: {err}"))
                echo(f"pose {i:2d}  skipped: {err}")
                continue
            out.append(PoseCapture(i, T, T_base_tcp, obs, intrinsics=frame.intrinsics))
            echo(f"pose {i:2d}  board seen: {obs.corners:2d}/{spec.corner_count} corners, "
                 f"PnP reprojection {obs.reprojection_px:.2f} px, board {obs.T_camera_board[2, 3]:.3f} m away")
    except BaseException:
        backend.arm.stop()
        raise
    refused = _move_joints(backend, cfg, np.asarray(cfg.motion.home_joints), "return to home")
    if refused is not None:
        echo(f"return to home refused: {refused}")
    return out


def solve(captures: list[PoseCapture], cfg: CellConfig, intrinsics) -> tuple[HandEyeResult, list[HandEyeSample]]:
    """Solve the captured poses (:func:`cell.handeye.solve_eye_to_hand` with the config's limits)."""
    cal = cfg.calibration
    used = [c for c in captures if c.observation is not None]
    samples = [HandEyeSample.from_observation(c.T_base_tcp, c.observation) for c in used]
    if len(samples) < cal.min_poses:
        why = "; ".join(f"pose {c.index}: {c.skipped}" for c in captures if c.skipped)
        raise HandEyeError("too_few_poses", f"the board was seen in {len(samples)} of {len(captures)} poses, "
                           f"calibration.min_poses = {cal.min_poses} needed ({why or 'no pose skipped'}); fix the "
                           "reasons above (board in view, reachable poses) or capture more poses (--poses)")
    result = solve_eye_to_hand(samples, limits_of(cal), cal.method, intrinsics=intrinsics, refine=cal.refine,
                               labels=[c.index for c in used], board_point=board_spec(cal).center)
    return result, samples


def calibrate(backend: Backend, cfg: CellConfig, n_poses: int | None = None, targets: list[np.ndarray] | None = None,
              echo: Callable[[str], None] = print) -> CalibrationRun:
    """The whole procedure on a connected backend; a :class:`HandEyeError` from the solver comes back in the
    run's ``error`` (with its partial result for residuals_too_high), anything else is raised."""
    cal = cfg.calibration
    targets = calibration_poses(cal, n_poses) if targets is None else list(targets)
    if len(targets) < cal.min_poses:
        raise HandEyeError("too_few_poses", f"{len(targets)} poses asked for, calibration.min_poses = "
                           f"{cal.min_poses} needed; pass --poses {max(cal.min_poses, cal.poses)} or more")
    world = getattr(backend, "world", None)
    truth = np.array(world.T_base_camera) if world is not None else None   # a simulator's camera pose
    captures = collect(backend, cfg, targets, echo)
    seen = [c.intrinsics for c in captures if c.observation is not None]
    intr = seen[0] if seen else None
    size = (intr.width, intr.height) if intr is not None else (0, 0)
    if any(k != intr for k in seen):
        raise CameraError("the camera's intrinsics changed during calibration; keep one colour stream profile "
                          "for the whole run and calibrate again")
    try:
        result, samples = solve(captures, cfg, intr)
    except HandEyeError as err:
        return CalibrationRun(tuple(captures), getattr(err, "result", None), err, truth, size)
    return CalibrationRun(tuple(captures), result, None, truth, size, tuple(samples))


# ------------------------------------------------------------------------------------------------------ output
def format_run(run: CalibrationRun) -> str:
    lines = []
    r = run.result
    if r is not None:
        lines.append(f"solved from {r.poses} poses ({r.method}{', refined on the corners' if r.refined else ''}, "
                     f"{run.image_size[0]}x{run.image_size[1]} colour)")
        lines.append("pose  translation  rotation  reprojection")
        for res in r.residuals:
            px = f"{res.reprojection_px:9.2f} px" if res.reprojection_px is not None else "        -"
            lines.append(f"{res.index:4d}  {res.translation_mm:8.2f} mm  {res.rotation_deg:6.3f} deg  {px}")
        lines.append(f"rms   {r.rms_translation_mm:8.2f} mm  {r.rms_rotation_deg:6.3f} deg   "
                     f"(max {r.max_translation_mm:.2f} mm, {r.max_rotation_deg:.3f} deg)")
        lines.append("T_base_camera =")
        lines.extend("  " + "  ".join(f"{v:10.6f}" for v in row) for row in r.T_base_camera)
        lines.append("T_tcp_board =")
        lines.extend("  " + "  ".join(f"{v:10.6f}" for v in row) for row in r.T_tcp_board)
        if run.T_base_camera_truth is not None:
            t, a = transform_error(run.T_base_camera_truth, r.T_base_camera)
            lines.append(f"sim truth: the solved camera pose is {t * 1000:.2f} mm and {a:.3f} deg from the sim camera's")
    skipped = [c for c in run.captures if c.skipped]
    if skipped:
        lines.append(f"skipped poses: {', '.join(str(c.index) for c in skipped)}")
    if run.error is not None:
        lines.append(f"rejected ({run.error.reason}): {run.error}")
    return "\n".join(lines)


def write_camera_pose(path: Path, T_base_camera: np.ndarray) -> None:
    """Set ``camera.T_base_camera`` in the TOML file ``path``, keeping everything else in it (comments, order,
    other sections) as it was; the file is validated again after writing."""
    import tomlkit

    path = Path(path)
    try:
        doc = tomlkit.parse(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"config file {path} does not exist; --write needs an existing --config file") from None
    except tomlkit.exceptions.ParseError as err:
        raise ConfigError(f"config file {path} is not valid TOML: {err}; fix it before --write") from None
    if "camera" not in doc:
        doc["camera"] = tomlkit.table()
    arr = tomlkit.array()
    for row in np.asarray(T_base_camera, dtype=float):
        arr.append([round(float(v), 7) + 0.0 for v in row])
    arr.multiline(True)
    doc["camera"]["T_base_camera"] = arr
    tmp = path.with_name(path.name + ".calibrate.tmp")
    tmp.write_text(tomlkit.dumps(doc))
    tmp.replace(path)
    load_config(path)  # what was written must load


# ------------------------------------------------------------------------------------------------------ command
#: The options and the config field each sets (after --set; an option given wins).
CALIBRATE_FLAGS = (ConfigFlag("backend", "backend"), ConfigFlag("poses", "calibration.poses"))


def build_config(args: argparse.Namespace) -> CellConfig:
    """The file (``--config``), ``--set``, the flags of :data:`CALIBRATE_FLAGS`; in sim, an empty bin and no
    depth noise."""
    from cell.config import flag_overrides, flags_from_overrides, parse_overrides, set_fields

    overrides = parse_overrides(getattr(args, "set", None))
    flags_from_overrides(args, getattr(args, "given_options", set()), CALIBRATE_FLAGS, overrides)
    data = load_config(args.config).model_dump()
    set_fields(data, overrides)
    set_fields(data, flag_overrides(args, CALIBRATE_FLAGS))
    if data["backend"] == "sim":
        data["sim"]["objects"] = 0  # an empty bin: nothing for the board to hit or hide behind
        data["camera"]["depth_noise"] = False  # calibration reads colour only
    return parse_config(data, "command line")


def build_parser() -> argparse.ArgumentParser:
    from cell.cli_style import add_set, parser

    p = parser("python -m cell.calibrate", __doc__.splitlines()[0])
    p.add_argument("--backend", choices=("sim", "real"), default=None,
                   help="sim: the pybullet twin; real: the devices of --config (default: the config's backend, sim "
                        "without a config)")
    p.add_argument("--config", type=Path, default=None, help="TOML config file (see cell.example.toml; default: "
                                                             "the built-in defaults)")
    p.add_argument("--poses", type=int, default=None, help="number of poses (default: the config's "
                                                           "calibration.poses)")
    p.add_argument("--write", action="store_true", help="write camera.T_base_camera into the --config file")
    p.add_argument("--board-image", type=Path, default=None, metavar="PNG",
                   help="only write the configured board as a printable image (no robot moves) and exit")
    p.add_argument("--dpi", type=int, default=300, help="resolution of --board-image (print at 100%% scale)")
    add_set(p)
    return p


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The parsed options; ``given_options``: the destinations the command line gave."""
    from cell.cli_style import check_at_least, parse_given

    p = build_parser()
    args, given = parse_given(p, argv)
    args.given_options = given
    check_at_least(p, args, 1, "--poses")
    return args


def write_board_image(path: Path, cal: CalibrationConfig, dpi: int = 300) -> tuple[int, int]:
    """The board at print scale (``dpi``), with a white margin of half a square; returns its size in pixels."""
    import cv2

    if not 72 <= dpi <= 2400:
        raise ConfigError(f"--dpi {dpi} is not a print resolution; use 72 to 2400 (300 is usual)")
    spec = board_spec(cal)
    px = int(round(spec.square_length / 0.0254 * dpi))
    img = spec.image(px, px // 2)
    path = Path(path)
    if path.suffix.lower() not in (".png", ".tif", ".tiff", ".bmp"):
        raise ConfigError(f"--board-image {path} should be a lossless image (.png); JPEG blurs the marker edges")
    if not cv2.imwrite(str(path), img):
        raise ConfigError(f"could not write {path}; check that its folder exists and is writable")
    return img.shape[1], img.shape[0]


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    backend = None
    board = None
    try:
        if args.write and args.config is None:
            raise ConfigError("--write needs --config FILE: the TOML file to store camera.T_base_camera in")
        cfg = build_config(args)
        if args.board_image is not None:
            w, h = write_board_image(args.board_image, cfg.calibration, args.dpi)
            spec = board_spec(cfg.calibration)
            print(f"wrote {args.board_image}: {w}x{h} px at {args.dpi} dpi = {w / args.dpi * 25.4:.1f} x "
                  f"{h / args.dpi * 25.4:.1f} mm; print at 100 % and check that a square measures "
                  f"{spec.square_length * 1000:.1f} mm (set calibration.square_length/marker_length to what you measure)")
            return 0
        if cfg.calibration.poses < cfg.calibration.min_poses:
            raise HandEyeError("too_few_poses", f"{cfg.calibration.poses} poses asked for, calibration.min_poses = "
                               f"{cfg.calibration.min_poses} needed; pass --poses {cfg.calibration.min_poses} or more")
        from cell.factory import make_backend

        backend = make_backend(cfg)
        _uncalibrated_camera(backend, cfg)
        if backend.kind == "sim":
            from sim_backend.charuco import attach_board

            board = attach_board(backend.world, board_spec(cfg.calibration), cfg.gripper.d,
                                 cfg.calibration.sim_board_offset)
        backend.connect()
        run = calibrate(backend, cfg)
        print(format_run(run))
        if board is not None and run.result is not None:
            t, a = transform_error(board.T_tcp_board, run.result.T_tcp_board)
            print(f"sim truth: the solved board mount is {t * 1000:.2f} mm and {a:.3f} deg from the sim's")
        if run.error is not None:
            print("nothing written: fix the reason above and run again", file=sys.stderr)
            return 2
        if args.write:
            write_camera_pose(args.config, run.result.T_base_camera)
            print(f"wrote camera.T_base_camera to {args.config}")
        return 0
    except KeyboardInterrupt:
        print("\ninterrupted: the arm was stopped", file=sys.stderr)
        return 130
    except CellError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    finally:
        if backend is not None:
            backend.close()


if __name__ == "__main__":
    sys.exit(main())
