"""``python -m cell.live_bench``: the sim cell's cycle and tick times with and without a live viewer.

Runs the same seeded sim scene once per mode, recording to a temporary folder as ``cell.run`` does:
``off`` (no live server), ``idle`` (server, nobody connected), ``client`` (a viewer in another process,
subscribed to every topic and reading) and ``stalled`` (a viewer that subscribes and then stops reading: the
server's queue for it fills and drops). Prints a table and, with ``--out``, writes JSON. Same seed, same
scene: the outcomes of every mode should be the same, and the table says whether they were.

Cycle time is the wall time of a pick cycle (``PickOutcome.timings.cycle_s``); tick time is one pass of the run
loop (tree tick, recording, live publishing, hooks); publish/cycle is the time the run loop spent handing
messages to the live server per cycle, and its share of the cycle time: the live view's whole cost to the tree,
a figure that machine load barely moves (cycle times on a loaded machine vary more than that between two runs
of the same mode).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cell.errors import CellError, ConfigError
from planning.planner import DEFAULT_PLANNER

MODES = ("off", "idle", "client", "stalled")


def _config(args: argparse.Namespace):
    from cell.config import load_config, parse_config

    data = load_config(None).model_dump()
    data["sim"].update(objects=args.objects, seed=args.seed)
    data["cycle"].update(max_cycles=args.cycles)
    data["logging"].update(level="warning")
    return parse_config(data, "cell.live_bench options")


def run_mode(mode: str, args: argparse.Namespace) -> dict:
    from cell.live import LiveAddress, LiveServer
    from cell.logs import configure_logging
    from cell.recorder import RotatingRecorder
    from cell.run import CellRunner

    cfg = _config(args)
    live = LiveServer(LiveAddress("127.0.0.1", 0)) if mode != "off" else None
    client = None
    ticks: list[float] = []
    with tempfile.TemporaryDirectory(prefix="live_bench-") as tmp:
        rec = RotatingRecorder.open_run(Path(tmp), prefix="bench", live=live)
        configure_logging("warning", rec)
        runner = CellRunner(cfg, args.planner, echo=lambda *_: None, recorder=rec)
        try:
            if mode in ("client", "stalled"):
                cmd = [sys.executable, "-m", "cell.live_client", live.url, "--seconds", "3600", "--json"]
                client = subprocess.Popen(cmd + (["--stall"] if mode == "stalled" else []),
                                          stdout=subprocess.PIPE, text=True)
                deadline = time.monotonic() + 60
                while not live.subscribed():
                    if time.monotonic() > deadline or client.poll() is not None:
                        raise CellError(f"the viewer process did not subscribe to {live.url} within 60 s")
                    time.sleep(0.05)
            last = [0.0]

            def hook(_runner) -> None:
                now = time.perf_counter()
                if last[0]:
                    ticks.append(now - last[0])
                last[0] = now

            runner.tick_hooks.append(hook)
            outcomes = []
            for cycle in range(1, args.cycles + 1):
                last[0] = 0.0  # a tick interval never spans two cycles
                outcomes.append(runner.run_cycle(cycle))
        finally:
            rec.close()
            configure_logging("warning")
            runner.close()
            if live is not None:
                live.close(linger_s=0.0)
    received = None
    if client is not None:
        client.terminate()
        try:
            out, _ = client.communicate(timeout=30)
            received = sum(json.loads(out.strip().splitlines()[-1])["messages"].values())
        except (subprocess.TimeoutExpired, ValueError, IndexError, KeyError):
            client.kill()
    cyc = [o.timings.cycle_s for o in outcomes]
    t = np.asarray(ticks) if ticks else np.zeros(1)
    return {
        "mode": mode,
        "cycles": len(outcomes),
        "outcomes": [o.kind.value for o in outcomes],
        "cycle_s": cyc,
        "cycle_mean_s": float(np.mean(cyc)),
        "ticks": len(ticks),
        "tick_median_ms": float(np.median(t) * 1e3),
        "tick_p99_ms": float(np.percentile(t, 99) * 1e3),
        "published": live.published if live is not None else 0,
        "publish_s_per_cycle": (live.publish_s / max(len(outcomes), 1)) if live is not None else 0.0,
        "live_errors": live.errors if live is not None else 0,
        "received": received,
    }


def merge(runs: list[dict]) -> dict:
    """One row per mode over its repeats: cycles pooled, tick figures averaged."""
    cyc = [c for r in runs for c in r["cycle_s"]]
    return {
        "mode": runs[0]["mode"], "runs": len(runs), "cycles": len(cyc),
        "outcomes": runs[0]["outcomes"] if len({tuple(r["outcomes"]) for r in runs}) == 1 else ["differ"],
        "cycle_s": cyc, "cycle_mean_s": float(np.mean(cyc)), "ticks": sum(r["ticks"] for r in runs),
        "tick_median_ms": float(np.mean([r["tick_median_ms"] for r in runs])),
        "tick_p99_ms": float(np.mean([r["tick_p99_ms"] for r in runs])),
        "published": sum(r["published"] for r in runs),
        "publish_s_per_cycle": float(np.mean([r["publish_s_per_cycle"] for r in runs])),
        "live_errors": sum(r["live_errors"] for r in runs),
        "received": None if any(r["received"] is None for r in runs) else sum(r["received"] for r in runs),
    }


def format_table(rows: list[dict]) -> str:
    base = next((r for r in rows if r["mode"] == "off"), rows[0])
    lines = [f"{'mode':8s} {'cycles':>6s} {'cycle mean':>11s} {'vs off':>7s} {'ticks':>6s} {'tick p50':>9s} "
             f"{'tick p99':>9s} {'published':>9s} {'received':>9s} {'publish/cycle':>14s}  outcomes"]
    for r in rows:
        rel = r["cycle_mean_s"] / base["cycle_mean_s"] - 1 if base["cycle_mean_s"] else float("nan")
        rec = "-" if r["received"] is None else str(r["received"])
        cost = r["publish_s_per_cycle"]
        share = f"{cost * 1e3:.2f}ms {cost / r['cycle_mean_s']:.2%}" if r["cycle_mean_s"] else "-"
        lines.append(f"{r['mode']:8s} {r['cycles']:6d} {r['cycle_mean_s']:10.3f}s {rel:+7.1%} {r['ticks']:6d} "
                     f"{r['tick_median_ms']:7.2f}ms {r['tick_p99_ms']:7.2f}ms {r['published']:9d} {rec:>9s} {share:>14s}  "
                     f"{' '.join(r['outcomes'])}")
    same = len({tuple(r["outcomes"]) for r in rows}) == 1
    lines.append(f"same outcomes in every mode: {'yes' if same else 'no (the comparison is not like for like)'}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    from cell.cli_style import parser

    p = parser("python -m cell.live_bench", __doc__.split(":", 1)[1].strip())
    p.add_argument("--objects", type=int, default=3, help="objects in the bin (sim)")
    p.add_argument("--cycles", type=int, default=3, help="pick cycles per mode")
    p.add_argument("--seed", type=int, default=1, help="seed of the scene (the same for every mode)")
    p.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES), help="modes to run, in this order")
    p.add_argument("--repeats", type=int, default=1,
                   help="runs of each mode, interleaved (off idle client stalled off ...); the table shows means")
    p.add_argument("--no-warmup", action="store_true",
                   help="skip the untimed warm-up cycle (otherwise one cycle first, not counted: the first run "
                        "of a process pays for loading the networks and the URDFs)")
    p.add_argument("--planner", default=DEFAULT_PLANNER, help="grasp planner")
    p.add_argument("--out", type=Path, default=None, help="write the rows as JSON here")
    return p


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = build_parser()
    args = p.parse_args(argv)
    for flag, v in (("--objects", args.objects), ("--cycles", args.cycles), ("--repeats", args.repeats)):
        if v < 1:
            p.error(f"{flag} must be at least 1, got {v}")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    runs = []
    try:
        if not args.no_warmup:
            print("warm-up: one cycle, not counted ...", file=sys.stderr, flush=True)
            run_mode("off", argparse.Namespace(**{**vars(args), "cycles": 1}))
        for rep in range(args.repeats):
            for mode in args.modes:
                print(f"running mode {mode} ({args.cycles} cycles, {args.objects} objects, seed {args.seed}, "
                      f"run {rep + 1} of {args.repeats}) ...", file=sys.stderr, flush=True)
                runs.append(run_mode(mode, args))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    except CellError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    rows = [merge([r for r in runs if r["mode"] == m]) for m in args.modes]
    print(format_table(rows))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"modes": rows, "runs": runs}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
