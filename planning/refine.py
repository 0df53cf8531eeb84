"""Grasp-pose refinement from the 2.5D view, for grasps made from one learned contact point.

O-PointNet says *where* a first contact lies and which width class its grasp has; eqs. (1)-(4) then put the pads
at that point's height with an opening of that class. Measured in the sim (README, *Training*), that pose fails
in two ways that the depth image alone can correct:

- the positive points a camera above the bin sees on an object's side are its **rim**: the top edge. Pads
  centred there hold only the upper few millimetres of the object (on rounded tops a chord of 5-15 mm) and slip
  off when they close;
- the opening is the upper edge of a 11 mm width class, so a finger lands on an object that is wider along the
  closing line than its class.

:func:`refine_contacts` (and :func:`refine_grasps` on :class:`Grasp` objects) keeps the learned contact's
position in the plane, its opening as a lower bound and its score, and measures the rest in the bin's cloud:

1. **Closing direction**: the principal axis of the offsets from the contact to its neighbours (within
   ``EDGE_RADIUS``) that lie more than ``MIN_DROP`` lower: the direction in which the surface falls away, across
   a thin ridge too (:func:`rim_axes`). The cloud normal of a rim point is too noisy for it.
2. **Rims**: along that axis, the **height profile** ``z(t)`` (:func:`height_profile`: the highest of the nearest
   cloud points within ``PROFILE_RADIUS`` of ``p + t b``); the near and the far rim are where it first falls more
   than ``MIN_DROP`` below the contact, behind and ahead of it. No fall within the stroke → too wide: dropped.
3. **Depth**: the fall beside both rims (the highest point 3-9 mm outside each) bounds how far below the rim the
   pads can go: ``depth = clip(min(drop / 2, drop - FINGER_TIP_CLEARANCE), 0, MAX_DEPTH)``, the rule of the
   geometric planner's rim contacts (:mod:`perception.edge_contacts`).
4. **Pose**: pads at the contact's height less ``depth``, closing horizontally along the axis (approach straight
   down, eqs. 3-4 for a horizontal baseline), centred between the rims so both fingers arrive together; the
   opening is the larger of the learned width and the rim-to-rim distance. The object must stand at least at the
   pads' height all the way between the rims (one object, not two with a gap).

Dropped as well: points with nothing falling away within ``EDGE_RADIUS`` (not a rim), grasps whose pads cannot
go at least ``MIN_DEPTH`` below the rim (no room for a finger tip beside the object) and objects narrower than
``MIN_WIDTH`` between the rims. The swept-volume check of the selection still follows. Disabled with
``perception.refine_learned = false`` (the paper-literal pose, for comparison).

Measured (``python -m sim_backend.bench --planner learned --objects-split test --rounds 30 --workers 1``, seed
0, first 30 rounds of Table I, session-1 networks): 47.5 % success without refinement (those rounds of session
2's run), 60.5 % with it. Measuring
the fall where the fingers go (8-20 mm out) instead of 3-9 mm out put the pads deeper but scored 55.5 % against
56.5 % with more collisions (30 rounds, retrained networks), so the band stays close to the rim.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from cell.config import GripperConfig
from cell.types import Grasp
from perception.edge_contacts import EDGE_RADIUS, FINGER_TIP_CLEARANCE, MAX_DEPTH, MIN_DEPTH, MIN_DROP

__all__ = ["Refined", "refine_contacts", "refine_grasps", "height_profile", "rim_axes"]

#: Radius (m) in the plane within which bin-cloud points make the profile's height at one sample.
PROFILE_RADIUS = 0.003
#: Nearest points (within PROFILE_RADIUS) looked at per profile sample (the camera's pixels are ~2 mm apart).
PROFILE_NEIGHBOURS = 4
#: Step (m) of the profile along the closing line.
PROFILE_STEP = 0.002
#: Nearest neighbours (within EDGE_RADIUS) looked at to find a rim's direction, and how many must be lower.
RIM_NEIGHBOURS = 96
MIN_LOWER = 3
#: Narrowest object (m) the profile accepts between the rims.
MIN_WIDTH = 0.008
#: Where (m) behind the contact and past the far rim the outer falls are measured.
OUTER = (0.003, 0.009)


def height_profile(tree: cKDTree, z: np.ndarray, origins: np.ndarray, dirs: np.ndarray, t: np.ndarray,
                   floor_z: float) -> np.ndarray:
    """(K, T) highest height of the :data:`PROFILE_NEIGHBOURS` cloud points nearest to, and within
    :data:`PROFILE_RADIUS` of, ``origins[k] + t[j] * dirs[k]`` (plane
    coordinates); ``floor_z`` where no point is that close (a hole in the view counts as low)."""
    xy = origins[:, None, :] + t[None, :, None] * dirs[:, None, :]
    flat = xy.reshape(-1, 2)
    dist, idx = tree.query(flat, k=PROFILE_NEIGHBOURS, distance_upper_bound=PROFILE_RADIUS)
    found = np.isfinite(dist)
    zz = np.where(found, z[np.minimum(idx, len(z) - 1)], -np.inf).max(axis=1)
    return np.maximum(zz, floor_z).reshape(xy.shape[:2])  # no point that close (-inf) reads as the floor


def rim_axes(tree: cKDTree, scene: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(axes (K,2), ok (K,))``: per contact, the horizontal direction in which the surface around it falls
    away, pointing *into* the object (away from the lower side). It is the principal axis of the offsets to
    the neighbours (within ``EDGE_RADIUS``) lower by more than ``MIN_DROP``, so a thin ridge that falls on both
    sides gives the axis across it. ``ok`` is False where nothing falls away (not a rim)."""
    dist, idx = tree.query(P[:, :2], k=RIM_NEIGHBOURS, distance_upper_bound=EDGE_RADIUS)
    found = np.isfinite(dist)
    j = np.minimum(idx, len(scene) - 1)
    off = scene[j, :2] - P[:, None, :2]
    lower = found & (scene[j, 2] < P[:, None, 2] - MIN_DROP)
    wgt = lower.astype(float)
    C = np.einsum("kn,kni,knj->kij", wgt, off, off)
    mean = np.einsum("kn,kni->ki", wgt, off)
    _, vec = np.linalg.eigh(C)
    axis = vec[:, :, 1]  # largest eigenvalue's eigenvector
    sign = np.where((axis * mean).sum(axis=1) > 0, -1.0, 1.0)
    ok = lower.sum(axis=1) >= MIN_LOWER
    return axis * sign[:, None], ok


@dataclass(frozen=True)
class Refined:
    """Refined contacts, one row per kept input row: ``rows`` (indices into the input), ``contacts`` (K,3) (the
    first pad's position), ``baselines`` (K,3) horizontal unit, ``widths`` (K,) openings."""

    rows: np.ndarray
    contacts: np.ndarray
    baselines: np.ndarray
    widths: np.ndarray


def _refine_block(tree: cKDTree, scene: np.ndarray, floor_z: float, gripper: GripperConfig, P: np.ndarray,
                  W: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(kept rows, contacts, baselines, widths, centre heights) of one block of contacts (module doc)."""
    bh, rim = rim_axes(tree, scene, P)
    idx = np.flatnonzero(rim)
    z3 = np.zeros((0, 3))
    if len(idx) == 0:
        return idx, z3, z3, np.zeros(0), np.zeros(0)
    P, bh, W = P[idx], bh[idx], W[idx]
    w_max = gripper.max_width
    step = PROFILE_STEP
    t = np.arange(-EDGE_RADIUS - OUTER[1], w_max + OUTER[1] + step, step)
    prof = height_profile(tree, scene[:, 2], P[:, :2], bh, t, floor_z)
    pz = P[:, 2]
    low = prof < (pz - MIN_DROP)[:, None]
    j0 = int(np.argmin(np.abs(t)))  # the sample at the contact
    fwd = low[:, j0:]
    back = low[:, :j0 + 1][:, ::-1]
    has = fwd.any(axis=1) & back.any(axis=1)
    t_far = t[j0 + fwd.argmax(axis=1)] - step / 2  # each rim lies between a high sample and a low one
    t_near = t[j0 - back.argmax(axis=1)] + step / 2
    width = t_far - t_near

    def outer_max(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        band = (t[None, :] >= lo[:, None]) & (t[None, :] <= hi[:, None])
        m = np.where(band, prof, -np.inf).max(axis=1)
        return np.where(np.isfinite(m), m, floor_z)

    beside = np.maximum(outer_max(t_near - OUTER[1], t_near - OUTER[0]),
                        outer_max(t_far + OUTER[0], t_far + OUTER[1]))
    drop = pz - beside
    depth = np.clip(np.minimum(drop / 2, drop - FINGER_TIP_CLEARANCE), 0.0, MAX_DEPTH)
    cz = pz - depth
    # The object must stand at the pads' height all the way between the rims (not two objects with a gap).
    inner = (t[None, :] > t_near[:, None]) & (t[None, :] < t_far[:, None])
    solid = np.where(inner, prof, np.inf).min(axis=1) >= cz
    ok = has & solid & (depth >= MIN_DEPTH) & (width >= max(gripper.min_width, MIN_WIDTH)) \
        & (width <= w_max - gripper.finger_thickness / 2)
    k = np.flatnonzero(ok)
    B = np.zeros((len(k), 3))
    B[:, :2] = bh[k]
    opening = np.minimum(np.maximum(W[k], width[k]), w_max)
    centre = np.column_stack([P[k, :2], cz[k]]) + (0.5 * (t_near[k] + t_far[k]))[:, None] * B
    return idx[k], centre - 0.5 * opening[:, None] * B, B, opening, cz[k]


def refine_contacts(points: np.ndarray, widths: np.ndarray, scene_points: np.ndarray, floor_z: float,
                    gripper: GripperConfig, keep: int | None = None, block: int = 64) -> Refined:
    """Refine first contacts ``points`` (N,3) with learned openings ``widths`` (N,) (module doc).

    With ``keep``, only as many contacts are refined as it takes to be sure of the ``keep`` refined grasps with
    the highest centres (the selection ranks by centre height, and a refined centre never lies above its
    contact): contacts go highest first, ``block`` at a time, until the next contact is lower than the
    ``keep``-th best centre. Rows come back in the input order."""
    P = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    W = np.asarray(widths, dtype=np.float64).reshape(-1)
    scene = np.asarray(scene_points, dtype=np.float64).reshape(-1, 3)
    empty = Refined(np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))
    if len(P) == 0 or len(scene) == 0:
        return empty
    tree = cKDTree(scene[:, :2])
    order = np.argsort(-P[:, 2], kind="stable")
    parts = []
    best: np.ndarray = np.zeros(0)  # refined centre heights so far, highest first
    for s0 in range(0, len(order), block):
        rows = order[s0:s0 + block]
        if keep is not None and len(best) >= keep and P[rows[0], 2] < best[keep - 1]:
            break
        r, c, b, w, cz = _refine_block(tree, scene, floor_z, gripper, P[rows], W[rows])
        parts.append((rows[r], c, b, w))
        best = np.sort(np.concatenate([best, cz]))[::-1]
    rows, contacts, baselines, widths = (np.concatenate(x) for x in zip(*parts))
    if len(rows) == 0:
        return empty
    srt = np.argsort(rows, kind="stable")
    return Refined(rows[srt], contacts[srt], baselines[srt], widths[srt])


def refine_grasps(grasps: tuple[Grasp, ...] | list[Grasp], scene_points: np.ndarray, floor_z: float,
                  gripper: GripperConfig, keep: int | None = None) -> tuple[Grasp, ...]:
    """The refined grasps (module doc), in the input order; grasps the profile rules out are dropped."""
    grasps = list(grasps)
    if not grasps:
        return ()
    ref = refine_contacts(np.stack([g.contact for g in grasps]), np.array([g.width for g in grasps]),
                          scene_points, floor_z, gripper, keep=keep)
    down = np.array([0.0, 0.0, -1.0])
    return tuple(Grasp(contact=c, width=float(w), approach=down, baseline=b, score=grasps[r].score,
                       tile_index=grasps[r].tile_index)
                 for r, c, b, w in zip(ref.rows, ref.contacts, ref.baselines, ref.widths))
