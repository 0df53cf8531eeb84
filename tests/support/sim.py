"""A captured frame of a seeded sim scene, for tests that plan on one."""

from __future__ import annotations

from cell.config import CellConfig
from cell.types import RGBDFrame


def sim_frame(cfg: CellConfig) -> RGBDFrame:
    """One capture of the sim camera of ``cfg``'s seeded scene; the world is closed afterwards."""
    from sim_backend.backend import make_sim_backend

    be = make_sim_backend(cfg)
    try:
        return be.camera.capture()
    finally:
        be.world.close()
