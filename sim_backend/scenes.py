"""Seeded cluttered scenes for the synthetic data sets: drop 1-30 objects into the pick bin, let them settle,
render what the cell's camera sees, and keep every object's collision geometry posed in the base frame.

The world is the cell's own (:class:`sim_backend.world.SimWorld`: the same bins, camera pose, intrinsics and
renderer as a run), built without the UR10 (at its home pose it is out of the camera's view, and it only slows
physics). Each *drop* starts from ``resetSimulation``, so a drop depends on its seed only, never on what the
process made before: same seed, same drop, in any worker, on any machine with the same pybullet.

A drop gives one or more *captures* (``SceneConfig.captures_per_drop``): after a capture, a few objects the
camera sees are taken out (as a picking cell would), the rest settle again, and the next capture is made. The
geometry and labels of each capture are taken from the poses after its own settling, so they stay exact; the
later captures hold fewer objects. Each capture is one *scene* of the data set (one depth image).

Object geometry (:func:`collision_geometry`) is what pybullet collides with: ``getCollisionShapeData`` gives
the mesh file (scaled by ``globalScaling`` times the URDF's mesh scale) or the primitive and its local frame;
an OBJ collides as the union of the convex hulls of its parts ('o'/'g' groups: V-HACD pieces), so the exported
mesh is that union, computed watertight with manifold3d (so ``trimesh`` can orient its normals outward);
a body with several collision shapes (none of our models) gets their meshes side by side. Vertices are posed
with the body's base (inertial) frame from pybullet.

A drop: ``n`` uniform in ``[objects_min, objects_max]``; models drawn with replacement from the split's pool,
each with a scale uniform in its range, drawn again while ``objects.fits_gripper`` refuses it; uniformly random
orientations; positions on a jittered 3 x 2 grid over the bin in layers (the lowest ``drop_height`` above the
floor, ``layer_spacing`` apart, +-``drop_jitter`` in height); mass and friction as the cell's world draws them;
then physics until everything is still; objects that left the bin are removed.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
from scipy.spatial.transform import Rotation

from cell.config import CellConfig, default_intrinsics
from cell.errors import ConfigError, InputError
from cell.types import CameraIntrinsics
from sim_backend.objects import fits_gripper, unit_volume
from sim_backend.splits import ObjectSpec
from sim_backend.world import SimWorld, StepHooks, camera_pose_above

GEOM_SPHERE, GEOM_BOX, GEOM_CYLINDER, GEOM_MESH, GEOM_PLANE, GEOM_CAPSULE = 2, 3, 4, 5, 6, 7


@dataclass(frozen=True)
class SceneConfig:
    """How scenes are made. Defaults: the paper's 1-30 objects; physics at the cell's rate."""

    objects_min: int = 1
    objects_max: int = 30
    #: Height of the lowest drop layer above the bin floor (m), and the spacing of later layers (m).
    drop_height: float = 0.12
    layer_spacing: float = 0.10
    drop_jitter: float = 0.03
    #: Objects per layer: a jittered grid over the bin (columns along x, rows along y).
    layer_grid: tuple[int, int] = (3, 2)
    #: Settling: stop when every object is slower than this (m/s, rad/s), checked every 1/10 s, or at the cap.
    still_speed: float = 0.02
    settle_max_s: float = 3.0
    physics_hz: int = 240
    solver_iterations: int = 20
    #: Captures per drop; between two, ``remove_per_capture`` visible objects (drawn in [lo, hi]) are removed.
    captures_per_drop: int = 1
    remove_per_capture: tuple[int, int] = (1, 3)

    def __post_init__(self) -> None:
        if not 1 <= self.objects_min <= self.objects_max <= 60:
            raise ConfigError(f"objects must satisfy 1 <= min ({self.objects_min}) <= max ({self.objects_max}) <= 60")
        if self.captures_per_drop < 1:
            raise ConfigError("captures_per_drop must be >= 1")
        if not 1 <= self.remove_per_capture[0] <= self.remove_per_capture[1]:
            raise ConfigError("remove_per_capture must be (lo, hi) with 1 <= lo <= hi")

    @staticmethod
    def from_cell(cfg: CellConfig, **kw) -> "SceneConfig":
        base = dict(physics_hz=cfg.sim.physics_hz, solver_iterations=cfg.sim.solver_iterations)
        base.update(kw)
        return SceneConfig(**base)


@dataclass(frozen=True)
class PlacedObject:
    """An object of a capture: pybullet body id (the object's id in the labels), model name, scale and the
    pose of its base (inertial) frame in the base frame (position, quaternion xyzw)."""

    body: int
    name: str
    scale: float
    position: tuple[float, float, float]
    orientation: tuple[float, float, float, float]


@dataclass(frozen=True, eq=False)
class SceneCapture:
    """One scene: the clean render (colour, metric depth without noise, per-body segmentation, -1 = nothing)
    and everything needed to label it."""

    scene_id: int
    drop_id: int
    capture_index: int
    color: np.ndarray
    depth: np.ndarray
    segmentation: np.ndarray
    intrinsics: CameraIntrinsics
    T_base_camera: np.ndarray
    objects: tuple[PlacedObject, ...]
    #: (vertices (V,3) base frame, faces (F,3)) per body id, the collision geometry at this capture.
    meshes: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    timings: dict[str, float] = field(default_factory=dict)

    def geometries(self, bodies=None) -> list:
        """``perception.contact_labels.ObjectGeometry`` of the given bodies (all when None)."""
        from perception.contact_labels import ObjectGeometry

        bodies = sorted(self.meshes) if bodies is None else [int(b) for b in bodies]
        return [ObjectGeometry(b, self.meshes[b][0], self.meshes[b][1]) for b in bodies if b in self.meshes]


# --------------------------------------------------------------------------------------------------------------
# Collision geometry


def _parse_obj_parts(path: str) -> list[np.ndarray]:
    """Vertex sets of the parts of an OBJ (a new part at each 'o' or 'g' that follows faces); each part's
    vertices are those its faces use."""
    verts: list[tuple[float, float, float]] = []
    parts: list[set[int]] = []
    current: set[int] = set()
    with open(path, "r", errors="replace") as fh:
        for line in fh:
            if line.startswith("v "):
                x, y, z = line.split()[1:4]
                verts.append((float(x), float(y), float(z)))
            elif line.startswith("f "):
                for tok in line.split()[1:]:
                    i = int(tok.split("/")[0])
                    current.add(i - 1 if i > 0 else len(verts) + i)
            elif line.startswith(("o ", "g ")) and current:
                parts.append(current)
                current = set()
    if current:
        parts.append(current)
    V = np.asarray(verts, dtype=np.float64)
    if not parts and len(V):
        parts = [set(range(len(V)))]
    return [V[np.fromiter(sorted(p), dtype=np.int64)] for p in parts]


def _hull_union(parts: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Watertight union of the convex hulls of the parts (manifold3d): vertices (V,3) float64, faces (F,3)
    int64, outward winding. Parts with fewer than 4 finite points are skipped."""
    import manifold3d as m3

    hulls = [m3.Manifold.hull_points(np.ascontiguousarray(P, dtype=np.float64))
             for P in parts if len(P) >= 4 and np.all(np.isfinite(P))]
    hulls = [h for h in hulls if not h.is_empty()]
    if not hulls:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    union = hulls[0] if len(hulls) == 1 else m3.Manifold.batch_boolean(hulls, m3.OpType.Add)
    mesh = union.to_mesh64()
    V = np.asarray(mesh.vert_properties, dtype=np.float64)[:, :3]
    F = np.asarray(mesh.tri_verts, dtype=np.int64)
    return np.ascontiguousarray(V), np.ascontiguousarray(F)


@functools.lru_cache(maxsize=2048)
def unit_mesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Collision surface of an OBJ at scale 1 (the union of its parts' convex hulls), cached per process."""
    V, F = _hull_union(_parse_obj_parts(path))
    V.setflags(write=False)
    F.setflags(write=False)
    return V, F


@functools.lru_cache(maxsize=64)
def _primitive(kind: int, dims: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    if kind == GEOM_BOX:
        m = trimesh.creation.box(extents=dims[:3])
    elif kind == GEOM_SPHERE:
        m = trimesh.creation.icosphere(subdivisions=3, radius=dims[0])
    elif kind == GEOM_CYLINDER:
        m = trimesh.creation.cylinder(radius=dims[1], height=dims[0], sections=32)
    elif kind == GEOM_CAPSULE:
        m = trimesh.creation.capsule(height=dims[0], radius=dims[1], count=[16, 16])
    else:
        raise InputError(f"collision geometry type {kind} is not supported for data generation")
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def _quat_matrix(q) -> np.ndarray:
    return Rotation.from_quat(np.asarray(q, dtype=float)).as_matrix()


def collision_geometry(pb, client: int, body: int) -> tuple[np.ndarray, np.ndarray]:
    """The body's collision surface in the base (world) frame: vertices (V,3) float64, faces (F,3) int64."""
    pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=client)
    R_b, t_b = _quat_matrix(orn), np.asarray(pos, dtype=float)
    Vs, Fs, off = [], [], 0
    for shape in pb.getCollisionShapeData(body, -1, physicsClientId=client):
        kind, dims, fname, lpos, lorn = shape[2], tuple(float(d) for d in shape[3]), shape[4], shape[5], shape[6]
        if kind == GEOM_MESH:
            V0, F = unit_mesh(fname.decode() if isinstance(fname, bytes) else str(fname))
            V = V0 * np.asarray(dims[:3])
        elif kind == GEOM_PLANE:
            continue
        else:
            V, F = _primitive(kind, dims)
        V = V @ _quat_matrix(lorn).T + np.asarray(lpos, dtype=float)
        Vs.append(V @ R_b.T + t_b)
        Fs.append(F + off)
        off += len(V)
    if not Vs:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return np.vstack(Vs), np.vstack(Fs)


def sorted_extents(vertices: np.ndarray) -> np.ndarray:
    """Sorted oriented-bounding-box extents of a vertex set (trimesh), m."""
    import trimesh

    return np.sort(np.asarray(trimesh.PointCloud(vertices).bounding_box_oriented.primitive.extents, dtype=float))


# --------------------------------------------------------------------------------------------------------------
# The world


class DataWorld(SimWorld):
    """The cell's sim world without the arm, rebuilt from scratch for each drop (:meth:`reset`). Rendering,
    camera pose and intrinsics, bins and the in-bin test are SimWorld's own."""

    def __init__(self, cfg: CellConfig, scene_cfg: SceneConfig | None = None):  # noqa: D107 - no super().__init__
        import pybullet as pb
        import pybullet_data

        self.pb = pb
        self.cfg = cfg
        self.scene_cfg = scene_cfg or SceneConfig.from_cell(cfg)
        self.rng = np.random.default_rng(0)
        self.gui = False
        self.client = pb.connect(pb.DIRECT)
        if self.client < 0:
            raise ConfigError("pybullet could not start a DIRECT client")
        self.data_path = Path(pybullet_data.getDataPath())
        self.dt = 1.0 / self.scene_cfg.physics_hz
        self.sim_time = 0.0
        self.step_hooks = StepHooks()
        self.objects = []
        self.object_names: dict[int, tuple[str, float]] = {}
        self.intrinsics = default_intrinsics(cfg.camera)
        self.T_base_camera = camera_pose_above(cfg.bin, cfg.camera.height_above_bin)
        self._setup_camera_matrices()
        self.robot = -1
        self.reset()

    def reset(self) -> None:
        pb, c = self.pb, self.client
        pb.resetSimulation(physicsClientId=c)
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setTimeStep(self.dt, physicsClientId=c)
        pb.setPhysicsEngineParameter(numSolverIterations=self.scene_cfg.solver_iterations,
                                     deterministicOverlappingPairs=1, physicsClientId=c)
        self.ground = pb.loadURDF(str(self.data_path / "plane.urdf"), [0, 0, -0.30], physicsClientId=c)
        self.bin_bodies = self._make_bin(self.cfg.bin, (0.55, 0.55, 0.6, 1))
        self.place_bin_bodies = self._make_bin(self.cfg.place_bin, (0.4, 0.6, 0.4, 1))
        self.objects = []
        self.object_names = {}
        self.sim_time = 0.0

    def close(self) -> None:
        try:
            self.pb.disconnect(physicsClientId=self.client)
        except Exception:  # noqa: BLE001 - already gone
            pass


# --------------------------------------------------------------------------------------------------------------
# Drops


def _draw_objects(pool: tuple[ObjectSpec, ...], n: int, rng: np.random.Generator, max_width: float,
                  data_path: Path) -> list[tuple[ObjectSpec, float]]:
    """``n`` (model, scale) draws from ``pool`` (with replacement) that fit the gripper: a draw whose scale
    makes it not fit is drawn again (at most 50 times per object)."""
    out = []
    for _ in range(n):
        for _try in range(50):
            spec = pool[int(rng.integers(0, len(pool)))]
            scale = float(rng.uniform(spec.scale[0], spec.scale[1]))
            idx = spec.random_index
            if idx is None or fits_gripper(data_path, idx, scale, max_width):
                out.append((spec, scale))
                break
    return out


def _layer_positions(cfg: CellConfig, scfg: SceneConfig, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n,3) drop positions: layers of a jittered grid over the bin, the lowest ``drop_height`` above the
    floor, each next one ``layer_spacing`` higher; the order within a layer is shuffled."""
    b = cfg.bin
    nx, ny = scfg.layer_grid
    margin = 0.06
    cx = np.linspace(-1, 1, 2 * nx + 1)[1::2] * (b.size_x / 2 - margin)
    cy = np.linspace(-1, 1, 2 * ny + 1)[1::2] * (b.size_y / 2 - margin)
    jx = (b.size_x / 2 - margin) / nx * 0.5
    jy = (b.size_y / 2 - margin) / ny * 0.5
    cells = np.array([(x, y) for x in cx for y in cy])
    out = []
    layer = 0
    while len(out) < n:
        order = rng.permutation(len(cells))
        for k in order[:n - len(out)]:
            x = b.center[0] + cells[k, 0] + rng.uniform(-jx, jx)
            y = b.center[1] + cells[k, 1] + rng.uniform(-jy, jy)
            z = b.center[2] + scfg.drop_height + layer * scfg.layer_spacing \
                + rng.uniform(-scfg.drop_jitter, scfg.drop_jitter)
            out.append((x, y, z))
        layer += 1
    return np.asarray(out)


class SceneGenerator:
    """Makes the captures of seeded drops in one pybullet client (one per worker process)."""

    def __init__(self, cfg: CellConfig, scene_cfg: SceneConfig | None = None):
        self.cfg = cfg
        self.scene_cfg = scene_cfg or SceneConfig.from_cell(cfg)
        self.world = DataWorld(cfg, self.scene_cfg)

    def close(self) -> None:
        self.world.close()

    # -- physics --------------------------------------------------------------------------------------------
    def _settle(self, bodies: list[int]) -> float:
        """Step until every body is still (or the cap); returns the sim seconds stepped."""
        pb, c = self.world.pb, self.world.client
        scfg = self.scene_cfg
        check = max(1, int(round(0.1 / self.world.dt)))
        steps = int(scfg.settle_max_s / self.world.dt)
        for i in range(steps):
            pb.stepSimulation(physicsClientId=c)
            if (i + 1) % check == 0 and bodies:
                fast = False
                for b in bodies:
                    lin, ang = pb.getBaseVelocity(b, physicsClientId=c)
                    if max(abs(v) for v in lin) > scfg.still_speed or max(abs(v) for v in ang) > 10 * scfg.still_speed:
                        fast = True
                        break
                if not fast:
                    return (i + 1) * self.world.dt
        return steps * self.world.dt

    def _prune(self) -> None:
        """Remove what left the bin (bounced over a wall, or fell through)."""
        w = self.world
        for b in list(w.object_names):
            if not w.in_bin(b, self.cfg.bin):
                w.pb.removeBody(b, physicsClientId=w.client)
                del w.object_names[b]

    def _mass(self, spec: ObjectSpec, scale: float, body: int, rng: np.random.Generator) -> float:
        """As the cell's world does: density drawn from ``sim.object_density`` times the convex-hull volume
        (household models: half their box), or ``sim.object_mass``."""
        sim = self.cfg.sim
        if sim.object_density is None:
            return float(sim.object_mass)
        idx = spec.random_index
        vol = unit_volume(self.world.data_path, idx) if idx is not None else None
        if vol is not None:
            vol = vol * scale ** 3
        else:
            lo, hi = self.world.pb.getAABB(body, physicsClientId=self.world.client)
            vol = 0.5 * float(np.prod(np.asarray(hi) - np.asarray(lo)))
        return float(rng.uniform(*sim.object_density)) * vol

    def drop(self, pool: tuple[ObjectSpec, ...], n: int, rng: np.random.Generator) -> dict[str, float]:
        """Reset the world, drop ``n`` objects from ``pool`` and settle; returns timings."""
        if not pool:
            raise ConfigError("the object pool is empty: no object to drop")
        w = self.world
        pb, c = w.pb, w.client
        t0 = time.perf_counter()
        w.reset()
        draws = _draw_objects(pool, n, rng, self.cfg.gripper.max_width, w.data_path)
        pos = _layer_positions(self.cfg, self.scene_cfg, len(draws), rng)
        quats = Rotation.random(len(draws), random_state=rng).as_quat() if draws else np.zeros((0, 4))
        for (spec, scale), p, q in zip(draws, pos, quats):
            try:
                body = pb.loadURDF(str(w.data_path / spec.urdf), p.tolist(), q.tolist(), globalScaling=scale,
                                   physicsClientId=c)
            except pb.error:
                continue
            pb.changeDynamics(body, -1, mass=self._mass(spec, scale, body, rng),
                              lateralFriction=float(rng.uniform(*self.cfg.sim.object_friction)), physicsClientId=c)
            w.object_names[body] = (spec.name, scale)
        t1 = time.perf_counter()
        sim_s = self._settle(list(w.object_names))
        self._prune()
        return {"load_s": t1 - t0, "settle_s": time.perf_counter() - t1, "settle_sim_s": sim_s}

    def remove_visible(self, segmentation: np.ndarray, k: int, rng: np.random.Generator) -> dict[str, float]:
        """Take ``k`` of the objects the camera sees out of the bin (drawn at random, the most visible ones
        likelier) and settle the rest."""
        w = self.world
        t0 = time.perf_counter()
        ids, counts = np.unique(segmentation[segmentation >= 0], return_counts=True)
        mask = np.isin(ids, list(w.object_names))
        ids, counts = ids[mask], counts[mask]
        if len(ids):
            k = min(k, len(ids))
            chosen = rng.choice(ids, size=k, replace=False, p=counts / counts.sum())
            for b in chosen:
                w.pb.removeBody(int(b), physicsClientId=w.client)
                del w.object_names[int(b)]
        sim_s = self._settle(list(w.object_names))
        self._prune()
        return {"settle_s": time.perf_counter() - t0, "settle_sim_s": sim_s}

    # -- capture --------------------------------------------------------------------------------------------
    def capture(self, scene_id: int, drop_id: int, capture_index: int, with_meshes: bool = True) -> SceneCapture:
        w = self.world
        pb, c = w.pb, w.client
        t0 = time.perf_counter()
        color, depth, seg = w.render()
        t1 = time.perf_counter()
        objs, meshes = [], {}
        for b in sorted(w.object_names):
            name, scale = w.object_names[b]
            pos, orn = pb.getBasePositionAndOrientation(b, physicsClientId=c)
            objs.append(PlacedObject(int(b), name, float(scale), tuple(float(v) for v in pos),
                                     tuple(float(v) for v in orn)))
            if with_meshes:
                meshes[int(b)] = collision_geometry(pb, c, b)
        t2 = time.perf_counter()
        seg = np.asarray(seg, dtype=np.int32)
        seg = np.where(seg >= 0, seg & ((1 << 24) - 1), -1).astype(np.int32)
        return SceneCapture(scene_id, drop_id, capture_index, color, depth, seg, w.intrinsics,
                            np.array(w.T_base_camera), tuple(objs), meshes,
                            {"render_s": t1 - t0, "geometry_s": t2 - t1})

    def captures(self, pool: tuple[ObjectSpec, ...], drop_id: int, first_scene_id: int, n_captures: int,
                 rng: np.random.Generator, with_meshes: bool = True) -> Iterator[SceneCapture]:
        """The captures of one drop: ``n_captures`` scenes (fewer when the bin runs out of objects), scene
        ids counting from ``first_scene_id``. Timings of the drop's physics go with the first capture."""
        scfg = self.scene_cfg
        n = int(rng.integers(scfg.objects_min, scfg.objects_max + 1))
        phys = self.drop(pool, n, rng)
        prev_seg: np.ndarray | None = None   # the last capture's segmentation: what the removal sees
        for k in range(n_captures):
            if k > 0:
                if len(self.world.object_names) <= scfg.objects_min:
                    return
                r = int(rng.integers(scfg.remove_per_capture[0], scfg.remove_per_capture[1] + 1))
                r = min(r, len(self.world.object_names) - scfg.objects_min)
                assert prev_seg is not None
                phys = self.remove_visible(prev_seg, r, rng)
            cap = self.capture(first_scene_id + k, drop_id, k, with_meshes)
            cap.timings.update({"physics_s": phys.get("load_s", 0.0) + phys["settle_s"],
                                "settle_sim_s": phys["settle_sim_s"]})
            prev_seg = cap.segmentation
            yield cap


def drop_rng(seed: int, drop_id: int, stream: int = 0) -> np.random.Generator:
    """The Generator of drop ``drop_id`` of a data set with ``seed`` (stream 0: the scene, 1: noise)."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(drop_id), int(stream))))


def object_counts(captures: list[SceneCapture]) -> list[int]:
    return [len(c.objects) for c in captures]
