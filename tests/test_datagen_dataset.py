"""sim_backend.datagen + perception.dataset: deterministic shards, resume without redoing, corruption detected
and redone, manifest contents, and samples that equal what the run-time planner computes on the same frame."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from cell.errors import ConfigError
from cell.types import PGATile, RGBDFrame
from perception.cloud import bin_only_depth, tile_cloud
from perception.pga_rule import tile_input
from perception import dataset as ds
from sim_backend.datagen import DatagenSpec, fixed_count, replay_scene, run_datagen

pytestmark = pytest.mark.sim


def _spec(kind: str, **kw) -> DatagenSpec:
    base = dict(kind=kind, seed=3, scenes=6, scenes_per_shard=2, objects_min=2, objects_max=5)
    base.update(kw)
    return DatagenSpec(**base)


def _all(directory) -> dict[str, np.ndarray]:
    d = ds.open_dataset(directory)
    names = ds.PGA_ARRAYS if d.kind == "pga" else ds.CONTACT_ARRAYS
    return d.arrays(*names)


def _stat(directory):
    return {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted(directory.glob("shard-*.npz"))}


@pytest.fixture(scope="module")
def pga_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("pga")
    run_datagen(_spec("pga"), out, workers=1, progress=False)
    return out


@pytest.fixture(scope="module")
def contacts_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("contacts")
    run_datagen(_spec("contacts"), out, workers=1, progress=False)
    return out


def test_manifest_holds_counts_balance_split_config_and_version(pga_dir):
    m = json.loads((pga_dir / "manifest.json").read_text())
    assert m["kind"] == "pga" and m["complete"] and m["shards_done"] == m["shards_total"] == 3
    assert m["scenes"] == 6 and m["samples"] == 6 * 60
    a = _all(pga_dir)
    assert m["positive_fraction"] == pytest.approx(a["label"].mean())
    assert m["class_balance"]["positive"] + m["class_balance"]["negative"] == m["samples"]
    assert m["seconds"] > 0 and m["compute_seconds"] > 0 and m["code_version"]
    assert set(m["object_split"]["counts"]) == {"train", "val", "test"}
    full = json.loads((pga_dir / m["object_split"]["file"]).read_text())  # the full lists, beside the manifest
    assert set(full["splits"]) == {"train", "val", "test"} and full["fingerprint"] == m["object_split"]["fingerprint"]
    assert m["seed"] == 3 and m["split"] == "train" and m["config"]["objects_max"] == 5
    assert m["config"]["noise"]["enabled"] is True
    assert set(m["objects_used"]) <= {o["name"] for o in full["splits"]["train"]}
    for e in m["shards"].values():
        assert len(e["sha256"]) == 64 and e["bytes"] == (pga_dir / e["file"]).stat().st_size
        assert {"physics_s", "render_s", "noise_s", "step1_label_s", "storage_s"} <= set(e["timings"])
    assert not list(pga_dir.glob("*.tmp-*"))


def test_pga_tiles_are_the_run_time_inputs_with_the_rule_labels(pga_dir):
    a = _all(pga_dir)
    assert a["tiles"].shape == (360, 32, 32) and a["tiles"].dtype == np.float32
    np.testing.assert_array_equal(a["label"], (a["n_couples"] >= 5).astype(np.uint8))
    assert 0 < a["label"].mean() < 1
    spec = DatagenSpec.from_dict(dict(ds.open_dataset(pga_dir).manifest["config"], scenes=6))
    cap, noisy = replay_scene(spec, 4)
    # the planner's step-1 input: the noisy frame with everything outside the bin replaced by its floor
    net_depth = bin_only_depth(noisy, cap.intrinsics, cap.T_base_camera, spec.cell_config().bin.geometry())
    sel = np.flatnonzero(a["scene_id"] == 4)
    assert len(sel) == 60
    for i in sel[::7]:
        r0, r1, c0, c1 = a["tile_box"][i]
        t = PGATile(int(a["tile_index"][i]), int(r0), int(c0), int(r1), int(c1), 0.0)
        np.testing.assert_array_equal(tile_input(net_depth, t, 32), a["tiles"][i])


def test_same_seed_same_arrays(pga_dir, tmp_path):
    run_datagen(_spec("pga", scenes=2), tmp_path, workers=1, progress=False)
    a, b = _all(pga_dir), _all(tmp_path)
    for k in ds.PGA_ARRAYS:
        np.testing.assert_array_equal(a[k][:120], b[k], err_msg=k)
    run_datagen(_spec("pga", scenes=2, seed=4), tmp_path / "other", workers=1, progress=False)
    assert not np.array_equal(_all(tmp_path / "other")["tiles"], b["tiles"])


def test_resume_makes_only_the_missing_shards_and_leaves_finished_ones_untouched(pga_dir, tmp_path):
    spec = _spec("pga")
    m = run_datagen(spec, tmp_path, workers=1, progress=False, max_new_shards=1)  # "interrupted" after 1 shard
    assert m["shards_done"] == 1 and not m["complete"]
    before = _stat(tmp_path)
    m = run_datagen(spec, tmp_path, workers=1, progress=False)
    assert m["runs"][-1]["shards_made"] == 2 and m["complete"]
    after = _stat(tmp_path)
    assert after["shard-00000.npz"] == before["shard-00000.npz"]
    m = run_datagen(spec, tmp_path, workers=1, progress=False)  # nothing left to do
    assert m["runs"][-1]["shards_made"] == 0 and _stat(tmp_path) == after
    a, b = _all(pga_dir), _all(tmp_path)
    for k in ds.PGA_ARRAYS:
        np.testing.assert_array_equal(a[k], b[k])
    # extending: more scenes, the finished shards stay
    m = run_datagen(_spec("pga", scenes=8), tmp_path, workers=1, progress=False)
    assert m["runs"][-1]["shards_made"] == 1 and m["scenes"] == 8
    assert {k: v for k, v in _stat(tmp_path).items() if k != "shard-00003.npz"} == after


def test_corrupted_and_half_written_shards_are_detected_and_redone(pga_dir, tmp_path):
    spec = _spec("pga")
    run_datagen(spec, tmp_path, workers=1, progress=False)
    good = _stat(tmp_path)
    p1 = tmp_path / "shard-00001.npz"
    raw = bytearray(p1.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    p1.write_bytes(bytes(raw))
    with pytest.raises(ds.DatasetError, match="checksum"):
        ds.open_dataset(tmp_path).load(1)
    with pytest.raises(ds.DatasetError):  # without the manifest's checksum the zip CRC still catches it
        ds.read_shard_file(p1)
    # a stop in the middle of writing: a truncated shard and a temporary file
    p2 = tmp_path / "shard-00002.npz"
    p2.write_bytes(p2.read_bytes()[:1000])
    (tmp_path / "shard-00002.npz.tmp-4242").write_bytes(b"partial")
    m = run_datagen(spec, tmp_path, workers=1, progress=False)
    assert sorted(m["runs"][-1]["shards_redone"]) == [1, 2] and m["runs"][-1]["shards_made"] == 2
    now = _stat(tmp_path)
    assert now["shard-00000.npz"] == good["shard-00000.npz"]
    assert not list(tmp_path.glob("*.tmp-*"))
    a, b = _all(pga_dir), _all(tmp_path)
    for k in ds.PGA_ARRAYS:
        np.testing.assert_array_equal(a[k], b[k])


def test_a_shard_whose_manifest_entry_was_lost_is_adopted_not_redone(tmp_path):
    spec = _spec("pga", scenes=4)
    run_datagen(spec, tmp_path, workers=1, progress=False)
    before = _stat(tmp_path)
    m = json.loads((tmp_path / "manifest.json").read_text())
    del m["shards"]["1"]  # the stop fell between the shard's rename and the manifest's update
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    m = run_datagen(spec, tmp_path, workers=1, progress=False)
    assert m["runs"][-1]["shards_made"] == 0 and m["complete"] and _stat(tmp_path) == before


def test_another_configuration_in_the_same_directory_is_refused(pga_dir):
    with pytest.raises(ConfigError, match="collision_checks"):
        run_datagen(_spec("pga", collision_checks=False), pga_dir, workers=1, progress=False)


def test_a_data_set_made_under_an_older_config_is_extended_with_its_own_recorded_config(tmp_path):
    from cell.config import CellConfig

    # As if made before the real-device options existed: those fields absent, another model path, another
    # run-time section. None of it shapes the data, so extending goes on, with the recorded configuration.
    cell = CellConfig().model_dump(mode="json")
    for f in ("preset", "fps", "serial"):
        cell["camera"].pop(f)
    cell["perception"].pop("max_candidates")  # added later, at its default now
    cell.pop("safety")
    old_spec = _spec("pga", scenes=2, cell=cell)
    run_datagen(old_spec, tmp_path, workers=1, progress=False)
    before = _stat(tmp_path)
    today = CellConfig().with_overrides(perception={"contact_model": "elsewhere.pt"}, cycle={"tick_hz": 50.0})
    m = run_datagen(_spec("pga", scenes=4, cell=today.model_dump(mode="json")), tmp_path, workers=1,
                    progress=False)
    assert m["fingerprint"] == old_spec.fingerprint() and m["scenes"] == 4 and m["complete"]
    assert {k: v for k, v in _stat(tmp_path).items() if k in before} == before
    # A field that shapes the data still refuses, and is named.
    wider = CellConfig().with_overrides(gripper={"max_width": 0.12}).model_dump(mode="json")
    with pytest.raises(ConfigError, match="cell.gripper.max_width"):
        run_datagen(_spec("pga", scenes=4, cell=wider), tmp_path, workers=1, progress=False)
    # So does a field added later but set away from its default.
    fewer = CellConfig().with_overrides(perception={"max_candidates": 10}).model_dump(mode="json")
    with pytest.raises(ConfigError, match="cell.perception.max_candidates"):
        run_datagen(_spec("pga", scenes=4, cell=fewer), tmp_path, workers=1, progress=False)


def test_reader_refuses_a_directory_without_manifest(tmp_path):
    with pytest.raises(ds.DatasetError, match="manifest"):
        ds.open_dataset(tmp_path)


def test_fixed_count_samples_farthest_points_or_repeats():
    rng = np.random.default_rng(0)
    P = rng.random((500, 3)).astype(np.float32)
    idx, mask = fixed_count(P, 128)
    assert len(np.unique(idx)) == 128 and mask.all()
    idx, mask = fixed_count(P[:100], 128)
    np.testing.assert_array_equal(idx[:100], np.arange(100))
    np.testing.assert_array_equal(idx[100:], np.arange(28))
    assert mask.sum() == 100 and mask[:100].all()


def test_contact_clouds_are_the_planners_tile_clouds_labelled_by_eq5(contacts_dir):
    a = _all(contacts_dir)
    m = ds.open_dataset(contacts_dir).manifest
    C = a["points"].shape[0]
    assert C == m["samples"] and 6 <= C <= 12 and a["points"].shape[1:] == (2048, 3)
    mask = a["mask"]
    assert m["positive_fraction"] == pytest.approx(a["labels"][mask].mean())
    assert 0.0 < m["positive_fraction"] < 0.5
    pos = a["labels"] > 0
    assert np.all(a["widths"][pos] > 0) and np.all(a["widths"][~pos] == 0)
    assert np.all(a["width_class"][~pos] == -1) and np.all((a["width_class"][pos] >= 0) & (a["width_class"][pos] <= 9))
    np.testing.assert_array_equal(a["n_real"], mask.sum(axis=1))
    for i in range(C):
        P = a["points"][i][mask[i]]
        np.testing.assert_allclose(P.mean(axis=0), a["centroid"][i], atol=1e-5)
        np.testing.assert_allclose(a["points_local"][i] * ds.CLOUD_NORM_SCALE + a["centroid"][i], a["points"][i],
                                   atol=1e-5)
    # the first cloud of scene 2 equals tile_cloud on the replayed noisy frame, sampled the same way
    spec = DatagenSpec.from_dict(dict(m["config"], scenes=6))
    cap, noisy = replay_scene(spec, 2)
    i = int(np.flatnonzero(a["scene_id"] == 2)[0])
    r0, r1, c0, c1 = (int(v) for v in a["tile_box"][i])
    frame = RGBDFrame(cap.color, noisy, cap.intrinsics, cap.T_base_camera, 0.0)
    tc = tile_cloud(frame, PGATile(int(a["tile_index"][i]), r0, c0, r1, c1, 0.0), spec.cell_config().bin.geometry(),
                    spec.cell_config().perception)
    idx, _ = fixed_count(tc.points, 2048)
    np.testing.assert_array_equal(tc.points[idx], a["points"][i])
    np.testing.assert_array_equal(cap.segmentation.reshape(-1)[tc.pixel[idx]], a["point_object"][i])


def test_without_collision_checks_labels_only_gain_positives(contacts_dir, tmp_path):
    run_datagen(_spec("contacts", collision_checks=False), tmp_path, workers=1, progress=False)
    a, b = _all(contacts_dir), _all(tmp_path)
    np.testing.assert_array_equal(a["points"], b["points"])
    assert np.all(b["labels"] >= a["labels"])
    assert b["labels"].sum() > a["labels"].sum()


def test_atomic_write_leaves_old_or_new(tmp_path):
    p = tmp_path / "f.bin"
    ds.atomic_write(p, b"old")
    ds.atomic_write(p, b"new")
    assert p.read_bytes() == b"new" and os.listdir(tmp_path) == ["f.bin"]
