"""The executed-grasp data set (``python -m sim_backend.datagen outcomes``): grasps the shipped planner chooses,
executed by the sim cell's own behaviour tree, labelled by whether they held.

Per scene ``s`` of a data set with seed ``S``:

1. **The scene** is made as the benchmark makes a round's: the cell's own sim world (:class:`SimWorld` with the
   UR10, at the cell's ``[sim]`` physics_hz / solver_iterations), ``sim.seed = S * 100003 + s`` (the benchmark's
   round seed), ``sim.objects`` drawn in ``[objects_min, objects_max]`` from ``SeedSequence(S, spawn_key=(s, 0))``
   and ``sim.object_split`` the data set's split. With ``objects_min == objects_max == n`` and the same cell
   configuration, scene ``s`` is the scene of benchmark round ``s`` with ``--objects n``.
2. **One capture**: the cell runs one cycle with a planner that returns nothing (so the tree goes home, captures
   and stops at "no grasp"); the frame it captured is the frame every grasp of the scene is planned on.
3. **The candidates**: the shipped planner (``--planner``, any name of the registry or ``package.module:callable``)
   runs its two steps on that frame and the selection pipeline (:func:`planning.selection.select`: approach
   region, ranking, the first ``behaviours.tree.CLEAR_KEEP`` clear grasps), as the tree does; the first
   ``grasps_per_scene`` are kept, each with ``perturb`` perturbations: offsets along the baseline and the
   approach (uniform in +-:data:`PERTURB_POSITION_M`), a rotation about the approach (+-:data:`PERTURB_ROTATION_RAD`)
   and a width change (+-:data:`PERTURB_WIDTH_M`, clipped to [0, gripper.max_width]), drawn from
   ``SeedSequence(S, spawn_key=(s, 3))`` as one (grasps_per_scene, perturb, 4) array.
4. **Execution**: for every grasp the scene is made again from its seed (a fresh pybullet world, so every grasp
   starts from the same state; the frame the tree captures is checked to be identical to step 2's, array
   ``same_frame``), and the cell's :class:`cell.run.CellRunner` runs one cycle whose planner (a plan-only planner
   of the plugin API, :func:`next_planner`) returns that one grasp. The tree executes it unchanged: approach-region
   and clearance checks, IK, pre-grasp, approach, close, lift, the held check, transport to the place bin and
   release, with one attempt per cycle as in the benchmark.

Arrays per grasp (G rows per shard; N = ``n_points``, P = :data:`PATCH_PIXELS`): see :data:`OUTCOME_SCHEMA`.
"""

from __future__ import annotations

import time
from dataclasses import asdict

import numpy as np

from cell.config import CellConfig
from cell.errors import ConfigError
from cell.types import Grasp, OutcomeKind, PlanResult, PlanTimings, RGBDFrame

#: Half-ranges of the perturbations: position along the baseline and along the approach (m), rotation about the
#: approach (rad), width (m). (At +-10 mm along the baseline a third of the geometric planner's grasps no longer
#: pass the clearance check; at +-5 mm about one in ten.)
PERTURB_POSITION_M = 0.005
PERTURB_ROTATION_RAD = float(np.radians(15.0))
PERTURB_WIDTH_M = 0.005
#: Side (pixels) of the depth patch around the grasp centre's pixel.
PATCH_PIXELS = 32
#: The seed of a scene's world: the benchmark's round seed (``sim_backend.bench.run_round``).
SCENE_SEED_STRIDE = 100_003
#: Stream of ``scenes.drop_rng`` the perturbations are drawn from (0: the object count).
PERTURB_STREAM = 3
#: Seconds a cycle's planner may take (the one-grasp planner answers at once).
PLANNER_TIMEOUT_S = 30.0

#: Every array of a shard: name -> (shape after the grasp axis, dtype, meaning). -1 in int8 labels: not known.
OUTCOME_SCHEMA: dict[str, tuple[tuple, str, str]] = {
    # labels
    "held": ((), "bool", "the object was held after the lift and after transport (outcome picked)"),
    "held_after_lift": ((), "bool", "the gripper reported an object after the lift (the cell's held check)"),
    "executed": ((), "bool", "the tree started the attempt (reachable, inside the approach region, clear)"),
    "outcome": ((), "str", "the cycle's outcome kind (cell.types.OutcomeKind value)"),
    "reason": ((), "str", "the cycle's reason text"),
    "collision": ((), "int8", "the gripper or arm touched the bin or another object before closing (-1: not checked)"),
    "held_at_close": ((), "int8", "oracle: an object touched by both pads when the close ended (-1: not measured)"),
    "oracle_held_after_lift": ((), "int8", "oracle: an object between both pads after the lift (-1: not measured)"),
    "close_force_n": ((), "float32", "oracle: summed normal force of the pads on it when the close ended (N; NaN)"),
    "width_at_close_m": ((), "float32", "oracle: the fingers' opening when the close ended (m; NaN)"),
    "target": ((), "str", "oracle: model name of the object at the grasp's contact ('' none)"),
    "target_mass_kg": ((), "float32", "oracle: its mass (kg; NaN)"),
    "target_friction": ((), "float32", "oracle: its friction coefficient (NaN)"),
    "extent_m": ((), "float32", "oracle: its true extent along the closing line (m; NaN)"),
    "top_above_pads_m": ((), "float32", "oracle: its top above the grasp centre (m; NaN)"),
    "cycle_sim_s": ((), "float32", "simulated seconds of the cycle"),
    # the grasp, base frame
    "contact": ((3,), "float32", "first contact point p (m)"),
    "baseline": ((3,), "float32", "unit baseline b"),
    "approach": ((3,), "float32", "unit approach a"),
    "center": ((3,), "float32", "grasp centre p + w/2 b (m)"),
    "T_base_grasp": ((4, 4), "float32", "grasp frame: rotation [b, a x b, a], origin the centre"),
    "width": ((), "float32", "grasp width w (m)"),
    "score": ((), "float32", "the planner's score of the unperturbed grasp"),
    "tile_index": ((), "int16", "the PGA tile the grasp came from (-1: none)"),
    "rank": ((), "int16", "the grasp's rank after selection (0: the grasp the cell would try first)"),
    "perturb_index": ((), "int16", "0: the planner's grasp; k >= 1: its k-th perturbation"),
    "perturb_offsets": ((4,), "float32", "applied offsets: along b (m), along a (m), about a (rad), width (m)"),
    # local geometry as the planner saw it
    "local_points": (("N", 3), "float32", "bin-cloud points within local_radius of the centre, grasp frame (m)"),
    "local_mask": (("N",), "bool", "first uses of a point (fpsample when more than N, repeats when fewer)"),
    "n_local": ((), "int32", "points within local_radius before sampling"),
    "depth_patch": (("P", "P"), "float32", "the planning frame's depth around the centre's pixel (m; 0 outside)"),
    "pixel": ((2,), "int32", "(row, col) of the grasp centre in the planning frame"),
    # the scene
    "scene_id": ((), "int32", "scene index in the data set"),
    "objects_in_bin": ((), "int16", "objects in the bin when the scene was captured"),
    "same_frame": ((), "bool", "the executing cycle captured exactly the planning frame (the scene reset held)"),
}
OUTCOME_ARRAYS = tuple(OUTCOME_SCHEMA)


def _shape(tail: tuple, n_points: int) -> tuple[int, ...]:
    return tuple(n_points if d == "N" else PATCH_PIXELS if d == "P" else int(d) for d in tail)


def empty_arrays(n_points: int) -> dict[str, np.ndarray]:
    """A shard without grasps (every array with 0 rows)."""
    out = {}
    for k, (tail, dt, _) in OUTCOME_SCHEMA.items():
        out[k] = np.zeros((0, *_shape(tail, n_points)), dtype="<U1" if dt == "str" else dt)
    return out


# --------------------------------------------------------------------------------------------------------------
# The planner the executing cycles run (plugin API: a plan-only planner built from "module:callable")

#: Where the cell finds the executing planner: ``make_planner`` builds it from this callable.
EXECUTOR = "sim_backend.datagen_outcomes:next_planner"
_PENDING: list["OneGrasp"] = []


class OneGrasp:
    """A plan-only planner that returns one given grasp (or none: the capture-only cycle) for every frame, and
    keeps the frames it was given."""

    name = "one grasp"

    def __init__(self, grasp: Grasp | None):
        self.grasp = grasp
        self.frames: list[RGBDFrame] = []

    def plan(self, frame: RGBDFrame, bin) -> PlanResult:
        self.frames.append(frame)
        if self.grasp is None:
            return PlanResult((), timings=PlanTimings(), reason="capture only: no grasp to execute")
        return PlanResult((self.grasp,), candidates=(self.grasp,), timings=PlanTimings())


def next_planner(cfg: CellConfig) -> OneGrasp:
    """The planner of the next cell built with ``planner_name=EXECUTOR`` (set by :func:`run_cycle_with`)."""
    if not _PENDING:
        raise ConfigError(f"{EXECUTOR} is the outcomes data set's own planner: it has no grasp to execute outside "
                          "python -m sim_backend.datagen outcomes")
    return _PENDING.pop()


def run_cycle_with(cfg: CellConfig, grasp: Grasp | None) -> dict:
    """Build the sim cell of ``cfg`` (its seeded scene), run one cycle that executes ``grasp`` and return what
    happened: ``outcome`` (PickOutcome), ``frame`` (the captured frame), ``objects``, ``held_after_lift`` and the
    oracle's diagnostics of the attempt (``diag``: the fields of ``AttemptDiagnostics``; empty without one)."""
    from cell.run import CellRunner

    planner = OneGrasp(grasp)
    _PENDING.append(planner)
    try:
        runner = CellRunner(cfg, EXECUTOR, echo=lambda *_: None, planner_timeout_s=PLANNER_TIMEOUT_S)
    finally:
        _PENDING.clear()
    try:
        objects = runner.backend.oracle.objects_in_bin()
        o = runner.run_cycle(1)
        attempts = runner.bb.attempts or ()
        held = bool(attempts[-1].held) if attempts and attempts[-1].held is not None else False
        diag = asdict(runner.backend.oracle.diagnostics()) if o.attempts > 0 else {}
    finally:
        runner.close()
    return {"outcome": o, "frame": planner.frames[0] if planner.frames else None, "objects": objects,
            "held_after_lift": held, "diag": diag}


# --------------------------------------------------------------------------------------------------------------
# Per-process state: the shipped planner, built once


_STATE: dict = {}


def _planner(spec):
    from planning.planner import as_staged, make_planner

    key = spec.fingerprint()
    if _STATE.get("key") != key:
        _STATE.clear()
        _STATE.update(key=key, planner=as_staged(make_planner(spec.planner, spec.cell_config())))
    return _STATE["planner"]


def scene_config(spec, scene_id: int) -> CellConfig:
    """The cell configuration of scene ``scene_id``: the data set's cell, the scene's seed, object count and split,
    and one attempt per cycle (the benchmark's rule)."""
    from sim_backend.scenes import drop_rng

    rng = drop_rng(spec.seed, scene_id, 0)
    n = int(rng.integers(spec.objects_min, spec.objects_max + 1))
    return spec.cell_config().with_overrides(
        sim={"seed": spec.seed * SCENE_SEED_STRIDE + scene_id, "objects": n, "object_split": spec.split},
        cycle={"retries_per_capture": 0})


def candidates(planner, cfg: CellConfig, frame: RGBDFrame, keep: int) -> tuple[tuple[Grasp, ...], np.ndarray, str]:
    """``(ranked grasps, bin cloud, reason)``: the planner's two steps on ``frame`` and the selection pipeline as
    the tree runs them (the first ``keep`` clear grasps)."""
    from planning.selection import select

    bin_geom = cfg.bin.geometry()
    pgas = planner.find_pgas(frame, bin_geom)
    if pgas.bin_empty or not pgas.selected:
        return (), np.asarray(pgas.bin_points, dtype=float), pgas.reason or "no potential grasp area"
    cs = planner.detect_contacts(frame, bin_geom, pgas)
    if not cs.candidates:
        return (), np.asarray(pgas.bin_points, dtype=float), cs.reason or "no candidate"
    sel = select(cs.candidates, pgas.bin_points, bin_geom, cfg.gripper, keep, keep_order=cs.keep_order,
                 searches=cs.steps)
    return sel.grasps, np.asarray(pgas.bin_points, dtype=float), sel.reason


def perturbed(g: Grasp, offsets: np.ndarray, max_width: float) -> tuple[Grasp, np.ndarray]:
    """``g`` moved by ``offsets`` = (along b, along a, rotation about a, width change); returns the grasp and the
    offsets as applied (the width change after clipping to [0, max_width])."""
    db, da, rot, dw = (float(v) for v in offsets)
    a = np.asarray(g.approach, dtype=float)
    b = np.asarray(g.baseline, dtype=float)
    c = np.asarray(g.center, dtype=float) + db * b + da * a
    # Rodrigues about a (b is perpendicular to a, so b stays perpendicular and unit).
    b2 = b * np.cos(rot) + np.cross(a, b) * np.sin(rot)
    b2 = b2 - float(b2 @ a) * a
    b2 /= np.linalg.norm(b2)
    w = float(np.clip(g.width + dw, 0.0, max_width))
    out = Grasp(contact=c - 0.5 * w * b2, width=w, approach=a, baseline=b2, score=g.score, tile_index=g.tile_index)
    return out, np.array([db, da, rot, w - g.width], dtype=np.float32)


def depth_patch(frame: RGBDFrame, g: Grasp) -> tuple[np.ndarray, np.ndarray]:
    """The ``PATCH_PIXELS`` square of ``frame.depth`` centred on the grasp centre's pixel (0 outside the image)
    and that pixel (row, col)."""
    K = frame.intrinsics
    u, v, _ = K.project_base(np.asarray(g.center, dtype=float)[None], frame.T_base_camera)
    col, row = int(round(float(u[0]))), int(round(float(v[0])))
    half = PATCH_PIXELS // 2
    out = np.zeros((PATCH_PIXELS, PATCH_PIXELS), np.float32)
    r0, c0 = row - half, col - half
    rs0, rs1 = max(r0, 0), min(r0 + PATCH_PIXELS, K.height)
    cs0, cs1 = max(c0, 0), min(c0 + PATCH_PIXELS, K.width)
    if rs1 > rs0 and cs1 > cs0:
        out[rs0 - r0:rs1 - r0, cs0 - c0:cs1 - c0] = frame.depth[rs0:rs1, cs0:cs1]
    return out, np.array([row, col], dtype=np.int32)


def _tri(v) -> np.int8:
    return np.int8(-1 if v is None else int(bool(v)))


def _num(v) -> np.float32:
    return np.float32(np.nan if v is None else v)


def grasp_row(g: Grasp, rank: int, k: int, offsets: np.ndarray, ran: dict, frame: RGBDFrame,
              bin_points: np.ndarray, spec, scene_id: int, objects: int) -> dict:
    from perception.grasp_quality import local_cloud

    o = ran["outcome"]
    d = ran["diag"]
    pts, mask, n_local = local_cloud(bin_points, g, spec.local_radius, spec.n_points)
    patch, pixel = depth_patch(frame, g)
    same = ran["frame"] is not None and np.array_equal(ran["frame"].depth, frame.depth)
    return {
        "held": np.bool_(o.kind is OutcomeKind.PICKED),
        "held_after_lift": np.bool_(ran["held_after_lift"]),
        "executed": np.bool_(o.attempts > 0),
        "outcome": o.kind.value,
        "reason": o.reason,
        "collision": _tri(o.collision),
        "held_at_close": _tri(d.get("held_at_close")),
        "oracle_held_after_lift": _tri(d.get("held_after_lift")),
        "close_force_n": _num(d.get("close_force_n")),
        "width_at_close_m": _num(d.get("width_at_close_m")),
        "target": d.get("target") or "",
        "target_mass_kg": _num(d.get("target_mass_kg")),
        "target_friction": _num(d.get("target_friction")),
        "extent_m": _num(d.get("extent_m")),
        "top_above_pads_m": _num(d.get("top_above_pads_m")),
        "cycle_sim_s": np.float32(o.timings.sim_s),
        "contact": np.asarray(g.contact, np.float32),
        "baseline": np.asarray(g.baseline, np.float32),
        "approach": np.asarray(g.approach, np.float32),
        "center": np.asarray(g.center, np.float32),
        "T_base_grasp": np.asarray(g.T_base_grasp, np.float32),
        "width": np.float32(g.width),
        "score": np.float32(g.score),
        "tile_index": np.int16(g.tile_index),
        "rank": np.int16(rank),
        "perturb_index": np.int16(k),
        "perturb_offsets": np.asarray(offsets, np.float32),
        "local_points": pts,
        "local_mask": mask,
        "n_local": np.int32(n_local),
        "depth_patch": patch,
        "pixel": pixel,
        "scene_id": np.int32(scene_id),
        "objects_in_bin": np.int16(objects),
        "same_frame": np.bool_(same),
    }


def stack_rows(rows: list[dict], n_points: int) -> dict[str, np.ndarray]:
    if not rows:
        return empty_arrays(n_points)
    out = {}
    for k, (_, dt, _) in OUTCOME_SCHEMA.items():
        vals = [r[k] for r in rows]
        out[k] = np.array(vals, dtype=str) if dt == "str" else np.stack([np.asarray(v, dtype=dt) for v in vals])
    return out


def outcome_scene(spec, scene_id: int, timings: dict) -> tuple[list[dict], dict]:
    """The rows of scene ``scene_id`` and its meta entry."""
    from behaviours.tree import CLEAR_KEEP
    from sim_backend.scenes import drop_rng

    cfg = scene_config(spec, scene_id)
    planner = _planner(spec)
    t0 = time.perf_counter()
    probe = run_cycle_with(cfg, None)
    t1 = time.perf_counter()
    timings["capture_cycle_s"] = timings.get("capture_cycle_s", 0.0) + (t1 - t0)
    frame = probe["frame"]
    grasps, bin_points, reason = ((), np.zeros((0, 3)), f"no frame: {probe['outcome'].reason}") \
        if frame is None else candidates(planner, spec.cell_config(), frame, max(CLEAR_KEEP, spec.grasps_per_scene))
    t2 = time.perf_counter()
    timings["plan_s"] = timings.get("plan_s", 0.0) + (t2 - t1)
    grasps = grasps[:spec.grasps_per_scene]
    scales = np.array([PERTURB_POSITION_M, PERTURB_POSITION_M, PERTURB_ROTATION_RAD, PERTURB_WIDTH_M])
    draws = drop_rng(spec.seed, scene_id, PERTURB_STREAM).uniform(
        -1.0, 1.0, size=(spec.grasps_per_scene, spec.perturb, 4)) * scales
    rows = []
    for rank, g in enumerate(grasps):
        for k in range(spec.perturb + 1):
            if k == 0:
                gk, off = g, np.zeros(4, np.float32)
            else:
                gk, off = perturbed(g, draws[rank, k - 1], cfg.gripper.max_width)
            t3 = time.perf_counter()
            ran = run_cycle_with(cfg, gk)
            timings["execute_s"] = timings.get("execute_s", 0.0) + (time.perf_counter() - t3)
            rows.append(grasp_row(gk, rank, k, off, ran, frame, bin_points, spec, scene_id, probe["objects"]))
    meta = {"scene_id": scene_id, "drop": scene_id, "capture": 0, "samples": len(rows),
            "objects_in_bin": probe["objects"], "sim_seed": cfg.sim.seed, "objects_asked": cfg.sim.objects,
            "candidates": len(grasps), "no_candidate_reason": "" if grasps else reason,
            "held": int(sum(bool(r["held"]) for r in rows)),
            "outcomes": {kind.value: sum(r["outcome"] == kind.value for r in rows) for kind in OutcomeKind
                         if any(r["outcome"] == kind.value for r in rows)}}
    return rows, meta


def make_outcome_shard(spec, index: int) -> tuple[dict[str, np.ndarray], dict]:
    """The arrays and meta of shard ``index`` of an outcomes data set (a pure function of ``spec``, ``index``)."""
    t_start = time.perf_counter()
    a, b = spec.shard_drops(index)
    timings: dict[str, float] = {}
    rows: list[dict] = []
    scenes_meta = []
    for scene_id in range(a, b):
        got, meta = outcome_scene(spec, scene_id, timings)
        rows.extend(got)
        scenes_meta.append(meta)
    arrays = stack_rows(rows, spec.n_points)
    summary = outcome_summary(arrays)
    summary.update({"index": index, "drops": [a, b], "scenes": len(scenes_meta),
                    "seconds": round(time.perf_counter() - t_start, 3),
                    "timings": {k: round(v, 4) for k, v in sorted(timings.items())},
                    "objects_used": [],
                    "objects_per_scene": round(float(np.mean([s["objects_in_bin"] for s in scenes_meta])), 3)
                    if scenes_meta else 0.0})
    meta = {"index": index, "drops": [a, b], "fingerprint": spec.fingerprint(), "kind": spec.kind,
            "seed": spec.seed, "scenes": scenes_meta, "summary": summary}
    return arrays, meta


def outcome_summary(arrays: dict[str, np.ndarray]) -> dict:
    """Counts of a shard: grasps, held ones, executed ones, outcome kinds."""
    held = arrays["held"]
    kinds, counts = np.unique(arrays["outcome"], return_counts=True) if len(held) else ((), ())
    return {"samples": int(held.size), "positives": int(held.sum()), "executed": int(arrays["executed"].sum()),
            "outcome_counts": {str(k): int(c) for k, c in zip(kinds, counts)}}
