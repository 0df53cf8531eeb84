"""Logs that survive a shift (rotation, write failures, Ctrl-C, SIGKILL) and the soak command."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import sim_backend.backend as sb
from cell.mcap_read import read_log
from cell.recorder import RotatingRecorder
from cell.types import CycleTimings, OutcomeKind, PickOutcome, PlanTimings

ROOT = Path(__file__).resolve().parents[1]


def _outcome(cycle: int) -> PickOutcome:
    return PickOutcome(cycle=cycle, kind=OutcomeKind.PICKED, reason="delivered", attempts=1, grasp=None,
                       collision=False, timings=CycleTimings(capture_s=0.1, plan=PlanTimings(), motion_s=1.0,
                                                             cycle_s=2.0, sim_s=5.0))


def _cycles(path) -> list[int]:
    return [m.data["cycle"] for m in read_log(path).messages if m.topic == "/cycle/summary"]


def test_rotation_by_cycles_gives_standalone_ordered_files(tmp_path):
    rec = RotatingRecorder(tmp_path, rotate_cycles=2, metadata={"backend": "test"})
    for c in range(1, 6):
        rec.log_event("info", f"cycle {c} running")
        rec.log_outcome(_outcome(c))
    rec.close({"stop_reason": "test done"})
    files = sorted(tmp_path.glob("*.mcap"))
    assert files == rec.paths and len(files) == 3  # names sort in the order they were written
    assert [_cycles(f) for f in files] == [[1, 2], [3, 4], [5]]
    for i, f in enumerate(files, start=1):
        log = read_log(f)
        assert not log.truncated and log.summary_present, f  # each file is complete on its own
        assert log.metadata["run"]["part"] == str(i) and log.metadata["run"]["backend"] == "test"
        runs = [m for m in log.messages if m.topic == "/run/summary"]
        assert len(runs) == (1 if i == 3 else 0)
        assert any(m.topic == "/log" for m in log.messages)


def test_rotation_by_size(tmp_path):
    rec = RotatingRecorder(tmp_path, rotate_mb=0.0001)  # 100 bytes: every cycle end starts a new file
    for c in range(1, 4):
        rec.log_outcome(_outcome(c))
    rec.close()
    files = sorted(tmp_path.glob("*.mcap"))
    assert [_cycles(f) for f in files] == [[1], [2], [3], []]
    assert rec.bytes_written() == sum(f.stat().st_size for f in files)


def test_no_rotation_writes_one_file_named_like_a_run(tmp_path):
    rec = RotatingRecorder(tmp_path)
    for c in range(1, 4):
        rec.log_outcome(_outcome(c))
    rec.close()
    (f,) = tmp_path.glob("*.mcap")
    assert "-p0" not in f.name and _cycles(f) == [1, 2, 3]


class _DiskThatFills:
    def __init__(self):
        self.full = False

    def open(self, path):
        disk = self

        class F:
            def __init__(self):
                self.f = open(path, "wb")  # noqa: SIM115

            def write(self, b):
                if disk.full:
                    raise OSError(errno.ENOSPC, "No space left on device")
                return self.f.write(b)

            def __getattr__(self, k):
                return getattr(self.f, k)
        return F()


def test_a_failing_disk_stops_logging_without_raising(tmp_path):
    disk = _DiskThatFills()
    rec = RotatingRecorder(tmp_path, open_file=disk.open)
    rec.log_outcome(_outcome(1))
    disk.full = True
    rec.log_event("info", "x" * 100000)  # beyond any buffer: must reach the disk
    rec.log_outcome(_outcome(2))
    assert rec.failure and "No space left" in rec.failure and "Fix: free disk space" in rec.failure
    rec.log_outcome(_outcome(3))  # a no-op now, no exception
    rec.close({"stop_reason": "x"})
    assert rec.closed and _cycles(rec.path) == [1]


def _start_run(tmp_path, *extra):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    # Ctrl-C as a terminal delivers it: an earlier test in this process (Ray, worker pools) may have left
    # SIGINT ignored, and an ignored signal stays ignored in a child across exec.
    return subprocess.Popen([sys.executable, "-m", "cell.run", "--objects", "4", "--seed", "3",
                             "--log-dir", str(tmp_path), *extra], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, text=True, env=env,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _wait_for_cycles(proc, n, timeout=240):
    lines, deadline = [], time.time() + timeout
    while time.time() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if sum(ln.startswith("cycle ") for ln in lines) >= n:
            return lines
    raise AssertionError(f"fewer than {n} cycles: {lines}")


@pytest.mark.slow
@pytest.mark.sim
def test_ctrl_c_closes_the_log_with_a_summary(tmp_path):
    proc = _start_run(tmp_path)
    try:
        _wait_for_cycles(proc, 1)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130
    assert "stopped because    interrupted (Ctrl-C)" in out
    (path,) = tmp_path.glob("*.mcap")
    log = read_log(path)
    assert not log.truncated and log.summary_present
    (run,) = [m.data for m in log.messages if m.topic == "/run/summary"]
    assert run["stop_reason"] == "interrupted (Ctrl-C)" and run["cycles"] >= 1
    assert _cycles(path)[:1] == [1]


@pytest.mark.slow
@pytest.mark.sim
def test_killed_rotating_run_keeps_finished_files(tmp_path):
    cfg = tmp_path / "cell.toml"
    cfg.write_text("[logging]\nrotate_cycles = 1\n")
    logs = tmp_path / "logs"
    proc = _start_run(logs, "--config", str(cfg))
    try:
        _wait_for_cycles(proc, 2)
        proc.send_signal(signal.SIGKILL)  # in cycle 3
        proc.wait(30)
    finally:
        proc.kill()
    files = sorted(logs.glob("*.mcap"))
    assert len(files) >= 3
    for f, c in zip(files[:2], ([1], [2])):
        log = read_log(f)
        assert not log.truncated and log.summary_present and _cycles(f) == c
    last = read_log(files[-1])
    assert last.truncated and not last.summary_present  # the one being written: readable, no footer


@pytest.mark.slow
@pytest.mark.sim
@pytest.mark.faults
def test_soak_100_cycles(tmp_path, monkeypatch, capsys):
    from cell.soak import main

    monkeypatch.setattr(sb, "PROTECTIVE_UNLOCK_S", 0.3)  # the 5 s rule, shortened for the test's wall time
    out = tmp_path / "soak.json"
    # What is soaked here is the run's machinery (faults, refills, logs, memory), not the grasps' physics: the
    # cheaper 240 Hz / 20-iteration physics keeps 100 cycles within the suite's time.
    cfg = tmp_path / "cheap-physics.toml"
    cfg.write_text("[sim]\nphysics_hz = 240\nsolver_iterations = 20\n")
    code = main(["--cycles", "100", "--seed", "5", "--objects", "3", "--fast", "--fault-rate", "0.15",
                 "--no-images", "--log-dir", str(tmp_path / "logs"), "--summary", str(out), "--quiet",
                 "--sample-every", "25", "--rotate-mb", "2", "--config", str(cfg)])
    s = json.loads(out.read_text())
    assert code == 0 and s["cycles"] == 100 and s["stop_reason"] == "completed 100 cycles"
    assert sum(s["outcomes"].values()) == 100 and s["outcomes"].get("picked", 0) >= 20
    assert s["refills"] >= 1  # the bin was emptied and refilled at least once
    assert s["faults_injected_total"] >= 5 and s["faults_recovered"] >= s["faults_injected_total"] - 2
    assert s["safe_stops"] == 0  # only recoverable faults were drawn
    assert s["rss_mb_end"] - s["rss_mb_start"] < 150, s["rss_samples"]  # bounded, not growing per cycle
    assert 0 < s["mcap_bytes_per_cycle"] < 2e6 and s["mcap_files"] >= 1
    for f in sorted((tmp_path / "logs").glob("*.mcap")):
        log = read_log(f)
        assert not log.truncated and log.summary_present
    assert "soak summary" in capsys.readouterr().out


@pytest.mark.sim
def test_refills_reuse_a_bounded_pool_of_bodies():
    import numpy as np

    from cell.config import CellConfig
    from sim_backend.backend import make_sim_backend
    from sim_backend.faults import ObjectPool

    cfg = CellConfig().with_overrides(sim={"objects": 2, "seed": 4})
    backend = make_sim_backend(cfg, np.random.default_rng(4))
    w = backend.world
    try:
        pool = ObjectPool(backend, size=5)
        seen = set()
        for _ in range(6):
            pool.clear()
            assert pool.refill(2) >= 1
            seen |= {o.body for o in w.objects}
            assert all(w.in_bin(o.body, cfg.bin) for o in w.objects)
            for o in pool.parked:  # out of play: static, far away
                assert w.pb.getDynamicsInfo(o.body, -1, physicsClientId=w.client)[0] == 0.0
                assert w.body_position(o.body)[2] > 4.0
        assert pool.loaded <= 5 and len(seen) <= 5  # never more bodies loaded than the pool's size
        for o in w.objects:  # back in play with their mass
            assert w.pb.getDynamicsInfo(o.body, -1, physicsClientId=w.client)[0] > 0.0
    finally:
        w.close()
