"""RealSense recordings of our own frames, so the real camera backend can be driven without a camera.

:func:`write_recording` builds an ``rs.software_device`` with a z16 depth sensor and an rgb8 colour sensor
(the frames' pinhole intrinsics on both, ``depth_units`` on the depth sensor, identity depth-to-colour
extrinsics: our frames are already aligned), injects each :class:`~cell.types.RGBDFrame` and records it with
``rs.recorder``. pyrealsense2 2.59 writes only ROS2 sqlite ``.db3`` files. Depth is quantised to z16 in
``depth_units`` (default 0.25 mm, an L515's unit; 0 = no return). Next to ``FILE.db3`` a sidecar
``FILE.db3.json`` keeps what a RealSense file cannot: ``T_base_camera`` (the frames' pose in the robot base),
plus the intrinsics, depth units, frame stamps and where the frames came from.

:mod:`sim_backend.recording` renders a seeded sim scene and records it with :func:`write_recording`
(``python -m sim_backend.recording --out scene.db3``); ``camera.recording = "scene.db3"`` with ``--backend real``
(or :class:`cell.real.realsense.RealSenseCamera`) plays it back.
"""

from __future__ import annotations

import gc
import json
from pathlib import Path
from typing import Sequence

import numpy as np

from cell.errors import InputError
from cell.real.realsense import import_rs, sdk_version, sidecar_path
from cell.types import CameraIntrinsics, RGBDFrame

#: Depth quantum of the recorded z16 depth, m (an L515's; a D400 uses 1 mm). 65535 units = 16.4 m.
DEFAULT_DEPTH_UNITS = 0.00025
SIDECAR_FORMAT = "binpick-recording/1"
DEVICE_NAME = "binpick software camera"


def _rs_intrinsics(rs, k: CameraIntrinsics):
    i = rs.intrinsics()
    i.width, i.height = k.width, k.height
    i.fx, i.fy, i.ppx, i.ppy = k.fx, k.fy, k.cx, k.cy
    i.model = rs.distortion.none
    i.coeffs = [0.0] * 5
    return i


def _video_stream(rs, kind, uid: int, fmt, bpp: int, k: CameraIntrinsics, fps: int):
    s = rs.video_stream()
    s.type, s.index, s.uid = kind, 0, uid
    s.width, s.height, s.fps, s.bpp, s.fmt = k.width, k.height, fps, bpp, fmt
    s.intrinsics = _rs_intrinsics(rs, k)
    return s


def record_suffix(version: tuple[int, ...]) -> str:
    """The file type ``rs.recorder`` of SDK ``version`` writes: ROS2 ``.db3`` (2.59 refuses anything else) or
    ROS1 ``.bag`` (2.56 and older, e.g. the L515's 2.53.1). The cut at 2.57 is assumed, not measured."""
    return ".db3" if tuple(version) >= (2, 57) else ".bag"


def quantise_depth(depth: np.ndarray, depth_units: float) -> np.ndarray:
    """Metric depth -> z16 counts of ``depth_units`` (rounded); invalid (NaN, <= 0) -> 0. Raises
    :class:`InputError` when a depth does not fit in 16 bits."""
    d = np.asarray(depth, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0)
    counts = np.zeros(d.shape, dtype=np.float64)
    counts[valid] = np.rint(d[valid] / depth_units)
    if counts.max(initial=0) > 65535:
        raise InputError(f"depth up to {d[valid].max():.3f} m does not fit z16 with depth_units {depth_units} m "
                         f"(max {65535 * depth_units:.2f} m); pass a larger depth_units")
    return counts.astype(np.uint16)


def _record(rs, path: Path, frames: list[RGBDFrame], counts: list[np.ndarray], k0: CameraIntrinsics,
            depth_units: float, fps: int, serial: str) -> None:
    """Inject ``frames`` (depth as z16 ``counts``) into a software device recorded to ``path``."""
    dev = rs.software_device()
    dev.register_info(rs.camera_info.name, DEVICE_NAME)
    dev.register_info(rs.camera_info.serial_number, serial)
    dev.register_info(rs.camera_info.firmware_version, "software")
    depth_sensor, color_sensor = dev.add_sensor("Depth"), dev.add_sensor("Color")
    depth_profile = depth_sensor.add_video_stream(_video_stream(rs, rs.stream.depth, 0, rs.format.z16, 2, k0, fps))
    color_profile = color_sensor.add_video_stream(_video_stream(rs, rs.stream.color, 1, rs.format.rgb8, 3, k0, fps))
    depth_sensor.add_read_only_option(rs.option.depth_units, float(depth_units))
    identity = rs.extrinsics()
    identity.rotation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    identity.translation = [0.0, 0.0, 0.0]
    depth_profile.register_extrinsics_to(color_profile, identity)
    dev.create_matcher(rs.matchers.default)

    try:
        recorder = rs.recorder(str(path), dev)
    except RuntimeError as err:
        raise InputError(f"cannot record to {path} ({err}); check the folder is writable") from None
    depth_vsp, color_vsp = depth_profile.as_video_stream_profile(), color_profile.as_video_stream_profile()
    depth_sensor.open(depth_profile)
    color_sensor.open(color_profile)
    depth_sensor.start(lambda f: None)
    color_sensor.start(lambda f: None)
    try:
        for n, (f, z) in enumerate(zip(frames, counts)):
            stamp_ms = 1000.0 * n / fps
            for sensor, prof, pixels, bpp in ((depth_sensor, depth_vsp, z, 2),
                                              (color_sensor, color_vsp, np.ascontiguousarray(f.color), 3)):
                sf = rs.software_video_frame()
                sf.pixels = pixels
                sf.bpp, sf.stride = bpp, bpp * k0.width
                sf.timestamp, sf.domain, sf.frame_number = stamp_ms, rs.timestamp_domain.hardware_clock, n
                sf.profile = prof
                if sensor is depth_sensor:
                    sf.depth_units = float(depth_units)
                sensor.on_video_frame(sf)
    finally:
        for s in (depth_sensor, color_sensor):
            s.stop()
            s.close()
        del recorder  # it writes while it lives; the file is finished once it and the device are gone


def write_recording(path: str | Path, frames: Sequence[RGBDFrame], *, depth_units: float = DEFAULT_DEPTH_UNITS,
                    fps: int = 30, serial: str = "binpick-sim", sidecar: bool = True,
                    source: dict | None = None) -> Path:
    """Record ``frames`` (same size, intrinsics and pose) to the RealSense file ``path`` (``.db3``; ``.bag`` with
    pyrealsense2 < 2.57) and, unless ``sidecar`` is False, their pose and provenance (``source``: any JSON-able
    dict) to ``path + '.json'``. Returns the recording's path. An existing file of that name is replaced."""
    path = Path(path)
    frames = list(frames)
    rs = import_rs()
    suffix = record_suffix(sdk_version(rs))
    if path.suffix.lower() != suffix:
        raise InputError(f"recording {path} must end in {suffix}: pyrealsense2 {rs.__version__} records only "
                         f"{'ROS2 .db3' if suffix == '.db3' else 'ROS1 .bag'} files")
    if not frames:
        raise InputError("no frames to record; pass at least one RGBDFrame")
    if not 0 < depth_units <= 0.01:
        raise InputError(f"depth_units {depth_units} m is outside (0, 0.01]; use e.g. 0.00025 or 0.001")
    k0, T0 = frames[0].intrinsics, np.asarray(frames[0].T_base_camera)
    for n, f in enumerate(frames):
        if f.intrinsics != k0:
            raise InputError(f"frame {n} has intrinsics {f.intrinsics}, frame 0 {k0}; record one camera mode")
        if not np.allclose(f.T_base_camera, T0, atol=1e-9):
            raise InputError(f"frame {n} has another T_base_camera than frame 0; a recording keeps one camera pose")
    counts = [quantise_depth(f.depth, depth_units) for f in frames]  # fail before touching the file

    path.parent.mkdir(parents=True, exist_ok=True)
    path.unlink(missing_ok=True)
    _record(rs, path, frames, counts, k0, depth_units, fps, serial)
    # The file is complete only once the recorder and the device it wraps are destroyed: _record's locals are
    # gone on return; collect what cycles might still hold, so a reader right after this sees every frame.
    gc.collect()

    if sidecar:
        meta = {
            "format": SIDECAR_FORMAT,
            "recording": path.name,
            "frames": len(frames),
            "T_base_camera": np.asarray(T0, float).tolist(),
            "intrinsics": {"width": k0.width, "height": k0.height, "fx": k0.fx, "fy": k0.fy, "cx": k0.cx,
                           "cy": k0.cy},
            "depth_units": float(depth_units),
            "fps": fps,
            "stamps_s": [float(f.stamp_s) for f in frames],
            "pyrealsense2": rs.__version__,
            "source": source or {},
        }
        sidecar_path(path).write_text(json.dumps(meta, indent=1))
    return path
