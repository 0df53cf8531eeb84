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
| ``stroke``        | the grippers' check of ``gripper.max_width`` against the stroke  |
"""

from __future__ import annotations

from cell.config import CellConfig
from cell.errors import ConfigError
from cell.interfaces import Backend


def make_gripper(cfg: CellConfig, arm):
    model = cfg.gripper.model
    if model in ("onrobot_rg2", "onrobot_rg6"):
        from cell.real.onrobot import OnRobotGripper

        return OnRobotGripper(cfg)
    if model in ("robotiq_2f85", "robotiq_2f140"):
        from cell.real.robotiq import RobotiqGripper

        return RobotiqGripper(cfg)
    if model == "digital_io":
        from cell.real.io_gripper import DigitalIOGripper

        return DigitalIOGripper(cfg, arm)
    raise ConfigError(f"gripper.model {model!r} has no real driver; choose onrobot_rg2, onrobot_rg6, "
                      "robotiq_2f85, robotiq_2f140 or digital_io for --backend real")


def make_real_backend(cfg: CellConfig) -> Backend:
    from cell.real.realsense import RealSenseCamera
    from cell.real.ur_arm import URArm

    arm = URArm(cfg)
    return Backend(camera=RealSenseCamera(cfg), arm=arm, gripper=make_gripper(cfg, arm), oracle=None, kind="real")
