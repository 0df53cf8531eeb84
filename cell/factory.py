"""Build a backend from the config's ``backend`` type. SDKs are imported lazily inside their backends, so the
sim runs without hardware SDKs and the real backend never imports pybullet."""

from __future__ import annotations

import numpy as np

from cell.config import CellConfig
from cell.errors import ConfigError
from cell.interfaces import Backend

BACKENDS = ("sim", "real")


def make_backend(cfg: CellConfig, rng: np.random.Generator | None = None) -> Backend:
    """The configured backend with its arm behind the workspace checks of :mod:`cell.safety`."""
    return guard_backend(_make_unchecked(cfg, rng), cfg)


def guard_backend(backend: Backend, cfg: CellConfig) -> Backend:
    """Put ``backend``'s arm behind the workspace checks (once)."""
    from cell.safety import SafeArm, Workspace

    if not isinstance(backend.arm, SafeArm):
        backend.arm = SafeArm(backend.arm, Workspace.from_config(cfg))
    return backend


def _make_unchecked(cfg: CellConfig, rng: np.random.Generator | None) -> Backend:
    kind = cfg.backend
    if kind == "sim":
        from sim_backend.backend import make_sim_backend

        return make_sim_backend(cfg, rng)
    if kind == "real":
        from cell.real import make_real_backend  # the SDKs are imported when the devices connect

        return make_real_backend(cfg)
    raise ConfigError(f"unknown backend {kind!r}; choose one of {', '.join(BACKENDS)}")
