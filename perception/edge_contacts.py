"""Step 2 without a network, for what a top-down view shows best: contacts on the sides below object rims.

A camera above the bin sees the tops of objects and hardly any of their sides, so the cloud-normal rule of
:mod:`perception.contacts_rule` finds few antipodal pairs on flat or box-like objects. Yet the fingers of a
parallel gripper close on exactly those sides. This rule infers them from the 2.5D view:

1. **Rim points**: a valid pixel whose neighbours within ``EDGE_RADIUS`` include points lower by more than
   ``MIN_DROP`` (the surface drops away beside it). Its outward direction ``o`` (horizontal, unit) is the mean
   horizontal offset toward the lower neighbours; the side below the rim is taken as vertical, so ``o`` is the
   side's outward normal. The contact sits on that side, ``depth`` below the rim:
   ``depth = clip(min(drop / 2, drop - FINGER_TIP_CLEARANCE), 0, MAX_DEPTH)``; rims with a drop too small
   for a finger tip to pass below the contact are dropped.
2. **Antipodal couples** ``(p, q)``: ``d = (q - p) / |q - p|``; width in the gripper's stroke; ``d``'s
   horizontal part inside p's friction cone around ``-o_p`` and q's around ``o_q`` (half angle ``atan(mu)``);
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
#: Free height (m) a finger tip needs below the contact (pad centre to tip, plus margin).
FINGER_TIP_CLEARANCE = 0.010
#: Deepest contact below the rim (m).
MAX_DEPTH = 0.02
#: Smallest useful contact depth below the rim (m).
MIN_DEPTH = 0.003
#: Rim pixels kept per tile (deterministic stride) to bound the pair search.
MAX_RIM_POINTS = 800


def rim_radius_px(frame: RGBDFrame) -> int:
    """``EDGE_RADIUS`` in pixels at the frame's median valid depth (one value per frame: compute it once when
    several tiles of a frame are searched)."""
    valid = frame.depth[frame.depth > 0]
    depth_c = float(np.median(valid)) if valid.size else 1.0
    return max(1, int(round(EDGE_RADIUS * frame.intrinsics.fx / max(depth_c, 1e-3))))


def rim_points(frame: RGBDFrame, tile: PGATile, bin: BinGeometry, k: int | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rim pixels of the tile: (points (M,3), outward directions (M,3) horizontal unit, drop heights (M,)).
    ``k``: the neighbourhood radius in pixels, :func:`rim_radius_px` when not given."""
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
    # pixels are rims at all; the outward direction is then summed over the rim pixels only.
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
    sub = np.zeros((len(rr), 2))
    with np.errstate(invalid="ignore"):
        for dv, du in offsets:
            nb = pad[rr + k + dv, cc + k + du]
            lower = nb[:, 2] - pc[:, 2] < -MIN_DROP
            sub += np.where(lower[:, None], nb[:, :2] - pc[:, :2], 0.0)
    acc[rr, cc] = sub
    # Only rims inside the tile itself (the margin was there to see the drops).
    inside = np.zeros((h, w), dtype=bool)
    inside[tile.row0 - r0:tile.row1 - r0, tile.col0 - c0:tile.col1 - c0] = True
    norm = np.linalg.norm(acc, axis=-1)
    with np.errstate(invalid="ignore"):
        rim = inside & (drop > 0) & np.isfinite(z) & (norm > 1e-6) & (z > bin.floor_z + MIN_DROP)
    if not np.any(rim):
        z3 = np.zeros((0, 3))
        return z3, z3.copy(), np.zeros(0)
    pts = P[rim]
    out = np.zeros_like(pts)
    out[:, :2] = acc[rim] / norm[rim][:, None]
    return pts, out, drop[rim]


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
    pts, out, drop = rim_points(frame, tile, bin, rim_px)
    if near is not None:
        near = np.asarray(near, dtype=np.float64).reshape(-1, 3)
        if len(near) == 0 or len(pts) == 0:
            return ContactSet.empty()
        dist, _ = cKDTree(near[:, :2]).query(pts[:, :2], distance_upper_bound=near_radius)
        close = np.isfinite(dist)
        pts, out, drop = pts[close], out[close], drop[close]
    depth = np.minimum(np.minimum(drop / 2, drop - FINGER_TIP_CLEARANCE), MAX_DEPTH)
    keep = depth >= MIN_DEPTH
    pts, out, depth = pts[keep], out[keep], depth[keep]
    if len(pts) > MAX_RIM_POINTS:
        sel = np.linspace(0, len(pts) - 1, MAX_RIM_POINTS).round().astype(int)
        pts, out, depth = pts[sel], out[sel], depth[sel]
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
    I, J, d, dist, cp, cq, fw, bw = (a[ok] for a in (I, J, d, dist, cp, cq, fw, bw))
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
