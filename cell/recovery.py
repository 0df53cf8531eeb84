"""Recovery after a cycle that ended on a fault: a protective stop unlocked once the operator confirms, a lost
connection the arm re-establishes by itself; either way the arm then backs out of the bin
(:class:`behaviours.recovery.BackOutOfBin`) and the next cycle re-homes and re-captures. Anything else ends the
run with its cause.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import structlog

from behaviours.recovery import BackOutOfBin, run_until_done
from cell.config import CellConfig
from cell.errors import CellError
from cell.interfaces import Backend
from cell.types import RobotMode, SafetyStatus


class FaultRecovery:
    """Recovers ``backend``'s arm after a FAULT cycle (:meth:`recover`); counts the recoveries.

    ``operator``: the run's :class:`cell.operator.OperatorCommands` (confirmation, stop, abort).
    ``interactive``: someone can answer the confirmation (a console); otherwise only ``operator.auto_confirm``
    (``--confirm-recovery``) does. ``idle(seconds)``: waits for an operator command and lets the console see the
    cell. ``echo``: the run's line output.
    """

    def __init__(self, backend: Backend, cfg: CellConfig, operator, idle: Callable[[float], None],
                 echo: Callable[[str], None] = print, interactive: bool = False):
        self.backend, self.cfg, self.operator, self.idle, self.echo = backend, cfg, operator, idle, echo
        self.interactive = interactive
        #: Recoveries so far (protective stops and reconnects).
        self.count = 0
        self._back_out: BackOutOfBin | None = None

    def back_out_of_bin(self) -> tuple[bool, str]:
        """Run :class:`behaviours.recovery.BackOutOfBin` to its end; returns (succeeded, why not)."""
        if self._back_out is None or self._back_out.arm is not self.backend.arm:
            self._back_out = BackOutOfBin(self.backend.arm, self.cfg, self.operator)
        return run_until_done(self._back_out)

    def recover(self, reason: str) -> tuple[bool, str]:
        """After a FAULT cycle ended for ``reason``: a protective stop is unlocked once the operator confirms
        (console key or ``--confirm-recovery``), then the arm backs out of the bin and the next cycle re-homes
        and re-captures. Anything else (emergency stop, lost connection, internal error) ends the run with its
        cause. Returns (recovered, reason)."""
        log = structlog.get_logger("binpick")
        try:
            st = self.backend.arm.state()
        except CellError as err:
            return False, f"{reason}; arm state unreadable: {err}"
        if st.mode is RobotMode.DISCONNECTED:
            st, why = self.wait_for_reconnect(st)
            if st is None:
                return False, f"{reason}; {why}"
            if st.safety is SafetyStatus.NORMAL and not st.faulted:
                ok, why = self.back_out_of_bin()
                if not ok:
                    return False, f"{reason}; reconnected, but {why}"
                self.count += 1
                log.info("reconnected", reason=reason, recoveries=self.count)
                self.echo(f"reconnected ({self.count}): re-homing and capturing again")
                return True, ""
        if st.safety is not SafetyStatus.PROTECTIVE_STOP:
            return False, reason
        if self.count >= self.cfg.cycle.max_recoveries:
            return False, f"{reason}; {self.count} protective-stop recoveries already (cycle.max_recoveries)"
        if not (self.interactive or self.operator.auto_confirm):
            return False, (f"{reason}; protective stop needs an operator: check the cell, then run again with "
                           "--console (and confirm) or --confirm-recovery")
        self.echo(f"protective stop: {st.message or reason}. Check the cell, then confirm recovery.")
        log.warning("protective_stop", reason=reason, message=st.message)
        deadline = time.monotonic() + self.cfg.cycle.recovery_timeout_s
        while not self.operator.take_confirmation():
            if self.operator.abort_requested or self.operator.stop_requested:
                return False, f"{reason}; the operator ended the run instead of recovering"
            if time.monotonic() > deadline:
                return False, f"{reason}; no recovery confirmation within {self.cfg.cycle.recovery_timeout_s:.0f} s"
            self.idle(0.1)
        # The controller refuses the unlock for 5 s after the stop: retry until it accepts or time runs out.
        last = ""
        while True:
            try:
                self.backend.arm.recover()
                break
            except CellError as err:
                last = str(err)
                if time.monotonic() > deadline or self.operator.abort_requested:
                    return False, f"{reason}; recovery failed: {last}"
                self.operator.wait(0.5)
        self.count += 1
        ok, why = self.back_out_of_bin()
        if not ok:
            return False, f"{reason}; recovered from the stop, but {why}"
        log.info("recovered", reason=reason, recoveries=self.count)
        self.echo(f"recovered ({self.count}): re-homing and capturing again")
        return True, ""

    def wait_for_reconnect(self, st):
        """While the arm reconnects by itself (``Arm.reconnecting``), wait up to ``cycle.reconnect_wait_s``.
        Returns (the state once connected, "") or (None, why not)."""
        if not self.backend.arm.reconnecting():
            return None, ("the arm is not reconnecting by itself: check the network and the controller, then "
                          "restart the run")
        self.echo(f"connection to the arm lost: {st.message or 'reconnecting'}")
        deadline = time.monotonic() + self.cfg.cycle.reconnect_wait_s
        while True:
            try:
                st = self.backend.arm.state()
            except CellError as err:
                return None, f"reconnecting failed: {err}"
            if st.mode is not RobotMode.DISCONNECTED:
                return st, ""
            if not self.backend.arm.reconnecting():
                return None, f"the arm gave up reconnecting: {st.message}"
            if time.monotonic() > deadline or self.operator.abort_requested or self.operator.stop_requested:
                return None, f"not reconnected within {self.cfg.cycle.reconnect_wait_s:.0f} s"
            self.idle(0.2)
