"""Exact synthetic depth images for tests and examples: a pinhole camera ray-cast against a floor plane,
axis-aligned boxes and horizontal cylinders (base frame). No physics, no noise unless asked."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cell.types import CameraIntrinsics


@dataclass(frozen=True)
class Box:
    """Axis-aligned box, base frame: ``lo`` and ``hi`` corners (m)."""

    lo: tuple[float, float, float]
    hi: tuple[float, float, float]


@dataclass(frozen=True)
class CylinderY:
    """Cylinder with its axis parallel to base y through ``(x, z)``, from ``y0`` to ``y1``, radius ``r``."""

    x: float
    z: float
    r: float
    y0: float
    y1: float


def top_down_pose(x: float, y: float, height: float, yaw: float = 0.0) -> np.ndarray:
    """``T_base_camera`` of a camera at ``(x, y, height)`` looking straight down (camera z = base -z); with
    ``yaw = 0`` camera x is base +x and camera y is base -y; ``yaw`` turns the camera about base z."""
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = Rz @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (x, y, height)
    return T


def render_depth(intrinsics: CameraIntrinsics, T_base_camera: np.ndarray, floor_z: float | None = 0.0,
                 boxes: tuple[Box, ...] = (), cylinders: tuple[CylinderY, ...] = (),
                 noise_std: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
    """Metric depth (float32, along the optical axis) of the scene; 0 where a ray hits nothing."""
    h, w = intrinsics.height, intrinsics.width
    cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    ray_cam = np.stack([(cols - intrinsics.cx) / intrinsics.fx, (rows - intrinsics.cy) / intrinsics.fy,
                        np.ones_like(cols)], axis=-1).reshape(-1, 3)
    R, o = T_base_camera[:3, :3], T_base_camera[:3, 3]
    d = ray_cam @ R.T  # ray(t) = o + t d, with t the depth along the optical axis
    best = np.full(d.shape[0], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        if floor_z is not None:
            t = (floor_z - o[2]) / d[:, 2]
            best = np.where((t > 0) & np.isfinite(t), np.minimum(best, t), best)
        for bx in boxes:
            lo, hi = np.asarray(bx.lo), np.asarray(bx.hi)
            t1 = (lo - o) / d
            t2 = (hi - o) / d
            tn = np.nanmax(np.minimum(t1, t2), axis=1)
            tf = np.nanmin(np.maximum(t1, t2), axis=1)
            hit = (tn <= tf) & (tn > 0)
            best = np.where(hit, np.minimum(best, tn), best)
        for cy in cylinders:
            ox, oz = o[0] - cy.x, o[2] - cy.z
            a = d[:, 0] ** 2 + d[:, 2] ** 2
            b = 2 * (ox * d[:, 0] + oz * d[:, 2])
            c = ox ** 2 + oz ** 2 - cy.r ** 2
            disc = b * b - 4 * a * c
            t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
            y = o[1] + t * d[:, 1]
            hit = (disc >= 0) & (t > 0) & (y >= cy.y0) & (y <= cy.y1)
            best = np.where(hit, np.minimum(best, t), best)
    depth = np.where(np.isfinite(best), best, 0.0)
    if noise_std > 0:
        rng = rng if rng is not None else np.random.default_rng(0)
        depth = np.where(depth > 0, depth + rng.normal(0.0, noise_std, depth.shape) * depth ** 2, 0.0)
    return depth.reshape(h, w).astype(np.float32)
