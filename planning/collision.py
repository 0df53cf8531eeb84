"""Swept-volume check of the gripper along its approach, against the bin cloud and the bin's walls.

In the grasp frame (origin at the grasp centre between the pads, x = baseline b, z = approach a pointing into
the object) the open gripper is a few boxes: two fingers whose inner faces stand
``approach_clearance`` outside the contacts, and the palm ``finger_length`` behind the pad centres; behind the
flange (``d`` behind the pad centres) the arm's wrist is a cylinder about the approach axis. The gripper
reaches the grasp by moving along +z from the pre-grasp, so everything it sweeps is each shape extended back
along -z. A grasp is free when no obstacle point lies in any swept box: the scene (every object, the
target included, so an object wider below its contacts or taller than the fingers is caught too), the inner
faces of the bin's walls and its floor.
"""

from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np

from cell.config import GripperConfig
from cell.types import BinGeometry, Grasp

#: Finger tip below the pad centre (m): the sim gripper's geometry, and a typical pad.
FINGER_TIP = 0.006
#: How far back along the approach the sweep is checked (m): beyond it the arm is above the bin.
SWEEP_BACK = 0.30
#: Radius of the arm's wrist behind the flange (m): the wrist 3 housing of a UR arm is at most 90 mm across
#: (the sim twin's is 80 mm). Wider than a slim gripper body, it meets a wall the palm clears.
WRIST_RADIUS = 0.045
#: Sampling step of the wall and floor obstacle points (m); the floor finer, finger tips come close to it.
WALL_STEP = 0.008
FLOOR_STEP = 0.004
#: The bin is exact, not measured: boxes grow by this much (m) against its walls and floor.
BIN_MARGIN = 0.003


@functools.lru_cache(maxsize=8)
def bin_obstacle_points(bin: BinGeometry) -> np.ndarray:
    """Points on the inner faces of the bin's four walls and on its floor (base frame), read-only."""
    cx, cy, cz = bin.center
    hx, hy = bin.size_x / 2, bin.size_y / 2
    zs = np.arange(cz, bin.top_z + 1e-9, WALL_STEP)
    xs = np.arange(cx - hx, cx + hx + 1e-9, WALL_STEP)
    ys = np.arange(cy - hy, cy + hy + 1e-9, WALL_STEP)
    parts = []
    for x in (cx - hx, cx + hx):
        Y, Z = np.meshgrid(ys, zs)
        parts.append(np.column_stack([np.full(Y.size, x), Y.ravel(), Z.ravel()]))
    for y in (cy - hy, cy + hy):
        X, Z = np.meshgrid(xs, zs)
        parts.append(np.column_stack([X.ravel(), np.full(X.size, y), Z.ravel()]))
    fx = np.arange(cx - hx, cx + hx + 1e-9, FLOOR_STEP)
    fy = np.arange(cy - hy, cy + hy + 1e-9, FLOOR_STEP)
    X, Y = np.meshgrid(fx, fy)
    parts.append(np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, cz)]))
    pts = np.concatenate(parts)
    pts.setflags(write=False)
    return pts


def gripper_boxes(gripper: GripperConfig, width: float, opening: float | None = None) -> np.ndarray:
    """(4, 2, 3) boxes [lo, hi] in the grasp frame: left finger, right finger, palm, and the wrist's bounding box
    (the wrist itself is the cylinder inscribed in it about z, :data:`WRIST_SHAPE`); swept back along -z. The
    fingers' inner faces stand ``opening / 2`` from the centre (default: ``approach_clearance`` outside the
    contacts)."""
    t = gripper.finger_thickness
    fy = gripper.finger_width / 2
    inner = width / 2 + gripper.approach_clearance if opening is None else opening / 2
    back = -(gripper.d + SWEEP_BACK)
    fingers = [
        [[inner, -fy, back], [inner + t, fy, FINGER_TIP]],
        [[-inner - t, -fy, back], [-inner, fy, FINGER_TIP]],
    ]
    px, py = gripper.palm_width / 2, gripper.palm_thickness / 2
    palm = [[-max(px, inner + t), -py, back], [max(px, inner + t), py, -gripper.finger_length]]
    r = WRIST_RADIUS
    wrist = [[-r, -r, back], [r, r, -gripper.d]]
    return np.array(fingers + [palm, wrist], dtype=float)


#: Index of the box of :func:`gripper_boxes` that stands for a cylinder about the approach axis (the wrist).
WRIST_SHAPE = 3


def lowest_finger_point(grasps, gripper: GripperConfig) -> np.ndarray:
    """The base-frame height (m) of the lowest corner of the finger boxes (:func:`gripper_boxes`, their tips
    :data:`FINGER_TIP` below the pad centres) of each grasp at its grasp pose, one per grasp."""
    out = np.empty(len(grasps))
    for k, g in enumerate(grasps):
        boxes = gripper_boxes(gripper, g.width, g.opening)[:2]  # the two fingers
        corners = np.array([[x, y, box[1, 2]] for box in boxes for x in box[:, 0] for y in box[:, 1]])
        out[k] = float(g.center[2] + (corners @ np.asarray(g.rotation).T)[:, 2].min())
    return out


def _voxel_thin(points: np.ndarray, voxel: float) -> np.ndarray:
    """One point per ``voxel`` cube (the first), for a lighter obstacle set."""
    if len(points) == 0:
        return points
    keys = np.floor(points / voxel).astype(np.int64)
    keys -= keys.min(axis=0)
    span = keys.max(axis=0) + 1
    flat = (keys[:, 0] * span[1] + keys[:, 1]) * span[2] + keys[:, 2]  # one integer per voxel
    _, first = np.unique(flat, return_index=True)
    return points[np.sort(first)]


def obstacle_cloud(scene_points: np.ndarray, bin: BinGeometry, voxel: float = 0.005) -> np.ndarray:
    """The scene points the sweep tests (float32): those below the bin's top plane + 5 cm (above it the gripper
    is out of the bin; objects taller than the walls are caught below it anyway), one per ``voxel`` (m)."""
    scene = np.asarray(scene_points, dtype=np.float64).reshape(-1, 3)
    return _voxel_thin(scene[scene[:, 2] <= bin.top_z + 0.05], voxel).astype(np.float32)


def sweep_collisions(grasps: tuple[Grasp, ...] | list[Grasp], scene_points: np.ndarray, bin: BinGeometry,
                     gripper: GripperConfig, tolerance: float = 0.002, voxel: float = 0.005,
                     obstacles: np.ndarray | None = None) -> np.ndarray:
    """(K,) bool: True where the gripper, swept along grasp k's approach to it, meets an obstacle point.

    ``tolerance`` shrinks the boxes along the approach (m), so sensor noise on the surface below the finger tips
    does not count; across it they shrink by ``gripper.sweep_side_tolerance`` (default none: a point 1 mm inside a
    pad's edge is an object the pad will come down on);
    the scene is thinned to one point per ``voxel`` (m) first (:func:`obstacle_cloud`; pass its result as
    ``obstacles`` to check several batches against one scene). Vectorised over grasps in chunks (float32).
    """
    K = len(grasps)
    hit = np.zeros(K, dtype=bool)
    if K == 0:
        return hit
    scene = obstacle_cloud(scene_points, bin, voxel) if obstacles is None else obstacles
    walls = bin_obstacle_points(bin)
    centres = np.array([g.center for g in grasps], dtype=np.float32)
    rots = np.array([g.rotation for g in grasps], dtype=np.float32)  # (K, 3, 3), columns b, a x b, a
    boxes = np.array([gripper_boxes(gripper, g.width, g.opening) for g in grasps],
                     dtype=np.float32)  # (K, 4, 2, 3)
    side = gripper.sweep_side_tolerance
    for obs, grow in ((scene, np.array([-side, -side, -tolerance], dtype=np.float32)),
                      (walls.astype(np.float32), np.full(3, BIN_MARGIN, dtype=np.float32))):
        grown = boxes.copy()
        grown[:, :, 0] -= grow
        grown[:, :, 1] += grow
        hit |= _any_inside(obs, centres, rots, grown)
    return hit


def _any_inside(obstacles: np.ndarray, centres: np.ndarray, rots: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(K,) True where an obstacle point lies inside one of grasp k's boxes (grasp frame ``R^T (p - c)``).
    Each grasp tests only the obstacles inside its boxes' world-frame bounding box (found by a binary search
    on the obstacles sorted by x)."""
    K = len(centres)
    hit = np.zeros(K, dtype=bool)
    if len(obstacles) == 0:
        return hit
    # The 8 corners of each box, in the world: c + R corner.
    sel = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    corners = np.stack([boxes[:, :, sel[:, d], d] for d in range(3)], axis=-1)  # (K, 3, 8, 3)
    world = np.einsum("kij,kbnj->kbni", rots, corners) + centres[:, None, None, :]
    lo_w = world.reshape(K, -1, 3).min(axis=1)
    hi_w = world.reshape(K, -1, 3).max(axis=1)
    order = np.argsort(obstacles[:, 0], kind="stable")
    xs = obstacles[order, 0]
    starts = np.searchsorted(xs, lo_w[:, 0], side="left")
    ends = np.searchsorted(xs, hi_w[:, 0], side="right")
    for k in range(K):
        if ends[k] <= starts[k]:
            continue
        cand = obstacles[order[starts[k]:ends[k]]]
        near = ((cand[:, 1] >= lo_w[k, 1]) & (cand[:, 1] <= hi_w[k, 1])
                & (cand[:, 2] >= lo_w[k, 2]) & (cand[:, 2] <= hi_w[k, 2]))
        if not near.any():
            continue
        local = (cand[near] - centres[k]) @ rots[k]  # R^T (p - c), row-wise
        for b in range(boxes.shape[1]):
            lo, hi = boxes[k, b, 0], boxes[k, b, 1]
            inside = np.all((local >= lo) & (local <= hi), axis=1)
            if b == WRIST_SHAPE:  # the cylinder inscribed in the box, about its z axis
                r = 0.5 * (hi[0] - lo[0])
                inside &= ((local[:, 0] - 0.5 * (hi[0] + lo[0])) ** 2 + (local[:, 1] - 0.5 * (hi[1] + lo[1])) ** 2
                           <= r * r)
            if inside.any():
                hit[k] = True
                break
    return hit


class SweptClearance:
    """The swept-gripper check against one scene, with each grasp's answer kept: the planner's early stop,
    its final selection and the tree's clearance check ask about the same grasps of the same frame.

    ``scene_points`` is treated as immutable (the planners' bin clouds are read-only arrays)."""

    def __init__(self, scene_points: np.ndarray, bin: BinGeometry, gripper: GripperConfig):
        self.scene_points, self.bin, self.gripper = scene_points, bin, gripper
        self._obstacles: np.ndarray | None = None
        self._blocked: dict[bytes, bool] = {}

    def matches(self, scene_points: np.ndarray, bin: BinGeometry, gripper: GripperConfig) -> bool:
        return scene_points is self.scene_points and bin == self.bin and gripper == self.gripper

    @staticmethod
    def _key(g: Grasp) -> bytes:
        return (np.asarray(g.center, dtype=float).tobytes() + np.asarray(g.rotation, dtype=float).tobytes()
                + np.float64(g.width).tobytes() + np.float64(-1.0 if g.opening is None else g.opening).tobytes())

    def first_clear(self, ranked: tuple[Grasp, ...] | list[Grasp], n: int, chunk: int = 8) -> tuple[Grasp, ...]:
        """The first ``n`` grasps of ``ranked`` (in order) whose swept gripper is free, checking ``chunk`` at a
        time so that a long candidate list costs only as much as the grasps that will actually be tried."""
        out: list[Grasp] = []
        s0 = 0
        while s0 < len(ranked) and len(out) < n:
            part = list(ranked[s0:s0 + chunk])
            s0 += chunk
            keys = [self._key(g) for g in part]
            todo = [i for i, k in enumerate(keys) if k not in self._blocked]
            if todo:
                if self._obstacles is None:
                    self._obstacles = obstacle_cloud(self.scene_points, self.bin)
                hit = sweep_collisions([part[i] for i in todo], self.scene_points, self.bin, self.gripper,
                                       obstacles=self._obstacles)
                for i, h in zip(todo, hit):
                    self._blocked[keys[i]] = bool(h)
            out.extend(g for g, k in zip(part, keys) if not self._blocked[k])
        return tuple(out[:n])

    def widen(self, grasps: tuple[Grasp, ...] | list[Grasp]) -> tuple[Grasp, ...]:
        """Each grasp with the widest approach opening the sweep finds free: the pads
        ``approach_clearance_max`` outside the contacts, else halfway between it and ``approach_clearance``, else
        as it was. An opening only as wide as the rim couple lands a pad on an object whose side bulges beyond
        its top edge (the rims are the top's edges seen from above); a pad that comes down on it pushes the
        fingers apart and the object aside."""
        return self.widen_levels(grasps)[0]

    def widen_levels(self, grasps: tuple[Grasp, ...] | list[Grasp]) -> tuple[tuple[Grasp, ...], tuple[int, ...]]:
        """:meth:`widen`, and for each grasp the room the sweep found: 0 at ``approach_clearance_max``, 1
        halfway, 2 neither (a grasp that already had its opening: 0)."""
        g0, g1 = self.gripper.approach_clearance, self.gripper.approach_clearance_max
        out = list(grasps)
        todo = [i for i, g in enumerate(out) if g.opening is None]
        level = [0] * len(out)
        if g1 <= g0 or not out:
            return tuple(out), tuple(level)
        for n, c in enumerate((g1, (g0 + g1) / 2)):
            if not todo:
                break
            trial = [replace(out[i], opening=self.gripper.pregrasp_opening(out[i].width, c)) for i in todo]
            if self._obstacles is None:
                self._obstacles = obstacle_cloud(self.scene_points, self.bin)
            hit = sweep_collisions(trial, self.scene_points, self.bin, self.gripper, obstacles=self._obstacles)
            for i, t, h in zip(todo, trial, hit):
                if not h:
                    out[i] = t
                    level[i] = n
            todo = [i for i, h in zip(todo, hit) if h]
        for i in todo:
            level[i] = 2
        return tuple(out), tuple(level)

    def room_first(self, grasps: tuple[Grasp, ...] | list[Grasp]) -> tuple[Grasp, ...]:
        """The clear ``grasps`` widened (:meth:`widen`) and reordered by the room the sweep found beside their
        pads, most first, keeping their order within each level: a grasp whose pads cannot open wider than
        ``approach_clearance`` has a neighbour (or the target's own bulge) close beside a pad."""
        out, level = self.widen_levels(grasps)
        order = sorted(range(len(out)), key=lambda i: (level[i], i))
        return tuple(out[i] for i in order)


#: The last scene's checks (one entry: a new bin cloud replaces it).
_LAST: list[SweptClearance] = []


def _checker(scene_points: np.ndarray, bin: BinGeometry, gripper: GripperConfig) -> SweptClearance:
    """The last scene's :class:`SweptClearance` when asked again about the same read-only ``scene_points`` array
    (the planners' bin clouds are), reusing the answers it has; a writable array could have changed since, and is
    checked afresh."""
    if isinstance(scene_points, np.ndarray) and not scene_points.flags.writeable:
        last = _LAST[0] if _LAST else None
        if last is None or not last.matches(scene_points, bin, gripper):
            last = SweptClearance(scene_points, bin, gripper)
            _LAST[:] = [last]
        return last
    return SweptClearance(scene_points, bin, gripper)


def first_clear(ranked: tuple[Grasp, ...] | list[Grasp], scene_points: np.ndarray, bin: BinGeometry,
                gripper: GripperConfig, n: int, chunk: int = 8) -> tuple[Grasp, ...]:
    """The first ``n`` grasps of ``ranked`` (in order) whose swept gripper is free (:class:`SweptClearance`)."""
    return _checker(scene_points, bin, gripper).first_clear(ranked, n, chunk)


def room_first(grasps: tuple[Grasp, ...] | list[Grasp], scene_points: np.ndarray, bin: BinGeometry,
               gripper: GripperConfig) -> tuple[Grasp, ...]:
    """Clear grasps widened and those with the most room beside their pads first (:meth:`SweptClearance.room_first`)."""
    return _checker(scene_points, bin, gripper).room_first(grasps)


def widen_openings(grasps: tuple[Grasp, ...] | list[Grasp], scene_points: np.ndarray, bin: BinGeometry,
                   gripper: GripperConfig) -> tuple[Grasp, ...]:
    """Clear grasps with the widest approach opening the sweep finds free (:meth:`SweptClearance.widen`)."""
    return _checker(scene_points, bin, gripper).widen(grasps)
