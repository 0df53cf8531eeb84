"""UR10 forward and analytic inverse kinematics from the published DH parameters.

The base frame is the DH base frame (the UR controller's "base" frame: z up along joint 1; at q = 0 the arm
is stretched along -x). Joint ``i`` contributes ``T_{i-1,i} = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``; the
last frame is the tool flange (z out of the flange). The sim builds its URDF from :data:`UR10_DH`, so FK here is
exactly that chain and nothing else.

Inverse kinematics (derivation, with ``O_i``/``x_i``/``y_i``/``z_i`` the origin/axes of frame ``i`` in the
base frame; ``d_i`` moves along ``z_{i-1}``, ``a_i`` along ``x_i``):

1. Joints 2-4 turn about axes parallel to ``z_1 = (sin t1, -cos t1, 0)``; every link offset of joints 2-4 lies
   in the plane normal to ``z_1`` except ``d4`` (along ``z_3 = z_1``), and ``d5`` is along ``z_4 ⊥ z_1``. The
   wrist point ``O_5 = O_6 - d6 z_6`` is known from the target, so ``O_5 · z_1 = d4``:
   ``r sin(t1 - phi) = d4`` with ``(r, phi)`` the polar form of ``O_5``'s x, y:
   ``t1 = phi + asin(d4/r)`` or ``phi + pi - asin(d4/r)`` (no solution when ``r < d4``).
2. ``z_5 = -sin t5 x_4 + cos t5 y_4`` and ``y_4 = z_1``, so ``O_6 · z_1 = d4 + d6 cos t5``:
   ``t5 = ±acos((O_6 · z_1 - d4) / d6)``.
3. ``z_1`` seen in the flange frame is ``R_06^T z_1 = (sin t5 cos t6, -sin t5 sin t6, cos t5)``, so
   ``t6 = atan2(-u_y / sin t5, u_x / sin t5)``. At ``sin t5 = 0`` (wrist singularity) joints 4 and 6 are
   coupled and ``t6`` is free: we use ``q6_singular`` (0 unless told).
4. With ``t1, t5, t6`` known, ``T_14 = T_01^-1 T_06 T_56^-1 T_45^-1 = Rz(t2) Tx(a2) Rz(t3) Tx(a3) Rz(t4)
   Tz(d4) Rx(pi/2)``: a planar 2-link arm for ``(t2, t3)`` (elbow up/down, ``cos t3`` from the law of
   cosines) and ``t4 = atan2(R_14[1,0], R_14[0,0]) - t2 - t3``.

That gives up to 2 x 2 x 2 = 8 solutions; each is checked with FK before it is returned.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cell.errors import InputError
from cell.types import check_transform

__all__ = [
    "UR10_DH",
    "DHParams",
    "DEFAULT_JOINT_WEIGHTS",
    "dh_transform",
    "fk",
    "fk_all",
    "ik_all",
    "ik",
    "ik_solutions",
    "T_flange_tcp",
    "wrap_angle",
]


@dataclass(frozen=True)
class DHParams:
    """Standard DH parameters of a 6-axis UR arm (m, rad)."""

    d: tuple[float, float, float, float, float, float]
    a: tuple[float, float, float, float, float, float]
    alpha: tuple[float, float, float, float, float, float]


#: Universal Robots' published DH parameters of the UR10 (CB series).
UR10_DH = DHParams(
    d=(0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922),
    a=(0.0, -0.612, -0.5723, 0.0, 0.0, 0.0),
    alpha=(math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0),
)

#: Default weights of the joint distance used by :func:`ik` to choose among solutions: moving the big proximal
#: joints costs more (mass, swept volume) than turning the wrist.
DEFAULT_JOINT_WEIGHTS = (1.0, 1.0, 1.0, 0.5, 0.5, 0.5)

#: FK tolerance every returned IK solution is checked against (m for position; rotation-matrix entries).
_IK_CHECK_TOL = 1e-7


def wrap_angle(q: np.ndarray | float) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    q = np.asarray(q, dtype=float)
    w = np.pi - np.mod(np.pi - q, 2 * np.pi)
    return np.where(w <= -np.pi, w + 2 * np.pi, w)  # rounding can land exactly on -pi


def dh_transform(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    """``Rz(theta) Tz(d) Tx(a) Rx(alpha)`` as a 4x4 array."""
    ct, st = math.cos(theta), math.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    return np.array([
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [0.0, sa, ca, d],
        [0.0, 0.0, 0.0, 1.0],
    ])


def _check_q(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape != (6,) or not np.all(np.isfinite(q)):
        raise InputError(f"joint vector must be 6 finite angles (rad), got {q!r}")
    return q


def fk_all(q: np.ndarray, dh: DHParams = UR10_DH) -> list[np.ndarray]:
    """The 7 frames ``T_base_i`` for i = 0 (base, identity) .. 6 (flange) at joint angles ``q``."""
    q = _check_q(q)
    frames = [np.eye(4)]
    T = np.eye(4)
    for i in range(6):
        T = T @ dh_transform(q[i], dh.d[i], dh.a[i], dh.alpha[i])
        frames.append(T)
    return frames


def fk(q: np.ndarray, dh: DHParams = UR10_DH) -> np.ndarray:
    """``T_base_flange`` at joint angles ``q`` (rad)."""
    return fk_all(q, dh)[-1]


def T_flange_tcp(d: float) -> np.ndarray:
    """The TCP (pad centre) in the flange frame: a pure translation ``(0, 0, d)``. Tool z = approach ``a``;
    the fingers close along flange (and tool) x."""
    T = np.eye(4)
    T[2, 3] = float(d)
    return T


def _inv(T: np.ndarray) -> np.ndarray:
    Ti = np.eye(4)
    R = T[:3, :3]
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ T[:3, 3]
    return Ti


def _acos_branches(c: float, tol: float = 1e-9) -> list[float]:
    """Both solutions ``±acos(c)``; one when ``|c|`` is 1 (within ``tol``); none when ``|c| > 1 + tol``."""
    if abs(c) > 1.0 + tol:
        return []
    c = min(1.0, max(-1.0, c))
    t = math.acos(c)
    return [t] if t < 1e-12 or abs(t - math.pi) < 1e-12 else [t, -t]


def ik_all(T_base_flange: np.ndarray, dh: DHParams = UR10_DH, q6_singular: float = 0.0) -> np.ndarray:
    """All analytic IK solutions (n, 6), n <= 8, of ``T_base_flange``, angles wrapped to (-pi, pi].

    Each row reproduces the target through :func:`fk` (checked to 1e-7). ``q6_singular`` is the value given to
    joint 6 at a wrist singularity (``sin q5 = 0``), where only ``q4 + q6`` is determined. Returns an empty
    (0, 6) array when the pose is out of reach.
    """
    T = check_transform(T_base_flange, "T_base_flange")
    d1, _, _, d4, d5, d6 = dh.d
    a2, a3 = dh.a[1], dh.a[2]
    p6 = T[:3, 3]
    z6 = T[:3, 2]
    p5 = p6 - d6 * z6

    sols: list[np.ndarray] = []
    r = math.hypot(p5[0], p5[1])
    if r < abs(d4) - 1e-12:
        return np.zeros((0, 6))
    phi = math.atan2(p5[1], p5[0])
    s = max(-1.0, min(1.0, d4 / r)) if r > 0 else 1.0
    psi = math.asin(s)
    t1_list = [phi + psi, phi + math.pi - psi]
    if abs(abs(s) - 1.0) < 1e-12:  # r == d4: the two shoulder solutions coincide
        t1_list = t1_list[:1]

    for t1 in t1_list:
        s1, c1 = math.sin(t1), math.cos(t1)
        z1 = np.array([s1, -c1, 0.0])
        for t5 in _acos_branches((float(p6 @ z1) - d4) / d6):
            s5 = math.sin(t5)
            u = T[:3, :3].T @ z1  # z1 in the flange frame: (s5 c6, -s5 s6, c5)
            if abs(s5) < 1e-10:
                t6 = float(q6_singular)
            else:
                t6 = math.atan2(-u[1] / s5, u[0] / s5)
            T01 = dh_transform(t1, d1, 0.0, dh.alpha[0])
            T45 = dh_transform(t5, d5, 0.0, dh.alpha[4])
            T56 = dh_transform(t6, d6, 0.0, dh.alpha[5])
            T14 = _inv(T01) @ T @ _inv(T56) @ _inv(T45)
            px, py = T14[0, 3], T14[1, 3]
            c3 = (px * px + py * py - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)
            for t3 in _acos_branches(c3):
                t2 = math.atan2(py, px) - math.atan2(a3 * math.sin(t3), a2 + a3 * math.cos(t3))
                t4 = math.atan2(T14[1, 0], T14[0, 0]) - t2 - t3
                sols.append(np.array([t1, t2, t3, t4, t5, t6]))

    out: list[np.ndarray] = []
    for q in sols:
        q = wrap_angle(q)
        Tq = fk(q, dh)
        if np.max(np.abs(Tq[:3, :] - T[:3, :])) > _IK_CHECK_TOL:
            continue  # only at the reach boundary, where a clipped cosine loses accuracy
        if any(np.max(np.abs(wrap_angle(q - o))) < 1e-9 for o in out):
            continue
        out.append(q)
    return np.array(out).reshape(-1, 6)


def ik_solutions(
    T_base_flange: np.ndarray,
    q_seed: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    weights: np.ndarray | None = None,
    dh: DHParams = UR10_DH,
    accept: Callable[[np.ndarray], bool] | None = None,
) -> np.ndarray:
    """Every IK branch of ``T_base_flange`` within ``[lower, upper]``, nearest ``q_seed`` first, as (n, 6).

    Each solution of :func:`ik_all` has each joint shifted by the multiple of 2 pi, among those that keep it
    within its limits, nearest the seed's joint (the cost is separable per joint); a solution with a joint that
    no shift brings within its limits is dropped. The distance is ``sqrt(sum(w_i (q_i - seed_i)^2))`` with
    ``weights`` (default :data:`DEFAULT_JOINT_WEIGHTS`). At a wrist singularity joint 6 is set to the seed's
    joint 6. ``accept(q)``, when given, must return True for a solution to be kept (e.g. a check that no link
    goes below the table).
    """
    seed = _check_q(q_seed)
    lo = np.asarray(lower, dtype=float).reshape(6)
    hi = np.asarray(upper, dtype=float).reshape(6)
    if np.any(lo > hi):
        raise InputError("joint lower limits must not exceed the upper limits")
    w = np.asarray(DEFAULT_JOINT_WEIGHTS if weights is None else weights, dtype=float).reshape(6)
    eps = 1e-9
    found: list[tuple[float, np.ndarray]] = []
    for q in ik_all(T_base_flange, dh, q6_singular=float(wrap_angle(seed[5]))):
        k_min = np.ceil((lo - eps - q) / (2 * np.pi)).astype(int)
        k_max = np.floor((hi + eps - q) / (2 * np.pi)).astype(int)
        if np.any(k_min > k_max):
            continue
        cand = np.empty(6)
        for jn in range(6):
            options = q[jn] + 2 * np.pi * np.arange(k_min[jn], k_max[jn] + 1)
            cand[jn] = options[np.argmin(np.abs(options - seed[jn]))]
        cand = np.clip(cand, lo, hi)  # only moves a joint that sits within eps of its limit
        if accept is not None and not accept(cand):
            continue
        found.append((float(np.sqrt(np.sum(w * (cand - seed) ** 2))), cand))
    found.sort(key=lambda cq: cq[0])
    return np.array([q for _, q in found]).reshape(-1, 6)


def ik(
    T_base_flange: np.ndarray,
    q_seed: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    weights: np.ndarray | None = None,
    dh: DHParams = UR10_DH,
    accept: Callable[[np.ndarray], bool] | None = None,
) -> np.ndarray | None:
    """The IK solution within ``[lower, upper]`` closest to ``q_seed`` (also considering the ±2 pi equivalents
    of each joint), or ``None`` if there is none; see :func:`ik_solutions` for the distance and ``accept``."""
    sols = ik_solutions(T_base_flange, q_seed, lower, upper, weights, dh, accept)
    return sols[0].copy() if len(sols) else None
