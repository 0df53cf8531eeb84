"""sim_backend.latency: the latency benchmark's command runs a planner on captured sim frames and reports each stage."""

from __future__ import annotations

import json

from sim_backend import latency


def test_latency_command_reports_every_stage_over_all_repeats(tmp_path, capsys):
    out = tmp_path / "lat.json"
    assert latency.main(["--planner", "geometric", "--frames", "2", "--objects", "3", "--repeats", "2",
                         "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert (r["planner"], r["frames"], r["repeats"]) == ("geometric", 2, 2)
    assert 0 <= r["frames_with_grasp"] <= 2
    for st in (*latency.STAGES, "wall", "best_wall"):
        assert 0.0 <= r[st]["p50"] <= r[st]["p95"], st
    assert r["total_s"]["p50"] > 0.0
    # The stages are parts of the plan, and a frame's fastest plan is no slower than its slowest one.
    assert r["cloud_s"]["p95"] <= r["total_s"]["p95"] and r["grasps_s"]["p95"] <= r["total_s"]["p95"]
    assert r["best_wall"]["p50"] <= r["wall"]["p95"]
    text = capsys.readouterr().out
    assert "best_wall" in text and "each planned 2 time(s)" in text


def test_latency_command_names_a_bad_planner(capsys):
    assert latency.main(["--planner", "nope", "--frames", "1", "--objects", "1"]) == 2
    assert "nope" in capsys.readouterr().err
