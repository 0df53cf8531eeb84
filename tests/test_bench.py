"""The benchmark: round logic on scripted cells, metric arithmetic, guarded external planners, seeded scenes."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cell import metrics
from cell.config import CellConfig
from cell.types import CycleTimings, OutcomeKind, PickOutcome, PlanTimings
from planning.planner import PLANNER_FAILED, GuardedPlanner, make_planner
from sim_backend.bench import (AttemptRow, BenchSetting, RoundRow, compare, run_bench, run_round, summarize,
                               table_md)


class _Oracle:
    def __init__(self, n):
        self.left, self.placed, self.t = n, 0, 0.0

    def objects_in_bin(self):
        return self.left

    def objects_placed(self):
        return self.placed

    def sim_time_s(self):
        return self.t


class ScriptedRunner:
    """A cell whose cycles end as scripted: 'pick', 'miss', 'planner', 'nograsp'."""

    def __init__(self, script, objects=3):
        self.script = list(script)
        self.backend = type("B", (), {"oracle": _Oracle(objects)})()
        self.closed = False

    def run_cycle(self, cycle):
        o = self.backend.oracle
        o.t += 5.0
        if o.left == 0:
            return PickOutcome(cycle, OutcomeKind.BIN_EMPTY, "bin empty")
        step = self.script.pop(0) if self.script else "miss"
        t = CycleTimings(plan=PlanTimings(0.01, 0.02, 0.03, 0.04), cycle_s=1.0, sim_s=5.0)
        if step == "pick":
            o.left -= 1
            o.placed += 1
            return PickOutcome(cycle, OutcomeKind.PICKED, "ok", attempts=1, collision=False, timings=t)
        if step == "planner":
            return PickOutcome(cycle, OutcomeKind.NO_GRASP, f"{PLANNER_FAILED}: x raised", timings=t)
        if step == "nograsp":
            return PickOutcome(cycle, OutcomeKind.NO_GRASP, "no potential grasp area", timings=t)
        return PickOutcome(cycle, OutcomeKind.MISSED, "nothing held", attempts=1, collision=True, timings=t)

    def close(self):
        self.closed = True


def _round(script, objects=3, **kw):
    runner = ScriptedRunner(script, objects)
    row = run_round(BenchSetting(objects=objects, **kw), 0, runner_factory=lambda cfg, s: runner)
    assert runner.closed
    return row


def test_round_that_always_succeeds_empties_the_bin():
    r = _round(["pick"] * 10)
    assert (r.end_reason, r.attempts, r.successes, r.removed, r.completion) == ("bin empty", 3, 3, 3, 1.0)


def test_round_that_always_fails_ends_after_two_failures():
    r = _round(["miss"] * 10)
    assert r.end_reason == "2 consecutive failures" and r.attempts == 2 and r.successes == 0
    assert r.completion == 0.0


def test_failure_streak_resets_on_success():
    r = _round(["miss", "pick", "miss", "pick", "miss", "miss"], objects=5)
    assert r.attempts == 6 and r.successes == 2 and r.end_reason == "2 consecutive failures"


def test_planner_failures_are_failed_attempts_and_no_grasp_ends_the_round():
    r = _round(["planner", "pick", "planner", "planner"], objects=5)
    assert r.attempts == 4 and r.successes == 1
    assert [a.reason.startswith(PLANNER_FAILED) for a in r.attempt_rows] == [True, False, True, True]
    r2 = _round(["pick", "nograsp"], objects=5)
    assert r2.end_reason == "no grasp: no potential grasp area" and r2.attempts == 1


def test_attempt_cap_and_first_only():
    assert _round(["miss", "pick"] * 20, objects=30, max_attempts=5).attempts == 5
    r = _round(["miss"], objects=3, first_only=True)
    assert r.attempts == 1 and r.end_reason == "first grasp only"


def _row(rnd, successes, collisions, objects, removed, plan=0.1):
    rows = tuple(AttemptRow(rnd, i + 1, rnd, 0, "picked" if s else "missed", s, c, "", 1.0, 5.0, 0, 0, 0, 0, plan)
                 for i, (s, c) in enumerate(zip(successes, collisions)))
    return RoundRow(rnd, rnd, objects, removed, len(rows), sum(successes), removed / objects, "x", 10.0, 20.0, rows)


def test_metric_arithmetic_on_hand_made_records():
    rounds = [_row(0, [True, True, False], [False, True, False], 4, 2, plan=0.1),
              _row(1, [False, True], [None, False], 2, 1, plan=0.3)]
    s = summarize(rounds)
    assert s["attempts"] == 5 and s["rounds"] == 2
    assert s["success_rate"] == pytest.approx(3 / 5)
    assert s["collision_free_rate"] == pytest.approx(3 / 4)  # unknown (None) collisions are left out
    assert s["completion"] == pytest.approx(3 / 6)
    assert s["first_grasp_success"] == pytest.approx(0.5)
    assert s["plan_time_p50_s"] == pytest.approx(0.1)
    assert s["picks_per_hour_sim"] == pytest.approx(3 / 40 * 3600)
    assert "Success rate" in table_md(BenchSetting(), s)
    # Each rate comes with its 95 % interval, which holds the figure, and table.md says it.
    for key in ("success_rate", "collision_free_rate", "completion", "first_grasp_success"):
        lo, hi = s["intervals_95"][key]
        assert 0.0 <= lo < s[key] < hi <= 1.0, key
    assert s["intervals_95"]["first_grasp_success"] == list(metrics.wilson_interval(1, 2))
    assert s["intervals_95"] == summarize(rounds)["intervals_95"]  # the same folder, the same intervals
    line = table_md(BenchSetting(), s).splitlines()[-1]
    assert line.startswith("95 % intervals") and f"success {metrics.interval_text(s['intervals_95']['success_rate'])}" in line


def test_guarded_planner_turns_raise_hang_and_garbage_into_reasons():
    cfg = CellConfig()
    frame = object()
    r = GuardedPlanner(make_planner("tests.support.planners:Raises", cfg)).plan(frame, cfg.bin.geometry())
    assert r.reason.startswith(PLANNER_FAILED) and "deliberate failure" in r.reason and r.grasps == ()
    r = GuardedPlanner(make_planner("tests.support.planners:Hangs", cfg), timeout_s=0.2).plan(frame, None)
    assert r.reason.startswith(PLANNER_FAILED) and "no answer within 0.2 s" in r.reason
    r = GuardedPlanner(make_planner("tests.support.planners:Garbage", cfg)).plan(frame, None)
    assert r.reason.startswith(PLANNER_FAILED) and "not a PlanResult" in r.reason


@pytest.mark.sim
@pytest.mark.slow
def test_external_planner_rounds_in_sim_and_results_folder(tmp_path):
    setting = BenchSetting(planner="tests.support.planners:CentreDown", objects=2, rounds=2, seed=4)
    folder, s = run_bench(setting, tmp_path, progress=lambda *_: None)
    assert s["rounds"] == 2 and s["attempts"] >= 1  # its grasps are checked against the cloud: some are blocked
    for f in ("attempts.csv", "rounds.csv", "summary.json", "table.md", "plots.png", "setting.json"):
        assert (folder / f).is_file(), f
    saved = json.loads((folder / "summary.json").read_text())
    assert {"success_rate", "collision_free_rate", "completion", "first_grasp_success", "plan_time_p50_s",
            "rounds", "attempts"} <= set(saved)
    table = compare([folder])
    assert folder.name in table and "tests.support.planners:CentreDown" in table
    # Resuming a finished folder redoes nothing and gives the same summary.
    folder2, s2 = run_bench(setting, tmp_path, resume=folder, progress=lambda *_: None)
    assert folder2 == folder and s2["attempts"] == s["attempts"]
    # A raising external planner: failed attempts, the benchmark goes on to the end.
    f3, s3 = run_bench(BenchSetting(planner="tests.support.planners:Raises", objects=2, rounds=1, seed=4),
                       tmp_path, progress=lambda *_: None)
    assert s3["attempts"] == 2 and s3["success_rate"] == 0.0


@pytest.mark.sim
def test_round_scenes_are_seeded():
    from sim_backend.backend import make_sim_backend
    from sim_backend.bench import round_config

    setting = BenchSetting(objects=3, seed=7)
    a = make_sim_backend(round_config(setting, 5))
    b = make_sim_backend(round_config(setting, 5))
    try:
        pa = np.array([a.world.body_position(o.body) for o in a.world.objects])
        pb = np.array([b.world.body_position(o.body) for o in b.world.objects])
        np.testing.assert_allclose(pa, pb)
    finally:
        a.world.close()
        b.world.close()


def test_two_runs_on_the_same_scenes_are_paired_at_the_first_attempt_that_differs(tmp_path):
    from cell.errors import ConfigError
    from sim_backend.bench import _save_round, paired, setting_dict, write_results

    def att(k, width, ok):
        return AttemptRow(0, k, 0, 10 - k, "picked" if ok else "missed", ok, False, "", 0, 0, 0, 0, 0, 0, 0,
                          grasp_width_m=width, approach_tilt_deg=5.0, target=f"obj{k}")

    def folder(name, rounds, **setting):
        f = tmp_path / name
        f.mkdir()
        st = BenchSetting(**{"seed": 0, "rounds": len(rounds), **setting})
        (f / "setting.json").write_text(json.dumps(setting_dict(st)))
        rows = [RoundRow(i, i, 10, 0, len(atts), sum(a.success for a in atts), 0.0, "", 0, 0,
                         attempt_rows=tuple(atts)) for i, atts in enumerate(rounds)]
        for r in rows:
            _save_round(f, r)
        write_results(f, st, rows)
        return f

    same = [att(1, 0.03, True), att(2, 0.04, True)]
    a = folder("a", [same,                                          # the same to the end
                     [att(1, 0.03, True), att(2, 0.05, False)],     # differs at the 2nd: A missed
                     [att(1, 0.02, True)],                          # differs at the 1st: both held
                     [att(1, 0.03, True)],                          # A stopped, B went on
                     [att(1, 0.03, False)]])                        # the same grasp, and B held it
    b = folder("b", [same,
                     [att(1, 0.03, True), att(2, 0.06, True), att(3, 0.02, False)],
                     [att(1, 0.07, True)],
                     [att(1, 0.03, True), att(2, 0.04, True)],
                     [att(1, 0.03, True)]])
    d = paired(a, b)
    assert (d.rounds, d.same, d.ended, d.diverged) == (5, 1, 1, 3)
    assert (d.a_held, d.b_held, d.a_only, d.b_only) == (1, 3, 0, 2)
    assert d.p == pytest.approx(0.5)   # two discordant pairs, both B's
    assert "at the first attempt that differs (3 rounds) A held 1 and B 3" in compare([a, b])
    # Runs on other scenes are not paired: compare shows the figures only, paired() says why.
    other = folder("c", [same], seed=1)
    with pytest.raises(ConfigError, match="not on the same scenes"):
        paired(a, other)
    assert "Paired" not in compare([a, other])
