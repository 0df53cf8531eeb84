"""``python -m cell.postmortem logs/RUN.mcap``: what happened in a run, from its MCAP file alone.

Default: the run's summary (cycles, outcomes and failure reasons counted, per-stage timings p50/p95, success rate
over the run, faults: fault cycles, safety stops seen on /robot/state, warnings and errors from /log).

- ``--json``: the same as JSON on stdout (stable keys, see :func:`summarize`).
- ``--cycle N``: everything recorded about cycle N, and PNGs in ``--out``: the depth and colour images with the
  PGA tiles and their scores, the candidate grasps and the chosen one drawn; the robot's TCP path (from the
  base->tcp transforms logged with /robot/state).
- ``--plots``: PNG plots of the stage timings and the outcomes over the run in ``--out``.
- ``--replay``: runs today's planner (``--planner``, default the learned one) on the frames logged in the run, with the
  run's own config, and reports each cycle where its choice differs from the logged one (a regression check
  after retraining or a planner change); ``--baseline OLD`` compares with planner OLD replayed on the same
  frames instead (the log keeps depth in millimetres, so a sim run's own planner can differ from its log).

A run's messages are grouped into cycles in file order: a cycle is everything written after the previous
/cycle/summary up to and including its own. A truncated file (a run that was killed) is read up to its last
complete cycle, with a warning on stderr; what the unfinished cycle wrote is left out. Bad input (no such file,
not an MCAP file, no such cycle) is one ``error:`` line and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cell.errors import CellError, InputError
from cell.mcap_read import LoggedMessage, read_log
from planning.planner import DEFAULT_PLANNER

__all__ = ["CycleLog", "RunLog", "cycle_report", "load_run", "main", "replay", "summarize"]

#: Two grasps are "the same choice" when their centres are this close (m) and their approach directions and
#: baseline axes within this angle (deg), widths within this (m).
SAME_CENTRE_M = 0.01
SAME_ANGLE_DEG = 10.0
SAME_WIDTH_M = 0.01

_STAGES = ("capture_s", "cloud_s", "pga_s", "contacts_s", "grasps_s", "plan_total_s", "motion_s", "cycle_s",
           "sim_s")
_LOG_LEVEL_NAMES = {0: "unknown", 1: "debug", 2: "info", 3: "warning", 4: "error", 5: "fatal"}


# --------------------------------------------------------------------------------------------------------------
# Reading


@dataclass(frozen=True, eq=False)
class CycleLog:
    """One finished cycle: its /cycle/summary record and every message written during it (file order)."""

    cycle: int
    summary: dict
    messages: tuple[LoggedMessage, ...]

    def topic(self, name: str) -> list[LoggedMessage]:
        return [m for m in self.messages if m.topic == name]

    @property
    def t_start_ns(self) -> int:
        return self.messages[0].log_time_ns

    @property
    def t_end_ns(self) -> int:
        return self.messages[-1].log_time_ns


@dataclass(frozen=True, eq=False)
class RunLog:
    path: Path
    metadata: dict[str, str]
    cycles: tuple[CycleLog, ...]
    run_summary: dict | None
    truncated: bool
    detail: str
    #: messages of a cycle that never finished (a killed run), left out of ``cycles``
    unfinished: tuple[LoggedMessage, ...] = ()
    #: messages outside any cycle (before the first one, after the last: run start/end events, the run summary)
    run_messages: tuple[LoggedMessage, ...] = field(default=())

    def cycle(self, n: int) -> CycleLog:
        for c in self.cycles:
            if c.cycle == n:
                return c
        have = f"cycles {self.cycles[0].cycle}..{self.cycles[-1].cycle}" if self.cycles else "no finished cycle"
        raise InputError(f"cycle {n} is not in {self.path.name} ({have}). Fix: pass --cycle with one of those")

    def warning(self) -> str:
        if not self.truncated:
            return ""
        last = self.cycles[-1].cycle if self.cycles else 0
        return (f"warning: {self.path.name} is truncated ({self.detail or 'no footer'}); read up to its last "
                f"complete cycle ({last}); {len(self.unfinished)} messages of an unfinished cycle left out")


def load_run(path: Path | str) -> RunLog:
    """Read ``path`` (complete or truncated) and group its messages into cycles."""
    path = Path(path)
    log = read_log(path)
    cycles: list[CycleLog] = []
    pending: list[LoggedMessage] = []
    run_msgs: list[LoggedMessage] = []
    run_summary = None
    undecoded = 0
    for m in log.messages:
        if isinstance(m.data, (bytes, bytearray)):  # the reader could not decode it (named in log.detail)
            undecoded += 1
            continue
        if m.topic == "/run/summary":
            run_summary = m.data if isinstance(m.data, dict) else None
            run_msgs.append(m)
            continue
        pending.append(m)
        if m.topic == "/cycle/summary" and isinstance(m.data, dict) and "cycle" in m.data:
            cycles.append(CycleLog(int(m.data["cycle"]), m.data, tuple(pending)))
            pending = []
    unfinished: tuple[LoggedMessage, ...] = ()
    if log.truncated:
        unfinished = tuple(pending)
    else:
        run_msgs.extend(pending)  # run_end events, the last robot states
    detail = log.detail
    if undecoded:
        print(f"warning: {path.name}: {undecoded} messages did not decode and are left out ({log.detail})",
              file=sys.stderr)
    return RunLog(path, dict(log.metadata.get("run", {})), tuple(cycles), run_summary, log.truncated, detail,
                  unfinished, tuple(run_msgs))


def run_config(run: RunLog):
    """The run's own config (metadata ``config``), or the defaults with a note when it is missing/unreadable."""
    from cell.config import CellConfig, parse_config

    raw = run.metadata.get("config")
    if raw:
        try:
            return parse_config(json.loads(raw), f"{run.path.name} metadata"), ""
        except (CellError, ValueError) as err:
            return CellConfig(), f"the run's config does not load today ({err}); using the defaults"
    return CellConfig(), "the file has no config metadata; using the defaults"


# --------------------------------------------------------------------------------------------------------------
# Summary


def _pct(vals: list[float], q: float) -> float | None:
    return float(np.percentile(vals, q)) if vals else None


def normalize_reason(reason: str) -> str:
    """A failure reason with its numbers replaced by ``#`` (so "fingers at 3 mm" and "at 0 mm" count together)."""
    return re.sub(r"-?\d+(?:\.\d+)?", "#", reason).strip()


def _stage_values(c: dict) -> dict[str, float | None]:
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
            out.append({"t_ns": m.log_time_ns, "level": _LOG_LEVEL_NAMES.get(int(m.data.level), "?"),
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
        vals = [v for v in (_stage_values(r)[st] for r in pool) if v is not None]
        if st in ("cloud_s", "pga_s", "contacts_s", "grasps_s", "plan_total_s"):
            vals = [v for r in pool for v in [_stage_values(r)[st]]
                    if v is not None and (_stage_values(r)["plan_total_s"] or 0) > 0]
        timings[st] = {"p50": _pct(vals, 50), "p95": _pct(vals, 95), "n": len(vals)}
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
                          "attempts": a, "success_rate": p / a if a else None,
                          "cumulative_success_rate": cum_p / cum_a if cum_a else None})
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
        "success_rate": picked / attempts if attempts else None,
        "objects": objects,
        "completion": picked / objects if objects else None,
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


def _f(v, unit: str = "", pct: bool = False, nd: int = 3) -> str:
    if v is None:
        return "n/a"
    return f"{v:.1%}" if pct else f"{v:.{nd}f}{unit}"


def format_summary(s: dict) -> str:
    md = s["metadata"]
    lines = [f"run {Path(s['file']).name}  ({'complete' if s['complete'] else 'TRUNCATED: ' + s['truncated_detail']})",
             f"  started {md.get('started_utc', '?')}  backend {md.get('backend', '?')}  planner "
             f"{md.get('planner', '?')}  seed {md.get('seed', '?')}  objects {md.get('objects', '?')}",
             f"  cycles {s['cycles']}  picked {s['picked']}  attempts {s['attempts']}  success rate "
             f"{_f(s['success_rate'], pct=True)}  completion {_f(s['completion'], pct=True)}  "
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
        lines.append(f"  {st:<16s} {_f(v['p50']):>8s} {_f(v['p95']):>8s} {v['n']:5d}")
    lines += ["", "success rate over the run"]
    for b in s["success_over_time"]:
        bar = "#" * int(round(10 * (b["success_rate"] or 0)))
        lines.append(f"  cycles {b['first']:3d}-{b['last']:<3d} {b['picked']:2d}/{b['attempts']:<2d} "
                     f"{_f(b['success_rate'], pct=True):>6s} {bar:<10s} cumulative "
                     f"{_f(b['cumulative_success_rate'], pct=True)}")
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


# --------------------------------------------------------------------------------------------------------------
# One cycle


def _quat_R(q) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()


def _transform(msg) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = _quat_R(msg.rotation)
    T[:3, 3] = [msg.translation.x, msg.translation.y, msg.translation.z]
    return T


def frame_of(c: CycleLog):
    """The cycle's capture as an :class:`cell.types.RGBDFrame` (depth from 16UC1 mm), or None without images."""
    import cv2

    from cell.types import CameraIntrinsics, RGBDFrame

    depth, color, calib = c.topic("/camera/depth"), c.topic("/camera/color"), c.topic("/camera/calibration")
    cams = [m for m in c.topic("/tf") if getattr(m.data, "child_frame_id", "") == "camera"]
    if not (depth and color and calib and cams):
        return None
    d, k = depth[-1].data, calib[-1].data
    z = np.frombuffer(d.data, dtype="<u2").reshape(d.height, d.width).astype(np.float32) / 1000.0
    bgr = cv2.imdecode(np.frombuffer(color[-1].data.data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        return None
    K = np.asarray(k.K, dtype=float).reshape(3, 3)
    intr = CameraIntrinsics(int(k.width), int(k.height), K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    return RGBDFrame(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), z, intr, _transform(cams[-1].data),
                     stamp_s=depth[-1].log_time_ns / 1e9, frame_id=c.cycle)


def _grasp_from_record(r: dict | None):
    from cell.types import Grasp

    if not r:
        return None
    try:
        return Grasp(np.asarray(r["contact"], float), float(r["width"]), np.asarray(r["approach"], float),
                     np.asarray(r["baseline"], float), score=float(r["score"] if r["score"] is not None else np.nan),
                     tile_index=int(r["tile_index"]))
    except (CellError, KeyError, TypeError, ValueError):
        return None


def _candidates(c: CycleLog) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
    """(centre, baseline, width, score) of every grasp marker on /planning/grasps except the chosen one."""
    out = []
    for m in c.topic("/planning/grasps")[-1:]:
        for e in m.data.entities:
            if e.id == "chosen" or not e.lines:
                continue
            meta = {kv.key: kv.value for kv in e.metadata}
            pose = e.lines[0].pose  # the stem's pose is the grasp frame at the grasp centre
            R = _quat_R(pose.orientation)
            centre = np.array([pose.position.x, pose.position.y, pose.position.z])
            out.append((centre, R[:, 0], float(meta.get("width", 0.0)), float(meta.get("score", "nan"))))
    return out


def _tree_state_before(run: RunLog, n: int) -> dict[str, str]:
    """Each node's status in the last /tree/status before cycle ``n`` (the previous cycle's end)."""
    for c in reversed([c for c in run.cycles if c.cycle < n]):
        trees = c.topic("/tree/status")
        if trees:
            return {x["name"]: x["status"] for x in trees[-1].data.get("nodes", [])}
    return {}


def _tree_timeline(c: CycleLog, before: dict[str, str] | None = None) -> list[tuple[float, str, str, str]]:
    """(t from cycle start, node, status, feedback) whenever a leaf node's status changed (INVALID left out: a
    node reset for the next cycle). A node that started and finished within one tick shows only its end.
    ``before``: the statuses the cycle started from (py_trees keeps a node's last status until it runs again, so
    without them every node would seem to change at the cycle's first snapshot)."""
    seen: dict[str, str] = dict(before or {})
    out = []
    t0 = c.t_start_ns
    composites = {"Cell", "Pick cycle", "Try candidates", "Attempt or back off", "Attempt", "Back off"}
    for m in c.topic("/tree/status"):
        for n in m.data.get("nodes", []):
            name, st = n["name"], n["status"]
            if name in composites:
                continue
            if seen.get(name) != st and st != "INVALID":
                out.append(((m.log_time_ns - t0) / 1e9, name, st, n.get("feedback", "")))
            seen[name] = st
    return out


def _tcp_path(c: CycleLog) -> np.ndarray:
    pts = [[m.data.translation.x, m.data.translation.y, m.data.translation.z] for m in c.topic("/tf")
           if getattr(m.data, "child_frame_id", "") == "tcp"]
    return np.asarray(pts, dtype=float).reshape(-1, 3)


def cycle_report(run: RunLog, n: int) -> dict[str, Any]:
    """Everything recorded about cycle ``n`` (JSON-able)."""
    c = run.cycle(n)
    plan = c.topic("/planning/plan")
    tiles = c.topic("/perception/pga_tiles")
    tile_list = tiles[-1].data.get("tiles", []) if tiles else []
    path = _tcp_path(c)
    states = c.topic("/robot/state")
    t0 = c.t_start_ns
    return {
        "cycle": n,
        "summary": c.summary,
        "duration_logged_s": (c.t_end_ns - t0) / 1e9,
        "plan": plan[-1].data if plan else None,
        "tiles": {"total": len(tile_list), "pga": sum(t["is_pga"] for t in tile_list),
                  "selected": [t for t in tile_list if t["selected"]],
                  "best": sorted(tile_list, key=lambda t: -(t["score"] or 0))[:5]},
        "candidates_drawn": len(_candidates(c)),
        "tree": [{"t_s": t, "node": name, "status": st, "feedback": fb}
                 for t, name, st, fb in _tree_timeline(c, _tree_state_before(run, n))],
        "log": [{"t_s": (m.log_time_ns - t0) / 1e9, "level": _LOG_LEVEL_NAMES.get(int(m.data.level), "?"),
                 "message": str(m.data.message)} for m in c.topic("/log") if hasattr(m.data, "level")],
        "robot": {"states": len(states), "tcp_samples": len(path),
                  "tcp_path_length_m": float(np.linalg.norm(np.diff(path, axis=0), axis=1).sum()) if len(path) > 1
                  else 0.0,
                  "tcp_start": path[0].tolist() if len(path) else None,
                  "tcp_end": path[-1].tolist() if len(path) else None,
                  "safety": sorted({m.data.get("safety", "?") for m in states})},
        "images": bool(c.topic("/camera/depth")),
    }


def format_cycle(r: dict) -> str:
    s = r["summary"]
    t = s.get("timings", {})
    p = t.get("plan", {})
    lines = [f"cycle {r['cycle']}: {s.get('kind')} - {s.get('reason')}",
             f"  attempts {s.get('attempts')}  collision {s.get('collision')}  logged {r['duration_logged_s']:.2f} s",
             f"  timings: capture {_f(t.get('capture_s'))}  plan {_f(p.get('total_s'))} (cloud {_f(p.get('cloud_s'))} "
             f"pga {_f(p.get('pga_s'))} contacts {_f(p.get('contacts_s'))} grasps {_f(p.get('grasps_s'))})  "
             f"motion {_f(t.get('motion_s'))}  cycle {_f(t.get('cycle_s'))}  sim {_f(t.get('sim_s'))}"]
    g = s.get("grasp")
    if g:
        lines.append(f"  executed grasp: contact {np.round(g['contact'], 3).tolist()} width {g['width'] * 1000:.0f} mm "
                     f"score {_f(g['score'], nd=2)} tile {g['tile_index']}")
    pl = r["plan"]
    if pl:
        cn = pl["counts"]
        lines.append(f"  plan: {cn['tiles']} tiles, {cn['pga_tiles']} PGAs, selected {pl['selected_tiles']}, "
                     f"{cn['candidates']} candidates, {cn['grasps']} clear grasps"
                     + (f"; reason: {pl['reason']}" if pl["reason"] else ""))
        ch = pl.get("chosen")
        if ch:
            lines.append(f"  planner's choice: contact {np.round(ch['contact'], 3).tolist()} width "
                         f"{ch['width'] * 1000:.0f} mm score {_f(ch['score'], nd=2)} tile {ch['tile_index']}")
    tl = r["tiles"]
    # The rule-based step 1 counts antipodal couples per tile; PGAs-Net gives a score only (no couples counted).
    counted = any(x["n_couples"] for x in tl["best"])

    def tile_text(x: dict) -> str:
        notes = ([f"{x['n_couples']} couples"] if counted else []) + (["selected"] if x["selected"] else [])
        return f"#{x['index']} {_f(x['score'], nd=2)}" + (f" ({', '.join(notes)})" if notes else "")

    lines.append("  best tiles" + ("" if counted else " (score; this planner counts no couples)") + ": "
                 + ", ".join(tile_text(x) for x in tl["best"]))
    lines.append("  tree:")
    lines += [f"    +{e['t_s']:6.2f}s  {e['node']:<32s} {e['status'].lower():<8s} {e['feedback']}" for e in r["tree"]]
    if r["log"]:
        lines.append("  log:")
        lines += [f"    +{e['t_s']:6.2f}s  {e['level']}: {e['message']}" for e in r["log"]]
    rb = r["robot"]
    lines.append(f"  robot: {rb['states']} states, TCP path {rb['tcp_path_length_m']:.2f} m over {rb['tcp_samples']} "
                 f"samples, safety seen {rb['safety']}")
    return "\n".join(lines)


def _project(frame, pts_base: np.ndarray) -> np.ndarray | None:
    T_cam_base = np.linalg.inv(frame.T_base_camera)
    p = pts_base @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
    if np.any(p[:, 2] <= 1e-6):
        return None
    K = frame.intrinsics.K
    return np.stack([K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]], axis=1)


def executed_and_first_choice(c: CycleLog):
    """(the grasp the cycle executed: its last attempt's, from /cycle/summary; the planner's first choice, from
    /planning/plan, or None when it is the same grasp)."""
    executed = _grasp_from_record(c.summary.get("grasp"))
    plan = c.topic("/planning/plan")
    first = _grasp_from_record(plan[-1].data.get("chosen")) if plan else None
    if executed is not None and first is not None and np.allclose(executed.contact, first.contact) and \
            abs(executed.width - first.width) < 1e-9:
        first = None
    return executed, first


def tile_labels(tiles: list[dict], font_h: int = 11, char_w: int = 7) -> list[tuple[dict, tuple[int, int, int, int]]]:
    """The tiles whose score is written and the text box (x0, y0, x1, y1) of each: selected tiles first, then
    PGAs by score; a label that would overlap one already placed is left out (tiles overlap, their centres
    crowd), so no two scores are drawn over each other."""
    order = sorted((t for t in tiles if t["is_pga"] or t["selected"]),
                   key=lambda t: (not t["selected"], -(t["score"] or 0.0)))
    placed: list[tuple[dict, tuple[int, int, int, int]]] = []
    for t in order:
        w = char_w * 4 + 4
        x0 = (t["col0"] + t["col1"]) // 2 - w // 2
        y0 = (t["row0"] + t["row1"]) // 2 - font_h // 2
        box = (x0, y0, x0 + w, y0 + font_h + 2)
        if any(box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3] for _t, b in placed):
            continue
        placed.append((t, box))
    return placed


def _draw_overlay(img: np.ndarray, c: CycleLog, frame) -> np.ndarray:
    """Tiles with scores, candidate grasps (orange, brighter = higher score), the grasp the cycle executed (green)
    and the planner's first choice when the cycle executed another one (white)."""
    import cv2

    out = img.copy()
    tiles = c.topic("/perception/pga_tiles")
    # Tiles overlap, so only PGAs are outlined (thin yellow; the selected ones thick green); scores are written
    # where they do not cover one another (tile_labels).
    listed = sorted(tiles[-1].data.get("tiles", []) if tiles else [], key=lambda t: t["selected"])
    for t in listed:
        if not (t["is_pga"] or t["selected"]):
            continue
        colour, th = ((60, 220, 60), 2) if t["selected"] else ((0, 200, 255), 1)
        cv2.rectangle(out, (t["col0"], t["row0"]), (t["col1"] - 1, t["row1"] - 1), colour, th)
    for t, (x0, y0, x1, y1) in tile_labels(listed):
        colour = (60, 220, 60) if t["selected"] else (0, 200, 255)
        cv2.rectangle(out, (x0, y0), (x1, y1), (0, 0, 0), -1)
        cv2.putText(out, f"{(t['score'] or 0):.2f}", (x0 + 2, y1 - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.36, colour, 1,
                    cv2.LINE_AA)
    for centre, b, w, score in _candidates(c):
        uv = _project(frame, np.stack([centre - w / 2 * b, centre + w / 2 * b]))
        if uv is None:
            continue
        shade = float(np.clip(score, 0, 1)) if np.isfinite(score) else 0.3
        colour = (0, int(80 + 100 * shade), 255)  # BGR orange
        cv2.line(out, tuple(int(v) for v in uv[0]), tuple(int(v) for v in uv[1]), colour, 1, cv2.LINE_AA)
    executed, first = executed_and_first_choice(c)
    for g, colour, label in ((first, (255, 255, 255), "first choice"), (executed, (40, 255, 40), "executed")):
        if g is None:
            continue
        uv = _project(frame, np.stack([g.contact, g.contact + g.width * g.baseline]))
        if uv is None:
            continue
        a, b = (tuple(int(v) for v in p) for p in uv)
        cv2.line(out, a, b, colour, 2, cv2.LINE_AA)
        for p in (a, b):
            cv2.circle(out, p, 5, colour, 2, cv2.LINE_AA)
        cv2.putText(out, f"{label} {g.width * 1000:.0f} mm", (a[0] + 8, a[1] - 8), cv2.FONT_HERSHEY_SIMPLEX,
                    0.45, colour, 1, cv2.LINE_AA)
    cv2.putText(out, f"cycle {c.cycle}: {c.summary.get('kind')}", (8, out.shape[0] - 10), cv2.FONT_HERSHEY_SIMPLEX,
                0.55, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def depth_colour_bar(height: int, lo_m: float, hi_m: float, width: int = 70) -> np.ndarray:
    """A vertical colour bar for the depth picture (near at the top, as bright as on the image), labelled in m."""
    import cv2

    ramp = np.linspace(255, 0, height).astype(np.uint8)[:, None].repeat(18, axis=1)  # near (bright) on top
    bar = np.zeros((height, width, 3), np.uint8)
    bar[:, 4:22] = cv2.applyColorMap(ramp, cv2.COLORMAP_VIRIDIS)
    for frac in (0.0, 0.25, 0.5, 0.75, 1.0):
        y = int(round(frac * (height - 1)))
        depth = lo_m + frac * (hi_m - lo_m)
        cv2.line(bar, (22, y), (26, y), (255, 255, 255), 1)
        cv2.putText(bar, f"{depth:.3f}", (28, min(max(y + 4, 10), height - 3)), cv2.FONT_HERSHEY_SIMPLEX, 0.33,
                    (255, 255, 255), 1, cv2.LINE_AA)
    cv2.putText(bar, "depth m", (2, height - 16 if height > 40 else height - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.3,
                (200, 200, 200), 1, cv2.LINE_AA)
    return bar


def path_markers(ax, path2d: np.ndarray) -> tuple:
    """Start (a large open ring, drawn on top) and end (a small filled square): a cycle starts and ends at home,
    so the two coincide and the start must stay visible around the end."""
    end, = ax.plot(path2d[-1, 0], path2d[-1, 1], "s", color="tab:red", ms=5, zorder=4, label="end")
    start, = ax.plot(path2d[0, 0], path2d[0, 1], "o", mfc="none", mec="tab:green", mew=2, ms=13, zorder=5,
                     label="start")
    return start, end


def write_cycle_pictures(run: RunLog, n: int, out: Path) -> list[Path]:
    """cycle-N-depth.png, cycle-N-color.png (tiles, scores, grasps) and cycle-N-path.png (the TCP path)."""
    import cv2

    c = run.cycle(n)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    frame = frame_of(c)
    if frame is not None:
        d = np.asarray(frame.depth, dtype=np.float32)
        valid = d > 0
        # Near (objects, rims) bright, the bin floor and everything farther dark: the range is the nearest 0.5 %
        # of the pixels to the median depth.
        lo, hi = (np.percentile(d[valid], [0.5, 50]) if valid.any() else (0.0, 1.0))
        norm = np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1)
        depth_bgr = cv2.applyColorMap((255 * (1 - norm)).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
        depth_bgr[~valid] = 0
        for name, img in (("depth", depth_bgr), ("color", cv2.cvtColor(np.asarray(frame.color), cv2.COLOR_RGB2BGR))):
            p = out / f"cycle-{n}-{name}.png"
            pic = _draw_overlay(img, c, frame)
            if name == "depth":  # what the colours mean: near bright, far dark, in metres from the camera
                pic = np.hstack([pic, depth_colour_bar(pic.shape[0], float(lo), float(hi))])
            cv2.imwrite(str(p), pic)
            written.append(p)
    path = _tcp_path(c)
    if len(path):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        cfg, _ = run_config(run)
        fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
        cx, cy, cz = cfg.bin.center
        sx, sy, h = cfg.bin.size_x, cfg.bin.size_y, cfg.bin.wall_height
        for ax, (i, j), lab in ((axes[0], (0, 1), ("x (m)", "y (m)")), (axes[1], (0, 2), ("x (m)", "z (m)"))):
            ax.plot(path[:, i], path[:, j], "-", color="tab:blue", lw=1.5, label="TCP")
            path_markers(ax, path[:, [i, j]])
            if j == 1:
                ax.add_patch(plt.Rectangle((cx - sx / 2, cy - sy / 2), sx, sy, fill=False, ec="k", lw=1, label="bin"))
            else:
                ax.add_patch(plt.Rectangle((cx - sx / 2, cz), sx, h, fill=False, ec="k", lw=1, label="bin"))
            g = c.summary.get("grasp")
            if g:
                ax.plot(g["contact"][i], g["contact"][j], "x", color="magenta", ms=9, label="executed contact")
            ax.set_xlabel(lab[0])
            ax.set_ylabel(lab[1])
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(alpha=0.3)
        axes[0].set_title("top view")
        axes[1].set_title("side view")
        axes[1].legend(fontsize=7, loc="best")
        fig.suptitle(f"cycle {n}: robot TCP path ({len(path)} samples), {c.summary.get('kind')}")
        p = out / f"cycle-{n}-path.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        written.append(p)
    return written


# --------------------------------------------------------------------------------------------------------------
# Plots over the run


def _cycle_axis(ax) -> None:
    """Cycles are whole numbers: ticks only at integers."""
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))


def write_plots(run: RunLog, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    recs = [c.summary for c in run.cycles]
    written = []
    if not recs:
        return written
    cyc = np.array([int(r["cycle"]) for r in recs])
    st = [_stage_values(r) for r in recs]
    fig, ax = plt.subplots(figsize=(10, 4.5))
    bottom = np.zeros(len(recs))
    for key, colour in (("capture_s", "tab:gray"), ("cloud_s", "tab:cyan"), ("pga_s", "tab:olive"),
                        ("contacts_s", "tab:orange"), ("grasps_s", "tab:purple"), ("motion_s", "tab:blue")):
        vals = np.array([s[key] or 0.0 for s in st])
        ax.bar(cyc, vals, bottom=bottom, color=colour, label=key[:-2])
        bottom += vals
    ax.plot(cyc, [s["cycle_s"] or 0.0 for s in st], "k.-", label="cycle (wall)")
    _cycle_axis(ax)
    ax.set_xlabel("cycle")
    ax.set_ylabel("s")
    ax.set_title(f"{run.path.name}: stage timings per cycle")
    ax.legend(fontsize=8, ncol=4)
    p = out / "timings.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    written.append(p)

    kinds = [r.get("kind", "?") for r in recs]
    order = [k for k in ("picked", "missed", "dropped", "collision", "no_grasp", "unreachable", "fault", "aborted",
                         "bin_empty") if k in kinds] + sorted({k for k in kinds} - {"picked", "missed", "dropped",
                         "collision", "no_grasp", "unreachable", "fault", "aborted", "bin_empty"})
    fig, ax = plt.subplots(figsize=(10, 4.5))
    ys = [order.index(k) for k in kinds]
    colours = {"picked": "tab:green", "bin_empty": "tab:gray", "aborted": "tab:orange"}
    ax.scatter(cyc, ys, c=[colours.get(k, "tab:red") for k in kinds], s=40, zorder=3)
    ax.set_yticks(range(len(order)), order)
    _cycle_axis(ax)
    ax.set_xlabel("cycle")
    ax.set_title(f"{run.path.name}: outcomes and success rate")
    ax2 = ax.twinx()
    p_cum = np.cumsum([k == "picked" for k in kinds])
    a_cum = np.cumsum([int(r.get("attempts") or 0) for r in recs])
    rate = np.where(a_cum > 0, p_cum / np.maximum(a_cum, 1), np.nan)
    ax2.plot(cyc, rate, "b-", label="cumulative success rate")
    ax2.set_ylim(0, 1.05)
    ax2.set_ylabel("success rate")
    ax2.legend(fontsize=8, loc="lower right")
    p = out / "outcomes.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    written.append(p)
    return written


# --------------------------------------------------------------------------------------------------------------
# Replay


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
                ref, ref_reason = _grasp_from_record(plan[-1].data.get("chosen")), plan[-1].data.get("reason")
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


# --------------------------------------------------------------------------------------------------------------
# Command line


#: What the report's figures mean (under --help and in docs/commands.md).
FIGURES_HELP = """\
the report's figures:
  success rate      picked / attempts; a cycle may try several grasps (a failed one is backed off and the next
                    tried), so a run whose every cycle ended picked can still be under 100 %: the report counts
                    those retried attempts under the failure reasons
  completion        picked / objects in the bin at start (sim)
  failure reasons   cycles that ended without a pick, by outcome and reason (numbers in reasons shown as #)
  timings           per stage, p50 / p95 over the cycles that planned (s)
"""


def build_parser() -> argparse.ArgumentParser:
    from cell.cli_style import parser

    p = parser("python -m cell.postmortem", __doc__.splitlines()[0], epilog=FIGURES_HELP)
    p.add_argument("mcap", type=Path, help="a run's MCAP file (logs/run-....mcap)")
    p.add_argument("--json", action="store_true", help="machine-readable output on stdout")
    p.add_argument("--cycle", type=int, default=None, help="everything about cycle N, with pictures (default: "
                                                           "the whole run only)")
    p.add_argument("--plots", action="store_true", help="PNG plots of timings and outcomes over the run")
    p.add_argument("--replay", action="store_true", help="run today's planner on the logged frames and compare")
    p.add_argument("--planner", default=DEFAULT_PLANNER, help="the planner --replay runs")
    p.add_argument("--baseline", default=None, metavar="PLANNER",
                   help="with --replay: compare against this planner replayed on the same frames (default: the "
                        "log's choices)")
    p.add_argument("--out", type=Path, default=None, help="where PNGs go (default: RUN-postmortem/ beside the file)")
    return p


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    try:
        run = load_run(args.mcap)
        if not run.cycles and run.run_summary is None:
            size = args.mcap.stat().st_size
            raise InputError(
                f"{args.mcap} ({size} bytes) holds no finished cycle and no run summary: "
                + (f"it ends early ({run.detail or 'no footer'}), so the run was killed before its first cycle "
                   "ended or the file was cut short" if run.truncated else "the run recorded nothing")
                + ". Nothing to report. Fix: pass the MCAP of a run that finished at least one cycle (logs/run-...)")
        if run.truncated:
            print(run.warning(), file=sys.stderr)
        out_dir = args.out or args.mcap.with_name(f"{args.mcap.stem}-postmortem")
        result: dict[str, Any] = {}
        text: list[str] = []
        if args.cycle is not None:
            rep = cycle_report(run, args.cycle)
            rep["pictures"] = [str(p) for p in write_cycle_pictures(run, args.cycle, out_dir)]
            result["cycle"] = rep
            text += [format_cycle(rep), "  pictures: " + (", ".join(rep["pictures"]) or "none (nothing logged)")]
        if args.plots:
            plots = [str(p) for p in write_plots(run, out_dir)]
            result["plots"] = plots
            text.append("plots: " + (", ".join(plots) or "none (no finished cycle)"))
        if args.replay:
            rep = replay(run, args.planner, baseline=args.baseline)
            result["replay"] = rep
            text.append(format_replay(rep))
        if args.cycle is None and not args.replay:
            s = summarize(run)
            result["summary"] = s
            text.insert(0, format_summary(s))
        if args.json:
            print(json.dumps(result, indent=2, sort_keys=True, default=str))
        else:
            print("\n\n".join(text))
    except CellError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as err:
        print(f"error: {args.mcap} holds a record this tool cannot read ({type(err).__name__}: {err}). Fix: pass a "
              "file written by cell.recorder (python -m cell.run); a damaged file reads up to its last good cycle",
              file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
