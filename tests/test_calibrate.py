"""Eye-to-hand calibration (cell/handeye.py, cell/calibrate.py, sim_backend/charuco.py): the sim camera's true pose
comes back within 2 mm / 0.2 deg, and bad data is refused with its reason."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cell.calibrate import _capture, board_spec, calibration_poses, collect, main, solve, write_camera_pose
from cell.config import CellConfig, load_config
from cell.errors import ConfigError
from cell.handeye import (BoardSpec, HandEyeError, HandEyeLimits, HandEyeSample, check_motion, detect_board,
                          solve_eye_to_hand, transform_error)
from cell.safety import SafeArm, Workspace
from cell.types import CameraIntrinsics
from planning import kinematics


def _pose(rotvec_deg, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    T[:3, 3] = t
    return T


#: A camera that is not where the nominal set-up puts it: tilted about three axes and shifted.
NOMINAL = np.array([[1.0, 0, 0, 0.70], [0, -1.0, 0, 0.0], [0, 0, -1.0, 1.0], [0, 0, 0, 1.0]])
TRUE_CAMERA = NOMINAL @ _pose([1.5, -2.0, 3.0], [0.012, -0.008, -0.015])


# ------------------------------------------------------------------------------------------------ no sim needed
def _synthetic(n=10):
    cfg = CellConfig()
    T_tcp_board = _pose([180.0, 0.0, 0.0], [-0.12, 0.09, 0.02])
    samples = []
    for T in calibration_poses(cfg.calibration, n):
        T_camera_board = np.linalg.inv(TRUE_CAMERA) @ T @ T_tcp_board
        samples.append(HandEyeSample(T, T_camera_board))
    return samples, T_tcp_board


def test_solver_recovers_both_unknowns_from_exact_data():
    samples, T_tcp_board = _synthetic()
    res = solve_eye_to_hand(samples, HandEyeLimits(), refine=False)
    t, r = transform_error(TRUE_CAMERA, res.T_base_camera)
    assert t < 1e-6 and r < 1e-5
    t, r = transform_error(T_tcp_board, res.T_tcp_board)
    assert t < 1e-6 and r < 1e-5
    assert res.max_translation_mm < 1e-3 and res.max_rotation_deg < 1e-3 and len(res.residuals) == 10


def test_too_few_poses_are_refused():
    samples, _ = _synthetic(4)
    with pytest.raises(HandEyeError) as e:
        solve_eye_to_hand(samples, HandEyeLimits(min_poses=6))
    assert e.value.reason == "too_few_poses" and "--poses" in str(e.value)


def test_cli_refuses_fewer_poses_than_the_minimum_before_moving(capsys):
    assert main(["--backend", "sim", "--poses", "3"]) == 2
    err = capsys.readouterr().err
    assert "3 poses" in err and "min_poses" in err


def test_pure_translations_and_one_axis_rotations_are_degenerate():
    samples, T_tcp_board = _synthetic()
    R0 = samples[0].T_base_tcp[:3, :3]
    shifted = []
    for k, s in enumerate(samples[:8]):  # one orientation, eight positions: pure translations
        T = s.T_base_tcp.copy()
        T[:3, :3] = R0
        shifted.append(HandEyeSample(T, np.linalg.inv(TRUE_CAMERA) @ T @ T_tcp_board))
    with pytest.raises(HandEyeError) as e:
        solve_eye_to_hand(shifted, HandEyeLimits())
    assert e.value.reason == "degenerate_motion" and "two different axes" in str(e.value)
    one_axis = [_pose([0.0, 0.0, 10.0 * k], [0.7, 0.01 * k, 0.45]) for k in range(8)]
    with pytest.raises(HandEyeError) as e:
        check_motion(one_axis, HandEyeLimits())
    assert e.value.reason == "degenerate_motion" and "second axis" in str(e.value)


def test_a_pose_that_breaks_the_loop_is_named():
    samples, T_tcp_board = _synthetic()
    bad = samples[3].T_base_tcp.copy()
    bad[:3, 3] += [0.02, 0.0, 0.0]  # the robot reported 2 cm off for pose 3 (e.g. the board slipped)
    samples[3] = HandEyeSample(bad, samples[3].T_camera_board)
    with pytest.raises(HandEyeError) as e:
        solve_eye_to_hand(samples, HandEyeLimits(max_translation_mm=5.0))
    assert e.value.reason == "residuals_too_high" and e.value.pose == 3 and "pose 3" in str(e.value)
    assert e.value.result.max_translation_mm > 5.0
    # Named by the caller's pose numbers (the command's, which count skipped poses too).
    with pytest.raises(HandEyeError) as e:
        solve_eye_to_hand(samples, HandEyeLimits(max_translation_mm=5.0), labels=list(range(10, 20)))
    assert e.value.pose == 13 and "pose 13 does not close" in str(e.value)
    assert [r.index for r in e.value.result.residuals] == list(range(10, 20))


def _board_view(spec: BoardSpec, K: np.ndarray, T_camera_board: np.ndarray, size=(640, 480)) -> np.ndarray:
    """A perspective picture of the board (a plane homography of its printed image) on a grey background."""
    px = 100
    margin = px // 2
    img = spec.image(px, margin)
    s = spec.square_length / px  # metres per texture pixel; texture (u, v) -> board (u s - m, v s - m)
    A = np.array([[s, 0, -margin * s], [0, s, -margin * s], [0, 0, 1.0]])
    H = K @ np.column_stack([T_camera_board[:3, 0], T_camera_board[:3, 1], T_camera_board[:3, 3]]) @ A
    out = cv2.warpPerspective(img, H, size, flags=cv2.INTER_AREA, borderValue=128)
    return np.repeat(out[..., None], 3, axis=2)


def test_detection_finds_the_board_pose_and_refuses_images_without_it():
    spec = board_spec(CellConfig().calibration)
    intr = CameraIntrinsics(640, 480, 457.0, 457.0, 319.5, 239.5)
    T = _pose([-20.0, 15.0, 10.0], [-0.12, -0.08, 0.55])
    obs = detect_board(_board_view(spec, intr.K, T), intr, spec)
    t, r = transform_error(T, obs.T_camera_board)
    assert obs.corners == spec.corner_count and t < 0.002 and r < 0.5
    with pytest.raises(HandEyeError) as e:
        detect_board(np.full((480, 640, 3), 128, np.uint8), intr, spec, pose=4)
    assert e.value.reason == "board_not_seen" and e.value.pose == 4 and "view" in str(e.value)
    far = _pose([-20.0, 15.0, 10.0], [0.30, 0.15, 0.55])  # only a corner of the board left in the image
    with pytest.raises(HandEyeError) as e:
        detect_board(_board_view(spec, intr.K, far), intr, spec, min_corners=8)
    assert e.value.reason == "too_few_corners" and "of the board's 24 ChArUco corners" in str(e.value)


def test_poses_are_reachable_safe_and_span_two_axes():
    cfg = CellConfig()
    ws = Workspace.from_config(cfg)
    poses = calibration_poses(cfg.calibration)
    assert len(poses) == cfg.calibration.poses
    inv_tcp = np.linalg.inv(kinematics.T_flange_tcp(cfg.gripper.d))
    q = np.asarray(cfg.motion.home_joints)
    for T in poses:
        q = kinematics.ik(T @ inv_tcp, q, np.asarray(cfg.motion.joint_lower), np.asarray(cfg.motion.joint_upper))
        assert q is not None
        ws.check_joints(q)
        assert T[2, 2] > math.cos(math.radians(cfg.calibration.tilt_deg + 1e-6))  # tool z points up
    check_motion(poses, HandEyeLimits())  # does not raise


def test_write_keeps_the_rest_of_the_file(tmp_path):
    p = tmp_path / "cell.toml"
    p.write_text('backend = "sim"  # keep me\n\n[camera]\nwidth = 640\n# a comment\n\n[bin]\nwall_height = 0.2\n')
    write_camera_pose(p, TRUE_CAMERA)
    text = p.read_text()
    assert "# keep me" in text and "# a comment" in text and "wall_height = 0.2" in text
    cfg = load_config(p)
    np.testing.assert_allclose(cfg.camera.T_base_camera, TRUE_CAMERA, atol=1e-6)
    assert cfg.bin.wall_height == 0.2
    q = tmp_path / "bare.toml"
    q.write_text("[sim]\nobjects = 3\n")
    write_camera_pose(q, NOMINAL)
    assert load_config(q).camera.T_base_camera is not None and load_config(q).sim.objects == 3


def test_an_uncalibrated_camera_is_read_without_its_pose():
    """The RealSense camera refuses ``capture()`` until camera.T_base_camera exists; calibration reads its
    ``capture_uncalibrated()`` instead (colour and intrinsics are all it needs)."""

    class Uncalibrated:
        def capture(self, timeout_s=2.0):
            raise ConfigError("camera.T_base_camera is not set")

        def capture_uncalibrated(self, timeout_s=2.0):
            return ("frame", timeout_s)

    class Plain:
        def capture(self, timeout_s=2.0):
            return ("plain", timeout_s)

    assert _capture(Uncalibrated(), 1.5) == ("frame", 1.5)
    assert _capture(Plain(), 0.5) == ("plain", 0.5)


def test_board_image_prints_at_scale_and_is_detectable(tmp_path, capsys):
    png = tmp_path / "board.png"
    assert main(["--board-image", str(png), "--dpi", "200"]) == 0
    img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
    cal = CellConfig().calibration
    px = round(cal.square_length / 0.0254 * 200)  # pixels per square at 200 dpi
    assert img.shape == ((cal.squares_y + 1) * px, (cal.squares_x + 1) * px)
    spec = board_spec(cal)
    det = cv2.aruco.CharucoDetector(spec.cv_board())
    _, ids, _, _ = det.detectBoard(img)
    assert ids is not None and len(ids) == spec.corner_count
    assert "print at 100 %" in capsys.readouterr().out
    assert main(["--board-image", str(tmp_path / "board.jpg")]) == 2


# ------------------------------------------------------------------------------------------------------- sim
@pytest.mark.sim
def test_cli_calibrates_the_sim_camera_within_2mm_and_0_2deg(tmp_path, monkeypatch, capsys):
    """The whole command on the sim: a camera 2-3 deg and 1-2 cm off its nominal pose is found, and --write
    stores it in the config."""
    import sim_backend.world

    monkeypatch.setattr(sim_backend.world, "camera_pose_above", lambda b, h: TRUE_CAMERA.copy())
    cfg_path = tmp_path / "cell.toml"
    cfg_path.write_text("# my cell\n[camera]\nwidth = 640\nheight = 480\n")
    assert main(["--backend", "sim", "--config", str(cfg_path), "--poses", "10", "--write"]) == 0
    out = capsys.readouterr().out
    assert out.count("board seen") == 10 and "rms" in out
    T = np.asarray(load_config(cfg_path).camera.T_base_camera)
    t, r = transform_error(TRUE_CAMERA, T)
    assert t < 0.002 and r < 0.2, f"{t * 1000:.2f} mm, {r:.3f} deg from the sim camera"
    assert "# my cell" in cfg_path.read_text()


@pytest.fixture(scope="module")
def sim():
    from cell.factory import make_backend
    from sim_backend.charuco import attach_board

    cfg = CellConfig().with_overrides(sim={"objects": 0})
    be = make_backend(cfg)
    board = attach_board(be.world, board_spec(cfg.calibration), cfg.gripper.d, cfg.calibration.sim_board_offset)
    yield cfg, be, board
    board.detach(be.world)
    assert board._hook not in be.world.step_hooks.hooks
    be.world.close()


@pytest.mark.sim
def test_unseen_occluded_and_refused_poses_are_skipped_with_reasons(sim):
    cfg, be, _ = sim
    assert isinstance(be.arm, SafeArm)
    w = be.world
    centre = calibration_poses(cfg.calibration, 1)[0]
    outside = centre.copy()
    outside[1, 3] = 0.40  # beside the camera's field of view at this height
    below = centre.copy()
    below[2, 3] = -0.02   # below the bin floor: the safety check refuses it
    # An opaque plate between the camera and the board at the centre pose.
    pb = w.pb
    vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[0.2, 0.15, 0.002], rgbaColor=[0.3, 0.3, 0.3, 1],
                               physicsClientId=w.client)
    plate = pb.createMultiBody(0, -1, vis, (centre[:3, 3] + [0, 0, 0.15]).tolist(), physicsClientId=w.client)
    try:
        caps = collect(be, cfg, [outside, below, centre], echo=lambda s: None)
    finally:
        pb.removeBody(plate, physicsClientId=w.client)
    assert [c.observation for c in caps] == [None, None, None]
    assert caps[0].skipped.startswith("board_not_seen")
    assert caps[1].skipped.startswith("refused by the safety check") and caps[1].T_base_tcp is None
    assert caps[2].skipped.startswith("board_not_seen")
    with pytest.raises(HandEyeError) as e:
        solve(caps, cfg, w.intrinsics)
    assert e.value.reason == "too_few_poses" and "pose 0: board_not_seen" in str(e.value)
    np.testing.assert_allclose(be.arm.state().joints, cfg.motion.home_joints, atol=0.02)  # back home


@pytest.mark.sim
def test_pure_translations_in_the_sim_are_refused_as_degenerate(sim):
    cfg, be, _ = sim
    base = calibration_poses(cfg.calibration, 1)[0]
    targets = []
    for dx, dy, dz in [(0, 0, 0), (0.05, 0, 0), (0, 0.05, 0), (-0.05, 0, 0.03), (0, -0.05, -0.03), (0.04, 0.04, 0)]:
        T = base.copy()
        T[:3, 3] += [dx, dy, dz]
        targets.append(T)
    caps = collect(be, cfg, targets, echo=lambda s: None)
    assert all(c.observation is not None for c in caps)  # the board is seen every time ...
    with pytest.raises(HandEyeError) as e:
        solve(caps, cfg, be.world.intrinsics)
    assert e.value.reason == "degenerate_motion"   # ... but the motion fixes nothing


# ---------------------------------------------------------------------------------------- real backend, emulated
@pytest.mark.emulated
@pytest.mark.slow
def test_calibration_on_the_real_backend_against_the_emulators(tmp_path, capsys):
    """The command with ``--backend real``: URArm (ur-rtde clients) against the UR controller emulator, an OnRobot
    gripper emulator, and the RealSense camera (pyrealsense2 playback, no T_base_camera yet) playing a recording
    of what the camera at TRUE_CAMERA sees with the board at each pose, in the order the command visits them."""
    from cell.real.recording import write_recording
    from sim_backend.backend import make_sim_backend
    from sim_backend.charuco import attach_board, set_camera_pose
    from tests.emulators.onrobot_modbus import RGEmulator
    from tests.emulators.ur_controller import URControllerEmulator

    ur_host, rg_host, rg_port = "127.0.0.74", "127.0.0.75", 15034
    cfg = CellConfig().with_overrides(sim={"objects": 0}, camera={"depth_noise": False},
                                      calibration={"poses": 10, "speed": 1.5, "settle_s": 0.0})
    sim_be = make_sim_backend(cfg)
    try:
        board = attach_board(sim_be.world, board_spec(cfg.calibration), cfg.gripper.d,
                             cfg.calibration.sim_board_offset)
        set_camera_pose(sim_be.world, TRUE_CAMERA)
        inv_tcp = np.linalg.inv(kinematics.T_flange_tcp(cfg.gripper.d))
        q = np.asarray(cfg.motion.home_joints)
        frames = []
        for T in calibration_poses(cfg.calibration):
            q = kinematics.ik(T @ inv_tcp, q, np.asarray(cfg.motion.joint_lower), np.asarray(cfg.motion.joint_upper))
            sim_be.world.set_joints(q)
            board._hook()  # the board to the flange, without stepping the physics
            frames.append(sim_be.camera.capture())
    finally:
        sim_be.world.close()
    rec = write_recording(tmp_path / "board.db3", frames, sidecar=False)
    cfg_file = tmp_path / "cell.toml"
    cfg_file.write_text(
        f'backend = "real"  # the cell\n[robot]\nhost = "{ur_host}"\nfrequency = 125.0\n'
        f'[gripper]\nmodel = "onrobot_rg2"\nhost = "{rg_host}"\nport = {rg_port}\n'
        f'[camera]\nrecording = "{rec}"\n[calibration]\nposes = 10\nspeed = 1.5\nsettle_s = 0.0\n')
    with URControllerEmulator(ur_host) as ur, RGEmulator(rg_host, rg_port, model="rg2"):
        code = main(["--config", str(cfg_file), "--write"])
        moves = sum(entry.startswith("move") for entry in ur.report()["log"])
    out = capsys.readouterr()
    assert code == 0, out.out + out.err
    assert out.out.count("board seen") == 10 and "sim truth" not in out.out
    assert moves >= 11  # ten poses and home, each through the emulated controller
    t, r = transform_error(TRUE_CAMERA, np.asarray(load_config(cfg_file).camera.T_base_camera))
    assert t < 0.002 and r < 0.2, f"{t * 1000:.2f} mm, {r:.3f} deg"
    assert "# the cell" in cfg_file.read_text()
