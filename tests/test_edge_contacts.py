"""Rim couples from the 2.5D view (perception/edge_contacts.py) on an exact render of a box, and their
restriction to rims near given points (what the learned planner passes: O-PointNet's positives)."""

from __future__ import annotations

import numpy as np
import pytest

from cell.config import (BinConfig, CameraConfig, GripperConfig, PerceptionConfig,
                         default_intrinsics)
from cell.types import PGATile, RGBDFrame
from perception.cloud import crop_to_bin, depth_to_points
from perception.edge_contacts import EDGE_RADIUS, FINGER_TIP_CLEARANCE, _moved_out, find_edge_contacts, rim_points
from perception.synthetic import Box, Sphere, render_depth, top_down_pose

BIN = BinConfig().geometry()
CFG = PerceptionConfig()
SLOPED = CFG.model_copy(update={"side_slope": True})
GRIP = GripperConfig()
# A 40 mm wide (x), 130 mm long (y: too long for the 110 mm stroke), 40 mm tall box at the bin's centre, seen
# from 1 m above.
X0, X1, TOP = 0.68, 0.72, 0.04


def _seen(cam_x: float, col0: int = 260, **shapes):
    """(frame, tile, bin cloud) of ``shapes`` (render_depth's keywords) on the floor, seen from 1 m above at
    ``(cam_x, 0)``, the tile 120 pixels square from row 180 and ``col0``."""
    intr = default_intrinsics(CameraConfig())
    T = top_down_pose(cam_x, 0.0, 1.0)
    depth = render_depth(intr, T, 0.0, **shapes)
    frame = RGBDFrame(np.zeros((intr.height, intr.width, 3), np.uint8), depth, intr, T, 0.0)
    pts, _ = depth_to_points(depth, intr, T)
    tile = PGATile(index=0, row0=180, col0=col0, row1=300, col1=col0 + 120, score=1.0, n_couples=10)
    return frame, tile, pts[crop_to_bin(pts, BIN)]


def _scene():
    return _seen(0.7, boxes=(Box((X0, -0.065, 0.0), (X1, 0.065, TOP)),))


def test_box_is_gripped_across_its_width_below_the_rims():
    frame, tile, scene = _scene()
    cs = find_edge_contacts(frame, tile, scene, BIN, CFG, GRIP)
    assert len(cs) > 10
    # Across x, pads 10-20 mm below the top. A rim is a top pixel with a lower one within EDGE_RADIUS, so the
    # contacts lie on the top's outer 8 mm band: the width is at most the box's 40 mm and at least 24 mm.
    assert np.all(np.abs(cs.baselines[:, 0]) > 0.95)
    assert np.all((cs.widths > 0.024) & (cs.widths <= 0.0405))
    assert np.all((cs.points[:, 2] <= TOP - 0.01) & (cs.points[:, 2] >= TOP - 0.0201))
    x = cs.points[:, 0]
    assert np.all(((x >= X0 - 0.0005) & (x <= X0 + EDGE_RADIUS)) | ((x <= X1 + 0.0005) & (x >= X1 - EDGE_RADIUS)))


def test_the_contacts_sit_no_deeper_below_the_rim_than_configured():
    frame, tile, scene = _scene()
    # The 40 mm drop puts them 20 mm down by default (half the drop); a 12 mm limit lifts every one to it.
    shallow = find_edge_contacts(frame, tile, scene, BIN, CFG.model_copy(update={"max_contact_depth": 0.012}), GRIP)
    assert len(shallow) > 10
    for p in (shallow.points, shallow.partners):
        assert np.all((p[:, 2] >= TOP - 0.0121) & (p[:, 2] <= TOP - 0.011))
    assert np.all(find_edge_contacts(frame, tile, scene, BIN, CFG, GRIP).points[:, 2] < TOP - 0.015)


def test_near_points_keep_only_the_rims_close_to_them():
    frame, tile, scene = _scene()
    full = find_edge_contacts(frame, tile, scene, BIN, CFG, GRIP)
    # Points on both long rims around y = 0.02: only couples with both contacts within 5 mm of them remain.
    y = np.linspace(0.015, 0.025, 5)
    near = np.concatenate([np.column_stack([np.full(5, x), y, np.full(5, TOP)]) for x in (X0, X1)])
    cs = find_edge_contacts(frame, tile, scene, BIN, CFG, GRIP, near=near, near_radius=0.005)
    assert 0 < len(cs) < len(full)
    for p in (cs.points, cs.partners):
        d = np.linalg.norm(p[:, None, :2] - near[None, :, :2], axis=-1).min(axis=1)
        assert np.all(d <= 0.005 + 1e-9)
    # The couples it keeps are couples of the unrestricted search (same rule, fewer rims).
    assert np.all(np.abs(cs.baselines[:, 0]) > 0.95) and np.all((cs.widths > 0.024) & (cs.widths <= 0.0405))
    # Near one rim only: no partner on the other side is close to a point, so no couple at all.
    assert len(find_edge_contacts(frame, tile, scene, BIN, CFG, GRIP, near=near[:5])) == 0
    assert len(find_edge_contacts(frame, tile, scene, BIN, CFG, GRIP, near=np.zeros((0, 3)))) == 0


def test_a_noisy_floor_does_not_put_the_finger_tips_on_it():
    # A 25 mm low box; every other floor pixel reads 6 mm too deep (ToF-like noise on the floor beside it).
    intr = default_intrinsics(CameraConfig())
    T = top_down_pose(0.7, 0.0, 1.0)
    low = 0.025
    depth = render_depth(intr, T, 0.0, boxes=(Box((X0, -0.065, 0.0), (X1, 0.065, low)),))
    floor_px = depth > 1.0 - BIN.floor_z - 0.001
    noisy = floor_px & ((np.indices(depth.shape).sum(axis=0) % 2) == 0)
    depth = np.where(noisy, depth + 0.006, depth).astype(np.float32)
    frame = RGBDFrame(np.zeros((intr.height, intr.width, 3), np.uint8), depth, intr, T, 0.0)
    pts, _ = depth_to_points(depth, intr, T)
    tile = PGATile(index=0, row0=180, col0=260, row1=300, col1=380, score=1.0, n_couples=10)
    cs = find_edge_contacts(frame, tile, pts[crop_to_bin(pts, BIN)], BIN, CFG, GRIP)
    assert len(cs) > 10
    # Depth below the rim comes from the drop to the known floor, never to the noise under it: the pads stay
    # FINGER_TIP_CLEARANCE above the floor (12.5 mm here, half the box), not 9.5 mm.
    lowest = np.minimum(cs.points[:, 2], cs.partners[:, 2]) - BIN.floor_z
    assert lowest.min() >= FINGER_TIP_CLEARANCE - 1e-6
    assert np.all(cs.points[:, 2] >= low / 2 - 1e-3)


def test_pad_columns_off_leaves_the_fingers_room_to_the_swept_gripper():
    """A low block 10-25 mm beside the box's -x side, 13 mm tall: under the finger tips (pads 20 mm up, tips
    6 mm below them), inside the pad column's reach (anything above the pad less 1 cm). The column refuses every
    couple across x; without it the couples come back, and the gripper's own swept boxes find them clear."""
    from planning.collision import sweep_collisions
    from planning.grasps import reconstruct

    intr = default_intrinsics(CameraConfig())
    T = top_down_pose(0.7, 0.0, 1.0)
    boxes = (Box((X0, -0.065, 0.0), (X1, 0.065, TOP)), Box((X0 - 0.025, -0.065, 0.0), (X0 - 0.010, 0.065, 0.013)))
    depth = render_depth(intr, T, 0.0, boxes=boxes)
    frame = RGBDFrame(np.zeros((intr.height, intr.width, 3), np.uint8), depth, intr, T, 0.0)
    pts, _ = depth_to_points(depth, intr, T)
    scene = pts[crop_to_bin(pts, BIN)]
    tile = PGATile(index=0, row0=180, col0=240, row1=300, col1=380, score=1.0, n_couples=10)

    def across_box(cs):
        both = np.column_stack([cs.points[:, 0], cs.partners[:, 0]])
        return ((np.abs(cs.baselines[:, 0]) > 0.95) & (both.min(axis=1) > X0 - 0.002) & (both.min(axis=1) < X0 + 0.009)
                & (both.max(axis=1) > X1 - 0.009))

    strict = find_edge_contacts(frame, tile, scene, BIN, CFG, GRIP)
    assert not across_box(strict).any()
    relaxed = find_edge_contacts(frame, tile, scene, BIN, CFG, GRIP, pad_columns=False)
    keep = across_box(relaxed)
    assert keep.sum() > 5
    grasps = reconstruct(relaxed.points[keep], relaxed.baselines[keep], relaxed.widths[keep], relaxed.scores[keep])
    assert (~sweep_collisions(grasps, scene, BIN, GRIP)).sum() > 5


def test_max_width_drops_the_wider_couples_only():
    frame, tile, scene = _scene()
    full = find_edge_contacts(frame, tile, scene, BIN, CFG, GRIP)
    capped = find_edge_contacts(frame, tile, scene, BIN, CFG, GRIP, max_width=0.032)
    assert full.widths.max() > 0.032 and len(capped) > 0
    assert np.all(capped.widths <= 0.032)
    # The couples it keeps are couples of the full search (which is not cut at max_candidates here).
    assert len(full) < CFG.max_candidates
    keys = {tuple(np.round(p, 6)) for p in full.points}
    assert all(tuple(np.round(p, 6)) in keys for p in capped.points)


def _ridge(lean_deg: float):
    """A 50 mm wide (at the floor), 30 mm tall ridge along y whose long sides lean ``lean_deg`` from vertical."""
    from perception.synthetic import ridge_y

    intr = default_intrinsics(CameraConfig())
    T = top_down_pose(0.7, 0.0, 1.0)
    depth = render_depth(intr, T, 0.0, polytopes=(ridge_y(0.7, -0.065, 0.065, 0.05, 0.03, lean_deg),))
    frame = RGBDFrame(np.zeros((intr.height, intr.width, 3), np.uint8), depth, intr, T, 0.0)
    pts, _ = depth_to_points(depth, intr, T)
    tile = PGATile(index=0, row0=180, col0=260, row1=300, col1=380, score=1.0, n_couples=10)
    return frame, tile, pts[crop_to_bin(pts, BIN)]


def test_the_lean_of_a_side_the_camera_sees_is_measured_and_a_vertical_side_reads_zero():
    from perception.edge_contacts import MIN_DEPTH, SLOPE_REACH, contact_depth, rim_points, rim_radius_px, side_tilts

    for lean in (0.0, 15.0, 25.0):
        frame, tile, _ = _ridge(lean) if lean else _scene()
        k = rim_radius_px(frame)
        pts, out, drop, px = rim_points(frame, tile, BIN, k, pixels=True)
        keep = contact_depth(drop) >= MIN_DEPTH
        tilt = np.degrees(side_tilts(frame, pts[keep], out[keep], drop[keep], px[keep], SLOPE_REACH * k))
        # The long sides (outward along x); the ends of the ridge are vertical.
        side = np.abs(out[keep][:, 0]) > 0.95
        assert side.sum() > 20
        if lean == 0.0:
            assert np.all(tilt == 0.0)
        else:
            assert abs(np.median(tilt[side]) - lean) < 2.0, (lean, np.median(tilt[side]))


def test_sides_leaning_out_of_the_friction_cone_make_no_couple_across_them():
    # mu = 0.4: the friction angle is 21.8 deg. Across a ridge whose sides lean 25 deg a squeeze slips up and out.
    cfg = SLOPED.model_copy(update={"friction": 0.4})
    frame, tile, scene = _ridge(25.0)
    across = find_edge_contacts(frame, tile, scene, BIN, cfg, GRIP)
    assert len(across) == 0 or not np.any(np.abs(across.baselines[:, 0]) > 0.9)
    # Taken as vertical (the rule without the slope), they would be gripped there.
    flat = find_edge_contacts(frame, tile, scene, BIN, cfg.model_copy(update={"side_slope": False}), GRIP)
    assert np.sum(np.abs(flat.baselines[:, 0]) > 0.9) > 10
    # Sides leaning 15 deg are inside the cone: gripped across.
    frame, tile, scene = _ridge(15.0)
    assert np.sum(np.abs(find_edge_contacts(frame, tile, scene, BIN, cfg, GRIP).baselines[:, 0]) > 0.9) > 10


def test_a_sides_lean_is_the_mean_over_its_patch():
    from perception.edge_contacts import smooth_over_side

    # Two patches 5 cm apart: readings average within 6 mm only, so one low reading on a leaning patch is lifted
    # to its patch's lean and the vertical patch stays vertical.
    a = np.column_stack([np.linspace(0.0, 0.004, 5), np.zeros(5), np.zeros(5)])
    pts = np.vstack([a, a + [0.05, 0.0, 0.0]])
    vals = np.radians([30.0, 29.0, 18.0, 31.0, 30.0, 0.0, 0.0, 0.0, 0.0, 0.0])
    out = np.degrees(smooth_over_side(pts, vals))
    assert np.all(out[5:] == 0.0)
    assert np.all(out[:5] > 25.0) and out[2] == pytest.approx(27.6)


def test_the_relaxed_last_search_takes_a_leaning_side_rather_than_none():
    """With the side-slope test on, the learned planner's last search before "no grasp" (the relaxed limits) drops
    it: across a ridge whose sides lean out of the friction cone the rim search finds nothing, the relaxed one
    grips across it, and says so."""
    from cell.config import CellConfig
    from cell.types import PGAStage
    from planning.learned import LearnedPlanner

    frame, tile, scene = _ridge(25.0)
    cfg = CellConfig().with_overrides(perception={"side_slope": True, "friction": 0.4})
    planner = LearnedPlanner(cfg)
    pgas = PGAStage(tiles=(tile,), selected=(tile,), bin_points=scene)
    found, _ = planner._rims_everywhere(frame, BIN, pgas)
    assert not any(abs(g.baseline[0]) > 0.9 for g in found)
    relaxed, steps = planner._relaxed_everywhere(frame, BIN, pgas)
    assert steps[0].endswith("sides' lean not tested")
    assert sum(abs(g.baseline[0]) > 0.9 for g in relaxed) > 10
    # The cell's own setting is left as it was.
    assert planner.cfg.perception.side_slope


def _ball(r: float, noise: float):
    return _seen(0.7, spheres=(Sphere((0.7, 0.0, r), r),), noise_std=noise, rng=np.random.default_rng(3))


@pytest.mark.parametrize("noise", [0.0, 0.001])
def test_on_a_balls_flank_the_drop_is_measured_down_the_slope(noise):
    # A 79 mm ball on the floor. Pixels high on its flank are rims (the surface falls 8 mm within EDGE_RADIUS);
    # their drop measured within that disc is small, so their contacts sit just below them, more than 20 mm
    # above the ball's centre, where its side leans more than 30 deg from vertical.
    r = 0.0395
    frame, tile, scene = _ball(r, noise)

    def above_centre(cs):
        return np.concatenate([cs.points[:, 2], cs.partners[:, 2]]) - r

    assert above_centre(find_edge_contacts(frame, tile, scene, BIN, CFG, GRIP)).max() > 0.02
    # Measured down the slope, every contact sits within 14 mm of the widest line (a lean under 21 deg, the
    # friction angle of mu = 0.4) or below, half of them within 3 mm.
    slopes = find_edge_contacts(frame, tile, scene, BIN, CFG.model_copy(update={"follow_slopes": True}), GRIP)
    assert len(slopes) > 100
    assert above_centre(slopes).max() < 0.014
    assert abs(np.median(above_centre(slopes))) < 0.003


def test_a_flat_tops_edge_keeps_its_drop_when_slopes_are_followed():
    frame, tile, scene = _scene()
    plain = find_edge_contacts(frame, tile, scene, BIN, CFG, GRIP)
    slopes = find_edge_contacts(frame, tile, scene, BIN, CFG.model_copy(update={"follow_slopes": True}), GRIP)
    assert len(plain) > 10
    np.testing.assert_array_equal(slopes.points, plain.points)
    np.testing.assert_array_equal(slopes.partners, plain.partners)


def test_contacts_to_side_put_the_couple_on_the_boxs_sides():
    frame, tile, scene = _scene()
    # Below rim pixels up to EDGE_RADIUS inside the top's edges, the couples are narrower than the 40 mm box.
    inside = find_edge_contacts(frame, tile, scene, BIN, CFG, GRIP)
    assert np.median(inside.widths) < 0.036
    cs = find_edge_contacts(frame, tile, scene, BIN, CFG.model_copy(update={"contacts_to_side": True}), GRIP)
    assert len(cs) > 10
    # Moved out to the last pixel at the contact's height: the sides themselves (within a pixel), at the same
    # height as before.
    for p in (cs.points, cs.partners):
        x = p[:, 0]
        assert np.all((np.abs(x - X0) < 0.0015) | (np.abs(x - X1) < 0.0015))
        assert np.all((p[:, 2] <= TOP - 0.01) & (p[:, 2] >= TOP - 0.0201))
    assert np.all(np.abs(cs.widths - (X1 - X0)) < 0.003)


def test_a_rim_point_whose_samples_do_not_reach_stays_where_it_is():
    pts = np.array([[0.0, 0.0, 0.05], [1.0, 1.0, 0.05]])
    S = np.zeros((2, 4, 3))
    S[:, :, 0] = np.arange(4) * 0.001          # samples walk out along x
    S[:, 0, :2] = pts[:, :2]                   # sample 0 is the rim point itself
    reach = np.array([[True, True, False, True], [False, False, False, False]])
    moved = _moved_out(pts, S, reach)
    # The first goes to its farthest reached sample (a gap in the reach does not stop it); the second, reaching
    # none, keeps its own place rather than taking the last sample's.
    np.testing.assert_allclose(moved[0], [0.003, 0.0, 0.05])
    np.testing.assert_allclose(moved[1], pts[1])
    assert not reach[1].any()                  # the caller's mask is not changed


def _wall(thick: float):
    """A thin upright wall, ``thick`` (x), 40 mm long (y), 45 mm tall, seen from 1 m above at x = 0.55: the camera
    sees its near (-x) side and, past its far side, more floor."""
    return _seen(0.55, 280, boxes=(Box((0.6, -0.02, 0.0), (0.6 + thick, 0.02, 0.045)),))


@pytest.mark.parametrize("thick", [0.006, 0.008])
def test_a_thin_walls_rims_point_out_of_its_own_sides(thick):
    # A top three pixels wide: the offsets toward the lower pixels alone turn the near side's rims toward the far
    # side, where more floor is in view, and no couple could form across the wall.
    frame, tile, _ = _wall(thick)
    pts, out, _ = rim_points(frame, tile, BIN)
    top = (pts[:, 2] > 0.04) & (np.abs(pts[:, 1]) < 0.012)   # away from the wall's ends, whose rims point along y
    near, far = top & (pts[:, 0] < 0.6 + thick / 2), top & (pts[:, 0] > 0.6 + thick / 2)
    assert near.sum() >= 5 and far.sum() >= 5
    assert np.all(out[near, 0] < -0.9) and np.all(out[far, 0] > 0.9)


def test_a_couple_forms_across_a_thin_wall():
    # 8 mm: the 6 mm wall's rim pixels lie 4 mm apart, under the couples' least width (WIDTH_MARGIN).
    frame, tile, scene = _wall(0.008)
    cs = find_edge_contacts(frame, tile, scene, BIN, CFG, GRIP)
    across = np.abs(cs.baselines[:, 0]) > 0.9   # (and along it, across its 40 mm: a grasp of its ends)
    assert across.sum() >= 2 and np.all(cs.widths[across] <= 0.0085)


def test_a_rim_beside_a_narrow_gap_points_into_the_gap_not_away_from_the_top_across_it():
    # A 30 mm tall box and, 4 mm across a gap, a 45 mm tall one: the taller top is not the lower rim's own top.
    frame, tile, _ = _seen(0.64, boxes=(Box((0.60, -0.03, 0.0), (0.64, 0.03, 0.03)),
                                        Box((0.644, -0.03, 0.0), (0.684, 0.03, 0.045))))
    pts, out, _ = rim_points(frame, tile, BIN)
    edge = (np.abs(pts[:, 2] - 0.03) < 0.001) & (pts[:, 0] > 0.636) & (np.abs(pts[:, 1]) < 0.02)
    assert edge.sum() >= 5
    assert np.all(out[edge, 0] > 0.9)
