"""The executed-grasp data set: shapes and dtypes, labels consistent with the outcome, resume, refusal of another
planner, determinism, and the grasp perturbations and local geometry."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cell.errors import ConfigError
from cell.types import Grasp, OutcomeKind
from perception import dataset as ds
from perception.grasp_quality import local_cloud
from sim_backend import datagen_outcomes as dgo
from sim_backend.datagen import OUTCOME_FIELDS, DatagenSpec, build_parser, make_shard, run_datagen, spec_from_args

pytestmark = pytest.mark.sim

N_POINTS = 64


def _spec(**kw) -> DatagenSpec:
    base = dict(kind="outcomes", seed=4, scenes=1, scenes_per_shard=1, objects_min=2, objects_max=3,
                planner="geometric", grasps_per_scene=2, perturb=1, n_points=N_POINTS)
    base.update(kw)
    return DatagenSpec(**base)


@pytest.fixture(scope="module")
def parts_cell(tmp_path_factory) -> dict:
    """The cell on the example parts: with the built-in objects every grasp of these small scenes holds, and the
    label checks need both labels (a sloped part slips now and then)."""
    from cell.config import CellConfig
    from sim_backend.example_parts import write_parts

    folder = tmp_path_factory.mktemp("parts")
    write_parts(folder)
    return CellConfig().with_overrides(sim={"objects_dir": str(folder)}).model_dump(mode="json")


def _made_spec(cell: dict, **kw) -> DatagenSpec:
    return _spec(seed=14, cell=cell, **kw)   # a seed whose scene of parts gives grasps that hold and one that does not


@pytest.fixture(scope="module")
def made(tmp_path_factory, parts_cell):
    out = tmp_path_factory.mktemp("outcomes")
    manifest = run_datagen(_made_spec(parts_cell), out, workers=1, progress=False)
    return out, manifest, ds.open_dataset(out).arrays(*ds.OUTCOME_ARRAYS)


def test_arrays_have_the_documented_shapes_and_dtypes(made):
    _, manifest, a = made
    assert ds.OUTCOME_ARRAYS == dgo.OUTCOME_ARRAYS
    g = len(a["held"])
    assert g == manifest["samples"] and 1 <= g <= 2 * 2  # M=2 grasps, each with K=1 perturbation
    for name, (tail, dtype, _) in dgo.OUTCOME_SCHEMA.items():
        shape = (g, *dgo._shape(tail, N_POINTS))
        assert a[name].shape == shape, name
        if dtype == "str":
            assert a[name].dtype.kind == "U", name
        else:
            assert a[name].dtype == np.dtype(dtype), name
    assert a["depth_patch"].shape[1:] == (dgo.PATCH_PIXELS, dgo.PATCH_PIXELS)


def test_labels_agree_with_the_outcome_and_the_grasp_records(made):
    _, manifest, a = made
    kinds = {k.value for k in OutcomeKind}
    assert set(a["outcome"]) <= kinds
    assert a["held"].any() and not a["held"].all()  # this seed's scene of parts gives both labels
    np.testing.assert_array_equal(a["held"], a["outcome"] == OutcomeKind.PICKED.value)
    assert not np.any(a["held"] & ~a["executed"]) and not np.any(a["held"] & ~a["held_after_lift"])
    # Attempts that did not start were measured by nobody.
    assert np.all(np.isnan(a["close_force_n"][~a["executed"]]))
    assert set(np.unique(a["collision"])) <= {-1, 0, 1}
    # Every grasp started from the same scene: the executing cycles captured the planning frame.
    assert a["same_frame"].all()
    # Perturbation 0 is the planner's grasp itself; the others moved it within the documented ranges.
    k0 = a["perturb_index"] == 0
    assert np.all(a["perturb_offsets"][k0] == 0)
    lim = np.array([dgo.PERTURB_POSITION_M, dgo.PERTURB_POSITION_M, dgo.PERTURB_ROTATION_RAD, dgo.PERTURB_WIDTH_M])
    assert np.all(np.abs(a["perturb_offsets"][~k0]) <= lim + 1e-6)
    assert manifest["planner"] == "geometric"
    assert manifest["physics"] == {"physics_hz": 480, "solver_iterations": 100}  # the cell's, not the drops' 240
    assert manifest["class_balance"]["held"] == int(a["held"].sum())
    assert manifest["complete"]


def test_same_command_again_makes_nothing_new(made, parts_cell):
    out, manifest, _ = made
    again = run_datagen(_made_spec(parts_cell), out, workers=1, progress=False)
    assert again["runs"][-1]["shards_made"] == 0
    assert again["shards"] == manifest["shards"]


def test_another_planner_in_the_same_directory_is_refused(made, parts_cell):
    out, _, _ = made
    with pytest.raises(ConfigError, match="differs in: planner"):
        run_datagen(_made_spec(parts_cell, planner="learned"), out, workers=1, progress=False)


def test_the_same_seed_gives_identical_arrays(made, parts_cell):
    out, _, a = made
    arrays, meta = make_shard(_made_spec(parts_cell), 0)  # made again from scratch, in this process
    assert meta["fingerprint"] == json.loads((out / "manifest.json").read_text())["fingerprint"]
    for k in ds.OUTCOME_ARRAYS:
        np.testing.assert_array_equal(arrays[k], a[k], err_msg=k)


@pytest.mark.slow
def test_two_worker_processes_give_the_arrays_of_one(tmp_path):
    spec = _spec(scenes=2)
    one, two = tmp_path / "one", tmp_path / "two"
    run_datagen(spec, one, workers=1, progress=False)
    run_datagen(spec, two, workers=2, progress=False)
    a, b = (ds.open_dataset(d).arrays(*ds.OUTCOME_ARRAYS) for d in (one, two))
    for k in ds.OUTCOME_ARRAYS:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# -- the pieces ------------------------------------------------------------------------------------------------

def _grasp() -> Grasp:
    return Grasp(contact=np.array([0.5, 0.0, 0.1]), width=0.04, approach=np.array([0.0, 0.0, -1.0]),
                 baseline=np.array([1.0, 0.0, 0.0]), score=0.7, tile_index=4)


def test_a_perturbation_moves_turns_and_widens_the_grasp_as_asked():
    g = _grasp()
    p, applied = dgo.perturbed(g, np.array([0.004, -0.006, np.pi / 2, 0.01]), max_width=0.1)
    np.testing.assert_allclose(p.center, g.center + [0.004, 0, 0] + [0, 0, 0.006], atol=1e-12)
    np.testing.assert_allclose(p.approach, g.approach)
    # A quarter turn about a = -z takes b = +x to a x b = -y.
    np.testing.assert_allclose(p.baseline, [0.0, -1.0, 0.0], atol=1e-12)
    assert p.width == pytest.approx(0.05) and p.score == g.score and p.tile_index == g.tile_index
    np.testing.assert_allclose(applied, [0.004, -0.006, np.pi / 2, 0.01], atol=1e-7)
    # The width stays within the gripper's opening, and the applied offset says so.
    q, applied = dgo.perturbed(g, np.array([0, 0, 0, 0.01]), max_width=0.045)
    assert q.width == pytest.approx(0.045) and applied[3] == pytest.approx(0.005)


def test_the_local_cloud_is_in_the_grasp_frame_and_has_a_fixed_count():
    g = _grasp()
    pts = np.array([g.center + [0.01, 0, 0], g.center + [0, 0.02, 0], g.center + [0, 0, -0.03], [0.0, 0.0, 0.0]])
    local, mask, n = local_cloud(pts, g, radius=0.05, n=8)
    assert n == 3 and local.shape == (8, 3) and mask.tolist() == [True] * 3 + [False] * 5
    # Grasp frame axes: x = b (+x), y = a x b (-y), z = a (-z).
    np.testing.assert_allclose(local[:3], [[0.01, 0, 0], [0, -0.02, 0], [0, 0, 0.03]], atol=1e-7)
    empty, mask, n = local_cloud(pts[3:], g, radius=0.05, n=8)
    assert n == 0 and not mask.any() and not empty.any()


def test_the_one_grasp_planner_refuses_to_be_built_outside_the_data_set():
    from cell.config import CellConfig

    with pytest.raises(ConfigError, match="outcomes data set's own planner"):
        dgo.next_planner(CellConfig())


def test_the_other_kinds_keep_their_identity_and_their_drop_physics():
    for kind in ("pga", "contacts"):
        d = DatagenSpec(kind=kind).to_dict()
        assert not set(OUTCOME_FIELDS) & set(d)
        assert d["cell"]["sim"]["physics_hz"] == 240
    assert DatagenSpec(kind="outcomes").cell["sim"]["physics_hz"] == 480


def test_command_line_options_of_the_outcomes_kind():
    a = build_parser().parse_args(["outcomes", "--out", "x", "--objects-split", "all", "--planner", "geometric",
                                   "--grasps-per-scene", "4", "--perturb", "2"])
    spec = spec_from_args(a)
    assert (spec.split, spec.planner, spec.grasps_per_scene, spec.perturb, spec.n_points, spec.scenes) == \
        ("all", "geometric", 4, 2, 512, 100)
    a = build_parser().parse_args(["pga", "--out", "x", "--objects-split", "all"])
    with pytest.raises(ConfigError, match="outcomes data set only"):
        spec_from_args(a)
    with pytest.raises(ConfigError, match="captures-per-drop must be 1"):
        _spec(captures_per_drop=2, scenes_per_shard=2)


def test_the_quality_model_trains_on_the_executed_grasps_and_writes_its_card(made, tmp_path):
    from perception.train import load_quality, train
    from perception.weights import load_weights

    out, _, a = made
    (pts, sc), y, _, info = load_quality(out)
    executed = a["executed"].astype(bool)
    assert len(y) == info["samples"] == executed.sum() and info["not_executed"] == (~executed).sum()
    np.testing.assert_array_equal(y, a["held"][executed])
    assert pts.shape == (len(y), 128, 3) and sc.shape == (len(y), 3)
    card = train("quality", str(out), str(out), tmp_path / "q", epochs=2, batch=64, seed=0, progress=False,
                 argv=["quality", "--data", str(out)])
    assert card["network"] == "grasp_quality" and card["train_data"]["samples"] == len(y)
    assert card["command"].startswith("python -m perception.train quality") and len(card["history"]) == 2
    assert "scene_choice" in card["val_metrics"] and "roc_auc" in card["val_metrics"]
    net, meta = load_weights(tmp_path / "q" / "grasp_quality.pt", "grasp_quality")
    assert meta["n_points"] == 128 and meta["radius"] == 0.05
    # The same command again resumes at the end: nothing more to train, the same card.
    again = train("quality", str(out), str(out), tmp_path / "q", epochs=2, batch=64, seed=0, progress=False,
                  argv=["quality", "--data", str(out)])
    assert again["history"] == card["history"]
