"""The object set: pybullet_data's ``random_urdfs`` (1000 V-HACD shapes), filtered to what fits the gripper."""

from __future__ import annotations

import functools
import re
from pathlib import Path

import numpy as np

#: random_urdfs whose meshes are broken (NaN vertices) and are never loaded.
BROKEN_OBJECTS = frozenset({168})
#: Thinnest object kept (m): flatter ones lie too low for finger pads to close on their sides.
MIN_THICKNESS = 0.02
#: Longest object kept (m): it must fit one PGA tile.
MAX_LENGTH = 0.16


def urdf_path(data_path: Path, index: int) -> Path:
    return data_path / "random_urdfs" / f"{index:03d}" / f"{index:03d}.urdf"


@functools.lru_cache(maxsize=1024)
def unit_mesh(data_path: Path, index: int):
    """The object's collision mesh (trimesh) with its URDF's mesh scale applied, at globalScaling 1; None
    when it is unreadable or has non-finite vertices."""
    import trimesh

    urdf = urdf_path(data_path, index)
    try:
        text = urdf.read_text()
        fn = re.search(r"<collision>.*?filename=\"([^\"]+)\"", text, re.S).group(1)
        m = re.search(r"<collision>.*?scale=\"([^\"]+)\"", text, re.S)
        scale = np.array([float(v) for v in m.group(1).split()]) if m else np.ones(3)
        mesh = trimesh.load(urdf.parent / fn, force="mesh")
    except (OSError, AttributeError, ValueError, IndexError):
        return None
    vertices = np.asarray(mesh.vertices) * scale
    if len(vertices) < 4 or not np.all(np.isfinite(vertices)):
        return None
    return trimesh.Trimesh(vertices, mesh.faces, process=False)


@functools.lru_cache(maxsize=1024)
def unit_extents(data_path: Path, index: int) -> np.ndarray | None:
    """Sorted extents (m) of the collision mesh's oriented bounding box at globalScaling 1; None if unreadable."""
    mesh = unit_mesh(data_path, index)
    if mesh is None:
        return None
    try:
        ext = np.sort(np.asarray(mesh.bounding_box_oriented.primitive.extents, dtype=float))
    except ValueError:
        return None
    return ext if np.all(np.isfinite(ext)) else None


@functools.lru_cache(maxsize=1024)
def unit_volume(data_path: Path, index: int) -> float | None:
    """Volume (m^3) of the collision mesh's convex hull at globalScaling 1; None if unreadable."""
    mesh = unit_mesh(data_path, index)
    if mesh is None:
        return None
    try:
        vol = float(mesh.convex_hull.volume)
    except ValueError:
        return None
    return vol if np.isfinite(vol) and vol > 0 else None


def fits_gripper(data_path: Path, index: int, scale: float, max_width: float) -> bool:
    """Thick enough to close on, narrow enough across its middle extent, short enough for a tile."""
    if index in BROKEN_OBJECTS:
        return False
    ext = unit_extents(data_path, index)
    if ext is None:
        return False
    e = ext * scale
    return bool(e[0] >= MIN_THICKNESS and e[1] <= 0.8 * max_width and e[2] <= MAX_LENGTH)
