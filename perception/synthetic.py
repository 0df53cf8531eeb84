"""Exact synthetic depth images for tests and examples: a pinhole camera ray-cast against a floor plane,
axis-aligned boxes, horizontal cylinders and convex polytopes such as sloped ridges (base frame). No physics, no
noise unless asked."""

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


@dataclass(frozen=True)
class Sphere:
    """Sphere of radius ``r`` about ``center`` (base frame)."""

    center: tuple[float, float, float]
    r: float


@dataclass(frozen=True)
class Polytope:
    """Convex polytope, base frame: the points ``p`` with ``n . p <= c`` for every plane ``(nx, ny, nz, c)``."""

    planes: tuple[tuple[float, float, float, float], ...]


def ridge_y(x: float, y0: float, y1: float, bottom: float, height: float, lean_deg: float,
            floor_z: float = 0.0) -> Polytope:
    """A prism along base y from ``y0`` to ``y1`` on the floor, centred on ``x``: ``bottom`` wide (m) at the
    floor and ``height`` tall, its two long sides leaning ``lean_deg`` from vertical toward each other (a
    trapezoid in section, as a wedge or a chamfered bar; the top must stay wider than 0)."""
    t = float(np.tan(np.radians(lean_deg)))
    if bottom / 2 - height * t <= 0:
        raise ValueError("the sides meet below the top: a lower height or a smaller lean")
    c, s = float(np.cos(np.radians(lean_deg))), float(np.sin(np.radians(lean_deg)))
    # Right side: through (x + bottom/2, floor), outward normal (cos, 0, sin); left side mirrored.
    return Polytope(planes=(
        (0.0, 0.0, -1.0, -floor_z), (0.0, 0.0, 1.0, floor_z + height),
        (0.0, -1.0, 0.0, -y0), (0.0, 1.0, 0.0, y1),
        (c, 0.0, s, c * (x + bottom / 2) + s * floor_z),
        (-c, 0.0, s, -c * (x - bottom / 2) + s * floor_z),
    ))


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
                 polytopes: tuple[Polytope, ...] = (), spheres: tuple[Sphere, ...] = (), noise_std: float = 0.0,
                 rng: np.random.Generator | None = None) -> np.ndarray:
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
        for sp in spheres:
            oc = o - np.asarray(sp.center, dtype=np.float64)
            a = np.einsum("ij,ij->i", d, d)
            b = 2 * (d @ oc)
            disc = b * b - 4 * a * (oc @ oc - sp.r ** 2)
            t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
            best = np.where((disc >= 0) & (t > 0), np.minimum(best, t), best)
        for poly in polytopes:
            enter = np.zeros(d.shape[0])
            leave = np.full(d.shape[0], np.inf)
            for nx, ny, nz, c in poly.planes:
                n = np.array([nx, ny, nz])
                den = d @ n
                t = (c - n @ o) / den
                enter = np.where(den < 0, np.maximum(enter, t), enter)
                leave = np.where(den > 0, np.minimum(leave, t), leave)
                if n @ o > c:   # outside this plane and moving along it: never inside
                    leave = np.where(den == 0, -np.inf, leave)
            hit = (enter <= leave) & (enter > 0)
            best = np.where(hit, np.minimum(best, enter), best)
    depth = np.where(np.isfinite(best), best, 0.0)
    if noise_std > 0:
        rng = rng if rng is not None else np.random.default_rng(0)
        depth = np.where(depth > 0, depth + rng.normal(0.0, noise_std, depth.shape) * depth ** 2, 0.0)
    return depth.reshape(h, w).astype(np.float32)
