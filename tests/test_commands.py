"""The ``binpick`` command and what every command's command line shares: help text with defaults on every
option, one flag name per thing, one error style (``error: ...``, exit 2), the bench's progress bar and input
checks, the drawn tree."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent / "binpick"


def parsers() -> dict[str, argparse.ArgumentParser]:
    import cell.calibrate
    import cell.live_bench
    import cell.postmortem
    import cell.run
    import cell.soak
    import perception.evaluate
    import perception.train
    import sim_backend.latency
    import sim_backend.bench
    import sim_backend.datagen

    return {
        "run": cell.run.build_parser(), "soak": cell.soak.build_parser(), "bench": sim_backend.bench.build_parser(),
        "datagen": sim_backend.datagen.build_parser(), "train": perception.train.build_parser(),
        "evaluate": perception.evaluate.build_parser(), "evaluate datasize": perception.evaluate.datasize_parser(),
        "calibrate": cell.calibrate.build_parser(), "postmortem": cell.postmortem.build_parser(),
        "latency": sim_backend.latency.build_parser(), "live_bench": cell.live_bench.build_parser(),
    }


@pytest.mark.parametrize("name", list(parsers()))
def test_every_option_has_help_and_shows_its_default(name):
    p = parsers()[name]
    fmt = p._get_formatter()
    for action in p._actions:
        if isinstance(action, argparse._HelpAction) or action.help == argparse.SUPPRESS:
            continue
        flag = "/".join(action.option_strings) or action.dest
        assert action.help and len(action.help) > 8, f"{name} {flag}: no help text"
        shown = fmt._get_help_string(action) % {**vars(action), "default": action.default}
        if action.option_strings and not action.required:
            assert "default" in shown.lower(), f"{name} {flag}: help shows no default: {shown!r}"
    # The description is whole sentences, not a line cut in two.
    assert p.description and p.description.rstrip()[-1] in ".)`", f"{name}: {p.description!r}"


def test_the_same_flag_name_for_the_same_thing():
    ps = parsers()
    for name in ("datagen", "train", "bench", "run", "soak"):
        assert "--quiet" in ps[name]._option_string_actions, name
    # The old name still works, with a warning, and sets the same option.
    a = ps["train"].parse_args(["pga", "--data", "d", "--out", "o", "--no-progress"])
    assert a.quiet is True
    assert "--no-progress" not in ps["train"].format_help()
    # The live view: the same flag on the run and the soak, off by default, 127.0.0.1:8765 when given bare.
    for name in ("run", "soak"):
        p = ps[name]
        extra = ["--cycles", "1"] if name == "soak" else []
        assert p.parse_args(extra).live is None
        assert p.parse_args([*extra, "--live"]).live == "127.0.0.1:8765"
        assert p.parse_args([*extra, "--live", "0.0.0.0:9000"]).live == "0.0.0.0:9000"


def test_binpick_version_help_and_subcommand_help():
    out = subprocess.run([str(BIN), "--version"], capture_output=True, text=True, timeout=60)
    from importlib.metadata import version

    assert out.returncode == 0 and out.stdout.strip() == f"binpick {version('binpick')}"
    out = subprocess.run([str(BIN), "--help"], capture_output=True, text=True, timeout=60)
    from cell.cli import COMMANDS

    assert out.returncode == 0
    assert set(COMMANDS) == {"sim", "run", "bench", "postmortem", "datagen", "train", "evaluate", "calibrate", "soak",
                             "latency"}
    for name in COMMANDS:
        assert f"  {name} " in out.stdout
    out = subprocess.run([str(BIN), "bench", "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.startswith("usage: binpick bench")
    assert "success rate" in out.stdout and "collision-free" in out.stdout
    out = subprocess.run([str(BIN), "nosuch"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and out.stderr.startswith("error: unknown command 'nosuch'")


@pytest.mark.parametrize("argv, flag", [
    (["bench", "--objects", "-1"], "--objects"), (["bench", "--rounds", "0"], "--rounds"),
    (["bench", "--workers", "0"], "--workers"), (["latency", "--frames", "0"], "--frames"),
    (["datagen", "pga", "--out", "x", "--scenes", "0"], "--scenes"),
    (["train", "pga", "--data", "d", "--out", "o", "--epochs", "0"], "--epochs"),
    (["bench", "--objects", "ten"], "--objects"),
])
def test_bad_numbers_are_refused_naming_the_flag(argv, flag, capsys):
    from cell.cli import main

    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2
    assert err.startswith("error: ") and flag in err and f"binpick {argv[0]} --help" in err
    assert "Traceback" not in err


def test_python_m_keeps_working_and_names_itself():
    out = subprocess.run([sys.executable, "-m", "sim_backend.bench", "--rounds", "0"], capture_output=True,
                         text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 2 and "python -m sim_backend.bench --help" in out.stderr


def test_run_real_without_a_config_asks_for_one(capsys):
    from cell.run import main

    assert main(["--backend", "real"]) == 2
    err = capsys.readouterr().err
    assert "--backend real needs the cell's config file" in err and "--config" in err
    assert "gripper.model" not in err


def test_show_tree_prints_py_trees_drawing_and_exits(capsys):
    import py_trees

    from cell.config import load_config
    from cell.run import draw_tree, main

    assert main(["--show-tree"]) == 0
    out = capsys.readouterr().out
    assert out.strip() == draw_tree(load_config(None)).strip()
    # py_trees' own drawing: its symbols for a sequence with memory and a behaviour, every node named once.
    sym = py_trees.display.unicode_symbols
    assert f"{sym['sequence_with_memory']} Pick cycle" in out and f"{sym['behaviour']} Capture" in out
    for node in ("Robot healthy", "Find PGAs", "Try candidates", "Back off", "Delivered"):
        assert out.count(f" {node}\n") == 1, node


def _fake_round(setting, i):
    from sim_backend.bench import AttemptRow, RoundRow

    a = AttemptRow(i, 1, setting.seed + i, setting.objects - 1, "picked", True, False, "", 1.0, 2.0,
                   0.01, 0.0, 0.2, 0.1, 0.31)
    return RoundRow(i, setting.seed + i, setting.objects, 1, 1, 1, 1 / setting.objects, "x", 1.0, 2.0, (a,))


def test_bench_shows_a_progress_bar_with_eta(tmp_path, monkeypatch, capsys):
    import sim_backend.bench as bench

    monkeypatch.setattr(bench, "run_round", _fake_round)
    assert bench.main(["--rounds", "3", "--objects", "2", "--out", str(tmp_path)]) == 0
    err = capsys.readouterr().err
    assert "3/3" in err and "round" in err and "<" in err  # tqdm: n/total, unit, elapsed<remaining
    assert err.count("3/3") == 1
    assert bench.main(["--rounds", "2", "--objects", "2", "--out", str(tmp_path), "--quiet"]) == 0
    assert "2/2" not in capsys.readouterr().err


def test_two_benches_started_in_the_same_second_get_a_folder_each(tmp_path, monkeypatch):
    import datetime as dt

    import sim_backend.bench as bench

    class Frozen(dt.datetime):
        @classmethod
        def now(cls, tz=None):
            return dt.datetime(2026, 1, 2, 3, 4, 5, tzinfo=tz)

    monkeypatch.setattr(bench, "run_round", _fake_round)
    monkeypatch.setattr(bench, "datetime", Frozen)
    for _ in range(2):
        assert bench.main(["--rounds", "1", "--objects", "2", "--out", str(tmp_path), "--quiet"]) == 0
    folders = sorted(p.name for p in tmp_path.iterdir() if p.is_dir())
    assert folders == ["20260102-030405-learned-2obj", "20260102-030405-learned-2obj-2"]


def test_bench_plot_time_axis_from_zero_without_unused_stages(tmp_path):
    import sim_backend.bench as bench

    setting = bench.BenchSetting(planner="x", objects=2, rounds=2, seed=0)
    drawn = bench._plots(tmp_path, [_fake_round(setting, i) for i in range(2)])
    assert drawn["stages"] == ["contacts_s", "grasps_s", "total_s"]  # pga_s is 0 in every attempt
    assert drawn["time_axis"][0] == 0.0
    assert (tmp_path / "plots.png").is_file()


@pytest.mark.sim
def test_bench_failed_start_leaves_no_result_folder(tmp_path, capsys):
    import sim_backend.bench as bench

    out = tmp_path / "res"
    assert bench.main(["--planner", "nosuch", "--rounds", "1", "--objects", "2", "--out", str(out)]) == 2
    assert "unknown planner" in capsys.readouterr().err
    assert not out.exists() or not any(out.iterdir())
    # A folder that already held results keeps them.
    (out / "old").mkdir(parents=True)
    (out / "old" / "setting.json").write_text(json.dumps({}))
    assert bench.main(["--planner", "nosuch", "--rounds", "1", "--objects", "2", "--out", str(out)]) == 2
    assert [p.name for p in out.iterdir()] == ["old"]


# ---- --set section.field=value on every command that takes a config -------------------------------------------


def test_set_in_cell_run_after_the_config_file_and_before_the_flags(tmp_path):
    from cell.run import build_config, parse_args

    f = tmp_path / "cell.toml"
    f.write_text("[sim]\nphysics_hz = 480\nobjects = 7\n")
    cfg = build_config(parse_args(["--config", str(f), "--set", "sim.physics_hz=960", "--set", "cycle.max_cycles=3",
                                   "--set", "gripper.model=robotiq_2f85", "--set", "gripper.max_width=0.085"]))
    assert cfg.sim.physics_hz == 960 and cfg.cycle.max_cycles == 3 and cfg.gripper.model == "robotiq_2f85"
    assert cfg.sim.objects == 7  # the file's, untouched
    # A flag given wins over a --set of its field.
    assert build_config(parse_args(["--set", "sim.objects=2", "--objects", "5"])).sim.objects == 5


@pytest.mark.parametrize("flag, setting, key", [
    (["--objects", "3"], "sim.objects=3", "sim.objects"),
    (["--seed", "11"], "sim.seed=11", "sim.seed"),
    (["--max-cycles", "4"], "cycle.max_cycles=4", "cycle.max_cycles"),
    (["--no-depth-noise"], "camera.depth_noise=false", "camera.depth_noise"),
    (["--backend", "sim"], 'backend="sim"', "backend"),
])
def test_a_run_flag_and_a_set_of_its_field_agree(flag, setting, key):
    from cell.run import build_config, parse_args

    def field(cfg):
        node = cfg
        for part in key.split("."):
            node = getattr(node, part)
        return node

    by_flag = build_config(parse_args(flag))
    by_set = build_config(parse_args(["--set", setting]))
    assert field(by_flag) == field(by_set) and by_flag == by_set
    assert field(by_flag) != field(build_config(parse_args([]))) or key == "backend"


def test_set_backend_real_without_a_config_asks_for_one_as_the_flag_does(capsys):
    from cell.run import main

    assert main(["--set", "backend=real"]) == 2
    assert "--backend real needs the cell's config file" in capsys.readouterr().err


def test_set_in_cell_calibrate_and_its_poses_flag_agree():
    from cell.calibrate import build_config, parse_args

    by_set = build_config(parse_args(["--set", "calibration.poses=8", "--set", "calibration.tilt_deg=15"]))
    assert by_set.calibration.poses == 8 and by_set.calibration.tilt_deg == 15
    assert by_set == build_config(parse_args(["--poses", "8", "--set", "calibration.tilt_deg=15"]))
    assert build_config(parse_args(["--set", "calibration.poses=8", "--poses", "9"])).calibration.poses == 9


def test_set_in_cell_soak_builds_the_config_the_soak_would_run(tmp_path):
    from cell.soak import build_config, parse_args

    args = parse_args(["--cycles", "3", "--set", "sim.physics_hz=960", "--set", "logging.level=debug",
                       "--set", "sim.seed=9", "--log-dir", str(tmp_path)])
    cfg = build_config(args)
    assert cfg.sim.physics_hz == 960 and cfg.logging.level == "debug"  # the soak's own warning level overridden
    # The soak reads --seed itself (scene, refills, fault draws): a --set of sim.seed is --seed 9.
    assert args.seed == 9 and cfg.sim.seed == 9 and cfg.faults.seed == 9
    assert cfg == build_config(parse_args(["--cycles", "3", "--seed", "9", "--log-dir", str(tmp_path),
                                           "--set", "sim.physics_hz=960", "--set", "logging.level=debug"]))
    # Without --set the soak's defaults stand; a flag given beats a --set.
    plain = build_config(parse_args(["--cycles", "3", "--set", "sim.objects=6", "--objects", "2"]))
    assert plain.sim.objects == 2 and plain.sim.seed == 0 and plain.logging.level == "warning"


def test_set_in_the_bench_reaches_every_rounds_config():
    from cell.cli_style import parse_given
    from sim_backend.bench import build_parser, round_config, setting_from_args

    args, given = parse_given(build_parser(), ["--set", "sim.physics_hz=960", "--set", "sim.objects=3",
                                               "--set", "camera.depth_noise=false"])
    setting = setting_from_args(args, given)
    assert setting.objects == 3 and setting.noise is False  # as --objects 3 --noise off
    for i in (0, 5):
        cfg = round_config(setting, i)
        assert cfg.sim.physics_hz == 960 and cfg.sim.objects == 3 and cfg.camera.depth_noise is False
        assert cfg.sim.seed == i  # the round's own seed
    by_flag = setting_from_args(*parse_given(build_parser(), ["--objects", "3", "--noise", "off",
                                                              "--set", "sim.physics_hz=960"]))
    assert round_config(by_flag, 4) == round_config(setting, 4)
    # A flag given wins over a --set of its field.
    args, given = parse_given(build_parser(), ["--objects", "4", "--set", "sim.objects=3"])
    assert round_config(setting_from_args(args, given), 0).sim.objects == 4


def test_bench_setting_json_has_no_overrides_key_without_set():
    from sim_backend.bench import BenchSetting, setting_dict

    assert "overrides" not in setting_dict(BenchSetting())
    assert setting_dict(BenchSetting(overrides=("sim.physics_hz=960",)))["overrides"] == ["sim.physics_hz=960"]


def test_set_in_datagen_reaches_the_data_sets_config(tmp_path):
    from cell.cli_style import parse_given
    from sim_backend.datagen import build_parser, spec_from_args

    p = build_parser()
    spec = spec_from_args(*parse_given(p, ["pga", "--out", str(tmp_path), "--set", "camera.depth_noise_std=0.002",
                                           "--set", "sim.physics_hz=120"]))
    cfg = spec.cell_config()
    assert cfg.camera.depth_noise_std == 0.002 and cfg.sim.physics_hz == 120  # as --physics-hz 120
    same = spec_from_args(*parse_given(p, ["pga", "--out", str(tmp_path), "--set", "camera.depth_noise_std=0.002",
                                           "--physics-hz", "120"]))
    assert same.fingerprint() == spec.fingerprint()


@pytest.mark.parametrize("command, extra", [
    ("cell.run", ["--show-tree"]),
    ("cell.soak", ["--cycles", "1"]),
    ("cell.calibrate", ["--poses", "6"]),
    ("sim_backend.bench", ["--rounds", "1"]),
    ("sim_backend.datagen", ["pga", "--out", "unused"]),
])
@pytest.mark.parametrize("setting, needle", [
    ("sim.nope=1", "unknown field sim.nope; fields of [sim] are objects, seed"),
    ("sim.physics_hz=fast", "sim.physics_hz: Input should be a valid integer"),
    ("sim.physics_hz", "is not KEY=VALUE"),
])
def test_a_bad_set_exits_2_naming_the_field(command, extra, setting, needle, capsys, tmp_path, monkeypatch):
    import importlib

    monkeypatch.chdir(tmp_path)
    main = importlib.import_module(command).main
    try:
        code = main([*extra, "--set", setting])
    except SystemExit as ex:  # argparse's own check (no '=')
        code = ex.code
    err = capsys.readouterr().err
    assert code == 2 and needle in err and "Traceback" not in err
    assert not (tmp_path / "bench_results").exists() and not (tmp_path / "logs").exists()


def test_the_bench_refuses_a_set_of_what_each_round_sets_itself(capsys):
    from sim_backend.bench import main

    assert main(["--set", "sim.seed=3"]) == 2
    assert "use --seed" in capsys.readouterr().err
    assert main(["--set", "cycle.max_cycles=3"]) == 2
    assert "use --max-attempts" in capsys.readouterr().err


def test_every_config_command_has_set_with_its_default_in_the_help():
    ps = parsers()
    for name in ("run", "soak", "calibrate", "bench", "datagen"):
        (action,) = [a for a in ps[name]._actions if "--set" in a.option_strings]
        assert action.metavar == "SECTION.FIELD=VALUE" and "(default: none)" in action.help
        assert "--set SECTION.FIELD=VALUE" in ps[name].format_help()
