"""Object splits for the synthetic data sets: by object, never by scene.

Every object model has a name: ``"ru:123"`` for pybullet_data's ``random_urdfs/123`` and ``"hh:duck"`` for one
of pybullet_data's named household models. The split is a pure function of a fixed seed (:data:`SPLIT_SEED`),
so every data set made by this code, on any machine, uses the same objects for training:

- the 1000 random_urdfs ids (less :data:`sim_backend.objects.BROKEN_OBJECTS`) are permuted with
  :data:`SPLIT_SEED` and cut 80 / 10 / 10 % into train / val / test (test ids are held out of training);
- the test split also gets every named household model of :data:`HOUSEHOLD` that exists in the installed
  pybullet_data, each with a scale range that makes it fit the gripper (checked by :func:`household_fits`).

Whether a drawn object fits the gripper at the drawn scale is decided when it is drawn (the run-time filter
:func:`sim_backend.objects.fits_gripper`, cached per process), not here: computing every mesh's oriented
extents up front takes ~15 s. The manifest records this split and, per shard, the models actually used.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cell.errors import ConfigError
from sim_backend.objects import BROKEN_OBJECTS, MAX_LENGTH, MIN_THICKNESS

#: Seed of the permutation that assigns random_urdfs ids to splits. Never change it: data sets made before
#: and after would then share objects between training and test.
SPLIT_SEED = 20_240_617
#: Fractions of random_urdfs ids in train / val / test.
FRACTIONS = (0.8, 0.1, 0.1)
N_RANDOM_URDFS = 1000
SPLITS = ("train", "val", "test")
#: The test split's household models alone (a scene draws from them only; not a split of its own in manifests).
HOUSEHOLD_SPLIT = "household"
#: Fraction of the gripper's maximum opening the middle extent of an object may take (as in fits_gripper).
MIDDLE_EXTENT_FRACTION = 0.8

#: pybullet_data's named household models for the test split: (URDF path in pybullet_data, scale range).
#: The ranges were chosen so the model's collision geometry passes :func:`household_fits` across them
#: (thickness >= 20 mm, middle extent <= 0.8 x 110 mm, length <= 160 mm); a test checks it. Left out: the mug
#: (``objects/mug.urdf``) and the lego brick, whose collision shapes (filled hulls, a plain box) differ from what
#: the camera renders by more than the 5 mm label radius, so their step-2 labels would be wrong; the named
#: soft bodies, robots and furniture.
HOUSEHOLD: dict[str, tuple[str, tuple[float, float]]] = {
    "duck": ("duck_vhacd.urdf", (0.80, 1.00)),
    "teddy": ("teddy_vhacd.urdf", (0.80, 1.00)),
    "jenga": ("jenga/jenga.urdf", (0.70, 1.00)),
    "cube": ("cube_small.urdf", (0.60, 1.40)),
    "ball": ("sphere_small.urdf", (0.50, 1.20)),
    "block": ("block.urdf", (1.15, 1.50)),
    "soccerball": ("soccerball.urdf", (0.05, 0.08)),
}


@dataclass(frozen=True)
class ObjectSpec:
    """One object model that scenes may drop: its name, URDF path relative to pybullet_data, scale range
    (``globalScaling`` drawn uniformly in it) and source (``random_urdfs`` or ``household``)."""

    name: str
    urdf: str
    scale: tuple[float, float]
    source: str

    @property
    def random_index(self) -> int | None:
        return int(self.name[3:]) if self.source == "random_urdfs" else None


@dataclass(frozen=True)
class ObjectSplit:
    train: tuple[ObjectSpec, ...]
    val: tuple[ObjectSpec, ...]
    test: tuple[ObjectSpec, ...]

    def objects(self, split: str) -> tuple[ObjectSpec, ...]:
        """The split's models; ``"household"``: the test split's household models alone."""
        if split == HOUSEHOLD_SPLIT:
            return tuple(o for o in self.test if o.source == "household")
        if split not in SPLITS:
            raise ConfigError(f"unknown object split {split!r}; "
                              f"choose one of {', '.join((*SPLITS, HOUSEHOLD_SPLIT))}")
        return getattr(self, split)

    def names(self, split: str) -> list[str]:
        return [o.name for o in self.objects(split)]

    def to_manifest(self) -> dict:
        """JSON-ready: the seed, the rule, and each split's models with their scale ranges."""
        return {
            "seed": SPLIT_SEED,
            "rule": ("random_urdfs ids permuted with the seed and cut 80/10/10 into train/val/test; test also "
                     "holds pybullet_data's named household models; an object is dropped only where "
                     "sim_backend.objects.fits_gripper (household: household_fits) accepts the drawn scale"),
            "splits": {s: [{"name": o.name, "urdf": o.urdf, "scale": list(o.scale)} for o in self.objects(s)]
                       for s in SPLITS},
            "fingerprint": self.fingerprint(),
        }

    def to_manifest_summary(self, file: str) -> dict:
        """What a data set's manifest keeps of the split: seed, rule, sizes and fingerprint; the full lists go
        to ``file`` beside it (:meth:`to_manifest`), so the manifest stays small."""
        full = self.to_manifest()
        return {"seed": full["seed"], "rule": full["rule"], "fingerprint": full["fingerprint"], "file": file,
                "counts": {s: len(self.objects(s)) for s in SPLITS}}

    def fingerprint(self) -> str:
        data = {s: [(o.name, o.urdf, list(o.scale)) for o in self.objects(s)] for s in SPLITS}
        return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


def random_urdf_assignment(seed: int = SPLIT_SEED) -> dict[str, tuple[int, ...]]:
    """random_urdfs ids (sorted) of each split; broken objects are in none."""
    ids = np.array([i for i in range(N_RANDOM_URDFS) if i not in BROKEN_OBJECTS])
    perm = np.random.default_rng(seed).permutation(ids)
    n_train = int(round(FRACTIONS[0] * len(perm)))
    n_val = int(round(FRACTIONS[1] * len(perm)))
    parts = {"train": perm[:n_train], "val": perm[n_train:n_train + n_val], "test": perm[n_train + n_val:]}
    return {k: tuple(int(i) for i in np.sort(v)) for k, v in parts.items()}


def household_models(data_path: Path) -> dict[str, tuple[str, tuple[float, float]]]:
    """The entries of :data:`HOUSEHOLD` whose URDF exists in this pybullet_data."""
    return {k: v for k, v in HOUSEHOLD.items() if (Path(data_path) / v[0]).is_file()}


def extents_fit(sorted_extents: np.ndarray, scale: float, max_width: float) -> bool:
    """The object filter's rule on sorted unit extents (m): thick enough to close on, middle extent within
    ``0.8 x max_width``, longest within a tile (``MAX_LENGTH``). Same rule as ``objects.fits_gripper``."""
    e = np.asarray(sorted_extents, dtype=float) * scale
    return bool(e[0] >= MIN_THICKNESS and e[1] <= MIDDLE_EXTENT_FRACTION * max_width and e[2] <= MAX_LENGTH)


def household_fits(extents_unit: np.ndarray, scale_range: tuple[float, float], max_width: float) -> bool:
    """True when the model fits the gripper at both ends of its scale range (so everywhere in it)."""
    return all(extents_fit(np.sort(extents_unit), s, max_width) for s in scale_range)


def object_split(data_path: Path | str | None = None, scale_range: tuple[float, float] = (0.55, 0.70)
                 ) -> ObjectSplit:
    """The split of this installation's pybullet_data: random_urdfs with ``scale_range`` (the sim's
    ``object_scale``) and the household models that exist (test only)."""
    if data_path is None:
        import pybullet_data

        data_path = pybullet_data.getDataPath()
    data_path = Path(data_path)
    lo, hi = (float(s) for s in scale_range)
    if not 0 < lo <= hi:
        raise ConfigError(f"object scale range {scale_range} must satisfy 0 < low <= high")
    assign = random_urdf_assignment()
    parts: dict[str, list[ObjectSpec]] = {}
    for split in SPLITS:
        parts[split] = [ObjectSpec(f"ru:{i:03d}", f"random_urdfs/{i:03d}/{i:03d}.urdf", (lo, hi), "random_urdfs")
                        for i in assign[split]]
    for name, (urdf, rng) in sorted(household_models(data_path).items()):
        parts["test"].append(ObjectSpec(f"hh:{name}", urdf, (float(rng[0]), float(rng[1])), "household"))
    return ObjectSplit(*(tuple(parts[s]) for s in SPLITS))


def split_from_manifest(data: dict) -> ObjectSplit:
    """The :class:`ObjectSplit` a manifest recorded."""
    parts = []
    for s in SPLITS:
        parts.append(tuple(ObjectSpec(o["name"], o["urdf"], (float(o["scale"][0]), float(o["scale"][1])),
                                      "household" if o["name"].startswith("hh:") else "random_urdfs")
                           for o in data["splits"][s]))
    return ObjectSplit(*parts)
