"""Approach-region filter (eqs. 6-8), selection order, and the selection pipeline's steps (region, ranking,
clearance) with their reasons."""

import math

import numpy as np
import pytest

from cell.config import GripperConfig
from cell.errors import InputError
from cell.types import BinGeometry, Grasp
from planning.collision import first_clear
from planning.selection import (BLOCKED, approach_line_point, approach_region_step,
                                clearance_step, filter_approach_region, in_approach_region, rank_by_height,
                                ranking_step, select, select_grasps)
from tests.support.geometry import box_surface

# bin floor centre (0.7, 0, 0), walls 0.15 m: top plane h = 0.15
BIN = BinGeometry(center=(0.7, 0.0, 0.0), size_x=0.6, size_y=0.4, wall_height=0.15, x_limit=0.3, y_limit=0.2)


def _grasp(center, approach, score=1.0, width=0.04):
    a = np.asarray(approach, dtype=float)
    a /= np.linalg.norm(a)
    # any unit baseline perpendicular to a
    h = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b = h - (h @ a) * a
    b /= np.linalg.norm(b)
    contact = np.asarray(center, dtype=float) - 0.5 * width * b
    return Grasp(contact=contact, width=width, approach=a, baseline=b, score=score)


def test_eq8_vertical_approach_meets_plane_above_the_centre():
    g = _grasp([0.65, 0.05, 0.04], [0, 0, -1])
    assert approach_line_point(g, 0.15) == pytest.approx((0.65, 0.05), abs=1e-12)


def test_eq8_tilted_approaches_by_hand():
    # a = (1, 0, -1)/sqrt 2, centre z = 0.05: x = x_a (h - z)/z_a + x_g = -(0.10) + 0.7 = 0.6
    g = _grasp([0.7, 0.0, 0.05], [1, 0, -1])
    assert approach_line_point(g, 0.15) == pytest.approx((0.6, 0.0), abs=1e-12)
    # a = (0, 1, -2)/sqrt 5: y = 1 * 0.10 / (-2) = -0.05
    g = _grasp([0.7, 0.0, 0.05], [0, 1, -2])
    assert approach_line_point(g, 0.15) == pytest.approx((0.7, -0.05), abs=1e-12)
    # a = (-3, 4, -5)/sqrt 50, centre (0.5, 0.1, 0.0), h = 0.25: t = 0.25/(-5): x = 0.5 + 0.15, y = 0.1 - 0.2
    g = _grasp([0.5, 0.1, 0.0], [-3, 4, -5])
    assert approach_line_point(g, 0.25) == pytest.approx((0.65, -0.1), abs=1e-12)


def test_eq8_horizontal_approach_raises():
    with pytest.raises(InputError):
        approach_line_point(_grasp([0.7, 0, 0.05], [1, 0, 0]), 0.15)


def test_eq6_inside_and_outside_the_rectangle():
    # crossing at x = 0.6: |0.6 - 0.7| = 0.1 <= 0.3 -> inside
    g = _grasp([0.7, 0.0, 0.05], [1, 0, -1])
    assert in_approach_region(g, BIN)
    # same grasp, x_limit 0.05 < 0.1 -> outside
    tight = BinGeometry(center=(0.7, 0.0, 0.0), size_x=0.6, size_y=0.4, wall_height=0.15, x_limit=0.05,
                        y_limit=0.2)
    assert not in_approach_region(g, tight)
    # near the +x wall, approach tilted so the line leaves through the +x wall: centre x 0.95, a_x = -1 ->
    # crossing x = 0.95 + 0.10 = 1.05 > 1.0 -> outside although the centre itself is inside
    g = _grasp([0.95, 0.0, 0.05], [-1, 0, -1])
    assert approach_line_point(g, BIN.top_z) == pytest.approx((1.05, 0.0))
    assert not in_approach_region(g, BIN)
    # tilted the other way, the same centre passes: crossing x = 0.85
    assert in_approach_region(_grasp([0.95, 0.0, 0.05], [1, 0, -1]), BIN)
    # y limit: crossing y = 0.15 + 0.10 = 0.25 > 0.2 -> outside
    assert not in_approach_region(_grasp([0.7, 0.15, 0.05], [0, -1, -1]), BIN)
    assert in_approach_region(_grasp([0.7, 0.15, 0.05], [0, 1, -1]), BIN)
    # border counts as inside: crossing exactly at x = 0.4 (|dx| = 0.3)
    assert in_approach_region(_grasp([0.5, 0.0, 0.05], [1, 0, -1]), BIN)


def test_grasp_above_the_top_plane_uses_its_own_xy():
    # centre above h: the line crossing (eq. 8, extended downward) would be outside, but the gripper never
    # crosses the top plane; inside iff the centre's x, y are in the rectangle
    g = _grasp([0.98, 0.0, 0.30], [1, 0, -0.2])
    x, _ = approach_line_point(g, BIN.top_z)
    assert abs(x - 0.7) > 0.3  # eq. (8) alone would reject it
    assert in_approach_region(g, BIN)
    assert not in_approach_region(_grasp([1.05, 0.0, 0.30], [0, 0, -1]), BIN)


def test_non_downward_approach_below_the_rim_is_rejected():
    assert not in_approach_region(_grasp([0.7, 0.0, 0.05], [1, 0, 0]), BIN)
    assert not in_approach_region(_grasp([0.7, 0.0, 0.05], [0, 0, 1]), BIN)
    assert in_approach_region(_grasp([0.7, 0.0, 0.05], [0, 0, -1]), BIN)


def test_selection_filters_then_ranks_by_height_then_score():
    low = _grasp([0.70, 0.00, 0.02], [0, 0, -1], score=0.9)
    high = _grasp([0.70, 0.05, 0.08], [0, 0, -1], score=0.1)
    mid_a = _grasp([0.60, 0.00, 0.05], [0, 0, -1], score=0.4)
    mid_b = _grasp([0.65, 0.00, 0.05], [0, 0, -1], score=0.8)
    mid_c = _grasp([0.75, 0.00, 0.05], [0, 0, -1], score=0.4)  # same height and score as mid_a
    outside = _grasp([0.95, 0.0, 0.09], [-1, 0, -1], score=1.0)  # highest, but crosses h at x 1.01: wall
    ranked = select_grasps([low, mid_a, outside, high, mid_c, mid_b], BIN)
    assert ranked == (high, mid_b, mid_a, mid_c, low)
    assert select_grasps([low, mid_c, mid_a, outside, high, mid_b], BIN) == (high, mid_b, mid_c, mid_a, low)
    assert filter_approach_region([low, outside, high], BIN) == (low, high)
    assert rank_by_height([low, outside, high]) == (outside, high, low)
    assert select_grasps([], BIN) == ()


def test_selection_never_returns_a_grasp_outside_the_region():
    rng = np.random.default_rng(3)
    gs = []
    for _ in range(200):
        c = [rng.uniform(0.3, 1.1), rng.uniform(-0.3, 0.3), rng.uniform(0.0, 0.2)]
        a = rng.normal(size=3)
        a[2] = -abs(a[2]) - 0.05
        gs.append(_grasp(c, a, score=float(rng.uniform())))
    ranked = select_grasps(gs, BIN)
    assert 0 < len(ranked) < len(gs)
    heights = [g.center[2] for g in ranked]
    assert heights == sorted(heights, reverse=True)
    for g in ranked:
        if g.center[2] <= BIN.top_z:
            x, y = approach_line_point(g, BIN.top_z)
            assert abs(x - 0.7) <= 0.3 + 1e-12 and abs(y) <= 0.2 + 1e-12
    assert math.isclose(sum(in_approach_region(g, BIN) for g in gs), len(ranked))


# ------------------------------------------------------------------------------------------------------------
# The pipeline, step by step

GRIP = GripperConfig()


def test_region_and_ranking_steps_keep_the_grasps_in_order_and_say_why_none_is_left():
    low = _grasp([0.70, 0.00, 0.02], [0, 0, -1])
    high = _grasp([0.70, 0.05, 0.08], [0, 0, -1])
    outside = _grasp([0.95, 0.0, 0.09], [-1, 0, -1])
    step = approach_region_step([low, outside, high], BIN)
    assert step.grasps == (low, high) and step.reason == "" and step.wall_s >= 0
    none = approach_region_step([outside, outside], BIN)
    assert none.grasps == () and none.reason == "all 2 candidates approach from outside the safe region"
    assert ranking_step([low, high]).grasps == (high, low)
    assert ranking_step([low, high], keep_order=True).grasps == (low, high)   # a planner's own order


def test_clearance_step_keeps_the_clear_grasps_and_names_step_2s_searches():
    box = box_surface((0.68, -0.02, 0.0), (0.72, 0.02, 0.05))   # 4 cm across x, 5 cm tall
    b = np.array([1.0, 0.0, 0.0])
    clear = Grasp(contact=np.array([0.68, 0.0, 0.03]), width=0.04, approach=np.array([0.0, 0.0, -1.0]), baseline=b)
    narrow = Grasp(contact=np.array([0.69, 0.0, 0.03]), width=0.02, approach=np.array([0.0, 0.0, -1.0]),
                   baseline=b)   # a finger lands on the box
    step = clearance_step([narrow, clear], box, BIN, GRIP, 3)
    assert step.grasps == (clear,) and step.reason == ""
    blocked = clearance_step([narrow], box, BIN, GRIP, 3, searches=("top 2 PGAs", "6 further PGAs"))
    assert blocked.grasps == ()
    assert blocked.reason == ("all 1 candidates are blocked for the gripper's approach "
                              "(searched: top 2 PGAs, 6 further PGAs)")
    assert clearance_step([narrow], box, BIN, GRIP, 3).reason == BLOCKED.format(n=1)


def test_select_runs_the_three_steps_and_stops_at_the_first_that_keeps_nothing():
    rng = np.random.default_rng(5)
    scene = rng.uniform([0.5, -0.15, 0.0], [0.9, 0.15, 0.06], size=(400, 3)).astype(np.float32)
    gs = [_grasp([rng.uniform(0.45, 0.95), rng.uniform(-0.15, 0.15), rng.uniform(0.02, 0.1)],
                 [rng.normal(0, 0.3), rng.normal(0, 0.3), -1.0], score=float(rng.uniform()), width=0.05)
          for _ in range(60)]
    sel = select(gs, scene, BIN, GRIP, 4)
    assert len(sel.steps) == 3 and len(sel.grasps) == 4
    assert sel.grasps == first_clear(select_grasps(gs, BIN), scene, BIN, GRIP, 4)
    assert sel.steps[0].grasps == filter_approach_region(gs, BIN)
    assert sel.reason == ("" if sel.grasps else sel.steps[2].reason)
    assert sel.wall_s == pytest.approx(sum(s.wall_s for s in sel.steps))
    outside = _grasp([0.95, 0.0, 0.09], [-1, 0, -1])
    stopped = select([outside], scene, BIN, GRIP, 4)
    assert len(stopped.steps) == 1 and stopped.grasps == ()
    assert stopped.reason == "all 1 candidates approach from outside the safe region"


def _closing(center, yaw_deg, width=0.04):
    """A vertical-approach grasp centred at ``center`` closing along the horizontal line at ``yaw_deg``."""
    b = np.array([math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg)), 0.0])
    return Grasp(contact=np.asarray(center, float) - 0.5 * width * b, width=width, approach=[0, 0, -1], baseline=b)


def test_a_grasp_is_a_repeat_only_near_a_tried_one_and_along_its_closing_line():
    from planning.selection import distinct_from

    failed = _closing([0.7, 0.0, 0.03], 0.0)
    near = [0.71, 0.0, 0.03]                                  # 10 mm away
    assert not distinct_from(_closing(near, 0.0), [failed], 0.025)
    assert distinct_from(_closing([0.74, 0.0, 0.03], 0.0), [failed], 0.025)  # 40 mm away
    # Without an angle, the spot alone decides; with one, the same spot closed across another line is another
    # grasp of the object, and the line's direction (either way) does not matter.
    assert not distinct_from(_closing(near, 90.0), [failed], 0.025)
    assert distinct_from(_closing(near, 90.0), [failed], 0.025, 30.0)
    assert distinct_from(_closing(near, 45.0), [failed], 0.025, 30.0)
    assert not distinct_from(_closing(near, 20.0), [failed], 0.025, 30.0)
    assert not distinct_from(_closing(near, 180.0 + 20.0), [failed], 0.025, 30.0)
    assert not distinct_from(_closing(near, 90.0), [failed], 0.025, 90.0)  # 90: the spot alone, as without


def test_the_repeats_step_drops_failed_grasps_before_the_clearance_step_keeps_any():
    from planning.selection import REPEATS, Repeats, repeats_step

    failed = _closing([0.7, 0.0, 0.05], 0.0)
    ranked = (_closing([0.705, 0.0, 0.05], 10.0), _closing([0.705, 0.0, 0.049], 90.0), _closing([0.6, 0.1, 0.03], 0.0))
    memory = Repeats((failed,), radius=0.025, angle_deg=30.0)
    step = repeats_step(ranked, memory)
    assert step.grasps == ranked[1:] and step.reason == ""
    assert repeats_step(ranked, Repeats()).grasps == ranked and not Repeats()
    gone = repeats_step(ranked[:1], memory)
    assert gone.grasps == () and gone.reason == REPEATS.format(n=1, radius_mm=25, angle=30)
    # select() with the memory: the repeat neither comes first nor takes one of the `keep` places.
    sel = select(ranked, np.zeros((0, 3)), BIN, GripperConfig(), 1, repeats=memory)
    assert sel.grasps == (ranked[1],) and len(sel.steps) == 4
    only = select(ranked[:1], np.zeros((0, 3)), BIN, GripperConfig(), 1, repeats=memory)
    assert only.grasps == () and "failed on an earlier capture" in only.reason


def test_grasps_near_a_failed_one_go_after_all_the_others_and_are_kept():
    from planning.selection import Repeats, defer_near, repeats_step

    failed = _closing([0.7, 0.0, 0.05], 0.0)
    same_object = _closing([0.73, 0.0, 0.06], 90.0)      # 32 mm from the failed centre, another closing line
    other = _closing([0.6, 0.1, 0.03], 0.0)             # lower: ranked after it
    also_near = _closing([0.7, 0.035, 0.045], 0.0)      # 35 mm away
    far_low = _closing([0.55, -0.1, 0.01], 0.0)
    ranked = (same_object, other, also_near, far_low)
    memory = Repeats((failed,), radius=0.025, angle_deg=30.0, defer_radius=0.04)
    assert [memory.defers(g) for g in ranked] == [True, False, True, False]
    step = repeats_step(ranked, memory)
    assert step.grasps == (other, far_low, same_object, also_near) and step.reason == ""
    assert defer_near(ranked, [failed], 0.04) == step.grasps
    # Nothing failed, or the radius 0: the order is the ranking's.
    assert defer_near(ranked, [], 0.04) == ranked and defer_near(ranked, [failed], 0.0) == ranked
    assert repeats_step(ranked, Repeats((failed,), radius=0.0, defer_radius=0.0)).grasps == ranked
    # A radius below the nearest grasp's distance defers none; when only near grasps are left they are kept.
    assert defer_near(ranked, [failed], 0.029) == ranked
    assert repeats_step((same_object, also_near), memory).grasps == (same_object, also_near)
    # The clearance step keeps its `keep` places for the other object's grasps first.
    sel = select(ranked, np.zeros((0, 3)), BIN, GripperConfig(), 2, repeats=memory)
    assert sel.grasps == (other, far_low)
