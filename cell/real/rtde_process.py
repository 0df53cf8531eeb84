"""The ur-rtde clients of one connection in a child process of their own, so that the SDK cannot take the cell
down with it.

ur-rtde's clients run C++ threads of their own. On a link that dies under them (a pulled cable, a controller
that reboots or is switched off) those threads reconnect and tear down by themselves, and that has ended the
Python process hosting them: a segmentation fault some seconds after a controller died, and
``RTDEIOInterface``'s destructor aborting on ``write: Broken pipe``. For a cell those are the worst moments to
lose the process that drives the arm. So the four clients of one connection (dashboard, receive, control, IO)
live in a child process (:class:`SDKProcess`), and :mod:`cell.real.ur_arm` calls them through proxies with the
SDK's own method names (:class:`ClientProxy`; one round trip over a socket pair per call, about 0.1 ms).

- A child that dies, or does not answer a call within its time (``CALL_TIMEOUT_S``; a command sent into a dead
  link can wait minutes inside the SDK), makes that call and every later one raise ``RuntimeError`` naming what
  happened (the signal, or the call that hung). The arm backend treats that as a lost link: it retires the
  process and builds a new one, ``robot.reconnect_attempts`` times.
- :meth:`SDKProcess.close` disconnects the clients inside the child and ends it without running the SDK's
  destructors; a child that does not end within its time is killed.
- The child ignores SIGINT (Ctrl-C reaches the terminal's whole process group): on Ctrl-C the cell still stops
  the arm through it before closing it. It ends by itself when the cell's process ends (its socket closes).

This module is also the child's program (``python rtde_process.py FD``): it imports nothing but the standard
library and the SDK, so a child starts in a fraction of a second.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
from multiprocessing.connection import Connection

#: The four clients: our name -> (SDK module, class).
SDK_CLASSES = {"dashboard": ("dashboard_client", "DashboardClient"),
               "receive": ("rtde_receive", "RTDEReceiveInterface"),
               "control": ("rtde_control", "RTDEControlInterface"),
               "io": ("rtde_io", "RTDEIOInterface")}
#: A method call's answer (s). The SDK's getters read state its own threads keep; its commands answer within
#: a second on a live link.
CALL_TIMEOUT_S = 15.0
#: Building a client (s): the control interface uploads its script and waits for it to start.
CREATE_TIMEOUT_S = 60.0
#: The child's start and the SDK's import (s).
START_TIMEOUT_S = 30.0
_ASYNC_TAG = "__async_status__"


class SDKMissing(RuntimeError):
    """The child could not import ur-rtde."""


class AsyncStatus:
    """``RTDEControlInterface.getAsyncOperationProgressEx()``'s answer, read through the SDK's own accessors."""

    __slots__ = ("_id", "_running")

    def __init__(self, operation_id: int, running: bool):
        self._id, self._running = int(operation_id), bool(running)

    def operationId(self) -> int:  # noqa: N802 - the SDK's name
        return self._id

    def isAsyncOperationRunning(self) -> bool:  # noqa: N802 - the SDK's name
        return self._running


def _plain(value):
    """An SDK answer as plain data that crosses the process boundary (the SDK's own objects do not pickle)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if hasattr(value, "isAsyncOperationRunning") and hasattr(value, "operationId"):
        return (_ASYNC_TAG, int(value.operationId()), bool(value.isAsyncOperationRunning()))
    return str(value)


def _unplain(value):
    if isinstance(value, tuple) and len(value) == 3 and value[0] == _ASYNC_TAG:
        return AsyncStatus(value[1], value[2])
    return value


def _describe_exit(code: int | None) -> str:
    if code is None:
        return "the ur-rtde process stopped answering"
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"the ur-rtde process died ({name}{', a crash inside the SDK' if name == 'SIGSEGV' else ''})"
    return f"the ur-rtde process ended (exit code {code})"


class SDKProcess:
    """One child process holding the SDK clients of one connection; thread-safe (calls are serialised)."""

    def __init__(self):
        parent, child = socket.socketpair()
        try:
            # -P: this folder stays off the child's import path (its modules' names must not shadow any)
            flags = ["-P"] if sys.version_info >= (3, 11) else []
            self._proc = subprocess.Popen([sys.executable, *flags, os.path.abspath(__file__), str(child.fileno())],
                                          pass_fds=(child.fileno(),), stdin=subprocess.DEVNULL)
        finally:
            child.close()
        self._conn = Connection(parent.detach())
        self._lock = threading.Lock()
        self._dead = ""
        with self._lock:
            reply = self._exchange(None, START_TIMEOUT_S, "start")
        if reply[0] == "missing":
            self.close(0.5)
            raise SDKMissing(reply[1])

    @property
    def pid(self) -> int:
        return self._proc.pid

    def _end(self, why: str) -> None:
        """Mark the child dead with ``why`` and make sure it is gone."""
        if not self._dead:
            self._dead = why
        if self._proc.poll() is None:
            self._proc.kill()
        try:
            self._proc.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            pass
        self._conn.close()

    def _exchange(self, msg, timeout_s: float, what: str):
        """Send ``msg`` (None: only read) and return the reply; the lock is held by the caller."""
        if self._dead:
            raise RuntimeError(self._dead)
        try:
            if msg is not None:
                self._conn.send(msg)
            if not self._conn.poll(timeout_s):
                self._end(f"the ur-rtde process did not answer {what} within {timeout_s:.0f} s (killed)")
                raise RuntimeError(self._dead)
            return self._conn.recv()
        except (EOFError, OSError):
            try:
                code = self._proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                code = None
            self._end(_describe_exit(code))
            raise RuntimeError(self._dead) from None

    def _request(self, op: str, name: str, method: str, args: tuple, timeout_s: float):
        what = f"{name}()" if op == "new" else f"{name}.{method}()"
        if not self._lock.acquire(timeout=timeout_s):
            raise RuntimeError(f"the ur-rtde process is still busy with another call after {timeout_s:.0f} s "
                               f"({what} not sent)")
        try:
            reply = self._exchange((op, name, method, tuple(args)), timeout_s, what)
        finally:
            self._lock.release()
        if reply[0] == "ok":
            return _unplain(reply[1])
        raise RuntimeError(reply[1])

    def create(self, name: str, *args) -> ClientProxy:
        """Build client ``name`` (a key of :data:`SDK_CLASSES`) in the child; the SDK's error as RuntimeError."""
        self._request("new", name, "", args, CREATE_TIMEOUT_S)
        return ClientProxy(self, name)

    def call(self, name: str, method: str, args: tuple = (), timeout_s: float | None = None):
        return self._request("call", name, method, args, CALL_TIMEOUT_S if timeout_s is None else timeout_s)

    def close(self, wait_s: float = 3.0) -> None:
        """Disconnect the clients in the child and end it; killed when that takes longer than ``wait_s``."""
        if self._dead:
            return
        got = self._lock.acquire(timeout=wait_s)
        try:
            if not self._dead:
                try:
                    self._conn.send(("exit", "", "", ()))
                except OSError:
                    pass
        finally:
            if got:
                self._lock.release()
        try:
            self._proc.wait(timeout=wait_s)
        except subprocess.TimeoutExpired:
            pass
        self._end("closed")


class ClientProxy:
    """An SDK client in an :class:`SDKProcess`, called with the SDK's own method names."""

    def __init__(self, process: SDKProcess, name: str):
        self._process, self._name = process, name

    def __getattr__(self, method: str):
        if method.startswith("_"):
            raise AttributeError(method)

        def call(*args):
            return self._process.call(self._name, method, args)

        call.__name__ = method
        return call

    def __repr__(self) -> str:
        return f"<{SDK_CLASSES[self._name][1]} in ur-rtde process {self._process.pid}>"


# -- the child --------------------------------------------------------------------------------------------------
def _serve(fd: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    conn = Connection(fd)
    try:
        modules = {name: __import__(module) for name, (module, _) in SDK_CLASSES.items()}
    except ImportError as err:
        conn.send(("missing", str(err)))
        os._exit(3)
    conn.send(("ok", None))
    clients: dict = {}
    while True:
        try:
            op, name, method, args = conn.recv()
        except (EOFError, OSError):
            break
        if op == "exit":
            break
        try:
            if op == "new":
                clients[name] = getattr(modules[name], SDK_CLASSES[name][1])(*args)
                result = None
            else:
                result = _plain(getattr(clients[name], method)(*args))
        except Exception as err:  # noqa: BLE001 - every SDK error goes back to the caller as its message
            reply = ("err", str(err) or type(err).__name__)
        else:
            reply = ("ok", result)
        try:
            conn.send(reply)
        except OSError:
            break
    for name in ("io", "control", "receive", "dashboard"):
        if name in clients:
            try:
                clients[name].disconnect()
            except Exception:  # noqa: BLE001, S110 - the process ends next; nothing more to do about it
                pass
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)   # without the SDK's destructors (RTDEIOInterface's aborts on a broken pipe)


if __name__ == "__main__":
    _serve(int(sys.argv[1]))
