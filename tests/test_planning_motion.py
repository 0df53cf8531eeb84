"""Pick waypoints, their IK and the straight segments between them."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cell.config import CellConfig
from cell.errors import InputError, UnreachableError
from cell.types import BinGeometry
from planning import kinematics, motion
from planning.grasps import reconstruct
from planning.kinematics import T_flange_tcp, fk, fk_all
from planning.motion import PickPlan, linear_path, plan_pick

CFG = CellConfig()
BIN = BinGeometry(center=(0.7, 0.0, 0.0), size_x=0.6, size_y=0.4, wall_height=0.15, x_limit=0.3, y_limit=0.2)
HOME = np.array([0.0, -1.9, 1.9, -1.571, -1.571, 0.0])
D = CFG.gripper.d


def _grasp(p, b=(1.0, 0.0, 0.0), w=0.04):
    (g,) = reconstruct(np.asarray([p], dtype=float), np.asarray([b], dtype=float), [w], [1.0])
    return g


def _tcp(q):
    return fk(q) @ T_flange_tcp(D)


@pytest.mark.parametrize("seed", [HOME, np.asarray(CFG.motion.home_joints)])
def test_pick_in_the_bin_is_reachable_and_fk_matches(seed):
    g = _grasp([0.68, 0.02, 0.03])
    plan = plan_pick(g, seed, CFG.motion, CFG.gripper, BIN)
    assert isinstance(plan, PickPlan) and plan.grasp is g
    T_expected = g.T_base_grasp @ np.diag([-1.0, -1.0, 1.0, 1.0]) if plan.flipped else g.T_base_grasp
    np.testing.assert_allclose(plan.T_base_grasp, T_expected, atol=1e-12)
    np.testing.assert_allclose(_tcp(plan.q_grasp), plan.T_base_grasp, atol=1e-6)
    np.testing.assert_allclose(_tcp(plan.q_pregrasp), plan.T_base_pregrasp, atol=1e-6)
    np.testing.assert_allclose(_tcp(plan.q_lift), plan.T_base_lift, atol=1e-6)
    # the grasp pose is the same physical grasp either way: TCP at the centre, tool z = a, x = +-b
    np.testing.assert_allclose(_tcp(plan.q_grasp)[:3, 3], g.center, atol=1e-6)
    np.testing.assert_allclose(_tcp(plan.q_grasp)[:3, 2], g.approach, atol=1e-6)
    assert abs(_tcp(plan.q_grasp)[:3, 0] @ g.baseline) == pytest.approx(1.0, abs=1e-6)
    # pregrasp 0.10 m back along -a (a = -z: 0.10 m above); lift to the top plane + 0.20 m, same rotation
    # Backed off along -a by 0.10 m, or farther so that the pre-grasp is 3 cm above the rim (here: vertical a).
    back = max(0.10, (BIN.top_z + 0.03 - g.center[2]) / -g.approach[2])
    assert back == pytest.approx(0.15)
    np.testing.assert_allclose(plan.T_base_pregrasp[:3, 3], g.center - back * g.approach, atol=1e-12)
    np.testing.assert_allclose(plan.T_base_lift[:3, 3], [g.center[0], g.center[1], 0.15 + 0.20], atol=1e-12)
    np.testing.assert_allclose(plan.T_base_lift[:3, :3], plan.T_base_grasp[:3, :3], atol=1e-12)
    np.testing.assert_allclose(plan.T_base_pregrasp[:3, :3], plan.T_base_grasp[:3, :3], atol=1e-12)
    # limits, and the elbow and wrist stay above the bin floor
    for q in (plan.q_pregrasp, plan.q_grasp, plan.q_lift):
        assert np.all(q >= np.asarray(CFG.motion.joint_lower)) and np.all(q <= np.asarray(CFG.motion.joint_upper))
        assert all(fk_all(q)[i][2, 3] >= BIN.floor_z for i in (2, 3, 4))
    # the arrays are read-only
    with pytest.raises(ValueError):
        plan.q_grasp[0] = 1.0
    with pytest.raises(ValueError):
        plan.T_base_lift[0, 3] = 1.0


def test_straight_segments_are_continuous():
    g = _grasp([0.75, -0.05, 0.05], b=(0.0, 1.0, 0.3))  # tilted approach
    plan = plan_pick(g, HOME, CFG.motion, CFG.gripper, BIN)
    # walk the approach again at 1 cm: neighbouring IK solutions from the pregrasp stay close to q_grasp's branch
    T_tf = np.linalg.inv(T_flange_tcp(D))
    q = plan.q_pregrasp
    for T in linear_path(plan.T_base_pregrasp, plan.T_base_grasp, 0.01)[1:]:
        qn = kinematics.ik(T @ T_tf, q, CFG.motion.joint_lower, CFG.motion.joint_upper)
        assert np.max(np.abs(qn - q)) < 0.5
        q = qn
    np.testing.assert_allclose(q, plan.q_grasp, atol=1e-6)


def test_finger_order_is_chosen_by_the_wrist_closer_to_the_seed():
    g = _grasp([0.68, 0.02, 0.03])
    p1 = plan_pick(g, HOME, CFG.motion, CFG.gripper, BIN)
    seed2 = HOME.copy()
    seed2[5] += math.pi  # a seed whose wrist 3 is half a turn away
    p2 = plan_pick(g, seed2, CFG.motion, CFG.gripper, BIN)
    assert p1.flipped != p2.flipped
    for p, s in ((p1, HOME), (p2, seed2)):
        assert abs(p.q_pregrasp[5] - s[5]) < math.pi / 2  # the nearer of the two orderings (they differ by pi)
        np.testing.assert_allclose(p.q_pregrasp[:5], p1.q_pregrasp[:5], atol=1e-6)  # same arm


def test_out_of_reach_raises_naming_the_waypoint():
    with pytest.raises(UnreachableError, match="^pregrasp waypoint"):
        plan_pick(_grasp([1.6, 0.0, 0.03]), HOME, CFG.motion, CFG.gripper, BIN)


def test_unreachable_lift_is_named():
    # grasp at the edge of reach; lifting 0.7 m above the rim (z = 0.85 m) takes it out of reach, while the
    # pre-grasp (3 cm above the rim) is still reachable
    g = _grasp([1.18, 0.0, 0.03])
    plan_pick(g, HOME, CFG.motion, CFG.gripper, BIN)  # fine with the normal lift
    high = CFG.motion.model_copy(update={"lift_height": 0.7})
    with pytest.raises(UnreachableError, match="^lift waypoint"):
        plan_pick(g, HOME, high, CFG.gripper, BIN)


def test_unreachable_grasp_with_reachable_pregrasp_is_named():
    # approach straight down, so the wrist sits d + d6 = 0.217 m above the TCP: 0.247 m at the grasp and
    # 0.347 m at the pregrasp; with links required above 0.30 m only the grasp waypoint fails
    g = _grasp([0.68, 0.02, 0.03])
    with pytest.raises(UnreachableError, match="^grasp waypoint"):
        plan_pick(g, HOME, CFG.motion, CFG.gripper, BIN, min_link_z=0.30)
    plan_pick(g, HOME, CFG.motion, CFG.gripper, BIN, min_link_z=0.20)


def test_joint_jump_on_a_segment_is_reported(monkeypatch):
    real_ik = kinematics.ik

    def jumpy_ik(T, seed, lower, upper, **kw):
        q = real_ik(T, seed, lower, upper, **kw)
        tcp_z = (T @ T_flange_tcp(D))[2, 3]
        if q is not None and abs(tcp_z - 0.105) < 0.003:  # an interior point of the approach segment
            q = q.copy()
            q[3] += 1.0
        return q

    monkeypatch.setattr(kinematics, "ik", jumpy_ik)
    with pytest.raises(UnreachableError, match=r"approach \(pregrasp -> grasp\) segment.*joint 4 jumps"):
        plan_pick(_grasp([0.68, 0.02, 0.03]), HOME, CFG.motion, CFG.gripper, BIN)


def test_segment_points_are_checked_every_2cm(monkeypatch):
    seen = []
    real_ik = kinematics.ik

    def spy(T, seed, lower, upper, **kw):
        seen.append((T @ T_flange_tcp(D))[:3, 3].copy())
        return real_ik(T, seed, lower, upper, **kw)

    monkeypatch.setattr(kinematics, "ik", spy)
    g = _grasp([0.68, 0.02, 0.03])
    plan_pick(g, HOME, CFG.motion, CFG.gripper, BIN)
    pts = np.array(seen)
    np.testing.assert_allclose(pts[:, :2], np.broadcast_to(g.center[:2], (len(pts), 2)), atol=1e-12)
    # approach 0.18 -> 0.03 (pre-grasp 3 cm above the 0.15 m rim) and lift 0.03 -> 0.35, no gap over 2 cm
    zs = np.unique(np.round(pts[:, 2], 9))
    assert zs[0] == pytest.approx(0.03) and zs[-1] == pytest.approx(0.35)
    assert np.diff(zs).max() <= 0.02 + 1e-9
    assert len(zs) >= int(np.ceil(0.15 / 0.02)) + int(np.ceil(0.32 / 0.02))


def test_bad_seed_raises_input_error():
    with pytest.raises(InputError):
        plan_pick(_grasp([0.68, 0.02, 0.03]), np.zeros(5), CFG.motion, CFG.gripper, BIN)


def test_linear_path_ends_spacing_and_slerp():
    T0 = np.eye(4)
    T1 = np.eye(4)
    T1[:3, :3] = Rotation.from_rotvec([0.0, 0.0, 1.0]).as_matrix()
    T1[:3, 3] = [0.1, 0.0, 0.0]
    path = linear_path(T0, T1, 0.02)
    assert len(path) == 6
    np.testing.assert_array_equal(path[0], T0)
    np.testing.assert_array_equal(path[-1], T1)
    steps = np.linalg.norm(np.diff([T[:3, 3] for T in path], axis=0), axis=1)
    np.testing.assert_allclose(steps, 0.02, atol=1e-12)
    for i, T in enumerate(path):  # rotation about z by i/5 rad: geodesic, uniform
        np.testing.assert_allclose(Rotation.from_matrix(T[:3, :3]).as_rotvec(), [0, 0, i / 5], atol=1e-12)
    assert len(linear_path(T0, T1, 0.03)) == 5  # ceil(0.1 / 0.03) = 4 steps
    assert len(linear_path(T0, T0, 0.02)) == 2  # zero length: just both ends
    assert len(linear_path(T0, T1, 0.02, angle_step=0.1)) == 11  # rotation needs 10 steps of 0.1 rad
    with pytest.raises(InputError):
        linear_path(T0, T1, 0.0)


def test_min_link_z_rules_out_reaching_under_the_table(monkeypatch):
    # with the rule off, the closest solution to a q1 = 0 seed for a target on the +x side reaches under the
    # base plane; the default rule (bin floor, z = 0) keeps every link above it
    g = _grasp([0.68, 0.02, 0.03])
    with monkeypatch.context() as m:
        # That branch also passes through the bin's walls, which rule it out by themselves: here they do not.
        m.setattr(motion, "links_clear_of", lambda *a: True)
        free = plan_pick(g, HOME, CFG.motion, CFG.gripper, BIN, min_link_z=-10.0)
    assert min(fk_all(free.q_grasp)[i][2, 3] for i in (2, 3, 4)) < 0.0
    assert not motion.links_clear_of(BIN.wall_boxes(), fk_all(free.q_grasp), kinematics.NOMINAL_UR10.model.link_radii_m,
                                     CFG.motion.arm_bin_clearance)
    safe = plan_pick(g, HOME, CFG.motion, CFG.gripper, BIN)
    assert min(fk_all(safe.q_grasp)[i][2, 3] for i in (2, 3, 4)) >= 0.0


def test_grasp_above_the_top_plane_still_lifts():
    g = _grasp([0.68, 0.02, 0.25])  # centre above h = 0.15
    plan = plan_pick(g, HOME, CFG.motion, CFG.gripper, BIN)
    assert plan.T_base_lift[2, 3] == pytest.approx(0.25 + CFG.motion.lift_height)


def test_motion_module_constants():
    assert motion.PATH_STEP == 0.02 and motion.MAX_JOINT_STEP == 0.5


def test_pregrasp_of_a_grasp_above_the_rim_backs_off_the_configured_distance():
    g = _grasp([0.68, 0.02, BIN.top_z + 0.05])
    plan = plan_pick(g, np.asarray(CFG.motion.home_joints), CFG.motion, CFG.gripper, BIN)
    np.testing.assert_allclose(plan.T_base_pregrasp[:3, 3], g.center - 0.10 * g.approach, atol=1e-12)


def test_a_wrist_that_would_reach_over_a_wall_rules_the_grasp_out(monkeypatch):
    # 80 mm from the +x wall, tilted 25 deg: leaning out over the wall, the wrist meets it; leaning into the
    # bin, it is clear
    seed = np.asarray(CFG.motion.home_joints)
    t = math.radians(25.0)
    over = _grasp([0.90, 0.0, 0.04], b=(math.cos(t), 0.0, -math.sin(t)))
    into = _grasp([0.90, 0.0, 0.04], b=(math.cos(t), 0.0, math.sin(t)))
    assert over.approach[0] < 0 < into.approach[0]   # the tool's axis rises toward the wall for ``over``
    plan_pick(into, seed, CFG.motion, CFG.gripper, BIN)
    with pytest.raises(UnreachableError, match="clear of the bin's walls"):
        plan_pick(over, seed, CFG.motion, CFG.gripper, BIN)
    with monkeypatch.context() as m:   # without the check the arm gets there ... through the wall
        m.setattr(motion, "links_clear_of", lambda *a: True)
        plan = plan_pick(over, seed, CFG.motion, CFG.gripper, BIN)
    radii = kinematics.NOMINAL_UR10.model.link_radii_m
    assert not motion.links_clear_of(BIN.wall_boxes(), fk_all(plan.q_grasp), radii, 0.0)


def test_link_points_follow_the_links_and_stop_short_of_the_gripper():
    q = np.asarray(CFG.motion.home_joints)
    frames = fk_all(q)
    radii = kinematics.NOMINAL_UR10.model.link_radii_m
    p, r = motion.link_points(frames, radii)
    # every frame origin up to wrist 3's is a point of the links; no ball reaches below the flange
    for F in frames[:6]:
        assert np.min(np.linalg.norm(p - F[:3, 3], axis=1)) < 1e-9
    down = frames[6][:3, 2]   # the tool's axis, out of the flange into the gripper
    near = np.linalg.norm(p - frames[6][:3, 3], axis=1) < 0.12   # wrist 3 and the end of wrist 2
    assert near.sum() > 12 and np.max((p[near] - frames[6][:3, 3]) @ down + r[near]) <= 1e-9
    # a box around wrist 2 is hit; the same box 0.5 m away is not
    box = np.array([frames[5][:3, 3] - 0.01, frames[5][:3, 3] + 0.01])[None]
    assert not motion.links_clear_of(box, frames, radii, 0.0)
    assert motion.links_clear_of(box + np.array([0.0, 0.0, 0.5]), frames, radii, 0.0)
