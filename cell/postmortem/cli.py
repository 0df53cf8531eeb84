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
import sys
from pathlib import Path
from typing import Any

from cell.errors import CellError, InputError
from cell.postmortem.cycle import cycle_report, format_cycle
from cell.postmortem.pictures import write_cycle_pictures
from cell.postmortem.plots import write_plots
from cell.postmortem.read import load_run
from cell.postmortem.replay import format_replay, replay
from cell.postmortem.summary import format_summary, summarize
from planning.planner import DEFAULT_PLANNER

__all__ = ["FIGURES_HELP", "build_parser", "main", "parse_args"]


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

