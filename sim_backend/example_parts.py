"""Folders of machined-part meshes to try ``--objects-dir`` with, before your own CAD is at hand.

``python -m sim_backend.example_parts parts/`` writes eleven STL parts in millimetres (as CAD exports them) and an
``objects.toml`` (scale 0.001, an aluminium-like density, the scale varied by +-10 %), made with trimesh from its
primitives: shafts, a hex bar, blocks, a tube, an L-bracket, a flanged bushing, a cone, a ball and a wedge. None
of them is one of the built-in objects, so the benchmark on them is a check on shapes the planner was not trained
or tuned on (docs/own-objects.md)::

    python -m sim_backend.example_parts parts/
    python -m sim_backend.bench --objects-dir parts/ --rounds 50 --workers 2 --diagnose

``--set validation`` writes thirteen other parts of the same families (a frustum, a pyramid, a dome, a chamfered
block, a hex nut, another wedge, a puck, a rod, a T-bar, a box, a double cone, and two of thin 5 mm stock: an
angle section and a channel): the set on which a setting for parts like these is chosen, so that the example
parts stay a measurement of it rather than what it was tuned to.
Some are modelled away from their file's origin, as CAD often is (a wedge from its corner, a frustum from its
base).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

#: objects.toml for the parts: millimetres, +-10 % scale, 2700 kg/m^3 (aluminium; times the solid's volume).
META = 'scale = [0.0009, 0.0011]\ndensity = 2700.0\n'


def _moved(mesh, xyz):
    mesh.apply_translation(xyz)
    return mesh


def _hull(points):
    """The convex hull of ``points`` (mm), wound outward."""
    import trimesh

    return trimesh.Trimesh(np.asarray(points, dtype=float)).convex_hull


def _parts() -> dict:
    """name -> trimesh.Trimesh, in millimetres."""
    import trimesh
    from trimesh.creation import annulus, box, capsule, cone, cylinder, icosphere

    bracket = trimesh.util.concatenate([_moved(box((60, 40, 6)), (0, 0, 3)),
                                        _moved(box((6, 40, 45)), (-27, 0, 22.5))])
    bushing = trimesh.util.concatenate([_moved(cylinder(radius=28, height=8), (0, 0, 4)),
                                        _moved(cylinder(radius=13, height=32), (0, 0, 24))])
    wedge = _hull([[0, 0, 0], [70, 0, 0], [0, 0, 35], [0, 40, 0], [70, 40, 0], [0, 40, 35]])
    return {
        "shaft_24x90": cylinder(radius=12, height=90, sections=48),
        "shaft_capsule_24x70": capsule(radius=12, height=46),
        "hex_bar_32x45": cylinder(radius=16, height=45, sections=6),
        "block_50x35x25": box((50, 35, 25)),
        "block_30x30x60": box((30, 30, 60)),
        "tube_36x50": annulus(r_min=12, r_max=18, height=50, sections=48),
        "l_bracket_60x40x45": bracket,
        "flanged_bushing_56x40": bushing,
        "cone_50x45": cone(radius=25, height=45, sections=48),
        "ball_44": icosphere(subdivisions=3, radius=22),
        "wedge_70x40x35": wedge,
    }


def _validation_parts() -> dict:
    """name -> trimesh.Trimesh, in millimetres: the validation set (module doc), none of them an example part."""
    import trimesh
    from trimesh.creation import annulus, box, cylinder, icosphere

    ring = np.array([[np.cos(t), np.sin(t)] for t in np.linspace(0, 2 * np.pi, 48, endpoint=False)])
    frustum = _hull(np.vstack([np.c_[25 * ring, np.zeros(48)], np.c_[15 * ring, np.full(48, 35.0)]]))
    pyramid = _hull([[0, 0, 0], [45, 0, 0], [0, 45, 0], [45, 45, 0], [22.5, 22.5, 35]])
    sphere = np.asarray(icosphere(subdivisions=3, radius=25).vertices)
    dome = _hull(sphere[sphere[:, 2] >= -1e-9])
    chamfered = _hull([[x, y, z] for x in (-20, 20) for y in (-20, 20) for z in (-7, 7)]
                     + [[x, y, z] for x in (-12, 12) for y in (-12, 12) for z in (-15, 15)])
    wedge = _hull([[0, 0, 0], [60, 0, 0], [0, 0, 30], [0, 45, 0], [60, 45, 0], [0, 45, 30]])
    t_bar = trimesh.util.concatenate([_moved(box((60, 40, 8)), (0, 0, 36)), _moved(box((8, 40, 32)), (0, 0, 16))])
    double_cone = _hull(np.vstack([np.c_[20 * ring, np.zeros(48)], [[0, 0, -30], [0, 0, 30]]]))
    # Thin walls (as the example L-bracket's leg): an angle section and a channel, 5 mm stock.
    angle = trimesh.util.concatenate([_moved(box((60, 35, 5)), (0, 0, 2.5)), _moved(box((60, 5, 35)), (0, -15, 17.5))])
    channel = trimesh.util.concatenate([_moved(box((70, 40, 5)), (0, 0, 2.5)), _moved(box((70, 5, 25)), (0, -17.5, 12.5)),
                                        _moved(box((70, 5, 25)), (0, 17.5, 12.5))])
    return {
        "frustum_50_30x35": frustum,
        "pyramid_45x35": pyramid,
        "dome_50": dome,
        "chamfered_block_40x40x30": chamfered,
        "hex_nut_36x26": annulus(r_min=9, r_max=36 / np.sqrt(3), height=26, sections=6),
        "wedge_60x45x30": wedge,
        "puck_40x30": cylinder(radius=20, height=30, sections=48),
        "rod_26x100": cylinder(radius=13, height=100, sections=48),
        "t_bar_60x40x40": t_bar,
        "box_45x30x25": box((45, 30, 25)),
        "double_cone_40x60": double_cone,
        "angle_60x35x35x5": angle,
        "channel_70x40x25x5": channel,
    }


#: The sets ``write_parts`` can write.
SETS = {"example": _parts, "validation": _validation_parts}


def write_parts(folder: str | Path, kind: str = "example") -> list[Path]:
    """Write the parts of set ``kind`` (:data:`SETS`) and their objects.toml into ``folder`` (made if missing);
    returns the mesh files."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for name, mesh in SETS[kind]().items():
        path = out / f"{name}.stl"
        mesh.export(path)
        files.append(path)
    (out / "objects.toml").write_text(META)
    return files


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_backend.example_parts", description=__doc__.split("\n\n")[0])
    p.add_argument("folder", help="where to write the parts (made if missing)")
    p.add_argument("--set", dest="kind", choices=sorted(SETS), default="example",
                   help="the example parts, or the validation parts to choose settings on (default: example)")
    a = p.parse_args(argv)
    files = write_parts(a.folder, a.kind)
    print(f"{len(files)} parts and objects.toml in {a.folder}; try: python -m sim_backend.bench --objects-dir "
          f"{a.folder} --rounds 50 --workers 2 --diagnose")
    return 0


if __name__ == "__main__":
    sys.exit(main())
