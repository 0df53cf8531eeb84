"""MCAP recorder: one file per run, readable in Foxglove, durable at every cycle boundary.

Every message's MCAP ``log_time`` and its in-message ``timestamp`` are the wall-clock time of the call
(``log_time_ns`` argument, ``time.time_ns()`` when None), so images, annotations and transforms of one
capture share one timestamp and Foxglove synchronises them. Foxglove schemas (protobuf, the
FileDescriptorSet stored in the file) are used where one fits; our own records are JSON (message encoding
``json``, schema encoding ``jsonschema``, a real JSON Schema per topic, see ``JSON_SCHEMAS``).

=========================== ============================ =========================================================
topic                       schema                       when (messages per call)
=========================== ============================ =========================================================
/camera/depth               foxglove.RawImage            log_frame, if record_images: 1 (16UC1, mm, 0 = invalid)
/camera/color               foxglove.CompressedImage     log_frame, if record_images: 1 (jpeg)
/camera/calibration         foxglove.CameraCalibration   log_frame: 1 (K, P, size; always, even without images)
/tf                         foxglove.FrameTransform      log_frame: 1 (base->camera); log_robot: 1 (base->tcp)
/perception/bin_cloud       foxglove.PointCloud          log_cloud: 1 (x, y, z float32, frame "base"; any topic)
/perception/pga_tiles       binpick.PgaTiles (json)      log_plan: 1 (every tile: box, score, n_couples, selected)
/camera/pga_annotations     foxglove.ImageAnnotations    log_plan: 1 (tile outlines, scores, chosen contacts)
/planning/grasps            foxglove.SceneUpdate         log_plan: 1 (delete-all + one entity per grasp, "chosen")
/planning/plan              binpick.PlanRecord (json)    log_plan: 1 (timings, reason, counts, chosen grasp)
/robot/state                binpick.RobotState (json)    log_robot: 1 (joints, mode, safety, gripper)
/tree/status                binpick.TreeStatus (json)    log_tree: 1 (caller calls it when the tree changed)
/log                        foxglove.Log                 log_event: 1 (fields appended as key=value)
/cycle/summary              binpick.CycleSummary (json)  log_outcome: 1, then the file is made durable
/run/summary                binpick.RunSummary (json)    close(summary) with a summary: 1
=========================== ============================ =========================================================

The file also carries one MCAP metadata record named ``"run"`` (caller's metadata plus start time, pid,
host, record_images). Channels are registered on first use, so a topic appears once it has a message.

Durability design. The writer is chunked (zstd, CRC per chunk, message index per chunk). ``log_outcome`` and
``log_event`` at error level or above force the open chunk to be closed, compressed and written with its
message indexes, and flush Python's buffer to the OS: once ``write()`` has returned the bytes are in the
kernel's page cache, which survives SIGKILL of this process (``fsync=True`` also ``os.fsync``-s, which only
matters for power loss / kernel crash and costs milliseconds per cycle, so it is off by default). Anything
logged after the last outcome sits in memory (at most ``chunk_size`` bytes; a full chunk is written
immediately) and is what a kill loses: a killed run reads back up to its last finished cycle. Chunked +
compressed instead of unchunked records because (1) raw 16UC1 depth compresses several-fold with zstd, (2)
each chunk is CRC-checked, so a reader can tell a torn tail from data, and (3) a cycle is one or a few chunks
with indexes, so ``close()`` writes a full summary section (schemas, channels, statistics, chunk indexes) that
seekable readers (Foxglove, ``mcap`` CLI) use; a file without it still reads sequentially
(``cell.mcap_read``).
"""

from __future__ import annotations

import json
import math
import os
import socket
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, is_dataclass
from enum import Enum
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.Point3_pb2 import Point3
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import build_file_descriptor_set
from scipy.spatial.transform import Rotation

from cell.errors import CellError, InputError
from cell.types import (
    Grasp,
    GripperState,
    OutcomeKind,
    PickOutcome,
    PlanResult,
    PlanTimings,
    RGBDFrame,
    RobotState,
)

__all__ = ["JSON_SCHEMAS", "MAX_GRASP_MARKERS", "Recorder", "TOPICS", "topic_schemas"]

TOPICS = {
    "depth": "/camera/depth",
    "color": "/camera/color",
    "calibration": "/camera/calibration",
    "tf": "/tf",
    "cloud": "/perception/bin_cloud",
    "pga_tiles": "/perception/pga_tiles",
    "pga_annotations": "/camera/pga_annotations",
    "grasps": "/planning/grasps",
    "plan": "/planning/plan",
    "robot": "/robot/state",
    "tree": "/tree/status",
    "log": "/log",
    "cycle": "/cycle/summary",
    "run": "/run/summary",
}

#: At most this many ranked grasps are drawn on /planning/grasps (plus the chosen one); /planning/plan counts all.
MAX_GRASP_MARKERS = 100

CAMERA_FRAME = "camera"
BASE_FRAME = "base"
TCP_FRAME = "tcp"

# Gripper marker geometry (m), drawn in the grasp frame R = [b, a x b, a] at the grasp centre.
_FINGER_T, _FINGER_D, _FINGER_L = 0.008, 0.02, 0.045
_PALM_H, _STEM_L = 0.012, 0.08

_LOG_LEVELS = {
    "debug": Log.Level.DEBUG,
    "info": Log.Level.INFO,
    "warn": Log.Level.WARNING,
    "warning": Log.Level.WARNING,
    "error": Log.Level.ERROR,
    "exception": Log.Level.ERROR,
    "critical": Log.Level.FATAL,
    "fatal": Log.Level.FATAL,
}

# --------------------------------------------------------------------------------------------------------------
# JSON schemas of our own records

_DRAFT = "https://json-schema.org/draft/2020-12/schema"
_NUM = {"type": ["number", "null"]}  # non-finite floats are written as null (JSON has no NaN)
_INT = {"type": "integer"}
_STR = {"type": "string"}
_BOOL = {"type": "boolean"}
_VEC3 = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}


def _obj(properties: dict[str, Any], **extra: Any) -> dict[str, Any]:
    return {
        "type": "object",
        "properties": properties,
        "required": list(properties),
        "additionalProperties": False,
        **extra,
    }


_GRASP_SCHEMA = _obj(
    {
        "contact": _VEC3,
        "width": {"type": "number"},
        "approach": _VEC3,
        "baseline": _VEC3,
        "score": _NUM,
        "tile_index": _INT,
    },
    description="Antipodal grasp (p, w, a, b) in the base frame, m",
)
_GRASP_OR_NULL = {"anyOf": [_GRASP_SCHEMA, {"type": "null"}]}
_PLAN_TIMINGS_SCHEMA = _obj(
    {"cloud_s": _NUM, "pga_s": _NUM, "contacts_s": _NUM, "grasps_s": _NUM, "total_s": _NUM},
    description="Planner stage wall times, s",
)


def _root(title: str, description: str, properties: dict[str, Any]) -> dict[str, Any]:
    return {"$schema": _DRAFT, "title": title, "description": description, **_obj(properties)}


JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    "binpick.PgaTiles": _root(
        "binpick.PgaTiles",
        "Depth-image tiles scored as Potential Grasp Areas; boxes are half-open pixel ranges",
        {
            "cycle": _INT,
            "tiles": {
                "type": "array",
                "items": _obj(
                    {
                        "index": _INT,
                        "row0": _INT,
                        "col0": _INT,
                        "row1": _INT,
                        "col1": _INT,
                        "score": _NUM,
                        "n_couples": _INT,
                        "is_pga": _BOOL,
                        "selected": _BOOL,
                    }
                ),
            },
        },
    ),
    "binpick.PlanRecord": _root(
        "binpick.PlanRecord",
        "One planner call: stage timings, why it returned what it did, counts and the chosen grasp",
        {
            "cycle": _INT,
            "reason": _STR,
            "bin_empty": _BOOL,
            "timings": _PLAN_TIMINGS_SCHEMA,
            "counts": _obj(
                {
                    "tiles": _INT,
                    "pga_tiles": _INT,
                    "selected_tiles": _INT,
                    "candidates": _INT,
                    "grasps": _INT,
                    "markers": _INT,
                }
            ),
            "selected_tiles": {"type": "array", "items": _INT},
            "chosen": _GRASP_OR_NULL,
        },
    ),
    "binpick.RobotState": _root(
        "binpick.RobotState",
        "Arm joints (rad), mode and safety status, and the gripper state (m) if known",
        {
            "joints": {"type": "array", "items": _NUM},
            "mode": _STR,
            "safety": _STR,
            "faulted": _BOOL,
            "message": _STR,
            "gripper": {
                "anyOf": [
                    _obj({"width": _NUM, "object_detected": _BOOL, "busy": _BOOL, "force": _NUM}),
                    {"type": "null"},
                ]
            },
        },
    ),
    "binpick.TreeStatus": _root(
        "binpick.TreeStatus",
        "Behaviour-tree node statuses, written whenever the tree's status changed",
        {
            "tick": _INT,
            "nodes": {"type": "array", "items": _obj({"name": _STR, "status": _STR, "feedback": _STR})},
        },
    ),
    "binpick.CycleSummary": _root(
        "binpick.CycleSummary",
        "How one pick cycle ended, with its timings (s)",
        {
            "cycle": _INT,
            "kind": {"type": "string", "enum": [k.value for k in OutcomeKind]},
            "reason": _STR,
            "attempts": _INT,
            "collision": {"type": ["boolean", "null"]},
            "grasp": _GRASP_OR_NULL,
            "timings": _obj(
                {
                    "capture_s": _NUM,
                    "plan": _PLAN_TIMINGS_SCHEMA,
                    "motion_s": _NUM,
                    "cycle_s": _NUM,
                    "sim_s": _NUM,
                }
            ),
        },
    ),
    "binpick.RunSummary": {
        "$schema": _DRAFT,
        "title": "binpick.RunSummary",
        "description": "Free-form summary of the whole run, written by close()",
        "type": "object",
    },
}


#: The message type of each protobuf topic (the rest carry the JSON record named in ``_JSON_TOPICS``).
_PROTO_TOPICS = {
    TOPICS["depth"]: RawImage,
    TOPICS["color"]: CompressedImage,
    TOPICS["calibration"]: CameraCalibration,
    TOPICS["tf"]: FrameTransform,
    TOPICS["cloud"]: PointCloud,
    TOPICS["pga_annotations"]: ImageAnnotations,
    TOPICS["grasps"]: SceneUpdate,
    TOPICS["log"]: Log,
}
_JSON_TOPICS = {
    TOPICS["pga_tiles"]: "binpick.PgaTiles",
    TOPICS["plan"]: "binpick.PlanRecord",
    TOPICS["robot"]: "binpick.RobotState",
    TOPICS["tree"]: "binpick.TreeStatus",
    TOPICS["cycle"]: "binpick.CycleSummary",
    TOPICS["run"]: "binpick.RunSummary",
}


def topic_schemas(record_images: bool = True) -> dict[str, tuple[str, str, str, bytes]]:
    """Every topic the recorder writes: (schema name, message encoding, schema encoding, schema data), the
    same bytes as the file's Schema records (the live view advertises them before the first message)."""
    out: dict[str, tuple[str, str, str, bytes]] = {}
    for topic, cls in _PROTO_TOPICS.items():
        if not record_images and topic in (TOPICS["depth"], TOPICS["color"]):
            continue
        out[topic] = (cls.DESCRIPTOR.full_name, "protobuf", "protobuf",
                      build_file_descriptor_set(cls).SerializeToString())
    for topic, name in _JSON_TOPICS.items():
        out[topic] = (name, "json", "jsonschema", json.dumps(JSON_SCHEMAS[name]).encode())
    return dict(sorted(out.items()))


# --------------------------------------------------------------------------------------------------------------
# helpers


def _jsonable(value: Any) -> Any:
    """Plain JSON value: numpy scalars/arrays to Python, enums to their value, non-finite floats to None."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, Enum):
        return _jsonable(value.value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return [_jsonable(v) for v in value.tolist()]
    if isinstance(value, Path):
        return str(value)
    if is_dataclass(value) and not isinstance(value, type):
        return _jsonable(asdict(value))
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, set, frozenset)):
        return [_jsonable(v) for v in value]
    return str(value)


def _stamp(t_ns: int) -> Timestamp:
    ts = Timestamp()
    ts.FromNanoseconds(int(t_ns))
    return ts


def _quat(R: np.ndarray) -> Quaternion:
    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()  # scalar-last
    return Quaternion(x=float(x), y=float(y), z=float(z), w=float(w))


def _vec3(v: Sequence[float]) -> Vector3:
    return Vector3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _color(r: float, g: float, b: float, a: float = 1.0) -> Color:
    return Color(r=r, g=g, b=b, a=a)


def _kv(**items: Any) -> list[KeyValuePair]:
    return [KeyValuePair(key=k, value=str(v)) for k, v in items.items()]


def _grasp_record(g: Grasp | None) -> dict[str, Any] | None:
    if g is None:
        return None
    return {
        "contact": _jsonable(g.contact),
        "width": float(g.width),
        "approach": _jsonable(g.approach),
        "baseline": _jsonable(g.baseline),
        "score": _jsonable(g.score),
        "tile_index": int(g.tile_index),
    }


def _plan_timings_record(pt: PlanTimings) -> dict[str, Any]:
    return _jsonable(
        {
            "cloud_s": pt.cloud_s,
            "pga_s": pt.pga_s,
            "contacts_s": pt.contacts_s,
            "grasps_s": pt.grasps_s,
            "total_s": pt.total_s,
        }
    )


def _same_grasp(a: Grasp, b: Grasp) -> bool:
    return a is b or (
        a.width == b.width
        and np.array_equal(a.contact, b.contact)
        and np.array_equal(a.approach, b.approach)
        and np.array_equal(a.baseline, b.baseline)
    )


def _format_field(key: str, value: Any) -> str:
    v = _jsonable(value)
    text = v if isinstance(v, str) else json.dumps(v)
    if isinstance(v, str) and (not v or any(c.isspace() for c in v) or "=" in v or '"' in v):
        text = json.dumps(v)
    return f"{key}={text}"


def _depth_to_z16(depth_m: np.ndarray) -> np.ndarray:
    """Metric float depth to millimetres as uint16 (RealSense z16): 0 for invalid, NaN, <=0 or > 65.535 m."""
    with np.errstate(invalid="ignore"):
        mm = np.rint(np.asarray(depth_m, dtype=np.float64) * 1000.0)
        valid = np.isfinite(mm) & (mm > 0) & (mm <= 65535)
    return np.where(valid, mm, 0).astype("<u2")


# --------------------------------------------------------------------------------------------------------------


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
        data = json.dumps(_jsonable(record), allow_nan=False, separators=(",", ":")).encode()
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
        T = np.asarray(T, dtype=float)
        msg = FrameTransform(
            timestamp=_stamp(t),
            parent_frame_id=parent,
            child_frame_id=child,
            translation=_vec3(T[:3, 3]),
            rotation=_quat(T[:3, :3]),
        )
        self._write_proto(TOPICS["tf"], msg, t)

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
            z16 = _depth_to_z16(frame.depth)

        def write() -> None:
            if color_jpeg is not None:
                depth = RawImage(
                    timestamp=_stamp(t),
                    frame_id=CAMERA_FRAME,
                    width=intr.width,
                    height=intr.height,
                    encoding="16UC1",
                    step=intr.width * 2,
                    data=z16.tobytes(),
                )
                self._write_proto(TOPICS["depth"], depth, t)
                color = CompressedImage(timestamp=_stamp(t), frame_id=CAMERA_FRAME, data=color_jpeg, format="jpeg")
                self._write_proto(TOPICS["color"], color, t)
            K = intr.K
            P = np.hstack([K, np.zeros((3, 1))])
            calib = CameraCalibration(
                timestamp=_stamp(t),
                frame_id=CAMERA_FRAME,
                width=intr.width,
                height=intr.height,
                distortion_model="plumb_bob",
                D=[0.0] * 5,
                K=[float(v) for v in K.ravel()],
                R=[float(v) for v in np.eye(3).ravel()],
                P=[float(v) for v in P.ravel()],
            )
            self._write_proto(TOPICS["calibration"], calib, t)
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
        F = PackedElementField.NumericType.FLOAT32
        msg = PointCloud(
            timestamp=_stamp(t),
            frame_id=BASE_FRAME,
            pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
            point_stride=12,
            fields=[
                PackedElementField(name="x", offset=0, type=F),
                PackedElementField(name="y", offset=4, type=F),
                PackedElementField(name="z", offset=8, type=F),
            ],
            data=np.ascontiguousarray(pts).tobytes(),
        )
        self._run(self._write_proto, topic, msg, t)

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
                "score": _jsonable(tile.score),
                "n_couples": int(tile.n_couples),
                "is_pga": bool(tile.is_pga),
                "selected": int(tile.index) in selected,
            }
            for tile in plan.tiles
        ]
        markers = list(plan.grasps[:MAX_GRASP_MARKERS])
        if chosen is not None:
            markers = [g for g in markers if not _same_grasp(g, chosen)]

        def write() -> None:
            t_img = t
            if frame is not None:
                t_img = self._frame_stamps.get((id(frame), int(frame.frame_id), float(frame.stamp_s)), t)
            self._write_json(TOPICS["pga_tiles"], "binpick.PgaTiles", {"cycle": int(cycle), "tiles": tiles}, t)
            self._write_proto(TOPICS["pga_annotations"], self._annotations(tiles, chosen, frame, cycle, t_img), t)
            self._write_proto(TOPICS["grasps"], self._scene(markers, chosen, cycle, t), t)
            record = {
                "cycle": int(cycle),
                "reason": str(plan.reason),
                "bin_empty": bool(plan.bin_empty),
                "timings": _plan_timings_record(plan.timings),
                "counts": {
                    "tiles": len(plan.tiles),
                    "pga_tiles": sum(1 for tile in plan.tiles if tile.is_pga),
                    "selected_tiles": len(plan.selected_tiles),
                    "candidates": len(plan.candidates),
                    "grasps": len(plan.grasps),
                    "markers": len(markers) + (chosen is not None),
                },
                "selected_tiles": sorted(selected),
                "chosen": _grasp_record(chosen),
            }
            self._write_json(TOPICS["plan"], "binpick.PlanRecord", record, t)

        self._run(write)

    @staticmethod
    def _annotations(
        tiles: list[dict[str, Any]], chosen: Grasp | None, frame: RGBDFrame | None, cycle: int, t: int
    ) -> ImageAnnotations:
        ts = _stamp(t)
        ann = ImageAnnotations(metadata=_kv(cycle=cycle))
        for tile in tiles:
            if tile["selected"]:
                colour, thickness = _color(0.1, 0.9, 0.2, 1.0), 3.0
            elif tile["is_pga"]:
                colour, thickness = _color(1.0, 0.8, 0.0, 0.9), 1.5
            else:
                colour, thickness = _color(0.6, 0.6, 0.6, 0.35), 1.0
            r0, c0, r1, c1 = tile["row0"], tile["col0"], tile["row1"], tile["col1"]
            ann.points.append(
                PointsAnnotation(
                    timestamp=ts,
                    type=PointsAnnotation.Type.LINE_LOOP,
                    points=[Point2(x=c0, y=r0), Point2(x=c1, y=r0), Point2(x=c1, y=r1), Point2(x=c0, y=r1)],
                    outline_color=colour,
                    thickness=thickness,
                    metadata=_kv(tile=tile["index"]),
                )
            )
            score = tile["score"]
            if tile["selected"] or (score is not None and score > 0):
                ann.texts.append(
                    TextAnnotation(
                        timestamp=ts,
                        position=Point2(x=c0 + 2, y=r0 + 14),
                        text="nan" if score is None else f"{score:.2f}",
                        font_size=12.0,
                        text_color=colour,
                        background_color=_color(0.0, 0.0, 0.0, 0.5),
                    )
                )
        if chosen is not None and frame is not None:
            pts_base = np.stack([chosen.contact, chosen.contact + chosen.width * chosen.baseline])
            T_cam_base = np.linalg.inv(frame.T_base_camera)
            p = pts_base @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
            if np.all(p[:, 2] > 1e-6):
                intr = frame.intrinsics
                uv = [Point2(x=intr.fx * x / z + intr.cx, y=intr.fy * y / z + intr.cy) for x, y, z in p]
                magenta = _color(1.0, 0.1, 0.9, 1.0)
                ann.points.append(
                    PointsAnnotation(
                        timestamp=ts,
                        type=PointsAnnotation.Type.LINE_STRIP,
                        points=uv,
                        outline_color=magenta,
                        thickness=2.0,
                        metadata=_kv(grasp="chosen"),
                    )
                )
                ann.points.append(
                    PointsAnnotation(
                        timestamp=ts,
                        type=PointsAnnotation.Type.POINTS,
                        points=uv,
                        outline_color=magenta,
                        thickness=8.0,
                    )
                )
        return ann

    @staticmethod
    def _gripper_entity(g: Grasp, entity_id: str, colour: Color, rank: int, cycle: int, t: int) -> SceneEntity:
        R, c, w = g.rotation, g.center, float(g.width)
        q = _quat(R)

        def at(local: Sequence[float]) -> Pose:
            return Pose(position=_vec3(c + R @ np.asarray(local, dtype=float)), orientation=q)

        finger_z = -_FINGER_L / 2 + 0.005
        palm_z = -_FINGER_L - _PALM_H / 2
        cubes = [
            CubePrimitive(pose=at([s * (w / 2 + _FINGER_T / 2), 0.0, finger_z]),
                          size=Vector3(x=_FINGER_T, y=_FINGER_D, z=_FINGER_L), color=colour)
            for s in (-1.0, 1.0)
        ]
        cubes.append(CubePrimitive(pose=at([0.0, 0.0, palm_z]),
                                   size=Vector3(x=w + 2 * _FINGER_T, y=_FINGER_D, z=_PALM_H), color=colour))
        stem = LinePrimitive(
            type=LinePrimitive.Type.LINE_STRIP,
            pose=at([0.0, 0.0, 0.0]),
            thickness=0.004,
            scale_invariant=False,
            points=[Point3(z=-_FINGER_L - _PALM_H), Point3(z=-_FINGER_L - _PALM_H - _STEM_L)],
            color=colour,
        )
        return SceneEntity(
            timestamp=_stamp(t),
            frame_id=BASE_FRAME,
            id=entity_id,
            frame_locked=False,
            metadata=_kv(cycle=cycle, rank=rank, score=f"{g.score:.4f}", width=f"{w:.4f}", tile=g.tile_index),
            cubes=cubes,
            lines=[stem],
        )

    def _scene(self, markers: list[Grasp], chosen: Grasp | None, cycle: int, t: int) -> SceneUpdate:
        clear = SceneEntityDeletion(timestamp=_stamp(t), type=SceneEntityDeletion.Type.ALL)  # older than t
        update = SceneUpdate(deletions=[clear])
        for rank, g in enumerate(markers):
            shade = 0.3 + 0.7 * float(np.clip(g.score, 0.0, 1.0)) if np.isfinite(g.score) else 0.3
            update.entities.append(
                self._gripper_entity(
                    g, f"grasp-{rank:03d}", _color(1.0, 0.55, 0.1, 0.25 + 0.4 * shade), rank, cycle, t
                )
            )
        if chosen is not None:
            green = _color(0.1, 0.9, 0.2, 1.0)
            update.entities.append(self._gripper_entity(chosen, "chosen", green, -1, cycle, t))
        return update

    # -- robot, tree, events ---------------------------------------------------------------------------------

    def log_robot(self, state: RobotState, gripper: GripperState | None, log_time_ns: int | None = None) -> None:
        """base->tcp on /tf and the /robot/state record."""
        t = self._t(log_time_ns)
        record = {
            "joints": _jsonable(np.asarray(state.joints, dtype=float).ravel()),
            "mode": state.mode.value,
            "safety": state.safety.value,
            "faulted": bool(state.faulted),
            "message": str(state.message),
            "gripper": None
            if gripper is None
            else {
                "width": _jsonable(gripper.width),
                "object_detected": bool(gripper.object_detected),
                "busy": bool(gripper.busy),
                "force": _jsonable(gripper.force),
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
        lvl = _LOG_LEVELS.get(str(level).lower(), Log.Level.UNKNOWN)
        text = " ".join([str(message), *(_format_field(k, v) for k, v in fields.items())])
        msg = Log(timestamp=_stamp(t), level=lvl, message=text, name="binpick")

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
            "grasp": _grasp_record(outcome.grasp),
            "timings": {
                "capture_s": _jsonable(tm.capture_s),
                "plan": _plan_timings_record(tm.plan),
                "motion_s": _jsonable(tm.motion_s),
                "cycle_s": _jsonable(tm.cycle_s),
                "sim_s": _jsonable(tm.sim_s),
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


# -- rotation and write failures --------------------------------------------------------------------------------


class RotatingRecorder:
    """A run's log as a series of standalone MCAP files, and a log that cannot break the run.

    Same ``log_*`` methods as :class:`Recorder`. At the end of a cycle (after ``log_outcome``), once the current
    file holds ``rotate_cycles`` cycles or ``rotate_mb`` MB, it is closed (summary section and footer: readable on
    its own) and ``BASE-p0002.mcap`` ... is opened; names sort in the order written. Without limits it writes one
    ``BASE.mcap``, like :meth:`Recorder.open_run`.

    A write that fails (full disk, folder gone) never raises into the run: the file is closed as far as possible,
    every later call is a no-op, and ``failure`` holds the cause (the run loop ends the run with it at the end of
    the cycle). Only opening the first file raises (:class:`CellError` naming the folder and the fix).
    """

    def __init__(self, directory: Path | str, prefix: str = "run", metadata: dict[str, str] | None = None,
                 record_images: bool = True, rotate_mb: float | None = None, rotate_cycles: int | None = None,
                 **kwargs: Any) -> None:
        self._dir = Path(directory)
        self._meta = dict(metadata or {})
        self._record_images = record_images
        self._rotate_bytes = None if rotate_mb is None else int(float(rotate_mb) * 1e6)
        self._rotate_cycles = rotate_cycles
        self._kwargs = kwargs
        self._rotating = rotate_mb is not None or rotate_cycles is not None
        base = f"{prefix}-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}"
        n = 2
        stem = base
        while any(self._dir.glob(f"{stem}.mcap")) or any(self._dir.glob(f"{stem}-p*.mcap")):
            stem = f"{base}-{n}"
            n += 1
        self._stem = stem
        self.paths: list[Path] = []
        self.failure: str | None = None
        self._cycles_in_file = 0
        self._closed = False
        self._current = self._open_next()

    def _open_next(self) -> Recorder:
        part = len(self.paths) + 1
        name = f"{self._stem}-p{part:04d}.mcap" if self._rotating else f"{self._stem}.mcap"
        meta = dict(self._meta, part=str(part))
        rec = Recorder(self._dir / name, metadata=meta, record_images=self._record_images, **self._kwargs)
        self.paths.append(rec.path)
        self._cycles_in_file = 0
        return rec

    @classmethod
    def open_run(cls, directory: Path | str, prefix: str = "run", **kwargs: Any) -> "RotatingRecorder":
        return cls(directory, prefix, **kwargs)

    # -- properties like Recorder's ----------------------------------------------------------------------------
    @property
    def path(self) -> Path:
        return self.paths[-1]

    @property
    def record_images(self) -> bool:
        return self._record_images

    @property
    def closed(self) -> bool:
        return self._closed

    @property
    def message_counts(self) -> dict[str, int]:
        return self._current.message_counts

    def bytes_written(self) -> int:
        """Bytes on disk over every file so far."""
        return sum(p.stat().st_size for p in self.paths if p.exists())

    def __repr__(self) -> str:
        return f"RotatingRecorder({str(self.path)!r}, files={len(self.paths)}, failure={self.failure!r})"

    # -- forwarding --------------------------------------------------------------------------------------------
    def _fail(self, err: Exception) -> None:
        self.failure = str(err)
        self._closed = True
        try:
            self._current.close()
        except Exception:  # noqa: BLE001 - the disk is already failing; the file is closed by close()'s finally
            pass
        import structlog

        # The recorder is closed, so this reaches the console only (its /log copy is skipped).
        structlog.get_logger("binpick").error("logging_stopped", reason=self.failure, mcap=str(self.path))

    def _call(self, name: str, *args: Any, **kwargs: Any) -> None:
        if self._closed:
            return
        try:
            getattr(self._current, name)(*args, **kwargs)
        except InputError as err:  # one unloggable record: skip it, keep logging
            import structlog

            structlog.get_logger("binpick").warning("log_record_skipped", call=name, reason=str(err))
        except CellError as err:
            self._fail(err)

    def log_frame(self, *a: Any, **k: Any) -> None:
        self._call("log_frame", *a, **k)

    def log_cloud(self, *a: Any, **k: Any) -> None:
        self._call("log_cloud", *a, **k)

    def log_plan(self, *a: Any, **k: Any) -> None:
        self._call("log_plan", *a, **k)

    def log_robot(self, *a: Any, **k: Any) -> None:
        self._call("log_robot", *a, **k)

    def log_tree(self, *a: Any, **k: Any) -> None:
        self._call("log_tree", *a, **k)

    def log_event(self, *a: Any, **k: Any) -> None:
        self._call("log_event", *a, **k)

    def flush(self) -> None:
        self._call("flush")

    def structlog_processor(self, logger: Any, method_name: str, event_dict: dict[str, Any]) -> dict[str, Any]:
        if not self._closed:
            self._current.structlog_processor(logger, method_name, event_dict)
        return event_dict

    def log_outcome(self, outcome: PickOutcome, log_time_ns: int | None = None) -> None:
        self._call("log_outcome", outcome, log_time_ns)
        if self._closed:
            return
        self._cycles_in_file += 1
        full = (self._rotate_cycles is not None and self._cycles_in_file >= self._rotate_cycles) or (
            self._rotate_bytes is not None and self._current.path.stat().st_size >= self._rotate_bytes)
        if full:
            try:
                self._current.close()
                self._current = self._open_next()
            except CellError as err:
                self._fail(err)

    def close(self, summary: dict | None = None, log_time_ns: int | None = None) -> None:
        """Finish the current file with the run summary (when given). Never raises for a write failure."""
        if self._closed:
            return
        try:
            self._current.close(summary, log_time_ns)
        except CellError as err:
            self._fail(err)
        self._closed = True

    def __enter__(self) -> "RotatingRecorder":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()
