"""Robot config: which CANopen node drives which joint, with which EDS and limits. Shared by the
actuator (what it may send) and the twin (what it approves): one robot, one set of limits.

Degrees in the file (humans edit it), radians everywhere after `load()`.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from twin.robot import TABLE3_LIMITS_DEG

ROBOTS_DIR = Path(__file__).parent / "robots"
DEFAULT_ROBOT = ROBOTS_DIR / "bhr.json"


@dataclass(frozen=True)
class JointConfig:
    name: str            # joint name as on the bus (twin.robot.BHR_JOINTS)
    node_id: int         # CANopen node id of its drive (1..127)
    min_rad: float       # set-points are clamped to [min_rad, max_rad] by the master
    max_rad: float
    max_vel: float       # rad/s, set-point velocity limit
    max_acc: float       # rad/s^2, set-point acceleration limit


@dataclass(frozen=True)
class RobotConfig:
    name: str
    eds: Path                      # object dictionary shared by master and emulated drives
    cycle_s: float                 # SYNC period (4 ms in the paper)
    counts_per_rad: float          # position units of 0x607A/0x6064
    drive_limit_margin_rad: float  # drives' own 0x607D limits sit this far outside the master's
    following_error_window_rad: float  # 0x6065: the drive faults beyond this
    motor_time_constant_s: float   # emulator's first-order motor model
    joints: tuple[JointConfig, ...]

    @property
    def joint_names(self) -> tuple[str, ...]:
        return tuple(j.name for j in self.joints)

    # Per-joint limits as arrays in joint order (a fresh array each time: callers may scale them).
    @property
    def lo(self) -> np.ndarray:
        return np.array([j.min_rad for j in self.joints])

    @property
    def hi(self) -> np.ndarray:
        return np.array([j.max_rad for j in self.joints])

    @property
    def vmax(self) -> np.ndarray:
        return np.array([j.max_vel for j in self.joints])

    @property
    def amax(self) -> np.ndarray:
        return np.array([j.max_acc for j in self.joints])

    @property
    def count_rad(self) -> float:
        """One encoder count: a position closer to a limit than this is on it, as the drive sees it."""
        return 1.0 / self.counts_per_rad

    def to_counts(self, rad: float) -> int:
        return int(round(rad * self.counts_per_rad))

    def to_rad(self, counts: int) -> float:
        return counts / self.counts_per_rad


class ConfigError(ValueError):
    pass


def load(path: str | Path = DEFAULT_ROBOT) -> RobotConfig:
    path = Path(path)
    raw = json.loads(path.read_text())
    joints = []
    for j in raw["joints"]:
        if not (1 <= int(j["node_id"]) <= 127):
            raise ConfigError(f"{path}: joint {j['name']}: node id {j['node_id']} is not in 1..127")
        if j["min_deg"] >= j["max_deg"]:
            raise ConfigError(f"{path}: joint {j['name']}: min_deg must be below max_deg")
        if j["name"] in TABLE3_LIMITS_DEG:
            lo, hi = TABLE3_LIMITS_DEG[j["name"]]
            # A config may narrow Table 3 but never widen it: those are the arms' safe range.
            if j["min_deg"] < lo or j["max_deg"] > hi:
                raise ConfigError(f"{path}: joint {j['name']}: [{j['min_deg']}, {j['max_deg']}] deg "
                                  f"exceeds Table 3 [{lo}, {hi}] deg")
        joints.append(JointConfig(
            name=j["name"], node_id=int(j["node_id"]),
            min_rad=math.radians(j["min_deg"]), max_rad=math.radians(j["max_deg"]),
            max_vel=math.radians(j["max_vel_deg_s"]), max_acc=math.radians(j["max_acc_deg_s2"])))
    ids = [j.node_id for j in joints]
    if len(set(ids)) != len(ids):
        raise ConfigError(f"{path}: duplicate node ids {ids}")
    eds = (path.parent / raw["eds"]).resolve()
    if not eds.exists():
        raise ConfigError(f"{path}: EDS file {eds} not found")
    return RobotConfig(
        name=raw.get("name", path.stem), eds=eds, cycle_s=float(raw["cycle_s"]),
        counts_per_rad=raw["counts_per_rev"] / (2 * math.pi),
        drive_limit_margin_rad=math.radians(raw.get("drive_limit_margin_deg", 2.0)),
        following_error_window_rad=math.radians(raw.get("following_error_window_deg", 6.0)),
        motor_time_constant_s=raw.get("motor_time_constant_ms", 10) / 1000.0,
        joints=tuple(joints))


