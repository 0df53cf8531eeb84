"""Plots over the run: stage timings per cycle, outcomes and the cumulative success rate."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from cell.postmortem.read import RunLog
from cell.postmortem.summary import stage_values

__all__ = ["write_plots"]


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
    st = [stage_values(r) for r in recs]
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
