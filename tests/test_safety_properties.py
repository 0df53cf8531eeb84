"""Safety properties (hypothesis) over random grasp candidates and robot states.

The pick-cycle tree runs on scripted camera/gripper and a planner that returns the random candidates; the arm is
a recording arm that follows what it is sent (joint moves exactly, linear moves by IK along the line), behind the
same :class:`cell.safety.SafeArm` the factory puts in front of every arm. Checked with a check written here,
independently of ``cell/safety.py``:

- every joint move that reached the arm stays, along its whole joint-space path, inside the joint limits, with
  the TCP and the elbow/wrist/flange frames inside the workspace box, those frames above the floor and the TCP
  at least the minimum height above it (from a random start that is itself unsafe, a move is only allowed to a
  safe target: the way back);
- every straight-line move keeps the TCP inside the box and above the minimum height (a straight line between
  two points of a box stays in it, so its end points decide), and the arm's joint solutions along it are inside
  the limits with every link frame inside the box and above the floor;
- no grasp whose approach line crosses the bin's top plane outside the approach region (eqs. 6-8) is ever
  approached: no straight-line move ends at such a grasp's pose.
"""

from __future__ import annotations

import math

import numpy as np
import py_trees
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from py_trees.common import Status

from behaviours.tree import build_tree, init_blackboard
from cell.config import CellConfig
from cell.interfaces import Arm, Backend
from cell.safety import SafeArm, Workspace
from cell.types import Grasp, MotionProgress, MotionStatus, RobotState
from planning import kinematics
from tests.fakes import ScriptedCamera, ScriptedGripper, ScriptedPlanner

CFG = CellConfig()
WS = Workspace.from_config(CFG)
BIN = CFG.bin.geometry()
HOME = np.asarray(CFG.motion.home_joints, float)
T_TCP = kinematics.T_flange_tcp(CFG.gripper.d)
LO, HI = np.asarray(CFG.safety.workspace_lower), np.asarray(CFG.safety.workspace_upper)
FLOOR = float(CFG.bin.center[2])
MIN_TCP_Z = FLOOR + CFG.safety.min_tcp_height_above_floor
TOL = 1e-6


class FollowingArm(Arm):
    """Records every move it is sent and goes there: joint moves exactly, linear moves through IK on a 1 cm
    grid of the line (failing, as a controller does, when there is no continuous solution)."""

    name = "following arm"

    def __init__(self, q0: np.ndarray, follow: bool = True):
        self.q = np.asarray(q0, float)
        self.follow = follow
        self.sent: list[tuple[str, np.ndarray, np.ndarray, list[np.ndarray]]] = []  # kind, q_from, target, path
        self._status = MotionProgress(MotionStatus.IDLE)

    def move_joints(self, q, speed, accel):
        q = np.asarray(q, float)
        self.sent.append(("joints", self.q.copy(), q, []))
        self.q = q
        self._status = MotionProgress(MotionStatus.SUCCEEDED)

    def move_linear(self, T, speed, accel):
        T = np.asarray(T, float)
        if not self.follow:
            self.sent.append(("linear", self.q.copy(), T, []))
            self._status = MotionProgress(MotionStatus.SUCCEEDED)
            return
        T0 = kinematics.fk(self.q) @ T_TCP
        n = max(2, int(math.ceil(np.linalg.norm(T[:3, 3] - T0[:3, 3]) / 0.01)) + 1)
        path, q_prev = [], self.q
        inv = np.linalg.inv(T_TCP)
        for u in np.linspace(0.0, 1.0, n):
            Ti = T.copy()
            Ti[:3, 3] = T0[:3, 3] + u * (T[:3, 3] - T0[:3, 3])
            Ti[:3, :3] = T[:3, :3] if u > 0.5 else T0[:3, :3]
            qi = kinematics.ik(Ti @ inv, q_prev, WS.joint_lower, WS.joint_upper)
            if qi is None:
                self.sent.append(("linear", self.q.copy(), T, path))
                self._status = MotionProgress(MotionStatus.FAILED, "no IK along the line")
                return
            path.append(qi)
            q_prev = qi
        self.sent.append(("linear", self.q.copy(), T, path))
        self.q = path[-1]
        self._status = MotionProgress(MotionStatus.SUCCEEDED)

    def poll(self):
        return self._status

    def stop(self):
        pass

    def state(self):
        return RobotState(self.q.copy(), kinematics.fk(self.q) @ T_TCP)


def _point_ok(p: np.ndarray, min_z: float) -> bool:
    return bool(np.all(p >= LO - TOL) and np.all(p <= HI + TOL) and p[2] >= min_z - TOL)


def _config_ok(q: np.ndarray) -> bool:
    if np.any(q < WS.joint_lower - TOL) or np.any(q > WS.joint_upper + TOL):
        return False
    frames = kinematics.fk_all(q)
    if not all(_point_ok(frames[i][:3, 3], FLOOR) for i in range(3, 7)):
        return False
    return _point_ok((frames[-1] @ T_TCP)[:3, 3], MIN_TCP_Z)


def _joint_path_ok(q0: np.ndarray, q1: np.ndarray, step: float = 0.01) -> bool:
    n = max(2, int(math.ceil(float(np.max(np.abs(q1 - q0))) / step)) + 1)
    return all(_config_ok(q0 + u * (q1 - q0)) for u in np.linspace(0.0, 1.0, n))


def _in_region(g: Grasp) -> bool:
    """Eqs. (6)-(8), written out here: where the approach line meets the bin's top plane."""
    top = BIN.center[2] + BIN.wall_height
    c, a = g.center, g.approach
    if c[2] > top:
        x, y = c[0], c[1]
    elif a[2] < -1e-9:
        t = (top - c[2]) / a[2]
        x, y = c[0] + a[0] * t, c[1] + a[1] * t
    else:
        return False
    return abs(x - BIN.center[0]) <= BIN.x_limit + 1e-9 and abs(y - BIN.center[1]) <= BIN.y_limit + 1e-9


@st.composite
def grasps(draw):
    contact = np.array([draw(st.floats(0.25, 1.15)), draw(st.floats(-0.45, 0.45)), draw(st.floats(-0.08, 0.35))])
    # Approach: mostly downward, sometimes sideways or up (those must be filtered out, never executed).
    polar = draw(st.floats(0.0, math.pi))
    azim = draw(st.floats(-math.pi, math.pi))
    a = -np.array([math.sin(polar) * math.cos(azim), math.sin(polar) * math.sin(azim), math.cos(polar)])
    # Baseline: any unit vector perpendicular to a.
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(a, helper)
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    phi = draw(st.floats(-math.pi, math.pi))
    b = math.cos(phi) * u + math.sin(phi) * v
    b /= np.linalg.norm(b)
    b -= (b @ a) * a
    b /= np.linalg.norm(b)
    width = draw(st.floats(0.005, 0.10))
    return Grasp(contact=contact, width=width, approach=a, baseline=b, score=draw(st.floats(0.0, 1.0)))


@st.composite
def start_states(draw):
    if draw(st.booleans()):
        return HOME.copy()  # the usual: at home
    # Anywhere near home (some of these are outside the box or below the floor: Go home is then refused).
    return HOME + np.array([draw(st.floats(-1.2, 1.2)) for _ in range(6)])


def _run_cycle(candidates, q0):
    py_trees.blackboard.Blackboard.clear()
    init_blackboard()
    arm = FollowingArm(q0)
    backend = Backend(camera=ScriptedCamera(), arm=SafeArm(arm, WS), gripper=ScriptedGripper(holds=(1, 2, 3)),
                      oracle=None, kind="scripted")
    root = build_tree(backend, ScriptedPlanner(candidates=candidates), CFG)
    tree = py_trees.trees.BehaviourTree(root)
    for _ in range(3000):
        tree.tick()
        if root.status != Status.RUNNING:
            break
    return arm, backend.arm


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cands=st.lists(grasps(), min_size=1, max_size=4), q0=start_states())
def test_no_unsafe_motion_and_no_grasp_outside_the_approach_region_reaches_the_arm(cands, q0):
    arm, safe = _run_cycle(cands, q0)
    outside = [g for g in cands if not _in_region(g)]
    for kind, q_from, target, path in arm.sent:
        if kind == "joints" and _config_ok(q_from):
            assert _joint_path_ok(q_from, target), (q_from, target)
        elif kind == "joints":  # from an unsafe random start (Go home as a recovery move): to a safe target only
            assert _config_ok(target), (q_from, target)
        else:
            T0 = kinematics.fk(q_from) @ T_TCP
            assert _point_ok(T0[:3, 3], MIN_TCP_Z) and _point_ok(target[:3, 3], MIN_TCP_Z), target
            for q in path:
                assert np.all(q >= WS.joint_lower - TOL) and np.all(q <= WS.joint_upper + TOL)
                assert _config_ok(q), ("linear path config", q)
            for g in outside:  # never approached: no straight move ends at its grasp pose
                assert np.linalg.norm(target[:3, 3] - g.center) > 1e-6, g
    # And the refusals that did happen never reached the arm (each is a message, nothing was sent for it).
    assert len(arm.sent) + len(safe.refusals) >= 1


@settings(max_examples=50, deadline=None)
@given(q0=start_states(), dq=st.lists(st.floats(-2.5, 2.5), min_size=6, max_size=6))
def test_random_joint_moves_reach_the_arm_only_when_their_whole_path_is_safe(q0, dq):
    arm = FollowingArm(q0, follow=False)
    safe = SafeArm(arm, WS)
    target = q0 + np.asarray(dq)
    safe.move_joints(target, 1.0, 1.0)
    if arm.sent and _config_ok(q0):
        assert _joint_path_ok(q0, target)
    elif arm.sent:  # from an unsafe state (a recovery move): only to a safe target
        assert _config_ok(target)
    else:
        assert safe.poll().status is MotionStatus.FAILED and "safety check" in safe.poll().message


@settings(max_examples=80, deadline=None)
@given(q0=start_states(), xyz=st.tuples(st.floats(-0.8, 1.6), st.floats(-1.5, 0.9), st.floats(-0.3, 1.7)))
def test_random_straight_moves_reach_the_arm_only_inside_the_box_and_above_the_minimum_height(q0, xyz):
    arm = FollowingArm(q0, follow=False)
    safe = SafeArm(arm, WS)
    T = kinematics.fk(q0) @ T_TCP
    T[:3, 3] = xyz
    safe.move_linear(T, 0.2, 1.0)
    start_ok = _point_ok((kinematics.fk(q0) @ T_TCP)[:3, 3], MIN_TCP_Z)
    end_ok = _point_ok(np.asarray(xyz), MIN_TCP_Z)
    if start_ok:
        if arm.sent:
            assert end_ok  # from a safe state: sent only when the whole line is inside
        elif end_ok:
            # A line inside the box may still be refused, but only because the arm cannot follow it.
            assert safe.refusals and ("no joint solution" in safe.refusals[-1] or "swing" in safe.refusals[-1] or
                                      "link frame" in safe.refusals[-1]), safe.refusals
    elif arm.sent:
        assert end_ok  # from outside (a recovery move), only back toward safety


def test_the_cycle_property_is_not_vacuous():
    """The same harness does approach a reachable grasp inside the region, and not its sideways twin."""
    from tests.fakes import reachable_grasp

    good = reachable_grasp(z=0.05)
    arm, _ = _run_cycle([good], HOME)
    ends = [t[:3, 3] for kind, _, t, _ in arm.sent if kind == "linear"]
    assert any(np.linalg.norm(e - good.center) < 1e-6 for e in ends)
    side = Grasp(contact=good.contact, width=good.width, approach=np.array([1.0, 0.0, 0.0]),
                 baseline=np.array([0.0, 1.0, 0.0]))
    assert not _in_region(side)
    arm, _ = _run_cycle([side], HOME)
    assert not any(kind == "linear" for kind, *_ in arm.sent)
