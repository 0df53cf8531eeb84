"""sim_backend.splits: objects are split by object, deterministically, and the test split holds out objects."""

from __future__ import annotations

import numpy as np
import pybullet_data
import pytest
from pathlib import Path

from cell.config import GripperConfig
from sim_backend.objects import BROKEN_OBJECTS, fits_gripper, unit_extents
from sim_backend.splits import (HOUSEHOLD, SPLITS, extents_fit, household_fits, object_split, random_urdf_assignment,
                                split_from_manifest)

DATA = Path(pybullet_data.getDataPath())


def test_no_object_is_in_two_splits_and_test_holds_no_training_object():
    s = object_split()
    names = {k: set(s.names(k)) for k in SPLITS}
    assert names["train"].isdisjoint(names["val"])
    assert names["train"].isdisjoint(names["test"])
    assert names["val"].isdisjoint(names["test"])
    assert all(n.startswith("ru:") for n in names["train"] | names["val"])
    household = {n for n in names["test"] if n.startswith("hh:")}
    assert len(household) >= 5
    # The household split is exactly the test split's household models.
    assert set(s.names("household")) == household
    ids = {int(n[3:]) for k in SPLITS for n in names[k] if n.startswith("ru:")}
    assert ids == set(range(1000)) - set(BROKEN_OBJECTS)
    assert 0.78 < len(names["train"]) / len(ids) < 0.82


def test_the_split_is_deterministic_and_survives_the_manifest():
    a, b = object_split(), object_split()
    assert a == b and a.fingerprint() == b.fingerprint()
    assert random_urdf_assignment() == random_urdf_assignment()
    assert random_urdf_assignment(seed=1) != random_urdf_assignment()
    again = split_from_manifest(a.to_manifest())
    assert again.fingerprint() == a.fingerprint()
    assert again.objects("test") == a.objects("test")


def test_extents_rule_is_the_object_filter():
    g = GripperConfig().max_width
    for i in (0, 5, 17, 230, 999):
        ext = unit_extents(DATA, i)
        if ext is None:
            continue
        for s in (0.5, 0.6, 0.7, 1.0):
            assert extents_fit(ext, s, g) == fits_gripper(DATA, i, s, g)


def test_household_models_exist_and_fit_the_gripper_across_their_scale_range():
    import pybullet as pb

    from sim_backend.scenes import collision_geometry, sorted_extents

    g = GripperConfig().max_width
    c = pb.connect(pb.DIRECT)
    try:
        found = 0
        for name, (urdf, rng) in HOUSEHOLD.items():
            if not (DATA / urdf).is_file():
                continue
            found += 1
            body = pb.loadURDF(str(DATA / urdf), [0, 0, 1], physicsClientId=c)
            V, F = collision_geometry(pb, c, body)
            assert len(F) > 0, name
            ext = sorted_extents(V)
            assert household_fits(ext, rng, g), f"{name} at {rng}: extents {ext}"
        assert found >= 5
    finally:
        pb.disconnect(c)


def test_unknown_split_is_refused():
    from cell.errors import ConfigError

    with pytest.raises(ConfigError):
        object_split().objects("holdout")
    assert np.all([o.scale[0] <= o.scale[1] for o in object_split().test])
