"""What datagen prints and keeps: a progress label that does not repeat itself, the finished bar drawn once,
and a manifest whose size follows the data set, not the object catalogue."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sim_backend.datagen import OBJECT_SPLIT_FILE, main, progress_label


def test_progress_label_names_the_kind_once():
    assert progress_label("pga", Path("data/pga")) == "pga"
    assert progress_label("contacts", Path("data/contacts-val")) == "contacts -> contacts-val"


@pytest.mark.sim
@pytest.mark.slow
def test_one_final_bar_and_a_small_manifest(tmp_path, capsys):
    out = tmp_path / "pga"
    assert main(["pga", "--out", str(out), "--scenes", "2", "--scenes-per-shard", "1", "--workers", "1",
                 "--objects-max", "2"]) == 0
    err = capsys.readouterr().err
    frames = [f for f in err.replace("\r", "\n").splitlines() if "scene" in f and "|" in f]
    assert sum("100%" in f for f in frames) == 1, frames
    assert not any("pga pga" in f for f in frames)
    m = json.loads((out / "manifest.json").read_text())
    assert m["scenes"] == 2
    assert (out / "manifest.json").stat().st_size < 20_000
    full = json.loads((out / OBJECT_SPLIT_FILE).read_text())
    assert full["fingerprint"] == m["object_split"]["fingerprint"]
    from sim_backend.splits import split_from_manifest

    assert split_from_manifest(full).fingerprint() == m["object_split"]["fingerprint"]
    # Resuming reads the compact manifest and finds the data set finished.
    assert main(["pga", "--out", str(out), "--scenes", "2", "--scenes-per-shard", "1", "--workers", "1",
                 "--objects-max", "2", "--quiet"]) == 0
