"""Each figure of cell/metrics.py on small hand-made inputs, and the commands that report it."""

from __future__ import annotations

import numpy as np
import pytest

from cell import metrics
from cell.run import RunStats, format_summary
from cell.types import CycleTimings, OutcomeKind, PickOutcome, PlanTimings


def test_success_rate_is_successes_over_attempts_and_n_a_without_attempts():
    assert metrics.success_rate(3, 4) == 0.75
    assert metrics.success_rate(0, 5) == 0.0
    assert metrics.success_rate(0, 0) is None


def test_collision_free_rate_leaves_unchecked_attempts_out():
    assert metrics.collision_free_rate([False, False, True, False]) == 0.75
    # None (not checked: a real cell, an attempt stopped before its contacts were judged) counts for neither side.
    assert metrics.collision_free_rate([False, None, True, None]) == 0.5
    assert metrics.collision_free_rate(iter([True, None])) == 0.0  # any iterable, read once
    assert metrics.collision_free_rate([None, None]) is None
    assert metrics.collision_free_rate([]) is None


def test_completion_is_removed_over_placed_and_n_a_without_objects():
    assert metrics.completion(7, 10) == 0.7
    assert metrics.completion(0, 3) == 0.0
    assert metrics.completion(0, 0) is None
    assert metrics.completion(2, None) is None  # a real cell does not know how many objects lie in the bin


def test_first_grasp_success_is_the_share_of_rounds_whose_first_attempt_succeeded():
    assert metrics.first_grasp_success([True, False, True, True]) == 0.75
    assert metrics.first_grasp_success([False]) == 0.0
    assert metrics.first_grasp_success([]) is None


def test_picks_per_hour_and_n_a_without_time():
    assert metrics.picks_per_hour(5, 1800.0) == pytest.approx(10.0)
    assert metrics.picks_per_hour(0, 60.0) == 0.0
    assert metrics.picks_per_hour(3, 0.0) is None


def test_timing_percentiles_interpolate_and_are_n_a_without_values():
    vals = [0.4, 0.1, 0.3, 0.2]
    p = metrics.percentiles(vals)
    assert set(p) == {"p50", "p95"}
    assert p["p50"] == pytest.approx(0.25)  # an even count: the mean of the middle two
    assert p["p95"] == pytest.approx(0.385)  # rank 0.95 * 3 = 2.85: between 0.3 and 0.4
    assert metrics.percentile(np.array([2.0, 4.0]), 50) == 3.0
    assert metrics.percentiles([]) == {"p50": None, "p95": None}
    assert metrics.mean([1.0, 2.0, 6.0]) == 3.0
    assert metrics.mean([]) is None


def test_a_figure_that_does_not_exist_reads_n_a_not_zero_percent():
    assert metrics.percent(None) == "n/a"
    assert metrics.percent(0.0) == "0.0%"
    assert metrics.percent(0.875) == "87.5%"
    assert metrics.percent(0.12345, 2, " ") == "12.35 %"


def _outcome(cycle, kind, attempts, collision=None):
    t = CycleTimings(capture_s=0.01, plan=PlanTimings(pga_s=0.1 * cycle), motion_s=1.0, cycle_s=2.0, sim_s=3.0)
    return PickOutcome(cycle, kind, "", attempts=attempts, collision=collision, timings=t)


def test_run_summary_uses_the_definitions():
    stats = RunStats(objects=4)
    stats.add(_outcome(1, OutcomeKind.PICKED, 2), [True, False])       # one attempt retried within its cycle
    stats.add(_outcome(2, OutcomeKind.COLLISION, 1), [None])          # stopped on the approach: not checked
    stats.add(_outcome(3, OutcomeKind.PICKED, 1), [False])
    s = stats.summary("run.mcap", "test")
    assert s["success_rate"] == metrics.success_rate(2, 4) == 0.5
    assert s["collision_free_rate"] == metrics.collision_free_rate([True, False, None, False]) == pytest.approx(2 / 3)
    assert s["collision_checked_attempts"] == 3 and s["collisions"] == 1
    assert s["completion"] == metrics.completion(2, 4) == 0.5  # picked cycles count as the objects removed
    assert s["plan_time_p50_s"] == pytest.approx(0.2)


def test_an_empty_run_summary_shows_n_a_and_does_not_crash():
    s = RunStats(objects=None).summary("run.mcap", "nothing to do")
    assert s["success_rate"] is None and s["collision_free_rate"] is None and s["completion"] is None
    assert s["cycle_time_mean_s"] is None and s["plan_time_p50_s"] is None
    text = format_summary(s)
    for line in ("success rate", "collision-free", "completion", "plan p50"):
        row = next(r for r in text.splitlines() if r.strip().startswith(line))
        assert "n/a" in row and "0.0%" not in row, row


def test_bench_summary_uses_the_definitions_and_is_n_a_without_rounds():
    from sim_backend.bench import AttemptRow, RoundRow, summarize

    def row(i, success, collision):
        return AttemptRow(round=0, attempt=i, seed=0, objects_left=0, outcome="picked" if success else "missed",
                          success=success, collision=collision, reason="", cycle_wall_s=1.0, cycle_sim_s=2.0,
                          cloud_s=0.0, pga_s=0.0, contacts_s=0.0, grasps_s=0.0, total_s=0.1 * i)

    rnd = RoundRow(round=0, seed=0, objects=4, removed=1, attempts=3, successes=1, completion=0.25,
                   end_reason="x", wall_s=10.0, sim_s=36.0,
                   attempt_rows=(row(1, False, True), row(2, False, None), row(3, True, False)))
    s = summarize([rnd])
    assert s["success_rate"] == metrics.success_rate(1, 3)
    assert s["collision_free_rate"] == 0.5  # the None attempt is left out
    assert s["completion"] == 0.25 and s["first_grasp_success"] == 0.0
    assert s["picks_per_hour_sim"] == pytest.approx(100.0) and s["picks_per_hour_wall"] == pytest.approx(360.0)
    assert s["plan_time_p50_s"] == pytest.approx(0.2)
    empty = summarize([])
    for key in ("success_rate", "collision_free_rate", "completion", "first_grasp_success", "plan_time_p50_s",
                "picks_per_hour_sim"):
        assert empty[key] is None, key


def test_wilson_interval_matches_scipys_for_whole_counts_and_is_n_a_without_outcomes():
    from scipy.stats import binomtest

    for hits, n in ((0, 10), (5, 10), (10, 10), (97, 100), (1, 3)):
        ci = binomtest(hits, n).proportion_ci(confidence_level=0.95, method="wilson")
        assert metrics.wilson_interval(hits, n) == pytest.approx((ci.low, ci.high), abs=1e-9), (hits, n)
    assert metrics.wilson_interval(0, 0) is None
    lo, hi = metrics.wilson_interval(20, 20)
    assert hi == 1.0 and 0.8 < lo < 0.9  # a rate of 100 % is not a point


def test_rate_interval_widens_for_rounds_that_go_all_or_nothing():
    # The same pooled rate, 50 of 100: ten rounds of ten outcomes that go all one way, against 100 rounds of one.
    clustered = metrics.rate_interval([10] * 5 + [0] * 5, [10] * 10, np.random.default_rng(0))
    single = metrics.rate_interval([1] * 50 + [0] * 50, [1] * 100, np.random.default_rng(0))
    pooled = metrics.wilson_interval(50, 100)
    assert single == pytest.approx(pooled, abs=0.02)  # independent outcomes: Wilson's, up to the bootstrap's noise
    assert clustered[1] - clustered[0] > 2.5 * (pooled[1] - pooled[0])
    assert clustered[0] < 0.5 < clustered[1]
    # Every round cleared: Wilson's interval over the pooled count, not the bootstrap's point at 100 %.
    assert metrics.rate_interval([10] * 10, [10] * 10, np.random.default_rng(0)) == metrics.wilson_interval(100, 100)
    # Reproducible from its generator; rounds with nothing counted are left out; nothing counted: n/a.
    a = metrics.rate_interval([9, 10, 7, 10], [10, 10, 10, 10], np.random.default_rng(3))
    assert a == metrics.rate_interval([9, 10, 0, 7, 10], [10, 10, 0, 10, 10], np.random.default_rng(3))
    assert metrics.rate_interval([], [], np.random.default_rng(0)) is None
    assert metrics.interval_text(None) == "n/a" and metrics.interval_text((0.9681, 0.9862)) == "96.8–98.6 %"
