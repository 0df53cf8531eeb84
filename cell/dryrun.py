"""``python -m cell.run --dry-run``: commissioning. Connect to every device, print its state and versions, check
the configuration against what the devices report, and move nothing.

Each device is connected on its own, so one that cannot be reached does not hide what the others say. The exit
code is 0 when every device answered and every check passed (warnings allowed), 1 when a check failed, 2 when a
device could not be reached.

The arm is connected as a run connects it, so the dry run proves what a run will do, and it says what that
wrote to the controller: the TCP offset, the payload, and the control script (which it stops again at the end).
It proves the kinematic model: one line ``kinematics: model M, TCP deviation X.X mm, Y.YY deg`` (the
controller's own TCP against the model's FK at the current joints), a failed check above 5 mm or 1 deg or when
``robot.model`` is not the controller's arm, a warning above 1 mm. A stop already latched on the controller
(protective, emergency, safeguard) is a failed check naming the stop and what to do.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from cell.config import CellConfig
from cell.errors import CellError


@dataclass(frozen=True)
class Check:
    device: str
    what: str
    ok: bool
    detail: str = ""
    warn: bool = False     # passed, with a warning (printed as [warn])


def _fmt(v) -> str:
    if isinstance(v, np.ndarray):
        return np.array2string(np.round(v, 4), separator=", ")
    return str(v)


def _kinematics_checks(cfg: CellConfig, dev) -> tuple[list[str], list[Check]]:
    """The kinematics line and checks of a connected arm (none when the device computes no TCP of its own)."""
    from planning.kinematics import TCP_FAIL_M, TCP_FAIL_RAD

    lines: list[str] = []
    checks: list[Check] = []
    kin = dev.kinematics
    rated = kin.model.rated_payload_kg
    checks.append(Check("arm", f"robot.payload within the {kin.model.name}'s rated payload",
                        cfg.robot.payload <= rated + 1e-9, f"{cfg.robot.payload:.2f} kg, rated {rated:.1f} kg"))
    chk = dev.kinematics_check()
    if chk is None:
        return lines, checks
    lines.append(chk.line)
    if chk.reported:
        checks.append(Check("arm", "robot.model is the controller's arm", not chk.mismatch,
                            chk.mismatch or f"{chk.model}; the controller: {chk.reported}"))
    limit = f"{TCP_FAIL_M * 1000:.0f} mm / {math.degrees(TCP_FAIL_RAD):.0f} deg"
    what = f"kinematics: the arm's own TCP within {limit} of the {chk.model} model's"
    dev_txt = f"{chk.deviation_m * 1000:.2f} mm, {math.degrees(chk.deviation_rad):.3f} deg"
    checks.append(Check("arm", what, chk.ok, chk.advice or dev_txt, warn=chk.level == "warn"))
    return lines, checks


def check_devices(cfg: CellConfig, backend) -> tuple[list[str], list[Check], bool]:
    """Connect, read and check each device of ``backend``; returns (report lines, checks, all reachable)."""
    from cell.errors import LatchedStopError
    from cell.safety import SafetyViolation, Workspace

    lines: list[str] = []
    checks: list[Check] = []
    reachable = True
    ws = Workspace.from_config(cfg)
    for role, dev in (("arm", backend.arm), ("gripper", backend.gripper), ("camera", backend.camera)):
        lines.append(f"[{role}] {getattr(dev, 'name', role)}")
        try:
            dev.connect()
        except LatchedStopError as err:   # the controller answered: its pendant holds a stop
            checks.append(Check(role, "no stop latched on the controller", False, str(err)))
            lines.append(f"  connect refused: {err}")
            continue
        except Exception as err:  # noqa: BLE001 - ours or an SDK's own exception: report it, never a traceback
            reachable = False
            why = str(err) if isinstance(err, CellError) else f"{type(err).__name__}: {err}"
            checks.append(Check(role, "connect", False, why))
            lines.append(f"  connect FAILED: {why}")
            continue
        try:
            for k, v in dev.info().items():
                lines.append(f"  {k:<18s} {v}")
            if role == "arm":
                ws = replace(ws, kin=dev.kinematics)   # the connected arm's model (robot.model = auto)
                wrote = getattr(dev, "written", None)
                if wrote is not None:
                    lines.append("  wrote to the controller: " + "; ".join(wrote))
                kin_lines, kin_checks = _kinematics_checks(cfg, dev)
                lines += kin_lines
                checks += kin_checks
                st = dev.state()
                lines += [f"  joints (rad)       {_fmt(np.asarray(st.joints))}",
                          f"  TCP xyz (m)        {_fmt(np.asarray(st.T_base_tcp)[:3, 3])}",
                          f"  mode / safety      {st.mode.value} / {st.safety.value} {st.message}"]
                checks.append(Check(role, "safety status normal", not st.faulted,
                                    f"{st.mode.value}/{st.safety.value} {st.message}".strip()))
                try:
                    ws.check_joints(np.asarray(st.joints), "current pose")
                    checks.append(Check(role, "current pose inside limits and workspace", True))
                except SafetyViolation as err:
                    checks.append(Check(role, "current pose inside limits and workspace", False, str(err)))
                for name in ("home_joints", "place_joints", "park_joints"):
                    if getattr(cfg.motion, name) is None:
                        continue
                    try:
                        ws.check_joints(np.asarray(getattr(cfg.motion, name)), f"motion.{name}")
                        checks.append(Check(role, f"motion.{name} inside limits and workspace", True))
                    except SafetyViolation as err:
                        checks.append(Check(role, f"motion.{name} inside limits and workspace", False, str(err)))
            elif role == "gripper":
                gs = dev.state()
                lines.append(f"  state              {gs}")
                dev_max = getattr(dev, "max_width", None)
                if dev_max is not None:
                    ok = cfg.gripper.max_width <= float(dev_max) + 1e-6
                    checks.append(Check(role, "gripper.max_width within the device's stroke", ok,
                                        f"config {cfg.gripper.max_width:.3f} m, device {float(dev_max):.3f} m"))
            else:
                frame = dev.capture(cfg.camera.timeout_s)
                K = frame.intrinsics
                valid = np.isfinite(frame.depth) & (frame.depth > 0)
                lines += [f"  stream             {K.width}x{K.height} fx={K.fx:.1f} fy={K.fy:.1f} "
                          f"cx={K.cx:.1f} cy={K.cy:.1f}",
                          f"  valid depth        {valid.mean():.1%} of pixels, median "
                          f"{float(np.median(frame.depth[valid])) if valid.any() else float('nan'):.3f} m",
                          f"  camera xyz (m)     {_fmt(np.asarray(frame.T_base_camera)[:3, 3])}"]
                checks.append(Check(role, "resolution matches camera.width/height",
                                    (K.width, K.height) == (cfg.camera.width, cfg.camera.height),
                                    f"device {K.width}x{K.height}, config {cfg.camera.width}x{cfg.camera.height}"))
                checks.append(Check(role, "depth frame has valid pixels", bool(valid.mean() > 0.2),
                                    f"{valid.mean():.1%} valid"))
        except CellError as err:
            checks.append(Check(role, "read state", False, str(err)))
            lines.append(f"  read FAILED: {err}")
        finally:
            release = getattr(dev, "release_controller", None)
            if callable(release):
                lines.append(f"  at the end: {release()}")
            try:
                dev.disconnect()
            except Exception:  # noqa: BLE001 - best effort
                pass
    return lines, checks, reachable


def dry_run(cfg: CellConfig, echo=print) -> int:
    from cell.factory import make_backend

    try:
        backend = make_backend(cfg, np.random.default_rng(cfg.sim.seed))
    except CellError as err:
        echo(f"dry run: cannot build the {cfg.backend} backend: {err}")
        return 2
    try:
        lines, checks, reachable = check_devices(cfg, backend)
    finally:
        world = getattr(backend, "world", None)
        if world is not None:
            world.close()
    echo(f"dry run of the {cfg.backend} cell: nothing was moved")
    for ln in lines:
        echo(ln)
    echo("checks")
    for c in checks:
        tag = "FAIL" if not c.ok else "warn" if c.warn else "ok"
        echo(f"  [{tag}] {c.device}: {c.what}" + (f" ({c.detail})" if c.detail else ""))
    if not reachable:
        return 2
    return 0 if all(c.ok for c in checks) else 1
