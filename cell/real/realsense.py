"""A RealSense RGB-D camera through pyrealsense2: live by serial number, or played from a recording.

Live: ``camera.serial`` picks the device (none: the only one connected; several: an error listing their
serials). Depth and colour stream at ``camera.width`` x ``camera.height`` and ``camera.fps`` (depth falls back to
the SDK's default size when the device has no such depth mode; it is aligned to colour anyway), the depth preset
that suits bin picking is applied (``camera.preset``, ``auto``: High Accuracy on a D400, Short Range on an L515),
and every frame's depth is aligned to the colour image with ``rs.align``. ``camera.T_base_camera`` (hand-eye
calibration, ``python -m cell.calibrate``) gives the frames their pose.

Recording: ``camera.recording`` names a ``.db3`` (or ``.bag``) file, played with ``real_time`` off so no frame is
dropped, through the same align and conversion as a live camera. The pose comes from the recording's sidecar
``FILE.json`` when there is one (:mod:`cell.real.recording` writes it), else from ``camera.T_base_camera``. Its
end raises :class:`CameraError` "recording ended", unless ``camera.loop_recording`` plays it again.

Facts about the SDK this relies on are in ``/work/shared/reference/hardware-notes.md``; ``docs/real-camera.md``
says how to install for a D400 or an L515 and what has been verified without a camera.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from cell.config import AUTO_PRESET, D400_PRESETS, L500_PRESETS, CellConfig
from cell.errors import CameraError, ConfigError, InputError
from cell.interfaces import Camera
from cell.devices import register_camera
from cell.types import CameraIntrinsics, RGBDFrame, check_transform


#: The last librealsense that opens an L515 is 2.53.1; L500 support was removed in 2.54.1.
L515_LAST_SDK = (2, 53, 1)
L515_INSTALL = ("an L515 needs librealsense 2.53.1: on Python 3.10 run `pip install -e .[l515]` (which pins "
                "pyrealsense2==2.53.1.4623; no wheel exists for newer Python), see docs/real-camera.md")

SIDECAR_SUFFIX = ".json"


def _log():
    import structlog

    return structlog.get_logger("binpick.realsense")


def import_rs():
    """pyrealsense2, or :class:`CameraError` saying how to install it."""
    try:
        import pyrealsense2 as rs
    except ImportError as err:
        raise CameraError(f"pyrealsense2 cannot be imported ({err}); install the real-cell extras with "
                          "`pip install -e .[real]` (D400) or `.[l515]` on Python 3.10 (L515), and the system "
                          "library libusb-1.0-0 (apt)") from None
    return rs


def sdk_version(rs=None) -> tuple[int, ...]:
    """The pyrealsense2 version as integers: "2.59.1" -> (2, 59, 1) (a build number, if any, dropped)."""
    text = getattr(rs if rs is not None else import_rs(), "__version__", "0")
    parts = []
    for p in text.split(".")[:3]:
        digits = "".join(ch for ch in p if ch.isdigit())
        parts.append(int(digits) if digits else 0)
    return tuple(parts)


def is_l515(name: str, product_line: str = "") -> bool:
    return "L515" in name.upper() or product_line.upper() in ("L500", "L5XX")


def check_sdk_supports(name: str, product_line: str, version: tuple[int, ...]) -> None:
    """Raise :class:`CameraError` when ``version`` of the SDK cannot drive the device (an L515 on >= 2.54.1)."""
    if is_l515(name, product_line) and tuple(version) > L515_LAST_SDK:
        raise CameraError(f"{name} found, but pyrealsense2 {'.'.join(map(str, version))} has no L515 support "
                          f"(removed in 2.54.1); {L515_INSTALL}")


def sidecar_path(recording: str | Path) -> Path:
    """Where the pose and provenance of ``recording`` are kept: ``FILE.db3`` -> ``FILE.db3.json``."""
    p = Path(recording)
    return p.with_name(p.name + SIDECAR_SUFFIX)


def read_sidecar(recording: str | Path) -> dict | None:
    """The sidecar of ``recording`` as a dict, None when there is none; :class:`ConfigError` if unreadable."""
    side = sidecar_path(recording)
    if not side.is_file():
        return None
    try:
        data = json.loads(side.read_text())
        if not isinstance(data, dict):
            raise ValueError("not a JSON object")
        if "T_base_camera" in data:
            data["T_base_camera"] = check_transform(np.asarray(data["T_base_camera"], float), "T_base_camera")
    except (ValueError, InputError, UnicodeDecodeError) as err:
        raise ConfigError(f"recording sidecar {side} is unreadable ({err}); fix or delete it and set "
                          "camera.T_base_camera instead") from None
    return data


def _info(dev, rs, key) -> str:
    k = getattr(rs.camera_info, key)
    try:
        return str(dev.get_info(k)) if dev.supports(k) else ""
    except RuntimeError:
        return ""


def _convert_color(data: np.ndarray, fmt, rs) -> np.ndarray:
    if fmt == rs.format.rgb8:
        return data
    if fmt == rs.format.bgr8:
        return data[..., ::-1]
    if fmt == rs.format.rgba8:
        return data[..., :3]
    if fmt == rs.format.bgra8:
        return data[..., 2::-1]
    raise CameraError(f"RealSense colour format {fmt} is not supported; stream (or record) rgb8 or bgr8")


@register_camera("realsense", label="RealSense")
class RealSenseCamera(Camera):
    """A RealSense D400 (current pyrealsense2) or L515 (pyrealsense2 2.53.1 on Python 3.10), or a recording.

    ``require_pose=False`` lets a calibration tool connect a live camera that has no ``T_base_camera`` yet; it
    then reads frames with :meth:`capture_uncalibrated`.
    """

    name = "RealSense"

    def __init__(self, cfg: CellConfig, *, require_pose: bool = True):
        self.cfg = cfg
        self.require_pose = require_pose
        self._pipe = None
        self._align = None
        self._playback = None
        self._rs = None
        self._T: np.ndarray | None = None
        self._count = 0
        self._info: dict[str, str] = {"name": self.name}
        cam = cfg.camera
        self.source = "recording" if cam.recording else "live"
        if cam.recording:
            p = Path(cam.recording)
            if p.suffix.lower() not in (".db3", ".bag"):
                raise ConfigError(f"camera.recording {cam.recording!r} is not a RealSense recording; give a .db3 "
                                  "(or .bag) file, e.g. one made by `python -m sim_backend.recording`")

    # ------------------------------------------------------------------------------------------ connect
    def connect(self) -> None:
        if self._pipe is not None:
            return
        rs = self._rs = import_rs()
        self._info = {"name": self.name, "sdk": f"pyrealsense2 {rs.__version__}", "source": self.source}
        if self.source == "recording":
            self._open_recording(rs)
        else:
            self._open_live(rs)
        self._align = rs.align(rs.stream.color)
        self._describe_streams(rs)
        _log().info("camera connected", **self._info)

    def _pose_from_config(self) -> np.ndarray | None:
        T = self.cfg.camera.T_base_camera
        if T is None:
            return None
        try:
            return check_transform(np.asarray(T, float), "camera.T_base_camera")
        except InputError as err:
            raise ConfigError(f"{err}; run `python -m cell.calibrate` to measure it") from None

    def _open_live(self, rs) -> None:
        cam = self.cfg.camera
        self._T = self._pose_from_config()
        if self._T is None and self.require_pose:
            raise ConfigError("camera.T_base_camera is not set, so camera points cannot be put in the robot base "
                              "frame; run `python -m cell.calibrate` (hand-eye calibration) and put its result in "
                              "the [camera] section of the config")
        ctx = rs.context()
        devices = list(ctx.query_devices())
        present = [_info(d, rs, "serial_number") for d in devices]
        listed = ", ".join(present) if present else "none"
        l515_hint = (f"; if it is an L515: pyrealsense2 {rs.__version__} cannot see it, {L515_INSTALL}"
                     if sdk_version(rs) > L515_LAST_SDK else "")
        if cam.serial is None:
            if not devices:
                raise CameraError(f"no RealSense camera connected (camera.serial not set; serials present: none); "
                                  f"plug it into a USB 3 port, check `rs-enumerate-devices`, or set "
                                  f"camera.recording to play a recording{l515_hint}")
            if len(devices) > 1:
                raise CameraError(f"{len(devices)} RealSense cameras connected (serials {listed}); set "
                                  "camera.serial to the one above the bin")
            dev = devices[0]
        else:
            found = [d for d, s in zip(devices, present) if s == cam.serial]
            if not found:
                raise CameraError(f"RealSense camera with serial {cam.serial} not found (serials present: "
                                  f"{listed}); check the cable and camera.serial, see `rs-enumerate-devices`"
                                  f"{l515_hint}")
            dev = found[0]
        name, line = _info(dev, rs, "name"), _info(dev, rs, "product_line")
        check_sdk_supports(name, line, sdk_version(rs))
        serial = _info(dev, rs, "serial_number")
        self._info.update(model=name, serial=serial, firmware=_info(dev, rs, "firmware_version"),
                          product_line=line, usb=_info(dev, rs, "usb_type_descriptor"))
        self._apply_preset(rs, dev, name, line)

        pipe = rs.pipeline(ctx)
        wrapper = rs.pipeline_wrapper(pipe)
        conf = self._stream_config(rs, serial, depth_size=(cam.width, cam.height))
        if not conf.can_resolve(wrapper):
            conf = self._stream_config(rs, serial, depth_size=(0, 0))
            if not conf.can_resolve(wrapper):
                raise CameraError(f"{name} {serial} has no {cam.width}x{cam.height} colour stream (rgb8) at "
                                  f"{cam.fps} Hz; set camera.width/height/fps to a mode `rs-enumerate-devices` "
                                  "lists")
        try:
            self._profile = pipe.start(conf)
        except RuntimeError as err:
            raise CameraError(f"{name} {serial} did not start streaming ({err}); close other programs using it "
                              "(realsense-viewer), replug it, use a USB 3 port") from None
        self._pipe = pipe

    def _stream_config(self, rs, serial: str, depth_size: tuple[int, int]):
        cam = self.cfg.camera
        conf = rs.config()
        conf.enable_device(serial)
        conf.enable_stream(rs.stream.depth, depth_size[0], depth_size[1], rs.format.z16, cam.fps)
        conf.enable_stream(rs.stream.color, cam.width, cam.height, rs.format.rgb8, cam.fps)
        return conf

    def _apply_preset(self, rs, dev, name: str, line: str) -> None:
        family = "L500" if is_l515(name, line) else "D400"
        wanted = self.cfg.camera.preset
        preset = AUTO_PRESET[family] if wanted == "auto" else wanted
        names = L500_PRESETS if family == "L500" else D400_PRESETS
        if preset not in names:
            raise ConfigError(f"camera.preset {wanted!r} is not a preset of {name} ({family}); use auto or one "
                              f"of {', '.join(names)}")
        try:
            sensor = dev.first_depth_sensor()
        except RuntimeError:
            sensor = None
        if sensor is None or not sensor.supports(rs.option.visual_preset):
            self._info["preset"] = f"{preset} not applied ({name} has no visual_preset option)"
            _log().warning("depth preset not applied", device=name, preset=preset)
            return
        enum = rs.l500_visual_preset if family == "L500" else rs.rs400_visual_preset
        try:
            sensor.set_option(rs.option.visual_preset, float(int(getattr(enum, preset))))
        except (RuntimeError, AttributeError) as err:
            raise CameraError(f"{name}: setting depth preset {preset} failed ({err}); choose another "
                              "camera.preset (auto, default)") from None
        self._info["preset"] = preset

    def _open_recording(self, rs) -> None:
        cam = self.cfg.camera
        path = Path(cam.recording)
        if not path.is_file():
            raise ConfigError(f"camera.recording {str(path)!r} does not exist; give the path of a .db3/.bag "
                              "recording (make one with `python -m sim_backend.recording --out FILE.db3`)")
        side = read_sidecar(path)
        T_side = side.get("T_base_camera") if side else None
        T_cfg = self._pose_from_config()
        if T_side is not None and T_cfg is not None and not np.allclose(T_side, T_cfg, atol=1e-6):
            _log().warning("recording sidecar pose used, not camera.T_base_camera", sidecar=str(sidecar_path(path)))
        self._T = T_side if T_side is not None else T_cfg
        if self._T is None and self.require_pose:
            raise ConfigError(f"recording {path} has no sidecar {sidecar_path(path).name} with T_base_camera and "
                              "camera.T_base_camera is not set; set it to the pose of the camera that recorded it "
                              "(`python -m cell.calibrate` measures a live one)")
        conf = rs.config()
        try:
            conf.enable_device_from_file(str(path), repeat_playback=cam.loop_recording)
            pipe = rs.pipeline()
            # The playback device is resolved first, set to non-real-time and paused, and only resumed once the
            # pipeline has started all its sensors. Set after start() (the usual recipe) it races the pipeline:
            # the file plays before the colour sensor listens and framesets are dropped (measured here: frames
            # 0-1 of 3 lost in 1 of 15 runs, more in others); paused first, all frames came in 25 of 25 runs.
            pb = conf.resolve(rs.pipeline_wrapper(pipe)).get_device().as_playback()
            pb.set_real_time(False)
            pb.pause()
            self._profile = pipe.start(conf)
        except RuntimeError as err:
            raise CameraError(f"recording {path} cannot be played ({err}); give a RealSense .db3/.bag file, e.g. "
                              "one made by `python -m sim_backend.recording`") from None
        dev = self._profile.get_device()
        self._playback = dev.as_playback()
        if self._playback.is_real_time():  # not the resolved device after all: set it now (may drop frames)
            _log().warning("playback device was not the resolved one; real time turned off late",
                           recording=str(path))
            self._playback.set_real_time(False)
        self._playback.resume()
        self._pipe = pipe
        self._info.update(recording=str(path), model=_info(dev, rs, "name"), serial=_info(dev, rs, "serial_number"),
                          firmware=_info(dev, rs, "firmware_version"), loop=str(cam.loop_recording),
                          preset="not applied (playback: the recorded settings hold)",
                          pose="sidecar" if T_side is not None else ("config" if T_cfg is not None else "none"))
        _log().info("depth preset skipped for a playback device", recording=str(path))
        if path.suffix.lower() == ".bag":
            _log().warning("a .bag may lose its first frameset; rs.context().convert_bag_to_db3(in, out) fixes "
                           "that", recording=str(path))

    def _describe_streams(self, rs) -> None:
        streams = {s.stream_type(): s.as_video_stream_profile() for s in self._profile.get_streams()
                   if s.is_video_stream_profile()}
        missing = [n for n, k in (("depth", rs.stream.depth), ("colour", rs.stream.color)) if k not in streams]
        if missing:
            self.disconnect()
            raise CameraError(f"{self._info.get('recording', self._info.get('model'))} has no {' or '.join(missing)} "
                              "stream; record (or stream) both depth and colour")
        for key, k in (("depth_profile", rs.stream.depth), ("color_profile", rs.stream.color)):
            s = streams[k]
            self._info[key] = f"{s.width()}x{s.height()} {s.format()} {s.fps()} Hz"
        ci = streams[rs.stream.color].get_intrinsics()
        self._info["distortion"] = f"{ci.model} {list(np.round(ci.coeffs, 6))}"
        if any(abs(c) > 1e-9 for c in ci.coeffs):
            _log().warning("colour stream has lens distortion; frames are used as pinhole (undistort if it "
                           "matters)", coeffs=list(ci.coeffs))
        try:
            self._info["depth_units"] = f"{self._profile.get_device().first_depth_sensor().get_depth_scale():.6g} m"
        except RuntimeError:
            pass

    def disconnect(self) -> None:
        # The SDK's objects go in dependency order, none left for the garbage collector: the align block holds
        # its last output frames, which belong to the pipeline's frame pool, so it goes while the pipeline still
        # runs; then the pipeline stops; then the handles on its device (profile, playback).
        pipe, self._pipe = self._pipe, None
        self._align = None
        if pipe is not None:
            try:
                pipe.stop()
            except RuntimeError:
                pass
        self._profile = None
        self._playback = None

    def info(self) -> dict[str, str]:
        return dict(self._info)

    # ------------------------------------------------------------------------------------------ capture
    def capture(self, timeout_s: float | None = None) -> RGBDFrame:
        if self._pipe is None:
            self.connect()
        if self._T is None:
            raise ConfigError("camera.T_base_camera is not set, so frames have no pose in the robot base frame; "
                              "run `python -m cell.calibrate` and put its result in the [camera] section")
        return self._read(timeout_s, self._T)

    def capture_uncalibrated(self, timeout_s: float | None = None) -> RGBDFrame:
        """A frame in the camera's own frame (``T_base_camera`` = identity), for hand-eye calibration."""
        if self._pipe is None:
            self.connect()
        return self._read(timeout_s, np.eye(4))

    def _wait(self, timeout_s: float):
        rs = self._rs
        deadline = time.monotonic() + timeout_s
        while True:
            left = deadline - time.monotonic()
            ok, frames = self._pipe.try_wait_for_frames(int(max(1, min(left, 0.05) * 1000)))
            if ok:
                return frames
            if self._playback is not None and self._playback.current_status() == rs.playback_status.stopped:
                ok, frames = self._pipe.try_wait_for_frames(100)  # a last frameset may still be on its way
                if ok:
                    return frames
                raise CameraError(f"recording ended: {self._info.get('recording')} has no more frames after "
                                  f"{self._count}; set camera.loop_recording = true to play it again, or record "
                                  "more frames")
            if time.monotonic() >= deadline:
                what = self._info.get("recording") or f"{self._info.get('model')} {self._info.get('serial')}"
                raise CameraError(f"no frame from {what} within {timeout_s:.2f} s; check the USB 3 cable and that "
                                  "no other program streams from it, or raise camera.timeout_s")

    def _read(self, timeout_s: float | None, T_base_camera: np.ndarray) -> RGBDFrame:
        rs = self._rs
        timeout = self.cfg.camera.timeout_s if timeout_s is None else float(timeout_s)
        try:
            frames = self._wait(timeout)
        except RuntimeError as err:  # the SDK's own errors (device unplugged, pipeline stopped)
            raise CameraError(f"reading {self._info.get('recording') or self._info.get('serial')} failed ({err}); "
                              "replug the camera (or check the recording) and restart the run") from None
        try:
            frames = self._align.process(frames)
            depth_f, color_f = frames.get_depth_frame(), frames.get_color_frame()
        except RuntimeError as err:
            raise CameraError(f"aligning depth to colour failed ({err}); the stream's calibration may be "
                              "missing, re-record or replug the camera") from None
        if not depth_f or not color_f:
            raise CameraError("frameset without depth or colour; the streams are out of sync, raise "
                              "camera.timeout_s or replug the camera")
        prof = depth_f.profile.as_video_stream_profile()
        i = prof.get_intrinsics()
        intr = CameraIntrinsics(int(i.width), int(i.height), float(i.fx), float(i.fy), float(i.ppx), float(i.ppy))
        depth = np.asanyarray(depth_f.get_data()).astype(np.float32) * np.float32(depth_f.get_units())
        color = _convert_color(np.asanyarray(color_f.get_data()), color_f.profile.format(), rs)
        self._count += 1
        return RGBDFrame(color=color, depth=depth, intrinsics=intr, T_base_camera=T_base_camera,
                         stamp_s=float(depth_f.get_timestamp()) / 1000.0, frame_id=self._count)
