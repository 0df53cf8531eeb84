"""Device interfaces shared by the sim and the real cell.

Nothing above ``cell/`` knows which implementation it holds. Motions never block: ``move_*``, ``open`` and
``close`` start an action and return at once; the caller polls ``poll()`` until it reports SUCCEEDED or FAILED,
and may ``stop()`` it at any time (py_trees: start in ``initialise``, poll in ``update``, stop in
``terminate``).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

from cell.types import GripperState, MotionProgress, RGBDFrame, RobotState


class Camera(abc.ABC):
    """A calibrated RGB-D camera whose pose in the base frame is known (``T_base_camera`` of each frame)."""

    name: str = "camera"

    def connect(self) -> None:
        """Open the device. Raises :class:`cell.errors.CameraError` naming the device and the fix."""

    def disconnect(self) -> None:
        """Release the device; safe to call twice."""

    @abc.abstractmethod
    def capture(self, timeout_s: float = 2.0) -> RGBDFrame:
        """Return one aligned frame or raise :class:`cell.errors.CameraError` (timeout, no device)."""

    def info(self) -> dict[str, str]:
        """Model, SDK version, serial, stream profile: what ``--dry-run`` prints."""
        return {"name": self.name}


class Arm(abc.ABC):
    """A 6-axis arm with its TCP at the gripper's fingertip centre."""

    name: str = "arm"

    def connect(self) -> None:
        pass

    @property
    def kinematics(self):
        """The :class:`planning.kinematics.Kinematics` this arm moves by (a real arm: known once connected)."""
        from planning.kinematics import NOMINAL_UR10

        return NOMINAL_UR10

    def kinematics_check(self):
        """The device's own TCP pose compared with the model's FK at the current joints
        (:class:`planning.kinematics.KinematicsCheck`), measured at connect; None when the device computes no
        TCP of its own."""
        return None

    def disconnect(self) -> None:
        pass

    @abc.abstractmethod
    def move_joints(self, q: np.ndarray, speed: float, accel: float) -> None:
        """Start a joint-space move to ``q`` (rad) at ``speed`` rad/s, ``accel`` rad/s^2."""

    @abc.abstractmethod
    def move_linear(self, T_base_tcp: np.ndarray, speed: float, accel: float) -> None:
        """Start a straight-line TCP move to ``T_base_tcp`` at ``speed`` m/s, ``accel`` m/s^2."""

    @abc.abstractmethod
    def poll(self) -> MotionProgress:
        """Advance/inspect the current motion. IDLE when none was started."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop any motion now (decelerate and hold)."""

    @abc.abstractmethod
    def state(self) -> RobotState:
        """Joints, TCP pose, robot mode and safety status, read now."""

    def recover(self) -> None:
        """Clear a protective stop and make the arm ready to move again (the caller has the operator's
        confirmation). Raises :class:`cell.errors.ArmError` with the reason when that is not possible."""
        from cell.errors import ArmError

        raise ArmError(f"{self.name} cannot recover from a stop by itself; restart the run")

    def info(self) -> dict[str, str]:
        """Model, versions, serials: what ``--dry-run`` prints."""
        return {"name": self.name}

    def reconnecting(self) -> bool:
        """True while the arm is re-establishing a lost connection by itself (the run loop then waits for it)."""
        return False


class Gripper(abc.ABC):
    """A parallel two-finger gripper."""

    name: str = "gripper"
    max_width: float = 0.085

    def connect(self) -> None:
        pass

    def disconnect(self) -> None:
        pass

    @abc.abstractmethod
    def open(self, width: float | None = None) -> None:
        """Start opening to ``width`` m (default: fully)."""

    @abc.abstractmethod
    def close(self, force: float | None = None) -> None:
        """Start closing with at most ``force`` N until the fingers stall or meet."""

    @abc.abstractmethod
    def poll(self) -> MotionProgress:
        pass

    @abc.abstractmethod
    def state(self) -> GripperState:
        pass

    def info(self) -> dict[str, str]:
        return {"name": self.name}


@dataclass(frozen=True)
class AttemptTruth:
    """What only a simulator knows about one grasp attempt, used to score outcomes honestly."""

    held_object: int | None
    collision: bool
    collision_with: tuple[str, ...] = ()


@dataclass(frozen=True)
class AttemptDiagnostics:
    """What only a simulator knows about why one grasp attempt went as it did (the benchmark's ``--diagnose``).
    Lengths in m, forces in N; None where it could not be measured.

    - ``target``: model name of the object seen at the grasp's contact point (None: no object there).
    - ``target_mass_kg``, ``target_friction``: its mass and friction coefficient.
    - ``extent_m``: the object's true extent along the closing line through the grasp centre, at pad height.
    - ``centre_offset_m``: how far the grasp centre lies from the middle of that extent, along the closing line
      (the first pad to arrive pushes the object by about this much before the other one meets it).
    - ``top_above_pads_m``: how far the object's top above the grasp centre stands above the pads' centre.
    - ``opening_before_close_m``: the fingers' opening when the close began; wider than the opening the
      approach started with where the fingers came down on an object and were pushed apart.
    - ``held_at_close``: the target (or another object) touched by both pads when the close ended.
    - ``close_force_n``: summed normal force of the pads' contacts on that object when the close ended.
    - ``width_at_close_m``: the fingers' opening when the close ended.
    - ``contact_angle_deg``: at the close, the larger of the two pads' angles between the object's surface normal
      at the pad (force-weighted over its contact points) and the closing line. Above the friction angle
      ``atan(target_friction)`` the squeeze alone cannot hold the object: it slides out along the surface.
    - ``lever_arm_m``: at the close, the lever of the object's weight about the closing line (its torque about
      the line over the weight; for a level line, the centre of mass's horizontal distance from it): the object
      turns in the grasp when the pads cannot resist that torque.
    - ``held_after_lift``: an object between both pads after the lift (whatever the gripper reported).
    - ``touched_before_close``: what the arm and gripper touched from the start of the attempt until the close
      (``body:link``, ``; ``-joined, the target included; ``""``: nothing): where an approach stopped short, what
      stopped it. A touch is a contact the physics pushed on.
    - ``near_before_close``: what came within the simulator's contact margin (about 1 mm) of the arm or
      gripper in the same span without being touched, the target left out (same format): near misses, which
      are no collision.
    """

    target: str | None = None
    target_mass_kg: float | None = None
    target_friction: float | None = None
    extent_m: float | None = None
    centre_offset_m: float | None = None
    top_above_pads_m: float | None = None
    opening_before_close_m: float | None = None
    held_at_close: bool | None = None
    close_force_n: float | None = None
    width_at_close_m: float | None = None
    contact_angle_deg: float | None = None
    lever_arm_m: float | None = None
    held_after_lift: bool | None = None
    touched_before_close: str | None = None
    near_before_close: str | None = None


@dataclass(frozen=True)
class LeftObject:
    """An object still in the bin when a benchmark round ended, as the simulator knows it (``--diagnose``
    tabulates them by how the round ended). Lengths in m.

    - ``name``: its model name.
    - ``wall_gap_m``: the smallest distance between its shape and the bin's four walls (0 or less: touching or
      leaning on a wall). A pad needs a finger's thickness and its clearance beside the part
      (``gripper.finger_thickness + gripper.approach_clearance``).
    - ``height_m``: how high its top (the top of its bounding box) stands above the bin's floor.
    - ``on_object``: it touches another object (lies on one, or leans on one).
    """

    name: str
    wall_gap_m: float
    height_m: float
    on_object: bool


class SimOracle(abc.ABC):
    """Ground truth a sim backend exposes for scoring. The tree never uses it to decide what to do."""

    @abc.abstractmethod
    def objects_in_bin(self) -> int: ...

    @abc.abstractmethod
    def objects_placed(self) -> int:
        """Objects delivered to the place bin since the run started."""

    @abc.abstractmethod
    def begin_attempt(self, target_point: np.ndarray | None = None, grasp: object | None = None) -> None:
        """Start recording contacts of the gripper and arm with anything but the target: the object ``grasp``
        (a :class:`cell.types.Grasp`) closes across, else the object seen at ``target_point`` (the grasp's
        contact point), else the one the pads close on. ``grasp``, when given, is measured against the true scene
        for :meth:`diagnostics`."""

    @abc.abstractmethod
    def mark_closing(self) -> None:
        """The gripper starts closing: contacts from now on are part of the grasp, not collisions."""

    def closed(self) -> None:
        """The gripper finished closing: note what lies between the pads (for :meth:`diagnostics`)."""

    def diagnostics(self) -> AttemptDiagnostics:
        """Why the current attempt went as it did, as far as the simulator knows (empty when not measured)."""
        return AttemptDiagnostics()

    @abc.abstractmethod
    def attempt_truth(self) -> AttemptTruth: ...

    @abc.abstractmethod
    def sim_time_s(self) -> float: ...

    def objects_left(self) -> tuple[LeftObject, ...]:
        """The objects still in the bin, where each lies (empty when not measured)."""
        return ()


@dataclass
class Backend:
    """The devices of one cell, built by :func:`cell.factory.make_backend`. ``oracle`` is None on a real cell.

    The devices of this class move in real time; a simulator whose motions advance its physics as they are
    polled is a subclass (:class:`sim_backend.backend.SimBackend`) that says so with :attr:`realtime`.
    """

    camera: Camera
    arm: Arm
    gripper: Gripper
    oracle: SimOracle | None = None
    kind: str = "sim"

    #: True when the devices move in real time, so whoever waits on them sleeps between polls and ticks; False
    #: when polling a motion is what advances it (a simulator): then nothing sleeps.
    realtime = True

    def tick_period_s(self, tick_hz: float) -> float:
        """Seconds from one tick of the tree to the next: ``1 / tick_hz`` for devices that move in real time
        (``cycle.tick_hz``), 0 when every poll advances the motion (ticked as fast as it goes)."""
        return 1.0 / tick_hz if self.realtime else 0.0

    def poll_pause_s(self, seconds: float) -> float:
        """How long to sleep between two polls of a motion one waits for: ``seconds`` for devices that move in
        real time, 0 when every poll advances the motion."""
        return seconds if self.realtime else 0.0

    def connect(self) -> None:
        """Connect every device; an arm whose controller's TCP does not match the kinematic model (the wrong
        robot.model, TCP offset or calibration) is refused with :class:`cell.errors.KinematicsError`. Whatever
        was connected is disconnected again when one device fails."""
        try:
            for dev in (self.camera, self.arm, self.gripper):
                dev.connect()
                if dev is self.arm:
                    check = self.arm.kinematics_check()
                    if check is not None and not check.ok:
                        from cell.errors import KinematicsError

                        raise KinematicsError(f"{check.line}. {check.advice}")
        except BaseException:
            self.disconnect()
            raise

    def disconnect(self) -> None:
        for dev in (self.gripper, self.arm, self.camera):
            try:
                dev.disconnect()
            except Exception:  # noqa: BLE001 - best effort on shutdown, the cause is logged by the caller
                pass

    def close(self) -> None:
        """Release everything the backend holds at the end of a run: its devices (:meth:`disconnect`), and what
        a subclass holds besides (a simulator: its world)."""
        self.disconnect()
