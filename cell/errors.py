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


class ArmError(DeviceError):
    pass


class GripperError(DeviceError):
    pass


class PlanningError(CellError):
    """A planner could not produce a result for a reason other than 'no grasp found'."""


class UnreachableError(PlanningError):
    """A pose has no inverse-kinematics solution within the joint limits."""
