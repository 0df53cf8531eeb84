"""``python -m cell.measure``: the sim cell's figures over several seeded scenes, one after another.

Runs ``cell.run``'s cycle loop (MCAP logging included, as in a real run) for each seed and prints a table:
objects cleared, success and collision-free rates, completion, mean cycle time (wall and sim) and the
planner's per-stage p50/p95, each figure as :mod:`cell.metrics` defines it. ``--json`` writes the same as JSON.
This is the command behind every figure the project quotes for the sim cell; it is a benchmark, not a test.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from cell import metrics
from cell.config import load_config
from cell.errors import CellError
from planning.planner import DEFAULT_PLANNER


def measure(config: Path | None, seeds: list[int], objects: int, planner: str, log_dir: Path | None) -> dict:
    from cell.recorder import Recorder
    from cell.run import CellRunner

    base = load_config(config)
    runs = []
    all_outcomes = []
    with tempfile.TemporaryDirectory(prefix="binpick-measure-") as tmp:
        logs = log_dir or Path(tmp)
        for seed in seeds:
            cfg = base.with_overrides(sim={"objects": objects, "seed": seed})
            rec = Recorder.open_run(logs, prefix=f"measure-seed{seed}")
            runner = CellRunner(cfg, planner, echo=lambda *_: None, recorder=rec)
            try:
                reason = runner.run()
                s = runner.stats.summary(str(rec.path), reason)
            finally:
                rec.close()
                runner.close()
            runs.append({"seed": seed, **s})
            all_outcomes.extend(runner.stats.outcomes)
            print(f"seed {seed:3d}: picked {s['picked']}/{s['objects']} in {s['cycles']} cycles, "
                  f"success {_pct(s['success_rate'])}, collision-free {_pct(s['collision_free_rate'])}, "
                  f"mean cycle {s['cycle_time_mean_s']:.2f} s wall / {s['sim_cycle_time_mean_s']:.2f} s sim "
                  f"({s['stop_reason']})", flush=True)
    worked = [o for o in all_outcomes if o.kind.value != "bin_empty"]
    picked = sum(r["picked"] for r in runs)
    attempts = sum(r["attempts"] for r in runs)
    placed = sum(r["objects"] for r in runs)
    plans = [o.timings.plan for o in worked if o.timings.plan.total_s > 0]
    stages = {st: metrics.percentiles([getattr(p, st) for p in plans])
              for st in ("cloud_s", "pga_s", "contacts_s", "grasps_s", "total_s")} if plans else {}
    picked_cycles = [o.timings for o in worked if o.kind.value == "picked"]
    total = {
        "seeds": seeds, "objects_per_scene": objects, "planner": planner,
        "objects": placed, "picked": picked, "attempts": attempts, "cycles": len(worked),
        "success_rate": metrics.success_rate(picked, attempts),
        "completion": metrics.completion(picked, placed),
        "cycle_time_mean_s": metrics.mean([o.timings.cycle_s for o in worked]),
        "cycle_time_p95_s": metrics.percentile([o.timings.cycle_s for o in worked], 95),
        "picked_cycle_time_mean_s": metrics.mean([t.cycle_s for t in picked_cycles]),
        "sim_cycle_time_mean_s": metrics.mean([o.timings.sim_s for o in worked]),
        "capture_time_mean_s": metrics.mean([o.timings.capture_s for o in worked]),
        "plan_stages_s": stages,
        "runs": runs,
    }
    return total


def _pct(v) -> str:
    return metrics.percent(v)


def main(argv: list[str] | None = None) -> int:
    from perception.cpu import passive_openmp_waits

    passive_openmp_waits()  # as the cell runs (perception/cpu.py)
    p = argparse.ArgumentParser(prog="python -m cell.measure", description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3, 4, 5])
    p.add_argument("--objects", type=int, default=10)
    p.add_argument("--planner", default=DEFAULT_PLANNER)
    p.add_argument("--config", type=Path, default=None)
    p.add_argument("--log-dir", type=Path, default=None, help="keep the MCAP files here (default: discarded)")
    p.add_argument("--json", type=Path, default=None, help="write the figures as JSON")
    args = p.parse_args(argv)
    from cell.logs import configure_logging

    configure_logging("info")
    try:
        t = measure(args.config, args.seeds, args.objects, args.planner, args.log_dir)
    except CellError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    st = t["plan_stages_s"]
    print(f"\nall {len(args.seeds)} scenes: picked {t['picked']}/{t['objects']} (completion {_pct(t['completion'])}), "
          f"success {_pct(t['success_rate'])} over {t['attempts']} attempts")
    print(f"cycle wall: mean {t['cycle_time_mean_s']:.2f} s, p95 {t['cycle_time_p95_s']:.2f} s "
          f"(picked cycles {t['picked_cycle_time_mean_s']:.2f} s); sim {t['sim_cycle_time_mean_s']:.2f} s; "
          f"capture {t['capture_time_mean_s']:.3f} s")
    if st:
        print("planner stages (p50 / p95, s): " + ", ".join(
            f"{k[:-2]} {v['p50']:.3f} / {v['p95']:.3f}" for k, v in st.items()))
    if args.json is not None:
        args.json.write_text(json.dumps(t, indent=2, sort_keys=True, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
