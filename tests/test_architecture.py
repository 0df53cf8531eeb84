"""The import floors of docs/architecture.md, read from the source with ``ast``: every import of a project module
(top-level or inside a function) goes to a floor the importing module may use, the two backends never import
each other, no module imports another's ``_private`` names, and no two modules import each other.
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("cell", "behaviours", "perception", "planning", "sim_backend")

GROUND, LIBRARIES, BACKENDS, TREE, COMMANDS = "ground floor", "perception/planning", "backends", "tree", "commands"
FLOORS = (GROUND, LIBRARIES, BACKENDS, TREE, COMMANDS)

#: Shared vocabulary: types, config schema, errors, device interfaces and their registry, the robot's kinematic
#: model, the command line's style. The packages ``cell`` and ``planning`` themselves (their ``__init__``) run whenever one of these
#: is imported, so they are here too.
GROUND_FLOOR = frozenset({
    "cell", "cell.types", "cell.config", "cell.errors", "cell.interfaces", "cell.devices", "cell.metrics", "cell.cli_style",
    "planning", "planning.robot_models", "planning.kinematics",
})
#: Libraries of ``cell/`` that sit with perception and planning: the arm's safety wrapper (the fault injector
#: checks for it) and the hand-eye solve (the sim's ChArUco board uses its board spec).
CELL_LIBRARIES = frozenset({"cell.safety", "cell.handeye"})
#: The commands, and the services only commands use (recorder, live view, console, backend factory ...).
COMMAND_MODULES = frozenset({
    "cell.calibrate", "cell.cli", "cell.config_doc", "cell.console", "cell.dryrun", "cell.factory", "cell.live",
    "cell.live_bench", "cell.live_client", "cell.logs", "cell.mcap_read", "cell.measure", "cell.operator",
    "cell.postmortem", "cell.recorder", "cell.recovery", "cell.run", "cell.soak", "cell.tree_log",
    "sim_backend.bench", "sim_backend.datagen", "sim_backend.datagen_bench", "sim_backend.datagen_outcomes",
    "sim_backend.datagen_pictures", "sim_backend.latency", "sim_backend.recording",
})
#: Which floors each floor may import (its own included).
MAY_IMPORT = {
    GROUND: {GROUND},
    LIBRARIES: {GROUND, LIBRARIES},
    BACKENDS: {GROUND, LIBRARIES, BACKENDS},
    TREE: {GROUND, LIBRARIES, TREE},
    COMMANDS: {GROUND, LIBRARIES, BACKENDS, TREE, COMMANDS},
}
#: The two backends; neither imports the other.
BACKEND_FAMILIES = ("sim_backend", "cell.real")

#: Exceptions to the rules: (importing file, what it imports, the rule it breaks). None today; an entry must say
#: why it cannot be fixed.
PENDING: set[tuple[str, str, str]] = set()


@dataclass(frozen=True)
class Import:
    file: str          # path relative to the repository root
    line: int
    source: str        # the importing module
    target: str        # the imported project module
    names: tuple[str, ...]  # names taken from it (``from target import names``); () for ``import target``


def _module_name(root: Path, path: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def project_files(root: Path) -> dict[str, Path]:
    """Module name -> file, for every ``.py`` file of the project's packages under ``root``."""
    files = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            files[_module_name(root, path)] = path
    return files


def floor_of(module: str) -> str:
    if module in GROUND_FLOOR:
        return GROUND
    if module in COMMAND_MODULES or any(module.startswith(m + ".") for m in COMMAND_MODULES):
        return COMMANDS   # a command's package (cell.recorder, cell.postmortem) with all its modules
    if module in CELL_LIBRARIES or module.split(".")[0] in ("perception", "planning"):
        return LIBRARIES
    if any(module == fam or module.startswith(fam + ".") for fam in BACKEND_FAMILIES):
        return BACKENDS
    if module.split(".")[0] == "behaviours":
        return TREE
    raise AssertionError(f"{module} is on no floor: add it to GROUND_FLOOR, CELL_LIBRARIES or COMMAND_MODULES in "
                         "tests/test_architecture.py and to docs/architecture.md")


def _family(module: str) -> str | None:
    return next((fam for fam in BACKEND_FAMILIES if module == fam or module.startswith(fam + ".")), None)


def _resolve(source: str, is_package: bool, node: ast.ImportFrom) -> str:
    """The absolute module name of ``from X import ...`` (relative ``from . import`` included)."""
    if not node.level:
        return node.module or ""
    base = source.split(".") if is_package else source.split(".")[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(root: Path, module: str, path: Path,
               modules: frozenset[str]) -> tuple[list[Import], dict[str, str], ast.Module]:
    """Every import of a project module in ``path``, wherever it stands (module level or in a function), the names
    those imports bind to project modules (``alias -> module``) and the parsed file."""
    tree = ast.parse(path.read_text(), filename=str(path))
    rel = path.relative_to(root).as_posix()
    out: list[Import] = []
    bound: dict[str, str] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name not in modules:
                    continue
                out.append(Import(rel, node.lineno, module, a.name, ()))
                if a.asname:
                    bound[a.asname] = a.name
                else:
                    bound[a.name.split(".")[0]] = a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(module, path.name == "__init__.py", node)
            if base not in modules:
                continue
            plain = []
            for a in node.names:
                if f"{base}.{a.name}" in modules:  # ``from package import module``
                    out.append(Import(rel, node.lineno, module, f"{base}.{a.name}", ()))
                    bound[a.asname or a.name] = f"{base}.{a.name}"
                else:
                    plain.append(a.name)
            if plain:
                out.append(Import(rel, node.lineno, module, base, tuple(plain)))
    return out, bound, tree


def _private_attribute_uses(tree: ast.Module, bound: dict[str, str], modules: frozenset[str]) -> list[tuple[int, str]]:
    """``(line, 'module._name')`` for each ``alias._name`` (or ``package.module._name``) where ``alias`` is bound
    to a project module by an import."""
    uses = []
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Attribute) and _is_private(node.attr)):
            continue
        chain, value = [], node.value
        while isinstance(value, ast.Attribute):
            chain.insert(0, value.attr)
            value = value.value
        if isinstance(value, ast.Name) and value.id in bound:
            dotted = ".".join([bound[value.id], *chain])
            if dotted in modules:
                uses.append((node.lineno, f"{dotted}.{node.attr}"))
    return uses


def _is_private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _with_packages(target: str, modules: frozenset[str]) -> list[str]:
    """``a.b.c``, and the packages an import of it runs first (``a``, ``a.b``) that are on another floor."""
    parts = target.split(".")
    packages = [m for m in (".".join(parts[:i]) for i in range(1, len(parts))) if m in modules]
    return [target] + [m for m in packages if floor_of(m) != floor_of(target)]


@dataclass(frozen=True)
class Violation:
    file: str
    line: int
    what: str   # the imported module or name
    rule: str   # "floors: ...", "no private names" or "no import cycles"

    @property
    def key(self) -> tuple[str, str, str]:
        """What ``PENDING`` lists: (file, what, the rule's name)."""
        return self.file, self.what, self.rule.split(":")[0]

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.what} ({self.rule})"


def find_violations(root: Path = ROOT) -> list[Violation]:
    """Every import under ``root`` against the floors, the private-name rule and the no-cycle rule."""
    files = project_files(root)
    modules = frozenset(files)
    found: list[Violation] = []
    edges: dict[tuple[str, str], Import] = {}
    for module, path in files.items():
        imports, bound, tree = imports_of(root, module, path, modules)
        src_floor = floor_of(module)
        for imp in imports:
            if imp.target != module:
                edges.setdefault((module, imp.target), imp)
            for target in _with_packages(imp.target, modules):
                tgt_floor = floor_of(target)
                if tgt_floor not in MAY_IMPORT[src_floor]:
                    allowed = ", ".join(f for f in FLOORS if f in MAY_IMPORT[src_floor])
                    found.append(Violation(imp.file, imp.line, target, f"floors: {module} ({src_floor}) may import "
                                                                       f"only {allowed}, not {tgt_floor}"))
                elif src_floor == BACKENDS == tgt_floor and _family(module) != _family(target):
                    found.append(Violation(imp.file, imp.line, target,
                                           f"floors: backend {_family(module)} imports backend {_family(target)}"))
            found += [Violation(imp.file, imp.line, f"{imp.target}.{name}", "no private names")
                      for name in imp.names if _is_private(name) and imp.target != module]
        found += [Violation(path.relative_to(root).as_posix(), line, dotted, "no private names")
                  for line, dotted in _private_attribute_uses(tree, bound, modules)
                  if dotted.rsplit(".", 1)[0] != module]
    found += [Violation(imp.file, imp.line, b, "no import cycles") for (a, b), imp in edges.items() if (b, a) in edges]
    return found


def test_every_project_module_is_on_a_floor():
    modules = project_files(ROOT)
    assert len(modules) > 50, f"only {len(modules)} modules under {ROOT}; is ROOT the repository root?"
    for module in modules:
        floor_of(module)  # raises naming a module on no floor
    for listed in sorted(GROUND_FLOOR | CELL_LIBRARIES | COMMAND_MODULES):
        assert listed in modules, f"{listed} is listed in tests/test_architecture.py but does not exist; remove it"


def test_imports_keep_to_the_floors_no_private_names_no_cycles():
    found = find_violations()
    unexplained = [v for v in found if v.key not in PENDING]
    assert not unexplained, "imports against docs/architecture.md:\n" + "\n".join(map(str, unexplained))
    stale = PENDING - {v.key for v in found}
    assert not stale, f"PENDING lists exceptions that no longer happen; remove them: {sorted(stale)}"


@pytest.mark.parametrize("files, expected", [
    ({"cell/__init__.py": "", "cell/types.py": "def f():\n    from perception import cloud\n",
      "perception/__init__.py": "", "perception/cloud.py": ""},
     "cell/types.py:2: perception.cloud (floors: cell.types (ground floor) may import only ground floor, "
     "not perception/planning)"),
    ({"cell/__init__.py": "", "cell/real/__init__.py": "", "cell/real/ur_arm.py": "import sim_backend.world\n",
      "sim_backend/__init__.py": "", "sim_backend/world.py": ""},
     "cell/real/ur_arm.py:1: sim_backend.world (floors: backend cell.real imports backend sim_backend)"),
    ({"behaviours/__init__.py": "", "behaviours/act.py": "from sim_backend.backend import make\n",
      "sim_backend/__init__.py": "", "sim_backend/backend.py": ""},
     "behaviours/act.py:1: sim_backend.backend (floors: behaviours.act (tree) may import only ground floor, "
     "perception/planning, tree, not backends)"),
    ({"planning/__init__.py": "", "planning/grasps.py": "from planning.selection import _rank\n",
      "planning/selection.py": ""},
     "planning/grasps.py:1: planning.selection._rank (no private names)"),
    ({"planning/__init__.py": "", "planning/grasps.py": "from planning import selection\nx = selection._rank\n",
      "planning/selection.py": ""},
     "planning/grasps.py:2: planning.selection._rank (no private names)"),
    ({"cell/__init__.py": "", "cell/cli.py": "import cell.cli_style\ncell.cli_style._PROG = 'x'\n",
      "cell/cli_style.py": ""},
     "cell/cli.py:2: cell.cli_style._PROG (no private names)"),
    ({"planning/__init__.py": "", "planning/grasps.py": "from planning import selection\n",
      "planning/selection.py": "def f():\n    from planning.grasps import g\n"},
     "planning/grasps.py:1: planning.selection (no import cycles)"),
])
def test_the_checker_names_file_line_and_rule(tmp_path, files, expected):
    for rel, text in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    found = [str(v) for v in find_violations(tmp_path)]
    assert expected in found, found
