"""The kinematic model per UR arm: the table, FK/IK round trips for every arm, calibrated IK, the default UR10's
numerics, the commissioning comparison, and the config's robot.model / robot.calibration."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from cell.config import CellConfig
from cell.errors import ConfigError, InputError
from planning import kinematics, robot_models
from planning.kinematics import DHDeltas, Kinematics, compare_tcp, kinematics_for
from planning.robot_models import UR_MODELS, URModel, identify_model, model_named
from tests.emulators.ur_controller import EMULATED_ARMS, EmulatedArm

LO = np.array([-6.2832, -6.2832, -3.1416, -6.2832, -6.2832, -6.2832])
HI = -LO

#: A factory-calibration-like set: sub-millimetre and milliradian deltas, plus the large opposite d offsets of
#: the three parallel joints (2-4) that UR's calibration of parallel axes produces.
DELTAS = DHDeltas(a=(0.0, 0.00031, -0.00027, 0.00012, 0.0, 0.0),
                  d=(0.00021, 0.0893, -0.1721, 0.0834, 0.00033, 0.0),
                  alpha=(0.0011, -0.0004, 0.0006, 0.0, 0.0008, 0.0),
                  theta=(0.0009, -0.0021, 0.0032, -0.0011, 0.0012, 0.0))


def _regular_joints(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random joints away from the elbow (q3 = 0, pi) and wrist (q5 = 0, pi) singularities."""
    out = []
    while len(out) < n:
        q = rng.uniform(-3.0, 3.0, 6)
        if abs(math.sin(q[2])) > 0.3 and abs(math.sin(q[4])) > 0.3:
            out.append(q)
    return np.array(out)


@pytest.mark.parametrize("key", sorted(UR_MODELS))
def test_fk_ik_round_trip_for_every_arm_of_the_table(key):
    kin = kinematics_for(key)
    rng = np.random.default_rng(11)
    for q in _regular_joints(rng, 25):
        T = kin.fk(q)
        sols = kin.ik_all(T)
        assert 1 <= len(sols) <= 8
        for s in sols:   # every solution reproduces the pose
            np.testing.assert_allclose(kin.fk(s), T, atol=1e-9)
        assert min(np.max(np.abs(kinematics.wrap_angle(s - q))) for s in sols) < 1e-8   # and q is among them
        np.testing.assert_allclose(kin.ik(T, q + 0.002, LO, HI), q, atol=1e-8)   # nearest the seed


def test_arms_differ_so_a_wrong_model_shows():
    q = np.array([1.571, -1.5, 1.5, -1.571, -1.571, 0.0])
    d = np.linalg.norm(kinematics_for("ur10").fk(q)[:3, 3] - kinematics_for("ur10e").fk(q)[:3, 3])
    assert 0.025 < d < 0.04   # the 3 cm a UR10e planned with the CB3 UR10's kinematics is off at home


def test_the_default_ur10_is_the_module_functions_bit_for_bit():
    kin = CellConfig().robot.kinematics()   # robot.model = auto, no calibration: the sim's UR10
    assert kin.model.key == "ur10" and not kin.calibrated and kin.dh is kinematics.UR10_DH
    rng = np.random.default_rng(5)
    for q in rng.uniform(-3, 3, (40, 6)):
        T = kinematics.fk(q)
        assert np.array_equal(kin.fk(q), T)
        assert np.array_equal(kin.ik_all(T), kinematics.ik_all(T))
        assert np.array_equal(kin.ik_solutions(T, q, LO, HI), kinematics.ik_solutions(T, q, LO, HI))
        assert np.array_equal(kin.ik(T, q - 0.1, LO, HI), kinematics.ik(T, q - 0.1, LO, HI))
    # zero deltas are no calibration: the same numerics
    assert Kinematics(UR_MODELS["ur10"], DHDeltas()).deltas is None


@pytest.mark.parametrize("key", ["ur10", "ur10e"])
def test_ik_with_calibration_deltas_lands_on_the_calibrated_arm(key):
    cal, nominal = kinematics_for(key, DELTAS), kinematics_for(key)
    rng = np.random.default_rng(3)
    for q in _regular_joints(rng, 20):
        T = cal.fk(q)
        # the nominal analytic answer misses the calibrated arm by millimetres ...
        q_nom = nominal.ik(T, q, LO, HI)
        assert np.linalg.norm(cal.fk(q_nom)[:3, 3] - T[:3, 3]) > 1e-4
        # ... the refined one does not
        q_cal = cal.ik(T, q + 0.02, LO, HI)
        np.testing.assert_allclose(q_cal, q, atol=1e-8)
        np.testing.assert_allclose(cal.fk(q_cal), T, atol=1e-10)
        for s in cal.ik_all(T):
            np.testing.assert_allclose(cal.fk(s), T, atol=1e-9)
        assert np.allclose(cal.ik_solutions(T, q, LO, HI)[0], q, atol=1e-8)


def test_calibrated_fk_applies_each_delta_where_the_controller_does():
    # theta delta of joint 1 turns the whole arm about the base z axis; d delta of joint 1 lifts it
    q = np.array([0.3, -1.2, 1.1, -1.4, -1.5, 0.2])
    base = kinematics_for("ur10e").fk(q)
    turned = kinematics_for("ur10e", DHDeltas(theta=(0.01, 0, 0, 0, 0, 0))).fk(q)
    c, s = math.cos(0.01), math.sin(0.01)
    Rz = np.array([[c, -s, 0, 0], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(turned, Rz @ base, atol=1e-12)
    lifted = kinematics_for("ur10e", DHDeltas(d=(0.002, 0, 0, 0, 0, 0))).fk(q)
    np.testing.assert_allclose(lifted[:3, 3] - base[:3, 3], [0, 0, 0.002], atol=1e-12)


def test_the_emulators_own_tables_agree_with_the_cells():
    # Two tables written separately from UR's published DH parameters: a typo in either shows here.
    rng = np.random.default_rng(8)
    assert set(EMULATED_ARMS) == set(UR_MODELS)
    for key in UR_MODELS:
        emu, kin = EmulatedArm(key), kinematics_for(key)
        assert EMULATED_ARMS[key][:2] == (kin.model.reported_as, kin.model.generation)
        for q in rng.uniform(-3, 3, (10, 6)):
            np.testing.assert_allclose(emu.fk(q), kin.fk(q), atol=1e-12)
    emu = EmulatedArm("ur10e", {"a": DELTAS.a, "d": DELTAS.d, "alpha": DELTAS.alpha, "theta": DELTAS.theta})
    for q in rng.uniform(-3, 3, (10, 6)):
        np.testing.assert_allclose(emu.fk(q), kinematics_for("ur10e", DELTAS).fk(q), atol=1e-12)


def test_identify_model_from_what_the_controller_reports():
    assert identify_model("UR10", 3).key == "ur10"       # a CB3 controller
    assert identify_model("UR10", 5).key == "ur10e"      # an e-Series controller
    assert identify_model("UR5", 5).key == "ur5e"
    assert identify_model("UR10e", None).key == "ur10e"  # a controller that names the arm itself
    assert identify_model("UR10", None) is None          # no software version: the generation is unknown
    assert identify_model("UR3", 5) is None              # not in the table
    with pytest.raises(InputError, match="ur10e"):
        model_named("ur11")


def test_a_new_arm_is_one_table_entry(monkeypatch):
    # The UR3e from UR's published table: nothing but the entry is added, and config, identification, FK/IK
    # and the sim URDF take it.
    ur3e = URModel("ur3e", "UR3e", "e-Series", "UR3",
                   robot_models._dh(0.15185, -0.24355, -0.2132, 0.13105, 0.08535, 0.0921),
                   rated_payload_kg=3.0, reach_m=0.5, link_masses_kg=(1.98, 3.4445, 1.437, 0.871, 0.805, 0.261))
    monkeypatch.setitem(UR_MODELS, "ur3e", ur3e)
    cfg = CellConfig().with_overrides(robot={"model": "ur3e"})
    kin = cfg.robot.kinematics()
    assert kin.model is ur3e and identify_model("UR3", 5) is ur3e
    q = np.array([0.2, -1.0, 1.3, -1.8, -1.4, 0.5])
    np.testing.assert_allclose(kin.ik(kin.fk(q), q + 0.03, LO, HI), q, atol=1e-8)
    assert np.linalg.norm(kin.fk(np.zeros(6))[:3, 3]) < 0.6   # the small arm's reach, not a UR10's
    from sim_backend.robot_urdf import ur10_gripper_urdf

    urdf = ur10_gripper_urdf(cfg.gripper, LO, HI, kin)
    assert '<robot name="ur3e_parallel_gripper">' in urdf and 'xyz="-0.243550 0 0.000000"' in urdf


def test_config_model_and_calibration_are_validated():
    with pytest.raises(ConfigError, match="robot.model"):
        CellConfig().with_overrides(robot={"model": "ur11"})
    with pytest.raises(ConfigError, match="delta_d"):
        CellConfig().with_overrides(robot={"calibration": {"delta_d": [0, 0, 120, 0, 0, 0]}})   # mm, not m
    cfg = CellConfig().with_overrides(robot={"model": "UR10e", "calibration": {"delta_theta": [0.001, 0, 0, 0, 0, 0]}})
    kin = cfg.robot.kinematics()
    assert kin.model.key == "ur10e" and kin.calibrated and kin.deltas.theta[0] == 0.001
    with pytest.raises(ConfigError, match="park_joints"):
        CellConfig().with_overrides(motion={"park_joints": [0, 0, 4.0, 0, 0, 0]})   # beyond joint 3's limit
    assert CellConfig().motion.park == CellConfig().motion.home_joints


def test_commissioning_levels_and_messages():
    T = kinematics.fk(np.array([1.571, -1.5, 1.5, -1.571, -1.571, 0.0]))

    def off(dx: float, rot: float = 0.0):
        U = T.copy()
        U[0, 3] += dx
        c, s = math.cos(rot), math.sin(rot)
        U[:3, :3] = U[:3, :3] @ np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
        return compare_tcp("UR10e", T, U)

    assert off(0.0).level == "ok" and off(0.0).advice == ""
    assert off(0.0004).line == "kinematics: model UR10e, TCP deviation 0.4 mm, 0.00 deg"
    w = off(0.002)
    assert w.level == "warn" and w.ok and "robot.calibration" in w.advice
    f = off(0.006)
    assert f.level == "fail" and not f.ok
    assert all(s in f.advice for s in ("robot.model", "TCP offset", "robot.calibration"))
    r = off(0.0, math.radians(1.5))
    assert r.level == "fail" and r.line.endswith("1.50 deg")
    m = dataclasses.replace(off(0.0), mismatch="robot.model = \"ur10\" but the controller reports a UR10e")
    assert m.level == "fail" and m.advice.startswith("robot.model = \"ur10\"")
