"""``python -m sim_backend.recording --objects K --seed S --frames N --out FILE.db3``: renders a seeded sim scene
through the sim camera (the same frames a sim run sees) and records it as a RealSense file with
:func:`cell.real.recording.write_recording` (plus its ``FILE.db3.json`` pose sidecar)::

    python -m sim_backend.recording --objects 5 --seed 1 --frames 3 --out scene.db3

``camera.recording = "scene.db3"`` with ``--backend real`` (or :class:`cell.real.realsense.RealSenseCamera`) plays
it back. A command: it joins the simulator and the real camera's recording format.
"""

from __future__ import annotations

import argparse
import sys

from cell.config import CellConfig
from cell.errors import CellError, InputError
from cell.real.realsense import sidecar_path
from cell.real.recording import DEFAULT_DEPTH_UNITS, write_recording
from cell.types import RGBDFrame


def render_sim_frames(objects: int, seed: int, frames: int, cfg: CellConfig | None = None,
                      depth_noise: bool | None = None) -> list[RGBDFrame]:
    """``frames`` captures of the seeded sim scene of ``objects`` objects, from the sim camera (its noise model
    unless ``depth_noise`` is False: each capture gets fresh noise, as a real camera would)."""
    from sim_backend.backend import make_sim_backend

    if frames < 1:
        raise InputError(f"frames must be >= 1, got {frames}")
    cfg = cfg if cfg is not None else CellConfig()
    camera = {} if depth_noise is None else {"depth_noise": bool(depth_noise)}
    cfg = cfg.with_overrides(sim={"objects": int(objects), "seed": int(seed)}, camera=camera)
    backend = make_sim_backend(cfg)
    try:
        return [backend.camera.capture() for _ in range(frames)]
    finally:
        backend.world.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sim_backend.recording",
                                 description="Record a seeded sim scene as a RealSense .db3 (+ .json pose sidecar)")
    ap.add_argument("--objects", type=int, default=5, help="objects dropped into the bin")
    ap.add_argument("--seed", type=int, default=0, help="scene (and noise) seed")
    ap.add_argument("--frames", type=int, default=3, help="captures of the scene to record")
    ap.add_argument("--out", required=True, help="output file, .db3 (.bag with pyrealsense2 < 2.57)")
    ap.add_argument("--config", help="cell TOML config (camera mode, bin, noise)")
    ap.add_argument("--depth-units", type=float, default=DEFAULT_DEPTH_UNITS, help="z16 depth unit, m")
    ap.add_argument("--no-depth-noise", action="store_true", help="perfect sim depth")
    args = ap.parse_args(argv)
    try:
        from cell.config import load_config

        cfg = load_config(args.config)
        if args.objects < 0 or args.frames < 1:
            raise InputError("--objects must be >= 0 and --frames >= 1")
        frames = render_sim_frames(args.objects, args.seed, args.frames, cfg,
                                   depth_noise=False if args.no_depth_noise else None)
        source = {"kind": "sim", "objects": args.objects, "seed": args.seed,
                  "depth_noise": bool(cfg.camera.depth_noise and not args.no_depth_noise),
                  "config": args.config}
        out = write_recording(args.out, frames, depth_units=args.depth_units, source=source)
    except CellError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"wrote {out} ({len(frames)} frames {frames[0].intrinsics.width}x{frames[0].intrinsics.height}) "
          f"and {sidecar_path(out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
