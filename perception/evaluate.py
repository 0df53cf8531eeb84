"""``python -m perception.evaluate pga|contacts --weights FILE --data DIR [--data DIR ...] --out DIR``: accuracy,
precision, recall, F1 and average precision of a trained network on data sets (one per object split:
validation objects, never-seen test objects), width-class accuracy for O-PointNet, a confusion matrix and
precision-recall curves as PNG, all written to ``OUT/evaluation.json``.

``python -m perception.evaluate datasize pga|contacts --data TRAIN --val VAL --sizes N1 N2 ... --epochs E
--out DIR`` reproduces the paper's Fig. 7 (right): the same training on growing subsets of the training data,
accuracy on the validation objects against the data-set size (``OUT/datasize.json``, ``OUT/datasize.png``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from cell.errors import CellError
from perception.metrics import pr_curve
from perception.train import ARCH, evaluate, load_contacts, load_pga, train


def _plots(results: dict[str, dict], curves: dict[str, tuple], out: Path, kind: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 1 + len(results), figsize=(4.5 * (1 + len(results)), 4))
    for name, (th, prec, rec) in curves.items():
        ax[0].plot(rec, prec, label=name)
    ax[0].set_xlabel("recall")
    ax[0].set_ylabel("precision")
    ax[0].set_title(f"{ARCH[kind]}: precision-recall")
    ax[0].legend()
    for a, (name, m) in zip(ax[1:], results.items()):
        c = m["confusion"]
        mat = np.array([[c["tn"], c["fp"]], [c["fn"], c["tp"]]])
        a.imshow(mat, cmap="Blues")
        for (i, j), v in np.ndenumerate(mat):
            a.text(j, i, str(v), ha="center", va="center")
        a.set_xticks([0, 1], ["pred 0", "pred 1"])
        a.set_yticks([0, 1], ["true 0", "true 1"])
        a.set_title(f"{name}: confusion at 0.5")
    fig.tight_layout()
    fig.savefig(out / "evaluation.png", dpi=100)
    plt.close(fig)


def evaluate_weights(kind: str, weights: str, data: list[str], out: Path, n_points: int = 1024) -> dict:
    from perception.weights import load_weights

    model, meta = load_weights(weights, ARCH[kind])
    out.mkdir(parents=True, exist_ok=True)
    results, curves = {}, {}
    for d in data:
        name = Path(d).name
        if kind == "pga":
            x, y, info = load_pga(d)
            m = evaluate(kind, model, (x, y), torch.device("cpu"))
            with torch.inference_mode():
                s = torch.sigmoid(model(torch.from_numpy(x))).numpy()
        else:
            x, y, w, info = load_contacts(d, int(meta.get("n_points", n_points)))
            m = evaluate(kind, model, (x, y, w), torch.device("cpu"))
            with torch.inference_mode():
                s = np.concatenate([torch.sigmoid(model(torch.from_numpy(x[i:i + 8]))[0]).numpy()
                                    for i in range(0, len(x), 8)])
        m["data"] = info
        results[name] = m
        curves[name] = pr_curve(y, s)
    _plots(results, curves, out, kind)
    report = {"weights": str(weights), "network": ARCH[kind], "results": results}
    (out / "evaluation.json").write_text(json.dumps(report, indent=2, default=float))
    return report


def datasize(kind: str, data: str, val: str, sizes: list[int], epochs: int, out: Path, seed: int = 0) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    points = []
    for n in sizes:
        card = train(kind, data, val, out / f"size-{n}", epochs=epochs, seed=seed, max_samples=n, progress=False,
                     argv=[kind, "--data", data, "--val", val, "--max-samples", str(n), "--epochs", str(epochs)])
        m = card["val_metrics"]
        points.append({"samples": card["train_data"]["samples"], "accuracy": m["accuracy"],
                       "average_precision": m["average_precision"], "f1": m["f1"]})
        print(f"{card['train_data']['samples']} samples: accuracy {m['accuracy']:.4f}", flush=True)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    ax.plot([p["samples"] for p in points], [100 * p["accuracy"] for p in points], "o-")
    ax.set_xscale("log")
    ax.set_xlabel("training samples")
    ax.set_ylabel("validation accuracy (%)")
    ax.set_title(f"{ARCH[kind]}: accuracy against data-set size")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "datasize.png", dpi=100)
    plt.close(fig)
    report = {"network": ARCH[kind], "epochs": epochs, "seed": seed, "points": points}
    (out / "datasize.json").write_text(json.dumps(report, indent=2, default=float))
    return report


def build_parser() -> argparse.ArgumentParser:
    from cell.cli_style import parser

    p = parser("python -m perception.evaluate", __doc__)
    p.add_argument("kind", choices=("pga", "contacts"), help="pga: PGAs-Net weights; contacts: O-PointNet weights")
    p.add_argument("--weights", required=True, help="the weights file (pgas_net.pt / o_pointnet.pt)")
    p.add_argument("--data", action="append", required=True, help="a data set; give one per object split")
    p.add_argument("--out", type=Path, required=True, help="folder of the report (JSON, Markdown, plots)")
    return p


def datasize_parser() -> argparse.ArgumentParser:
    from cell.cli_style import parser, prog

    p = parser("python -m perception.evaluate datasize",
               "train on growing subsets of --data and report accuracy on --val (the paper's Fig. 7 right)")
    p.prog = prog("python -m perception.evaluate") + " datasize"
    p.add_argument("kind", choices=("pga", "contacts"), help="which network")
    p.add_argument("--data", required=True, help="training data set")
    p.add_argument("--val", required=True, help="validation data set")
    p.add_argument("--sizes", type=int, nargs="+", required=True, help="training-set sizes (samples), e.g. 1000 "
                                                                      "2000 4000")
    p.add_argument("--epochs", type=int, default=10, help="epochs per size")
    p.add_argument("--seed", type=int, default=0, help="seed of the subsets and the initial weights")
    p.add_argument("--out", type=Path, required=True, help="folder of datasize.json and datasize.png")
    return p


def main(argv: list[str] | None = None) -> int:
    from cell.cli_style import check_at_least

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        if argv[:1] == ["datasize"]:
            p = datasize_parser()
            a = p.parse_args(argv[1:])
            check_at_least(p, a, 1, "--epochs")
            if min(a.sizes) < 1:
                p.error(f"--sizes must all be at least 1, got {a.sizes}")
            datasize(a.kind, a.data, a.val, a.sizes, a.epochs, a.out, a.seed)
            return 0
        a = build_parser().parse_args(argv)
        r = evaluate_weights(a.kind, a.weights, a.data, a.out)
    except CellError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for name, m in r["results"].items():
        extra = f", width-class accuracy {m['width_class_accuracy']:.4f}" if m.get("width_class_accuracy") is not None \
            else ""
        fmt = lambda v: "n/a" if v is None else f"{v:.4f}"  # noqa: E731
        print(f"{name}: n={m['n']} accuracy {fmt(m['accuracy'])} precision {fmt(m['precision'])} "
              f"recall {fmt(m['recall'])} F1 {fmt(m['f1'])} AP {fmt(m['average_precision'])}{extra}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
