"""What happened in a run, from its MCAP file alone (``python -m cell.postmortem``, :mod:`cell.postmortem.cli`).

Modules by job: :mod:`~cell.postmortem.read` (the file's messages grouped into cycles), :mod:`~cell.postmortem.summary`
(the run's summary: :func:`summarize`, :func:`format_summary`), :mod:`~cell.postmortem.cycle` (one cycle's report),
:mod:`~cell.postmortem.pictures` (one cycle's images with tiles and grasps, its TCP path),
:mod:`~cell.postmortem.plots` (timings and outcomes over the run), :mod:`~cell.postmortem.replay` (today's planner
on the logged frames) and :mod:`~cell.postmortem.cli` (the command line).
"""

from cell.postmortem.cli import FIGURES_HELP, build_parser, main, parse_args
from cell.postmortem.cycle import cycle_report, format_cycle, frame_of
from cell.postmortem.pictures import (
    depth_colour_bar,
    executed_and_first_choice,
    path_markers,
    tile_labels,
    write_cycle_pictures,
)
from cell.postmortem.plots import write_plots
from cell.postmortem.read import CycleLog, RunLog, load_run, run_config
from cell.postmortem.replay import (
    SAME_ANGLE_DEG,
    SAME_CENTRE_M,
    SAME_WIDTH_M,
    compare_grasps,
    format_replay,
    replay,
)
from cell.postmortem.summary import format_summary, normalize_reason, summarize

__all__ = [
    "FIGURES_HELP",
    "SAME_ANGLE_DEG",
    "SAME_CENTRE_M",
    "SAME_WIDTH_M",
    "CycleLog",
    "RunLog",
    "build_parser",
    "compare_grasps",
    "cycle_report",
    "depth_colour_bar",
    "executed_and_first_choice",
    "format_cycle",
    "format_replay",
    "format_summary",
    "frame_of",
    "load_run",
    "main",
    "normalize_reason",
    "parse_args",
    "path_markers",
    "replay",
    "run_config",
    "summarize",
    "tile_labels",
    "write_cycle_pictures",
    "write_plots",
]
