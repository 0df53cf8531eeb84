"""The planner interface, the geometric planner's composition (on fake perception stages, and once on the real
ones with a synthetic scene), the staged adapter and the registry."""

import sys
import textwrap
import types
from types import SimpleNamespace

import numpy as np
import pytest

import perception
from cell.config import CellConfig
from cell.errors import ConfigError, InputError
from cell.types import CameraIntrinsics, ContactStage, Grasp, PGAStage, PGATile, PlanResult, PlanTimings, RGBDFrame
from planning.planner import (GeometricPlanner, GuardedPlanner, Planner, StagedPlanner, as_staged, make_planner, planner_names,
                              register_planner)
from planning.grasps import reconstruct
from planning.selection import in_approach_region
from planning.stages import plan_in_two_steps

CFG = CellConfig()
BIN = CFG.bin.geometry()  # centre (0.7, 0, 0), 0.6 x 0.4, walls 0.15
K = CameraIntrinsics(64, 48, 40.0, 40.0, 31.5, 23.5)
T_CAM = np.array([[1.0, 0, 0, 0.7], [0, -1.0, 0, 0.0], [0, 0, -1.0, 1.0], [0, 0, 0, 1.0]])  # 1 m above, down


def _frame(depth):
    return RGBDFrame(np.zeros((48, 64, 3), np.uint8), np.asarray(depth, np.float32), K, T_CAM, 0.0)


def _scene_depth():
    d = np.full((48, 64), 1.0, np.float32)  # the floor
    d[18:28, 24:40] = 0.95  # an object 5 cm tall, 160 px, inside the bin
    return d


# ------------------------------------------------------------------------------------------------------------
# Fake perception stages with the agreed signatures


class FakePerception:
    def __init__(self):
        self.calls = []
        self.scores = {0: 0.9, 1: 0.0, 2: 0.6, 3: 0.8}
        self.sparse_tiles = {3}
        self.box = (0, 48, 0, 64)
        self.contacts = {  # tile -> rows (p, b, w, s)
            0: [((0.70, 0.00, 0.03), (1, 0, 0), 0.04, 0.5),  # centre z 0.03
                ((0.60, 0.05, 0.06), (0, 2, 0), 0.05, 0.2),  # centre z 0.06 (b normalised)
                ((0.70, 0.00, 0.03), (0, 0, 1), 0.04, 0.9),  # vertical baseline: dropped
                ((0.72, 0.01, 0.03), (1, 0, 0), 0.30, 0.9)],  # wider than the gripper: dropped
            2: [((0.60, 0.05, 0.06), (0, 1, 0), 0.05, 0.2),  # the same as tile 0's second: deduplicated
                ((0.98, 0.00, 0.10), (-np.cos(1.2), 0, np.sin(1.2)), 0.04, 0.7),  # enters through the +x wall
                ((0.75, -0.1, 0.045), (0, 1, -0.2), 0.04, 0.6)],
        }

    def install(self, monkeypatch):
        fp = self
        cloud = types.ModuleType("perception.cloud")
        pga = types.ModuleType("perception.pga_rule")
        contacts = types.ModuleType("perception.contacts_rule")
        edge = types.ModuleType("perception.edge_contacts")

        def find_edge_contacts(frame, tile, scene_points, bin, cfg, gripper, rim_px=None):
            fp.calls.append(("find_edge_contacts", tile.index))
            z3 = np.zeros((0, 3))
            return SimpleNamespace(points=z3, baselines=z3, widths=np.zeros(0), scores=np.zeros(0), partners=z3)

        def depth_to_points(depth, intrinsics, T_base_camera, mask=None):
            fp.calls.append("depth_to_points")
            r, c = np.nonzero(np.asarray(depth) > 0)
            z = np.asarray(depth)[r, c]
            cam = np.column_stack([(c - intrinsics.cx) / intrinsics.fx * z, (r - intrinsics.cy) / intrinsics.fy * z, z])
            pts = cam @ np.asarray(T_base_camera)[:3, :3].T + np.asarray(T_base_camera)[:3, 3]
            return pts.astype(np.float32), r * intrinsics.width + c

        def crop_to_bin(points, bin, margin=0.0, min_height=0.003):
            return bin.contains_xy(points[:, :2], margin) & (points[:, 2] >= bin.floor_z + min_height)

        def bin_pixel_box(intrinsics, T_base_camera, bin, margin=0.0, above_top=0.0):
            return fp.box

        def bin_only_depth(depth, intrinsics, T_base_camera, bin, margin=0.005):
            return depth

        def tile_cloud(frame, tile, bin, cfg):
            fp.calls.append(("tile_cloud", tile.index))
            if tile.index in fp.sparse_tiles:
                raise InputError(f"tile {tile.index} has only 3 points")
            return SimpleNamespace(points=np.zeros((40, 3), np.float32), normals=np.zeros((40, 3), np.float32),
                                   pixel=np.arange(40), tile=tile.index)

        def make_tiles(intrinsics, T_base_camera, bin, cfg):
            fp.calls.append("make_tiles")
            return tuple(PGATile(i, 0, 0, 10, 10, 0.0) for i in sorted(fp.scores))

        def score_tiles(depth, intrinsics, tiles, cfg, max_width):
            fp.calls.append(("score_tiles", max_width))
            return tuple(PGATile(t.index, t.row0, t.col0, t.row1, t.col1, fp.scores[t.index],
                                 n_couples=int(fp.scores[t.index] > 0) * 6) for t in tiles)

        def top_tiles(tiles, k):
            c = sorted((t for t in tiles if t.n_couples >= 1), key=lambda t: (-t.score, t.index))
            return tuple(c[:k])

        def find_contacts(tile_cloud, scene_points, bin, cfg, gripper):
            fp.calls.append(("find_contacts", tile_cloud.tile, len(scene_points)))
            rows = fp.contacts.get(tile_cloud.tile, [])
            arr = lambda i, n: np.array([r[i] for r in rows], float).reshape(-1, n)  # noqa: E731
            return SimpleNamespace(points=arr(0, 3), baselines=arr(1, 3), widths=arr(2, 1).ravel(),
                                   scores=arr(3, 1).ravel(), partners=arr(0, 3))

        for name, fn in dict(depth_to_points=depth_to_points, crop_to_bin=crop_to_bin, bin_pixel_box=bin_pixel_box,
                             bin_only_depth=bin_only_depth,
                             tile_cloud=tile_cloud).items():
            setattr(cloud, name, fn)
        cloud.ABOVE_TOP_LIMIT = 0.3
        cloud.box_mask = lambda intrinsics, box: None
        for name, fn in dict(make_tiles=make_tiles, score_tiles=score_tiles, top_tiles=top_tiles).items():
            setattr(pga, name, fn)
        contacts.find_contacts = find_contacts
        edge.find_edge_contacts = find_edge_contacts
        edge.rim_radius_px = lambda frame: 3
        for name, mod in (("cloud", cloud), ("pga_rule", pga), ("contacts_rule", contacts), ("edge_contacts", edge)):
            monkeypatch.setitem(sys.modules, f"perception.{name}", mod)
            monkeypatch.setattr(perception, name, mod, raising=False)
        return self


@pytest.fixture
def fake(monkeypatch):
    return FakePerception().install(monkeypatch)


def test_geometric_planner_meets_the_interfaces():
    p = GeometricPlanner(CFG)
    assert p.name == "geometric"
    assert isinstance(p, Planner) and isinstance(p, StagedPlanner)


def test_composition_ranks_filters_and_times(fake):
    cfg = CFG.with_overrides(perception={"top_k": 3})
    r = GeometricPlanner(cfg).plan(_frame(_scene_depth()), BIN)
    assert r.reason == "" and not r.bin_empty
    # top-3 by score among tiles with couples: 0 (0.9), 3 (0.8), 2 (0.6); tile 1 (0.0) never goes on
    assert r.selected_tiles == (0, 3, 2)
    assert [t.index for t in r.tiles] == [0, 1, 2, 3]
    assert ("score_tiles", cfg.gripper.max_width) in fake.calls
    # tile 3 was too sparse: skipped, no contacts asked for it
    assert ("tile_cloud", 3) in fake.calls and not any(c[:2] == ("find_contacts", 3) for c in fake.calls
                                                       if isinstance(c, tuple))
    # the scene given to the contact rule is the bin cloud above the floor (the 10 x 16 px object only)
    n_scene = {c[2] for c in fake.calls if isinstance(c, tuple) and c[0] == "find_contacts"}
    assert n_scene == {160}
    # candidates: 2 from tile 0 (vertical and too wide dropped), 2 new from tile 2 (duplicate dropped)
    assert len(r.candidates) == 4
    assert [g.tile_index for g in r.candidates] == [0, 0, 2, 2]
    np.testing.assert_allclose(r.candidates[1].baseline, [0, 1, 0])
    # the wall-side grasp is a candidate but is filtered out; the rest ranked highest centre first
    wall = r.candidates[2]
    assert not in_approach_region(wall, BIN) and wall not in r.grasps
    assert [round(float(g.center[2]), 4) for g in r.grasps] == [0.06, round(0.045 + 0.02 * -0.2 / np.hypot(1, 0.2), 4),
                                                                0.03]
    assert all(in_approach_region(g, BIN) for g in r.grasps)
    t = r.timings
    assert min(t.cloud_s, t.pga_s, t.contacts_s, t.grasps_s) >= 0 and t.total_s > 0


def test_staged_steps_agree_with_plan(fake):
    p = GeometricPlanner(CFG)
    frame = _frame(_scene_depth())
    s1 = p.find_pgas(frame, BIN)
    assert [t.index for t in s1.selected] == [0, 3] and len(s1.bin_points) == 160
    s2 = p.detect_contacts(frame, BIN, s1)
    assert len(s2.candidates) == 2 and s2.reason == "" and s2.grasps_s > 0  # the reconstruction's time
    r = p.plan(frame, BIN)
    assert [g.center.tolist() for g in r.candidates] == [g.center.tolist() for g in s2.candidates]


def test_too_few_valid_pixels(fake):
    d = np.zeros((48, 64), np.float32)
    d[:2, :] = 1.0  # 4 % valid
    r = GeometricPlanner(CFG).plan(_frame(d), BIN)
    assert r.grasps == () and not r.bin_empty and "valid pixels" in r.reason
    assert "make_tiles" not in fake.calls and "depth_to_points" not in fake.calls


def test_bin_region_all_invalid(fake):
    fake.box = (10, 30, 10, 40)
    d = np.full((48, 64), 1.0, np.float32)
    d[10:30, 10:40] = 0.0  # valid everywhere but on the bin
    r = GeometricPlanner(CFG).plan(_frame(d), BIN)
    assert r.grasps == () and not r.bin_empty and "no valid depth in the bin" in r.reason


def test_bin_empty(fake):
    d = np.full((48, 64), 1.0, np.float32)
    d[20:25, 30:35] = 0.95  # 25 points above the floor, inside the bin: fewer than 50
    r = GeometricPlanner(CFG).plan(_frame(d), BIN)
    assert r.bin_empty and r.grasps == () and "bin empty" in r.reason
    assert "make_tiles" not in fake.calls


def test_no_pga(fake):
    fake.scores = {0: 0.0, 1: 0.0}
    r = GeometricPlanner(CFG).plan(_frame(_scene_depth()), BIN)
    assert r.grasps == () and not r.bin_empty and "no potential grasp area" in r.reason
    assert len(r.tiles) == 2 and r.selected_tiles == ()


def test_no_contacts(fake):
    fake.contacts = {}
    r = GeometricPlanner(CFG).plan(_frame(_scene_depth()), BIN)
    assert r.grasps == () and r.candidates == () and "no antipodal contact" in r.reason and "[0, 3]" in r.reason


def test_all_outside_the_region(fake):
    fake.contacts = {0: [((0.98, 0.00, 0.10), (-np.cos(1.2), 0, np.sin(1.2)), 0.04, 0.7)]}
    r = GeometricPlanner(CFG).plan(_frame(_scene_depth()), BIN)
    assert r.grasps == () and len(r.candidates) == 1 and "safe region" in r.reason


# ------------------------------------------------------------------------------------------------------------
# The real perception stages on a synthetic scene


def test_real_stages_on_a_synthetic_scene():
    pytest.importorskip("open3d")
    from cell.config import default_intrinsics
    from perception.synthetic import Box, CylinderY, render_depth, top_down_pose
    from planning.motion import plan_pick

    K_ = default_intrinsics(CFG.camera)
    T = top_down_pose(0.7, 0.0, 1.0)
    depth = render_depth(K_, T, 0.0, boxes=(Box((0.6, -0.05, 0.0), (0.66, 0.05, 0.05)),),
                         cylinders=(CylinderY(0.8, 0.025, 0.025, -0.08, 0.08),), noise_std=0.001)
    frame = RGBDFrame(np.zeros((K_.height, K_.width, 3), np.uint8), depth, K_, T, 0.0)
    r = make_planner("geometric", CFG).plan(frame, BIN)
    assert isinstance(r, PlanResult) and r.reason == "" and not r.bin_empty
    assert 0 < len(r.grasps) <= len(r.candidates)
    z = [g.center[2] for g in r.grasps]
    assert z == sorted(z, reverse=True)
    assert all(in_approach_region(g, BIN) and g.width <= CFG.gripper.max_width for g in r.grasps)
    # the grasps sit on the cylinder (axis x 0.8, z 0.025, radius 0.025), not on the flat-topped box
    c = r.grasps[0].center
    assert abs(c[0] - 0.8) < 0.03 and 0.0 < c[2] < 0.06
    plan = plan_pick(r.grasps[0], np.asarray(CFG.motion.home_joints), CFG.motion, CFG.gripper, BIN)
    assert plan.q_grasp.shape == (6,)
    # an empty bin is reported as such
    empty = render_depth(K_, T, 0.0)
    r = make_planner("geometric", CFG).plan(
        RGBDFrame(np.zeros((K_.height, K_.width, 3), np.uint8), empty, K_, T, 0.0), BIN)
    assert r.bin_empty and r.grasps == ()


# ------------------------------------------------------------------------------------------------------------
# Staged adapter and registry


class PlanOnly:
    name = "plan-only"

    def __init__(self, cfg=None, result=None):
        self.cfg = cfg
        self.n = 0
        self.result = result

    def plan(self, frame, bin):
        self.n += 1
        return self.result if self.result is not None else PlanResult((), reason="nothing")


def test_as_staged_adapter(fake):
    geo = GeometricPlanner(CFG)
    assert as_staged(geo) is geo
    (g,) = reconstruct([[0.68, 0.0, 0.03]], [[1.0, 0.0, 0.0]], [0.04], [1.0])
    inner = PlanOnly(result=PlanResult((g,), candidates=(g,), timings=PlanTimings(contacts_s=0.5, grasps_s=0.25)))
    staged = as_staged(inner)
    assert isinstance(staged, StagedPlanner)
    frame = _frame(_scene_depth())
    s1 = staged.find_pgas(frame, BIN)
    assert [t.index for t in s1.selected] == [-1] and (s1.selected[0].row1, s1.selected[0].col1) == (48, 64)
    s2 = staged.detect_contacts(frame, BIN, s1)
    assert s2.candidates == (g,) and s2.keep_order and inner.n == 1  # one plan per frame, its order kept
    assert (s2.contacts_s, s2.grasps_s) == (0.5, 0.25)   # the planner's own stage times
    staged.find_pgas(_frame(_scene_depth()), BIN)
    assert inner.n == 2
    nothing = as_staged(PlanOnly())
    s1 = nothing.find_pgas(frame, BIN)
    assert s1.selected == () and s1.reason == "nothing"


def test_an_external_planners_order_is_kept_and_its_grasps_are_checked_against_the_cloud():
    low, high = (reconstruct([[0.68, y, z]], [[1.0, 0.0, 0.0]], [0.04], [1.0])[0]
                 for y, z in ((0.0, 0.02), (0.05, 0.04)))
    inner = PlanOnly(result=PlanResult((low, high), candidates=(high, low)))
    staged = as_staged(GuardedPlanner(inner))
    frame = _frame(_scene_depth())
    s1 = staged.find_pgas(frame, BIN)
    # The bin cloud, as for the built-in planners: the 5 cm object is in it, so the swept gripper sees it.
    assert len(s1.bin_points) > 100 and s1.bin_points[:, 2].max() == pytest.approx(0.05, abs=1e-3)
    s2 = staged.detect_contacts(frame, BIN, s1)
    assert s2.candidates == (low, high) and s2.keep_order
    # A planner that asks for the paper's ranking gets its grasps ranked by the tree (keep_order off).
    inner.rank_by_height = True
    s2 = as_staged(inner).detect_contacts(frame, BIN, s1)
    assert not s2.keep_order


def test_make_planner_registry_and_unknown_names():
    assert isinstance(make_planner("geometric", CFG), GeometricPlanner)
    assert "geometric" in planner_names()
    with pytest.raises(ConfigError, match="geometric"):
        make_planner("learnd", CFG)
    with pytest.raises(ConfigError):
        register_planner("a:b", PlanOnly)


def test_register_planner(monkeypatch):
    from planning import planner as planner_mod

    monkeypatch.setitem(planner_mod._REGISTRY, "plan-only", PlanOnly)
    p = make_planner("plan-only", CFG)
    assert isinstance(p, PlanOnly) and p.cfg is CFG


def test_external_planner_module_callable(tmp_path, monkeypatch):
    (tmp_path / "ext_planner_mod.py").write_text(textwrap.dedent("""
        class Good:
            name = "ext"
            def __init__(self, cfg):
                self.cfg = cfg
            def plan(self, frame, bin):
                return None
        class Factories:
            @staticmethod
            def make(cfg):
                return Good(cfg)
        def no_plan(cfg):
            return object()
        NOT_CALLABLE = 3
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    p = make_planner("ext_planner_mod:Good", CFG)
    assert p.name == "ext" and p.cfg is CFG
    assert make_planner("ext_planner_mod:Factories.make", CFG).cfg is CFG
    for spec, msg in (("ext_planner_mod:no_plan", "no plan"), ("ext_planner_mod:NOT_CALLABLE", "not callable"),
                      ("ext_planner_mod:Missing", "no attribute"), ("no_such_module_xyz:make", "cannot import"),
                      ("ext_planner_mod:", "package.module:callable")):
        with pytest.raises(ConfigError, match=msg):
            make_planner(spec, CFG)


class _Staged:
    """A staged planner whose two steps return fixed stages."""

    name = "staged"

    def __init__(self, candidates, grasps_s=0.0, steps=()):
        self.candidates, self.grasps_s, self.steps = candidates, grasps_s, steps

    def find_pgas(self, frame, bin):
        tile = PGATile(index=4, row0=0, col0=0, row1=10, col1=10, score=0.9)
        return PGAStage((tile,), (tile,), np.zeros((0, 3), np.float32), cloud_s=0.125, pga_s=0.0625)

    def detect_contacts(self, frame, bin, pgas):
        return ContactStage(tuple(self.candidates), contacts_s=0.5, grasps_s=self.grasps_s, steps=self.steps,
                            reason="" if self.candidates else "nothing here")

    def plan(self, frame, bin):
        return plan_in_two_steps(self, CFG, frame, bin)


def test_plan_in_two_steps_adds_step_2s_grasp_time_to_the_selection_and_words_its_reasons():
    frame = _frame(np.ones((48, 64)))
    low, high = (reconstruct([[0.70, y, z]], [[1.0, 0.0, 0.0]], [0.04], [1.0])[0] for y, z in ((0.0, 0.02),
                                                                                             (0.05, 0.04)))
    r = _Staged([low, high], grasps_s=2.0).plan(frame, BIN)
    assert r.grasps == (high, low) and r.candidates == (low, high) and r.reason == ""
    t = r.timings
    assert (t.cloud_s, t.pga_s, t.contacts_s) == (0.125, 0.0625, 0.5) and 2.0 < t.grasps_s < 3.0
    # Crosses the top plane beyond the +x wall (eq. 8).
    wall = Grasp(contact=np.array([0.95, 0.0, 0.09]), width=0.04, approach=np.array([-1.0, 0.0, -1.0]) / 2 ** 0.5,
                 baseline=np.array([1.0, 0.0, -1.0]) / 2 ** 0.5)
    r = _Staged([wall], steps=("top 2 PGAs",)).plan(frame, BIN)
    assert r.grasps == () and r.reason == "all 1 candidates approach from outside the safe region"
    narrow = reconstruct([[0.69, 0.0, 0.03]], [[1.0, 0.0, 0.0]], [0.02], [1.0])[0]
    beside = np.array([[0.70 + dx, dy, z] for dx in (-0.02, 0.0, 0.02) for dy in (-0.02, 0.0, 0.02)
                       for z in (0.0, 0.02, 0.04)], np.float32)   # a finger comes down into these points
    staged = _Staged([narrow], steps=("top 2 PGAs",))
    tile = PGATile(4, 0, 0, 10, 10, 0.9)
    staged.find_pgas = lambda frame, bin: PGAStage((tile,), (tile,), beside)
    r = staged.plan(frame, BIN)
    # The same words as the tree's: plan() runs the same selection pipeline.
    assert r.grasps == () and r.reason == "all 1 candidates are blocked for the gripper's approach (searched: top 2 PGAs)"
    assert _Staged([]).plan(frame, BIN).reason == "nothing here"


def test_the_learned_planner_and_the_shared_stages_do_not_import_the_registry():
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "planning"
    for name in ("learned.py", "stages.py", "selection.py"):
        tree = ast.parse((root / name).read_text())
        imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        assert "planning.planner" not in imported, name
