"""sim_backend.scenes: seeded drops, renders of the cell's camera, and collision geometry that matches them."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from cell.config import CellConfig
from perception.cloud import depth_to_points
from sim_backend.scenes import SceneConfig, SceneGenerator, drop_rng
from sim_backend.splits import object_split

pytestmark = pytest.mark.sim

CFG = CellConfig()
SPLIT = object_split()


@pytest.fixture(scope="module")
def gen():
    g = SceneGenerator(CFG, SceneConfig.from_cell(CFG, objects_min=3, objects_max=6, captures_per_drop=3))
    yield g
    g.close()


def _capture(gen, drop, pool=SPLIT.train, n=1):
    return list(gen.captures(pool, drop, drop * 3, n, drop_rng(11, drop)))


def test_a_drop_is_a_function_of_its_seed_only(gen):
    a = _capture(gen, 4)[0]
    _capture(gen, 9)  # something else in between
    b = _capture(gen, 4)[0]
    np.testing.assert_array_equal(a.depth, b.depth)
    np.testing.assert_array_equal(a.segmentation, b.segmentation)
    assert [o.position for o in a.objects] == [o.position for o in b.objects]
    other = _capture(gen, 5)[0]
    assert not np.array_equal(a.depth, other.depth)


def test_objects_settle_in_the_bin_and_the_segmentation_names_them(gen):
    cap = _capture(gen, 2)[0]
    assert 1 <= len(cap.objects) <= 6
    bin_ = CFG.bin
    for o in cap.objects:
        assert abs(o.position[0] - bin_.center[0]) <= bin_.size_x / 2
        assert abs(o.position[1] - bin_.center[1]) <= bin_.size_y / 2
        assert bin_.center[2] - 0.02 <= o.position[2] <= bin_.center[2] + bin_.wall_height
        assert o.name in SPLIT.names("train")
    seen = set(np.unique(cap.segmentation[cap.segmentation >= 0]).tolist())
    bodies = {o.body for o in cap.objects}
    static = {gen.world.ground, *gen.world.bin_bodies, *gen.world.place_bin_bodies}
    assert bodies & seen and seen - bodies <= static
    assert cap.depth.dtype == np.float32 and cap.depth.shape == (CFG.camera.height, CFG.camera.width)


HOUSEHOLD = tuple(o for o in SPLIT.test if o.source == "household")
#: The household models whose collision frame is off their inertial frame (the duck) or is a V-HACD hull set.
OFFSET_MODELS = tuple(o for o in HOUSEHOLD if o.name in ("hh:duck", "hh:teddy"))


@pytest.mark.parametrize("pool,drop", [(SPLIT.train, 3), (OFFSET_MODELS, 1)], ids=["random_urdfs", "household"])
def test_exported_collision_geometry_lies_on_what_the_camera_renders(gen, pool, drop):
    cap = _capture(gen, drop, pool=pool)[0]
    pts, pix = depth_to_points(cap.depth, cap.intrinsics, cap.T_base_camera)
    seg = cap.segmentation.reshape(-1)[pix]
    checked = 0
    for g in cap.geometries():
        mine = pts[seg == g.object_id]
        if len(mine) < 50:
            continue
        mesh = trimesh.Trimesh(g.vertices, g.faces, process=False)
        assert mesh.is_watertight and mesh.volume > 0
        surf, _ = trimesh.sample.sample_surface(mesh, 40000, seed=0)
        d, _ = cKDTree(surf).query(mine)
        # household visuals are finer than their V-HACD collision hulls: a looser bound there
        tol = 0.0015 if pool is SPLIT.train else 0.002
        assert np.median(d) < tol and np.percentile(d, 95) < 3 * tol, (g.object_id, np.median(d))
        checked += 1
    assert checked >= 2


def test_later_captures_of_a_drop_have_fewer_objects_and_current_poses(gen):
    caps = _capture(gen, 6, n=3)
    assert len(caps) >= 2
    counts = [len(c.objects) for c in caps]
    assert all(b < a for a, b in zip(counts, counts[1:]))
    assert [c.scene_id for c in caps] == [18 + k for k in range(len(caps))]
    last = caps[-1]
    assert set(last.meshes) == {o.body for o in last.objects}
    # the geometry is posed where pybullet has the body now
    w = gen.world
    for o in last.objects:
        pos, _ = w.pb.getBasePositionAndOrientation(o.body, physicsClientId=w.client)
        np.testing.assert_allclose(pos, o.position, atol=1e-9)


def test_household_models_drop_and_export(gen):
    cap = _capture(gen, 1, pool=HOUSEHOLD)[0]
    assert cap.objects and all(o.name.startswith("hh:") for o in cap.objects)
    for g in cap.geometries():
        assert trimesh.Trimesh(g.vertices, g.faces, process=False).is_watertight
