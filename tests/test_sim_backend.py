"""The pybullet twin: kinematics match the DH model, the camera is metric, scenes are seeded, and a scripted
grasp through the device interfaces picks an object."""

from __future__ import annotations

import numpy as np
import pytest

from cell.config import CellConfig
from cell.errors import CellError
from cell.types import Grasp, MotionStatus
from perception.cloud import depth_to_points
from planning import kinematics
from planning.grasps import approach_from_baseline
from planning.motion import plan_pick
from sim_backend.backend import make_sim_backend, trapezoid

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def backend():
    cfg = CellConfig().with_overrides(sim={"objects": 1, "seed": 3}, camera={"depth_noise": False})
    be = make_sim_backend(cfg)
    yield be
    be.world.close()


def run(dev, limit=2000):
    for _ in range(limit):
        p = dev.poll()
        if p.status is not MotionStatus.RUNNING:
            return p
    raise AssertionError("motion did not finish")


def test_trapezoid_profile_reaches_the_goal_within_limits():
    T, s = trapezoid(1.0, v=0.5, a=1.0)
    assert T == pytest.approx(1.0 / 0.5 + 0.5 / 1.0)
    ts = np.linspace(0, T, 2001)
    x = np.array([s(t) for t in ts])
    assert x[0] == 0 and x[-1] == pytest.approx(1.0)
    v = np.diff(x) / np.diff(ts)
    assert v.max() <= 0.5 * 1.001 and np.all(v >= -1e-9)
    Ttri, _ = trapezoid(0.1, v=1.0, a=1.0)  # too short to reach v: triangular
    assert Ttri == pytest.approx(2 * np.sqrt(0.1))


def test_urdf_forward_kinematics_equals_the_dh_model(backend):
    w = backend.world
    home = np.array(w.cfg.motion.home_joints)
    for q in (np.zeros(6), np.array([0.4, -1.2, 1.4, -2.0, -1.3, 0.8]), np.array([-2.5, -0.5, 2.2, 1.0, 2.0, -3.0])):
        w.set_joints(q)
        np.testing.assert_allclose(w.tool_pose(), kinematics.fk(q), atol=1e-6)
    w.set_joints(home)


def test_camera_depth_is_metric_and_posed(backend):
    frame = backend.camera.capture()
    w = backend.world
    assert frame.depth.shape == (480, 640) and frame.color.shape == (480, 640, 3)
    pts, _ = depth_to_points(frame.depth, frame.intrinsics, frame.T_base_camera)
    b = w.cfg.bin
    floor = pts[(np.abs(pts[:, 0] - b.center[0]) < 0.25) & (np.abs(pts[:, 1] - b.center[1]) < 0.15)]
    # Most of the bin region is floor: its height must come back as the floor's (no noise here).
    assert np.median(floor[:, 2]) == pytest.approx(b.center[2], abs=1e-3)
    # The single object's top is seen where the physics says it is.
    obj = w.objects[0]
    lo, hi = w.pb.getAABB(obj.body, physicsClientId=w.client)
    near = pts[(np.abs(pts[:, 0] - (lo[0] + hi[0]) / 2) < 0.01) & (np.abs(pts[:, 1] - (lo[1] + hi[1]) / 2) < 0.01)]
    assert near[:, 2].max() == pytest.approx(hi[2], abs=0.01)


def test_scenes_are_reproducible_by_seed():
    cfg = CellConfig().with_overrides(sim={"objects": 4, "seed": 11})
    a, b = make_sim_backend(cfg), make_sim_backend(cfg)
    try:
        pa = np.array([a.world.body_position(o.body) for o in a.world.objects])
        pb = np.array([b.world.body_position(o.body) for o in b.world.objects])
        assert len(pa) >= 3
        np.testing.assert_allclose(pa, pb, atol=1e-9)
        c = make_sim_backend(cfg.with_overrides(sim={"seed": 12}))
        pc = np.array([c.world.body_position(o.body) for o in c.world.objects])
        assert pc.shape != pa.shape or not np.allclose(pa, pc)
        c.world.close()
    finally:
        a.world.close()
        b.world.close()


def test_the_same_seed_drops_the_same_scene_at_any_physics_rate():
    """The drop settles at sim.drop_physics_hz, so two physics rates are compared on the same scenes; dropped at
    the cell's own rate (drop_physics_hz = 0) the scene is another one."""
    def poses(**sim):
        be = make_sim_backend(CellConfig().with_overrides(sim={"objects": 5, "seed": 3, **sim}))
        try:
            w = be.world
            assert w.dt == pytest.approx(1.0 / be.world.cfg.sim.physics_hz)   # the cell runs at its own rate
            return np.array([w.body_position(o.body) for o in w.objects])
        finally:
            be.world.close()

    at_480 = poses(physics_hz=480)
    assert len(at_480) >= 4
    np.testing.assert_array_equal(poses(physics_hz=960), at_480)
    own_rate = poses(physics_hz=960, drop_physics_hz=0)
    assert own_rate.shape != at_480.shape or np.abs(own_rate - at_480).max() > 1e-3


def test_spawned_objects_fit_the_gripper():
    from sim_backend.objects import fits_gripper, unit_extents

    cfg = CellConfig().with_overrides(sim={"objects": 8, "seed": 5})
    be = make_sim_backend(cfg)
    try:
        w = be.world
        assert be.oracle.objects_in_bin() == len(w.objects) >= 6
        gmax = cfg.gripper.max_width
        for o in w.objects:
            assert o.urdf_index != 168
            e = unit_extents(w.data_path, o.urdf_index) * o.scale
            assert e[0] >= 0.02 and e[1] <= 0.8 * gmax and e[2] <= 0.16
            lo, hi = w.pb.getAABB(o.body, physicsClientId=w.client)
            # Settled, an object stands at least about its thinnest extent tall (a finger pad fits beside it).
            assert hi[2] - lo[2] >= 0.8 * e[0]
        assert not fits_gripper(w.data_path, 168, 0.6, gmax)  # broken mesh
        big = next(i for i in range(1000) if unit_extents(w.data_path, i) is not None
                   and unit_extents(w.data_path, i)[1] * 1.0 > 0.8 * gmax)
        assert not fits_gripper(w.data_path, big, 1.0, gmax)
    finally:
        be.world.close()


def test_joint_target_outside_limits_is_refused(backend):
    backend.arm.move_joints(np.array([0, 0, 4.0, 0, 0, 0]), 1.0, 1.0)
    p = backend.arm.poll()
    assert p.status is MotionStatus.FAILED and "joint limits" in p.message
    backend.arm.move_linear(np.full((4, 4), np.nan), 0.1, 0.1)
    assert backend.arm.poll().status is MotionStatus.FAILED


def _aabb_grasp(backend):
    """A top-down grasp across the first object's narrow side from its AABB, its pick plan, and the AABB."""
    w, cfg, m = backend.world, backend.world.cfg, backend.world.cfg.motion
    lo, hi = (np.asarray(v) for v in w.pb.getAABB(w.objects[0].body, physicsClientId=w.client))
    ext = hi - lo
    b = np.array([1.0, 0, 0]) if ext[0] < ext[1] else np.array([0, 1.0, 0])
    width = float(ext @ b)
    g = Grasp(contact=(lo + hi) / 2 - b * width / 2, width=width, approach=approach_from_baseline(b), baseline=b)
    return g, plan_pick(g, np.array(m.home_joints), m, cfg.gripper, cfg.bin.geometry()), lo, hi


def _pick_up(be, plan):
    """Open, go to the pre-grasp and down to the grasp, close (telling the oracle), lift: each motion succeeds."""
    m = be.world.cfg.motion
    be.gripper.open()
    run(be.gripper)
    for move in (lambda: be.arm.move_joints(plan.q_pregrasp, m.joint_speed, m.joint_accel),
                 lambda: be.arm.move_linear(plan.T_base_grasp, m.approach_speed, m.linear_accel)):
        move()
        assert run(be.arm).status is MotionStatus.SUCCEEDED
    be.oracle.mark_closing()
    be.gripper.close()
    run(be.gripper)
    be.oracle.closed()
    be.arm.move_linear(plan.T_base_lift, m.linear_speed, m.linear_accel)
    assert run(be.arm).status is MotionStatus.SUCCEEDED


def test_scripted_top_down_grasp_picks_and_places_the_object(backend):
    """Interfaces end to end without the planner: a grasp across the object's narrow side from its AABB."""
    w, cfg, m = backend.world, backend.world.cfg, backend.world.cfg.motion
    obj = w.objects[0]
    g, plan, lo, hi = _aabb_grasp(backend)
    ext, b, width, centre = hi - lo, g.baseline, g.width, (lo + hi) / 2
    top = np.array([centre[0], centre[1], hi[2]])
    # The same grasp 8 mm off along its closing line: the oracle measures the offset from the object's middle.
    shifted = Grasp(contact=g.contact + 0.008 * b, width=width, approach=g.approach, baseline=b)
    backend.oracle.begin_attempt(top, grasp=shifted)
    off_shifted = backend.oracle.diagnostics().centre_offset_m
    # As the tree does before the first motion; the camera sees the object's top at its centre.
    backend.oracle.begin_attempt(top, grasp=g)
    backend.gripper.open()
    assert run(backend.gripper).status is MotionStatus.SUCCEEDED
    backend.arm.move_joints(plan.q_pregrasp, m.joint_speed, m.joint_accel)
    assert run(backend.arm).status is MotionStatus.SUCCEEDED
    d = backend.oracle.diagnostics()
    # Measured against the true scene: the target, its true extent along the closing line (inside its box), and
    # its top above the pads (the grasp centre is at the box's half height, the top no higher than the box's).
    assert d.target == obj.name and d.target_mass_kg > 0 and 0 < d.target_friction <= 1
    assert 0.01 < d.extent_m <= width + 1e-3
    assert abs(off_shifted - d.centre_offset_m) == pytest.approx(0.008, abs=0.0015)
    assert 0.005 < d.top_above_pads_m <= ext[2] / 2 + 1e-3
    backend.arm.move_linear(plan.T_base_grasp, m.approach_speed, m.linear_accel)
    assert run(backend.arm).status is MotionStatus.SUCCEEDED
    np.testing.assert_allclose(backend.arm.state().T_base_tcp[:3, 3], plan.T_base_grasp[:3, 3], atol=0.005)
    backend.oracle.mark_closing()
    # Opened fully, and nothing pushed the fingers apart on the way down.
    assert backend.oracle.diagnostics().opening_before_close_m == pytest.approx(cfg.gripper.max_width, abs=0.002)
    backend.gripper.close()
    run(backend.gripper)
    backend.oracle.closed()
    d = backend.oracle.diagnostics()
    assert d.held_at_close and d.close_force_n > 1.0 and 0 < d.width_at_close_m <= width + 1e-3
    # Across the object's middle: its surface normals at the pads lie near the closing line (a wrong sign would
    # read ~180 deg), and the line passes near the centre of mass.
    assert 0.0 <= d.contact_angle_deg < 30.0 and 0.0 <= d.lever_arm_m < 0.01
    backend.arm.move_linear(plan.T_base_lift, m.linear_speed, m.linear_accel)
    assert run(backend.arm).status is MotionStatus.SUCCEEDED
    st = backend.gripper.state()
    truth = backend.oracle.attempt_truth()
    assert st.object_detected and truth.held_object == obj.body
    assert backend.oracle.diagnostics().held_after_lift
    assert w.body_position(obj.body)[2] > cfg.bin.center[2] + cfg.bin.wall_height  # lifted out
    backend.arm.move_joints(np.array(m.place_joints), m.joint_speed, m.joint_accel)
    run(backend.arm)
    # Over the place bin but still between the pads: not placed (nor would a part caught on a finger be).
    assert w.in_bin(obj.body, cfg.place_bin, column=True) and backend.oracle.objects_placed() == 0
    backend.gripper.open()
    run(backend.gripper)
    assert backend.oracle.objects_placed() == 1   # falling into it, as the cycle counts right after the release
    w.step(120)
    assert backend.oracle.objects_placed() == 1
    assert backend.oracle.objects_in_bin() == 0


def test_gui_without_display_is_a_clear_error():
    """``--gui`` on a headless machine must not hang or crash with a traceback."""
    import os

    if os.environ.get("DISPLAY"):
        pytest.skip("a display exists here; the headless failure path cannot be exercised")
    cfg = CellConfig().with_overrides(sim={"objects": 0, "gui": True})
    with pytest.raises(CellError):
        make_sim_backend(cfg)


def test_the_twin_takes_the_configured_arm_and_its_calibration():
    cal = {"delta_theta": [0.003, -0.002, 0.004, 0.0, 0.002, 0.0], "delta_d": [0.001, 0.05, -0.05, 0.0, 0.0, 0.0],
           "delta_alpha": [0.001, 0.0, 0.0, 0.0, 0.002, 0.0]}
    cfg = CellConfig().with_overrides(sim={"objects": 0}, robot={"model": "ur10e", "calibration": cal})
    be = make_sim_backend(cfg)
    try:
        w, kin = be.world, be.arm.kinematics
        assert kin.model.name == "UR10e" and kin.calibrated and be.arm.name == "sim UR10e"
        for q in (np.array([0.4, -1.2, 1.4, -2.0, -1.3, 0.8]), np.array([-2.5, -0.5, 2.2, 1.0, 2.0, -3.0])):
            w.set_joints(q)
            np.testing.assert_allclose(w.tool_pose(), kin.fk(q), atol=1e-6)      # the URDF is that arm
            assert np.linalg.norm(w.tool_pose()[:3, 3] - kinematics.fk(q)[:3, 3]) > 0.02   # not the UR10
        w.set_joints(np.array(cfg.motion.home_joints))
        chk = be.arm.kinematics_check()
        assert chk.level == "ok" and chk.deviation_m < 1e-5 and chk.model == "UR10e"
    finally:
        be.world.close()


@pytest.mark.sim
@pytest.mark.parametrize("speed", [1.0, 0.5])
def test_the_sim_fingers_move_at_the_configured_speed(speed):
    """Closing on nothing, the pads' opening shrinks at ``gripper.speed`` times the twin's 220 mm/s."""
    from sim_backend.backend import FINGER_SPEED

    cfg = CellConfig().with_overrides(sim={"objects": 1, "seed": 3}, camera={"depth_noise": False},
                                      gripper={"speed": speed})
    be = make_sim_backend(cfg)
    try:
        g, w = be.gripper, be.world
        g.open()
        run(g)
        g.close()
        t0, widths = w.sim_time, []
        while g.poll().status is MotionStatus.RUNNING:
            widths.append((w.sim_time - t0, g.state().width))
        # The middle of the stroke, away from the start and the stop.
        mid = [(t, x) for t, x in widths if 0.02 < x < 0.09]
        (t_a, x_a), (t_b, x_b) = mid[0], mid[-1]
        rate = (x_a - x_b) / (t_b - t_a)
        assert rate == pytest.approx(2 * FINGER_SPEED * speed, rel=0.1)
        assert 2 * FINGER_SPEED == pytest.approx(0.22)
        assert g.state().width < 0.002
    finally:
        be.world.close()


@pytest.mark.sim
def test_an_open_is_done_at_its_opening_not_where_the_fingers_first_stand_still():
    """Fingers that have squeezed a part can stand still for a while after the open command before the solver lets
    them go; an open that reported done then left the part squeezed when the tree moved on. Here the first polls
    read the fingers as still: the open goes on until they reach its opening. A close still ends where they stall."""
    cfg = CellConfig().with_overrides(sim={"objects": 1, "seed": 3}, camera={"depth_noise": False})
    be = make_sim_backend(cfg)
    try:
        g, w = be.gripper, be.world
        g.close()
        run(g)
        assert g.state().width < 0.002
        real = g._finger_states
        polls = []

        def still_at_first():
            polls.append(w.finger_width())
            st = real()
            return [(s[0], 0.0, *s[2:]) for s in st] if len(polls) <= 3 else st

        g._finger_states = still_at_first
        g.open(0.06)
        run(g)
        assert len(polls) > 3 and w.finger_width() == pytest.approx(0.06, abs=0.002)
        g._finger_states = real
        # A close that stalls on nothing but the fingers themselves ends there, as before.
        g.close()
        assert run(g).status is MotionStatus.SUCCEEDED and g.state().width < 0.002
    finally:
        be.world.close()


@pytest.mark.sim
@pytest.mark.parametrize("speed, force", [(1.0, 20.0), (0.4, 30.0)])
def test_a_held_object_is_pressed_with_the_configured_force_at_any_closing_speed(speed, force):
    """Once the fingers stall on an object each presses with ``gripper.force`` (a force-controlled hold), through
    the lift, whatever the closing speed."""
    cfg = CellConfig().with_overrides(sim={"objects": 1, "seed": 3}, camera={"depth_noise": False},
                                      gripper={"speed": speed, "force": force})
    be = make_sim_backend(cfg)
    try:
        w = be.world
        g, plan, _, _ = _aabb_grasp(be)
        _pick_up(be, plan)
        body = w.objects[0].body
        pads = [sum(c[9] for c in w.pb.getContactPoints(bodyA=w.robot, bodyB=body, linkIndexA=j,
                                                         physicsClientId=w.client)) for j in w.finger_joints]
        assert be.gripper.state().object_detected
        assert pads == [pytest.approx(force, rel=0.15)] * 2
    finally:
        be.world.close()


@pytest.mark.sim
@pytest.mark.parametrize("coupled", [True, False])
def test_a_held_object_does_not_slide_along_the_closing_line(coupled):
    """The fingers move as one (``sim.coupled_fingers``, a parallel gripper's linkage): a held object pushed
    along the closing line, as a transport's acceleration pushes it, stays between the pads' middle. With each
    finger force-controlled on its own (the control), the object and both fingers slide together."""
    cfg = CellConfig().with_overrides(sim={"objects": 1, "seed": 3, "coupled_fingers": coupled},
                                      camera={"depth_noise": False})
    be = make_sim_backend(cfg)
    try:
        w, pb = be.world, be.world.pb
        g, plan, _, _ = _aabb_grasp(be)
        _pick_up(be, plan)
        body = w.objects[0].body

        def along_closing_line() -> float:  # the object's centre from the tool's, along the closing line
            pads = [np.asarray(pb.getLinkState(w.robot, j, physicsClientId=w.client)[4]) for j in w.finger_joints]
            u = (pads[1] - pads[0]) / np.linalg.norm(pads[1] - pads[0])
            tool = np.asarray(pb.getLinkState(w.robot, w.tool_link, physicsClientId=w.client)[4])
            return float((w.body_position(body) - tool) @ u)

        before = along_closing_line()
        # 0.3 s of a push along the line as large as the object's weight (a 1 g acceleration of the transport).
        mass = pb.getDynamicsInfo(body, -1, physicsClientId=w.client)[0]
        u = np.asarray(g.baseline, dtype=float)
        for _ in range(int(0.3 / w.dt)):
            pb.applyExternalForce(body, -1, (9.81 * mass * u).tolist(), w.body_position(body).tolist(),
                                  pb.WORLD_FRAME, physicsClientId=w.client)
            w.step(1)
        shift = abs(along_closing_line() - before)
        assert be.gripper.state().object_detected
        if coupled:
            assert shift < 0.002
        else:
            assert shift > 0.005
    finally:
        be.world.close()


@pytest.mark.sim
def test_the_target_is_the_object_the_grasp_closes_across():
    """The oracle's target is the object on the grasp's closing line, whatever the camera's ray to the contact
    point meets (a side contact's ray often passes to the floor): touching it is no collision. Here the point
    given is on the bin's floor, far from the object."""
    cfg = CellConfig().with_overrides(sim={"objects": 1, "seed": 3}, camera={"depth_noise": False})
    be = make_sim_backend(cfg)
    try:
        w = be.world
        obj = w.objects[0]
        g, plan, lo, hi = _aabb_grasp(be)
        floor = np.array([cfg.bin.center[0] - 0.15, cfg.bin.center[1] - 0.1, cfg.bin.center[2]])
        be.oracle.begin_attempt(floor, grasp=g)
        assert be.oracle.diagnostics().target == obj.name
        _pick_up(be, plan)
        truth = be.oracle.attempt_truth()
        assert truth.held_object == obj.body and not truth.collision
        # Without a grasp, a target point on the floor makes nothing the target until the pads close on an
        # object: then that object is, and its touches before the close are no collision.
        be.oracle.begin_attempt(floor)
        w.step(int(0.2 / w.dt))      # the held object rests in the closed pads
        be.oracle.closed()
        truth = be.oracle.attempt_truth()
        assert truth.held_object == obj.body and not truth.collision
    finally:
        be.world.close()


def test_the_oracle_says_where_each_object_left_in_the_bin_lies():
    """An object set 5 mm from a wall is against it, one in the middle is not; set on top of the other, it is on
    another object (what --diagnose tabulates for the objects a round leaves)."""
    cfg = CellConfig().with_overrides(sim={"objects": 2, "seed": 3}, camera={"depth_noise": False})
    be = make_sim_backend(cfg)
    try:
        w = be.world
        pb, c = w.pb, w.client
        a, b = w.objects[:2]
        cx, cy, cz = cfg.bin.center
        hx = cfg.bin.size_x / 2

        def place(o, x, y, z_bottom, x_is_max=False):
            pos, q = pb.getBasePositionAndOrientation(o.body, physicsClientId=c)
            lo, hi = (np.asarray(v) for v in pb.getAABB(o.body, physicsClientId=c))
            # Move the bounds' centre (or, with x_is_max, their +x face) to x, their centre to y, their bottom to
            # z_bottom.
            dx = x - (hi[0] if x_is_max else (lo[0] + hi[0]) / 2)
            shift = np.array([dx, y - (lo[1] + hi[1]) / 2, z_bottom - lo[2]])
            pb.resetBasePositionAndOrientation(o.body, np.asarray(pos) + shift, q, physicsClientId=c)
            pb.resetBaseVelocity(o.body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
            pb.performCollisionDetection(physicsClientId=c)   # the bounds and the closest points at the new pose
            return hi - lo

        place(a, cx, cy, cz + 0.001)
        ext = place(b, cx + hx - 0.005, cy, cz + 0.001, x_is_max=True)   # its bounds 5 mm from the +x wall
        left = {o.name: o for o in be.oracle.objects_left()}
        # The shape itself lies at least as far from the wall as its (loose) bounds, and the gap is a distance:
        # moved that much less 2 mm toward the wall, the shape is 2 mm from it.
        gap = left[b.name].wall_gap_m
        assert gap >= 0.005 - 0.001 and left[a.name].wall_gap_m > 0.1
        pos, q = pb.getBasePositionAndOrientation(b.body, physicsClientId=c)
        pb.resetBasePositionAndOrientation(b.body, np.asarray(pos) + [gap - 0.002, 0, 0], q, physicsClientId=c)
        pb.performCollisionDetection(physicsClientId=c)
        left = {o.name: o for o in be.oracle.objects_left()}
        assert left[b.name].wall_gap_m == pytest.approx(0.002, abs=0.0015)
        # ... where the bounds (pybullet's, loose for a turned hull) reach into the wall: the gap is the shape's.
        assert pb.getAABB(b.body, physicsClientId=c)[1][0] > cx + hx + 0.005
        assert not left[a.name].on_object and not left[b.name].on_object
        assert left[b.name].height_m == pytest.approx(ext[2], abs=0.01)
        top = pb.getAABB(a.body, physicsClientId=c)[1][2]
        place(b, cx, cy, top + 0.002)
        w.step(int(0.15 / w.dt))   # fallen onto the other (before it may roll off)
        left = {o.name: o for o in be.oracle.objects_left()}
        assert left[b.name].on_object and left[a.name].on_object
        assert left[b.name].height_m > left[a.name].height_m
    finally:
        be.world.close()


@pytest.mark.sim
def test_a_near_miss_inside_the_contact_margin_is_no_collision_and_a_push_is():
    """pybullet reports a contact point wherever a shape comes within its contact margin of the fingers, gap or
    not: the oracle counts as touched only what the physics pushed on, and names the rest a near miss."""
    cfg = CellConfig().with_overrides(sim={"objects": 1, "seed": 3}, camera={"depth_noise": False})
    be = make_sim_backend(cfg)
    try:
        w = be.world
        pb, c, obj = w.pb, w.client, w.objects[0]
        finger = next(j for j, n in w.link_names.items() if n == "finger_left")
        pb.changeDynamics(obj.body, -1, mass=0, physicsClientId=c)   # held in place beside the finger
        orn = pb.getBasePositionAndOrientation(obj.body, physicsClientId=c)[1]

        def place(gap):
            for _ in range(5):   # along the closest points' normal until the object is ``gap`` from the finger
                p = min(pb.getClosestPoints(obj.body, w.robot, 5.0, linkIndexB=finger, physicsClientId=c),
                        key=lambda q: q[8])
                pos = np.asarray(pb.getBasePositionAndOrientation(obj.body, physicsClientId=c)[0])
                pb.resetBasePositionAndOrientation(obj.body, (pos + np.asarray(p[7]) * (gap - p[8])).tolist(), orn,
                                                   physicsClientId=c)
            be.oracle.begin_attempt()
            w.step(10)
            return be.oracle.diagnostics(), be.oracle.attempt_truth()

        d, truth = place(0.0005)
        # The margin reported it (a contact point 0.5 mm off), and nothing pushed: a near miss.
        assert pb.getContactPoints(bodyA=w.robot, bodyB=obj.body, physicsClientId=c)
        assert d.near_before_close == f"{obj.name}:finger_left" and d.touched_before_close == ""
        assert not truth.collision
        d, truth = place(-0.0005)
        assert d.touched_before_close == f"{obj.name}:finger_left" and d.near_before_close == ""
        assert truth.collision and truth.collision_with == (f"{obj.name}:finger_left",)
        d, truth = place(0.003)   # outside the margin: nothing at all
        assert d.touched_before_close == "" and d.near_before_close == "" and not truth.collision
    finally:
        be.world.close()
