"""The cell's validated configuration (TOML → pydantic).

Every field has the paper's or the sim cell's default, so an empty file is a valid sim config. A bad value
fails at start with :class:`cell.errors.ConfigError` naming the field and the fix.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Callable, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from cell.errors import ConfigError
from cell.types import BinGeometry

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class GripperConfig(_Section):
    """Parallel two-finger gripper. Defaults: OnRobot RG2 (110 mm stroke), the paper's gripper family."""

    model: str = Field("sim", description="sim, or a real gripper registered in cell/devices.py: "
                       "onrobot_rg2, onrobot_rg6, robotiq_2f85, robotiq_2f140, digital_io (docs/real-grippers.md)")
    max_width: float = Field(0.110, gt=0.02, le=0.20, description="maximum opening between the pads, m")
    min_width: float = Field(0.0, ge=0.0, description="width when fully closed, m")
    force: float = Field(40.0, gt=0.0, le=200.0, description="closing force, N (40: an RG2's rated grip)")
    finger_length: float = Field(0.075, gt=0.01, le=0.25, description="pad centre below the palm, m")
    finger_width: float = Field(0.020, gt=0.002, le=0.06, description="pad size along the closing axis' normal, m")
    finger_thickness: float = Field(0.012, gt=0.002, le=0.04, description="pad size along the closing axis, m")
    palm_depth: float = Field(0.05, gt=0.0, le=0.2, description="gripper body height above the fingers, m")
    palm_width: float = Field(0.09, gt=0.01, le=0.3, description="gripper body size along the closing axis, m")
    palm_thickness: float = Field(0.05, gt=0.01, le=0.2, description="gripper body size across it, m")
    object_detect_width: float = Field(0.004, ge=0.0, description="stalled wider than this = object held, m")
    release_tolerance: float = Field(
        0.01, ge=0.0, le=0.05,
        description="the release's open is done when the fingers stand within this of the full opening; stopped "
                    "further short, something is caught between them and the cycle is not a pick, m (a gripper "
                    "without width feedback is not checked)")
    approach_clearance: float = Field(0.008, ge=0.0, le=0.05,
                                      description="gap between each contact and its open pad on approach, m")
    approach_clearance_max: float = Field(0.012, ge=0.0, le=0.05,
                                          description="the pads open up to this far outside the contacts where the "
                                          "swept-gripper check finds room (then halfway), m; at most "
                                          "approach_clearance: always that")
    sweep_side_tolerance: float = Field(
        0.0, ge=0.0, le=0.01,
        description="the swept-gripper check's boxes shrink by this much across the approach (their faces toward "
                    "the contacts and beside the pads) against the bin cloud, m; along the approach they shrink by "
                    "2 mm, for the noise of the surface below the finger tips (docs/benchmarks.md, The swept check "
                    "across the approach)")
    room_first: bool = Field(False, description="of the clear grasps kept to try, those the swept-gripper check "
                             "finds room beside the pads for at approach_clearance_max go first, then halfway, then "
                             "the rest, in rank order within each; false: rank order alone (docs/benchmarks.md, "
                             "Room beside the pads first)")
    # Networked real grippers (cell/real/onrobot.py, cell/real/robotiq.py; docs/real-grippers.md).
    host: str | None = Field(None, description="OnRobot Compute Box IP (default 192.168.1.1) or, for a Robotiq "
                                               "URCap, the UR controller (default robot.host)")
    port: int | None = Field(None, ge=1, le=65535, description="default: 502 (Modbus TCP) / 63352 (URCap)")
    modbus_unit: int = Field(65, ge=0, le=255, description="Modbus unit id of the OnRobot RG device")
    timeout_s: float = Field(2.0, gt=0.0, le=30.0, description="connect / reply timeout of a gripper link, s")
    motion_timeout_s: float = Field(6.0, gt=0.0, le=60.0, description="an open/close longer than this fails, s")
    activation_timeout_s: float = Field(10.0, gt=0.0, le=60.0, description="Robotiq activation on connect, s")
    speed: float = Field(1.0, gt=0.0, le=1.0, description="finger speed as a fraction of the gripper's top "
                         "speed (Robotiq; the sim gripper: of 220 mm/s between the pads)")

    @field_validator("model")
    @classmethod
    def _model(cls, v: str) -> str:
        if v == "sim":
            return v
        from cell.devices import gripper_models  # the registered names, without importing any SDK

        models = gripper_models()
        if v not in models:
            raise ValueError(f"gripper.model must be sim or a registered real gripper: {', '.join(models)}")
        return v

    def pregrasp_opening(self, width: float, clearance: float | None = None) -> float:
        """Opening for the approach to a grasp of ``width``: the contacts plus the clearance on each side
        (default ``approach_clearance``)."""
        c = self.approach_clearance if clearance is None else clearance
        return float(min(self.max_width, width + 2 * c))

    def approach_opening(self, grasp) -> float:
        """The opening the approach to ``grasp`` starts with: its own (:attr:`cell.types.Grasp.opening`), else
        :meth:`pregrasp_opening`."""
        return float(grasp.opening) if grasp.opening is not None else self.pregrasp_opening(grasp.width)

    @property
    def d(self) -> float:
        """Distance from the finger baseline (pad centres) to the gripper base (flange), eq. (1)."""
        return self.finger_length + self.palm_depth


class BinConfig(_Section):
    center: tuple[float, float, float] = (0.70, 0.0, 0.0)
    size_x: float = Field(0.60, gt=0.05, le=2.0)
    size_y: float = Field(0.40, gt=0.05, le=2.0)
    wall_height: float = Field(0.15, gt=0.0, le=1.0)
    wall_thickness: float = Field(0.01, gt=0.0, le=0.1)
    x_limit: float | None = Field(None, description="approach-region half size on the top plane; default size_x/2")
    y_limit: float | None = Field(None, description="approach-region half size on the top plane; default size_y/2")

    def geometry(self) -> BinGeometry:
        return BinGeometry(
            center=tuple(float(v) for v in self.center),
            size_x=self.size_x,
            size_y=self.size_y,
            wall_height=self.wall_height,
            wall_thickness=self.wall_thickness,
            x_limit=self.x_limit if self.x_limit is not None else self.size_x / 2,
            y_limit=self.y_limit if self.y_limit is not None else self.size_y / 2,
        )


#: RealSense depth presets by device family (names of ``rs.rs400_visual_preset`` and ``rs.l500_visual_preset``).
D400_PRESETS = ("custom", "default", "hand", "high_accuracy", "high_density", "medium_density")
L500_PRESETS = ("custom", "default", "no_ambient_light", "low_ambient_light", "max_range", "short_range")
#: The names ``camera.preset`` accepts.
CAMERA_PRESETS = ("auto",) + tuple(dict.fromkeys(D400_PRESETS + L500_PRESETS))
#: What ``auto`` means: the preset for a bin about 1 m below the camera.
AUTO_PRESET = {"D400": "high_accuracy", "L500": "short_range"}


class CameraConfig(_Section):
    """Depth camera. Sim defaults model an L515 about 1 m above the bin (640x480; 1024x768 optional)."""

    serial: str | None = None
    recording: str | None = Field(None, description="play a .db3/.bag recording instead of a live camera")
    preset: str = Field("auto", description="RealSense depth preset: auto (L515 short_range, D400 high_accuracy) "
                        "or a name of the device's family (cell/config.py CAMERA_PRESETS)")
    fps: int = Field(30, description="real: stream rate of depth and colour, Hz (6, 15, 30, 60, 90)")
    loop_recording: bool = Field(False, description="real: play camera.recording again from the start at its end")
    width: int = 640
    height: int = 480
    fx: float | None = Field(None, description="override; default: L515-like 70 deg horizontal field of view")
    fy: float | None = None
    height_above_bin: float = Field(1.0, gt=0.3, le=3.0, description="sim: camera above the bin floor, m")
    depth_noise: bool = True
    depth_noise_std: float = Field(0.001, ge=0.0, le=0.02, description="sim: depth noise at 1 m, m")
    timeout_s: float = Field(2.0, gt=0.0)
    T_base_camera: list[list[float]] | None = Field(None, description="real: from hand-eye calibration")

    @field_validator("preset")
    @classmethod
    def _preset(cls, v: str) -> str:
        if v not in CAMERA_PRESETS:
            raise ValueError(f"camera preset must be one of {', '.join(CAMERA_PRESETS)}")
        return v

    @field_validator("fps")
    @classmethod
    def _fps(cls, v: int) -> int:
        if v not in (6, 15, 30, 60, 90):
            raise ValueError("camera fps must be 6, 15, 30, 60 or 90 (RealSense stream rates)")
        return v

    @field_validator("width")
    @classmethod
    def _w(cls, v: int) -> int:
        if v not in (640, 1024, 1280, 320):
            raise ValueError("camera width must be 320, 640, 1024 or 1280 (L515/D400 depth modes)")
        return v

    @model_validator(mode="after")
    def _aspect(self) -> "CameraConfig":
        if self.height <= 0 or self.height > self.width:
            raise ValueError(f"camera height {self.height} must be in (0, width]")
        if self.T_base_camera is not None:
            T = np.asarray(self.T_base_camera, dtype=float)
            if T.shape != (4, 4):
                raise ValueError("camera.T_base_camera must be a 4x4 nested list")
        return self


class PerceptionConfig(_Section):
    """Step 1 (PGA tiles) and step 2 (contacts) parameters. Defaults follow the paper."""

    tiles_x: int = Field(10, ge=1, le=40, description="tiles along the bin's x axis (10 x 6 = the paper's 60)")
    tiles_y: int = Field(6, ge=1, le=40)
    tile_size: float = Field(0.14, gt=0.02, le=1.0, description="tile side on the bin floor, m (> max opening)")
    tile_pixels: int = Field(32, ge=8, le=256, description="tile side after resizing, for the CNN")
    top_k: int = Field(2, ge=1, le=60, description="PGAs passed to step 2 (paper: 2)")
    min_couples: int = Field(5, ge=1, description="antipodal couples that make a tile a PGA (paper: 5)")
    gradient_threshold: float = Field(0.25, gt=0.0, description="depth-gradient magnitude of a contour, m/m")
    couple_angle_tol_deg: float = Field(20.0, gt=0.0, le=60.0)
    finger_clearance: float = Field(0.015, gt=0.0, description="free depth beside a contour for a finger, m")
    voxel_size: float = Field(0.003, gt=0.0, le=0.02, description="cloud downsampling, m")
    normal_radius: float = Field(0.012, gt=0.0, le=0.1)
    outlier_neighbors: int = Field(12, ge=2)
    outlier_std_ratio: float = Field(2.0, gt=0.0)
    friction: float = Field(0.5, gt=0.0, le=2.0, description="friction coefficient mu of the cone test")
    baseline_angle_min_deg: float = Field(60.0, ge=0.0, le=90.0,
                                          description="the baseline's angle to vertical, least (the paper's rule, "
                                                      "for the labels and the planners)")
    baseline_angle_max_deg: float = Field(120.0, ge=90.0, le=180.0, description="and most")
    max_baseline_tilt_deg: float = Field(
        20.0, ge=0.0, le=90.0,
        description="planners: the steepest baseline they grasp along, in degrees from horizontal (the approach's "
                    "tilt from vertical), within the baseline_angle rule; 90: that rule alone. Steeper grasps held "
                    "far less often (the forearm met the bin's wall, objects slipped: docs/method.md)")
    side_slope: bool = Field(
        False, description="rim couples (perception/edge_contacts.py): measure the slope of the side below each "
                           "rim where the camera sees it (a cone, a chamfer, a wedge's face) and refuse couples "
                           "whose sides lean out of the friction cone; false: every side is taken as vertical. "
                           "For parts with sloped sides (docs/own-objects.md): fewer grasps that slip, more rounds "
                           "that end with no grasp")
    follow_slopes: bool = Field(
        False, description="rim couples (perception/edge_contacts.py): measure a rim's drop down the surface the "
                           "camera sees outward of it while it keeps falling, so a contact on a rounded part's "
                           "flank (a ball, a lying cylinder) goes as deep as on a vertical side, near its widest "
                           "line; false: the drop within the rim's 8 mm neighbourhood, which puts such contacts "
                           "just below the pixel, high on the part")
    contacts_to_side: bool = Field(
        False, description="rim couples (perception/edge_contacts.py): move each contact out along its rim's "
                           "outward direction to the last pixel the camera sees at or above the contact's height "
                           "(a flat top's edge, a sloped side at that height), so the couple's width is the part's "
                           "and the pads open outside its sides; false: the contact stays below its rim pixel, up "
                           "to 8 mm inside the edge")
    max_contact_depth: float = Field(
        0.02, gt=0.003, le=0.06,
        description="rim couples (perception/edge_contacts.py): the deepest a contact sits below its rim, m (half "
                    "the rim's drop, leaving the finger tip 10 mm above what lies below, at most this)")
    free_radius: float = Field(0.03, gt=0.0, le=0.1, description="free sphere around contacts (labels), m")
    score_threshold: float = Field(0.5, gt=0.0, lt=1.0, description="O-PointNet point score threshold")
    max_candidates: int = Field(400, ge=1, description="contact candidates kept per tile (speed bound)")
    refine_learned: bool = Field(True, description="learned planner: grasps are the rim couples of the depth image "
                                 "near O-PointNet's positive points (perception/edge_contacts.py); false = the "
                                 "paper's eqs. 1-4 at each point")
    next_pgas: bool = Field(True, description="learned planner: when the top-k PGAs give no grasp clear of "
                            "collisions, search the next k PGAs (PGAs-Net score >= 0.5), and so on")
    fallback_rims: bool = Field(True, description="learned planner: when no PGA gives a clear grasp, search the "
                                "geometric rule's rim couples (without O-PointNet) in every tile before giving up")
    max_grasp_width: float = Field(0.08, gt=0.0, le=0.3,
                                   description="learned planner: the widest rim couple of its searches, m; wider "
                                               "ones (up to the gripper's stroke) only in the relaxed last search")
    fallback_relaxed: bool = Field(True, description="learned planner: when the rim couples give no clear grasp "
                                   "either, search them with the swept-gripper check alone deciding the fingers' "
                                   "room and the whole stroke, then tilted 10 and 20 deg about their baseline, "
                                   "then all of these with the pads opened wider (relaxed_clearances), then the "
                                   "tilted ones raised (relaxed_raise_tilts), before giving up")
    relaxed_clearances: tuple[Annotated[float, Field(ge=0.0, le=0.06)], ...] = Field(
        (0.012, 0.02, 0.03), description="learned planner: in the relaxed last search, the pads' distances outside "
        "the contacts for the approach tried after gripper.approach_clearance, each in turn, smallest first, m (the "
        "opening at most the stroke); empty: none")
    relaxed_raise_tilts: bool = Field(
        True, description="learned planner: last in the relaxed search, its tilted couples raised by as much as the "
        "tilt lowered their finger tips (a tilted finger's corner dips below the tips of the upright grasp), at "
        "gripper.approach_clearance and then at each of relaxed_clearances")
    cloud_points: int = Field(1024, ge=64, le=8192, description="points per PGA cloud fed to O-PointNet")
    pga_model: str = Field("perception/models/pgas_net.pt", description="PGAs-Net weights; in a config file a "
                           "relative path is relative to that file (the default: the shipped weights)")
    contact_model: str = Field("perception/models/o_pointnet.pt", description="O-PointNet weights; relative "
                               "like pga_model")
    ranking: Literal["height", "outcome"] = Field(
        "height", description="learned planner: how its grasps are ranked; height: the paper's rule, the highest "
                              "first; outcome: by the grasp-quality model's probability of holding "
                              "(perception/grasp_quality.py), the highest first among equal ones")
    quality_model: str = Field("perception/models/grasp_quality.pt",
                               description="grasp-quality weights (ranking = outcome); relative like pga_model")

    @model_validator(mode="after")
    def _angles(self) -> "PerceptionConfig":
        if self.baseline_angle_min_deg >= self.baseline_angle_max_deg:
            raise ValueError("perception.baseline_angle_min_deg must be below baseline_angle_max_deg")
        return self

    def grasp_baseline_window(self) -> tuple[float, float]:
        """The planners' baseline window, degrees from vertical: the baseline_angle rule narrowed to
        ``90 -+ max_baseline_tilt_deg`` (never empty: both hold 90)."""
        t = self.max_baseline_tilt_deg
        return max(self.baseline_angle_min_deg, 90.0 - t), min(self.baseline_angle_max_deg, 90.0 + t)


class MotionConfig(_Section):
    joint_speed: float = Field(1.5, gt=0.0, le=3.14, description="rad/s")
    joint_accel: float = Field(3.0, gt=0.0, le=40.0, description="rad/s^2")
    linear_speed: float = Field(0.4, gt=0.0, le=1.0, description="m/s")
    linear_accel: float = Field(1.5, gt=0.0, le=10.0, description="m/s^2")
    approach_speed: float = Field(0.2, gt=0.0, le=1.0, description="last straight segment to the grasp, m/s")
    pregrasp_distance: float = Field(0.10, gt=0.0, le=0.5, description="back-off along -a before the grasp, m")
    pregrasp_above_rim: float = Field(0.03, ge=0.0, le=0.5,
                                      description="the pre-grasp is at least this far above the bin's top plane, m")
    lift_height: float = Field(0.20, gt=0.0, le=0.8, description="lift above the bin's top plane, m")
    arm_bin_clearance: float = Field(
        0.003, ge=0.0, le=0.2,
        description="the arm's links keep at least this far from the bin's walls on the approach and lift, m "
                    "(as the gripper's swept check keeps from the bin)")
    # Home is where the camera captures from: out of its view, above the place bin (so placing ends at home).
    home_joints: tuple[float, float, float, float, float, float] = (
        1.571, -1.5, 1.5, -1.571, -1.571, 0.0)
    place_joints: tuple[float, float, float, float, float, float] = (
        1.571, -1.5, 1.5, -1.571, -1.571, 0.0)
    #: Where a run leaves the arm (through the safety checks, when it ended safely); None: home_joints.
    park_joints: tuple[float, float, float, float, float, float] | None = None
    joint_lower: tuple[float, float, float, float, float, float] = (
        -6.2832, -6.2832, -3.1416, -6.2832, -6.2832, -6.2832)
    joint_upper: tuple[float, float, float, float, float, float] = (
        6.2832, 6.2832, 3.1416, 6.2832, 6.2832, 6.2832)

    @model_validator(mode="after")
    def _limits(self) -> "MotionConfig":
        lo, hi = np.asarray(self.joint_lower), np.asarray(self.joint_upper)
        if np.any(lo >= hi):
            raise ValueError("motion.joint_lower must be below motion.joint_upper for every joint")
        for name in ("home_joints", "place_joints", "park_joints"):
            if getattr(self, name) is None:
                continue
            q = np.asarray(getattr(self, name))
            if np.any(q < lo) or np.any(q > hi):
                raise ValueError(f"motion.{name} is outside the joint limits")
        return self

    @property
    def park(self) -> tuple[float, float, float, float, float, float]:
        """Where a run ends: ``park_joints``, or ``home_joints`` when no park pose is configured."""
        return self.park_joints if self.park_joints is not None else self.home_joints


class CycleConfig(_Section):
    retries_per_capture: int = Field(2, ge=0, le=20, description="next candidates tried before re-capture")
    max_consecutive_failures: int = Field(3, ge=1, le=100, description="failed cycles in a row that end the run")
    no_grasp_limit: int = Field(2, ge=1, le=100, description="captures in a row with no grasp that end the run")
    failed_grasp_memory: int = Field(2, ge=0, le=100,
                                     description="the last N failed grasps are remembered across captures (base "
                                                 "frame); later candidates near one are not tried. 0: off")
    failed_grasp_radius: float = Field(0.025, ge=0.0, le=0.2,
                                       description="m; a candidate whose centre is closer than this to a "
                                                   "remembered failed grasp is skipped, unless it closes "
                                                   "along another line (failed_grasp_angle)")
    failed_grasp_defer: float = Field(0.0, ge=0.0, le=0.3,
                                      description="m; after a failed attempt, the candidates whose centre lies "
                                                  "within this of a remembered failed grasp (most likely the same "
                                                  "object) are tried after all others, on later captures and on "
                                                  "the retries of the same capture: another object goes first "
                                                  "(0.04 measured in docs/benchmarks.md). 0: off")
    failed_grasp_angle: float = Field(30.0, ge=0.0, le=90.0,
                                      description="deg; a candidate near a remembered failed grasp whose closing "
                                                  "line differs from that grasp's by more than this is a "
                                                  "different grasp of the object and is tried. 90: never")
    max_cycles: int = Field(50, ge=1)
    recovery_timeout_s: float = Field(3600.0, gt=0.0,
                                      description="wait this long for the operator's confirmation after a "
                                                  "protective stop, then end the run")
    max_recoveries: int = Field(20, ge=0, le=10000, description="protective-stop recoveries per run")
    reconnect_wait_s: float = Field(60.0, gt=0.0, description="wait this long for an arm that is reconnecting "
                                                               "by itself after a lost link, then end the run")
    tick_hz: float = Field(100.0, gt=0.0, le=2000.0,
                           description="real cell: the tree is ticked at this rate (the sim ticks as fast as "
                                       "its physics steps)")
    timeout_s: float = Field(300.0, gt=0.0, description="a cycle running longer than this (wall) is stopped as "
                                                        "hung, the arm is stopped, and the run ends")


class SimConfig(_Section):
    objects: int = Field(10, ge=0, le=60)
    seed: int = 0
    object_scale: tuple[float, float] = (0.55, 0.70)
    physics_hz: int = Field(480, ge=60, le=2000,
                            description="physics steps per sim second while the cell runs (the drop: drop_physics_hz); "
                                        "docs/benchmarks.md, 'The physics'")
    solver_iterations: int = Field(100, ge=1, le=500, description="contact solver iterations per step")
    drop_physics_hz: int = Field(
        480, ge=0, le=2000, description="the rate the objects are dropped into the bin and settled at, whatever "
                                        "physics_hz: the same seed makes the same scene at any physics_hz, so two "
                                        "rates are compared on the same scenes; 0: physics_hz")
    time_scale: float = Field(0.0, ge=0.0, le=10.0, description="0: as fast as possible; 1: real time")
    poll_dt: float = Field(0.05, gt=0.0, le=1.0, description="sim seconds advanced per motion poll")
    gui: bool = False
    objects_dir: str | None = Field(
        None, description="a folder of the user's parts (STL/OBJ/PLY meshes or URDFs, optional objects.toml) "
                          "dropped instead of the built-in objects (sim_backend/user_objects.py); object_split and "
                          "object_scale then do not apply, object_density and object_friction only where the "
                          "folder sets nothing")
    object_split: Literal["all", "train", "val", "test", "household"] = Field(
        "all", description="which objects scenes draw from (sim_backend/splits.py); all: every random_urdfs object; "
                           "household: the test split's household models alone")
    object_density: tuple[float, float] | None = Field(
        (300.0, 1200.0), description="kg/m^3 range; mass = density x convex-hull volume. None: object_mass")
    object_mass: float = Field(0.1, gt=0.0, le=5.0, description="kg, when object_density is None")
    object_friction: tuple[float, float] = Field(
        (0.4, 0.8), description="range of each object's friction coefficient (pads are rubber, mu = 1)")
    object_rolling_friction: float = Field(
        0.001, ge=0.0, le=0.01,
        description="each object's rolling resistance, m: the lever of the torque that resists rolling per newton "
                    "of contact force (pybullet's rollingFriction; times the other body's friction). Without it a "
                    "lying shaft or a ball pushed once rolls until a wall stops it; 1 mm is a hard part on a "
                    "plastic bin floor. 0: none")

    coupled_fingers: bool = Field(
        True, description="the two fingers move as one, as a parallel gripper's linkage makes them (a gear "
                          "constraint between the finger joints): a held part cannot slide along the closing "
                          "line with both fingers. false: each finger is force-controlled on its own")

    @field_validator("drop_physics_hz")
    @classmethod
    def _drop_rate(cls, v):
        if 0 < v < 60:
            raise ValueError(f"drop_physics_hz = {v}: 0 (the cell's physics_hz) or at least 60")
        return v

    @field_validator("object_density", "object_friction", "object_scale")
    @classmethod
    def _range(cls, v):
        if v is not None and not (0 < v[0] <= v[1]):
            raise ValueError(f"range {v} must satisfy 0 < low <= high")
        return v


_SIX_ZEROS = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


class DHCalibrationConfig(_Section):
    """The arm's factory calibration: per-joint corrections of the nominal DH parameters, as the controller
    stores them (``delta_a``, ``delta_d``, ``delta_alpha``, ``delta_theta``, joints 1-6; m and rad). Forward
    kinematics uses the corrected chain; inverse kinematics refines its analytic answer onto it."""

    delta_a: tuple[float, float, float, float, float, float] = Field(_SIX_ZEROS, description="m")
    delta_d: tuple[float, float, float, float, float, float] = Field(_SIX_ZEROS, description="m")
    delta_alpha: tuple[float, float, float, float, float, float] = Field(_SIX_ZEROS, description="rad")
    delta_theta: tuple[float, float, float, float, float, float] = Field(_SIX_ZEROS, description="rad")

    @model_validator(mode="after")
    def _finite(self) -> "DHCalibrationConfig":
        for name in ("delta_a", "delta_d"):
            if any(not math.isfinite(v) or abs(v) > 1.0 for v in getattr(self, name)):
                raise ValueError(f"robot.calibration.{name} must be 6 finite lengths within +-1 m (metres, "
                                 "not millimetres)")
        for name in ("delta_alpha", "delta_theta"):
            if any(not math.isfinite(v) or abs(v) > math.pi for v in getattr(self, name)):
                raise ValueError(f"robot.calibration.{name} must be 6 finite angles within +-pi (radians)")
        return self

    def deltas(self):
        from planning.robot_models import DHDeltas

        return DHDeltas(a=self.delta_a, d=self.delta_d, alpha=self.delta_alpha, theta=self.delta_theta)


class RobotConfig(_Section):
    host: str = "192.168.1.10"
    model: str = Field("auto", description="auto (the sim: UR10; a real arm: what its controller reports) or a "
                                           "key of planning/robot_models.py UR_MODELS (ur10, ur10e, ...)")
    calibration: DHCalibrationConfig | None = Field(None, description="the arm's factory DH deltas")
    frequency: float = Field(500.0, gt=0.0, le=500.0)
    payload: float = Field(1.0, ge=0.0, le=35.0, description="kg, gripper included (at most the model's rating)")
    # -- real UR10 through ur-rtde (cell/real/ur_arm.py, docs/real-arm.md) --
    payload_cog: tuple[float, float, float] = Field(
        (0.0, 0.0, 0.05), description="payload centre of gravity in the flange frame, m")
    max_joint_speed: float = Field(2.0, gt=0.0, le=3.14, description="joint moves are clipped to this, rad/s")
    max_joint_accel: float = Field(4.0, gt=0.0, le=40.0, description="rad/s^2")
    max_linear_speed: float = Field(0.5, gt=0.0, le=3.0, description="linear moves are clipped to this, m/s")
    max_linear_accel: float = Field(2.0, gt=0.0, le=150.0, description="m/s^2")
    stop_joint_decel: float = Field(4.0, gt=0.0, le=40.0, description="stop() of a joint move, rad/s^2")
    stop_linear_decel: float = Field(4.0, gt=0.0, le=150.0, description="stop() of a linear move, m/s^2")
    joint_tolerance: float = Field(0.002, gt=0.0, le=0.1, description="a joint move reached its target, rad")
    position_tolerance: float = Field(0.002, gt=0.0, le=0.05, description="a linear move reached it, m")
    reconnect_attempts: int = Field(3, ge=0, le=100, description="after a lost link, then the run ends")
    reconnect_backoff_s: float = Field(0.5, ge=0.0, le=60.0, description="first wait between attempts (doubles)")
    recover_timeout_s: float = Field(10.0, gt=0.0, le=120.0,
                                     description="recover(): wait this long for NORMAL and the control script")
    stale_data_s: float = Field(0.25, gt=0.0, le=2.5,
                                description="no new RTDE data for this long = link down: reported, no commands sent")
    # A gripper on the tool digital outputs (gripper.model = "digital_io", cell/real/io_gripper.py).
    io_open_output: int = Field(0, ge=0, le=1, description="tool digital output that opens the gripper")
    io_close_output: int | None = Field(1, ge=0, le=1, description="tool output that closes it; None: open low")
    io_object_input: int | None = Field(None, ge=0, le=1, description="tool digital input high = object held")
    io_actuation_s: float = Field(0.3, ge=0.0, le=5.0, description="time the fingers take to open or close, s")

    @field_validator("model")
    @classmethod
    def _model(cls, v: str) -> str:
        from planning.robot_models import UR_MODELS

        key = v.strip().lower()
        if key != "auto" and key not in UR_MODELS:
            raise ValueError(f"robot.model must be auto or one of {', '.join(sorted(UR_MODELS))}")
        return key

    def kinematics(self, model: str | None = None):
        """The :class:`planning.kinematics.Kinematics` of ``model`` (default: ``robot.model``; ``auto`` before
        a controller has named its arm: the default UR10), with ``robot.calibration`` when configured."""
        from planning.kinematics import kinematics_for
        from planning.robot_models import DEFAULT_MODEL

        key = model or self.model
        if key == "auto":
            key = DEFAULT_MODEL
        return kinematics_for(key, self.calibration.deltas() if self.calibration is not None else None)


class SafetyConfig(_Section):
    """Limits every commanded motion is checked against (cell/safety.py), in sim and on the real cell."""

    workspace_lower: tuple[float, float, float] = Field(
        (-0.40, -1.20, -0.05), description="base-frame box corner for the TCP and the wrist/elbow frames, m")
    workspace_upper: tuple[float, float, float] = Field((1.30, 0.60, 1.45), description="opposite corner, m")
    min_tcp_height_above_floor: float = Field(0.005, ge=-0.05, le=0.5,
                                              description="the TCP never goes lower above the bin floor, m")

    @model_validator(mode="after")
    def _box(self) -> "SafetyConfig":
        if any(lo >= hi for lo, hi in zip(self.workspace_lower, self.workspace_upper)):
            raise ValueError("safety.workspace_lower must be below safety.workspace_upper on every axis")
        return self


class LoggingConfig(_Section):
    directory: str = "logs"
    level: Literal["debug", "info", "warning", "error"] = "info"
    record_images: bool = True
    # Rotation (cell/recorder/rotating.py RotatingRecorder): a new, standalone file at the first cycle end past a limit.
    rotate_mb: float | None = Field(None, gt=0.0, description="start a new MCAP file past this size, MB")
    rotate_cycles: int | None = Field(None, ge=1, description="start a new MCAP file every this many cycles")


class FaultsConfig(_Section):
    """Sim fault injection (sim_backend/faults.py, docs/faults.md); nothing is injected by default."""

    inject: tuple[str, ...] = Field((), description="faults as NAME or NAME@CYCLE, e.g. protective_stop@3")
    rate: float = Field(0.0, ge=0.0, le=1.0, description="probability per cycle of one fault drawn from pool")
    pool: tuple[str, ...] = Field((), description="faults the rate draws from; empty: every recoverable one")
    seed: int | None = Field(None, description="seed of the draws; default: sim.seed")


class CalibrationConfig(_Section):
    """Eye-to-hand calibration (``python -m cell.calibrate``, docs/calibration.md): a ChArUco board on the
    gripper, shown to the fixed camera in ``poses`` tool-up poses around ``center``."""

    squares_x: int = Field(7, ge=3, le=30, description="ChArUco squares along the board's x side")
    squares_y: int = Field(5, ge=3, le=30, description="ChArUco squares along its y side")
    square_length: float = Field(0.035, gt=0.005, le=0.2, description="chessboard square side, m (as printed)")
    marker_length: float = Field(0.026, gt=0.003, le=0.2, description="ArUco marker side, m (as printed)")
    dictionary: str = Field("DICT_4X4_50", description="OpenCV ArUco dictionary of the markers")
    poses: int = Field(12, ge=3, le=100, description="poses the board is shown in")
    min_poses: int = Field(6, ge=3, le=100, description="poses with the board seen needed to solve")
    min_corners: int = Field(8, ge=4, description="ChArUco corners an image needs to count")
    center: tuple[float, float, float] = Field((0.70, 0.0, 0.45),
                                               description="TCP position at the pose set's centre, base frame, m")
    spread: float = Field(0.06, ge=0.0, le=0.3, description="TCP positions within this of the centre, m")
    tilt_deg: float = Field(20.0, ge=0.0, le=45.0, description="board tilt away from facing the camera, deg")
    spin_deg: float = Field(30.0, ge=0.0, le=90.0, description="turn about the tool axis, deg")
    speed: float = Field(0.5, gt=0.0, le=1.5, description="joint speed of the calibration moves, rad/s")
    settle_s: float = Field(0.5, ge=0.0, le=5.0, description="real: wait after each move before capturing, s")
    move_timeout_s: float = Field(60.0, gt=0.0, description="a move not finished in this long fails, s")
    max_translation_residual_mm: float = Field(5.0, gt=0.0, description="per-pose closed-loop limit, mm")
    max_rotation_residual_deg: float = Field(2.0, gt=0.0, description="per-pose closed-loop limit, deg "
                                             "(one image's PnP rotation noise reaches ~1 deg at 640x480)")
    min_rotation_deg: float = Field(5.0, gt=0.0, description="relative rotations smaller than this carry no axis")
    min_axis_separation_deg: float = Field(15.0, gt=0.0, le=90.0,
                                           description="the rotations need two axes at least this far apart")
    method: Literal["shah", "li"] = Field("shah", description="OpenCV robot-world/hand-eye method")
    refine: bool = Field(True, description="refine OpenCV's solution on the corners' reprojection error")
    sim_board_offset: float = Field(0.02, ge=0.0, le=0.2, description="sim: board face beyond the TCP, m")

    @model_validator(mode="after")
    def _board(self) -> "CalibrationConfig":
        if self.marker_length >= self.square_length:
            raise ValueError("calibration.marker_length must be below calibration.square_length")
        return self


class CellConfig(_Section):
    backend: Literal["sim", "real"] = "sim"
    robot: RobotConfig = RobotConfig()
    gripper: GripperConfig = GripperConfig()
    camera: CameraConfig = CameraConfig()
    bin: BinConfig = BinConfig()
    place_bin: BinConfig = BinConfig(center=(0.16, -0.73, 0.0), size_x=0.40, size_y=0.40, wall_height=0.12)
    perception: PerceptionConfig = PerceptionConfig()
    motion: MotionConfig = MotionConfig()
    cycle: CycleConfig = CycleConfig()
    sim: SimConfig = SimConfig()
    safety: SafetyConfig = SafetyConfig()
    logging: LoggingConfig = LoggingConfig()
    faults: FaultsConfig = FaultsConfig()
    calibration: CalibrationConfig = CalibrationConfig()

    @model_validator(mode="after")
    def _cross(self) -> "CellConfig":
        if self.perception.tile_size <= self.gripper.max_width:
            raise ValueError(
                f"perception.tile_size ({self.perception.tile_size} m) must exceed gripper.max_width "
                f"({self.gripper.max_width} m) so a tile shows the gripper's full opening")
        return self

    def with_overrides(self, **sections: dict) -> "CellConfig":
        """A copy with some fields replaced, validated again: ``cfg.with_overrides(sim={"objects": 5})``."""
        data = self.model_dump()
        for sec, vals in sections.items():
            data.setdefault(sec, {}).update(vals)
        return parse_config(data)


def _format_validation_error(err: ValidationError, source: str) -> str:
    lines = [f"invalid configuration in {source}:"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "(top level)"
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown field (check the spelling; see README 'Configuration' for the fields)"
        lines.append(f"  - {loc}: {msg} (got {e.get('input')!r})")
    lines.append("fix the named fields, or delete them to use the defaults")
    return "\n".join(lines)


def parse_config(data: dict, source: str = "<dict>") -> CellConfig:
    try:
        return CellConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_validation_error(err, source)) from None


#: Fields that name files or folders: a relative value in a config file is relative to that file.
PATH_FIELDS = (("perception", "pga_model"), ("perception", "contact_model"), ("perception", "quality_model"),
               ("logging", "directory"))


def _paths_relative_to(data: dict, folder: Path) -> dict:
    for section, key in PATH_FIELDS:
        sec = data.get(section)
        if isinstance(sec, dict) and isinstance(sec.get(key), str) and sec[key]:
            value = Path(sec[key]).expanduser()
            sec[key] = str(value if value.is_absolute() else folder / value)
    return data


def load_config(path: str | Path | None) -> CellConfig:
    """Read and validate a TOML config; ``None`` gives the defaults. Relative paths in the file (model files,
    the log folder: ``PATH_FIELDS``) are made relative to the file's folder, wherever the command runs."""
    if path is None:
        return CellConfig()
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {p} does not exist; pass --config with an existing TOML file "
                          f"(see cell.example.toml)")
    try:
        data = tomllib.loads(p.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ConfigError(f"config file {p} is not valid TOML: {err}; fix the syntax at that line") from None
    return parse_config(_paths_relative_to(data, p.resolve().parent), str(p))


def default_intrinsics(cam: CameraConfig):
    """L515-like intrinsics for the sim camera: 70 deg horizontal field of view, principal point centred."""
    from cell.types import CameraIntrinsics

    fx = cam.fx if cam.fx is not None else (cam.width / 2) / math.tan(math.radians(35.0))
    fy = cam.fy if cam.fy is not None else fx
    return CameraIntrinsics(cam.width, cam.height, fx, fy, (cam.width - 1) / 2, (cam.height - 1) / 2)


# ---- Command-line overrides: ``--set section.field=value`` and the commands' convenience flags -----------------

#: One override: the field's dotted key (``sim.physics_hz``, ``robot.calibration.delta_a``, ``backend``) and
#: its value.
Override = tuple[str, Any]


def _toml_value(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        if not text or any(c in text for c in "[]{}\"'=#"):
            raise
        return text  # a bare word: a string (--set gripper.model=robotiq_2f85, as the shell leaves it)


def parse_override(text: str) -> Override:
    """``"sim.physics_hz=960"`` -> ``("sim.physics_hz", 960)``: the value read as a TOML value (number, boolean,
    quoted string, array); a bare word that is no TOML value is a string."""
    key, sep, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not sep or not key:
        raise ConfigError(f"--set {text!r} is not KEY=VALUE; write --set section.field=value, e.g. "
                          "--set sim.physics_hz=960")
    try:
        value = _toml_value(raw)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"--set {text}: {raw!r} is not a TOML value ({err}); write numbers as 960, text as "
                          "\"text\" (quoted for the shell: 'sec.field=\"text\"'), arrays as [1, 2]") from None
    check_key(key)
    return key, value


def parse_overrides(texts) -> list[Override]:
    """Each ``--set`` text parsed (:func:`parse_override`), in order."""
    return [parse_override(t) for t in (texts or ())]


def _model_of(annotation) -> type[BaseModel] | None:
    """The section model of a field's annotation (``DHCalibrationConfig | None`` -> ``DHCalibrationConfig``)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    for arg in getattr(annotation, "__args__", ()) or ():
        if isinstance(arg, type) and issubclass(arg, BaseModel):
            return arg
    return None


def check_key(key: str) -> None:
    """Refuse a dotted key that names no field of :class:`CellConfig`, listing the fields it could name."""
    model: type[BaseModel] = CellConfig
    where = "the top level"
    parts = key.split(".")
    for i, part in enumerate(parts):
        fields = model.model_fields
        if part not in fields:
            raise ConfigError(f"unknown field {key}; fields of {where} are {', '.join(fields)}")
        sub = _model_of(fields[part].annotation)
        last = i == len(parts) - 1
        if sub is not None and last:
            raise ConfigError(f"{key} is a section, not a field; set one of its fields "
                              f"({', '.join(sub.model_fields)}) as --set {key}.FIELD=VALUE")
        if sub is None and not last:
            raise ConfigError(f"unknown field {key}; {'.'.join(parts[:i + 1])} is a field, not a section")
        if sub is not None:
            model, where = sub, f"[{'.'.join(parts[:i + 1])}]"


def set_fields(data: dict, overrides) -> dict:
    """Write each ``(key, value)`` into the config dict ``data`` (a ``model_dump()``), in order; returns it."""
    for key, value in overrides:
        check_key(key)
        *sections, name = key.split(".")
        node = data
        for sec in sections:
            if not isinstance(node.get(sec), dict):
                node[sec] = {}  # an optional section that is None (robot.calibration)
            node = node[sec]
        node[name] = value
    return data


def apply_overrides(cfg: CellConfig, overrides, source: str = "--set") -> CellConfig:
    """A copy of ``cfg`` with ``overrides`` (``(key, value)`` pairs) written in, validated again; a bad value
    fails with the field's own message (``source`` names where the values came from)."""
    overrides = list(overrides)
    if not overrides:
        return cfg
    return parse_config(set_fields(cfg.model_dump(), overrides), source)


@dataclass(frozen=True)
class ConfigFlag:
    """A command's convenience flag and the config field it sets, e.g. ``--objects`` -> ``sim.objects``.

    A command applies its flags after ``--set``: a flag given on the command line wins. A flag left out whose
    key a ``--set`` names takes that value (so the command, which may read the flag, agrees with the config).
    """

    dest: str  #: the flag's argparse destination (``objects`` for ``--objects``)
    key: str  #: the config field (``sim.objects``)
    #: flag value -> field value; None (the default): the same. A result of None sets nothing.
    to_config: Callable[[Any], Any] | None = None
    #: field value -> flag value, for a ``--set`` of the key with the flag left out; None: the same.
    from_config: Callable[[Any], Any] | None = None
    #: whether a ``--set`` of the key gives the flag its value (False for a flag's further keys, as ``--fast``'s).
    follows_set: bool = True

    def value(self, args) -> Any:
        v = getattr(args, self.dest, None)
        return self.to_config(v) if self.to_config is not None else v


def flag_overrides(args, flags) -> list[Override]:
    """The overrides the command's flags in ``args`` make (a flag whose value maps to None makes none)."""
    return [(f.key, v) for f in flags if (v := f.value(args)) is not None]


def flags_from_overrides(args, given, flags, overrides) -> None:
    """Each flag not in ``given`` (the destinations set on the command line) whose key ``overrides`` set takes
    that value in ``args``, so a ``--set`` of a flag's key means the same as the flag."""
    last = dict(overrides)
    for f in flags:
        if f.follows_set and f.dest not in given and f.key in last:
            v = last[f.key]
            setattr(args, f.dest, f.from_config(v) if f.from_config is not None else v)


def refuse_overrides(overrides, owned: dict[str, str]) -> None:
    """Refuse a ``--set`` of a field the command sets itself; ``owned``: key -> what to use instead."""
    for key, _ in overrides:
        if key in owned:
            raise ConfigError(f"--set {key}: this command sets {key} itself; {owned[key]}")
