"""A real UR arm (UR10 CB3, UR10e and the other arms of :mod:`planning.robot_models`) through ur-rtde: RTDE
control, receive and IO interfaces and the dashboard server.

Motions start asynchronously (``moveJ(q, v, a, True)``, ``moveL(pose, v, a, True)``) and :meth:`URArm.poll`
only reads the state the clients keep up to date in their own threads (the async progress word of the
control script, the joints, the safety mode), so a tick never waits on the robot. A lost link is detected from
``isConnected()`` or an exception and repaired by a background worker that tears the clients down and builds
them again, with back-off, ``robot.reconnect_attempts`` times; after that :meth:`URArm.state` raises an
:class:`~cell.errors.ArmError` with the cause, which ends the run cleanly.

Frames: ``T_base_tcp`` is the TCP in the controller's base frame (the DH base frame of
:mod:`planning.kinematics`); the TCP is set on the controller (``setTcp``) to the gripper's ``d`` along tool z,
so the controller's TCP pose and ours are the same thing. UR poses are axis-angle vectors
``[x, y, z, rx, ry, rz]``.

Connect, in order: the dashboard (the arm's model and software version), the receive interface (a stop that is
already latched on the controller is named here, with what to do, before anything is written), the control
interface (uploads its script), TCP offset and payload; then the kinematic model is chosen (``robot.model``:
``auto`` takes the controller's arm; a configured model that is not the controller's is reported naming both)
and proved: the controller's ``actual_TCP_pose`` against the model's FK at the current joints
(:meth:`URArm.kinematics_check`; :meth:`cell.interfaces.Backend.connect` refuses a run above the limits).

The SDK runs in a child process (:mod:`cell.real.rtde_process`), one per connection: its clients' own threads
have crashed the process hosting them when a controller died (a segmentation fault; ``RTDEIOInterface``'s
destructor aborting on a broken pipe). A crash or a hung call there is a lost link here, repaired like any
other; retiring a connection ends its process.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from cell.config import CellConfig
from cell.errors import ArmError, CellError, ConfigError, DeviceError, LatchedStopError
from cell.interfaces import Arm
from cell.real.rtde_process import SDK_CLASSES, SDKMissing, SDKProcess
from cell.types import MotionProgress, MotionStatus, RobotMode, RobotState, SafetyStatus, check_transform
from planning import kinematics
from planning.kinematics import Kinematics, KinematicsCheck, compare_tcp
from planning.robot_models import UR_MODELS, identify_model, model_named

#: UR robot modes (RTDE ``robot_mode``) -> ours, with the UR name for messages.
UR_ROBOT_MODES: dict[int, tuple[RobotMode, str]] = {
    -1: (RobotMode.DISCONNECTED, "NO_CONTROLLER"), 0: (RobotMode.DISCONNECTED, "DISCONNECTED"),
    1: (RobotMode.POWER_OFF, "CONFIRM_SAFETY"), 2: (RobotMode.POWER_OFF, "BOOTING"),
    3: (RobotMode.POWER_OFF, "POWER_OFF"), 4: (RobotMode.IDLE, "POWER_ON"), 5: (RobotMode.IDLE, "IDLE"),
    6: (RobotMode.IDLE, "BACKDRIVE"), 7: (RobotMode.RUNNING, "RUNNING"), 8: (RobotMode.IDLE, "UPDATING_FIRMWARE"),
}

#: UR safety modes (RTDE ``safety_mode``) -> ours, the UR name and what the operator does about it.
UR_SAFETY_MODES: dict[int, tuple[SafetyStatus, str, str]] = {
    1: (SafetyStatus.NORMAL, "NORMAL", ""),
    2: (SafetyStatus.NORMAL, "REDUCED", "reduced mode (safety plane or input): moves run slower"),
    3: (SafetyStatus.PROTECTIVE_STOP, "PROTECTIVE_STOP",
        "protective stop: the arm hit something or exceeded a safety limit; inspect the cell, then confirm "
        "recovery (the controller refuses to unlock for 5 s after the stop)"),
    4: (SafetyStatus.FAULT, "RECOVERY", "recovery mode: a joint is outside its safety limits; jog it back "
        "with the teach pendant"),
    5: (SafetyStatus.PROTECTIVE_STOP, "SAFEGUARD_STOP", "safeguard stop: a safeguard input (door, light "
        "curtain) is open; close it, then confirm recovery"),
    6: (SafetyStatus.EMERGENCY_STOP, "SYSTEM_EMERGENCY_STOP", "system emergency stop: release the external "
        "emergency stop, power the arm on and restart the run"),
    7: (SafetyStatus.EMERGENCY_STOP, "ROBOT_EMERGENCY_STOP", "emergency stop: release the emergency stop "
        "button, power the arm on and release the brakes (pendant), then restart the run"),
    8: (SafetyStatus.FAULT, "VIOLATION", "safety violation: restart safety from the pendant and check the "
        "safety configuration"),
    9: (SafetyStatus.FAULT, "FAULT", "safety fault: read the pendant's log, restart safety, power on"),
    10: (SafetyStatus.FAULT, "VALIDATE_JOINT_ID", "validate joint ids on the pendant"),
    11: (SafetyStatus.FAULT, "UNDEFINED_SAFETY_MODE", "undefined safety mode: restart the controller"),
    12: (SafetyStatus.PROTECTIVE_STOP, "AUTOMATIC_MODE_SAFEGUARD_STOP", "automatic-mode safeguard stop: "
         "close the safeguard, then confirm recovery"),
    13: (SafetyStatus.PROTECTIVE_STOP, "SYSTEM_THREE_POSITION_ENABLING_STOP", "three-position enabling "
         "stop: release the enabling device, then confirm recovery"),
}
_SAFEGUARD_MODES = (5, 12, 13)
_PROTECTIVE_STOP = 3
_EMERGENCY_MODES = (6, 7)

#: What to do about a stop that is already latched when the cell connects (no run is going yet, so nothing to
#: "confirm": the stop is cleared on the pendant, then the cell is started again).
_LATCHED_ADVICE = {
    "protective": "inspect the cell (what did the arm hit or which limit did it exceed?), then unlock the "
                  "protective stop on the teach pendant (or the dashboard's 'unlock protective stop'; the "
                  "controller accepts it from 5 s after the stop) and start again",
    "safeguard": "close the safeguard (door, light curtain or other safety input) and reset it, then start again",
    "emergency": "release the emergency stop button, then on the teach pendant power the arm on and release the "
                 "brakes, and start again",
}
#: How long a stopped control script with a normal safety mode is watched before it is reported as stopped
#: (host seconds; half of it must also pass in the receive stream's controller time), so that a protective
#: stop is reported by its name rather than as "the control script stopped".
_SCRIPT_STOP_GRACE_S = 0.5

def _retire_all(clients: _Clients | None, wait_s: float = 3.0) -> None:
    """End a connection: its clients are disconnected in their process, which then ends (killed after
    ``wait_s``), in a daemon thread: on a silent link a disconnect can block (a pause handshake nobody answers),
    and that must not hold up the caller beyond ``wait_s``."""
    if clients is None:
        return
    t = threading.Thread(target=clients.process.close, args=(wait_s,), daemon=True, name="ur-retire")
    t.start()
    t.join(wait_s + 1.0)


def pose_to_ur(T_base_tcp: np.ndarray) -> list[float]:
    """A 4x4 pose as the controller's ``[x, y, z, rx, ry, rz]`` (axis-angle, rad)."""
    T = check_transform(T_base_tcp, "T_base_tcp")
    return [*map(float, T[:3, 3]), *map(float, Rotation.from_matrix(T[:3, :3]).as_rotvec())]


def ur_to_pose(p) -> np.ndarray:
    """The controller's ``[x, y, z, rx, ry, rz]`` as a 4x4 ``T_base_tcp``."""
    p = np.asarray(p, dtype=float)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(p[3:6]).as_matrix()
    T[:3, 3] = p[:3]
    return T


@dataclass
class _Clients:
    dashboard: object
    receive: object
    control: object
    io: object
    process: SDKProcess


@dataclass
class _Target:
    kind: str                 # "joint" or "linear"
    value: np.ndarray         # q (6,) or T_base_tcp (4, 4)
    op_before: int            # async operation id before the move was sent
    t_sent: float
    #: (host monotonic, RTDE receive timestamp) when the control script was first seen stopped with the safety
    #: mode still normal: the control and receive interfaces read separate RTDE streams, so the stop that ended
    #: the script can reach the safety mode a few samples later.
    script_stop_seen: tuple[float, float] | None = None


class URArm(Arm):
    """A UR arm (CB3 or e-Series; the models of :mod:`planning.robot_models`) driven through ur-rtde. Construct
    with the cell config; :meth:`connect` opens the four clients (dashboard 29999, script 30003, RTDE 30004) to
    ``cfg.robot.host``."""

    name = "UR arm (ur-rtde)"

    def __init__(self, cfg: CellConfig):
        self.cfg = cfg
        self.rc = cfg.robot
        self.host = cfg.robot.host
        #: The kinematic model: the configured one, or (robot.model = auto) the controller's once connected.
        self._kin: Kinematics = cfg.robot.kinematics()
        if cfg.robot.model != "auto":
            self.name = f"{self._kin.model.name} (ur-rtde)"
        self._check: KinematicsCheck | None = None
        self._mismatch = ""
        self._reported = ""
        #: What connect() wrote to the controller, for the dry run to say.
        self.written: tuple[str, ...] = ()
        self._clients: _Clients | None = None
        self._lock = threading.RLock()
        self._target: _Target | None = None
        self._status = MotionProgress(MotionStatus.IDLE)
        self._last_q = np.asarray(cfg.motion.home_joints, dtype=float)
        self._T_flange_tcp = kinematics.T_flange_tcp(cfg.gripper.d)
        self._link_cause = ""            # why the link is down ("" = up)
        self._reconnect_thread: threading.Thread | None = None
        self._reconnects = 0
        self._fatal: ArmError | None = None
        self._info: dict[str, str] = {"name": self.name, "host": self.host}
        self._closing = False
        # Freshness of the data: the controller's timestamp and when we last saw it change. Commands are not
        # sent on stale data: a command sent into a dead link waits for a handshake that never comes (the SDK
        # waits up to 300 s), and the SDK itself notices a silent link only after its 2.5 s read deadline.
        self._ts_last, self._ts_seen = -1.0, time.monotonic()
        self._stale_s = max(float(cfg.robot.stale_data_s), 5.0 / float(cfg.robot.frequency))

    # -- connection ------------------------------------------------------------------------------------------
    def _missing_sdk(self, why: str) -> DeviceError:
        return DeviceError(f"{self.name}: the ur-rtde SDK is not installed ({why}); install it with "
                           "`pip install -e .[real]`")

    def _check_sdk(self) -> None:
        """The SDK is importable here (it runs in its own process; this names the fix before one starts)."""
        import importlib.util

        for module, _ in SDK_CLASSES.values():
            try:
                found = importlib.util.find_spec(module) is not None
            except (ImportError, ValueError):
                found = False
            if not found:
                raise self._missing_sdk(f"No module named {module!r}")

    def _open(self) -> _Clients:
        """Start an SDK process and build and configure the four clients in it; ArmError naming the host and
        the fix when that fails."""
        self._check_sdk()
        host, freq = self.host, float(self.rc.frequency)
        try:
            proc = SDKProcess()
        except SDKMissing as err:
            raise self._missing_sdk(str(err)) from None
        except (OSError, RuntimeError) as err:
            raise ArmError(f"{self.name}: could not start the ur-rtde process ({err}); check that "
                           f"`{sys.executable} -c 'import rtde_control'` works") from None
        try:
            dash = proc.create("dashboard", host)
            dash.connect()   # 2 s timeout: an unreachable host fails here, fast
            recv = proc.create("receive", host, freq)
            self._refuse_if_not_ready(recv)
            ctrl = proc.create("control", host, freq)
            io = proc.create("io", host)
            c = _Clients(dash, recv, ctrl, io, proc)
            self._configure(c)
            self._read_info(c)
            self._choose_model()
            return c
        except CellError:
            proc.close()
            raise
        except Exception as err:  # noqa: BLE001 - the SDK raises RuntimeError for every network problem
            proc.close()
            raise ArmError(
                f"{self.name}: cannot connect to the controller at {host} ({err}); check that the robot is "
                f"powered on and reachable at robot.host = {host} (ping it), that ports 29999, 30003 and 30004 "
                "are open, and on e-Series that the pendant is in remote control mode") from None

    def _refuse_if_not_ready(self, recv) -> None:
        """A stop latched on the controller (protective, emergency, safeguard) or an arm that is not powered on
        is named here, with what to do, before the control interface writes anything."""
        t_end = time.monotonic() + 1.0
        while float(recv.getTimestamp()) <= 0.0 and time.monotonic() < t_end:
            time.sleep(0.01)   # the first data package
        sm, rm = int(recv.getSafetyMode()), int(recv.getRobotMode())
        if sm not in (1, 2):
            status, name, advice = UR_SAFETY_MODES.get(sm, (SafetyStatus.FAULT, f"safety mode {sm}",
                                                            "read the pendant's log"))
            kind = ("protective" if sm == _PROTECTIVE_STOP else "safeguard" if sm in _SAFEGUARD_MODES
                    else "emergency" if sm in _EMERGENCY_MODES else "")
            what = {"protective": "a protective stop", "safeguard": "a safeguard stop",
                    "emergency": "an emergency stop"}.get(kind, f"safety mode {name}")
            raise LatchedStopError(
                f"{self.name}: the arm at {self.host} is in {what} ({name}), latched before the cell connected; "
                f"{_LATCHED_ADVICE.get(kind, advice)}. Nothing was written to the controller", name)
        if rm != 7:
            mode_name = UR_ROBOT_MODES.get(rm, (None, f"mode {rm}"))[1]
            raise ArmError(f"{self.name}: the arm at {self.host} is not running (robot mode {mode_name}): power it "
                           "on and release the brakes on the teach pendant (or the dashboard's 'power on', "
                           "'brake release'), then start again. Nothing was written to the controller")

    def _configure(self, c: _Clients) -> None:
        tcp = [0.0, 0.0, float(self.cfg.gripper.d), 0.0, 0.0, 0.0]
        if not c.control.setTcp(tcp):
            raise ArmError(f"{self.name}: the controller did not accept the TCP offset {tcp}: "
                           f"{self._why_refused(c)}")
        cog = [float(v) for v in self.rc.payload_cog]
        if not c.control.setPayload(float(self.rc.payload), cog):
            raise ArmError(f"{self.name}: the controller did not accept the payload {self.rc.payload} kg; check "
                           "robot.payload (at most the arm's rated payload)")
        self.written = (f"TCP offset {tcp} (m, rad; setTcp)",
                        f"payload {self.rc.payload:.2f} kg at centre of gravity {cog} m (setPayload)",
                        "control script rtde_control (uploaded and started by ur-rtde's control interface)")

    def _choose_model(self) -> None:
        """The kinematic model: ``robot.model``, or the controller's arm for ``auto``. A configured model that
        is not the controller's is kept (so the dry run can show the deviation) and reported as a mismatch."""
        reported = self._info.get("robot_model", "")
        version = self._info.get("polyscope_version", "")
        try:
            major = int(version.split(".")[0])
        except ValueError:
            major = None
        ident = None if reported.startswith("unavailable") else identify_model(reported, major)
        what = f"'get robot model' = {reported!r}, software {version or 'unknown'}"
        self._reported = f"{ident.label}, {what}" if ident is not None else what
        deltas = self.rc.calibration.deltas() if self.rc.calibration is not None else None
        if self.rc.model == "auto":
            if ident is None:
                raise ConfigError(
                    f"robot.model = \"auto\", but the controller at {self.host} names an arm that is not in the "
                    f"table of known arms ({what}); set robot.model to the arm's key (one of "
                    f"{', '.join(sorted(UR_MODELS))})")
            model, self._mismatch = ident, ""
        else:
            model = model_named(self.rc.model)
            self._mismatch = "" if ident is None or ident.key == model.key else (
                f"robot.model = \"{self.rc.model}\" ({model.label}) but the controller at {self.host} reports a "
                f"{ident.label} ({what}): set robot.model = \"{ident.key}\" or \"auto\"")
        self._kin = Kinematics(model, deltas)
        self.name = f"{model.name} (ur-rtde)"
        self._info["name"] = self.name
        self._info["model"] = (f"{model.label}" + (" from the controller" if self.rc.model == "auto" else
                                                    " (robot.model)"))
        self._info["kinematics"] = ("nominal DH + calibration deltas (robot.calibration)" if self._kin.calibrated
                                    else "nominal DH (no robot.calibration)")

    def _measure_kinematics(self, c: _Clients) -> KinematicsCheck:
        """The controller's TCP (``actual_TCP_pose``, with the TCP offset just set) against the model's FK at the
        current joints."""
        period = 1.0 / float(self.rc.frequency)
        ts0, t_end = float(c.receive.getTimestamp()), time.monotonic() + 1.0
        while float(c.receive.getTimestamp()) < ts0 + 3 * period and time.monotonic() < t_end:
            time.sleep(period / 2)   # data packages computed after the TCP offset was set
        q = self._read_q(c)
        T_ctrl = ur_to_pose(c.receive.getActualTCPPose())
        T_model = self._kin.fk(q) @ self._T_flange_tcp
        chk = compare_tcp(self._kin.model.name, T_model, T_ctrl, calibrated=self._kin.calibrated,
                          reported=self._reported, mismatch=self._mismatch)
        import structlog

        structlog.get_logger("binpick").info(
            "kinematics_check", model=chk.model, deviation_mm=round(chk.deviation_m * 1000, 2),
            deviation_deg=round(math.degrees(chk.deviation_rad), 3), level=chk.level, reported=self._reported)
        return chk

    @property
    def sdk_pid(self) -> int | None:
        """The process id of the connection's SDK process (:mod:`cell.real.rtde_process`); None when down."""
        c = self._clients
        return c.process.pid if c is not None else None

    @property
    def kinematics(self) -> Kinematics:
        return self._kin

    def kinematics_check(self) -> KinematicsCheck | None:
        return self._check

    def release_controller(self) -> str:
        """Stop the control script that connect() started (the dry run leaves nothing running); returns what
        was done."""
        c = self._clients
        if c is None:
            return "nothing to stop (not connected)"
        try:
            c.control.stopScript()
            return "control script stopped again"
        except Exception as err:  # noqa: BLE001
            return f"stopping the control script failed ({err}); stop it on the pendant"

    def _read_info(self, c: _Clients) -> None:
        info = {"name": self.name, "host": self.host}
        for key, call in (("polyscope_version", c.dashboard.polyscopeVersion),
                          ("serial_number", c.dashboard.getSerialNumber),
                          ("robot_model", c.dashboard.getRobotModel)):
            try:
                info[key] = str(call())
            except Exception as err:  # noqa: BLE001 - older PolyScope lacks some queries
                info[key] = f"unavailable ({err})"
        info["controller_version"] = info.get("polyscope_version", "")
        major = info["controller_version"].split(".")[0]
        info["controller"] = {"3": "CB3 (PolyScope 3.x)", "5": "e-Series (PolyScope 5.x)"}.get(
            major, f"PolyScope {major}")
        try:
            from importlib.metadata import version

            info["sdk"] = f"ur-rtde {version('ur-rtde')}"
        except Exception:  # noqa: BLE001 - an install without metadata
            info["sdk"] = "ur-rtde"
        info["tcp_offset_m"] = f"{self.cfg.gripper.d:.4f} along tool z"
        info["payload_kg"] = f"{self.rc.payload:.2f}"
        self._info = info

    def connect(self) -> None:
        if self._clients is not None:
            return
        self._closing = False
        self._clients = self._open()
        self._ts_last, self._ts_seen = -1.0, time.monotonic()
        self._link_cause, self._fatal, self._reconnects = "", None, 0
        self._last_q = self._read_q(self._clients)
        self._check = self._measure_kinematics(self._clients)

    def disconnect(self) -> None:
        self._closing = True
        t = self._reconnect_thread
        if t is not None:
            t.join(timeout=30.0)
        with self._lock:
            c, self._clients = self._clients, None
        if c is None:
            return
        try:
            if self._status.status is MotionStatus.RUNNING and c.control.isConnected():
                c.control.stopJ(float(self.rc.stop_joint_decel), False)
        except Exception:  # noqa: BLE001 - best effort before closing
            pass
        _retire_all(c)

    # -- lost link ---------------------------------------------------------------------------------------------
    def _usable(self) -> _Clients | None:
        """The clients when the link is up; otherwise start (or keep) repairing it and return None. Raises the
        final ArmError once the reconnect attempts are used up."""
        if self._fatal is not None:
            raise ArmError(str(self._fatal))
        c = self._clients
        if c is None:
            if not self._link_cause:
                raise ArmError(f"{self.name}: not connected; call connect() first (or check robot.host)")
            return None
        try:
            up = c.receive.isConnected() and c.control.isConnected()
        except Exception as err:  # noqa: BLE001
            up, why = False, str(err)
        else:
            why = "the RTDE connection closed (no data from the controller)"
        if up:
            return c
        self._link_lost(why)
        return None

    def _link_lost(self, cause: str) -> None:
        with self._lock:
            if self._reconnect_thread is not None and self._reconnect_thread.is_alive():
                return
            if self._clients is None and self._link_cause:
                return
            self._link_cause = cause
            old, self._clients = self._clients, None
            if self._status.status is MotionStatus.RUNNING:
                self._status = MotionProgress(MotionStatus.FAILED, f"connection to {self.host} lost: {cause}")
            self._target = None
            self._reconnect_thread = threading.Thread(target=self._reconnect, args=(old, cause), daemon=True,
                                                      name=f"ur-reconnect-{self.host}")
            self._reconnect_thread.start()

    def _reconnect(self, old: _Clients | None, cause: str) -> None:
        _retire_all(old)
        n = int(self.rc.reconnect_attempts)
        last = "no attempt allowed (robot.reconnect_attempts = 0)"
        for attempt in range(1, n + 1):
            self._reconnects = attempt
            try:
                c = self._open()
            except (ArmError, DeviceError) as err:
                last = str(err)
                time.sleep(float(self.rc.reconnect_backoff_s) * 2 ** (attempt - 1))
                continue
            if self._closing:   # disconnect() was called meanwhile: do not leave live clients behind
                _retire_all(c)
                return
            with self._lock:
                self._clients, self._link_cause = c, ""
                self._ts_last, self._ts_seen = -1.0, time.monotonic()
            return
        self._fatal = ArmError(
            f"{self.name}: lost the connection to the controller at {self.host} ({cause}) and {n} reconnect "
            f"attempts failed (last: {last}); check the network cable and the robot's power, then restart the run")

    # -- reading -----------------------------------------------------------------------------------------------
    @staticmethod
    def _read_q(c: _Clients) -> np.ndarray:
        return np.asarray(c.receive.getActualQ(), dtype=float)

    def _data_age(self, c: _Clients) -> float:
        """Seconds since the controller's data last changed (0 while it streams)."""
        ts, now = float(c.receive.getTimestamp()), time.monotonic()
        if ts != self._ts_last:
            self._ts_last, self._ts_seen = ts, now
        return now - self._ts_seen

    def _stale(self, c: _Clients) -> str:
        """'' while data arrives, else why the link looks dead (the SDK notices only after 2.5 s)."""
        try:
            age = self._data_age(c)
        except Exception as err:  # noqa: BLE001
            return f"the state is unreadable ({err})"
        return f"no data from the controller for {age:.1f} s" if age > self._stale_s else ""

    def _disconnected_state(self, why: str = "") -> RobotState:
        T = self._kin.fk(self._last_q) @ self._T_flange_tcp
        n = int(self.rc.reconnect_attempts)
        return RobotState(joints=self._last_q.copy(), T_base_tcp=T, mode=RobotMode.DISCONNECTED,
                          safety=SafetyStatus.NORMAL,
                          message=f"connection to {self.host} lost ({why or self._link_cause or 'link down'}); "
                                  f"reconnecting (attempt {max(self._reconnects, 1)} of {n})")

    def state(self) -> RobotState:
        c = self._usable()
        if c is None:
            return self._disconnected_state()
        stale = self._stale(c)
        if stale:
            return self._disconnected_state(stale)
        try:
            q = self._read_q(c)
            T = ur_to_pose(c.receive.getActualTCPPose())
            robot_mode = int(c.receive.getRobotMode())
            safety_mode = int(c.receive.getSafetyMode())
        except Exception as err:  # noqa: BLE001 - the SDK raises RuntimeError when the link broke mid-read
            self._link_lost(f"reading the state failed: {err}")
            return self._disconnected_state()
        self._last_q = q
        mode, mode_name = UR_ROBOT_MODES.get(robot_mode, (RobotMode.IDLE, f"mode {robot_mode}"))
        safety, safety_name, advice = UR_SAFETY_MODES.get(
            safety_mode, (SafetyStatus.FAULT, f"safety mode {safety_mode}", "unknown safety mode"))
        message = ""
        if safety is not SafetyStatus.NORMAL or safety_mode != 1:
            message = f"{safety_name}: {advice}"
        elif mode is not RobotMode.RUNNING:
            message = f"robot mode {mode_name}: power the arm on and release the brakes"
        return RobotState(joints=q, T_base_tcp=T, mode=mode, safety=safety, message=message)

    def reconnecting(self) -> bool:
        """A DISCONNECTED state is always being repaired (a silent link first, then the reconnect thread) until
        the attempts run out."""
        return self._fatal is None and not self._closing

    def info(self) -> dict[str, str]:
        return dict(self._info)

    # -- motions -----------------------------------------------------------------------------------------------
    def _fail(self, why: str) -> None:
        self._target = None
        self._status = MotionProgress(MotionStatus.FAILED, why)

    def _why_refused(self, c: _Clients) -> str:
        try:
            sm = int(c.receive.getSafetyMode())
            if sm != 1 and sm != 2:
                name, advice = UR_SAFETY_MODES.get(sm, (None, f"safety mode {sm}", ""))[1:]
                return f"{name}: {advice}"
            if not c.control.isProgramRunning():
                return ("the control script is not running on the controller (a program error, or another "
                        "program was started); recover() uploads it again")
        except Exception as err:  # noqa: BLE001
            return f"the controller could not be read ({err})"
        return "the controller did not acknowledge the command"

    def _start(self, kind: str, value: np.ndarray, send) -> None:
        try:
            c = self._usable()
        except ArmError as err:   # a move never raises: it fails, with the reason
            return self._fail(str(err))
        if c is None:
            return self._fail(f"not connected to {self.host} ({self._link_cause}); reconnecting")
        stale = self._stale(c)
        if stale:
            return self._fail(f"{kind} move not sent: {stale} (link to {self.host} down?)")
        try:
            op_before = int(c.control.getAsyncOperationProgressEx().operationId())
            ok = bool(send(c))
        except Exception as err:  # noqa: BLE001
            self._link_lost(f"sending the move failed: {err}")
            return self._fail(f"connection to {self.host} lost while sending the move: {err}")
        if not ok:
            return self._fail(f"{kind} move refused by the controller: {self._why_refused(c)}")
        self._target = _Target(kind, value, op_before, time.monotonic())
        self._status = MotionProgress(MotionStatus.RUNNING, kind)

    def move_joints(self, q: np.ndarray, speed: float, accel: float) -> None:
        q = np.asarray(q, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            return self._fail(f"joint target must be 6 finite angles (rad), got {q!r}")
        v = float(np.clip(speed, 1e-3, self.rc.max_joint_speed))
        a = float(np.clip(accel, 1e-3, self.rc.max_joint_accel))
        self._start("joint", q.copy(), lambda c: c.control.moveJ(q.tolist(), v, a, True))

    def move_linear(self, T_base_tcp: np.ndarray, speed: float, accel: float) -> None:
        try:
            pose = pose_to_ur(T_base_tcp)
        except Exception as err:  # noqa: BLE001 - InputError from check_transform
            return self._fail(f"linear target: {err}")
        v = float(np.clip(speed, 1e-3, self.rc.max_linear_speed))
        a = float(np.clip(accel, 1e-3, self.rc.max_linear_accel))
        T = np.asarray(T_base_tcp, dtype=float).copy()
        self._start("linear", T, lambda c: c.control.moveL(pose, v, a, True))

    def _reached(self, c: _Clients, tgt: _Target) -> tuple[bool, str]:
        if tgt.kind == "joint":
            err = np.abs(self._read_q(c) - tgt.value)
            j = int(np.argmax(err))
            ok = float(err[j]) <= self.rc.joint_tolerance
            return ok, f"joint {j + 1} ended {err[j]:.4f} rad from its target"
        T = ur_to_pose(c.receive.getActualTCPPose())
        dp = float(np.linalg.norm(T[:3, 3] - tgt.value[:3, 3]))
        dr = float(Rotation.from_matrix(T[:3, :3].T @ tgt.value[:3, :3]).magnitude())
        ok = dp <= self.rc.position_tolerance and dr <= 10 * self.rc.joint_tolerance
        return ok, f"the TCP ended {dp * 1000:.1f} mm / {math.degrees(dr):.2f} deg from its target"

    def poll(self) -> MotionProgress:
        tgt = self._target
        if tgt is None or self._status.status is not MotionStatus.RUNNING:
            return self._status
        try:
            c = self._usable()
        except ArmError as err:
            self._fail(str(err))
            return self._status
        if c is None:
            self._fail(f"connection to {self.host} lost during the move ({self._link_cause})")
            return self._status
        try:
            sm = int(c.receive.getSafetyMode())
            if sm not in (1, 2):
                _, name, advice = UR_SAFETY_MODES.get(sm, (None, f"safety mode {sm}", ""))
                self._fail(f"{name} during the {tgt.kind} move: {advice}")
                return self._status
            st = c.control.getAsyncOperationProgressEx()
            running = bool(st.isAsyncOperationRunning())
            op = int(st.operationId())
            if running:
                return self._status
            if op == tgt.op_before:   # the controller has not reported the move yet
                if time.monotonic() - tgt.t_sent < 1.0:
                    return self._status
                self._fail(f"the controller never started the {tgt.kind} move: {self._why_refused(c)}")
                return self._status
            if not c.control.isProgramRunning():
                now, ts = time.monotonic(), float(c.receive.getTimestamp())
                if tgt.script_stop_seen is None:
                    tgt.script_stop_seen = (now, ts)
                t0, ts0 = tgt.script_stop_seen
                waited = now - t0
                if waited < _SCRIPT_STOP_GRACE_S or (ts - ts0 < _SCRIPT_STOP_GRACE_S / 2
                                                     and waited < 4 * _SCRIPT_STOP_GRACE_S):
                    return self._status   # the receive stream may not show the safety stop yet
                self._fail(f"the {tgt.kind} move ended with the control script stopped: {self._why_refused(c)}")
                return self._status
            ok, detail = self._reached(c, tgt)
        except Exception as err:  # noqa: BLE001
            self._link_lost(f"polling the move failed: {err}")
            self._fail(f"connection to {self.host} lost during the move: {err}")
            return self._status
        self._target = None
        self._status = (MotionProgress(MotionStatus.SUCCEEDED) if ok
                        else MotionProgress(MotionStatus.FAILED, f"{tgt.kind} move stopped short: {detail}"))
        return self._status

    def stop(self) -> None:
        """Stop the motion this arm started, if it still runs; nothing is sent to an arm that is still."""
        tgt = self._target
        if tgt is None and self._status.status is not MotionStatus.RUNNING:
            return
        c = self._clients
        if c is None or self._stale(c):   # nothing reaches a silent controller; do not wait on it
            if self._status.status is MotionStatus.RUNNING:
                self._fail("stop not sent: the link to the controller is down (it finishes its move alone)")
            self._target = None
            return
        try:
            if tgt is not None and tgt.kind == "linear":
                c.control.stopL(float(self.rc.stop_linear_decel), True)
            else:
                c.control.stopJ(float(self.rc.stop_joint_decel), True)
        except Exception as err:  # noqa: BLE001
            self._link_lost(f"stopping failed: {err}")
        if self._status.status is MotionStatus.RUNNING:
            self._fail("stopped")
        self._target = None

    # -- protective stop recovery --------------------------------------------------------------------------
    def recover(self) -> None:
        """The protective-stop path: close the safety popup, ``unlock protective stop`` (the controller refuses
        it for 5 s after the stop: ArmError, call again later), wait for NORMAL, upload the control script
        again (reconnect if that fails). Emergency stops and faults are refused with what to do."""
        c = self._usable()
        if c is None:
            raise ArmError(f"{self.name}: cannot recover while the connection to {self.host} is down "
                           f"({self._link_cause}); wait for the reconnect")
        sm = int(c.receive.getSafetyMode())
        status, name, advice = UR_SAFETY_MODES.get(sm, (SafetyStatus.FAULT, f"safety mode {sm}", ""))
        if status is SafetyStatus.EMERGENCY_STOP or status is SafetyStatus.FAULT:
            raise ArmError(f"{self.name}: {name} cannot be cleared from software: {advice}")
        if sm in _SAFEGUARD_MODES:
            raise ArmError(f"{self.name}: {name} is still active: {advice}; it clears by itself once the "
                           "safeguard is reset")
        deadline = time.monotonic() + float(self.rc.recover_timeout_s)
        if sm == _PROTECTIVE_STOP:
            try:
                c.dashboard.closeSafetyPopup()
                c.dashboard.unlockProtectiveStop()
            except Exception as err:  # noqa: BLE001 - RuntimeError with the controller's reply
                raise ArmError(f"{self.name}: the controller refused to unlock the protective stop ({err}); it "
                               "accepts 5 s after the stop: wait, then confirm recovery again") from None
            while int(c.receive.getSafetyMode()) not in (1, 2):
                if time.monotonic() > deadline:
                    raise ArmError(f"{self.name}: the protective stop was unlocked but the safety mode did not "
                                   f"return to NORMAL within {self.rc.recover_timeout_s:.0f} s; check the pendant")
                time.sleep(0.02)
        if not c.control.isProgramRunning():
            self._restart_script(c, deadline)
        self._target = None
        self._status = MotionProgress(MotionStatus.IDLE)

    def _restart_script(self, c: _Clients, deadline: float) -> None:
        try:
            c.control.reuploadScript()
        except Exception:  # noqa: BLE001 - fall through to the reconnect below
            pass
        t_end = min(deadline, time.monotonic() + 5.0)
        while time.monotonic() < t_end:
            if c.control.isProgramRunning():
                self._configure(c)   # the new script starts with the default TCP and payload
                return
            time.sleep(0.02)
        # The script did not come back: build the clients again (the control interface uploads it on connect).
        with self._lock:
            self._clients = None
        _retire_all(c)
        self._clients = self._open()

    # -- tool IO (for cell/real/io_gripper.py) ------------------------------------------------------------
    def set_tool_output(self, n: int, level: bool) -> None:
        """Set tool digital output ``n`` (0 or 1). DeviceError when the link is down."""
        c = self._usable()
        if c is None:
            raise ArmError(f"{self.name}: cannot set tool output {n}: connection to {self.host} lost "
                           f"({self._link_cause})")
        try:
            ok = c.io.setToolDigitalOut(int(n), bool(level))
        except Exception as err:  # noqa: BLE001
            self._link_lost(f"setting tool output {n} failed: {err}")
            raise ArmError(f"{self.name}: setting tool output {n} failed ({err}); the link is being "
                           "repaired") from None
        if not ok:
            raise ArmError(f"{self.name}: the controller did not take tool output {n}; check the tool IO "
                           "configuration on the pendant (tool output voltage, 'controlled by: user')")

    def tool_output(self, n: int) -> bool:
        """Level of tool digital output ``n`` as the controller reports it."""
        c = self._usable()
        if c is None:
            raise ArmError(f"{self.name}: tool outputs unreadable: connection to {self.host} lost")
        return bool((int(c.receive.getActualDigitalOutputBits()) >> (16 + int(n))) & 1)

    def tool_input(self, n: int) -> bool:
        """Level of tool digital input ``n`` (bits 16-17 of ``actual_digital_input_bits``)."""
        c = self._usable()
        if c is None:
            raise ArmError(f"{self.name}: tool inputs unreadable: connection to {self.host} lost")
        return bool(c.receive.getDigitalInState(16 + int(n)))
