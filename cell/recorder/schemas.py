"""The recorder's vocabulary: topics, frame names, the JSON Schemas of our own records and the schema of every
topic (the same bytes as the file's Schema records)."""

from __future__ import annotations

import json
from typing import Any

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap_protobuf.schema import build_file_descriptor_set

from cell.types import OutcomeKind

__all__ = ["BASE_FRAME", "CAMERA_FRAME", "JSON_SCHEMAS", "TCP_FRAME", "TOPICS", "topic_schemas"]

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


CAMERA_FRAME = "camera"
BASE_FRAME = "base"
TCP_FRAME = "tcp"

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
        "opening": _NUM,
    },
    description="Antipodal grasp (p, w, a, b) in the base frame, and the approach's opening (null: the "
                "gripper's default), m",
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

