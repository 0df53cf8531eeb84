"""A ChArUco calibration board carried by the sim gripper, for ``python -m cell.calibrate --backend sim``.

The board is a thin box (``BoardSpec`` squares plus a white margin, 4 mm thick) whose top face carries the board
image as a texture. It is a visual-only body (no collision shape, so it changes nothing in the physics) that
follows the flange rigidly: after every physics step its pose is set to ``T_base_flange @ T_flange_board``, so
what the sim camera renders is exactly where the robot's forward kinematics say the board is.

The board's face looks along the tool's +z axis, ``offset`` beyond the TCP (past the fingertips), centred on the
tool axis; board x = tool x, board y = -tool y, board z = -tool z (OpenCV's board z points into the board). So the
calibration poses point the tool up at the camera. Only the calibration command attaches it.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from cell.handeye import BoardSpec

#: Board plate thickness, m.
THICKNESS = 0.004


@dataclass(frozen=True, eq=False)
class SimBoard:
    """The attached board: its body and the true mount ``T_tcp_board`` (what calibration should find)."""

    body: int
    spec: BoardSpec
    T_flange_board: np.ndarray
    T_tcp_board: np.ndarray
    _tmp: tempfile.TemporaryDirectory = field(repr=False)
    _hook: Callable[[], None] = field(repr=False)

    def detach(self, world) -> None:
        if self._hook in world.step_hooks.hooks:
            world.step_hooks.hooks.remove(self._hook)
        world.pb.removeBody(self.body, physicsClientId=world.client)
        self._tmp.cleanup()


def tcp_board_mount(spec: BoardSpec, offset: float) -> np.ndarray:
    """``T_tcp_board`` of a board centred on the tool axis with its face ``offset`` beyond the TCP, facing +z_tool."""
    w, h = spec.size
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    # The board's centre (w/2, h/2, 0) lands on the tool axis at +offset.
    T[:3, 3] = np.array([0.0, 0.0, offset]) - T[:3, :3] @ np.array([w / 2, h / 2, 0.0])
    return T


def _box_mesh(spec: BoardSpec, margin: float, img_w: int, img_h: int):
    """Vertices (board frame), triangle indices, uvs and normals of the thin box; the face at z = 0 (looking
    along -z_board) shows the whole texture, the other faces a white margin texel."""
    w, h = spec.size
    x0, y0, x1, y1 = -margin, -margin, w + margin, h + margin
    z0, z1 = 0.0, THICKNESS  # the plate extends into the board (+z_board, towards the flange)
    white = (0.5 / img_w, 1.0 - 0.5 / img_h)  # a texel of the white margin
    verts, uvs, norms, idx = [], [], [], []

    def quad(ps, n, uv=None):
        base = len(verts)
        verts.extend(ps)
        norms.extend([n] * 4)
        uvs.extend(uv if uv is not None else [white] * 4)
        idx.extend([base, base + 1, base + 2, base, base + 2, base + 3])

    # Front face (z = 0), normal -z_board. Texture u runs with board x, image rows with board y; pybullet's v
    # counts from the image's bottom row (OpenGL).
    def uv_of(x, y):
        return ((x - x0) / (x1 - x0), 1.0 - (y - y0) / (y1 - y0))

    front = [(x0, y0, z0), (x0, y1, z0), (x1, y1, z0), (x1, y0, z0)]
    quad(front, (0.0, 0.0, -1.0), [uv_of(p[0], p[1]) for p in front])
    quad([(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)], (0.0, 0.0, 1.0))
    quad([(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)], (0.0, -1.0, 0.0))
    quad([(x0, y1, z0), (x0, y1, z1), (x1, y1, z1), (x1, y1, z0)], (0.0, 1.0, 0.0))
    quad([(x0, y0, z0), (x0, y0, z1), (x0, y1, z1), (x0, y1, z0)], (-1.0, 0.0, 0.0))
    quad([(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)], (1.0, 0.0, 0.0))
    return verts, idx, uvs, norms


def attach_board(world, spec: BoardSpec, tcp_offset: float, offset: float = 0.02,
                 px_per_square: int = 120) -> SimBoard:
    """Put a ChArUco board on the sim gripper: face ``offset`` m beyond the TCP, which is ``tcp_offset`` m
    (the gripper's ``d``) from the flange. Returns the board with its true ``T_tcp_board``."""
    import cv2

    pb, c = world.pb, world.client
    margin_px = px_per_square // 2
    img = spec.image(px_per_square, margin_px)
    tmp = tempfile.TemporaryDirectory(prefix="binpick-charuco-")
    png = Path(tmp.name) / "charuco.png"
    cv2.imwrite(str(png), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    tex = pb.loadTexture(str(png), physicsClientId=c)
    margin = margin_px * spec.square_length / px_per_square
    verts, idx, uvs, norms = _box_mesh(spec, margin, img.shape[1], img.shape[0])
    vis = pb.createVisualShape(pb.GEOM_MESH, vertices=verts, indices=idx, uvs=uvs, normals=norms,
                               rgbaColor=[1, 1, 1, 1], physicsClientId=c)
    body = pb.createMultiBody(baseMass=0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=vis,
                              physicsClientId=c)
    pb.changeVisualShape(body, -1, textureUniqueId=tex, rgbaColor=[1, 1, 1, 1], physicsClientId=c)
    T_flange_tcp = np.eye(4)
    T_flange_tcp[2, 3] = tcp_offset
    T_tcp_board = tcp_board_mount(spec, offset)
    T_flange_board = T_flange_tcp @ T_tcp_board
    off_pos, off_orn = T_flange_board[:3, 3].tolist(), _quat_xyzw(T_flange_board[:3, :3])

    def follow() -> None:
        st = pb.getLinkState(world.robot, world.tool_link, computeForwardKinematics=True, physicsClientId=c)
        pos, orn = pb.multiplyTransforms(st[4], st[5], off_pos, off_orn)
        pb.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=c)

    world.step_hooks.hooks.append(follow)
    follow()
    return SimBoard(body, spec, T_flange_board, T_tcp_board, tmp, follow)


def _quat_xyzw(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat().tolist()  # scipy's order is (x, y, z, w), as pybullet's


def set_camera_pose(world, T_base_camera: np.ndarray) -> None:
    """Move the sim camera (tests: a camera that is not exactly where the nominal set-up puts it)."""
    world.T_base_camera = np.asarray(T_base_camera, dtype=float).copy()
    world._setup_camera_matrices()
