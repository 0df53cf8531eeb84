"""One cycle from the log: its capture as a frame, its grasps, the tree's changes, the TCP path; the cycle's
report as a JSON-able dict (:func:`cycle_report`) and as text (:func:`format_cycle`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from cell.errors import CellError
from cell.postmortem.read import CycleLog, RunLog
from cell.postmortem.summary import LOG_LEVEL_NAMES, fmt

__all__ = ["cycle_report", "format_cycle", "frame_of", "grasp_from_record", "grasp_markers", "tcp_path"]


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


def grasp_from_record(r: dict | None):
    from cell.types import Grasp

    if not r:
        return None
    try:
        return Grasp(np.asarray(r["contact"], float), float(r["width"]), np.asarray(r["approach"], float),
                     np.asarray(r["baseline"], float), score=float(r["score"] if r["score"] is not None else np.nan),
                     tile_index=int(r["tile_index"]),
                     opening=None if r.get("opening") is None else float(r["opening"]))
    except (CellError, KeyError, TypeError, ValueError):
        return None


def grasp_markers(c: CycleLog) -> list[tuple[np.ndarray, np.ndarray, float, float]]:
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


def tcp_path(c: CycleLog) -> np.ndarray:
    pts = [[m.data.translation.x, m.data.translation.y, m.data.translation.z] for m in c.topic("/tf")
           if getattr(m.data, "child_frame_id", "") == "tcp"]
    return np.asarray(pts, dtype=float).reshape(-1, 3)


def cycle_report(run: RunLog, n: int) -> dict[str, Any]:
    """Everything recorded about cycle ``n`` (JSON-able)."""
    c = run.cycle(n)
    plan = c.topic("/planning/plan")
    tiles = c.topic("/perception/pga_tiles")
    tile_list = tiles[-1].data.get("tiles", []) if tiles else []
    path = tcp_path(c)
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
        "candidates_drawn": len(grasp_markers(c)),
        "tree": [{"t_s": t, "node": name, "status": st, "feedback": fb}
                 for t, name, st, fb in _tree_timeline(c, _tree_state_before(run, n))],
        "log": [{"t_s": (m.log_time_ns - t0) / 1e9, "level": LOG_LEVEL_NAMES.get(int(m.data.level), "?"),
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
             f"  timings: capture {fmt(t.get('capture_s'))}  plan {fmt(p.get('total_s'))} "
             f"(cloud {fmt(p.get('cloud_s'))} pga {fmt(p.get('pga_s'))} contacts {fmt(p.get('contacts_s'))} grasps {fmt(p.get('grasps_s'))})  "
             f"motion {fmt(t.get('motion_s'))}  cycle {fmt(t.get('cycle_s'))}  sim {fmt(t.get('sim_s'))}"]
    g = s.get("grasp")
    if g:
        lines.append(f"  executed grasp: contact {np.round(g['contact'], 3).tolist()} width {g['width'] * 1000:.0f} mm "
                     f"score {fmt(g['score'], nd=2)} tile {g['tile_index']}")
    pl = r["plan"]
    if pl:
        cn = pl["counts"]
        lines.append(f"  plan: {cn['tiles']} tiles, {cn['pga_tiles']} PGAs, selected {pl['selected_tiles']}, "
                     f"{cn['candidates']} candidates, {cn['grasps']} clear grasps"
                     + (f"; reason: {pl['reason']}" if pl["reason"] else ""))
        ch = pl.get("chosen")
        if ch:
            lines.append(f"  planner's choice: contact {np.round(ch['contact'], 3).tolist()} width "
                         f"{ch['width'] * 1000:.0f} mm score {fmt(ch['score'], nd=2)} tile {ch['tile_index']}")
    tl = r["tiles"]
    # The rule-based step 1 counts antipodal couples per tile; PGAs-Net gives a score only (no couples counted).
    counted = any(x["n_couples"] for x in tl["best"])

    def tile_text(x: dict) -> str:
        notes = ([f"{x['n_couples']} couples"] if counted else []) + (["selected"] if x["selected"] else [])
        return f"#{x['index']} {fmt(x['score'], nd=2)}" + (f" ({', '.join(notes)})" if notes else "")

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
