"""Config validation and the command line's handling of bad input: a clear message, never a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from cell.config import CellConfig, load_config, parse_config
from cell.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def test_defaults_are_the_papers():
    c = CellConfig()
    assert c.perception.top_k == 2
    assert c.perception.min_couples == 5
    assert c.perception.tiles_x * c.perception.tiles_y == 60
    assert (c.perception.baseline_angle_min_deg, c.perception.baseline_angle_max_deg) == (60.0, 120.0)
    assert c.perception.free_radius == pytest.approx(0.03)
    assert c.perception.score_threshold == 0.5
    assert 0.085 <= c.gripper.max_width <= 0.110


def test_bad_value_names_the_field():
    with pytest.raises(ConfigError) as e:
        parse_config({"gripper": {"max_width": -0.1}})
    assert "gripper.max_width" in str(e.value)


def test_unknown_field_is_rejected_with_a_hint():
    with pytest.raises(ConfigError) as e:
        parse_config({"perception": {"top_kk": 3}})
    assert "perception.top_kk" in str(e.value) and "unknown field" in str(e.value)


def test_cross_field_rule_tile_must_exceed_opening():
    with pytest.raises(ConfigError) as e:
        parse_config({"perception": {"tile_size": 0.05}})
    assert "tile_size" in str(e.value)


def test_home_outside_joint_limits_is_rejected():
    with pytest.raises(ConfigError) as e:
        parse_config({"motion": {"home_joints": [0, 0, 4.0, 0, 0, 0]}})
    assert "home_joints" in str(e.value)


def test_toml_file_round_trip_and_syntax_error(tmp_path):
    good = tmp_path / "cell.toml"
    good.write_text('[sim]\nobjects = 7\nseed = 3\n[gripper]\nmax_width = 0.085\n')
    c = load_config(good)
    assert (c.sim.objects, c.sim.seed, c.gripper.max_width) == (7, 3, 0.085)
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim\nobjects = 7\n")
    with pytest.raises(ConfigError) as e:
        load_config(bad)
    assert "not valid TOML" in str(e.value)
    with pytest.raises(ConfigError) as e:
        load_config(tmp_path / "missing.toml")
    assert "does not exist" in str(e.value)


def test_example_config_in_repo_is_valid():
    c = load_config(ROOT / "cell.example.toml")
    assert c.backend == "sim"


def test_real_example_config_is_valid_and_real():
    c = load_config(ROOT / "cell.real.example.toml")
    assert c.backend == "real" and c.gripper.model == "onrobot_rg2" and c.camera.serial


def _run_cli(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "cell.run", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


@pytest.mark.parametrize("args, needle", [
    (("--backend", "mars"), "unknown backend 'mars'"),
    (("--backend", "sim", "--objects", "-3"), "sim.objects"),
])
def test_cli_bad_input_gives_a_message_not_a_traceback(args, needle, tmp_path):
    r = _run_cli(*args, "--log-dir", str(tmp_path))
    assert r.returncode == 2
    assert needle in r.stderr
    assert "Traceback" not in r.stderr


def test_cli_bad_config_file(tmp_path):
    bad = tmp_path / "cell.toml"
    bad.write_text("[camera]\nwidth = 333\n")
    r = _run_cli("--config", str(bad), "--log-dir", str(tmp_path))
    assert r.returncode == 2
    assert "camera.width" in r.stderr and "Traceback" not in r.stderr
