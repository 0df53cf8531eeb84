"""The user's own parts as sim objects: a folder of meshes (STL, OBJ, PLY) or URDFs given with ``--objects-dir``.

An integrator who has the CAD of the parts in the bin measures the cell on them before buying the robot:
``python -m cell.run --backend sim --objects-dir parts/`` and ``python -m sim_backend.bench --objects-dir parts/``
drop those parts instead of the built-in object set, with the same gripper-fit rule
(:func:`sim_backend.splits.extents_fit`: at least 20 mm thick, middle extent within 80 % of the opening, at most
160 mm long, at both ends of the part's scale range).

An optional ``objects.toml`` in the folder sets, for all files and per file (keys as below)::

    scale = 0.001          # one number or [low, high]: meshes in mm -> 0.001 (default 1.0: metres)
    density = 1200.0       # kg/m^3 (mass = density x the part's volume); default: sim.object_density
    friction = 0.5         # coefficient; default: drawn from sim.object_friction
    [files."bracket.stl"]
    scale = [0.0009, 0.0011]

pybullet collides a moving mesh as its convex hull, so a concave mesh (an L-bracket, a flanged bushing, a tube)
would be simulated filled in while the camera renders it as it is: the fingers would close on faces the camera
cannot see. A mesh that is not convex therefore collides as its convex decomposition (pybullet's V-HACD,
:func:`collision_pieces`, cached on disk by the file's content), and its mass is its density times its own volume
(the pieces' volume where the mesh is not watertight). Every mesh's centre of mass is its solid's (the pieces'),
wherever the file's origin lies (:func:`_mesh_urdf`), and a mesh wound inside out is rendered from a copy wound
outward (:func:`_wound_outward`). A URDF keeps the collision geometry and the inertial frame it gives. Files that
do not load or do not fit the gripper are refused with the reason; a folder with no usable part is an error that
lists them.
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
import re
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cell.errors import ConfigError
from sim_backend.splits import extents_fit

MESH_SUFFIXES = (".stl", ".obj", ".ply")
META_FILE = "objects.toml"


@dataclass(frozen=True)
class UserObject:
    """One usable part: its URDF (written for a mesh), scale range, and optional density and friction."""

    name: str
    urdf: str
    scale: tuple[float, float]
    extents_m: tuple[float, float, float]   # sorted oriented extents at scale 1
    volume_m3: float                        # the solid's volume at scale 1 (module doc)
    density: float | None = None
    friction: float | None = None


@dataclass(frozen=True)
class UserObjectSet:
    folder: str
    objects: tuple[UserObject, ...]
    refused: tuple[str, ...]                # "file: reason"


def _read_meta(folder: Path) -> dict:
    path = folder / META_FILE
    if not path.is_file():
        return {}
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    try:
        return tomllib.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise ConfigError(f"{path}: not valid TOML ({err}); fix the file or remove it") from None


def _scale_range(v, where: str) -> tuple[float, float]:
    lo, hi = (v, v) if isinstance(v, (int, float)) else tuple(v) if len(v) == 2 else (None, None)
    if lo is None or not (0 < float(lo) <= float(hi)):
        raise ConfigError(f"{where}: scale must be a positive number or [low, high] with 0 < low <= high")
    return float(lo), float(hi)


def _positive(v, key: str, where: str) -> float | None:
    if v is None:
        return None
    if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
        raise ConfigError(f"{where}: {key} must be a positive number, got {v!r}")
    return float(v)


def _urdf_collision_mesh(urdf: Path):
    text = urdf.read_text()
    m = re.search(r"<collision>.*?filename=\"([^\"]+)\"", text, re.S)
    if m is None:
        raise ValueError("no collision mesh in the URDF")
    s = re.search(r"<collision>.*?scale=\"([^\"]+)\"", text, re.S)
    scale = np.array([float(v) for v in s.group(1).split()]) if s else np.ones(3)
    return _load_mesh(urdf.parent / m.group(1)), scale


def _load_mesh(path: Path):
    import trimesh

    mesh = trimesh.load(path, force="mesh")
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.vertices) < 4:
        raise ValueError("no triangles in the file")
    return mesh


#: V-HACD's voxel resolution for a concave mesh's decomposition (pybullet's default is 100 000: a tube's 24 mm
#: bore came out a third filled).
VHACD_RESOLUTION = 400_000


def _cache_dir() -> Path:
    """Where the decompositions are kept: ``$BINPICK_CACHE_DIR/collision``, else ``$XDG_CACHE_HOME``'s (or
    ``~/.cache``'s) ``binpick/collision``."""
    if os.environ.get("BINPICK_CACHE_DIR"):
        return Path(os.environ["BINPICK_CACHE_DIR"]) / "collision"
    root = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(root) / "binpick" / "collision"


def collision_pieces(mesh_path: Path) -> Path:
    """An OBJ of convex pieces (one ``o`` group each, which pybullet collides as a compound) approximating the
    concave mesh in ``mesh_path``: pybullet's V-HACD at :data:`VHACD_RESOLUTION`, made once per file content and
    kept in :func:`_cache_dir`."""
    import pybullet
    import trimesh

    data = mesh_path.read_bytes()
    key = hashlib.sha256(data + mesh_path.suffix.lower().encode() + str(VHACD_RESOLUTION).encode()).hexdigest()[:20]
    cache = _cache_dir()
    out = cache / f"{key}.obj"
    if out.is_file():
        return out
    cache.mkdir(parents=True, exist_ok=True)
    print(f"{mesh_path.name}: concave, decomposing it into convex pieces for the simulator's collisions (once: "
          f"kept in {cache})", file=sys.stderr)
    with tempfile.TemporaryDirectory(prefix="binpick-vhacd-") as tmp:
        src, dst, log = Path(tmp) / "in.obj", Path(tmp) / "out.obj", Path(tmp) / "vhacd.log"
        trimesh.load(mesh_path, force="mesh").export(src)
        # V-HACD reports its progress on the process's stdout: keep it off the user's terminal.
        saved = os.dup(1)
        try:
            with open(os.devnull, "w") as null:
                os.dup2(null.fileno(), 1)
                pybullet.vhacd(str(src), str(dst), str(log), resolution=VHACD_RESOLUTION)
        finally:
            os.dup2(saved, 1)
            os.close(saved)
        text = dst.read_text() if dst.is_file() else ""
        if "\no " not in "\n" + text:
            raise ValueError("the convex decomposition of the concave mesh failed")
        part = cache / f"{key}.{os.getpid()}.tmp"
        part.write_text(text)
        part.replace(out)   # atomic: workers that decompose the same file at once do not read a half-written one
    return out


def _pieces_mass(obj: Path) -> tuple[float, np.ndarray]:
    """The summed volume and the centre of mass (uniform density) of the convex pieces of an OBJ written by
    :func:`collision_pieces` (its units)."""
    import trimesh

    vols, centres, verts = [], [], []
    for line in [*obj.read_text().splitlines(), "o end"]:
        if line.startswith("o ") and len(verts) >= 4:
            hull = trimesh.Trimesh(np.array(verts)).convex_hull
            vols.append(float(hull.volume))
            centres.append(np.asarray(hull.center_mass, dtype=float))
        if line.startswith("o "):
            verts = []
        elif line.startswith("v "):
            verts.append([float(v) for v in line.split()[1:4]])
    vol = float(np.sum(vols))
    return vol, np.average(np.array(centres), axis=0, weights=vols)


#: A watertight mesh whose volume is below this fraction of its convex hull's is concave.
CONVEX_VOLUME_RATIO = 0.98


def _solid_mass(mesh) -> tuple[float, np.ndarray] | None:
    """The volume enclosed by ``mesh`` (wound outward: :func:`_wound_outward`) and its centre of mass at uniform
    density (its units), or None when it is not watertight (then it says nothing)."""
    vol = abs(float(mesh.volume))
    return (vol, np.asarray(mesh.center_mass, dtype=float)) if mesh.is_watertight and vol > 0 else None


def _wound_outward(mesh_path: Path, mesh, out_dir: Path, name: str):
    """The mesh of ``mesh_path`` wound outward, and the file the simulator loads for it: that file, or, where its
    triangles are not all wound to face outward (an STL exported inside out, or with faces flipped), a copy in
    ``out_dir`` that is.
    pybullet's renderer draws a triangle only from the side its winding makes the front, so a part wound inside
    out shows the camera its far faces from within (a wedge lying on its base looked like its own floor), while
    its collision shape, made from the vertices alone, is right: the depth image and the physics disagree. The
    copy is an STL (an OBJ's colours are not kept; the planners use the depth image)."""
    import trimesh

    fixed = mesh.copy()
    trimesh.repair.fix_normals(fixed)
    if np.array_equal(np.asarray(fixed.faces), np.asarray(mesh.faces)):
        return fixed, mesh_path
    out = out_dir / f"{name}.stl"
    fixed.export(out)
    print(f"{mesh_path.name}: some of its triangles face inward (wound inside out); the simulator renders a copy "
          f"wound outward (export the part with outward normals to silence this)", file=sys.stderr)
    return fixed, out


def _mesh_urdf(mesh_path: Path, out_dir: Path, name: str, centre_of_mass: np.ndarray,
               collision: Path | None = None) -> Path:
    """A one-link URDF with the mesh as visual geometry and ``collision`` (the mesh itself when None) as collision
    geometry, both placed so that the link's frame is the part's ``centre_of_mass`` (mesh units; pybullet scales
    the offsets with the body). A CAD file's origin is wherever its author put it (a corner, a datum of the
    assembly), and pybullet puts the centre of mass at the link's inertial frame: left at the file's origin, a
    wedge modelled from its corner balances on that corner. An inertial frame offset from the link would give
    the same physics, but pybullet's ray test then misses much of the body (two thirds of a pyramid modelled from
    its corner), and the benchmark's oracle finds an attempt's target and its extent by rays; so the link itself
    is put at the centre. The inertia pybullet computes from the collision shape and the mass set later."""
    urdf = out_dir / f"{name}.urdf"
    back = " ".join(f"{-float(v):.9g}" for v in centre_of_mass)

    def geo(path: Path) -> str:
        return (f'<origin rpy="0 0 0" xyz="{back}"/>'
                f'<geometry><mesh filename="{path.resolve()}" scale="1 1 1"/></geometry>')

    urdf.write_text(
        f'<?xml version="1.0"?>\n<robot name="{name}"><link name="base">'
        '<inertial><origin rpy="0 0 0" xyz="0 0 0"/><mass value="0.1"/>'
        '<inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/>'
        f'</inertial><visual>{geo(mesh_path)}</visual><collision>{geo(collision or mesh_path)}</collision>'
        '</link></robot>\n')
    return urdf


@functools.lru_cache(maxsize=8)
def load_objects_dir(folder: str, max_width: float) -> UserObjectSet:
    """The usable parts of ``folder`` for a gripper opening ``max_width`` (m); raises :class:`ConfigError`
    when the folder is missing, its ``objects.toml`` is bad, or no part is usable (the reasons listed)."""
    root = Path(folder).expanduser()
    if not root.is_dir():
        raise ConfigError(f"objects folder {root} does not exist; give a folder of STL/OBJ/PLY meshes or URDFs")
    meta = _read_meta(root)
    per_file = meta.get("files", {}) if isinstance(meta.get("files", {}), dict) else {}
    files = sorted(p for p in root.iterdir() if p.suffix.lower() in (*MESH_SUFFIXES, ".urdf"))
    if not files:
        raise ConfigError(f"objects folder {root} holds no .stl, .obj, .ply or .urdf file")
    out_dir = Path(tempfile.mkdtemp(prefix="binpick-parts-"))
    objects, refused = [], []
    for path in files:
        where = f"{root / META_FILE}: files.{path.name!r}" if path.name in per_file else f"{root / META_FILE}"
        opts = {k: meta[k] for k in ("scale", "density", "friction") if k in meta}
        opts.update(per_file.get(path.name, {}))
        scale = _scale_range(opts.get("scale", 1.0), where)
        density = _positive(opts.get("density"), "density", where)
        friction = _positive(opts.get("friction"), "friction", where)
        name = re.sub(r"[^A-Za-z0-9_-]", "_", path.stem)
        try:
            import trimesh

            if path.suffix.lower() == ".urdf":
                mesh, mscale = _urdf_collision_mesh(path)
                vertices = np.asarray(mesh.vertices) * mscale
            else:
                mesh = _load_mesh(path)
                vertices = np.asarray(mesh.vertices)
            if not np.all(np.isfinite(vertices)):
                raise ValueError("non-finite vertices")
            hull = trimesh.Trimesh(vertices, process=False).convex_hull
            ext = np.sort(np.asarray(hull.bounding_box_oriented.primitive.extents, dtype=float))
            volume = float(hull.volume)
            if path.suffix.lower() == ".urdf":
                urdf = path.resolve()
            else:
                # Concave: a watertight mesh filling less than CONVEX_VOLUME_RATIO of its hull, or one that is not
                # watertight (its decomposition then comes out close to its hull where it is convex after all).
                outward, sim_mesh = _wound_outward(path, mesh, out_dir, name)
                solid = _solid_mass(outward)
                if solid is not None and solid[0] >= CONVEX_VOLUME_RATIO * volume:
                    volume, com = solid
                    urdf = _mesh_urdf(sim_mesh, out_dir, name, com)
                else:
                    pieces = collision_pieces(sim_mesh)
                    volume, com = solid if solid is not None else _pieces_mass(pieces)
                    urdf = _mesh_urdf(sim_mesh, out_dir, name, com, collision=pieces)
        except Exception as err:  # noqa: BLE001 - any unreadable file is refused with its reason, not a crash
            refused.append(f"{path.name}: does not load ({type(err).__name__}: {err})")
            continue
        bad = [s for s in scale if not extents_fit(ext, s, max_width)]
        if bad:
            e = ext * bad[0] * 1000
            hint = " (a mesh in mm needs scale = 0.001)" if ext[2] * scale[1] > 10 else ""
            refused.append(f"{path.name}: does not fit the gripper at scale {bad[0]:g}: extents "
                           f"{e[0]:.0f} x {e[1]:.0f} x {e[2]:.0f} mm; needs >= 20 mm thick, middle <= "
                           f"{0.8 * max_width * 1000:.0f} mm, longest <= 160 mm{hint}")
            continue
        objects.append(UserObject(name, str(urdf), scale, tuple(float(v) for v in ext), volume, density, friction))
    if not objects:
        raise ConfigError(f"no usable part in {root}:\n  " + "\n  ".join(refused))
    return UserObjectSet(str(root), tuple(objects), tuple(refused))
