"""``python -m cell.config_doc``: the configuration reference (``docs/config.md``) from the config models.

Every field of :class:`cell.config.CellConfig`, section by section, with its default and its description; a
test keeps ``docs/config.md`` equal to this command's output (``python -m cell.config_doc > docs/config.md``).
"""

from __future__ import annotations

import sys

from pydantic import BaseModel

from cell.config import CellConfig

HEADER = """# Configuration reference

Every field of the cell's TOML config (`--config FILE`), with its default and meaning; every field is
optional. `cell.example.toml` and `cell.real.example.toml` show the ones an integrator sets most.
Check a file with `python -m cell.run --config cell.toml --dry-run` (connects to every device, moves
nothing). Bad values stop the command at start with a message naming the field.

Paths (`perception.pga_model`, `perception.contact_model`, `logging.directory`, `sim.objects_dir`) given in a
config file are relative to that file, wherever the command is started; their defaults are the shipped weights,
`logs/` and the built-in objects.

Every command that reads a config (`cell.run`, `cell.soak`, `cell.calibrate`, `sim_backend.bench`,
`sim_backend.datagen`) also takes `--set SECTION.FIELD=VALUE` (repeatable) for any field below, applied after
the file and before the command's own flags: `--set sim.physics_hz=960 --set cycle.max_cycles=3
--set gripper.model=robotiq_2f85`. The value is TOML (`960`, `true`, `"text"` or a bare word,
`[0.7, 0.0, 0.45]`); a nested table's field is `robot.calibration.delta_a=[...]`. An unknown field or a bad
value stops the command (exit 2) naming the field.

This page is made by `python -m cell.config_doc > docs/config.md`.
"""


def _value(v) -> str:
    if isinstance(v, BaseModel):
        return "(section)"
    if isinstance(v, tuple):
        v = list(v)
    return f"`{v!r}`"


def _table(model: BaseModel) -> list[str]:
    rows = ["| field | default | meaning |", "|---|---|---|"]
    for name, field in type(model).model_fields.items():
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            continue
        text = (field.description or "").replace("|", "\\|").replace("\n", " ")
        rows.append(f"| `{name}` | {_value(value)} | {text} |")
    return rows


def reference() -> str:
    cfg = CellConfig()
    out = [HEADER, "## (top level)", "", *_table(cfg)]
    for name in CellConfig.model_fields:
        sub = getattr(cfg, name)
        if not isinstance(sub, BaseModel):
            continue
        out += ["", f"## [{name}]", "", *_table(sub)]
        for inner, field in type(sub).model_fields.items():  # nested tables, e.g. [robot.calibration]
            v = getattr(sub, inner)
            if isinstance(v, BaseModel):
                out += ["", f"## [{name}.{inner}]", "", *_table(v)]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    sys.stdout.write(reference())
    return 0


if __name__ == "__main__":
    sys.exit(main())
