"""A primitives-only URDF of the UR5 with the two-finger gripper and the camera frame.

pybullet ships no UR5 model, so the arm is generated from the DH table (`UR5Params`): every
link frame is the DH frame of the previous joint rotated by its own joint angle (joint i+1's
origin is Tz(d_i) Tx(a_i) Rx(alpha_i) as xyz + rpy), so pybullet's link poses equal the DH
frames. Shapes are cylinders and boxes of roughly UR5 sizes in low-saturation greys (pieces are
found by their saturated colours in camera images). Links, from the base:

base_link - shoulder_link - upper_arm_link - forearm_link - wrist_1_link - wrist_2_link -
wrist_3_link - tool0 (fixed, the flange) - gripper_body (fixed) - finger_left / finger_right
(prismatic along tool x, 0 = closed) - tcp (fixed, no collision) - camera (fixed, no collision,
OpenCV optical frame).
"""

from __future__ import annotations

import hashlib
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from soma_bt.robot.gripper import GripperGeometry
from soma_bt.robot.ur5 import UR5Params

ARM_LINKS = ("shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link",
             "wrist_2_link", "wrist_3_link")
ARM_JOINTS = ("shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint",
              "wrist_2_joint", "wrist_3_joint")
FINGER_JOINTS = ("finger_left_joint", "finger_right_joint")
FINGER_LINKS = ("finger_left", "finger_right")

_ARM_RGBA = (0.70, 0.70, 0.72, 1.0)
_JOINT_RGBA = (0.45, 0.45, 0.47, 1.0)
_GRIPPER_RGBA = (0.22, 0.22, 0.24, 1.0)
_PAD_RGBA = (0.32, 0.32, 0.33, 1.0)
_SMALL_MASS_KG = 1e-3
_SMALL_INERTIA = 1e-7


@dataclass(frozen=True)
class Shape:
    """One primitive: 'cylinder' (size = radius, length; axis along its z) or 'box' (size =
    full extents), placed at xyz / rpy in its link frame."""

    kind: str
    size: tuple[float, ...]
    xyz: tuple[float, float, float]
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rgba: tuple[float, float, float, float] = _ARM_RGBA


_ALONG_X = (0.0, math.pi / 2, 0.0)
_ALONG_Y = (math.pi / 2, 0.0, 0.0)


def rpy_from_matrix(rot: np.ndarray) -> tuple[float, float, float]:
    """URDF roll, pitch, yaw (R = Rz(yaw) Ry(pitch) Rx(roll)) of a rotation matrix."""
    r = np.asarray(rot, float)
    pitch = math.asin(-max(-1.0, min(1.0, r[2, 0])))
    if abs(r[2, 0]) < 1.0 - 1e-9:
        roll = math.atan2(r[2, 1], r[2, 2])
        yaw = math.atan2(r[1, 0], r[0, 0])
    else:  # gimbal lock: put everything in yaw
        roll = 0.0
        yaw = math.atan2(-r[0, 1], r[1, 1])
    return roll, pitch, yaw


def _fmt(values: tuple[float, ...] | np.ndarray) -> str:
    return " ".join(f"{float(v):.9g}" for v in values)


def _arm_shapes(params: UR5Params) -> list[list[Shape]]:
    """Collision / visual primitives of the six moving arm links, in their link frames."""
    d1, a2, a3 = params.d_m[0], params.a_m[1], params.a_m[2]
    d5, d6 = params.d_m[4], params.d_m[5]
    upper_z, fore_z = 0.13585, 0.0165  # physical offsets of the tubes along the joint axes
    jr = _JOINT_RGBA
    return [
        [Shape("cylinder", (0.06, 0.08), (0.0, 0.0, 0.07), rgba=jr),
         Shape("cylinder", (0.06, 0.12), (0.0, -0.06, d1), _ALONG_Y, jr)],
        [Shape("cylinder", (0.06, 0.09), (0.0, 0.0, upper_z), rgba=jr),
         Shape("cylinder", (0.045, abs(a2)), (a2 / 2, 0.0, upper_z), _ALONG_X),
         Shape("cylinder", (0.05, 0.09), (a2, 0.0, upper_z), rgba=jr)],
        [Shape("cylinder", (0.045, 0.11), (0.0, 0.0, 0.035), rgba=jr),
         Shape("cylinder", (0.035, abs(a3)), (a3 / 2, 0.0, fore_z), _ALONG_X)],
        [Shape("cylinder", (0.0375, 0.13), (0.0, 0.0, 0.045), rgba=jr)],
        [Shape("cylinder", (0.0375, d5), (0.0, 0.0, 0.0375 + d5 / 2), rgba=jr)],
        [Shape("cylinder", (0.0375, d6 - 0.0375), (0.0, 0.0, (d6 + 0.0375) / 2), rgba=jr)],
    ]


def _geometry_xml(shape: Shape) -> str:
    if shape.kind == "cylinder":
        return f'<cylinder radius="{shape.size[0]:.9g}" length="{shape.size[1]:.9g}"/>'
    return f'<box size="{_fmt(shape.size)}"/>'


def _link_xml(name: str, mass: float, com: np.ndarray, inertia_rpy: tuple[float, ...],
              inertia: tuple[float, float, float], shapes: list[Shape],
              collide: bool = True) -> str:
    parts = [f'  <link name="{name}">',
             "    <inertial>",
             f'      <origin xyz="{_fmt(com)}" rpy="{_fmt(inertia_rpy)}"/>',
             f'      <mass value="{mass:.9g}"/>',
             f'      <inertia ixx="{inertia[0]:.9g}" ixy="0" ixz="0" iyy="{inertia[1]:.9g}" '
             f'iyz="0" izz="{inertia[2]:.9g}"/>',
             "    </inertial>"]
    for s in shapes:
        origin = f'<origin xyz="{_fmt(s.xyz)}" rpy="{_fmt(s.rpy)}"/>'
        parts.append(f"    <visual>{origin}<geometry>{_geometry_xml(s)}</geometry>"
                     f'<material name="c{_fmt(s.rgba).replace(" ", "_")}">'
                     f'<color rgba="{_fmt(s.rgba)}"/></material></visual>')
        if collide:
            parts.append(f"    <collision>{origin}<geometry>{_geometry_xml(s)}</geometry>"
                         "</collision>")
    parts.append("  </link>")
    return "\n".join(parts)


def _joint_xml(name: str, kind: str, parent: str, child: str, xyz: np.ndarray | tuple,
               rpy: tuple[float, ...], axis: tuple[float, float, float] = (0.0, 0.0, 1.0),
               limits: tuple[float, float, float, float] | None = None) -> str:
    parts = [f'  <joint name="{name}" type="{kind}">',
             f'    <parent link="{parent}"/>', f'    <child link="{child}"/>',
             f'    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>']
    if kind != "fixed":
        parts.append(f'    <axis xyz="{_fmt(axis)}"/>')
    if limits is not None:
        lo, hi, effort, velocity = limits
        parts.append(f'    <limit lower="{lo:.9g}" upper="{hi:.9g}" effort="{effort:.9g}" '
                     f'velocity="{velocity:.9g}"/>')
        parts.append('    <dynamics damping="0" friction="0"/>')
    parts.append("  </joint>")
    return "\n".join(parts)


def _box_inertia(mass: float, size: tuple[float, float, float]) -> tuple[float, float, float]:
    x, y, z = size
    return (mass * (y * y + z * z) / 12.0, mass * (x * x + z * z) / 12.0,
            mass * (x * x + y * y) / 12.0)


def ur5_gripper_urdf(params: UR5Params, gripper: GripperGeometry,
                     camera_in_flange: np.ndarray) -> str:
    """URDF text of the UR5 + gripper + tcp and camera frames (see the module docstring)."""
    small = (_SMALL_INERTIA,) * 3
    zero3 = np.zeros(3)
    out = ['<?xml version="1.0"?>', '<robot name="ur5_gripper">']
    base_inertia = (0.0061, 0.0061, 0.0113)
    out.append(_link_xml("base_link", params.base_mass_kg, np.array([0.0, 0.0, 0.03]),
                         (0.0, 0.0, 0.0), base_inertia,
                         [Shape("cylinder", (0.075, 0.06), (0.0, 0.0, 0.03), rgba=_JOINT_RGBA)]))
    shapes = _arm_shapes(params)
    parent = "base_link"
    parent_to_joint = np.eye(4)
    for i, (link, joint) in enumerate(zip(ARM_LINKS, ARM_JOINTS, strict=True)):
        dh = params.dh_link_transform(i)
        com = (dh @ np.append(params.com_m[i], 1.0))[:3]
        out.append(_link_xml(link, params.mass_kg[i], com, (params.alpha_rad[i], 0.0, 0.0),
                             params.inertia_diag_kgm2[i], shapes[i]))
        out.append(_joint_xml(joint, "revolute", parent, link, parent_to_joint[:3, 3],
                              rpy_from_matrix(parent_to_joint[:3, :3]),
                              limits=(params.q_min_rad[i], params.q_max_rad[i],
                                      params.torque_max_nm[i], params.qd_max_rad_s[i])))
        parent, parent_to_joint = link, dh
    out.append(_link_xml("tool0", _SMALL_MASS_KG, zero3, (0.0, 0.0, 0.0), small, []))
    out.append(_joint_xml("tool0_joint", "fixed", parent, "tool0", parent_to_joint[:3, 3],
                          rpy_from_matrix(parent_to_joint[:3, :3])))

    bx, by, bz = gripper.body_size_m
    out.append(_link_xml("gripper_body", gripper.body_mass_kg, np.array([0.0, 0.0, bz / 2]),
                         (0.0, 0.0, 0.0), _box_inertia(gripper.body_mass_kg, (bx, by, bz)),
                         [Shape("box", (bx, by, bz), (0.0, 0.0, bz / 2), rgba=_GRIPPER_RGBA)]))
    out.append(_joint_xml("gripper_joint", "fixed", "tool0", "gripper_body", zero3,
                          (0.0, 0.0, 0.0)))
    px, py, pz = gripper.pad_size_m
    pad_inertia = _box_inertia(gripper.finger_mass_kg, (px, py, pz))
    for link, joint, sign in zip(FINGER_LINKS, FINGER_JOINTS, (1.0, -1.0), strict=True):
        pad_centre = np.array([sign * px / 2, 0.0, pz / 2])
        out.append(_link_xml(link, gripper.finger_mass_kg, pad_centre, (0.0, 0.0, 0.0),
                             pad_inertia, [Shape("box", (px, py, pz), tuple(pad_centre),
                                                 rgba=_PAD_RGBA)]))
        out.append(_joint_xml(joint, "prismatic", "gripper_body", link,
                              np.array([0.0, 0.0, bz]), (0.0, 0.0, 0.0),
                              axis=(sign, 0.0, 0.0),
                              limits=(0.0, gripper.finger_travel_m, gripper.max_force_n,
                                      gripper.finger_speed_mps)))
    out.append(_link_xml("tcp", _SMALL_MASS_KG, zero3, (0.0, 0.0, 0.0), small, [],
                         collide=False))
    out.append(_joint_xml("tcp_joint", "fixed", "tool0", "tcp",
                          np.array([0.0, 0.0, gripper.tcp_offset_m]), (0.0, 0.0, 0.0)))
    cam = np.asarray(camera_in_flange, float)
    out.append(_link_xml("camera", _SMALL_MASS_KG, zero3, (0.0, 0.0, 0.0), small, [],
                         collide=False))
    out.append(_joint_xml("camera_joint", "fixed", "tool0", "camera", cam[:3, 3],
                          rpy_from_matrix(cam[:3, :3])))
    out.append("</robot>")
    return "\n".join(out) + "\n"


def write_urdf(params: UR5Params, gripper: GripperGeometry, camera_in_flange: np.ndarray,
               directory: Path | None = None) -> Path:
    """Write the URDF into one temporary directory per user (or `directory`); returns its
    path. The file name carries a hash of the text, so different set-ups never collide and
    every process with the same set-up shares one file (written atomically), instead of
    each leaving a directory of its own behind."""
    text = ur5_gripper_urdf(params, gripper, camera_in_flange)
    user = os.getuid() if hasattr(os, "getuid") else "user"
    folder = (Path(tempfile.gettempdir()) / f"soma_bt_urdf_{user}"
              if directory is None else Path(directory))
    folder.mkdir(parents=True, exist_ok=True)
    digest = hashlib.sha1(text.encode("utf-8")).hexdigest()[:12]
    path = folder / f"ur5_gripper_{digest}.urdf"
    if not path.exists():
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(path)
    return path
