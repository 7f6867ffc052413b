"""RTDE wire format (protocol version 2) as the fake controller speaks it.

A package is `uint16 size` (header included) + `uint8 type` + payload, big-endian. Types used:
V request protocol version, v get URControl version, O / I output / input recipe set-up,
S start, P pause, U data package, M text message. Recipes are comma-separated variable names;
the controller answers with a recipe id and the comma-separated types (`NOT_FOUND` for an
unknown name). Data packages carry the recipe id, then the values packed by type.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass, field

HEADER = struct.Struct(">HB")

REQUEST_PROTOCOL_VERSION = ord("V")
GET_URCONTROL_VERSION = ord("v")
TEXT_MESSAGE = ord("M")
DATA_PACKAGE = ord("U")
SETUP_OUTPUTS = ord("O")
SETUP_INPUTS = ord("I")
START = ord("S")
PAUSE = ord("P")

# struct format of each RTDE type (big-endian, no padding).
TYPE_FORMATS: dict[str, str] = {
    "BOOL": "?", "UINT8": "B", "UINT32": "I", "UINT64": "Q", "INT32": "i", "DOUBLE": "d",
    "VECTOR3D": "3d", "VECTOR6D": "6d", "VECTOR6INT32": "6i", "VECTOR6UINT32": "6I",
}

_SCALAR_OUTPUT_TYPES: dict[str, str] = {
    "timestamp": "DOUBLE", "actual_execution_time": "DOUBLE", "robot_mode": "INT32",
    "joint_mode": "VECTOR6INT32", "safety_mode": "INT32", "safety_status": "INT32",
    "actual_tool_accelerometer": "VECTOR3D", "speed_scaling": "DOUBLE",
    "target_speed_fraction": "DOUBLE", "actual_momentum": "DOUBLE",
    "actual_main_voltage": "DOUBLE", "actual_robot_voltage": "DOUBLE",
    "actual_robot_current": "DOUBLE", "actual_digital_input_bits": "UINT64",
    "actual_digital_output_bits": "UINT64", "runtime_state": "UINT32",
    "elbow_position": "VECTOR3D", "elbow_velocity": "VECTOR3D", "robot_status_bits": "UINT32",
    "safety_status_bits": "UINT32", "analog_io_types": "UINT32",
    "standard_analog_input0": "DOUBLE", "standard_analog_input1": "DOUBLE",
    "standard_analog_output0": "DOUBLE", "standard_analog_output1": "DOUBLE",
    "io_current": "DOUBLE", "euromap67_input_bits": "UINT32",
    "euromap67_output_bits": "UINT32", "euromap67_24V_voltage": "DOUBLE",
    "euromap67_24V_current": "DOUBLE", "tool_mode": "UINT32",
    "tool_analog_input_types": "UINT32", "tool_analog_input0": "DOUBLE",
    "tool_analog_input1": "DOUBLE", "tool_output_voltage": "INT32",
    "tool_output_current": "DOUBLE", "tool_temperature": "DOUBLE", "tcp_force_scalar": "DOUBLE",
    "output_bit_registers0_to_31": "UINT32", "output_bit_registers32_to_63": "UINT32",
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
    "payload": "DOUBLE", "payload_cog": "VECTOR3D", "script_control_line": "UINT32",
    "joint_position_deviation_ratio": "DOUBLE", "collision_detection_ratio": "DOUBLE",
    "tool_output_mode": "UINT8", "tool_digital_output0_mode": "UINT8",
    "tool_digital_output1_mode": "UINT8", "actual_robot_energy_consumed": "DOUBLE",
    "actual_robot_braking_energy_dissipated": "DOUBLE",
}
_OUTPUT_TYPES: dict[str, str] = {**_SCALAR_OUTPUT_TYPES, **dict.fromkeys(
    ("target_q", "target_qd", "target_qdd", "target_current", "target_moment", "actual_q",
     "actual_qd", "actual_current", "actual_current_window", "joint_control_output",
     "actual_TCP_pose", "actual_TCP_speed", "actual_TCP_force", "target_TCP_pose",
     "target_TCP_speed", "joint_temperatures", "actual_joint_voltage", "ft_raw_wrench",
     "payload_inertia", "target_current_window"), "VECTOR6D")}

_INPUT_TYPES: dict[str, str] = {
    "speed_slider_mask": "UINT32", "speed_slider_fraction": "DOUBLE",
    "standard_digital_output_mask": "UINT8", "standard_digital_output": "UINT8",
    "configurable_digital_output_mask": "UINT8", "configurable_digital_output": "UINT8",
    "tool_digital_output_mask": "UINT8", "tool_digital_output": "UINT8",
    "standard_analog_output_mask": "UINT8", "standard_analog_output_type": "UINT8",
    "standard_analog_output_0": "DOUBLE", "standard_analog_output_1": "DOUBLE",
    "input_bit_registers0_to_31": "UINT32", "input_bit_registers32_to_63": "UINT32",
    "external_force_torque": "VECTOR6D",
}

_REGISTER = re.compile(r"^(input|output)_(int|double|bit)_register_(\d+)$")


def register_type(name: str) -> str | None:
    """Type of a general-purpose register name (int 0-47, double 0-47, bit 64-127), else None."""
    m = _REGISTER.match(name)
    if not m:
        return None
    kind, index = m.group(2), int(m.group(3))
    if kind == "bit":
        return "BOOL" if 64 <= index <= 127 else None
    return ("INT32" if kind == "int" else "DOUBLE") if index <= 47 else None


def output_type(name: str) -> str:
    """Type of a variable the controller can send (NOT_FOUND when unknown)."""
    return _OUTPUT_TYPES.get(name) or register_type(name) or "NOT_FOUND"


def input_type(name: str) -> str:
    """Type of a variable a client may write (NOT_FOUND when unknown)."""
    if name.startswith("output_"):
        return "NOT_FOUND"
    return _INPUT_TYPES.get(name) or register_type(name) or "NOT_FOUND"


def recipe_struct(types: list[str]) -> struct.Struct:
    """The struct packing the values of a recipe (types as `output_type` returns them)."""
    return struct.Struct(">" + "".join(TYPE_FORMATS[t] for t in types))


def split_names(payload: bytes) -> list[str]:
    """Variable names of a recipe payload (ur_rtde leaves a trailing comma)."""
    return [n.strip() for n in payload.decode("ascii", "replace").split(",") if n.strip()]


def package(kind: int, payload: bytes = b"") -> bytes:
    """One package with its header."""
    return HEADER.pack(HEADER.size + len(payload), kind) + payload


@dataclass
class Recipe:
    """A recipe set up on one connection: id, variable names, their types, the packer."""

    recipe_id: int
    names: list[str]
    types: list[str]
    frequency_hz: float = 0.0
    packer: struct.Struct = field(init=False)

    def __post_init__(self) -> None:
        ok = "NOT_FOUND" not in self.types and "IN_USE" not in self.types
        self.packer = recipe_struct(self.types) if ok else struct.Struct(">")

    @property
    def valid(self) -> bool:
        """Every variable was found."""
        return "NOT_FOUND" not in self.types

    def unpack(self, data: bytes) -> dict[str, object]:
        """Values of an input data package (a short package fills what it can)."""
        out: dict[str, object] = {}
        offset = 0
        for name, kind in zip(self.names, self.types, strict=True):
            fmt = struct.Struct(">" + TYPE_FORMATS[kind])
            if offset + fmt.size > len(data):
                break
            values = fmt.unpack_from(data, offset)
            out[name] = values[0] if len(values) == 1 else list(values)
            offset += fmt.size
        return out

    def pack(self, values: list[object]) -> bytes:
        """An output data package body (recipe id + values in recipe order)."""
        flat: list[object] = []
        for v in values:
            if isinstance(v, (list, tuple)):
                flat.extend(v)
            else:
                flat.append(v)
        return bytes([self.recipe_id]) + self.packer.pack(*flat)
