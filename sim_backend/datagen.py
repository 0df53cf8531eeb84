"""Make the synthetic training data of both networks (paper IV-B and IV-C), and executed-grasp outcomes, from the
cell's sim world.

    python -m sim_backend.datagen pga      --out data/pga      --scenes 5000  --seed 0
    python -m sim_backend.datagen contacts --out data/contacts --scenes 15000 --seed 0 [--workers W] [--ray ADDR]
    python -m sim_backend.datagen outcomes --out data/outcomes --scenes 100   --seed 0 [--planner learned]

pga and contacts start from the same seeded scenes (:mod:`sim_backend.scenes`: 1-30 objects of the chosen object
split dropped into the bin and settled) and the same depth noise (:mod:`sim_backend.noise`, on by default).

**pga** (PGAs-Net, step 1). Per scene, every tile of ``perception.pga_rule.make_tiles`` (10 x 6 = 60),
labelled by the paper's rule ``perception.pga_rule.score_tiles`` (label = ``n_couples >= min_couples``).
As at run time, step 1 sees ``perception.cloud.bin_only_depth`` of the depth (outside the bin replaced by the
floor plane, so wall rims make no couples). The rule runs on the *clean* depth (``--labels-from noisy`` to
change it): the label says what the scene holds, the network sees the noisy input. Arrays per tile: ``tiles``
(T,32,32) float32 = ``tile_input`` of the noisy bin-only depth (the exact run-time input), ``label`` uint8, ``n_couples`` int32, ``tile_index`` int16,
``tile_box`` (T,4) int16 (row0, row1, col0, col1), ``scene_id`` int32.

**contacts** (O-PointNet, step 2). Per scene the top-k tiles (``cfg.perception.top_k`` = 2) by the rule
(``pga_rule.top_tiles``; ``--pga-model`` would use the trained net and is not implemented yet). For each, the
single-view cloud exactly as the planner makes it (``perception.cloud.tile_cloud`` on the noisy frame: crop,
outlier filter, 3 mm voxels, normals), labelled point by point by eq. (5) (``contact_labels.label_single_view``,
r = 5 mm) against the valid contacts of the full clouds (``sample_full_cloud``, 3 mm spacing;
``label_full_cloud``, collision checks on unless ``--no-collision-checks``) of the objects the tile sees plus
every object within ``free_radius`` + 1 cm of them (the obstacles the free-space test needs). Fixed N = 2048
points: farthest-point sampling (fpsample) when the cloud has more, repeats (index ``i % n``) when fewer;
``mask`` marks the first n. Arrays per cloud: ``points`` (C,N,3) float32 base frame, ``points_local``
= (points - centroid) / 0.07 m (``dataset.normalise_points``), ``centroid`` (C,3), ``normals`` (C,N,3) (toward
the camera), ``labels`` (C,N) uint8, ``widths`` (C,N) float32 (m, 0 where negative), ``width_class`` (C,N) int8
(``width_bins`` over [0, gripper.max_width], -1 where negative), ``mask`` (C,N) bool, ``n_real`` (C,) int32,
``n_view`` (C,) int32 (points before sampling), ``point_object`` (C,N) int32 (body id seen at the pixel, -1 none),
``pixel`` (C,N) int32 (flat pixel index), ``scene_id``, ``tile_index``, ``tile_box``, ``tile_score``,
``n_couples``.

**outcomes** (executed grasps, :mod:`sim_backend.datagen_outcomes`): per scene made as the benchmark makes a
round's (the cell's physics), the ``--planner``'s first ``--grasps-per-scene`` ranked grasps and ``--perturb``
seeded perturbations of each, executed by the sim cell's own tree and labelled ``held``.

**Shards, resume, extend.** Scenes are grouped in drops (``--captures-per-drop`` scenes from one settled
drop, 1 by default) and drops in shards (``--scenes-per-shard``). Drop ``d`` is seeded by ``(seed, d)`` only,
so a shard's arrays do not depend on workers, order, Ray or not. Rerunning on the same ``--out`` makes only
what is missing: finished shards (in the manifest, checksum matching) are never redone; corrupted,
half-written or missing ones are; a larger ``--scenes`` extends the data set. A different configuration in an
existing directory is refused. ``--max-shards K`` stops after K new shards (a data set made in chunks).

**Parallelism.** Shards are the tasks. By default they run in local worker processes (one per core, each with
its own pybullet DIRECT client, started by forkserver/spawn); ``--workers 1`` runs in this process. With
``--ray ADDRESS`` the same tasks run on a Ray cluster (``ray.init(address=ADDRESS)``; ``local`` starts a local
instance): every node needs this package installed (same version, e.g. ``pip install 'binpick[ray]'``); the
arrays come back to the driver, which writes the shards into ``--out``, so ``--out`` need not be shared.
A progress bar (tqdm) shows scenes done, rate and ETA.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from cell.config import (CellConfig, ConfigFlag, apply_overrides, flags_from_overrides, load_config,
                         parse_overrides, refuse_overrides)
from cell.errors import CellError, ConfigError, InputError
from cell.types import RGBDFrame
from perception import dataset as ds
from perception.dataset import fixed_count
from sim_backend import datagen_outcomes as outcomes
from sim_backend.noise import DepthNoise
from sim_backend.splits import SPLITS, object_split

KINDS = ("pga", "contacts", "outcomes")
#: The paper's data-set sizes: 5000 depth images for PGAs-Net, ~30 000 PGA clouds (2 per scene) for O-PointNet;
#: the executed-grasp data set (no paper size) defaults to 100 scenes.
PAPER_SCENES = {"pga": 5000, "contacts": 15000, "outcomes": 100}
#: The object splits an outcomes data set may draw from (``all``: every random_urdfs object, as the benchmark).
OUTCOME_SPLITS = (*SPLITS, "all")
#: Fields of :class:`DatagenSpec` that only the outcomes kind has (left out of the other kinds' identity).
OUTCOME_FIELDS = ("planner", "grasps_per_scene", "perturb", "local_radius")
#: Extra reach (m) beyond ``free_radius`` within which other objects are added to the full cloud as obstacles.
OBSTACLE_MARGIN = 0.01


#: Physics of the label data sets' drops (see ``--physics-hz``): the rate the shipped networks' data was made
#: at, so the model cards' commands make the same data; grasps are simulated at the cell's rate, not here.
DROP_PHYSICS_HZ = 240
DROP_SOLVER_ITERATIONS = 20


def label_cell_config(base: CellConfig | None = None, physics_hz: int | None = None) -> CellConfig:
    """``base`` (default: the default cell) with the label data sets' drop physics."""
    return (base or CellConfig()).with_overrides(sim={
        "physics_hz": physics_hz if physics_hz is not None else DROP_PHYSICS_HZ,
        "solver_iterations": DROP_SOLVER_ITERATIONS})


@dataclass(frozen=True)
class DatagenSpec:
    """Everything that decides a data set's contents (its fingerprint leaves out ``scenes``, so a data set can
    be extended). ``cell`` is the cell configuration as a dict (``CellConfig.model_dump()``)."""

    kind: str
    seed: int = 0
    scenes: int = 100
    split: str = "train"
    scenes_per_shard: int = 20
    captures_per_drop: int = 1
    objects_min: int = 1
    objects_max: int = 30
    collision_checks: bool = True
    free_radius_floor: float | None = None
    noise: DepthNoise = field(default_factory=DepthNoise)
    labels_from: str = "clean"
    n_points: int = 2048
    full_spacing: float = 0.003
    label_radius: float = 0.005
    width_classes: int = 10
    #: The cell configuration; None: the label drops' physics (pga, contacts) or the default cell (outcomes).
    cell: dict | None = None
    #: outcomes: the planner that chooses the grasps, the grasps kept per scene, perturbations per grasp and the
    #: radius (m) of the local cloud around the grasp centre.
    planner: str = "learned"
    grasps_per_scene: int = 3
    perturb: int = 1
    local_radius: float = 0.05

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"data set kind must be one of {KINDS}, got {self.kind!r}")
        if self.cell is None:
            cfg = CellConfig() if self.kind == "outcomes" else label_cell_config()
            object.__setattr__(self, "cell", cfg.model_dump(mode="json"))
        splits = OUTCOME_SPLITS if self.kind == "outcomes" else SPLITS
        if self.split not in splits:
            raise ConfigError(f"--split must be one of {splits}, got {self.split!r}")
        if self.kind == "outcomes":
            if self.captures_per_drop != 1:
                raise ConfigError("outcomes: --captures-per-drop must be 1 (every grasp starts from its scene as "
                                  "made from its seed)")
            if self.grasps_per_scene < 1:
                raise ConfigError(f"--grasps-per-scene must be >= 1, got {self.grasps_per_scene}")
            if self.perturb < 0:
                raise ConfigError(f"--perturb must be >= 0, got {self.perturb}")
            if not self.local_radius > 0:
                raise ConfigError(f"--local-radius must be above 0 m, got {self.local_radius}")
        if self.scenes < 1:
            raise ConfigError(f"--scenes must be >= 1, got {self.scenes}")
        if self.captures_per_drop < 1 or self.scenes_per_shard < self.captures_per_drop \
                or self.scenes_per_shard % self.captures_per_drop:
            raise ConfigError("--scenes-per-shard must be a positive multiple of --captures-per-drop")
        if not 1 <= self.objects_min <= self.objects_max <= 60:
            raise ConfigError("--objects-min/--objects-max must satisfy 1 <= min <= max <= 60")
        if self.labels_from not in ("clean", "noisy"):
            raise ConfigError("--labels-from must be 'clean' or 'noisy'")
        if self.n_points < 16:
            raise ConfigError("--points must be >= 16")

    # -- layout ---------------------------------------------------------------------------------------------
    @property
    def drops(self) -> int:
        return math.ceil(self.scenes / self.captures_per_drop)

    @property
    def drops_per_shard(self) -> int:
        return self.scenes_per_shard // self.captures_per_drop

    @property
    def n_shards(self) -> int:
        return math.ceil(self.drops / self.drops_per_shard)

    def shard_drops(self, index: int) -> tuple[int, int]:
        a = index * self.drops_per_shard
        return a, min(a + self.drops_per_shard, self.drops)

    # -- identity -------------------------------------------------------------------------------------------
    def to_dict(self) -> dict:
        d = asdict(self)
        d["noise"] = self.noise.to_dict()
        if self.kind != "outcomes":
            for k in OUTCOME_FIELDS:
                d.pop(k)
        return d

    def content_dict(self) -> dict:
        d = self.to_dict()
        d.pop("scenes")
        return d

    def fingerprint(self) -> str:
        return hashlib.sha256(json.dumps(self.content_dict(), sort_keys=True).encode()).hexdigest()[:16]

    @staticmethod
    def from_dict(d: dict) -> "DatagenSpec":
        d = dict(d)
        d["noise"] = DepthNoise(**d["noise"])
        return DatagenSpec(**d)

    def cell_config(self) -> CellConfig:
        return CellConfig.model_validate(self.cell)


# --------------------------------------------------------------------------------------------------------------
# Per-process state (one pybullet client per worker process)

_STATE: dict = {}


def _state(spec: DatagenSpec):
    from sim_backend.scenes import SceneConfig, SceneGenerator

    key = spec.fingerprint()
    if _STATE.get("key") != key:
        if "gen" in _STATE:
            _STATE["gen"].close()
        cfg = spec.cell_config()
        scfg = SceneConfig.from_cell(cfg, objects_min=spec.objects_min, objects_max=spec.objects_max,
                                     captures_per_drop=spec.captures_per_drop)
        split = object_split(scale_range=cfg.sim.object_scale)
        _STATE.clear()
        _STATE.update(key=key, cfg=cfg, gen=SceneGenerator(cfg, scfg), pool=split.objects(spec.split))
    return _STATE["cfg"], _STATE["gen"], _STATE["pool"]


def _tick(timings: dict, name: str, t0: float) -> float:
    t = time.perf_counter()
    timings[name] = timings.get(name, 0.0) + (t - t0)
    return t


# --------------------------------------------------------------------------------------------------------------
# Labelling of one scene


def pga_scene(cap, noisy: np.ndarray, cfg: CellConfig, spec: DatagenSpec, timings: dict) -> dict[str, np.ndarray]:
    from perception.cloud import bin_only_depth
    from perception.pga_rule import make_tiles, score_tiles, tile_input

    pcfg = cfg.perception
    t0 = time.perf_counter()
    tiles = make_tiles(cap.intrinsics, cap.T_base_camera, cfg.bin.geometry(), pcfg)
    label_depth = cap.depth if spec.labels_from == "clean" else noisy
    # As at run time (planning/planner.py): step 1 sees only the inside of the bin, not its walls' rims.
    label_depth = bin_only_depth(label_depth, cap.intrinsics, cap.T_base_camera, cfg.bin.geometry())
    scored = score_tiles(label_depth, cap.intrinsics, tiles, pcfg, cfg.gripper.max_width)
    t0 = _tick(timings, "step1_label_s", t0)
    net_depth = bin_only_depth(noisy, cap.intrinsics, cap.T_base_camera, cfg.bin.geometry())
    inputs = np.stack([tile_input(net_depth, t, pcfg.tile_pixels) for t in scored]).astype(np.float32)
    _tick(timings, "tile_input_s", t0)
    n = np.array([t.n_couples for t in scored], dtype=np.int32)
    return {
        "tiles": inputs,
        "label": (n >= pcfg.min_couples).astype(np.uint8),
        "n_couples": n,
        "tile_index": np.array([t.index for t in scored], dtype=np.int16),
        "tile_box": np.array([(t.row0, t.row1, t.col0, t.col1) for t in scored], dtype=np.int16),
        "scene_id": np.full(len(scored), cap.scene_id, dtype=np.int32),
    }


def _aabbs(cap) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    return {b: (V.min(axis=0), V.max(axis=0)) for b, (V, _) in cap.meshes.items() if len(V)}


def contact_scene(cap, noisy: np.ndarray, cfg: CellConfig, spec: DatagenSpec, rng: np.random.Generator,
                  timings: dict) -> list[dict[str, np.ndarray]]:
    """The labelled clouds of one scene's top-k PGAs (a list of per-cloud arrays; empty when none)."""
    from perception import contact_labels as cl
    from perception.cloud import bin_only_depth, tile_cloud
    from perception.pga_rule import make_tiles, score_tiles, top_tiles

    pcfg, gcfg = cfg.perception, cfg.gripper
    bin_geom = cfg.bin.geometry()
    t0 = time.perf_counter()
    tiles = make_tiles(cap.intrinsics, cap.T_base_camera, bin_geom, pcfg)
    label_depth = cap.depth if spec.labels_from == "clean" else noisy
    # As at run time (planning/planner.py): step 1 sees only the inside of the bin, not its walls' rims.
    label_depth = bin_only_depth(label_depth, cap.intrinsics, cap.T_base_camera, cfg.bin.geometry())
    scored = score_tiles(label_depth, cap.intrinsics, tiles, pcfg, gcfg.max_width)
    selected = top_tiles(scored, pcfg.top_k)
    t0 = _tick(timings, "step1_label_s", t0)
    frame = RGBDFrame(color=cap.color, depth=noisy, intrinsics=cap.intrinsics, T_base_camera=cap.T_base_camera,
                      stamp_s=0.0, frame_id=cap.scene_id)
    seg = cap.segmentation.reshape(-1)
    clouds = []
    for tile in selected:
        try:
            tc = tile_cloud(frame, tile, bin_geom, pcfg)
        except InputError:
            continue
        seen = np.unique(seg[tc.pixel])
        clouds.append((tile, tc, {int(b) for b in seen if int(b) in cap.meshes}))
    t0 = _tick(timings, "view_cloud_s", t0)
    if not clouds:
        return []
    targets = set().union(*(c[2] for c in clouds))
    boxes = _aabbs(cap)
    reach = pcfg.free_radius + OBSTACLE_MARGIN
    near = set(targets)
    for b, (lo, hi) in boxes.items():
        if b in near:
            continue
        for t in targets:
            tlo, thi = boxes[t]
            if np.all(lo <= thi + reach) and np.all(hi >= tlo - reach):
                near.add(b)
                break
    full = cl.sample_full_cloud(cap.geometries(sorted(near)), spec.full_spacing, rng)
    t0 = _tick(timings, "full_cloud_s", t0)
    contacts = cl.label_full_cloud(full, bin_geom, pcfg, gcfg, spec.collision_checks,
                                   free_radius_floor=spec.free_radius_floor, only_objects=sorted(targets))
    t0 = _tick(timings, "step2_label_s", t0)
    out = []
    for tile, tc, _ in clouds:
        labels, widths = cl.label_single_view(tc.points, contacts, spec.label_radius)
        t0 = _tick(timings, "step2_label_s", t0)
        idx, mask = fixed_count(tc.points, spec.n_points)
        pts = np.asarray(tc.points, dtype=np.float32)[idx]
        local, centroid = ds.normalise_points(pts, mask)
        w = widths[idx].astype(np.float32)
        out.append({
            "points": pts,
            "points_local": local,
            "centroid": centroid,
            "normals": np.asarray(tc.normals, dtype=np.float32)[idx],
            "labels": labels[idx].astype(np.uint8),
            "widths": w,
            "width_class": cl.width_bins(w, gcfg.max_width, spec.width_classes).astype(np.int8),
            "mask": mask,
            "n_real": np.int32(min(len(tc), spec.n_points)),
            "n_view": np.int32(len(tc)),
            "point_object": seg[tc.pixel[idx]].astype(np.int32),
            "pixel": tc.pixel[idx].astype(np.int32),
            "scene_id": np.int32(cap.scene_id),
            "tile_index": np.int16(tile.index),
            "tile_box": np.array([tile.row0, tile.row1, tile.col0, tile.col1], dtype=np.int16),
            "tile_score": np.float32(tile.score),
            "n_couples": np.int32(tile.n_couples),
        })
        t0 = _tick(timings, "view_cloud_s", t0)
    return out


# --------------------------------------------------------------------------------------------------------------
# One shard


def _empty_arrays(spec: DatagenSpec, cfg: CellConfig) -> dict[str, np.ndarray]:
    if spec.kind == "outcomes":
        return outcomes.empty_arrays(spec.n_points)
    if spec.kind == "pga":
        p = cfg.perception.tile_pixels
        return {"tiles": np.zeros((0, p, p), np.float32), "label": np.zeros(0, np.uint8),
                "n_couples": np.zeros(0, np.int32), "tile_index": np.zeros(0, np.int16),
                "tile_box": np.zeros((0, 4), np.int16), "scene_id": np.zeros(0, np.int32)}
    n = spec.n_points
    shapes = {"points": ((n, 3), np.float32), "points_local": ((n, 3), np.float32), "centroid": ((3,), np.float32),
              "normals": ((n, 3), np.float32), "labels": ((n,), np.uint8), "widths": ((n,), np.float32),
              "width_class": ((n,), np.int8), "mask": ((n,), bool), "n_real": ((), np.int32),
              "n_view": ((), np.int32), "point_object": ((n,), np.int32), "pixel": ((n,), np.int32),
              "scene_id": ((), np.int32), "tile_index": ((), np.int16), "tile_box": ((4,), np.int16),
              "tile_score": ((), np.float32), "n_couples": ((), np.int32)}
    return {k: np.zeros((0,) + s, dt) for k, (s, dt) in shapes.items()}


def summarise(spec: DatagenSpec, arrays: dict[str, np.ndarray]) -> dict:
    """Counts and class balance of a shard's arrays."""
    if spec.kind == "outcomes":
        return outcomes.outcome_summary(arrays)
    if spec.kind == "pga":
        lab = arrays["label"]
        return {"samples": int(lab.size), "positives": int(lab.sum()),
                "class_counts": {"0": int((lab == 0).sum()), "1": int((lab == 1).sum())}}
    m = arrays["mask"]
    lab = arrays["labels"]
    wc = arrays["width_class"][m & (lab > 0)]
    return {"samples": int(lab.shape[0]), "points": int(m.sum()), "positives": int((lab[m] > 0).sum()),
            "width_class_counts": np.bincount(wc.astype(np.int64), minlength=spec.width_classes).tolist()}


def make_shard(spec: DatagenSpec, index: int) -> tuple[dict[str, np.ndarray], dict]:
    """The arrays and meta of shard ``index`` (pure function of ``spec`` and ``index``)."""
    from sim_backend.scenes import drop_rng

    if spec.kind == "outcomes":
        return outcomes.make_outcome_shard(spec, index)
    t_start = time.perf_counter()
    cfg, gen, pool = _state(spec)
    a, b = spec.shard_drops(index)
    timings: dict[str, float] = {}
    rows: list[dict] = []
    scenes_meta = []
    for drop_id in range(a, b):
        rng, noise_rng, label_rng = (drop_rng(spec.seed, drop_id, s) for s in (0, 1, 2))
        first = drop_id * spec.captures_per_drop
        n_caps = min(spec.captures_per_drop, spec.scenes - first)
        for cap in gen.captures(pool, drop_id, first, n_caps, rng, with_meshes=spec.kind == "contacts"):
            timings["physics_s"] = timings.get("physics_s", 0.0) + cap.timings["physics_s"]
            timings["render_s"] = timings.get("render_s", 0.0) + cap.timings["render_s"]
            timings["geometry_s"] = timings.get("geometry_s", 0.0) + cap.timings["geometry_s"]
            t0 = time.perf_counter()
            noisy = spec.noise.apply(cap.depth, noise_rng)
            _tick(timings, "noise_s", t0)
            if spec.kind == "pga":
                rows.append(pga_scene(cap, noisy, cfg, spec, timings))
                n_samples = len(rows[-1]["label"])
            else:
                got = contact_scene(cap, noisy, cfg, spec, label_rng, timings)
                rows.extend(got)
                n_samples = len(got)
            scenes_meta.append({"scene_id": cap.scene_id, "drop": drop_id, "capture": cap.capture_index,
                                "samples": n_samples, "settle_sim_s": round(cap.timings["settle_sim_s"], 4),
                                "objects": [[o.body, o.name, round(o.scale, 5)] for o in cap.objects]})
    if not rows:
        arrays = _empty_arrays(spec, cfg)
    elif spec.kind == "pga":
        arrays = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    else:
        arrays = {k: np.stack([np.asarray(r[k]) for r in rows]) for k in rows[0]}
    summary = summarise(spec, arrays)
    used = sorted({o[1] for s in scenes_meta for o in s["objects"]})
    summary.update({"index": index, "drops": [a, b], "scenes": len(scenes_meta),
                    "seconds": round(time.perf_counter() - t_start, 3),
                    "timings": {k: round(v, 4) for k, v in sorted(timings.items())},
                    "objects_used": used,
                    "objects_per_scene": round(float(np.mean([len(s["objects"]) for s in scenes_meta])), 3)
                    if scenes_meta else 0.0})
    meta = {"index": index, "drops": [a, b], "fingerprint": spec.fingerprint(), "kind": spec.kind,
            "seed": spec.seed, "scenes": scenes_meta, "summary": summary}
    return arrays, meta


def replay_scene(spec: DatagenSpec, scene_id: int):
    """``(capture, noisy_depth)`` of scene ``scene_id`` of a data set, made again from its seed (the drop is
    replayed up to that capture)."""
    from sim_backend.scenes import drop_rng

    _, gen, pool = _state(spec)
    drop_id, k = divmod(int(scene_id), spec.captures_per_drop)
    rng, noise_rng = drop_rng(spec.seed, drop_id, 0), drop_rng(spec.seed, drop_id, 1)
    first = drop_id * spec.captures_per_drop
    for cap in gen.captures(pool, drop_id, first, k + 1, rng, with_meshes=spec.kind == "contacts"):
        noisy = spec.noise.apply(cap.depth, noise_rng)
        if cap.scene_id == scene_id:
            return cap, noisy
    raise InputError(f"scene {scene_id} is not part of this data set (its drop ended earlier)")


def _task(args: tuple[dict, int]):
    spec_d, index = args
    return make_shard(DatagenSpec.from_dict(spec_d), index)


# --------------------------------------------------------------------------------------------------------------
# Running a data set


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _totals(spec: DatagenSpec, manifest: dict) -> None:
    entries = list(manifest["shards"].values())
    scenes = sum(e["scenes"] for e in entries)
    samples = sum(e["samples"] for e in entries)
    pos = sum(e["positives"] for e in entries)
    manifest["scenes"] = scenes
    manifest["samples"] = samples
    manifest["compute_seconds"] = round(sum(e["seconds"] for e in entries), 3)
    manifest["shards_done"] = len(entries)
    manifest["complete"] = len(entries) == spec.n_shards and all(
        str(i) in manifest["shards"] for i in range(spec.n_shards))
    timings: dict[str, float] = {}
    for e in entries:
        for k, v in e.get("timings", {}).items():
            timings[k] = timings.get(k, 0.0) + v
    manifest["timings"] = {k: round(v, 3) for k, v in sorted(timings.items())}
    if spec.kind == "pga":
        manifest["positive_fraction"] = pos / samples if samples else 0.0
        manifest["class_balance"] = {"negative": samples - pos, "positive": pos,
                                     "positive_fraction": manifest["positive_fraction"]}
    elif spec.kind == "outcomes":
        manifest["positive_fraction"] = pos / samples if samples else 0.0
        kinds: dict[str, int] = {}
        for e in entries:
            for k, v in e.get("outcome_counts", {}).items():
                kinds[k] = kinds.get(k, 0) + v
        manifest["class_balance"] = {"grasps": samples, "held": pos, "not_held": samples - pos,
                                     "held_fraction": manifest["positive_fraction"],
                                     "executed": sum(e.get("executed", 0) for e in entries),
                                     "outcome_counts": dict(sorted(kinds.items())),
                                     "grasps_per_scene": samples / scenes if scenes else 0.0}
    else:
        pts = sum(e["points"] for e in entries)
        wc = np.zeros(spec.width_classes, dtype=np.int64)
        for e in entries:
            wc += np.asarray(e["width_class_counts"], dtype=np.int64)
        manifest["positive_fraction"] = pos / pts if pts else 0.0
        manifest["class_balance"] = {"points": pts, "positive_points": pos, "negative_points": pts - pos,
                                     "positive_fraction": manifest["positive_fraction"],
                                     "width_class_counts": wc.tolist(),
                                     "clouds_per_scene": samples / scenes if scenes else 0.0}
    manifest["objects_used"] = sorted({o for e in entries for o in e.get("objects_used", [])})


#: The object split's full lists (every model and scale range of train/val/test), beside the manifest.
OBJECT_SPLIT_FILE = "object_split.json"


def _new_manifest(spec: DatagenSpec, split) -> dict:
    if spec.kind == "outcomes":
        cfg = spec.cell_config()
        return {
            "format": ds.FORMAT, "kind": spec.kind, "created": _now(), "code_version": ds.git_describe(),
            "fingerprint": spec.fingerprint(), "config": spec.content_dict(), "seed": spec.seed,
            "split": spec.split, "object_split": split.to_manifest_summary(OBJECT_SPLIT_FILE),
            "planner": spec.planner,
            "physics": {"physics_hz": cfg.sim.physics_hz, "solver_iterations": cfg.sim.solver_iterations},
            "execution": ("the cell's own tree, one cycle per grasp (one attempt): pre-grasp, approach, close, lift, "
                          "held check, transport to the place bin, release"),
            "scene_reset": "the scene is made again from its seed for every grasp (a fresh pybullet world)",
            "perturbation": {"position_m": outcomes.PERTURB_POSITION_M, "rotation_rad": outcomes.PERTURB_ROTATION_RAD,
                             "width_m": outcomes.PERTURB_WIDTH_M, "distribution": "uniform in +-each"},
            "seeding": (
                "scene s: sim.seed = seed * 100003 + s (the benchmark's round seed); object count from numpy "
                "SeedSequence(seed, spawn_key=(s, 0)); perturbations from SeedSequence(seed, spawn_key=(s, 3))"),
            "shards": {}, "runs": [], "seconds": 0.0,
        }
    return {
        "format": ds.FORMAT, "kind": spec.kind, "created": _now(), "code_version": ds.git_describe(),
        "fingerprint": spec.fingerprint(), "config": spec.content_dict(), "seed": spec.seed,
        "split": spec.split, "object_split": split.to_manifest_summary(OBJECT_SPLIT_FILE), "seeding": (
            "drop d uses numpy SeedSequence(seed, spawn_key=(d, s)): s=0 scene, 1 depth noise, 2 full-cloud "
            "sampling; scene id = d * captures_per_drop + capture"),
        "shards": {}, "runs": [], "seconds": 0.0,
    }


#: Sections of the cell configuration that shape a data set (the scene, the camera, the labelling rules).
DATA_SECTIONS = ("bin", "camera", "gripper", "perception", "sim")
#: Fields of those sections that only the run-time planners or the real devices' drivers read.
RUNTIME_FIELDS = {
    "perception": ("pga_model", "contact_model", "score_threshold", "refine_learned", "next_pgas", "ranking",
                   "quality_model", "max_baseline_tilt_deg"),
    "camera": ("serial", "recording", "preset", "fps", "loop_recording", "timeout_s"),
    "gripper": ("model", "host", "port", "modbus_unit", "timeout_s", "motion_timeout_s", "activation_timeout_s",
                "speed"),
}


#: Fields of the real devices' drivers, which no sim data set depends on.
DEVICE_FIELDS = {k: v for k, v in RUNTIME_FIELDS.items() if k != "perception"}


def data_differences(old: dict, new: dict) -> list[str]:
    """The fields in which two data sets' configurations (:meth:`DatagenSpec.content_dict`) differ in a way that
    can change the data: the spec's own fields and the cell sections of :data:`DATA_SECTIONS`, less the
    run-time fields of :data:`RUNTIME_FIELDS` (outcomes: every section but ``logging``, less the real devices'
    fields of :data:`DEVICE_FIELDS`, since the planner and the motions make the data). A field that one side
    lacks (configuration added after the data set was made) counts only when the other side sets it to
    something other than its default."""
    defaults = CellConfig().model_dump(mode="json")
    diff = sorted(k for k in set(old) | set(new) if k != "cell" and old.get(k) != new.get(k))
    cell_old, cell_new = old.get("cell", {}), new.get("cell", {})
    outcomes = "outcomes" in (old.get("kind"), new.get("kind"))
    sections = sorted(k for k in set(defaults) | set(cell_old) | set(cell_new) if k != "logging") if outcomes \
        else DATA_SECTIONS
    skip = DEVICE_FIELDS if outcomes else RUNTIME_FIELDS
    for section in sections:
        o, n, dflt = cell_old.get(section, {}), cell_new.get(section, {}), defaults.get(section, {})
        if not isinstance(o, dict) or not isinstance(n, dict):
            if o != n:
                diff.append(f"cell.{section}")
            continue
        for f in sorted(set(o) | set(n)):
            if f in skip.get(section, ()):
                continue
            if f in o and f in n:
                if o[f] != n[f]:
                    diff.append(f"cell.{section}.{f}")
            elif (o if f in o else n)[f] != dflt.get(f, object()):
                diff.append(f"cell.{section}.{f}")
    return diff


def _check_same(manifest: dict, spec: DatagenSpec, out: Path, split) -> DatagenSpec:
    """The spec to resume or extend ``out`` with: ``spec`` itself, or, when the two differ only in configuration
    that does not shape the data (a newer cell config with more sections, another model path), the data set's
    own recorded configuration with ``spec``'s scene count, so that new shards match the old ones exactly."""
    if manifest.get("object_split", {}).get("fingerprint") != split.fingerprint():
        raise ConfigError(f"{out} was made with another object split (another pybullet_data or splits.py); its "
                          "shards cannot be extended with this one: use a new --out directory")
    if manifest["fingerprint"] == spec.fingerprint():
        return spec
    old, new = manifest.get("config", {}), spec.content_dict()
    diff = data_differences(old, new) if old else ["config"]
    if not diff:
        recorded = DatagenSpec.from_dict({**old, "scenes": spec.scenes})
        if recorded.fingerprint() == manifest["fingerprint"]:
            return recorded
        diff = ["config"]
    raise ConfigError(f"{out} holds a data set made with another configuration (differs in: {', '.join(diff)}); "
                      "use a new --out directory, or the same options as before to resume or extend it")


def _executor(spec: DatagenSpec, todo: list[int], workers: int, ray_address: str | None):
    """Yields (index, arrays, meta) as shards finish, from Ray, local worker processes, or this process."""
    args = [(spec.to_dict(), i) for i in todo]
    if ray_address:
        try:
            import ray
        except ImportError:
            raise ConfigError("--ray needs the 'ray' package: pip install 'binpick[ray]'") from None
        started = False
        if not ray.is_initialized():
            if ray_address == "local":
                ray.init(num_cpus=workers or None, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(address=ray_address, log_to_driver=False)
            started = True
        try:
            remote = ray.remote(num_cpus=1, max_retries=2)(_task)
            pending = {remote.remote(a): a[1] for a in args}
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                index = pending.pop(done[0])
                arrays, meta = ray.get(done[0])
                yield index, arrays, meta
        finally:
            if started:
                ray.shutdown()
        return
    if workers <= 1 or len(todo) <= 1:
        for a in args:
            arrays, meta = _task(a)
            yield a[1], arrays, meta
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    # A fresh interpreter per worker (forkserver/spawn, never fork: pybullet and open3d hold threads and state);
    # a worker that dies stops the run with an error instead of hanging it, and finished shards are kept.
    ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(todo)), mp_context=ctx) as pool:
        futures = [pool.submit(_task, a) for a in args]
        try:
            for fut in as_completed(futures):
                arrays, meta = fut.result()
                yield meta["index"], arrays, meta
        except BrokenProcessPool as err:
            raise CellError(f"a datagen worker process died ({err}); the finished shards are kept: run the same "
                            "command again to make the rest") from None
        finally:
            for fut in futures:
                fut.cancel()


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def progress_label(kind: str, out: Path) -> str:
    """The progress bar's label: the kind, and the folder when its name does not already say it."""
    return kind if out.name == kind else f"{kind} -> {out.name}"


def run_datagen(spec: DatagenSpec, out: Path | str, workers: int | None = None, ray_address: str | None = None,
                progress: bool = True, max_new_shards: int | None = None) -> dict:
    """Make (or resume, or extend) the data set of ``spec`` in ``out``; returns the manifest.

    ``max_new_shards`` stops after that many new shards (chunked runs; the rest is made by the next run)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t_run = time.perf_counter()
    cfg = spec.cell_config()
    split = object_split(scale_range=cfg.sim.object_scale)
    if spec.split != "all" and not split.objects(spec.split):
        raise ConfigError(f"object split {spec.split!r} is empty in this pybullet_data")
    manifest = ds.read_manifest(out)
    if manifest is None:
        manifest = _new_manifest(spec, split)
        ds.atomic_write(out / OBJECT_SPLIT_FILE, json.dumps(split.to_manifest(), separators=(",", ":")).encode())
    else:
        spec = _check_same(manifest, spec, out, split)
    manifest["scenes_requested"] = spec.scenes
    manifest["shards_total"] = spec.n_shards
    ds.remove_stale_tmp(out)
    todo, redone = [], []
    for i in range(spec.n_shards):
        status, entry = ds.shard_status(out, manifest["shards"].get(str(i)), i, spec.shard_drops(i),
                                        spec.fingerprint())
        if status == "redo":
            if str(i) in manifest["shards"]:
                redone.append(i)
            manifest["shards"].pop(str(i), None)
            todo.append(i)
        elif status == "adopt":
            manifest["shards"][str(i)] = entry
    # Entries of shards beyond the current layout (a smaller --scenes than before) stay: they are finished.
    if max_new_shards is not None:
        todo = todo[:max(0, int(max_new_shards))]
    workers = default_workers() if workers is None else max(1, int(workers))
    _totals(spec, manifest)
    ds.write_manifest(out, manifest)

    bar = None
    if progress:
        from tqdm import tqdm

        total = sum(min(spec.scenes, spec.shard_drops(i)[1] * spec.captures_per_drop)
                    - spec.shard_drops(i)[0] * spec.captures_per_drop for i in todo)
        bar = tqdm(total=total, unit="scene", desc=progress_label(spec.kind, out), dynamic_ncols=True,
                   file=sys.stderr, smoothing=0.1)
    made = 0
    storage_s = 0.0
    try:
        for index, arrays, meta in _executor(spec, todo, workers, ray_address):
            t0 = time.perf_counter()
            info = ds.write_shard(out, index, arrays, meta)
            st = time.perf_counter() - t0
            storage_s += st
            entry = dict(meta["summary"])
            entry.update(info)
            entry["timings"] = dict(entry["timings"], storage_s=round(st, 4))
            manifest["shards"][str(index)] = entry
            _totals(spec, manifest)
            manifest["updated"] = _now()
            ds.write_manifest(out, manifest)
            made += 1
            if bar is not None:
                bar.set_postfix(samples=manifest["samples"], pos=f"{manifest['positive_fraction']:.3f}",
                                refresh=False)
                if made < len(todo):
                    bar.update(meta["summary"]["scenes"])
                else:  # the last shard: close() draws the finished bar, once
                    bar.n += meta["summary"]["scenes"]
    finally:
        if bar is not None:
            bar.close()
        wall = time.perf_counter() - t_run
        manifest["seconds"] = round(manifest.get("seconds", 0.0) + wall, 3)
        manifest["runs"].append({"started": _now(), "wall_s": round(wall, 3), "shards_made": made,
                                 "shards_redone": redone, "workers": workers, "ray": ray_address,
                                 "code_version": ds.git_describe()})
        _totals(spec, manifest)
        ds.write_manifest(out, manifest)
    return manifest


# --------------------------------------------------------------------------------------------------------------
# CLI


def build_parser() -> argparse.ArgumentParser:
    from cell.cli_style import add_quiet, add_set, parser

    p = parser("python -m sim_backend.datagen", (
        "Make the synthetic training data of PGAs-Net (pga: labelled depth tiles) or O-PointNet (contacts: "
        "labelled PGA point clouds), or executed grasps labelled by whether they held (outcomes), from seeded sim "
        "scenes. Resumable: rerun the same command to finish it."))
    p.add_argument("kind", choices=KINDS, help="pga: labelled depth tiles; contacts: labelled PGA point clouds; "
                                               "outcomes: the planner's grasps executed by the sim cell")
    p.add_argument("--out", required=True, type=Path, help="data set directory (manifest.json + shards)")
    p.add_argument("--scenes", type=int, default=None,
                   help="scenes (depth images) in the data set; default the paper's: pga 5000, contacts 15000 "
                        "(outcomes: 100)")
    p.add_argument("--seed", type=int, default=0, help="seed of the data set (shard i's scenes follow from it)")
    p.add_argument("--workers", type=int, default=None, help="local worker processes (default: all cores)")
    p.add_argument("--ray", metavar="ADDRESS", default=None,
                   help="run the shards on a Ray cluster (ray.init(address=...)); 'local' starts a local instance")
    p.add_argument("--split", "--objects-split", dest="split", choices=OUTCOME_SPLITS, default="train",
                   help="object split the scenes draw from (all: every random_urdfs object, outcomes only)")
    p.add_argument("--objects-min", type=int, default=1, help="fewest objects dropped per scene")
    p.add_argument("--objects-max", type=int, default=30, help="most objects dropped per scene")
    p.add_argument("--no-collision-checks", action="store_true",
                   help="contacts: no free-space tests in the labels (the paper's ablation)")
    p.add_argument("--free-radius-floor", type=float, default=None, metavar="M",
                   help="contacts: free-sphere radius against the floor (default: free_radius, the literal rule)")
    p.add_argument("--no-noise", action="store_true", help="no depth noise (clean renders)")
    p.add_argument("--labels-from", choices=("clean", "noisy"), default="clean",
                   help="depth the step-1 rule labels (and ranks PGAs) on; inputs are always noisy")
    p.add_argument("--points", type=int, default=None,
                   help="contacts: points per cloud (default 2048); outcomes: points of each grasp's local cloud "
                        "(default 512)")
    p.add_argument("--planner", default="learned",
                   help="outcomes: the planner that chooses the grasps (a registered name or package.module:callable)")
    p.add_argument("--grasps-per-scene", type=int, default=3,
                   help="outcomes: the first M ranked grasps of each scene that are executed")
    p.add_argument("--perturb", type=int, default=1,
                   help="outcomes: seeded perturbations executed per grasp, besides the grasp itself (0: none)")
    p.add_argument("--local-radius", type=float, default=0.05, metavar="M",
                   help="outcomes: radius (m) of the bin-cloud points kept around each grasp centre")
    p.add_argument("--scenes-per-shard", type=int, default=20, help="scenes per shard file (the unit of work "
                                                                    "and of resuming)")
    p.add_argument("--captures-per-drop", type=int, default=1,
                   help="scenes made from one drop, removing 1-3 visible objects between captures")
    p.add_argument("--config", type=Path, default=None, help="cell TOML (bin, camera, gripper, perception; "
                                                             "default: the built-in defaults)")
    p.add_argument("--physics-hz", type=int, default=None,
                   help="physics rate of the drops (default: 240 Hz with 20 solver iterations, the rate the shipped "
                        "networks' data was made at, whatever the cell's sim.physics_hz; the drops only settle "
                        "objects, no grasp is simulated; 120 settles ~2.5x faster). outcomes: the cell's "
                        "sim.physics_hz, at which its grasps are simulated (default: the cell's)")
    p.add_argument("--pga-model", type=Path, default=None,
                   help="contacts: choose PGAs with a trained PGAs-Net (not implemented yet)")
    p.add_argument("--max-shards", type=int, default=None, help="stop after making this many new shards "
                                                                "(default: all)")
    add_set(p)
    add_quiet(p, "no progress bar")
    return p


#: The options and the config field each sets (``--physics-hz``: the drops' rate, sim.physics_hz).
DATAGEN_FLAGS = (ConfigFlag("physics_hz", "sim.physics_hz"),)
#: Fields the drops set, which ``--set`` may not change: key -> why.
DROP_RULES = {"sim.solver_iterations": f"the drops use {DROP_SOLVER_ITERATIONS} solver iterations"}


def spec_from_args(a: argparse.Namespace, given: set[str] = frozenset()) -> DatagenSpec:
    """The data set's spec from the options: the config file, ``--set``, then the drops' physics (a ``--set``
    of sim.physics_hz means ``--physics-hz`` when that is left out)."""
    if a.pga_model is not None:
        raise ConfigError(
            f"--pga-model {a.pga_model}: choosing the contacts data set's PGAs with a trained PGAs-Net is not "
            "implemented yet; leave --pga-model out to use the paper's labelling rule (top-k tiles by antipodal "
            "couples), which is what the network is trained to reproduce")
    overrides = parse_overrides(getattr(a, "set", None))
    if a.kind == "outcomes":
        # The grasps are simulated as the cell simulates them: its own physics, camera noise unless --no-noise.
        flags_from_overrides(a, given, DATAGEN_FLAGS, overrides)
        cfg = apply_overrides(load_config(a.config), overrides)
        sim = {"physics_hz": a.physics_hz} if a.physics_hz is not None else {}
        cfg = cfg.with_overrides(sim=sim, camera={"depth_noise": False} if a.no_noise else {})
        return DatagenSpec(
            kind=a.kind, seed=a.seed, scenes=a.scenes if a.scenes is not None else PAPER_SCENES[a.kind],
            split=a.split, scenes_per_shard=a.scenes_per_shard, captures_per_drop=a.captures_per_drop,
            objects_min=a.objects_min, objects_max=a.objects_max,
            noise=DepthNoise.off() if a.no_noise else DepthNoise(),
            n_points=a.points if a.points is not None else 512, cell=cfg.model_dump(mode="json"),
            planner=a.planner, grasps_per_scene=a.grasps_per_scene, perturb=a.perturb, local_radius=a.local_radius)
    if a.split == "all":
        raise ConfigError(f"--split all is for the outcomes data set only; {a.kind} draws from one of {SPLITS}")
    refuse_overrides(overrides, DROP_RULES)
    flags_from_overrides(a, given, DATAGEN_FLAGS, overrides)
    cfg = label_cell_config(apply_overrides(load_config(a.config), overrides), a.physics_hz)
    return DatagenSpec(
        kind=a.kind, seed=a.seed, scenes=a.scenes if a.scenes is not None else PAPER_SCENES[a.kind],
        split=a.split, scenes_per_shard=a.scenes_per_shard, captures_per_drop=a.captures_per_drop,
        objects_min=a.objects_min, objects_max=a.objects_max, collision_checks=not a.no_collision_checks,
        free_radius_floor=a.free_radius_floor, noise=DepthNoise.off() if a.no_noise else DepthNoise(),
        labels_from=a.labels_from, n_points=a.points if a.points is not None else 2048,
        cell=cfg.model_dump(mode="json"))


def main(argv: list[str] | None = None) -> int:
    from cell.cli_style import check_at_least, parse_given

    p = build_parser()
    a, given = parse_given(p, argv)
    check_at_least(p, a, 1, "--scenes", "--workers", "--objects-min", "--points", "--scenes-per-shard",
                   "--captures-per-drop", "--physics-hz", "--max-shards", "--grasps-per-scene")
    check_at_least(p, a, 0, "--perturb")
    try:
        spec = spec_from_args(a, given)
        m = run_datagen(spec, a.out, workers=a.workers, ray_address=a.ray, progress=not a.quiet,
                        max_new_shards=a.max_shards)
    except CellError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    what = {"pga": "tiles", "contacts": "clouds", "outcomes": "grasps"}[spec.kind]
    frac = "held fraction" if spec.kind == "outcomes" else "positive fraction"
    print(f"{spec.kind}: {m['scenes']} scenes, {m['samples']} {what}, {frac} "
          f"{m['positive_fraction']:.4f}, {m['shards_done']}/{m['shards_total']} shards, "
          f"{m['seconds']:.1f} s in all -> {a.out / ds.MANIFEST}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
