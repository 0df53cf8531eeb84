"""An OnRobot RG2/RG6 behind a Compute Box, emulated as a Modbus TCP server (pymodbus's server and simulator
device, ``SimDevice`` with an ``action``).

The register map is the RG part of OnRobot's public Modbus TCP documentation (holding registers, unit id 65):

| address | name                    | unit    | access |
|---------|-------------------------|---------|--------|
| 0       | target force            | 1/10 N  | write  |
| 1       | target width            | 1/10 mm | write  |
| 2       | control: 1 grip, 8 stop, 16 grip with fingertip offset | | write |
| 258     | fingertip offset        | 1/10 mm | read (signed) |
| 263/264 | actual depth / relative depth | 1/10 mm | read |
| 267     | actual width            | 1/10 mm | read   |
| 268     | status (bits below)     |         | read   |
| 275     | actual width with fingertip offset | 1/10 mm | read |

Status bits: 0 busy, 1 grip detected, 2 S1 pushed, 3 S1 triggered, 4 S2 pushed, 5 S2 triggered, 6 safety error.

The fingers move at ``speed`` towards the target width when a grip command arrives (a grip command while busy
is ignored, as on the device); an object set with :meth:`RGEmulator.hold_object` stops closing fingers at its
width and sets *grip detected*; :meth:`RGEmulator.safety_fault` sets the safety bits and freezes the fingers.
The emulator's own assumption (not from the documentation): width with offset = actual width - 2 x offset.

Use it as a context manager; it serves in a thread with its own asyncio loop and shuts down cleanly::

    with RGEmulator("127.0.0.50", 15020, model="rg2") as emu:
        ...
"""

from __future__ import annotations

import asyncio
import threading
import time

REG_TARGET_FORCE, REG_TARGET_WIDTH, REG_CONTROL = 0, 1, 2
REG_FINGERTIP_OFFSET, REG_DEPTH, REG_REL_DEPTH = 258, 263, 264
REG_WIDTH, REG_STATUS, REG_WIDTH_OFFSET = 267, 268, 275
CTRL_GRIP, CTRL_STOP, CTRL_GRIP_OFFSET = 0x0001, 0x0008, 0x0010
BIT_BUSY, BIT_GRIP, BIT_S1_PUSHED, BIT_S1_TRIGGERED = 0x01, 0x02, 0x04, 0x08
BIT_S2_PUSHED, BIT_S2_TRIGGERED, BIT_SAFETY_ERROR = 0x10, 0x20, 0x40

MODELS = {"rg2": (110.0, 40.0), "rg6": (160.0, 120.0)}  # stroke mm, max force N


class RGEmulator:
    """One RG gripper on ``host:port`` (unit id ``unit``). Widths and speeds in mm and mm/s, as the device."""

    def __init__(self, host: str, port: int, model: str = "rg2", unit: int = 65, speed_mm_s: float = 500.0,
                 start_width_mm: float = 50.0, fingertip_offset_mm: float = 0.0, latency_s: float = 0.0):
        self.host, self.port, self.unit = host, port, unit
        self.stroke_mm, self.max_force_n = MODELS[model]
        self.speed = speed_mm_s
        self.offset_mm = fingertip_offset_mm
        self.latency_s = latency_s  # a command acts this long after it arrives; until then the status is stale
        self._queued: list[tuple[float, int, int, int]] = []
        self._lock = threading.Lock()
        self._width = float(start_width_mm)  # raw width (between the aluminium fingers), mm
        self._target = self._width
        self._moving = False
        self._grip = False
        self._object_mm: float | None = None
        self._safety_bits = 0
        self._t = time.monotonic()
        self.commands: list[tuple[int, int, int]] = []  # (force 1/10 N, width 1/10 mm, control) accepted
        self.ignored: list[tuple[int, int, int]] = []  # grip commands the device ignored (busy or safety)
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    # ---- what a test can do to the device ------------------------------------------------------------------

    def hold_object(self, width_m: float | None) -> None:
        """Put an object of ``width_m`` between the fingers (closing fingers stall there); None removes it."""
        with self._lock:
            self._object_mm = None if width_m is None else width_m * 1000.0 + 2 * self.offset_mm

    def safety_fault(self, bits: int = BIT_S1_PUSHED | BIT_S1_TRIGGERED) -> None:
        """Report safety bits (default: safety switch 1 pushed and its circuit triggered); the fingers freeze."""
        with self._lock:
            self._update(time.monotonic())
            self._safety_bits = bits
            self._moving = False

    @property
    def width_m(self) -> float:
        """The true width between the fingertips now, m."""
        with self._lock:
            self._update(time.monotonic())
            return (self._width - 2 * self.offset_mm) / 1000.0

    # ---- physics -------------------------------------------------------------------------------------------

    def _update(self, now: float) -> None:
        while self._queued and self._queued[0][0] <= now:
            at, *cmd = self._queued.pop(0)
            self._advance(at)
            self._command(*cmd)
        self._advance(now)

    def _advance(self, now: float) -> None:
        dt, self._t = max(0.0, now - self._t), max(now, self._t)
        if not self._moving or self._safety_bits:
            return
        step = self.speed * dt
        if self._target < self._width:  # closing
            stop_at = self._target
            obj = self._object_mm
            if obj is not None and self._target < obj <= self._width + 1e-9:
                stop_at = obj
            self._width = max(self._width - step, stop_at)
            if self._width <= stop_at:
                self._moving = False
                self._grip = stop_at > self._target
        else:
            self._width = min(self._width + step, self._target)
            if self._width >= self._target:
                self._moving = False

    def _command(self, force: int, width: int, control: int) -> None:
        if control & CTRL_STOP:
            self._moving = False
            self.commands.append((force, width, control))
            return
        if not control & (CTRL_GRIP | CTRL_GRIP_OFFSET):
            return
        if self._moving or self._safety_bits:
            self.ignored.append((force, width, control))
            return
        target = min(max(width / 10.0, 0.0), self.stroke_mm)
        if control & CTRL_GRIP_OFFSET:
            target += 2 * self.offset_mm
        self.commands.append((force, width, control))
        self._target = target
        self._grip = False
        self._moving = abs(target - self._width) > 1e-9

    def _registers_now(self) -> dict[int, int]:
        status = (BIT_BUSY if self._moving else 0) | (BIT_GRIP if self._grip else 0) | self._safety_bits
        width = int(round(self._width * 10))
        return {REG_WIDTH: width, REG_STATUS: status,
                REG_WIDTH_OFFSET: max(0, int(round((self._width - 2 * self.offset_mm) * 10))),
                REG_DEPTH: 0, REG_REL_DEPTH: 0}

    async def _action(self, func_code: int, start_address: int, address: int, count: int,
                      registers: list[int], set_values: list[int] | list[bool] | None) -> None:
        """pymodbus calls this on every access, before it reads or writes ``registers``."""
        with self._lock:
            self._update(time.monotonic())
            if set_values is not None and address <= REG_CONTROL < address + count:
                written = registers[REG_TARGET_FORCE - start_address:REG_CONTROL - start_address + 1]
                for i, v in enumerate(set_values):
                    if REG_TARGET_FORCE <= address + i <= REG_CONTROL:
                        written[address + i - REG_TARGET_FORCE] = int(v)
                self._queued.append((time.monotonic() + self.latency_s, *written))
                self._update(time.monotonic())
            for reg, value in self._registers_now().items():
                registers[reg - start_address] = value

    # ---- server --------------------------------------------------------------------------------------------

    def _device(self):
        from pymodbus.simulator import DataType, SimData, SimDevice

        ro = dict(datatype=DataType.REGISTERS, readonly=True)
        offset = int(round(self.offset_mm * 10))
        return SimDevice(id=self.unit, action=self._action, simdata=[
            SimData(REG_TARGET_FORCE, count=3, values=0, datatype=DataType.REGISTERS),
            SimData(REG_FINGERTIP_OFFSET, values=offset, datatype=DataType.INT16, readonly=True),
            SimData(REG_DEPTH, count=2, values=0, **ro),
            SimData(REG_WIDTH, count=2, values=0, **ro),
            SimData(REG_WIDTH_OFFSET, values=0, **ro),
        ])

    async def _serve(self) -> None:
        from pymodbus.server import ModbusTcpServer

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        server = ModbusTcpServer(self._device(), address=(self.host, self.port))
        try:
            await server.serve_forever(background=True)
        except BaseException as err:  # noqa: BLE001 - handed to start() in the caller's thread
            self._error = err
            self._ready.set()
            return
        self._ready.set()
        await self._stop.wait()
        await server.shutdown()

    def start(self) -> RGEmulator:
        self._thread = threading.Thread(target=lambda: asyncio.run(self._serve()), name="rg-emulator",
                                        daemon=True)
        self._thread.start()
        if not self._ready.wait(5.0) or self._error is not None:
            self.stop()
            raise RuntimeError(f"RG emulator could not listen on {self.host}:{self.port}: {self._error}")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None and not self._loop.is_closed():
            try:
                self._loop.call_soon_threadsafe(self._stop.set)
            except RuntimeError:  # the loop closed in between
                pass
        if self._thread is not None:
            self._thread.join(5.0)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> RGEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
