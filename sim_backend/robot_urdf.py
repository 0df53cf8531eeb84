"""A URDF of a UR arm (default: the UR10) with a parallel two-finger gripper, built from the arm's DH parameters
(the kinematic model of :mod:`planning.kinematics`: a table entry of :mod:`planning.robot_models` and, when
configured, its calibration deltas).

The chain is exactly ``T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)`` (the UR controller's kinematics, so the
sim's forward kinematics equals the model's FK): joint ``i`` turns link ``i`` about the z axis of DH frame
``i-1``; the fixed part ``Tz(d_i) Tx(a_i) Rx(alpha_i)`` is the origin of joint ``i+1``. Links are capsule-like
cylinders along those offsets with the arm's published link masses; calibration deltas go into the joint origins
(``delta_theta`` as a turn about the joint's z, folded into the next joint's origin; the link shapes stay
nominal); the gripper is a palm box on the flange and two force-limited prismatic fingers closing along the
flange's x axis, with the TCP (pad centres) ``d = palm_depth + finger_length`` below the flange.
"""

from __future__ import annotations

import math
from pathlib import Path

from cell.config import GripperConfig
from planning.collision import FINGER_TIP
from planning.kinematics import NOMINAL_UR10, Kinematics

_EFFORT = (330.0, 330.0, 150.0, 56.0, 56.0, 56.0)
_VELOCITY = (2.09, 2.09, 3.14, 3.14, 3.14, 3.14)


def _rpy_of_rx(alpha: float) -> str:
    return f"{alpha:.9f} 0 0"


def _inertial(mass: float, r: float, length: float, xyz: str = "0 0 0") -> str:
    ixx = mass * (3 * r * r + length * length) / 12 + 1e-4
    izz = mass * r * r / 2 + 1e-4
    return (f'<inertial><origin xyz="{xyz}"/><mass value="{mass}"/>'
            f'<inertia ixx="{ixx:.6f}" iyy="{ixx:.6f}" izz="{izz:.6f}" ixy="0" ixz="0" iyz="0"/></inertial>')


def _cyl(length: float, r: float, axis: str, offset_z: float = 0.0, color: str = "0.7 0.7 0.75 1") -> str:
    """A cylinder from the link origin along +/-x or +/-z by ``length`` (signed)."""
    if abs(length) < 1e-6:
        return ""
    if axis == "z":
        origin = f'<origin xyz="0 0 {length / 2:.6f}"/>'
    else:  # along x, placed at height offset_z
        origin = f'<origin xyz="{length / 2:.6f} 0 {offset_z:.6f}" rpy="0 {math.pi / 2:.9f} 0"/>'
    geom = f'<geometry><cylinder radius="{r}" length="{abs(length):.6f}"/></geometry>'
    return (f"<visual>{origin}{geom}<material name=\"c\"><color rgba=\"{color}\"/></material></visual>"
            f"<collision>{origin}{geom}</collision>")


def _box(size: tuple[float, float, float], xyz: tuple[float, float, float], color: str) -> str:
    s = " ".join(f"{v:.6f}" for v in size)
    o = " ".join(f"{v:.6f}" for v in xyz)
    geom = f'<geometry><box size="{s}"/></geometry>'
    return (f'<visual><origin xyz="{o}"/>{geom}<material name="g"><color rgba="{color}"/></material></visual>'
            f'<collision><origin xyz="{o}"/>{geom}</collision>')


def _origin(d: float, a: float, alpha: float, theta: float) -> str:
    """The fixed part ``Rz(theta) Tz(d) Tx(a) Rx(alpha)`` of a DH link as a URDF origin."""
    if theta == 0.0:
        return f'<origin xyz="{a:.6f} 0 {d:.6f}" rpy="{_rpy_of_rx(alpha)}"/>'
    # URDF rpy is Rz(yaw) Ry(pitch) Rx(roll): Rz(theta) Rx(alpha) is roll = alpha, yaw = theta.
    return (f'<origin xyz="{a * math.cos(theta):.9f} {a * math.sin(theta):.9f} {d:.9f}" '
            f'rpy="{alpha:.9f} 0 {theta:.9f}"/>')


def ur10_gripper_urdf(gripper: GripperConfig, lower: tuple[float, ...], upper: tuple[float, ...],
                      kin: Kinematics = NOMINAL_UR10) -> str:
    """The URDF of ``kin``'s arm (default the nominal UR10) with the gripper."""
    m, dl = kin.model, kin.deltas
    d = tuple(v + (dl.d[i] if dl else 0.0) for i, v in enumerate(m.dh.d))
    a = tuple(v + (dl.a[i] if dl else 0.0) for i, v in enumerate(m.dh.a))
    alpha = tuple(v + (dl.alpha[i] if dl else 0.0) for i, v in enumerate(m.dh.alpha))
    theta = dl.theta if dl else (0.0,) * 6
    masses = m.link_masses_kg
    parts = ['<?xml version="1.0"?>', f'<robot name="{m.key}_parallel_gripper">',
             f'<link name="base_link">{_inertial(4.0, 0.09, 0.05)}{_cyl(0.04, 0.09, "z")}</link>']
    parent = "base_link"
    origin = (0.0, 0.0, 0.0, 0.0)  # z, x, alpha, theta offset of the previous link's fixed transform
    for i in range(6):
        name = f"link{i + 1}"
        r = m.link_radii_m[i]
        body = _cyl(d[i], r, "z") + _cyl(a[i], r, "x", offset_z=d[i])
        length = abs(d[i]) + abs(a[i])
        com = f"{a[i] / 2:.6f} 0 {d[i] / 2:.6f}"
        parts.append(f'<link name="{name}">{_inertial(masses[i], r, max(length, 0.05), com)}{body}</link>')
        parts.append(
            f'<joint name="joint{i + 1}" type="revolute"><parent link="{parent}"/><child link="{name}"/>'
            f'{_origin(*origin)}<axis xyz="0 0 1"/>'
            f'<limit lower="{lower[i]}" upper="{upper[i]}" effort="{_EFFORT[i]}" velocity="{_VELOCITY[i]}"/>'
            f'<dynamics damping="0.5"/></joint>')
        parent = name
        origin = (d[i], a[i], alpha[i], theta[i])
    # The flange (tool0) is DH frame 6.
    pd, fl = gripper.palm_depth, gripper.finger_length
    parts.append(f'<link name="tool0">{_inertial(0.8, 0.04, pd)}'
                 f'{_box((gripper.palm_width, gripper.palm_thickness, pd), (0, 0, pd / 2), "0.2 0.2 0.2 1")}</link>')
    parts.append(f'<joint name="flange" type="fixed"><parent link="link6"/><child link="tool0"/>'
                 f'{_origin(*origin)}</joint>')
    # Fingers: each finger's frame sits on the closing axis at the palm's underside; joint value s is the
    # distance of its inner face from the centre line, so the opening is s_left + s_right.
    tip_extra = FINGER_TIP  # finger tip below the pad centre
    f_len = fl + tip_extra
    t = gripper.finger_thickness
    for side, sign in (("left", 1.0), ("right", -1.0)):
        parts.append(
            f'<link name="finger_{side}">{_inertial(0.08, 0.01, f_len, f"{sign * t / 2:.6f} 0 {f_len / 2:.6f}")}'
            f'{_box((t, gripper.finger_width, f_len), (sign * t / 2, 0, f_len / 2), "0.9 0.5 0.1 1")}</link>')
        parts.append(
            f'<joint name="finger_{side}_joint" type="prismatic"><parent link="tool0"/>'
            f'<child link="finger_{side}"/><origin xyz="0 0 {pd:.6f}"/><axis xyz="{sign} 0 0"/>'
            f'<limit lower="0" upper="{gripper.max_width / 2:.6f}" effort="{gripper.force}" velocity="0.2"/>'
            f'</joint>')
    parts.append("</robot>")
    return "\n".join(parts)


def write_urdf(path: Path, gripper: GripperConfig, lower, upper, kin: Kinematics = NOMINAL_UR10) -> Path:
    path.write_text(ur10_gripper_urdf(gripper, tuple(lower), tuple(upper), kin))
    return path
