"""Grasp planners: the interface every planner meets, the geometric (rule-based) planner and a registry.

A planner turns one captured frame into ranked grasps::

    planner = make_planner("geometric", cfg)
    result = planner.plan(frame, cfg.bin.geometry())
    result.grasps        # best first, base frame, already inside the approach region (eqs. 6-8)

The geometric planner is the method of DESIGN.md section 2 with the networks replaced by their labelling rules
(``perception.pga_rule`` for step 1 and ``perception.contacts_rule`` for step 2). The behaviour tree runs its
two steps separately (:class:`StagedPlanner`: :meth:`find_pgas`, :meth:`detect_contacts`) so each shows as a
node; :meth:`plan` runs both and the selection in one call (benchmark, post-mortem replay).
"""

from __future__ import annotations

import importlib
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
import time
from collections.abc import Callable
from typing import Protocol, runtime_checkable

import numpy as np

from cell.config import CellConfig
from cell.errors import ConfigError, InputError
from cell.types import BinGeometry, ContactStage, Grasp, PGAStage, PGATile, PlanResult, PlanTimings, RGBDFrame
from planning.collision import first_clear
from planning.grasps import grasp_key, reconstruct
from planning.selection import select_grasps

__all__ = [
    "Planner",
    "StagedPlanner",
    "DEFAULT_PLANNER",
    "GeometricPlanner",
    "make_planner",
    "as_staged",
    "register_planner",
    "planner_names",
    "MIN_VALID_FRACTION",
    "MIN_OBJECT_POINTS",
    "OBJECT_HEIGHT",
]

#: The planner the cell's commands use unless told otherwise (``--planner``).
DEFAULT_PLANNER = "learned"
#: Grasps that ``plan`` returns (clear of collisions, best first); the tree takes as many as it may try.
CLEAR_GRASPS = 3
#: A frame with a smaller fraction of valid depth pixels is not planned on.
MIN_VALID_FRACTION = 0.05
#: The bin counts as empty when fewer bin-cloud points than this stand more than OBJECT_HEIGHT above its floor.
MIN_OBJECT_POINTS = 50
OBJECT_HEIGHT = 0.01
#: Points this close to a wall (m) do not count for "the bin is not empty".
WALL_MARGIN = 0.01


@runtime_checkable
class Planner(Protocol):
    """What every planner provides.

    ``plan(frame, bin)`` takes one captured :class:`RGBDFrame` (metric depth, its intrinsics and
    ``T_base_camera``) and the bin's geometry, and returns a :class:`PlanResult`: grasps in the base frame,
    ranked best first and already filtered by the approach region (eqs. 6-8); every candidate before that
    filter in ``candidates``; the tiles it scored; per-stage timings. It never raises because there is nothing
    to grasp: it returns an empty result whose ``reason`` says why, with ``bin_empty=True`` when no points
    stand above the bin floor. Errors it does raise are :class:`cell.errors.CellError` subclasses.
    """

    name: str

    def plan(self, frame: RGBDFrame, bin: BinGeometry) -> PlanResult: ...


@runtime_checkable
class StagedPlanner(Planner, Protocol):
    """A planner whose two steps can be run (and shown, timed, logged) one at a time by the behaviour tree.

    ``find_pgas`` is step 1 (frame checks, bin cloud, tiles, top-k PGAs; ``bin_empty``/``reason`` as in
    :meth:`Planner.plan`); ``detect_contacts`` is step 2 on the PGAs it returned (grasp candidates before the
    approach-region filter). Neither raises for "nothing found".
    """

    def find_pgas(self, frame: RGBDFrame, bin: BinGeometry) -> PGAStage: ...

    def detect_contacts(self, frame: RGBDFrame, bin: BinGeometry, pgas: PGAStage) -> ContactStage: ...


def _perception():
    # Imported when used, so that planning/ imports (and its tests run) without perception's heavy deps.
    from perception import cloud, contacts_rule, edge_contacts, pga_rule

    return cloud, pga_rule, contacts_rule, edge_contacts


def bin_cloud_stage(frame: RGBDFrame, bin: BinGeometry) -> tuple[PGAStage | None, np.ndarray, float]:
    """Step 1's common start, for every two-step planner: check the frame and crop the bin's cloud. Returns
    ``(stage, bin_points, cloud_s)``; ``stage`` is a finished, empty :class:`PGAStage` (unusable frame, bin out
    of view, bin empty) or None when planning can go on."""
    cloud = _perception()[0]
    empty = np.zeros((0, 3), dtype=np.float32)
    t0 = time.perf_counter()

    def stop(reason: str) -> tuple[PGAStage, np.ndarray, float]:
        dt = time.perf_counter() - t0
        return PGAStage((), (), empty, cloud_s=dt, reason=reason), empty, dt

    vf = frame.valid_fraction
    if vf < MIN_VALID_FRACTION:
        return stop(f"depth image has only {vf:.1%} valid pixels (need {MIN_VALID_FRACTION:.0%}): check the camera "
                    "(cover, exposure, range) before planning")
    try:
        r0, r1, c0, c1 = cloud.bin_pixel_box(frame.intrinsics, frame.T_base_camera, bin)
    except InputError as err:  # part of the bin behind the camera
        return stop(f"bin not in view: {err}")
    if r1 <= r0 or c1 <= c0:
        return stop("the bin is outside the camera's image: check camera.T_base_camera and bin.center")
    sub = frame.depth[r0:r1, c0:c1]
    if not np.any(np.isfinite(sub) & (sub > 0)):
        return stop(f"no valid depth in the bin's image region (rows {r0}-{r1}, cols {c0}-{c1}): check the "
                    "camera's view of the bin and its depth range")
    # Only pixels that can see the crop's prism (floor to top + ABOVE_TOP_LIMIT) are back-projected: the same
    # points in the same order as from the whole image, for a fraction of the work.
    try:
        b0, b1, b2, b3 = cloud.bin_pixel_box(frame.intrinsics, frame.T_base_camera, bin,
                                             above_top=cloud.ABOVE_TOP_LIMIT)
        mask = cloud.box_mask(frame.intrinsics, (b0 - 1, b1 + 1, b2 - 1, b3 + 1))
    except InputError:   # the prism's top reaches behind the camera: the whole image
        mask = None
    points, _ = cloud.depth_to_points(frame.depth, frame.intrinsics, frame.T_base_camera, mask=mask)
    bin_points = np.asarray(points)[np.asarray(cloud.crop_to_bin(points, bin), dtype=bool)]
    bin_points.setflags(write=False)   # shared by the stages (the clearance checks keep answers per cloud)
    # Away from the walls: their inner faces, seen obliquely, stand above the floor too.
    n_obj = int(np.count_nonzero((bin_points[:, 2] > bin.floor_z + OBJECT_HEIGHT)
                                 & bin.contains_xy(bin_points[:, :2], WALL_MARGIN)))
    cloud_s = time.perf_counter() - t0
    if n_obj < MIN_OBJECT_POINTS:
        return PGAStage((), (), bin_points, cloud_s=cloud_s, bin_empty=True, reason=(
            f"bin empty: {n_obj} points stand more than {OBJECT_HEIGHT * 100:.0f} cm above its floor "
            f"(< {MIN_OBJECT_POINTS})")), bin_points, cloud_s
    return None, bin_points, cloud_s


class GeometricPlanner:
    """Rule-based two-step planner: PGA tiles scored by the antipodal-couple rule, contacts by the geometric
    contact rule, grasps by eqs. (1)-(4), selection by eqs. (6)-(8) and height."""

    name = "geometric"

    def __init__(self, cfg: CellConfig):
        self.cfg = cfg
        #: Wall time of the last grasp stage, s: reconstruction in :meth:`detect_contacts`, reconstruction and
        #: selection in :meth:`plan` (``PlanTimings.grasps_s``; the tree does its own selection).
        self.last_select_s = 0.0

    # -- step 1 ---------------------------------------------------------------------------------------------
    def find_pgas(self, frame: RGBDFrame, bin: BinGeometry) -> PGAStage:
        """Check the frame, crop the bin's cloud, score the tiles and keep the top-k (``top_tiles``: best score
        first, only tiles with at least one couple)."""
        cloud, pga_rule, _, _ = _perception()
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
        cloud, _, contacts_rule, edge_contacts = _perception()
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
        (``contacts_s`` is the contact search; reconstruction time goes to :attr:`last_select_s`)."""
        if not pgas.selected:
            return ContactStage((), reason=pgas.reason or "no potential grasp area selected")
        candidates, contacts_s, recon_s, reason = self._contacts(frame, bin, pgas)
        self.last_select_s = recon_s
        return ContactStage(candidates, contacts_s=contacts_s, reason=reason)

    # -- the whole plan -------------------------------------------------------------------------------------
    def plan(self, frame: RGBDFrame, bin: BinGeometry) -> PlanResult:
        return plan_in_two_steps(self, self.cfg, frame, bin)


def plan_in_two_steps(planner: StagedPlanner, cfg: CellConfig, frame: RGBDFrame, bin: BinGeometry) -> PlanResult:
    """A staged planner's whole :meth:`Planner.plan`: step 1, step 2, the approach-region filter and ranking
    (:func:`select_grasps`), then the first :data:`CLEAR_GRASPS` grasps whose swept gripper is free. The
    planner's ``last_select_s`` (its reconstruction time in step 2) counts toward the grasps stage."""
    pgas = planner.find_pgas(frame, bin)
    selected_idx = tuple(t.index for t in pgas.selected)
    if pgas.bin_empty or not pgas.selected:
        return PlanResult((), tiles=pgas.tiles, selected_tiles=selected_idx,
                          timings=PlanTimings(cloud_s=pgas.cloud_s, pga_s=pgas.pga_s),
                          reason=pgas.reason or "no potential grasp area", bin_empty=pgas.bin_empty)
    cs = planner.detect_contacts(frame, bin, pgas)
    candidates, reason = cs.candidates, cs.reason
    t0 = time.perf_counter()
    ranked = select_grasps(candidates, bin)
    grasps = first_clear(ranked, pgas.bin_points, bin, cfg.gripper, CLEAR_GRASPS)
    grasps_s = getattr(planner, "last_select_s", 0.0) + time.perf_counter() - t0
    planner.last_select_s = grasps_s
    if candidates and not ranked:
        reason = f"all {len(candidates)} candidates approach from outside the bin's safe region (eqs. 6-8)"
    elif ranked and not grasps:
        reason = f"all {len(ranked)} candidates are blocked for the gripper's approach"
    return PlanResult(grasps, tiles=pgas.tiles, selected_tiles=selected_idx, candidates=candidates,
                      timings=PlanTimings(pgas.cloud_s, pgas.pga_s, cs.contacts_s, grasps_s), reason=reason)


# ---------------------------------------------------------------------------------------------------------------
# Plan-only planners in the staged tree


class _StagedAdapter:
    """Runs a plan-only planner's :meth:`plan` once per frame and hands its result out as the two stages.

    Step 1 reports the result's tiles and selected tiles; when the planner has no tiles but found candidates,
    one whole-image tile (index -1) stands for "the whole image" so the tree goes on to step 2. Its
    ``bin_points`` is the frame's bin cloud, so the clearance check sees the objects as for every planner.
    Step 2 reports the result's ranked grasps in the planner's own order (``keep_order``); a planner with
    ``rank_by_height = True`` (or one that gave only unranked candidates) is ranked highest first instead.
    """

    def __init__(self, planner: Planner):
        self.planner = planner
        self.name = getattr(planner, "name", type(planner).__name__)
        self.rank_by_height = bool(getattr(planner, "rank_by_height", False))
        self.last_select_s = 0.0
        self._frame: RGBDFrame | None = None
        self._result: PlanResult | None = None

    def plan(self, frame: RGBDFrame, bin: BinGeometry) -> PlanResult:
        result = self.planner.plan(frame, bin)
        self._frame, self._result = frame, result
        self.last_select_s = result.timings.grasps_s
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
        if r.grasps and not self.rank_by_height:
            return ContactStage(tuple(r.grasps), contacts_s=r.timings.contacts_s, reason=r.reason, keep_order=True)
        return ContactStage(tuple(r.candidates or r.grasps), contacts_s=r.timings.contacts_s, reason=r.reason)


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
