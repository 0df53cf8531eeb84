"""Forward and analytic inverse kinematics of UR arms from their published DH parameters, optionally corrected by
the arm's calibration deltas; the commissioning comparison of a controller's TCP with the model's.

The module functions take a :class:`DHParams` (default the UR10's, :data:`UR10_DH`); :class:`Kinematics` is the
model of one arm (a :mod:`planning.robot_models` table entry plus optional :class:`DHDeltas`) that the planner,
the safety checks, the sim twin and the real backend compute with. Without deltas it is exactly the module
functions; with deltas FK is the corrected chain and IK refines each analytic solution with a few damped
least-squares Newton steps onto it (:func:`refine_ik`).

The base frame is the DH base frame (the UR controller's "base" frame: z up along joint 1; at q = 0 the arm
is stretched along -x). Joint ``i`` contributes ``T_{i-1,i} = Rz(theta_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``; the
last frame is the tool flange (z out of the flange). The sim builds its URDF from the same model, so FK here is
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
from dataclasses import dataclass, field

import numpy as np

from cell.errors import InputError
from cell.types import check_transform
from planning.robot_models import DEFAULT_MODEL, UR_MODELS, DHDeltas, DHParams, URModel, model_named

__all__ = [
    "UR10_DH",
    "DHParams",
    "DHDeltas",
    "Kinematics",
    "KinematicsCheck",
    "compare_tcp",
    "kinematics_for",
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


#: Universal Robots' published DH parameters of the UR10 (CB series): the default arm (sim twin).
UR10_DH = UR_MODELS["ur10"].dh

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
    return _nearest_branches(ik_all(T_base_flange, dh, q6_singular=float(wrap_angle(_check_q(q_seed)[5]))),
                             q_seed, lower, upper, weights, accept)


def _nearest_branches(solutions: np.ndarray, q_seed: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                      weights: np.ndarray | None, accept: Callable[[np.ndarray], bool] | None,
                      first: bool = False) -> np.ndarray:
    """The rule of :func:`ik_solutions` applied to a set of wrapped solutions; ``first``: only the nearest
    accepted one (``accept`` is then asked nearest first, until it says yes)."""
    seed = _check_q(q_seed)
    lo = np.asarray(lower, dtype=float).reshape(6)
    hi = np.asarray(upper, dtype=float).reshape(6)
    if np.any(lo > hi):
        raise InputError("joint lower limits must not exceed the upper limits")
    w = np.asarray(DEFAULT_JOINT_WEIGHTS if weights is None else weights, dtype=float).reshape(6)
    eps = 1e-9
    found: list[tuple[float, np.ndarray]] = []
    for q in solutions:
        k_min = np.ceil((lo - eps - q) / (2 * np.pi)).astype(int)
        k_max = np.floor((hi + eps - q) / (2 * np.pi)).astype(int)
        if np.any(k_min > k_max):
            continue
        cand = np.empty(6)
        for jn in range(6):
            options = q[jn] + 2 * np.pi * np.arange(k_min[jn], k_max[jn] + 1)
            cand[jn] = options[np.argmin(np.abs(options - seed[jn]))]
        cand = np.clip(cand, lo, hi)  # only moves a joint that sits within eps of its limit
        found.append((float(np.sqrt(np.sum(w * (cand - seed) ** 2))), cand))
    found.sort(key=lambda cq: cq[0])
    kept: list[np.ndarray] = []
    for _, q in found:
        if accept is None or accept(q):
            kept.append(q)
            if first:
                break
    return np.array(kept).reshape(-1, 6)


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
    solutions = ik_all(T_base_flange, dh, q6_singular=float(wrap_angle(_check_q(q_seed)[5])))
    sols = _nearest_branches(solutions, q_seed, lower, upper, weights, accept, first=True)
    return sols[0].copy() if len(sols) else None


# --------------------------------------------------------------------------------------------------------------
# The kinematic model of one arm: a table entry and, optionally, its factory calibration

#: Newton (damped least squares) steps that move an analytic (nominal) IK solution onto the calibrated arm.
_REFINE_STEPS = 12
_REFINE_DAMPING = 1e-6
_REFINE_TOL = 1e-12


def fk_all_calibrated(q: np.ndarray, dh: DHParams, deltas: DHDeltas) -> list[np.ndarray]:
    """:func:`fk_all` of an arm whose DH parameters are ``dh`` corrected by ``deltas``:
    ``Rz(q_i + dtheta_i) Tz(d_i + dd_i) Tx(a_i + da_i) Rx(alpha_i + dalpha_i)``."""
    q = _check_q(q)
    frames = [np.eye(4)]
    T = np.eye(4)
    for i in range(6):
        T = T @ dh_transform(q[i] + deltas.theta[i], dh.d[i] + deltas.d[i], dh.a[i] + deltas.a[i],
                             dh.alpha[i] + deltas.alpha[i])
        frames.append(T)
    return frames


def _rot_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Rotation vector (base frame) that turns ``R`` into ``R_target``."""
    E = R_target @ R.T
    c = max(-1.0, min(1.0, (np.trace(E) - 1.0) / 2.0))
    v = np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]]) / 2.0
    s = float(np.linalg.norm(v))
    ang = math.atan2(s, c)
    if s < 1e-12:
        return v  # tiny (or exactly pi, which a few-mrad calibration never produces)
    return v * (ang / s)


def refine_ik(T_base_flange: np.ndarray, q0: np.ndarray, dh: DHParams, deltas: DHDeltas,
              steps: int = _REFINE_STEPS) -> np.ndarray | None:
    """Damped least-squares Newton steps from ``q0`` onto ``fk_all_calibrated(q) = T_base_flange``; the
    converged joints, or None when the steps do not bring the flange within 1e-9 m / 1e-9 rad of the target."""
    T = np.asarray(T_base_flange, dtype=float)
    q = np.asarray(q0, dtype=float).copy()
    for _ in range(steps):
        F = fk_all_calibrated(q, dh, deltas)
        e = np.concatenate([T[:3, 3] - F[6][:3, 3], _rot_error(T[:3, :3], F[6][:3, :3])])
        if float(np.max(np.abs(e))) < _REFINE_TOL:
            return q
        Z = np.array([F[i][:3, 2] for i in range(6)])            # joint axes (rows)
        R = F[6][:3, 3] - np.array([F[i][:3, 3] for i in range(6)])  # axis origin -> flange
        J = np.empty((6, 6))
        J[0] = Z[:, 1] * R[:, 2] - Z[:, 2] * R[:, 1]
        J[1] = Z[:, 2] * R[:, 0] - Z[:, 0] * R[:, 2]
        J[2] = Z[:, 0] * R[:, 1] - Z[:, 1] * R[:, 0]
        J[3:] = Z.T
        q = q + J.T @ np.linalg.solve(J @ J.T + _REFINE_DAMPING * np.eye(6), e)
    F = fk_all_calibrated(q, dh, deltas)[6]
    err = max(float(np.linalg.norm(T[:3, 3] - F[:3, 3])), float(np.linalg.norm(_rot_error(T[:3, :3], F[:3, :3]))))
    return q if err < 1e-9 else None


@dataclass(frozen=True, eq=False)
class Kinematics:
    """The kinematic model of one arm: its table entry and, optionally, its calibration deltas.

    Without deltas (or all-zero ones) every method is exactly the module's function with the model's nominal
    DH parameters, so the default UR10 computes bit for bit what :func:`fk`/:func:`ik` compute. With deltas,
    FK is the calibrated chain and IK refines each analytic (nominal) solution with a few Newton steps onto it.
    """

    model: URModel = field(default_factory=lambda: UR_MODELS[DEFAULT_MODEL])
    deltas: DHDeltas | None = None

    def __post_init__(self) -> None:
        if self.deltas is not None and self.deltas.is_zero:
            object.__setattr__(self, "deltas", None)

    @property
    def dh(self) -> DHParams:
        """The nominal DH parameters (the analytic IK's)."""
        return self.model.dh

    @property
    def calibrated(self) -> bool:
        return self.deltas is not None

    @property
    def label(self) -> str:
        return self.model.name + (" (calibrated)" if self.calibrated else "")

    def fk_all(self, q: np.ndarray) -> list[np.ndarray]:
        if self.deltas is None:
            return fk_all(q, self.model.dh)
        return fk_all_calibrated(q, self.model.dh, self.deltas)

    def fk(self, q: np.ndarray) -> np.ndarray:
        """``T_base_flange`` at joints ``q``."""
        return self.fk_all(q)[-1]

    def ik_all(self, T_base_flange: np.ndarray, q6_singular: float = 0.0) -> np.ndarray:
        """Every IK solution (n, 6), wrapped to (-pi, pi]; see :func:`ik_all`."""
        if self.deltas is None:
            return ik_all(T_base_flange, self.model.dh, q6_singular)
        T = check_transform(T_base_flange, "T_base_flange")
        out: list[np.ndarray] = []
        for q0 in ik_all(T, self.model.dh, q6_singular):
            q = refine_ik(T, q0, self.model.dh, self.deltas)
            if q is None:
                continue
            q = wrap_angle(q)
            if any(np.max(np.abs(wrap_angle(q - o))) < 1e-9 for o in out):
                continue
            out.append(q)
        return np.array(out).reshape(-1, 6)

    def ik_solutions(self, T_base_flange: np.ndarray, q_seed: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                     weights: np.ndarray | None = None,
                     accept: Callable[[np.ndarray], bool] | None = None) -> np.ndarray:
        """See :func:`ik_solutions`."""
        if self.deltas is None:
            return ik_solutions(T_base_flange, q_seed, lower, upper, weights=weights, dh=self.model.dh,
                                accept=accept)
        q6 = float(wrap_angle(_check_q(q_seed)[5]))
        return _nearest_branches(self.ik_all(T_base_flange, q6), q_seed, lower, upper, weights, accept)

    def ik(self, T_base_flange: np.ndarray, q_seed: np.ndarray, lower: np.ndarray, upper: np.ndarray,
           weights: np.ndarray | None = None, accept: Callable[[np.ndarray], bool] | None = None) -> np.ndarray | None:
        """See :func:`ik`."""
        if self.deltas is None:
            return ik(T_base_flange, q_seed, lower, upper, weights=weights, dh=self.model.dh, accept=accept)
        # The nominal branches nearest the seed first; the first whose refined solution is within the limits
        # (and accepted) wins. Refining only until one is found keeps this a few Newton steps per call.
        T = check_transform(T_base_flange, "T_base_flange")
        q6 = float(wrap_angle(_check_q(q_seed)[5]))
        wide = np.full(6, -4 * np.pi), np.full(6, 4 * np.pi)   # ordering only: the limits come after refining
        for q0 in _nearest_branches(ik_all(T, self.model.dh, q6), q_seed, *wide, weights, None):
            q = refine_ik(T, q0, self.model.dh, self.deltas)
            if q is None:
                continue
            sols = _nearest_branches(wrap_angle(q).reshape(1, 6), q_seed, lower, upper, weights, accept)
            if len(sols):
                return sols[0].copy()
        # At the nominal arm's reach boundary the analytic IK may have no answer for a pose the calibrated arm
        # still reaches: start the Newton steps from the seed instead.
        q = refine_ik(T, _check_q(q_seed), self.model.dh, self.deltas, steps=3 * _REFINE_STEPS)
        if q is not None:
            sols = _nearest_branches(wrap_angle(q).reshape(1, 6), q_seed, lower, upper, weights, accept)
            if len(sols):
                return sols[0].copy()
        return None


#: The default arm's model (nominal UR10): what every function of this module computes without a model.
NOMINAL_UR10 = Kinematics()


def kinematics_for(model: str | URModel = DEFAULT_MODEL, deltas: DHDeltas | None = None) -> Kinematics:
    """The :class:`Kinematics` of a table key (``"ur10e"``) or entry, with optional calibration deltas."""
    m = model if isinstance(model, URModel) else model_named(model)
    return Kinematics(m, deltas)


# --------------------------------------------------------------------------------------------------------------
# Commissioning: the controller's own TCP against the model's

#: Above these the model (or the TCP offset, or the calibration) is wrong: a dry run fails, a run refuses to start.
TCP_FAIL_M, TCP_FAIL_RAD = 0.005, math.radians(1.0)
#: Above this the model is right but not calibrated well enough for precise picks: a warning.
TCP_WARN_M = 0.001


@dataclass(frozen=True)
class KinematicsCheck:
    """The arm's TCP as its controller computes it, compared with the model's FK at the same joints."""

    model: str                    # the model the cell computes with, e.g. "UR10e"
    deviation_m: float
    deviation_rad: float
    calibrated: bool = False
    reported: str = ""            # what the controller says it is ("UR10e (e-Series)"), "" when unknown
    mismatch: str = ""            # the configured model is not the controller's: the message naming both

    @property
    def level(self) -> str:
        """"fail", "warn" or "ok"."""
        if self.mismatch or self.deviation_m > TCP_FAIL_M or self.deviation_rad > TCP_FAIL_RAD:
            return "fail"
        return "warn" if self.deviation_m > TCP_WARN_M else "ok"

    @property
    def ok(self) -> bool:
        return self.level != "fail"

    @property
    def line(self) -> str:
        return (f"kinematics: model {self.model}, TCP deviation {self.deviation_m * 1000:.1f} mm, "
                f"{math.degrees(self.deviation_rad):.2f} deg")

    @property
    def advice(self) -> str:
        """What the deviation means and what to fix ("" when it is within the warning limit)."""
        dev = f"{self.deviation_m * 1000:.1f} mm / {math.degrees(self.deviation_rad):.2f} deg"
        if self.level == "fail":
            head = (f"{self.mismatch}; " if self.mismatch else "")
            return (f"{head}the controller's TCP is {dev} from the {self.model} model's (limit "
                    f"{TCP_FAIL_M * 1000:.0f} mm / {math.degrees(TCP_FAIL_RAD):.0f} deg): check robot.model "
                    f"(auto, or the arm the controller reports{': ' + self.reported if self.reported else ''}), "
                    "the TCP offset (gripper.finger_length + gripper.palm_depth along tool z, the same on the "
                    "pendant) and robot.calibration (the arm's factory DH deltas)")
        if self.level == "warn":
            cal = ("the configured robot.calibration does not match this arm's: copy the deltas from the "
                   "controller again" if self.calibrated else
                   "set robot.calibration to the arm's factory DH deltas (the controller's calibration)")
            return (f"the controller's TCP is {dev} from the {self.model} model's (above "
                    f"{TCP_WARN_M * 1000:.0f} mm): {cal}, or check the TCP offset")
        return ""


def compare_tcp(model: str, T_model: np.ndarray, T_device: np.ndarray, calibrated: bool = False,
                reported: str = "", mismatch: str = "") -> KinematicsCheck:
    """Position and rotation distance of the device's ``T_base_tcp`` from the model's."""
    A = check_transform(T_model, "model TCP pose")
    B = check_transform(T_device, "device TCP pose")
    dp = float(np.linalg.norm(A[:3, 3] - B[:3, 3]))
    dr = float(np.linalg.norm(_rot_error(B[:3, :3], A[:3, :3])))
    return KinematicsCheck(model, dp, dr, calibrated, reported, mismatch)
