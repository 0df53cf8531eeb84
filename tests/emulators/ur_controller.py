"""A UR controller emulator that the unmodified ur-rtde clients (RTDEControlInterface, RTDEReceiveInterface,
RTDEIOInterface, DashboardClient) connect to. A test double, not URSim: it speaks the public wire protocols and
moves a kinematic UR10, nothing more.

Ports (on one loopback address per test, e.g. 127.0.0.23; ur-rtde has no port arguments):

- **30004 RTDE** (protocol version 2): ``V`` protocol version, ``v`` controller version, ``O`` output recipe
  (frequency + names -> recipe id + types, ``NOT_FOUND`` for unknown names), ``I`` input recipes, ``S`` start /
  ``P`` pause, ``U`` data packages both ways. Output packages are streamed at the rate each client asked for.
- **29999 dashboard**: the line protocol, with the reply strings the client checks ("Stopped",
  "Protective stop releasing" ...), the 5 s rule of ``unlock protective stop``, serial number, model, versions.
- **30003 script**: accepts what is sent; a complete ``def rtde_control(): ... end`` program starts the
  emulation of *that script's register protocol*. URScript itself is never interpreted. The uploaded text is
  kept, so a test can check that the command ids emulated here are the ones in the installed client's script.

The register protocol of ur-rtde's control script (read from the script the client uploads): the script's main
loop runs every 2 ms (``sync()``); ``input_int_register_0`` holds the command id, ``input_int_register_1`` the
async flag, the input double registers the arguments; ``output_int_register_0`` is the handshake (1 ready for a
command, 2 done with it), ``output_int_register_1`` a boolean result (``is_steady``), ``output_int_register_2``
the async progress word (bit 15 running, bits 16-23 write count, bits 24-30 operation id).

Motion: ``movej`` interpolates joints on a synchronised trapezoid; ``movel`` moves the TCP on a straight line
(slerped orientation) through the emulator's own inverse kinematics; ``stopj``/``stopl`` decelerate along the
current path.

Kinematics: the emulated arm has kinematics of its own (:class:`EmulatedArm`: UR's published DH tables written
out here, independently of the cell's ``planning.kinematics``, optional calibration deltas, Newton IK), so a cell
that computes with another arm's model sees its TCP disagree with the controller's ``actual_TCP_pose``. The arm
is chosen by ``robot`` ("ur10" CB3, "ur10e", "ur5e", "ur16e", "ur20"); the emulator reports it as a controller does:
``get robot model`` answers the family ("UR10" on a UR10 and a UR10e alike) and the software version's major
number the generation (3 CB3, 5 e-Series).

Pendant: a stop stays latched until it is cleared as on a real pendant, and the emulator can start in one
(``start_safety`` = "protective", "emergency" or "safeguard"): a protective stop until ``unlock protective stop``
(5 s after it), an emergency stop until the button is released (:meth:`URControllerEmulator.release_emergency_stop`)
and the arm powered on and its brakes released (dashboard ``power on``, ``brake release``), a safeguard stop
until the safeguard is reset (:meth:`URControllerEmulator.reset_safeguard`). While one is latched no control
script starts. Everything runs in real time in its own process (the pybind11 constructors hold the
GIL while they wait for the handshake, so an emulator in the test process would deadlock).

Fault hooks (:class:`URControllerEmulator`): protective stop (optionally once a move is under way), emergency
stop, safeguard stop, a dropped RTDE link (the emulator goes silent and refuses connections for a while, like a
pulled cable; ``permanent=True`` for a dead controller), tool digital inputs.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import re
import select
import socket
import struct
import threading
import time
from dataclasses import dataclass, field

import numpy as np

RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT = 30004, 29999, 30003

# RTDE package types.
_V, _v, _O, _I, _S, _P, _U = b"V", b"v", b"O", b"I", b"S", b"P", b"U"

# UR robot modes, safety modes, runtime states (RTDE guide / ur-rtde enums).
ROBOT_MODE_POWER_OFF, ROBOT_MODE_IDLE, ROBOT_MODE_RUNNING = 3, 5, 7
SAFETY_NORMAL, SAFETY_PROTECTIVE_STOP, SAFETY_SAFEGUARD_STOP, SAFETY_ROBOT_EMERGENCY_STOP = 1, 3, 5, 7
SAFETY_NAMES = {1: "NORMAL", 3: "PROTECTIVE_STOP", 5: "SAFEGUARD_STOP", 7: "ROBOT_EMERGENCY_STOP"}
RUNTIME_STOPPED, RUNTIME_PLAYING = 1, 2
# safety_status_bits
BIT_NORMAL, BIT_PROTECTIVE, BIT_SAFEGUARD, BIT_ROBOT_ESTOP, BIT_ESTOP = 0, 2, 4, 6, 7
_START_SAFETY = {"normal": SAFETY_NORMAL, "protective": SAFETY_PROTECTIVE_STOP, "safeguard": SAFETY_SAFEGUARD_STOP,
                 "emergency": SAFETY_ROBOT_EMERGENCY_STOP}

# Command ids of ur-rtde's rtde_control.script that this emulator implements, with the textmsg the script
# prints for each (used to check the uploaded script really maps these ids to these commands).
COMMANDS = {1: "movej", 2: "movej_ik", 3: "movel", 4: "movel_fk", 17: "set_payload", 29: "set_tcp",
            31: "protective_stop", 33: "stopl", 34: "stopj", 35: "set_watchdog", 47: "is_steady"}
_REALTIME_COMMANDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}   # processed and re-armed every cycle by the script
_STOP_SCRIPT = 255

_SCALAR_TYPES = {"DOUBLE": ">d", "UINT64": ">Q", "UINT32": ">I", "INT32": ">i", "UINT8": ">B", "BOOL": ">?",
                 "VECTOR6D": ">6d", "VECTOR3D": ">3d", "VECTOR6INT32": ">6i", "VECTOR6UINT32": ">6I"}

_VARIABLES = {
    "timestamp": "DOUBLE", "target_q": "VECTOR6D", "target_qd": "VECTOR6D", "target_qdd": "VECTOR6D",
    "target_current": "VECTOR6D", "target_moment": "VECTOR6D", "actual_q": "VECTOR6D", "actual_qd": "VECTOR6D",
    "actual_qdd": "VECTOR6D", "actual_current": "VECTOR6D", "actual_current_window": "VECTOR6D",
    "actual_moment": "VECTOR6D", "joint_control_output": "VECTOR6D", "actual_TCP_pose": "VECTOR6D",
    "actual_TCP_speed": "VECTOR6D", "actual_TCP_force": "VECTOR6D", "target_TCP_pose": "VECTOR6D",
    "target_TCP_speed": "VECTOR6D", "actual_digital_input_bits": "UINT64", "joint_temperatures": "VECTOR6D",
    "actual_execution_time": "DOUBLE", "robot_mode": "INT32", "joint_mode": "VECTOR6INT32",
    "safety_mode": "INT32", "safety_status": "INT32", "actual_tool_accelerometer": "VECTOR3D",
    "speed_scaling": "DOUBLE", "target_speed_fraction": "DOUBLE", "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE", "actual_robot_voltage": "DOUBLE", "actual_robot_current": "DOUBLE",
    "actual_joint_voltage": "VECTOR6D", "actual_digital_output_bits": "UINT64", "runtime_state": "UINT32",
    "elbow_position": "VECTOR3D", "elbow_velocity": "VECTOR3D", "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32", "analog_io_types": "UINT32", "standard_analog_input0": "DOUBLE",
    "standard_analog_input1": "DOUBLE", "standard_analog_output0": "DOUBLE", "standard_analog_output1": "DOUBLE",
    "io_current": "DOUBLE", "tool_mode": "UINT32", "tool_analog_input_types": "UINT32",
    "tool_analog_input0": "DOUBLE", "tool_analog_input1": "DOUBLE", "tool_output_voltage": "INT32",
    "tool_output_current": "DOUBLE", "tool_temperature": "DOUBLE", "tcp_force_scalar": "DOUBLE",
    "output_bit_registers0_to_31": "UINT32", "output_bit_registers32_to_63": "UINT32",
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
    "payload": "DOUBLE", "payload_cog": "VECTOR3D", "payload_inertia": "VECTOR6D", "script_control_line": "UINT32",
    "ft_raw_wrench": "VECTOR6D", "joint_position_deviation_ratio": "DOUBLE", "collision_detection_ratio": "DOUBLE",
    "tool_output_mode": "UINT8", "tool_digital_output0_mode": "UINT8", "tool_digital_output1_mode": "UINT8",
    # inputs
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
    "external_force_torque": "VECTOR6D",
}
_REGISTER = re.compile(r"^(input|output)_(int|double|bit)_register_(\d+)$")


def variable_type(name: str) -> str | None:
    """The RTDE type of a variable name, or None when the controller does not know it (-> ``NOT_FOUND``)."""
    if name in _VARIABLES:
        return _VARIABLES[name]
    m = _REGISTER.match(name)
    if m and int(m.group(3)) < (64 if m.group(2) == "bit" else 48):
        return {"int": "INT32", "double": "DOUBLE", "bit": "BOOL"}[m.group(2)]
    return None


# --------------------------------------------------------------------------------------------------------------
# The emulated arm's kinematics (its own: nothing here comes from the cell's planning package)

#: Universal Robots' published DH parameters, per arm: (answer to `get robot model`, generation,
#: d1, a2, a3, d4, d5, d6); every arm has a1 = d2 = d3 = a4 = a5 = a6 = 0 and alpha = (90, 0, 0, 90, -90, 0) deg.
EMULATED_ARMS: dict[str, tuple[str, str, float, float, float, float, float, float]] = {
    "ur10":  ("UR10", "CB3",      0.1273, -0.612,  -0.5723,  0.163941, 0.1157,  0.0922),
    "ur10e": ("UR10", "e-Series", 0.1807, -0.6127, -0.57155, 0.17415,  0.11985, 0.11655),
    "ur5e":  ("UR5",  "e-Series", 0.1625, -0.425,  -0.3922,  0.1333,   0.0997,  0.0996),
    "ur16e": ("UR16", "e-Series", 0.1807, -0.4784, -0.36,    0.17415,  0.11985, 0.11655),
    "ur20":  ("UR20", "e-Series", 0.2363, -0.862,  -0.7287,  0.201,    0.1593,  0.1543),
}
_DEFAULT_VERSION = {"CB3": ((3, 15, 7, 106331), "URSoftware 3.15.7.106331 (Sep 21 2021)"),
                    "e-Series": ((5, 11, 1, 108318), "URSoftware 5.11.1.108318 (Jun 24 2021)")}


class EmulatedArm:
    """Forward kinematics of the emulated arm as its controller computes it, ``deltas`` being the factory
    calibration ({"a": 6 m, "d": 6 m, "alpha": 6 rad, "theta": 6 rad}, each optional), and a Newton inverse."""

    def __init__(self, robot: str, deltas: dict | None = None):
        if robot not in EMULATED_ARMS:
            raise ValueError(f"emulated robot {robot!r}: one of {', '.join(EMULATED_ARMS)}")
        self.robot = robot
        family, self.generation, d1, a2, a3, d4, d5, d6 = EMULATED_ARMS[robot]
        self.family = family
        dl = {k: np.asarray((deltas or {}).get(k, np.zeros(6)), float) for k in ("a", "d", "alpha", "theta")}
        half = math.pi / 2
        self.link_d = np.array([d1, 0.0, 0.0, d4, d5, d6]) + dl["d"]
        self.link_a = np.array([0.0, a2, a3, 0.0, 0.0, 0.0]) + dl["a"]
        self.link_alpha = np.array([half, 0.0, 0.0, half, -half, 0.0]) + dl["alpha"]
        self.theta0 = dl["theta"]
        self._ca, self._sa = np.cos(self.link_alpha), np.sin(self.link_alpha)

    def frames(self, q) -> list[np.ndarray]:
        """Rotation and origin of every joint frame: [(R_0, p_0) ... (R_6, p_6)] in the base frame."""
        R, p = np.eye(3), np.zeros(3)
        out = [(R, p)]
        th = np.asarray(q, float) + self.theta0
        for i in range(6):
            c, s_ = math.cos(th[i]), math.sin(th[i])
            ca, sa = self._ca[i], self._sa[i]
            # this link: turn theta about z, slide d along z, slide a along the new x, twist alpha about it
            local = np.array([[c, -s_ * ca, s_ * sa], [s_, c * ca, -c * sa], [0.0, sa, ca]])
            p = p + R @ np.array([self.link_a[i] * c, self.link_a[i] * s_, self.link_d[i]])
            R = R @ local
            out.append((R, p))
        return out

    def fk(self, q) -> np.ndarray:
        R, p = self.frames(q)[-1]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        return T

    def ik(self, T_base_flange: np.ndarray, q_seed, iterations: int = 60) -> np.ndarray | None:
        """Joints near ``q_seed`` that put the flange at ``T_base_flange`` (within 1e-9), or None."""
        from scipy.spatial.transform import Rotation

        q = np.asarray(q_seed, float).copy()
        Rt, pt = T_base_flange[:3, :3], T_base_flange[:3, 3]
        for _ in range(iterations):
            fr = self.frames(q)
            R6, p6 = fr[-1]
            err = np.concatenate([pt - p6, Rotation.from_matrix(Rt @ R6.T).as_rotvec()])
            if float(np.max(np.abs(err))) < 1e-11:
                return q
            J = np.zeros((6, 6))
            for i in range(6):
                z = fr[i][0][:, 2]
                J[:3, i] = np.cross(z, p6 - fr[i][1])
                J[3:, i] = z
            q = q + J.T @ np.linalg.solve(J @ J.T + 1e-8 * np.eye(6), err)
        R6, p6 = self.frames(q)[-1]
        ok = (np.linalg.norm(pt - p6) < 1e-9
              and np.linalg.norm(Rotation.from_matrix(Rt @ R6.T).as_rotvec()) < 1e-9)
        return q if ok else None


# --------------------------------------------------------------------------------------------------------------
# Motion


def _pose_vec(T: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return [*map(float, T[:3, 3]), *map(float, Rotation.from_matrix(T[:3, :3]).as_rotvec())]


def _pose_mat(p) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.asarray(p[3:6], float)).as_matrix()
    T[:3, 3] = p[:3]
    return T


@dataclass
class _Profile:
    """Rest-to-rest trapezoid over a path of length ``D`` (rad or m), optionally cut by a stop ramp."""

    D: float
    v: float
    a: float
    t0: float
    stop: tuple[float, float, float, float] | None = None   # (t_stop, d_stop, v_stop, decel)

    def __post_init__(self) -> None:
        D, v, a = self.D, max(self.v, 1e-6), max(self.a, 1e-6)
        if D <= v * v / a:
            self.ta = math.sqrt(D / a)
            self.vp = a * self.ta
            self.T = 2 * self.ta
        else:
            self.ta, self.vp = v / a, v
            self.T = D / v + v / a
        self.a = a

    def dist_speed(self, t: float) -> tuple[float, float]:
        if self.stop is not None and t >= self.stop[0]:
            ts, ds, vs, ad = self.stop
            tau = min(t - ts, vs / ad if ad > 0 else 0.0)
            return min(ds + vs * tau - 0.5 * ad * tau * tau, self.D), max(vs - ad * tau, 0.0)
        tau = min(max(t - self.t0, 0.0), self.T)
        a, ta, T = self.a, self.ta, self.T
        if tau < ta:
            return 0.5 * a * tau * tau, a * tau
        if tau > T - ta:
            r = T - tau
            return self.D - 0.5 * a * r * r, a * r
        return 0.5 * a * ta * ta + self.vp * (tau - ta), self.vp

    def end_time(self) -> float:
        if self.stop is not None:
            ts, _, vs, ad = self.stop
            return ts + (vs / ad if ad > 0 else 0.0)
        return self.t0 + self.T


@dataclass
class _Move:
    kind: str                  # "joint" or "linear"
    q0: np.ndarray
    q1: np.ndarray
    profile: _Profile
    u_grid: np.ndarray | None = None   # linear: path parameter grid and its IK solutions
    q_grid: np.ndarray | None = None

    def q_at(self, t: float) -> np.ndarray:
        d, _ = self.profile.dist_speed(t)
        u = 1.0 if self.profile.D <= 1e-12 else min(max(d / self.profile.D, 0.0), 1.0)
        if self.kind == "joint":
            return self.q0 + u * (self.q1 - self.q0)
        return np.array([np.interp(u, self.u_grid, self.q_grid[:, j]) for j in range(6)])

    def done(self, t: float) -> bool:
        return t >= self.profile.end_time()


# --------------------------------------------------------------------------------------------------------------
# The controller (runs in the emulator process)


@dataclass
class EmulatorOptions:
    #: The emulated arm (a key of :data:`EMULATED_ARMS`) and its calibration deltas (see :class:`EmulatedArm`).
    robot: str = "ur10e"
    dh_deltas: dict | None = None
    #: Controller software: default the generation's (CB3 3.15.7, e-Series 5.11.1).
    version: tuple[int, int, int, int] | None = None
    polyscope: str | None = None
    serial: str = "20185500123"
    #: The answer to `get robot model`; default the arm's family ("UR10" for a UR10 and a UR10e).
    model: str | None = None
    #: The pendant at start: "normal", or a stop already latched: "protective", "emergency", "safeguard".
    start_safety: str = "normal"
    q_start: tuple[float, ...] = (1.571, -1.5, 1.5, -1.571, -1.571, 0.0)
    unlock_delay_s: float = 5.0
    remote_control: bool = True
    #: A stop's safety mode reaches the data packages this long after the stop halted the script (seconds):
    #: ur-rtde's control and receive interfaces read separate RTDE streams, which can disagree for a few samples.
    safety_report_lag_s: float = 0.0

    def __post_init__(self) -> None:
        if self.robot not in EMULATED_ARMS:
            raise ValueError(f"emulated robot {self.robot!r}: one of {', '.join(EMULATED_ARMS)}")
        if self.start_safety not in _START_SAFETY:
            raise ValueError(f"start_safety {self.start_safety!r}: one of {', '.join(_START_SAFETY)}")
        family, gen = EMULATED_ARMS[self.robot][:2]
        version, polyscope = _DEFAULT_VERSION[gen]
        if self.version is None:
            self.version = version
        if self.polyscope is None:
            self.polyscope = (polyscope if self.version == version else
                              "URSoftware " + ".".join(str(v) for v in self.version))
        if self.model is None:
            self.model = family


@dataclass
class _Conn:
    sock: socket.socket
    recipes_in: dict[int, list[tuple[str, str]]] = field(default_factory=dict)
    out_names: list[tuple[str, str]] = field(default_factory=list)
    out_period: float = 0.008
    started: bool = False
    lock: threading.Lock = field(default_factory=threading.Lock)


class _Controller:
    def __init__(self, host: str, opts: EmulatorOptions):
        self.kin = EmulatedArm(opts.robot, opts.dh_deltas)
        self.host, self.opts = host, opts
        self.lock = threading.RLock()
        self.t_boot = time.monotonic()
        self.q = np.asarray(opts.q_start, float)
        self.move: _Move | None = None
        self.tcp = np.eye(4)
        self.payload, self.payload_cog = 0.0, [0.0, 0.0, 0.0]
        self.robot_mode, self.safety_mode = ROBOT_MODE_RUNNING, _START_SAFETY[opts.start_safety]
        self.safety_since = 0.0 if self.safety_mode == SAFETY_NORMAL else time.monotonic()
        self.estop_pressed = self.safety_mode == SAFETY_ROBOT_EMERGENCY_STOP   # the button, until released
        if self.estop_pressed:
            self.robot_mode = ROBOT_MODE_POWER_OFF
        self.runtime = RUNTIME_STOPPED
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.digital_in = 0
        self.digital_out = 0
        self.executing = False
        self.pending_sync: str | None = None      # a synchronous move: "done" is signalled when it ends
        self.async_wr, self.async_id, self.async_running = 0, 0, False
        self.scripts: list[str] = []
        self.log: list[str] = []
        self.script_problems: list[str] = []
        self.protective_on_move = ""
        self.silent_until = 0.0
        self.dead = False
        self.conns: list[_Conn] = []
        self.stop_event = threading.Event()
        self.snapshot = self._snap(time.monotonic())
        self._snap_t = time.monotonic()

    # -- state -----------------------------------------------------------------------------------------------
    def _q_now(self, t: float) -> np.ndarray:
        return self.move.q_at(t) if self.move is not None else self.q

    def _snap(self, t: float) -> dict:
        q = self._q_now(t)
        qd = np.zeros(6) if self.move is None else (self.move.q_at(t + 0.002) - q) / 0.002
        T = self.kin.fk(q) @ self.tcp
        T2 = self.kin.fk(q + 0.002 * qd) @ self.tcp
        tcp_speed = [*((T2[:3, 3] - T[:3, 3]) / 0.002), 0.0, 0.0, 0.0]
        sm = self.safety_mode
        if sm != SAFETY_NORMAL and t < self.safety_since + self.opts.safety_report_lag_s:
            sm = SAFETY_NORMAL   # the stop has halted the script, its safety mode is not in the stream yet
        bits = 1 << BIT_NORMAL if sm == SAFETY_NORMAL else 0
        if sm == SAFETY_PROTECTIVE_STOP:
            bits |= 1 << BIT_PROTECTIVE
        if sm == SAFETY_SAFEGUARD_STOP:
            bits |= 1 << BIT_SAFEGUARD
        if sm == SAFETY_ROBOT_EMERGENCY_STOP:
            bits |= (1 << BIT_ROBOT_ESTOP) | (1 << BIT_ESTOP)
        status = (1 if self.robot_mode == ROBOT_MODE_RUNNING else 0) | (2 if self.runtime == RUNTIME_PLAYING else 0)
        return {"timestamp": t - self.t_boot, "q": q, "qd": qd, "tcp": _pose_vec(T), "tcp_speed": tcp_speed,
                "robot_mode": self.robot_mode, "safety_mode": sm, "safety_bits": bits,
                "runtime": self.runtime, "status_bits": status, "out_int": list(self.out_int),
                "out_double": list(self.out_double), "din": self.digital_in, "dout": self.digital_out,
                "payload": self.payload, "cog": list(self.payload_cog)}

    def value(self, snap: dict, name: str):
        simple = snap.get("_values")
        if simple is None:
            simple = snap["_values"] = self._values(snap)
        if name in simple:
            return simple[name]
        m = _REGISTER.match(name)
        if m and m.group(1) == "output":
            i = int(m.group(3))
            return {"int": snap["out_int"], "double": snap["out_double"]}.get(m.group(2), [0] * 64)[i]
        typ = variable_type(name)
        if typ is None:
            return 0
        fmt = _SCALAR_TYPES[typ]
        n = int(fmt[1]) if fmt[1].isdigit() else 1
        return [0] * n if n > 1 else 0

    @staticmethod
    def _values(snap: dict) -> dict:
        q = snap["q"]
        return {
            "timestamp": snap["timestamp"], "target_q": q, "actual_q": q, "target_qd": snap["qd"],
            "actual_qd": snap["qd"], "actual_TCP_pose": snap["tcp"], "target_TCP_pose": snap["tcp"],
            "actual_TCP_speed": snap["tcp_speed"], "target_TCP_speed": snap["tcp_speed"],
            "robot_mode": snap["robot_mode"], "safety_mode": snap["safety_mode"],
            "safety_status": snap["safety_mode"], "safety_status_bits": snap["safety_bits"],
            "runtime_state": snap["runtime"], "robot_status_bits": snap["status_bits"],
            "actual_digital_input_bits": snap["din"], "actual_digital_output_bits": snap["dout"],
            "speed_scaling": 1.0, "target_speed_fraction": 1.0, "payload": snap["payload"],
            "payload_cog": snap["cog"], "actual_main_voltage": 48.0, "actual_robot_voltage": 48.0,
            "joint_temperatures": [30.0] * 6, "actual_joint_voltage": [48.0] * 6,
            "joint_mode": [253] * 6, "tool_output_voltage": 24, "tool_temperature": 30.0,
        }

    # -- script register protocol ----------------------------------------------------------------------------
    def _write_async(self, value: int) -> None:
        self.async_wr = (self.async_wr + 1) % 128
        if value == 0:
            self.async_id = (self.async_id + 1) % 128
        reg = self.async_wr * 65536 + self.async_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self.async_running = value >= 0
        self.out_int[2] = reg

    def _finish_move(self, t: float) -> None:
        if self.move is not None:
            self.q = self.move.q_at(t)
            self.move = None
        if self.async_running:
            self._write_async(-1)

    def _start_move(self, kind: str, target, v: float, acc: float, t: float) -> str:
        """Start a move; returns "" or the reason the controller refuses it (its program then stops)."""
        q0 = self._q_now(t)
        if kind == "joint":
            q1 = np.asarray(target, float)
            prof = _Profile(float(np.max(np.abs(q1 - q0))), v, acc, t)
            self.move = _Move("joint", q0, q1, prof)
            return ""
        from scipy.spatial.transform import Rotation, Slerp

        T0 = self.kin.fk(q0) @ self.tcp
        T1 = _pose_mat(target)
        dist = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
        rots = Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]]))
        ang = float((rots[0].inv() * rots[1]).magnitude())
        length = max(dist, 0.1 * ang)
        n = max(2, int(math.ceil(length / 0.01)) + 1)
        u_grid = np.linspace(0.0, 1.0, n)
        R = Slerp([0.0, 1.0], rots)(u_grid).as_matrix()
        inv_tcp = np.linalg.inv(self.tcp)
        Q = np.empty((n, 6))
        q_prev = q0
        for i, u in enumerate(u_grid):
            Ti = np.eye(4)
            Ti[:3, :3] = R[i]
            Ti[:3, 3] = T0[:3, 3] + u * (T1[:3, 3] - T0[:3, 3])
            qi = self.kin.ik(Ti @ inv_tcp, q_prev)
            if qi is None or float(np.max(np.abs(qi - q_prev))) > 0.5:
                return f"movel: no continuous inverse kinematics at {u:.0%} of the line"
            Q[i], q_prev = qi, qi
        self.move = _Move("linear", q0, Q[-1], _Profile(length, v, acc, t), u_grid, Q)
        return ""

    def _stop_move(self, decel: float, t: float) -> None:
        """stopj/stopl: decelerate along the current path, then hold."""
        mv = self.move
        if mv is None:
            return
        d, s = mv.profile.dist_speed(t)
        mv.profile.stop = (t, d, s, max(decel, 1e-3))   # rad/s^2 along a joint path, m/s^2 along a line

    def _program_error(self, why: str) -> None:
        self.log.append(f"program stopped: {why}")
        self.runtime = RUNTIME_STOPPED
        self.pending_sync = None
        if self.async_running:
            self._write_async(-1)

    def _process(self, cmd: int, t: float) -> bool:
        """One command of the control script; False when the script ends."""
        name = COMMANDS.get(cmd, f"unsupported command {cmd}")
        self.log.append(name)
        d, i = self.in_double, self.in_int
        if cmd in (1, 2, 3, 4):
            args = d[0:6]
            v, acc, is_async = d[6], d[7], i[1] == 1
            if self.async_running:   # stop_async_move(): the running async move is killed
                self._finish_move(t)
            kind = "joint" if cmd in (1, 2) else "linear"
            if cmd == 2:
                q = self.kin.ik(_pose_mat(args) @ np.linalg.inv(self.tcp), self._q_now(t))
                if q is None:
                    self._program_error("movej_ik: inverse kinematics failed")
                    return True
                args = q
            if cmd == 4:
                args = _pose_vec(self.kin.fk(np.asarray(args)) @ self.tcp)
            why = self._start_move(kind, args, v, acc, t)
            if why:
                self._program_error(why)
                return True
            if is_async:
                self._write_async(0)
            else:
                self.pending_sync = name
                return True
        elif cmd == 17:
            self.payload, self.payload_cog = float(d[0]), [float(x) for x in d[1:4]]
        elif cmd == 29:
            self.tcp = _pose_mat(d[0:6])
        elif cmd == 31:
            self.protective_stop("protective stop triggered by the program")
            return True
        elif cmd in (33, 34):
            self._finish_move_async_only(t)
            self._stop_move(float(d[0]), t)
            if self.move is not None:
                if i[1] == 1:
                    self._write_async(0)       # the script's stop_thread: an async operation of its own
                else:
                    self.pending_sync = name
                    return True
        elif cmd == 47:
            self.out_int[1] = 1 if self.move is None else 0
        elif cmd == _STOP_SCRIPT:
            self.runtime = RUNTIME_STOPPED
            return False
        self.out_int[0] = 2
        return True

    def _finish_move_async_only(self, t: float) -> None:
        # stop_async_move(): the async move thread is killed (its progress reports finished), motion continues
        # into the stop ramp that the stop command starts.
        if self.async_running:
            self._write_async(-1)

    def tick(self) -> None:
        """One 2 ms cycle: motion, armed faults, then the control script's main loop."""
        t = time.monotonic()
        with self.lock:
            if self.move is not None and self.move.done(t):
                self.q = self.move.q_at(t)
                self.move = None
                if self.async_running:
                    self._write_async(-1)
                if self.pending_sync is not None:
                    self.pending_sync = None
                    self.out_int[0] = 2
            if self.protective_on_move and self.move is not None and t - self.move.profile.t0 > 0.15:
                msg, self.protective_on_move = self.protective_on_move, ""
                self.protective_stop(msg)
            if self.runtime == RUNTIME_PLAYING and self.pending_sync is None:
                cmd = self.in_int[0]
                if cmd in _REALTIME_COMMANDS:
                    self._process(cmd, t)
                    self.out_int[0] = 1
                elif cmd == 0:
                    self.executing = False
                    self.out_int[0] = 1
                elif not self.executing:
                    self.executing = True
                    self._process(cmd, t)
            self._snap_t = -1.0   # state changed: the next data package computes a fresh snapshot

    def current_snapshot(self) -> dict:
        """The state the data packages carry, computed at most once per millisecond."""
        t = time.monotonic()
        with self.lock:
            if t - self._snap_t > 0.001:
                self.snapshot, self._snap_t = self._snap(t), t
            return self.snapshot

    # -- faults and dashboard actions ------------------------------------------------------------------------
    def _halt(self, t: float) -> None:
        if self.move is not None:
            self.q = self.move.q_at(t)
            self.move = None
        if self.async_running:
            self._write_async(-1)
        self.pending_sync = None
        self.runtime = RUNTIME_STOPPED
        self.executing = False

    def protective_stop(self, message: str) -> None:
        with self.lock:
            self._halt(time.monotonic())
            self.safety_mode, self.safety_since = SAFETY_PROTECTIVE_STOP, time.monotonic()
            self.log.append(f"protective stop: {message}")

    def emergency_stop(self, message: str) -> None:
        with self.lock:
            self._halt(time.monotonic())
            self.safety_mode, self.safety_since = SAFETY_ROBOT_EMERGENCY_STOP, time.monotonic()
            self.robot_mode = ROBOT_MODE_POWER_OFF
            self.estop_pressed = True
            self.log.append(f"emergency stop: {message}")

    def release_emergency_stop(self) -> None:
        """The button is released: the safety system is normal again, the arm stays powered off."""
        with self.lock:
            self.estop_pressed = False
            if self.safety_mode == SAFETY_ROBOT_EMERGENCY_STOP:
                self.safety_mode = SAFETY_NORMAL
                self.log.append("emergency stop released")

    def safeguard_stop(self, message: str) -> None:
        with self.lock:
            self._halt(time.monotonic())
            self.safety_mode, self.safety_since = SAFETY_SAFEGUARD_STOP, time.monotonic()
            self.log.append(f"safeguard stop: {message}")

    def reset_safeguard(self) -> None:
        with self.lock:
            if self.safety_mode == SAFETY_SAFEGUARD_STOP:
                self.safety_mode = SAFETY_NORMAL
                self.log.append("safeguard reset")

    def dashboard(self, line: str) -> str:
        cmd = line.strip()
        low = cmd.lower()
        o = self.opts
        with self.lock:
            if low == "polyscopeversion":
                return o.polyscope
            if low == "get serial number":
                return o.serial
            if low == "get robot model":
                return o.model
            if low == "is in remote control":
                return "true" if o.remote_control else "false"
            if low == "robotmode":
                return "Robotmode: " + {3: "POWER_OFF", 5: "IDLE", 7: "RUNNING"}[self.robot_mode]
            if low in ("safetymode", "safetystatus"):
                name = SAFETY_NAMES[self.safety_mode]
                return ("Safetymode: " if low == "safetymode" else "Safetystatus: ") + name
            if low == "programstate":
                return "PLAYING rtde_control" if self.runtime == RUNTIME_PLAYING else "STOPPED <unnamed>"
            if low == "running":
                return f"Program running: {'true' if self.runtime == RUNTIME_PLAYING else 'false'}"
            if low == "stop":
                self._halt(time.monotonic())
                return "Stopped"
            if low == "play":   # no installation programs here: the reply a controller gives without one
                return "Failed to execute: play"
            if low == "pause":
                return "Failed to execute: pause"
            if low.startswith("load "):
                return f"File not found: {cmd[5:]}"
            if low == "get loaded program":
                return "No program loaded"
            if low == "close safety popup":
                return "closing safety popup"
            if low == "close popup":
                return "closing popup"
            if low.startswith("popup"):
                return "showing popup"
            if low == "unlock protective stop":
                if self.safety_mode != SAFETY_PROTECTIVE_STOP:
                    return "Cannot unlock protective stop, robot is not in protective stop"
                if time.monotonic() - self.safety_since < o.unlock_delay_s:
                    return ("Cannot unlock protective stop until 5s after occurrence. Always inspect cause of "
                            "protective stop before unlocking")
                self.safety_mode = SAFETY_NORMAL
                self.log.append("protective stop unlocked")
                return "Protective stop releasing"
            if low == "power on":
                if self.safety_mode == SAFETY_NORMAL and self.robot_mode == ROBOT_MODE_POWER_OFF:
                    self.robot_mode = ROBOT_MODE_IDLE
                return "Powering on"
            if low == "brake release":
                if self.safety_mode == SAFETY_NORMAL and self.robot_mode == ROBOT_MODE_IDLE:
                    self.robot_mode = ROBOT_MODE_RUNNING
                return "Brake releasing"
            if low.startswith("addtolog"):
                return "Added log message"
            return f"could not understand: '{cmd}'"

    def script_received(self, text: str) -> None:
        m = re.match(r"\s*def\s+(\w+)\s*\(\s*\)\s*:", text)
        name = m.group(1) if m else "?"
        with self.lock:
            self.scripts.append(text)
            self.log.append(f"script {name} ({len(text)} bytes)")
            if name != "rtde_control":
                return
            for cid, word in COMMANDS.items():
                if not re.search(rf"cmd == {cid}:\s*\n\s*(textmsg\(\"{word}|exec_stopl_stopj\(cmd, \"{word})", text):
                    self.script_problems.append(f"command id {cid} is not '{word}' in the uploaded script")
            if self.safety_mode != SAFETY_NORMAL or self.robot_mode != ROBOT_MODE_RUNNING:
                self.log.append("script refused: robot not ready")
                return
            self._halt(time.monotonic())
            self.runtime = RUNTIME_PLAYING
            self.executing = False
            self._write_async(-1)
            self.out_int[0] = 1

    # -- RTDE inputs -------------------------------------------------------------------------------------------
    def apply_inputs(self, values: list[tuple[str, object]]) -> None:
        with self.lock:
            masks = {}
            for name, val in values:
                m = _REGISTER.match(name)
                if m and m.group(1) == "input":
                    idx = int(m.group(3))
                    if m.group(2) == "int":
                        self.in_int[idx] = int(val)
                    elif m.group(2) == "double":
                        self.in_double[idx] = float(val)
                else:
                    masks[name] = val
            for group, shift in (("standard", 0), ("configurable", 8), ("tool", 16)):
                mask = masks.get(f"{group}_digital_output_mask")
                if mask:
                    level = int(masks.get(f"{group}_digital_output", 0))
                    for b in range(8 if group != "tool" else 2):
                        if mask & (1 << b):
                            bit = 1 << (b + shift)
                            self.digital_out = (self.digital_out | bit) if level & (1 << b) else (self.digital_out & ~bit)
                            self.log.append(f"{group} digital out {b} = {bool(level & (1 << b))}")

    def report(self) -> dict:
        with self.lock:
            s = self._snap(time.monotonic())
            return {"q": s["q"].tolist(), "tcp_pose": s["tcp"], "moving": self.move is not None,
                    "tcp_offset": _pose_vec(self.tcp), "payload": self.payload, "runtime_state": self.runtime,
                    "safety_mode": self.safety_mode, "robot_mode": self.robot_mode,
                    "tool_outputs": [bool(self.digital_out >> 16 & 1), bool(self.digital_out >> 17 & 1)],
                    "digital_out_bits": self.digital_out, "log": list(self.log), "scripts": len(self.scripts),
                    "script_problems": list(self.script_problems), "rtde_clients": len(self.conns),
                    "last_script": self.scripts[-1] if self.scripts else ""}


# --------------------------------------------------------------------------------------------------------------
# Servers


def _pack(values: list[tuple[str, str]], ctl: _Controller, snap: dict) -> bytes:
    packer = _PACKERS.get(tuple(values))
    if packer is None:
        packer = _PACKERS[tuple(values)] = struct.Struct(">" + "".join(_SCALAR_TYPES[t][1:] for _, t in values))
    flat: list = []
    for name, typ in values:
        v = ctl.value(snap, name)
        if _SCALAR_TYPES[typ][1].isdigit():
            flat.extend(v)
        else:
            flat.append(v)
    return packer.pack(*flat)


_PACKERS: dict[tuple, struct.Struct] = {}


def _packet(kind: bytes, payload: bytes = b"") -> bytes:
    return struct.pack(">HB", 3 + len(payload), kind[0]) + payload


def _recv_exact(sock: socket.socket, n: int) -> bytes | None:
    buf = b""
    while len(buf) < n:
        chunk = sock.recv(n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf


def _listen(host: str, port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    s.bind((host, port))
    s.listen(8)
    return s


class _RTDEServer:
    def __init__(self, ctl: _Controller):
        self.ctl = ctl
        self.listener: socket.socket | None = None
        self.open_listener()
        threading.Thread(target=self._accept_loop, daemon=True).start()
        threading.Thread(target=self._stream_loop, daemon=True).start()

    def open_listener(self) -> None:
        self.listener = _listen(self.ctl.host, RTDE_PORT)

    def close_listener(self) -> None:
        if self.listener is not None:
            self.listener.close()
            self.listener = None

    def _accept_loop(self) -> None:
        while not self.ctl.stop_event.is_set():
            lst = self.listener
            if lst is None:
                time.sleep(0.02)
                continue
            try:
                r, _, _ = select.select([lst], [], [], 0.05)
                if not r:
                    continue
                sock, _ = lst.accept()
            except (OSError, ValueError):
                continue
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn = _Conn(sock)
            with self.ctl.lock:
                self.ctl.conns.append(conn)
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, c: _Conn) -> None:
        ctl = self.ctl
        try:
            while not ctl.stop_event.is_set():
                head = _recv_exact(c.sock, 3)
                if head is None:
                    break
                size, kind = struct.unpack(">HB", head)
                body = _recv_exact(c.sock, size - 3) if size > 3 else b""
                if body is None:
                    break
                if time.monotonic() < ctl.silent_until or ctl.dead:
                    continue   # the link is down: nothing gets through
                reply = self._handle(c, bytes([kind]), body)
                if reply:
                    with c.lock:
                        c.sock.sendall(reply)
        except OSError:
            pass
        finally:
            with ctl.lock:
                if c in ctl.conns:
                    ctl.conns.remove(c)
            try:
                c.sock.close()
            except OSError:
                pass

    def _handle(self, c: _Conn, kind: bytes, body: bytes) -> bytes:
        ctl = self.ctl
        if kind == _V:
            return _packet(_V, b"\x01")
        if kind == _v:
            return _packet(_v, struct.pack(">IIII", *ctl.opts.version))
        if kind == _O:
            freq = struct.unpack(">d", body[:8])[0]
            names = [n for n in body[8:].decode().split(",") if n]
            types = [variable_type(n) or "NOT_FOUND" for n in names]
            ok = "NOT_FOUND" not in types
            if ok:
                c.out_names = list(zip(names, types))
                c.out_period = 1.0 / max(1.0, min(freq, 500.0))
            return _packet(_O, bytes([1 if ok else 0]) + ",".join(types).encode())
        if kind == _I:
            names = [n for n in body.decode().split(",") if n]
            types = [variable_type(n) or "NOT_FOUND" for n in names]
            rid = 0
            if "NOT_FOUND" not in types:
                rid = len(c.recipes_in) + 1
                c.recipes_in[rid] = list(zip(names, types))
            return _packet(_I, bytes([rid]) + ",".join(types).encode())
        if kind == _S:
            c.started = bool(c.out_names)
            return _packet(_S, b"\x01" if c.started else b"\x00")
        if kind == _P:
            c.started = False
            return _packet(_P, b"\x01")
        if kind == _U and body:
            recipe = c.recipes_in.get(body[0])
            if recipe is None:
                return b""
            off, values = 1, []
            for name, typ in recipe:
                fmt = _SCALAR_TYPES[typ]
                n = struct.calcsize(fmt)
                if off + n > len(body):
                    break
                val = struct.unpack(fmt, body[off:off + n])
                values.append((name, val if len(val) > 1 else val[0]))
                off += n
            ctl.apply_inputs(values)
        return b""

    def _stream_loop(self) -> None:
        ctl = self.ctl
        due: dict[int, float] = {}
        while not ctl.stop_event.is_set():
            now = time.monotonic()
            silent = now < ctl.silent_until or ctl.dead
            with ctl.lock:
                conns = list(ctl.conns)
            nxt = now + 0.002
            for c in conns:
                if not c.started or silent:
                    continue
                t_due = due.get(id(c), now)
                if now >= t_due:
                    pkt = _packet(_U, b"\x01" + _pack(c.out_names, ctl, ctl.current_snapshot()))
                    try:
                        with c.lock:
                            c.sock.sendall(pkt)
                    except OSError:
                        c.started = False
                    due[id(c)] = max(t_due + c.out_period, now)
                nxt = min(nxt, due[id(c)])
            time.sleep(max(0.0005, nxt - time.monotonic()))

    def drop_all(self) -> None:
        with self.ctl.lock:
            conns = list(self.ctl.conns)
            self.ctl.conns.clear()
        for c in conns:
            try:
                c.sock.shutdown(socket.SHUT_RDWR)
                c.sock.close()
            except OSError:
                pass


def _line_server(ctl: _Controller, port: int, on_conn) -> None:
    lst = _listen(ctl.host, port)

    def loop():
        while not ctl.stop_event.is_set():
            r, _, _ = select.select([lst], [], [], 0.05)
            if r:
                sock, _ = lst.accept()
                threading.Thread(target=on_conn, args=(sock,), daemon=True).start()
    threading.Thread(target=loop, daemon=True).start()


def _dashboard_conn(ctl: _Controller, sock: socket.socket) -> None:
    try:
        sock.sendall(b"Connected: Universal Robots Dashboard Server\n")
        f = sock.makefile("rb")
        for raw in f:
            line = raw.decode(errors="replace")
            if not line.strip():
                continue
            if line.strip().lower() == "quit":
                sock.sendall(b"Disconnected\n")
                break
            sock.sendall((ctl.dashboard(line) + "\n").encode())
    except OSError:
        pass
    finally:
        sock.close()


def _script_conn(ctl: _Controller, sock: socket.socket) -> None:
    buf = ""
    try:
        while not ctl.stop_event.is_set():
            data = sock.recv(65536)
            if not data:
                break
            buf += data.decode(errors="replace")
            while True:   # a program is "def name():" ... a line "end" at column 0
                m = re.search(r"^def\s+\w+\s*\(\s*\)\s*:.*?^end[ \t]*$\n?", buf, re.S | re.M)
                if not m:
                    break
                ctl.script_received(m.group(0))
                buf = buf[m.end():]
    except OSError:
        pass
    finally:
        sock.close()


def _control_loop(ctl: _Controller, rtde: _RTDEServer, conn) -> None:
    """Requests from the test process over a pipe: (name, args) -> reply."""
    while not ctl.stop_event.is_set():
        if not conn.poll(0.05):
            continue
        try:
            name, args = conn.recv()
        except EOFError:
            ctl.stop_event.set()
            break
        reply: object = None
        if name == "report":
            reply = ctl.report()
        elif name == "protective_stop":
            ctl.protective_stop(args[0])
        elif name == "protective_stop_on_move":
            ctl.protective_on_move = args[0]
        elif name == "emergency_stop":
            ctl.emergency_stop(args[0])
        elif name == "release_emergency_stop":
            ctl.release_emergency_stop()
        elif name == "safeguard_stop":
            ctl.safeguard_stop(args[0])
        elif name == "reset_safeguard":
            ctl.reset_safeguard()
        elif name == "set_tool_input":
            n, level = args
            with ctl.lock:
                bit = 1 << (16 + int(n))
                ctl.digital_in = (ctl.digital_in | bit) if level else (ctl.digital_in & ~bit)
        elif name == "drop":
            seconds, permanent = args
            rtde.close_listener()
            with ctl.lock:
                ctl.dead = bool(permanent)
                ctl.silent_until = time.monotonic() + max(float(seconds), 3.0)
            def restore():
                # The clients give up on a silent socket after 2.5 s (their read deadline) and reset it; only
                # then are the stale server-side sockets closed (closing first makes RTDEReceiveInterface's
                # error path throw from its thread, which aborts the client process).
                time.sleep(3.0)
                rtde.drop_all()
                if not permanent:
                    time.sleep(max(0.0, float(seconds) - 3.0))
                    rtde.open_listener()
            threading.Thread(target=restore, daemon=True).start()
        elif name == "shutdown":
            ctl.stop_event.set()
        conn.send(reply)


def _main(host: str, opts: EmulatorOptions, conn) -> None:
    ctl = _Controller(host, opts)
    rtde = _RTDEServer(ctl)
    _line_server(ctl, DASHBOARD_PORT, lambda s: _dashboard_conn(ctl, s))
    _line_server(ctl, SCRIPT_PORT, lambda s: _script_conn(ctl, s))
    threading.Thread(target=_control_loop, args=(ctl, rtde, conn), daemon=True).start()
    conn.send("ready")
    period = 0.002
    t_next = time.monotonic()
    while not ctl.stop_event.is_set():
        ctl.tick()
        t_next += period
        delay = t_next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            t_next = time.monotonic()


# --------------------------------------------------------------------------------------------------------------
# The handle the tests hold


class URControllerEmulator:
    """Start with ``with URControllerEmulator("127.0.0.23") as emu: ...`` (or ``start()``/``close()``).

    Close it only after every ur-rtde client connected to it has been disconnected: a client whose peer vanishes
    mid-read can abort the process it lives in."""

    def __init__(self, host: str = "127.0.0.10", **options):
        self.host = host
        self.options = EmulatorOptions(**options)
        self._proc: mp.Process | None = None
        self._conn = None
        self._lock = threading.Lock()

    def start(self, timeout_s: float = 20.0) -> "URControllerEmulator":
        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe()
        self._proc = ctx.Process(target=_main, args=(self.host, self.options, child), daemon=True,
                                 name=f"ur-emulator-{self.host}")
        self._proc.start()
        t_end = time.monotonic() + timeout_s
        while not parent.poll(0.05):
            if not self._proc.is_alive() or time.monotonic() > t_end:
                code = self._proc.exitcode
                self._proc.terminate()
                self._proc = None
                raise RuntimeError(f"UR controller emulator on {self.host} did not start (exit code {code}); "
                                   "is the address free and on the loopback interface?")
        msg = parent.recv()
        if msg != "ready":
            raise RuntimeError(f"UR controller emulator on {self.host} failed: {msg}")
        self._conn = parent
        return self

    def _call(self, name: str, *args):
        with self._lock:
            self._conn.send((name, args))
            if not self._conn.poll(10.0):
                raise RuntimeError(f"UR controller emulator on {self.host} did not answer {name!r}")
            return self._conn.recv()

    # -- fault hooks -------------------------------------------------------------------------------------------
    def protective_stop(self, message: str = "emulated: joint force limit") -> None:
        self._call("protective_stop", message)

    def protective_stop_during_next_move(self, message: str = "emulated: collision during the move") -> None:
        """Arm a protective stop that fires 0.15 s into the next move."""
        self._call("protective_stop_on_move", message)

    def emergency_stop(self, message: str = "emulated: emergency stop button pressed") -> None:
        self._call("emergency_stop", message)

    def release_emergency_stop(self) -> None:
        """Release the emergency stop button (the arm then needs `power on` and `brake release`)."""
        self._call("release_emergency_stop")

    def safeguard_stop(self, message: str = "emulated: safety door opened") -> None:
        self._call("safeguard_stop", message)

    def reset_safeguard(self) -> None:
        self._call("reset_safeguard")

    def drop_connection(self, seconds: float = 3.0) -> None:
        """The RTDE link goes silent and new connections are refused for ``seconds`` (at least 3 s: a pulled
        cable); the stale sockets are closed after 3 s, once the clients' 2.5 s read deadline has fired."""
        self._call("drop", seconds, False)

    def kill_rtde(self) -> None:
        """The controller's RTDE server is gone for good: silent, and every connect is refused."""
        self._call("drop", 1e9, True)

    def set_tool_input(self, n: int, level: bool) -> None:
        self._call("set_tool_input", n, level)

    # -- inspection --------------------------------------------------------------------------------------------
    def report(self) -> dict:
        return self._call("report")

    def wait_for(self, predicate, timeout_s: float = 5.0, poll_s: float = 0.02) -> dict:
        t_end = time.monotonic() + timeout_s
        while True:
            rep = self.report()
            if predicate(rep) or time.monotonic() > t_end:
                return rep
            time.sleep(poll_s)

    def close(self) -> None:
        if self._proc is None:
            return
        try:
            if self._conn is not None:
                self._conn.send(("shutdown", ()))
        except (OSError, BrokenPipeError):
            pass
        self._proc.join(3.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(2.0)
        self._proc = None

    def __enter__(self) -> "URControllerEmulator":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
