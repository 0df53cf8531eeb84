"""The shipped weights: they load, and the learned planner finds grasps on a sim frame with one object alone;
a missing or wrong weights file stops the cell with a clear message."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cell.config import CellConfig
from perception.weights import WeightsError
from tests.support.sim import sim_frame

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.sim


def test_shipped_weights_exist_with_model_cards():
    models = ROOT / "perception" / "models"
    for name in ("pgas_net", "o_pointnet"):
        w = models / f"{name}.pt"
        assert w.is_file() and w.stat().st_size < 10 * 2**20, name  # small enough to commit
        card = (models / f"{name}.card.md").read_text()
        assert "python -m perception.train" in card and "python -m sim_backend.datagen" in card
        assert "seed" in card


def test_learned_planner_finds_a_grasp_on_a_lone_object():
    from planning.learned import LearnedPlanner
    from sim_backend.backend import make_sim_backend

    cfg = CellConfig().with_overrides(sim={"objects": 1, "seed": 3})
    planner = LearnedPlanner(cfg)
    be = make_sim_backend(cfg)
    try:
        frame = be.camera.capture()
        (obj,) = be.world.objects
        pos = be.world.body_position(obj.body)
    finally:
        be.world.close()
    result = planner.plan(frame, cfg.bin.geometry())
    assert result.selected_tiles, result.reason
    assert result.grasps, result.reason
    g = result.grasps[0]
    # The grasp is on the object: its centre within a few centimetres of the object's position.
    assert np.linalg.norm(g.center[:2] - pos[:2]) < 0.08
    assert 0 < g.width <= cfg.gripper.max_width
    assert result.timings.total_s > 0
    # The default pose: rim couples of the depth image near O-PointNet's positives, both pads within the
    # labels' 5 mm radius of a positive point (in the plane) and below the object's top.
    from perception.contact_labels import LABEL_RADIUS

    assert result.candidates
    selected = [t for t in result.tiles if t.index in result.selected_tiles]
    scored, _ = planner._score(frame, cfg.bin.geometry(), selected)
    pos = np.concatenate([s.points[s.scores > cfg.perception.score_threshold] for s in scored])
    for c in result.candidates:
        for pad in (c.contact, c.contact + c.width * c.baseline):
            assert np.min(np.linalg.norm(pos[:, :2] - pad[:2], axis=1)) <= LABEL_RADIUS + 1e-9
    # The paper-literal pose (refinement off): one grasp per positive point, on it, tilted like its normal.
    literal = LearnedPlanner(cfg.with_overrides(perception={"refine_learned": False})).plan(frame, cfg.bin.geometry())
    assert any(abs(c.baseline[2]) > 1e-3 for c in literal.candidates)
    assert all(np.min(np.linalg.norm(pos - c.contact, axis=1)) < 1e-6 for c in literal.candidates)


def test_next_pgas_are_searched_when_the_top_ones_give_no_grasp(monkeypatch):
    from planning.learned import LearnedPlanner

    cfg = CellConfig().with_overrides(sim={"objects": 6, "seed": 1})
    frame = sim_frame(cfg)
    bin = cfg.bin.geometry()
    planner = LearnedPlanner(cfg)
    stage = planner.find_pgas(frame, bin)
    ranked = [t.index for t in sorted((t for t in stage.tiles if t.score >= 0.5), key=lambda t: (-t.score, t.index))]
    assert len(ranked) >= 6 and tuple(ranked[:2]) == tuple(t.index for t in stage.selected)
    # The top two PGAs give nothing (as when everything there is blocked): the next two are searched.
    real = planner._grasps
    top2 = set(ranked[:2])
    monkeypatch.setattr(planner, "_grasps", lambda f, b, p, scored: [] if {s.tile.index for s in scored} == top2
                        else real(f, b, p, scored))
    cs = planner.detect_contacts(frame, bin, stage)
    assert cs.searched[:2] == tuple(ranked[:2]) and len(cs.searched) >= 4 and cs.candidates
    assert {c.tile_index for c in cs.candidates} <= set(cs.searched[2:])
    assert cs.steps[0] == "top 2 PGAs" and "further PGAs" in cs.steps[1]
    # Without next_pgas (and the rim fallback) only the selected PGAs are searched.
    only = LearnedPlanner(cfg.with_overrides(perception={"next_pgas": False, "fallback_rims": False}))
    monkeypatch.setattr(only, "_grasps", lambda *a: [])
    cs = only.detect_contacts(frame, bin, stage)
    assert cs.searched == tuple(ranked[:2]) and not cs.candidates and "O-PointNet found no contact" in cs.reason
    # When no PGA gives a clear grasp, the geometric rule's rim couples are searched in every tile before the
    # cycle gives up; the step is named.
    fallback = LearnedPlanner(cfg)
    monkeypatch.setattr(fallback, "_grasps", lambda *a: [])
    cs = fallback.detect_contacts(frame, bin, stage)
    assert cs.candidates and cs.steps[-1].startswith("rim couples without O-PointNet in")
    from planning.collision import first_clear
    from planning.selection import select_grasps

    assert first_clear(select_grasps(cs.candidates, bin), stage.bin_points, bin, cfg.gripper, 1)
    # When the rim couples are all refused too (here: every pad column blocked), the relaxed limits are searched:
    # the couples with the swept gripper alone deciding the fingers' room, named as the last search.
    import perception.edge_contacts as edge_contacts

    real_blocked_pads = edge_contacts.blocked_pads
    monkeypatch.setattr(edge_contacts, "blocked_pads", lambda pads, scene, radius: np.ones(len(pads), bool))
    cs = fallback.detect_contacts(frame, bin, stage)
    assert cs.steps[-2] == "rim couples without O-PointNet in 60 tiles (none clear)"
    assert cs.steps[-1] == "rim couples of the whole stroke checked by the swept gripper alone in 60 tiles"
    assert first_clear(select_grasps(cs.candidates, bin), stage.bin_points, bin, cfg.gripper, 1)
    # Nothing clear upright (eq. 3's approach lies in the baseline's vertical plane: only grasps leaning out of it
    # count as clear here): the same couples tilted about their baseline, 10 deg first, each search named.
    def leaning(g):
        side = np.cross(g.baseline, [0.0, 0.0, 1.0])
        return abs(g.approach @ side) / np.linalg.norm(side) > 0.1

    really_clear = fallback._any_clear
    monkeypatch.setattr(fallback, "_any_clear", lambda grasps, pgas, b, repeats=None: really_clear(
        [g for g in grasps if leaning(g)], pgas, b, repeats))
    cs = fallback.detect_contacts(frame, bin, stage)
    assert cs.steps[-1] == "those tilted 10 deg about their baseline" and cs.candidates
    leaned = [np.degrees(np.arccos(np.clip(-c.approach[2], -1, 1))) for c in cs.candidates]
    assert all(leaning(c) and abs(c.approach @ c.baseline) < 1e-9 for c in cs.candidates)
    assert all(9.0 < t < 11.0 + 35.0 for t in leaned)
    # Nothing clear with the pads approach_clearance outside the contacts, tilted or not (only openings at least
    # 20 mm outside count as clear here): the same couples with the pads opened wider, 12 mm first, then 20 mm.
    def opened(g, c=0.02):
        return g.opening is not None and g.opening - g.width >= 2 * c - 1e-9

    monkeypatch.setattr(fallback, "_any_clear", lambda grasps, pgas, b, repeats=None: really_clear(
        [g for g in grasps if opened(g)], pgas, b, repeats))
    cs = fallback.detect_contacts(frame, bin, stage)
    assert cs.steps[-2:] == ("all of those with the pads opened 12 mm outside the contacts",
                             "all of those with the pads opened 20 mm outside the contacts"), cs.steps
    assert cs.candidates and all(abs(c.opening - min(cfg.gripper.max_width, c.width + 0.04)) < 1e-9
                                 for c in cs.candidates)
    # Nothing clear but the tilted couples raised by what the tilt lowered their finger tips
    # (planning.grasps.tilted_keeping_tips, whose geometry tests/test_planning_grasps.py checks): those, last, at
    # approach_clearance first, each search named.
    import planning.learned as learned_module

    raised_ids: set[int] = set()
    real_keeping = learned_module.tilted_keeping_tips

    def keeping(grasps, deg, gripper):
        out = real_keeping(grasps, deg, gripper)
        raised_ids.update(id(g) for g in out)
        return out

    monkeypatch.setattr(learned_module, "tilted_keeping_tips", keeping)

    def keeps_tips(g):
        return id(g) in raised_ids

    monkeypatch.setattr(fallback, "_any_clear", lambda grasps, pgas, b, repeats=None: really_clear(
        [g for g in grasps if keeps_tips(g)], pgas, b, repeats))
    cs = fallback.detect_contacts(frame, bin, stage)
    assert cs.steps[-2:] == ("all of those with the pads opened 30 mm outside the contacts",
                             "the tilted ones raised to keep their finger tips' height"), cs.steps
    assert cs.candidates and all(keeps_tips(c) and leaning(c) and c.opening is None for c in cs.candidates)
    # ... and without that step the search ends at the widest opening.
    raised_ids.clear()
    flat = LearnedPlanner(cfg.with_overrides(perception={"relaxed_raise_tilts": False}))
    monkeypatch.setattr(flat, "_grasps", lambda *a: [])
    monkeypatch.setattr(flat, "_any_clear", lambda grasps, pgas, b, repeats=None: really_clear(
        [g for g in grasps if keeps_tips(g)], pgas, b, repeats))
    cs = flat.detect_contacts(frame, bin, stage)
    assert not cs.candidates
    assert cs.steps[-1] == "all of those with the pads opened 30 mm outside the contacts (none clear)"
    assert not raised_ids  # not even made
    # With no wider openings to try, the relaxed search ends after the raised tilts (at approach_clearance only)
    # and says so.
    narrow = LearnedPlanner(cfg.with_overrides(perception={"relaxed_clearances": []}))
    monkeypatch.setattr(narrow, "_grasps", lambda *a: [])
    monkeypatch.setattr(narrow, "_any_clear", lambda grasps, pgas, b, repeats=None: really_clear(
        [g for g in grasps if opened(g)], pgas, b, repeats))
    cs = narrow.detect_contacts(frame, bin, stage)
    assert not cs.candidates
    assert cs.steps[-2:] == ("those tilted 20 deg about their baseline",
                             "the tilted ones raised to keep their finger tips' height (none clear)"), cs.steps
    # Without fallback_relaxed the cycle gives up after the rim couples.
    strict = LearnedPlanner(cfg.with_overrides(perception={"fallback_relaxed": False}))
    monkeypatch.setattr(strict, "_grasps", lambda *a: [])
    cs = strict.detect_contacts(frame, bin, stage)
    assert not cs.candidates and cs.steps[-1].endswith("(none clear)")
    monkeypatch.setattr(fallback, "_any_clear", really_clear)
    monkeypatch.setattr(edge_contacts, "blocked_pads", real_blocked_pads)
    # The failed-grasp memory: the clear grasps of the top PGAs are repeats of failed ones, so the search goes on
    # to the further PGAs instead of stopping at them.
    from planning.selection import Repeats

    fresh = LearnedPlanner(cfg)
    top = fresh.detect_contacts(frame, bin, stage)
    assert top.steps == ("top 2 PGAs",)
    memory = Repeats(tuple(select_grasps(top.candidates, bin)), radius=0.03, angle_deg=90.0)
    cs = fresh.detect_contacts(frame, bin, stage, repeats=memory)
    assert len(cs.steps) > 1 and len(cs.searched) > 2
    from planning.selection import select

    chosen = select(cs.candidates, stage.bin_points, bin, cfg.gripper, 1, repeats=memory).grasps
    assert chosen and memory.allows(chosen[0])
    # Grasps the memory puts last (near a failed one, most likely the same object) do not end the search either,
    # and stay candidates.
    later = Repeats(memory.failed, radius=0.0, defer_radius=0.03)
    assert all(later.defers(g) for g in top.candidates)
    cs = fresh.detect_contacts(frame, bin, stage, repeats=later)
    assert len(cs.steps) > 1 and len(cs.searched) > 2
    kept = np.array([g.center for g in cs.candidates])
    assert all(np.min(np.linalg.norm(kept - g.center, axis=1)) < 1e-9 for g in top.candidates)
    chosen = select(cs.candidates, stage.bin_points, bin, cfg.gripper, 1, repeats=later).grasps
    assert chosen and not later.defers(chosen[0])


def test_missing_weights_name_the_file_and_the_fix(tmp_path):
    from planning.learned import LearnedPlanner

    cfg = CellConfig().with_overrides(perception={"pga_model": str(tmp_path / "nope.pt")})
    with pytest.raises(WeightsError, match=r"nope\.pt does not exist.*perception\.train pga"):
        LearnedPlanner(cfg)
    wrong = CellConfig().with_overrides(perception={"pga_model": str(ROOT / "perception/models/o_pointnet.pt")})
    with pytest.raises(WeightsError, match="'o_pointnet' weights, but a 'pgas_net'"):
        LearnedPlanner(wrong)


def test_ablation_without_step_one_plans_on_the_whole_bin():
    from planning.planner import make_planner

    cfg = CellConfig().with_overrides(sim={"objects": 3, "seed": 2})
    planner = make_planner("learned-nopga", cfg)
    frame = sim_frame(cfg)
    stage = planner.find_pgas(frame, cfg.bin.geometry())
    (tile,) = stage.selected
    assert tile.index == -1 and (tile.row1 - tile.row0) > 150 and (tile.col1 - tile.col0) > 200  # the whole bin
    result = planner.plan(frame, cfg.bin.geometry())
    assert result.candidates, result.reason


def test_warm_up_changes_no_plan():
    """The start-up warm-up runs the networks on made-up inputs only: a planner warmed up plans every frame
    exactly (bit for bit) as a cold one."""
    from planning.learned import LearnedPlanner

    cfg = CellConfig().with_overrides(sim={"objects": 4, "seed": 5})
    frame = sim_frame(cfg)
    bin_geom = cfg.bin.geometry()
    cold = LearnedPlanner(cfg).plan(frame, bin_geom)
    warm_planner = LearnedPlanner(cfg)
    warm_planner.warm_up()
    warm = warm_planner.plan(frame, bin_geom)

    def exact(result):
        return ([(g.contact.tobytes(), g.baseline.tobytes(), g.approach.tobytes(), g.width, g.score, g.tile_index)
                 for g in (*result.grasps, *result.candidates)],
                [(t.index, t.score) for t in result.tiles], result.selected_tiles, result.reason)

    assert cold.candidates, cold.reason
    assert exact(warm) == exact(cold)
