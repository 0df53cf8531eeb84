"""The post-mortem's figures and pictures say what happened: files with nothing in them are refused, JSON
numbers are numbers, the tree timeline shows changes (not the previous cycle's statuses), the mark is the
executed grasp, the depth picture has a colour bar, tile scores do not overlap, the path's start stays visible,
plots tick whole cycles, retried attempts are counted. Runs written with the recorder (no sim needed)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import tests.test_recorder as tr
from cell.postmortem import (
    depth_colour_bar,
    executed_and_first_choice,
    load_run,
    main,
    path_markers,
    tile_labels,
)
from cell.recorder import Recorder
from cell.types import OutcomeKind


def write_run(path: Path, attempts: int = 2) -> dict:
    """Two cycles: cycle 1 picks with its second attempt (another grasp than the planner's first choice), cycle 2
    finds no grasp. The tree's snapshots are those of a real run: statuses stay from one cycle to the next."""
    frame = tr.make_frame()
    plan, first = tr.make_plan()
    executed = plan.grasps[1]
    state = tr.robot_state()
    state = replace(state, safety=type(state.safety).NORMAL)
    t = tr.T0
    tree1 = [[("Reset cycle", "SUCCESS", ""), ("Go home", "RUNNING", "")],
             [("Reset cycle", "SUCCESS", ""), ("Go home", "SUCCESS", ""), ("Capture", "SUCCESS", "")]]
    tree2 = [[("Reset cycle", "SUCCESS", ""), ("Go home", "SUCCESS", ""), ("Capture", "SUCCESS", "")],
             [("Reset cycle", "SUCCESS", ""), ("Go home", "RUNNING", ""), ("Capture", "SUCCESS", "")]]
    with Recorder(path, metadata={"objects": "3", "seed": "7", "planner": "learned", "backend": "sim"}) as rec:
        for cycle, trees in ((1, tree1), (2, tree2)):
            rec.log_frame(frame, cycle, t)
            rec.log_plan(plan, cycle, first, frame=frame, log_time_ns=t + 1)
            for k, snap in enumerate(trees):
                rec.log_tree(snap, t + 10_000_000 * (k + 1))
                T = np.eye(4)
                T[:3, 3] = [0.4 + 0.01 * k, 0.2, 0.5]
                rec.log_robot(replace(state, T_base_tcp=T), None, t + 10_000_000 * (k + 1) + 1)
            o = tr.outcome(cycle, executed if cycle == 1 else None)
            if cycle == 1:
                o = replace(o, attempts=attempts)
            rec.log_outcome(o, t + 100_000_000)
            t += 1_000_000_000
        rec.close(summary={"objects": 3, "stop_reason": "test"})
    return {"first": first, "executed": executed}


@pytest.fixture()
def run_file(tmp_path):
    p = tmp_path / "run.mcap"
    info = write_run(p)
    return p, info


@pytest.mark.parametrize("content", [b"", bytes(100), b"\x89MCAP0\r\n" + bytes(92)])
def test_a_file_with_no_cycle_is_refused_with_a_message(tmp_path, capsys, content):
    p = tmp_path / "short.mcap"
    p.write_bytes(content)
    assert main([str(p)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and str(p) in err and "Fix:" in err and "Traceback" not in err


def test_json_numbers_are_numbers_and_retried_attempts_are_counted(run_file, capsys):
    p, _ = run_file
    assert main([str(p), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)["summary"]
    assert s["metadata"]["objects"] == 3 and s["metadata"]["seed"] == 7 and s["metadata"]["planner"] == "learned"
    assert s["objects"] == 3 and isinstance(s["picked"], int)
    assert s["attempts"] == 2 and s["picked"] == 1 and s["success_rate"] == 0.5
    # Success rate below 100 % though cycle 1 picked: the failed first attempt is reported.
    assert s["retried_attempts"] == 1
    assert main([str(p)]) == 0
    text = capsys.readouterr().out
    assert "1  attempts failed, backed off and retried within their cycle" in text


def test_cycle_report_shows_changes_only_and_no_couples_when_none_were_counted(tmp_path, capsys):
    p = tmp_path / "run.mcap"
    write_run(p)
    assert main([str(p), "--cycle", "2", "--json", "--out", str(tmp_path / "pics")]) == 0
    rep = json.loads(capsys.readouterr().out)["cycle"]
    # Cycle 2 starts from cycle 1's statuses: only Go home running again is a change.
    assert [(e["node"], e["status"]) for e in rep["tree"]] == [("Go home", "RUNNING")]
    assert main([str(p), "--cycle", "1", "--out", str(tmp_path / "pics")]) == 0
    text = capsys.readouterr().out
    assert "couples)" in text  # these tiles were counted (the rule-based step 1)


def test_no_couples_shown_for_a_planner_that_counts_none(tmp_path, capsys, monkeypatch):
    from cell.types import PGATile

    plan, first = tr.make_plan()
    tiles = tuple(replace(t, n_couples=0) for t in plan.tiles)
    monkeypatch.setattr(tr, "make_plan", lambda: (replace(plan, tiles=tiles), first))
    p = tmp_path / "run.mcap"
    write_run(p)
    assert PGATile  # the type the tiles are
    assert main([str(p), "--cycle", "1", "--out", str(tmp_path / "pics")]) == 0
    text = capsys.readouterr().out
    assert "0 couples" not in text and "counts no couples" in text


def test_the_mark_is_the_executed_grasp(run_file):
    p, info = run_file
    c = load_run(p).cycle(1)
    executed, first = executed_and_first_choice(c)
    np.testing.assert_allclose(executed.contact, info["executed"].contact)
    np.testing.assert_allclose(first.contact, info["first"].contact)
    c2 = load_run(p).cycle(2)
    assert executed_and_first_choice(c2)[0] is None  # nothing executed in a no-grasp cycle


def test_depth_picture_has_a_colour_bar(run_file, tmp_path):
    import cv2

    p, _ = run_file
    assert main([str(p), "--cycle", "1", "--out", str(tmp_path / "pics")]) == 0
    depth = cv2.imread(str(tmp_path / "pics" / "cycle-1-depth.png"))
    colour = cv2.imread(str(tmp_path / "pics" / "cycle-1-color.png"))
    assert depth.shape[0] == colour.shape[0] and depth.shape[1] > colour.shape[1]  # the bar beside the image
    bar = depth_colour_bar(200, 0.9, 1.3)
    ramp = bar[:, 10].astype(int).sum(axis=1)
    assert ramp[5] != ramp[-5]  # a gradient from near to far


def test_tile_scores_do_not_overlap():
    tiles = [{"index": i, "row0": r, "col0": c, "row1": r + 64, "col1": c + 64, "score": 0.9 - 0.01 * i,
              "n_couples": 0, "is_pga": True, "selected": i < 2}
             for i, (r, c) in enumerate((r, c) for r in range(0, 120, 8) for c in range(0, 120, 8))]
    placed = tile_labels(tiles)
    assert placed and placed[0][0]["selected"]
    boxes = [b for _t, b in placed]
    for i, a in enumerate(boxes):
        for b in boxes[i + 1:]:
            assert not (a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]), (a, b)


def test_path_start_marker_stays_visible_over_the_end():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    start, end = path_markers(ax, np.array([[0.0, 0.0], [0.3, 0.1], [0.0, 0.0]]))
    assert start.get_zorder() > end.get_zorder()
    assert start.get_markersize() > end.get_markersize() and start.get_markerfacecolor() == "none"
    plt.close(fig)


def test_plots_tick_whole_cycles(run_file, tmp_path, monkeypatch):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p, _ = run_file
    seen = []
    real_savefig = plt.Figure.savefig

    def spy(fig, *a, **k):
        for ax in fig.axes:
            if ax.get_xlabel() == "cycle":
                seen.append([float(t) for t in ax.get_xticks()])
        return real_savefig(fig, *a, **k)

    monkeypatch.setattr(plt.Figure, "savefig", spy)
    assert main([str(p), "--plots", "--out", str(tmp_path / "plots")]) == 0
    assert len(seen) == 2
    for ticks in seen:
        assert ticks and all(t == int(t) for t in ticks), ticks


def test_summary_help_explains_every_figure():
    from cell.postmortem import build_parser
    from cell.run import build_parser as run_parser

    for p in (build_parser(), run_parser()):
        text = p.format_help()
        for fig in ("success rate", "completion"):
            assert fig in text
    assert "collision-free" in run_parser().format_help()
    assert "before the gripper" in run_parser().format_help()
    assert OutcomeKind.PICKED.value == "picked"


def test_run_summary_says_what_each_rate_counts():
    from cell.run import RunStats, format_summary

    stats = RunStats(objects=2)
    first = replace(tr.outcome(1, tr.make_plan()[1]), attempts=2)
    stats.add(first, [False, True])  # the second attempt picked, but touched the bin on the way in
    text = format_summary(stats.summary("run.mcap", "test"))
    assert "success rate       50.0%  (1 picked of 2 attempts; 1 failed and retried within their cycle)" in text
    assert "collision-free     50.0%  (1 of 2 attempts touched the bin or another object before the gripper " \
           "closed)" in text
    assert "completion         50.0%  (1 of 2 objects)" in text
