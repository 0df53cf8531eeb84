"""Grasp-pose refinement of learned contacts from the 2.5D view (planning/refine.py), on hand-made height maps."""

import numpy as np
import pytest

from cell.config import GripperConfig
from cell.types import Grasp
from perception.edge_contacts import FINGER_TIP_CLEARANCE, MAX_DEPTH
from planning.grasps import approach_from_baseline
from planning.refine import refine_grasps

STEP = 0.001


def heightmap(*boxes, size=0.3):
    """A 1 mm grid of points on the floor (z = 0) with boxes ``(x0, x1, y0, y1, h)`` standing on it."""
    g = np.arange(-size / 2, size / 2, STEP)
    X, Y = np.meshgrid(g, g, indexing="ij")
    Z = np.zeros_like(X)
    for x0, x1, y0, y1, h in boxes:
        inside = (X >= x0) & (X <= x1) & (Y >= y0) & (Y <= y1)
        Z = np.where(inside, np.maximum(Z, h), Z)
    return np.stack([X.ravel(), Y.ravel(), Z.ravel()], axis=1)


def grasp_at(p, baseline=(1.0, 0.0, 0.0), width=0.022, score=0.9):
    b = np.asarray(baseline, dtype=float)
    b /= np.linalg.norm(b)
    return Grasp(contact=np.asarray(p, dtype=float), width=width, approach=approach_from_baseline(b),
                 baseline=b, score=score, tile_index=3)


GRIPPER = GripperConfig()


def test_a_rim_contact_becomes_a_grasp_below_the_rim_centred_on_the_object():
    # A 30 mm wide, 40 mm tall box; the learned contact sits 1 mm inside its left top edge, with a cloud
    # normal that is nearly vertical (the baseline it gave points up-right, as rim normals do).
    scene = heightmap((-0.015, 0.015, -0.04, 0.04, 0.04))
    g = grasp_at([-0.014, 0.0, 0.04], baseline=(0.5, 0.0, 0.8), width=0.022)
    (r,) = refine_grasps([g], scene, 0.0, GRIPPER)
    expect_depth = min(0.04 / 2, 0.04 - FINGER_TIP_CLEARANCE, MAX_DEPTH)
    assert r.center[2] == pytest.approx(0.04 - expect_depth, abs=1e-9)
    np.testing.assert_allclose(r.baseline, [1.0, 0.0, 0.0], atol=1e-6)  # horizontal, across the box
    np.testing.assert_allclose(r.approach, [0.0, 0.0, -1.0])
    assert r.center[0] == pytest.approx(0.0, abs=0.0025)  # between the two rims, not at the contact + w/2
    # The learned 22 mm opening is too narrow for the measured 30 mm: the measured width wins.
    assert r.width == pytest.approx(0.030, abs=0.003)
    assert r.score == g.score and r.tile_index == g.tile_index


def test_the_rim_direction_is_found_whatever_way_the_cloud_normal_points():
    scene = heightmap((-0.015, 0.015, -0.04, 0.04, 0.04))
    # The same rim point with a baseline along y (wrong: along the edge): the refinement closes across x.
    (r,) = refine_grasps([grasp_at([-0.014, 0.0, 0.04], baseline=(0.0, 1.0, 0.1))], scene, 0.0, GRIPPER)
    assert abs(r.baseline[0]) == pytest.approx(1.0, abs=1e-3)


def test_a_wider_learned_opening_is_kept():
    scene = heightmap((-0.01, 0.01, -0.04, 0.04, 0.04))
    (r,) = refine_grasps([grasp_at([-0.009, 0.0, 0.04], width=0.044)], scene, 0.0, GRIPPER)
    assert r.width == pytest.approx(0.044)
    assert r.center[0] == pytest.approx(0.0, abs=0.0025)


def test_points_that_are_not_on_a_rim_are_dropped():
    scene = heightmap((-0.05, 0.05, -0.05, 0.05, 0.04))
    # In the middle of a 100 mm top face: nothing falls away within reach.
    assert refine_grasps([grasp_at([0.0, 0.0, 0.04])], scene, 0.0, GRIPPER) == ()


def test_objects_wider_than_the_stroke_and_low_objects_are_dropped():
    wide = heightmap((-0.06, 0.06, -0.02, 0.02, 0.04))  # 120 mm along x, the closing direction the rim gives
    assert refine_grasps([grasp_at([-0.0595, 0.0, 0.04])], wide, 0.0, GRIPPER) == ()
    # A 12 mm tall slab: the drop leaves a finger tip no room below the contact.
    low = heightmap((-0.015, 0.015, -0.04, 0.04, 0.012))
    assert refine_grasps([grasp_at([-0.014, 0.0, 0.012])], low, 0.0, GRIPPER) == ()


def test_the_far_rim_is_where_the_surface_falls_and_a_finger_needs_room_there():
    # Two 40 mm tall boxes 30 mm apart: the closing line falls into the gap, so the far rim is the first
    # box's edge and the grasp holds only that box.
    scene = heightmap((-0.02, 0.0, -0.04, 0.04, 0.04), (0.03, 0.05, -0.04, 0.04, 0.04))
    (r,) = refine_grasps([grasp_at([-0.019, 0.0, 0.04])], scene, 0.0, GRIPPER)
    assert r.width == pytest.approx(0.022)  # the learned opening (the box is 20 mm)
    assert r.center[0] == pytest.approx(-0.01, abs=0.0025)
    # With a 4 mm gap no finger fits between the boxes: no grasp.
    tight = heightmap((-0.02, 0.0, -0.04, 0.04, 0.04), (0.004, 0.024, -0.04, 0.04, 0.04))
    assert refine_grasps([grasp_at([-0.019, 0.0, 0.04])], tight, 0.0, GRIPPER) == ()


def test_refinement_keeps_order_and_handles_empty_input():
    scene = heightmap((-0.015, 0.015, -0.04, 0.04, 0.04), (0.06, 0.09, -0.04, 0.04, 0.05))
    gs = [grasp_at([0.061, 0.0, 0.05], score=0.7), grasp_at([-0.014, 0.0, 0.04], score=0.6)]
    out = refine_grasps(gs, scene, 0.0, GRIPPER)
    assert [g.score for g in out] == [0.7, 0.6]
    assert refine_grasps([], scene, 0.0, GRIPPER) == ()
    assert refine_grasps(gs, np.zeros((0, 3)), 0.0, GRIPPER) == ()
