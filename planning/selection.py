"""Grasp selection, paper section IV-D, eqs. (6)-(8).

Two criteria, in this order: (i) the approach region - the line through the grasp centre along the approach
``a``, followed back from the centre up to the bin's top plane ``z = h``, must meet that plane inside the safe
rectangle ``|x - x_c| <= x_limit, |y - y_c| <= y_limit`` (so the gripper enters the bin through its opening,
not through a wall); (ii) of the grasps that pass, the highest grasp centre first (fewer collisions).
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from cell.errors import InputError
from cell.types import BinGeometry, Grasp

__all__ = [
    "approach_line_point", "in_approach_region", "filter_approach_region", "rank_by_height", "select_grasps"]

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


def distinct_from(grasp: Grasp, tried: Iterable[Grasp], min_distance: float = 0.015) -> bool:
    """True when ``grasp``'s centre is at least ``min_distance`` (m) from every grasp in ``tried``: a retry
    after a failed attempt should not repeat (almost) the same grasp."""
    return all(float(np.linalg.norm(grasp.center - t.center)) >= min_distance for t in tried)
