"""Paths in a config file are relative to the file; weights errors name the config field and a fix that
works (git only for a file of the repository); the example config gives the real check and names the model
fields; the reference lists every field."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from cell.config import PATH_FIELDS, CellConfig, load_config
from perception.weights import ROOT, WeightsError, load_weights
from planning.learned import model_path


def test_model_paths_are_relative_to_the_config_file(tmp_path, monkeypatch):
    cfg_dir = tmp_path / "cellpc"
    cfg_dir.mkdir()
    (cfg_dir / "cell.toml").write_text('[perception]\npga_model = "w.pt"\ncontact_model = "nets/c.pt"\n'
                                       '[logging]\ndirectory = "runs"\n')
    monkeypatch.chdir(tmp_path)  # started from elsewhere: the file's folder counts, not the current one
    c = load_config(cfg_dir / "cell.toml")
    assert model_path(c.perception.pga_model) == cfg_dir / "w.pt"
    assert model_path(c.perception.contact_model) == cfg_dir / "nets" / "c.pt"
    assert Path(c.logging.directory) == cfg_dir / "runs"
    # The defaults (not in the file) still name the shipped weights.
    d = load_config(None)
    assert model_path(d.perception.pga_model) == ROOT / "perception" / "models" / "pgas_net.pt"
    assert {f"{a}.{b}" for a, b in PATH_FIELDS} >= {"perception.pga_model", "perception.contact_model"}


def test_missing_weights_outside_the_repository_suggest_no_git(tmp_path):
    with pytest.raises(WeightsError) as e:
        load_weights(tmp_path / "w.pt", "pgas_net", field="perception.pga_model")
    msg = str(e.value)
    assert "git" not in msg and "perception.pga_model" in msg and str(tmp_path / "w.pt") in msg
    assert "relative to that file" in msg


def test_missing_weights_inside_the_repository_suggest_the_checkout_of_that_path():
    if not (ROOT / ".git").exists():
        pytest.fail("the tests run from a git checkout of the project")
    missing = ROOT / "perception" / "models" / "no-such-weights.pt"
    with pytest.raises(WeightsError) as e:
        load_weights(missing, "pgas_net")
    assert "git checkout -- perception/models/no-such-weights.pt" in str(e.value)


def test_a_file_that_is_not_weights_names_the_field_not_pytorch_internals(tmp_path):
    bad = tmp_path / "notes.pt"
    bad.write_text("these are my notes, not weights\n")
    with pytest.raises(WeightsError) as e:
        load_weights(bad, "o_pointnet", field="perception.contact_model")
    msg = str(e.value)
    assert "perception.contact_model" in msg and "not readable as a weights file" in msg
    assert "python -m perception.train contacts" in msg
    assert "Please file an issue" not in msg and "Unsupported operand" not in msg and len(msg) < 600


def test_example_config_gives_the_real_check_and_names_the_model_fields():
    root = Path(__file__).resolve().parents[1]
    text = (root / "cell.example.toml").read_text()
    assert "--max-cycles 0" not in text and "--dry-run" in text
    for f in ("pga_model", "contact_model"):
        assert re.search(rf"^#? ?{f} = ", text, re.M), f
    # The example no longer claims to list every field; the reference does, and lists them all.
    ref = (root / "docs" / "config.md").read_text()
    inst = CellConfig()
    for name, field in CellConfig.model_fields.items():
        sub = getattr(inst, name)
        if hasattr(type(sub), "model_fields"):
            assert f"## [{name}]" in ref, name
            section = ref.split(f"## [{name}]", 1)[1].split("\n## ", 1)[0]
            for k in type(sub).model_fields:
                assert f"| `{k}` |" in section, f"{name}.{k}"
        else:
            assert f"| `{name}` |" in ref, name


def test_the_configuration_reference_is_the_generated_one():
    from cell.config_doc import reference

    root = Path(__file__).resolve().parents[1]
    assert (root / "docs" / "config.md").read_text() == reference(), \
        "docs/config.md is stale: python -m cell.config_doc > docs/config.md"
