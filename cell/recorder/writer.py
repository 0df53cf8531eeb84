"""The MCAP writer: one run in one file, durable at every cycle boundary (see :mod:`cell.recorder` for the
topics and the durability design)."""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.Log_pb2 import Log
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import build_file_descriptor_set

from cell.errors import CellError, InputError
from cell.recorder.foxglove import (
    camera_calibration,
    colour_image,
    depth_image,
    depth_to_z16,
    frame_transform,
    grasp_markers,
    grasp_scene,
    log_level,
    log_message,
    point_cloud,
    tile_annotations,
)
from cell.recorder.records import grasp_record, jsonable, plan_timings_record
from cell.recorder.schemas import (
    BASE_FRAME,
    CAMERA_FRAME,
    JSON_SCHEMAS,
    TCP_FRAME,
    TOPICS,
)
from cell.types import (
    Grasp,
    GripperState,
    PickOutcome,
    PlanResult,
    RGBDFrame,
    RobotState,
)

__all__ = ["Recorder"]


class Recorder:
    """Writes one run to one MCAP file. See the module docstring for topics and the durability contract.

    ``fsync``: also ``os.fsync`` at each durability point (power-loss safety; SIGKILL safety needs no fsync).
    ``chunk_size``: bytes of uncompressed messages after which a chunk is written even inside a cycle.
    ``live``: a :class:`cell.live.LiveServer` (or anything with its ``channel``/``publish``) that gets every
    message written, the same bytes, at the same time; it never raises into the recorder.
    Thread-safe (one lock); after :meth:`close` every ``log_*`` raises :class:`CellError`.
    """

    def __init__(
        self,
        path: Path | str,
        metadata: dict[str, str] | None = None,
        record_images: bool = True,
        *,
        fsync: bool = False,
        chunk_size: int = 8 * 1024 * 1024,
        jpeg_quality: int = 90,
        open_file: Any = None,
        live: Any = None,
    ) -> None:
        self._path = Path(path)
        self._live = live
        self._record_images = bool(record_images)
        self._fsync = bool(fsync)
        self._jpeg_quality = int(jpeg_quality)
        self._lock = threading.RLock()
        self._closed = False
        self._channels: dict[str, tuple[int, str]] = {}  # topic -> (channel id, schema name)
        self._schema_ids: dict[str, int] = {}  # schema name -> id
        self._sequence: dict[str, int] = {}
        self._counts: dict[str, int] = {}
        self._tree_ticks = 0
        self._frame_stamps: dict[tuple[int, int, float], int] = {}  # recent frames -> their image log time
        try:
            self._path.parent.mkdir(parents=True, exist_ok=True)
            # ``open_file(path)``: another binary file object (tests and the sim's full-disk fault).
            self._file = open_file(self._path) if open_file is not None else open(self._path, "wb")  # noqa: SIM115
        except OSError as e:
            raise CellError(
                f"cannot create the MCAP run log {self._path}: {e.strerror or e}. Fix: make "
                f"{self._path.parent} an existing, writable directory (config logging.directory) or pass "
                f"another path"
            ) from e
        try:
            self._writer = McapWriter(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
            self._writer.start(profile="", library="binpick.cell.recorder")
            meta = {
                "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                "pid": str(os.getpid()),
                "host": socket.gethostname(),
                "record_images": str(self._record_images).lower(),
            }
            meta.update({str(k): str(v) for k, v in (metadata or {}).items()})
            self._writer.add_metadata("run", meta)
            self._file.flush()
        except OSError as e:
            self._file.close()
            raise self._io_error(e) from e

    @classmethod
    def open_run(
        cls,
        directory: Path | str,
        prefix: str = "run",
        metadata: dict[str, str] | None = None,
        record_images: bool = True,
        **kwargs: Any,
    ) -> "Recorder":
        """A recorder on ``DIRECTORY/PREFIX-YYYYmmdd-HHMMSS-PID.mcap`` (local time); if that name is taken
        (two runs in one second in one process) ``-2``, ``-3`` ... is appended."""
        directory = Path(directory)
        base = f"{prefix}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
        path = directory / f"{base}.mcap"
        n = 2
        while path.exists():
            path = directory / f"{base}-{n}.mcap"
            n += 1
        return cls(path, metadata=metadata, record_images=record_images, **kwargs)

    # -- properties ------------------------------------------------------------------------------------------

    @property
    def path(self) -> Path:
        return self._path

    @property
    def record_images(self) -> bool:
        return self._record_images

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written so far per topic (buffered ones included)."""
        with self._lock:
            return dict(self._counts)

    def __repr__(self) -> str:
        return f"Recorder({str(self._path)!r}, closed={self._closed})"

    # -- low-level writing -----------------------------------------------------------------------------------

    def _io_error(self, e: OSError) -> CellError:
        return CellError(
            f"cannot write the MCAP run log {self._path}: {e.strerror or e}. Fix: free disk space or check "
            f"that {self._path.parent} is still writable"
        )

    def _channel(self, topic: str, schema_name: str, encoding: str, schema_encoding: str, schema_data) -> int:
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != schema_name:
                raise InputError(f"topic {topic} carries {known[1]}, cannot write a {schema_name} on it")
            return known[0]
        schema_id = self._schema_ids.get(schema_name)
        if schema_id is None:
            schema_id = self._writer.register_schema(
                name=schema_name, encoding=schema_encoding, data=schema_data()
            )
            self._schema_ids[schema_name] = schema_id
        channel_id = self._writer.register_channel(topic=topic, message_encoding=encoding, schema_id=schema_id)
        self._channels[topic] = (channel_id, schema_name)
        if self._live is not None:
            self._live.channel(topic, schema_name, encoding, schema_encoding, schema_data())
        return channel_id

    def _add(self, topic: str, channel_id: int, data: bytes, t_ns: int) -> None:
        seq = self._sequence.get(topic, 0)
        self._writer.add_message(channel_id=channel_id, log_time=t_ns, data=data, publish_time=t_ns, sequence=seq)
        self._sequence[topic] = seq + 1
        self._counts[topic] = self._counts.get(topic, 0) + 1
        if self._live is not None:
            self._live.publish(topic, data, t_ns)

    def _write_proto(self, topic: str, msg: Any, t_ns: int) -> None:
        cls = type(msg)
        name = cls.DESCRIPTOR.full_name
        cid = self._channel(
            topic, name, "protobuf", "protobuf", lambda: build_file_descriptor_set(cls).SerializeToString()
        )
        self._add(topic, cid, msg.SerializeToString(), t_ns)

    def _write_json(self, topic: str, schema_name: str, record: Mapping[str, Any], t_ns: int) -> None:
        schema = JSON_SCHEMAS[schema_name]
        cid = self._channel(topic, schema_name, "json", "jsonschema", lambda: json.dumps(schema).encode())
        data = json.dumps(jsonable(record), allow_nan=False, separators=(",", ":")).encode()
        self._add(topic, cid, data, t_ns)

    def _guard(self) -> None:
        if self._closed:
            raise CellError(f"the MCAP recorder for {self._path} is closed; open a new Recorder for a new run")

    @staticmethod
    def _t(log_time_ns: int | None) -> int:
        return time.time_ns() if log_time_ns is None else int(log_time_ns)

    def _run(self, fn, *args) -> None:
        with self._lock:
            self._guard()
            try:
                fn(*args)
            except OSError as e:
                raise self._io_error(e) from e

    def _flush_locked(self) -> None:
        self._writer.flush()  # closes the open chunk, writes it + its message indexes, flushes the stream
        if self._fsync:
            os.fsync(self._file.fileno())

    def flush(self) -> None:
        """Make everything logged so far durable (what :meth:`log_outcome` does after its record)."""
        self._run(self._flush_locked)

    def _transform(self, parent: str, child: str, T: np.ndarray, t: int) -> None:
        self._write_proto(TOPICS["tf"], frame_transform(parent, child, T, t), t)

    # -- camera ----------------------------------------------------------------------------------------------

    def log_frame(self, frame: RGBDFrame, cycle: int, log_time_ns: int | None = None) -> None:
        """Depth (16UC1 mm) and colour (jpeg) images if ``record_images``, calibration, and base->camera."""
        t = self._t(log_time_ns)
        intr = frame.intrinsics
        color_jpeg: bytes | None = None
        z16 = np.zeros(0, dtype="<u2")
        if self._record_images:  # encode outside the lock
            bgr = cv2.cvtColor(np.ascontiguousarray(frame.color), cv2.COLOR_RGB2BGR)
            ok, buf = cv2.imencode(".jpg", bgr, [int(cv2.IMWRITE_JPEG_QUALITY), self._jpeg_quality])
            if not ok:
                raise CellError(f"OpenCV could not JPEG-encode the {intr.width}x{intr.height} colour image")
            color_jpeg = buf.tobytes()
            z16 = depth_to_z16(frame.depth)

        def write() -> None:
            if color_jpeg is not None:
                self._write_proto(TOPICS["depth"], depth_image(intr, z16, t), t)
                self._write_proto(TOPICS["color"], colour_image(color_jpeg, t), t)
            self._write_proto(TOPICS["calibration"], camera_calibration(intr, t), t)
            self._transform(BASE_FRAME, CAMERA_FRAME, frame.T_base_camera, t)
            key = (id(frame), int(frame.frame_id), float(frame.stamp_s))
            self._frame_stamps[key] = t
            while len(self._frame_stamps) > 8:
                self._frame_stamps.pop(next(iter(self._frame_stamps)))

        self._run(write)

    # -- perception ------------------------------------------------------------------------------------------

    def log_cloud(
        self,
        points: np.ndarray,
        cycle: int,
        log_time_ns: int | None = None,
        topic: str = TOPICS["cloud"],
    ) -> None:
        """A point cloud in the base frame (N x 3, m); rows with a non-finite coordinate are dropped."""
        t = self._t(log_time_ns)
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InputError(f"log_cloud needs an (N, 3) array of points, got shape {pts.shape}")
        pts = pts[np.all(np.isfinite(pts), axis=1)].astype("<f4", copy=False)
        self._run(self._write_proto, topic, point_cloud(pts, t), t)

    # -- planning --------------------------------------------------------------------------------------------

    def log_plan(
        self,
        plan: PlanResult,
        cycle: int,
        chosen: Grasp | None,
        frame: RGBDFrame | None = None,
        log_time_ns: int | None = None,
    ) -> None:
        """Tiles (JSON + image annotations), grasp markers and the plan record: always 4 messages.

        With ``frame`` the annotations carry the timestamp of that frame's images (if it was logged) so
        Foxglove's image panel overlays them, and the chosen grasp's contacts are projected onto the image."""
        t = self._t(log_time_ns)
        selected = {int(i) for i in plan.selected_tiles}
        tiles = [
            {
                "index": int(tile.index),
                "row0": int(tile.row0),
                "col0": int(tile.col0),
                "row1": int(tile.row1),
                "col1": int(tile.col1),
                "score": jsonable(tile.score),
                "n_couples": int(tile.n_couples),
                "is_pga": bool(tile.is_pga),
                "selected": int(tile.index) in selected,
            }
            for tile in plan.tiles
        ]
        markers = grasp_markers(plan.grasps, chosen)

        def write() -> None:
            t_img = t
            if frame is not None:
                t_img = self._frame_stamps.get((id(frame), int(frame.frame_id), float(frame.stamp_s)), t)
            self._write_json(TOPICS["pga_tiles"], "binpick.PgaTiles", {"cycle": int(cycle), "tiles": tiles}, t)
            self._write_proto(TOPICS["pga_annotations"], tile_annotations(tiles, chosen, frame, cycle, t_img), t)
            self._write_proto(TOPICS["grasps"], grasp_scene(markers, chosen, cycle, t), t)
            record = {
                "cycle": int(cycle),
                "reason": str(plan.reason),
                "bin_empty": bool(plan.bin_empty),
                "timings": plan_timings_record(plan.timings),
                "counts": {
                    "tiles": len(plan.tiles),
                    "pga_tiles": sum(1 for tile in plan.tiles if tile.is_pga),
                    "selected_tiles": len(plan.selected_tiles),
                    "candidates": len(plan.candidates),
                    "grasps": len(plan.grasps),
                    "markers": len(markers) + (chosen is not None),
                },
                "selected_tiles": sorted(selected),
                "chosen": grasp_record(chosen),
            }
            self._write_json(TOPICS["plan"], "binpick.PlanRecord", record, t)

        self._run(write)

    # -- robot, tree, events ---------------------------------------------------------------------------------

    def log_robot(self, state: RobotState, gripper: GripperState | None, log_time_ns: int | None = None) -> None:
        """base->tcp on /tf and the /robot/state record."""
        t = self._t(log_time_ns)
        record = {
            "joints": jsonable(np.asarray(state.joints, dtype=float).ravel()),
            "mode": state.mode.value,
            "safety": state.safety.value,
            "faulted": bool(state.faulted),
            "message": str(state.message),
            "gripper": None
            if gripper is None
            else {
                "width": jsonable(gripper.width),
                "object_detected": bool(gripper.object_detected),
                "busy": bool(gripper.busy),
                "force": jsonable(gripper.force),
            },
        }

        def write() -> None:
            self._transform(BASE_FRAME, TCP_FRAME, state.T_base_tcp, t)
            self._write_json(TOPICS["robot"], "binpick.RobotState", record, t)

        self._run(write)

    def log_tree(
        self, nodes: Sequence[tuple[str, str, str]], log_time_ns: int | None = None, *, tick: int | None = None
    ) -> None:
        """The tree's (name, status, feedback) list; ``tick`` defaults to a counter of log_tree calls."""
        t = self._t(log_time_ns)
        node_records = [{"name": str(n), "status": str(s), "feedback": str(f)} for n, s, f in nodes]

        def write() -> None:
            self._tree_ticks += 1
            record = {"tick": self._tree_ticks if tick is None else int(tick), "nodes": node_records}
            self._write_json(TOPICS["tree"], "binpick.TreeStatus", record, t)

        self._run(write)

    def log_event(self, level: str, message: str, log_time_ns: int | None = None, **fields: Any) -> None:
        """A foxglove.Log; level is a structlog/logging name (case-insensitive; unknown -> UNKNOWN).
        Events at error level or above are made durable at once, like an outcome."""
        t = self._t(log_time_ns)
        lvl = log_level(level)
        msg = log_message(lvl, message, fields, t)

        def write() -> None:
            self._write_proto(TOPICS["log"], msg, t)
            if lvl >= Log.Level.ERROR:
                self._flush_locked()

        self._run(write)

    def structlog_processor(self, logger: Any, method_name: str, event_dict: dict[str, Any]) -> dict[str, Any]:
        """A structlog processor that copies each event to /log (put it before the renderer); it never
        raises into the caller's logging, and it passes the event on unchanged."""
        if not self._closed:
            # Fields named like log_event's own parameters (e.g. message=...) are renamed, not passed twice.
            fields = {(f"{k}_" if k in ("message", "log_time_ns") else k): v for k, v in event_dict.items()
                      if k not in ("event", "level", "timestamp")}
            try:
                level = str(event_dict.get("level", method_name))
                self.log_event(level, str(event_dict.get("event", "")), **fields)
            except CellError:
                pass
        return event_dict

    # -- outcomes and closing --------------------------------------------------------------------------------

    def log_outcome(self, outcome: PickOutcome, log_time_ns: int | None = None) -> None:
        """/cycle/summary; when this returns, everything logged so far survives a SIGKILL of this process."""
        t = self._t(log_time_ns)
        tm = outcome.timings
        record = {
            "cycle": int(outcome.cycle),
            "kind": outcome.kind.value,
            "reason": str(outcome.reason),
            "attempts": int(outcome.attempts),
            "collision": None if outcome.collision is None else bool(outcome.collision),
            "grasp": grasp_record(outcome.grasp),
            "timings": {
                "capture_s": jsonable(tm.capture_s),
                "plan": plan_timings_record(tm.plan),
                "motion_s": jsonable(tm.motion_s),
                "cycle_s": jsonable(tm.cycle_s),
                "sim_s": jsonable(tm.sim_s),
            },
        }

        def write() -> None:
            self._write_json(TOPICS["cycle"], "binpick.CycleSummary", record, t)
            self._flush_locked()

        self._run(write)

    def close(self, summary: dict | None = None, log_time_ns: int | None = None) -> None:
        """Write /run/summary (if given) and finish the file (summary section, indexes, footer). Idempotent."""
        if summary is not None and not isinstance(summary, Mapping):
            raise InputError(f"close(summary=...) needs a dict, got {type(summary).__name__}")
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                if summary is not None:
                    self._write_json(TOPICS["run"], "binpick.RunSummary", summary, self._t(log_time_ns))
                self._writer.finish()
                self._file.flush()
                if self._fsync:
                    os.fsync(self._file.fileno())
            except OSError as e:
                raise self._io_error(e) from e
            finally:
                self._file.close()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


