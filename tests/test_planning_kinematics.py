"""UR10 forward and analytic inverse kinematics."""

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from cell.errors import InputError
from planning.kinematics import T_flange_tcp, UR10_DH, fk, fk_all, ik, ik_all, wrap_angle

LO = np.array([-2 * np.pi, -2 * np.pi, -np.pi, -2 * np.pi, -2 * np.pi, -2 * np.pi])
HI = -LO

joint = st.floats(-math.pi, math.pi, allow_nan=False)
qs = st.tuples(joint, joint, joint, joint, joint, joint).map(np.array)


def _generic(q: np.ndarray, margin: float = 1e-2) -> bool:
    """Away from the three singularities (by ``margin``), where IK has isolated solutions."""
    p5 = fk_all(q)[5][:3, 3]
    return (abs(math.sin(q[4])) > margin and abs(math.sin(q[2])) > margin
            and math.hypot(p5[0], p5[1]) > UR10_DH.d[3] + margin / 10)


def test_dh_constants():
    assert UR10_DH.d == (0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922)
    assert UR10_DH.a == (0.0, -0.612, -0.5723, 0.0, 0.0, 0.0)
    np.testing.assert_allclose(UR10_DH.alpha, [np.pi / 2, 0, 0, np.pi / 2, -np.pi / 2, 0])


def test_fk_at_zero_by_hand():
    # Stretched along -x: x = a2 + a3, y = -(d4 + d6), z = d1 - d5; flange x = base x, y = base z, z = -base y
    expected = np.array([[1.0, 0.0, 0.0, -1.1843],
                         [0.0, 0.0, -1.0, -0.256141],
                         [0.0, 1.0, 0.0, 0.0116],
                         [0.0, 0.0, 0.0, 1.0]])
    np.testing.assert_allclose(fk(np.zeros(6)), expected, atol=1e-12)


def test_fk_upright_by_hand():
    # q = (0, -pi/2, 0, -pi/2, 0, 0): the arm points straight up; z = d1 - a2 - a3 + d5 = 1.4273
    expected = np.array([[-1.0, 0.0, 0.0, 0.0],
                         [0.0, 0.0, -1.0, -0.256141],
                         [0.0, -1.0, 0.0, 1.4273],
                         [0.0, 0.0, 0.0, 1.0]])
    np.testing.assert_allclose(fk([0, -np.pi / 2, 0, -np.pi / 2, 0, 0]), expected, atol=1e-12)


def test_fk_base_rotation_by_hand():
    # joint 1 turns the whole zero pose about base z
    T0 = fk(np.zeros(6))
    Rz = np.array([[0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    np.testing.assert_allclose(fk([np.pi / 2, 0, 0, 0, 0, 0]), Rz @ T0, atol=1e-12)


def test_fk_all_frames():
    q = np.array([0.3, -1.2, 1.1, -0.4, 0.7, 2.0])
    frames = fk_all(q)
    assert len(frames) == 7
    np.testing.assert_allclose(frames[0], np.eye(4))
    np.testing.assert_allclose(frames[-1], fk(q))
    # shoulder origin at (0, 0, d1) whatever q; elbow at distance |a2| from it
    np.testing.assert_allclose(frames[1][:3, 3], [0, 0, 0.1273], atol=1e-12)
    assert np.linalg.norm(frames[2][:3, 3] - frames[1][:3, 3]) == pytest.approx(0.612)
    # each step is exactly Rz(theta) Tz(d) Tx(a) Rx(alpha)
    for i in range(6):
        ct, st_ = math.cos(q[i]), math.sin(q[i])
        ca, sa = math.cos(UR10_DH.alpha[i]), math.sin(UR10_DH.alpha[i])
        Rz = np.array([[ct, -st_, 0, 0], [st_, ct, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        Tz = np.eye(4)
        Tz[2, 3] = UR10_DH.d[i]
        Tx = np.eye(4)
        Tx[0, 3] = UR10_DH.a[i]
        Rx = np.array([[1, 0, 0, 0], [0, ca, -sa, 0], [0, sa, ca, 0], [0, 0, 0, 1]])
        np.testing.assert_allclose(np.linalg.inv(frames[i]) @ frames[i + 1], Rz @ Tz @ Tx @ Rx, atol=1e-12)


@settings(max_examples=400, deadline=None)
@given(q=qs)
def test_every_ik_solution_reproduces_the_pose_and_one_is_q(q):
    assume(_generic(q))
    T = fk(q)
    sols = ik_all(T)
    assert 1 <= len(sols) <= 8
    assert np.all(sols > -np.pi) and np.all(sols <= np.pi)
    for s in sols:
        np.testing.assert_allclose(fk(s), T, atol=1e-6)
    assert np.min(np.max(np.abs(wrap_angle(sols - q)), axis=1)) < 1e-6


def test_generic_pose_has_eight_distinct_solutions():
    q = np.array([0.4, -1.3, 1.2, -1.0, 1.1, 0.5])
    sols = ik_all(fk(q))
    assert len(sols) == 8
    assert len({tuple(np.round(s, 6)) for s in sols}) == 8


def test_ik_at_wrist_singularity_keeps_the_pose():
    q = np.array([0.2, -1.5, 1.4, -1.0, 0.0, 0.3])  # q5 = 0: q4 and q6 coupled
    T = fk(q)
    sols = ik_all(T)
    assert len(sols) >= 1
    for s in sols:
        np.testing.assert_allclose(fk(s), T, atol=1e-6)
    best = ik(T, q, LO, HI)
    np.testing.assert_allclose(fk(best), T, atol=1e-6)
    np.testing.assert_allclose(best, q, atol=1e-6)  # q6 taken from the seed, q4 follows


@settings(max_examples=150, deadline=None)
@given(q=qs, dq=st.tuples(*[st.floats(-0.05, 0.05)] * 6).map(np.array))
def test_ik_returns_the_solution_nearest_the_seed(q, dq):
    assume(_generic(q, margin=0.2))  # other branches then lie farther than the seed's offset
    best = ik(fk(q), q + dq, LO, HI)
    assert best is not None
    np.testing.assert_allclose(best, q, atol=1e-6)


def test_ik_uses_2pi_equivalents_within_limits():
    q = np.array([0.4, -1.3, 1.2, -1.0, 1.1, 3.0])
    seed = q.copy()
    seed[5] = 3.0 - 2 * np.pi + 0.01  # the seed sits one turn lower on joint 6
    best = ik(fk(q), seed, LO, HI)
    assert best[5] == pytest.approx(3.0 - 2 * np.pi, abs=1e-9)
    # with joint 6 limited to [0, 2pi] that equivalent is out: the in-limit one comes back
    lo = LO.copy()
    lo[5] = 0.0
    best = ik(fk(q), seed, lo, HI)
    assert best[5] == pytest.approx(3.0, abs=1e-9)
    assert np.all(best >= lo) and np.all(best <= HI)


def test_ik_respects_limits():
    q = np.array([0.4, -1.3, 1.2, -1.0, 1.1, 0.5])
    T = fk(q)
    lo, hi = q - 0.01, q + 0.01  # only q itself is allowed
    np.testing.assert_allclose(ik(T, np.zeros(6), lo, hi), q, atol=1e-9)
    assert ik(T, q, q + 0.02, q + 0.03) is None


def test_ik_none_outside_reach():
    T = np.eye(4)
    T[:3, 3] = [2.0, 0.0, 0.3]  # beyond |a2| + |a3| + wrist
    assert len(ik_all(T)) == 0
    assert ik(T, np.zeros(6), LO, HI) is None
    T[:3, 3] = [0.0, 0.0, 0.8]  # wrist centre inside the cylinder of radius d4 around the base axis
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    assert ik(T, np.zeros(6), LO, HI) is None


def test_ik_rejects_bad_input():
    with pytest.raises(InputError):
        ik_all(np.full((4, 4), np.nan))
    with pytest.raises(InputError):
        ik_all(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(InputError):
        ik(fk(np.zeros(6)), np.zeros(5), LO, HI)


def test_ik_accept_filter():
    q = np.array([0.4, -1.3, 1.2, -1.0, 1.1, 0.5])
    T = fk(q)
    best = ik(T, q, LO, HI, accept=lambda s: abs(s[2] - q[2]) > 0.1)  # forbid q's elbow branch
    assert best is not None and abs(best[2] - q[2]) > 0.1
    np.testing.assert_allclose(fk(best), T, atol=1e-6)


def test_wrap_angle():
    np.testing.assert_allclose(wrap_angle([np.pi, -np.pi, 3 * np.pi, 0.1 - 2 * np.pi, 0.0]),
                               [np.pi, np.pi, np.pi, 0.1, 0.0], atol=1e-12)


def test_flange_tcp():
    T = T_flange_tcp(0.125)
    np.testing.assert_allclose(T[:3, :3], np.eye(3))
    np.testing.assert_allclose(T[:3, 3], [0, 0, 0.125])
    # the TCP is d further along the flange z
    q = np.array([0.1, -1.0, 1.0, -1.5, -1.5, 0.0])
    np.testing.assert_allclose((fk(q) @ T)[:3, 3], fk(q)[:3, 3] + 0.125 * fk(q)[:3, 2], atol=1e-12)
