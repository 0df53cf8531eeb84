"""Step 2 without a network: antipodal contact points on the single-view cloud of one tile (paper IV-C).

A point ``p`` with outward normal ``n`` (toward the camera) is a first contact when another point ``q`` of the
tile's cloud closes an antipodal grasp with it:

- width ``|q - p|`` in ``[gripper.min_width + 5 mm, gripper.max_width - 5 mm]``;
- ``d = (q - p) / |q - p|`` inside p's friction cone around ``b = -n`` and inside q's cone around ``n_q``
  (half angle ``atan(cfg.friction)``); ``d`` is the grasp baseline;
- the angle between ``d`` and world +z in the planners' window (``cfg.grasp_baseline_window()``: the
  ``baseline_angle`` rule narrowed by ``max_baseline_tilt_deg``);
- room for both fingers: pad centres at ``p - d * (finger_thickness / 2 + 4 mm)`` and
  ``q + d * (same)``, each at least ``finger_thickness`` inside the bin's inner walls, and no scene point in
  the vertical column of radius ``finger_width / 2`` (less a 2 mm tolerance, see ``COLUMN_TOL``) around
  each pad centre, higher than 10 mm below it (a finger must be able to come straight down there).

Of a point's valid partners the free one best aligned with ``b`` wins (only its 8 best aligned
partners go on to the free-space test). Score: with ``c`` the cosine of the worse of
the two cone angles, ``score = (c - cos(atan(mu))) / (1 - cos(atan(mu)))``: 1 for an exactly antipodal pair,
0 on the cone's rim.

A top-down single view rarely sees vertical faces, so flat-sided objects (boxes seen from above) give no
contacts by this rule; round objects do (near their silhouette). That is the rule's limit, not a bug.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from cell.config import GripperConfig, PerceptionConfig
from cell.errors import InputError
from cell.types import BinGeometry
from perception.cloud import TileCloud

#: Width margin inside the gripper's stroke, each end (m).
WIDTH_MARGIN = 0.005
#: A scene point this far below a pad centre, or lower, does not block the finger (m).
COLUMN_BELOW = 0.01
#: The finger column's radius is ``finger_width / 2 - COLUMN_TOL``: with the defaults the full radius
#: (10 mm) reaches back exactly to the contact, so the contact's own surface (and its ~1 mm sensor noise)
#: would block every finger; 2 mm keeps the column clear of the gap between contact and pad (4 mm).
COLUMN_TOL = 0.002
#: Partners per point, best aligned first, that go on to the (costlier) free-space test.
PARTNERS_PER_POINT = 8
#: Pair-matrix entries computed at a time (memory bound of the vectorised pair search).
_CHUNK_ENTRIES = 1_000_000


@dataclass(frozen=True, eq=False)
class ContactSet:
    """Contacts found on one tile's cloud, best first (base frame, float64).

    ``points`` (K,3) first contacts p; ``baselines`` (K,3) unit p -> q; ``widths`` (K,) |q - p|;
    ``scores`` (K,) in [0, 1]; ``partners`` (K,3) second contacts q; ``indices`` (K,) int64 rows of p in
    the tile cloud (an addition to the brief's fields, so callers can map back to pixels/normals).
    """

    points: np.ndarray
    baselines: np.ndarray
    widths: np.ndarray
    scores: np.ndarray
    partners: np.ndarray
    indices: np.ndarray

    def __len__(self) -> int:
        return int(self.widths.shape[0])

    @staticmethod
    def empty() -> "ContactSet":
        z3 = np.zeros((0, 3))
        return ContactSet(z3, z3.copy(), np.zeros(0), np.zeros(0), z3.copy(), np.zeros(0, np.int64))


def blocked_pads(pads: np.ndarray, scene: np.ndarray, radius: float) -> np.ndarray:
    """(M,) bool: some scene point lies within ``radius`` of the pad centre in xy and above its z - 1 cm."""
    blocked = np.zeros(pads.shape[0], dtype=bool)
    if pads.shape[0] == 0 or scene.shape[0] == 0 or radius <= 0:
        return blocked
    lo = pads[:, :2].min(axis=0) - radius
    hi = pads[:, :2].max(axis=0) + radius
    sel = ((scene[:, 0] >= lo[0]) & (scene[:, 0] <= hi[0]) & (scene[:, 1] >= lo[1]) & (scene[:, 1] <= hi[1])
           & (scene[:, 2] > pads[:, 2].min() - COLUMN_BELOW))
    s = scene[sel]
    if s.shape[0] == 0:
        return blocked
    # Pads are often near-duplicates (one p, several partners): test unique ones at 0.1 mm resolution.
    key = np.round(pads / 1e-4).astype(np.int64)
    key -= key.min(axis=0)
    span = key.max(axis=0) + 1
    lin = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]
    _, first, inverse = np.unique(lin, return_index=True, return_inverse=True)
    up = pads[first]
    pairs = cKDTree(up[:, :2]).sparse_distance_matrix(cKDTree(s[:, :2]), radius, output_type="ndarray")
    if pairs.shape[0]:
        i, j = pairs["i"], pairs["j"]
        hit = (pairs["v"] < radius) & (s[j, 2] > up[i, 2] - COLUMN_BELOW)
        ublocked = np.zeros(up.shape[0], dtype=bool)
        ublocked[i[hit]] = True
        blocked = ublocked[inverse.reshape(-1)]
    return blocked


def _pair_search(P: np.ndarray, Nrm: np.ndarray, I: np.ndarray, J: np.ndarray, wmin: float, wmax: float,
                 cos_a: float, dz_lo: float, dz_hi: float, per_point: int) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (p in I, q in J) passing the width, both-cone and baseline-angle tests, at most ``per_point``
    per p (the best aligned with b = -n_p). Width and p's cone (the most selective test) run on whole
    I-chunk x J matrices from float32 matrix products (coordinates centred first); the rest on the
    survivors. Returns cloud indices, grouped by p in increasing order."""
    c0 = P.mean(axis=0)
    Pf = (P - c0).astype(np.float32)
    Nf = Nrm.astype(np.float32)
    PJ, NJ = Pf[J], Nf[J]
    sqJ = (PJ * PJ).sum(axis=1)
    # A little slack against float32 rounding; the caller re-checks the survivors exactly in float64.
    lo2, hi2 = np.float32(wmin * wmin * (1 - 1e-4)), np.float32(wmax * wmax * (1 + 1e-4))
    ca = np.float32(cos_a - 1e-5)
    ca2 = ca * ca
    dz_lo, dz_hi = np.float32(dz_lo - 1e-5), np.float32(dz_hi + 1e-5)
    pi_l, pj_l = [], []
    step = max(1, _CHUNK_ENTRIES // J.size)
    for s0 in range(0, I.size, step):
        Ic = I[s0:s0 + step]
        Pc, Nc = Pf[Ic], Nf[Ic]
        # In-place arithmetic on the (chunk x J) matrices: this loop is memory-bound.
        dist2 = Pc @ PJ.T
        dist2 *= -2.0
        dist2 += (Pc * Pc).sum(axis=1)[:, None]
        dist2 += sqJ[None, :]
        # (q - p) . b_p with b_p = -n_p, against cos(alpha) * |q - p| (squared: no square root here)
        along_b = Nc @ PJ.T
        np.subtract((Nc * Pc).sum(axis=1)[:, None], along_b, out=along_b)
        ok = along_b > 0
        ok &= dist2 >= lo2
        ok &= dist2 <= hi2
        sq = np.square(along_b)
        sq -= ca2 * dist2
        ok &= sq >= 0
        ii, jj = np.nonzero(ok)
        if ii.size == 0:
            continue
        dvec = PJ[jj] - Pc[ii]
        dist = np.sqrt((dvec * dvec).sum(axis=1))
        align = along_b[ii, jj] / dist
        cq = (dvec * NJ[jj]).sum(axis=1) / dist
        dz = dvec[:, 2] / dist
        keep = (cq >= ca) & (dz >= dz_lo) & (dz <= dz_hi)
        ii, jj, align = ii[keep], jj[keep], align[keep]
        if ii.size == 0:
            continue
        order = np.lexsort((jj, -align, ii))  # by p, best aligned first, ties: lower partner index
        ii, jj = ii[order], jj[order]
        starts = np.flatnonzero(np.r_[True, ii[1:] != ii[:-1]])
        rank = np.arange(ii.size) - np.repeat(starts, np.diff(np.r_[starts, ii.size]))
        top = rank < per_point
        pi_l.append(Ic[ii[top]])
        pj_l.append(J[jj[top]])
    if not pi_l:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(pi_l), np.concatenate(pj_l)


def find_contacts(cloud: TileCloud, scene_points: np.ndarray, bin: BinGeometry, cfg: PerceptionConfig,
                  gripper: GripperConfig) -> ContactSet:
    """Antipodal first contacts on ``cloud`` (see the module doc for the rule), at most
    ``cfg.max_candidates``, best score first (ties: lower cloud index). ``scene_points`` (S,3) is the whole
    bin's cloud, base frame, floor removed (``crop_to_bin``); it is what the fingers must not touch."""
    P = np.asarray(cloud.points, dtype=np.float64)
    Nrm = np.asarray(cloud.normals, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or Nrm.shape != P.shape:
        raise InputError(f"cloud points {P.shape} and normals {Nrm.shape} must both be (N, 3)")
    scene = np.asarray(scene_points, dtype=np.float64).reshape(-1, 3)
    n = P.shape[0]
    wmin, wmax = gripper.min_width + WIDTH_MARGIN, gripper.max_width - WIDTH_MARGIN
    if n < 2 or wmax <= wmin:
        return ContactSet.empty()
    norm = np.linalg.norm(Nrm, axis=1)
    good = np.isfinite(norm) & (norm > 1e-9) & np.all(np.isfinite(P), axis=1)
    Nrm = Nrm / np.where(good, norm, 1.0)[:, None]

    alpha = math.atan(cfg.friction)
    cos_a = math.cos(alpha)
    amin, amax = cfg.grasp_baseline_window()
    dz_lo = math.cos(math.radians(amax))
    dz_hi = math.cos(math.radians(amin))
    # d within alpha of b = -n_p, and of n_q, with angle(d, z) in [min, max]: so angle(b, z) and
    # angle(n_q, z) lie in [min - alpha, max + alpha]. Cheap prefilter on both ends.
    a_lo = math.radians(amin) - alpha
    a_hi = math.radians(amax) + alpha
    ang_b = np.arccos(np.clip(-Nrm[:, 2], -1.0, 1.0))
    ang_n = np.arccos(np.clip(Nrm[:, 2], -1.0, 1.0))
    I = np.flatnonzero(good & (ang_b >= a_lo) & (ang_b <= a_hi))
    J = np.flatnonzero(good & (ang_n >= a_lo) & (ang_n <= a_hi))
    if I.size == 0 or J.size == 0:
        return ContactSet.empty()

    pi, pj = _pair_search(P, Nrm, I, J, wmin, wmax, cos_a, dz_lo, dz_hi, PARTNERS_PER_POINT)
    if pi.size == 0:
        return ContactSet.empty()
    # Exact values of the surviving pairs, float64.
    dvec = P[pj] - P[pi]
    dist = np.linalg.norm(dvec, axis=1)
    dvec /= dist[:, None]
    cp = -(dvec * Nrm[pi]).sum(axis=1)  # cos angle(d, b_p)
    cq = (dvec * Nrm[pj]).sum(axis=1)  # cos angle(d, n_q)
    ok = ((dist >= wmin) & (dist <= wmax) & (cp >= cos_a) & (cq >= cos_a)  # exact re-check
          & (dvec[:, 2] >= dz_lo) & (dvec[:, 2] <= dz_hi))
    pi, pj, cp, cq = pi[ok], pj[ok], cp[ok], cq[ok]
    if pi.size == 0:
        return ContactSet.empty()

    # Grouped by point, best aligned first (ties: lower partner index), exactly in float64.
    order = np.lexsort((pj, -cp, pi))
    pi, pj, cp, cq = pi[order], pj[order], cp[order], cq[order]

    p, q = P[pi], P[pj]
    width = np.linalg.norm(q - p, axis=1)
    d = (q - p) / width[:, None]
    off = gripper.finger_thickness / 2 + gripper.approach_clearance
    pad_p = p - d * off
    pad_q = q + d * off
    free = bin.contains_xy(pad_p[:, :2], gripper.finger_thickness) & bin.contains_xy(pad_q[:, :2],
                                                                                      gripper.finger_thickness)
    radius = gripper.finger_width / 2 - COLUMN_TOL
    blocked = blocked_pads(np.concatenate([pad_p[free], pad_q[free]]), scene, radius)
    fi = np.flatnonzero(free)
    free[fi[blocked[:fi.size] | blocked[fi.size:]]] = False
    if not free.any():
        return ContactSet.empty()
    sel = np.flatnonzero(free)
    # Best partner per point: pairs are sorted by (point, -alignment), so the first free one of each point.
    first = sel[np.r_[True, pi[sel][1:] != pi[sel][:-1]]]
    worst = np.minimum(cp[first], cq[first])
    score = np.clip((worst - cos_a) / (1.0 - cos_a), 0.0, 1.0)
    order = np.lexsort((pi[first], -score))[:cfg.max_candidates]
    first = first[order]
    return ContactSet(points=p[first], baselines=d[first], widths=width[first], scores=score[order],
                      partners=q[first], indices=pi[first].astype(np.int64))
