"""What every planner is, and the parts the two-step planners share.

:class:`Planner` (``plan(frame, bin)``) and :class:`StagedPlanner` (its two steps, run one at a time by the
behaviour tree), the start of step 1 that every two-step planner shares (:func:`bin_cloud_stage`: frame checks
and the bin's cloud), and a staged planner's whole :meth:`Planner.plan` (:func:`plan_in_two_steps`: step 1,
step 2, then the selection pipeline of :mod:`planning.selection`). The planners themselves and their registry
are in :mod:`planning.planner` (which also exports these names), :mod:`planning.learned` and
:mod:`planning.topdown`.
"""

from __future__ import annotations

import time
from typing import Protocol, runtime_checkable

import numpy as np

from cell.config import CellConfig
from cell.errors import InputError
from cell.types import BinGeometry, ContactStage, PGAStage, PlanResult, PlanTimings, RGBDFrame
from planning.selection import select

__all__ = [
    "Planner",
    "StagedPlanner",
    "bin_cloud_stage",
    "plan_in_two_steps",
    "CLEAR_GRASPS",
    "MIN_VALID_FRACTION",
    "MIN_OBJECT_POINTS",
    "OBJECT_HEIGHT",
    "WALL_MARGIN",
]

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


def perception_modules():
    """``(cloud, pga_rule, contacts_rule, edge_contacts)`` of :mod:`perception`, imported when first used so that
    ``planning`` imports (and its tests run) without perception's heavy dependencies."""
    from perception import cloud, contacts_rule, edge_contacts, pga_rule

    return cloud, pga_rule, contacts_rule, edge_contacts


def bin_cloud_stage(frame: RGBDFrame, bin: BinGeometry) -> tuple[PGAStage | None, np.ndarray, float]:
    """Step 1's common start, for every two-step planner: check the frame and crop the bin's cloud. Returns
    ``(stage, bin_points, cloud_s)``; ``stage`` is a finished, empty :class:`PGAStage` (unusable frame, bin out
    of view, bin empty) or None when planning can go on."""
    cloud = perception_modules()[0]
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


def plan_in_two_steps(planner: StagedPlanner, cfg: CellConfig, frame: RGBDFrame, bin: BinGeometry) -> PlanResult:
    """A staged planner's whole :meth:`Planner.plan`: step 1, step 2, then the selection pipeline
    (:func:`planning.selection.select`: approach region, ranking, the first :data:`CLEAR_GRASPS` grasps whose
    swept gripper is free). ``grasps_s`` is step 2's own share (``ContactStage.grasps_s``) plus the pipeline's
    wall time."""
    pgas = planner.find_pgas(frame, bin)
    selected_idx = tuple(t.index for t in pgas.selected)
    if pgas.bin_empty or not pgas.selected:
        return PlanResult((), tiles=pgas.tiles, selected_tiles=selected_idx,
                          timings=PlanTimings(cloud_s=pgas.cloud_s, pga_s=pgas.pga_s),
                          reason=pgas.reason or "no potential grasp area", bin_empty=pgas.bin_empty)
    cs = planner.detect_contacts(frame, bin, pgas)
    sel = select(cs.candidates, pgas.bin_points, bin, cfg.gripper, CLEAR_GRASPS, keep_order=cs.keep_order,
                 searches=cs.steps)
    reason = cs.reason
    if cs.candidates and sel.reason:
        reason = sel.reason
    return PlanResult(sel.grasps, tiles=pgas.tiles, selected_tiles=selected_idx, candidates=cs.candidates,
                      timings=PlanTimings(pgas.cloud_s, pgas.pga_s, cs.contacts_s, cs.grasps_s + sel.wall_s),
                      reason=reason)
