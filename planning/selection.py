"""Grasp selection, paper section IV-D, eqs. (6)-(8).

Two criteria, in this order: (i) the approach region - the line through the grasp centre along the approach
``a``, followed back from the centre up to the bin's top plane ``z = h``, must meet that plane inside the safe
rectangle ``|x - x_c| <= x_limit, |y - y_c| <= y_limit`` (so the gripper enters the bin through its opening,
not through a wall); (ii) of the grasps that pass, the highest grasp centre first (fewer collisions).

The cell's whole selection pipeline is defined here once, one function per step, each returning a
:class:`SelectionStep` (the grasps it kept, why none is left, its wall time):

1. :func:`approach_region_step` - eqs. (6)-(8);
2. :func:`ranking_step` - highest first, or the planner's own order (``ContactStage.keep_order``);
3. :func:`repeats_step` - without the grasps that failed on earlier captures (:class:`Repeats`; the tree's
   failed-grasp memory), so that they neither end the search nor take the places of the grasps to try; and
   with the grasps near one of them (most likely on the same object) after all the others;
4. :func:`clearance_step` - the first grasps whose swept gripper is free (:func:`planning.collision.first_clear`);
   with ``gripper.room_first``, those with the most room beside the pads first.
   The tree gives the grasp it is about to try the widest approach opening the sweep finds room for
   (:func:`planning.collision.widen_openings`, in ``behaviours.act.NextCandidate``).

The behaviour tree runs them as nodes (``behaviours/perceive.py``; the repeats are dropped in its clearance node);
:func:`select` runs them all in one call (``Planner.plan``, the learned planner's search for a clear grasp).
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from cell.config import GripperConfig
from cell.errors import InputError
from cell.types import BinGeometry, Grasp
from planning.collision import first_clear, room_first as collision_room_first

__all__ = [
    "approach_line_point", "in_approach_region", "filter_approach_region", "rank_by_height", "select_grasps",
    "SelectionStep", "Selection", "OUTSIDE_REGION", "BLOCKED", "REPEATS", "Repeats", "approach_region_step",
    "ranking_step", "repeats_step", "clearance_step", "select", "distinct_from", "defer_near"]

#: |a_z| below this counts as a horizontal approach (no intersection with a horizontal plane).
_HORIZONTAL_EPS = 1e-9


def approach_line_point(grasp: Grasp, h: float) -> tuple[float, float]:
    """Eq. (8): ``(x, y)`` where the line through the grasp centre along ``a`` (eq. 7) meets the plane ``z = h``::

        x = x_a (h - z_g) / z_a + x_g,    y = y_a (h - z_g) / z_a + y_g

    Raises :class:`InputError` when the approach is horizontal (``|a_z| < 1e-9``: the line never meets it).
    """
    a = grasp.approach
    g = grasp.center
    if abs(a[2]) < _HORIZONTAL_EPS:
        raise InputError(f"grasp approach {a.round(6).tolist()} is horizontal: its line never meets z = {h}")
    t = (float(h) - g[2]) / a[2]
    return float(g[0] + a[0] * t), float(g[1] + a[1] * t)


def _inside(x: float, y: float, bin: BinGeometry) -> bool:
    return abs(x - bin.center[0]) <= bin.x_limit and abs(y - bin.center[1]) <= bin.y_limit


def in_approach_region(grasp: Grasp, bin: BinGeometry) -> bool:
    """Eq. (6) with ``h = bin.top_z``, bin centre ``(x_c, y_c)`` and half sizes ``bin.x_limit/y_limit``.

    Cases eq. (8) does not cover, and the choice made for each:

    - grasp centre **above** the top plane (``z_g > h``): the gripper never crosses the plane on its way in
      (it comes from above the centre), so the grasp is inside iff the centre's own ``(x, y)`` is inside the
      rectangle (whatever ``a`` is);
    - centre at or below ``h`` with an approach that is **not downward** (``a_z >= -1e-9``): the gripper
      would have to sit below the bin's rim beside or under the object, i.e. inside the bin's walls or floor;
      such a grasp is rejected (outside). Reconstructed grasps always point down, so this only guards
      externally made grasps.
    - otherwise eq. (8) gives the crossing point, and eq. (6) decides; points on the border are inside.
    """
    h = bin.top_z
    g = grasp.center
    if g[2] > h:
        return _inside(float(g[0]), float(g[1]), bin)
    if grasp.approach[2] >= -_HORIZONTAL_EPS:
        return False
    x, y = approach_line_point(grasp, h)
    return _inside(x, y, bin)


def filter_approach_region(grasps: Iterable[Grasp], bin: BinGeometry) -> tuple[Grasp, ...]:
    """The grasps inside the approach region (:func:`in_approach_region`), input order kept."""
    return tuple(g for g in grasps if in_approach_region(g, bin))


def rank_by_height(grasps: Iterable[Grasp]) -> tuple[Grasp, ...]:
    """Best first: highest grasp centre first; equal heights by higher score; then by input order (a stable,
    deterministic sort)."""
    indexed = list(enumerate(grasps))
    indexed.sort(key=lambda ig: (-float(ig[1].center[2]), -float(ig[1].score), ig[0]))
    return tuple(g for _, g in indexed)


def select_grasps(grasps: Iterable[Grasp], bin: BinGeometry) -> tuple[Grasp, ...]:
    """The paper's selection: :func:`filter_approach_region`, then :func:`rank_by_height` (best first)."""
    return rank_by_height(filter_approach_region(grasps, bin))


def distinct_from(grasp: Grasp, tried: Iterable[Grasp], min_distance: float = 0.015,
                  min_angle_deg: float | None = None) -> bool:
    """True when ``grasp`` is not (almost) one of ``tried``: a retry after a failed attempt should not repeat
    the grasp that failed. A grasp of ``tried`` is the same when its centre is closer than ``min_distance`` (m)
    and, with ``min_angle_deg``, its closing line (the baseline, either way) is within that angle of
    ``grasp``'s: the same spot closed across another line is a different grasp of the object."""
    cos_max = None if min_angle_deg is None or min_angle_deg >= 90.0 else np.cos(np.radians(min_angle_deg))
    for t in tried:
        if float(np.linalg.norm(grasp.center - t.center)) >= min_distance:
            continue
        if cos_max is not None and abs(float(grasp.baseline @ t.baseline)) < cos_max:
            continue
        return False
    return True


def defer_near(grasps: Iterable[Grasp], failed: Iterable[Grasp], radius: float) -> tuple[Grasp, ...]:
    """``grasps`` with those whose centre lies within ``radius`` (m) of a ``failed`` grasp's centre moved after
    all the others, each part in its order: after a failed attempt another object goes first, and the one that
    failed (its grasps are near the failed one) is tried again when nothing else is left."""
    memory = Repeats(tuple(failed), radius=0.0, defer_radius=radius)
    grasps = tuple(grasps)
    if not memory:
        return grasps
    near = [memory.defers(g) for g in grasps]
    return (*(g for g, n in zip(grasps, near) if not n), *(g for g, n in zip(grasps, near) if n))


# ---------------------------------------------------------------------------------------------------------------
# The selection pipeline, step by step


#: Why no grasp is left after the approach-region step (``{n}``: the grasps that went into it).
OUTSIDE_REGION = "all {n} candidates approach from outside the safe region"
#: Why no grasp is left after the clearance step; step 2's searches (``ContactStage.steps``) are appended.
BLOCKED = "all {n} candidates are blocked for the gripper's approach"
#: Why no grasp is left after the repeats step.
REPEATS = ("all {n} candidates are within {radius_mm:.0f} mm of a grasp that failed on an earlier capture, closing "
           "within {angle:g} deg of it")


@dataclass(frozen=True, eq=False)
class Repeats:
    """The grasps not to try again: those that failed on earlier captures (base frame), and what makes a
    candidate one of them (:func:`distinct_from`: centre within ``radius`` m and closing line within
    ``angle_deg``); and the candidates to try after all others, those whose centre lies within
    ``defer_radius`` m of a failed grasp (:func:`defer_near`; 0: none). Empty: nothing is avoided."""

    failed: tuple[Grasp, ...] = ()
    radius: float = 0.025
    angle_deg: float = 30.0
    defer_radius: float = 0.0

    def allows(self, grasp: Grasp) -> bool:
        return distinct_from(grasp, self.failed, self.radius, self.angle_deg)

    def defers(self, grasp: Grasp) -> bool:
        """Whether ``grasp`` goes after the others: its centre lies within ``defer_radius`` of a failed grasp's."""
        return self.defer_radius > 0 and any(
            float(np.linalg.norm(np.asarray(grasp.center, dtype=float) - np.asarray(f.center, dtype=float)))
            < self.defer_radius for f in self.failed)

    def __bool__(self) -> bool:
        return bool(self.failed) and (self.radius > 0 or self.defer_radius > 0)


@dataclass(frozen=True, eq=False)
class SelectionStep:
    """One step's result: the grasps it kept (in order), why none is left (``""`` when some are), and its wall
    time in seconds (part of ``PlanTimings.grasps_s``)."""

    grasps: tuple[Grasp, ...]
    reason: str = ""
    wall_s: float = 0.0


@dataclass(frozen=True, eq=False)
class Selection:
    """The whole pipeline's result: each step that ran (a step after one that kept nothing does not run)."""

    steps: tuple[SelectionStep, ...]

    @property
    def grasps(self) -> tuple[Grasp, ...]:
        """The selected grasps, best first (empty when a step kept nothing)."""
        return self.steps[-1].grasps

    @property
    def reason(self) -> str:
        """The first step's reason that kept nothing; ``""`` when grasps are left."""
        return next((s.reason for s in self.steps if not s.grasps), "")

    @property
    def wall_s(self) -> float:
        return sum(s.wall_s for s in self.steps)


def approach_region_step(candidates: Iterable[Grasp], bin: BinGeometry) -> SelectionStep:
    """Step 1: the candidates inside the approach region (:func:`filter_approach_region`), order kept."""
    t0 = time.perf_counter()
    candidates = tuple(candidates)
    kept = filter_approach_region(candidates, bin)
    reason = "" if kept else OUTSIDE_REGION.format(n=len(candidates))
    return SelectionStep(kept, reason, time.perf_counter() - t0)


def ranking_step(grasps: Iterable[Grasp], keep_order: bool = False) -> SelectionStep:
    """Step 2: best first - highest first (:func:`rank_by_height`), or the order given when ``keep_order`` (a
    planner that ranks its own grasps). Never leaves fewer grasps than it got."""
    t0 = time.perf_counter()
    ranked = tuple(grasps) if keep_order else rank_by_height(grasps)
    return SelectionStep(ranked, "", time.perf_counter() - t0)


def repeats_step(ranked: Iterable[Grasp], repeats: Repeats | None) -> SelectionStep:
    """Step 3: the grasps of ``ranked`` (in order) that are not repeats of a failed grasp (:class:`Repeats`), those
    near a failed grasp after the others (:func:`defer_near`)."""
    t0 = time.perf_counter()
    ranked = tuple(ranked)
    if not repeats:
        return SelectionStep(ranked, "", time.perf_counter() - t0)
    kept = defer_near((g for g in ranked if repeats.allows(g)), repeats.failed, repeats.defer_radius)
    reason = "" if kept else REPEATS.format(n=len(ranked), radius_mm=repeats.radius * 1000, angle=repeats.angle_deg)
    return SelectionStep(kept, reason, time.perf_counter() - t0)


def clearance_step(ranked: Iterable[Grasp], scene_points: np.ndarray, bin: BinGeometry, gripper: GripperConfig,
                   keep: int, searches: tuple[str, ...] = (), room_first: bool = False) -> SelectionStep:
    """Step 4: the first ``keep`` grasps of ``ranked`` (in order) whose swept gripper is free of
    ``scene_points`` and the bin (:func:`planning.collision.first_clear`). ``searches``: step 2's searches
    (``ContactStage.steps``), named in the reason. With ``room_first`` (``gripper.room_first`` in the tree) the
    kept grasps are widened and those the sweep finds the most room beside the pads for go first, in rank order
    within each (:func:`planning.collision.room_first`)."""
    t0 = time.perf_counter()
    ranked = tuple(ranked)
    clear = first_clear(ranked, scene_points, bin, gripper, keep)
    if room_first and clear:
        clear = collision_room_first(clear, scene_points, bin, gripper)
    reason = ""
    if not clear:
        reason = BLOCKED.format(n=len(ranked))
        if searches:
            reason += f" (searched: {', '.join(searches)})"
    return SelectionStep(clear, reason, time.perf_counter() - t0)


def select(candidates: Iterable[Grasp], scene_points: np.ndarray, bin: BinGeometry, gripper: GripperConfig,
           keep: int, keep_order: bool = False, searches: tuple[str, ...] = (),
           repeats: Repeats | None = None) -> Selection:
    """The whole pipeline on step 2's candidates: :func:`approach_region_step`, :func:`ranking_step`,
    :func:`repeats_step` (when ``repeats`` is given), :func:`clearance_step`, stopping at the first step that keeps
    nothing."""
    region = approach_region_step(candidates, bin)
    if not region.grasps:
        return Selection((region,))
    steps = [region, ranking_step(region.grasps, keep_order)]
    if repeats:
        steps.append(repeats_step(steps[-1].grasps, repeats))
        if not steps[-1].grasps:
            return Selection(tuple(steps))
    steps.append(clearance_step(steps[-1].grasps, scene_points, bin, gripper, keep, searches))
    return Selection(tuple(steps))
