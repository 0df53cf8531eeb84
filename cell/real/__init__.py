"""The real cell: a UR arm (UR10, UR10e, ...) through ur-rtde, a RealSense through pyrealsense2, and a gripper driver.

Every SDK is imported inside the driver that needs it, so ``import cell.real`` works without them and the error
on connect names the package to install (``pip install -e .[real]``, or ``.[l515]`` for an L515).

| module            | device                                                          |
|-------------------|-----------------------------------------------------------------|
| ``ur_arm``        | UR arm: RTDE control/receive/IO and the dashboard (``URArm``)   |
| ``io_gripper``    | a gripper on the tool digital outputs (``DigitalIOGripper``)    |
| ``onrobot``       | OnRobot RG2/RG6 over Modbus TCP via the Compute Box              |
| ``robotiq``       | Robotiq 2F-85/140 through the URCap's socket (port 63352)       |
| ``realsense``     | RealSense D400 / L515, live by serial or from a recording        |
| ``recording``     | RealSense recordings written from our own frames                 |

A gripper or camera driver registers its config name in :mod:`cell.devices` (``@register_gripper``,
``@register_camera``); a built-in driver's module is listed in ``cell.devices.DRIVERS`` (docs/real-grippers.md,
"Adding a gripper").
"""

from __future__ import annotations

from cell.config import CellConfig
from cell.interfaces import Backend
from cell.devices import (CAMERAS, GRIPPERS, check_stroke, gripper_models, make_camera, make_gripper,
                               register_camera, register_gripper)

__all__ = ["CAMERAS", "GRIPPERS", "check_stroke", "gripper_models", "make_camera", "make_gripper",
           "make_real_backend", "register_camera", "register_gripper"]



def make_real_backend(cfg: CellConfig) -> Backend:
    from cell.real.ur_arm import URArm

    arm = URArm(cfg)
    return Backend(camera=make_camera(cfg), arm=arm, gripper=make_gripper(cfg, arm), oracle=None, kind="real")
