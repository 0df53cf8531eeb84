"""The commands let torch's waiting OpenMP threads sleep (perception/cpu.py): set before torch loads, never over
a setting the environment already has."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

PROBE = """
import os, sys
from perception.cpu import passive_openmp_waits
print(passive_openmp_waits(), os.environ.get("OMP_WAIT_POLICY"), "torch" in sys.modules)
"""


def _run(code: str, **env: str) -> str:
    full = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    full.update(env, PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=full, cwd=ROOT,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip().splitlines()[-1]


def test_passive_waits_are_set_before_torch_loads():
    assert _run(PROBE) == "True PASSIVE False"


def test_a_policy_already_in_the_environment_wins():
    assert _run(PROBE, OMP_WAIT_POLICY="ACTIVE") == "False ACTIVE False"


def test_too_late_once_torch_is_imported():
    assert _run("import torch\n" + PROBE) == "False None True"


def test_the_cell_command_sets_it_before_torch_loads():
    # --show-tree builds the tree without devices or planner, after main() has set the policy.
    code = ("import os, sys\nfrom cell import run\nassert 'torch' not in sys.modules\n"
            "run.main(['--show-tree'])\nprint(os.environ.get('OMP_WAIT_POLICY'))")
    assert _run(code) == "PASSIVE"
