"""The pick-cycle tree, ticked one tick at a time on scripted devices (no physics)."""

from __future__ import annotations

import numpy as np
import py_trees
import pytest
from py_trees.common import Status

from behaviours.tree import build_tree, init_blackboard
from cell.config import CellConfig
from cell.types import OutcomeKind, SafetyStatus
from tests.fakes import ScriptedPlanner, reachable_grasp, scripted_backend


@pytest.fixture()
def cfg():
    return CellConfig()


def make(cfg, planner=None, **gripper_kw):
    py_trees.blackboard.Blackboard.clear()
    init_blackboard()
    backend = scripted_backend(**gripper_kw)
    planner = planner or ScriptedPlanner()
    root = build_tree(backend, planner, cfg)
    tree = py_trees.trees.BehaviourTree(root)
    bb = py_trees.blackboard.Client(name="test", namespace="/cell")
    for k in ("failure", "attempts", "delivered", "ranked", "pick_plan"):
        bb.register_key(k, access=py_trees.common.Access.READ)
    return tree, root, backend, bb


def same(tried, planned) -> bool:
    """The grasp the tree tried is the planned one (with the approach opening the tree gave it)."""
    return (np.array_equal(tried.contact, planned.contact) and np.array_equal(tried.baseline, planned.baseline)
            and np.array_equal(tried.approach, planned.approach) and tried.width == planned.width)


def statuses(root) -> dict[str, Status]:
    return {b.name: b.status for b in root.iterate()}


def run_to_end(tree, root, limit=500, on_tick=None) -> int:
    for n in range(1, limit + 1):
        tree.tick()
        if on_tick:
            on_tick(n, statuses(root))
        if root.status != Status.RUNNING:
            return n
    raise AssertionError("tree did not finish")


def test_first_ticks_follow_the_cycle_order(cfg):
    tree, root, backend, bb = make(cfg)
    tree.tick()
    s = statuses(root)
    assert s["Robot healthy"] == Status.SUCCESS
    assert s["Reset cycle"] == Status.SUCCESS
    assert s["Go home"] == Status.RUNNING
    assert s["Capture"] == Status.INVALID  # not reached while the arm is still moving
    assert backend.camera.captures == 0
    tree.tick()
    assert statuses(root)["Go home"] == Status.RUNNING
    tree.tick()  # the scripted move takes 3 polls
    s = statuses(root)
    for name in ("Go home", "Capture", "Find PGAs", "Detect contacts", "Filter approach region",
                 "Select highest", "Next candidate"):
        assert s[name] == Status.SUCCESS, name
    assert s["Open gripper"] == Status.RUNNING
    assert s["Pre-grasp"] == Status.INVALID
    assert backend.camera.captures == 1
    assert root.status == Status.RUNNING


def test_successful_cycle_commands_the_pick_motions_in_order(cfg):
    tree, root, backend, bb = make(cfg)
    run_to_end(tree, root)
    assert root.status == Status.SUCCESS
    assert bb.delivered is True
    assert [k for k, _ in backend.arm.moves] == ["joints", "joints", "linear", "linear", "joints"]
    plan = bb.pick_plan
    np.testing.assert_allclose(backend.arm.moves[1][1], plan.q_pregrasp)
    np.testing.assert_allclose(backend.arm.moves[2][1], plan.T_base_grasp)
    np.testing.assert_allclose(backend.arm.moves[3][1], plan.T_base_lift)
    np.testing.assert_allclose(backend.arm.moves[4][1], cfg.motion.place_joints)
    assert len(bb.attempts) == 1 and bb.attempts[0].held is True
    # The highest candidate (z = 0.05) goes first.
    assert bb.ranked[0].center[2] == pytest.approx(0.05)


def test_the_approach_opens_as_wide_as_the_swept_check_allows(cfg):
    # The scripted bin holds nothing near the grasp: the pads open approach_clearance_max outside the contacts;
    # no wider than approach_clearance, the opening is the default one.
    narrow = cfg.with_overrides(gripper={"approach_clearance_max": cfg.gripper.approach_clearance})
    wide = cfg.with_overrides(gripper={"approach_clearance_max": 0.02})
    for c, clearance in ((narrow, cfg.gripper.approach_clearance), (wide, 0.02)):
        tree, root, backend, bb = make(c)
        run_to_end(tree, root)
        assert root.status == Status.SUCCESS
        assert backend.gripper.openings[0] == pytest.approx(0.04 + 2 * clearance)
        assert bb.attempts[-1].grasp.opening == (None if c is narrow else pytest.approx(0.08))


def test_the_grasp_with_room_beside_its_pads_is_tried_before_a_higher_one_without(cfg):
    """gripper.room_first: a neighbour close beside the highest grasp's +x pad leaves it no room to open wider
    than approach_clearance; the lower grasp, with room, is tried first. Off: the highest first."""
    from cell.types import PGAStage, PGATile
    from tests.support.geometry import box_surface

    neighbour = box_surface((0.741, -0.02, 0.0), (0.77, 0.02, 0.06))   # 1 mm beyond the default pad's face
    neighbour.setflags(write=False)

    class Crowded(ScriptedPlanner):
        def find_pgas(self, frame, bin):
            tile = PGATile(0, 0, 0, 10, 10, 0.9, 9)
            return PGAStage((tile,), (tile,), neighbour)

    for room_first, first_y in ((True, 0.05), (False, 0.0)):
        c = cfg.with_overrides(gripper={"room_first": room_first})
        tree, root, backend, bb = make(c, planner=Crowded())
        run_to_end(tree, root)
        assert root.status == Status.SUCCESS
        assert bb.attempts[0].grasp.contact[1] == pytest.approx(first_y)
        # Both are clear; the one without room keeps the default opening.
        assert len(bb.ranked) == 2


def test_missed_grasp_backs_off_and_tries_the_next_candidate(cfg):
    tree, root, backend, bb = make(cfg, holds=(2,))
    run_to_end(tree, root)
    assert root.status == Status.SUCCESS
    assert len(bb.attempts) == 2
    assert bb.attempts[0].held is False and bb.attempts[1].held is True
    kinds = [k for k, _ in backend.arm.moves]
    # home, (pregrasp, approach, lift, retreat), (pregrasp, approach, lift), place
    assert kinds == ["joints", "joints", "linear", "linear", "linear", "joints", "linear", "linear", "joints"]
    assert backend.gripper.closes == 2


def test_all_candidates_missed_ends_the_cycle_as_missed(cfg):
    tree, root, backend, bb = make(cfg, holds=())
    run_to_end(tree, root)
    assert root.status == Status.FAILURE
    assert bb.failure.kind is OutcomeKind.MISSED
    assert len(bb.attempts) == 2  # only two candidates exist although three tries are allowed
    assert bb.delivered is False
    assert backend.arm.moves[-1][0] == "linear"  # ended by backing off, not by going to the place bin


def test_retry_count_bounds_the_attempts(cfg):
    cfg1 = cfg.with_overrides(cycle={"retries_per_capture": 0})
    tree, root, backend, bb = make(cfg1, holds=())
    run_to_end(tree, root)
    assert root.status == Status.FAILURE
    assert len(bb.attempts) == 1


def test_protective_stop_halts_motion_and_fails_the_cycle(cfg):
    tree, root, backend, bb = make(cfg)
    stopped_at = {}

    def on_tick(n, s):
        if s.get("Pre-grasp") == Status.RUNNING and not stopped_at:
            backend.arm.safety = SafetyStatus.PROTECTIVE_STOP
            stopped_at["tick"] = n
            stopped_at["moves"] = len(backend.arm.moves)

    run_to_end(tree, root, on_tick=on_tick)
    assert root.status == Status.FAILURE
    assert bb.failure.kind is OutcomeKind.FAULT
    assert "protective_stop" in bb.failure.reason
    assert backend.arm.stops >= 1  # the running pre-grasp move was stopped
    assert len(backend.arm.moves) == stopped_at["moves"]  # and nothing new was commanded


def test_camera_error_is_a_fault_not_a_crash(cfg):
    tree, root, backend, bb = make(cfg)
    backend.camera.fail_next = True
    run_to_end(tree, root)
    assert root.status == Status.FAILURE
    assert bb.failure.kind is OutcomeKind.FAULT
    assert "frame timeout" in bb.failure.reason
    assert [k for k, _ in backend.arm.moves] == ["joints"]  # only the move home


def test_empty_bin_ends_with_bin_empty(cfg):
    tree, root, backend, bb = make(cfg, planner=ScriptedPlanner(empty=True))
    run_to_end(tree, root)
    assert bb.failure.kind is OutcomeKind.BIN_EMPTY


def test_unreachable_candidates_are_skipped_without_motion(cfg):
    far = [reachable_grasp(x=3.0), reachable_grasp(x=-3.0, y=2.0)]
    tree, root, backend, bb = make(cfg, planner=ScriptedPlanner(candidates=far))
    run_to_end(tree, root)
    assert root.status == Status.FAILURE
    # Filtered out by the approach region (outside the bin), or unreachable: no grasp motion either way.
    assert bb.failure.kind in (OutcomeKind.UNREACHABLE, OutcomeKind.NO_GRASP)
    assert [k for k, _ in backend.arm.moves] == ["joints"]


def test_drop_during_transport_is_detected_before_release(cfg):
    tree, root, backend, bb = make(cfg)

    def on_tick(n, s):
        if s.get("To place bin") == Status.RUNNING:
            backend.gripper.holding = False

    run_to_end(tree, root, on_tick=on_tick)
    assert root.status == Status.FAILURE
    assert bb.failure.kind is OutcomeKind.DROPPED


def _release_with_fingers_at(cfg, width):
    """One cycle whose gripper, once the release has started, reads ``width`` (m)."""
    from cell.types import GripperState

    tree, root, backend, bb = make(cfg)
    gripper, state = backend.gripper, backend.gripper.state
    released = []

    def on_tick(n, s):
        if s.get("Release") == Status.RUNNING:
            released.append(n)

    gripper.state = lambda: GripperState(width=width, object_detected=False, busy=False) if released else state()
    run_to_end(tree, root, on_tick=on_tick)
    assert released
    return root, bb


def test_fingers_stopped_short_of_the_opening_at_the_release_are_not_a_pick(cfg):
    root, bb = _release_with_fingers_at(cfg, 0.022)
    assert root.status == Status.FAILURE and not bb.delivered
    assert bb.failure.kind is OutcomeKind.DROPPED
    assert "fingers stopped at 22 mm of their 85 mm opening" in bb.failure.reason
    assert "caught" in bb.failure.reason and "gripper.release_tolerance" in bb.failure.reason
    # Within the tolerance of the opening, or a gripper without width feedback: delivered.
    for width in (0.085 - cfg.gripper.release_tolerance + 0.001, float("nan")):
        root, bb = _release_with_fingers_at(cfg, width)
        assert root.status == Status.SUCCESS and bb.delivered is True


def _second_cycle_grasp(cfg, candidates):
    """Two cycles, one attempt each, the first grasp misses: which grasp does the second capture try?"""
    tree, root, backend, bb = make(cfg, ScriptedPlanner(candidates), holds=(2,))
    run_to_end(tree, root)
    assert root.status == Status.FAILURE and bb.attempts[0].held is False
    first = bb.attempts[0].grasp
    tree.tick()  # the next cycle: Reset cycle clears the cycle's keys, not the failed-grasp memory
    run_to_end(tree, root)
    return first, bb.attempts[0].grasp, root.status


def test_a_grasp_that_failed_is_not_tried_again_on_the_next_capture(cfg):
    cfg1 = cfg.with_overrides(cycle={"retries_per_capture": 0})
    near = reachable_grasp(x=0.7, y=0.012, z=0.049)  # 12 mm from the highest: a repeat of it
    far = reachable_grasp(x=0.7, y=0.06, z=0.04)
    first, second, status = _second_cycle_grasp(cfg1, (reachable_grasp(z=0.05), near, far))
    assert first.center[2] == pytest.approx(0.05)
    assert same(second, far) and status == Status.SUCCESS
    # Without the memory, every capture forgets the failure and repeats the same grasp.
    off = cfg1.with_overrides(cycle={"failed_grasp_memory": 0})
    first, second, _ = _second_cycle_grasp(off, (reachable_grasp(z=0.05), near, far))
    assert np.allclose(second.center, first.center)


def test_the_same_spot_closed_across_another_line_is_tried_after_a_failure(cfg):
    from cell.types import Grasp

    cfg1 = cfg.with_overrides(cycle={"retries_per_capture": 0})
    first_grasp = reachable_grasp(z=0.05)  # closes along x
    # 5 mm away, lower: closing along y (90 deg) is another grasp; along x rotated 20 deg is a repeat.
    b90, b20 = np.array([0.0, 1.0, 0.0]), np.array([np.cos(np.radians(20)), np.sin(np.radians(20)), 0.0])
    across = Grasp(contact=np.array([0.705, 0.0, 0.048]) - 0.02 * b90, width=0.04, approach=np.array([0, 0, -1.0]),
                   baseline=b90)
    along = Grasp(contact=np.array([0.705, 0.0, 0.049]) - 0.02 * b20, width=0.04, approach=np.array([0, 0, -1.0]),
                  baseline=b20)
    first, second, status = _second_cycle_grasp(cfg1, (first_grasp, along, across))
    assert same(first, first_grasp) and same(second, across) and status == Status.SUCCESS
    # With the angle at 90 deg the spot alone decides, and nothing is left to try.
    spot = cfg1.with_overrides(cycle={"failed_grasp_angle": 90.0})
    tree, root, backend, bb = make(spot, ScriptedPlanner((first_grasp, along, across)), holds=())
    run_to_end(tree, root)
    tree.tick()
    run_to_end(tree, root)
    assert bb.failure.kind is OutcomeKind.NO_GRASP and "closing within 90 deg" in bb.failure.reason


def _beside_and_far():
    """The highest grasp, one 30 mm from it closing across another line (not a repeat of it, but most likely the
    same object) and a lower one 80 mm away."""
    from cell.types import Grasp

    by = np.array([0.0, 1.0, 0.0])
    beside = Grasp(contact=np.array([0.73, 0.0, 0.049]) - 0.02 * by, width=0.04, approach=np.array([0, 0, -1.0]),
                   baseline=by)
    return reachable_grasp(z=0.05), beside, reachable_grasp(x=0.7, y=0.08, z=0.03)


def test_after_a_failure_the_next_capture_tries_another_object_first(cfg):
    top, beside, far = _beside_and_far()
    cfg1 = cfg.with_overrides(cycle={"retries_per_capture": 0, "failed_grasp_defer": 0.04})
    first, second, status = _second_cycle_grasp(cfg1, (top, beside, far))
    assert same(first, top) and same(second, far) and status == Status.SUCCESS
    # Without the deferral, the grasp beside the failed one (the same object) is tried next.
    off = cfg1.with_overrides(cycle={"failed_grasp_defer": 0.0})
    first, second, _ = _second_cycle_grasp(off, (top, beside, far))
    assert same(first, top) and same(second, beside)


def test_a_retry_on_the_same_capture_tries_another_object_first(cfg):
    top, beside, far = _beside_and_far()
    on = cfg.with_overrides(cycle={"failed_grasp_defer": 0.04})
    tree, root, backend, bb = make(on, ScriptedPlanner((top, beside, far)), holds=(2,))
    run_to_end(tree, root)
    assert root.status == Status.SUCCESS and len(bb.attempts) == 2
    assert same(bb.attempts[0].grasp, top) and same(bb.attempts[1].grasp, far)
    # The grasp beside it stays a candidate, the last one.
    assert same(bb.ranked[-1], beside) and len(bb.ranked) == 3
    off = cfg.with_overrides(cycle={"failed_grasp_defer": 0.0})
    tree, root, backend, bb = make(off, ScriptedPlanner((top, beside, far)), holds=(2,))
    run_to_end(tree, root)
    assert same(bb.attempts[1].grasp, beside)


class _TakesRepeats(ScriptedPlanner):
    def __init__(self, candidates):
        super().__init__(candidates)
        self.given = []

    def detect_contacts(self, frame, bin, pgas, repeats=None):
        self.given.append(repeats)
        return super().detect_contacts(frame, bin, pgas)


def test_a_planner_that_takes_repeats_is_given_the_failed_grasp_memory(cfg):
    cfg1 = cfg.with_overrides(cycle={"retries_per_capture": 0, "failed_grasp_radius": 0.02,
                                     "failed_grasp_angle": 40.0})
    planner = _TakesRepeats((reachable_grasp(z=0.05), reachable_grasp(y=0.06, z=0.04)))
    tree, root, backend, bb = make(cfg1, planner, holds=(2,))
    run_to_end(tree, root)
    first = bb.attempts[0].grasp
    tree.tick()
    run_to_end(tree, root)
    assert [len(r.failed) for r in planner.given] == [0, 1]
    memory = planner.given[1]
    assert memory.failed[0] is first and memory.radius == 0.02 and memory.angle_deg == 40.0
    assert not memory.allows(first) and not same(bb.attempts[0].grasp, first)


def test_only_repeats_of_failed_grasps_left_is_a_named_no_grasp(cfg):
    cfg1 = cfg.with_overrides(cycle={"retries_per_capture": 0})
    tree, root, backend, bb = make(cfg1, ScriptedPlanner((reachable_grasp(z=0.05),)), holds=())
    run_to_end(tree, root)
    tree.tick()
    run_to_end(tree, root)
    assert root.status == Status.FAILURE
    assert bb.failure.kind is OutcomeKind.NO_GRASP
    assert "failed on an earlier capture" in bb.failure.reason


class _OwnOrder(ScriptedPlanner):
    def detect_contacts(self, frame, bin, pgas):
        from cell.types import ContactStage

        return ContactStage(self.candidates, keep_order=True)


def test_a_planner_that_ranks_its_own_grasps_keeps_its_order(cfg):
    low, high = reachable_grasp(y=0.05, z=0.03), reachable_grasp(z=0.05)
    tree, root, backend, bb = make(cfg, _OwnOrder((low, high)))
    run_to_end(tree, root)
    assert same(bb.attempts[0].grasp, low)  # not re-ranked highest first
    tree, root, backend, bb = make(cfg, ScriptedPlanner((low, high)))
    run_to_end(tree, root)
    assert same(bb.attempts[0].grasp, high)


def test_a_stop_is_sent_only_to_a_running_motion(cfg):
    # A cycle with a missed attempt and a retry: every motion behaviour finishes and is reset (the retry loop,
    # the next tick of the sequences), and the arm, still after each, gets no stop.
    tree, root, backend, bb = make(cfg, holds=(2,))
    run_to_end(tree, root)
    assert len(bb.attempts) == 2 and backend.arm.stops == 0
    tree.tick()   # the next cycle starts: the finished tree is reset again
    assert backend.arm.stops == 0
    # Interrupted while a motion runs (an operator's abort): that motion is stopped, once.
    root.stop(Status.INVALID)
    assert statuses(root)["Go home"] == Status.INVALID and backend.arm.stops == 1
