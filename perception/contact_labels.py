"""Step 2 training labels (paper IV-C, eq. 5): valid contacts on the *full* object geometry of a scene.

The training-data generator poses each object's mesh in the base frame (:class:`ObjectGeometry`), samples
their surfaces (:func:`sample_full_cloud`, the paper's full cloud ``P``), labels every sample
(:func:`label_full_cloud`) and then transfers the labels to the single-view cloud ``C`` the camera sees
(:func:`label_single_view`, eq. 5). The width classes of O-PointNet's second head come from
:func:`width_bins` / :func:`bin_centres`.

**The rule.** A sample ``p`` with outward unit normal ``n`` is a valid first contact when

(i)   a partner ``q`` exists **on the same object** with width ``|q - p|`` in
      ``[gripper.min_width + 5 mm, gripper.max_width - 5 mm]`` and ``d = (q - p) / |q - p|`` inside p's
      friction cone around ``-n`` and inside q's cone around ``n_q`` (half angle ``atan(cfg.friction)``;
      both tests inclusive);
(ii)  the angle between ``d`` and world +z lies in ``[cfg.baseline_angle_min_deg, cfg.baseline_angle_max_deg]``
      (inclusive);
(iii) only with ``collision_checks``: the spheres of radius ``R = cfg.free_radius`` around ``p`` and around
      ``q`` hold no sample of another object (a sample closer than ``R``, strictly, blocks), and each sphere
      stays inside the bin: distance to each of the four inner wall planes (from ``bin.center``, ``size_x``,
      ``size_y``) ``>= R`` and height above the floor plane ``bin.floor_z`` ``>= R``. The wall test uses the
      planes, whatever the contact's height (a contact above the rim near a wall also fails: literal rule).

Of the partners that pass (i)-(iii) the one best aligned with ``-n`` wins (largest ``d . -n``; ties: the
lower sample index); ``width = |q - p|``, ``baseline = d``, ``partner = q``.

*Consequence of the literal floor test*: a contact must be at least ``R`` (3 cm) above the floor, and the
best-aligned partner of a side point is at about the same height, so an object lower than 3 cm lying on the
floor (a 30 mm box lying flat) has **no** valid contact at all. ``free_radius_floor`` relaxes that: when
given, the floor test uses that radius instead (the finger pad needs a few mm under the contact, not 3 cm);
the walls and the other objects still use ``cfg.free_radius``. Default ``None`` = the literal rule.

**Sampling and normals.** Each object's surface is sampled with ``trimesh.sample.sample_surface_even``, count
``ceil(area / spacing^2)`` (rejection sampling: it may return somewhat fewer points), seeded from the caller's
generator, so one seed gives identical arrays. Normals are the sampled faces' normals. A watertight mesh has
its winding made consistent and outward by ``trimesh`` (``fix_normals``, volume sign). A mesh that is not
watertight has no inside to orient by: each sampled normal is flipped, if needed, to point away from the
object's (area-weighted surface) centroid - right for convex and star-shaped objects, not guaranteed for
deeply concave open meshes.

**Speed.** Per object (a Python loop over objects, then over normal groups and lateral cells; never over
points), the candidates are first cut by necessary conditions on one point: ``angle(-n_p, z)`` and
``angle(n_q, z)`` must lie in the baseline window widened by ``atan mu``; with the checks, the free spheres
(a per-point property, so applied before pairing; one KD-tree of the nearby other objects' samples per
object). The remaining ``p`` are grouped by normal (nearest of a fixed Fibonacci set of directions); a group
is paired only with the ``q`` whose normal is within ``2 atan(mu)`` plus the group's spread of minus the
group's mean normal, each group is cut into lateral cells, and each cell only with the ``q`` its widened
cone can reach (exact supersets, see ``_best_partners``); the exact tests then run on dense float64 blocks.
About 30 ms (checks on) / 120 ms (checks off) for 20k samples of a 6-object heap on 1 core.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from cell.config import GripperConfig, PerceptionConfig
from cell.errors import InputError
from cell.types import BinGeometry

#: Width margin inside the gripper's stroke, each end (m).
WIDTH_MARGIN = 0.005
#: Directions (Fibonacci sphere) used to group first contacts by normal before pairing.
N_NORMAL_GROUPS = 48
#: Side (m) of the lateral cells a normal group is split into before pairing (see ``_best_partners``).
CELL = 0.03
#: Entries of one dense pair block (memory bound of the vectorised pair search).
_BLOCK_ENTRIES = 400_000
#: Default eq. (5) radius (m).
LABEL_RADIUS = 0.005


def _ro(a: np.ndarray, dtype) -> np.ndarray:
    a = np.array(a, dtype=dtype, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class ObjectGeometry:
    """One object of the scene: its mesh, already posed in the base frame (vertices (V,3) m, faces (F,3))."""

    object_id: int
    vertices: np.ndarray
    faces: np.ndarray

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices, dtype=float)
        f = np.asarray(self.faces)
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 3 or not np.all(np.isfinite(v)):
            raise InputError(f"object {self.object_id}: vertices must be finite (V>=3, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3 or f.shape[0] < 1 or not np.issubdtype(f.dtype, np.integer):
            raise InputError(f"object {self.object_id}: faces must be integer (F>=1, 3), got {f.shape} {f.dtype}")
        if f.min() < 0 or f.max() >= v.shape[0]:
            raise InputError(f"object {self.object_id}: face indices outside [0, {v.shape[0]})")
        object.__setattr__(self, "object_id", int(self.object_id))
        object.__setattr__(self, "vertices", _ro(v, np.float64))
        object.__setattr__(self, "faces", _ro(f, np.int64))


@dataclass(frozen=True, eq=False)
class FullCloud:
    """The full cloud ``P``: surface samples of every object, base frame. ``points`` (M,3), ``normals`` (M,3)
    outward unit, ``object_ids`` (M,) int64."""

    points: np.ndarray
    normals: np.ndarray
    object_ids: np.ndarray

    def __post_init__(self) -> None:
        p = np.asarray(self.points, dtype=np.float64)
        n = np.asarray(self.normals, dtype=np.float64)
        if p.size == 0 and n.size == 0:
            p, n = p.reshape(0, 3), n.reshape(0, 3)
        ids = np.asarray(self.object_ids).reshape(-1)
        if p.ndim != 2 or p.shape[1] != 3 or n.shape != p.shape or ids.shape != (p.shape[0],):
            raise InputError(f"full cloud: points {p.shape}, normals {n.shape}, object_ids {ids.shape} "
                             f"must be (M,3), (M,3), (M,)")
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(n))):
            raise InputError("full cloud: points and normals must be finite")
        nn = np.linalg.norm(n, axis=1)
        if p.shape[0] and not np.allclose(nn, 1.0, atol=1e-6):
            raise InputError("full cloud: normals must be unit length")
        if ids.size and not np.issubdtype(ids.dtype, np.integer):
            raise InputError(f"full cloud: object_ids must be integers, got {ids.dtype}")
        object.__setattr__(self, "points", _ro(p, np.float64))
        object.__setattr__(self, "normals", _ro(n, np.float64))
        object.__setattr__(self, "object_ids", _ro(ids, np.int64))

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass(frozen=True, eq=False)
class FullContacts:
    """Labels of a :class:`FullCloud`, one row per sample. ``valid`` (M,) bool; ``widths`` (M,) |q - p|,
    ``partners`` (M,3) q and ``baselines`` (M,3) unit ``(q - p)/|q - p|`` - all NaN where not valid."""

    points: np.ndarray
    normals: np.ndarray
    object_ids: np.ndarray
    valid: np.ndarray
    widths: np.ndarray
    partners: np.ndarray
    baselines: np.ndarray

    def __len__(self) -> int:
        return int(self.points.shape[0])

    @property
    def n_valid(self) -> int:
        return int(np.count_nonzero(self.valid))


# --------------------------------------------------------------------------------------------------------------
# Sampling


def _outward_face_normals(vertices: np.ndarray, faces: np.ndarray):
    """(trimesh mesh, (F,3) outward unit face normals, watertight flag). See the module doc."""
    import trimesh

    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=True)
    if mesh.faces.shape[0] == 0 or mesh.area <= 0:
        return mesh, np.zeros((0, 3)), False
    watertight = bool(mesh.is_watertight)
    if watertight:
        mesh.fix_normals()  # consistent winding, and outward (positive volume)
        fn = np.array(mesh.face_normals, dtype=np.float64)
    else:
        fn = np.array(mesh.face_normals, dtype=np.float64)
        tri_c = mesh.triangles_center
        w = mesh.area_faces
        centroid = (tri_c * w[:, None]).sum(axis=0) / w.sum()
        flip = ((tri_c - centroid) * fn).sum(axis=1) < 0
        fn[flip] *= -1.0
    return mesh, fn, watertight


def sample_full_cloud(objects: Sequence[ObjectGeometry], spacing: float, rng: np.random.Generator) -> FullCloud:
    """Surface samples of every object, about ``spacing`` apart (m), with outward normals and object ids.

    Deterministic given ``rng``'s state: one seed per object is drawn from ``rng`` (in the given order) and
    passed to trimesh."""
    import trimesh

    if not (np.isfinite(spacing) and spacing > 0):
        raise InputError(f"spacing must be a positive length in m, got {spacing}")
    pts_l, nrm_l, ids_l = [], [], []
    seeds = rng.integers(0, 2**63 - 1, size=len(objects), dtype=np.int64)
    tlog = logging.getLogger("trimesh")
    for obj, seed in zip(objects, seeds):
        mesh, fn, _ = _outward_face_normals(obj.vertices, obj.faces)
        if fn.shape[0] == 0:
            continue
        count = max(1, int(math.ceil(mesh.area / spacing**2)))
        level = tlog.level
        tlog.setLevel(logging.ERROR)  # sample_surface_even warns when rejection leaves fewer than count
        try:
            pts, fi = trimesh.sample.sample_surface_even(mesh, count, seed=int(seed))
        finally:
            tlog.setLevel(level)
        fi = np.asarray(fi, dtype=np.int64)
        pts_l.append(np.asarray(pts, dtype=np.float64))
        nrm_l.append(fn[fi])
        ids_l.append(np.full(fi.shape[0], obj.object_id, dtype=np.int64))
    if not pts_l:
        return FullCloud(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64))
    return FullCloud(np.concatenate(pts_l), np.concatenate(nrm_l), np.concatenate(ids_l))


# --------------------------------------------------------------------------------------------------------------
# Labelling


def _fibonacci_directions(n: int) -> np.ndarray:
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = i * math.pi * (3.0 - math.sqrt(5.0))
    return np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def _angle_window(cos_v: np.ndarray, lo_rad: float, hi_rad: float) -> np.ndarray:
    """angle(v, z) in [lo, hi] (clipped to [0, pi]), given cos(angle(v, z))."""
    lo, hi = max(0.0, lo_rad), min(math.pi, hi_rad)
    return (cos_v <= math.cos(lo) + 1e-12) & (cos_v >= math.cos(hi) - 1e-12)


def _free_mask(P: np.ndarray, ids: np.ndarray, test: np.ndarray, bin: BinGeometry, radius: float,
               floor_radius: float) -> np.ndarray:
    """(M,) bool, True where ``test`` and the sphere check (iii) passes (False where not tested)."""
    free = test.copy()
    cx, cy = float(bin.center[0]), float(bin.center[1])
    free &= (bin.size_x / 2 - np.abs(P[:, 0] - cx)) >= radius
    free &= (bin.size_y / 2 - np.abs(P[:, 1] - cy)) >= radius
    free &= (P[:, 2] - bin.floor_z) >= floor_radius
    for oid in np.unique(ids[free]):
        sel = np.flatnonzero(free & (ids == oid))
        Q = P[sel]
        lo, hi = Q.min(axis=0) - radius, Q.max(axis=0) + radius
        near = (ids != oid) & np.all((P >= lo) & (P <= hi), axis=1)
        if not near.any():
            continue
        dist, _ = cKDTree(P[near]).query(Q, k=1, distance_upper_bound=radius)
        free[sel[dist < radius]] = False
    return free


def _block_best(pc, nc, pj, nj, njpj, wmin, wmax, cos_a, dz_lo, dz_hi):
    """Dense tests (i)-(ii) of rows (pc, nc) against columns (pj, nj): (hit (r,) bool, best column (r,))."""
    dist = pc @ pj.T
    dist *= -2.0
    dist += (pc * pc).sum(axis=1)[:, None]
    dist += (pj * pj).sum(axis=1)[None, :]
    np.maximum(dist, 1e-24, out=dist)
    np.sqrt(dist, out=dist)
    ok = dist >= wmin
    ok &= dist <= wmax
    inv = np.reciprocal(dist, out=dist)
    # cos angle(d, -n_p) = (q - p) . (-n_p) / |q - p|   (p's cone)
    along = nc @ pj.T
    np.subtract((nc * pc).sum(axis=1)[:, None], along, out=along)
    along *= inv
    ok &= along >= cos_a
    # cos angle(d, n_q) = (q - p) . n_q / |q - p|       (q's cone)
    t = pc @ nj.T
    np.subtract(njpj[None, :], t, out=t)
    t *= inv
    ok &= t >= cos_a
    # d_z = cos angle(d, z) in [cos(max angle), cos(min angle)]
    np.subtract.outer(pc[:, 2], pj[:, 2], out=t)
    np.negative(t, out=t)
    t *= inv
    ok &= t >= dz_lo
    ok &= t <= dz_hi
    hit = ok.any(axis=1)
    if not hit.any():
        return hit, None
    along[~ok] = -np.inf
    return hit, np.argmax(along, axis=1)  # first maximum: ties go to the lower column (= sample) index


def _best_partners(P: np.ndarray, N: np.ndarray, I: np.ndarray, J: np.ndarray, wmin: float, wmax: float,
                   cos_a: float, dz_lo: float, dz_hi: float) -> np.ndarray:
    """For each p in I (sample indices of one object), the index of its best valid partner among J, or -1.

    Exact float64 tests (i)-(ii) on dense blocks, coordinates centred on the object. Two exact (superset)
    prefilters choose each block's columns. Normal group with mean normal m and spread s (max angle of a
    member's normal to m): a valid q has angle(n_q, -m) <= 2 alpha + s. Lateral cell of the group (square
    CELL x CELL in the plane perpendicular to m; centre c, radius r; smallest axial coordinate a0 along -m):
    with beta = alpha + s < 90 deg, d is within beta of -m, so q's lateral offset from c is at most
    r + tan(beta) * min(wmax, a_q - a0) and a_q > a0."""
    best = np.full(I.size, -1, dtype=np.int64)
    if I.size == 0 or J.size == 0:
        return best
    c0 = P[np.concatenate([I, J])].mean(axis=0)
    PI, NI = P[I] - c0, N[I]
    PJ, NJ = P[J] - c0, N[J]
    alpha = math.acos(min(1.0, cos_a))
    dirs = _fibonacci_directions(N_NORMAL_GROUPS)
    group = np.argmax(NI @ dirs.T, axis=1)
    order = np.argsort(group, kind="stable")
    gs = group[order]
    cuts = np.flatnonzero(np.r_[True, gs[1:] != gs[:-1], True])
    for g0, g1 in zip(cuts[:-1], cuts[1:]):
        rows = order[g0:g1]
        m = NI[rows].sum(axis=0)
        mn = float(np.linalg.norm(m))
        spread = math.pi
        if mn > 1e-9:
            m = m / mn
            spread = float(np.arccos(np.clip(NI[rows] @ m, -1.0, 1.0)).max())
        lim = 2.0 * alpha + spread + 1e-9
        cols = np.arange(J.size) if lim >= math.pi else np.flatnonzero(-(NJ @ m) >= math.cos(lim))
        if cols.size == 0:
            continue
        beta = alpha + spread + 1e-9
        if beta < math.radians(85.0):
            u = np.cross(m, [1.0, 0.0, 0.0] if abs(m[0]) < 0.9 else [0.0, 1.0, 0.0])
            u /= np.linalg.norm(u)
            uv = np.column_stack([u, np.cross(m, u)])
            lat_r, lat_c = PI[rows] @ uv, PJ[cols] @ uv
            ax_r, ax_c = -(PI[rows] @ m), -(PJ[cols] @ m)
            key = np.floor(lat_r / CELL).astype(np.int64)
            key -= key.min(axis=0)
            lin = key[:, 0] * (int(key[:, 1].max()) + 1) + key[:, 1]
            corder = np.argsort(lin, kind="stable")
            ls = lin[corder]
            ccuts = np.flatnonzero(np.r_[True, ls[1:] != ls[:-1], True])
            tb = math.tan(beta)
            blocks = []
            for h0, h1 in zip(ccuts[:-1], ccuts[1:]):
                sub = corder[h0:h1]
                lr = lat_r[sub]
                lo, hi = lr.min(axis=0), lr.max(axis=0)
                c, rad = (lo + hi) / 2, float(np.linalg.norm(hi - lo)) / 2
                reach = ax_c - ax_r[sub].min()
                off = lat_c - c
                keep = (reach > 0) & ((off * off).sum(axis=1) <= (rad + tb * np.minimum(wmax, reach)) ** 2 + 1e-12)
                blocks.append((rows[sub], cols[keep]))
        else:
            blocks = [(rows, cols)]
        for brow, bcol in blocks:
            if brow.size == 0 or bcol.size == 0:
                continue
            pj, nj = PJ[bcol], NJ[bcol]
            njpj = (nj * pj).sum(axis=1)
            step = max(1, _BLOCK_ENTRIES // bcol.size)
            for s0 in range(0, brow.size, step):
                r = brow[s0:s0 + step]
                hit, k = _block_best(PI[r], NI[r], pj, nj, njpj, wmin, wmax, cos_a, dz_lo, dz_hi)
                if k is not None:
                    best[r[hit]] = J[bcol[k[hit]]]
    return best


def label_full_cloud(full: FullCloud, bin: BinGeometry, cfg: PerceptionConfig, gripper: GripperConfig,
                     collision_checks: bool = True, *, free_radius_floor: float | None = None,
                     only_objects: Collection[int] | None = None) -> FullContacts:
    """Label every sample of ``full`` by rules (i)-(iii) of the module doc.

    ``free_radius_floor``: radius of the floor test instead of ``cfg.free_radius`` (a relaxation for low
    objects; ``None`` = the literal rule). ``only_objects``: label only these objects' samples (the others
    are reported not valid) while every sample still counts as an obstacle - for a PGA's objects inside a
    whole scene's cloud."""
    P, N, ids = full.points, full.normals, full.object_ids
    M = P.shape[0]
    valid = np.zeros(M, dtype=bool)
    widths = np.full(M, np.nan)
    partners = np.full((M, 3), np.nan)
    baselines = np.full((M, 3), np.nan)

    def result() -> FullContacts:
        for a in (valid, widths, partners, baselines):
            a.setflags(write=False)
        return FullContacts(points=P, normals=N, object_ids=ids, valid=valid, widths=widths,
                            partners=partners, baselines=baselines)

    wmin, wmax = gripper.min_width + WIDTH_MARGIN, gripper.max_width - WIDTH_MARGIN
    if M < 2 or wmax < wmin:
        return result()
    radius = float(cfg.free_radius)
    floor_radius = radius if free_radius_floor is None else float(free_radius_floor)
    if not (np.isfinite(floor_radius) and floor_radius >= 0):
        raise InputError(f"free_radius_floor must be a length >= 0 m or None, got {free_radius_floor}")

    alpha = math.atan(cfg.friction)
    cos_a = math.cos(alpha)
    amin, amax = math.radians(cfg.baseline_angle_min_deg), math.radians(cfg.baseline_angle_max_deg)
    dz_lo, dz_hi = math.cos(amax), math.cos(amin)
    # Necessary conditions on one point: angle(-n_p, z) and angle(n_q, z) within the window widened by alpha.
    cand_p = _angle_window(-N[:, 2], amin - alpha, amax + alpha)
    cand_q = _angle_window(N[:, 2], amin - alpha, amax + alpha)
    if only_objects is not None:
        cand_p &= np.isin(ids, np.fromiter((int(o) for o in only_objects), dtype=np.int64))
    # A partner can only lie on an object that has a first-contact candidate.
    cand_q &= np.isin(ids, np.unique(ids[cand_p]))
    if collision_checks:
        free = _free_mask(P, ids, cand_p | cand_q, bin, radius, floor_radius)
        cand_p &= free
        cand_q &= free

    for oid in np.unique(ids[cand_p]):
        on = ids == oid
        I = np.flatnonzero(cand_p & on)
        J = np.flatnonzero(cand_q & on)
        b = _best_partners(P, N, I, J, wmin, wmax, cos_a, dz_lo, dz_hi)
        hit = b >= 0
        pi, qi = I[hit], b[hit]
        d = P[qi] - P[pi]
        w = np.linalg.norm(d, axis=1)
        valid[pi] = True
        widths[pi] = w
        partners[pi] = P[qi]
        baselines[pi] = d / w[:, None]
    return result()


# --------------------------------------------------------------------------------------------------------------
# Single-view labels (eq. 5) and width classes


def label_single_view(view_points: np.ndarray, contacts: FullContacts,
                      radius: float = LABEL_RADIUS) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (5): ``labels`` (N,) uint8, 1 where a valid contact of ``contacts`` lies closer than ``radius``
    (strictly); ``widths`` (N,) float32, the width of the nearest valid contact there, 0 elsewhere."""
    C = np.asarray(view_points, dtype=np.float64)
    if C.size == 0:
        C = C.reshape(0, 3)
    if C.ndim != 2 or C.shape[1] != 3:
        raise InputError(f"view_points must be (N, 3), got {C.shape}")
    if not (np.isfinite(radius) and radius > 0):
        raise InputError(f"radius must be a positive length in m, got {radius}")
    labels = np.zeros(C.shape[0], dtype=np.uint8)
    widths = np.zeros(C.shape[0], dtype=np.float32)
    vi = np.flatnonzero(contacts.valid)
    if vi.size == 0 or C.shape[0] == 0:
        return labels, widths
    finite = np.all(np.isfinite(C), axis=1)
    dist = np.full(C.shape[0], np.inf)
    idx = np.zeros(C.shape[0], dtype=np.int64)
    # Query a little wider than the radius; the strict test below decides (eq. 5: distance < r).
    dist[finite], idx[finite] = cKDTree(contacts.points[vi]).query(C[finite], k=1,
                                                                   distance_upper_bound=2.0 * radius)
    pos = dist < radius
    labels[pos] = 1
    widths[pos] = contacts.widths[vi[idx[pos]]].astype(np.float32)
    return labels, widths


def positive_fraction(labels: np.ndarray) -> float:
    """Share of labels that are positive (0.0 for none)."""
    labels = np.asarray(labels).reshape(-1)
    return float(np.count_nonzero(labels > 0) / labels.size) if labels.size else 0.0


def width_bins(widths: np.ndarray, w_max: float, n_bins: int = 10) -> np.ndarray:
    """O-PointNet width class: ``floor(w / w_max * n_bins)`` clipped to ``[0, n_bins - 1]`` (w_max itself and
    anything wider: the last bin); -1 where the width is 0, negative or NaN (no contact)."""
    if not (np.isfinite(w_max) and w_max > 0) or int(n_bins) < 1:
        raise InputError(f"need w_max > 0 and n_bins >= 1, got {w_max}, {n_bins}")
    w = np.asarray(widths, dtype=np.float64)
    out = np.full(w.shape, -1, dtype=np.int64)
    pos = w > 0  # False for NaN
    out[pos] = np.clip(np.floor(w[pos] / w_max * n_bins), 0, int(n_bins) - 1).astype(np.int64)
    return out


def bin_centres(w_max: float, n_bins: int = 10) -> np.ndarray:
    """(n_bins,) widths at the centres of the :func:`width_bins` classes (the width a class predicts)."""
    if not (np.isfinite(w_max) and w_max > 0) or int(n_bins) < 1:
        raise InputError(f"need w_max > 0 and n_bins >= 1, got {w_max}, {n_bins}")
    return (np.arange(int(n_bins)) + 0.5) * (w_max / int(n_bins))
