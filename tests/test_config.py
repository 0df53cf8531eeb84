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


def test_the_planners_baseline_window_is_the_papers_narrowed_by_the_tilt_limit():
    p = CellConfig().perception
    assert p.grasp_baseline_window() == (70.0, 110.0)
    assert p.model_copy(update={"max_baseline_tilt_deg": 90.0}).grasp_baseline_window() == (60.0, 120.0)
    assert parse_config({"perception": {"baseline_angle_min_deg": 89.0, "max_baseline_tilt_deg": 2.0}}) \
        .perception.grasp_baseline_window() == (89.0, 92.0)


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


# ---- Real device types registered by gripper.model ------------------------------------------------------------


class _FakeGripper:
    """A driver registered by the test: records what make_gripper built it from."""

    def __init__(self, cfg, arm):
        self.cfg, self.arm = cfg, arm


@pytest.fixture
def fake_gripper_type():
    from cell.devices import GRIPPERS, register_gripper

    register_gripper("fake_2f50", stroke=0.050, label="Fake 2F-50")(_FakeGripper)
    try:
        yield "fake_2f50"
    finally:
        GRIPPERS.pop("fake_2f50", None)


def test_a_registered_gripper_type_loads_from_the_config_and_is_built_by_make_gripper(fake_gripper_type, tmp_path):
    from cell.real import make_gripper

    f = tmp_path / "cell.toml"
    f.write_text(f'backend = "real"\n[gripper]\nmodel = "{fake_gripper_type}"\nmax_width = 0.05\n')
    cfg = load_config(f)
    arm = object()
    g = make_gripper(cfg, arm)
    assert isinstance(g, _FakeGripper) and g.arm is arm and g.cfg.gripper.model == fake_gripper_type
    # Its stroke is checked as a built-in's is.
    wide = cfg.with_overrides(gripper={"max_width": 0.06})
    with pytest.raises(ConfigError, match=r"wider than the Fake 2F-50's 0.050 m stroke"):
        make_gripper(wide, arm)


def test_an_unregistered_gripper_model_is_refused_listing_the_registered_ones(fake_gripper_type):
    with pytest.raises(ConfigError) as err:
        parse_config({"gripper": {"model": "acme_9000"}})
    msg = str(err.value)
    assert "gripper.model" in msg and "'acme_9000'" in msg
    for name in ("onrobot_rg2", "onrobot_rg6", "robotiq_2f85", "robotiq_2f140", "digital_io", fake_gripper_type):
        assert name in msg


def test_the_sim_gripper_has_no_real_driver_and_the_message_lists_the_drivers():
    from cell.real import make_gripper

    with pytest.raises(ConfigError, match="gripper.model 'sim' has no real driver; choose onrobot_rg2, "
                                          "onrobot_rg6, robotiq_2f85, robotiq_2f140 or digital_io"):
        make_gripper(parse_config({"backend": "real"}), arm=None)


def test_importing_the_real_package_and_its_drivers_imports_no_sdk():
    code = ("import sys, cell.real; from cell.devices import CAMERAS, GRIPPERS, gripper_models; gripper_models(); "
            "assert 'realsense' in CAMERAS and 'robotiq_2f85' in GRIPPERS; "
            "print([m for m in ('pyrealsense2', 'rtde_control', 'rtde_receive', 'pymodbus') if m in sys.modules])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         cwd=Path(__file__).resolve().parents[1])
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


# ---- --set section.field=value ---------------------------------------------------------------------------------


def test_overrides_are_toml_values_checked_against_the_schema():
    from cell.config import apply_overrides, parse_overrides

    cfg = apply_overrides(CellConfig(), parse_overrides([
        "sim.physics_hz=960", "cycle.max_cycles=3", "gripper.model=robotiq_2f85", 'logging.level="debug"',
        "camera.depth_noise=false", "bin.center=[0.6, 0.1, 0.0]", "robot.calibration.delta_d=[0.001,0,0,0,0,0]",
        "gripper.max_width=0.085"]))
    assert cfg.sim.physics_hz == 960 and cfg.cycle.max_cycles == 3 and cfg.gripper.model == "robotiq_2f85"
    assert cfg.logging.level == "debug" and cfg.camera.depth_noise is False
    assert cfg.bin.center == (0.6, 0.1, 0.0) and cfg.robot.calibration.delta_d[0] == 0.001


@pytest.mark.parametrize("text, needle", [
    ("sim.nope=1", "unknown field sim.nope; fields of [sim] are objects, seed,"),
    ("nope=1", "unknown field nope; fields of the top level are backend, robot,"),
    ("robot.calibration.x=1", "unknown field robot.calibration.x; fields of [robot.calibration] are delta_a,"),
    ("sim=1", "sim is a section, not a field"),
    ("sim.seed.x=1", "sim.seed is a field, not a section"),
    ("sim.objects", "is not KEY=VALUE"),
    ("sim.seed=[1", "is not a TOML value"),
])
def test_a_bad_override_names_the_key_and_the_fix(text, needle):
    from cell.config import parse_override

    with pytest.raises(ConfigError) as err:
        parse_override(text)
    assert needle in str(err.value)


def test_a_bad_override_value_gets_the_fields_own_error():
    from cell.config import apply_overrides, parse_overrides

    with pytest.raises(ConfigError, match=r"sim.physics_hz: Input should be a valid integer") as err:
        apply_overrides(CellConfig(), parse_overrides(["sim.physics_hz=fast"]))
    assert "'fast'" in str(err.value)
    with pytest.raises(ConfigError, match=r"gripper.force: Input should be less than or equal to 200"):
        apply_overrides(CellConfig(), parse_overrides(["gripper.force=500"]))
