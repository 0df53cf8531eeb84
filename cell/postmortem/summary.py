"""The run's summary: outcomes and failure reasons counted, stage timings, success over the run, faults; as a
JSON-able dict (:func:`summarize`) and as text (:func:`format_summary`)."""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path
from typing import Any


from cell import metrics
from cell.postmortem.read import RunLog

__all__ = ["LOG_LEVEL_NAMES", "fmt", "format_summary", "normalize_reason", "stage_values", "summarize"]

_STAGES = ("capture_s", "cloud_s", "pga_s", "contacts_s", "grasps_s", "plan_total_s", "motion_s", "cycle_s",
           "sim_s")
LOG_LEVEL_NAMES = {0: "unknown", 1: "debug", 2: "info", 3: "warning", 4: "error", 5: "fatal"}


def normalize_reason(reason: str) -> str:
    """A failure reason with its numbers replaced by ``#`` (so "fingers at 3 mm" and "at 0 mm" count together)."""
    return re.sub(r"-?\d+(?:\.\d+)?", "#", reason).strip()


def stage_values(c: dict) -> dict[str, float | None]:
    t = c.get("timings") or {}
    plan = t.get("plan") or {}
    return {"capture_s": t.get("capture_s"), "cloud_s": plan.get("cloud_s"), "pga_s": plan.get("pga_s"),
            "contacts_s": plan.get("contacts_s"), "grasps_s": plan.get("grasps_s"),
            "plan_total_s": plan.get("total_s"), "motion_s": t.get("motion_s"), "cycle_s": t.get("cycle_s"),
            "sim_s": t.get("sim_s")}


def _safety_events(messages) -> list[dict]:
    out, last = [], "normal"
    for m in messages:
        if m.topic != "/robot/state" or not isinstance(m.data, dict):
            continue
        s = m.data.get("safety", "normal")
        if s != last:
            out.append({"t_ns": m.log_time_ns, "safety": s, "mode": m.data.get("mode", ""),
                        "message": m.data.get("message", "")})
            last = s
    return out


def _log_events(messages, min_level: int = 3) -> list[dict]:
    out = []
    for m in messages:
        if m.topic == "/log" and hasattr(m.data, "level") and int(m.data.level) >= min_level:
            out.append({"t_ns": m.log_time_ns, "level": LOG_LEVEL_NAMES.get(int(m.data.level), "?"),
                        "message": str(m.data.message)})
    return out


def summarize(run: RunLog, window: int | None = None) -> dict[str, Any]:
    """The run's summary as a JSON-able dict (keys: file, complete, truncated_detail, metadata, cycles, picked,
    attempts, success_rate, completion, objects, stop_reason, outcomes, failure_reasons, timings, success_over_time,
    faults)."""
    recs = [c.summary for c in run.cycles]
    picked = sum(r.get("kind") == "picked" for r in recs)
    attempts = sum(int(r.get("attempts") or 0) for r in recs)
    objects = None
    if run.run_summary and run.run_summary.get("objects") is not None:
        objects = run.run_summary["objects"]
    elif run.metadata.get("objects", "").isdigit():
        objects = int(run.metadata["objects"])
    outcomes = Counter(r.get("kind", "?") for r in recs)
    reasons = Counter((r.get("kind", "?"), normalize_reason(str(r.get("reason", "")))) for r in recs
                      if r.get("kind") not in ("picked", "bin_empty"))
    timings: dict[str, dict[str, float | None]] = {}
    worked = [r for r in recs if r.get("kind") != "bin_empty"]
    for st in _STAGES:
        pool = recs if st in ("capture_s",) else worked
        vals = [v for v in (stage_values(r)[st] for r in pool) if v is not None]
        if st in ("cloud_s", "pga_s", "contacts_s", "grasps_s", "plan_total_s"):
            vals = [v for r in pool for v in [stage_values(r)[st]]
                    if v is not None and (stage_values(r)["plan_total_s"] or 0) > 0]
        timings[st] = {**metrics.percentiles(vals), "n": len(vals)}
    n = len(recs)
    w = window or max(1, min(10, -(-n // 8)))  # at most ~8 rows
    over_time = []
    cum_p = cum_a = 0
    for i in range(0, n, w):
        block = recs[i:i + w]
        p = sum(r.get("kind") == "picked" for r in block)
        a = sum(int(r.get("attempts") or 0) for r in block)
        cum_p, cum_a = cum_p + p, cum_a + a
        over_time.append({"first": int(block[0]["cycle"]), "last": int(block[-1]["cycle"]), "picked": p,
                          "attempts": a, "success_rate": metrics.success_rate(p, a),
                          "cumulative_success_rate": metrics.success_rate(cum_p, cum_a)})
    all_msgs = [m for c in run.cycles for m in c.messages] + list(run.run_messages)
    all_msgs.sort(key=lambda m: m.log_time_ns)
    t0 = all_msgs[0].log_time_ns if all_msgs else 0
    fault_cycles = [{"cycle": int(r["cycle"]), "reason": r.get("reason", "")} for r in recs if r.get("kind") == "fault"]
    safety = [dict(e, t_s=(e.pop("t_ns") - t0) / 1e9) for e in _safety_events(all_msgs)]
    logs = [dict(e, t_s=(e.pop("t_ns") - t0) / 1e9) for e in _log_events(all_msgs)]
    rs = run.run_summary or {}
    return {
        "file": str(run.path),
        "complete": not run.truncated,
        "truncated_detail": run.detail if run.truncated else "",
        "metadata": {k: _typed(v) for k, v in run.metadata.items() if k != "config"},
        "cycles": n,
        "picked": picked,
        "attempts": attempts,
        "success_rate": metrics.success_rate(picked, attempts),
        "objects": objects,
        "completion": metrics.completion(picked, objects),   # picked cycles as the objects removed
        "stop_reason": rs.get("stop_reason") or ("unknown: the run did not finish its log (killed?)"
                                                 if run.truncated else "unknown"),
        "duration_s": (all_msgs[-1].log_time_ns - t0) / 1e9 if all_msgs else 0.0,
        "outcomes": dict(outcomes.most_common()),
        "failure_reasons": [{"kind": k, "reason": r, "count": c} for (k, r), c in reasons.most_common()],
        # Every attempt but the last of its cycle failed and was backed off: they count in the success rate.
        "retried_attempts": sum(max(int(r.get("attempts") or 0) - 1, 0) for r in recs),
        "timings": timings,
        "success_over_time": over_time,
        "faults": {"cycles": fault_cycles, "safety_events": safety, "log": logs,
                   "recoveries": rs.get("recoveries")},
    }


def _typed(v: Any) -> Any:
    """An MCAP metadata value (always text) as the number or flag it spells, else the text."""
    if not isinstance(v, str):
        return v
    if re.fullmatch(r"-?\d+", v):
        return int(v)
    if re.fullmatch(r"-?(\d+\.\d*|\.\d+)([eE][-+]?\d+)?", v):
        return float(v)
    if v in ("true", "false"):
        return v == "true"
    return v


def fmt(v, unit: str = "", pct: bool = False, nd: int = 3) -> str:
    """A figure for the text reports: ``n/a`` for None, else ``nd`` decimals and ``unit``, or a percentage."""
    if v is None:
        return "n/a"
    return f"{v:.1%}" if pct else f"{v:.{nd}f}{unit}"


def format_summary(s: dict) -> str:
    md = s["metadata"]
    lines = [f"run {Path(s['file']).name}  ({'complete' if s['complete'] else 'TRUNCATED: ' + s['truncated_detail']})",
             f"  started {md.get('started_utc', '?')}  backend {md.get('backend', '?')}  planner "
             f"{md.get('planner', '?')}  seed {md.get('seed', '?')}  objects {md.get('objects', '?')}",
             f"  cycles {s['cycles']}  picked {s['picked']}  attempts {s['attempts']}  success rate "
             f"{fmt(s['success_rate'], pct=True)}  completion {fmt(s['completion'], pct=True)}  "
             f"logged {s['duration_s']:.1f} s",
             f"  stopped because {s['stop_reason']}", "", "outcomes"]
    lines += [f"  {k:<12s} {v:4d}" for k, v in s["outcomes"].items()]
    lines += ["", "failure reasons: cycles that ended without a pick (numbers as #)"]
    lines += [f"  {r['count']:4d}  {r['kind']:<11s} {r['reason']}" for r in s["failure_reasons"]] or ["  none"]
    if s["retried_attempts"]:
        lines.append(f"  {s['retried_attempts']:4d}  attempts failed, backed off and retried within their cycle "
                     "(they count in the success rate: picked / attempts)")
    lines += ["", "timings (s)          p50      p95     n"]
    for st, v in s["timings"].items():
        lines.append(f"  {st:<16s} {fmt(v['p50']):>8s} {fmt(v['p95']):>8s} {v['n']:5d}")
    lines += ["", "success rate over the run"]
    for b in s["success_over_time"]:
        bar = "#" * int(round(10 * (b["success_rate"] or 0)))
        lines.append(f"  cycles {b['first']:3d}-{b['last']:<3d} {b['picked']:2d}/{b['attempts']:<2d} "
                     f"{fmt(b['success_rate'], pct=True):>6s} {bar:<10s} cumulative "
                     f"{fmt(b['cumulative_success_rate'], pct=True)}")
    fl = s["faults"]
    lines += ["", "faults"]
    lines += [f"  cycle {c['cycle']}: {c['reason']}" for c in fl["cycles"]]
    timed = [(e["t_s"], f"robot safety -> {e['safety']} {e['message']}".rstrip()) for e in fl["safety_events"]]
    timed += [(e["t_s"], f"{e['level']}: {e['message']}") for e in fl["log"]]
    lines += [f"  t={t:7.2f}s {text}" for t, text in sorted(timed, key=lambda x: x[0])]
    if fl["recoveries"]:
        lines.append(f"  protective-stop recoveries: {fl['recoveries']}")
    if len(lines) and lines[-1] == "faults":
        lines.append("  none")
    return "\n".join(lines)
