"""A Robotiq 2F-85 / 2F-140 behind the Robotiq URCap, emulated as the URCap's text socket (port 63352 on the
UR controller).

The protocol, as the URCap serves it: one ASCII request per line, ``SET <VAR> <n> [<VAR> <n> ...]`` answered
``ack``, ``GET <VAR>`` answered ``<VAR> <n>`` (replies carry no line end). Variables: ACT (activate), GTO (go to
the requested position), ATR (automatic release), SPE / FOR (speed / force 0..255), POS (position request when
set, the fingers' position when read; 0 = open, 255 = closed), PRE (the position request echoed), STA (0 reset,
1 activating, 3 active), OBJ (0 moving, 1 stopped opening on an object, 2 stopped closing on an object,
3 at the requested position), FLT (fault code, 0 = none). Anything else is answered ``?``, an assumption of
this emulator.

The fingers move over time at a rate set by SPE; :meth:`URCapEmulator.hold_object` puts an object between them
(closing fingers stall there, OBJ = 2); :meth:`URCapEmulator.fault` raises a fault code (motion stops; a reset,
``SET ACT 0``, clears it unless it is sticky). It serves in a thread and shuts down cleanly::

    with URCapEmulator("127.0.0.60", 63352, stroke_m=0.085) as emu:
        ...
"""

from __future__ import annotations

import socket
import socketserver
import threading
import time

WRITABLE = ("ACT", "GTO", "ATR", "ARD", "SPE", "FOR", "POS")
READABLE = WRITABLE + ("PRE", "STA", "OBJ", "FLT")


class URCapEmulator:
    def __init__(self, host: str, port: int = 63352, stroke_m: float = 0.085, activation_s: float = 0.15,
                 min_rate: float = 400.0, max_rate: float = 2000.0, start_pos: int = 0, latency_s: float = 0.0,
                 reply_end: str = ""):
        self.host, self.port, self.stroke = host, port, stroke_m
        self.activation_s = activation_s
        self.reply_end = reply_end  # "" as the URCap (as its public clients expect); "\n" to test tolerance
        self.latency_s = latency_s  # a motion starts this long after its request; OBJ is stale until then
        self._motion_at: float | None = None
        self.min_rate, self.max_rate = min_rate, max_rate  # position counts per second at SPE 0 / 255
        self._lock = threading.Lock()
        self.v = {"ACT": 0, "GTO": 0, "ATR": 0, "ARD": 0, "SPE": 255, "FOR": 255, "PRE": start_pos, "STA": 0,
                  "OBJ": 3, "FLT": 0}
        self._pos = float(start_pos)
        self._t = time.monotonic()
        self._act_t = 0.0
        self._object_pos: float | None = None
        self._sticky_fault = 0
        self.log: list[str] = []  # every request line received
        self.activations = 0
        self._server: socketserver.ThreadingTCPServer | None = None
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()

    # ---- what a test can do to the device ------------------------------------------------------------------

    def hold_object(self, width_m: float | None) -> None:
        """An object of ``width_m`` between the fingers (None: nothing)."""
        with self._lock:
            self._object_pos = None if width_m is None else 255.0 * (1.0 - width_m / self.stroke)

    def fault(self, code: int = 0x0E, sticky: bool = False) -> None:
        """Raise fault ``code`` (default 0x0E, overcurrent); ``sticky`` survives a reset and activation."""
        with self._lock:
            self._update(time.monotonic())
            self.v["FLT"] = code
            self._sticky_fault = code if sticky else 0

    @property
    def width_m(self) -> float:
        with self._lock:
            self._update(time.monotonic())
            return self.stroke * (1.0 - self._pos / 255.0)

    # ---- the gripper -----------------------------------------------------------------------------------------

    def _update(self, now: float) -> None:
        dt, self._t = now - self._t, now
        v = self.v
        if v["STA"] == 1 and now - self._act_t >= self.activation_s:
            v["STA"] = 3
            v["FLT"] = self._sticky_fault
        if self._motion_at is not None:
            if now < self._motion_at:
                return
            dt, self._motion_at = now - self._motion_at, None
            if v["STA"] == 3 and v["GTO"] and not v["FLT"]:
                v["OBJ"] = 0 if abs(v["PRE"] - self._pos) > 1e-9 else 3
        if v["STA"] != 3 or v["FLT"] or not v["GTO"] or v["OBJ"] != 0:
            return
        step = (self.min_rate + v["SPE"] / 255.0 * (self.max_rate - self.min_rate)) * dt
        target = float(v["PRE"])
        if target > self._pos:  # closing
            stop_at, obj = target, self._object_pos
            if obj is not None and self._pos - 1e-9 <= obj < target:
                stop_at = obj
            self._pos = min(self._pos + step, stop_at)
            if self._pos >= stop_at:
                v["OBJ"] = 2 if stop_at < target else 3
        else:
            self._pos = max(self._pos - step, target)
            if self._pos <= target:
                v["OBJ"] = 3

    def _start_motion(self) -> None:
        if self.v["STA"] == 3 and self.v["GTO"] and not self.v["FLT"]:
            self._motion_at = time.monotonic() + self.latency_s
            self._update(time.monotonic())

    def _set(self, name: str, value: int) -> None:
        v = self.v
        if name == "ACT":
            if value and not v["ACT"]:
                v["STA"], self._act_t = 1, time.monotonic()
                self.activations += 1
            elif not value:
                v["STA"], v["GTO"], v["FLT"], v["OBJ"] = 0, 0, self._sticky_fault, 3
            v["ACT"] = 1 if value else 0
        elif name == "POS":
            v["PRE"] = value
            self._start_motion()
        elif name == "GTO":
            v["GTO"] = 1 if value else 0
            if value:
                self._start_motion()
        else:
            v[name] = value

    def handle(self, line: str) -> str:
        """The reply to one request line."""
        self.log.append(line)
        words = line.split()
        with self._lock:
            self._update(time.monotonic())
            if len(words) == 2 and words[0] == "GET" and words[1] in READABLE:
                name = words[1]
                value = int(round(self._pos)) if name == "POS" else self.v[name]
                return f"{name} {value}"
            if len(words) >= 3 and len(words) % 2 == 1 and words[0] == "SET":
                pairs = list(zip(words[1::2], words[2::2]))
                try:
                    values = [(n, int(x)) for n, x in pairs]
                except ValueError:
                    return "?"
                if any(n not in WRITABLE or not 0 <= x <= 255 for n, x in values):
                    return "?"
                for n, x in values:
                    self._set(n, x)
                return "ack"
        return "?"

    # ---- server --------------------------------------------------------------------------------------------

    def start(self) -> URCapEmulator:
        emu = self

        class Handler(socketserver.BaseRequestHandler):
            def handle(self) -> None:
                sock: socket.socket = self.request
                sock.settimeout(0.1)
                buf = b""
                while not emu._closing.is_set():
                    try:
                        data = sock.recv(4096)
                    except socket.timeout:
                        continue
                    except OSError:
                        return
                    if not data:
                        return
                    buf += data
                    while b"\n" in buf:
                        line, buf = buf.split(b"\n", 1)
                        if line.strip():
                            reply = emu.handle(line.decode("ascii", "replace").strip()) + emu.reply_end
                            sock.sendall(reply.encode())

        class Server(socketserver.ThreadingTCPServer):
            allow_reuse_address = True
            daemon_threads = False  # joined by server_close(); each ends within 0.1 s of stop()
            block_on_close = True

        self._server = Server((self.host, self.port), Handler)
        self._thread = threading.Thread(target=self._server.serve_forever, kwargs={"poll_interval": 0.05},
                                        name="urcap-emulator", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._closing.set()
        if self._server is not None:
            self._server.shutdown()
            self._server.server_close()  # joins the connection threads (block_on_close)
        if self._thread is not None:
            self._thread.join(5.0)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> URCapEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
