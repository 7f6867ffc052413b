"""Cell configuration: one TOML file describing the table, workspace, robot, camera, physics
and safety limits of a cell, with documented defaults.

Every key is declared once, as a dataclass field whose metadata carries its documentation and
its constraints. The loader, the validator and the commented default file (`soma-bt cell init`)
are all driven by those declarations, so the three can never disagree.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from soma_bt import tomlfiles
from soma_bt.robot import ur5
from soma_bt.robot.gripper import GripperGeometry
from soma_bt.soma.pieces import LETTERS
from soma_bt.transforms import pose_of


def _key(default: Any, doc: str, *, lo: float | None = None, hi: float | None = None,
         length: int | None = None, choices: tuple[str, ...] | None = None) -> Any:
    """Declare one configuration key: its default, documentation and constraints."""
    meta = {"doc": doc, "lo": lo, "hi": hi, "length": length, "choices": choices}
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class TableConfig:
    """The table the pieces lie on; its top is the world plane z = 0."""

    size_m: list[float] = _key([1.1, 0.9], "table top size [x, y]", lo=0.1, length=2)
    centre_m: list[float] = _key([0.0, 0.35], "table top centre [x, y] in the world frame",
                                 length=2)
    colour_rgb: list[int] = _key([128, 128, 124], "table colour (keep it unsaturated)",
                                 lo=0, hi=255, length=3)


@dataclass
class WorkspaceConfig:
    """The rectangle on the table where the pieces must stay; leaving it counts as lost."""

    # The default, 0.58 x 0.41 m, keeps 5 cm (about half a piece's length) inside what the
    # camera sees from the scan pose (0.67 x 0.51 m), so that a strike may spread the pieces
    # that far: fewer pushes after it than on the former 0.44 x 0.34 m (docs/results-narrow;
    # docs/experiments.md, "The wider workspace made the default").

    min_m: list[float] = _key([-0.29, 0.245], "workspace corner [x, y] with the smallest values",
                              length=2)
    max_m: list[float] = _key([0.29, 0.655], "workspace corner [x, y] with the largest values",
                              length=2)


@dataclass
class RobotConfig:
    """Where the UR5 stands. Its home is the scan pose."""

    base_position_m: list[float] = _key([0.0, 0.0, 0.0], "robot base position in the world",
                                        length=3)
    base_yaw_deg: float = _key(0.0, "robot base rotation about the world z axis", lo=-360, hi=360)


@dataclass
class GripperConfig:
    """The two-finger parallel gripper (defaults close to a Robotiq 2F-85)."""

    stroke_m: float = _key(0.085, "full opening between the finger pads", lo=0.02, hi=0.2)
    finger_width_m: float = _key(0.022, "finger pad width (across the closing axis)",
                                 lo=0.005, hi=0.06)
    finger_thickness_m: float = _key(0.008, "finger pad thickness (along the closing axis)",
                                     lo=0.002, hi=0.03)
    finger_length_m: float = _key(0.045, "finger pad length (vertical)", lo=0.01, hi=0.1)
    grip_force_n: float = _key(60.0, "closing force", lo=1.0, hi=250.0)


@dataclass
class CameraConfig:
    """The eye-in-hand RGB-D camera (defaults close to a RealSense SR305 depth stream)."""

    width_px: int = _key(640, "image width", lo=16, hi=4096)
    height_px: int = _key(480, "image height", lo=16, hi=4096)
    fx_px: float = _key(474.4, "focal length x (640 px over 68 deg)", lo=1.0)
    fy_px: float = _key(471.1, "focal length y (480 px over 54 deg)", lo=1.0)
    cx_px: float = _key(319.5, "principal point x", lo=0.0)
    cy_px: float = _key(239.5, "principal point y", lo=0.0)
    near_m: float = _key(0.1, "nearest rendered / measured depth", lo=0.01, hi=1.0)
    far_m: float = _key(2.0, "farthest rendered / measured depth", lo=0.2, hi=20.0)
    in_flange_xyz_m: list[float] = _key(
        [0.0, 0.085, 0.03],
        "hand-eye: camera optical centre in the flange (tool0) frame; optical frame is "
        "x right, y down, z forward", length=3)
    in_flange_rpy_deg: list[float] = _key([0.0, 0.0, 0.0],
                                          "hand-eye: optical frame rotation in the flange frame",
                                          lo=-360, hi=360, length=3)


@dataclass
class ScanConfig:
    """The pose the TCP goes to before every capture."""

    tcp_position_m: list[float] = _key([0.0, 0.535, 0.41],
                                       "TCP position for captures (camera over the workspace)",
                                       length=3)
    tcp_rpy_deg: list[float] = _key([180.0, 0.0, 0.0], "TCP orientation for captures (z down)",
                                    lo=-360, hi=360, length=3)


BIN_WALL_M = 0.005   # thickness of the bin's walls (the simulated tray's), outside its inner size


@dataclass
class BinConfig:
    """The open tray beside the workspace that picked pieces are placed in."""

    # By default the bin's inner wall stands 5.5 cm from the workspace's edge, beyond what an
    # open gripper's pads reach past a grasp there (`soma-bt cell check` refuses less).

    centre_m: list[float] = _key([0.43, 0.30], "bin centre [x, y] on the table", length=2)
    size_m: list[float] = _key([0.16, 0.16], "bin inner size [x, y]", lo=0.05, length=2)
    wall_height_m: float = _key(0.03, "bin wall height", lo=0.005, hi=0.2)


@dataclass
class TaskConfig:
    """What counts as singulated."""

    cube_size_m: float = _key(0.025, "edge of one Soma cube", lo=0.005, hi=0.1)
    clearance_m: float = _key(0.02, "a piece is isolated when every other piece is at least "
                                    "this far (min distance between cubes)", lo=0.0, hi=0.2)


@dataclass
class PhysicsConfig:
    """Nominal physical parameters (the paper's own values are not in its text; ours)."""

    time_step_s: float = _key(1.0 / 240.0, "physics time step", lo=1e-4, hi=0.02)
    cube_mass_kg: float = _key(0.0095, "mass of one cube", lo=1e-4, hi=1.0)
    mass_ratios: dict[str, float] = _key(
        {"V": 1.02, "L": 0.97, "T": 1.0, "Z": 1.03, "A": 0.96, "B": 1.01, "P": 0.99},
        "per-piece mass ratio (piece mass = ratio x cubes x cube mass)", lo=0.5, hi=1.5)
    friction_piece_table: float = _key(0.35, "Coulomb friction piece-table", lo=0.0, hi=2.0)
    friction_piece_piece: float = _key(0.3, "Coulomb friction piece-piece", lo=0.0, hi=2.0)
    restitution_piece_piece: float = _key(0.5, "coefficient of restitution piece-piece",
                                          lo=0.0, hi=1.0)
    restitution_piece_gripper: float = _key(0.6, "coefficient of restitution piece-gripper",
                                            lo=0.0, hi=1.0)


@dataclass
class RealityConfig:
    """How far the simulated reality departs from the nominal values (the reality gap)."""

    gap: float = _key(0.0, "relative spread: each true value is drawn uniformly in "
                           "nominal x [1 - gap, 1 + gap] per run (seeded); 0 = exact", lo=0.0,
                      hi=0.9)


@dataclass
class SafetyConfig:
    """The one safety envelope every backend checks before any motion."""

    tcp_min_m: list[float] = _key([-0.45, 0.05, 0.004], "TCP box corner (smallest x, y, z)",
                                  length=3)
    tcp_max_m: list[float] = _key([0.55, 0.75, 0.70], "TCP box corner (largest x, y, z)",
                                  length=3)
    max_speed_mps: float = _key(0.5, "TCP speed cap for ordinary moves", lo=0.001, hi=3.0)
    max_accel_mps2: float = _key(3.0, "TCP acceleration cap for ordinary moves", lo=0.01,
                                 hi=50.0)
    max_strike_speed_mps: float = _key(1.5, "TCP speed cap for scatter strikes", lo=0.01,
                                       hi=3.0)
    max_strike_accel_mps2: float = _key(12.0, "TCP acceleration cap for scatter strikes",
                                        lo=0.01, hi=100.0)
    max_joint_tcp_speed_mps: float = _key(
        1.5, "TCP speed cap of joint moves (home, scan pose): a move that would pass it "
             "anywhere on its arc runs slower", lo=0.001, hi=3.0)


@dataclass
class UrConfig:
    """The real UR5 behind ur_rtde (used by the `ur` backend only)."""

    robot_host: str = _key("192.168.1.10", "robot controller address (RTDE 30004, dashboard "
                                           "29999, script 30003)")
    rtde_frequency_hz: float = _key(125.0, "RTDE update rate (CB3: 125)", lo=1.0, hi=500.0)
    connect_timeout_s: float = _key(5.0, "give up connecting after this long", lo=0.1, hi=60.0)
    command_timeout_s: float = _key(0.5, "a controller silent for this long is a fault",
                                    lo=0.05, hi=10.0)
    watchdog_s: float = _key(0.5, "stop the robot when the executive has not ticked for this "
                                  "long", lo=0.05, hi=10.0)
    gripper: str = _key("robotiq", "gripper interface: robotiq (URCap socket) or tool_io "
                                   "(tool digital output)", choices=("robotiq", "tool_io"))
    gripper_port: int = _key(63352, "Robotiq URCap socket port", lo=1, hi=65535)
    gripper_output: int = _key(0, "tool digital output that closes the gripper (tool_io)",
                               lo=0, hi=1)


@dataclass
class RealCameraConfig:
    """The real RGB-D camera (an Intel RealSense via pyrealsense2; `ur` backend only)."""

    serial: str = _key("", "device serial number; empty = the first device found")
    frame_timeout_s: float = _key(1.0, "a frame later than this is dropped", lo=0.05,
                                  hi=10.0)
    retries: int = _key(3, "dropped or late frames retried before the capture fails", lo=0,
                        hi=20)
    warmup_frames: int = _key(30, "frames skipped after start (1 s at 30 Hz) while the "
                                  "colour auto controls settle", lo=0, hi=300)
    # A calibrated HSV file holds only under the exposure, gain and white balance it was
    # calibrated under: the colour sensor's are locked for the whole run, each either given
    # here or left to the camera's auto control over the warm-up frames, then frozen.
    exposure_us: float = _key(0.0, "colour exposure time, microseconds (the device sets it in "
                                   "steps of 100 us); 0 = auto-exposure over the warm-up "
                                   "frames, then frozen", lo=0.0, hi=1e6)
    gain: float = _key(-1.0, "colour gain, the device's units; -1 = the gain in effect when "
                             "auto-exposure is switched off", lo=-1.0, hi=1e4)
    white_balance_k: float = _key(0.0, "colour white balance, kelvin; 0 = auto white balance "
                                       "over the warm-up frames, then frozen", lo=0.0,
                                  hi=15000.0)


@dataclass
class CellConfig:
    """The whole cell: one section per part."""

    table: TableConfig = field(default_factory=TableConfig)
    workspace: WorkspaceConfig = field(default_factory=WorkspaceConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    scan: ScanConfig = field(default_factory=ScanConfig)
    bin: BinConfig = field(default_factory=BinConfig)
    task: TaskConfig = field(default_factory=TaskConfig)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    reality: RealityConfig = field(default_factory=RealityConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    ur: UrConfig = field(default_factory=UrConfig)
    realsense: RealCameraConfig = field(default_factory=RealCameraConfig)
    source: str = field(default="<defaults>", metadata={"internal": True})

    # --- derived quantities, one place each ---------------------------------------------
    def workspace_centre_m(self) -> np.ndarray:
        """Centre [x, y] of the workspace rectangle."""
        return (np.asarray(self.workspace.min_m) + np.asarray(self.workspace.max_m)) / 2.0

    def intrinsics(self) -> np.ndarray:
        """3x3 pinhole camera matrix K."""
        c = self.camera
        return np.array([[c.fx_px, 0.0, c.cx_px], [0.0, c.fy_px, c.cy_px], [0.0, 0.0, 1.0]])

    def camera_in_flange(self) -> np.ndarray:
        """4x4 hand-eye transform: the camera optical frame in the flange frame."""
        return pose_of(self.camera.in_flange_xyz_m, rpy_matrix(self.camera.in_flange_rpy_deg))

    def gripper_geometry(self) -> GripperGeometry:
        """The gripper model of the [gripper] section."""
        g = self.gripper
        base = GripperGeometry()
        return GripperGeometry(stroke_m=g.stroke_m, body_size_m=base.body_size_m,
                               mass_kg=base.mass_kg,
                               pad_size_m=(g.finger_thickness_m, g.finger_width_m,
                                           g.finger_length_m),
                               finger_mass_kg=base.finger_mass_kg, max_force_n=g.grip_force_n)

    def scan_tcp_pose(self) -> np.ndarray:
        """4x4 world pose of the TCP at the scan pose."""
        return pose_of(self.scan.tcp_position_m, rpy_matrix(self.scan.tcp_rpy_deg))

    def robot_base_pose(self) -> np.ndarray:
        """4x4 world pose of the robot base."""
        return pose_of(self.robot.base_position_m, rpy_matrix([0.0, 0.0, self.robot.base_yaw_deg]))

    def tcp_to_camera(self) -> np.ndarray:
        """4x4 pose of the camera's optical frame in the TCP frame (the flange's TCP offset
        undone, then the hand-eye transform)."""
        return np.linalg.inv(self.gripper_geometry().tcp_transform()) @ self.camera_in_flange()

    def scan_camera_pose(self) -> np.ndarray:
        """4x4 world pose of the camera's optical frame with the TCP at the scan pose."""
        return self.scan_tcp_pose() @ self.tcp_to_camera()


def rpy_matrix(rpy_deg: list[float] | np.ndarray) -> np.ndarray:
    """Rotation matrix of roll, pitch, yaw (degrees; fixed axes x, y, z: R = Rz Ry Rx)."""
    r, p, y = np.radians(np.asarray(rpy_deg, dtype=float))
    rx = np.array([[1, 0, 0], [0, math.cos(r), -math.sin(r)], [0, math.sin(r), math.cos(r)]])
    ry = np.array([[math.cos(p), 0, math.sin(p)], [0, 1, 0], [-math.sin(p), 0, math.cos(p)]])
    rz = np.array([[math.cos(y), -math.sin(y), 0], [math.sin(y), math.cos(y), 0], [0, 0, 1]])
    return rz @ ry @ rx


# ----------------------------------------------------------------------------------------
# Loading and validation


@dataclass
class ConfigProblem:
    """One problem in a configuration file: where and why."""

    file: str
    key: str
    reason: str

    def __str__(self) -> str:
        where = f"{self.file}: {self.key}" if self.key else self.file
        return f"{where}: {self.reason}"


class CellConfigError(ValueError):
    """A cell file was refused; `problems` lists every problem found."""

    def __init__(self, problems: list[ConfigProblem]) -> None:
        self.problems = problems
        super().__init__("\n".join(str(p) for p in problems))


def _sections() -> list[dataclasses.Field]:
    return [f for f in dataclasses.fields(CellConfig) if not f.metadata.get("internal")]


def _check_number(value: Any, meta: dict, want_int: bool) -> str | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return f"expected {'an integer' if want_int else 'a number'}, got {type(value).__name__}"
    if want_int and not isinstance(value, int):
        return f"expected an integer, got {value!r}"
    try:
        if not math.isfinite(float(value)):
            return "must be finite"
    except OverflowError:       # a TOML integer past the float range
        return f"out of range (a number of {len(str(abs(value)))} digits)"
    if meta["lo"] is not None and value < meta["lo"]:
        return f"must be >= {meta['lo']}, got {value}"
    if meta["hi"] is not None and value > meta["hi"]:
        return f"must be <= {meta['hi']}, got {value}"
    return None


def _coerce(value: Any, f: dataclasses.Field) -> tuple[Any, str | None]:
    """Check one value against its declaration; return the value to store or a reason."""
    meta = f.metadata
    default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
    if isinstance(default, bool):
        return (value, None) if isinstance(value, bool) else (None, "expected true or false")
    if isinstance(default, (int, float)):
        reason = _check_number(value, meta, isinstance(default, int))
        return (None, reason) if reason else (float(value) if isinstance(default, float)
                                              else int(value), None)
    if isinstance(default, str):
        if not isinstance(value, str):
            return None, f"expected a string, got {type(value).__name__}"
        if meta["choices"] and value not in meta["choices"]:
            return None, f"must be one of {', '.join(meta['choices'])}, got {value!r}"
        return value, None
    if isinstance(default, list):
        if not isinstance(value, list):
            return None, f"expected a list, got {type(value).__name__}"
        if meta["length"] is not None and len(value) != meta["length"]:
            return None, f"expected {meta['length']} values, got {len(value)}"
        want_int = bool(default) and isinstance(default[0], int)
        out = []
        for i, item in enumerate(value):
            reason = _check_number(item, meta, want_int)
            if reason:
                return None, f"item {i}: {reason}"
            out.append(int(item) if want_int else float(item))
        return out, None
    if isinstance(default, dict):
        if not isinstance(value, dict):
            return None, f"expected a table, got {type(value).__name__}"
        unknown = sorted(set(value) - set(default))
        if unknown:
            return None, f"unknown piece letter(s) {', '.join(unknown)}"
        merged = dict(default)
        for k, item in value.items():
            reason = _check_number(item, meta, False)
            if reason:
                return None, f"{k}: {reason}"
            merged[k] = float(item)
        return merged, None
    raise TypeError(f"unsupported default for {f.name}")


def config_from_dict(data: dict, source: str = "<dict>") -> CellConfig:
    """Build a validated CellConfig from parsed TOML; raise CellConfigError listing problems."""
    problems: list[ConfigProblem] = []
    cfg = CellConfig(source=source)
    known = {f.name: f for f in _sections()}
    for name in data:
        if name not in known:
            problems.append(ConfigProblem(source, name, f"unknown section (known: "
                                                          f"{', '.join(known)})"))
    for name, _sect_field in known.items():
        raw = data.get(name, {})
        if not isinstance(raw, dict):
            problems.append(ConfigProblem(source, name, "expected a [section] table"))
            continue
        section = getattr(cfg, name)
        fields = {f.name: f for f in dataclasses.fields(section)}
        for key, value in raw.items():
            if key not in fields:
                close = difflib.get_close_matches(key, list(fields), n=1)
                hint = f" (did you mean {close[0]}?)" if close else ""
                problems.append(ConfigProblem(source, f"{name}.{key}", f"unknown key{hint}"))
                continue
            coerced, reason = _coerce(value, fields[key])
            if reason:
                problems.append(ConfigProblem(source, f"{name}.{key}", reason))
            else:
                setattr(section, key, coerced)
    if not problems:
        problems.extend(_cross_checks(cfg))
    if problems:
        raise CellConfigError(problems)
    return cfg


def _cross_checks(cfg: CellConfig) -> list[ConfigProblem]:
    """Constraints that involve more than one key."""
    out: list[ConfigProblem] = []
    src = cfg.source
    lo, hi = np.asarray(cfg.workspace.min_m), np.asarray(cfg.workspace.max_m)
    if np.any(lo >= hi):
        out.append(ConfigProblem(src, "workspace.max_m", "must be larger than workspace.min_m "
                                                         "on both axes"))
    t_lo = np.asarray(cfg.table.centre_m) - np.asarray(cfg.table.size_m) / 2
    t_hi = np.asarray(cfg.table.centre_m) + np.asarray(cfg.table.size_m) / 2
    if np.any(lo < t_lo) or np.any(hi > t_hi):
        out.append(ConfigProblem(src, "workspace", "workspace must lie on the table"))
    s_lo, s_hi = np.asarray(cfg.safety.tcp_min_m), np.asarray(cfg.safety.tcp_max_m)
    if np.any(s_lo >= s_hi):
        out.append(ConfigProblem(src, "safety.tcp_max_m", "must be larger than safety.tcp_min_m"))
    from soma_bt.cell.paths import ordinary_rate_problems  # paths reads this module

    out += [ConfigProblem(src, f"safety.{key}", reason)
            for key, reason in ordinary_rate_problems(cfg.safety.max_speed_mps,
                                                      cfg.safety.max_accel_mps2)]
    if cfg.safety.max_strike_speed_mps < cfg.safety.max_speed_mps:
        out.append(ConfigProblem(src, "safety.max_strike_speed_mps",
                                 "must be at least safety.max_speed_mps"))
    if cfg.safety.max_strike_accel_mps2 < cfg.safety.max_accel_mps2:
        # the strike's approach and stop would be held below what every transit may do
        out.append(ConfigProblem(src, "safety.max_strike_accel_mps2",
                                 "must be at least safety.max_accel_mps2"))
    if cfg.camera.near_m >= cfg.camera.far_m:
        out.append(ConfigProblem(src, "camera.far_m", "must be larger than camera.near_m"))
    if cfg.camera.cx_px >= cfg.camera.width_px or cfg.camera.cy_px >= cfg.camera.height_px:
        out.append(ConfigProblem(src, "camera.cx_px", "principal point outside the image"))
    b_lo = np.asarray(cfg.bin.centre_m) - np.asarray(cfg.bin.size_m) / 2
    b_hi = np.asarray(cfg.bin.centre_m) + np.asarray(cfg.bin.size_m) / 2
    if np.all(b_hi > lo) and np.all(b_lo < hi):
        out.append(ConfigProblem(src, "bin.centre_m", "bin overlaps the workspace"))
    else:
        # A piece at the workspace's edge is grasped there with the fingers open: the pads
        # reach past the grasp by half the stroke and a pad's thickness, and half a pad's
        # width across. A bin wall within that reach is where the pads land (hybrid
        # random-7-s32-flat on a workspace 5 mm from the wall: three grasps failed on it).
        g = cfg.gripper_geometry()
        reach = math.hypot(g.stroke_m / 2 + g.pad_size_m[0], g.pad_size_m[1] / 2)
        apart = np.maximum(0.0, np.maximum(b_lo - BIN_WALL_M - hi, lo - b_hi - BIN_WALL_M))
        gap = float(np.hypot(*apart))
        if gap < reach:
            out.append(ConfigProblem(
                src, "bin.centre_m", f"the bin's wall stands {gap:.3f} m from the workspace, "
                f"within the {reach:.3f} m an open gripper's pads reach past a grasp at the "
                "workspace's edge: such a grasp would land on the wall (move the bin or "
                "shrink the workspace)"))
    if np.any(b_lo < t_lo) or np.any(b_hi > t_hi):
        out.append(ConfigProblem(src, "bin.centre_m", "bin must lie on the table"))
    # Every push and pick is over the workspace, every place over the bin, every capture at
    # the scan pose: outside the safety box, each of them would be refused mid-run.
    if np.any(lo < s_lo[:2]) or np.any(hi > s_hi[:2]):
        out.append(ConfigProblem(src, "safety.tcp_min_m" if np.any(lo < s_lo[:2])
                                 else "safety.tcp_max_m",
                                 "the safety box must hold the workspace in x and y"))
    bin_xy = np.asarray(cfg.bin.centre_m)
    if np.any(bin_xy < s_lo[:2]) or np.any(bin_xy > s_hi[:2]):
        out.append(ConfigProblem(src, "bin.centre_m", "bin centre outside the safety box "
                                                      "(safety.tcp_min_m, tcp_max_m) in x, y"))
    scan = np.asarray(cfg.scan.tcp_position_m)
    if np.any(scan < s_lo) or np.any(scan > s_hi):
        out.append(ConfigProblem(src, "scan.tcp_position_m", "outside the safety box "
                                                             "(safety.tcp_min_m, tcp_max_m)"))
    elif ur5.elbow_up(np.linalg.inv(cfg.robot_base_pose()) @ cfg.scan_tcp_pose(),
                      tool_offset=cfg.gripper_geometry().tcp_transform()) is None:
        out.append(ConfigProblem(src, "scan.tcp_position_m", "out of the UR5's reach from "
                                                             "robot.base_position_m"))
    else:
        out += _view_problems(cfg)
    missing = [k for k in LETTERS if k not in cfg.physics.mass_ratios]
    if missing:
        out.append(ConfigProblem(src, "physics.mass_ratios", f"missing {', '.join(missing)}"))
    return out


def _view_problems(cfg: CellConfig) -> list[ConfigProblem]:
    """From the scan pose, the camera must see every corner of the workspace on the table,
    within its depth range: vision sees only what is in the frame."""
    cam = cfg.scan_camera_pose()
    lo, hi = cfg.workspace.min_m, cfg.workspace.max_m
    corners = np.array([[x, y, 0.0] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])
    world_to_cam = np.linalg.inv(cam)
    in_cam = corners @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
    c = cfg.camera
    for corner, point in zip(corners, in_cam, strict=True):
        where = f"workspace corner [{corner[0]:g}, {corner[1]:g}]"
        if not c.near_m <= point[2] <= c.far_m:
            reason = (f"{where} is at depth {point[2]:.3f} m, outside camera.near_m.."
                      f"far_m [{c.near_m:g}, {c.far_m:g}]")
        else:
            u, v = (cfg.intrinsics() @ point)[:2] / point[2]
            if 0.0 <= u <= c.width_px - 1 and 0.0 <= v <= c.height_px - 1:
                continue
            reason = (f"{where} is at pixel ({u:.0f}, {v:.0f}), outside the "
                      f"{c.width_px}x{c.height_px} image")
        return [ConfigProblem(cfg.source, "scan", "from the scan pose the camera does not see "
                                                  f"the whole workspace: {reason}")]
    return []


def load_cell_config(path: str | Path | None) -> CellConfig:
    """Load and validate a cell file; None gives the defaults. Raises CellConfigError."""
    if path is None:
        return CellConfig()
    path = Path(path)
    try:
        _, data = tomlfiles.load(path)
    except tomlfiles.TomlFileError as exc:
        raise CellConfigError([ConfigProblem(str(path), "", str(exc))]) from exc
    return config_from_dict(data, str(path))


# ----------------------------------------------------------------------------------------
# Writing


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (int, str)):
        return repr(value) if isinstance(value, int) else f'"{value}"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + " }"
    raise TypeError(type(value))


def config_to_toml(cfg: CellConfig, header: str = "") -> str:
    """The configuration as TOML, every section and key preceded by its documentation."""
    lines = [header.rstrip()] if header else []
    for sect_field in _sections():
        section = getattr(cfg, sect_field.name)
        doc = (type(section).__doc__ or "").strip()
        lines += ["", f"# {doc}", f"[{sect_field.name}]"]
        for f in dataclasses.fields(section):
            meta = f.metadata
            bounds = []
            if meta.get("lo") is not None:
                bounds.append(f">= {meta['lo']}")
            if meta.get("hi") is not None:
                bounds.append(f"<= {meta['hi']}")
            suffix = f" ({', '.join(bounds)})" if bounds else ""
            lines.append(f"# {meta['doc']}{suffix}")
            lines.append(f"{f.name} = {_toml_value(getattr(section, f.name))}")
    return "\n".join(lines).lstrip("\n") + "\n"


DEFAULT_HEADER = (
    "# soma-bt cell file. Every key is optional; a missing key takes the default shown.\n"
    "# Units are in the key names (_m metres, _s seconds, _deg degrees, _px pixels)."
)
