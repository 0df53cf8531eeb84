"""Synthetic clouds for the planning tests."""

from __future__ import annotations

import numpy as np


def box_surface(lo, hi, step: float = 0.004) -> np.ndarray:
    """Points on the faces of an axis-aligned box (what a camera-and-sides cloud of it would hold), float32."""
    axes = [np.arange(a, b + 1e-9, step) for a, b in zip(lo, hi)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    P = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    on_face = np.zeros(len(P), dtype=bool)
    for d in range(3):
        on_face |= np.isclose(P[:, d], lo[d]) | np.isclose(P[:, d], axes[d][-1])
    return P[on_face].astype(np.float32)
