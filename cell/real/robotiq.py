"""Robotiq 2F-85 / 2F-140 through the Robotiq Gripper URCap's text socket (port 63352 on the UR controller).

The URCap answers one ASCII request per line: ``SET <VAR> <n>`` -> ``ack``, ``GET <VAR>`` -> ``<VAR> <n>``.
This driver uses ACT/STA to activate on connect (reset first when the gripper is not active or has a fault),
SPE, FOR, POS and GTO to start a motion, PRE (the request echoed) and OBJ (0 moving, 1/2 stopped on an object,
3 at the requested position) to follow it, and FLT for faults. Positions 0..255 map linearly to the opening:
0 = the model's full stroke (85 or 140 mm), 255 = closed.

Standard library only (``socket``); nothing to install. Device errors do not raise inside the tree: ``poll``
reports FAILED with a message naming the controller, the fault and the fix; ``connect`` and ``state`` raise
:class:`cell.errors.GripperError`.
"""

from __future__ import annotations

import socket
import time
from dataclasses import dataclass

import numpy as np

from cell.config import CellConfig
from cell.errors import ConfigError, GripperError, InputError
from cell.interfaces import Gripper
from cell.devices import register_gripper
from cell.types import GripperState, MotionProgress, MotionStatus

DEFAULT_PORT = 63352
POS_OPEN, POS_CLOSED = 0, 255
STA_RESET, STA_ACTIVATING, STA_ACTIVE = 0, 1, 3
OBJ_MOVING, OBJ_STOPPED_OPENING, OBJ_STOPPED_CLOSING, OBJ_AT_POSITION = 0, 1, 2, 3
REQUEST_GRACE_S = 0.5  # the gripper echoes a position request (PRE) within this or the request was lost
SETTLE_S = 0.15  # OBJ read sooner than this after a request, without having seen it 0, may be the last motion's

# gFLT codes of the Robotiq 2F manual, with what the operator does about each.
FAULTS = {
    0x05: "action delayed: the activation must finish first (reconnect to re-activate)",
    0x07: "the activation bit must be set before a motion (reconnect to re-activate)",
    0x08: "maximum operating temperature exceeded: let the gripper cool down",
    0x09: "no communication for at least 1 s: check the gripper cable and the URCap",
    0x0A: "under the minimum operating voltage: check the 24 V supply and the cable",
    0x0B: "automatic release in progress: wait for it to finish, then reset",
    0x0C: "internal fault: power-cycle the gripper; contact Robotiq support if it persists",
    0x0D: "activation fault: remove whatever blocks the fingers, then reset and re-activate",
    0x0E: "overcurrent triggered: free the fingers, then reset and re-activate (reconnect)",
    0x0F: "automatic release completed: reset and re-activate (reconnect)",
}


@dataclass(frozen=True)
class RobotiqModel:
    name: str
    stroke: float  # m, opening at position 0
    min_force: float  # N at FOR 0
    max_force: float  # N at FOR 255


MODELS = {"robotiq_2f85": RobotiqModel("2F-85", 0.085, 20.0, 235.0),
          "robotiq_2f140": RobotiqModel("2F-140", 0.140, 10.0, 125.0)}


def fault_text(code: int) -> str:
    return FAULTS.get(code, "unknown fault code: see the Robotiq manual (gFLT), then reset and re-activate")


class RobotiqGripper(Gripper):
    """A 2F-85 or 2F-140 through the URCap at ``gripper.host`` (default: ``robot.host``), port 63352."""

    def __init__(self, cfg: CellConfig, arm=None):
        """``arm`` is not used: the URCap socket is the gripper's own link (``cell.real.make_gripper`` passes every
        driver the arm)."""
        g = cfg.gripper
        if g.model not in MODELS:
            raise ConfigError(f"gripper.model {g.model!r} is not a Robotiq 2F; use robotiq_2f85 or robotiq_2f140")
        self.model = MODELS[g.model]
        self.cfg = g
        self.name = f"Robotiq {self.model.name}"
        self.max_width = g.max_width
        self.host = g.host or cfg.robot.host
        self.port = g.port or DEFAULT_PORT
        self._sock: socket.socket | None = None
        self._progress = MotionProgress(MotionStatus.IDLE)
        self._request = POS_OPEN
        self._force = 0.0
        self._t0 = 0.0
        self._seen_moving = False

    # ---- mapping -------------------------------------------------------------------------------------------

    def width_to_pos(self, width: float) -> int:
        if not np.isfinite(width):
            raise InputError(f"{self.name}: width {width} is not a number of metres; pass a finite width")
        w = float(np.clip(width, 0.0, self.model.stroke))
        return int(round(POS_CLOSED * (1.0 - w / self.model.stroke)))

    def pos_to_width(self, pos: int) -> float:
        return self.model.stroke * (1.0 - min(max(pos, POS_OPEN), POS_CLOSED) / POS_CLOSED)

    def force_to_for(self, force: float) -> int:
        m = self.model
        f = float(np.clip(force, m.min_force, m.max_force))
        return int(round(255 * (f - m.min_force) / (m.max_force - m.min_force)))

    # ---- link ----------------------------------------------------------------------------------------------

    @property
    def where(self) -> str:
        return f"{self.name} via the URCap socket at {self.host}:{self.port}"

    def _fix(self) -> str:
        return (f"check that the UR controller is on and reachable at {self.host} (gripper.host, default "
                f"robot.host), that the Robotiq Gripper URCap is installed and the gripper is active in "
                f"PolyScope, and that port {self.port} (gripper.port) is open")

    def connect(self) -> None:
        if self._sock is not None:
            return
        try:
            self._sock = socket.create_connection((self.host, self.port), timeout=self.cfg.timeout_s)
        except OSError as err:
            raise GripperError(f"{self.where}: cannot connect ({err}); {self._fix()}") from err
        self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            self._activate()
        except GripperError:
            self.disconnect()
            raise

    def disconnect(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            try:
                sock.close()
            except OSError:
                pass

    def _ask(self, request: str) -> str:
        if self._sock is None:
            raise GripperError(f"{self.where}: not connected (never connected, or the link was lost); restart the "
                               f"run to reconnect; {self._fix()}")
        try:
            self._sock.sendall(request.encode("ascii") + b"\n")
            reply = b""
            deadline = time.monotonic() + self.cfg.timeout_s
            while True:  # replies carry no line end: read until the reply is a whole token
                chunk = self._sock.recv(1024)
                if not chunk:
                    raise OSError("the URCap closed the connection")
                reply += chunk
                text = reply.decode("ascii", "replace").strip()
                if self._complete(request, text) or time.monotonic() > deadline:
                    return text
        except OSError as err:  # socket.timeout included
            self.disconnect()
            raise GripperError(f"{self.where}: {request!r} got no answer ({err}); {self._fix()}") from err

    @staticmethod
    def _complete(request: str, text: str) -> bool:
        if text == "?":
            return True
        if request.startswith("SET"):
            return len(text) >= 3
        parts = text.split()
        return len(parts) == 2 and parts[1].lstrip("-").isdigit()

    def _set(self, var: str, value: int) -> None:
        reply = self._ask(f"SET {var} {int(value)}")
        if reply != "ack":
            raise GripperError(f"{self.where}: 'SET {var} {value}' was refused (reply {reply!r}); {self._fix()}")

    def _get(self, var: str) -> int:
        reply = self._ask(f"GET {var}")
        parts = reply.split()
        if len(parts) != 2 or parts[0] != var or not parts[1].lstrip("-").isdigit():
            raise GripperError(f"{self.where}: 'GET {var}' got {reply!r}, not '{var} <n>'; {self._fix()}")
        return int(parts[1])

    def _fault_message(self, code: int) -> str:
        return f"{self.where} reports fault 0x{code:02X}: {fault_text(code)}"

    def _activate(self) -> None:
        """Reset and activate unless the gripper is already active without a fault; waits for STA = 3."""
        if self._get("STA") == STA_ACTIVE and self._get("FLT") == 0:
            self._request = self._get("PRE")
            return
        self._set("ACT", 0)
        self._set("ATR", 0)
        self._wait_for("STA", STA_RESET, "reset")
        self._set("ACT", 1)
        self._wait_for("STA", STA_ACTIVE, "activation")
        code = self._get("FLT")
        if code:
            raise GripperError(self._fault_message(code))
        self._request = self._get("PRE")

    def _wait_for(self, var: str, value: int, what: str) -> None:
        deadline = time.monotonic() + self.cfg.activation_timeout_s
        while True:
            got = self._get(var)
            if got == value:
                return
            code = self._get("FLT")
            if code and what == "activation":
                raise GripperError(f"{self._fault_message(code)} (during activation)")
            if time.monotonic() > deadline:
                raise GripperError(f"{self.where}: {what} did not finish within {self.cfg.activation_timeout_s:.1f}"
                                   f" s ({var} {got}, expected {value}; gripper.activation_timeout_s); "
                                   f"{self._fix()}")
            time.sleep(0.02)

    # ---- motions -------------------------------------------------------------------------------------------

    def open(self, width: float | None = None) -> None:
        w = self.max_width if width is None else float(width)
        if not np.isfinite(w):  # bad input fails the motion, it never closes the fingers
            self._progress = MotionProgress(MotionStatus.FAILED, f"{self.name}: open({width}) needs a finite "
                                            "width in m; the planner gave none")
            return
        self._start(self.width_to_pos(w), float(self.cfg.force))

    def close(self, force: float | None = None) -> None:
        f = float(self.cfg.force if force is None else force)
        self._start(POS_CLOSED, f if np.isfinite(f) else float(self.cfg.force))

    def _start(self, pos: int, force: float) -> None:
        self._request = pos
        self._force = float(np.clip(force, self.model.min_force, self.model.max_force))
        self._t0 = time.monotonic()
        self._seen_moving = False
        try:
            code = self._get("FLT")
            if code:
                self._progress = MotionProgress(MotionStatus.FAILED, self._fault_message(code))
                return
            self._set("SPE", int(round(255 * self.cfg.speed)))
            self._set("FOR", self.force_to_for(self._force))
            self._set("POS", pos)
            self._set("GTO", 1)
        except GripperError as err:
            self._progress = MotionProgress(MotionStatus.FAILED, str(err))
            return
        self._progress = MotionProgress(MotionStatus.RUNNING)

    def poll(self) -> MotionProgress:
        if self._progress.status is not MotionStatus.RUNNING:
            return self._progress
        elapsed = time.monotonic() - self._t0
        try:
            code = self._get("FLT")
            if code:
                self._progress = MotionProgress(MotionStatus.FAILED, self._fault_message(code))
                return self._progress
            if self._get("PRE") != self._request:
                if elapsed > REQUEST_GRACE_S:
                    self._progress = MotionProgress(
                        MotionStatus.FAILED, f"{self.where} did not take the position request {self._request} "
                        f"within {REQUEST_GRACE_S:.1f} s; {self._fix()}")
                return self._progress
            obj = self._get("OBJ")
            if obj != OBJ_MOVING:
                if self._seen_moving or elapsed >= SETTLE_S:
                    self._progress = MotionProgress(MotionStatus.SUCCEEDED)
                return self._progress
            self._seen_moving = True
            if elapsed > self.cfg.motion_timeout_s:
                self._set("GTO", 0)  # stop where the fingers are
                self._progress = MotionProgress(
                    MotionStatus.FAILED, f"{self.where}: the motion did not finish within "
                    f"{self.cfg.motion_timeout_s:.1f} s (gripper.motion_timeout_s); check the fingers are free")
        except GripperError as err:
            self._progress = MotionProgress(MotionStatus.FAILED, str(err))
        return self._progress

    def state(self) -> GripperState:
        pos, obj = self._get("POS"), self._get("OBJ")
        held = obj in (OBJ_STOPPED_OPENING, OBJ_STOPPED_CLOSING)
        return GripperState(width=self.pos_to_width(pos), object_detected=held, busy=obj == OBJ_MOVING,
                            force=self._force if held else 0.0)

    def info(self) -> dict[str, str]:
        return {"name": self.name, "link": f"URCap socket {self.host}:{self.port}",
                "stroke": f"{self.model.stroke * 1000:.0f} mm",
                "force range": f"{self.model.min_force:.0f}-{self.model.max_force:.0f} N"}


for _key, _2f in MODELS.items():
    register_gripper(_key, stroke=_2f.stroke, label=f"Robotiq {_2f.name}")(RobotiqGripper)
