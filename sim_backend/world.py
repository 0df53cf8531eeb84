"""The pybullet twin of the cell: bins, random objects, a top-down depth camera, a UR10 with a gripper.

DIRECT mode (headless) unless ``gui``; everything random comes from one ``numpy.random.Generator`` so a seed
reproduces a scene. The world knows nothing of the tree: the sim backend (``sim_backend/backend.py``) drives it
through the device interfaces.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from cell.config import BinConfig, CellConfig, default_intrinsics
from cell.errors import DeviceError
from cell.types import CameraIntrinsics
from sim_backend.objects import fits_gripper, unit_volume, urdf_path
from sim_backend.robot_urdf import write_urdf

#: The physics rate the motor gains below (and in backend.py) are given for; ``SimWorld.motor_gain`` converts.
GAIN_REFERENCE_HZ = 240.0
#: pybullet's own default position gain, used where no other is set.
DEFAULT_MOTOR_GAIN = 0.1
#: A dropped scene settles at most this long (sim s), and at least 1.5 s.
SETTLE_MAX_S = 5.0
#: ... and counts as at rest when no point of an object within 5 cm of its centre moves faster (m/s).
STILL_SPEED = 0.003
#: The most force (N) the fingers' coupling (``sim.coupled_fingers``) applies to keep them level: a linkage is
#: far stiffer than the grip, so this only bounds the solver.
FINGER_COUPLING_N = 500.0



def camera_pose_above(bin_cfg: BinConfig, height: float) -> np.ndarray:
    """``T_base_camera`` of a camera looking straight down at the bin centre from ``height`` above its floor.
    OpenCV axes: x_cam = +x_base, y_cam = -y_base, z_cam = -z_base."""
    T = np.eye(4)
    T[:3, :3] = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    cx, cy, cz = bin_cfg.center
    T[:3, 3] = (cx, cy, cz + height)
    return T


@dataclass
class SceneObject:
    body: int
    urdf_index: int
    scale: float
    name: str


@dataclass
class StepHooks:
    """Callbacks run after every physics step (motion controllers, contact monitors)."""

    hooks: list[Callable[[], None]] = field(default_factory=list)

    def run(self) -> None:
        for h in list(self.hooks):
            h()


class SimWorld:
    def __init__(self, cfg: CellConfig, rng: np.random.Generator, gui: bool | None = None):
        import pybullet as pb  # lazy: the real backend never imports pybullet
        import pybullet_data

        self.pb = pb
        self.cfg = cfg
        self.rng = rng
        self.gui = cfg.sim.gui if gui is None else gui
        if self.gui and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            # pybullet's GUI calls exit() when it finds no X server: refuse before it takes the process down.
            raise DeviceError("--gui needs a display (DISPLAY is not set); run headless without --gui, "
                              "or under xvfb-run")
        self.client = pb.connect(pb.GUI if self.gui else pb.DIRECT)
        if self.client < 0:
            raise DeviceError("pybullet could not start (GUI needs a display; run without --gui)")
        self.data_path = Path(pybullet_data.getDataPath())
        self.dt = 1.0 / cfg.sim.physics_hz
        self.sim_time = 0.0
        self.step_hooks = StepHooks()
        pb.resetSimulation(physicsClientId=self.client)
        pb.setGravity(0, 0, -9.81, physicsClientId=self.client)
        pb.setTimeStep(self.dt, physicsClientId=self.client)
        pb.setPhysicsEngineParameter(numSolverIterations=cfg.sim.solver_iterations, physicsClientId=self.client)
        if self.gui:
            pb.configureDebugVisualizer(pb.COV_ENABLE_GUI, 0, physicsClientId=self.client)
        self.ground = pb.loadURDF(str(self.data_path / "plane.urdf"), [0, 0, -0.30], physicsClientId=self.client)
        self.bin_bodies = self._make_bin(cfg.bin, (0.55, 0.55, 0.6, 1))
        self.place_bin_bodies = self._make_bin(cfg.place_bin, (0.4, 0.6, 0.4, 1))
        self._tmp = tempfile.TemporaryDirectory(prefix="binpick-urdf-")
        urdf = write_urdf(Path(self._tmp.name) / "ur10_gripper.urdf", cfg.gripper,
                          cfg.motion.joint_lower, cfg.motion.joint_upper, cfg.robot.kinematics())
        self.robot = pb.loadURDF(str(urdf), [0, 0, 0], useFixedBase=True,
                                 flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=self.client)
        self._index_robot()
        self.objects: list[SceneObject] = []
        self._split_specs = None
        self._user_parts: dict = {}
        self.intrinsics: CameraIntrinsics = default_intrinsics(cfg.camera)
        self.T_base_camera = camera_pose_above(cfg.bin, cfg.camera.height_above_bin)
        self._setup_camera_matrices()
        self.set_joints(np.asarray(cfg.motion.home_joints))

    # ----------------------------------------------------------------------------------------------- building
    def _make_bin(self, b: BinConfig, rgba) -> tuple[int, ...]:
        pb, c = self.pb, self.client
        cx, cy, cz = b.center
        t = b.wall_thickness
        hx, hy, hz = b.size_x / 2, b.size_y / 2, b.wall_height / 2
        boxes = [  # (half extents, centre)
            ((hx + t, hy + t, t / 2), (cx, cy, cz - t / 2)),                # floor, top surface at cz
            ((t / 2, hy + t, hz), (cx + hx + t / 2, cy, cz + hz)),
            ((t / 2, hy + t, hz), (cx - hx - t / 2, cy, cz + hz)),
            ((hx, t / 2, hz), (cx, cy + hy + t / 2, cz + hz)),
            ((hx, t / 2, hz), (cx, cy - hy - t / 2, cz + hz)),
        ]
        bodies = []
        for he, pos in boxes:
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=he, physicsClientId=c)
            vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=he, rgbaColor=rgba, physicsClientId=c)
            body = pb.createMultiBody(0, col, vis, pos, physicsClientId=c)
            pb.changeDynamics(body, -1, lateralFriction=0.6, physicsClientId=c)
            bodies.append(body)
        return tuple(bodies)

    def _index_robot(self) -> None:
        pb, c = self.pb, self.client
        names = {}
        self.link_names: dict[int, str] = {-1: "base_link"}
        for j in range(pb.getNumJoints(self.robot, physicsClientId=c)):
            info = pb.getJointInfo(self.robot, j, physicsClientId=c)
            names[info[1].decode()] = j
            names["link:" + info[12].decode()] = j
            self.link_names[j] = info[12].decode()
        self.arm_joints = [names[f"joint{i}"] for i in range(1, 7)]
        self.finger_joints = [names["finger_left_joint"], names["finger_right_joint"]]
        self.tool_link = names["link:tool0"]
        self.gripper_links = {self.tool_link, *self.finger_joints}
        for j in self.finger_joints:
            pb.changeDynamics(self.robot, j, lateralFriction=1.0, spinningFriction=0.002,
                              jointLowerLimit=0.0, jointUpperLimit=self.cfg.gripper.max_width / 2,
                              physicsClientId=c)
        if self.cfg.sim.coupled_fingers:
            # A parallel gripper's linkage: both fingers always open by the same amount (joint values equal).
            left, right = self.finger_joints
            gear = pb.createConstraint(self.robot, left, self.robot, right, pb.JOINT_GEAR, [1, 0, 0],
                                       [0, 0, 0], [0, 0, 0], physicsClientId=c)
            pb.changeConstraint(gear, gearRatio=-1, erp=0.2, maxForce=FINGER_COUPLING_N, physicsClientId=c)

    def _draw_model(self, rng: np.random.Generator) -> tuple[str, int, str, tuple[float, float]]:
        """(urdf path, random_urdfs index or -1, name, scale range) of one model of the configured split."""
        split = self.cfg.sim.object_split
        if self.cfg.sim.objects_dir:
            return self._draw_user_model(rng)
        if split == "all":
            idx = int(rng.integers(0, 1000))
            return str(urdf_path(self.data_path, idx)), idx, f"obj{idx:03d}", tuple(self.cfg.sim.object_scale)
        if self._split_specs is None:
            from sim_backend.splits import object_split

            self._split_specs = object_split(self.data_path, self.cfg.sim.object_scale).objects(split)
        spec = self._split_specs[int(rng.integers(0, len(self._split_specs)))]
        idx = spec.random_index if spec.random_index is not None else -1
        return str(self.data_path / spec.urdf), idx, spec.name.replace(":", ""), spec.scale

    def _draw_user_model(self, rng: np.random.Generator) -> tuple[str, int, str, tuple[float, float]]:
        """One of the parts of ``sim.objects_dir`` (sim_backend/user_objects.py), as :meth:`_draw_model`."""
        from sim_backend.user_objects import load_objects_dir

        parts = load_objects_dir(self.cfg.sim.objects_dir, self.cfg.gripper.max_width).objects
        part = parts[int(rng.integers(0, len(parts)))]
        self._user_parts[part.urdf] = part
        return part.urdf, -1, part.name, part.scale

    def spawn_objects(self, n: int, max_tries: int | None = None) -> list[SceneObject]:
        """Drop ``n`` objects that fit the gripper into the pick bin and let them settle. Each gets a mass from
        the configured density range (times its convex-hull volume) and a friction coefficient from the
        configured range. The drop settles at ``sim.drop_physics_hz`` whatever the cell's rate, so the same seed
        makes the same scene at any ``sim.physics_hz``."""
        pb, c, sim = self.pb, self.client, self.cfg.sim
        tries = max_tries if max_tries is not None else 20 * max(n, 1)
        drop_dt = 1.0 / (sim.drop_physics_hz or sim.physics_hz)
        run_dt, switch = self.dt, abs(drop_dt - self.dt) > 1e-12
        if switch:
            pb.setTimeStep(drop_dt, physicsClientId=c)
            self.dt = drop_dt
        try:
            placed = self._drop(n, tries)
        finally:
            if switch:
                pb.setTimeStep(run_dt, physicsClientId=c)
                self.dt = run_dt
        return placed

    def _drop(self, n: int, tries: int) -> list[SceneObject]:
        pb, c, rng = self.pb, self.client, self.rng
        b = self.cfg.bin
        sim = self.cfg.sim
        gmax = self.cfg.gripper.max_width
        placed: list[SceneObject] = []
        for k in range(tries):
            if len(placed) >= n:
                break
            path, idx, name, (lo, hi) = self._draw_model(rng)
            scale = float(rng.uniform(lo, hi))
            x = b.center[0] + rng.uniform(-1, 1) * (b.size_x / 2 - 0.07)
            y = b.center[1] + rng.uniform(-1, 1) * (b.size_y / 2 - 0.07)
            z = b.center[2] + 0.10 + 0.06 * len(placed)
            orn = pb.getQuaternionFromEuler(rng.uniform(-math.pi, math.pi, 3).tolist())
            if idx >= 0 and not fits_gripper(self.data_path, idx, scale, gmax):
                continue
            try:
                body = pb.loadURDF(path, [x, y, z], orn, globalScaling=scale, physicsClientId=c)
            except pb.error:
                continue
            lo_aabb, hi_aabb = pb.getAABB(body, physicsClientId=c)
            ext = np.asarray(hi_aabb) - np.asarray(lo_aabb)
            if not np.all(np.isfinite(ext)):
                pb.removeBody(body, physicsClientId=c)
                continue
            part = self._user_parts.get(path)
            if part is not None:  # the user's part: its own density and friction where its folder gives them
                vol = part.volume_m3 * scale ** 3
                density = part.density if part.density is not None else (
                    float(rng.uniform(*sim.object_density)) if sim.object_density is not None else None)
                mass = density * vol if density is not None else sim.object_mass
                friction = part.friction if part.friction is not None else float(rng.uniform(*sim.object_friction))
            else:
                if sim.object_density is not None:
                    vol = unit_volume(self.data_path, idx) if idx >= 0 else None
                    vol = vol * scale ** 3 if vol is not None else 0.5 * float(np.prod(ext))
                    mass = float(rng.uniform(*sim.object_density)) * vol
                else:
                    mass = sim.object_mass
                friction = float(rng.uniform(*sim.object_friction))
            pb.changeDynamics(body, -1, mass=mass, lateralFriction=friction,
                              rollingFriction=sim.object_rolling_friction, physicsClientId=c)
            placed.append(SceneObject(body, idx, scale, name))
            self._settle(0.15)
        # The cell's first capture must see a scene at rest: settle, then on until everything is still.
        self._settle(1.5)
        self._settle(SETTLE_MAX_S - 1.5, still=[o.body for o in (*self.objects, *placed)])
        self.objects.extend(placed)
        # Whatever bounced out of the bin is not part of the scene.
        for o in list(self.objects):
            if not self.in_bin(o.body, self.cfg.bin):
                pb.removeBody(o.body, physicsClientId=c)
                self.objects.remove(o)
        return [o for o in placed if o in self.objects]

    def _settle(self, seconds: float, still: list[int] | None = None) -> None:
        """Step ``seconds``; with ``still`` (bodies), stop early once none of them moves faster than
        ``STILL_SPEED`` (checked every 24 steps)."""
        pb, c = self.pb, self.client
        steps = int(seconds / self.dt)
        for i in range(steps):
            if still and i % 24 == 0 and self.fastest(still) < STILL_SPEED:
                break
            pb.stepSimulation(physicsClientId=c)

    def fastest(self, bodies: list[int]) -> float:
        """The largest speed (m/s) of a point within 5 cm of a body's centre of mass, over ``bodies``."""
        pb, c = self.pb, self.client
        v = 0.0
        for b in bodies:
            lin, ang = pb.getBaseVelocity(b, physicsClientId=c)
            v = max(v, float(np.linalg.norm(lin)) + 0.05 * float(np.linalg.norm(ang)))
        return v

    # ----------------------------------------------------------------------------------------------- physics
    def step(self, n: int = 1) -> None:
        pb, c = self.pb, self.client
        t0 = time.perf_counter()
        for _ in range(n):
            pb.stepSimulation(physicsClientId=c)
            self.sim_time += self.dt
            self.step_hooks.run()
        scale = self.cfg.sim.time_scale
        if scale > 0 or self.gui:
            wall = n * self.dt / (scale if scale > 0 else 1.0)
            left = wall - (time.perf_counter() - t0)
            if left > 0:
                time.sleep(left)

    def finger_width(self) -> float:
        """The opening between the pads (m): the two prismatic fingers' joint values."""
        return float(sum(s[0] for s in self.pb.getJointStates(self.robot, self.finger_joints,
                                                              physicsClientId=self.client)))

    def motor_gain(self, gain_at_reference: float) -> float:
        """A position-motor gain that gives the same servo at any physics rate.

        pybullet's position motor removes ``gain`` x the remaining error in each step, so a gain tuned at
        ``GAIN_REFERENCE_HZ`` makes a stiffer, faster servo at a higher rate. Returned: the gain that removes the
        same fraction of the error per second of sim time at ``sim.physics_hz``.
        """
        k = float(np.clip(gain_at_reference, 0.0, 1.0))
        if self.cfg.sim.physics_hz == GAIN_REFERENCE_HZ:
            return k
        return float(1.0 - (1.0 - k) ** (GAIN_REFERENCE_HZ / self.cfg.sim.physics_hz))

    def set_joints(self, q: np.ndarray) -> None:
        pb, c = self.pb, self.client
        for j, v in zip(self.arm_joints, q):
            pb.resetJointState(self.robot, j, float(v), physicsClientId=c)
        pb.setJointMotorControlArray(self.robot, self.arm_joints, pb.POSITION_CONTROL,
                                     targetPositions=[float(v) for v in q], forces=[330.0, 330, 150, 56, 56, 56],
                                     positionGains=[self.motor_gain(DEFAULT_MOTOR_GAIN)] * len(self.arm_joints),
                                     physicsClientId=c)
        half = self.cfg.gripper.max_width / 2
        for j in self.finger_joints:
            pb.resetJointState(self.robot, j, half, physicsClientId=c)
        pb.setJointMotorControlArray(self.robot, self.finger_joints, pb.POSITION_CONTROL,
                                     targetPositions=[half, half], forces=[self.cfg.gripper.force] * 2,
                                     positionGains=[self.motor_gain(DEFAULT_MOTOR_GAIN)] * 2,
                                     physicsClientId=c)

    def joint_positions(self) -> np.ndarray:
        states = self.pb.getJointStates(self.robot, self.arm_joints, physicsClientId=self.client)
        return np.array([s[0] for s in states])

    def tool_pose(self) -> np.ndarray:
        """``T_base_flange`` as the sim sees it (URDF frame of tool0)."""
        st = self.pb.getLinkState(self.robot, self.tool_link, computeForwardKinematics=True,
                                  physicsClientId=self.client)
        T = np.eye(4)
        T[:3, :3] = np.asarray(self.pb.getMatrixFromQuaternion(st[5])).reshape(3, 3)
        T[:3, 3] = st[4]
        return T

    # ----------------------------------------------------------------------------------------------- camera
    def _setup_camera_matrices(self) -> None:
        K = self.intrinsics
        near, far = 0.1, 3.0
        self._near, self._far = near, far
        # OpenGL projection from pinhole intrinsics (principal point may be off centre), for pybullet's
        # TinyRenderer as it rasterises: each pixel is sampled at its corner and the rows come back flipped, so
        # pixel (u, v) sees NDC (2u / w - 1, 1 - 2 (v + 1) / h). With these terms the pixel (u, v) sees the ray
        # of the pinhole model at (u, v), the one perception back-projects it along (a box's top edges land
        # where they are, not a pixel's half off in x and y: tests/test_sim_camera.py).
        w, h = K.width, K.height
        proj = np.zeros((4, 4))
        proj[0, 0] = 2 * K.fx / w
        proj[1, 1] = 2 * K.fy / h
        proj[0, 2] = 1 - 2 * K.cx / w
        proj[1, 2] = 2 * (K.cy + 1) / h - 1
        proj[2, 2] = -(far + near) / (far - near)
        proj[2, 3] = -2 * far * near / (far - near)
        proj[3, 2] = -1
        self._proj = proj.T.reshape(-1).tolist()  # pybullet wants column-major
        # View: OpenGL camera axes are x right, y up, z backwards = OpenCV axes with y and z flipped.
        T_cam_gl = np.diag([1.0, -1.0, -1.0, 1.0])
        view = np.linalg.inv(self.T_base_camera @ T_cam_gl)
        self._view = view.T.reshape(-1).tolist()

    def render(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Colour (HxWx3 uint8), metric depth (HxW float32, no noise), segmentation (HxW int, body ids)."""
        pb = self.pb
        K = self.intrinsics
        _, _, rgba, zbuf, seg = pb.getCameraImage(
            K.width, K.height, viewMatrix=self._view, projectionMatrix=self._proj,
            renderer=pb.ER_TINY_RENDERER, flags=pb.ER_NO_SEGMENTATION_MASK * 0, physicsClientId=self.client)
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(K.height, K.width, 4)
        zbuf = np.asarray(zbuf, dtype=np.float32).reshape(K.height, K.width)
        near, far = self._near, self._far
        depth = (far * near / (far - (far - near) * zbuf)).astype(np.float32)
        depth[zbuf >= 1.0] = 0.0
        seg = np.asarray(seg).reshape(K.height, K.width)
        return np.ascontiguousarray(rgba[..., :3]), depth, seg

    # ----------------------------------------------------------------------------------------------- truth
    def body_position(self, body: int) -> np.ndarray:
        return np.asarray(self.pb.getBasePositionAndOrientation(body, physicsClientId=self.client)[0])

    def in_bin(self, body: int, b: BinConfig, column: bool = False) -> bool:
        """Inside the bin's walls; ``column``: anywhere above its floor too (an object falling into it)."""
        p = self.body_position(body)
        top = 2.0 if column else b.center[2] + b.wall_height + 0.05
        return bool(abs(p[0] - b.center[0]) <= b.size_x / 2 and abs(p[1] - b.center[1]) <= b.size_y / 2
                    and b.center[2] - 0.02 <= p[2] <= top)

    def remove_object(self, body: int) -> None:
        self.pb.removeBody(body, physicsClientId=self.client)
        self.objects = [o for o in self.objects if o.body != body]

    def close(self) -> None:
        try:
            self.pb.disconnect(physicsClientId=self.client)
        except Exception:  # noqa: BLE001 - already gone
            pass
        self._tmp.cleanup()
