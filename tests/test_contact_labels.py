"""perception.contact_labels: step-2 training labels on full object geometry (paper IV-C, eq. 5)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from cell.config import BinConfig, GripperConfig, PerceptionConfig
from cell.errors import InputError
from perception.contact_labels import (FullCloud, FullContacts, ObjectGeometry, bin_centres, label_full_cloud,
                                       label_single_view, positive_fraction, sample_full_cloud, width_bins)

BIN = BinConfig().geometry()  # 0.6 x 0.4 m, floor top at z = 0, centred at (0.7, 0): inner walls x = 0.4 / 1.0
CFG = PerceptionConfig()      # mu = 0.5 (cone half angle 26.6 deg), baselines 60-120 deg from +z, free 3 cm
GRIP = GripperConfig()        # 110 mm stroke: widths in [5, 105] mm
SPACING = 0.003
LOW = 0.005                   # relaxed floor radius for objects lower than 3 cm


def _geom(object_id, mesh, rot=None, centre=(0.7, 0.0, 0.0)):
    mesh = mesh.copy()
    if rot is not None:
        T = np.eye(4)
        T[:3, :3] = rot
        mesh.apply_transform(T)
    mesh.apply_translation(centre)
    return ObjectGeometry(object_id, mesh.vertices, mesh.faces)


def _box(object_id, extents, centre, rot=None):
    return _geom(object_id, trimesh.creation.box(extents=extents), rot, centre)


def _flat_box(object_id=0, x=0.7, y=0.0, extents=(0.04, 0.15, 0.03)):
    """A box lying flat on the bin floor, its long axis along y (long side faces have normals +-x)."""
    return _box(object_id, extents, (x, y, extents[2] / 2))


def _cloud(objects, seed=0, spacing=SPACING):
    return sample_full_cloud(objects, spacing, np.random.default_rng(seed))


def _angle_to_z_deg(v):
    return np.degrees(np.arccos(np.clip(v[:, 2], -1.0, 1.0)))


def _check_consistent(fc: FullContacts, cfg=CFG, grip=GRIP):
    """Every valid row satisfies rules (i)-(ii) with its reported partner; invalid rows are NaN."""
    v = fc.valid
    assert fc.widths.shape == v.shape and fc.partners.shape == fc.baselines.shape == fc.points.shape
    assert np.all(np.isnan(fc.widths[~v])) and np.all(np.isnan(fc.partners[~v]))
    assert np.all(np.isnan(fc.baselines[~v]))
    if not v.any():
        return
    p, q, b, w, n = fc.points[v], fc.partners[v], fc.baselines[v], fc.widths[v], fc.normals[v]
    np.testing.assert_allclose(np.linalg.norm(q - p, axis=1), w, atol=1e-12)
    np.testing.assert_allclose(q, p + w[:, None] * b, atol=1e-12)
    assert np.all(w >= grip.min_width + 0.005 - 1e-12) and np.all(w <= grip.max_width - 0.005 + 1e-12)
    cos_a = math.cos(math.atan(cfg.friction))
    assert np.all((b * -n).sum(axis=1) >= cos_a - 1e-9)
    ang = _angle_to_z_deg(b)
    assert np.all(ang >= cfg.baseline_angle_min_deg - 1e-6) and np.all(ang <= cfg.baseline_angle_max_deg + 1e-6)
    # the partner is a sample of the same object, and its normal passes q's cone
    idx = {tuple(r): i for i, r in enumerate(fc.points)}
    qi = np.array([idx[tuple(r)] for r in q])
    np.testing.assert_array_equal(fc.object_ids[qi], fc.object_ids[v])
    assert np.all((b * fc.normals[qi]).sum(axis=1) >= cos_a - 1e-9)


# --------------------------------------------------------------------------------------------------------------
# Sampling


def test_sample_count_ids_and_outward_normals():
    box = _box(3, (0.04, 0.15, 0.03), (0.7, 0.0, 0.015))
    cyl = _geom(5, trimesh.creation.cylinder(radius=0.025, height=0.10, sections=48),
                Rotation.from_euler("xz", [90, 30], degrees=True).as_matrix(), (0.6, 0.05, 0.025))
    full = _cloud([box, cyl])
    ids = full.object_ids
    assert set(np.unique(ids)) == {3, 5}
    for oid, geom in ((3, box), (5, cyl)):
        area = trimesh.Trimesh(geom.vertices, geom.faces).area
        assert 0.85 * area / SPACING**2 <= np.count_nonzero(ids == oid) <= area / SPACING**2 + 1
    np.testing.assert_allclose(np.linalg.norm(full.normals, axis=1), 1.0, atol=1e-9)
    # outward: away from each (convex) object's centre
    for oid, c in ((3, np.array([0.7, 0.0, 0.015])), (5, np.array([0.6, 0.05, 0.025]))):
        s = ids == oid
        assert np.all(((full.points[s] - c) * full.normals[s]).sum(axis=1) > 0)


def test_normals_outward_for_inverted_and_open_meshes():
    m = trimesh.creation.box(extents=(0.05, 0.06, 0.07))
    inverted = ObjectGeometry(0, m.vertices + [0.7, 0, 0.1], m.faces[:, ::-1])
    keep = np.ones(len(m.faces), bool)
    keep[np.flatnonzero(m.face_normals[:, 2] > 0.9)] = False  # drop the top: not watertight
    mixed = m.faces[keep].copy()
    mixed[::3] = mixed[::3, ::-1]  # and inconsistent winding
    open_box = ObjectGeometry(1, m.vertices + [0.5, 0, 0.1], mixed)
    # one object made of two disjoint closed bodies, one of them wound inward
    two = ObjectGeometry(2, np.vstack([m.vertices + [0.7, 0.12, 0.1], m.vertices + [0.8, 0.12, 0.1]]),
                         np.vstack([m.faces, m.faces[:, ::-1] + len(m.vertices)]))
    full = _cloud([inverted, open_box, two])
    for oid, c, sel in ((0, [0.7, 0, 0.1], None), (1, [0.5, 0, 0.1], None), (2, [0.7, 0.12, 0.1], 0.75),
                        (2, [0.8, 0.12, 0.1], -0.75)):
        s = full.object_ids == oid
        if sel is not None:
            s &= (full.points[:, 0] < sel) if sel > 0 else (full.points[:, 0] > -sel)
        assert s.sum() > 100
        assert np.all(((full.points[s] - c) * full.normals[s]).sum(axis=1) > 0)
    assert not np.any(full.normals[full.object_ids == 1, 2] > 0.9)  # no top on the open box


def test_sampling_and_labels_are_deterministic_given_the_seed():
    objs = [_flat_box(0), _box(1, (0.05, 0.05, 0.08), (0.55, 0.08, 0.04))]
    a, b, c = _cloud(objs, seed=11), _cloud(objs, seed=11), _cloud(objs, seed=12)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.normals, b.normals)
    np.testing.assert_array_equal(a.object_ids, b.object_ids)
    assert a.points.shape != c.points.shape or not np.array_equal(a.points, c.points)
    la = label_full_cloud(a, BIN, CFG, GRIP, free_radius_floor=LOW)
    lb = label_full_cloud(b, BIN, CFG, GRIP, free_radius_floor=LOW)
    assert la.n_valid > 0
    np.testing.assert_array_equal(la.valid, lb.valid)
    np.testing.assert_array_equal(la.widths, lb.widths)  # NaN == NaN here
    np.testing.assert_array_equal(la.partners, lb.partners)


def test_bad_inputs_are_rejected():
    m = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    with pytest.raises(InputError):
        ObjectGeometry(0, m.vertices[:, :2], m.faces)
    with pytest.raises(InputError):
        ObjectGeometry(0, m.vertices, m.faces + 100)
    with pytest.raises(InputError):
        sample_full_cloud([ObjectGeometry(0, m.vertices, m.faces)], 0.0, np.random.default_rng(0))
    with pytest.raises(InputError):
        FullCloud(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3, int))  # zero normals
    empty = sample_full_cloud([], 0.003, np.random.default_rng(0))
    assert len(empty) == 0 and label_full_cloud(empty, BIN, CFG, GRIP).n_valid == 0


# --------------------------------------------------------------------------------------------------------------
# The rule on hand-built scenes


def test_flat_box_contacts_on_its_long_sides_only():
    full = _cloud([_flat_box()])
    fc = label_full_cloud(full, BIN, CFG, GRIP, free_radius_floor=LOW)
    _check_consistent(fc)
    v = fc.valid
    n = fc.normals
    side = np.abs(n[:, 0]) > 0.99
    assert np.count_nonzero(v & (n[:, 0] > 0.99)) > 100 and np.count_nonzero(v & (n[:, 0] < -0.99)) > 100
    assert not np.any(v & ~side)  # nothing on the top, bottom or the ends (150 mm apart > 105 mm)
    # every long-side point above the relaxed floor sphere is a contact, none below it
    assert np.all(v[side & (fc.points[:, 2] >= LOW)])
    assert not np.any(v & (fc.points[:, 2] < LOW))
    np.testing.assert_allclose(fc.widths[v], 0.040, atol=0.0005)
    b = fc.baselines[v]
    assert np.all(np.abs(b[:, 2]) < math.sin(math.radians(6)))  # horizontal
    assert np.all((b * -n[v]).sum(axis=1) > math.cos(math.radians(6)))  # best aligned: nearly along -n
    print(f"flat box, relaxed floor: {fc.n_valid}/{len(fc)} valid ({fc.n_valid / len(fc):.3f})")


def test_literal_floor_rule_leaves_a_30mm_box_without_contacts():
    """With the 3 cm sphere tested against the floor, a contact must be >= 3 cm above it: every point of the
    box's side faces is lower than that (only its top face, at exactly 3 cm, reaches it, and the top's
    normal +z fails the baseline-angle rule). So the literal rule gives no contact; the relaxation does."""
    full = _cloud([_flat_box()])
    assert label_full_cloud(full, BIN, CFG, GRIP).n_valid == 0
    assert label_full_cloud(full, BIN, CFG, GRIP, free_radius_floor=LOW).n_valid > 0
    # a taller box (60 mm) keeps the contacts on its upper half under the literal rule
    tall = label_full_cloud(_cloud([_flat_box(extents=(0.04, 0.15, 0.06))]), BIN, CFG, GRIP)
    _check_consistent(tall)
    assert tall.n_valid > 100 and np.all(tall.points[tall.valid, 2] >= CFG.free_radius)


def test_box_wider_than_the_opening_has_no_contacts():
    full = _cloud([_box(0, (0.15, 0.15, 0.04), (0.7, 0.0, 0.02))])
    assert label_full_cloud(full, BIN, CFG, GRIP, free_radius_floor=LOW).n_valid == 0
    assert label_full_cloud(full, BIN, CFG, GRIP, collision_checks=False).n_valid == 0


def test_vertical_baselines_are_rejected_by_the_angle_rule():
    # 150 x 150 x 40 mm, off the floor: its only pair within the stroke is top/bottom, 40 mm apart vertically
    full = _cloud([_box(0, (0.15, 0.15, 0.04), (0.7, 0.0, 0.10))])
    assert label_full_cloud(full, BIN, CFG, GRIP, collision_checks=False).n_valid == 0
    anyway = PerceptionConfig(baseline_angle_min_deg=0.0, baseline_angle_max_deg=180.0)
    fc = label_full_cloud(full, BIN, anyway, GRIP, collision_checks=False)
    _check_consistent(fc, anyway)
    assert fc.n_valid > 100
    assert np.all(np.abs(fc.baselines[fc.valid, 2]) > math.cos(math.radians(6)))
    np.testing.assert_allclose(fc.widths[fc.valid], 0.040, atol=0.0005)


@pytest.mark.parametrize("tilt_deg", [20.0, 35.0, 60.0])
def test_every_valid_baseline_is_within_60_to_120_deg(tilt_deg):
    """A box tilted about its long axis: its face pairs' baselines tilt with it; the window must hold."""
    rot = Rotation.from_euler("y", tilt_deg, degrees=True).as_matrix()
    full = _cloud([_box(0, (0.04, 0.15, 0.03), (0.7, 0.0, 0.12), rot)])
    fc = label_full_cloud(full, BIN, CFG, GRIP, collision_checks=False)
    _check_consistent(fc)
    assert fc.n_valid > 50
    ang = _angle_to_z_deg(fc.baselines[fc.valid])
    assert np.all((ang >= 60.0 - 1e-9) & (ang <= 120.0 + 1e-9))
    wide = PerceptionConfig(baseline_angle_min_deg=0.0, baseline_angle_max_deg=180.0)
    ang_wide = _angle_to_z_deg(label_full_cloud(full, BIN, wide, GRIP, collision_checks=False).baselines)
    assert np.nanmin(np.minimum(ang_wide, 180 - ang_wide)) < 60.0  # without the window some would be steeper


def test_wall_beside_a_long_face_removes_all_its_contacts():
    # A: its -x face 2 mm from the inner wall at x = 0.4. B: in the middle, far from walls and from A.
    a = _flat_box(0, x=BIN.center[0] - BIN.size_x / 2 + 0.002 + 0.02)
    b = _flat_box(1, x=0.7)
    full = _cloud([a, b])
    fc = label_full_cloud(full, BIN, CFG, GRIP, free_radius_floor=LOW)
    _check_consistent(fc)
    on_a, on_b = full.object_ids == 0, full.object_ids == 1
    assert not np.any(fc.valid & on_a)
    assert np.count_nonzero(fc.valid & on_b) > 200
    # A's +x face is 42 mm from the wall (its own sphere is free): it fails only because its partner's does not
    plus = on_a & (full.normals[:, 0] > 0.99) & (full.points[:, 2] >= LOW)
    assert np.all(BIN.size_x / 2 - np.abs(full.points[plus, 0] - BIN.center[0]) >= CFG.free_radius)
    off = label_full_cloud(full, BIN, CFG, GRIP, collision_checks=False)
    assert np.count_nonzero(off.valid & plus) == np.count_nonzero(plus)


def test_box_lying_across_the_top_removes_the_contacts_near_it():
    lower = _flat_box(0)
    upper = _box(1, (0.15, 0.04, 0.03), (0.7, 0.0, 0.045))  # across the lower box's middle
    alone = label_full_cloud(_cloud([lower]), BIN, CFG, GRIP, free_radius_floor=LOW)
    full = _cloud([lower, upper])
    fc = label_full_cloud(full, BIN, CFG, GRIP, free_radius_floor=LOW)
    _check_consistent(fc)
    on_low = full.object_ids == 0
    up_pts = full.points[full.object_ids == 1]
    d_up, _ = cKDTree(up_pts).query(full.points)
    near = on_low & (d_up < CFG.free_radius)
    assert np.count_nonzero(near & (np.abs(full.normals[:, 0]) > 0.99)) > 50
    assert not np.any(fc.valid & near)
    v = fc.valid & on_low
    assert np.count_nonzero(v) > 200
    # the surviving contacts and their partners keep 3 cm from every sample of the upper box
    d_q, _ = cKDTree(up_pts).query(fc.partners[v])
    assert np.all(d_up[v] >= CFG.free_radius) and np.all(d_q >= CFG.free_radius)
    assert np.count_nonzero(v) < 0.8 * alone.n_valid
    # without the checks the contacts near the upper box come back
    off = label_full_cloud(full, BIN, CFG, GRIP, collision_checks=False)
    assert np.count_nonzero(off.valid & near) > 50
    # labelling only the lower box still treats the upper one as an obstacle
    only = label_full_cloud(full, BIN, CFG, GRIP, free_radius_floor=LOW, only_objects=[0])
    np.testing.assert_array_equal(only.valid, fc.valid & on_low)
    print(f"box on box: {fc.n_valid}/{len(fc)} valid ({fc.n_valid / len(fc):.3f}), alone {alone.n_valid}")


def test_collision_checks_off_is_a_superset():
    objs = [_flat_box(0, x=0.422), _flat_box(1, x=0.7), _box(2, (0.15, 0.04, 0.03), (0.7, 0.0, 0.045))]
    full = _cloud(objs)
    on = label_full_cloud(full, BIN, CFG, GRIP, free_radius_floor=LOW)
    off = label_full_cloud(full, BIN, CFG, GRIP, collision_checks=False)
    _check_consistent(off)
    assert np.all(off.valid[on.valid])
    assert off.n_valid > on.n_valid + 500


def _reference(full: FullCloud, cfg, grip, checks, floor_radius):
    """Brute force, straight from the rule: every pair of every object, float64 broadcasting."""
    P, N, ids = full.points, full.normals, full.object_ids
    R = cfg.free_radius
    cos_a = math.cos(math.atan(cfg.friction))
    free = np.ones(len(P), bool)
    if checks:
        D = np.linalg.norm(P[:, None] - P[None], axis=2)
        free &= ~np.any((D < R) & (ids[:, None] != ids[None, :]), axis=1)
        free &= BIN.size_x / 2 - np.abs(P[:, 0] - BIN.center[0]) >= R
        free &= BIN.size_y / 2 - np.abs(P[:, 1] - BIN.center[1]) >= R
        free &= P[:, 2] - BIN.floor_z >= floor_radius
    best = np.full(len(P), -1)
    for oid in np.unique(ids):
        s = np.flatnonzero(ids == oid)
        dv = P[s][None, :, :] - P[s][:, None, :]  # [i, j] = q_j - p_i
        w = np.linalg.norm(dv, axis=2)
        with np.errstate(invalid="ignore", divide="ignore"):
            d = dv / w[..., None]
        ali = -(d * N[s][:, None, :]).sum(axis=2)
        ok = (w >= grip.min_width + 0.005) & (w <= grip.max_width - 0.005)
        ok &= ali >= cos_a
        ok &= (d * N[s][None, :, :]).sum(axis=2) >= cos_a
        ang = np.degrees(np.arccos(np.clip(d[..., 2], -1, 1)))
        ok &= (ang >= cfg.baseline_angle_min_deg) & (ang <= cfg.baseline_angle_max_deg)
        ok &= free[s][:, None] & free[s][None, :]
        score = np.where(ok, ali, -np.inf)
        k = np.argmax(score, axis=1)
        has = ok.any(axis=1)
        best[s[has]] = s[k[has]]
    return best


@pytest.mark.parametrize("checks,floor_radius,mu", [(True, None, 0.5), (True, LOW, 0.5), (False, None, 0.5),
                                                    (True, LOW, 1.0), (False, None, 0.25)])
def test_matches_a_brute_force_reference(checks, floor_radius, mu):
    cfg = PerceptionConfig(friction=mu)
    rng = np.random.default_rng(3)
    objs = [
        _geom(0, trimesh.creation.cylinder(radius=0.03, height=0.09, sections=40),
              Rotation.from_euler("xz", [90, 20], degrees=True).as_matrix(), (0.62, 0.02, 0.03)),
        _box(1, (0.05, 0.09, 0.04), (0.70, 0.05, 0.05),
             Rotation.from_euler("xyz", rng.uniform(-0.4, 0.4, 3)).as_matrix()),
        _box(2, (0.035, 0.07, 0.06), (0.43, -0.05, 0.03)),  # 15 mm from a wall
        _geom(3, trimesh.creation.icosphere(subdivisions=2, radius=0.035), None, (0.76, -0.06, 0.035)),
    ]
    full = _cloud(objs, seed=5, spacing=0.006)
    fc = label_full_cloud(full, BIN, cfg, GRIP, checks, free_radius_floor=floor_radius)
    ref = _reference(full, cfg, GRIP, checks, cfg.free_radius if floor_radius is None else floor_radius)
    assert np.count_nonzero(ref >= 0) > 30
    np.testing.assert_array_equal(fc.valid, ref >= 0)
    np.testing.assert_allclose(fc.partners[fc.valid], full.points[ref[ref >= 0]], atol=0)
    _check_consistent(fc, cfg)


@pytest.mark.parametrize("thickness,expect", [(0.004, False), (0.007, True), (0.104, True), (0.106, False)])
def test_width_limits_of_the_stroke(thickness, expect):
    """Across a box's x faces ``thickness`` apart: contacts only for widths in [5 mm, 105 mm]."""
    full = _cloud([_box(0, (thickness, 0.06, 0.05), (0.7, 0.0, 0.10))], spacing=0.002)
    fc = label_full_cloud(full, BIN, CFG, GRIP, collision_checks=False)
    _check_consistent(fc)
    across = fc.valid & (np.abs(fc.normals[:, 0]) > 0.99)
    assert across.any() == expect
    if expect:
        assert np.all(fc.widths[across] >= thickness - 1e-12)


# --------------------------------------------------------------------------------------------------------------
# Eq. (5) and width classes


def _contacts(points, widths, valid):
    points = np.asarray(points, float)
    m = len(points)
    widths = np.where(valid, widths, np.nan)
    return FullContacts(points=points, normals=np.tile([1.0, 0, 0], (m, 1)), object_ids=np.zeros(m, int),
                        valid=np.asarray(valid), widths=widths, partners=np.full((m, 3), np.nan),
                        baselines=np.full((m, 3), np.nan))


def test_label_single_view_radius_is_strict_and_width_is_the_nearest_contacts():
    fc = _contacts([[0, 0, 0], [0.008, 0, 0], [0.1, 0, 0]], [0.05, 0.07, 0.09], [True, True, False])
    view = np.array([[0, 0, 0.0049],      # 4.9 mm from contact 0 -> 1, w 0.05
                     [0, 0, 0.005],       # exactly 5 mm -> 0 (strict)
                     [0.005, 0, 0.0],     # 5 mm from 0, 3 mm from 1 -> 1, nearest is 1: w 0.07
                     [0.1, 0, 0.001],     # beside an invalid contact -> 0
                     [0.3, 0.3, 0.3]])
    labels, widths = label_single_view(view, fc)
    assert labels.dtype == np.uint8 and widths.dtype == np.float32
    np.testing.assert_array_equal(labels, [1, 0, 1, 0, 0])
    np.testing.assert_allclose(widths, [0.05, 0, 0.07, 0, 0], atol=1e-7)
    assert positive_fraction(labels) == pytest.approx(0.4)
    assert positive_fraction(np.zeros(0)) == 0.0
    l2, _ = label_single_view(view, fc, radius=0.0051)
    np.testing.assert_array_equal(l2, [1, 1, 1, 0, 0])


def test_label_single_view_on_a_labelled_box():
    full = _cloud([_flat_box()])
    fc = label_full_cloud(full, BIN, CFG, GRIP, free_radius_floor=LOW)
    vi = np.flatnonzero(fc.valid)[::7]
    near = fc.points[vi] + 0.004 * fc.normals[vi]  # 4 mm out from a contact: nothing valid is closer
    far = fc.points[vi] + 0.006 * fc.normals[vi]   # 6 mm out: no valid contact within 5 mm
    top = full.points[(full.normals[:, 2] > 0.99) & (np.abs(full.points[:, 0] - 0.7) < 0.012)]
    labels, widths = label_single_view(np.concatenate([near, far, top]), fc)
    k = len(vi)
    assert np.all(labels[:k] == 1) and np.all(labels[k:] == 0)
    np.testing.assert_allclose(widths[:k], fc.widths[vi], rtol=1e-6)
    assert np.all(widths[k:] == 0)


def test_width_bins_edges():
    w_max = 0.11
    w = np.array([0.0, -0.01, np.nan, 1e-9, 0.0109, 0.0111, 0.0549, 0.0551, 0.1099, 0.11, 0.2])
    np.testing.assert_array_equal(width_bins(w, w_max), [-1, -1, -1, 0, 0, 1, 4, 5, 9, 9, 9])
    c = bin_centres(w_max)
    np.testing.assert_allclose(c, 0.0055 + 0.011 * np.arange(10))
    np.testing.assert_array_equal(width_bins(c, w_max), np.arange(10))
    np.testing.assert_array_equal(width_bins(np.array([0.3, 0.7]), 1.0, n_bins=2), [0, 1])
    with pytest.raises(InputError):
        width_bins(w, 0.0)


@settings(max_examples=60, deadline=None)
@given(st.floats(min_value=1e-6, max_value=0.3), st.floats(min_value=0.02, max_value=0.2),
       st.integers(min_value=1, max_value=20))
def test_width_bins_contain_the_width(w, w_max, n):
    k = int(width_bins(np.array([w]), w_max, n)[0])
    assert 0 <= k < n
    edge = w_max / n
    if w < w_max * (1 - 1e-9):
        assert k * edge <= w * (1 + 1e-9) and w <= (k + 1) * edge * (1 + 1e-9)
    else:
        assert k == n - 1
    assert abs(bin_centres(w_max, n)[k] - w) <= max(edge / 2, w - w_max + edge / 2) * (1 + 1e-9)
