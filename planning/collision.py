"""Swept-volume check of the gripper along its approach, against the bin cloud and the bin's walls.

In the grasp frame (origin at the grasp centre between the pads, x = baseline b, z = approach a pointing into
the object) the open gripper is a few boxes: two fingers whose inner faces stand
``approach_clearance`` outside the contacts, and the palm ``finger_length`` behind the pad centres. The
gripper reaches the grasp by moving along +z from the pre-grasp, so everything it sweeps is each box extended
back along -z. A grasp is free when no obstacle point lies in any swept box: the scene (every object, the
target included, so an object wider below its contacts or taller than the fingers is caught too), the inner
faces of the bin's walls and its floor.
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.spatial import cKDTree

from cell.config import GripperConfig
from cell.types import BinGeometry, Grasp

#: Finger tip below the pad centre (m): the sim gripper's geometry, and a typical pad.
FINGER_TIP = 0.006
#: How far back along the approach the sweep is checked (m): beyond it the arm is above the bin.
SWEEP_BACK = 0.30
#: Sampling step of the wall and floor obstacle points (m).
WALL_STEP = 0.008


@functools.lru_cache(maxsize=8)
def bin_obstacle_points(bin: BinGeometry) -> np.ndarray:
    """Points on the inner faces of the bin's four walls and on its floor (base frame), read-only."""
    cx, cy, cz = bin.center
    hx, hy = bin.size_x / 2, bin.size_y / 2
    zs = np.arange(cz, bin.top_z + 1e-9, WALL_STEP)
    xs = np.arange(cx - hx, cx + hx + 1e-9, WALL_STEP)
    ys = np.arange(cy - hy, cy + hy + 1e-9, WALL_STEP)
    parts = []
    for x in (cx - hx, cx + hx):
        Y, Z = np.meshgrid(ys, zs)
        parts.append(np.column_stack([np.full(Y.size, x), Y.ravel(), Z.ravel()]))
    for y in (cy - hy, cy + hy):
        X, Z = np.meshgrid(xs, zs)
        parts.append(np.column_stack([X.ravel(), np.full(X.size, y), Z.ravel()]))
    X, Y = np.meshgrid(xs, ys)
    parts.append(np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, cz)]))
    pts = np.concatenate(parts)
    pts.setflags(write=False)
    return pts


def gripper_boxes(gripper: GripperConfig, width: float) -> np.ndarray:
    """(3, 2, 3) boxes [lo, hi] in the grasp frame: left finger, right finger, palm; swept back along -z."""
    c = gripper.approach_clearance
    t = gripper.finger_thickness
    fy = gripper.finger_width / 2
    inner = width / 2 + c
    back = -(gripper.d + SWEEP_BACK)
    fingers = [
        [[inner, -fy, back], [inner + t, fy, FINGER_TIP]],
        [[-inner - t, -fy, back], [-inner, fy, FINGER_TIP]],
    ]
    px, py = gripper.palm_width / 2, gripper.palm_thickness / 2
    palm = [[-max(px, inner + t), -py, back], [max(px, inner + t), py, -gripper.finger_length]]
    return np.array(fingers + [palm], dtype=float)


def sweep_collisions(grasps: tuple[Grasp, ...] | list[Grasp], scene_points: np.ndarray, bin: BinGeometry,
                     gripper: GripperConfig, tolerance: float = 0.002) -> np.ndarray:
    """(K,) bool: True where the gripper, swept along grasp k's approach to it, meets an obstacle point.

    ``tolerance`` shrinks the boxes a little (m) so sensor noise on the contact surface itself does not count.
    """
    K = len(grasps)
    hit = np.zeros(K, dtype=bool)
    if K == 0:
        return hit
    obstacles = np.concatenate([np.asarray(scene_points, dtype=float).reshape(-1, 3), bin_obstacle_points(bin)])
    tree = cKDTree(obstacles[:, :2])
    reach = gripper.d + SWEEP_BACK + max(gripper.palm_width, gripper.max_width) + 0.05
    for k, g in enumerate(grasps):
        idx = tree.query_ball_point(g.center[:2], reach)
        if not idx:
            continue
        local = (obstacles[idx] - g.center) @ g.rotation  # rows: R^T (p - c)
        for lo, hi in gripper_boxes(gripper, g.width):
            inside = np.all((local >= lo + tolerance) & (local <= hi - tolerance), axis=1)
            if np.any(inside):
                hit[k] = True
                break
    return hit
