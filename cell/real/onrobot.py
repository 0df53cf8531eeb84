"""OnRobot RG2 / RG6 over Modbus TCP through the OnRobot Compute Box (pymodbus, imported on connect).

The RG registers (holding registers of unit id 65 by default, from OnRobot's public Modbus TCP documentation):
0 target force (1/10 N), 1 target width (1/10 mm), 2 control (1 grip, 8 stop, 16 grip with the fingertip
offset), 258 fingertip offset, 267 actual width, 268 status (bit 0 busy, 1 grip detected, 2/3 safety switch 1
pushed/triggered, 4/5 switch 2 pushed/triggered, 6 safety error), 275 actual width with the fingertip offset.

This driver commands with "grip with offset" (16) and reads the width with offset (275), so widths are between
the fingertips, as the planner means them. ``open`` and ``close`` write force, width and control in one request
and return; ``poll`` reads the status until the fingers stop (busy low). A grip command sent while the device is
busy is ignored by the RG, so a motion started then first sends *stop* and the new command on a later ``poll``.
Device errors do not raise inside the tree: ``poll`` reports FAILED with a message that names the Compute Box,
the cause and the fix; ``connect`` and ``state`` raise :class:`cell.errors.GripperError`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from cell.config import CellConfig
from cell.errors import ConfigError, GripperError
from cell.interfaces import Gripper
from cell.devices import register_gripper
from cell.types import GripperState, MotionProgress, MotionStatus

REG_TARGET_FORCE = 0
REG_TARGET_WIDTH = 1
REG_CONTROL = 2
REG_FINGERTIP_OFFSET = 258
REG_ACTUAL_WIDTH = 267
REG_STATUS = 268
REG_WIDTH_WITH_OFFSET = 275

CTRL_GRIP = 0x0001
CTRL_STOP = 0x0008
CTRL_GRIP_WITH_OFFSET = 0x0010

STATUS_BUSY = 1 << 0
STATUS_GRIP_DETECTED = 1 << 1
STATUS_S1_PUSHED = 1 << 2
STATUS_S1_TRIGGERED = 1 << 3
STATUS_S2_PUSHED = 1 << 4
STATUS_S2_TRIGGERED = 1 << 5
STATUS_SAFETY_ERROR = 1 << 6

DEFAULT_HOST = "192.168.1.1"  # the Compute Box's factory address
DEFAULT_PORT = 502
AT_TARGET_M = 0.0015  # fingers this close to the target count as arrived
START_GRACE_S = 0.5  # a command whose motion never shows busy nor moves the fingers fails after this
SETTLE_S = 0.1  # a status read sooner than this after a command may still be the previous motion's


@dataclass(frozen=True)
class RGModel:
    name: str
    max_width: float  # m
    max_force: float  # N


MODELS = {"onrobot_rg2": RGModel("RG2", 0.110, 40.0), "onrobot_rg6": RGModel("RG6", 0.160, 120.0)}


@dataclass(frozen=True)
class RGStatus:
    """One reading of the RG's status word and fingertip width."""

    width: float  # m, between the fingertips
    busy: bool
    grip_detected: bool
    safety_bits: int

    @property
    def fault(self) -> str:
        """Why the RG will not move, or '' when it will."""
        parts = []
        if self.safety_bits & STATUS_S1_TRIGGERED:
            parts.append("safety circuit 1 triggered")
        if self.safety_bits & STATUS_S2_TRIGGERED:
            parts.append("safety circuit 2 triggered")
        if self.safety_bits & STATUS_SAFETY_ERROR:
            parts.append("a safety switch was pushed at power-on")
        if parts:
            if self.safety_bits & STATUS_S1_PUSHED:
                parts.append("switch 1 pushed")
            if self.safety_bits & STATUS_S2_PUSHED:
                parts.append("switch 2 pushed")
        return ", ".join(parts)


def parse_status(word: int, width_tenth_mm: int) -> RGStatus:
    safety = word & (STATUS_S1_PUSHED | STATUS_S1_TRIGGERED | STATUS_S2_PUSHED | STATUS_S2_TRIGGERED
                     | STATUS_SAFETY_ERROR)
    return RGStatus(width=width_tenth_mm / 10000.0, busy=bool(word & STATUS_BUSY),
                    grip_detected=bool(word & STATUS_GRIP_DETECTED), safety_bits=safety)


class OnRobotGripper(Gripper):
    """An RG2 or RG6 on a Compute Box at ``gripper.host:gripper.port`` (default 192.168.1.1:502)."""

    def __init__(self, cfg: CellConfig, arm=None):
        """``arm`` is not used: the RG has its own link (``cell.real.make_gripper`` passes every driver the arm)."""
        g = cfg.gripper
        if g.model not in MODELS:
            raise ConfigError(f"gripper.model {g.model!r} is not an OnRobot RG; use onrobot_rg2 or onrobot_rg6")
        self.model = MODELS[g.model]
        self.cfg = g
        self.name = f"OnRobot {self.model.name}"
        self.max_width = g.max_width
        self.host = g.host or DEFAULT_HOST
        self.port = g.port or DEFAULT_PORT
        self.unit = g.modbus_unit
        self._client = None
        self._progress = MotionProgress(MotionStatus.IDLE)
        self._pending: tuple[int, int] | None = None  # (force, width) in device units, sent once not busy
        self._target = 0.0
        self._force = 0.0
        self._t0 = 0.0
        self._seen_busy = False
        self._closing = False
        self._fingertip_offset = 0.0
        self._sdk_version = ""

    # ---- link ----------------------------------------------------------------------------------------------

    @property
    def where(self) -> str:
        return f"{self.name} at {self.host}:{self.port} (Modbus unit {self.unit})"

    def _fix(self) -> str:
        return (f"check that the Compute Box is powered and reachable at {self.host}:{self.port} (gripper.host, "
                f"gripper.port; factory address {DEFAULT_HOST}:{DEFAULT_PORT}), that its Modbus TCP server is on, "
                f"and that the RG's unit id is {self.unit} (gripper.modbus_unit)")

    def connect(self) -> None:
        if self._client is not None:
            return
        try:
            import pymodbus
            from pymodbus.client import ModbusTcpClient
        except ImportError as err:
            raise GripperError(f"{self.name}: pymodbus is not installed ({err}); pip install -e .[real]") from err
        self._sdk_version = getattr(pymodbus, "__version__", "?")
        client = ModbusTcpClient(self.host, port=self.port, timeout=self.cfg.timeout_s, retries=1)
        if not client.connect():
            client.close()
            raise GripperError(f"{self.where}: no Modbus TCP connection; {self._fix()}")
        self._client = client
        try:
            st = self._read()
            if st.fault:
                raise GripperError(self._fault_message(st))
            (offset,) = self._registers(REG_FINGERTIP_OFFSET, 1)
            self._fingertip_offset = (offset - 0x10000 if offset & 0x8000 else offset) / 10000.0  # signed
        except GripperError:
            self.disconnect()
            raise

    def disconnect(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            client.close()

    def _call(self, what: str, fn, *args, **kwargs):
        from pymodbus.exceptions import ModbusException

        if self._client is None:
            raise GripperError(f"{self.where}: not connected; call connect() first (the backend does on start)")
        try:
            reply = fn(*args, device_id=self.unit, **kwargs)
        except ModbusException as err:
            raise GripperError(f"{self.where}: {what} failed ({err}); {self._fix()}") from err
        if reply.isError():
            raise GripperError(f"{self.where}: {what} was refused ({reply}); {self._fix()}")
        return reply

    def _registers(self, address: int, count: int) -> list[int]:
        reply = self._call(f"reading register {address}", self._client.read_holding_registers, address,
                           count=count)
        return list(reply.registers)

    def _read(self) -> RGStatus:
        width_raw, word = self._registers(REG_ACTUAL_WIDTH, 2)  # 267 width, 268 status
        (width_offset,) = self._registers(REG_WIDTH_WITH_OFFSET, 1)
        del width_raw  # the raw width (without the fingertip offset) is not what the planner means
        return parse_status(word, width_offset)

    def _fault_message(self, st: RGStatus) -> str:
        return (f"{self.where} reports a safety fault: {st.fault} (status bits 0x{st.safety_bits:02x}); the RG "
                "will not move until the cause is cleared: release the safety switches, then power-cycle the "
                "gripper (Compute Box power or its web client) and restart the run")

    def _send(self, force: int, width: int, control: int) -> None:
        self._call("writing the grip command", self._client.write_registers, REG_TARGET_FORCE,
                   [force, width, control])

    def _stop_motion(self) -> None:
        self._call("stopping the motion", self._client.write_register, REG_CONTROL, CTRL_STOP)

    # ---- motions -------------------------------------------------------------------------------------------

    def open(self, width: float | None = None) -> None:
        w = self.max_width if width is None else float(width)
        if not np.isfinite(w):  # bad input fails the motion, it never closes the fingers
            self._progress = MotionProgress(MotionStatus.FAILED, f"{self.name}: open({width}) needs a finite "
                                            "width in m; the planner gave none")
            return
        self._start(w, float(self.cfg.force))

    def close(self, force: float | None = None) -> None:
        f = float(self.cfg.force if force is None else force)
        self._start(0.0, f if np.isfinite(f) else float(self.cfg.force))

    def _start(self, width: float, force: float) -> None:
        width = float(np.clip(width, 0.0, self.model.max_width))
        force = float(np.clip(force, 0.0, self.model.max_force))
        self._target, self._force = width, force
        self._t0 = time.monotonic()
        self._seen_busy = False
        self._closing = False
        cmd = (int(round(force * 10)), int(round(width * 10000)))
        try:
            st = self._read()
            if st.fault:
                self._progress = MotionProgress(MotionStatus.FAILED, self._fault_message(st))
                return
            self._closing = width < st.width
            if st.busy:
                self._stop_motion()
                self._pending = cmd
            else:
                self._send(*cmd, CTRL_GRIP_WITH_OFFSET)
                self._pending = None
        except GripperError as err:
            self._progress = MotionProgress(MotionStatus.FAILED, str(err))
            return
        self._progress = MotionProgress(MotionStatus.RUNNING)

    def poll(self) -> MotionProgress:
        if self._progress.status is not MotionStatus.RUNNING:
            return self._progress
        try:
            st = self._read()
            elapsed = time.monotonic() - self._t0
            if st.fault:
                self._progress = MotionProgress(MotionStatus.FAILED, self._fault_message(st))
            elif self._pending is not None:
                if not st.busy:
                    self._send(*self._pending, CTRL_GRIP_WITH_OFFSET)
                    self._pending = None
                    self._t0 = time.monotonic()
                elif elapsed > self.cfg.motion_timeout_s:
                    self._progress = MotionProgress(
                        MotionStatus.FAILED, f"{self.where} stayed busy {elapsed:.1f} s after a stop command; "
                        "check the fingers are free and power-cycle the gripper if it does not recover")
            elif st.busy:
                self._seen_busy = True
                if elapsed > self.cfg.motion_timeout_s:
                    self._stop_motion()
                    self._progress = MotionProgress(
                        MotionStatus.FAILED, f"{self.where}: the motion did not finish within "
                        f"{self.cfg.motion_timeout_s:.1f} s (gripper.motion_timeout_s); fingers at "
                        f"{st.width * 1000:.1f} mm, target {self._target * 1000:.1f} mm")
            elif self._seen_busy or (elapsed >= SETTLE_S and (
                    (self._closing and st.grip_detected) or abs(st.width - self._target) <= AT_TARGET_M)):
                # Never seen busy (a short or empty motion): the reading counts once it cannot be stale.
                self._progress = MotionProgress(MotionStatus.SUCCEEDED)
            elif elapsed > START_GRACE_S:
                self._progress = MotionProgress(
                    MotionStatus.FAILED, f"{self.where} did not start the motion (fingers at "
                    f"{st.width * 1000:.1f} mm, target {self._target * 1000:.1f} mm, never busy); check the "
                    "Compute Box's web client for a gripper warning")
        except GripperError as err:
            self._progress = MotionProgress(MotionStatus.FAILED, str(err))
        return self._progress

    def state(self) -> GripperState:
        st = self._read()
        return GripperState(width=st.width, object_detected=st.grip_detected, busy=st.busy,
                            force=self._force if st.grip_detected else 0.0)

    def info(self) -> dict[str, str]:
        return {"name": self.name, "link": f"Modbus TCP {self.host}:{self.port}", "unit": str(self.unit),
                "stroke": f"{self.model.max_width * 1000:.0f} mm", "max force": f"{self.model.max_force:.0f} N",
                "fingertip offset": f"{self._fingertip_offset * 1000:.1f} mm",
                "sdk": f"pymodbus {self._sdk_version}" if self._sdk_version else "pymodbus (not loaded)"}


for _key, _rg in MODELS.items():
    register_gripper(_key, stroke=_rg.max_width, label=_rg.name)(OnRobotGripper)
