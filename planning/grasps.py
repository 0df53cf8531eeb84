"""Grasp reconstruction, paper eqs. (1)-(4).

A grasp is ``g = (p, w, a, b)`` (see :class:`cell.types.Grasp` for the pose convention, eqs. 1-2). Step 2 of the
method gives, per positive point, the contact ``p``, the width ``w`` and the baseline ``b`` (the inward surface
normal); the approach ``a`` follows from ``b`` alone (eqs. 3-4): it lies in the vertical plane that contains
``b``, is perpendicular to ``b`` and unit. Of the two unit vectors that satisfy those conditions we take the one
that points down, since the camera and the gripper are above the bin. The paper solves the system with
explicit algebra; its closed form is the world's downward vertical projected onto the plane perpendicular to
``b``::

    a = normalize(-z + (z·b) b)

which is undefined when ``b`` is vertical (then every horizontal vector is perpendicular to ``b`` and none is in
"the" vertical plane of ``b``). Such baselines are rejected; they fail the 60-120 degree rule anyway.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from cell.errors import InputError
from cell.types import Grasp

__all__ = ["VERTICAL_TOL", "approach_from_baseline", "baseline_angle_deg", "grasp_key", "reconstruct",
           "tilted_about_baseline", "tilted_keeping_tips"]

#: A baseline whose horizontal component (after normalising) is shorter than this is "vertical": no approach.
#: sin(angle to z) < 1e-3, i.e. within about 0.057 degrees of +z or -z.
VERTICAL_TOL = 1e-3

_Z = np.array([0.0, 0.0, 1.0])


def _unit_baseline(b: np.ndarray) -> np.ndarray:
    b = np.asarray(b, dtype=float)
    if b.shape != (3,) or not np.all(np.isfinite(b)):
        raise InputError(f"baseline must be a finite 3-vector, got {b!r}")
    n = float(np.linalg.norm(b))
    if n < 1e-12:
        raise InputError("baseline has zero length; pass the contact normal as a non-zero 3-vector")
    return b / n


def approach_from_baseline(b: np.ndarray) -> np.ndarray:
    """Approach ``a`` for baseline ``b`` (eqs. 3-4, closed form): unit, ``a ⊥ b``, ``a`` in the vertical plane
    through ``b``, and pointing down (``a_z < 0``). ``b`` need not be unit (it is normalised first).

    Raises :class:`InputError` when ``b`` is not a finite non-zero 3-vector or is within :data:`VERTICAL_TOL`
    of vertical.
    """
    b = _unit_baseline(b)
    v = -_Z + b[2] * b  # -z projected onto the plane perpendicular to b; |v| = sqrt(1 - b_z^2) = |b_xy|
    n = float(np.linalg.norm(v))
    if n < VERTICAL_TOL:
        raise InputError(
            f"baseline {b.round(6).tolist()} is vertical (within {VERTICAL_TOL:g} rad): no approach direction "
            "lies in its vertical plane; such grasps fail the 60-120 degree baseline rule and must be dropped")
    return v / n


def baseline_angle_deg(b: np.ndarray) -> float:
    """Angle between baseline ``b`` and the world +z axis, degrees in [0, 180] (the paper's 60-120° rule)."""
    b = _unit_baseline(b)
    return float(np.degrees(np.arccos(np.clip(b[2], -1.0, 1.0))))


def reconstruct(
    points: np.ndarray,
    baselines: np.ndarray,
    widths: np.ndarray,
    scores: np.ndarray,
    tile_index: int | Sequence[int] | np.ndarray = -1,
) -> tuple[Grasp, ...]:
    """Build one :class:`Grasp` per row from contacts ``points`` (K,3), ``baselines`` (K,3, normalised here),
    ``widths`` (K,) and ``scores`` (K,), with the approach of :func:`approach_from_baseline`.

    Rows whose values are not finite, whose width is negative, or whose baseline is zero or within
    :data:`VERTICAL_TOL` of vertical are skipped (so the result may be shorter than K; order is kept).
    ``tile_index`` is one int for all rows or one per row. Raises :class:`InputError` on mismatched shapes.
    """
    P = np.asarray(points, dtype=float)
    B = np.asarray(baselines, dtype=float)
    P = P.reshape(0, 3) if P.size == 0 else P
    B = B.reshape(0, 3) if B.size == 0 else B
    W = np.asarray(widths, dtype=float).reshape(-1)
    S = np.asarray(scores, dtype=float).reshape(-1)
    if P.ndim != 2 or P.shape[1] != 3 or B.shape != P.shape:
        raise InputError(f"points and baselines must both be (K, 3), got {P.shape} and {B.shape}")
    k = P.shape[0]
    if W.shape != (k,) or S.shape != (k,):
        raise InputError(f"widths and scores must be ({k},), got {W.shape} and {S.shape}")
    T = np.asarray(tile_index, dtype=int)
    T = np.full(k, int(T)) if T.ndim == 0 else T.reshape(-1)
    if T.shape != (k,):
        raise InputError(f"tile_index must be an int or ({k},), got shape {T.shape}")
    if k == 0:
        return ()

    norms = np.linalg.norm(B, axis=1)
    finite = np.all(np.isfinite(P), axis=1) & np.all(np.isfinite(B), axis=1) & np.isfinite(W) & np.isfinite(S)
    ok = finite & (W >= 0) & (norms > 1e-12)
    Bu = np.zeros_like(B)
    Bu[ok] = B[ok] / norms[ok, None]
    horiz = np.linalg.norm(Bu[:, :2], axis=1)
    ok &= horiz >= VERTICAL_TOL
    # Vectorised closed form of eqs. (3)-(4): a = normalize(-z + b_z b).
    A = np.zeros_like(B)
    A[ok] = Bu[ok] * Bu[ok, 2:3]
    A[ok, 2] -= 1.0
    A[ok] /= np.linalg.norm(A[ok], axis=1, keepdims=True)

    out = []
    for i in np.flatnonzero(ok):
        out.append(Grasp(contact=P[i], width=float(W[i]), approach=A[i], baseline=Bu[i],
                         score=float(S[i]), tile_index=int(T[i])))
    return tuple(out)


def flattest_baseline(inward: np.ndarray, friction: float) -> np.ndarray:
    """(K,3) baselines: each inward normal tilted, within its friction cone (half angle ``atan(friction)``),
    as close to horizontal as the cone allows, in the vertical plane that contains it.

    The step-2 labels accept a contact when *some* baseline inside both cones closes the grasp, so a point's own
    normal is only the cone's axis. Seen from above, the normals of rim points lean up; using them as they are
    would tilt most grasps out of the 60-120 deg band. A normal closer to vertical than the cone can reach
    keeps its residual tilt (the reconstruction then rejects it if it is still too steep)."""
    n = np.asarray(inward, dtype=float).reshape(-1, 3)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    horiz = np.linalg.norm(n[:, :2], axis=1)
    elev = np.arctan2(n[:, 2], horiz)
    alpha = np.arctan(friction)
    new = np.sign(elev) * np.maximum(np.abs(elev) - alpha, 0.0)
    out = n.copy()
    ok = horiz > 1e-9
    d = np.zeros_like(n[:, :2])
    d[ok] = n[ok, :2] / horiz[ok, None]
    out[ok, :2] = d[ok] * np.cos(new[ok])[:, None]
    out[ok, 2] = np.sin(new[ok])
    return out


def tilted_about_baseline(grasps, angle_deg: float) -> tuple[Grasp, ...]:
    """Each grasp turned about its own baseline by ``+angle_deg`` and by ``-angle_deg`` (in that order, grasp by
    grasp): the same two contacts and width, the approach leaning sideways out of eq. (3)'s vertical plane, so
    the palm and the fingers' sides keep away from a wall or a neighbour the vertical approach would touch.
    Both pads stay at the same height (the baseline does not move). Returns 2 grasps per input grasp."""
    from scipy.spatial.transform import Rotation

    grasps = tuple(grasps)
    if not grasps:
        return ()
    B = np.array([g.baseline for g in grasps])
    A = np.array([g.approach for g in grasps])
    out: list[Grasp] = []
    turned = [Rotation.from_rotvec(B * np.radians(s * float(angle_deg))).apply(A) for s in (1.0, -1.0)]
    for k, g in enumerate(grasps):
        for a in (turned[0][k], turned[1][k]):
            a = a - float(a @ g.baseline) * g.baseline  # exactly perpendicular after rounding
            out.append(Grasp(contact=g.contact, width=g.width, approach=a / np.linalg.norm(a), baseline=g.baseline,
                             score=g.score, tile_index=g.tile_index))
    return tuple(out)


def tilted_keeping_tips(grasps, angle_deg: float, gripper) -> tuple[Grasp, ...]:
    """:func:`tilted_about_baseline`, each tilted grasp raised (both contacts, straight up in the base frame) by
    as much as the tilt lowered its fingers' lowest corner (:func:`planning.collision.lowest_finger_point`): the
    finger tips stand as high as the grasp's own, where a couple placed just above the floor's margin would put
    a tilted finger's corner into the floor. A tilt that lowers nothing raises nothing."""
    from dataclasses import replace

    from planning.collision import lowest_finger_point

    grasps = tuple(grasps)
    tilted = tilted_about_baseline(grasps, angle_deg)
    if not tilted:
        return ()
    drop = np.repeat(lowest_finger_point(grasps, gripper), 2) - lowest_finger_point(tilted, gripper)
    return tuple(replace(t, contact=t.contact + np.array([0.0, 0.0, max(0.0, float(d))]))
                 for t, d in zip(tilted, drop))


def grasp_key(g: Grasp) -> tuple[int, ...]:
    """A grasp's contact (0.1 mm) and baseline (1e-3) rounded: equal keys are the same grasp found twice
    (overlapping tiles see the same contacts)."""
    return tuple(np.round(g.contact / 1e-4).astype(int)) + tuple(np.round(g.baseline / 1e-3).astype(int))
