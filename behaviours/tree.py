"""The behaviour tree of one pick cycle.

```
Cell (sequence, no memory: the guard is ticked every tick)
├── Robot healthy                      guard: a robot fault fails the cycle and stops the running motion
└── Pick cycle (sequence, memory)
    ├── Reset cycle
    ├── Safe point: Go home            operator pause holds here (behaviours/gates.py)
    ├── Go home                        out of the camera's view
    ├── Capture
    ├── Find PGAs                      step 1, top-k tiles
    ├── Detect contacts                step 2, grasp candidates
    ├── Filter approach region         eqs. (6)-(8)
    ├── Select highest
    ├── Check clearance                the open gripper's swept volume is free (planning/collision.py)
    ├── Try candidates (retry: 1 + cycle.retries_per_capture)
    │   └── Attempt or back off (selector, memory)
    │       ├── Attempt (sequence, memory)
    │       │   ├── Next candidate     IK-reachable pre-grasp, grasp, lift
    │       │   ├── Open gripper
    │       │   ├── Safe point: Pre-grasp
    │       │   ├── Pre-grasp          joint move
    │       │   ├── Approach           straight line along a
    │       │   ├── Close gripper
    │       │   ├── Lift               straight up above the bin
    │       │   └── Verify held (after lift)
    │       └── Back off (sequence, memory)
    │           ├── Attempt started?
    │           ├── Remember failed grasp  later captures skip candidates near the last failed ones
    │           ├── Open gripper, Retreat up
    │           └── Attempt failed
    ├── Safe point: To place bin
    ├── To place bin                   joint move
    ├── Verify held (before release)   dropped during transport?
    ├── Release
    ├── Verify released                fingers at the full opening? (else a part is caught)
    └── Delivered
```
The run loop ticks it until the root leaves RUNNING (one cycle), turns the blackboard into a typed
:class:`cell.types.PickOutcome`, and ticks it again for the next cycle.
"""

from __future__ import annotations

import time

import numpy as np
import py_trees
from py_trees.common import Status

from behaviours.act import (AttemptStarted, Delivered, GripperAction, MoveJoints, MoveLinear, NextCandidate,
                            RememberFailedGrasp, RobotHealthy, VerifyHeld, VerifyReleased)
from behaviours.common import StageClock, client
from behaviours.gates import SafePoint
from behaviours.perceive import (CheckClearance, Capture, DetectContacts, FilterApproachRegion, FindPGAs,
                                 SelectHighest)
from cell.config import CellConfig
from cell.interfaces import Backend
from cell.types import OutcomeKind
from planning.planner import StagedPlanner

#: Clear grasps kept for the attempts (more than the retries: near-duplicates of a failed one are skipped).
CLEAR_KEEP = 12
CYCLE_KEYS = ("frame", "pgas", "contacts", "filtered", "ranked", "candidate_index", "pick_plan", "attempts",
              "failure", "delivered", "timing")


class ResetCycle(py_trees.behaviour.Behaviour):
    """Clear the previous cycle's blackboard entries and start its clocks."""

    def __init__(self, backend: Backend, name: str = "Reset cycle"):
        super().__init__(name)
        self.backend = backend
        self.bb = client(self, writes=CYCLE_KEYS)

    def update(self) -> Status:
        for k in CYCLE_KEYS:
            setattr(self.bb, k, None)
        self.bb.attempts = ()
        self.bb.candidate_index = 0
        self.bb.delivered = False
        sim0 = self.backend.oracle.sim_time_s() if self.backend.oracle is not None else 0.0
        self.bb.timing = StageClock(start=time.perf_counter(), sim_start=sim0)
        return Status.SUCCESS


def init_blackboard() -> None:
    """Create the cycle's keys before the first tick (a guard failing on tick 1 still finds them)."""
    bb = py_trees.blackboard.Client(name="init", namespace="/cell")
    for k in CYCLE_KEYS:
        bb.register_key(k, access=py_trees.common.Access.WRITE)
        setattr(bb, k, None)
    bb.attempts = ()
    bb.candidate_index = 0
    bb.delivered = False
    bb.timing = StageClock()
    bb.register_key("failed_grasps", access=py_trees.common.Access.WRITE)
    bb.failed_grasps = ()


def build_tree(backend: Backend, planner: StagedPlanner, cfg: CellConfig) -> py_trees.behaviour.Behaviour:
    arm, gripper, oracle = backend.arm, backend.gripper, backend.oracle
    bin_geom = cfg.bin.geometry()
    m = cfg.motion
    home = np.asarray(m.home_joints)
    place = np.asarray(m.place_joints)

    attempt = py_trees.composites.Sequence("Attempt", memory=True, children=[
        NextCandidate(arm, cfg, bin_geom, oracle),
        # Open only as wide as the swept-gripper check found room for (planning.collision.widen_openings).
        GripperAction("Open gripper", gripper, close=False, reads=("pick_plan",),
                      width=lambda bb: cfg.gripper.approach_opening(bb.pick_plan.grasp)),
        SafePoint("Pre-grasp"),
        MoveJoints("Pre-grasp", arm, lambda bb: bb.pick_plan.q_pregrasp, m.joint_speed, m.joint_accel,
                   reads=("pick_plan",), failure_kind=OutcomeKind.COLLISION),
        MoveLinear("Approach", arm, lambda bb: bb.pick_plan.T_base_grasp, m.approach_speed, m.linear_accel,
                   reads=("pick_plan",), failure_kind=OutcomeKind.COLLISION),
        GripperAction("Close gripper", gripper, close=True, oracle=oracle),
        MoveLinear("Lift", arm, lambda bb: bb.pick_plan.T_base_lift, m.linear_speed, m.linear_accel,
                   reads=("pick_plan",), failure_kind=OutcomeKind.COLLISION),
        VerifyHeld(gripper, oracle, "after lift", OutcomeKind.MISSED),
    ])
    back_off = py_trees.composites.Sequence("Back off", memory=True, children=[
        AttemptStarted(),
        RememberFailedGrasp(cfg.cycle.failed_grasp_memory),
        GripperAction("Open to back off", gripper, close=False),
        MoveLinear("Retreat", arm, lambda bb: bb.pick_plan.T_base_lift, m.linear_speed, m.linear_accel,
                   reads=("pick_plan",)),
        py_trees.behaviours.Failure("Attempt failed"),
    ])
    tries = py_trees.decorators.Retry(
        "Try candidates",
        py_trees.composites.Selector("Attempt or back off", memory=True, children=[attempt, back_off]),
        num_failures=1 + cfg.cycle.retries_per_capture)

    cycle = py_trees.composites.Sequence("Pick cycle", memory=True, children=[
        ResetCycle(backend),
        SafePoint("Go home"),
        MoveJoints("Go home", arm, lambda bb: home, m.joint_speed, m.joint_accel),
        Capture(backend.camera, cfg.camera.timeout_s),
        FindPGAs(planner, bin_geom),
        DetectContacts(planner, bin_geom, cfg.cycle),
        FilterApproachRegion(bin_geom),
        SelectHighest(),
        CheckClearance(bin_geom, cfg.gripper, keep=CLEAR_KEEP, cycle=cfg.cycle),
        tries,
        SafePoint("To place bin"),
        MoveJoints("To place bin", arm, lambda bb: place, m.joint_speed, m.joint_accel),
        VerifyHeld(gripper, None, "before release", OutcomeKind.DROPPED),
        GripperAction("Release", gripper, close=False),
        VerifyReleased(gripper, cfg.gripper.release_tolerance),
        Delivered(),
    ])
    return py_trees.composites.Sequence("Cell", memory=False, children=[RobotHealthy(arm), cycle])
