"""``python -m sim_backend.bench``: the clutter-removal benchmark in sim, for any planner.

A **round** is one seeded scene of ``--objects`` objects in the bin (``--no-bin``: on a flat tray of the same
floor, no walls). The cell's own tree plans from the camera frame and executes each grasp with the sim UR10
and gripper (one attempt per cycle: no in-cycle retries); a held object is carried to the place bin. The
round ends when the bin is empty, when the planner returns no grasp, after 2 consecutive failed attempts (the
VGN/GIGA rule), or at ``--max-attempts``. A planner that raises, hangs past ``--planner-timeout`` or returns
garbage is recorded as a failed attempt with the reason, and the benchmark goes on.

Metrics (per planner and setting, each defined in :mod:`cell.metrics`): success rate (held after lift and
transport / attempts), collision-free rate (attempts whose gripper and arm touched neither the bin nor a
non-target object before closing / attempts whose contacts were checked), completion (objects removed / objects
placed), first-grasp success (success of each round's first attempt, Fig. 7 left), planning time per stage
(p50/p95, wall) and sim picks per hour.

Results go to a timestamped folder under ``--out``: ``attempts.csv``, ``rounds.csv``, ``left.csv`` (the objects
still in the bin when each round ended: gap to the nearest wall, height, on another object), ``summary.json`` (stable
keys ``success_rate, collision_free_rate, completion, first_grasp_success, plan_time_p50_s, rounds,
attempts``), ``table.md`` (laid out like the paper's Table I) and PNG plots. Finished rounds are kept in
``rounds/`` as they finish, so an interrupted run resumes with ``--resume DIR``. ``--compare DIR ...`` prints
planners side by side from existing result folders.
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import os
import re
import sys
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from cell import metrics
from cell.config import ConfigFlag, flags_from_overrides, parse_overrides, refuse_overrides
from cell.errors import CellError, ConfigError
from cell.interfaces import LeftObject
from planning.planner import DEFAULT_PLANNER, PLANNER_FAILED, planner_names

#: Failed attempts in a row that end a round (the VGN/GIGA rule).
CONSECUTIVE_FAILURES = 2
SUMMARY_KEYS = ("success_rate", "collision_free_rate", "completion", "first_grasp_success", "plan_time_p50_s",
                "rounds", "attempts")
STAGES = ("cloud_s", "pga_s", "contacts_s", "grasps_s", "total_s")


@dataclass(frozen=True)
class BenchSetting:
    planner: str = DEFAULT_PLANNER
    objects: int = 10
    rounds: int = 100
    seed: int = 0
    with_bin: bool = True
    noise: bool = True
    objects_split: str = "all"
    max_attempts: int | None = None
    planner_timeout_s: float = 30.0
    first_only: bool = False
    config: str | None = None
    objects_dir: str | None = None
    #: ``--set`` options (``section.field=value``), applied to the config file before the round's own fields.
    overrides: tuple[str, ...] = ()

    @property
    def attempt_cap(self) -> int:
        return self.max_attempts if self.max_attempts is not None else 2 * self.objects + 5


@dataclass(frozen=True)
class AttemptRow:
    round: int
    attempt: int
    seed: int
    objects_left: int
    outcome: str
    success: bool
    collision: bool | None
    reason: str
    cycle_wall_s: float
    cycle_sim_s: float
    cloud_s: float
    pga_s: float
    contacts_s: float
    grasps_s: float
    total_s: float
    # What the grasp was and what the simulator knew about it (cell.interfaces.AttemptDiagnostics); None where
    # not measured. Read by ``--diagnose`` (sim_backend/diagnose.py).
    approach_tilt_deg: float | None = None
    grasp_width_m: float | None = None
    opening_m: float | None = None  # the opening the approach started with
    target: str | None = None
    target_mass_kg: float | None = None
    target_friction: float | None = None
    extent_m: float | None = None
    centre_offset_m: float | None = None
    top_above_pads_m: float | None = None
    opening_before_close_m: float | None = None
    held_at_close: bool | None = None
    close_force_n: float | None = None
    width_at_close_m: float | None = None
    contact_angle_deg: float | None = None
    lever_arm_m: float | None = None
    held_after_lift: bool | None = None
    touched_before_close: str | None = None
    near_before_close: str | None = None
    #: The planner's search that found the executed grasp (the last of the contact stage's steps, numbers as
    #: ``#``: "top # PGAs", "rim couples without O-PointNet in # tiles", ...); "" for a planner without steps.
    search: str | None = None


@dataclass(frozen=True)
class RoundRow:
    round: int
    seed: int
    objects: int
    removed: int
    attempts: int
    successes: int
    completion: float
    end_reason: str
    wall_s: float
    sim_s: float
    attempt_rows: tuple[AttemptRow, ...] = field(default=(), repr=False)
    #: The objects still in the bin when the round ended (empty where the oracle does not measure them).
    left_objects: tuple[LeftObject, ...] = field(default=(), repr=False)


#: The setting's fields and the config field each sets in every round; a ``--set`` of one of these keys sets the
#: field (as its flag would) unless the flag is given.
ROUND_FIELDS = (
    ConfigFlag("objects", "sim.objects"),
    ConfigFlag("objects_split", "sim.object_split"),
    ConfigFlag("objects_dir", "sim.objects_dir", from_config=lambda v: str(Path(v).resolve())),
    ConfigFlag("noise", "camera.depth_noise"),
    ConfigFlag("with_bin", "bin.wall_height", to_config=lambda v: None if v else 0.001, follows_set=False),
)

#: Fields every round sets from the bench's rules, which ``--set`` may not change: key -> what to use instead.
ROUND_RULES = {
    "sim.seed": "use --seed (round i's scene seed is seed x 100003 + i)",
    "cycle.retries_per_capture": "a round makes one attempt per cycle",
    "cycle.max_cycles": "use --max-attempts",
    "cycle.max_consecutive_failures": f"a round ends after {CONSECUTIVE_FAILURES} failed attempts in a row",
    "cycle.no_grasp_limit": "a round ends at the first cycle without a grasp",
}


def round_config(setting: BenchSetting, seed: int):
    """The cell configuration of one round: the config file, the setting's ``--set`` options, then the setting's
    scene (:data:`ROUND_FIELDS`) and the round's rules (one attempt per cycle)."""
    from cell.config import apply_overrides, flag_overrides, load_config, parse_overrides

    base = load_config(setting.config)
    overrides = parse_overrides(setting.overrides)
    refuse_overrides(overrides, ROUND_RULES)
    return apply_overrides(base, [
        *overrides, *flag_overrides(setting, ROUND_FIELDS), ("sim.seed", seed),
        ("cycle.retries_per_capture", 0), ("cycle.max_cycles", setting.attempt_cap + 5),
        ("cycle.max_consecutive_failures", 100), ("cycle.no_grasp_limit", 1)], "the bench's options")


def setting_dict(setting: BenchSetting) -> dict:
    """The setting as ``setting.json`` holds it (no ``overrides`` key without ``--set``)."""
    d = json.loads(json.dumps(asdict(setting)))
    if not d["overrides"]:
        del d["overrides"]
    return d


def _cell_runner(cfg, setting: BenchSetting):
    from cell.run import CellRunner

    return CellRunner(cfg, setting.planner, echo=lambda *_: None, planner_timeout_s=setting.planner_timeout_s)


def run_round(setting: BenchSetting, index: int, runner_factory=_cell_runner) -> RoundRow:
    """One round of the benchmark (runs in a worker process). ``runner_factory(cfg, setting)`` builds the cell
    (tests pass a scripted one)."""
    from cell.types import OutcomeKind

    seed = setting.seed * 100_003 + index
    cfg = round_config(setting, seed)
    t0 = time.perf_counter()
    runner = runner_factory(cfg, setting)
    oracle = runner.backend.oracle
    placed = oracle.objects_in_bin()
    rows: list[AttemptRow] = []
    failures = 0
    end = "attempt cap"
    sim0 = oracle.sim_time_s()
    try:
        cycle = 0
        while len(rows) < setting.attempt_cap:
            cycle += 1
            o = runner.run_cycle(cycle)
            planner_failed = o.kind is OutcomeKind.NO_GRASP and o.reason.startswith(PLANNER_FAILED)
            if o.kind is OutcomeKind.BIN_EMPTY:
                end = "bin empty"
                break
            if o.kind is OutcomeKind.NO_GRASP and not planner_failed:
                end = f"no grasp: {o.reason}"
                break
            counted = o.attempts > 0 or planner_failed or o.kind is OutcomeKind.UNREACHABLE
            if counted:
                success = o.kind is OutcomeKind.PICKED
                t = o.timings
                rows.append(AttemptRow(
                    round=index, attempt=len(rows) + 1, seed=seed, objects_left=oracle.objects_in_bin(),
                    outcome=o.kind.value, success=success, collision=o.collision, reason=o.reason,
                    cycle_wall_s=t.cycle_s, cycle_sim_s=t.sim_s, cloud_s=t.plan.cloud_s, pga_s=t.plan.pga_s,
                    contacts_s=t.plan.contacts_s, grasps_s=t.plan.grasps_s, total_s=t.plan.total_s,
                    **_attempt_diagnostics(runner, o)))
                failures = 0 if success else failures + 1
                if setting.first_only:
                    end = "first grasp only"
                    break
                if failures >= CONSECUTIVE_FAILURES:
                    end = f"{CONSECUTIVE_FAILURES} consecutive failures"
                    break
            if o.kind is OutcomeKind.FAULT:
                end = f"fault: {o.reason}"
                break
        removed = oracle.objects_placed()
        sim_s = oracle.sim_time_s() - sim0
        left = tuple(getattr(oracle, "objects_left", tuple)())
    finally:
        runner.close()
    done = metrics.completion(removed, placed)
    return RoundRow(round=index, seed=seed, objects=placed, removed=removed, attempts=len(rows),
                    successes=sum(r.success for r in rows), completion=done if done is not None else 0.0,
                    end_reason=end, wall_s=time.perf_counter() - t0, sim_s=sim_s, attempt_rows=tuple(rows),
                    left_objects=left)


def _attempt_diagnostics(runner, outcome) -> dict:
    """The executed grasp and the oracle's diagnostics of the cycle's last attempt, as AttemptRow fields."""
    attempts = getattr(getattr(runner, "bb", None), "attempts", None) if outcome.attempts > 0 else None
    if not attempts:
        return {}
    g = attempts[-1].grasp
    tilt = float(np.degrees(np.arccos(np.clip(-float(g.approach[2]), -1.0, 1.0))))
    d = runner.backend.oracle.diagnostics()
    opening = runner.cfg.gripper.approach_opening(g)
    contacts = getattr(runner.bb, "contacts", None)
    return {"approach_tilt_deg": round(tilt, 2), "grasp_width_m": round(float(g.width), 5),
            "opening_m": round(opening, 5), **asdict(d), "search": search_name(getattr(contacts, "steps", ()))}


def search_name(steps) -> str:
    """The search that found a plan's grasps, from its contact stage's steps (each search the planner made, in
    order: the last one found them), with its numbers as ``#`` so that equal searches count together; "" when
    the planner names no steps."""
    steps = tuple(steps or ())
    return re.sub(r"\d+", "#", steps[-1]) if steps else ""


#: Seed of the bootstrap behind the reported intervals, so a result folder always gives the same ones.
INTERVAL_SEED = 0
#: The rates reported with an interval, as table.md names them.
INTERVAL_LABELS = (("success_rate", "success"), ("collision_free_rate", "collision-free"),
                   ("completion", "completion"), ("first_grasp_success", "first grasp"))


def summarize(rounds: list[RoundRow]) -> dict:
    """The benchmark's metrics from round records (:mod:`cell.metrics`; tested on hand-made records)."""
    attempts = [a for r in rounds for a in r.attempt_rows]
    n = len(attempts)
    successes = sum(a.success for a in attempts)
    firsts = [r.attempt_rows[0].success for r in rounds if r.attempt_rows]
    placed = sum(r.objects for r in rounds)
    planned = [a for a in attempts if a.total_s > 0]
    stages = {st: metrics.percentiles([getattr(a, st) for a in planned]) for st in STAGES}
    sim_s = sum(r.sim_s for r in rounds)
    wall_s = sum(r.wall_s for r in rounds)
    rng = np.random.default_rng(INTERVAL_SEED)
    checked = [[a.collision for a in r.attempt_rows if a.collision is not None] for r in rounds]
    intervals = {
        "success_rate": metrics.rate_interval([sum(a.success for a in r.attempt_rows) for r in rounds],
                                              [len(r.attempt_rows) for r in rounds], rng),
        "collision_free_rate": metrics.rate_interval([sum(not c for c in cs) for cs in checked],
                                                     [len(cs) for cs in checked], rng),
        "completion": metrics.rate_interval([r.removed for r in rounds], [r.objects for r in rounds], rng),
        "first_grasp_success": metrics.wilson_interval(sum(firsts), len(firsts)),
    }
    return {
        "rounds": len(rounds),
        "attempts": n,
        "success_rate": metrics.success_rate(successes, n),
        "collision_free_rate": metrics.collision_free_rate(a.collision for a in attempts),
        "completion": metrics.completion(sum(r.removed for r in rounds), placed),
        "first_grasp_success": metrics.first_grasp_success(firsts),
        "plan_time_p50_s": stages["total_s"]["p50"],
        "plan_time_p95_s": stages["total_s"]["p95"],
        "plan_stages_s": stages,
        "picks_per_hour_sim": metrics.picks_per_hour(successes, sim_s),
        "picks_per_hour_wall": metrics.picks_per_hour(successes, wall_s),
        "objects_placed": placed,
        "objects_removed": sum(r.removed for r in rounds),
        "end_reasons": _count(r.end_reason.split(":")[0] for r in rounds),
        "outcomes": _count(a.outcome for a in attempts),
        "intervals_95": {k: None if v is None else list(v) for k, v in intervals.items()},
    }


def _count(items) -> dict[str, int]:
    out: dict[str, int] = {}
    for i in items:
        out[i] = out.get(i, 0) + 1
    return out


# ---------------------------------------------------------------------------------------------------- results
def _round_path(folder: Path, index: int) -> Path:
    return folder / "rounds" / f"round-{index:05d}.json"


def _save_round(folder: Path, row: RoundRow) -> None:
    p = _round_path(folder, row.round)
    p.parent.mkdir(parents=True, exist_ok=True)
    data = asdict(row)
    tmp = p.with_suffix(".tmp")
    tmp.write_text(json.dumps(data))
    tmp.replace(p)


def _load_round(path: Path) -> RoundRow | None:
    try:
        d = json.loads(path.read_text())
        atts = tuple(AttemptRow(**a) for a in d.pop("attempt_rows"))
        left = tuple(LeftObject(**o) for o in d.pop("left_objects", ()))  # none in folders made before
        return RoundRow(**d, attempt_rows=atts, left_objects=left)
    except (OSError, ValueError, TypeError, KeyError):
        return None  # half-written or foreign: redone


def _load_rounds(folder: Path) -> dict[int, RoundRow]:
    """The finished rounds of a result folder, by index (half-written ones left out)."""
    rows = (_load_round(p) for p in sorted((folder / "rounds").glob("round-*.json")))
    return {r.round: r for r in rows if r is not None}


def _pct(v) -> str:
    return metrics.percent(v, 2, " ")


def table_md(setting: BenchSetting, s: dict) -> str:
    col = "with Bin" if setting.with_bin else "without Bin"
    return "\n".join([
        f"| planner | {col}: Success rate | Collision-free | Completion | First grasp | Computing time p50 (s) |",
        "|---|---|---|---|---|---|",
        f"| {setting.planner} | {_pct(s['success_rate'])} | {_pct(s['collision_free_rate'])} | "
        f"{_pct(s['completion'])} | {_pct(s['first_grasp_success'])} | "
        f"{s['plan_time_p50_s']:.3f} |" if s["plan_time_p50_s"] is not None else
        f"| {setting.planner} | n/a | n/a | n/a | n/a | n/a |",
        "",
        f"{s['rounds']} rounds of {setting.objects} objects, {s['attempts']} attempts, noise "
        f"{'on' if setting.noise else 'off'}, objects: {setting.objects_split}, seed {setting.seed}.",
        *([] if "intervals_95" not in s else [
            "95 % intervals (the rounds resampled; cell/metrics.py): " + ", ".join(
                f"{label} {metrics.interval_text(s['intervals_95'][key])}" for key, label in INTERVAL_LABELS) + "."]),
    ])


def write_results(folder: Path, setting: BenchSetting, rounds: list[RoundRow]) -> dict:
    rounds = sorted(rounds, key=lambda r: r.round)
    s = summarize(rounds)
    s["setting"] = setting_dict(setting)
    attempts = [a for r in rounds for a in r.attempt_rows]
    with open(folder / "attempts.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(AttemptRow.__dataclass_fields__))
        w.writeheader()
        w.writerows(asdict(a) for a in attempts)
    nested = ("attempt_rows", "left_objects")
    with open(folder / "rounds.csv", "w", newline="") as f:
        fields = [k for k in RoundRow.__dataclass_fields__ if k not in nested]
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows({k: v for k, v in asdict(r).items() if k not in nested} for r in rounds)
    with open(folder / "left.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["round", "end_reason", *LeftObject.__dataclass_fields__])
        w.writeheader()
        w.writerows({"round": r.round, "end_reason": r.end_reason, **asdict(o)} for r in rounds for o in r.left_objects)
    (folder / "summary.json").write_text(json.dumps(s, indent=2, sort_keys=True))
    (folder / "table.md").write_text(table_md(setting, s) + "\n")
    _plots(folder, rounds)
    return s


def _plots(folder: Path, rounds: list[RoundRow]) -> dict | None:
    """``plots.png``: planning-time histogram per stage (only stages that took time; the axis from 0 s) and
    success rate by objects in the bin. Returns what was drawn (stages, time axis) for the tests."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - matplotlib is a dependency
        return None
    attempts = [a for r in rounds for a in r.attempt_rows]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
    stages = []
    planned = [a for a in attempts if a.total_s > 0]
    longest = max((a.total_s for a in planned), default=0.0)
    for st in ("pga_s", "contacts_s", "grasps_s", "total_s"):
        vals = [getattr(a, st) for a in planned if getattr(a, st) > 0]  # a stage a planner skips took no time
        if vals:
            ax[0].hist(vals, bins=np.linspace(0.0, longest * 1.02, 31), histtype="step", label=st[:-2])
            stages.append(st)
    ax[0].set_xlim(0.0, longest * 1.05 if longest > 0 else 1.0)
    ax[0].set_xlabel("planning time (s)")
    ax[0].set_ylabel("attempts")
    if stages:
        ax[0].legend()
    by_left: dict[int, list[bool]] = {}
    for a in attempts:
        by_left.setdefault(a.objects_left + (1 if a.success else 0), []).append(a.success)
    ks = sorted(by_left)
    ax[1].plot(ks, [np.mean(by_left[k]) for k in ks], "o-")
    ax[1].set_xlabel("objects in the bin before the attempt")
    ax[1].set_ylabel("success rate")
    ax[1].set_ylim(0, 1.05)
    from matplotlib.ticker import MaxNLocator

    ax[1].xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.tight_layout()
    fig.savefig(folder / "plots.png", dpi=100)
    drawn = {"stages": stages, "time_axis": tuple(float(v) for v in ax[0].get_xlim())}
    plt.close(fig)
    return drawn


def run_bench(setting: BenchSetting, out: Path, workers: int = 1, resume: Path | None = None,
              progress=print) -> tuple[Path, dict]:
    if resume is not None:
        folder = resume
        saved = json.loads((folder / "setting.json").read_text())
        if saved != setting_dict(setting):
            raise ConfigError(f"{folder} was started with another setting ({saved}); resume with the same options")
    else:
        stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
        name = f"{stamp}-{setting.planner.replace(':', '_').replace('/', '_')}-{setting.objects}obj" \
               f"{'' if setting.with_bin else '-nobin'}"
        out.mkdir(parents=True, exist_ok=True)
        for n in range(1, 1000):   # two runs started in the same second get folders of their own
            folder = out / (name if n == 1 else f"{name}-{n}")
            try:
                folder.mkdir(exist_ok=False)
                break
            except FileExistsError:
                continue
        else:
            raise ConfigError(f"{out} holds 999 result folders named {name}*: choose another --out")
        (folder / "setting.json").write_text(json.dumps(setting_dict(setting)))
    done: dict[int, RoundRow] = {}
    for i in range(setting.rounds):
        r = _load_round(_round_path(folder, i)) if _round_path(folder, i).exists() else None
        if r is not None:
            done[i] = r
    todo = [i for i in range(setting.rounds) if i not in done]
    t0 = time.perf_counter()
    if todo:
        if workers > 1:
            ctx = mp.get_context("spawn")
            # Each worker's torch gets its share of the cores: two workers with two threads each on two cores
            # spend their time waiting for each other's threads.
            threads = max(1, (os.cpu_count() or 1) // workers)
            with ctx.Pool(workers) as pool:
                for row in pool.imap_unordered(_worker, [(setting, i, threads) for i in todo]):
                    _save_round(folder, row)
                    done[row.round] = row
                    _progress(progress, len(done), setting.rounds, t0, len(todo) - (setting.rounds - len(done)))
        else:
            for k, i in enumerate(todo, 1):
                row = run_round(setting, i)
                _save_round(folder, row)
                done[i] = row
                _progress(progress, len(done), setting.rounds, t0, k)
    summary = write_results(folder, setting, list(done.values()))
    return folder, summary


def _worker(args) -> RoundRow:
    setting, i, threads = args
    import torch

    torch.set_num_threads(threads)
    return run_round(setting, i)


def _progress(progress, done: int, total: int, t0: float, new: int) -> None:
    el = time.perf_counter() - t0
    rate = new / el if el > 0 and new > 0 else 0.0
    eta = (total - done) / rate if rate > 0 else float("nan")
    if hasattr(progress, "rounds_done"):  # a progress bar (the command line's)
        progress.rounds_done(done, total)
        return
    progress(f"round {done}/{total}  {rate * 60:.1f} rounds/min  ETA {eta / 60:.1f} min")


def compare(folders: list[Path]) -> str:
    lines = ["| result | planner | objects | bin | rounds | success | collision-free | completion | first grasp | "
             "plan p50 (s) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for f in folders:
        s = json.loads((Path(f) / "summary.json").read_text())
        st = s["setting"]
        p50 = s["plan_time_p50_s"]
        lines.append(f"| {Path(f).name} | {st['planner']} | {st['objects']} | {'yes' if st['with_bin'] else 'no'} | "
                     f"{s['rounds']} | {_pct(s['success_rate'])} | {_pct(s['collision_free_rate'])} | "
                     f"{_pct(s['completion'])} | {_pct(s['first_grasp_success'])} | "
                     f"{'n/a' if p50 is None else f'{p50:.3f}'} |")
    if len(folders) == 2:
        try:
            lines += ["", paired_md(*folders, paired(*folders))]
        except ConfigError:
            pass  # not on the same scenes: the figures side by side only
    return "\n".join(lines)


def _attempt_key(a: AttemptRow) -> tuple | None:
    """What identifies an attempt across two runs of the same scene: its target, its grasp's width and tilt and
    its outcome (None where the attempt carries no diagnostics)."""
    if a.grasp_width_m is None:
        return None
    tilt = None if a.approach_tilt_deg is None else round(a.approach_tilt_deg, 2)
    return (a.target, round(a.grasp_width_m, 4), tilt, a.outcome)


@dataclass(frozen=True)
class Pairing:
    """Two runs on the same scenes, paired round by round (:func:`paired`)."""

    rounds: int     # rounds in both runs
    same: int       # rounds whose attempts were the same to the end
    ended: int      # rounds where one run stopped where the other went on
    diverged: int   # rounds with a first differing attempt that both runs diagnosed
    a_held: int     # that attempt held in the first run
    b_held: int     # ... in the second
    a_only: int     # held in the first run alone (a discordant pair)
    b_only: int     # held in the second alone
    p: float | None  # two-sided sign test of the discordant pairs; None without any


def paired(a: Path, b: Path) -> Pairing:
    """Two result folders on the same scenes (the same seed, objects and object set), round by round: the first
    attempt at which ``b`` tried another grasp than ``a``, or the same grasp with another outcome. Up to it both saw
    the same scene, so its outcome in each is a paired comparison of the two settings there (their choice, or how
    it was carried out), free of how the rounds' later scenes differ.
    Raises :class:`ConfigError` when the folders are not on the same scenes."""
    from scipy.stats import binomtest

    sa, sb = (json.loads((Path(f) / "setting.json").read_text()) for f in (a, b))
    for k in ("seed", "objects", "objects_split", "objects_dir", "with_bin", "noise"):
        if sa.get(k) != sb.get(k):
            raise ConfigError(f"--compare: {a} and {b} are not on the same scenes ({k}: {sa.get(k)!r} against "
                              f"{sb.get(k)!r}); pair runs made with the same --seed, --objects and objects")
    ra, rb = _load_rounds(Path(a)), _load_rounds(Path(b))
    common = sorted(set(ra) & set(rb))
    same = ended = 0
    held: list[tuple[bool, bool]] = []   # (A, B) at each round's first differing attempt
    for i in common:
        xa, xb = ra[i].attempt_rows, rb[i].attempt_rows
        ka, kb = [_attempt_key(x) for x in xa], [_attempt_key(x) for x in xb]
        k = next((k for k, (p, q) in enumerate(zip(ka, kb)) if p != q or p is None), min(len(ka), len(kb)))
        if k == len(ka) == len(kb):
            same += 1
        elif k == min(len(ka), len(kb)):
            ended += 1  # one run ended the round where the other went on, on the same scene
        elif ka[k] is not None and kb[k] is not None:  # else no diagnostics to pair them by
            held.append((bool(xa[k].success), bool(xb[k].success)))
    a_only = sum(x and not y for x, y in held)
    b_only = sum(y and not x for x, y in held)
    p = float(binomtest(b_only, a_only + b_only, 0.5).pvalue) if a_only + b_only else None
    return Pairing(rounds=len(common), same=same, ended=ended, diverged=len(held),
                   a_held=sum(x for x, _ in held), b_held=sum(y for _, y in held), a_only=a_only, b_only=b_only,
                   p=p)


def paired_md(a: Path, b: Path, d: Pairing) -> str:
    """:func:`paired` in words, A the first folder and B the second."""
    p = "n/a" if d.p is None else f"{d.p:.2f}"
    return (f"Paired on the same scenes, A = {Path(a).name}, B = {Path(b).name} ({d.rounds} rounds: "
            f"{d.same} the same to the end, {d.ended} ended by one where the other went on): at the first "
            f"attempt that differs ({d.diverged} rounds) A held {d.a_held} and B {d.b_held}; held by A "
            f"alone {d.a_only}, by B alone {d.b_only} (sign test p = {p}).")


#: Object counts of the paper's Fig. 7 (left).
FIG7_OBJECTS = (1, 5, 10, 15, 20, 25, 30)


def experiment_settings(name: str, base: BenchSetting) -> list[BenchSetting]:
    """The settings of one of the paper's experiments, from the command line's base setting."""
    from dataclasses import replace

    if name == "table1":  # Table I: 10 objects, with and without bin
        return [replace(base, with_bin=True), replace(base, with_bin=False)]
    if name == "fig7":  # Fig. 7 left: first-grasp success against the number of objects
        return [replace(base, objects=n, first_only=True) for n in FIG7_OBJECTS]
    if name == "ablation":  # Fig. 9a: without step 1 (O-PointNet on the whole bin cloud)
        return [replace(base, planner="learned"), replace(base, planner="learned-nopga")]
    if name == "noise":
        return [replace(base, noise=False), replace(base, noise=True)]
    if name == "objects":
        return [replace(base, objects_split="train"), replace(base, objects_split="test")]
    raise ConfigError(f"unknown experiment {name!r}; choose table1, fig7, ablation, noise or objects")


def fig7_plot(folders: list[Path], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = []
    for f in folders:
        s = json.loads((Path(f) / "summary.json").read_text())
        pts.append((s["setting"]["objects"], s["first_grasp_success"] or 0.0))
    pts.sort()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot([p[0] for p in pts], [100 * p[1] for p in pts], "o-")
    ax.set_xlabel("number of objects")
    ax.set_ylabel("success rate of first grasp (%)")
    ax.set_ylim(0, 105)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


class _RoundBar:
    """The bench's progress bar (tqdm, with ETA), one step per finished round; ``--quiet``: nothing."""

    def __init__(self, quiet: bool, label: str) -> None:
        self.quiet, self.label, self.bar = quiet, label, None

    def rounds_done(self, done: int, total: int) -> None:
        if self.quiet:
            return
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=0, desc=self.label, unit="round", dynamic_ncols=True)
        self.bar.n = done
        if done >= total:
            self.close()  # draws the finished bar, once
        else:
            self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None

    def __call__(self, text: str) -> None:
        if not self.quiet:
            print(text)


def build_parser() -> argparse.ArgumentParser:
    from cell.cli_style import add_quiet, add_set, parser

    p = parser("python -m sim_backend.bench", __doc__.split(":", 1)[1].strip().split("\n\n")[0],
               epilog=METRICS_HELP)
    p.add_argument("--planner", default=DEFAULT_PLANNER,
                   help=f"{', '.join(planner_names())} or package.module:callable")
    p.add_argument("--objects", type=int, default=10, help="objects dropped into the bin per round (at least 1)")
    p.add_argument("--rounds", type=int, default=100, help="rounds (seeded scenes; at least 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first round's scene (round i: seed + i)")
    p.add_argument("--no-bin", action="store_true", help="a flat tray of the same floor, no walls")
    p.add_argument("--noise", choices=("on", "off"), default="on", help="simulated depth noise")
    p.add_argument("--objects-split", choices=("all", "train", "val", "test", "household"), default="all",
                   help="which object set the scenes draw from "
                        "(household: the test split's household models alone)")
    p.add_argument("--max-attempts", type=int, default=None, help="per round (default: 2 x objects + 5)")
    p.add_argument("--first-only", action="store_true", help="only each round's first attempt (Fig. 7 left)")
    p.add_argument("--planner-timeout", type=float, default=30.0, help="s; a slower plan is a failed attempt")
    p.add_argument("--config", default=None, help="cell TOML config the rounds start from (default: the "
                                                  "built-in defaults)")
    p.add_argument("--objects-dir", default=None, metavar="DIR",
                   help="your own parts instead of the built-in objects (a folder of STL/OBJ/PLY meshes or URDFs; "
                        "docs/own-objects.md); --objects-split does not apply then (default: the built-in objects)")
    p.add_argument("--workers", type=int, default=1, help="rounds run in parallel, one process each")
    p.add_argument("--out", type=Path, default=Path("bench_results"),
                   help="parent folder of the timestamped result folder")
    p.add_argument("--resume", type=Path, default=None, help="finish an interrupted result folder")
    p.add_argument("--compare", type=Path, nargs="+", default=None, help="print result folders side by side")
    p.add_argument("--experiment", choices=("table1", "fig7", "ablation", "noise", "objects"), default=None,
                   help="run one of the paper's experiments (several settings) from these options")
    p.add_argument("--diagnose", action="store_true",
                   help="after the run, rank the failed attempts' causes from what the simulator knew "
                        "(diagnose.md and diagnose.png in the result folder; for an existing folder: "
                        "python -m sim_backend.diagnose DIR)")
    add_set(p)
    add_quiet(p, "no progress bar")
    return p


#: What the figures of the table mean (under --help and in docs/commands.md; defined in cell/metrics.py).
METRICS_HELP = """\
the table's figures (defined in cell/metrics.py; n/a where there is nothing to measure):
  success rate     attempts whose object was held after lift and transport / attempts
  collision-free   attempts whose gripper and arm touched neither the bin nor a non-target object before the
                   gripper closed / attempts whose contacts were checked (an attempt stopped before they were
                   judged, e.g. the arm did not reach its approach pose, is left out; a collision during lift or
                   transport does not count against it)
  completion       objects removed / objects placed, over all rounds
  first-grasp      success of each round's first attempt (the paper's Fig. 7 left)
  plan p50/p95     planning wall time per attempt, by stage
"""


def _remove_unfinished(out: Path, before: set[Path]) -> None:
    """Result folders this command made that hold no finished round (a start that failed): removed."""
    import shutil

    if not out.is_dir():
        return
    for f in set(out.iterdir()) - before:
        if f.is_dir() and (f / "setting.json").is_file() and not any((f / "rounds").glob("*.json")):
            shutil.rmtree(f, ignore_errors=True)
    if not before and not any(out.iterdir()):
        out.rmdir()


def setting_from_args(args: argparse.Namespace, given: set[str] = frozenset()) -> BenchSetting:
    """The bench's setting from its options; ``given``: the destinations the command line gave (a ``--set`` of a
    :data:`ROUND_FIELDS` key sets that field when its flag is left out)."""
    setting = BenchSetting(planner=args.planner, objects=args.objects, rounds=args.rounds, seed=args.seed,
                           with_bin=not args.no_bin, noise=args.noise == "on", objects_split=args.objects_split,
                           max_attempts=args.max_attempts, planner_timeout_s=args.planner_timeout,
                           first_only=args.first_only, config=args.config,
                           objects_dir=str(Path(args.objects_dir).resolve()) if args.objects_dir else None,
                           overrides=tuple(args.set))
    overrides = parse_overrides(setting.overrides)
    refuse_overrides(overrides, ROUND_RULES)
    fields = argparse.Namespace(**asdict(setting))
    flags_from_overrides(fields, given, ROUND_FIELDS, overrides)
    return BenchSetting(**vars(fields))


def main(argv: list[str] | None = None) -> int:
    from cell.cli_style import check_at_least, parse_given
    from perception.cpu import passive_openmp_waits

    passive_openmp_waits()  # as the cell runs; the spawned workers inherit it (perception/cpu.py)

    p = build_parser()
    args, given = parse_given(p, argv)
    check_at_least(p, args, 1, "--objects", "--rounds", "--workers", "--max-attempts")
    if args.planner_timeout <= 0:
        p.error(f"--planner-timeout must be above 0 s, got {args.planner_timeout}")
    if args.resume is not None and not (args.resume / "setting.json").is_file():
        p.error(f"--resume {args.resume}: not a result folder of this benchmark (no setting.json)")
    if args.compare:
        print(compare(args.compare))
        return 0
    try:
        setting = setting_from_args(args, given)
        round_config(setting, 0)  # a bad --config or --set is refused before any result folder exists
    except CellError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    before = set(args.out.iterdir()) if args.out.is_dir() else set()
    bar = _RoundBar(args.quiet, f"{setting.planner} {setting.objects} obj")
    try:
        if setting.objects_dir is not None:  # refused before any result folder exists
            from sim_backend.user_objects import load_objects_dir

            parts = load_objects_dir(setting.objects_dir, round_config(setting, 0).gripper.max_width)
            for why in parts.refused:
                print(f"warning: refused {why}", file=sys.stderr)
        if args.experiment:
            folders = [run_bench(st, args.out, workers=args.workers, progress=bar)[0]
                       for st in experiment_settings(args.experiment, setting)]
            table = compare(folders)
            stamp = datetime.now(timezone.utc).strftime("%Y%m%d-%H%M%S")
            summary_md = args.out / f"{stamp}-{args.experiment}.md"
            summary_md.write_text(table + "\n")
            if args.experiment == "fig7":
                fig7_plot(folders, args.out / f"{stamp}-fig7.png")
            print(table)
            print(f"results: {summary_md}")
            return 0
        folder, s = run_bench(setting, args.out, workers=args.workers, resume=args.resume, progress=bar)
    except CellError as err:
        bar.close()
        _remove_unfinished(args.out, before)
        print(f"error: {err}", file=sys.stderr)
        return 2
    print((folder / "table.md").read_text())
    if args.diagnose:
        from sim_backend.diagnose import write_diagnosis

        print(write_diagnosis(folder))
    print(f"results: {folder}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
