"""perception.cloud: back-projection, bin box and crop, normals, outliers, voxels, tile clouds."""

from __future__ import annotations

import numpy as np
import pytest

from cell.config import BinConfig, CameraConfig, PerceptionConfig, default_intrinsics
from cell.errors import InputError
from cell.types import BinGeometry, CameraIntrinsics, PGATile, RGBDFrame
from perception.cloud import (
    TileCloud,
    _pixel_rays,
    bin_only_depth,
    bin_pixel_box,
    crop_to_bin,
    depth_to_points,
    estimate_normals,
    remove_outliers,
    tile_cloud,
    voxel_downsample,
)
from perception.synthetic import Box, render_depth, top_down_pose

K = CameraIntrinsics(width=640, height=480, fx=500.0, fy=500.0, cx=320.0, cy=240.0)

# Camera 1.2 m above (0.5, 0.1, 0), looking down: camera x = base +x, camera y = base -y, camera z = base -z.
T_DOWN = np.array([[1.0, 0.0, 0.0, 0.5],
                   [0.0, -1.0, 0.0, 0.1],
                   [0.0, 0.0, -1.0, 1.2],
                   [0.0, 0.0, 0.0, 1.0]])
# The same camera turned 90 deg about base z: camera x = base +y, camera y = base +x.
T_TURNED = np.array([[0.0, 1.0, 0.0, 0.5],
                     [1.0, 0.0, 0.0, 0.1],
                     [0.0, 0.0, -1.0, 1.2],
                     [0.0, 0.0, 0.0, 1.0]])


def _point_of(points, pixel, row, col):
    i = np.flatnonzero(pixel == row * K.width + col)
    assert i.size == 1
    return points[i[0]].astype(np.float64)


def test_depth_to_points_flat_plane_exact_coordinates():
    depth = np.full((480, 640), 0.8, np.float32)  # a plane 0.8 m in front of the camera: base z = 0.4
    pts, pix = depth_to_points(depth, K, T_DOWN)
    assert pts.dtype == np.float32 and pts.shape == (480 * 640, 3)
    assert pix.dtype == np.int64 and np.array_equal(pix, np.arange(480 * 640))
    np.testing.assert_allclose(pts[:, 2], 0.4, atol=1e-6)
    # principal point -> straight below the camera; 50 px right = 50/500*0.8 = 0.08 m along camera x
    np.testing.assert_allclose(_point_of(pts, pix, 240, 320), [0.5, 0.1, 0.4], atol=1e-6)
    np.testing.assert_allclose(_point_of(pts, pix, 240, 370), [0.58, 0.1, 0.4], atol=1e-6)
    np.testing.assert_allclose(_point_of(pts, pix, 290, 320), [0.5, 0.02, 0.4], atol=1e-6)  # down = base -y
    np.testing.assert_allclose(_point_of(pts, pix, 0, 0), [0.5 - 0.512, 0.1 + 0.384, 0.4], atol=1e-6)

    pts, pix = depth_to_points(depth, K, T_TURNED)
    np.testing.assert_allclose(_point_of(pts, pix, 240, 370), [0.5, 0.18, 0.4], atol=1e-6)
    np.testing.assert_allclose(_point_of(pts, pix, 290, 320), [0.58, 0.1, 0.4], atol=1e-6)


def test_depth_to_points_drops_invalid_and_masked_pixels():
    depth = np.full((480, 640), 0.8, np.float32)
    depth[0, 0] = 0.0
    depth[1, 1] = np.nan
    depth[2, 2] = np.inf
    depth[3, 3] = -0.5
    mask = np.zeros((480, 640), bool)
    mask[:, :320] = True
    mask[4, 4] = False
    pts, pix = depth_to_points(depth, K, T_DOWN, mask)
    expected = mask.copy()
    for i in range(5):
        expected[i, i] = False
    assert np.array_equal(pix, np.flatnonzero(expected))
    assert pts.shape == (expected.sum(), 3) and np.all(np.isfinite(pts))
    cols = pix % 640
    np.testing.assert_allclose(pts[:, 0], 0.5 + (cols - 320) / 500 * 0.8, atol=1e-6)


def test_depth_to_points_rejects_wrong_shapes():
    with pytest.raises(InputError):
        depth_to_points(np.ones((10, 10), np.float32), K, T_DOWN)
    with pytest.raises(InputError):
        depth_to_points(np.ones((480, 640), np.float32), K, T_DOWN, np.ones((10, 10), bool))


def test_rays_are_cached_per_intrinsics():
    assert _pixel_rays(K)[0] is _pixel_rays(CameraIntrinsics(640, 480, 500.0, 500.0, 320.0, 240.0))[0]


BIN = BinGeometry(center=(0.5, 0.1, 0.0), size_x=0.6, size_y=0.4, wall_height=0.15, x_limit=0.3, y_limit=0.2)
T_ABOVE_BIN = top_down_pose(0.5, 0.1, 1.0)


def test_bin_pixel_box_covers_the_top_rectangle():
    # The top rim (0.85 m from the camera) projects wider than the floor (1.0 m): it sets the box.
    r0, r1, c0, c1 = bin_pixel_box(K, T_ABOVE_BIN, BIN)
    assert (c0, c1) == (int(np.floor(320 - 500 * 0.3 / 0.85)), int(np.ceil(320 + 500 * 0.3 / 0.85)) + 1)
    assert (r0, r1) == (int(np.floor(240 - 500 * 0.2 / 0.85)), int(np.ceil(240 + 500 * 0.2 / 0.85)) + 1)
    r0m, r1m, c0m, c1m = bin_pixel_box(K, T_ABOVE_BIN, BIN, margin=0.05)
    assert (c0m, c1m) == (int(np.floor(320 - 500 * 0.25 / 0.85)), int(np.ceil(320 + 500 * 0.25 / 0.85)) + 1)
    assert r0 < r0m and r1m < r1


def test_bin_pixel_box_is_clipped_and_checks_the_pose():
    assert bin_pixel_box(K, top_down_pose(0.5, 0.1, 0.3), BIN) == (0, 480, 0, 640)
    looking_up = np.diag([1.0, 1.0, 1.0, 1.0])
    with pytest.raises(InputError):
        bin_pixel_box(K, looking_up, BIN)


def _random_pose(rng) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    T[:3, 3] = rng.uniform(-1.0, 1.0, 3)
    return T


@pytest.mark.parametrize("seed", range(5))
def test_projection_is_bit_identical_to_the_pinhole_formulas_it_serves(seed):
    """CameraIntrinsics.project and project_base give exactly (==, not close) the pixels of the formulas the
    bin box, the tile grid, the recorder's chosen-grasp annotation and the post-mortem pictures are built on."""
    rng = np.random.default_rng(seed)
    intr = CameraIntrinsics(640, 480, float(rng.uniform(300, 900)), float(rng.uniform(300, 900)),
                            float(rng.uniform(200, 400)), float(rng.uniform(150, 300)))
    cam = np.column_stack([rng.uniform(-1, 1, (200, 2)), rng.uniform(0.05, 3.0, 200)])
    u, v = intr.project(cam)
    assert u.dtype == v.dtype == np.float64
    # element by element in Python floats, and through the 3x3 matrix K
    assert u.tolist() == [intr.fx * x / z + intr.cx for x, _y, z in cam.tolist()]
    assert v.tolist() == [intr.fy * y / z + intr.cy for _x, y, z in cam.tolist()]
    Km = intr.K
    assert np.array_equal(np.stack([u, v], axis=1),
                          np.stack([Km[0, 0] * cam[:, 0] / cam[:, 2] + Km[0, 2],
                                    Km[1, 1] * cam[:, 1] / cam[:, 2] + Km[1, 2]], axis=1))
    # project_base: R^T (p - t), then the same pinhole
    T = _random_pose(rng)
    base = rng.uniform(-2, 2, (200, 3))
    ub, vb, zb = intr.project_base(base, T)
    c = (base - T[:3, 3]) @ T[:3, :3]
    assert np.array_equal(zb, c[:, 2])
    assert np.array_equal(ub, intr.fx * c[:, 0] / c[:, 2] + intr.cx)
    assert np.array_equal(vb, intr.fy * c[:, 1] / c[:, 2] + intr.cy)
    # float32 input is projected in float64, as the points' float64 copy would be
    u32, _ = intr.project(cam.astype(np.float32))
    c32 = cam.astype(np.float32).astype(np.float64)
    assert np.array_equal(u32, intr.fx * c32[:, 0] / c32[:, 2] + intr.cx)


def test_projection_of_a_point_on_the_camera_plane_is_inf_without_a_warning():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        u, v = K.project(np.array([[0.1, 0.2, 0.0], [0.0, 0.0, 1.0]]))
    assert np.isinf(u[0]) and np.isinf(v[0]) and (u[1], v[1]) == (K.cx, K.cy)


def test_bin_only_depth_replaces_the_outside_and_a_box_computes_only_its_pixels():
    # A wall-like box straddles the bin's +x edge (x 0.78-0.82 m, bin inner edge at 0.8 m), one box lies inside.
    wall = Box((0.78, -0.05, 0.0), (0.82, 0.25, 0.15))
    inner = Box((0.45, 0.05, 0.0), (0.55, 0.15, 0.05))
    depth = render_depth(K, T_ABOVE_BIN, 0.0, boxes=(wall, inner))
    depth[200:205, 300:305] = 0.0   # a hole inside the bin stays a hole
    full = bin_only_depth(depth, K, T_ABOVE_BIN, BIN)
    pts, pix = depth_to_points(depth, K, T_ABOVE_BIN)
    outside = ~BIN.contains_xy(pts[:, :2], 0.005)
    assert outside.any() and (~outside).any()
    # Inside the bin nothing changes; outside, the wall's top is replaced by the (farther) floor plane.
    np.testing.assert_array_equal(full.reshape(-1)[pix[~outside]], depth.reshape(-1)[pix[~outside]])
    assert np.all(full.reshape(-1)[pix[outside]] >= depth.reshape(-1)[pix[outside]] - 1e-6)
    assert np.any(full.reshape(-1)[pix[outside]] > depth.reshape(-1)[pix[outside]] + 0.1)
    assert np.all(full[200:205, 300:305] == 0.0)
    box = (150, 330, 280, 600)   # crosses the bin's edge and holds the hole
    part = bin_only_depth(depth, K, T_ABOVE_BIN, BIN, box=box)
    r0, r1, c0, c1 = box
    np.testing.assert_array_equal(part[r0:r1, c0:c1], full[r0:r1, c0:c1])
    inside = np.zeros(depth.shape, dtype=bool)
    inside[r0:r1, c0:c1] = True
    assert np.all(part[~inside] == 0.0)


def test_crop_to_bin():
    pts = np.array([
        [0.5, 0.1, 0.05],     # inside
        [0.79, 0.29, 0.01],   # inside, near a corner
        [0.81, 0.1, 0.05],    # beyond +x wall
        [0.5, -0.11, 0.05],   # beyond -y wall
        [0.5, 0.1, 0.002],    # floor (below min_height)
        [0.5, 0.1, 0.46],     # above top + 0.3
        [0.5, 0.1, 0.44],     # below top + 0.3
    ])
    assert crop_to_bin(pts, BIN).tolist() == [True, True, False, False, False, False, True]
    assert crop_to_bin(pts, BIN, margin=0.02).tolist() == [True, False, False, False, False, False, True]
    assert crop_to_bin(pts, BIN, min_height=0.0).tolist()[4]


def _grid(n=30, step=0.003, z=0.1):
    g = (np.arange(n) - n / 2) * step
    x, y = np.meshgrid(g, g)
    return np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)])


def test_normals_of_a_plane_face_the_camera():
    plane = _grid()
    n_up = estimate_normals(plane, 0.012, np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(n_up, np.tile([0.0, 0.0, 1.0], (len(plane), 1)), atol=1e-4)
    n_down = estimate_normals(plane, 0.012, np.array([0.0, 0.0, -1.0]))
    np.testing.assert_allclose(n_down, np.tile([0.0, 0.0, -1.0], (len(plane), 1)), atol=1e-4)


def test_normals_of_a_sphere_cap_point_outward():
    rng = np.random.default_rng(0)
    v = rng.normal(size=(3000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    v = v[v[:, 2] > 0.3]
    centre = np.array([0.5, 0.1, 0.05])
    pts = centre + 0.05 * v
    n = estimate_normals(pts, 0.012, centre + [0.0, 0.0, 1.0])
    assert n.dtype == np.float32 and n.shape == pts.shape
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    assert np.min(np.sum(n * v, axis=1)) > 0.97


def test_remove_outliers_drops_flying_points():
    plane = _grid()
    flying = np.array([[0.0, 0.0, 0.16], [0.02, 0.01, 0.14], [-0.03, 0.02, 0.2]])
    keep = remove_outliers(np.vstack([plane, flying]), nb_neighbors=12, std_ratio=2.0)
    assert keep.dtype == bool and keep.shape == (len(plane) + 3,)
    assert not keep[-3:].any()
    assert keep[:-3].mean() > 0.97


def test_voxel_downsample_keeps_first_point_per_voxel():
    pts = np.array([
        [0.0005, 0.0005, 0.0005],   # voxel (0,0,0)  first
        [0.0009, 0.0001, 0.0002],   # voxel (0,0,0)  duplicate
        [-0.0001, 0.0005, 0.0005],  # voxel (-1,0,0): the grid is anchored at the origin
        [0.0015, 0.0005, 0.0005],   # voxel (1,0,0)
        [0.0011, 0.0009, 0.0001],   # voxel (1,0,0)  duplicate
    ])
    assert voxel_downsample(pts, 0.001).tolist() == [0, 2, 3]
    rng = np.random.default_rng(1)
    cloud = rng.uniform(-0.05, 0.05, size=(5000, 3))
    idx = voxel_downsample(cloud, 0.01)
    keys = np.floor(cloud / 0.01).astype(int)
    assert len(idx) == len(np.unique(keys, axis=0))
    assert np.all(np.diff(idx) > 0)
    assert np.array_equal(idx, voxel_downsample(cloud, 0.01))  # deterministic
    # each kept point is the first of its voxel
    _, first = np.unique(keys, axis=0, return_index=True)
    assert np.array_equal(np.sort(first), idx)


def _frame(depth, intr, T):
    return RGBDFrame(np.zeros((intr.height, intr.width, 3), np.uint8), depth, intr, T, 0.0)


def test_tile_cloud_of_a_box():
    intr = default_intrinsics(CameraConfig())
    T = top_down_pose(0.7, 0.0, 1.0)
    bin_ = BinConfig().geometry()
    cfg = PerceptionConfig()
    depth = render_depth(intr, T, 0.0, boxes=(Box((0.67, -0.03, 0.0), (0.73, 0.03, 0.04)),))
    depth[230, 300] = 0.7  # a flying pixel 0.3 m above the floor, inside the tile
    tile = PGATile(index=7, row0=200, col0=280, row1=280, col1=360, score=0.9, n_couples=10)
    tc = tile_cloud(_frame(depth, intr, T), tile, bin_, cfg)
    assert isinstance(tc, TileCloud) and len(tc) >= 30
    rows, cols = tc.pixel // intr.width, tc.pixel % intr.width
    assert rows.min() >= 200 and rows.max() < 280 and cols.min() >= 280 and cols.max() < 360
    np.testing.assert_allclose(tc.points[:, 2], 0.04, atol=1e-4)  # box top only: floor cropped, spike gone
    assert np.all(np.abs(tc.points[:, :2] - [0.7, 0.0]) <= 0.0301)
    np.testing.assert_allclose(np.linalg.norm(tc.normals, axis=1), 1.0, atol=1e-5)
    assert np.all(tc.normals[:, 2] > 0.99)
    # voxel downsampled: at most one point per 3 mm voxel, and fewer points than box-top pixels
    keys = np.floor(tc.points / cfg.voxel_size).astype(int)
    assert len(np.unique(keys, axis=0)) == len(tc)
    assert len(tc) < np.count_nonzero(depth[200:280, 280:360] < 0.99)


def test_tile_cloud_of_empty_floor_raises():
    intr = default_intrinsics(CameraConfig())
    T = top_down_pose(0.7, 0.0, 1.0)
    depth = render_depth(intr, T, 0.0)
    tile = PGATile(index=3, row0=200, col0=280, row1=280, col1=360, score=0.0)
    with pytest.raises(InputError, match="tile 3"):
        tile_cloud(_frame(depth, intr, T), tile, BinConfig().geometry(), PerceptionConfig())


def test_the_planners_bin_cloud_is_the_whole_images_crop():
    # planning.stages.bin_cloud_stage back-projects only the pixels that can see the crop's prism: the points
    # must be exactly those of the whole image's crop, in the same order, tall objects at the bin's edge too.
    from planning.stages import bin_cloud_stage

    intr = default_intrinsics(CameraConfig())
    T = top_down_pose(0.7, 0.0, 1.0)
    bin_ = BinConfig().geometry()   # inner edge at x = 1.0 m
    tall = Box((0.93, -0.05, 0.0), (0.99, 0.05, bin_.top_z + 0.25))   # 10 cm above the walls' top, at the edge
    other = Box((0.55, -0.1, 0.0), (0.65, 0.0, 0.06))
    depth = render_depth(intr, T, 0.0, boxes=(tall, other), noise_std=0.001, rng=np.random.default_rng(1))
    done, pts, _ = bin_cloud_stage(_frame(depth, intr, T), bin_)
    assert done is None
    all_pts, _ = depth_to_points(depth, intr, T)
    want = all_pts[crop_to_bin(all_pts, bin_)]
    assert np.any(want[:, 2] > bin_.top_z + 0.2)   # the tall box's top is in the crop
    np.testing.assert_array_equal(pts, want)
    assert not pts.flags.writeable
