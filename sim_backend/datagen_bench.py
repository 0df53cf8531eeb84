"""Throughput of the data generation on this machine, and where the time goes.

    python -m sim_backend.datagen_bench --scenes 40 [--workers 2] [--json bench.json]

1. **Breakdown** (one process, one core): ``--scenes`` seeded scenes are made and labelled for both data
   sets, each stage timed: physics (load + settle), rendering, collision geometry, depth noise, step-1
   labelling (the couple rule on all tiles), tile inputs, single-view clouds (``tile_cloud`` + fixed-count
   sampling), full-cloud sampling, step-2 labelling (full-cloud contacts + eq. 5), storage (shard encoding +
   atomic write). Per-core rates follow from the per-scene sums.
2. **Measured** (``--workers`` W > 0, default: all cores): ``sim_backend.datagen`` itself makes both data sets of
   ``--scenes`` scenes with W local worker processes in a temporary directory; the wall time gives the rates
   this machine really reaches (process start-up included).

Prints a table; ``--json`` writes the numbers. Per-process caches (object filter, meshes) fill during the
first scenes (about 30 ms per new model: filter extents, volume, mesh); ``--warmup`` scenes are made first and
not counted in the breakdown, and ``--prewarm`` fills those caches for every model first (a long run's steady
state). The measured run includes everything: process start-up and cold caches.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from cell.config import load_config
from perception import dataset as ds
from sim_backend.datagen import DatagenSpec, contact_scene, default_workers, pga_scene, run_datagen
from sim_backend.noise import DepthNoise

STAGES = ("physics_s", "render_s", "geometry_s", "noise_s", "step1_label_s", "tile_input_s", "view_cloud_s",
          "full_cloud_s", "step2_label_s", "storage_s")
PGA_STAGES = ("physics_s", "render_s", "noise_s", "step1_label_s", "tile_input_s", "storage_s")
CONTACT_STAGES = ("physics_s", "render_s", "geometry_s", "noise_s", "step1_label_s", "view_cloud_s",
                  "full_cloud_s", "step2_label_s", "storage_s")


def breakdown(spec: DatagenSpec, scenes: int, warmup: int, seed: int, prewarm: bool = False) -> dict:
    from sim_backend.scenes import SceneConfig, SceneGenerator, drop_rng
    from sim_backend.splits import object_split

    cfg = spec.cell_config()
    scfg = SceneConfig.from_cell(cfg, objects_min=spec.objects_min, objects_max=spec.objects_max)
    gen = SceneGenerator(cfg, scfg)
    pool = object_split(scale_range=cfg.sim.object_scale).objects(spec.split)
    prewarm_s = 0.0
    if prewarm:
        # What a long run's worker has after its first ~100 scenes: every model's filter result, volume, mesh.
        from sim_backend.objects import fits_gripper, unit_volume
        from sim_backend.scenes import unit_mesh

        t0 = time.perf_counter()
        for o in pool:
            if o.random_index is not None:
                fits_gripper(gen.world.data_path, o.random_index, o.scale[0], cfg.gripper.max_width)
                unit_volume(gen.world.data_path, o.random_index)
                unit_mesh(str(gen.world.data_path / f"random_urdfs/{o.random_index:03d}/{o.random_index:03d}.obj"))
        prewarm_s = time.perf_counter() - t0
    pga_t = {k: 0.0 for k in STAGES}
    con_t = {k: 0.0 for k in STAGES}
    tiles = clouds = 0
    objects = []
    try:
        with tempfile.TemporaryDirectory(prefix="binpick-bench-") as tmp:
            for d in range(warmup + scenes):
                counted = d >= warmup
                rng, nrng, lrng = (drop_rng(seed + 1_000_003, d, s) for s in (0, 1, 2))
                cap = next(gen.captures(pool, d, d, 1, rng, with_meshes=True))
                t0 = time.perf_counter()
                noisy = spec.noise.apply(cap.depth, nrng)
                noise_s = time.perf_counter() - t0
                tp: dict[str, float] = {}
                pga = pga_scene(cap, noisy, cfg, spec, tp)
                t0 = time.perf_counter()
                ds.write_shard(Path(tmp), d, pga, {"bench": True})
                tp["storage_s"] = time.perf_counter() - t0
                tc: dict[str, float] = {}
                rows = contact_scene(cap, noisy, cfg, spec, lrng, tc)
                t0 = time.perf_counter()
                if rows:
                    ds.write_shard(Path(tmp), 100_000 + d, {k: np.stack([np.asarray(r[k]) for r in rows])
                                                            for k in rows[0]}, {"bench": True})
                tc["storage_s"] = time.perf_counter() - t0
                if not counted:
                    continue
                common = {"physics_s": cap.timings["physics_s"], "render_s": cap.timings["render_s"],
                          "noise_s": noise_s}
                for k, v in common.items():
                    pga_t[k] += v
                    con_t[k] += v
                con_t["geometry_s"] += cap.timings["geometry_s"]
                for k, v in tp.items():
                    pga_t[k] += v
                for k, v in tc.items():
                    con_t[k] += v
                tiles += len(pga["label"])
                clouds += len(rows)
                objects.append(len(cap.objects))
    finally:
        gen.close()
    pga_scene_s = sum(pga_t[k] for k in PGA_STAGES) / scenes
    con_scene_s = sum(con_t[k] for k in CONTACT_STAGES) / scenes
    return {
        "scenes": scenes, "warmup": warmup, "prewarm_s": prewarm_s, "pool": len(pool), "objects_mean": float(np.mean(objects)) if objects else 0.0,
        "tiles": tiles, "clouds": clouds,
        "pga_stage_s_per_scene": {k: pga_t[k] / scenes for k in PGA_STAGES},
        "contacts_stage_s_per_scene": {k: con_t[k] / scenes for k in CONTACT_STAGES},
        "pga_s_per_scene": pga_scene_s, "contacts_s_per_scene": con_scene_s,
        "per_core": {
            "pga_scenes_per_hour": 3600 / pga_scene_s,
            "tiles_per_hour": 3600 / pga_scene_s * tiles / scenes,
            "contacts_scenes_per_hour": 3600 / con_scene_s,
            "clouds_per_hour": 3600 / con_scene_s * clouds / scenes,
        },
    }


def measured(spec: DatagenSpec, scenes: int, workers: int) -> dict:
    out = {}
    with tempfile.TemporaryDirectory(prefix="binpick-bench-run-") as tmp:
        for kind in ("pga", "contacts"):
            s = DatagenSpec.from_dict(dict(spec.to_dict(), kind=kind, scenes=scenes,
                                           scenes_per_shard=max(1, min(spec.scenes_per_shard,
                                                                       -(-scenes // (2 * workers))))))
            t0 = time.perf_counter()
            m = run_datagen(s, Path(tmp) / kind, workers=workers, progress=False)
            wall = time.perf_counter() - t0
            out[kind] = {"wall_s": wall, "scenes": m["scenes"], "samples": m["samples"],
                         "scenes_per_hour": 3600 * m["scenes"] / wall, "samples_per_hour": 3600 * m["samples"] / wall,
                         "positive_fraction": m["positive_fraction"]}
    return out


def _table(b: dict, m: dict | None, workers: int) -> str:
    warm = (f"; object caches prewarmed first ({b['prewarm_s']:.1f} s for {b['pool']} models, paid once per worker)"
            if b["prewarm_s"] else "; object caches cold (they fill during a worker's first ~100 scenes)")
    lines = [f"breakdown: {b['scenes']} scenes (+{b['warmup']} warm-up), {b['objects_mean']:.1f} objects per scene "
             f"on average, one process{warm}", "", f"{'stage (s per scene)':<22}{'pga':>10}{'contacts':>10}"]
    for k in STAGES:
        p = b["pga_stage_s_per_scene"].get(k)
        c = b["contacts_stage_s_per_scene"].get(k)
        lines.append(f"{k[:-2]:<22}{'' if p is None else f'{p:.3f}':>10}{'' if c is None else f'{c:.3f}':>10}")
    lines.append(f"{'total':<22}{b['pga_s_per_scene']:>10.3f}{b['contacts_s_per_scene']:>10.3f}")
    pc = b["per_core"]
    lines += ["", "per core: "
              f"{pc['pga_scenes_per_hour']:.0f} pga scenes/h = {pc['tiles_per_hour']:.0f} labelled tiles/h; "
              f"{pc['contacts_scenes_per_hour']:.0f} contacts scenes/h = {pc['clouds_per_hour']:.0f} labelled PGA "
              f"clouds/h ({b['clouds'] / max(b['scenes'], 1):.2f} clouds per scene)"]
    if m:
        lines += ["", f"measured with sim_backend.datagen, {workers} worker processes:"]
        for kind, r in m.items():
            what = "tiles" if kind == "pga" else "clouds"
            lines.append(f"  {kind:<9} {r['scenes']} scenes in {r['wall_s']:.1f} s: {r['scenes_per_hour']:.0f} "
                         f"scenes/h, {r['samples_per_hour']:.0f} {what}/h, positive fraction "
                         f"{r['positive_fraction']:.4f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_backend.datagen_bench", description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", type=int, default=20)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes of the measured run (default: all cores; 0: skip it)")
    p.add_argument("--objects-min", type=int, default=1)
    p.add_argument("--objects-max", type=int, default=30)
    p.add_argument("--prewarm", action="store_true",
                   help="breakdown: fill the per-process object caches first (a long run's steady state)")
    p.add_argument("--no-noise", action="store_true")
    p.add_argument("--no-collision-checks", action="store_true")
    p.add_argument("--config", type=Path, default=None)
    p.add_argument("--json", type=Path, default=None, help="write the figures here")
    a = p.parse_args(argv)
    cfg = load_config(a.config)
    spec = DatagenSpec(kind="contacts", seed=a.seed, scenes=a.scenes, objects_min=a.objects_min,
                       objects_max=a.objects_max, collision_checks=not a.no_collision_checks,
                       noise=DepthNoise.off() if a.no_noise else DepthNoise(), cell=cfg.model_dump(mode="json"))
    b = breakdown(spec, a.scenes, a.warmup, a.seed, prewarm=a.prewarm)
    workers = default_workers() if a.workers is None else a.workers
    m = measured(spec, a.scenes, workers) if workers > 0 else None
    print(_table(b, m, workers))
    if a.json:
        a.json.write_text(json.dumps({"breakdown": b, "measured": m, "workers": workers,
                                      "code_version": ds.git_describe()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
