"""``binpick``: one command for everything the cell does; each subcommand runs an existing module's ``main``
with the rest of the command line (``python -m MODULE ...`` keeps working the same).
"""

from __future__ import annotations

import importlib
import sys

from cell import cli_style

#: subcommand -> (module whose main() runs, arguments put first, one line of what it does)
COMMANDS: dict[str, tuple[str, tuple[str, ...], str]] = {
    "sim": ("cell.run", ("--backend", "sim"), "the cell in pybullet (cell.run --backend sim); --show-tree draws "
                                              "the behaviour tree"),
    "run": ("cell.run", (), "the cell, sim or real (--backend real --config cell.toml)"),
    "bench": ("sim_backend.bench", (), "the clutter-removal benchmark in sim, for any planner"),
    "postmortem": ("cell.postmortem", (), "what happened in a run, from its MCAP file"),
    "datagen": ("sim_backend.datagen", (), "make a synthetic data set (PGA tiles, contact clouds or executed-grasp outcomes)"),
    "train": ("perception.train", (), "train PGAs-Net or O-PointNet on a data set"),
    "evaluate": ("perception.evaluate", (), "evaluate trained weights on data sets"),
    "calibrate": ("cell.calibrate", (), "hand-eye calibration of the camera (T_base_camera)"),
    "soak": ("cell.soak", (), "a long unattended sim run with injected faults"),
    "latency": ("sim_backend.latency", (), "planner latency, frame to chosen grasp"),
}


def version() -> str:
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as _v

    try:
        return _v("binpick")
    except PackageNotFoundError:
        return "unknown (not installed: pip install -e .)"


def usage() -> str:
    width = max(len(k) for k in COMMANDS)
    lines = ["usage: binpick [--version] [--help] COMMAND [options]", "",
             "Random bin-picking cell: UR10, parallel gripper, RealSense; pybullet twin, MCAP logs.", "",
             "commands:"]
    lines += [f"  {name:<{width}}  {what}" for name, (_m, _a, what) in COMMANDS.items()]
    lines += ["", "'binpick COMMAND --help' lists a command's options (each with its default). docs/commands.md"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage())
        return 0 if argv else cli_style.EXIT_BAD_INPUT
    if argv[0] in ("-V", "--version"):
        print(f"binpick {version()}")
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"error: unknown command {name!r}; choose one of {', '.join(COMMANDS)}. See 'binpick --help'.",
              file=sys.stderr)
        return cli_style.EXIT_BAD_INPUT
    module, first, _what = COMMANDS[name]
    with cli_style.subcommand(name):
        code = importlib.import_module(module).main([*first, *rest])
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
