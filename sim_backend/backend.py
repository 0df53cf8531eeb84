"""The sim backend: pybullet devices behind the cell's ``Camera``, ``Arm`` and ``Gripper`` interfaces.

The arm emulates a UR controller: a joint move follows a synchronised trapezoidal profile, a linear move a
straight TCP line (position lerp, rotation slerp) turned into joints by the UR10's analytic IK; both are
executed as joint trajectories by the physics' position motors, advanced ``sim.poll_dt`` sim seconds per
``poll()`` so a tree tick never blocks on a whole motion. The gripper's fingers are force-limited motors.
The oracle records what only a simulator knows (held object, contacts before closing) for honest scoring.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from cell.config import CellConfig
from cell.errors import ArmError, CameraError, InputError
from cell.interfaces import Arm, AttemptDiagnostics, AttemptTruth, Backend, Camera, Gripper, LeftObject, SimOracle
from cell.types import (GripperState, MotionProgress, MotionStatus, RGBDFrame, RobotMode, RobotState,
                        SafetyStatus)
from planning import kinematics
from sim_backend.world import DEFAULT_MOTOR_GAIN, SimWorld

_FORCES = [330.0, 330.0, 150.0, 56.0, 56.0, 56.0]
#: A motion has arrived when every joint is this close to its target (rad)...
SETTLED_RAD = 0.01
#: ...and is blocked when it has not arrived this long after its trajectory ended (s).
SETTLE_TIMEOUT_S = 0.5
#: Position gains of the arm's and the fingers' motors at ``world.GAIN_REFERENCE_HZ`` (converted to the
#: configured physics rate by ``SimWorld.motor_gain``, so the servo does not change with the rate).
ARM_GAIN = 0.3
FINGER_GAIN = 0.2
#: Top finger speed (m/s each; ``gripper.speed`` is the fraction of it the sim gripper moves at): 220 mm/s between
#: the pads, faster than an RG2's 127 mm/s. At the RG2's speed (``gripper.speed = 0.577``) the twin loses more
#: held objects in the lift (``docs/benchmarks.md``, *The physics*).
FINGER_SPEED = 0.11
#: An open is done once the pads stand this close to its opening (m), or at the stroke's time.
OPEN_TOLERANCE = 0.002


def trapezoid(distance: float, v: float, a: float) -> tuple[float, callable]:
    """Duration and normalised progress s(t) in [0, 1] of a rest-to-rest trapezoidal profile."""
    D = float(abs(distance))
    if D < 1e-9:
        return 0.0, lambda t: 1.0
    if D <= v * v / a:  # triangular
        ta = math.sqrt(D / a)
        T, vp = 2 * ta, a * ta
    else:
        ta, vp = v / a, v
        T = D / v + v / a

    def s(t: float) -> float:
        t = min(max(t, 0.0), T)
        if t < ta:
            d = 0.5 * a * t * t
        elif t > T - ta:
            r = T - t
            d = D - 0.5 * a * r * r
        else:
            d = 0.5 * a * ta * ta + vp * (t - ta)
        return min(d / D, 1.0)

    return T, s


class _Trajectory:
    def __init__(self, times: np.ndarray, q: np.ndarray, start: float, kind: str):
        self.times, self.q, self.start, self.kind = times, q, start, kind

    @property
    def end(self) -> float:
        return self.start + float(self.times[-1])

    def at(self, t: float) -> np.ndarray:
        tau = t - self.start
        return np.array([np.interp(tau, self.times, self.q[:, j]) for j in range(self.q.shape[1])])


#: The controller refuses to unlock a protective stop for this long after it (UR rule).
PROTECTIVE_UNLOCK_S = 5.0


class SimArm(Arm):
    name = "sim UR10"

    def __init__(self, world: SimWorld, cfg: CellConfig):
        self.world, self.cfg = world, cfg
        self.lower = np.asarray(cfg.motion.joint_lower)
        self.upper = np.asarray(cfg.motion.joint_upper)
        self.T_flange_tcp = kinematics.T_flange_tcp(cfg.gripper.d)
        self.kin = cfg.robot.kinematics()   # the twin's URDF is built from the same model (robot_urdf.py)
        self.name = f"sim {self.kin.model.name}"
        self._traj: _Trajectory | None = None
        self._status = MotionProgress(MotionStatus.IDLE)
        self._commanded = world.joint_positions()
        self.safety = SafetyStatus.NORMAL
        self.safety_message = ""
        world.step_hooks.hooks.append(self._on_step)

    # -- trajectory generation -----------------------------------------------------------------------------
    def _check_q(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (6,) or not np.all(np.isfinite(q)):
            raise InputError(f"joint target must be 6 finite values, got {q!r}")
        if np.any(q < self.lower - 1e-9) or np.any(q > self.upper + 1e-9):
            raise ArmError(f"joint target {np.round(q, 3).tolist()} is outside the configured joint limits")
        return q

    def _refuse(self, msg: str) -> None:
        self._traj = None
        self._status = MotionProgress(MotionStatus.FAILED, msg)

    def move_joints(self, q, speed: float, accel: float) -> None:
        try:
            q = self._check_q(q)
        except (InputError, ArmError) as err:
            return self._refuse(str(err))
        q0 = self._commanded.copy()
        dq = q - q0
        T, s = trapezoid(float(np.max(np.abs(dq))), speed, accel)
        n = max(2, int(T / 0.01) + 1)
        times = np.linspace(0.0, max(T, 1e-3), n)
        Q = q0 + np.outer([s(t) for t in times], dq)
        self._start(times, Q, "joint")

    def move_linear(self, T_base_tcp, speed: float, accel: float) -> None:
        T_goal = np.asarray(T_base_tcp, dtype=float)
        if T_goal.shape != (4, 4) or not np.all(np.isfinite(T_goal)):
            return self._refuse("linear target must be a finite 4x4 pose")
        q0 = self._commanded.copy()
        T_start = self.kin.fk(q0) @ self.T_flange_tcp
        p0, p1 = T_start[:3, 3], T_goal[:3, 3]
        rots = Rotation.from_matrix(np.stack([T_start[:3, :3], T_goal[:3, :3]]))
        ang = float((rots[0].inv() * rots[1]).magnitude())
        dist = float(np.linalg.norm(p1 - p0))
        # Rotation rides on the path parameter; 1 rad of rotation counts as 0.25 m of travel.
        length = max(dist, 0.25 * ang)
        T, s = trapezoid(length, speed, accel)
        # IK on a 1 cm grid of the path parameter (the straight line), joints interpolated in between.
        m = max(2, int(math.ceil(length / 0.01)) + 1)
        u_grid = np.linspace(0.0, 1.0, m)
        slerp = Slerp([0.0, 1.0], rots)
        R_grid = slerp(u_grid).as_matrix()
        Q_u = np.empty((m, 6))
        q_prev = q0
        inv_tcp = np.linalg.inv(self.T_flange_tcp)
        for i, u in enumerate(u_grid):
            Ti = np.eye(4)
            Ti[:3, :3] = R_grid[i]
            Ti[:3, 3] = p0 + u * (p1 - p0)
            qi = self.kin.ik(Ti @ inv_tcp, q_prev, self.lower, self.upper)
            if qi is None or np.max(np.abs(qi - q_prev)) > 0.5:
                return self._refuse(f"linear move not feasible: no continuous IK at {u:.0%} of the path "
                                    f"(target {np.round(p1, 3).tolist()})")
            Q_u[i] = qi
            q_prev = qi
        n = max(2, int(T / 0.01) + 1)
        times = np.linspace(0.0, max(T, 1e-3), n)
        u_t = np.array([s(t) for t in times])
        Q = np.column_stack([np.interp(u_t, u_grid, Q_u[:, j]) for j in range(6)])
        self._start(times, Q, "linear")

    def _start(self, times: np.ndarray, Q: np.ndarray, kind: str) -> None:
        if self.safety is not SafetyStatus.NORMAL:
            return self._refuse(f"motion refused: robot is in {self.safety.value}")
        self._traj = _Trajectory(times, Q, self.world.sim_time, kind)
        self._commanded = Q[-1].copy()
        self._status = MotionProgress(MotionStatus.RUNNING, kind)

    def _on_step(self) -> None:
        if self._traj is None:
            return
        q = self._traj.at(self.world.sim_time)
        pb = self.world.pb
        pb.setJointMotorControlArray(self.world.robot, self.world.arm_joints, pb.POSITION_CONTROL,
                                     targetPositions=q.tolist(), forces=_FORCES,
                                     positionGains=[self.world.motor_gain(ARM_GAIN)] * 6,
                                     physicsClientId=self.world.client)

    def poll(self) -> MotionProgress:
        if self._traj is None or self._status.status is not MotionStatus.RUNNING:
            return self._status
        remaining = self._traj.end - self.world.sim_time
        steps = max(1, int(math.ceil(min(self.cfg.sim.poll_dt, remaining + 0.03) / self.world.dt)))
        self.world.step(steps)
        if self.world.sim_time >= self._traj.end:
            err = np.abs(self.world.joint_positions() - self._commanded)
            if float(err.max()) <= SETTLED_RAD:
                self._traj = None
                self._status = MotionProgress(MotionStatus.SUCCEEDED)
            elif self.world.sim_time >= self._traj.end + SETTLE_TIMEOUT_S:
                j = int(np.argmax(err))
                self._traj = None
                self._status = MotionProgress(
                    MotionStatus.FAILED, f"joint {j + 1} still {err[j]:.3f} rad from its target "
                    f"{SETTLE_TIMEOUT_S:.1f} s after the trajectory ended: arm blocked")
        return self._status

    def stop(self) -> None:
        if self._traj is not None:
            self._commanded = self.world.joint_positions()
            pb = self.world.pb
            pb.setJointMotorControlArray(self.world.robot, self.world.arm_joints, pb.POSITION_CONTROL,
                                         targetPositions=self._commanded.tolist(), forces=_FORCES,
                                         positionGains=[self.world.motor_gain(DEFAULT_MOTOR_GAIN)] * 6,
                                         physicsClientId=self.world.client)
            self._traj = None
            self._status = MotionProgress(MotionStatus.FAILED, "stopped")

    def state(self) -> RobotState:
        q = self.world.joint_positions()
        return RobotState(joints=q, T_base_tcp=self.kin.fk(q) @ self.T_flange_tcp,
                          mode=RobotMode.RUNNING, safety=self.safety, message=self.safety_message)

    @property
    def kinematics(self):
        return self.kin

    def kinematics_check(self):
        """The twin's flange as pybullet places it (the URDF) against the model's FK."""
        from planning.kinematics import compare_tcp

        q = self.world.joint_positions()
        return compare_tcp(self.kin.model.name, self.kin.fk(q) @ self.T_flange_tcp,
                           self.world.tool_pose() @ self.T_flange_tcp, calibrated=self.kin.calibrated)

    # -- safety events (fault injection; a real controller raises these itself) ------------------------------
    def safety_stop(self, status: SafetyStatus, message: str) -> None:
        """Halt now as the controller does on a protective or emergency stop."""
        self.stop()
        if self._status.status is not MotionStatus.IDLE:
            self._status = MotionProgress(MotionStatus.FAILED, f"{status.value}: {message}")
        self.safety, self.safety_message = status, message
        self._stopped_at = time.monotonic()

    def recover(self) -> None:
        """Unlock a protective stop, as the dashboard's ``unlock protective stop`` does: refused during the
        controller's 5 s rule and for an emergency stop (which needs the button released and a power cycle)."""
        if self.safety is SafetyStatus.NORMAL:
            return
        if self.safety is not SafetyStatus.PROTECTIVE_STOP:
            raise ArmError(f"{self.name}: cannot unlock {self.safety.value} from software; release the stop, "
                           "power the arm on again and restart the run")
        age = time.monotonic() - getattr(self, "_stopped_at", 0.0)
        if age < PROTECTIVE_UNLOCK_S:
            raise ArmError(f"{self.name}: protective stop cannot be unlocked for {PROTECTIVE_UNLOCK_S:.0f} s "
                           f"after it happened ({age:.1f} s so far); wait and confirm again")
        self.safety, self.safety_message = SafetyStatus.NORMAL, ""
        self._status = MotionProgress(MotionStatus.IDLE)

    def info(self) -> dict[str, str]:
        return {"name": self.name, "model": "UR10 (pybullet twin)", "joints": "6"}


class SimGripper(Gripper):
    name = "sim parallel gripper"

    def __init__(self, world: SimWorld, cfg: CellConfig):
        self.world, self.cfg = world, cfg
        self.max_width = cfg.gripper.max_width
        self._busy_until = -1.0
        self._closing = False
        self._status = MotionProgress(MotionStatus.IDLE)
        self._still = 0
        self._force = 0.0   # of the last open or close, N
        self._holding = False  # force control: each finger presses with ``_force`` (else the position motors)
        self._target_width = self.max_width  # of the last open or close, m
        world.step_hooks.hooks.append(self._on_step)

    def _on_step(self) -> None:
        # pybullet clears joint forces after every step: the holding force is applied again before each one.
        if self._holding:
            pb = self.world.pb
            for j in self.world.finger_joints:
                pb.setJointMotorControl2(self.world.robot, j, pb.TORQUE_CONTROL, force=-self._force,
                                         physicsClientId=self.world.client)

    def _hold(self) -> None:
        """Stalled on an object: from now on each finger presses with the close's force, as a force-controlled
        gripper holds. A position motor still driving a blocked finger is a velocity constraint, and how hard it
        holds in pybullet's solver depends on its speed limit, not only on its force limit: held objects were lost
        in the lift at a slower closing speed with the same 20 N (docs/benchmarks.md, *The physics*)."""
        pb = self.world.pb
        for j in self.world.finger_joints:
            pb.setJointMotorControl2(self.world.robot, j, pb.VELOCITY_CONTROL, targetVelocity=0.0, force=0.0,
                                     physicsClientId=self.world.client)
        self._holding = True
        self._on_step()

    def _command(self, half: float, force: float) -> None:
        pb = self.world.pb
        self._holding, self._force = False, force
        self._target_width = 2 * half
        for j in self.world.finger_joints:
            pb.setJointMotorControl2(self.world.robot, j, pb.POSITION_CONTROL, targetPosition=half, force=force,
                                     positionGain=self.world.motor_gain(FINGER_GAIN),
                                     maxVelocity=FINGER_SPEED * self.cfg.gripper.speed, physicsClientId=self.world.client)
        # A full stroke at the set speed, and some time to settle.
        stroke_s = self.max_width / (2 * FINGER_SPEED * self.cfg.gripper.speed)
        self._busy_until = self.world.sim_time + max(1.5, stroke_s + 0.5)
        self._status = MotionProgress(MotionStatus.RUNNING)
        self._still = 0

    def open(self, width: float | None = None) -> None:
        w = self.max_width if width is None else float(np.clip(width, 0.0, self.max_width))
        self._closing = False
        self._command(w / 2, self.cfg.gripper.force * 2)

    def close(self, force: float | None = None) -> None:
        self._closing = True
        self._command(0.0, float(force if force is not None else self.cfg.gripper.force))

    def _finger_states(self):
        return self.world.pb.getJointStates(self.world.robot, self.world.finger_joints,
                                            physicsClientId=self.world.client)

    def poll(self) -> MotionProgress:
        if self._status.status is not MotionStatus.RUNNING:
            return self._status
        self.world.step(max(1, int(round(min(self.cfg.sim.poll_dt, 0.05) / self.world.dt))))
        st = self._finger_states()
        speed = max(abs(s[1]) for s in st)
        self._still = self._still + 1 if speed < 0.002 else 0
        # A close ends where the fingers stall (on an object or on each other). An open ends at its opening: fingers
        # that have just pressed on an object can stand still for up to half a second before pybullet's solver
        # lets them go (a 22 mm part was still squeezed when the tree moved on and rode back with the arm), so
        # standing still short of it is not done until the stroke's time is up.
        arrived = self._closing or self.world.finger_width() >= self._target_width - OPEN_TOLERANCE
        if (self._still >= 2 and arrived) or self.world.sim_time >= self._busy_until:
            self._status = MotionProgress(MotionStatus.SUCCEEDED)
            if self._closing and self.world.finger_width() > self.cfg.gripper.object_detect_width:
                self._hold()
        return self._status

    def state(self) -> GripperState:
        width = self.world.finger_width()
        busy = self._status.status is MotionStatus.RUNNING
        detected = self._closing and not busy and width > self.cfg.gripper.object_detect_width
        return GripperState(width=width, object_detected=bool(detected), busy=busy,
                            force=self.cfg.gripper.force if self._closing else 0.0)


class SimCamera(Camera):
    name = "sim L515"

    def __init__(self, world: SimWorld, cfg: CellConfig, rng: np.random.Generator):
        from sim_backend.noise import DepthNoise

        self.world, self.cfg, self.rng = world, cfg, rng
        self._noise = DepthNoise(pixel_std=cfg.camera.depth_noise_std)
        self._count = 0

    def capture(self, timeout_s: float = 2.0) -> RGBDFrame:
        try:
            color, depth, _ = self.world.render()
        except Exception as err:  # noqa: BLE001 - pybullet raises plain errors
            raise CameraError(f"sim camera render failed: {err}") from err
        cam = self.cfg.camera
        if cam.depth_noise:
            # The same ToF-like model the training data is made with (sim_backend/noise.py).
            depth = self._noise.apply(depth, self.rng).astype(np.float32)
        self._count += 1
        return RGBDFrame(color=color, depth=depth, intrinsics=self.world.intrinsics,
                         T_base_camera=self.world.T_base_camera, stamp_s=self.world.sim_time,
                         frame_id=self._count)


class SimOracleImpl(SimOracle):
    def __init__(self, world: SimWorld):
        self.world = world
        self._recording = False
        self._target: int | None = None
        self._touches: set[tuple[int, int]] | None = None   # (body, robot link) touched; None until an attempt
        self._near: set[tuple[int, int]] = set()             # (body, robot link) within the contact margin only
        self._diag = AttemptDiagnostics()
        self.placed_total = 0
        world.step_hooks.hooks.append(self._on_step)

    def objects_in_bin(self) -> int:
        return int(sum(bool(self.world.in_bin(o.body, self.world.cfg.bin)) for o in self.world.objects))

    def objects_placed(self) -> int:
        """Objects in the place bin or falling into it; not one that still touches the gripper or the arm (held
        over it, or caught on a finger after the release: it is carried away with the next move)."""
        w = self.world
        here = sum(bool(w.in_bin(o.body, w.cfg.place_bin, column=True))
                   and not w.pb.getContactPoints(bodyA=w.robot, bodyB=o.body, physicsClientId=w.client)
                   for o in w.objects)
        return int(self.placed_total + here)

    def begin_attempt(self, target_point: np.ndarray | None = None, grasp=None) -> None:
        self._touches = set()
        self._near = set()
        self._target = None
        self._diag = AttemptDiagnostics()
        if grasp is not None:
            hits = self._closing_line_hits(grasp)
            self._target = self._across(hits)
        if self._target is None and target_point is not None:
            pb = self.world.pb
            cam = self.world.T_base_camera[:3, 3]
            p = np.asarray(target_point, dtype=float)
            end = p + 0.02 * (p - cam) / max(np.linalg.norm(p - cam), 1e-9)
            hit = pb.rayTest(cam.tolist(), end.tolist(), physicsClientId=self.world.client)[0]
            self._target = hit[0] if self._object(hit[0]) is not None else self._nearest_object(p)
        self._recording = True
        if grasp is not None:
            self._diag = self._measure_grasp(grasp, self._target, hits)

    def _closing_line_hits(self, grasp) -> tuple:
        """pybullet's ray hits along ``grasp``'s closing line, from just outside each open pad to its centre."""
        c = np.asarray(grasp.center, dtype=float)
        b = np.asarray(grasp.baseline, dtype=float)
        reach = grasp.width / 2 + 0.02
        return tuple(self.world.pb.rayTestBatch([(c - reach * b).tolist(), (c + reach * b).tolist()],
                                                [c.tolist(), c.tolist()], physicsClientId=self.world.client))

    def _across(self, hits) -> int | None:
        """The object a grasp closes across: the one both rays along its closing line (``hits``,
        :meth:`_closing_line_hits`) meet first (None when they meet different bodies, or none). A grasp's contacts
        lie on the sides of its object, where the camera's ray to a contact can pass beside it to the floor."""
        bodies = {h[0] for h in hits}
        body = bodies.pop() if len(bodies) == 1 else None
        return body if self._object(body) is not None else None

    def _nearest_object(self, p: np.ndarray, within: float = 0.01) -> int | None:
        """The object whose surface a short ray from ``p`` (or toward it) meets first, within ``within`` m along
        the six axis directions (rays only: the scene is not touched)."""
        pb = self.world.pb
        p = np.asarray(p, dtype=float)
        dirs = np.vstack([np.eye(3), -np.eye(3)]) * within
        starts = [*(p.tolist() for _ in dirs), *((p + d).tolist() for d in dirs)]
        ends = [*((p + d).tolist() for d in dirs), *(p.tolist() for _ in dirs)]
        objects = {o.body for o in self.world.objects}
        hits = [(h[2] if i < len(dirs) else 1.0 - h[2], h[0])
                for i, h in enumerate(pb.rayTestBatch(starts, ends, physicsClientId=self.world.client))
                if h[0] in objects]
        return min(hits)[1] if hits else None

    def mark_closing(self) -> None:
        self._recording = False
        self._diag = replace(self._diag, opening_before_close_m=self.world.finger_width())

    # -- diagnostics (the benchmark's --diagnose) -----------------------------------------------------------
    def _object(self, body: int | None):
        return next((o for o in self.world.objects if o.body == body), None)

    def _measure_grasp(self, grasp, body: int | None, hits) -> AttemptDiagnostics:
        """The target object ``body`` and the grasp measured against the true scene before any motion; ``hits``:
        the grasp's :meth:`_closing_line_hits`."""
        pb, w = self.world.pb, self.world
        obj = self._object(body)
        if obj is None:
            return AttemptDiagnostics()
        dyn = pb.getDynamicsInfo(obj.body, -1, physicsClientId=w.client)
        c = np.asarray(grasp.center, dtype=float)
        # The rays along the closing line from just outside the open pads inward: where they first meet the target
        # (None when something else is in the way).
        extent = offset = None
        if all(h[0] == obj.body for h in hits):
            near, far = (float(np.linalg.norm(np.asarray(h[3]) - c)) for h in hits)
            extent = float(np.linalg.norm(np.asarray(hits[0][3]) - np.asarray(hits[1][3])))
            offset = abs(near - far) / 2
        top = pb.rayTest([c[0], c[1], c[2] + 0.5], [c[0], c[1], c[2] - 0.05], physicsClientId=w.client)[0]
        if top[0] == obj.body:
            top_z = float(top[3][2])
        else:  # something else lies on it there: its bounding box's top
            top_z = float(pb.getAABB(obj.body, physicsClientId=w.client)[1][2])
        return AttemptDiagnostics(target=obj.name, target_mass_kg=float(dyn[0]), target_friction=float(dyn[1]),
                                  extent_m=extent, centre_offset_m=offset,
                                  top_above_pads_m=top_z - float(c[2]))

    def _between_pads(self) -> tuple[int | None, float, tuple]:
        """The object both pads touch, the summed normal force of their contacts on it, and those contacts (left
        pad's, right pad's; empty when none)."""
        pb, w = self.world.pb, self.world
        left, right = w.finger_joints
        for o in w.objects:
            cl = pb.getContactPoints(bodyA=w.robot, bodyB=o.body, linkIndexA=left, physicsClientId=w.client)
            cr = pb.getContactPoints(bodyA=w.robot, bodyB=o.body, linkIndexA=right, physicsClientId=w.client)
            if cl and cr:
                return o.body, float(sum(p[9] for p in cl) + sum(p[9] for p in cr)), (cl, cr)
        return None, 0.0, ()

    def _grip_geometry(self, body: int, cl, cr) -> tuple[float | None, float | None]:
        """The larger of the pads' angles (deg) between the object's surface normal and the closing line, and the
        lever of its weight about that line (m) (``AttemptDiagnostics``), from the pads' contacts of
        :meth:`_between_pads`."""
        pb, w = self.world.pb, self.world
        # Contact rows: [5] position on the finger, [7] normal on the object (pointing to the finger), [9] force.
        pos = [np.array([p[5] for p in c]) for c in (cl, cr)]
        force = [np.array([max(p[9], 0.0) for p in c]) + 1e-12 for c in (cl, cr)]
        mid = [(x * f[:, None]).sum(axis=0) / f.sum() for x, f in zip(pos, force)]
        u = mid[1] - mid[0]   # the closing line, left pad to right pad
        if np.linalg.norm(u) < 1e-6:
            return None, None
        u /= np.linalg.norm(u)
        angles = []
        for c, f, toward in ((cl, force[0], -u), (cr, force[1], u)):
            n = (np.array([p[7] for p in c]) * f[:, None]).sum(axis=0)
            if np.linalg.norm(n) < 1e-9:
                return None, None
            n /= np.linalg.norm(n)
            angles.append(float(np.degrees(np.arccos(np.clip(n @ toward, -1.0, 1.0)))))
        com = np.asarray(pb.getBasePositionAndOrientation(body, physicsClientId=w.client)[0])
        r = com - (mid[0] + mid[1]) / 2
        # The weight's torque about the closing line over the weight: the COM's horizontal distance from a level line.
        return max(angles), abs(float(u[0] * r[1] - u[1] * r[0]))

    def closed(self) -> None:
        body, force, contacts = self._between_pads()
        if self._target is None:  # no object lay across the grasp: what the pads close on is its target
            self._target = body
        angle, lever = self._grip_geometry(body, *contacts) if body is not None else (None, None)
        width = self.world.finger_width()
        self._diag = replace(self._diag, held_at_close=body is not None, close_force_n=force,
                             width_at_close_m=width, contact_angle_deg=angle, lever_arm_m=lever)

    def diagnostics(self) -> AttemptDiagnostics:
        if self._touches is None:
            return self._diag
        touched = (f"target {t}" if b == self._target else t for b, t in self._touch_names())
        near = (t for b, t in self._touch_names(self._near - self._touches) if b != self._target)
        return replace(self._diag, touched_before_close="; ".join(sorted(touched)),
                       near_before_close="; ".join(sorted(near)))

    def _names(self) -> dict[int, str]:
        names = {b: "bin" for b in self.world.bin_bodies}
        names.update({b: "place_bin" for b in self.world.place_bin_bodies})
        names[self.world.ground] = "ground"
        names.update({o.body: o.name for o in self.world.objects})
        return names

    def _touch_names(self, pairs: set[tuple[int, int]] | None = None) -> list[tuple[int, str]]:
        """(body, "name:link") of ``pairs`` (body, robot link), each once; by default, everything the robot
        touched while recording."""
        names, links = self._names(), self.world.link_names
        pairs = self._touches if pairs is None else pairs
        return sorted({(b, f"{names.get(b, f'body{b}')}:{links.get(link, link)}") for b, link in pairs})

    def _on_step(self) -> None:
        if not self._recording:
            return
        pts = self.world.pb.getContactPoints(bodyA=self.world.robot, physicsClientId=self.world.client)
        robot = self.world.robot
        # pybullet reports a contact point wherever two shapes come within its contact margin (about 1 mm about a
        # mesh), gap or not: a touch is a point the solver pushed on.
        for c in pts:
            if c[2] != robot:
                (self._touches if c[9] > 0.0 else self._near).add((c[2], c[3]))

    def attempt_truth(self) -> AttemptTruth:
        held = self._between_pads()[0]
        self._diag = replace(self._diag, held_after_lift=held is not None)
        hits = tuple(sorted({t for b, t in self._touch_names() if b != self._target}))
        return AttemptTruth(held_object=held, collision=bool(hits), collision_with=hits)

    def sim_time_s(self) -> float:
        return self.world.sim_time

    def objects_left(self) -> tuple[LeftObject, ...]:
        """Each object still in the pick bin: its gap to the nearest wall (pybullet's closest points between the
        collision shapes, up to 0.5 m), its top above the floor and whether it touches another object."""
        w = self.world
        pb, c = w.pb, w.client
        bodies = {o.body for o in w.objects}
        floor_z = w.cfg.bin.center[2]
        out = []
        for o in w.objects:
            if not w.in_bin(o.body, w.cfg.bin):
                continue
            gaps = [p[8] for wall in w.bin_bodies[1:]
                    for p in pb.getClosestPoints(o.body, wall, 0.5, physicsClientId=c)]
            touching = any(p[2] in bodies and p[2] != o.body
                           for p in pb.getContactPoints(bodyA=o.body, physicsClientId=c))
            top = float(pb.getAABB(o.body, physicsClientId=c)[1][2])
            out.append(LeftObject(name=o.name, wall_gap_m=round(float(min(gaps, default=0.5)), 4),
                                  height_m=round(top - floor_z, 4), on_object=touching))
        return tuple(out)

    def clear_placed(self) -> int:
        """Remove objects resting in the place bin (they were delivered); returns how many."""
        gone = [o for o in self.world.objects if self.world.in_bin(o.body, self.world.cfg.place_bin)]
        for o in gone:
            self.world.remove_object(o.body)
        self.placed_total += len(gone)
        return len(gone)


@dataclass
class SimBackend(Backend):
    """The sim cell's devices and the :class:`SimWorld` they move in (``world``: for tests, faults and the GUI).
    A motion advances the physics each time it is polled, so nothing waits between polls or ticks."""

    world: SimWorld | None = None

    realtime = False

    def close(self) -> None:
        """Disconnect the devices, then close the world (its pybullet client)."""
        self.disconnect()
        if self.world is not None:
            self.world.close()


def make_sim_backend(cfg: CellConfig, rng: np.random.Generator | None = None) -> SimBackend:
    rng = rng if rng is not None else np.random.default_rng(cfg.sim.seed)
    world = SimWorld(cfg, rng)
    world.spawn_objects(cfg.sim.objects)
    return SimBackend(camera=SimCamera(world, cfg, np.random.default_rng(rng.integers(2**32))),
                      arm=SimArm(world, cfg), gripper=SimGripper(world, cfg),
                      oracle=SimOracleImpl(world), kind="sim", world=world)
