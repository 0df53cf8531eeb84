"""Blackboard layout of one pick cycle and the small records behaviours pass along.

Every key lives under the ``/cell`` namespace; each behaviour declares the keys it reads and writes.

| key                 | type                       | written by            |
|---------------------|----------------------------|-----------------------|
| ``frame``           | RGBDFrame                  | Capture               |
| ``pgas``            | PGAStage                   | FindPGAs              |
| ``contacts``        | ContactStage               | DetectContacts        |
| ``filtered``        | tuple[Grasp, ...]          | FilterApproachRegion  |
| ``ranked``          | tuple[Grasp, ...]          | SelectHighest/CheckClearance/NextCandidate |
| ``candidate_index`` | int (next to try)          | SelectHighest/NextCandidate |
| ``pick_plan``       | PickPlan                   | NextCandidate         |
| ``attempts``        | tuple[AttemptRecord, ...]  | NextCandidate/Verify  |
| ``failure``         | Failure or None            | any failing step      |
| ``delivered``       | bool                       | Release               |
| ``timing``          | StageClock                 | ResetCycle            |
| ``failed_grasps``   | tuple[Grasp, ...] (kept across cycles: the last failed grasps) | RememberFailedGrasp |
| ``command``         | OperatorCommand            | the console / run loop|
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import py_trees

from cell.types import Grasp, OutcomeKind

NAMESPACE = "/cell"
READ = py_trees.common.Access.READ
WRITE = py_trees.common.Access.WRITE


@dataclass(frozen=True)
class Failure:
    kind: OutcomeKind
    reason: str


@dataclass(frozen=True, eq=False)
class AttemptRecord:
    grasp: Grasp
    held: bool | None = None
    collision: bool | None = None
    collision_with: tuple[str, ...] = ()
    reason: str = ""


@dataclass
class StageClock:
    """Wall-clock stamps of the current cycle (the one mutable record: behaviours add their stage times)."""

    start: float = field(default_factory=time.perf_counter)
    sim_start: float = 0.0
    capture_s: float = 0.0
    select_s: float = 0.0
    motion_s: float = 0.0


def client(behaviour: py_trees.behaviour.Behaviour, reads: tuple[str, ...] = (), writes: tuple[str, ...] = ()):
    bb = behaviour.attach_blackboard_client(name=behaviour.name, namespace=NAMESPACE)
    for k in reads:
        bb.register_key(k, access=READ)
    for k in writes:
        bb.register_key(k, access=WRITE)
    return bb


def fail(behaviour: py_trees.behaviour.Behaviour, bb, kind: OutcomeKind, reason: str) -> py_trees.common.Status:
    """Record the first failure of the cycle (later ones keep it) and return FAILURE with the reason."""
    behaviour.feedback_message = reason
    if bb.failure is None:
        bb.failure = Failure(kind, reason)
    return py_trees.common.Status.FAILURE


def update_last_attempt(bb, **changes) -> None:
    attempts = bb.attempts
    if attempts:
        bb.attempts = attempts[:-1] + (replace(attempts[-1], **changes),)
