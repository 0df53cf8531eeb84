"""The user's own parts (--objects-dir): loading, the gripper-fit rule, per-file options, and the sim dropping them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from cell.config import CellConfig
from cell.errors import ConfigError
from sim_backend.user_objects import load_objects_dir

REPO = Path(__file__).resolve().parents[1]


def _parts(folder: Path) -> Path:
    folder.mkdir()
    # CAD-like: millimetres. A 40 x 50 x 60 mm block fits a 110 mm gripper; a 5 mm plate is too flat.
    trimesh.creation.box((40, 50, 60)).export(folder / "block.stl")
    trimesh.creation.box((80, 60, 5)).export(folder / "plate.stl")
    (folder / "broken.obj").write_text("this is not a mesh\n")
    (folder / "objects.toml").write_text('scale = 0.001\ndensity = 800.0\n[files."block.stl"]\nfriction = 0.7\n')
    return folder


def test_parts_that_fit_are_kept_and_the_others_refused_with_the_reason(tmp_path):
    s = load_objects_dir(str(_parts(tmp_path / "parts")), 0.11)
    assert [o.name for o in s.objects] == ["block"]
    block = s.objects[0]
    np.testing.assert_allclose(block.extents_m, (40, 50, 60), rtol=1e-6)  # unit scale; scale 0.001 applies later
    assert block.scale == (0.001, 0.001) and block.density == 800.0 and block.friction == 0.7
    assert block.volume_m3 == pytest.approx(40 * 50 * 60)
    reasons = "\n".join(s.refused)
    assert "plate.stl: does not fit the gripper" in reasons and "5 x 60 x 80 mm" in reasons
    assert "broken.obj: does not load" in reasons


def test_a_folder_without_a_usable_part_is_an_error_that_names_the_fix(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_objects_dir(str(tmp_path / "nowhere"), 0.11)
    f = tmp_path / "mm"
    f.mkdir()
    trimesh.creation.box((40, 50, 60)).export(f / "block.stl")  # millimetres read as metres
    with pytest.raises(ConfigError, match="scale = 0.001"):
        load_objects_dir(str(f), 0.11)
    (f / "objects.toml").write_text("scale = [2, 1]\n")
    with pytest.raises(ConfigError, match="0 < low <= high"):
        load_objects_dir(str(f), 0.11)


@pytest.mark.sim
def test_the_sim_drops_the_users_parts_with_their_density_and_friction(tmp_path):
    from sim_backend.backend import make_sim_backend

    folder = _parts(tmp_path / "parts")
    cfg = CellConfig().with_overrides(sim={"objects": 3, "seed": 1, "objects_dir": str(folder)})
    be = make_sim_backend(cfg)
    try:
        w = be.world
        assert len(w.objects) >= 2 and {o.name for o in w.objects} == {"block"}
        for o in w.objects:
            mass, friction = w.pb.getDynamicsInfo(o.body, -1, physicsClientId=w.client)[:2]
            assert mass == pytest.approx(800.0 * 0.04 * 0.05 * 0.06, rel=1e-3)
            assert friction == pytest.approx(0.7)
            lo, hi = (np.asarray(v) for v in w.pb.getAABB(o.body, physicsClientId=w.client))
            assert np.sort(hi - lo)[0] >= 0.039  # metres, as the scale said
    finally:
        w.close()


@pytest.mark.sim
@pytest.mark.slow
def test_cell_run_and_bench_take_objects_dir(tmp_path):
    folder = _parts(tmp_path / "parts")
    r = subprocess.run([sys.executable, "-m", "cell.run", "--backend", "sim", "--objects", "2", "--seed", "1",
                        "--max-cycles", "1", "--quiet", "--objects-dir", str(folder), "--log-dir", str(tmp_path)],
                       cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "x.stl").write_text("nope")
    r = subprocess.run([sys.executable, "-m", "sim_backend.bench", "--objects-dir", str(bad), "--rounds", "1",
                        "--out", str(tmp_path / "res")], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert r.returncode == 2 and "x.stl: does not load" in r.stderr
    assert not (tmp_path / "res").exists()  # refused before any result folder was made


@pytest.mark.parametrize("kind", ["example", "validation"])
def test_the_example_parts_all_load_and_fit_the_gripper(tmp_path, kind):
    from sim_backend.example_parts import SETS, write_parts

    files = write_parts(tmp_path / "parts", kind)
    s = load_objects_dir(str(tmp_path / "parts"), CellConfig().gripper.max_width)
    assert s.refused == ()
    assert sorted(o.name for o in s.objects) == sorted(f.stem for f in files)
    assert len(files) == {"example": 11, "validation": 13}[kind]
    if kind == "validation":   # settings are chosen on other parts than the ones they are measured on
        assert not {f.stem for f in files} & set(SETS["example"]())
    for o in s.objects:   # millimetre CAD, scaled to metres by their objects.toml
        assert o.scale == (0.0009, 0.0011) and o.density == 2700.0
        assert 20 <= min(o.extents_m) * 0.0009 * 1000 and max(o.extents_m) * 0.0011 * 1000 <= 160


@pytest.mark.sim
@pytest.mark.parametrize("rolling, at_rest", [(0.001, True), (0.0, False)])
def test_lying_shafts_come_to_rest_before_the_cell_starts(tmp_path, rolling, at_rest):
    """Rolling resistance (``sim.object_rolling_friction``) and the settle: lying capsules stop, and the scene the
    cell's first capture sees stays where it is. Without rolling resistance a capsule pushed once in the drop
    rolls on (the control)."""
    from sim_backend.backend import make_sim_backend
    from sim_backend.world import STILL_SPEED

    folder = tmp_path / "shafts"
    folder.mkdir()
    trimesh.creation.capsule(height=46.0, radius=12.0).export(folder / "capsule.stl")
    (folder / "objects.toml").write_text("scale = 0.001\ndensity = 2700.0\n")
    cfg = CellConfig().with_overrides(sim={"objects": 4, "seed": 0, "objects_dir": str(folder),
                                           "object_rolling_friction": rolling})
    be = make_sim_backend(cfg)
    try:
        w, pb = be.world, be.world.pb
        bodies = [o.body for o in w.objects]
        assert len(bodies) == 4
        start = np.array([pb.getBasePositionAndOrientation(b, physicsClientId=w.client)[0] for b in bodies])
        fastest = w.fastest(bodies)
        w.step(int(2.0 / w.dt))
        moved = np.linalg.norm(np.array([pb.getBasePositionAndOrientation(b, physicsClientId=w.client)[0]
                                         for b in bodies]) - start, axis=1)
        if at_rest:
            assert fastest < STILL_SPEED and moved.max() < 0.002
        else:
            assert moved.max() > 0.01
    finally:
        be.world.close()


@pytest.mark.sim
def test_a_concave_part_collides_as_its_shape_not_its_convex_hull(tmp_path, monkeypatch):
    """A U-channel: a ball dropped over its slot comes to rest on the slot's floor. As the convex hull that pybullet
    makes of a moving mesh, the slot would be filled in and the ball would stay on top of the walls."""
    import pybullet as pb

    monkeypatch.setenv("BINPICK_CACHE_DIR", str(tmp_path / "cache"))
    folder = tmp_path / "parts"
    folder.mkdir()
    base = trimesh.creation.box((60, 40, 10))
    base.apply_translation((0, 0, 5))
    walls = []
    for x in (-25, 25):
        w = trimesh.creation.box((10, 40, 30))
        w.apply_translation((x, 0, 25))
        walls.append(w)
    trimesh.util.concatenate([base, *walls]).export(folder / "channel.stl")
    trimesh.creation.box((40, 50, 60)).export(folder / "block.stl")
    (folder / "objects.toml").write_text("scale = 0.001\n")
    s = load_objects_dir(str(folder), 0.11)
    parts = {o.name: o for o in s.objects}
    channel, block = parts["channel"], parts["block"]
    # The solid's volume (48 000 mm^3; the pieces' where the concatenated boxes are not watertight), not the hull's
    # 96 000: the mass is the part's.
    assert channel.volume_m3 == pytest.approx(60 * 40 * 10 + 2 * 10 * 40 * 30, rel=0.1)
    pieces = str(tmp_path / "cache" / "collision")
    assert pieces in Path(channel.urdf).read_text()
    assert pieces not in Path(block.urdf).read_text()          # a convex mesh collides as itself
    assert list((tmp_path / "cache" / "collision").glob("*.obj"))

    c = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setTimeStep(1 / 480, physicsClientId=c)
        # The link's frame is the part's centre of mass: put the file's origin at the world's.
        body = pb.loadURDF(channel.urdf, [0, 0, 0], useFixedBase=True, globalScaling=0.001, physicsClientId=c)
        origin = -np.asarray(pb.getVisualShapeData(body, physicsClientId=c)[0][5])
        assert origin == pytest.approx([0, 0, 0.015], abs=0.002)     # the channel's centre of mass in its file
        pb.resetBasePositionAndOrientation(body, origin.tolist(), [0, 0, 0, 1], physicsClientId=c)
        ball = pb.createMultiBody(0.01, pb.createCollisionShape(pb.GEOM_SPHERE, radius=0.008, physicsClientId=c),
                                  basePosition=[0, 0, 0.06], physicsClientId=c)
        for _ in range(480):
            pb.stepSimulation(physicsClientId=c)
        z = pb.getBasePositionAndOrientation(ball, physicsClientId=c)[0][2]
    finally:
        pb.disconnect(c)
    assert z == pytest.approx(0.010 + 0.008, abs=0.004)   # on the slot's floor (the hull's top is at 0.048)


@pytest.mark.sim
def test_a_part_whose_cad_origin_is_off_the_part_rests_on_its_own_centre_of_mass(tmp_path):
    """A CAD file's origin is wherever its author put it. A 60 x 40 x 20 mm block modelled 80 mm away from its
    origin, set flat on the floor, stays flat: its centre of mass is the solid's centre. At the file's origin, as
    pybullet puts it unless told, it would lie outside the block's footprint and the block would tip over. A
    pyramid modelled from a base corner is found by every ray from above onto its base (the oracle's rays; with
    the centre of mass given as an offset inertial frame, pybullet's ray test missed two thirds of it)."""
    import pybullet as pb

    folder = tmp_path / "parts"
    folder.mkdir()
    block = trimesh.creation.box((60, 40, 20))
    block.apply_translation((80, 0, 10))
    block.export(folder / "offset_block.stl")
    trimesh.Trimesh([[0, 0, 0], [45, 0, 0], [0, 45, 0], [45, 45, 0], [22.5, 22.5, 35]]).convex_hull.export(
        folder / "pyramid.stl")
    (folder / "objects.toml").write_text("scale = 0.001\ndensity = 2700.0\n")
    parts = {o.name: o for o in load_objects_dir(str(folder), 0.11).objects}

    c = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setTimeStep(1 / 480, physicsClientId=c)
        pb.createMultiBody(0, pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=c), physicsClientId=c)
        # The link's frame is the centre of mass: the pyramid's is a quarter of its height above the base's centre.
        at = np.array([0.3, 0.0, 0.035 / 4])
        pyr = pb.loadURDF(parts["pyramid"].urdf, at.tolist(), useFixedBase=True, globalScaling=0.001,
                          physicsClientId=c)
        xy = [(x, y) for x in np.linspace(-0.02, 0.02, 9) for y in np.linspace(-0.02, 0.02, 9)]
        hits = pb.rayTestBatch([[at[0] + x, y, 0.5] for x, y in xy], [[at[0] + x, y, -0.1] for x, y in xy],
                               physicsClientId=c)
        assert all(h[0] == pyr for h in hits)
        expected = [0.035 * (1 - max(abs(x), abs(y)) / 0.0225) for x, y in xy]
        assert np.median(np.abs([h[3][2] for h in hits] - np.array(expected))) < 0.002
        b = pb.loadURDF(parts["offset_block"].urdf, [0, 0, 0.0105], globalScaling=0.001, physicsClientId=c)
        pb.changeDynamics(b, -1, mass=2700.0 * 0.06 * 0.04 * 0.02, physicsClientId=c)
        for _ in range(480):
            pb.stepSimulation(physicsClientId=c)
        pos, orn = pb.getBasePositionAndOrientation(b, physicsClientId=c)
        tilt = np.degrees(np.arccos(np.clip(abs(pb.getMatrixFromQuaternion(orn)[8]), -1, 1)))
        assert tilt < 1.0
        assert pos[0] == pytest.approx(0.0, abs=0.002) and pos[2] == pytest.approx(0.01, abs=0.002)
    finally:
        pb.disconnect(c)


@pytest.mark.sim
def test_a_mesh_wound_inside_out_is_rendered_as_the_solid_it_collides_as(tmp_path, capsys):
    """pybullet draws a triangle only from its front: a block exported inside out would show the camera its floor
    from within, 60 mm below the top that the fingers meet. The loader renders a copy wound outward and says so."""
    import pybullet as pb

    folder = tmp_path / "parts"
    folder.mkdir()
    block = trimesh.creation.box((40, 50, 60))
    block.invert()
    assert block.volume < 0
    block.export(folder / "inside_out.stl")
    (folder / "objects.toml").write_text("scale = 0.001\n")
    part = load_objects_dir(str(folder), 0.11).objects[0]
    assert "inside_out.stl: some of its triangles face inward" in capsys.readouterr().err

    c = pb.connect(pb.DIRECT)
    try:
        pb.loadURDF(part.urdf, [0, 0, 0.03], useFixedBase=True, globalScaling=0.001, physicsClientId=c)
        near, far = 0.1, 1.0
        view = pb.computeViewMatrix([0, 0, 0.5], [0, 0, 0], [0, 1, 0], physicsClientId=c)
        proj = pb.computeProjectionMatrixFOV(10, 1.0, near, far, physicsClientId=c)
        zbuf = np.asarray(pb.getCameraImage(32, 32, view, proj, renderer=pb.ER_TINY_RENDERER,
                                            physicsClientId=c)[3]).reshape(32, 32)
        depth = far * near / (far - (far - near) * zbuf[16, 16])
        ray = pb.rayTest([0, 0, 0.5], [0, 0, 0], physicsClientId=c)[0]
        assert ray[3][2] == pytest.approx(0.06, abs=2e-3)           # the collision shape's top (its margin)
        assert 0.5 - depth == pytest.approx(0.06, abs=2e-3)         # the camera sees the same top
    finally:
        pb.disconnect(c)


@pytest.mark.sim
@pytest.mark.parametrize("kind", ["example", "validation"])
def test_every_example_part_is_rendered_where_it_collides(tmp_path, kind):
    """What the cell's camera sees of each part is its collision shape: along the camera's ray through each pixel
    of the part, the rendered depth and pybullet's ray hit on the collision shape agree to 5 mm at the median: the
    shape's 1 mm collision margin, read along a ray that meets a steep face at a slant (3.6 mm on the validation
    frustum's flank, which leans 16 deg from vertical). A part wound inside out showed the camera its far faces,
    15-25 mm away. (Where the render sits against the pinhole model: tests/test_sim_camera.py.)"""
    from perception.cloud import depth_to_grid
    from sim_backend.example_parts import write_parts
    from sim_backend.world import SimWorld

    write_parts(tmp_path / "parts", kind)
    parts = load_objects_dir(str(tmp_path / "parts"), CellConfig().gripper.max_width).objects
    cfg = CellConfig()
    w = SimWorld(cfg, np.random.default_rng(0))
    try:
        pb, K = w.pb, w.intrinsics
        cam = np.asarray(w.T_base_camera)[:3, 3]
        centre = np.asarray(cfg.bin.center) + [0, 0, 0.05]
        for part in parts:
            body = pb.loadURDF(part.urdf, centre.tolist(), globalScaling=0.001, physicsClientId=w.client)
            _, depth, seg = w.render()
            P = depth_to_grid(depth.astype(float), K, np.asarray(w.T_base_camera), (0, K.height, 0, K.width))
            seen = P[(np.asarray(seg) == body) & np.isfinite(P[..., 2])]
            assert len(seen) > 100, part.name
            hits = pb.rayTestBatch([cam.tolist()] * len(seen), (cam + 1.2 * (seen - cam)).tolist(),
                                   physicsClientId=w.client)
            gap = [np.linalg.norm(np.asarray(h[3]) - x) for h, x in zip(hits, seen) if h[0] == body]
            assert len(gap) > 0.9 * len(seen), part.name
            assert np.median(gap) < 0.005, f"{part.name}: rendered {np.median(gap) * 1000:.1f} mm off its collision"
            pb.removeBody(body, physicsClientId=w.client)
    finally:
        w.close()
