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
