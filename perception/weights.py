"""Saving and loading the networks' weights, with errors that name the file and how to get or rebuild it.

A weights file is a ``torch.save`` dict: ``format``, ``arch`` ("pgas_net", "o_pointnet" or "grasp_quality"),
``hparams`` (the constructor arguments), ``state_dict`` and ``meta`` (free-form: the model card's numbers).
Loading checks each.
"""

from __future__ import annotations

import io
from pathlib import Path

import torch

from cell.errors import CellError

FORMAT = "binpick-weights/1"
TRAIN_HINT = {
    "pgas_net": "python -m perception.train pga --data DIR --out DIR",
    "o_pointnet": "python -m perception.train contacts --data DIR --out DIR",
    "grasp_quality": "python -m perception.train quality --data DIR --out DIR",
}


class WeightsError(CellError):
    """A weights file is missing, unreadable, or made for another network or configuration."""


def build(arch: str, hparams: dict) -> torch.nn.Module:
    if arch == "pgas_net":
        from perception.pgas_net import PGAsNet

        return PGAsNet(**hparams)
    if arch == "o_pointnet":
        from perception.o_pointnet import OPointNet

        hp = dict(hparams)
        for key in ("radii", "npoints"):
            if key in hp:
                hp[key] = tuple(hp[key])
        return OPointNet(**hp)
    if arch == "grasp_quality":
        from perception.grasp_quality import GraspQualityNet

        hp = dict(hparams)
        if "widths" in hp:
            hp["widths"] = tuple(hp["widths"])
        return GraspQualityNet(**hp)
    raise WeightsError(f"unknown network {arch!r}")


def save_weights(model: torch.nn.Module, arch: str, hparams: dict, path: str | Path, meta: dict | None = None,
                 half: bool = False) -> Path:
    """Write ``model``'s weights atomically (tmp file + rename). ``half`` stores float16 (half the size)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: (v.half() if half and v.is_floating_point() else v).detach().cpu() for k, v in
             model.state_dict().items()}
    buf = io.BytesIO()
    torch.save({"format": FORMAT, "arch": arch, "hparams": hparams, "state_dict": state, "meta": meta or {}}, buf)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(buf.getvalue())
    tmp.replace(path)
    return path


#: The project's root: the shipped weights live under it (perception/models).
ROOT = Path(__file__).resolve().parents[1]


def _restore_hint(path: Path) -> str:
    """How to get a missing/damaged file back: from git only when it is a file of this repository."""
    try:
        rel = path.resolve().relative_to(ROOT)
    except ValueError:
        return ""
    if not (ROOT / ".git").exists():
        return ""
    return f"restore it from the repository (git checkout -- {rel}, in {ROOT}) or "


def load_weights(path: str | Path, arch: str, expect: dict | None = None,
                 device: str | torch.device = "cpu", field: str | None = None) -> tuple[torch.nn.Module, dict]:
    """The network stored in ``path`` in eval mode, and its ``meta``. ``expect``: hparams that must match
    (e.g. the tile size or the width bins the config uses). ``field``: the config field that named the file
    (put in the messages)."""
    path = Path(path)
    hint = f"train one with `{TRAIN_HINT.get(arch, 'python -m perception.train')}` (see its model card)"
    where = f"{field} = {str(path)!r}: " if field else ""
    fix_field = (f"; or point {field} at another file (a relative path in a config file is relative to that "
                 f"file), or delete the field to use the shipped weights" if field else "")
    if not path.is_file():
        raise WeightsError(f"{where}{arch} weights file {path} does not exist: {_restore_hint(path)}{hint}"
                           f"{fix_field}")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch raises many kinds for a bad file; its text is for torch devs
        raise WeightsError(f"{where}{path} is not readable as a weights file (PyTorch cannot load it: "
                           f"{type(err).__name__}); "
                           f"it is another kind of file, or truncated or corrupt. Fix: "
                           f"{_restore_hint(path)}{hint}{fix_field}") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT:
        raise WeightsError(f"{where}{path} is not a binpick weights file (format "
                           f"{blob.get('format') if isinstance(blob, dict) else type(blob).__name__!r}); {hint}"
                           f"{fix_field}")
    if blob.get("arch") != arch:
        raise WeightsError(f"{where}{path} holds {blob.get('arch')!r} weights, but a {arch!r} network was asked "
                           f"for: check {field or 'the model paths in the config'}")
    hparams = dict(blob.get("hparams") or {})
    for key, want in (expect or {}).items():
        have = hparams.get(key)
        if have is not None and (list(have) if isinstance(have, (list, tuple)) else have) != \
                (list(want) if isinstance(want, (list, tuple)) else want):
            raise WeightsError(f"{path} was trained with {key}={have!r} but the configuration uses {want!r}: "
                               f"change the config back or {hint}")
    model = build(arch, hparams)
    try:
        state = {k: v.float() if v.is_floating_point() else v for k, v in blob["state_dict"].items()}
        model.load_state_dict(state)
    except (RuntimeError, KeyError) as err:
        raise WeightsError(f"{path} does not fit the {arch} network of this version ({err}); {hint}") from None
    model.to(device).eval()
    return model, dict(blob.get("meta") or {})
