"""``python -m sim_backend.latency --planner learned|geometric|... [--frames N] [--objects K] [--threads T]
[--repeats R]``: how long a planner takes from a captured frame to its chosen grasp, per stage (p50 / p95, wall),
on seeded sim frames captured first (so the physics is not timed). The planner runs its whole ``plan``: step 1,
step 2, reconstruction, the approach-region filter, ranking and the clearance check. ``best_wall`` is the p50 /
p95 over frames of each frame's fastest of the R plans: on a shared host, the figure its load disturbs least.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from cell.errors import CellError

STAGES = ("cloud_s", "pga_s", "contacts_s", "grasps_s", "total_s")


def capture_frames(n: int, objects: int, seed: int):
    from cell.config import CellConfig
    from sim_backend.backend import make_sim_backend

    frames = []
    for i in range(n):
        cfg = CellConfig().with_overrides(sim={"objects": objects, "seed": seed + i})
        be = make_sim_backend(cfg)
        try:
            frames.append(be.camera.capture())
        finally:
            be.world.close()
    return frames


def measure(planner_name: str, frames, warmup: int = 2, repeats: int = 1) -> dict:
    """Per-stage p50/p95 over every plan (each frame planned ``repeats`` times, in turn), and ``best_wall``: the
    p50/p95 over frames of each frame's fastest plan, which a shared, busy host disturbs least."""
    from cell.config import CellConfig
    from planning.planner import make_planner

    cfg = CellConfig()
    planner = make_planner(planner_name, cfg)
    bin_geom = cfg.bin.geometry()
    for f in frames[:warmup]:
        planner.plan(f, bin_geom)
    repeats = max(1, repeats)
    rows = []
    walls = np.zeros((repeats, len(frames)))   # s, per repeat and frame
    with_grasp = np.zeros(len(frames), dtype=bool)
    for r_i in range(repeats):
        for f_i, f in enumerate(frames):
            t0 = time.perf_counter()
            r = planner.plan(f, bin_geom)
            walls[r_i, f_i] = time.perf_counter() - t0
            rows.append(r.timings)
            with_grasp[f_i] |= bool(r.grasps)

    from cell.metrics import percentiles

    out = {st: percentiles([getattr(t, st) for t in rows]) for st in STAGES}
    out["wall"] = percentiles(walls.ravel())
    out["best_wall"] = percentiles(walls.min(axis=0))
    out["frames"] = len(frames)
    out["repeats"] = repeats
    out["frames_with_grasp"] = int(with_grasp.sum())
    out["planner"] = planner_name
    return out


def build_parser() -> argparse.ArgumentParser:
    from cell.cli_style import parser

    p = parser("python -m sim_backend.latency", __doc__.split(":", 1)[1].strip().split("\n\n")[0])
    p.add_argument("--planner", default="learned", help="the planner to time (as cell.run --planner)")
    p.add_argument("--frames", type=int, default=20, help="seeded sim frames captured, one scene each")
    p.add_argument("--objects", type=int, default=10, help="objects per scene")
    p.add_argument("--seed", type=int, default=100, help="seed of the first scene (frame i: seed + i)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--repeats", type=int, default=1, help="plan every frame this many times (all runs count)")
    p.add_argument("--json", type=Path, default=None, help="write the figures as JSON here")
    return p


def main(argv: list[str] | None = None) -> int:
    from cell.cli_style import check_at_least
    from perception.cpu import passive_openmp_waits

    passive_openmp_waits()  # as the cell runs (perception/cpu.py)

    p = build_parser()
    a = p.parse_args(argv)
    check_at_least(p, a, 1, "--frames", "--objects", "--repeats", "--threads")
    if a.threads:
        import torch

        torch.set_num_threads(a.threads)
    try:
        frames = capture_frames(a.frames, a.objects, a.seed)
        r = measure(a.planner, frames, repeats=a.repeats)
    except CellError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"{a.planner}: {r['frames']} frames of {a.objects} objects, {r['frames_with_grasp']} with a grasp, "
          f"each planned {r['repeats']} time(s)")
    for st in (*STAGES, "wall", "best_wall"):
        print(f"  {st:<11s} p50 {r[st]['p50'] * 1000:7.1f} ms   p95 {r[st]['p95'] * 1000:7.1f} ms")
    if a.json:
        a.json.write_text(json.dumps(r, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
