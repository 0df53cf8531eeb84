"""Sharded storage of the synthetic data sets: ``DIR/manifest.json`` and ``DIR/shard-NNNNN.npz``.

**Shards.** One ``.npz`` (zip of ``.npy`` arrays, deflate-compressed) per shard, written atomically: the
bytes are made in memory, hashed (SHA-256), written to ``shard-NNNNN.npz.tmp-PID``, flushed and fsync'ed, then
renamed over the final name (atomic on POSIX) and the directory fsync'ed. A shard also holds ``meta.json``
(an array of UTF-8 bytes): its index, drops, scene ids, the data set's fingerprint, timings, the objects of
every scene.

**Manifest.** JSON, rewritten atomically (same tmp + fsync + rename) after every finished shard. It holds the
configuration and its fingerprint, seeds, the object split, the code version, one entry per finished shard
(file, SHA-256, bytes, drops, counts, class balance, seconds, timings) and the totals (``scenes``,
``samples``, ``positive_fraction``, ``seconds`` ...). A shard counts as finished only when its entry is in the
manifest and the file's SHA-256 matches it; anything else is made again (see :func:`shard_status`).

**Reading.** :func:`open_dataset` validates the manifest; :meth:`Dataset.load` checks a shard's size and
SHA-256 (and zip CRCs) before returning its arrays, and raises :class:`DatasetError` for a corrupted, missing or
half-written shard, never returning partial data. The arrays of each kind are listed in ``PGA_ARRAYS``,
``CONTACT_ARRAYS`` (``sim_backend.datagen`` documents their meaning) and ``OUTCOME_ARRAYS``
(``sim_backend.datagen_outcomes``). :func:`fixed_count` gives a cloud the fixed point count of a sample.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import subprocess
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from cell.errors import CellError, InputError

FORMAT = "binpick-datagen/1"
MANIFEST = "manifest.json"
PGA_ARRAYS = ("tiles", "label", "n_couples", "tile_index", "tile_box", "scene_id")
CONTACT_ARRAYS = ("points", "points_local", "centroid", "normals", "labels", "widths", "width_class", "mask",
                  "n_real", "n_view", "point_object", "pixel", "scene_id", "tile_index", "tile_box",
                  "tile_score", "n_couples")
#: The executed-grasp data set's arrays (``sim_backend/datagen_outcomes.py`` documents each).
OUTCOME_ARRAYS = ("held", "held_after_lift", "executed", "outcome", "reason", "collision", "held_at_close",
                  "oracle_held_after_lift", "close_force_n", "width_at_close_m", "target", "target_mass_kg",
                  "target_friction", "extent_m", "top_above_pads_m", "cycle_sim_s", "contact", "baseline",
                  "approach", "center", "T_base_grasp", "width", "score", "tile_index", "rank", "perturb_index",
                  "perturb_offsets", "local_points", "local_mask", "n_local", "depth_patch", "pixel", "scene_id",
                  "objects_in_bin", "same_frame")
#: The arrays every shard of a kind holds.
KIND_ARRAYS = {"pga": PGA_ARRAYS, "contacts": CONTACT_ARRAYS, "outcomes": OUTCOME_ARRAYS}
#: Scale (m) of ``points_local = (points - centroid) / CLOUD_NORM_SCALE``: half the paper-sized tile side, so
#: a tile's cloud lies within about [-1, 1] in x and y while metric sizes (widths) stay proportional.
CLOUD_NORM_SCALE = 0.07


class DatasetError(CellError):
    """A data set or one of its shards is missing, corrupted, half-written or does not match its manifest."""


def shard_name(index: int) -> str:
    return f"shard-{index:05d}.npz"


def normalise_points(points: np.ndarray, mask: np.ndarray | None = None,
                     scale: float = CLOUD_NORM_SCALE) -> tuple[np.ndarray, np.ndarray]:
    """``(points_local, centroid)``: points (N,3) centred on the centroid of the real points (``mask``) and
    divided by ``scale``. Used the same way for training data and at run time."""
    P = np.asarray(points, dtype=np.float64)
    real = P if mask is None else P[np.asarray(mask, dtype=bool)]
    c = real.mean(axis=0) if len(real) else np.zeros(3)
    return ((P - c) / scale).astype(np.float32), c.astype(np.float32)


# --------------------------------------------------------------------------------------------------------------
# Atomic files


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(str(path), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a reader sees the old file or the whole new one, never a part."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def encode_shard(arrays: dict[str, np.ndarray], meta: dict) -> bytes:
    """The bytes of a shard file: the arrays and ``meta.json``, deflate-compressed."""
    buf = io.BytesIO()
    payload = {k: np.ascontiguousarray(v) for k, v in arrays.items()}
    payload["meta.json"] = np.frombuffer(json.dumps(meta, sort_keys=True).encode(), dtype=np.uint8)
    np.savez_compressed(buf, **payload)
    return buf.getvalue()


def write_shard(directory: Path, index: int, arrays: dict[str, np.ndarray], meta: dict) -> dict:
    """Write shard ``index`` atomically; returns ``{"file", "sha256", "bytes"}``."""
    data = encode_shard(arrays, meta)
    name = shard_name(index)
    atomic_write(Path(directory) / name, data)
    return {"file": name, "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)}


def read_shard_file(path: Path) -> tuple[dict[str, np.ndarray], dict]:
    """Arrays and meta of a shard file; :class:`DatasetError` when it is not a complete, readable shard (zip
    CRCs are checked as every member is read)."""
    path = Path(path)
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
            if bad is not None:
                raise DatasetError(f"shard {path} is corrupted: member {bad} fails its CRC check; delete it and "
                                   "run datagen again on this directory to remake it")
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except DatasetError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as err:
        raise DatasetError(f"shard {path} is unreadable ({type(err).__name__}: {err}); run datagen again on "
                           "this directory to remake it") from None
    try:
        meta = json.loads(bytes(arrays.pop("meta.json")).decode())
    except (KeyError, ValueError) as err:
        raise DatasetError(f"shard {path} has no valid meta.json ({err}); run datagen again to remake it") from None
    return arrays, meta


def fixed_count(points: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(indices (n,), mask (n,))``: farthest-point sampling (fpsample, start at point 0) when there are more
    than ``n`` points, else every point once and then repeats (index ``i % len``); ``mask`` marks first uses."""
    m = int(points.shape[0])
    if m == 0:
        raise InputError("cannot sample a fixed point count from an empty cloud")
    if m > n:
        import fpsample

        idx = np.asarray(fpsample.bucket_fps_kdline_sampling(np.ascontiguousarray(points, dtype=np.float32),
                                                             n, h=5, start_idx=0), dtype=np.int64)
        return idx, np.ones(n, dtype=bool)
    idx = np.arange(n, dtype=np.int64) % m
    return idx, np.arange(n) < m


# --------------------------------------------------------------------------------------------------------------
# Manifest


def git_describe() -> str:
    """``git describe --always --dirty`` of the source tree, or ``"unknown"``."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty", "--tags"], cwd=here, capture_output=True,
                             text=True, timeout=10)
    except (OSError, subprocess.TimeoutExpired):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else "unknown"


def read_manifest(directory: Path) -> dict | None:
    p = Path(directory) / MANIFEST
    if not p.exists():
        return None
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as err:
        raise DatasetError(f"{p} is not valid JSON ({err}); restore it or start the data set in a new directory") \
            from None
    if data.get("format") != FORMAT:
        raise DatasetError(f"{p} is not a {FORMAT} manifest (format {data.get('format')!r})")
    return data


def write_manifest(directory: Path, manifest: dict) -> None:
    atomic_write(Path(directory) / MANIFEST, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())


def shard_status(directory: Path, entry: dict | None, index: int, expected_drops: tuple[int, int],
                 fingerprint: str) -> tuple[str, dict | None]:
    """Whether shard ``index`` is finished: ``("done", entry)``; ``("adopt", entry)`` when its file is complete
    and matches but the manifest lost its entry (a stop between the rename and the manifest update);
    ``("redo", None)`` when missing, half-written, corrupted, or made for other drops / another configuration."""
    path = Path(directory) / shard_name(index)
    if not path.exists():
        return "redo", None
    if entry is not None:
        if tuple(entry.get("drops", ())) != tuple(expected_drops):
            return "redo", None
        if path.stat().st_size == entry.get("bytes") and sha256_file(path) == entry.get("sha256"):
            return "done", entry
        return "redo", None
    try:
        arrays, meta = read_shard_file(path)
    except DatasetError:
        return "redo", None
    if meta.get("fingerprint") != fingerprint or meta.get("index") != index \
            or tuple(meta.get("drops", ())) != tuple(expected_drops) or "summary" not in meta:
        return "redo", None
    entry = dict(meta["summary"])
    entry.update({"file": path.name, "sha256": sha256_file(path), "bytes": path.stat().st_size})
    return "adopt", entry


def remove_stale_tmp(directory: Path) -> list[str]:
    """Delete half-written temporary files (``*.tmp-PID``) left by a stopped run."""
    gone = []
    for p in Path(directory).glob("*.tmp-*"):
        try:
            p.unlink()
            gone.append(p.name)
        except OSError:
            pass
    return gone


# --------------------------------------------------------------------------------------------------------------
# Reader


@dataclass
class Dataset:
    """A finished (or partly finished) data set: ``manifest`` and its shard entries, in index order."""

    directory: Path
    manifest: dict

    @property
    def kind(self) -> str:
        return self.manifest["kind"]

    @property
    def shards(self) -> list[dict]:
        return sorted(self.manifest.get("shards", {}).values(), key=lambda e: e["index"])

    def __len__(self) -> int:
        return len(self.shards)

    def load(self, index: int, verify: bool = True) -> dict[str, np.ndarray]:
        """Arrays of shard ``index`` (its position in :attr:`shards`), checked against the manifest."""
        entry = self.shards[index]
        path = self.directory / entry["file"]
        if not path.exists():
            raise DatasetError(f"shard {path} is missing; run datagen again on {self.directory} to remake it")
        if verify:
            if path.stat().st_size != entry["bytes"] or sha256_file(path) != entry["sha256"]:
                raise DatasetError(f"shard {path} does not match its manifest checksum (corrupted or half-written);"
                                   f" run datagen again on {self.directory} to remake it")
        arrays, meta = read_shard_file(path)
        if meta.get("fingerprint") != self.manifest["fingerprint"]:
            raise DatasetError(f"shard {path} belongs to another configuration than {self.directory / MANIFEST}")
        names = KIND_ARRAYS.get(self.kind, CONTACT_ARRAYS)
        missing = [n for n in names if n not in arrays]
        if missing:
            raise DatasetError(f"shard {path} lacks arrays {missing}; remake it with this version of datagen")
        return arrays

    def meta(self, index: int) -> dict:
        return read_shard_file(self.directory / self.shards[index]["file"])[1]

    def __iter__(self) -> Iterator[dict[str, np.ndarray]]:
        for i in range(len(self)):
            yield self.load(i)

    def arrays(self, *names: str) -> dict[str, np.ndarray]:
        """The named arrays of every shard, concatenated along the sample axis."""
        parts: dict[str, list[np.ndarray]] = {n: [] for n in names}
        for a in self:
            for n in names:
                parts[n].append(a[n])
        return {n: (np.concatenate(v) if v else np.zeros(0)) for n, v in parts.items()}


def open_dataset(directory: Path | str) -> Dataset:
    """Open a data set directory (validates the manifest; shards are checked as they are loaded)."""
    directory = Path(directory)
    m = read_manifest(directory)
    if m is None:
        raise DatasetError(f"{directory} has no {MANIFEST}: not a data set made by sim_backend.datagen")
    for key in ("kind", "fingerprint", "shards", "config"):
        if key not in m:
            raise DatasetError(f"{directory / MANIFEST} lacks {key!r}; it was not written by this datagen")
    return Dataset(directory, m)
