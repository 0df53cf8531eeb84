"""Replay: today's planner on the frames logged in a run, its choices compared with the logged ones (or with
another planner replayed on the same frames)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from cell.errors import CellError
from cell.postmortem.cycle import frame_of, grasp_from_record
from cell.postmortem.read import RunLog, run_config
from planning.planner import DEFAULT_PLANNER

__all__ = ["SAME_ANGLE_DEG", "SAME_CENTRE_M", "SAME_WIDTH_M", "compare_grasps", "format_replay", "replay"]

#: Two grasps are "the same choice" when their centres are this close (m) and their approach directions and
#: baseline axes within this angle (deg), widths within this (m).
SAME_CENTRE_M = 0.01
SAME_ANGLE_DEG = 10.0
SAME_WIDTH_M = 0.01


def compare_grasps(logged, replayed) -> tuple[bool, dict[str, float]]:
    """(same choice?, differences): centre distance (m), approach and baseline-axis angles (deg), width (m)."""
    dc = float(np.linalg.norm(logged.center - replayed.center))
    da = float(np.degrees(np.arccos(np.clip(logged.approach @ replayed.approach, -1, 1))))
    db = float(np.degrees(np.arccos(np.clip(abs(logged.baseline @ replayed.baseline), 0, 1))))
    dw = float(abs(logged.width - replayed.width))
    same = dc <= SAME_CENTRE_M and da <= SAME_ANGLE_DEG and db <= SAME_ANGLE_DEG and dw <= SAME_WIDTH_M
    return same, {"centre_m": dc, "approach_deg": da, "baseline_deg": db, "width_m": dw}


def replay(run: RunLog, planner_name: str = DEFAULT_PLANNER, cycles: list[int] | None = None,
           baseline: str | None = None) -> dict[str, Any]:
    """Run ``planner_name`` on every logged capture (or ``cycles``) and compare its choice with the reference:
    the logged choice, or with ``baseline`` the choice of that planner replayed on the same frames (a regression
    check free of the log's depth quantization).

    Each compared cycle is ``same`` (top choices agree within the tolerances), ``near`` (they do not, but the
    reference choice is one of the replay's clear grasps) or ``differs``; cycles without a logged plan or images
    are ``skipped``."""
    from planning.planner import make_planner

    cfg, note = run_config(run)
    planner = make_planner(planner_name, cfg)
    ref_planner = make_planner(baseline, cfg) if baseline else None
    ref_name = f"replayed {baseline}" if baseline else "logged"
    bin_geom = cfg.bin.geometry()
    rows = []
    for c in run.cycles:
        if cycles is not None and c.cycle not in cycles:
            continue
        plan = c.topic("/planning/plan")
        row: dict[str, Any] = {"cycle": c.cycle, "outcome": c.summary.get("kind")}
        if not plan:
            rows.append(dict(row, status="skipped", detail="no plan logged in this cycle"))
            continue
        frame = frame_of(c)
        if frame is None:
            rows.append(dict(row, status="skipped", detail="no images logged (logging.record_images off?)"))
            continue
        t0 = time.perf_counter()
        try:
            result = planner.plan(frame, bin_geom)
            row["plan_s"] = time.perf_counter() - t0
            if ref_planner is not None:
                ref_result = ref_planner.plan(frame, bin_geom)
                ref, ref_reason = (ref_result.grasps[0] if ref_result.grasps else None), ref_result.reason
            else:
                ref, ref_reason = grasp_from_record(plan[-1].data.get("chosen")), plan[-1].data.get("reason")
        except CellError as err:
            rows.append(dict(row, status="differs", detail=f"a replayed planner failed: {err}"))
            continue
        mine = result.grasps[0] if result.grasps else None
        row["replayed_grasps"] = len(result.grasps)
        row["logged_grasps"] = plan[-1].data.get("counts", {}).get("grasps")
        if ref is None and mine is None:
            row.update(status="same", detail=f"no grasp either time ({result.reason or ref_reason})")
        elif ref is None:
            row.update(status="differs", detail=f"{ref_name}: none ({ref_reason}); replay finds a grasp of score "
                                                f"{mine.score:.2f}")
        elif mine is None:
            row.update(status="differs", detail=f"{ref_name} has a grasp; replay finds none ({result.reason})")
        else:
            same, diff = compare_grasps(ref, mine)
            rank = next((i for i, g in enumerate(result.grasps) if compare_grasps(ref, g)[0]), None)
            status = "same" if same else ("near" if rank is not None else "differs")
            row.update(status=status, diff=diff, reference_rank_in_replay=rank,
                       detail=(f"centre {diff['centre_m'] * 1000:.1f} mm apart (heights {ref.center[2]:.3f} / "
                               f"{mine.center[2]:.3f} m), approach {diff['approach_deg']:.1f} deg, baseline "
                               f"{diff['baseline_deg']:.1f} deg, width {diff['width_m'] * 1000:.1f} mm"
                               + (f"; the {ref_name} choice is the replay's #{rank + 1}" if status == "near" else "")))
        rows.append(row)
    compared = [r for r in rows if r["status"] != "skipped"]
    return {"planner": planner_name, "reference": ref_name, "logged_planner": run.metadata.get("planner", "?"),
            "config_note": note,
            "tolerance": {"centre_m": SAME_CENTRE_M, "angle_deg": SAME_ANGLE_DEG, "width_m": SAME_WIDTH_M},
            "compared": len(compared), "same": sum(r["status"] == "same" for r in compared),
            "near": [r["cycle"] for r in compared if r["status"] == "near"],
            "differs": [r["cycle"] for r in compared if r["status"] == "differs"], "cycles": rows}


def format_replay(r: dict) -> str:
    lines = [f"replay: planner {r['planner']} on the frames of a {r['logged_planner']} run, against the "
             f"{r['reference']} choice (same = centre within {r['tolerance']['centre_m'] * 1000:.0f} mm, angles "
             f"within {r['tolerance']['angle_deg']:.0f} deg, width within {r['tolerance']['width_m'] * 1000:.0f} mm)"]
    if r["config_note"]:
        lines.append(f"  note: {r['config_note']}")
    for row in r["cycles"]:
        lines.append(f"  cycle {row['cycle']:3d} {row['outcome'] or '?':<11s} {row['status']:<8s} {row.get('detail', '')}")
    lines.append(f"  {r['same']}/{r['compared']} choices the same; near (the {r['reference']} choice is among the "
                 f"replay's clear grasps) in cycles {r['near'] or 'none'}; differs in cycles {r['differs'] or 'none'}")
    if r["reference"] == "logged":
        lines.append("  (the log keeps depth as 16UC1 millimetres; a sim camera's float depth planned differently "
                     "can flip near-ties even for the run's own planner: --baseline OLD compares two replays)")
    return "\n".join(lines)
