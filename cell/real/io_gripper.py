"""A gripper driven by the UR's tool digital outputs (a pneumatic or simple electric parallel gripper).

``open()`` drives ``robot.io_open_output`` high (and ``robot.io_close_output`` low), ``close()`` the other way
round; with ``io_close_output = None`` one output does both (high = open, low = closed). The fingers' travel
takes ``robot.io_actuation_s``; the move succeeds once that time has passed and the controller reports the
outputs at the commanded levels. Such a gripper has no width or force feedback: its state reports the width
as NaN (unknown) and the force as 0. An object sensor on a tool digital input (``robot.io_object_input``) gives
``object_detected``; without one it is always False, so every pick reads as missed (configure the input).

The outputs go through :class:`cell.real.ur_arm.URArm`'s RTDE IO client, so the gripper shares the arm's link
and its reconnects; it holds no SDK object of its own.
"""

from __future__ import annotations

import math
import time

from cell.config import CellConfig
from cell.errors import CellError
from cell.interfaces import Gripper
from cell.devices import register_gripper
from cell.types import GripperState, MotionProgress, MotionStatus


@register_gripper("digital_io", stroke=None, label="tool-IO gripper")
class DigitalIOGripper(Gripper):
    name = "tool-IO gripper"

    def __init__(self, cfg: CellConfig, arm):
        self.cfg, self.arm = cfg, arm
        self.rc = cfg.robot
        self.max_width = cfg.gripper.max_width
        self._want_closed: bool | None = None
        self._t_cmd = 0.0
        self._status = MotionProgress(MotionStatus.IDLE)

    def connect(self) -> None:
        """The arm owns the link (connect it first)."""

    def disconnect(self) -> None:
        pass

    def _levels(self, closed: bool) -> dict[int, bool]:
        """Output number -> level for the open (closed=False) or closed state."""
        levels = {int(self.rc.io_open_output): not closed}
        if self.rc.io_close_output is not None:
            levels[int(self.rc.io_close_output)] = closed
        return levels

    def _command(self, closed: bool) -> None:
        levels = self._levels(closed)
        try:
            # Release the active output first, so both never drive the valve at once.
            for n, level in sorted(levels.items(), key=lambda kv: kv[1]):
                self.arm.set_tool_output(n, level)
        except CellError as err:
            self._want_closed = None
            self._status = MotionProgress(MotionStatus.FAILED, f"{self.name}: {err}")
            return
        self._want_closed, self._t_cmd = closed, time.monotonic()
        self._status = MotionProgress(MotionStatus.RUNNING, "closing" if closed else "opening")

    def open(self, width: float | None = None) -> None:
        """Open fully (a digital gripper cannot stop at ``width``)."""
        self._command(False)

    def close(self, force: float | None = None) -> None:
        """Close with the force the air pressure or the gripper's own setting gives (``force`` is ignored)."""
        self._command(True)

    def _outputs_match(self) -> bool:
        return all(self.arm.tool_output(n) == level for n, level in self._levels(bool(self._want_closed)).items())

    def poll(self) -> MotionProgress:
        if self._status.status is not MotionStatus.RUNNING:
            return self._status
        elapsed = time.monotonic() - self._t_cmd
        if elapsed < self.rc.io_actuation_s:
            return self._status
        try:
            match = self._outputs_match()
        except CellError as err:
            self._status = MotionProgress(MotionStatus.FAILED, f"{self.name}: {err}")
            return self._status
        if match:
            self._status = MotionProgress(MotionStatus.SUCCEEDED)
        elif elapsed > self.rc.io_actuation_s + 1.0:
            self._status = MotionProgress(
                MotionStatus.FAILED, f"{self.name}: the controller does not report tool outputs "
                f"{sorted(self._levels(bool(self._want_closed)))} at the commanded levels; check the tool IO "
                "settings on the pendant (tool output voltage, outputs controlled by the user)")
        return self._status

    def is_closed(self) -> bool | None:
        """True/False from the outputs the controller reports; None when they match neither state."""
        try:
            if all(self.arm.tool_output(n) == lv for n, lv in self._levels(True).items()):
                return True
            if all(self.arm.tool_output(n) == lv for n, lv in self._levels(False).items()):
                return False
        except CellError:
            return None
        return None

    def state(self) -> GripperState:
        busy = self._status.status is MotionStatus.RUNNING
        detected = False
        if self.rc.io_object_input is not None and self._want_closed and not busy:
            try:
                detected = self.arm.tool_input(int(self.rc.io_object_input))
            except CellError:
                detected = False
        # No width feedback: NaN says "unknown" (recorded as null in the MCAP).
        return GripperState(width=math.nan, object_detected=bool(detected), busy=busy, force=0.0)

    def info(self) -> dict[str, str]:
        sensor = (f"tool digital input {self.rc.io_object_input}" if self.rc.io_object_input is not None
                  else "none: every pick reads as missed (set robot.io_object_input)")
        close = (f"tool digital output {self.rc.io_close_output}" if self.rc.io_close_output is not None
                 else f"output {self.rc.io_open_output} low")
        return {"name": self.name, "open": f"tool digital output {self.rc.io_open_output}", "close": close,
                "object sensor": sensor, "width": "unknown (no feedback)", "force": "not controlled"}
