"""perception.contacts_rule: antipodal contacts on synthetic single-view clouds."""

from __future__ import annotations

import numpy as np
import pytest

from cell.config import BinConfig, CameraConfig, GripperConfig, PerceptionConfig, default_intrinsics
from cell.types import PGATile, RGBDFrame
from perception.cloud import TileCloud, crop_to_bin, depth_to_points, tile_cloud
from perception.contacts_rule import ContactSet, find_contacts
from perception.synthetic import CylinderY, render_depth, top_down_pose

BIN = BinConfig().geometry()  # 0.6 x 0.4 m centred at (0.7, 0, 0): inner walls at x = 0.4 / 1.0
CFG = PerceptionConfig()      # mu = 0.5 (cone half angle 26.6 deg), baselines 60-120 deg from +z
GRIP = GripperConfig()        # 110 mm stroke, 20 mm wide, 12 mm thick fingers


def _cylinder(radius, cx=0.7, length=0.12, step=0.002):
    """A cylinder lying on the floor, axis along y, sampled on its camera-visible (upper) half, exact outward
    normals. Returns (TileCloud, phi) with phi the angle from +x in the xz plane (0 and pi: the silhouette)."""
    phi = np.linspace(0.0, np.pi, int(np.pi * radius / step) + 1)
    ys = np.arange(-length / 2, length / 2 + 1e-9, step)
    P, Y = np.meshgrid(phi, ys)
    P, Y = P.ravel(), Y.ravel()
    pts = np.column_stack([cx + radius * np.cos(P), Y, radius + radius * np.sin(P)])
    nrm = np.column_stack([np.cos(P), np.zeros_like(P), np.sin(P)])
    cloud = TileCloud(points=pts.astype(np.float32), normals=nrm.astype(np.float32), pixel=np.arange(len(P)))
    return cloud, P


def _angle_to_z(v):
    return np.degrees(np.arccos(np.clip(v[:, 2], -1.0, 1.0)))


def _check_contact_set(cs: ContactSet, cloud: TileCloud):
    k = len(cs)
    assert cs.points.shape == (k, 3) and cs.baselines.shape == (k, 3) and cs.partners.shape == (k, 3)
    np.testing.assert_allclose(np.linalg.norm(cs.baselines, axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(cs.partners, cs.points + cs.widths[:, None] * cs.baselines, atol=1e-7)
    assert np.all((cs.scores >= 0.0) & (cs.scores <= 1.0))
    assert np.all(np.diff(cs.scores) <= 0)  # best first
    np.testing.assert_allclose(cs.points, cloud.points[cs.indices], atol=1e-7)
    # the baseline lies in both friction cones
    cos_a = np.cos(np.arctan(CFG.friction))
    n_p = cloud.normals[cs.indices].astype(float)
    assert np.all(np.sum(cs.baselines * -n_p, axis=1) >= cos_a - 1e-9)
    q_idx = [int(np.argmin(np.linalg.norm(cloud.points - q, axis=1))) for q in cs.partners]
    n_q = cloud.normals[q_idx].astype(float)
    assert np.all(np.sum(cs.baselines * n_q, axis=1) >= cos_a - 1e-9)


def _plus_x_contact(cs: ContactSet) -> np.ndarray:
    """Per contact, whichever of p and q lies on the +x side."""
    return np.where((cs.points[:, 0] > cs.partners[:, 0])[:, None], cs.points, cs.partners)


def test_small_cylinder_is_gripped_across_its_silhouette():
    cloud, phi = _cylinder(0.025)
    cs = find_contacts(cloud, cloud.points, BIN, CFG, GRIP)
    assert len(cs) >= 20
    _check_contact_set(cs, cloud)
    assert np.all((cs.widths > 0.045) & (cs.widths <= 0.05 + 1e-6))
    ang = _angle_to_z(cs.baselines)
    assert np.all((ang >= 60.0) & (ang <= 120.0))
    # contacts sit near the silhouette (within 25 deg of it), one on each side of the axis
    p_phi = phi[cs.indices]
    assert np.all((p_phi < np.radians(25)) | (p_phi > np.radians(155)))
    assert np.all(np.sign(cs.points[:, 0] - 0.7) == -np.sign(cs.partners[:, 0] - 0.7))
    # both sides serve as first contact
    assert np.any(cs.points[:, 0] > 0.7) and np.any(cs.points[:, 0] < 0.7)


def test_cylinder_wider_than_the_gripper_has_no_contacts():
    cloud, _ = _cylinder(0.075)
    assert len(find_contacts(cloud, cloud.points, BIN, CFG, GRIP)) == 0
    wide = GripperConfig(max_width=0.2)  # control: the width limit is what rejects it
    cs = find_contacts(cloud, cloud.points, BIN, CFG, wide)
    assert len(cs) > 0 and np.all(np.abs(cs.widths - 0.15) < 0.01)


def test_obstacle_beside_the_cylinder_blocks_that_side():
    cloud, _ = _cylinder(0.025)
    near_post = lambda cs: np.abs(_plus_x_contact(cs)[:, 1]) < 0.01  # noqa: E731
    free = find_contacts(cloud, cloud.points, BIN, CFG, GRIP)
    assert np.count_nonzero(near_post(free)) >= 3  # control: without the post, contacts there
    # A 10 x 20 mm post, 60 mm tall, 5 mm from the cylinder's +x side, spanning y in [-10, 10] mm.
    g = np.arange(0.0, 0.0601, 0.002)
    xs, ys, zs = np.meshgrid(np.arange(0.730, 0.7401, 0.002), np.arange(-0.010, 0.0101, 0.002), g)
    post = np.column_stack([xs.ravel(), ys.ravel(), zs.ravel()])
    scene = np.vstack([cloud.points, post])
    cs = find_contacts(cloud, scene, BIN, CFG, GRIP)
    assert len(cs) > 0  # the rest of the cylinder is still grippable
    assert not near_post(cs).any()
    # every +x finger pad keeps its column clear of the post
    plus = _plus_x_contact(cs)
    d = np.where((cs.points[:, 0] > cs.partners[:, 0])[:, None], -cs.baselines, cs.baselines)
    pads = plus + d * (GRIP.finger_thickness / 2 + 0.004)
    gap = np.min(np.linalg.norm(pads[:, None, :2] - post[None, :, :2], axis=2), axis=1)
    assert np.all(gap >= GRIP.finger_width / 2 - 0.002)


def test_low_obstacle_under_the_finger_does_not_block():
    # The same post only 10 mm tall: its top is more than 1 cm below the pad centres (axis height 25 mm).
    cloud, _ = _cylinder(0.025)
    xs, ys, zs = np.meshgrid(np.arange(0.730, 0.7401, 0.002), np.arange(-0.010, 0.0101, 0.002),
                             np.arange(0.0, 0.0101, 0.002))
    scene = np.vstack([cloud.points, np.column_stack([xs.ravel(), ys.ravel(), zs.ravel()])])
    cs = find_contacts(cloud, scene, BIN, CFG, GRIP)
    assert np.count_nonzero(np.abs(_plus_x_contact(cs)[:, 1]) < 0.01) >= 3


def test_cylinder_against_the_bin_wall_has_no_contacts():
    # The +x silhouette 12 mm from the inner wall: its pad centre (10 mm out) is not finger_thickness inside.
    cloud, _ = _cylinder(0.025, cx=1.0 - 0.025 - 0.012)
    assert len(find_contacts(cloud, cloud.points, BIN, CFG, GRIP)) == 0
    cloud, _ = _cylinder(0.025, cx=1.0 - 0.025 - 0.040)  # 40 mm away: fine
    assert len(find_contacts(cloud, cloud.points, BIN, CFG, GRIP)) > 0


def test_flat_plate_has_no_contacts():
    g = np.arange(-0.05, 0.0501, 0.003)
    x, y = np.meshgrid(g, g)
    pts = np.column_stack([0.7 + x.ravel(), y.ravel(), np.full(x.size, 0.02)])
    nrm = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    cloud = TileCloud(pts.astype(np.float32), nrm.astype(np.float32), np.arange(len(pts)))
    assert len(find_contacts(cloud, pts, BIN, CFG, GRIP)) == 0


def test_friction_cone_limits_contacts():
    # A 50 mm sphere's visible cap stops 30 deg above its equator: its lowest points' normals are 30 deg
    # above horizontal, outside a mu = 0.5 cone (26.6 deg) around a horizontal baseline, inside mu = 0.7 (35).
    rng = np.random.default_rng(0)
    v = rng.normal(size=(6000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v = v[v[:, 2] >= np.sin(np.radians(30))]
    pts = np.array([0.7, 0.0, 0.025]) + 0.025 * v
    cloud = TileCloud(pts.astype(np.float32), v.astype(np.float32), np.arange(len(v)))
    assert len(find_contacts(cloud, np.zeros((0, 3)), BIN, CFG, GRIP)) == 0
    grippy = CFG.model_copy(update={"friction": 0.7})
    cs = find_contacts(cloud, np.zeros((0, 3)), BIN, grippy, GRIP)
    assert len(cs) > 0
    assert np.all(_angle_to_z(cs.baselines) >= 60.0) and np.all(_angle_to_z(cs.baselines) <= 120.0)


def _facing_patches(direction, gap, tilt_p_deg=0.0, tilt_q_deg=0.0):
    """Two 5 x 5 mm patches of points facing each other along unit ``direction``, ``gap`` apart: p's patch
    has outward normal -direction (so b = direction), q's has +direction; either normal can be turned away
    by a tilt (degrees, about an axis across the baseline)."""
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    u = np.cross(d, [0.0, 1.0, 0.0]) if abs(d[1]) < 0.9 else np.cross(d, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(d, u)
    g = np.linspace(-0.0025, 0.0025, 3)
    a, b = np.meshgrid(g, g)
    patch = a.reshape(-1, 1) * u + b.reshape(-1, 1) * v
    c0 = np.array([0.7, 0.0, 0.06])
    pts = np.vstack([c0 + patch, c0 + gap * d + patch])
    turn = lambda n, deg: np.cos(np.radians(deg)) * n + np.sin(np.radians(deg)) * u  # noqa: E731
    nrm = np.vstack([np.tile(turn(-d, tilt_p_deg), (9, 1)), np.tile(turn(d, tilt_q_deg), (9, 1))])
    return TileCloud(pts.astype(np.float32), nrm.astype(np.float32), np.arange(18))


def test_both_friction_cones_must_hold_the_baseline():
    none = np.zeros((0, 3))
    level = [1.0, 0.0, 0.0]
    # mu = 0.5: cone half angle 26.6 deg. Normals turned 20 deg still hold, 35 deg do not (each end alone).
    assert len(find_contacts(_facing_patches(level, 0.05, 20.0, 20.0), none, BIN, CFG, GRIP)) > 0
    for tp, tq in [(35.0, 0.0), (0.0, 35.0)]:
        cs = find_contacts(_facing_patches(level, 0.05, tp, tq), none, BIN, CFG, GRIP)
        assert len(cs) == 0, (tp, tq)
    grippy = CFG.model_copy(update={"friction": 0.8})  # 38.7 deg
    assert len(find_contacts(_facing_patches(level, 0.05, 35.0, 0.0), none, BIN, grippy, GRIP)) > 0


def test_baseline_angle_to_vertical_is_limited():
    tilted = [np.sin(np.radians(45)), 0.0, -np.cos(np.radians(45))]  # 135 deg from +z
    cloud = _facing_patches(tilted, 0.05)
    assert len(find_contacts(cloud, np.zeros((0, 3)), BIN, CFG, GRIP)) == 0
    loose = CFG.model_copy(update={"baseline_angle_max_deg": 150.0, "max_baseline_tilt_deg": 90.0})
    cs = find_contacts(cloud, np.zeros((0, 3)), BIN, loose, GRIP)
    assert len(cs) == 9 and np.allclose(_angle_to_z(cs.baselines), 135.0, atol=1e-3)
    # The planners' tilt limit narrows the paper's 60-120 deg: 30 deg from horizontal is refused by default,
    # 10 deg is not (pairs of the patches' points lean up to 6 deg more or less), the paper's rule alone takes both.
    for tilt, found in ((30.0, False), (10.0, True)):
        b = [np.cos(np.radians(tilt)), 0.0, -np.sin(np.radians(tilt))]
        pair = _facing_patches(b, 0.05)
        assert (len(find_contacts(pair, np.zeros((0, 3)), BIN, CFG, GRIP)) > 0) == found, tilt
        paper = CFG.model_copy(update={"max_baseline_tilt_deg": 90.0})
        assert len(find_contacts(pair, np.zeros((0, 3)), BIN, paper, GRIP)) > 0, tilt
    level = _facing_patches([1.0, 0.0, 0.0], 0.05)
    assert len(find_contacts(level, np.zeros((0, 3)), BIN, CFG, GRIP)) == 18  # both patches serve as p


def test_width_limits_are_inside_the_stroke():
    for gap, found in [(0.004, False), (0.006, True), (0.104, True), (0.106, False)]:
        cs = find_contacts(_facing_patches([1.0, 0.0, 0.0], gap), np.zeros((0, 3)), BIN, CFG, GRIP)
        assert (len(cs) > 0) == found, gap
    narrow = GripperConfig(min_width=0.01, max_width=0.05)  # [15, 45] mm
    assert len(find_contacts(_facing_patches([1.0, 0.0, 0.0], 0.012), np.zeros((0, 3)), BIN, CFG, narrow)) == 0
    assert len(find_contacts(_facing_patches([1.0, 0.0, 0.0], 0.046), np.zeros((0, 3)), BIN, CFG, narrow)) == 0
    assert len(find_contacts(_facing_patches([1.0, 0.0, 0.0], 0.03), np.zeros((0, 3)), BIN, CFG, narrow)) > 0


def test_max_candidates_keeps_the_best():
    cloud, _ = _cylinder(0.025)
    full = find_contacts(cloud, cloud.points, BIN, CFG, GRIP)
    few = find_contacts(cloud, cloud.points, BIN, CFG.model_copy(update={"max_candidates": 5}), GRIP)
    assert len(full) > 5 and len(few) == 5
    np.testing.assert_allclose(few.scores, full.scores[:5])
    assert np.array_equal(few.indices, full.indices[:5])


@pytest.mark.parametrize("seed", [0, 1])
def test_rendered_cylinder_end_to_end(seed):
    """Depth render (1 mm noise) -> tile cloud -> contacts, default config. An 80 mm cylinder: a top-down
    camera at 1 m sees its flanks far enough down (2.1 mm pixels) for normals inside a mu = 0.5 cone."""
    intr = default_intrinsics(CameraConfig())
    T = top_down_pose(0.7, 0.0, 1.0)
    cyl = CylinderY(x=0.7, z=0.04, r=0.04, y0=-0.05, y1=0.05)
    depth = render_depth(intr, T, 0.0, cylinders=(cyl,), noise_std=0.001, rng=np.random.default_rng(seed))
    frame = RGBDFrame(np.zeros((480, 640, 3), np.uint8), depth, intr, T, 0.0)
    tile = PGATile(index=0, row0=208, col0=288, row1=272, col1=352, score=1.0, n_couples=10)
    tc = tile_cloud(frame, tile, BIN, CFG)
    pts, _ = depth_to_points(depth, intr, T)
    cs = find_contacts(tc, pts[crop_to_bin(pts, BIN)], BIN, CFG, GRIP)
    assert len(cs) >= 10
    assert np.all((cs.widths > 0.07) & (cs.widths < 0.0805))
    assert np.all((_angle_to_z(cs.baselines) >= 60.0) & (_angle_to_z(cs.baselines) <= 120.0))
    assert np.all(np.abs(cs.points[:, 0] - 0.7) > 0.03)  # on the flanks, not the crown
