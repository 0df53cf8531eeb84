"""The table of Universal Robots arms the cell knows: published DH parameters, how the controller names each arm,
and its rated payload. Part of the ground floor (it imports nothing else of the project but the error types).

Adding an arm is one :class:`URModel` entry in :data:`UR_MODELS`: the kinematics, the safety checks, the sim's
URDF, the config's ``robot.model`` choices and the identification of the arm at connect all read this table.

How a controller names its arm: the dashboard's ``get robot model`` answers the arm's family ("UR10") on CB3
and e-Series alike; the controller's software major version tells the generation (3 = CB3, 5 and later =
e-Series). :func:`identify_model` turns the pair into a table entry.

The DH convention is the controller's (and :mod:`planning.kinematics`'): joint ``i`` contributes
``Rz(theta_i + delta_theta_i) Tz(d_i + delta_d_i) Tx(a_i + delta_a_i) Rx(alpha_i + delta_alpha_i)``; the deltas
are the arm's factory calibration (:class:`DHDeltas`, zero for the nominal arm).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from cell.errors import InputError

__all__ = ["DHParams", "DHDeltas", "URModel", "UR_MODELS", "DEFAULT_MODEL", "model_named", "identify_model",
           "generation_of"]

Six = tuple[float, float, float, float, float, float]
_ZERO6: Six = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
_UR_ALPHA: Six = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)


@dataclass(frozen=True)
class DHParams:
    """Standard DH parameters of a 6-axis UR arm (m, rad)."""

    d: Six
    a: Six
    alpha: Six


@dataclass(frozen=True)
class DHDeltas:
    """Per-joint corrections of the nominal DH parameters (m, rad), as a UR controller stores its factory
    calibration (``delta_a``, ``delta_d``, ``delta_alpha``, ``delta_theta`` for joints 1-6)."""

    a: Six = _ZERO6
    d: Six = _ZERO6
    alpha: Six = _ZERO6
    theta: Six = _ZERO6

    def __post_init__(self) -> None:
        for name in ("a", "d", "alpha", "theta"):
            v = getattr(self, name)
            if len(v) != 6 or not all(math.isfinite(float(x)) for x in v):
                raise InputError(f"DH delta_{name} must be 6 finite numbers (one per joint), got {v!r}")
            object.__setattr__(self, name, tuple(float(x) for x in v))

    @property
    def is_zero(self) -> bool:
        return all(x == 0.0 for name in ("a", "d", "alpha", "theta") for x in getattr(self, name))


@dataclass(frozen=True)
class URModel:
    """One arm of the table."""

    key: str                 # the config's name, ``robot.model = "ur10e"``
    name: str                # the name people use and messages print: "UR10e"
    generation: str          # "CB3" or "e-Series"
    reported_as: str         # what the dashboard's ``get robot model`` answers on this arm
    dh: DHParams             # Universal Robots' published nominal DH parameters
    rated_payload_kg: float
    reach_m: float
    link_masses_kg: Six = field(default=_ZERO6)   # published link masses (the sim twin's links), shoulder .. wrist 3
    #: Each link as a cylinder of this radius (m) along its DH offsets, shoulder .. wrist 3: the sim twin's links
    #: and what the planner keeps clear of the bin's walls. A UR10's; an arm with thicker links needs its own.
    link_radii_m: Six = (0.075, 0.06, 0.05, 0.045, 0.045, 0.04)

    @property
    def label(self) -> str:
        return f"{self.name} ({self.generation})"


def _dh(d1: float, a2: float, a3: float, d4: float, d5: float, d6: float) -> DHParams:
    return DHParams(d=(d1, 0.0, 0.0, d4, d5, d6), a=(0.0, a2, a3, 0.0, 0.0, 0.0), alpha=_UR_ALPHA)


#: The arms the cell drives, by config key. Parameters: Universal Robots, "DH parameters for calculations of
#: kinematics and dynamics" (the same table for every controller of a generation).
UR_MODELS: dict[str, URModel] = {m.key: m for m in (
    URModel("ur10", "UR10", "CB3", "UR10", _dh(0.1273, -0.612, -0.5723, 0.163941, 0.1157, 0.0922),
            rated_payload_kg=10.0, reach_m=1.30, link_masses_kg=(7.1, 12.7, 4.27, 2.0, 2.0, 0.365)),
    URModel("ur10e", "UR10e", "e-Series", "UR10", _dh(0.1807, -0.6127, -0.57155, 0.17415, 0.11985, 0.11655),
            rated_payload_kg=12.5, reach_m=1.30, link_masses_kg=(7.369, 13.051, 3.989, 2.1, 1.98, 0.615)),
    URModel("ur5e", "UR5e", "e-Series", "UR5", _dh(0.1625, -0.425, -0.3922, 0.1333, 0.0997, 0.0996),
            rated_payload_kg=5.0, reach_m=0.85, link_masses_kg=(3.761, 8.058, 2.846, 1.37, 1.3, 0.365)),
    URModel("ur16e", "UR16e", "e-Series", "UR16", _dh(0.1807, -0.4784, -0.36, 0.17415, 0.11985, 0.11655),
            rated_payload_kg=16.0, reach_m=0.90, link_masses_kg=(7.369, 10.45, 4.321, 2.18, 2.033, 0.907)),
    URModel("ur20", "UR20", "e-Series", "UR20", _dh(0.2363, -0.862, -0.7287, 0.201, 0.1593, 0.1543),
            rated_payload_kg=20.0, reach_m=1.75, link_masses_kg=(16.343, 29.632, 7.879, 3.054, 3.126, 0.846)),
)}

#: The arm of the sim twin and of ``robot.model = "auto"`` before a controller has said what it is.
DEFAULT_MODEL = "ur10"


def model_named(key: str) -> URModel:
    """The table entry of ``key`` (case-insensitive); InputError listing the known keys otherwise."""
    m = UR_MODELS.get(str(key).strip().lower())
    if m is None:
        raise InputError(f"unknown robot model {key!r}; choose auto or one of {', '.join(sorted(UR_MODELS))}")
    return m


def generation_of(controller_major: int | None) -> str | None:
    """The arm generation of a controller software major version: 3 -> CB3, 5 and later -> e-Series."""
    if controller_major is None:
        return None
    if controller_major == 3:
        return "CB3"
    if controller_major >= 5:
        return "e-Series"
    return None


def identify_model(reported: str, controller_major: int | None) -> URModel | None:
    """The table entry of an arm whose controller answers ``reported`` to ``get robot model`` and runs software
    of major version ``controller_major``; None when the table has no such arm. A controller that names the arm
    itself ("UR10e") is matched by name too."""
    rep = str(reported).strip().upper()
    if not rep:
        return None
    for m in UR_MODELS.values():
        if m.name.upper() == rep and m.name.upper() != m.reported_as.upper():
            return m   # the controller named the arm itself ("UR10e")
    gen = generation_of(controller_major)
    if gen is None:
        return None
    for m in UR_MODELS.values():
        if m.reported_as.upper() == rep and m.generation == gen:
            return m
    return None
