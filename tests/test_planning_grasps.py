"""Grasp reconstruction: eqs. (1)-(4)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.errors import InputError
from planning.grasps import approach_from_baseline, baseline_angle_deg, reconstruct

Z = np.array([0.0, 0.0, 1.0])


def _baseline(polar_deg: float, azimuth_deg: float) -> np.ndarray:
    t, p = math.radians(polar_deg), math.radians(azimuth_deg)
    return np.array([math.sin(t) * math.cos(p), math.sin(t) * math.sin(p), math.cos(t)])


@settings(max_examples=300, deadline=None)
@given(polar=st.floats(60.0, 120.0), azimuth=st.floats(-180.0, 180.0), scale=st.floats(0.1, 10.0))
def test_approach_meets_the_papers_three_conditions_and_points_down(polar, azimuth, scale):
    b = _baseline(polar, azimuth)
    a = approach_from_baseline(scale * b)  # b need not be unit
    assert np.linalg.norm(a) == pytest.approx(1.0, abs=1e-12)  # ||a|| = 1
    assert abs(a @ b) < 1e-12  # a ⊥ b
    # a in the vertical plane that contains b (eq. 3): a, b, z coplanar
    assert abs(np.linalg.det(np.column_stack([a, b, Z]))) < 1e-12
    assert a[2] < 0  # down
    # and it is the most downward of all unit vectors perpendicular to b
    assert a[2] == pytest.approx(-math.sqrt(1.0 - b[2] ** 2), abs=1e-12)


def test_approach_hand_computed():
    # horizontal baseline: straight down
    np.testing.assert_allclose(approach_from_baseline([0.0, 1.0, 0.0]), [0, 0, -1], atol=1e-15)
    # baseline 30 deg above horizontal in the x-z plane: a = (sin 30, 0, -cos 30)
    b = np.array([math.cos(math.radians(30)), 0.0, math.sin(math.radians(30))])
    np.testing.assert_allclose(approach_from_baseline(b), [0.5, 0.0, -math.sqrt(3) / 2], atol=1e-12)
    # 30 deg below horizontal, along -y: a = -z - 0.5 b = (0, 0.433, -0.75) / 0.866 = (0, sin 30, -cos 30)
    b = np.array([0.0, -math.cos(math.radians(30)), -math.sin(math.radians(30))])
    np.testing.assert_allclose(approach_from_baseline(b), [0.0, 0.5, -math.sqrt(3) / 2], atol=1e-12)


@pytest.mark.parametrize("b", [[0, 0, 1], [0, 0, -1], [1e-4, 0, 1], [0, 0, 0], [np.nan, 0, 0], [1, 0]])
def test_vertical_or_bad_baseline_is_rejected(b):
    with pytest.raises(InputError):
        approach_from_baseline(np.asarray(b, dtype=float))


def test_just_off_vertical_is_accepted():
    a = approach_from_baseline([0.01, 0.0, 1.0])
    assert a[2] < 0 and abs(a @ np.array([0.01, 0, 1]) / np.linalg.norm([0.01, 0, 1])) < 1e-12


@pytest.mark.parametrize("b, deg", [([1, 0, 0], 90), ([0, 0, 1], 0), ([0, 0, -2], 180), ([1, 0, 1], 45),
                                    ([0, 1, -1], 135)])
def test_baseline_angle(b, deg):
    assert baseline_angle_deg(np.asarray(b, dtype=float)) == pytest.approx(deg, abs=1e-9)


def test_reconstruct_eq1_centre_and_gripper_base():
    p = np.array([0.10, 0.20, 0.30])
    (g,) = reconstruct(p[None], np.array([[2.0, 0.0, 0.0]]), np.array([0.04]), np.array([0.9]), tile_index=7)
    np.testing.assert_allclose(g.baseline, [1, 0, 0])  # normalised
    np.testing.assert_allclose(g.approach, [0, 0, -1])
    np.testing.assert_allclose(g.contact, p)
    assert g.width == 0.04 and g.score == pytest.approx(0.9) and g.tile_index == 7
    # eq. (1), our sign: centre = p + (w/2) b; base = centre - d a
    np.testing.assert_allclose(g.center, [0.12, 0.20, 0.30], atol=1e-15)
    np.testing.assert_allclose(g.base_position(0.125), [0.12, 0.20, 0.425], atol=1e-15)
    np.testing.assert_allclose(g.T_base_grasp[:3, 3], [0.12, 0.20, 0.30], atol=1e-15)


def test_reconstruct_eq1_tilted():
    b = np.array([math.cos(math.radians(30)), 0.0, math.sin(math.radians(30))])
    (g,) = reconstruct(np.zeros((1, 3)), b[None], [0.06], [1.0])
    # centre = 0.03 * b; base = centre - 0.1 * (0.5, 0, -0.866)
    np.testing.assert_allclose(g.center, [0.03 * 0.8660254037844386, 0, 0.015], atol=1e-12)
    np.testing.assert_allclose(g.base_position(0.1),
                               [0.025980762113533 - 0.05, 0.0, 0.015 + 0.0866025403784439], atol=1e-12)
    # the base is above the centre: the gripper comes from above
    assert g.base_position(0.1)[2] > g.center[2]


def test_reconstruct_eq2_rotation_columns():
    (g,) = reconstruct(np.zeros((1, 3)), [[1.0, 0.0, 0.0]], [0.05], [1.0])
    # R = [b, a x b, a] with b = x, a = -z: a x b = -y
    np.testing.assert_allclose(g.rotation, [[1, 0, 0], [0, -1, 0], [0, 0, -1]], atol=1e-15)
    np.testing.assert_allclose(g.T_base_grasp[:3, :3], g.rotation)


@settings(max_examples=100, deadline=None)
@given(polar=st.floats(60.0, 120.0), azimuth=st.floats(-180.0, 180.0))
def test_reconstruct_rotation_is_proper(polar, azimuth):
    b = _baseline(polar, azimuth)
    (g,) = reconstruct(np.ones((1, 3)), b[None], [0.03], [1.0])
    R = g.rotation
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(R[:, 0], b, atol=1e-12)
    np.testing.assert_allclose(R[:, 2], approach_from_baseline(b), atol=1e-12)


def test_reconstruct_skips_bad_rows_and_keeps_order():
    P = np.arange(15, dtype=float).reshape(5, 3)
    B = np.array([[1, 0, 0], [0, 0, 1], [0, 1, 0], [np.nan, 1, 0], [0, 0, 0]], dtype=float)
    W = np.array([0.02, 0.02, 0.03, 0.02, 0.02])
    S = np.array([0.1, 0.2, 0.3, 0.4, 0.5])
    out = reconstruct(P, B, W, S, tile_index=[4, 5, 6, 7, 8])
    assert [g.tile_index for g in out] == [4, 6]
    np.testing.assert_allclose(out[1].contact, P[2])
    # negative width and non-finite score are skipped too
    out = reconstruct(P[:3], B[[0, 2, 2]], [-0.01, 0.02, 0.02], [1.0, np.inf, 1.0])
    assert len(out) == 1 and out[0].contact[0] == 6.0


def test_reconstruct_empty_and_shape_errors():
    assert reconstruct(np.zeros((0, 3)), np.zeros((0, 3)), [], []) == ()
    with pytest.raises(InputError):
        reconstruct(np.zeros((2, 3)), np.zeros((3, 3)), [0, 0], [0, 0])
    with pytest.raises(InputError):
        reconstruct(np.zeros((2, 3)), np.ones((2, 3)), [0.0], [0.0, 0.0])


def test_flattest_baseline_stays_in_the_cone_and_its_vertical_plane():
    from planning.grasps import flattest_baseline

    mu = 0.5
    alpha = np.degrees(np.arctan(mu))
    n = np.array([[np.cos(np.radians(50)), 0, -np.sin(np.radians(50))],   # 50 deg below horizontal
                  [0, np.cos(np.radians(10)), np.sin(np.radians(10))],     # 10 deg: within the cone of horizontal
                  [0, 0, -1.0]])                                            # vertical: no horizontal direction
    b = flattest_baseline(n, mu)
    np.testing.assert_allclose(np.linalg.norm(b, axis=1), 1.0)
    elev = np.degrees(np.arcsin(b[:, 2]))
    assert elev[0] == pytest.approx(-(50 - alpha))
    assert elev[1] == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(b[2], [0, 0, -1.0])
    for k in range(3):  # never farther from the normal than the cone allows, same vertical plane
        assert np.degrees(np.arccos(np.clip(b[k] @ n[k], -1, 1))) <= alpha + 1e-9
        assert abs(np.cross(n[k], b[k]) @ np.array([0, 0, 1.0])) < 1e-9


def test_tilting_about_the_baseline_keeps_the_contacts_and_leans_the_approach():
    from planning.grasps import tilted_about_baseline

    (g,) = reconstruct(np.array([[0.7, 0.0, 0.02]]), np.array([[1.0, 0.0, 0.0]]), np.array([0.03]), np.array([0.9]),
                       tile_index=4)
    plus, minus = tilted_about_baseline([g], 20.0)
    for t in (plus, minus):
        assert np.allclose(t.contact, g.contact) and t.width == g.width and np.allclose(t.baseline, g.baseline)
        assert np.allclose(t.center, g.center) and t.score == g.score and t.tile_index == 4
        assert abs(t.approach @ t.baseline) < 1e-9 and abs(np.linalg.norm(t.approach) - 1) < 1e-12
        assert math.degrees(math.acos(np.clip(t.approach @ g.approach, -1, 1))) == pytest.approx(20.0)
    # Baseline along x: the approach leans along y, one way and the other, still pointing down.
    assert plus.approach[1] * minus.approach[1] < 0 and abs(plus.approach[0]) < 1e-12
    assert plus.approach[2] == pytest.approx(-math.cos(math.radians(20.0)))
    assert tilted_about_baseline([], 10.0) == ()


def test_a_tilted_grasp_is_raised_by_what_its_tilt_lowered_the_finger_tips():
    from cell.config import GripperConfig
    from planning.collision import FINGER_TIP, lowest_finger_point
    from planning.grasps import tilted_about_baseline, tilted_keeping_tips

    gripper = GripperConfig()
    (g,) = reconstruct(np.array([[0.7, 0.0, 0.02]]), np.array([[1.0, 0.0, 0.0]]), np.array([0.03]), np.array([0.9]))
    # Upright, the tips stand FINGER_TIP below the pads; tilted by t, a finger's outer corner drops by
    # (finger_width / 2) sin t less FINGER_TIP (1 - cos t).
    assert lowest_finger_point([g], gripper)[0] == pytest.approx(0.02 - FINGER_TIP)
    for deg in (10.0, 20.0):
        t = math.radians(deg)
        drop = gripper.finger_width / 2 * math.sin(t) - FINGER_TIP * (1 - math.cos(t))
        tilted, raised = tilted_about_baseline([g], deg), tilted_keeping_tips([g], deg, gripper)
        assert len(raised) == 2
        for a, r in zip(tilted, raised):
            assert lowest_finger_point([a], gripper)[0] == pytest.approx(0.02 - FINGER_TIP - drop)
            assert r.contact - a.contact == pytest.approx([0.0, 0.0, drop])  # straight up, both contacts
            assert np.allclose(r.approach, a.approach) and r.width == a.width and np.allclose(r.baseline, a.baseline)
            assert lowest_finger_point([r], gripper)[0] == pytest.approx(0.02 - FINGER_TIP)
    # Fingers so narrow that the tilt lifts their corners: nothing is raised (never lowered either).
    thin = GripperConfig(finger_width=0.0021)
    for a, r in zip(tilted_about_baseline([g], 30.0), tilted_keeping_tips([g], 30.0, thin)):
        assert np.allclose(r.contact, a.contact)
    assert tilted_keeping_tips([], 10.0, gripper) == ()
