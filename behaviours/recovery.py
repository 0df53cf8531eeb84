"""Motions of a recovery, run outside the pick cycle: after a protective stop, a reconnect, and before parking.

:class:`BackOutOfBin` is a behaviour like the cycle's motions (the move starts in ``initialise``, is polled in
``update``, and is stopped in ``terminate`` when interrupted); :func:`run_until_done` ticks one such behaviour on
its own until it finishes.
"""

from __future__ import annotations

import time

import py_trees
from py_trees.common import Status

from cell.config import CellConfig
from cell.interfaces import Arm
from cell.types import MotionStatus
from planning import motion

#: Seconds between two ticks of a behaviour run on its own (:func:`run_until_done`).
POLL_S = 0.002


class BackOutOfBin(py_trees.behaviour.Behaviour):
    """If the TCP is over the bin and below the lift height above its walls
    (:func:`planning.motion.back_out_pose`), move straight up to that height (at ``motion.approach_speed``,
    ``motion.linear_accel``), so that a joint move home then starts clear of the clutter. SUCCESS at once when
    the TCP is elsewhere already.

    FAILURE when the move fails, when ``operator`` (a :class:`cell.operator.OperatorCommands`, or None) asks
    for an abort, or when the move has not finished within ``timeout_s``; the last two stop the arm. The reason is
    the ``feedback_message``.
    """

    def __init__(self, arm: Arm, cfg: CellConfig, operator=None, timeout_s: float = 30.0,
                 name: str = "Back out of bin"):
        super().__init__(name)
        self.arm, self.cfg, self.operator, self.timeout_s = arm, cfg, operator, timeout_s
        self._moving = False
        self._t_end = 0.0

    def initialise(self) -> None:
        self.feedback_message = ""
        m = self.cfg.motion
        goal = motion.back_out_pose(self.arm.state().T_base_tcp, self.cfg.bin.geometry(), m.lift_height)
        self._moving = goal is not None
        if not self._moving:
            return
        self.arm.move_linear(goal, m.approach_speed, m.linear_accel)
        self._t_end = time.monotonic() + self.timeout_s

    def update(self) -> Status:
        if not self._moving:
            return Status.SUCCESS
        if time.monotonic() >= self._t_end:
            self.arm.stop()
            return self._failed(f"backing out of the bin did not finish in {self.timeout_s:.0f} s")
        p = self.arm.poll()
        if p.status is MotionStatus.SUCCEEDED:
            return Status.SUCCESS
        if p.status is MotionStatus.FAILED:
            return self._failed(f"backing out of the bin failed: {p.message}")
        if self.operator is not None and self.operator.abort_requested:
            self.arm.stop()
            return self._failed("aborted by the operator while backing out")
        return Status.RUNNING

    def _failed(self, reason: str) -> Status:
        self.feedback_message = reason
        return Status.FAILURE

    def terminate(self, new_status: Status) -> None:
        if new_status == Status.INVALID and self.status == Status.RUNNING:
            self.arm.stop()


def run_until_done(behaviour: py_trees.behaviour.Behaviour, poll_s: float = POLL_S) -> tuple[bool, str]:
    """Tick ``behaviour`` on its own, ``poll_s`` apart, until it leaves RUNNING. Returns (succeeded, its
    feedback message)."""
    while True:
        behaviour.tick_once()
        if behaviour.status is not Status.RUNNING:
            return behaviour.status is Status.SUCCESS, behaviour.feedback_message
        time.sleep(poll_s)
