"""Grasp planners: the geometric (rule-based) planner, plan-only planners in the staged tree, and a registry.

A planner turns one captured frame into ranked grasps::

    planner = make_planner("geometric", cfg)
    result = planner.plan(frame, cfg.bin.geometry())
    result.grasps        # best first, base frame, already inside the approach region (eqs. 6-8)

The geometric planner is the method of DESIGN.md section 2 with the networks replaced by their labelling rules
(``perception.pga_rule`` for step 1 and ``perception.contacts_rule`` for step 2). The behaviour tree runs its
two steps separately (:class:`StagedPlanner`: :meth:`find_pgas`, :meth:`detect_contacts`) so each shows as a
node, then the selection pipeline of :mod:`planning.selection` one node per step; :meth:`plan` runs both steps
and the same pipeline in one call (:func:`planning.stages.plan_in_two_steps`; post-mortem replay, latency).
The protocols and the parts the two-step planners share are in :mod:`planning.stages`; this module exports
them too.
"""

from __future__ import annotations

import importlib
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
import time
from collections.abc import Callable

from cell.config import CellConfig
from cell.errors import ConfigError, InputError
from cell.types import BinGeometry, ContactStage, Grasp, PGAStage, PGATile, PlanResult, PlanTimings, RGBDFrame
from planning.grasps import grasp_key, reconstruct
from planning.stages import (CLEAR_GRASPS, MIN_OBJECT_POINTS, MIN_VALID_FRACTION, OBJECT_HEIGHT, WALL_MARGIN,
                             Planner, StagedPlanner, bin_cloud_stage, perception_modules,
                             plan_in_two_steps)

__all__ = [
    "Planner",
    "StagedPlanner",
    "DEFAULT_PLANNER",
    "GeometricPlanner",
    "make_planner",
    "as_staged",
    "register_planner",
    "planner_names",
    "GuardedPlanner",
    "PLANNER_FAILED",
    "bin_cloud_stage",
    "plan_in_two_steps",
    "CLEAR_GRASPS",
    "MIN_VALID_FRACTION",
    "MIN_OBJECT_POINTS",
    "OBJECT_HEIGHT",
    "WALL_MARGIN",
]

#: The planner the cell's commands use unless told otherwise (``--planner``).
DEFAULT_PLANNER = "learned"


class GeometricPlanner:
    """Rule-based two-step planner: PGA tiles scored by the antipodal-couple rule, contacts by the geometric
    contact rule, grasps by eqs. (1)-(4), selection by eqs. (6)-(8) and height."""

    name = "geometric"

    def __init__(self, cfg: CellConfig):
        self.cfg = cfg

    # -- step 1 ---------------------------------------------------------------------------------------------
    def find_pgas(self, frame: RGBDFrame, bin: BinGeometry) -> PGAStage:
        """Check the frame, crop the bin's cloud, score the tiles and keep the top-k (``top_tiles``: best score
        first, only tiles with at least one couple)."""
        cloud, pga_rule, _, _ = perception_modules()
        pcfg = self.cfg.perception
        done, bin_points, cloud_s = bin_cloud_stage(frame, bin)
        if done is not None:
            return done
        t1 = time.perf_counter()
        tiles = pga_rule.make_tiles(frame.intrinsics, frame.T_base_camera, bin, pcfg)
        depth = cloud.bin_only_depth(frame.depth, frame.intrinsics, frame.T_base_camera, bin)
        scored = tuple(pga_rule.score_tiles(depth, frame.intrinsics, tiles, pcfg, self.cfg.gripper.max_width))
        selected = tuple(pga_rule.top_tiles(scored, pcfg.top_k))  # best first, tiles with couples only
        pga_s = time.perf_counter() - t1
        reason = "" if selected else f"no potential grasp area: none of {len(scored)} tiles holds an antipodal couple"
        return PGAStage(scored, selected, bin_points, cloud_s=cloud_s, pga_s=pga_s, reason=reason)

    # -- step 2 ---------------------------------------------------------------------------------------------
    def _contacts(self, frame: RGBDFrame, bin: BinGeometry, pgas: PGAStage
                  ) -> tuple[tuple[Grasp, ...], float, float, str]:
        """(candidates, contacts_s, reconstruct_s, reason) for the selected tiles."""
        cloud, _, contacts_rule, edge_contacts = perception_modules()
        pcfg, gcfg = self.cfg.perception, self.cfg.gripper
        t0 = time.perf_counter()
        found, sparse = [], []
        rim_px = edge_contacts.rim_radius_px(frame)
        for tile in pgas.selected:
            # Two rules: antipodal pairs on the cloud's own normals (sides the camera sees), and pairs on the
            # sides below object rims inferred from the 2.5D view (sides it does not see).
            found.append((tile.index, edge_contacts.find_edge_contacts(frame, tile, pgas.bin_points, bin, pcfg, gcfg,
                                                                            rim_px=rim_px)))
            try:
                tc = cloud.tile_cloud(frame, tile, bin, pcfg)
            except InputError:
                sparse.append(tile.index)  # too few points in this tile for normals/contacts
                continue
            found.append((tile.index, contacts_rule.find_contacts(tc, pgas.bin_points, bin, pcfg, gcfg)))
        contacts_s = time.perf_counter() - t0

        t1 = time.perf_counter()
        candidates: list[Grasp] = []
        seen: set[tuple[int, ...]] = set()
        n_wide = 0
        for index, cs in found:
            for g in reconstruct(cs.points, cs.baselines, cs.widths, cs.scores, tile_index=index):
                if g.width > gcfg.max_width:
                    n_wide += 1
                    continue
                # Overlapping tiles see the same contacts: keep a grasp once (from the better tile, first).
                key = grasp_key(g)
                if key not in seen:
                    seen.add(key)
                    candidates.append(g)
        recon_s = time.perf_counter() - t1

        reason = ""
        if not candidates:
            tiles = [t.index for t in pgas.selected]
            reason = f"no antipodal contact in the selected tiles {tiles}"
            if sparse:
                reason += f" (tiles {sparse} had too few points)"
            if n_wide:
                reason += f" ({n_wide} wider than the gripper's {gcfg.max_width * 1000:.0f} mm opening)"

        return tuple(candidates), contacts_s, recon_s, reason

    def detect_contacts(self, frame: RGBDFrame, bin: BinGeometry, pgas: PGAStage) -> ContactStage:
        """Contacts in ``pgas.selected`` and the grasps they make, before the approach-region filter
        (``contacts_s`` is the contact search, ``grasps_s`` the reconstruction)."""
        if not pgas.selected:
            return ContactStage((), reason=pgas.reason or "no potential grasp area selected")
        candidates, contacts_s, recon_s, reason = self._contacts(frame, bin, pgas)
        return ContactStage(candidates, contacts_s=contacts_s, reason=reason, grasps_s=recon_s)

    # -- the whole plan -------------------------------------------------------------------------------------
    def plan(self, frame: RGBDFrame, bin: BinGeometry) -> PlanResult:
        return plan_in_two_steps(self, self.cfg, frame, bin)


# ---------------------------------------------------------------------------------------------------------------
# Plan-only planners in the staged tree


class _StagedAdapter:
    """Runs a plan-only planner's :meth:`plan` once per frame and hands its result out as the two stages.

    Step 1 reports the result's tiles and selected tiles; when the planner has no tiles but found candidates,
    one whole-image tile (index -1) stands for "the whole image" so the tree goes on to step 2. Its
    ``bin_points`` is the frame's bin cloud, so the clearance check sees the objects as for every planner.
    Step 2 reports the result's ranked grasps in the planner's own order (``keep_order``); a planner with
    ``rank_by_height = True`` (or one that gave only unranked candidates) is ranked highest first instead. Its
    ``grasps_s`` is the result's ``timings.grasps_s``.
    """

    def __init__(self, planner: Planner):
        self.planner = planner
        self.name = getattr(planner, "name", type(planner).__name__)
        self.rank_by_height = bool(getattr(planner, "rank_by_height", False))
        self._frame: RGBDFrame | None = None
        self._result: PlanResult | None = None

    def plan(self, frame: RGBDFrame, bin: BinGeometry) -> PlanResult:
        result = self.planner.plan(frame, bin)
        self._frame, self._result = frame, result
        return result

    def _for(self, frame: RGBDFrame, bin: BinGeometry) -> PlanResult:
        if self._result is None or self._frame is not frame:
            self.plan(frame, bin)
        assert self._result is not None
        return self._result

    def find_pgas(self, frame: RGBDFrame, bin: BinGeometry) -> PGAStage:
        r = self._for(frame, bin)
        by_index = {t.index: t for t in r.tiles}
        selected = tuple(by_index[i] for i in r.selected_tiles if i in by_index)
        if not selected and (r.candidates or r.grasps) and not r.bin_empty:
            h, w = frame.intrinsics.height, frame.intrinsics.width
            selected = (PGATile(index=-1, row0=0, col0=0, row1=h, col1=w, score=1.0),)
        _, bin_points, cloud_s = bin_cloud_stage(frame, bin)
        return PGAStage(tuple(r.tiles), selected, bin_points, cloud_s=r.timings.cloud_s + cloud_s,
                        pga_s=r.timings.pga_s, bin_empty=r.bin_empty, reason=r.reason)

    def detect_contacts(self, frame: RGBDFrame, bin: BinGeometry, pgas: PGAStage) -> ContactStage:
        r = self._for(frame, bin)
        t = r.timings
        if r.grasps and not self.rank_by_height:
            return ContactStage(tuple(r.grasps), contacts_s=t.contacts_s, reason=r.reason, keep_order=True,
                                grasps_s=t.grasps_s)
        return ContactStage(tuple(r.candidates or r.grasps), contacts_s=t.contacts_s, reason=r.reason,
                            grasps_s=t.grasps_s)


#: How a PlanResult's reason starts when the planner itself failed (raised, timed out, returned garbage).
PLANNER_FAILED = "planner failed"


class GuardedPlanner:
    """Runs another planner's ``plan`` in a worker thread with a timeout and checks what it returns, so that a
    planner that raises, hangs or answers garbage gives an empty result whose reason starts with
    :data:`PLANNER_FAILED` instead of stopping the cell. A plain sequence of :class:`Grasp` is accepted as the
    ranked grasps. (A timed-out call cannot be killed: its thread is abandoned and a new one serves the next.)"""

    def __init__(self, planner: Planner, timeout_s: float = 30.0):
        self.planner, self.timeout_s = planner, float(timeout_s)
        self.name = getattr(planner, "name", type(planner).__name__)
        self.rank_by_height = bool(getattr(planner, "rank_by_height", False))
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner")

    def plan(self, frame: RGBDFrame, bin: BinGeometry) -> PlanResult:
        t0 = time.perf_counter()
        fut = self._pool.submit(self.planner.plan, frame, bin)
        try:
            result = fut.result(timeout=self.timeout_s)
        except FutureTimeout:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="planner")
            return self._failed(f"no answer within {self.timeout_s:g} s", t0)
        except Exception as err:  # noqa: BLE001 - any error of a foreign planner is its failure, not ours
            return self._failed(f"raised {type(err).__name__}: {err}", t0)
        if isinstance(result, (list, tuple)) and all(isinstance(g, Grasp) for g in result):
            result = PlanResult(tuple(result), candidates=tuple(result),
                                timings=PlanTimings(grasps_s=time.perf_counter() - t0))
        if not isinstance(result, PlanResult) or not all(isinstance(g, Grasp) for g in result.grasps):
            return self._failed(f"returned {type(result).__name__}, not a PlanResult of Grasps", t0)
        return result

    def _failed(self, why: str, t0: float) -> PlanResult:
        return PlanResult((), timings=PlanTimings(grasps_s=time.perf_counter() - t0),
                          reason=f"{PLANNER_FAILED}: {self.name} {why}")


def as_staged(planner: Planner) -> StagedPlanner:
    """``planner`` itself when it has ``find_pgas`` and ``detect_contacts``; otherwise an adapter that runs its
    ``plan`` once per frame and splits the result into the two stages (see :class:`_StagedAdapter`)."""
    if callable(getattr(planner, "find_pgas", None)) and callable(getattr(planner, "detect_contacts", None)):
        return planner  # type: ignore[return-value]
    return _StagedAdapter(planner)


# ---------------------------------------------------------------------------------------------------------------
# Registry

PlannerFactory = Callable[[CellConfig], Planner]

def _topdown(cfg: CellConfig) -> Planner:
    from planning.topdown import TopDownPlanner

    return TopDownPlanner(cfg)


def _learned(cfg: CellConfig) -> Planner:
    from planning.learned import LearnedPlanner

    return LearnedPlanner(cfg)


def _learned_nopga(cfg: CellConfig) -> Planner:
    from planning.learned import LearnedPlanner

    return LearnedPlanner(cfg, use_pga=False)


_REGISTRY: dict[str, PlannerFactory] = {"geometric": GeometricPlanner, "topdown": _topdown, "learned": _learned,
                                        "learned-nopga": _learned_nopga}


def register_planner(name: str, factory: PlannerFactory) -> None:
    """Add a planner under ``name`` (``factory(cfg)`` builds it). Names containing ':' are reserved."""
    if not name or ":" in name:
        raise ConfigError(f"planner name {name!r} must be non-empty and contain no ':'")
    _REGISTRY[name] = factory


def planner_names() -> tuple[str, ...]:
    return tuple(sorted(_REGISTRY))


def make_planner(name: str, cfg: CellConfig) -> Planner:
    """Build the planner registered as ``name``, or an external one given as ``"package.module:callable"``
    (``callable(cfg)`` must return an object with a ``plan(frame, bin)`` method; the callable may be a class or
    a dotted attribute path). Raises :class:`ConfigError` for unknown names or unusable external planners."""
    if ":" in name:
        return _make_external(name, cfg)
    try:
        factory = _REGISTRY[name]
    except KeyError:
        raise ConfigError(
            f"unknown planner {name!r}; choose one of {', '.join(planner_names())}, "
            "or give an external planner as 'package.module:callable'") from None
    return factory(cfg)


def _make_external(spec: str, cfg: CellConfig) -> Planner:
    mod_name, _, attr = spec.partition(":")
    if not mod_name or not attr:
        raise ConfigError(f"external planner {spec!r} must look like 'package.module:callable'")
    try:
        obj = importlib.import_module(mod_name)
    except ImportError as err:
        raise ConfigError(f"external planner {spec!r}: cannot import module {mod_name!r} ({err}); "
                          "install it or put it on PYTHONPATH") from None
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise ConfigError(f"external planner {spec!r}: {mod_name!r} has no attribute {attr!r}") from None
    if not callable(obj):
        raise ConfigError(f"external planner {spec!r}: {attr!r} is not callable; it must take the config "
                          "and return a planner")
    planner = obj(cfg)
    if not callable(getattr(planner, "plan", None)):
        raise ConfigError(f"external planner {spec!r} returned {type(planner).__name__}, which has no "
                          "plan(frame, bin) method")
    return planner
