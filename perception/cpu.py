"""How the networks' CPU threads wait for work: torch runs its operators on OpenMP threads, and an OpenMP thread
that has finished its share of one operator spins (keeps its core busy) for a while before it sleeps. On a
machine whose cores are shared with other programs those spinning threads take the cores the other threads need
(the cell's own included), and a plan on two threads can take several times as long as on a quiet machine. :func:`passive_openmp_waits` lets them sleep at once instead: the same threads split the
same work the same way, so every network output is the same, bit for bit.

This module imports no torch: its function must run before torch is first imported (the OpenMP runtime reads its
settings once, when it loads), so the commands that plan call it first thing: ``cell.run``, ``cell.soak``,
``cell.measure``, ``sim_backend.bench`` and ``sim_backend.latency``.
"""

from __future__ import annotations

import os
import sys

#: The OpenMP setting the commands give the environment (``OMP_WAIT_POLICY``), unless it already has one.
WAIT_POLICY = "PASSIVE"


def passive_openmp_waits() -> bool:
    """Set ``OMP_WAIT_POLICY=PASSIVE`` for the OpenMP runtime torch will load, unless the environment already sets
    ``OMP_WAIT_POLICY`` (that setting wins). Returns whether the policy in force is passive; once torch is
    imported the runtime has read its settings and nothing changes any more."""
    if "torch" not in sys.modules:
        os.environ.setdefault("OMP_WAIT_POLICY", WAIT_POLICY)
    return os.environ.get("OMP_WAIT_POLICY", "").strip().upper() == WAIT_POLICY
