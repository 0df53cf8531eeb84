"""Foxglove messages the recorder writes: images, calibration, transforms, the point cloud, the PGA tiles and
grasp contacts drawn on the image, the gripper markers of the ranked grasps, and log lines. Each function
builds one protobuf message; none writes anything."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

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
from scipy.spatial.transform import Rotation

from cell.recorder.records import format_field
from cell.recorder.schemas import BASE_FRAME, CAMERA_FRAME
from cell.types import CameraIntrinsics, Grasp, RGBDFrame

__all__ = [
    "MAX_GRASP_MARKERS",
    "camera_calibration",
    "colour_image",
    "depth_image",
    "depth_to_z16",
    "frame_transform",
    "grasp_markers",
    "grasp_scene",
    "log_level",
    "log_message",
    "point_cloud",
    "same_grasp",
    "tile_annotations",
]

#: At most this many ranked grasps are drawn on /planning/grasps (plus the chosen one); /planning/plan counts all.
MAX_GRASP_MARKERS = 100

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
# building blocks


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


# --------------------------------------------------------------------------------------------------------------
# camera and transforms


def depth_to_z16(depth_m: np.ndarray) -> np.ndarray:
    """Metric float depth to millimetres as uint16 (RealSense z16): 0 for invalid, NaN, <=0 or > 65.535 m."""
    with np.errstate(invalid="ignore"):
        mm = np.rint(np.asarray(depth_m, dtype=np.float64) * 1000.0)
        valid = np.isfinite(mm) & (mm > 0) & (mm <= 65535)
    return np.where(valid, mm, 0).astype("<u2")


def depth_image(intr: CameraIntrinsics, z16: np.ndarray, t: int) -> RawImage:
    """/camera/depth: 16UC1 millimetres (0 = invalid) in the camera frame."""
    return RawImage(
        timestamp=_stamp(t),
        frame_id=CAMERA_FRAME,
        width=intr.width,
        height=intr.height,
        encoding="16UC1",
        step=intr.width * 2,
        data=z16.tobytes(),
    )


def colour_image(jpeg: bytes, t: int) -> CompressedImage:
    """/camera/color: the JPEG-encoded colour image."""
    return CompressedImage(timestamp=_stamp(t), frame_id=CAMERA_FRAME, data=jpeg, format="jpeg")


def camera_calibration(intr: CameraIntrinsics, t: int) -> CameraCalibration:
    """/camera/calibration: K, P = [K | 0], no distortion."""
    K = intr.K
    P = np.hstack([K, np.zeros((3, 1))])
    return CameraCalibration(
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


def frame_transform(parent: str, child: str, T: np.ndarray, t: int) -> FrameTransform:
    """/tf: ``T`` (4x4, the child's pose in the parent frame)."""
    T = np.asarray(T, dtype=float)
    return FrameTransform(
        timestamp=_stamp(t),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=_vec3(T[:3, 3]),
        rotation=_quat(T[:3, :3]),
    )


def point_cloud(pts: np.ndarray, t: int) -> PointCloud:
    """x, y, z float32 points (``pts``: finite rows, little-endian float32) in the base frame."""
    F = PackedElementField.NumericType.FLOAT32
    return PointCloud(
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


# --------------------------------------------------------------------------------------------------------------
# planning


def same_grasp(a: Grasp, b: Grasp) -> bool:
    return a is b or (
        a.width == b.width
        and np.array_equal(a.contact, b.contact)
        and np.array_equal(a.approach, b.approach)
        and np.array_equal(a.baseline, b.baseline)
    )


def grasp_markers(grasps: Sequence[Grasp], chosen: Grasp | None) -> list[Grasp]:
    """The ranked grasps drawn on /planning/grasps: the first ``MAX_GRASP_MARKERS``, the chosen one left out
    (it is drawn on its own)."""
    markers = list(grasps[:MAX_GRASP_MARKERS])
    if chosen is not None:
        markers = [g for g in markers if not same_grasp(g, chosen)]
    return markers


def tile_annotations(
    tiles: list[dict[str, Any]], chosen: Grasp | None, frame: RGBDFrame | None, cycle: int, t: int
) -> ImageAnnotations:
    """/camera/pga_annotations: tile outlines (selected green, PGAs yellow, the rest grey) with their scores, and
    the chosen grasp's contacts projected onto ``frame``'s image when both are given."""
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
            u, v = frame.intrinsics.project(p)
            uv = [Point2(x=x, y=y) for x, y in zip(u.tolist(), v.tolist())]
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


def grasp_scene(markers: list[Grasp], chosen: Grasp | None, cycle: int, t: int) -> SceneUpdate:
    """/planning/grasps: delete-all, then one gripper per marker (orange, brighter = higher score) and the
    chosen one (green, id "chosen")."""
    clear = SceneEntityDeletion(timestamp=_stamp(t), type=SceneEntityDeletion.Type.ALL)  # older than t
    update = SceneUpdate(deletions=[clear])
    for rank, g in enumerate(markers):
        shade = 0.3 + 0.7 * float(np.clip(g.score, 0.0, 1.0)) if np.isfinite(g.score) else 0.3
        update.entities.append(
            _gripper_entity(g, f"grasp-{rank:03d}", _color(1.0, 0.55, 0.1, 0.25 + 0.4 * shade), rank, cycle, t)
        )
    if chosen is not None:
        green = _color(0.1, 0.9, 0.2, 1.0)
        update.entities.append(_gripper_entity(chosen, "chosen", green, -1, cycle, t))
    return update


# --------------------------------------------------------------------------------------------------------------
# log lines


def log_level(level: str) -> int:
    """A structlog/logging level name (case-insensitive) as a foxglove.Log level; unknown -> UNKNOWN."""
    return _LOG_LEVELS.get(str(level).lower(), Log.Level.UNKNOWN)


def log_message(level: int, message: str, fields: dict[str, Any], t: int) -> Log:
    """/log: ``message`` with ``fields`` appended as key=value."""
    text = " ".join([str(message), *(format_field(k, v) for k, v in fields.items())])
    return Log(timestamp=_stamp(t), level=level, message=text, name="binpick")
