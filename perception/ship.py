"""``python -m perception.ship pga|contacts --train DIR --data DIR [--data DIR ...] [--data-command CMD ...]
[--note FILE] [--models DIR]``: make a trained network the shipped one, with its model card.

It copies ``DIR/<network>.pt`` (what ``perception.train`` wrote) to ``perception/models/``, evaluates the copy
on the given data sets (one per object split: validation and never-seen test objects) with
``perception.evaluate``, and writes ``<network>.card.json`` (the training card, the commands that made the data,
the evaluation command and its results) and ``<network>.card.md`` (the same for people, with the accuracy goal
against the test-split score and the ``--note`` text, e.g. why the goal is missed), and the evaluation plot.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from cell.errors import CellError
from perception.train import ARCH

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "perception" / "models"
#: The accuracy goal on held-out objects and the paper's figure, per network.
GOALS = {"pga": (0.97, "~99 %"), "contacts": (0.95, "~98 %")}


def _pct(v) -> str:
    return "n/a" if v is None else f"{100 * v:.1f} %"


def _f(v) -> str:
    return "n/a" if v is None else f"{v:.4f}"


def card_md(card: dict, kind: str, note: str = "") -> str:
    """The human-readable model card of a shipped network."""
    net = card["network"]
    td = card["train_data"]
    lines = [f"# Model card: {net} (`{card['weights']}`)", "",
             f"Architecture: `perception/{net}.py`, hyper-parameters {json.dumps(card['hparams'])}; "
             f"{card['weights_bytes']} bytes.", "", "## How it was made",
             "Data (objects split by object, `sim_backend/splits.py`):"]
    lines += [f"- `{c}`" for c in card.get("data_commands", [])] or ["- (data commands not given)"]
    lines += ["", f"Training: `{card['command']}`",
              f"- {td['samples']} samples from {td.get('scenes')} scenes (positive fraction "
              f"{td['positive_fraction']:.3f}); seed {card['seed']}; {card['epochs']} epochs; batch {card['batch']}; "
              f"lr {card['lr']}, {card['optimizer']}; positive-class weight {card['pos_weight']:.3g}",
              f"- {card['train_seconds']} s of training on {card['device']} ({card['machine']}), "
              f"torch {card['torch']}", "", "## Scores (threshold 0.5)",
              f"Evaluation: `{card['evaluation_command']}`", ""]
    contacts = kind == "contacts"
    head = "| objects | samples | positive fraction | accuracy | precision | recall | F1 | AP |" + \
        (" width-class accuracy |" if contacts else "")
    lines += [head, "|" + "---|" * (9 if contacts else 8)]
    for name, m in card["evaluation"].items():
        row = f"| {name} | {m['n']} | {m['positive_fraction']:.3f} | {_f(m['accuracy'])} | {_f(m['precision'])} | " \
              f"{_f(m['recall'])} | {_f(m['f1'])} | {_f(m['average_precision'])} |"
        if contacts:
            row += f" {_f(m.get('width_class_accuracy'))} |"
        lines.append(row)
    goal, paper = GOALS[kind]
    tests = [m for n, m in card["evaluation"].items() if "test" in n]
    if tests:
        acc = tests[0]["accuracy"]
        verdict = "meets" if acc >= goal else "misses"
        lines += ["", f"On never-seen test objects the accuracy is {_pct(acc)}: it {verdict} the accuracy goal of "
                      f"{goal:.0%} (the paper reports {paper})."]
    if note:
        lines += ["", note.strip()]
    return "\n".join(lines) + "\n"


def ship(kind: str, train_dir: str | Path, data: list[str], data_commands: list[str] | None = None,
         note: str = "", models: str | Path = MODELS) -> dict:
    from perception.evaluate import evaluate_weights

    train_dir, models = Path(train_dir), Path(models)
    net = ARCH[kind]
    src, card_src = train_dir / f"{net}.pt", train_dir / "model_card.json"
    for p in (src, card_src):
        if not p.is_file():
            raise CellError(f"{p} does not exist: train first with `python -m perception.train {kind} --out "
                            f"{train_dir} ...`")
    card = json.loads(card_src.read_text())
    models.mkdir(parents=True, exist_ok=True)
    dst = models / f"{net}.pt"
    tmp = dst.with_suffix(".pt.tmp")
    shutil.copyfile(src, tmp)
    tmp.replace(dst)
    rel = dst.relative_to(ROOT) if dst.is_relative_to(ROOT) else dst
    eval_dir = train_dir / "evaluation"
    report = evaluate_weights(kind, str(dst), list(data), eval_dir)
    shutil.copyfile(eval_dir / "evaluation.png", models / f"{net}.evaluation.png")
    card.update(weights=dst.name, weights_bytes=dst.stat().st_size, data_commands=list(data_commands or []),
                evaluation_command=f"python -m perception.evaluate {kind} --weights {rel} "
                                   + " ".join(f"--data {d}" for d in data) + f" --out {eval_dir}",
                evaluation={name: {k: v for k, v in m.items() if k != "data"} for name, m in report["results"].items()})
    (models / f"{net}.card.json").write_text(json.dumps(card, indent=2, default=float))
    (models / f"{net}.card.md").write_text(card_md(card, kind, note))
    return card


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m perception.ship", description=__doc__.splitlines()[0])
    p.add_argument("kind", choices=("pga", "contacts"))
    p.add_argument("--train", required=True, help="the --out directory of perception.train")
    p.add_argument("--data", action="append", required=True, help="an evaluation data set, one per object split")
    p.add_argument("--data-command", action="append", default=[], help="a command that made the data (repeat)")
    p.add_argument("--note", type=Path, default=None, help="a Markdown file appended to the card")
    p.add_argument("--models", type=Path, default=MODELS)
    a = p.parse_args(argv)
    try:
        card = ship(a.kind, a.train, a.data, a.data_command, a.note.read_text() if a.note else "", a.models)
    except CellError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    for name, m in card["evaluation"].items():
        print(f"{name}: accuracy {_f(m['accuracy'])} precision {_f(m['precision'])} recall {_f(m['recall'])} "
              f"AP {_f(m['average_precision'])}")
    print(f"shipped {a.models / (ARCH[a.kind] + '.pt')} with its model card")
    return 0


if __name__ == "__main__":
    sys.exit(main())
