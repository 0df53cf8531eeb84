"""A folder of machined-part meshes to try ``--objects-dir`` with, before your own CAD is at hand.

``python -m sim_backend.example_parts parts/`` writes ten STL parts in millimetres (as CAD exports them) and an
``objects.toml`` (scale 0.001, an aluminium-like density, the scale varied by ±10 %), made with trimesh from its
primitives: shafts, a hex bar, blocks, a tube, an L-bracket, a flanged bushing, a cone, a ball and a wedge. None
of them is one of the built-in objects, so the benchmark on them is a check on shapes the planner was not trained
or tuned on (docs/own-objects.md)::

    python -m sim_backend.example_parts parts/
    python -m sim_backend.bench --objects-dir parts/ --rounds 50 --workers 2 --diagnose
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

#: objects.toml for the parts: millimetres, ±10 % scale, 2700 kg/m^3 (aluminium; the hull's volume is used).
META = 'scale = [0.0009, 0.0011]\ndensity = 2700.0\n'


def _parts() -> dict:
    """name -> trimesh.Trimesh, in millimetres."""
    import trimesh
    from trimesh.creation import annulus, box, capsule, cone, cylinder, icosphere

    def moved(mesh, xyz):
        mesh.apply_translation(xyz)
        return mesh

    bracket = trimesh.util.concatenate([moved(box((60, 40, 6)), (0, 0, 3)),
                                        moved(box((6, 40, 45)), (-27, 0, 22.5))])
    bushing = trimesh.util.concatenate([moved(cylinder(radius=28, height=8), (0, 0, 4)),
                                        moved(cylinder(radius=13, height=32), (0, 0, 24))])
    wedge = trimesh.Trimesh(vertices=np.array([[0, 0, 0], [70, 0, 0], [0, 0, 35], [0, 40, 0], [70, 40, 0],
                                               [0, 40, 35]], dtype=float),
                            faces=[[0, 2, 1], [3, 4, 5], [0, 1, 4], [0, 4, 3], [0, 3, 5], [0, 5, 2],
                                   [1, 2, 5], [1, 5, 4]])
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


def write_parts(folder: str | Path) -> list[Path]:
    """Write the parts and their objects.toml into ``folder`` (made if missing); returns the mesh files."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for name, mesh in _parts().items():
        path = out / f"{name}.stl"
        mesh.export(path)
        files.append(path)
    (out / "objects.toml").write_text(META)
    return files


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m sim_backend.example_parts", description=__doc__.split("\n\n")[0])
    p.add_argument("folder", help="where to write the parts (made if missing)")
    a = p.parse_args(argv)
    files = write_parts(a.folder)
    print(f"{len(files)} parts and objects.toml in {a.folder}; try: python -m sim_backend.bench --objects-dir "
          f"{a.folder} --rounds 50 --workers 2 --diagnose")
    return 0


if __name__ == "__main__":
    sys.exit(main())
