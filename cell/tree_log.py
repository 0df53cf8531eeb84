"""What a run logs of its behaviour tree, tick by tick: a py_trees post-tick handler (:class:`TreeLogger`).

After every tick it compares the tree and the cycle's blackboard with what it logged last and hands the
recorder (:class:`cell.recorder.Recorder` or :class:`cell.recorder.RotatingRecorder`) only what is new:

- the tree's statuses and feedback messages, when any changed (``log_tree``);
- a new camera frame (``log_frame``);
- a new plan: step 1's bin cloud and the planner's result, once its contacts, a failure or a ranking are on the
  blackboard (``log_cloud``, ``log_plan``);
- the arm's and the gripper's state every 5th tick and on every tree change (``log_robot``): a protective stop
  changes the tree, so it lands on ``/robot/state`` at once.
"""

from __future__ import annotations

import numpy as np
import py_trees

from cell.types import PlanResult, PlanTimings

#: The arm's and the gripper's state are logged every this many ticks (and on every tree change).
ROBOT_STATE_EVERY_TICKS = 5


def plan_timings(bb) -> PlanTimings:
    """The planner's stage times of the current cycle, read from the blackboard ``bb`` (``/cell``): the grasps
    stage is step 2's own share (``ContactStage.grasps_s``) plus the tree's selection steps."""
    pgas, contacts = bb.pgas, bb.contacts
    return PlanTimings(cloud_s=pgas.cloud_s if pgas else 0.0, pga_s=pgas.pga_s if pgas else 0.0,
                       contacts_s=contacts.contacts_s if contacts else 0.0,
                       grasps_s=(contacts.grasps_s + (bb.timing.select_s if bb.timing else 0.0))
                       if contacts else 0.0)


def tree_snapshot(root: py_trees.behaviour.Behaviour) -> tuple:
    """(name, status, feedback message) of every behaviour under ``root``, depth first: what ``log_tree`` gets."""
    return tuple((b.name, b.status.value, b.feedback_message) for b in root.iterate())


class TreeLogger:
    """Post-tick handler (``BehaviourTree.add_post_tick_handler``) that logs what changed in the tree and on the
    blackboard to ``recorder``; ``backend``'s arm and gripper give the robot's state; the stage times are read
    from the blackboard (:func:`plan_timings`).

    Set :attr:`cycle` before ticking a cycle. A recorder or device error is not a failure of the tree: the
    handler keeps it and :meth:`raise_failure` raises it in the run loop, after the tick.
    """

    def __init__(self, recorder, backend):
        from behaviours.tree import CYCLE_KEYS

        self.recorder, self.backend = recorder, backend
        self.bb = py_trees.blackboard.Client(name="tree log", namespace="/cell")
        for k in CYCLE_KEYS:
            self.bb.register_key(k, access=py_trees.common.Access.READ)
        #: The cycle the frames and plans are logged under.
        self.cycle = 0
        #: Ticks seen so far (over the whole run).
        self.ticks = 0
        self._last_tree: tuple | None = None
        self._logged_frame = None
        self._logged_plan = None
        self._failure: BaseException | None = None

    def __call__(self, tree: py_trees.trees.BehaviourTree) -> None:
        self.ticks += 1
        try:
            self._log(tree.root)
        except Exception as err:  # noqa: BLE001 - handed to the run loop by raise_failure
            self._failure = err

    def raise_failure(self) -> None:
        """Raise what failed while logging the last tick, if anything did."""
        err, self._failure = self._failure, None
        if err is not None:
            raise err

    def _log(self, root: py_trees.behaviour.Behaviour) -> None:
        rec, bb, cycle = self.recorder, self.bb, self.cycle
        snap = tree_snapshot(root)
        changed = snap != self._last_tree
        if changed:
            rec.log_tree(snap)
            self._last_tree = snap
        frame = bb.frame
        if frame is not None and frame is not self._logged_frame:
            rec.log_frame(frame, cycle)
            self._logged_frame = frame
        contacts = bb.contacts
        pgas = bb.pgas
        # The objects themselves, compared by identity and held so that they live: an id() of a freed object can
        # come back for the next cycle's result, and that plan would never be logged.
        key = (pgas, contacts, bb.ranked)
        last = self._logged_plan
        unseen = last is None or any(a is not b for a, b in zip(key, last))
        if pgas is not None and unseen and (contacts is not None or bb.failure is not None
                                            or bb.ranked is not None):
            self._log_plan(cycle)
            self._logged_plan = key
        if changed or self.ticks % ROBOT_STATE_EVERY_TICKS == 0:
            rec.log_robot(self.backend.arm.state(), self.backend.gripper.state())

    def _plan_result(self) -> PlanResult:
        bb = self.bb
        pgas, contacts = bb.pgas, bb.contacts
        ranked = bb.ranked or ()
        return PlanResult(
            grasps=tuple(ranked), tiles=pgas.tiles if pgas else (),
            selected_tiles=tuple(t.index for t in pgas.selected) if pgas else (),
            candidates=contacts.candidates if contacts else (),
            timings=plan_timings(bb), reason=(bb.failure.reason if bb.failure else ""),
            bin_empty=bool(pgas.bin_empty) if pgas else False)

    def _log_plan(self, cycle: int) -> None:
        pgas = self.bb.pgas
        if pgas is not None and len(pgas.bin_points):
            self.recorder.log_cloud(np.asarray(pgas.bin_points, dtype=np.float32), cycle)
        ranked = self.bb.ranked
        self.recorder.log_plan(self._plan_result(), cycle, ranked[0] if ranked else None, self.bb.frame)
