"""Perception and planning steps of the cycle: Capture → Find PGAs → Detect contacts → Filter → Select."""

from __future__ import annotations

import inspect
import time

import py_trees
from py_trees.common import Status

from behaviours.common import client, fail
from cell.config import CycleConfig, GripperConfig
from cell.errors import CellError
from cell.interfaces import Camera
from cell.types import BinGeometry, OutcomeKind
from planning import selection
from planning.stages import StagedPlanner


class Capture(py_trees.behaviour.Behaviour):
    """Grab one RGB-D frame. Camera errors and unusable frames end the cycle as a fault, never a crash."""

    def __init__(self, camera: Camera, timeout_s: float, name: str = "Capture"):
        super().__init__(name)
        self.camera, self.timeout_s = camera, timeout_s
        self.bb = client(self, reads=("timing", "failure"), writes=("frame", "failure"))

    def update(self) -> Status:
        t0 = time.perf_counter()
        try:
            frame = self.camera.capture(self.timeout_s)
        except CellError as err:
            return fail(self, self.bb, OutcomeKind.FAULT, f"camera: {err}")
        self.bb.timing.capture_s = time.perf_counter() - t0
        self.bb.frame = frame
        self.feedback_message = f"frame {frame.frame_id}, {frame.valid_fraction:.0%} valid depth"
        return Status.SUCCESS


class FindPGAs(py_trees.behaviour.Behaviour):
    """Step 1: score the bin's tiles as Potential Grasp Areas and keep the top-k."""

    def __init__(self, planner: StagedPlanner, bin: BinGeometry, name: str = "Find PGAs"):
        super().__init__(name)
        self.planner, self.bin = planner, bin
        self.bb = client(self, reads=("frame", "failure"), writes=("pgas", "failure"))

    def update(self) -> Status:
        try:
            stage = self.planner.find_pgas(self.bb.frame, self.bin)
        except CellError as err:
            return fail(self, self.bb, OutcomeKind.NO_GRASP, f"step 1 failed: {err}")
        self.bb.pgas = stage
        if stage.bin_empty:
            return fail(self, self.bb, OutcomeKind.BIN_EMPTY, stage.reason or "bin is empty")
        if not stage.selected:
            return fail(self, self.bb, OutcomeKind.NO_GRASP, stage.reason or "no potential grasp area")
        self.feedback_message = ", ".join(f"tile {t.index}: {t.score:.2f}" for t in stage.selected)
        return Status.SUCCESS


def repeats_of(bb, cycle: CycleConfig) -> selection.Repeats:
    """The failed-grasp memory (``failed_grasps``, kept across cycles) as the selection's :class:`Repeats`: what
    is not tried again, and what is tried after the rest."""
    return selection.Repeats(tuple(bb.failed_grasps or ()), cycle.failed_grasp_radius, cycle.failed_grasp_angle,
                             cycle.failed_grasp_defer)


def _takes_repeats(planner) -> bool:
    """Whether ``planner.detect_contacts`` has a ``repeats`` parameter (False for no planner: a drawn tree)."""
    try:
        return "repeats" in inspect.signature(planner.detect_contacts).parameters
    except (AttributeError, TypeError, ValueError):
        return False


class DetectContacts(py_trees.behaviour.Behaviour):
    """Step 2: contact points and widths in the selected tiles, reconstructed into grasp candidates. A planner
    whose ``detect_contacts`` takes ``repeats`` (the learned one) is given the failed-grasp memory, so that its
    search for a clear grasp goes on past the grasps that already failed."""

    def __init__(self, planner: StagedPlanner, bin: BinGeometry, cycle: CycleConfig | None = None,
                 name: str = "Detect contacts"):
        super().__init__(name)
        self.planner, self.bin, self.cycle = planner, bin, cycle if cycle is not None else CycleConfig()
        self.takes_repeats = _takes_repeats(planner)
        self.bb = client(self, reads=("frame", "pgas", "failure", "failed_grasps"), writes=("contacts", "failure"))

    def update(self) -> Status:
        try:
            extra = {"repeats": repeats_of(self.bb, self.cycle)} if self.takes_repeats else {}
            stage = self.planner.detect_contacts(self.bb.frame, self.bin, self.bb.pgas, **extra)
        except CellError as err:
            return fail(self, self.bb, OutcomeKind.NO_GRASP, f"step 2 failed: {err}")
        self.bb.contacts = stage
        if not stage.candidates:
            return fail(self, self.bb, OutcomeKind.NO_GRASP, stage.reason or "no valid contact in the PGAs")
        self.feedback_message = f"{len(stage.candidates)} candidates" + (
            f" (searched: {', '.join(stage.steps)})" if len(stage.steps) > 1 else "")
        return Status.SUCCESS


class FilterApproachRegion(py_trees.behaviour.Behaviour):
    """Eqs. (6)-(8): keep grasps whose approach line crosses the bin's top plane inside the safe rectangle
    (:func:`planning.selection.approach_region_step`)."""

    def __init__(self, bin: BinGeometry, name: str = "Filter approach region"):
        super().__init__(name)
        self.bin = bin
        self.bb = client(self, reads=("contacts", "failure", "timing"), writes=("filtered", "failure"))

    def update(self) -> Status:
        step = selection.approach_region_step(self.bb.contacts.candidates, self.bin)
        self.bb.timing.select_s += step.wall_s
        self.bb.filtered = step.grasps
        if not step.grasps:
            return fail(self, self.bb, OutcomeKind.NO_GRASP, step.reason)
        self.feedback_message = f"{len(step.grasps)} of {len(self.bb.contacts.candidates)} kept"
        return Status.SUCCESS


class SelectHighest(py_trees.behaviour.Behaviour):
    """Rank the remaining grasps highest first (the paper's selection rule), or keep the order of a planner that
    ranks its own grasps (``ContactStage.keep_order``: an external planner, see docs/planners.md;
    :func:`planning.selection.ranking_step`)."""

    def __init__(self, name: str = "Select highest"):
        super().__init__(name)
        self.bb = client(self, reads=("filtered", "contacts", "timing"), writes=("ranked", "candidate_index"))

    def update(self) -> Status:
        step = selection.ranking_step(self.bb.filtered, keep_order=self.bb.contacts.keep_order)
        self.bb.timing.select_s += step.wall_s
        self.bb.ranked = step.grasps
        self.bb.candidate_index = 0
        best = self.bb.ranked[0]
        self.feedback_message = f"best at z={best.center[2]:.3f} m, width {best.width * 1000:.0f} mm"
        return Status.SUCCESS


class CheckClearance(py_trees.behaviour.Behaviour):
    """Keep, in rank order, the grasps that are not repeats of a grasp that failed on an earlier capture
    (:func:`planning.selection.repeats_step`) and that the open gripper can reach without sweeping through
    anything (:func:`planning.selection.clearance_step`)."""

    def __init__(self, bin: BinGeometry, gripper: GripperConfig, keep: int, cycle: CycleConfig | None = None,
                 name: str = "Check clearance"):
        super().__init__(name)
        self.bin, self.gripper, self.keep = bin, gripper, keep
        self.cycle = cycle if cycle is not None else CycleConfig()
        self.bb = client(self, reads=("ranked", "pgas", "contacts", "failure", "timing", "failed_grasps"),
                         writes=("ranked", "failure"))

    def update(self) -> Status:
        searches = self.bb.contacts.steps if self.bb.contacts is not None else ()
        fresh = selection.repeats_step(self.bb.ranked, repeats_of(self.bb, self.cycle))
        self.bb.timing.select_s += fresh.wall_s
        if not fresh.grasps:
            return fail(self, self.bb, OutcomeKind.NO_GRASP, fresh.reason)
        step = selection.clearance_step(fresh.grasps, self.bb.pgas.bin_points, self.bin, self.gripper, self.keep,
                                        searches=searches, room_first=self.gripper.room_first)
        self.bb.timing.select_s += step.wall_s
        self.bb.ranked = step.grasps
        if not step.grasps:
            return fail(self, self.bb, OutcomeKind.NO_GRASP, step.reason)
        self.feedback_message = f"{len(step.grasps)} clear"
        return Status.SUCCESS
