"""The whole cell in sim from the command line: cycles, summary JSON, and an MCAP whose messages match them;
bad depth frames end cycles with a reason instead of a crash; a killed run leaves a readable log."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cell.config import CellConfig
from cell.mcap_read import read_log, topic_counts
from cell.run import SUMMARY_KEYS, CellRunner, main
from cell.types import OutcomeKind, RGBDFrame

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.sim


@pytest.mark.slow
def test_full_sim_run_of_five_objects(tmp_path, capsys):
    summary_file = tmp_path / "summary.json"
    code = main(["--backend", "sim", "--objects", "5", "--seed", "3", "--max-cycles", "12",
                 "--log-dir", str(tmp_path / "logs"), "--summary", str(summary_file)])
    out = capsys.readouterr().out
    assert code == 0
    s = json.loads(summary_file.read_text())
    assert set(SUMMARY_KEYS) <= set(s)
    assert s["objects"] == 5
    # This seeded scene is cleared by the default (learned) planner (measured: 5 of 5 in 8 attempts; the geometric
    # planner: 5 of 5 too).
    assert s["picked"] >= 4
    assert s["attempts"] >= s["picked"]
    assert 0 < s["success_rate"] <= 1 and 0 <= s["collision_free_rate"] <= 1
    assert s["completion"] == pytest.approx(s["picked"] / 5)
    cycle_lines = [ln for ln in out.splitlines() if ln.startswith("cycle ")]
    assert len(cycle_lines) == s["cycles"]
    assert "success rate" in out and s["mcap"] in out

    log = read_log(s["mcap"])
    assert not log.truncated and log.summary_present
    counts = topic_counts(log.messages)
    assert counts["/cycle/summary"] == s["cycles"]
    assert counts["/run/summary"] == 1
    # One capture per cycle: depth, colour, calibration each once per cycle.
    for topic in ("/camera/depth", "/camera/color", "/camera/calibration", "/planning/plan"):
        assert counts[topic] == s["cycles"], topic
    assert counts["/tree/status"] > s["cycles"] and counts["/robot/state"] > s["cycles"]
    summaries = [m.data for m in log.messages if m.topic == "/cycle/summary"]
    assert [m["cycle"] for m in summaries] == list(range(1, s["cycles"] + 1))
    assert sum(m["kind"] == "picked" for m in summaries) == s["picked"]
    assert sum(m["attempts"] for m in summaries) == s["attempts"]
    run_summary = next(m.data for m in log.messages if m.topic == "/run/summary")
    assert run_summary["picked"] == s["picked"]


class _BadCamera:
    """Wraps the sim camera and spoils its depth."""

    def __init__(self, inner, spoil):
        self.inner, self.spoil = inner, spoil

    def connect(self):
        pass

    def disconnect(self):
        pass

    def capture(self, timeout_s=2.0):
        f = self.inner.capture(timeout_s)
        depth = self.spoil(np.array(f.depth))
        return RGBDFrame(f.color, depth, f.intrinsics, f.T_base_camera, f.stamp_s, f.frame_id)


@pytest.mark.parametrize("name, spoil, needle", [
    ("all zero", lambda d: np.zeros_like(d), "valid pixels"),
    ("all NaN", lambda d: np.full_like(d, np.nan), "valid pixels"),
    ("NaN over the bin", lambda d: np.where(np.abs(np.arange(d.shape[1]) - 320)[None, :] < 200, np.nan, d),
     "no valid depth in the bin"),
])
def test_bad_depth_ends_the_cycle_with_a_reason(name, spoil, needle):
    from sim_backend.backend import make_sim_backend

    cfg = CellConfig().with_overrides(sim={"objects": 2, "seed": 1})
    backend = make_sim_backend(cfg)
    backend.camera = _BadCamera(backend.camera, spoil)
    runner = CellRunner(cfg, echo=lambda *_: None, backend=backend)
    try:
        o = runner.run_cycle(1)
        assert o.kind is OutcomeKind.NO_GRASP, (name, o.reason)
        assert needle in o.reason
        assert o.attempts == 0
    finally:
        runner.close()


@pytest.mark.slow
def test_killed_run_leaves_a_log_readable_to_its_last_cycle(tmp_path):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "cell.run", "--objects", "6", "--seed", "2",
                             "--log-dir", str(tmp_path)], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=env)
    lines = []
    deadline = time.time() + 240
    try:
        while time.time() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if sum(ln.startswith("cycle ") for ln in lines) >= 2:
                proc.send_signal(signal.SIGKILL)  # mid-way through cycle 3
                break
    finally:
        proc.kill()
        proc.wait(30)
    assert sum(ln.startswith("cycle ") for ln in lines) >= 2
    (path,) = list(tmp_path.glob("*.mcap"))
    log = read_log(path)
    assert log.truncated and not log.summary_present
    cycles = [m.data["cycle"] for m in log.messages if m.topic == "/cycle/summary"]
    assert cycles[:2] == [1, 2]


def test_help_documents_the_exit_codes(capsys):
    from cell.run import EXIT_CODES
    from cell.types import StopKind

    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    for code in ("0 ", "1 ", "2 ", "3 ", "130 "):
        assert f"\n  {code}" in out
    for kind in StopKind:   # every stop kind is named in the help under its code
        if kind is not StopKind.INTERRUPTED:
            assert kind.value in out, kind
    assert {EXIT_CODES[k] for k in (StopKind.BIN_EMPTY, StopKind.MAX_CYCLES, StopKind.OPERATOR_STOP)} == {0}
    assert {EXIT_CODES[k] for k in (StopKind.FAULT, StopKind.SAFETY_STOP, StopKind.LOGGING_FAILED)} == {3}


@pytest.mark.slow
def test_a_run_parks_the_arm_and_exits_0_and_an_emergency_stop_exits_3_unparked(tmp_path, monkeypatch):
    park = [1.2, -1.6, 1.6, -1.571, -1.571, 0.3]
    cfg = tmp_path / "cell.toml"
    cfg.write_text(f"[motion]\npark_joints = {park}\n")
    common = ["--config", str(cfg), "--backend", "sim", "--objects", "2", "--seed", "1", "--planner", "geometric",
              "--log-dir", str(tmp_path / "logs"), "--quiet"]
    s_ok, s_stop = tmp_path / "ok.json", tmp_path / "stop.json"
    joints = {}
    import cell.run as run_mod

    real_close = run_mod.CellRunner.close

    def close(self):   # where the arm was left, read just before the run lets go of the sim
        joints["q"] = np.asarray(self.backend.arm.state().joints)
        real_close(self)

    monkeypatch.setattr(run_mod.CellRunner, "close", close)
    code = main([*common, "--max-cycles", "1", "--summary", str(s_ok)])
    s = json.loads(s_ok.read_text())
    assert code == 0 and s["stop_kind"] == "max_cycles" and s["parked"] is True, s
    np.testing.assert_allclose(joints["q"], park, atol=0.01)
    code = main([*common, "--max-cycles", "3", "--fault", "emergency_stop@1", "--summary", str(s_stop)])
    s = json.loads(s_stop.read_text())
    assert code == 3 and s["stop_kind"] == "safety_stop" and s["parked"] is False, s
    assert float(np.max(np.abs(joints["q"] - np.asarray(park)))) > 0.05   # left where the stop caught it
