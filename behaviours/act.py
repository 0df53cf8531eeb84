"""Motion, gripper and verification steps. Every motion starts in ``initialise``, is polled in ``update`` (never
blocking a tick) and is stopped in ``terminate`` when the behaviour is interrupted."""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Callable

import numpy as np
import py_trees
from py_trees.common import Status

from behaviours.common import AttemptRecord, client, fail, update_last_attempt
from cell.config import CellConfig
from cell.errors import CellError
from cell.interfaces import Arm, Gripper, SimOracle
from cell.types import BinGeometry, Grasp, MotionStatus, OutcomeKind
from planning import selection
from planning.collision import widen_openings
from planning.motion import plan_pick


class RobotHealthy(py_trees.behaviour.Behaviour):
    """Guard ticked before every step: FAILURE (which stops any running motion) as soon as the robot reports
    a protective stop, an emergency stop, a fault or a lost connection."""

    def __init__(self, arm: Arm, name: str = "Robot healthy"):
        super().__init__(name)
        self.arm = arm
        self.bb = client(self, reads=("failure",), writes=("failure",))

    def update(self) -> Status:
        try:
            st = self.arm.state()
        except CellError as err:
            return fail(self, self.bb, OutcomeKind.FAULT, f"arm state unreadable: {err}")
        if st.faulted:
            reason = f"robot {st.mode.value}/{st.safety.value}: {st.message or 'stopped'}"
            self.bb.failure = None  # a fault outranks whatever the cycle was doing
            return fail(self, self.bb, OutcomeKind.FAULT, reason)
        self.feedback_message = ""
        return Status.SUCCESS


class _Motion(py_trees.behaviour.Behaviour):
    """An arm motion to a target read from the blackboard when the behaviour starts; subclasses say which kind
    of move (``_send``)."""

    def __init__(self, name: str, arm: Arm, target: Callable[[object], np.ndarray], speed: float, accel: float,
                 reads: tuple[str, ...] = (), failure_kind: OutcomeKind = OutcomeKind.FAULT):
        super().__init__(name)
        self.arm, self.target, self.speed, self.accel = arm, target, speed, accel
        self.failure_kind = failure_kind
        self.bb = client(self, reads=("failure", "timing", "attempts", *reads), writes=("failure", "attempts"))
        self._t0 = 0.0

    def _send(self, target: np.ndarray) -> None:
        raise NotImplementedError

    def initialise(self) -> None:
        self._t0 = time.perf_counter()
        self._send(self.target(self.bb))

    def update(self) -> Status:
        p = self.arm.poll()
        if p.status is MotionStatus.RUNNING:
            return Status.RUNNING
        self.bb.timing.motion_s += time.perf_counter() - self._t0
        self._t0 = time.perf_counter()
        if p.status is MotionStatus.SUCCEEDED:
            return Status.SUCCESS
        reason = f"{self.name}: {p.message or 'motion failed'}"
        if self.failure_kind is not OutcomeKind.FAULT:
            # A motion inside a grasp attempt: the attempt failed, the retry loop decides what comes next.
            update_last_attempt(self.bb, reason=reason)
            self.bb.failure = None
        return fail(self, self.bb, self.failure_kind, reason)

    def terminate(self, new_status: Status) -> None:
        # Interrupted while its motion runs: stop the arm. A finished motion that is only being reset (the
        # tree moving on, a retry) sends nothing: the arm is already still.
        if new_status == Status.INVALID and self.status == Status.RUNNING:
            self.arm.stop()


class MoveJoints(_Motion):
    """Joint-space move to the joints ``target(bb)`` returns."""

    def _send(self, target: np.ndarray) -> None:
        self.arm.move_joints(target, self.speed, self.accel)


class MoveLinear(_Motion):
    """Straight-line TCP move to the pose ``target(bb)`` returns."""

    def _send(self, target: np.ndarray) -> None:
        self.arm.move_linear(target, self.speed, self.accel)


class GripperAction(py_trees.behaviour.Behaviour):
    """Open or close the gripper; closing tells the sim oracle that contacts from now on are the grasp."""

    def __init__(self, name: str, gripper: Gripper, close: bool, oracle: SimOracle | None = None,
                 width: Callable[[object], float] | None = None, reads: tuple[str, ...] = ()):
        super().__init__(name)
        self.gripper, self.closing, self.oracle, self.width = gripper, close, oracle, width
        self.bb = client(self, reads=("failure", *reads), writes=("failure",))

    def initialise(self) -> None:
        if self.closing:
            if self.oracle is not None:
                self.oracle.mark_closing()
            self.gripper.close()
        else:
            self.gripper.open(self.width(self.bb) if self.width is not None else None)

    def update(self) -> Status:
        p = self.gripper.poll()
        if p.status is MotionStatus.RUNNING:
            return Status.RUNNING
        if p.status is MotionStatus.FAILED:
            return fail(self, self.bb, OutcomeKind.FAULT, f"gripper: {p.message}")
        if self.closing and self.oracle is not None:
            self.oracle.closed()
        return Status.SUCCESS


class NextCandidate(py_trees.behaviour.Behaviour):
    """Take the next ranked grasp that the arm can reach (IK of pre-grasp, grasp, lift and the straight
    segments between them); unreachable ones are skipped. After a failed attempt of this cycle, the rest of the
    ranking has the candidates near it (``cycle.failed_grasp_defer``) last."""

    def __init__(self, arm: Arm, cfg: CellConfig, bin: BinGeometry, oracle: SimOracle | None = None,
                 name: str = "Next candidate"):
        super().__init__(name)
        self.arm, self.cfg, self.bin, self.oracle = arm, cfg, bin, oracle
        self.bb = client(self, reads=("ranked", "candidate_index", "attempts", "failure", "pgas", "timing"),
                         writes=("ranked", "candidate_index", "pick_plan", "attempts", "failure", "timing"))

    def update(self) -> Status:
        ranked, i = self.bb.ranked, self.bb.candidate_index
        q_seed = np.asarray(self.cfg.motion.home_joints)
        skipped = 0
        repeats = 0
        last_err = ""
        tried = [a.grasp for a in self.bb.attempts]
        if tried and i < len(ranked) and self.cfg.cycle.failed_grasp_defer > 0:
            # A retry on the same capture: candidates near this cycle's failed grasps (their object) go last.
            ranked = (*ranked[:i], *selection.defer_near(ranked[i:], tried, self.cfg.cycle.failed_grasp_defer))
            self.bb.ranked = ranked
        while i < len(ranked):
            g = ranked[i]
            i += 1
            if not selection.distinct_from(g, tried):
                repeats += 1
                continue  # (almost) the grasp that just failed in this cycle
            try:
                plan = plan_pick(g, q_seed, self.cfg.motion, self.cfg.gripper, self.bin,
                                 kinematics=self.arm.kinematics)
            except CellError as err:
                skipped += 1
                last_err = str(err)
                continue
            g = self._widened(g)
            plan = replace(plan, grasp=g)
            self.bb.candidate_index = i
            self.bb.pick_plan = plan
            self.bb.attempts = self.bb.attempts + (AttemptRecord(grasp=g),)
            if self.oracle is not None:
                self.oracle.begin_attempt(g.contact, grasp=g)
            self.feedback_message = (f"candidate {i}/{len(ranked)} ({skipped} unreachable, {repeats} repeats of "
                                     "this cycle's failed grasps skipped)")
            return Status.SUCCESS
        self.bb.candidate_index = i
        if self.bb.attempts:
            return fail(self, self.bb, OutcomeKind.MISSED, "no further candidate to try")
        return fail(self, self.bb, OutcomeKind.UNREACHABLE,
                    f"none of {len(ranked)} candidates is reachable ({last_err})")

    def _widened(self, g: Grasp) -> Grasp:
        """The grasp with the widest approach opening the swept check finds room for in the capture's bin cloud
        (``gripper.approach_clearance_max``); its time counts to the selection's."""
        pgas = self.bb.pgas
        if pgas is None:
            return g
        t0 = time.perf_counter()
        (g,) = widen_openings([g], pgas.bin_points, self.bin, self.cfg.gripper)
        if self.bb.timing is not None:
            self.bb.timing.select_s += time.perf_counter() - t0
        return g


class RememberFailedGrasp(py_trees.behaviour.Behaviour):
    """After a failed attempt: keep its grasp (base frame) among the last ``memory`` failed grasps, which later
    captures do not try again (:class:`behaviours.perceive.CheckClearance`, and the learned planner's search).
    Always SUCCESS; memory 0 keeps nothing."""

    def __init__(self, memory: int, name: str = "Remember failed grasp"):
        super().__init__(name)
        self.memory = int(memory)
        self.bb = client(self, reads=("attempts", "failed_grasps"), writes=("failed_grasps",))

    def update(self) -> Status:
        if self.memory <= 0 or not self.bb.attempts:
            return Status.SUCCESS
        g = self.bb.attempts[-1].grasp
        kept = tuple(self.bb.failed_grasps or ())
        if not kept or kept[-1] is not g:
            kept = (kept + (g,))[-self.memory:]
            self.bb.failed_grasps = kept
        self.feedback_message = f"{len(kept)} failed grasps remembered"
        return Status.SUCCESS


class AttemptStarted(py_trees.behaviour.Behaviour):
    """Condition: the current cycle has executed at least one grasp (so there is something to back off from)."""

    def __init__(self, name: str = "Attempt started?"):
        super().__init__(name)
        self.bb = client(self, reads=("attempts", "candidate_index", "ranked"))

    def update(self) -> Status:
        return Status.SUCCESS if self.bb.attempts else Status.FAILURE


class VerifyHeld(py_trees.behaviour.Behaviour):
    """Is an object between the fingers? Reads the gripper (as on a real cell); the sim oracle only adds what
    it knows (collisions before closing) to the attempt record for scoring."""

    def __init__(self, gripper: Gripper, oracle: SimOracle | None, when: str, failure_kind: OutcomeKind,
                 name: str | None = None):
        super().__init__(name or f"Verify held ({when})")
        self.gripper, self.oracle, self.when, self.kind = gripper, oracle, when, failure_kind
        self.bb = client(self, reads=("attempts", "failure"), writes=("attempts", "failure"))

    def update(self) -> Status:
        st = self.gripper.state()
        changes = {"held": bool(st.object_detected)}
        collided = False
        if self.oracle is not None and self.when == "after lift":
            truth = self.oracle.attempt_truth()
            changes.update(collision=truth.collision, collision_with=truth.collision_with)
            collided = truth.collision
        if st.object_detected:
            update_last_attempt(self.bb, **changes)
            self.feedback_message = f"held, width {st.width * 1000:.0f} mm"
            return Status.SUCCESS
        reason = f"nothing held {self.when} (fingers at {st.width * 1000:.0f} mm)"
        update_last_attempt(self.bb, reason=reason, **changes)
        kind = OutcomeKind.COLLISION if collided else self.kind
        if collided:
            reason += f"; touched {', '.join(changes['collision_with'])} before closing"
        # The retry loop decides what comes next; the cycle's failure is the last attempt's.
        self.bb.failure = None
        return fail(self, self.bb, kind, reason)


class VerifyReleased(py_trees.behaviour.Behaviour):
    """After the release: the fingers stand at the full opening, within ``tolerance`` (m). Fingers that stopped
    short of it are on something, a part caught between them, which would ride back into the bin and into the
    next grasp: the cycle is not a pick. Reads the gripper, as on a real cell; a gripper without width feedback
    (a NaN width) is not checked."""

    def __init__(self, gripper: Gripper, tolerance: float, name: str = "Verify released"):
        super().__init__(name)
        self.gripper, self.tolerance = gripper, float(tolerance)
        self.bb = client(self, reads=("failure",), writes=("failure",))

    def update(self) -> Status:
        width = float(self.gripper.state().width)
        opening = float(self.gripper.max_width)
        if not np.isfinite(width) or width >= opening - self.tolerance:
            self.feedback_message = "open" if np.isfinite(width) else "open (no width feedback)"
            return Status.SUCCESS
        return fail(self, self.bb, OutcomeKind.DROPPED,
                    f"released, but the fingers stopped at {width * 1000:.0f} mm of their {opening * 1000:.0f} mm "
                    "opening: a part may be caught between them (check the gripper; gripper.release_tolerance)")


class Delivered(py_trees.behaviour.Behaviour):
    """After release: the cycle picked its object."""

    def __init__(self, name: str = "Delivered"):
        super().__init__(name)
        self.bb = client(self, writes=("delivered",))

    def update(self) -> Status:
        self.bb.delivered = True
        return Status.SUCCESS
