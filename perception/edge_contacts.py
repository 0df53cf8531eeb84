"""Step 2 without a network, for what a top-down view shows best: contacts on the sides below object rims.

A camera above the bin sees the tops of objects and hardly any of their sides, so the cloud-normal rule of
:mod:`perception.contacts_rule` finds few antipodal pairs on flat or box-like objects. Yet the fingers of a
parallel gripper close on exactly those sides. This rule infers them from the 2.5D view:

1. **Rim points**: a valid pixel whose neighbours within ``EDGE_RADIUS`` include points lower by more than
   ``MIN_DROP`` (the surface drops away beside it). Its outward direction ``o`` (horizontal, unit) is the mean
   horizontal offset toward the lower neighbours, unless that leads into the rim's own top: on a top only a few
   pixels wide (an upright wall's edge) the disc reaches past the far side, whose floor, farther off than the
   near side's, turns the offsets of every rim of the top toward it. Where the mean position of the neighbours that
   are not lower (the top) lies ahead along the offsets (and at least ``MIN_SHIFT`` from the pixel), ``o`` points
   away from it instead. The side below the rim is taken as vertical, so ``o`` is the side's outward normal.
   **Slopes** (``cfg.follow_slopes``): on a rounded part (a ball, a lying cylinder) pixels high up its flank are
   rims too, because its surface falls more than ``MIN_DROP`` within ``EDGE_RADIUS``; measured within that
   disc, their drop is a few millimetres of the flank, so their contacts sit just below them, high on the part,
   where its side leans far from vertical and a squeeze slips (and the height ranking tries them first). With
   the option the drop is measured down the surface the camera sees: from the rim pixel outward along ``o``
   while each next pixel is lower (by more than ``SLOPE_STEP``), to the lowest one reached, as far as
   ``SLOPE_REACH`` rim radii (:func:`slope_contacts`). A flank's contact then goes as deep as a vertical
   side's, but no higher than just below the last pixel seen of the flank (near a ball's widest line), and out
   to where the camera last saw the surface at or above it (else it would sit inside the part, the pads opened
   too narrow); a flat top's edge, where the surface drops at once, keeps its drop and place. On a part whose
   flat faces slope all the way down (a pyramid) the contacts then land on those faces, and slip.
   **To the side** (``cfg.contacts_to_side``): a rim pixel is any pixel within ``EDGE_RADIUS`` of the drop, so a
   contact below one inside a flat top's edge sits inside the part, up to 8 mm from its side: the couple's width
   is the part's less up to 16 mm, and the pads, opened ``approach_clearance`` outside the contacts, come down
   that much closer to the part. With the option each contact moves out along ``o`` to the last pixel the camera
   sees at or above the contact's height (the top's edge, or a sloped side at that height), within
   ``SLOPE_REACH`` rim radii.
   **Side slope** (``cfg.side_slope``): where the camera sees the side (it leans outward as it goes down: a
   cone, a chamfer, a wedge's face), the depth image says how much. From the rim pixel outward along ``o``, the
   surface crosses the height band ``SLOPE_BAND`` above and below the contact (each crossing interpolated
   between neighbouring pixels); the horizontal run between the two crossings over the band's height gives the
   side's lean from vertical, ``tilt`` (0 where the surface drops through the whole band between two pixels: a
   vertical side, or one the camera does not see), averaged over the contacts within ``SLOPE_RADIUS``. The side's
   outward normal is ``(cos(tilt) o, sin(tilt))``.
2. **Antipodal couples** ``(p, q)``: ``d = (q - p) / |q - p|``; width in the gripper's stroke; ``d``'s
   horizontal part inside p's friction cone around ``-o_p`` and q's around ``o_q`` (half angle ``atan(mu)``),
   and in the vertical, ``d``'s elevation ``e`` within ``atan(mu)`` of both sides' normals
   (``|e + tilt_p|``, ``|e - tilt_q|``): a squeeze across two sides that lean more than the friction angle
   pushes the object out of the grasp, as a cone slips up out of a pinch;
   angle of ``d`` to world z in the planners' window (``cfg.grasp_baseline_window()``: 70-110 deg by default,
   the paper's 60-120 narrowed by ``max_baseline_tilt_deg``).
3. **Solid between**: at 25, 50 and 75 % of the way from p to q the scene's surface (nearest bin-cloud point in
   xy) stands at least as high as the lower contact: the fingers close on one object, not across a gap.
4. **Room for the fingers**: the same vertical-column test as the cloud rule (no scene point above a finger pad
   less 1 cm), pads inside the bin walls. The column is a cautious stand-in for the gripper's shape (a disc a
   finger wide, 4 mm deeper than the finger tip); ``pad_columns=False`` leaves the room for the fingers to the
   swept-gripper check alone (:mod:`planning.collision`, the gripper's own boxes), which the learned planner's
   last search does.

Score: with ``c`` the cosine of the worse cone angle, ``(c - cos(atan mu)) / (1 - cos(atan mu))``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from cell.config import GripperConfig, PerceptionConfig
from cell.types import BinGeometry, PGATile, RGBDFrame
from perception.cloud import depth_to_grid
from perception.contacts_rule import COLUMN_TOL, WIDTH_MARGIN, ContactSet, blocked_pads

#: Neighbourhood (m) in which a rim pixel looks for the drop beside it.
EDGE_RADIUS = 0.008
#: Smallest height step (m) that makes a rim.
MIN_DROP = 0.008
#: A rim's outward direction is taken from the mean position of its top's pixels in the disc only where that lies
#: at least this far (m) from it (a pixel in the middle of a thin top has no side of its own).
MIN_SHIFT = 0.0005
#: Free height (m) a finger tip needs below the contact (pad centre to tip, plus margin).
FINGER_TIP_CLEARANCE = 0.010
#: Deepest contact below the rim (m) unless configured: ``PerceptionConfig.max_contact_depth``'s default.
MAX_DEPTH = float(PerceptionConfig.model_fields["max_contact_depth"].default)
#: Smallest useful contact depth below the rim (m).
MIN_DEPTH = 0.003
#: Rim pixels kept per tile (deterministic stride) to bound the pair search.
MAX_RIM_POINTS = 800
#: The side's slope is measured over this height (m) above and below the contact (less where the rim's top or
#: the surface below limits it).
SLOPE_BAND = 0.006
#: ... and not at all where less than this height (m) is left of the band.
MIN_SLOPE_BAND = 0.004
#: How far (in rim radii) the slope measurement looks outward from the rim pixel.
SLOPE_REACH = 3
#: Slopes (``cfg.follow_slopes``): a walk down the surface outward of a rim goes on over steps down of more than
#: this (m; the depth noise of a flat surface between neighbouring pixels is about this).
SLOPE_STEP = 0.001
#: ... and a contact sits at least this far (m) below the foot of the slope seen (a ball's widest line is within a
#: pixel or so below the last pixel the camera sees of its flank).
FOOT_DEPTH = 0.003
#: A contact's side lean is the mean of the readings of the contacts within this distance (m).
SLOPE_RADIUS = 0.006


def contact_depth(drop: np.ndarray, max_depth: float = MAX_DEPTH) -> np.ndarray:
    """How deep below the rim (m) the contact sits, for the rim's drop (m): half the drop, leaving the finger tip
    its clearance, at most ``max_depth`` (rims with less than ``MIN_DEPTH`` are not used)."""
    return np.minimum(np.minimum(drop / 2, drop - FINGER_TIP_CLEARANCE), max_depth)


def rim_radius_px(frame: RGBDFrame) -> int:
    """``EDGE_RADIUS`` in pixels at the frame's median valid depth (one value per frame: compute it once when
    several tiles of a frame are searched)."""
    valid = frame.depth[frame.depth > 0]
    depth_c = float(np.median(valid)) if valid.size else 1.0
    return max(1, int(round(EDGE_RADIUS * frame.intrinsics.fx / max(depth_c, 1e-3))))


def rim_points(frame: RGBDFrame, tile: PGATile, bin: BinGeometry, k: int | None = None, pixels: bool = False
               ) -> tuple[np.ndarray, ...]:
    """Rim pixels of the tile: (points (M,3), outward directions (M,3) horizontal unit, drop heights (M,)), and
    with ``pixels`` their image (row, col) (M, 2) as well. ``k``: the neighbourhood radius in pixels,
    :func:`rim_radius_px` when not given."""
    K = frame.intrinsics
    k = rim_radius_px(frame) if k is None else int(k)
    r0 = max(tile.row0 - k, 0)
    c0 = max(tile.col0 - k, 0)
    r1 = min(tile.row1 + k, K.height)
    c1 = min(tile.col1 + k, K.width)
    P = depth_to_grid(frame.depth, K, frame.T_base_camera, (r0, r1, c0, c1))   # (h, w, 3), NaN where invalid
    h, w = P.shape[:2]
    z = P[..., 2]
    offsets = [(dv, du) for dv in range(-k, k + 1) for du in range(-k, k + 1)
               if not (dv == 0 and du == 0) and dv * dv + du * du <= k * k]
    # The lowest neighbour in the disc (invalid pixels never count as lower) gives the drop, and says which
    # pixels are rims at all; the outward direction is then found for the rim pixels only.
    zf = np.where(np.isfinite(z), z, np.inf)
    foot = np.zeros((2 * k + 1, 2 * k + 1), dtype=bool)
    for dv, du in offsets:
        foot[k + dv, k + du] = True
    lowest = ndimage.minimum_filter(zf, footprint=foot, mode="constant", cval=np.inf)
    # Nothing lies below the bin's floor: a noisy floor pixel under it would make the drop, and so the contact
    # depth, too large and put the finger tips on the floor (the known floor height is the robust estimate).
    lowest = np.maximum(lowest, bin.floor_z)
    with np.errstate(invalid="ignore"):
        cand = np.isfinite(z) & (lowest - z < -MIN_DROP)
    rr, cc = np.nonzero(cand)
    drop = np.zeros((h, w))
    drop[rr, cc] = z[rr, cc] - lowest[rr, cc]
    acc = np.zeros((h, w, 2))
    pad = np.full((h + 2 * k, w + 2 * k, 3), np.nan)
    pad[k:k + h, k:k + w] = P
    pc = P[rr, cc]
    toward = np.zeros((len(rr), 2))
    away = np.zeros((len(rr), 2))
    count = np.zeros(len(rr))
    with np.errstate(invalid="ignore"):
        for dv, du in offsets:
            nb = pad[rr + k + dv, cc + k + du]
            lower = nb[:, 2] - pc[:, 2] < -MIN_DROP
            level = nb[:, 2] - pc[:, 2] >= -MIN_DROP
            toward += np.where(lower[:, None], nb[:, :2] - pc[:, :2], 0.0)
            away -= np.where(level[:, None], nb[:, :2] - pc[:, :2], 0.0)
            count += level
    away /= np.maximum(count, 1)[:, None]
    # Toward the lower pixels, unless that leads into the rim's own top (module doc: a thin top).
    into_top = (np.linalg.norm(away, axis=1) >= MIN_SHIFT) & (np.sum(toward * away, axis=1) <= 0)
    acc[rr, cc] = np.where(into_top[:, None], away, toward)
    # Only rims inside the tile itself (the margin was there to see the drops).
    inside = np.zeros((h, w), dtype=bool)
    inside[tile.row0 - r0:tile.row1 - r0, tile.col0 - c0:tile.col1 - c0] = True
    norm = np.linalg.norm(acc, axis=-1)
    with np.errstate(invalid="ignore"):
        rim = inside & (drop > 0) & np.isfinite(z) & (norm > 1e-6) & (z > bin.floor_z + MIN_DROP)
    if not np.any(rim):
        z3 = np.zeros((0, 3))
        return (z3, z3.copy(), np.zeros(0)) + ((np.zeros((0, 2), dtype=np.int64),) if pixels else ())
    pts = P[rim]
    out = np.zeros_like(pts)
    out[:, :2] = acc[rim] / norm[rim][:, None]
    if not pixels:
        return pts, out, drop[rim]
    rr, cc = np.nonzero(rim)
    return pts, out, drop[rim], np.column_stack([rr + r0, cc + c0])


def _outward_samples(frame: RGBDFrame, pts: np.ndarray, out: np.ndarray, pixels: np.ndarray, reach_px: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The bin's surface read outward from each rim pixel along its ``out``, one sample per pixel up to
    ``reach_px``: (points (M, reach_px + 1, 3), NaN where invalid, sample 0 the rim point itself; their image
    rows and cols (M, reach_px + 1))."""
    K = frame.intrinsics
    # The outward direction in the image: the camera's view of it (a camera above the bin sees xy nearly
    # undistorted); runs along it are measured on the base-frame points themselves.
    R_cb = np.asarray(frame.T_base_camera, dtype=np.float64)[:3, :3].T
    oc = out @ R_cb.T
    du, dv = oc[:, 0] * K.fx, oc[:, 1] * K.fy
    n = np.maximum(np.hypot(du, dv), 1e-9)
    du, dv = du / n, dv / n
    steps = np.arange(0, reach_px + 1)
    rows = np.clip(np.rint(pixels[:, :1] + dv[:, None] * steps[None, :]).astype(np.int64), 0, K.height - 1)
    cols = np.clip(np.rint(pixels[:, 1:] + du[:, None] * steps[None, :]).astype(np.int64), 0, K.width - 1)
    r0, r1, c0, c1 = int(rows.min()), int(rows.max()) + 1, int(cols.min()), int(cols.max()) + 1
    G = depth_to_grid(frame.depth, K, frame.T_base_camera, (r0, r1, c0, c1))
    S = G[rows - r0, cols - c0]
    S[:, 0] = pts
    return S, rows, cols


def _filled(z: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Heights read outward (M, K), NaN where invalid: (valid, the index of the last valid sample at or before
    each, the heights with each missing pixel read as that one). Sample 0, the rim pixel, is valid."""
    valid = np.isfinite(z)
    idx = np.maximum.accumulate(np.where(valid, np.arange(z.shape[1])[None, :], 0), axis=1)
    return valid, idx, z[np.arange(z.shape[0])[:, None], idx]


def _moved_out(pts: np.ndarray, S: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """The points, each at the plane position of its farthest sample in ``S`` (M, K, 3) where ``reach`` (M, K)
    holds, at its own height; sample 0, the rim point itself, counts as reached, so a point none of whose
    samples reach stays where it is."""
    reach = reach.copy()
    reach[:, 0] = True
    far = reach.shape[1] - 1 - np.argmax(reach[:, ::-1], axis=1)
    moved = pts.copy()
    moved[:, :2] = S[np.arange(len(pts)), far, :2]
    return moved


def side_tilts(frame: RGBDFrame, pts: np.ndarray, out: np.ndarray, drop: np.ndarray, pixels: np.ndarray,
               reach_px: int, depth: np.ndarray | None = None) -> np.ndarray:
    """The lean from vertical (rad, >= 0) of the side below each rim point at its contact's height (module doc,
    *Side slope*): ``pts``, ``out``, ``drop`` and ``pixels`` as :func:`rim_points` gives them; the surface is
    read along ``out`` up to ``reach_px`` pixels from the rim pixel. The contacts sit ``depth`` below the
    points, :func:`contact_depth` of ``drop`` when not given."""
    m = len(pts)
    tilt = np.zeros(m)
    if m == 0:
        return tilt
    S, _, _ = _outward_samples(frame, pts, out, pixels, reach_px)   # (M, steps, 3)
    z = S[..., 2]
    run = np.einsum("msk,mk->ms", S[..., :2] - pts[:, None, :2], out[:, :2])
    zc = pts[:, 2] - (contact_depth(drop) if depth is None else depth)
    hi = np.minimum(zc + SLOPE_BAND, pts[:, 2])
    lo = np.maximum(zc - SLOPE_BAND, pts[:, 2] - drop + 0.001)
    valid, last, _ = _filled(z)   # last: for each sample, the last valid one at or before it
    ar = np.arange(m)

    def crossing(level):
        """(the first sample at or below ``level``, the run where the surface crosses it, found): the run
        interpolated between that sample and the valid one just before it, where they are neighbours."""
        with np.errstate(invalid="ignore"):
            below = valid & (z <= level[:, None])
        found = below.any(axis=1)
        s = np.argmax(below, axis=1)
        p = last[ar, np.maximum(s - 1, 0)]
        z1, z0, t1, t0 = z[ar, s], z[ar, p], run[ar, s], run[ar, p]
        frac = np.clip((z0 - level) / np.where(z0 - z1 > 1e-9, z0 - z1, 1.0), 0.0, 1.0)
        t = np.where((s >= 1) & (p == s - 1), t0 + frac * (t1 - t0), t1)
        return s, t, found

    s_hi, t_hi, has_hi = crossing(hi)
    s_lo, t_lo, has_lo = crossing(lo)
    # The surface drops through the whole band between two samples: a vertical side, or one the camera does
    # not see (hidden below a bulge, or in a shadow). Otherwise the run across the band over its height.
    ok = (hi - lo >= MIN_SLOPE_BAND) & has_hi & has_lo & (s_lo > s_hi)
    tilt[ok] = np.arctan2(np.maximum(t_lo - t_hi, 0.0)[ok], (hi - lo)[ok])
    # The surface never got below the band within reach: a shallow slope, from the lowest point seen.
    zmin = np.where(valid, z, np.inf)
    i_min = np.argmin(zmin, axis=1)
    far = (hi - lo >= MIN_SLOPE_BAND) & has_hi & ~has_lo & (hi - zmin[ar, i_min] > 0.002)
    tilt[far] = np.arctan2(np.maximum(run[ar, i_min] - t_hi, 0.0)[far], (hi - zmin[ar, i_min])[far])
    return np.nan_to_num(tilt, nan=0.0)


def slope_contacts(frame: RGBDFrame, pts: np.ndarray, out: np.ndarray, drop: np.ndarray, pixels: np.ndarray,
                   reach_px: int, floor_z: float, max_depth: float = MAX_DEPTH
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each rim point's contact placed on the surface the camera sees outward of it (module doc, *Slopes*):
    (points, drops, depths below the points).

    From the rim pixel outward along ``out``, up to ``reach_px`` pixels, the walk goes on while each sample is
    lower than the one before by more than ``SLOPE_STEP``, or the two steps it is one of fall by twice that, an
    edge's drop not counted (a missing pixel, or one read twice, is skipped). The drop is to the lowest of the
    walk or of the rim's own neighbourhood (``drop``), never below ``floor_z``. The contact sits
    :func:`contact_depth` of it below the rim (``max_depth`` as there), but no higher than ``FOOT_DEPTH`` below
    the foot of the slope (the lowest sample walked more than ``MIN_DROP`` above that lowest surface, less the
    fall from the sample before it) and no lower than ``FINGER_TIP_CLEARANCE`` above that surface. The point
    keeps its height and takes the plane position of the farthest sample walked still at or above its contact.
    """
    m = len(pts)
    if m == 0:
        return pts, drop, np.zeros(0)
    S, rows, cols = _outward_samples(frame, pts, out, pixels, reach_px)
    z = S[..., 2]
    valid, _, zv = _filled(z)
    # A missing pixel neither ends the walk nor goes on with it; nor does the same pixel read twice (a diagonal
    # walk rounds to it).
    again = (rows[:, 1:] == rows[:, :-1]) & (cols[:, 1:] == cols[:, :-1])
    # A step goes down when it falls, or the two steps it is one of fall twice as much, an edge's drop (more than
    # MIN_DROP) not counted (one noisy pixel on a slope does not end the walk; a flat step before an edge does).
    fall = zv[:, :-1] - zv[:, 1:]
    slope = np.where(fall > MIN_DROP, 0.0, fall)
    pair = slope[:, :-1] + slope[:, 1:]
    no = np.full((m, 1), -np.inf)
    down = ((fall > SLOPE_STEP) | (np.concatenate([no, pair], axis=1) > 2 * SLOPE_STEP)
            | (np.concatenate([pair, no], axis=1) > 2 * SLOPE_STEP) | ~valid[:, 1:] | again)
    walked = np.concatenate([np.ones((m, 1), dtype=bool), np.logical_and.accumulate(down, axis=1)], axis=1)
    low = np.where(walked, zv, np.inf).min(axis=1)
    lowest = np.maximum(np.minimum(pts[:, 2] - drop, low), floor_z)
    drop = pts[:, 2] - lowest
    flank = walked & valid & (z > (lowest + MIN_DROP)[:, None])              # sample 0 always is
    # The last sample seen of the flank, less the fall into it: beyond it the surface goes on down at least as
    # steeply for a pixel before the camera loses it.
    two = np.sort(np.where(flank, z, np.inf), axis=1)[:, :2]
    foot = np.where(np.isfinite(two[:, 1]), 2 * two[:, 0] - two[:, 1], two[:, 0])
    zc = np.maximum(np.minimum(pts[:, 2] - contact_depth(drop, max_depth), foot - FOOT_DEPTH),
                    lowest + FINGER_TIP_CLEARANCE)
    return _moved_out(pts, S, walked & valid & (z >= zc[:, None])), drop, pts[:, 2] - zc


def contacts_to_side(frame: RGBDFrame, pts: np.ndarray, out: np.ndarray, pixels: np.ndarray, depth: np.ndarray,
                     reach_px: int) -> np.ndarray:
    """Each rim point moved out along ``out`` to the side the camera sees at its contact's height, ``depth``
    below it (module doc, *To the side*): the farthest of the samples up to ``reach_px`` pixels out that are all,
    from the rim pixel on, at or above the contact (a missing pixel is skipped); its height is the rim's."""
    m = len(pts)
    if m == 0:
        return pts
    S, _, _ = _outward_samples(frame, pts, out, pixels, reach_px)
    valid, _, zv = _filled(S[..., 2])
    return _moved_out(pts, S, valid & np.logical_and.accumulate(zv >= (pts[:, 2] - depth)[:, None], axis=1))


def smooth_over_side(contacts: np.ndarray, values: np.ndarray, radius: float = SLOPE_RADIUS) -> np.ndarray:
    """Each value replaced by the mean over the contacts within ``radius`` (m) of its own: the lean is a property
    of a patch of the side, and one pixel's noise would otherwise let the least-leaning reading of a cone pass."""
    if len(values) < 2:
        return values
    lists = cKDTree(contacts).query_ball_point(contacts, radius)
    counts = np.fromiter((len(li) for li in lists), dtype=np.int64, count=len(lists))
    flat = np.fromiter((j for li in lists for j in li), dtype=np.int64, count=int(counts.sum()))
    starts = np.r_[0, np.cumsum(counts)[:-1]]
    return np.add.reduceat(values[flat], starts) / counts


def find_edge_contacts(frame: RGBDFrame, tile: PGATile, scene_points: np.ndarray, bin: BinGeometry,
                       cfg: PerceptionConfig, gripper: GripperConfig, near: np.ndarray | None = None,
                       near_radius: float = 0.004, rim_px: int | None = None, pad_columns: bool = True,
                       max_width: float | None = None) -> ContactSet:
    """Antipodal contacts on the sides below the rims in ``tile`` (module doc), best first, at most
    ``cfg.max_candidates``. ``scene_points``: the bin's cloud (floor cropped), what the fingers must avoid.
    With ``near`` ((M, 3) points), only rims within ``near_radius`` of one of them in the plane make contacts
    (the learned planner passes O-PointNet's positive points). ``rim_px``: :func:`rim_radius_px` of the frame,
    when the caller has it. ``pad_columns=False``: no column test above the pads (step 4; the pads stay inside
    the bin's walls). ``max_width``: the widest couple (m), when narrower than the gripper's stroke allows."""
    k = rim_radius_px(frame) if rim_px is None else int(rim_px)
    pts, out, drop, px = rim_points(frame, tile, bin, k, pixels=True)
    if near is not None:
        near = np.asarray(near, dtype=np.float64).reshape(-1, 3)
        if len(near) == 0 or len(pts) == 0:
            return ContactSet.empty()
        dist, _ = cKDTree(near[:, :2]).query(pts[:, :2], distance_upper_bound=near_radius)
        close = np.isfinite(dist)
        pts, out, drop, px = pts[close], out[close], drop[close], px[close]
    if cfg.follow_slopes:
        pts, drop, depth = slope_contacts(frame, pts, out, drop, px, SLOPE_REACH * k, bin.floor_z,
                                          cfg.max_contact_depth)
    else:
        depth = contact_depth(drop, cfg.max_contact_depth)
    keep = depth >= MIN_DEPTH
    pts, out, depth, drop, px = pts[keep], out[keep], depth[keep], drop[keep], px[keep]
    if cfg.contacts_to_side:
        pts = contacts_to_side(frame, pts, out, px, depth, SLOPE_REACH * k)
    if len(pts) > MAX_RIM_POINTS:
        sel = np.linspace(0, len(pts) - 1, MAX_RIM_POINTS).round().astype(int)
        pts, out, depth, drop, px = pts[sel], out[sel], depth[sel], drop[sel], px[sel]
    n = len(pts)
    wmin, wmax = gripper.min_width + WIDTH_MARGIN, gripper.max_width - WIDTH_MARGIN
    if max_width is not None:
        wmax = min(wmax, float(max_width))
    if n < 2:
        return ContactSet.empty()
    c = pts.copy()
    c[:, 2] -= depth
    pairs = cKDTree(c[:, :2]).query_pairs(wmax, output_type="ndarray")
    if len(pairs) == 0:
        return ContactSet.empty()
    # The tests below do not depend on which contact is the first (the two cones swap with the direction, the
    # samples between the contacts and the two pads are the same), except the baseline window, which is kept per
    # orientation: they run once per unordered pair, and both orientations are made at the end.
    I, J = pairs[:, 0], pairs[:, 1]
    cos_a = math.cos(math.atan(cfg.friction))
    # Necessary for both cones (each within atan(mu) of the direction): the outward directions differ from
    # opposite by at most 2 atan(mu). A cheap cut before the exact tests (a small tolerance keeps it exact).
    ox, oy = out[:, 0].copy(), out[:, 1].copy()   # contiguous columns: the pair lists are long
    facing = ox[I] * ox[J] + oy[I] * oy[J] <= -math.cos(2 * math.atan(cfg.friction)) + 1e-9
    I, J = I[facing], J[facing]
    d = c[J] - c[I]
    dist = np.sqrt(np.einsum("ij,ij->i", d, d))
    hxy = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-12)
    cp = -(d[:, 0] * out[I, 0] + d[:, 1] * out[I, 1]) / hxy
    cq = (d[:, 0] * out[J, 0] + d[:, 1] * out[J, 1]) / hxy
    dz = d[:, 2] / np.maximum(dist, 1e-12)
    amin, amax = cfg.grasp_baseline_window()
    dz_lo = math.cos(math.radians(amax))
    dz_hi = math.cos(math.radians(amin))
    # The baseline window, per orientation (the same for both when it is symmetric about 90 degrees).
    fw = (dz >= dz_lo) & (dz <= dz_hi)
    bw = (-dz >= dz_lo) & (-dz <= dz_hi)
    ok = (dist >= wmin) & (dist <= wmax) & (cp >= cos_a) & (cq >= cos_a) & (fw | bw)
    I, J, d, dist, cp, cq, fw, bw, dz = (a[ok] for a in (I, J, d, dist, cp, cq, fw, bw, dz))
    if I.size == 0:
        return ContactSet.empty()
    if cfg.side_slope:
        # The sides' lean against the baseline's elevation (the same for both orderings of the pair), measured
        # for the rims still paired only.
        used = np.unique(np.concatenate([I, J]))
        tilt = np.zeros(n)
        tilt[used] = smooth_over_side(c[used], side_tilts(frame, pts[used], out[used], drop[used], px[used],
                                                          SLOPE_REACH * k, depth=depth[used]))
        elev = np.arcsin(np.clip(dz, -1.0, 1.0))
        half = math.atan(cfg.friction)
        lean = (np.abs(elev + tilt[I]) <= half) & (np.abs(elev - tilt[J]) <= half)
        I, J, d, dist, cp, cq, fw, bw = (a[lean] for a in (I, J, d, dist, cp, cq, fw, bw))
        if I.size == 0:
            return ContactSet.empty()
    d /= dist[:, None]
    scene = np.asarray(scene_points, dtype=np.float64).reshape(-1, 3)
    off = gripper.finger_thickness / 2 + gripper.approach_clearance
    # Only the scene around the couples matters (samples between the contacts, columns above the pads).
    reach = off + gripper.finger_width / 2 + 0.005
    box_lo, box_hi = c[:, :2].min(axis=0) - reach, c[:, :2].max(axis=0) + reach
    scene = scene[np.all((scene[:, :2] >= box_lo) & (scene[:, :2] <= box_hi), axis=1)]
    if scene.shape[0] == 0:
        return ContactSet.empty()
    tree = cKDTree(scene[:, :2])
    # Each test keeps the pairs that pass it, so the next runs on fewer (the middle sample cuts the most).
    for f in (0.5, 0.25, 0.75):
        xy = c[I, :2] + f * (c[J, :2] - c[I, :2])
        dd, idx = tree.query(xy, distance_upper_bound=0.004)
        zs = np.where(np.isfinite(dd), scene[np.minimum(idx, len(scene) - 1), 2], -np.inf)
        solid = zs >= np.minimum(c[I, 2], c[J, 2])
        I, J, d, dist, cp, cq, fw, bw = (a[solid] for a in (I, J, d, dist, cp, cq, fw, bw))
    if I.size == 0:
        return ContactSet.empty()
    radius = gripper.finger_width / 2 - COLUMN_TOL
    for side in (-1.0, 1.0):  # the first contact's pad, then the partner's
        pad = (c[I] if side < 0 else c[J]) + side * d * off
        free = bin.contains_xy(pad[:, :2], gripper.finger_thickness)
        if pad_columns:
            free[free] = ~blocked_pads(pad[free], scene, radius)
        I, J, d, dist, cp, cq, fw, bw = (a[free] for a in (I, J, d, dist, cp, cq, fw, bw))
        if I.size == 0:
            return ContactSet.empty()
    # Both orientations: (I, J) with direction d, and (J, I) with -d, whose cones are the other way round.
    valid = np.concatenate([fw, bw])
    I, J = np.concatenate([I, J])[valid], np.concatenate([J, I])[valid]
    d = np.concatenate([d, -d])[valid]
    dist = np.concatenate([dist, dist])[valid]
    cp, cq = np.concatenate([cp, cq])[valid], np.concatenate([cq, cp])[valid]
    if I.size == 0:
        return ContactSet.empty()
    worst = np.minimum(cp, cq)
    score = np.clip((worst - cos_a) / (1 - cos_a), 0.0, 1.0)
    # Best partner per first contact, then the best first contacts overall (deterministic ties).
    order = np.lexsort((J, -score, I))
    first = np.r_[True, I[order][1:] != I[order][:-1]]
    best = order[first]
    best = best[np.lexsort((I[best], -score[best]))][: cfg.max_candidates]
    return ContactSet(points=c[I[best]], baselines=d[best], widths=dist[best], scores=score[best],
                      partners=c[J[best]], indices=np.full(best.size, -1, dtype=np.int64))
