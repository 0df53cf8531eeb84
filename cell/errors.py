"""Error types. One root, :class:`CellError`; every message names what failed and how to fix it."""

from __future__ import annotations


class CellError(Exception):
    """Root of every error the cell raises on purpose."""


class ConfigError(CellError):
    """The configuration is missing, unreadable or has a bad value (the message names the field)."""


class InputError(CellError, ValueError):
    """A function got data it cannot use (wrong shape, NaN, empty); nothing was changed."""


class DeviceError(CellError):
    """A device (camera, arm, gripper) failed or cannot be reached; the message names the device."""


class CameraError(DeviceError):
    pass


class KinematicsError(ConfigError):
    """The arm's controller computes another TCP than the cell's kinematic model: the configured model, TCP
    offset or calibration is not this arm's."""


class ArmError(DeviceError):
    pass


class LatchedStopError(ArmError):
    """The arm is already in a protective, emergency or safeguard stop when the cell connects; ``safety`` is the
    controller's name of the stop (e.g. ``PROTECTIVE_STOP``)."""

    def __init__(self, message: str, safety: str):
        super().__init__(message)
        self.safety = safety


class GripperError(DeviceError):
    pass


class PlanningError(CellError):
    """A planner could not produce a result for a reason other than 'no grasp found'."""


class UnreachableError(PlanningError):
    """A pose has no inverse-kinematics solution within the joint limits."""
