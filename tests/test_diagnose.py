"""The benchmark's failure diagnosis: causes on hand-made attempts, and a sim round's attempts measured."""

from __future__ import annotations

import csv
from dataclasses import asdict, fields

import pytest

from cell.config import CellConfig
from sim_backend.bench import AttemptRow, BenchSetting, run_bench
from sim_backend.diagnose import CAUSES, cause, diagnose, load_attempts, load_left, report_md, write_diagnosis


def _row(**kw) -> dict:
    base = dict(success=False, outcome="missed", reason="nothing held after lift", collision=False, target="obj1",
                held_at_close=True, held_after_lift=False, extent_m=0.04, grasp_width_m=0.05,
                target_mass_kg=0.05, approach_tilt_deg=10.0, top_above_pads_m=0.012, close_force_n=20.0)
    base.update(kw)
    base["extent_ratio"] = (base["extent_m"] / base["grasp_width_m"]
                            if base["extent_m"] is not None and base["grasp_width_m"] else None)
    return base


@pytest.mark.parametrize("kw, expected", [
    (dict(success=True), None),
    (dict(outcome="no_grasp", reason="planner failed: x raised"), "planner failed"),
    (dict(outcome="unreachable", reason="none reachable"), "unreachable"),
    (dict(outcome="collision", reason="Approach: joint 2 still 0.1 rad ... arm blocked"), "arm blocked"),
    (dict(outcome="collision", collision=True, reason="touched bin"), "collision before closing"),
    (dict(outcome="dropped", reason="nothing held before release"), "dropped in transport"),
    (dict(outcome="dropped", reason="released, but nothing arrived in the place bin"), "not delivered at the release"),
    (dict(target=None, held_at_close=False), "no object at the contact"),
    (dict(held_at_close=False), "closed beside the object"),
    (dict(held_after_lift=True), "held, reported empty"),
    (dict(), "lost in the lift"),
    (dict(held_at_close=None, held_after_lift=None), "other"),
])
def test_each_failure_gets_the_first_cause_that_fits(kw, expected):
    assert cause(_row(**kw)) == expected


def test_causes_are_counted_most_frequent_first_and_factors_binned():
    rows = [_row(success=True, target_mass_kg=0.15)] * 3 + [_row(target_mass_kg=0.02)] * 2 + [
        _row(held_at_close=False, target_mass_kg=0.02)]
    d = diagnose(rows)
    assert d["attempts"] == 6 and d["failures"] == 3
    assert list(d["causes"].items()) == [("lost in the lift", 2), ("closed beside the object", 1)]
    mass = {b["lo"]: (b["attempts"], b["success_rate"]) for b in d["factors"]["target_mass_kg"]["bins"]}
    assert mass[0.0] == (3, 0.0) and mass[0.1] == (3, 1.0)
    md = report_md(d)
    assert "| lost in the lift | 2 | 67 % |" in md and "target mass (kg)" in md
    assert set(d["causes"]) <= set(CAUSES)


def test_the_lean_of_the_contact_normal_is_read_against_the_friction_angle_and_models_are_ranked():
    # atan(0.5) = 26.6 deg: a normal leaning 35 deg off the closing line is outside the friction cone.
    rows = [_row(target="cone", contact_angle_deg=35.0, target_friction=0.5, lever_arm_m=0.001)] * 3 + [
        _row(target="block", success=True, contact_angle_deg=4.0, target_friction=0.5, lever_arm_m=0.015)] * 2 + [
        _row(target="block", held_at_close=False, contact_angle_deg=None, target_friction=0.5, lever_arm_m=None)]
    for a in rows:  # as load_attempts derives it
        a["friction_margin_deg"] = (26.565 - a["contact_angle_deg"]) if a["contact_angle_deg"] is not None else None
    d = diagnose(rows)
    margin = {b["lo"]: (b["attempts"], b["success_rate"]) for b in d["factors"]["friction_margin_deg"]["bins"]}
    assert margin == {-10.0: (3, 0.0), 20.0: (2, 1.0)}
    lean = {b["lo"]: b["attempts"] for b in d["factors"]["contact_angle_deg"]["bins"]}
    assert lean == {0.0: 2, 30.0: 3}
    lever = {b["lo"]: b["attempts"] for b in d["factors"]["lever_arm_m"]["bins"]}
    assert lever == {0.0: 3, 0.01: 2}
    # Worst model first, with its most frequent cause.
    assert list(d["models"]) == ["cone", "block"]
    assert d["models"]["cone"]["top_cause"] == "lost in the lift" and d["models"]["block"]["attempts"] == 3
    assert d["models"]["block"]["top_cause"] == "closed beside the object"
    md = report_md(d)
    assert "| cone | 3 | 0.0 % | lost in the lift |" in md and "| block | 3 | 66.7 % |" in md


def test_the_friction_margin_is_derived_when_a_folder_is_loaded(tmp_path):
    row = AttemptRow(0, 1, 0, 1, "missed", False, False, "nothing held after lift", 0, 0, 0, 0, 0, 0, 0,
                     target="cone", target_friction=1.0, contact_angle_deg=50.0, lever_arm_m=0.002)
    with open(tmp_path / "attempts.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[fl.name for fl in fields(AttemptRow)])
        w.writeheader()
        w.writerow(asdict(row))
    (a,) = load_attempts(tmp_path)
    assert a["friction_margin_deg"] == pytest.approx(45.0 - 50.0) and a["lever_arm_m"] == pytest.approx(0.002)


def test_what_a_blocked_approach_touched_is_counted_by_kind():
    from sim_backend.diagnose import touched_kinds

    assert touched_kinds("target ru1:finger_left; target ru1:finger_right") == ("the target with the finger",)
    assert touched_kinds("bin:link6; ru2:finger_left; ground:palm") == (
        "another object with the finger", "bin with the palm/arm", "ground with the palm/arm")
    assert touched_kinds("") == ("nothing",)
    blocked = dict(outcome="collision", reason="Approach: joint 2 still 0.02 rad ... arm blocked", held_at_close=None)
    rows = [_row(touched_before_close="bin:link6", **blocked), _row(touched_before_close="target a:finger_left",
                                                                    **blocked),
            _row(touched_before_close="target b:finger_right; bin:link5", **blocked),
            _row(touched_before_close="ground:link6"),            # not blocked: not counted
            _row(touched_before_close=None, **blocked)]           # an old folder: not measured
    d = diagnose(rows)
    assert d["arm_blocked_touched"] == {"bin with the palm/arm": 2, "the target with the finger": 2}
    assert "| bin with the palm/arm | 2 |" in report_md(d)


def test_near_misses_are_counted_apart_from_collisions():
    rows = [_row(success=True, near_before_close="ru2:finger_left"),
            _row(success=True, near_before_close=""),
            _row(collision=True, touched_before_close="ru3:finger_left", near_before_close="ru2:finger_right"),
            _row(success=True, near_before_close="bin:link6; ru4:finger_right")]
    d = diagnose(rows)
    assert d["near_misses"] == 2   # the collision is not a near miss as well
    assert "2 attempts without a collision came within" in report_md(d)
    old = diagnose([_row(success=True, near_before_close=None)])   # a folder made before the column
    assert old["near_misses"] is None and "contact margin" not in report_md(old)


@pytest.mark.sim
@pytest.mark.slow
def test_a_sim_round_records_what_the_simulator_knew_about_each_attempt(tmp_path):
    setting = BenchSetting(planner="geometric", objects=3, rounds=1, seed=2, noise=False)
    folder, s = run_bench(setting, tmp_path, progress=lambda *_: None)
    with open(folder / "attempts.csv", newline="") as f:
        header = next(csv.reader(f))
    assert header == [fl.name for fl in fields(AttemptRow)]
    rows = load_attempts(folder)
    executed = [a for a in rows if a["held_at_close"] is not None]
    assert executed, "no attempt reached the close"
    for a in executed:
        assert 0.0 <= a["approach_tilt_deg"] <= 90.0 and a["grasp_width_m"] > 0
        assert a["touched_before_close"] is not None   # measured ("" when nothing was touched)
        assert a["near_before_close"] is not None
        assert a["search"] is None   # the geometric planner names no searches
        # The opening the approach started with, and the one the close began from (a push only widens it).
        assert a["opening_m"] > a["grasp_width_m"] and a["pushed_open_m"] > -0.003
        # ... its pads as far outside the contacts as the swept check found room for, within the gripper's limits.
        grip = CellConfig().gripper
        assert grip.approach_clearance - 1e-6 <= a["pad_room_m"] <= grip.approach_clearance_max + 1e-6
        if a["success"]:  # a pick: the pads held its object at the close and after the lift
            assert a["held_at_close"] and a["held_after_lift"] and a["close_force_n"] > 0 and a["target"]
            # ... on surfaces whose normals lie near the closing line, within reach of its weight's lever.
            assert 0.0 <= a["contact_angle_deg"] < 60.0 and 0.0 <= a["lever_arm_m"] < 0.1
    # The objects still in the bin at the round's end, each with where it lies.
    with open(folder / "rounds.csv", newline="") as f:
        (r,) = csv.DictReader(f)
    left = load_left(folder)
    assert left is not None and len(left) <= int(r["objects"]) - int(r["removed"])
    assert all(o["end"] == r["end_reason"].split(":")[0] and 0.0 < o["height_m"] < 0.2 for o in left)
    md = write_diagnosis(folder)
    assert (folder / "diagnose.md").read_text().strip() == md.strip()
    assert f"of {len(rows)} attempts failed" in md
    # Old result folders without the diagnostic columns still load (None where not measured).
    old = AttemptRow(**{k: v for k, v in asdict(AttemptRow(0, 1, 0, 1, "missed", False, None, "x", 0, 0, 0, 0, 0, 0,
                                                            0)).items()})
    assert old.target is None and old.held_at_close is None


def test_the_objects_left_at_the_rounds_ends_are_counted_by_how_the_round_ended(tmp_path):
    from sim_backend.diagnose import left_md, left_summary, load_left, wall_room_m

    assert wall_room_m() == pytest.approx(0.020)   # a 12 mm finger and its 8 mm clearance
    with open(tmp_path / "left.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["round", "end_reason", "name", "wall_gap_m", "height_m", "on_object"])
        w.writerow([0, "no grasp: all 3 candidates are blocked", "pyramid", 0.08, 0.035, False])
        w.writerow([1, "no grasp: O-PointNet found no contact", "t_bar", -0.003, 0.05, False])
        w.writerow([1, "no grasp: O-PointNet found no contact", "rod", 0.019, 0.026, True])
        w.writerow([2, "2 consecutive failures", "cone", 0.05, 0.045, False])
    s = left_summary(load_left(tmp_path))
    assert s["objects"] == 4
    assert s["by_end"] == {"no grasp": {"objects": 3, "at_wall": 2, "on_object": 1},
                           "2 consecutive failures": {"objects": 1, "at_wall": 0, "on_object": 0}}
    assert s["by_model"]["t_bar"] == {"objects": 1, "at_wall": 1, "on_object": 0}
    md = left_md(s)
    assert "| no grasp | 3 | 2 | 1 |" in md and "within 20 mm of a wall" in md
    assert load_left(tmp_path / "missing") is None   # a folder made before left.csv


def test_success_is_given_by_the_search_that_found_the_grasp():
    rows = ([_row(success=True, search="top # PGAs")] * 3 + [_row(search="top # PGAs")]
            + [_row(search="those tilted # deg about their baseline")] * 2 + [_row(success=True, search=None)])
    d = diagnose(rows)
    assert d["searches"] == {"top # PGAs": {"attempts": 4, "successes": 3, "success_rate": 0.75},
                             "those tilted # deg about their baseline": {"attempts": 2, "successes": 0,
                                                                          "success_rate": 0.0}}
    assert "| top # PGAs | 4 | 75.0 % |" in report_md(d)
    # The learned planner's steps: the last one found the grasp; counts are folded.
    from sim_backend.bench import search_name

    assert search_name(("top 2 PGAs", "3 further PGAs")) == "# further PGAs"
    assert search_name(("top 2 PGAs", "rim couples without O-PointNet in 60 tiles (none clear)",
                        "those tilted 10 deg about their baseline")) == "those tilted # deg about their baseline"
    assert search_name(()) == ""
