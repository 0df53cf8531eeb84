"""``python -m sim_backend.diagnose DIR``: why the attempts of a benchmark result folder failed.

Each failed attempt gets one cause, from what the cell saw (outcome, reason) and what only the simulator knew
(``cell.interfaces.AttemptDiagnostics``, recorded per attempt in ``attempts.csv``): the first cause that fits,
in this order:

| cause | the attempt |
|---|---|
| planner failed | the planner raised, timed out or returned garbage |
| unreachable | no candidate had an IK solution for pre-grasp, grasp and lift |
| arm blocked | a move stopped short of its target (it ran into something) |
| collision before closing | the gripper or arm touched the bin or another object before closing |
| dropped in transport | held after the lift, gone before the release over the place bin |
| not delivered at the release | released, but not in the place bin free of the gripper (caught on a finger) |
| no object at the contact | the grasp's contact point is on no object (floor, wall, or a bad point) |
| closed beside the object | when the close ended, not both pads touched an object |
| held, reported empty | held between both pads after the lift, but the gripper's width said nothing |
| lost in the lift | held between both pads at the close, not after the lift |
| other | none of the above |

The report counts the causes (most frequent first) and gives the success rate by the target's mass, the
approach's tilt from vertical, the pads' depth below the object's top, the object's true extent against the
grasp's width, the grasp centre's offset from the object's middle along the closing line and how far the fingers
were pushed apart on the approach, how far the surface normal at a pad leaned off the closing line at the close
(and that lean against the object's friction angle), and the lever of the object's weight about the closing line,
with a picture of each (``diagnose.png``); the success and most frequent cause per target model; for the
approaches that stopped short ("arm blocked"), what they touched (:func:`touched_kinds`); success by the planner's
search that found the grasp (its top PGAs, further PGAs, the rim couples of every tile, the relaxed limits); and
the objects still in the bin when a round ended (``left.csv``), by how the round ended: how many lay against a
wall (closer to it than a finger and its clearance, :func:`wall_room_m`), how many on another object, and which
models they were.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from cell import metrics

CAUSES = ("planner failed", "unreachable", "arm blocked", "collision before closing", "dropped in transport",
          "not delivered at the release", "no object at the contact", "closed beside the object",
          "held, reported empty", "lost in the lift", "other")

#: (column, label, bin edges) of the success-rate tables.
FACTORS = (
    ("target_mass_kg", "target mass (kg)", (0.0, 0.03, 0.06, 0.1, 0.2, np.inf)),
    ("approach_tilt_deg", "approach tilt from vertical (deg)", (0.0, 5.0, 15.0, 25.0, 35.0, 90.0)),
    ("top_above_pads_m", "pads below the object's top (m)", (-np.inf, 0.005, 0.01, 0.015, 0.02, 0.03, np.inf)),
    # The grasp's width is the rim couple's (top edges seen from above); the pads open wider than it.
    ("extent_ratio", "true extent / grasp width", (0.0, 0.8, 1.0, 1.2, 1.4, 2.0, np.inf)),
    # Off the object's middle, the first pad to arrive pushes it (light objects turn or slide away).
    ("centre_offset_m", "grasp centre off the object's middle (m)", (0.0, 0.002, 0.005, 0.01, 0.02, np.inf)),
    # How far outside each contact the pads opened for the approach: as wide as the swept check found room for
    # (gripper.approach_clearance_max, halfway, else approach_clearance), so narrow means a neighbour close by.
    ("pad_room_m", "pads opened outside each contact (m)", (-np.inf, 0.007, 0.009, 0.011, 0.013, np.inf)),
    # The fingers came down on an object and were pushed apart on the approach.
    ("pushed_open_m", "fingers pushed apart on the approach (m)", (-np.inf, 0.002, 0.005, 0.01, np.inf)),
    # Sloped or curved sides: the surface normal at a pad leans away from the closing line.
    ("contact_angle_deg", "surface normal off the closing line at the close (deg)",
     (0.0, 5.0, 10.0, 20.0, 30.0, 45.0, 180.0)),
    # The object's friction angle less that lean: below 0 the squeeze alone cannot hold it.
    ("friction_margin_deg", "friction angle less the normal's lean (deg)", (-np.inf, -10.0, 0.0, 10.0, 20.0, np.inf)),
    # The weight's lever about the closing line: gripped off its centre of mass, the object turns.
    ("lever_arm_m", "centre of mass off the closing line (m)", (0.0, 0.005, 0.01, 0.02, 0.04, np.inf)),
)


def _num(v: str) -> float | None:
    if v in ("", "None", None):
        return None
    try:
        return float(v)
    except ValueError:
        return None


def _bool(v: str) -> bool | None:
    return {"True": True, "False": False}.get(v)


def load_attempts(folder: Path) -> list[dict]:
    """The rows of ``attempts.csv`` with numbers and booleans parsed (missing diagnostics: None)."""
    path = Path(folder) / "attempts.csv"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: give a result folder of python -m sim_backend.bench")
    rows = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            a = dict(r)
            for k in ("approach_tilt_deg", "grasp_width_m", "target_mass_kg", "target_friction", "extent_m",
                      "centre_offset_m", "top_above_pads_m", "close_force_n", "width_at_close_m", "opening_m",
                      "opening_before_close_m", "contact_angle_deg", "lever_arm_m"):
                a[k] = _num(r.get(k, ""))
            for k in ("success", "collision", "held_at_close", "held_after_lift"):
                a[k] = _bool(r.get(k, ""))
            a["target"] = r.get("target") or None
            a["touched_before_close"] = r.get("touched_before_close")  # None in folders made before the column
            a["near_before_close"] = r.get("near_before_close")
            a["search"] = r.get("search") or None   # the planner's search that found the grasp
            ext, w = a["extent_m"], a["grasp_width_m"]
            a["extent_ratio"] = ext / w if ext is not None and w else None
            ang, mu = a["contact_angle_deg"], a["target_friction"]
            a["friction_margin_deg"] = float(np.degrees(np.arctan(mu))) - ang \
                if ang is not None and mu is not None else None
            o, o_close = a["opening_m"], a["opening_before_close_m"]
            a["pushed_open_m"] = o_close - o if o is not None and o_close is not None else None
            a["pad_room_m"] = (o - w) / 2 if o is not None and w is not None else None
            rows.append(a)
    return rows


def wall_room_m() -> float:
    """The gap (m) a pad needs beside a part to come down between it and a wall: the default gripper's finger
    thickness and approach clearance."""
    from cell.config import GripperConfig

    g = GripperConfig()
    return g.finger_thickness + g.approach_clearance


def load_left(folder: Path) -> list[dict] | None:
    """The rows of ``left.csv`` (numbers and booleans parsed); None for a folder made before it."""
    path = Path(folder) / "left.csv"
    if not path.exists():
        return None
    with open(path, newline="") as f:
        return [{"round": int(r["round"]), "end": r["end_reason"].split(":")[0], "name": r["name"],
                 "wall_gap_m": float(r["wall_gap_m"]), "height_m": float(r["height_m"]),
                 "on_object": r["on_object"] == "True"} for r in csv.DictReader(f)]


def left_summary(left: list[dict]) -> dict:
    """The objects left at the rounds' ends: per way a round ended (most objects first), how many, how many
    against a wall (:func:`wall_room_m`) and how many on another object; and per model, most first."""
    room = wall_room_m()
    ends: dict[str, dict] = {}
    models: dict[str, dict] = {}
    for o in left:
        for key, table in ((o["end"], ends), (o["name"], models)):
            e = table.setdefault(key, {"objects": 0, "at_wall": 0, "on_object": 0})
            e["objects"] += 1
            e["at_wall"] += o["wall_gap_m"] < room
            e["on_object"] += o["on_object"]
    def most(t):
        return dict(sorted(t.items(), key=lambda kv: (-kv[1]["objects"], kv[0])))
    return {"objects": len(left), "wall_room_m": room, "by_end": most(ends), "by_model": most(models)}


def cause(a: dict) -> str | None:
    """The failure cause of one attempt (None for a success), by the module's table."""
    if a["success"]:
        return None
    outcome, reason = a["outcome"], a["reason"] or ""
    if reason.startswith("planner failed"):
        return "planner failed"
    if outcome == "unreachable":
        return "unreachable"
    if "arm blocked" in reason:
        return "arm blocked"
    if outcome == "collision" or a["collision"]:
        return "collision before closing"
    if outcome == "dropped":
        return "not delivered at the release" if reason.startswith("released, but") else "dropped in transport"
    if a["target"] is None and a["held_at_close"] is not None:
        return "no object at the contact"
    if a["held_at_close"] is False:
        return "closed beside the object"
    if a["held_after_lift"]:
        return "held, reported empty"
    if a["held_at_close"]:
        return "lost in the lift"
    return "other"


def diagnose(rows: list[dict]) -> dict:
    """Cause counts (most frequent first) and success by each factor's bins."""
    counts: dict[str, int] = {}
    models: dict[str, dict] = {}
    for a in rows:
        c = cause(a)
        if c is not None:
            counts[c] = counts.get(c, 0) + 1
        if a["target"] is not None:  # per target model
            m = models.setdefault(a["target"], {"attempts": 0, "successes": 0, "causes": {}})
            m["attempts"] += 1
            m["successes"] += bool(a["success"])
            if c is not None:
                m["causes"][c] = m["causes"].get(c, 0) + 1
    ranked = dict(sorted(counts.items(), key=lambda kv: (-kv[1], CAUSES.index(kv[0]))))
    factors = {}
    for col, label, edges in FACTORS:
        bins = []
        for lo, hi in zip(edges[:-1], edges[1:]):
            sel = [a for a in rows if a.get(col) is not None and lo <= a[col] < hi]
            if sel:
                bins.append({"lo": lo, "hi": hi, "attempts": len(sel),
                             "success_rate": metrics.success_rate(sum(bool(a["success"]) for a in sel), len(sel))})
        if bins:  # a folder made before a column was measured has none
            factors[col] = {"label": label, "bins": bins}
    held = [a["close_force_n"] for a in rows if a["held_at_close"] and a["close_force_n"] is not None]
    blocked: dict[str, int] = {}
    for a in rows:
        if cause(a) == "arm blocked" and a.get("touched_before_close") is not None:
            for what in touched_kinds(a["touched_before_close"]):
                blocked[what] = blocked.get(what, 0) + 1
    searches: dict[str, dict] = {}
    for a in rows:
        if a.get("search"):
            e = searches.setdefault(a["search"], {"attempts": 0, "successes": 0})
            e["attempts"] += 1
            e["successes"] += bool(a["success"])
    for e in searches.values():
        e["success_rate"] = metrics.success_rate(e["successes"], e["attempts"])
    for m in models.values():
        m["success_rate"] = metrics.success_rate(m["successes"], m["attempts"])
        m["top_cause"] = max(m["causes"].items(), key=lambda kv: (kv[1], -CAUSES.index(kv[0])))[0] \
            if m["causes"] else None
    by_model = dict(sorted(models.items(), key=lambda kv: (kv[1]["success_rate"], kv[0])))
    # Near misses: within the simulator's contact margin of another object or the bin, untouched.
    near = [a for a in rows if a.get("near_before_close") and a.get("collision") is False]
    return {"attempts": len(rows), "failures": sum(counts.values()), "causes": ranked, "factors": factors,
            "near_misses": len(near) if any(a.get("near_before_close") is not None for a in rows) else None,
            "models": by_model,
            "searches": dict(sorted(searches.items(), key=lambda kv: -kv[1]["attempts"])),
            "close_force_n_p5_p50_p95": [float(np.percentile(held, q)) for q in (5, 50, 95)] if held else None,
            "arm_blocked_touched": dict(sorted(blocked.items(), key=lambda kv: (-kv[1], kv[0])))}


def touched_kinds(touched: str) -> tuple[str, ...]:
    """What an attempt touched before the close (``AttemptDiagnostics.touched_before_close``), as kinds of
    contact: ``"<the target|another object|bin|ground|place_bin> with the <finger|palm/arm>"``, each kind once;
    ``("nothing",)`` when it touched nothing."""
    kinds = set()
    for item in filter(None, (t.strip() for t in touched.split(";"))):
        target = item.startswith("target ")
        body, _, link = item.removeprefix("target ").partition(":")
        what = "the target" if target else (body if body in ("bin", "ground", "place_bin") else "another object")
        part = "finger" if "finger" in link else "palm/arm"
        kinds.add(f"{what} with the {part}")
    return tuple(sorted(kinds)) or ("nothing",)


def _edge(v: float) -> str:
    return "-inf" if v == -np.inf else ("inf" if v == np.inf else f"{v:g}")


def report_md(d: dict) -> str:
    n, nf = d["attempts"], d["failures"]
    lines = [f"{nf} of {n} attempts failed.", "", "| cause | failed attempts | share of failures |", "|---|---|---|"]
    lines += [f"| {c} | {k} | {100 * k / nf:.0f} % |" for c, k in d["causes"].items()]
    for f in d["factors"].values():
        lines += ["", f"| {f['label']} | attempts | success |", "|---|---|---|"]
        lines += [f"| [{_edge(b['lo'])}, {_edge(b['hi'])}) | {b['attempts']} | {100 * b['success_rate']:.1f} % |"
                  for b in f["bins"]]
    if d["close_force_n_p5_p50_p95"]:
        p5, p50, p95 = d["close_force_n_p5_p50_p95"]
        lines += ["", f"pad force on the held object at the close: p5 {p5:.1f} N, p50 {p50:.1f} N, p95 {p95:.1f} N"]
    if d.get("models"):
        lines += ["", "| target model (worst first) | attempts | success | most frequent cause |", "|---|---|---|---|"]
        lines += [f"| {name} | {m['attempts']} | {100 * m['success_rate']:.1f} % | {m['top_cause'] or '-'} |"
                  for name, m in d["models"].items()]
    if d.get("searches"):
        lines += ["", "| the planner's search that found the grasp | attempts | success |", "|---|---|---|"]
        lines += [f"| {name} | {e['attempts']} | {100 * e['success_rate']:.1f} % |" for name, e in d["searches"].items()]
    if d.get("near_misses") is not None:
        lines += ["", f"{d['near_misses']} attempts without a collision came within the simulator's contact margin "
                  "(about 1 mm) of another object or the bin before the close."]
    if d.get("arm_blocked_touched"):
        lines += ["", "| an approach stopped short (arm blocked) touched | attempts |", "|---|---|"]
        lines += [f"| {what} | {k} |" for what, k in d["arm_blocked_touched"].items()]
    return "\n".join(lines)


def _picture(d: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 1 + len(d["factors"]), figsize=(4 * (1 + len(d["factors"])), 3.5))
    causes = list(d["causes"].items())
    axes[0].barh([c for c, _ in causes][::-1], [k for _, k in causes][::-1])
    axes[0].set_xlabel("failed attempts")
    axes[0].set_title("causes")
    for ax, f in zip(axes[1:], d["factors"].values()):
        labels = [f"{_edge(b['lo'])}-{_edge(b['hi'])}" for b in f["bins"]]
        ax.bar(range(len(labels)), [100 * b["success_rate"] for b in f["bins"]])
        ax.set_xticks(range(len(labels)), labels, rotation=30, fontsize=7)
        for i, b in enumerate(f["bins"]):
            ax.annotate(str(b["attempts"]), (i, 2), ha="center", fontsize=7, color="white")
        ax.set_ylim(0, 105)
        ax.set_ylabel("success (%)")
        ax.set_title(f["label"], fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def left_md(s: dict) -> str:
    room = f"{1000 * s['wall_room_m']:.0f} mm"
    lines = [f"{s['objects']} objects were still in the bin when their rounds ended.", "",
             f"| the round ended with | objects left | within {room} of a wall | on another object |",
             "|---|---|---|---|"]
    lines += [f"| {end} | {e['objects']} | {e['at_wall']} | {e['on_object']} |" for end, e in s["by_end"].items()]
    lines += ["", f"| model left (most first) | objects | within {room} of a wall |", "|---|---|---|"]
    lines += [f"| {m} | {e['objects']} | {e['at_wall']} |" for m, e in list(s["by_model"].items())[:10]]
    return "\n".join(lines)


def write_diagnosis(folder: Path) -> str:
    """Diagnose a result folder: writes ``diagnose.md`` and ``diagnose.png`` there, returns the report."""
    folder = Path(folder)
    d = diagnose(load_attempts(folder))
    md = report_md(d)
    left = load_left(folder)
    if left:
        md += "\n\n" + left_md(left_summary(left))
    (folder / "diagnose.md").write_text(md + "\n")
    if d["failures"]:
        _picture(d, folder / "diagnose.png")
    return md


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_backend.diagnose", description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("folders", type=Path, nargs="+", help="result folders of python -m sim_backend.bench")
    args = p.parse_args(argv)
    for folder in args.folders:
        try:
            print(f"## {folder}\n\n{write_diagnosis(folder)}\n")
        except FileNotFoundError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
