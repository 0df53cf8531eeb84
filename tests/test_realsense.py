"""The RealSense camera backend through the unmodified pyrealsense2: sim frames (``sim_backend.recording``)
recorded at test time with a software device (``cell.real.recording``) and played back through
:class:`RealSenseCamera` (rs.align included), and the live path, which finds no camera on this machine."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from scipy.spatial import cKDTree

from cell.config import CellConfig, parse_config
from cell.errors import CameraError, ConfigError, InputError
from cell.real import recording
from cell.real.realsense import RealSenseCamera, check_sdk_supports, sdk_version, sidecar_path
from cell.types import RGBDFrame
from perception.cloud import depth_to_points
from sim_backend import recording as sim_recording

pytestmark = [pytest.mark.emulated, pytest.mark.sim]

UNITS = recording.DEFAULT_DEPTH_UNITS
T_CELL = [[1.0, 0, 0, 0.7], [0, -1.0, 0, 0], [0, 0, -1.0, 1.0], [0, 0, 0, 1]]


@pytest.fixture(scope="module")
def sim_frames() -> list[RGBDFrame]:
    # The sim camera as a run sees it: 640x480, the ToF-like noise model, fresh noise per capture.
    return sim_recording.render_sim_frames(objects=3, seed=2, frames=2)


@pytest.fixture(scope="module")
def rec(sim_frames, tmp_path_factory):
    return recording.write_recording(tmp_path_factory.mktemp("rs") / "scene.db3", sim_frames,
                                     source={"kind": "sim", "seed": 2})


def camera(path, **cam) -> RealSenseCamera:
    return RealSenseCamera(CellConfig().with_overrides(camera={"recording": str(path), **cam}))


def same_pixel(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(a - b) <= UNITS / 2 + 1e-6


def test_playback_gives_the_sim_frames_back(sim_frames, rec):
    cam = camera(rec)
    try:
        cam.connect()
        info = cam.info()
        assert info["source"] == "recording" and info["sdk"].startswith("pyrealsense2 2.")
        assert info["model"] == recording.DEVICE_NAME and info["serial"] == "binpick-sim"
        assert info["pose"] == "sidecar" and "not applied" in info["preset"]
        for n, sim in enumerate(sim_frames):
            got = cam.capture()
            k, ks = got.intrinsics, sim.intrinsics
            assert (k.width, k.height) == (ks.width, ks.height) == (640, 480)
            np.testing.assert_allclose([k.fx, k.fy, k.cx, k.cy], [ks.fx, ks.fy, ks.cx, ks.cy], rtol=1e-6)
            np.testing.assert_array_equal(got.T_base_camera, sim.T_base_camera)
            assert got.stamp_s == pytest.approx(n / 30, abs=1e-6)
            # Colour is the reference of the alignment: it comes back untouched (RGB order kept).
            np.testing.assert_array_equal(got.color, sim.color)

            # Depth is z16 in depth units and went through rs.align (depth -> colour). With identical streams
            # the SDK's rounding of the pixel edges still moves some values by one pixel and leaves a few holes.
            d, ds = got.depth, sim.depth
            seen = ds > 0
            assert same_pixel(d, ds)[seen].mean() > 0.9
            holes = (d == 0) & seen
            assert holes.mean() < 0.05
            pad = np.pad(ds, 1, mode="edge")
            near = np.zeros_like(seen)
            for dy in range(3):
                for dx in range(3):
                    near |= same_pixel(d, pad[dy:dy + 480, dx:dx + 640])
            assert near[d > 0].all(), "every replayed depth is a sim depth of that pixel or a neighbour"

            # The clouds agree to within about a pixel's footprint (2-3 mm at 1-1.3 m).
            pts, _ = depth_to_points(d, k, got.T_base_camera)
            ref, _ = depth_to_points(ds, ks, sim.T_base_camera)
            assert len(pts) > 0.95 * len(ref)
            rng = np.random.default_rng(n)
            for a, b in ((pts, ref), (ref, pts)):
                dist = cKDTree(b).query(a[rng.choice(len(a), 30000, replace=False)])[0]
                assert np.median(dist) < 1e-4 and np.percentile(dist, 99) < 0.0035
        with pytest.raises(CameraError, match="recording ended"):
            cam.capture()
    finally:
        cam.disconnect()
        cam.disconnect()  # safe twice


def test_loop_recording_plays_from_the_start_again(sim_frames, rec):
    cam = camera(rec, loop_recording=True)
    try:
        frames = [cam.capture() for _ in range(len(sim_frames) + 1)]
    finally:
        cam.disconnect()
    again = frames[-1].depth
    # The two sim captures differ only by their noise: the looped frame is capture 0's, not capture 1's.
    assert same_pixel(again, sim_frames[0].depth).mean() > 0.9
    assert same_pixel(again, sim_frames[1].depth).mean() < 0.5


class _StalledPipeline:
    """The SDK's pipeline as a stalled USB stream leaves it: every wait for a frameset comes back empty.
    (Pausing a non-real-time playback mid-stream would stall it too, but that is fragile in librealsense itself,
    realsenseai/librealsense#12518, and a crash there takes the whole test process with it.)"""

    def __init__(self, pipe):
        self._pipe = pipe

    def try_wait_for_frames(self, timeout_ms: int):
        time.sleep(timeout_ms / 1000)
        return False, None

    def __getattr__(self, name):
        return getattr(self._pipe, name)


def test_no_frame_within_the_timeout_is_a_camera_error(sim_frames, rec):
    cam = camera(rec, loop_recording=True)  # looping: the file never ends
    try:
        cam.connect()
        assert cam.capture().depth.shape == (480, 640)
        live = cam._pipe
        cam._pipe = _StalledPipeline(live)
        t0 = time.monotonic()
        with pytest.raises(CameraError, match=r"no frame from .*scene.db3 within 0.20 s"):
            cam.capture(timeout_s=0.2)
        assert 0.2 <= time.monotonic() - t0 < 2.0
        cam._pipe = live
        assert cam.capture().depth.shape == (480, 640)  # and it reads again once frames come
    finally:
        cam.disconnect()


def test_sidecar_holds_the_pose_and_provenance(sim_frames, rec):
    meta = json.loads(sidecar_path(rec).read_text())
    assert meta["frames"] == len(sim_frames) and meta["depth_units"] == UNITS
    assert meta["source"] == {"kind": "sim", "seed": 2}
    np.testing.assert_array_equal(meta["T_base_camera"], sim_frames[0].T_base_camera)


def test_recording_without_sidecar_needs_the_configured_pose(sim_frames, tmp_path):
    path = recording.write_recording(tmp_path / "bare.db3", sim_frames[:1], sidecar=False)
    assert not sidecar_path(path).exists()
    with pytest.raises(ConfigError, match="T_base_camera"):
        camera(path).connect()
    cam = camera(path, T_base_camera=T_CELL)
    try:
        frame = cam.capture()
    finally:
        cam.disconnect()
    np.testing.assert_array_equal(frame.T_base_camera, np.asarray(T_CELL))
    assert cam.info()["pose"] == "config"


def test_live_camera_that_is_not_there_is_named():
    # No camera is connected to this machine: the real SDK really finds none.
    cfg = CellConfig().with_overrides(camera={"serial": "123456789012", "T_base_camera": T_CELL})
    with pytest.raises(CameraError) as err:
        RealSenseCamera(cfg).connect()
    msg = str(err.value)
    assert "123456789012" in msg and "serials present: none" in msg
    assert "2.53.1.4623" in msg  # an L515 is invisible to this SDK: the message says how to install for it
    with pytest.raises(CameraError, match="no RealSense camera connected"):
        RealSenseCamera(CellConfig().with_overrides(camera={"T_base_camera": T_CELL})).capture()


def test_live_camera_without_calibration_asks_for_it():
    with pytest.raises(ConfigError, match="python -m cell.calibrate"):
        RealSenseCamera(CellConfig()).connect()


def test_bad_recording_paths_give_clear_errors(tmp_path):
    missing = tmp_path / "nowhere.db3"
    with pytest.raises(ConfigError, match="nowhere.db3.*does not exist"):
        camera(missing).connect()
    with pytest.raises(ConfigError, match="not a RealSense recording"):
        camera(tmp_path / "scene.mp4")
    junk = tmp_path / "junk.db3"
    junk.write_text("not a recording\n")
    with pytest.raises(CameraError, match="junk.db3 cannot be played"):
        camera(junk, T_base_camera=T_CELL).connect()


def test_l515_needs_the_last_sdk_that_drives_it():
    with pytest.raises(CameraError, match=r"pyrealsense2==2\.53\.1\.4623.*\.\[l515\]|\.\[l515\].*2\.53\.1\.4623"):
        check_sdk_supports("Intel RealSense L515", "L500", (2, 59, 1))
    check_sdk_supports("Intel RealSense L515", "L500", (2, 53, 1))
    check_sdk_supports("Intel RealSense D435", "D400", (2, 59, 1))
    import pyrealsense2 as rs

    assert sdk_version(rs) == tuple(int(p) for p in rs.__version__.split(".")[:3])


def test_write_recording_refuses_what_it_cannot_record(sim_frames, tmp_path):
    f = sim_frames[0]
    with pytest.raises(InputError, match=r"\.db3"):
        recording.write_recording(tmp_path / "x.bag", [f])
    far = RGBDFrame(color=f.color, depth=np.full_like(f.depth, 20.0), intrinsics=f.intrinsics,
                    T_base_camera=f.T_base_camera, stamp_s=0.0)
    with pytest.raises(InputError, match="does not fit z16"):
        recording.write_recording(tmp_path / "far.db3", [far])
    moved = np.array(f.T_base_camera)
    moved[0, 3] += 0.1
    other = RGBDFrame(color=f.color, depth=f.depth, intrinsics=f.intrinsics, T_base_camera=moved, stamp_s=0.0)
    with pytest.raises(InputError, match="T_base_camera"):
        recording.write_recording(tmp_path / "two.db3", [f, other])
    assert not (tmp_path / "far.db3").exists() and not (tmp_path / "two.db3").exists()
    assert recording.record_suffix((2, 53, 1)) == ".bag"  # the L515's SDK writes ROS1 bags
    z = recording.quantise_depth(np.array([[0.0, np.nan, 1.0, 1.00013]]), UNITS)
    np.testing.assert_array_equal(z, [[0, 0, 4000, 4001]])


def test_command_records_a_sim_scene_that_plays_back(tmp_path, capsys):
    out = tmp_path / "cli" / "scene.db3"
    rc = sim_recording.main(["--objects", "1", "--seed", "4", "--frames", "1", "--out", str(out), "--no-depth-noise"])
    assert rc == 0 and "wrote" in capsys.readouterr().out
    meta = json.loads(sidecar_path(out).read_text())
    assert meta["source"]["seed"] == 4 and meta["source"]["objects"] == 1 and meta["source"]["depth_noise"] is False
    cam = camera(out)
    try:
        frame = cam.capture()
        with pytest.raises(CameraError, match="recording ended"):
            cam.capture()
    finally:
        cam.disconnect()
    # Noise-free sim depth, seen straight down: most of the bin's middle is its floor, 1 m below the camera.
    assert np.median(frame.depth[190:290, 220:420]) == pytest.approx(1.0, abs=0.002)
    assert sim_recording.main(["--frames", "0", "--out", str(tmp_path / "n.db3")]) == 2


def test_camera_config_fields_are_checked():
    assert CellConfig().camera.preset == "auto"
    assert parse_config({"camera": {"preset": "high_accuracy", "fps": 15}}).camera.fps == 15
    with pytest.raises(ConfigError, match="camera.preset"):
        parse_config({"camera": {"preset": "very_fast"}})
    with pytest.raises(ConfigError, match="camera.fps"):
        parse_config({"camera": {"fps": 25}})
