"""Fault injection for the sim cell: wrappers around the sim camera, arm and gripper, tick hooks on the runner and
scene edits, driven by a schedule (``NAME@CYCLE``) and/or a per-cycle rate.

``FaultInjector.wrap(backend)`` puts the wrappers in place (before :class:`cell.safety.SafeArm` wraps the arm, so
every move still passes the workspace checks), ``attach(runner)`` adds its tick hook. The wrapped arm stack is::

    SafeArm (cell/safety.py) -> CommandLog (what reached the arm) -> FaultyArm -> SimArm

A fault fires once per scheduled (or drawn) entry, at its trigger point at or after its cycle; what fired is in
``injector.events``. ``docs/faults.md`` lists every fault with its trigger and the cell's expected behaviour.
Set-up faults (bad config, weights, logs folder) need no injector: they are bad files, see the docs.
"""

from __future__ import annotations

import errno
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np

from cell.errors import CameraError, ConfigError
from cell.interfaces import Arm, Backend, Camera, Gripper
from cell.types import GripperState, MotionProgress, MotionStatus, RGBDFrame, RobotMode, RobotState, SafetyStatus


@dataclass(frozen=True)
class FaultSpec:
    name: str
    device: str          # camera, arm, gripper, scene, files
    trigger: str         # where it fires
    recoverable: bool    # True: the cell goes on by itself; False: the run stops safely with the cause


FAULTS: dict[str, FaultSpec] = {s.name: s for s in (
    FaultSpec("camera_timeout", "camera", "next capture raises a frame timeout", False),
    FaultSpec("dropped_frames", "camera", "next capture loses 3 frames, returns the 4th", True),
    FaultSpec("zero_depth", "camera", "next capture's depth is all zero", True),
    FaultSpec("nan_patches", "camera", "next capture has NaN and zero patches over 25% of the image", True),
    FaultSpec("wrong_resolution", "camera", "next capture delivers a half-size frame", False),
    FaultSpec("protective_stop", "arm", "mid-move (pre-grasp, approach, lift or transport)", True),
    FaultSpec("emergency_stop", "arm", "mid-move", False),
    FaultSpec("disconnect", "arm", "mid-move: the arm reports DISCONNECTED", False),
    FaultSpec("ik_failure", "arm", "the controller refuses the next straight-line move (no IK solution)", True),
    FaultSpec("outside_workspace", "arm", "the chosen grasp's approach target is moved 5 cm below the floor", True),
    FaultSpec("gripper_no_close", "gripper", "the next close does not move the fingers", True),
    FaultSpec("gripper_false_empty", "gripper", "reports no object while one is held (after the next close)", True),
    FaultSpec("drop_in_transport", "gripper", "fingers open while moving to the place bin", True),
    FaultSpec("empty_bin", "scene", "every object removed before the next capture", False),
    FaultSpec("knock_out", "scene", "the targeted object is knocked out of the bin during the pre-grasp", True),
    FaultSpec("ungraspable", "scene", "the bin holds only a 40 x 30 x 4 cm slab (wider than any opening)", False),
    FaultSpec("disk_full", "files", "the log's next write fails with ENOSPC (and every one after)", False),
)}
#: Faults the cell recovers from on its own; the soak draws from these by default.
RECOVERABLE = tuple(n for n, s in FAULTS.items() if s.recoverable)
#: Behaviours during which a mid-move arm fault fires.
MOVING = ("Pre-grasp", "Approach", "Lift", "To place bin")


def parse_fault(text: str) -> tuple[str, int]:
    """``NAME`` or ``NAME@CYCLE`` (cycle >= 1, default 1)."""
    name, _, at = str(text).strip().partition("@")
    if name not in FAULTS:
        raise ConfigError(f"unknown fault {name!r}; choose one of {', '.join(FAULTS)} (docs/faults.md)")
    try:
        cycle = int(at) if at else 1
    except ValueError:
        raise ConfigError(f"fault {text!r}: the cycle after '@' must be an integer, e.g. {name}@3") from None
    if cycle < 1:
        raise ConfigError(f"fault {text!r}: the cycle must be >= 1")
    return name, cycle


@dataclass(frozen=True)
class FaultEvent:
    name: str
    cycle: int
    detail: str
    time_s: float
    seq: int  # commands that had reached the arm before it fired (CommandLog.commands[seq:] came after)


@dataclass
class _Pending:
    name: str
    cycle: int
    fired: bool = False


@dataclass(frozen=True)
class Command:
    """One call that reached the arm (below the safety checks)."""

    kind: str                   # move_joints, move_linear, stop, recover
    target: np.ndarray | None
    cycle: int
    seq: int


class CommandLog(Arm):
    """Records every call that reaches the arm below it, in order, with the injector's cycle."""

    def __init__(self, inner: Arm, injector: "FaultInjector"):
        self.inner, self.injector = inner, injector
        self.name = getattr(inner, "name", "arm")
        self.commands: list[Command] = []
        self.keep: int | None = None  # keep only the last this many (long runs); None: all

    def __getattr__(self, item):
        return getattr(self.inner, item)

    @property
    def kinematics(self):
        return self.inner.kinematics

    def kinematics_check(self):
        return self.inner.kinematics_check()

    def _note(self, kind: str, target=None) -> None:
        t = None if target is None else np.array(target, dtype=float)
        self.commands.append(Command(kind, t, self.injector._sync(), self.injector.seq))
        self.injector.seq += 1
        if self.keep is not None and len(self.commands) > 2 * self.keep:
            del self.commands[:-self.keep]

    def connect(self) -> None:
        self.inner.connect()

    def disconnect(self) -> None:
        self.inner.disconnect()

    def move_joints(self, q, speed, accel) -> None:
        self._note("move_joints", q)
        self.inner.move_joints(q, speed, accel)

    def move_linear(self, T_base_tcp, speed, accel) -> None:
        self._note("move_linear", T_base_tcp)
        self.inner.move_linear(T_base_tcp, speed, accel)

    def poll(self) -> MotionProgress:
        return self.inner.poll()

    def stop(self) -> None:
        self._note("stop")
        self.inner.stop()

    def state(self) -> RobotState:
        return self.inner.state()

    def recover(self) -> None:
        self._note("recover")
        self.inner.recover()

    def info(self) -> dict[str, str]:
        return self.inner.info()

    def moves_after(self, seq: int) -> list[Command]:
        return [c for c in self.commands if c.seq >= seq and c.kind.startswith("move")]


class FaultyArm(Arm):
    """The sim arm plus a lost connection and a controller-side IK refusal."""

    def __init__(self, inner: Arm, injector: "FaultInjector"):
        self.inner, self.injector = inner, injector
        self.name = getattr(inner, "name", "arm")
        self.disconnected = False
        self._refused: MotionProgress | None = None
        self._last_state: RobotState | None = None

    def __getattr__(self, item):
        return getattr(self.inner, item)

    @property
    def kinematics(self):
        return self.inner.kinematics

    def kinematics_check(self):
        return self.inner.kinematics_check()

    def connect(self) -> None:
        self.inner.connect()

    def disconnect(self) -> None:
        self.inner.disconnect()

    def lose_connection(self) -> None:
        self._last_state = self.inner.state()
        self.inner.stop()  # the controller's watchdog halts the program when its client goes away
        self.disconnected = True

    def reconnect(self) -> None:
        self.disconnected = False

    def _lost(self) -> MotionProgress:
        return MotionProgress(MotionStatus.FAILED, f"{self.name}: connection lost (RTDE); check the network "
                                                   "cable and the controller, then restart the run")

    def move_joints(self, q, speed, accel) -> None:
        if self.disconnected:
            self._refused = self._lost()
            return
        self._refused = None
        self.inner.move_joints(q, speed, accel)

    def move_linear(self, T_base_tcp, speed, accel) -> None:
        if self.disconnected:
            self._refused = self._lost()
            return
        if self.injector.take("ik_failure", "the controller refused a straight-line move"):
            self._refused = MotionProgress(MotionStatus.FAILED, "inverse kinematics failed: no solution for the "
                                                                "straight-line target (injected)")
            return
        self._refused = None
        self.inner.move_linear(T_base_tcp, speed, accel)

    def poll(self) -> MotionProgress:
        if self.disconnected:
            return self._lost()
        if self._refused is not None:
            return self._refused
        return self.inner.poll()

    def stop(self) -> None:
        if not self.disconnected:
            self.inner.stop()

    def state(self) -> RobotState:
        if self.disconnected:
            s = self._last_state or self.inner.state()
            return replace(s, mode=RobotMode.DISCONNECTED, message="connection lost")
        return self.inner.state()

    def recover(self) -> None:
        if self.disconnected:
            from cell.errors import ArmError

            raise ArmError(f"{self.name}: not connected; reconnect the controller and restart the run")
        self.inner.recover()

    def info(self) -> dict[str, str]:
        return self.inner.info()


class FaultyGripper(Gripper):
    def __init__(self, inner: Gripper, injector: "FaultInjector"):
        self.inner, self.injector = inner, injector
        self.name = getattr(inner, "name", "gripper")
        self.max_width = inner.max_width
        self._lie_armed = False
        self._lying = False
        self.lied = False  # the lie was told at least once (an object was held while reported empty)
        self._stuck = False

    def __getattr__(self, item):
        return getattr(self.inner, item)

    def connect(self) -> None:
        self.inner.connect()

    def disconnect(self) -> None:
        self.inner.disconnect()

    def open(self, width=None) -> None:
        self._lying = self._stuck = False
        self.inner.open(width)

    def close(self, force=None) -> None:
        self._lying = False
        self._stuck = self.injector.take("gripper_no_close", "fingers did not move on close")
        if self._stuck:
            return  # the fingers stay where they are, and the gripper says nothing (an unpowered RG2)
        self._lie_armed = self.injector.take("gripper_false_empty", "object sensing will read empty")
        self.inner.close(force)

    def poll(self) -> MotionProgress:
        if self._stuck:
            return MotionProgress(MotionStatus.SUCCEEDED)
        return self.inner.poll()

    def state(self) -> GripperState:
        st = self.inner.state()
        if self._lie_armed and not st.busy and st.object_detected:
            self._lying, self._lie_armed = True, False
            self.lied = True
        if self._lying:
            return replace(st, object_detected=False)
        return st

    def info(self) -> dict[str, str]:
        return self.inner.info()


class FaultyCamera(Camera):
    def __init__(self, inner: Camera, injector: "FaultInjector"):
        self.inner, self.injector = inner, injector
        self.name = getattr(inner, "name", "camera")
        self.dropped: list[int] = []

    def __getattr__(self, item):
        return getattr(self.inner, item)

    def connect(self) -> None:
        self.inner.connect()

    def disconnect(self) -> None:
        self.inner.disconnect()

    def capture(self, timeout_s: float = 2.0) -> RGBDFrame:
        inj = self.injector
        inj.scene_before_capture()
        if inj.take("camera_timeout", f"no frame within {timeout_s:.1f} s"):
            raise CameraError(f"{self.name}: no frame within {timeout_s:.1f} s (frame timeout); check the "
                              "camera's cable and power, then restart the run")
        if inj.take("dropped_frames", "3 frames lost"):
            for _ in range(3):
                self.dropped.append(self.inner.capture(timeout_s).frame_id)
        f = self.inner.capture(timeout_s)
        if inj.take("zero_depth", "depth all zero"):
            return replace(f, depth=np.zeros_like(f.depth))
        if inj.take("nan_patches", "NaN and zero patches"):
            d = np.array(f.depth, dtype=np.float32)
            h, w = d.shape
            for k in range(6):
                ph, pw = int(h * inj.rng.uniform(0.1, 0.25)), int(w * inj.rng.uniform(0.1, 0.25))
                y, x = int(inj.rng.integers(0, h - ph)), int(inj.rng.integers(0, w - pw))
                d[y:y + ph, x:x + pw] = np.nan if k % 2 == 0 else 0.0
            return replace(f, depth=d)
        if inj.take("wrong_resolution", "half-size frame"):
            K = f.intrinsics
            try:
                return RGBDFrame(f.color[::2, ::2], f.depth[::2, ::2], K, f.T_base_camera, f.stamp_s, f.frame_id)
            except Exception as err:  # noqa: BLE001 - the frame check is what catches it
                raise CameraError(f"{self.name}: frame has the wrong resolution ({err}); set camera.width/height "
                                  "to the stream's mode or fix the camera's profile") from None
        return f

    def info(self) -> dict[str, str]:
        return self.inner.info()


class _QuotaFile:
    """A binary file whose writes fail with ENOSPC once the injector says the disk is full."""

    def __init__(self, path: Path, injector: "FaultInjector"):
        self._f = open(path, "wb")  # noqa: SIM115 - closed with close()
        self._inj = injector

    def write(self, data) -> int:
        if self._inj.disk_full():
            raise OSError(errno.ENOSPC, "No space left on device (simulated)")
        return self._f.write(data)

    def __getattr__(self, item):
        return getattr(self._f, item)


@dataclass
class FaultInjector:
    """Fires scheduled faults (``schedule``: (name, cycle) pairs) and, with ``rate`` > 0, one fault drawn from
    ``pool`` at the start of a cycle with that probability."""

    schedule: Sequence[tuple[str, int]] = ()
    rate: float = 0.0
    pool: Sequence[str] = RECOVERABLE
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))
    events: list[FaultEvent] = field(default_factory=list)

    def __post_init__(self) -> None:
        for n in self.pool:
            if n not in FAULTS:
                raise ConfigError(f"unknown fault {n!r} in the pool; choose from {', '.join(FAULTS)}")
        if not 0.0 <= self.rate <= 1.0:
            raise ConfigError(f"fault rate {self.rate} must be in [0, 1] (a probability per cycle)")
        self.pending = [_Pending(*parse_fault(f"{n}@{c}")) for n, c in self.schedule]
        self.runner = None
        self.backend: Backend | None = None
        self.cycle = 1
        self.seq = 0
        self._drawn_upto = 0
        self._disk_full = False
        self.started = 0
        self.manual_cycle: int | None = None

    # -- wiring ---------------------------------------------------------------------------------------------------
    @classmethod
    def from_config(cls, fc, extra: Sequence[str] = (), seed: int = 0) -> "FaultInjector":
        """From a ``[faults]`` config section (``inject``, ``rate``, ``pool``, ``seed``) plus ``--fault`` texts."""
        sched = [parse_fault(t) for t in (*tuple(fc.inject), *tuple(extra))]
        pool = tuple(fc.pool) if fc.pool else RECOVERABLE
        s = fc.seed if fc.seed is not None else seed
        return cls(schedule=sched, rate=fc.rate, pool=pool, rng=np.random.default_rng(s))

    def wrap(self, backend: Backend) -> Backend:
        """Wrap the backend's devices (call before the runner's safety guard wraps the arm)."""
        from cell.safety import SafeArm

        if isinstance(backend.arm, SafeArm):
            raise ConfigError("FaultInjector.wrap needs the unguarded backend (wrap before CellRunner/guard_backend)")
        self.backend = backend
        self.faulty_arm = FaultyArm(backend.arm, self)
        self.command_log = CommandLog(self.faulty_arm, self)
        backend.arm = self.command_log
        backend.gripper = FaultyGripper(backend.gripper, self)
        backend.camera = FaultyCamera(backend.camera, self)
        return backend

    def attach(self, runner) -> None:
        self.runner = runner
        runner.tick_hooks.append(self.on_tick)

    def open_file(self, path: Path):
        """For ``Recorder(open_file=...)``: log files whose writes fail once ``disk_full`` fires."""
        return _QuotaFile(Path(path), self)

    @property
    def sim_arm(self):
        return self.faulty_arm.inner

    # -- scheduling -----------------------------------------------------------------------------------------------
    def _sync(self) -> int:
        if self.manual_cycle is not None:
            c = self.manual_cycle
        elif self.runner is not None:
            c = len(self.runner.stats.outcomes) + 1
        else:
            c = 1
        self.cycle = c
        while self._drawn_upto < c:
            self._drawn_upto += 1
            if self.rate > 0 and self.rng.random() < self.rate:
                self.pending.append(_Pending(str(self.rng.choice(list(self.pool))), self._drawn_upto))
        return c

    def due(self, name: str) -> bool:
        c = self._sync()
        return any(p.name == name and not p.fired and p.cycle <= c for p in self.pending)

    def take(self, name: str, detail: str = "") -> bool:
        """True (once per entry) when a fault of this name is due now; records the event."""
        c = self._sync()
        for p in self.pending:
            if p.name == name and not p.fired and p.cycle <= c:
                p.fired = True
                self.events.append(FaultEvent(name, c, detail, time.monotonic(), self.seq))
                import structlog

                structlog.get_logger("binpick").warning("fault_injected", fault=name, cycle=c, detail=detail)
                return True
        return False

    def disk_full(self) -> bool:
        """Full from the first tick of the fault's cycle on (the previous cycle's records are on disk)."""
        if not self._disk_full and any(p.name == "disk_full" and not p.fired and p.cycle <= self.started
                                       for p in self.pending):
            self._disk_full = self.take("disk_full", "log writes fail with ENOSPC")
        return self._disk_full

    def unfired(self) -> list[str]:
        return [f"{p.name}@{p.cycle}" for p in self.pending if not p.fired]

    def clear_device_faults(self) -> None:
        """What an operator does before restarting: release the e-stop, reconnect, clear a protective stop."""
        self.faulty_arm.reconnect()
        arm = self.sim_arm
        arm.safety, arm.safety_message = SafetyStatus.NORMAL, ""
        arm._status = MotionProgress(MotionStatus.IDLE)

    # -- trigger points -------------------------------------------------------------------------------------------
    def on_tick(self, runner) -> None:
        self.started = self._sync()  # the cycle whose ticks are running
        running = {b.name for b in runner.root.iterate() if b.status.value == "RUNNING"}
        if running & set(MOVING):
            arm = self.sim_arm
            if self.take("protective_stop", f"during {sorted(running & set(MOVING))[0]}"):
                arm.safety_stop(SafetyStatus.PROTECTIVE_STOP, "injected: contact force limit exceeded")
            elif self.take("emergency_stop", f"during {sorted(running & set(MOVING))[0]}"):
                arm.safety_stop(SafetyStatus.EMERGENCY_STOP, "injected: emergency stop button pressed")
            elif self.take("disconnect", f"during {sorted(running & set(MOVING))[0]}"):
                self.faulty_arm.lose_connection()
        if "Pre-grasp" in running and self.due("knock_out"):
            self._knock_out(runner)
        if "To place bin" in running and self.due("drop_in_transport"):
            if self.backend.gripper.state().object_detected:
                self.take("drop_in_transport", "fingers opened during transport")
                self.backend.gripper.inner.open()
        if self.due("outside_workspace"):
            self._corrupt_target(runner)

    def _knock_out(self, runner) -> None:
        world = getattr(self.backend, "world", None)
        plan = runner.bb.pick_plan
        if world is None or plan is None or not world.objects:
            return
        c = np.asarray(plan.grasp.contact, float)
        o = min(world.objects, key=lambda o: float(np.linalg.norm(world.body_position(o.body) - c)))
        b = world.cfg.bin
        far = [b.center[0], b.center[1] - b.size_y / 2 - 0.25, 0.1]
        world.pb.resetBasePositionAndOrientation(o.body, far, [0, 0, 0, 1], physicsClientId=world.client)
        self.take("knock_out", f"{o.name} knocked out of the bin")

    def _corrupt_target(self, runner) -> None:
        import py_trees

        nc = next((b for b in runner.root.iterate() if b.name == "Next candidate"), None)
        plan = runner.bb.pick_plan
        if nc is None or nc.status.value != "SUCCESS" or plan is None or getattr(plan, "_corrupted", False):
            return
        if not any(b.name == "Open gripper" and b.status.value == "RUNNING" for b in runner.root.iterate()):
            return
        T = np.array(plan.T_base_grasp, dtype=float)
        T[2, 3] = float(runner.cfg.bin.center[2]) - 0.05
        T.setflags(write=False)
        client = py_trees.blackboard.Client(name="fault injector", namespace="/cell")
        client.register_key("pick_plan", access=py_trees.common.Access.WRITE)
        client.pick_plan = replace(plan, T_base_grasp=T)
        self.take("outside_workspace", f"approach target moved to z = {T[2, 3]:.3f} m")

    def scene_before_capture(self) -> None:
        world = getattr(self.backend, "world", None)
        if world is None:
            return
        if self.due("empty_bin"):
            for o in list(world.objects):
                world.remove_object(o.body)
            self.take("empty_bin", "all objects removed")
        if self.due("ungraspable"):
            for o in list(world.objects):
                world.remove_object(o.body)
            spawn_slab(world)
            self.take("ungraspable", "bin holds one 40 x 30 x 4 cm slab")


def spawn_slab(world, size=(0.40, 0.30, 0.04)) -> int:
    """A flat box wider than any opening, resting on the bin floor; it becomes the scene's only object."""
    from sim_backend.world import SceneObject

    pb, c, b = world.pb, world.client, world.cfg.bin
    half = [s / 2 for s in size]
    col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
    vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=[0.6, 0.5, 0.3, 1], physicsClientId=c)
    body = pb.createMultiBody(2.0, col, vis, [b.center[0], b.center[1], b.center[2] + half[2] + 0.005],
                              physicsClientId=c)
    world.objects.append(SceneObject(body, -1, 1.0, "slab"))
    for _ in range(int(0.5 / world.dt)):
        pb.stepSimulation(physicsClientId=c)
    return body


class ObjectPool:
    """Refills for long sim runs that do not grow memory: pybullet keeps ~25-70 kB per ``loadURDF`` even after
    ``removeBody`` (measured here), so objects leaving play are parked far away and dropped back in later.

    At most ``size`` bodies are ever loaded; a refill loads new seeded objects while the pool is below that
    and otherwise re-drops parked ones at new seeded poses (all draws from the world's generator)."""

    def __init__(self, backend: Backend, size: int = 24):
        self.backend, self.world, self.size = backend, backend.world, size
        self.parked: list = []
        self._mass: dict[int, float] = {}
        self.loaded = len(self.world.objects)

    def _park(self, o) -> None:
        """Out of play: static (mass 0) in the air far from everything, so it costs the physics nothing."""
        w = self.world
        k = len(self.parked)
        if o.body not in self._mass:
            self._mass[o.body] = float(w.pb.getDynamicsInfo(o.body, -1, physicsClientId=w.client)[0])
        w.pb.resetBaseVelocity(o.body, [0, 0, 0], [0, 0, 0], physicsClientId=w.client)
        w.pb.changeDynamics(o.body, -1, mass=0.0, physicsClientId=w.client)
        w.pb.resetBasePositionAndOrientation(o.body, [30.0 + 0.5 * (k % 20), 30.0 + 0.5 * (k // 20), 5.0],
                                             [0, 0, 0, 1], physicsClientId=w.client)
        w.objects = [x for x in w.objects if x.body != o.body]
        self.parked.append(o)

    def park_delivered(self) -> int:
        """Objects resting in the place bin leave play (counted as placed by the oracle); returns how many."""
        w = self.world
        gone = [o for o in w.objects if w.in_bin(o.body, w.cfg.place_bin)]
        for o in gone:
            self._park(o)
        if self.backend.oracle is not None:
            self.backend.oracle.placed_total += len(gone)
        return len(gone)

    def clear(self) -> None:
        """Everything in play leaves it (a scene swap)."""
        self.park_delivered()
        for o in list(self.world.objects):
            self._park(o)

    def refill(self, n: int) -> int:
        """Delivered objects and strays leave play, then ``n`` objects are dropped into the pick bin. Returns
        how many are in the bin afterwards."""
        w = self.world
        self.park_delivered()
        for o in list(w.objects):
            if not w.in_bin(o.body, w.cfg.bin):
                self._park(o)
        fresh = min(n, max(0, self.size - self.loaded))
        if fresh:
            before = len(w.objects)
            w.spawn_objects(fresh)  # loads: counted against the pool's size whether or not they stayed
            self.loaded += fresh
            n -= len(w.objects) - before
        if n > 0 and self.parked:
            rng, b, pb = w.rng, w.cfg.bin, w.pb
            pick = rng.choice(len(self.parked), size=min(n, len(self.parked)), replace=False)
            chosen = [self.parked[i] for i in sorted(pick.tolist(), reverse=True)]
            for i in sorted(pick.tolist(), reverse=True):
                self.parked.pop(i)
            for k, o in enumerate(chosen):
                x = b.center[0] + rng.uniform(-1, 1) * (b.size_x / 2 - 0.07)
                y = b.center[1] + rng.uniform(-1, 1) * (b.size_y / 2 - 0.07)
                z = b.center[2] + 0.10 + 0.06 * k
                orn = pb.getQuaternionFromEuler(rng.uniform(-np.pi, np.pi, 3).tolist())
                pb.resetBasePositionAndOrientation(o.body, [x, y, z], orn, physicsClientId=w.client)
                pb.changeDynamics(o.body, -1, mass=self._mass[o.body], physicsClientId=w.client)
                pb.resetBaseVelocity(o.body, [0, 0, 0], [0, 0, 0], physicsClientId=w.client)
                w.objects.append(o)
            for _ in range(int(1.5 / w.dt)):
                pb.stepSimulation(physicsClientId=w.client)
            for o in list(w.objects):
                if not w.in_bin(o.body, b):
                    self._park(o)
        return sum(bool(w.in_bin(o.body, w.cfg.bin)) for o in w.objects)
