"""The post-mortem on a sim run's MCAP (with a protective stop and its recovery in it): the summary agrees with
what the run itself counted, one cycle's report and pictures, plots, the replay, truncated files, every message
decoded with the file's own schemas, and the Foxglove layout's topics."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

import sim_backend.backend as sb
from cell.config import CellConfig
from cell.mcap_read import read_log
from cell.operator import OperatorCommands
from cell.postmortem import compare_grasps, frame_of, load_run, main, replay, summarize
from cell.recorder import Recorder
from cell.run import CellRunner
from cell.types import OutcomeKind, SafetyStatus
from tests.test_recorder import assert_decodes_with_stored_schemas

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory):
    """A run as ``python -m cell.run`` records it (3 objects, seed 3), with a protective stop during cycle 2's
    approach, recovered with --confirm-recovery. Returns (path, outcomes, summary)."""
    sb_unlock = sb.PROTECTIVE_UNLOCK_S
    sb.PROTECTIVE_UNLOCK_S = 0.0
    tmp = tmp_path_factory.mktemp("pm")
    cfg = CellConfig().with_overrides(sim={"objects": 3, "seed": 3}, cycle={"max_cycles": 4},
                                      logging={"directory": str(tmp)})
    from cell.logs import configure_logging

    rec = Recorder.open_run(tmp, metadata={"backend": "sim", "planner": "geometric", "seed": "3", "objects": "3",
                                           "config": cfg.model_dump_json()})
    configure_logging("info", rec)
    runner = CellRunner(cfg, "geometric", echo=lambda *_: None, recorder=rec,
                        operator=OperatorCommands(auto_confirm=True))
    state = {"done": False}

    def stop_in_cycle_2(r):
        running = [b.name for b in r.root.iterate() if b.status.name == "RUNNING"]
        if not state["done"] and len(r.stats.outcomes) == 1 and "Approach" in running:
            r.backend.arm.inner.safety_stop(SafetyStatus.PROTECTIVE_STOP, "test: contact force exceeded")
            state["done"] = True

    runner.tick_hooks.append(stop_in_cycle_2)
    try:
        reason = runner.run()
        summary = runner.stats.summary(str(rec.path), reason)
        rec.close(summary)
    finally:
        runner.close()
        configure_logging("info")
        sb.PROTECTIVE_UNLOCK_S = sb_unlock
    assert state["done"]
    return rec.path, list(runner.stats.outcomes), summary


def test_summary_agrees_with_the_run(sim_run, capsys):
    path, outcomes, run_summary = sim_run
    s = summarize(load_run(path))
    assert s["complete"] and s["cycles"] == len(outcomes) == run_summary["cycles"]
    assert s["picked"] == run_summary["picked"] and s["attempts"] == run_summary["attempts"]
    kinds = {}
    for o in outcomes:
        kinds[o.kind.value] = kinds.get(o.kind.value, 0) + 1
    assert s["outcomes"] == kinds
    assert s["stop_reason"] == run_summary["stop_reason"]
    assert outcomes[1].kind is OutcomeKind.FAULT
    assert s["faults"]["cycles"] == [{"cycle": 2, "reason": outcomes[1].reason}]
    assert s["faults"]["recoveries"] == 1
    assert [e["safety"] for e in s["faults"]["safety_events"]][:2] == ["protective_stop", "normal"]
    assert any("protective_stop" in e["message"] for e in s["faults"]["log"])  # the run loop's warning on /log
    fault_reasons = [r for r in s["failure_reasons"] if r["kind"] == "fault"]
    assert fault_reasons and fault_reasons[0]["count"] == 1
    worked = [o for o in outcomes if o.kind is not OutcomeKind.BIN_EMPTY]
    assert s["timings"]["cycle_s"]["p50"] == pytest.approx(np.percentile([o.timings.cycle_s for o in worked], 50))
    plans = [o.timings.plan.total_s for o in worked if o.timings.plan.total_s > 0]
    assert s["timings"]["plan_total_s"]["p95"] == pytest.approx(np.percentile(plans, 95), rel=1e-6)
    last = s["success_over_time"][-1]
    assert last["last"] == len(outcomes)
    assert last["cumulative_success_rate"] == pytest.approx(run_summary["success_rate"])
    assert sum(b["attempts"] for b in s["success_over_time"]) == run_summary["attempts"]

    assert main([str(path)]) == 0
    out = capsys.readouterr().out
    assert f"cycles {len(outcomes)}  picked {run_summary['picked']}" in out
    assert "robot safety -> protective_stop test: contact force exceeded" in out
    assert "contacts_s" in out and "success rate over the run" in out

    assert main([str(path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)["summary"]
    assert data["cycles"] == len(outcomes) and data["outcomes"] == kinds


def test_cycle_report_and_pictures(sim_run, tmp_path, capsys):
    path, outcomes, _ = sim_run
    n = next(o.cycle for o in outcomes if o.kind is OutcomeKind.PICKED)
    assert main([str(path), "--cycle", str(n), "--out", str(tmp_path), "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)["cycle"]
    assert rep["summary"]["kind"] == "picked" and rep["summary"]["cycle"] == n
    assert rep["plan"]["chosen"] is not None and rep["candidates_drawn"] >= 1
    nodes = [e["node"] for e in rep["tree"]]
    for name in ("Pre-grasp", "Approach", "Close gripper", "Lift", "To place bin", "Release"):
        assert name in nodes, name
    assert rep["robot"]["tcp_path_length_m"] > 0.5 and rep["robot"]["safety"] == ["normal"]
    pics = {Path(p).name: Path(p) for p in rep["pictures"]}
    assert set(pics) == {f"cycle-{n}-depth.png", f"cycle-{n}-color.png", f"cycle-{n}-path.png"}
    color = cv2.imread(str(pics[f"cycle-{n}-color.png"]))
    assert color.shape == (480, 640, 3)
    # The chosen grasp is drawn in green at its first contact's projection.
    run = load_run(path)
    frame = frame_of(run.cycle(n))
    ch = rep["plan"]["chosen"]
    p = np.linalg.inv(frame.T_base_camera) @ np.r_[ch["contact"], 1.0]
    K = frame.intrinsics.K
    u, v = int(K[0, 0] * p[0] / p[2] + K[0, 2]), int(K[1, 1] * p[1] / p[2] + K[1, 2])
    patch = color[v - 6:v + 7, u - 6:u + 7].reshape(-1, 3)
    assert np.any((patch[:, 1] > 200) & (patch[:, 0] < 90) & (patch[:, 2] < 90))  # BGR green
    raw = cv2.cvtColor(np.asarray(frame.color), cv2.COLOR_RGB2BGR)
    assert not np.any((raw[v - 6:v + 7, u - 6:u + 7, 1] > 200) & (raw[v - 6:v + 7, u - 6:u + 7, 0] < 90)
                      & (raw[v - 6:v + 7, u - 6:u + 7, 2] < 90))  # ... and was not there in the camera image
    assert cv2.imread(str(pics[f"cycle-{n}-path.png"])) is not None

    assert main([str(path), "--cycle", "99"]) == 2
    assert "error: cycle 99 is not in" in capsys.readouterr().err


def test_plots_are_written(sim_run, tmp_path, capsys):
    path, _, _ = sim_run
    assert main([str(path), "--plots", "--out", str(tmp_path)]) == 0
    for name in ("timings.png", "outcomes.png"):
        img = cv2.imread(str(tmp_path / name))
        assert img is not None and img.shape[0] > 200 and img.std() > 5, name


def test_replay_reports_agreement_and_differences(sim_run, tmp_path):
    path, outcomes, _ = sim_run
    run = load_run(path)
    # A log whose choices are known: cycle 1 logs exactly what today's planner picks on that (already
    # millimetre) frame, cycle 2 logs the same frame with a choice 5 cm away.
    from planning.planner import make_planner

    cfg = CellConfig().with_overrides(sim={"objects": 3, "seed": 3})
    frame = frame_of(run.cycle(1))
    result = make_planner("geometric", cfg).plan(frame, cfg.bin.geometry())
    best = result.grasps[0]
    moved = type(best)(best.contact + np.array([0.05, 0.0, 0.0]), best.width, best.approach, best.baseline,
                       best.score, best.tile_index)
    known = tmp_path / "known.mcap"
    with Recorder(known, metadata={"planner": "geometric", "config": cfg.model_dump_json()}) as rec:
        for cycle, chosen in ((1, best), (2, moved)):
            rec.log_frame(frame, cycle)
            rec.log_plan(result, cycle, chosen, frame)
            rec.log_outcome(outcomes[0].__class__(cycle=cycle, kind=OutcomeKind.PICKED, reason="test", attempts=1,
                                                  grasp=chosen))
    r = replay(load_run(known), "geometric")
    assert [row["status"] for row in r["cycles"]] == ["same", "differs"]
    assert r["cycles"][1]["diff"]["centre_m"] == pytest.approx(0.05, abs=1e-6)
    assert compare_grasps(best, best)[0] and not compare_grasps(best, moved)[0]

    # On the sim run: every logged capture is replayed, and a different planner is reported cycle by cycle.
    with_plans = [c.cycle for c in run.cycles if c.topic("/planning/plan")]
    r = replay(run, "topdown")
    assert r["reference"] == "logged"
    assert [row["cycle"] for row in r["cycles"] if row["status"] != "skipped"] == with_plans
    assert r["compared"] == len(with_plans) and r["same"] + len(r["near"]) + len(r["differs"]) == r["compared"]
    # Against a baseline replayed on the same frames, the same planner agrees with itself everywhere.
    r = replay(run, "geometric", cycles=with_plans[:2], baseline="geometric")
    assert r["reference"] == "replayed geometric" and r["compared"] == 2 and r["same"] == 2


def test_truncated_file_reads_to_its_last_complete_cycle(sim_run, tmp_path, capsys):
    path, outcomes, _ = sim_run
    data = path.read_bytes()
    full = read_log(path)
    ends = [m.log_time_ns for m in full.messages if m.topic == "/cycle/summary"]
    for frac in (0.0, 0.0005, 0.35, 0.7, 0.97):
        cut = tmp_path / f"cut-{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        run = load_run(cut)
        assert run.truncated
        assert [c.cycle for c in run.cycles] == list(range(1, len(run.cycles) + 1))
        assert len(run.cycles) <= len(ends)
        assert all(c.summary["kind"] == o.kind.value for c, o in zip(run.cycles, outcomes))
        if not run.cycles:  # nothing to report: refused with a message (exit 2), not an empty report
            assert main([str(cut)]) == 2
            assert "holds no finished cycle" in capsys.readouterr().err
            continue
        assert main([str(cut)]) == 0
        err = capsys.readouterr().err
        assert "warning:" in err and "truncated" in err and f"complete cycle ({len(run.cycles)})" in err
    # The command itself, as the engineer runs it on a killed run's file: a warning, never a traceback.
    cut = tmp_path / "cut-0.7.mcap"
    proc = subprocess.run([sys.executable, "-m", "cell.postmortem", str(cut)], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and "warning:" in proc.stderr and "cycles" in proc.stdout
    # An MCAP that is not ours (a cycle record of the wrong shape): one error line, exit 2.
    from mcap.writer import Writer

    odd = tmp_path / "odd.mcap"
    with open(odd, "wb") as f:
        wr = Writer(f)
        wr.start()
        sid = wr.register_schema("binpick.CycleSummary", "jsonschema", b"{}")
        cid = wr.register_channel("/cycle/summary", "json", sid)
        wr.add_message(cid, log_time=1, publish_time=1, data=b'{"cycle": 1, "kind": "picked", "timings": "fast"}')
        wr.finish()
    assert main([str(odd)]) == 2 and "cannot read" in capsys.readouterr().err
    bad = tmp_path / "not.mcap"
    bad.write_text("hello")
    assert main([str(bad)]) == 2 and "not an MCAP file" in capsys.readouterr().err
    assert main([str(tmp_path / "missing.mcap")]) == 2 and "cannot open" in capsys.readouterr().err


def test_every_message_of_a_sim_run_decodes_with_the_schemas_in_the_file(sim_run):
    path, _, _ = sim_run
    log = read_log(path)
    assert not log.truncated and log.summary_present
    assert_decodes_with_stored_schemas(path, log)


def _layout_panels(node) -> list[str]:
    return [node] if isinstance(node, str) else _layout_panels(node["first"]) + _layout_panels(node["second"])


def _resolve(data, path: str) -> bool:
    """Does a Foxglove message path's field part (``a.b[0].c``, filters dropped) exist in ``data``?"""
    import re

    for part in re.sub(r"\{[^}]*\}", "", path).split("."):
        m = re.fullmatch(r"(\w+)((?:\[[^\]]*\])*)", part)
        assert m, path
        if isinstance(data, list):
            data = data[0]
        data = data[m.group(1)] if isinstance(data, dict) else getattr(data, m.group(1), None)
        if data is None:
            return False
        for idx in re.findall(r"\[([^\]]*)\]", m.group(2)):
            data = data[int(idx)] if idx.isdigit() else data
    return True


def test_foxglove_layout_shows_topics_of_the_run(sim_run):
    path, _, _ = sim_run
    layout = json.loads((ROOT / "docs" / "foxglove-layout.json").read_text())
    panels = _layout_panels(layout["layout"])
    assert sorted(panels) == sorted(layout["configById"])  # every configured panel is placed, once
    log = read_log(path)
    schema = {m.topic: m.schema_name for m in log.messages}
    first = {}
    for m in log.messages:
        first.setdefault(m.topic, m.data)
    cfgs = layout["configById"]
    kinds = {p.split("!")[0] for p in panels}
    assert {"3D", "Image", "RawMessages", "Plot", "Log"} <= kinds
    for pid, c in cfgs.items():
        kind = pid.split("!")[0]
        if kind == "Image":
            im = c["imageMode"]
            assert schema[im["imageTopic"]] in ("foxglove.CompressedImage", "foxglove.RawImage")
            assert schema[im["calibrationTopic"]] == "foxglove.CameraCalibration"
            assert all(schema[t] == "foxglove.ImageAnnotations" for t in im["annotations"])
        elif kind == "3D":
            assert {schema[t] for t in c["topics"]} == {"foxglove.PointCloud", "foxglove.SceneUpdate",
                                                        "foxglove.CameraCalibration"}
            assert c["followTf"] == "base"
        elif kind in ("RawMessages", "Table", "Indicator", "Plot"):
            paths = [p["value"] for p in c["paths"]] if kind == "Plot" else [c.get("topicPath") or c["path"]]
            for p in paths:
                topic = next(t for t in schema if p == t or p.startswith(t + "."))
                assert p == topic or _resolve(first[topic], p[len(topic) + 1:]), p
        elif kind == "Log":
            assert schema[c["topicToRender"]] == "foxglove.Log"
    tree_topic = cfgs["Table!tree"]["topicPath"]
    assert {"name", "status", "feedback"} <= set(first[tree_topic.split(".")[0]]["nodes"][0])
