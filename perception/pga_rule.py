"""Step 1 without a network: Potential Grasp Areas by the paper's labelling rule (IV-B).

On the depth image, pixels whose depth-gradient magnitude exceeds ``cfg.gradient_threshold`` are object
contours; two contour pixels make an *antipodal couple* when their gradients are opposite and they face each
other across the object, closer than the gripper's opening, and both leave room for a finger beside them.
A tile is a PGA when it holds at least ``cfg.min_couples`` couples.

Conventions: pixels are ``(row, col)``; image coordinates ``(u, v) = (col, row)``; the gradient is taken in
metric image-plane coordinates (camera x right, y down), so ``g = (dz/dx, dz/dy)`` is dimensionless (m/m) and
points toward *increasing* depth, i.e. from an object toward what lies behind it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial import cKDTree

from cell.config import PerceptionConfig
from cell.errors import InputError
from cell.types import BinGeometry, CameraIntrinsics, PGATile
from perception.cloud import bin_to_image

#: Contour pixels kept for pairing; above this they are subsampled with a fixed stride (deterministic).
MAX_CONTOUR_POINTS = 3000
#: Gaussian pre-smoothing (pixels) and Sobel aperture of the gradient. Together they bring the gradient of
#: 1 mm depth noise at 1 m (2.2 mm pixels) to ~0.07 m/m rms (a 3x3 Sobel alone: 0.28, above the threshold).
GRADIENT_SIGMA_PX = 1.0
SOBEL_KSIZE = 5
SOBEL_SCALE = 1.0 / 128.0  # a 5x5 Sobel of a unit ramp is 128: this gives depth change per pixel
#: One-pixel depth rises compared by the object-side test, ahead of a contour pixel (>= MIN_PROBE_PX).
SIDE_WINDOW_PX = 3
#: The finger strip beside a contour pixel starts this many pixels out (past the edge's own pixels) and ends
#: a finger width (``cfg.finger_clearance``) out; past holes, the ray reads up to PROBE_REACH finger widths.
MIN_PROBE_PX = 3.0
PROBE_REACH = 2.0
#: Scale of the normalisation of ``tile_input``: (depth - median) / this, clipped to [-3, 3].
TILE_INPUT_SCALE = 0.05


@dataclass(frozen=True, eq=False)
class Couples:
    """Antipodal contour couples: ``p1``, ``p2`` (M,2) int64 pixels ``(row, col)`` and ``width_m`` (M,) their
    metric distance (m). ``p1 -> p2`` crosses the object: it points against p1's gradient and along p2's."""

    p1: np.ndarray
    p2: np.ndarray
    width_m: np.ndarray

    def __len__(self) -> int:
        return int(self.width_m.shape[0])

    @staticmethod
    def empty() -> "Couples":
        return Couples(np.zeros((0, 2), np.int64), np.zeros((0, 2), np.int64), np.zeros(0, np.float64))


# --------------------------------------------------------------------------------------------------------------
# Tiles


def make_tiles(intrinsics: CameraIntrinsics, T_base_camera: np.ndarray, bin: BinGeometry,
               cfg: PerceptionConfig) -> tuple[PGATile, ...]:
    """``cfg.tiles_x * cfg.tiles_y`` overlapping square tiles of side ``cfg.tile_size`` on the bin floor.

    Tile centres are spread evenly so the first and last tiles of each row/column touch the inner walls
    (all centred on the bin when a tile is larger than the bin). Each tile's pixel box is centred on its
    centre's projection at floor height, with the metric side converted at that point's depth, clipped to the
    image. Order is row-major over the bin grid: ``index = iy * tiles_x + ix``, ``ix`` counting along base +x
    and ``iy`` along base +y. Scores are 0.
    """
    half = cfg.tile_size / 2

    def centres(c: float, size: float, n: int) -> np.ndarray:
        span = max(size / 2 - half, 0.0)
        return np.full(1, c) if n == 1 else np.linspace(c - span, c + span, n)

    xs = centres(bin.center[0], bin.size_x, cfg.tiles_x)
    ys = centres(bin.center[1], bin.size_y, cfg.tiles_y)
    gx, gy = np.meshgrid(xs, ys)  # (tiles_y, tiles_x): row-major with ix fastest
    pts = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, bin.floor_z)])
    u, v, z = bin_to_image(pts, intrinsics, T_base_camera)
    hc = half * intrinsics.fx / z
    hr = half * intrinsics.fy / z
    h, w = intrinsics.height, intrinsics.width
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(v))):
        raise InputError("the bin's tiles do not project into the image: check the camera's intrinsics and "
                         "T_base_camera")
    # Rounded half to even (as Python's round), then clipped to the image.
    rows0, rows1 = (np.clip(np.rint(x), 0, h).astype(int).tolist() for x in (v - hr, v + hr))
    cols0, cols1 = (np.clip(np.rint(x), 0, w).astype(int).tolist() for x in (u - hc, u + hc))
    return tuple(PGATile(index=i, row0=rows0[i], col0=cols0[i], row1=rows1[i], col1=cols1[i], score=0.0,
                         n_couples=0) for i in range(pts.shape[0]))


def union_box(tiles: tuple[PGATile, ...] | list[PGATile]) -> tuple[int, int, int, int]:
    """``(row0, row1, col0, col1)`` covering every tile."""
    if not tiles:
        raise InputError("no tiles given")
    return (min(t.row0 for t in tiles), max(t.row1 for t in tiles),
            min(t.col0 for t in tiles), max(t.col1 for t in tiles))


# --------------------------------------------------------------------------------------------------------------
# The couple rule


def fill_invalid(depth: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Invalid pixels filled by Navier-Stokes inpainting from their valid surroundings, so holes create
    neither steps (fake contours) nor fake free space."""
    filled = np.where(valid, depth, 0.0).astype(np.float32)
    if not valid.all():
        filled = cv2.inpaint(filled, (~valid).astype(np.uint8), 3, cv2.INPAINT_NS)
    return filled


def _sample(img: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    r = np.clip(np.rint(rows), 0, img.shape[0] - 1).astype(np.intp)
    c = np.clip(np.rint(cols), 0, img.shape[1] - 1).astype(np.intp)
    return img[r, c]


def _valid_ray(depth: np.ndarray, valid: np.ndarray, filled: np.ndarray, rows: np.ndarray, cols: np.ndarray,
               dr: np.ndarray, dc: np.ndarray, reach: int) -> np.ndarray:
    """(n, reach) depths at 1..reach pixels along (dr, dc) from each pixel, invalid samples replaced by the
    next valid sample farther along (the inpainted value where none is left within reach)."""
    k = np.arange(1, reach + 1, dtype=np.float64)[None, :]
    rr = rows[:, None] + k * dr[:, None]
    cc = cols[:, None] + k * dc[:, None]
    ok = _sample(valid, rr, cc)
    out = np.where(ok, _sample(depth, rr, cc), _sample(filled, rr, cc)).astype(np.float64)
    for j in range(reach - 2, -1, -1):
        take = ~ok[:, j] & ok[:, j + 1]
        out[take, j] = out[take, j + 1]
        ok[:, j] |= ok[:, j + 1]
    return out


def _check_box(box, h: int, w: int) -> tuple[int, int, int, int]:
    if box is None:
        return 0, h, 0, w
    r0, r1, c0, c1 = (int(b) for b in box)
    r0, r1 = max(r0, 0), min(r1, h)
    c0, c1 = max(c0, 0), min(c1, w)
    return r0, r1, c0, c1


def find_couples(depth: np.ndarray, intrinsics: CameraIntrinsics, cfg: PerceptionConfig, max_width: float,
                 box: tuple[int, int, int, int] | None = None) -> Couples:
    """Antipodal contour couples of a metric depth image (0/NaN = invalid), optionally only in ``box``
    (``row0, row1, col0, col1``, half-open; both points of a couple lie in it).

    1. Invalid depth is inpainted for the gradient only. A contour pixel must itself be valid, and the
       depths read along its gradient skip invalid pixels (each takes the next valid depth beyond it), so a
       hole is neither an edge nor free space; an edge seen across a shadow band still counts.
    2. Gradient: 5x5 Sobel of the depth (Gaussian-smoothed, sigma 1 px) per pixel, times ``f / depth`` (the
       inverse pixel footprint): m/m.
       Contour pixel: magnitude > ``cfg.gradient_threshold``, and the nearer pixel of the edge: the rise of
       depth from it to the next pixel along the gradient is positive and the largest of the one-pixel rises
       from one pixel behind to 3 pixels ahead (a one-pixel-thin contour on the object side).
    3. Free for a finger: every depth from 3 px to one finger width (``cfg.finger_clearance`` m, converted to
       pixels at the point's depth) out along the gradient is at least ``cfg.finger_clearance`` deeper than
       the contour pixel.
    4. Couples (cKDTree pairs within the pixel radius of ``max_width``): gradients opposite within
       ``cfg.couple_angle_tol_deg``, the segment p1 -> p2 against g1 and along g2 within the same tolerance
       (angles in the metric image plane), 3-D distance below ``max_width``.
    """
    depth = np.asarray(depth)
    h, w = intrinsics.height, intrinsics.width
    if depth.shape != (h, w):
        raise InputError(f"depth image is {depth.shape}, intrinsics say {(h, w)}")
    if not max_width > 0:
        raise InputError(f"max_width must be > 0, got {max_width}")
    r0, r1, c0, c1 = _check_box(box, h, w)
    if r1 <= r0 or c1 <= c0:
        return Couples.empty()
    fx, fy = intrinsics.fx, intrinsics.fy
    with np.errstate(invalid="ignore"):
        inner = depth[r0:r1, c0:c1]
        inner_valid = np.isfinite(inner) & (inner > 0)
    if not inner_valid.any():
        return Couples.empty()
    z_min = float(inner[inner_valid].min())
    probe_px_max = cfg.finger_clearance * max(fx, fy) / z_min
    m = int(math.ceil(max(PROBE_REACH * probe_px_max, MIN_PROBE_PX, SIDE_WINDOW_PX + 1))) + SOBEL_KSIZE \
        + int(math.ceil(3 * GRADIENT_SIGMA_PX))
    R0, R1, C0, C1 = max(r0 - m, 0), min(r1 + m, h), max(c0 - m, 0), min(c1 + m, w)
    crop = np.asarray(depth[R0:R1, C0:C1], dtype=np.float32)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(crop) & (crop > 0)
    filled = fill_invalid(crop, valid)
    z_safe = np.maximum(filled, 1e-3)
    smooth = cv2.GaussianBlur(filled, (0, 0), GRADIENT_SIGMA_PX)
    gx = cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=SOBEL_KSIZE, scale=SOBEL_SCALE) * (fx / z_safe)
    gy = cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=SOBEL_KSIZE, scale=SOBEL_SCALE) * (fy / z_safe)
    mag = np.hypot(gx, gy)

    cand = valid & (mag > cfg.gradient_threshold)
    inside = np.zeros_like(cand)
    inside[r0 - R0:r1 - R0, c0 - C0:c1 - C0] = True
    cand &= inside
    rows, cols = np.nonzero(cand)
    if rows.size < 2:
        return Couples.empty()
    zp = filled[rows, cols].astype(np.float64)
    nx = (gx[rows, cols] / mag[rows, cols]).astype(np.float64)  # metric gradient direction (camera x, y)
    ny = (gy[rows, cols] / mag[rows, cols]).astype(np.float64)
    # The same direction in pixels (differs from the metric one only when fx != fy).
    pu, pv = nx * fx, ny * fy
    pn = np.hypot(pu, pv)
    pu, pv = pu / pn, pv / pn

    # Depth along the gradient ray, 1..reach pixels ahead, read from *valid* pixels only: an invalid sample
    # takes the value of the next valid one beyond it (holes are unknown, not edges and not free space).
    probe_px = cfg.finger_clearance * np.hypot(nx * fx, ny * fy) / zp  # a finger width in pixels, along g
    reach = int(math.ceil(max(PROBE_REACH * float(probe_px.max()), MIN_PROBE_PX, SIDE_WINDOW_PX + 1)))
    ray = _valid_ray(crop, valid, filled, rows, cols, pv, pu, reach)

    # Object side: the pixel just before the largest one-pixel rise of depth along the gradient, among the
    # rises from one pixel behind to SIDE_WINDOW_PX ahead (one-pixel-thin, robust to noise beside a step).
    behind = _sample(filled, rows - pv, cols - pu)
    behind = np.where(_sample(valid, rows - pv, cols - pu), behind, zp)
    rise = ray[:, 0] - zp
    keep = (rise > 0) & (rise >= zp - behind)
    for k in range(1, SIDE_WINDOW_PX + 1):
        keep &= rise >= ray[:, k] - ray[:, k - 1]

    # Free for a finger: everything from MIN_PROBE_PX to a finger width ahead is finger_clearance deeper.
    offs = np.arange(1, reach + 1, dtype=np.float64)[None, :]
    in_strip = (offs >= MIN_PROBE_PX) & (offs <= np.maximum(probe_px, MIN_PROBE_PX)[:, None] + 0.5)
    strip_min = np.where(in_strip, ray, np.inf).min(axis=1)
    keep &= strip_min >= zp + cfg.finger_clearance

    idx = np.flatnonzero(keep)
    if idx.size > MAX_CONTOUR_POINTS:
        idx = idx[::int(math.ceil(idx.size / MAX_CONTOUR_POINTS))]
    if idx.size < 2:
        return Couples.empty()
    rows, cols, zp, nx, ny = rows[idx] + R0, cols[idx] + C0, zp[idx], nx[idx], ny[idx]

    # Camera-frame 3-D points of the contour pixels (their own, valid depth).
    X = (cols - intrinsics.cx) / fx * zp
    Y = (rows - intrinsics.cy) / fy * zp
    P = np.column_stack([X, Y, zp])
    radius_px = max_width * max(fx, fy) / float(zp.min()) + 1.0
    tree = cKDTree(np.column_stack([cols, rows]).astype(np.float64))
    pairs = tree.query_pairs(radius_px, output_type="ndarray")
    if pairs.shape[0] == 0:
        return Couples.empty()
    a, b = pairs[:, 0], pairs[:, 1]
    cos_tol = math.cos(math.radians(cfg.couple_angle_tol_deg))
    ok = nx[a] * nx[b] + ny[a] * ny[b] <= -cos_tol  # opposite gradients (cheapest test first)
    a, b = a[ok], b[ok]
    seg = P[b] - P[a]
    width = np.sqrt(np.einsum("ij,ij->i", seg, seg))
    sxy = np.hypot(seg[:, 0], seg[:, 1])
    ok = (width < max_width) & (sxy > 0)
    a, b, seg, width, sxy = a[ok], b[ok], seg[ok], width[ok], sxy[ok]
    along_a = (seg[:, 0] * nx[a] + seg[:, 1] * ny[a]) / sxy
    along_b = (seg[:, 0] * nx[b] + seg[:, 1] * ny[b]) / sxy
    # a -> b must point against a's gradient and along b's (the reverse order gives the same test).
    ok = (along_a <= -cos_tol) & (along_b >= cos_tol)
    a, b, width = a[ok], b[ok], width[ok]
    order = np.lexsort((b, a))
    a, b, width = a[order], b[order], width[order]
    p1 = np.column_stack([rows[a], cols[a]]).astype(np.int64)
    p2 = np.column_stack([rows[b], cols[b]]).astype(np.int64)
    return Couples(p1=p1, p2=p2, width_m=width.astype(np.float64))


# --------------------------------------------------------------------------------------------------------------
# Scores and selection


def count_couples_in_tiles(couples: Couples, tiles: tuple[PGATile, ...]) -> np.ndarray:
    """(T,) int: couples with both points inside each tile's half-open box."""
    counts = np.zeros(len(tiles), dtype=np.int64)
    if len(couples) == 0:
        return counts
    r1, c1 = couples.p1[:, 0], couples.p1[:, 1]
    r2, c2 = couples.p2[:, 0], couples.p2[:, 1]
    rmin, rmax = np.minimum(r1, r2), np.maximum(r1, r2)
    cmin, cmax = np.minimum(c1, c2), np.maximum(c1, c2)
    for i, t in enumerate(tiles):
        counts[i] = np.count_nonzero((rmin >= t.row0) & (rmax < t.row1) & (cmin >= t.col0) & (cmax < t.col1))
    return counts


def score_tiles(depth: np.ndarray, intrinsics: CameraIntrinsics, tiles: tuple[PGATile, ...],
                cfg: PerceptionConfig, max_width: float) -> tuple[PGATile, ...]:
    """New tiles with ``n_couples`` (couples with both points inside the tile, found once over the tiles'
    union box) and ``score = n / (n + cfg.min_couples)``, so ``is_pga`` <=> ``n >= cfg.min_couples``."""
    tiles = tuple(tiles)
    if not tiles:
        return ()
    couples = find_couples(depth, intrinsics, cfg, max_width, box=union_box(tiles))
    counts = count_couples_in_tiles(couples, tiles)
    return tuple(PGATile(index=t.index, row0=t.row0, col0=t.col0, row1=t.row1, col1=t.col1,
                         score=float(n / (n + cfg.min_couples)), n_couples=int(n))
                 for t, n in zip(tiles, counts))


def tile_input(depth: np.ndarray, tile: PGATile, out_px: int) -> np.ndarray:
    """The network input of a tile, float32 (out_px, out_px): the tile cut out of the depth image, invalid
    pixels set to the tile's largest valid depth (holes read as background), resized with INTER_AREA, then
    ``(x - median) / 0.05`` clipped to [-3, 3] (nearer than the median is negative). All zeros when the tile
    has no valid pixel. Used identically for training and at run time."""
    if out_px < 1:
        raise InputError(f"out_px must be >= 1, got {out_px}")
    depth = np.asarray(depth)
    cut = np.asarray(depth[max(tile.row0, 0):max(tile.row1, 0), max(tile.col0, 0):max(tile.col1, 0)],
                     dtype=np.float32)
    if cut.size == 0:
        return np.zeros((out_px, out_px), dtype=np.float32)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(cut) & (cut > 0)
    if not valid.any():
        return np.zeros((out_px, out_px), dtype=np.float32)
    cut = np.where(valid, cut, cut[valid].max()).astype(np.float32)
    small = cv2.resize(cut, (out_px, out_px), interpolation=cv2.INTER_AREA)
    out = (small - np.median(small)) / TILE_INPUT_SCALE
    return np.clip(out, -3.0, 3.0).astype(np.float32)


def top_tiles(tiles: tuple[PGATile, ...], k: int) -> tuple[PGATile, ...]:
    """The ``k`` best tiles by score (ties: lower index first), among those with at least one couple."""
    cands = [t for t in tiles if t.n_couples >= 1]
    cands.sort(key=lambda t: (-t.score, t.index))
    return tuple(cands[:max(int(k), 0)])
