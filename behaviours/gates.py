"""Operator safe-point gates: where a pause takes effect inside a pick cycle.

A :class:`SafePoint` sits in the tree right before each behaviour that starts a new arm movement ("Go home",
"Pre-grasp", "To place bin"). While the operator has paused the cell (``/cell/operator``, an
:class:`cell.operator.OperatorCommands`) the gate returns RUNNING, so the sequence does not reach the motion
behind it: nothing new starts, and a motion already running elsewhere in the tree is not touched by the gate (it
finishes before the sequence reaches the next gate). Otherwise the gate returns SUCCESS in the same tick.

A paused gate sleeps a little in each tick (``idle_s``, woken early by the next operator command) so a paused
cell does not spin a CPU core; the guard "Robot healthy" still runs every tick, so a protective stop during a
pause is seen at once. An abort is the run loop's business (it stops the tree); a gate reached after an abort
was requested holds too, so no new movement starts in the tick before the run loop acts.
"""

from __future__ import annotations

import py_trees
from py_trees.common import Status

from behaviours.common import NAMESPACE, READ

#: Blackboard key (under ``/cell``) of the run's OperatorCommands, written by cell.run.CellRunner.
OPERATOR_KEY = "operator"
#: Sleep per tick while paused, s (the run loop's between-cycle wait uses the same 0.1 s order of magnitude).
IDLE_S = 0.05


def gate_name(before: str) -> str:
    """The name of the gate in front of the behaviour named ``before``."""
    return f"Safe point: {before}"


class SafePoint(py_trees.behaviour.Behaviour):
    """RUNNING while the operator has paused the cell, SUCCESS otherwise.

    With no operator on the blackboard (a tree ticked on its own, as in unit tests) the gate is always open.
    """

    def __init__(self, before: str, idle_s: float = IDLE_S, name: str | None = None):
        super().__init__(name or gate_name(before))
        self.before = before
        self.idle_s = float(idle_s)
        self.bb = self.attach_blackboard_client(name=self.name, namespace=NAMESPACE)
        self.bb.register_key(OPERATOR_KEY, access=READ)
        #: Ticks this gate has held the cycle since it was entered (shown by the console).
        self.held_ticks = 0

    def _operator(self):
        try:
            return self.bb.get(OPERATOR_KEY)
        except KeyError:
            return None

    def initialise(self) -> None:
        self.held_ticks = 0

    def update(self) -> Status:
        op = self._operator()
        if op is None or not (op.paused or op.abort_requested):
            self.feedback_message = ""
            return Status.SUCCESS
        self.held_ticks += 1
        if op.abort_requested:  # the run loop stops the tree before its next tick: start nothing meanwhile
            self.feedback_message = "aborted by the operator"
            return Status.RUNNING
        self.feedback_message = f"paused by the operator: holding before {self.before!r} (press r to resume)"
        op.wait(self.idle_s)  # returns early on the next command (resume, abort ...)
        return Status.RUNNING
