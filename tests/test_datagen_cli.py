"""The commands: datagen (local worker processes and Ray give the arrays of the in-process path), pictures,
and the throughput benchmark."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from perception import dataset as ds
from sim_backend.datagen import DatagenSpec, main, run_datagen

pytestmark = pytest.mark.sim

ARGS = ["--scenes", "4", "--seed", "5", "--objects-min", "2", "--objects-max", "4", "--scenes-per-shard", "2"]


def _spec(kind: str) -> DatagenSpec:
    return DatagenSpec(kind=kind, seed=5, scenes=4, scenes_per_shard=2, objects_min=2, objects_max=4)


def _run(*args, timeout=240):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=timeout)


def _arrays(directory, kind):
    names = ds.PGA_ARRAYS if kind == "pga" else ds.CONTACT_ARRAYS
    return ds.open_dataset(directory).arrays(*names)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The in-process result of the same data sets."""
    out = {}
    for kind in ("pga", "contacts"):
        d = tmp_path_factory.mktemp(f"ref-{kind}")
        run_datagen(_spec(kind), d, workers=1, progress=False)
        out[kind] = _arrays(d, kind)
    return out


@pytest.mark.slow
def test_cli_with_two_worker_processes_then_pictures(reference, tmp_path):
    out = tmp_path / "contacts"
    r = _run("-m", "sim_backend.datagen", "contacts", "--out", str(out), "--workers", "2", *ARGS)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "positive fraction" in r.stdout and "scene/s" in r.stderr  # summary line, tqdm rate
    m = json.loads((out / "manifest.json").read_text())
    for key in ("scenes", "samples", "positive_fraction", "seconds", "object_split"):
        assert key in m
    assert m["runs"][-1]["workers"] == 2 and m["scenes"] == 4
    got = _arrays(out, "contacts")
    for k in ds.CONTACT_ARRAYS:
        np.testing.assert_array_equal(got[k], reference["contacts"][k], err_msg=k)
    pics = tmp_path / "png"
    r = _run("-m", "sim_backend.datagen_pictures", str(out), "--out", str(pics), "-n", "2")
    assert r.returncode == 0, r.stderr[-3000:]
    files = sorted(pics.glob("contacts_*.png"))
    assert len(files) == 2 and all(f.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for f in files)


def test_pga_pictures_replay_the_scene(tmp_path, capsys):
    from sim_backend.datagen_pictures import main as pictures

    assert main(["pga", "--out", str(tmp_path / "pga"), "--workers", "1", "--quiet", *ARGS[:2], "--scenes", "2",
                 *ARGS[4:]]) == 0
    assert pictures([str(tmp_path / "pga"), "--out", str(tmp_path / "png"), "-n", "2"]) == 0
    err = capsys.readouterr().err
    assert "differs" not in err
    assert len(list((tmp_path / "png").glob("pga_*.png"))) == 2


def test_cli_refuses_the_unimplemented_pga_model_and_bad_options(tmp_path, capsys):
    assert main(["contacts", "--out", str(tmp_path), "--pga-model", "net.pt", "--scenes", "1"]) == 2
    assert "not implemented yet" in capsys.readouterr().err
    assert main(["pga", "--out", str(tmp_path), "--objects-min", "5", "--objects-max", "2"]) == 2
    assert "objects-min" in capsys.readouterr().err


@pytest.mark.slow
def test_ray_on_a_local_instance_gives_the_same_arrays(reference, tmp_path):
    pytest.importorskip("ray")
    m = run_datagen(_spec("pga"), tmp_path, workers=1, ray_address="local", progress=False)
    assert m["complete"] and m["runs"][-1]["ray"] == "local"
    got = _arrays(tmp_path, "pga")
    for k in ds.PGA_ARRAYS:
        np.testing.assert_array_equal(got[k], reference["pga"][k], err_msg=k)


def test_benchmark_prints_its_figures(tmp_path, capsys):
    from sim_backend.datagen_bench import main as bench

    j = tmp_path / "bench.json"
    assert bench(["--scenes", "1", "--warmup", "0", "--workers", "0", "--objects-max", "3", "--json", str(j)]) == 0
    out = capsys.readouterr().out
    assert "labelled PGA clouds/h" in out and "labelled tiles/h" in out and "physics" in out
    data = json.loads(j.read_text())
    assert data["breakdown"]["per_core"]["clouds_per_hour"] > 0
