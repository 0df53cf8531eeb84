"""Operator commands: pause, resume, stop after the cycle, abort, confirm a recovery.

One :class:`OperatorCommands` object per run. The console (or a CLI flag, or a test) calls its methods from any
thread; the tree and the run loop read it through the blackboard key ``/cell/operator`` and act at their safe
points. Nothing ever kills a thread to stop the cell.
"""

from __future__ import annotations

import enum
import threading
from dataclasses import dataclass


class Command(enum.Enum):
    PAUSE = "pause"
    RESUME = "resume"
    STOP = "stop"                    # after the current cycle
    ABORT = "abort"                  # stop motion now, leave the arm safe, end the run
    CONFIRM_RECOVERY = "confirm"     # the operator has checked the cell after a protective stop


@dataclass(frozen=True)
class OperatorView:
    """A consistent snapshot of the commands for readers."""

    paused: bool
    stop_requested: bool
    abort_requested: bool
    recovery_confirmed: bool
    last: str


class OperatorCommands:
    """Thread-safe command latch. ``auto_confirm`` answers every recovery question with yes (the CLI flag
    ``--confirm-recovery``, for unattended sim runs and tests)."""

    def __init__(self, auto_confirm: bool = False):
        self._lock = threading.Lock()
        self._paused = False
        self._stop = False
        self._abort = False
        self._confirmed = False
        self.auto_confirm = auto_confirm
        self._last = ""
        self._wake = threading.Event()

    def send(self, cmd: Command | str) -> None:
        cmd = Command(cmd)
        with self._lock:
            if cmd is Command.PAUSE:
                self._paused = True
            elif cmd is Command.RESUME:
                self._paused = False
            elif cmd is Command.STOP:
                self._stop = True
            elif cmd is Command.ABORT:
                self._abort = True
                self._paused = False
            elif cmd is Command.CONFIRM_RECOVERY:
                self._confirmed = True
            self._last = cmd.value
        self._wake.set()

    # convenience
    def pause(self) -> None:
        self.send(Command.PAUSE)

    def resume(self) -> None:
        self.send(Command.RESUME)

    def request_stop(self) -> None:
        self.send(Command.STOP)

    def abort(self) -> None:
        self.send(Command.ABORT)

    def confirm_recovery(self) -> None:
        self.send(Command.CONFIRM_RECOVERY)

    @property
    def paused(self) -> bool:
        with self._lock:
            return self._paused

    @property
    def stop_requested(self) -> bool:
        with self._lock:
            return self._stop

    @property
    def abort_requested(self) -> bool:
        with self._lock:
            return self._abort

    def take_confirmation(self) -> bool:
        """True once per confirmation (or always with ``auto_confirm``)."""
        with self._lock:
            if self.auto_confirm:
                return True
            ok, self._confirmed = self._confirmed, False
            return ok

    def view(self) -> OperatorView:
        with self._lock:
            return OperatorView(self._paused, self._stop, self._abort, self._confirmed or self.auto_confirm,
                                self._last)

    def wait(self, timeout_s: float) -> None:
        """Sleep until the next command or ``timeout_s`` (used while waiting for a confirmation)."""
        self._wake.wait(timeout_s)
        self._wake.clear()
