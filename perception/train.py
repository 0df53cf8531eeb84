"""``python -m perception.train pga|contacts|quality``: train PGAs-Net, O-PointNet or the grasp-quality model on
data sets made by ``python -m sim_backend.datagen``.

Paper defaults: PGAs-Net SGD with momentum 0.9, batch 64, no learning-rate decay (50 epochs in the paper);
O-PointNet Adam 1e-3 (betas 0.9/0.999), batch 8 (26 epochs in the paper). The grasp-quality model
(:mod:`perception.grasp_quality`, not in the paper) learns whether an executed grasp held, from an outcomes data
set, with Adam 1e-3, batch 64. Seeded; a checkpoint is written after every epoch (``OUT/checkpoint.pt``) and a
run started again with the same ``--out`` resumes from it (``--restart`` starts over). CPU by default, the GPU
with ``--device cuda``. At the end ``OUT`` holds the weights (``pgas_net.pt`` / ``o_pointnet.pt`` /
``grasp_quality.pt``), ``model_card.json`` and ``model_card.md``: the exact command, data-set sizes, seed,
epochs, training time and the validation metrics.
"""

from __future__ import annotations

import argparse
import io
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from cell.config import CellConfig
from cell.errors import CellError
from perception.metrics import binary_metrics

ARCH = {"pga": "pgas_net", "contacts": "o_pointnet", "quality": "grasp_quality"}
DEFAULTS = {
    "pga": {"epochs": 50, "batch": 64, "lr": 0.01},
    "contacts": {"epochs": 26, "batch": 8, "lr": 1e-3},
    "quality": {"epochs": 40, "batch": 64, "lr": 1e-3},
}
#: O-PointNet as shipped: lighter than PointNet++'s ScanNet settings so it trains and runs on 2 CPU cores.
CONTACT_HPARAMS = {"in_features": 4, "npoints": [256, 64, 16], "k": 16, "radii": [0.01, 0.025, 0.05]}
#: Largest weight of the rare positive points in the score loss.
MAX_POS_WEIGHT = 30.0


# ------------------------------------------------------------------------------------------------------ data
def _floor_z(manifest: dict) -> float:
    try:
        return float(manifest["config"]["cell"]["bin"]["center"][2])
    except (KeyError, TypeError, IndexError):
        return float(CellConfig().bin.center[2])


def load_pga(directory: str | Path, max_samples: int | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """All tiles ``(N, 1, S, S)`` float32 and labels ``(N,)`` of a PGA data set (shards checked)."""
    from perception.dataset import open_dataset

    ds = open_dataset(directory)
    if ds.kind != "pga":
        raise CellError(f"{directory} holds a {ds.kind!r} data set; PGAs-Net trains on one made by "
                        "`python -m sim_backend.datagen pga`")
    a = ds.arrays("tiles", "label")
    tiles, labels = a["tiles"].astype(np.float32), a["label"].astype(np.float32)
    if max_samples is not None:
        tiles, labels = tiles[:max_samples], labels[:max_samples]
    return tiles[:, None], labels, {"dir": str(directory), "samples": int(len(labels)),
                                    "scenes": ds.manifest.get("scenes"), "positive_fraction": float(labels.mean())}


def load_contacts(directory: str | Path, n_points: int, max_samples: int | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """Features ``(C, n_points, 7)``, point labels ``(C, n_points)`` and width classes of a contacts data set,
    each cloud resampled (farthest points over its real points) and featurised as at run time."""
    from perception.o_pointnet import point_features
    from planning.learned import resample
    from perception.dataset import open_dataset

    ds = open_dataset(directory)
    if ds.kind != "contacts":
        raise CellError(f"{directory} holds a {ds.kind!r} data set; O-PointNet trains on one made by "
                        "`python -m sim_backend.datagen contacts`")
    floor = _floor_z(ds.manifest)
    feats, labels, wcls = [], [], []
    for shard in ds:
        for pts, nrm, lab, wc, mask in zip(shard["points"], shard["normals"], shard["labels"],
                                           shard["width_class"], shard["mask"]):
            real = np.flatnonzero(mask)
            if len(real) < 16:
                continue
            idx = real[resample(n_points, pts[real])]
            feats.append(point_features(pts[idx], nrm[idx], floor))
            labels.append(lab[idx])
            wcls.append(wc[idx])
            if max_samples is not None and len(feats) >= max_samples:
                break
        if max_samples is not None and len(feats) >= max_samples:
            break
    if not feats:
        raise CellError(f"{directory} has no usable clouds")
    f, l, w = np.stack(feats), np.stack(labels).astype(np.float32), np.stack(wcls).astype(np.int64)
    return f, l, w, {"dir": str(directory), "samples": int(len(f)), "scenes": ds.manifest.get("scenes"),
                     "positive_fraction": float(l.mean()), "n_points": n_points, "floor_z": floor}


def _w_max(manifest: dict) -> float:
    try:
        return float(manifest["config"]["cell"]["gripper"]["max_width"])
    except (KeyError, TypeError):
        return float(CellConfig().gripper.max_width)


def load_quality(directory: str | Path, max_samples: int | None = None
                 ) -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray, dict[str, np.ndarray], dict]:
    """``((points (G, N, 3), scalars (G, 3)), held (G,), groups, info)`` of the executed grasps of an outcomes
    data set, as :func:`perception.grasp_quality.grasp_inputs` makes them at run time; ``groups``: the per-grasp
    ``scene_id``, ``perturb_index`` and ``rank`` (for :func:`scene_choice`)."""
    from perception.dataset import open_dataset
    from perception.grasp_quality import inputs_from_local

    ds = open_dataset(directory)
    if ds.kind != "outcomes":
        raise CellError(f"{directory} holds a {ds.kind!r} data set; the grasp-quality model trains on one made by "
                        "`python -m sim_backend.datagen outcomes`")
    a = ds.arrays("executed", "held", "local_points", "local_mask", "width", "approach", "center", "scene_id",
                  "perturb_index", "rank")
    keep = np.flatnonzero(a["executed"].astype(bool))
    if max_samples is not None:
        keep = keep[:max_samples]
    if not len(keep):
        raise CellError(f"{directory} has no executed grasps to learn from")
    pts, sc = inputs_from_local(a["local_points"][keep], a["local_mask"][keep], a["width"][keep],
                                a["approach"][keep], a["center"][keep], _floor_z(ds.manifest), _w_max(ds.manifest))
    y = a["held"][keep].astype(np.float32)
    info = {"dir": str(directory), "samples": int(len(y)), "scenes": ds.manifest.get("scenes"),
            "positive_fraction": float(y.mean()), "not_executed": int(len(a["held"]) - len(keep))}
    groups = {k: a[k][keep] for k in ("scene_id", "perturb_index", "rank")}
    return (pts, sc), y, groups, info


def scene_choice(y: np.ndarray, scores: np.ndarray, groups: dict) -> dict:
    """Per scene, among the planner's own executed grasps (``perturb_index`` 0): how often the grasp the
    selection ranks first held, against the one the model ranks first (scenes with at least two of them)."""
    first, chosen, n = 0, 0, 0
    own = groups["perturb_index"] == 0
    for s in np.unique(groups["scene_id"][own]):
        idx = np.flatnonzero(own & (groups["scene_id"] == s))
        if len(idx) < 2:
            continue
        n += 1
        first += int(y[idx[np.argmin(groups["rank"][idx])]] > 0)
        chosen += int(y[idx[np.argmax(scores[idx])]] > 0)
    return {"scenes": n, "rank0_held": first / n if n else None, "model_choice_held": chosen / n if n else None}


def _rows(x, sel):
    """Rows ``sel`` of a kind's inputs (an array, or a tuple of arrays for the quality model)."""
    return tuple(v[sel] for v in x) if isinstance(x, tuple) else x[sel]


def _tensors(x, dev):
    return tuple(torch.from_numpy(v).to(dev) for v in x) if isinstance(x, tuple) else (torch.from_numpy(x).to(dev),)


# ------------------------------------------------------------------------------------------------------ models
#: The grasp-quality model as shipped (perception/grasp_quality.py).
QUALITY_HPARAMS = {"widths": [32, 64, 128], "head": 64, "dropout": 0.2}


def make_model(kind: str, tile_pixels: int = 32) -> tuple[torch.nn.Module, dict]:
    if kind == "pga":
        from perception.pgas_net import PGAsNet

        hp = {"tile_pixels": tile_pixels}
        return PGAsNet(**hp), hp
    from perception.weights import build

    if kind == "quality":
        hp = dict(QUALITY_HPARAMS)
        return build("grasp_quality", hp), hp

    hp = dict(CONTACT_HPARAMS)
    return build("o_pointnet", hp), hp


def evaluate(kind: str, model: torch.nn.Module, data: tuple, device, batch: int = 256) -> dict:
    """Validation metrics: the classifier's (per tile / per point) and, for contacts, width-class accuracy on
    the positive points."""
    model.eval()
    scores, widths_ok, n_pos = [], 0, 0
    with torch.inference_mode():
        if kind == "pga":
            x, y = data
            for i in range(0, len(x), batch):
                scores.append(torch.sigmoid(model(torch.from_numpy(x[i:i + batch]).to(device))).cpu().numpy())
            m = binary_metrics(y, np.concatenate(scores))
        elif kind == "quality":
            from perception.grasp_quality import roc_auc

            x, y = data[:2]
            for i in range(0, len(y), batch):
                scores.append(torch.sigmoid(model(*_tensors(_rows(x, slice(i, i + batch)), device))).cpu().numpy())
            s = np.concatenate(scores)
            m = binary_metrics(y, s)
            m["roc_auc"] = roc_auc(y, s)
            if len(data) > 2:
                m["scene_choice"] = scene_choice(y, s, data[2])
        else:
            x, y, w = data
            b = max(1, batch // 32)
            for i in range(0, len(x), b):
                s, wl = model(torch.from_numpy(x[i:i + b]).to(device))
                scores.append(torch.sigmoid(s).cpu().numpy())
                pos = y[i:i + b] > 0
                widths_ok += int((wl.argmax(-1).cpu().numpy()[pos] == w[i:i + b][pos]).sum())
                n_pos += int(pos.sum())
            m = binary_metrics(y, np.concatenate(scores))
            m["width_class_accuracy"] = widths_ok / n_pos if n_pos else None
    model.train()
    return m


def _loss(kind: str, model, xb, yb, wb, pos_weight):
    if kind in ("pga", "quality"):
        return F.binary_cross_entropy_with_logits(model(*xb), yb, pos_weight=pos_weight)
    s, wl = model(*xb)
    loss = F.binary_cross_entropy_with_logits(s, yb, pos_weight=pos_weight)
    pos = yb > 0
    if pos.any():
        loss = loss + F.cross_entropy(wl[pos], wb[pos])
    return loss


def _save_atomic(obj, path: Path) -> None:
    buf = io.BytesIO()
    torch.save(obj, buf)
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(buf.getvalue())
    tmp.replace(path)


def train(kind: str, data: str, val: str | None, out: str | Path, epochs: int | None = None,
          batch: int | None = None, lr: float | None = None, seed: int = 0, device: str = "cpu",
          max_samples: int | None = None, restart: bool = False, n_points: int = 1024, argv: list[str] | None = None,
          progress: bool = True, pos_weight: float | None = None) -> dict:
    """Train one network (module doc). ``pos_weight``: the positive class's weight in the score loss; None =
    the data's negative/positive ratio, capped at ``MAX_POS_WEIGHT``."""
    from tqdm import tqdm

    from perception.weights import save_weights

    d = DEFAULTS[kind]
    epochs, batch, lr = epochs or d["epochs"], batch or d["batch"], lr or d["lr"]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    dev = torch.device(device)
    t_load = time.perf_counter()
    if kind == "pga":
        x, y, info = load_pga(data, max_samples)
        val_data = load_pga(val)[:2] if val else None
        tile_pixels = x.shape[-1]
    elif kind == "quality":
        x, y, _, info = load_quality(data, max_samples)
        val_data = load_quality(val)[:3] if val else None
        tile_pixels = 32
    else:
        x, y, w, info = load_contacts(data, n_points, max_samples)
        val_data = load_contacts(val, n_points)[:3] if val else None
        tile_pixels = 32
    val_info = None
    if val:
        val_info = {"dir": val, "samples": int(len(val_data[1]))}
    load_s = time.perf_counter() - t_load
    model, hp = make_model(kind, tile_pixels)
    model.to(dev)
    opt = (torch.optim.SGD(model.parameters(), lr=lr, momentum=0.9) if kind == "pga"
           else torch.optim.Adam(model.parameters(), lr=lr, betas=(0.9, 0.999)))
    pos_frac = float(np.mean(y))
    if pos_weight is not None and not (0 < pos_weight <= MAX_POS_WEIGHT):
        raise CellError(f"--pos-weight must be in (0, {MAX_POS_WEIGHT}], got {pos_weight}")
    auto_weight = min(MAX_POS_WEIGHT, (1 - pos_frac) / max(pos_frac, 1e-6))
    pos_weight = torch.tensor(auto_weight if pos_weight is None else float(pos_weight), device=dev)
    run_key = {"kind": kind, "data": str(data), "samples": int(len(y)), "batch": batch, "lr": lr, "seed": seed,
               "hparams": hp}
    if abs(float(pos_weight) - auto_weight) > 1e-9:  # older checkpoints (automatic weight) keep their key
        run_key["pos_weight"] = round(float(pos_weight), 6)
    ckpt = out / "checkpoint.pt"
    start, history, train_s = 0, [], 0.0
    if ckpt.exists() and not restart:
        state = torch.load(ckpt, map_location=dev, weights_only=False)
        if state.get("run_key") != run_key:
            raise CellError(f"{ckpt} belongs to another training run ({state.get('run_key')}); use --restart or "
                            "another --out")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        start, history, train_s = state["epoch"], state["history"], state["train_s"]
        rng = np.random.default_rng(seed + start)
        torch.manual_seed(seed + start)
        print(f"resuming {kind} training at epoch {start + 1} from {ckpt}")
    n = len(y)
    for epoch in range(start, epochs):
        t0 = time.perf_counter()
        model.train()
        order = rng.permutation(n)
        bar = tqdm(range(0, n, batch), desc=f"epoch {epoch + 1}/{epochs}", disable=not progress, leave=False)
        total = 0.0
        for i in bar:
            sel = order[i:i + batch]
            if len(sel) < 2 and kind == "quality":  # batch norm needs two grasps
                continue
            xb = _tensors(_rows(x, sel), dev)
            yb = torch.from_numpy(y[sel]).to(dev)
            wb = torch.from_numpy(w[sel]).to(dev) if kind == "contacts" else None
            loss = _loss(kind, model, xb, yb, wb, pos_weight)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(sel)
            bar.set_postfix(loss=f"{loss.item():.4f}")
        train_s += time.perf_counter() - t0
        entry = {"epoch": epoch + 1, "loss": total / n, "seconds": round(time.perf_counter() - t0, 2)}
        if val_data is not None:
            m = evaluate(kind, model, val_data, dev)
            entry.update({k: m[k] for k in ("accuracy", "precision", "recall", "f1", "average_precision")})
            if kind == "quality":
                entry["roc_auc"] = m["roc_auc"]
            if kind == "contacts":
                entry["width_class_accuracy"] = m["width_class_accuracy"]
        history.append(entry)
        print("  ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}" for k, v in entry.items()),
              flush=True)
        _save_atomic({"model": model.state_dict(), "opt": opt.state_dict(), "epoch": epoch + 1,
                      "history": history, "train_s": train_s, "run_key": run_key}, ckpt)
    final = evaluate(kind, model, val_data, dev) if val_data is not None else None
    card = {
        "network": ARCH[kind],
        "command": "python -m perception.train " + " ".join(argv if argv is not None else sys.argv[1:]),
        "train_data": info, "val_data": val_info, "seed": seed, "epochs": epochs, "batch": batch, "lr": lr,
        "optimizer": "SGD momentum 0.9" if kind == "pga" else "Adam betas (0.9, 0.999)",
        "pos_weight": float(pos_weight), "hparams": hp, "train_seconds": round(train_s, 1),
        "load_seconds": round(load_s, 1), "device": str(dev), "torch": torch.__version__,
        "machine": f"{platform.machine()}, {torch.get_num_threads()} threads", "val_metrics": final,
        "history": history,
    }
    meta = {"w_max": CellConfig().gripper.max_width, "card": {k: card[k] for k in ("command", "seed", "epochs")}}
    if kind == "contacts":
        meta["n_points"] = n_points
    if kind == "quality":
        from perception.grasp_quality import LOCAL_RADIUS, QUALITY_POINTS

        meta.update(n_points=QUALITY_POINTS, radius=LOCAL_RADIUS)
    weights = save_weights(model, ARCH[kind], hp, out / f"{ARCH[kind]}.pt", meta=meta, half=kind == "pga")
    card["weights"] = weights.name
    card["weights_bytes"] = weights.stat().st_size
    (out / "model_card.json").write_text(json.dumps(card, indent=2, default=float))
    (out / "model_card.md").write_text(model_card_md(card))
    return card


def _fmt(v) -> str:
    return "n/a" if v is None else (f"{v:.4f}" if isinstance(v, float) else str(v))


def model_card_md(card: dict) -> str:
    m = card.get("val_metrics") or {}
    rows = [f"| {k} | {_fmt(m.get(k))} |" for k in ("accuracy", "precision", "recall", "f1", "average_precision",
                                                   "roc_auc", "width_class_accuracy") if k in m]
    sc = m.get("scene_choice")
    if sc:
        rows.append(f"| held, the selection's first grasp of each scene ({sc['scenes']} scenes) | "
                    f"{_fmt(sc['rank0_held'])} |")
        rows.append(f"| held, the model's first choice among the same grasps | {_fmt(sc['model_choice_held'])} |")
    return "\n".join([
        f"# Model card: {card['network']}", "",
        f"- Command: `{card['command']}`",
        f"- Training data: `{card['train_data']['dir']}`: {card['train_data']['samples']} samples from "
        f"{card['train_data'].get('scenes')} scenes, positive fraction {card['train_data']['positive_fraction']:.4f}",
        f"- Validation data: {card['val_data']}",
        f"- Seed {card['seed']}, {card['epochs']} epochs, batch {card['batch']}, lr {card['lr']}, {card['optimizer']}",
        f"- Training time: {card['train_seconds']} s on {card['device']} ({card['machine']}), torch {card['torch']}",
        f"- Weights: `{card.get('weights')}` ({card.get('weights_bytes')} bytes)", "",
        "| metric (validation objects) | value |", "|---|---|", *rows, ""])


def build_parser() -> argparse.ArgumentParser:
    from cell.cli_style import add_quiet, parser

    p = parser("python -m perception.train", __doc__.split(":", 1)[1].strip())
    p.add_argument("kind", choices=("pga", "contacts", "quality"),
                   help="pga: PGAs-Net on depth tiles; contacts: O-PointNet on PGA point clouds; quality: the "
                        "grasp-quality model on executed grasps (an outcomes data set)")
    p.add_argument("--data", required=True, help="training data set (made on training objects)")
    p.add_argument("--val", default=None, help="validation data set (made on validation objects; default: none, "
                                               "no validation metrics)")
    p.add_argument("--out", required=True, help="folder of the weights, checkpoint and model card")
    dflt = {k: ", ".join(f"{kind} {DEFAULTS[kind][k]:g}" for kind in DEFAULTS) for k in ("epochs", "batch", "lr")}
    p.add_argument("--epochs", type=int, default=None, help=f"epochs (default: {dflt['epochs']})")
    p.add_argument("--batch", type=int, default=None, help=f"batch size (default: {dflt['batch']})")
    p.add_argument("--lr", type=float, default=None,
                   help=f"learning rate (default: {dflt['lr']}; pga SGD with momentum 0.9, contacts Adam)")
    p.add_argument("--seed", type=int, default=0, help="seed of the initial weights and the batch order")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu",
                   help="torch device: cpu, cuda, cuda:1 ... (default: cuda when torch sees a GPU, else cpu)")
    p.add_argument("--max-samples", type=int, default=None, help="use at most this many training samples "
                                                                 "(default: all)")
    p.add_argument("--points", type=int, default=1024, help="contacts: points per cloud")
    p.add_argument("--threads", type=int, default=None, help="CPU threads for torch (default: torch's choice)")
    p.add_argument("--restart", action="store_true", help="ignore an existing checkpoint in --out")
    add_quiet(p, "no progress bar", old=("--no-progress",))
    p.add_argument("--pos-weight", type=float, default=None,
                   help=f"weight of positive labels in the score loss (default: negatives/positives, at most "
                        f"{MAX_POS_WEIGHT})")
    return p


def main(argv: list[str] | None = None) -> int:
    from cell.cli_style import check_at_least

    p = build_parser()
    args = p.parse_args(argv)
    check_at_least(p, args, 1, "--epochs", "--batch", "--max-samples", "--points", "--threads")
    if args.lr is not None and args.lr <= 0:
        p.error(f"--lr must be above 0, got {args.lr}")
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        card = train(args.kind, args.data, args.val, args.out, args.epochs, args.batch, args.lr, args.seed,
                     args.device, args.max_samples, args.restart, args.points, argv=argv, progress=not args.quiet,
                     pos_weight=args.pos_weight)
    except CellError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(model_card_md(card))
    return 0


if __name__ == "__main__":
    sys.exit(main())
