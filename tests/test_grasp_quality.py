"""The grasp-quality model: its inputs in the grasp frame (the same at run time and from an outcomes data set),
its ranking rule, its weights file, and the learned planner ranking by it when asked."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cell.config import CellConfig
from cell.types import Grasp
from perception.grasp_quality import (LOCAL_RADIUS, GraspQualityNet, grasp_inputs, inputs_from_local, local_cloud,
                                      rank_by_quality, roc_auc)
from tests.support.sim import sim_frame


def _grasp(center=(0.6, 0.0, 0.05), width=0.04, score=0.9, approach=(0.0, 0.0, -1.0)) -> Grasp:
    b = np.array([1.0, 0.0, 0.0])
    c = np.asarray(center, dtype=float)
    return Grasp(contact=c - 0.5 * width * b, width=width, approach=np.asarray(approach, float), baseline=b,
                 score=score)


def test_run_time_inputs_are_the_local_cloud_in_the_grasp_frame_over_the_radius():
    g = _grasp()
    pts = np.array([g.center + [0.01, 0, 0], g.center + [0, 0.02, 0], g.center + [0, 0, -0.03],
                    g.center + [0.2, 0, 0]])
    x, s = grasp_inputs(pts, [g], floor_z=0.0, w_max=0.08, n_points=8)
    assert x.shape == (1, 8, 3) and s.shape == (1, 3)
    # grasp frame: x = b (+x), y = a x b (-y), z = a (-z); the far point is left out; repeats fill the count
    np.testing.assert_allclose(x[0, :3] * LOCAL_RADIUS, [[0.01, 0, 0], [0, -0.02, 0], [0, 0, 0.03]], atol=1e-7)
    np.testing.assert_allclose(x[0, 3:6], x[0, :3])
    np.testing.assert_allclose(s[0], [0.04 / 0.08, 1.0, 0.05 / 0.1], rtol=1e-6)
    # No grasp, or no point near it: zeros, not an error.
    x0, s0 = grasp_inputs(pts, [], floor_z=0.0, w_max=0.08)
    assert x0.shape[0] == 0 and s0.shape == (0, 3)
    far = _grasp(center=(0.0, 0.5, 0.05))
    assert not grasp_inputs(pts, [far], 0.0, 0.08, n_points=8)[0].any()


def test_data_set_inputs_match_the_run_time_inputs_of_the_same_cloud():
    rng = np.random.default_rng(3)
    g = _grasp(approach=(0.0, 0.3, -0.9539392))
    g = Grasp(contact=g.contact, width=g.width, approach=g.approach / np.linalg.norm(g.approach),
              baseline=g.baseline, score=g.score)
    pts = g.center + rng.normal(scale=0.02, size=(300, 3))
    run_x, run_s = grasp_inputs(pts, [g], floor_z=0.01, w_max=0.085, n_points=64)
    stored, mask, _ = local_cloud(pts, g, LOCAL_RADIUS, 512)  # as the outcomes data set stores them
    ds_x, ds_s = inputs_from_local(stored[None], mask[None], np.array([g.width]), g.approach[None],
                                   g.center[None], floor_z=0.01, w_max=0.085, n_points=64)
    np.testing.assert_allclose(ds_s, run_s, rtol=1e-6)
    # fewer real points than the data set stores: the same points sampled in the same order
    np.testing.assert_allclose(ds_x, run_x, atol=1e-6)


def test_the_most_likely_grasp_first_and_the_highest_among_equal_ones():
    low, high, mid = _grasp(center=(0.6, 0, 0.02)), _grasp(center=(0.6, 0.1, 0.09)), _grasp(center=(0.5, 0, 0.05))
    ranked = rank_by_quality([low, high, mid], np.array([0.9, 0.6, 0.904]))
    assert ranked[0] is mid and ranked[1] is low and ranked[2] is high  # 0.904 rounds to 0.90: the higher wins
    ranked = rank_by_quality([low, high, mid], np.array([0.2, 0.6, 0.95]))
    assert [g for g in ranked] == [mid, high, low]


def test_roc_auc():
    assert roc_auc([0, 0, 1, 1], [0.1, 0.2, 0.8, 0.9]) == 1.0
    assert roc_auc([0, 0, 1, 1], [0.9, 0.8, 0.2, 0.1]) == 0.0
    assert roc_auc([0, 1], [0.5, 0.5]) == 0.5
    assert roc_auc([1, 1], [0.1, 0.2]) is None


def test_weights_round_trip_and_name_their_network(tmp_path):
    from perception.weights import WeightsError, load_weights, save_weights

    torch.manual_seed(0)
    net = GraspQualityNet(widths=(8, 16), head=8).eval()
    x, s = torch.randn(5, 32, 3), torch.randn(5, 3)
    path = save_weights(net, "grasp_quality", {"widths": [8, 16], "head": 8, "dropout": 0.2}, tmp_path / "q.pt",
                        meta={"n_points": 32})
    loaded, meta = load_weights(path, "grasp_quality")
    assert meta == {"n_points": 32}
    with torch.inference_mode():
        torch.testing.assert_close(loaded(x, s), net(x, s))
        assert net(x, s).shape == (5,)
    with pytest.raises(WeightsError, match="'grasp_quality' weights, but a 'o_pointnet'"):
        load_weights(path, "o_pointnet")


@pytest.mark.sim
def test_the_learned_planner_ranks_by_the_quality_model_when_asked(tmp_path, monkeypatch):
    from perception.weights import WeightsError, save_weights
    from planning.learned import LearnedPlanner

    cfg = CellConfig().with_overrides(sim={"objects": 4, "seed": 5})
    with pytest.raises(WeightsError, match=r"perception\.quality_model.*perception\.train quality"):
        LearnedPlanner(cfg.with_overrides(perception={"ranking": "outcome",
                                                      "quality_model": str(tmp_path / "none.pt")}))
    path = save_weights(GraspQualityNet(), "grasp_quality", {}, tmp_path / "q.pt",
                        meta={"n_points": 128, "radius": LOCAL_RADIUS, "w_max": cfg.gripper.max_width})
    planner = LearnedPlanner(cfg.with_overrides(perception={"ranking": "outcome", "quality_model": str(path)}))
    frame = sim_frame(cfg)
    bin_geom = cfg.bin.geometry()
    pgas = planner.find_pgas(frame, bin_geom)
    some = planner.detect_contacts(frame, bin_geom, pgas).candidates[:5]
    p = planner.quality(some, pgas.bin_points, bin_geom)
    assert p.shape == (len(some),) and np.all((p > 0) & (p < 1))
    # The model's answer decides: here the lowest grasp is the most likely to hold.
    monkeypatch.setattr(planner, "quality", lambda grasps, pts, b: -1000 * np.array([g.center[2] for g in grasps]))
    cs = planner.detect_contacts(frame, bin_geom, pgas)
    assert cs.keep_order and len(cs.candidates) > 1
    from planning.selection import in_approach_region

    z = [g.center[2] for g in cs.candidates if in_approach_region(g, bin_geom)]
    assert np.all(np.diff(z) >= -1e-4)  # lowest first, as the model said (ties: the highest first)
    result = planner.plan(frame, bin_geom)
    assert result.grasps and result.grasps[0].center[2] <= min(g.center[2] for g in result.grasps) + 1e-4
    # The paper's rule by default: no model loaded, the planner's order left to the selection (highest first).
    default = LearnedPlanner(cfg)
    assert default.quality_net is None and not default.detect_contacts(frame, bin_geom, pgas).keep_order
