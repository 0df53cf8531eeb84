"""Depth image -> point clouds in the base frame, bin cropping, normals, outlier removal, downsampling.

Frames (DESIGN.md §3): the camera frame is OpenCV's (x right, y down, z forward along the optical axis); the
pixel in row ``r`` and column ``c`` has its centre at image coordinates ``(u, v) = (c, r)``, so its ray in the
camera frame is ``((c - cx) / fx, (r - cy) / fy, 1)``. ``T_base_camera`` maps camera coordinates to the base
frame. Depth is metric (m) along the optical axis; 0, NaN and inf mean "no return".
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from cell.config import PerceptionConfig
from cell.errors import InputError
from cell.types import BinGeometry, CameraIntrinsics, PGATile, RGBDFrame, check_transform

#: Fewest points a tile cloud may hold; below this ``tile_cloud`` raises :class:`InputError`.
MIN_TILE_POINTS = 30
#: Points higher than this above the bin's top plane are not bin content (arm, cables, noise).
ABOVE_TOP_LIMIT = 0.3


@dataclass(frozen=True, eq=False)
class TileCloud:
    """The single-view cloud of one PGA tile, base frame.

    ``points`` (N,3) float32, ``normals`` (N,3) float32 unit, oriented toward the camera (outward from the
    surfaces it sees), ``pixel`` (N,) int64 flat indices (``row * width + col``) of the depth pixels the
    points came from.
    """

    points: np.ndarray
    normals: np.ndarray
    pixel: np.ndarray

    def __len__(self) -> int:
        return int(self.points.shape[0])


# --------------------------------------------------------------------------------------------------------------
# Back-projection


@functools.lru_cache(maxsize=16)
def _pixel_rays(intrinsics: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel rays with z = 1, cached per intrinsics: two read-only float32 (H*W,) arrays, row-major, of
    the ray's x and y in the camera frame (x and y are kept apart: gathering 1-D arrays is ~3x faster than
    gathering rows of an (H*W, 3) array)."""
    h, w = intrinsics.height, intrinsics.width
    x = ((np.arange(w, dtype=np.float64) - intrinsics.cx) / intrinsics.fx).astype(np.float32)
    y = ((np.arange(h, dtype=np.float64) - intrinsics.cy) / intrinsics.fy).astype(np.float32)
    rx = np.ascontiguousarray(np.broadcast_to(x[None, :], (h, w)).reshape(-1))
    ry = np.ascontiguousarray(np.broadcast_to(y[:, None], (h, w)).reshape(-1))
    rx.setflags(write=False)
    ry.setflags(write=False)
    return rx, ry


def depth_to_points(depth: np.ndarray, intrinsics: CameraIntrinsics, T_base_camera: np.ndarray,
                    mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Back-project the valid pixels of a metric depth image into the base frame.

    Returns ``(points, pixel)``: float32 (N,3) base-frame points and the int64 (N,) flat indices of the
    pixels used, in row-major order. A pixel is used when its depth is finite and > 0 and, if ``mask`` (HxW
    bool) is given, ``mask`` is True there.
    """
    depth = np.asarray(depth)
    h, w = intrinsics.height, intrinsics.width
    if depth.shape != (h, w):
        raise InputError(f"depth image is {depth.shape}, intrinsics say {(h, w)}")
    T = check_transform(T_base_camera, "T_base_camera")
    d = depth.reshape(-1).astype(np.float32, copy=False)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (h, w):
            raise InputError(f"mask is {mask.shape}, expected the depth image's shape {(h, w)}")
        valid &= mask.reshape(-1)
    pixel = np.flatnonzero(valid).astype(np.int64, copy=False)
    rx, ry = _pixel_rays(intrinsics)
    z = d[pixel]
    x = rx[pixel] * z
    y = ry[pixel] * z
    return _to_base(T, x, y, z), pixel


def _to_base(T: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(N, 3) float32 base-frame points of camera-frame coordinates (float32 arithmetic, one column at a time)."""
    R = T[:3, :3].astype(np.float32)
    t = T[:3, 3].astype(np.float32)
    points = np.empty((z.size, 3), dtype=np.float32)
    for k in range(3):
        col = R[k, 0] * x
        col += R[k, 1] * y
        col += R[k, 2] * z
        col += t[k]
        points[:, k] = col
    return points


def box_mask(intrinsics: CameraIntrinsics, box: tuple[int, int, int, int]) -> np.ndarray:
    """(H, W) bool image, True inside the pixel box ``(row0, row1, col0, col1)`` (half-open, clipped to the
    image): the ``mask`` of :func:`depth_to_points` for a box."""
    r0, r1, c0, c1 = (int(b) for b in box)
    mask = np.zeros((intrinsics.height, intrinsics.width), dtype=bool)
    mask[max(r0, 0):max(r1, 0), max(c0, 0):max(c1, 0)] = True
    return mask


def depth_to_grid(depth: np.ndarray, intrinsics: CameraIntrinsics, T_base_camera: np.ndarray,
                  box: tuple[int, int, int, int]) -> np.ndarray:
    """The base-frame points of an image box ``(row0, row1, col0, col1)`` as an (h, w, 3) float64 grid, NaN where
    the depth is invalid: :func:`depth_to_points`'s arithmetic (the same float32 values), on the box only."""
    r0, r1, c0, c1 = box
    h, w = intrinsics.height, intrinsics.width
    depth = np.asarray(depth)
    if depth.shape != (h, w):
        raise InputError(f"depth image is {depth.shape}, intrinsics say {(h, w)}")
    T = check_transform(T_base_camera, "T_base_camera")
    rx, ry = _pixel_rays(intrinsics)
    d = depth.astype(np.float32, copy=False)[r0:r1, c0:c1]
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d > 0)
    z = d[valid]
    x = rx.reshape(h, w)[r0:r1, c0:c1][valid] * z
    y = ry.reshape(h, w)[r0:r1, c0:c1][valid] * z
    grid = np.full(d.shape + (3,), np.nan, dtype=np.float64)
    grid[valid] = _to_base(T, x, y, z)
    return grid


def bin_to_image(points_base: np.ndarray, intrinsics: CameraIntrinsics, T_base_camera: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Base-frame points of the bin -> (u, v, z_camera) (:meth:`CameraIntrinsics.project_base`). Raises
    :class:`InputError` when a point is not in front of the camera."""
    u, v, z = intrinsics.project_base(points_base, T_base_camera)
    if np.any(z <= 1e-6):
        raise InputError("part of the bin lies behind the camera; check T_base_camera (the camera must look at "
                         "the bin, its z axis pointing down into it)")
    return u, v, z


def _pixel_box(u: np.ndarray, v: np.ndarray, intrinsics: CameraIntrinsics) -> tuple[int, int, int, int]:
    """Half-open pixel box covering image coordinates (u, v), clipped to the image."""
    h, w = intrinsics.height, intrinsics.width
    row0 = int(np.clip(np.floor(v.min()), 0, h))
    row1 = int(np.clip(np.ceil(v.max()) + 1, 0, h))
    col0 = int(np.clip(np.floor(u.min()), 0, w))
    col1 = int(np.clip(np.ceil(u.max()) + 1, 0, w))
    return row0, row1, col0, col1


def bin_pixel_box(intrinsics: CameraIntrinsics, T_base_camera: np.ndarray, bin: BinGeometry,
                  margin: float = 0.0, above_top: float = 0.0) -> tuple[int, int, int, int]:
    """``(row0, row1, col0, col1)``, half-open and clipped to the image: the box covering the bin's inner
    rectangle (shrunk by ``margin`` m on every side) projected at floor height and at top height (plus
    ``above_top`` m). Every point of that prism in front of the camera projects into the box."""
    hx, hy = bin.size_x / 2 - margin, bin.size_y / 2 - margin
    if hx <= 0 or hy <= 0:
        raise InputError(f"margin {margin} m leaves nothing of a {bin.size_x} x {bin.size_y} m bin")
    cx, cy = bin.center[0], bin.center[1]
    corners = np.array([[cx + sx * hx, cy + sy * hy, z]
                        for sx in (-1, 1) for sy in (-1, 1) for z in (bin.floor_z, bin.top_z + above_top)])
    u, v, _ = bin_to_image(corners, intrinsics, T_base_camera)
    return _pixel_box(u, v, intrinsics)


def crop_to_bin(points: np.ndarray, bin: BinGeometry, margin: float = 0.0, min_height: float = 0.003) -> np.ndarray:
    """Boolean mask of the points inside the bin's inner rectangle (shrunk by ``margin``), at least
    ``min_height`` above the floor's top surface and no higher than ``top_z + 0.3`` m."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points must be (N, 3), got {points.shape}")
    z = points[:, 2]
    return (bin.contains_xy(points[:, :2], margin) & (z >= bin.floor_z + min_height)
            & (z <= bin.top_z + ABOVE_TOP_LIMIT))


# --------------------------------------------------------------------------------------------------------------
# open3d-backed cloud operations


def _o3d_cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise InputError(f"points must be (N, 3), got {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise InputError("points contain NaN or inf; drop invalid depth first (depth_to_points does)")
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(pts)
    return pcd


def estimate_normals(points: np.ndarray, radius: float, camera_position: np.ndarray, max_nn: int = 30) -> np.ndarray:
    """(N,3) float32 unit normals (local PCA over a hybrid radius / k-nearest neighbourhood), each flipped to
    point toward ``camera_position`` (base frame), i.e. out of the surfaces the camera sees."""
    pcd = _o3d_cloud(points)
    n = len(pcd.points)
    if n == 0:
        return np.zeros((0, 3), dtype=np.float32)
    cam = np.asarray(camera_position, dtype=np.float64).reshape(3)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=float(radius), max_nn=int(max_nn)))
    pcd.orient_normals_towards_camera_location(cam)
    normals = np.asarray(pcd.normals, dtype=np.float64)
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    # A point without enough neighbours gets no usable normal: fall back to the direction to the camera.
    bad = ~np.isfinite(norm[:, 0]) | (norm[:, 0] < 1e-9)
    if np.any(bad):
        to_cam = cam - np.asarray(pcd.points)[bad]
        normals[bad] = to_cam
        norm[bad] = np.linalg.norm(to_cam, axis=1, keepdims=True)
    return (normals / np.maximum(norm, 1e-12)).astype(np.float32)


def remove_outliers(points: np.ndarray, nb_neighbors: int, std_ratio: float) -> np.ndarray:
    """Boolean keep-mask of a statistical outlier filter: a point goes when its mean distance to its
    ``nb_neighbors`` nearest neighbours exceeds the cloud's mean of that by ``std_ratio`` standard deviations
    (the local-density filter against the L515's edge "flying pixels")."""
    pcd = _o3d_cloud(points)
    n = len(pcd.points)
    keep = np.zeros(n, dtype=bool)
    if n <= nb_neighbors:  # too few points to judge density: keep them all
        keep[:] = True
        return keep
    _, ind = pcd.remove_statistical_outlier(nb_neighbors=int(nb_neighbors), std_ratio=float(std_ratio))
    keep[np.asarray(ind, dtype=np.int64)] = True
    return keep


def voxel_downsample(points: np.ndarray, voxel: float) -> np.ndarray:
    """Indices (sorted, int64) of one representative per occupied voxel: the first point (in input order)
    that falls in it. The grid is anchored at the frame origin, so a point's voxel does not depend on the
    rest of the cloud."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points must be (N, 3), got {points.shape}")
    if not voxel > 0:
        raise InputError(f"voxel size must be > 0, got {voxel}")
    if points.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    keys = np.floor(points.astype(np.float64) / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    dims = keys.max(axis=0) + 1
    lin = (keys[:, 0] * dims[1] + keys[:, 1]) * dims[2] + keys[:, 2]
    _, first = np.unique(lin, return_index=True)
    return np.sort(first).astype(np.int64)


# --------------------------------------------------------------------------------------------------------------
# Tile clouds


def tile_mask(intrinsics: CameraIntrinsics, tile: PGATile) -> np.ndarray:
    """HxW bool mask of a tile's half-open pixel box."""
    m = np.zeros((intrinsics.height, intrinsics.width), dtype=bool)
    m[max(tile.row0, 0):max(tile.row1, 0), max(tile.col0, 0):max(tile.col1, 0)] = True
    return m


def tile_cloud(frame: RGBDFrame, tile: PGATile, bin: BinGeometry, cfg: PerceptionConfig) -> TileCloud:
    """The cloud of one tile: its valid pixels, back-projected, cropped to the bin (floor removed), outliers
    removed (``cfg.outlier_neighbors``, ``cfg.outlier_std_ratio``), voxel-downsampled (``cfg.voxel_size``),
    with normals (``cfg.normal_radius``) estimated on the downsampled cloud and oriented toward the camera.

    Raises :class:`InputError` when fewer than 30 points remain (an empty or floor-only tile).
    """
    intr = frame.intrinsics
    points, pixel = depth_to_points(frame.depth, intr, frame.T_base_camera, tile_mask(intr, tile))
    stage = "in the tile's pixel box"
    if points.shape[0] >= MIN_TILE_POINTS:
        keep = crop_to_bin(points, bin)
        points, pixel = points[keep], pixel[keep]
        stage = "inside the bin above its floor"
    if points.shape[0] >= MIN_TILE_POINTS:
        keep = remove_outliers(points, cfg.outlier_neighbors, cfg.outlier_std_ratio)
        points, pixel = points[keep], pixel[keep]
        stage = "after outlier removal"
    if points.shape[0] >= MIN_TILE_POINTS:
        idx = voxel_downsample(points, cfg.voxel_size)
        points, pixel = points[idx], pixel[idx]
        stage = f"after {cfg.voxel_size * 1000:.1f} mm voxel downsampling"
    if points.shape[0] < MIN_TILE_POINTS:
        raise InputError(
            f"tile {tile.index} (rows {tile.row0}:{tile.row1}, cols {tile.col0}:{tile.col1}) has only "
            f"{points.shape[0]} points {stage}; at least {MIN_TILE_POINTS} are needed (empty floor, invalid "
            f"depth, or a tile outside the bin)")
    normals = estimate_normals(points, cfg.normal_radius, np.asarray(frame.T_base_camera)[:3, 3])
    for a in (points, normals, pixel):
        a.setflags(write=False)
    return TileCloud(points=points.astype(np.float32, copy=False), normals=normals, pixel=pixel)


def bin_only_depth(depth: np.ndarray, intrinsics: CameraIntrinsics, T_base_camera: np.ndarray, bin: BinGeometry,
                   margin: float = 0.005, box: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """The depth image with everything that is not inside the bin (its walls, their rims, the world around it)
    replaced by the depth of the bin's floor plane along the same pixel ray.

    Step 1's contour rule looks for depth edges: without this, a wall's rim (1 cm thick, 15 cm above the floor)
    is a perfect "antipodal couple". Invalid pixels stay invalid. Pixels whose point lies outside the inner
    rectangle shrunk by ``margin``, or below the floor, are replaced.

    ``box`` ``(row0, row1, col0, col1)``: only the pixels the caller will read (its tiles' union); the image
    is 0 (no return) outside it, and the same as without ``box`` inside it.
    """
    depth = np.asarray(depth, dtype=np.float32)
    h, w = intrinsics.height, intrinsics.width
    if depth.shape != (h, w):
        raise InputError(f"depth image is {depth.shape}, intrinsics say {(h, w)}")
    T = check_transform(T_base_camera, "T_base_camera")
    mask = None if box is None else box_mask(intrinsics, box)
    pts, pix = depth_to_points(depth, intrinsics, T, mask=mask)
    outside = ~bin.contains_xy(pts[:, :2], margin) | (pts[:, 2] < bin.floor_z - 0.01)
    out = depth.copy().reshape(-1) if mask is None else np.where(mask, depth, np.float32(0.0)).reshape(-1)
    repl = pix[outside]
    # The camera depth of the floor plane along each replaced pixel's ray: base-frame z of the ray (x, y, 1)
    # per unit of camera depth, then the depth at which it meets the floor.
    rx, ry = _pixel_rays(intrinsics)
    R, o = T[:3, :3], T[:3, 3]
    dz = R[2, 0] * rx[repl] + R[2, 1] * ry[repl] + R[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        fd = ((bin.floor_z - o[2]) / dz).astype(np.float32)
    out[repl] = np.where(np.isfinite(fd) & (fd > 0), fd, 0.0)
    return out.reshape(h, w)
