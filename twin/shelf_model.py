"""The shelf model: configuration (channels -> robot joints) and calibration (counts -> degrees).

Library code (no bus, no service): the shelf service converts and calibrates with it, and the
viewer reads recorded counts through it. Two files, because they change at different times:

- the shelf config (twin/shelves/<id>.json) describes the frame as built: which channel
  is which anatomical joint, its mechanical range, which robot joint it drives and with what sign
  and offset (the shelf's zero pose is "arms drooping naturally", the robot's is not);
- the calibration (recordings/calibration/<id>.json) is what `calibrate` measures: per channel the
  zero count, the gain (deg/count) and the direction the potentiometer turns. Until one exists the
  config's nominal values are used.

    shelf_deg = direction * (count - zero_count) * gain
    robot_rad = radians(sign * shelf_deg + offset_deg)
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from twin.paths import RECORDINGS_DIR

SHELVES_DIR = Path(__file__).resolve().parent / "shelves"
CALIBRATION_DIR = RECORDINGS_DIR / "calibration"
ADC_BITS = 12
COUNT_MAX = (1 << ADC_BITS) - 1  # 4095: the STM32's A/D full scale (the wire protocol checks it too)
MAX_CHANNELS = 20                # potentiometers the board samples (and one frame carries)
RAIL_COUNTS = 8  # a reading this close to 0 or 4095 is an open wiper (worn track), not an angle


@dataclass(frozen=True)
class Channel:
    channel: int
    name: str                          # anatomical joint of the shelf
    limits_deg: tuple[float, float]    # mechanical range of the shelf joint
    nominal_zero_count: float
    gain_deg_per_count: float
    direction: int
    joint: str | None = None           # robot joint it drives, None: fixed/unused channel
    sign: int = 1                      # robot = sign * shelf + offset
    offset_deg: float = 0.0


@dataclass(frozen=True)
class ShelfConfig:
    shelf_id: str
    channels: tuple[Channel, ...]
    path: str = ""

    @classmethod
    def load(cls, path_or_id: str | Path) -> "ShelfConfig":
        path = Path(path_or_id)
        if not path.suffix:
            path = SHELVES_DIR / f"{path_or_id}.json"
        if not path.exists():
            known = sorted(p.stem for p in SHELVES_DIR.glob("*.json"))
            raise FileNotFoundError(f"no shelf config {path_or_id!r}: {path} does not exist (known: {known})")
        raw = json.loads(path.read_text())
        chans = []
        for c in raw["channels"]:
            c = {k: v for k, v in c.items() if k in Channel.__dataclass_fields__}
            c["limits_deg"] = tuple(float(x) for x in c["limits_deg"])
            chans.append(Channel(**c))
        chans.sort(key=lambda c: c.channel)
        if [c.channel for c in chans] != list(range(len(chans))):
            raise ValueError(f"{path}: channels must be numbered 0..{len(chans) - 1}")
        if len(chans) > MAX_CHANNELS:
            raise ValueError(f"{path}: {len(chans)} channels, the board samples at most {MAX_CHANNELS}")
        joints = [c.joint for c in chans if c.joint]
        if len(set(joints)) != len(joints):
            raise ValueError(f"{path}: a robot joint is driven by two channels")
        return cls(raw["shelf_id"], tuple(chans), str(path))

    @property
    def n_channels(self) -> int:
        return len(self.channels)

    @property
    def mapped(self) -> list[Channel]:
        return [c for c in self.channels if c.joint]

    @property
    def joint_names(self) -> list[str]:
        return [c.joint for c in self.mapped]

    def to_dict(self) -> dict:
        return {"shelf_id": self.shelf_id, "path": self.path,
                "channels": [asdict(c) for c in self.channels]}


@dataclass
class Calibration:
    shelf_id: str
    zero_count: list[float]
    gain_deg_per_count: list[float]
    direction: list[int]
    created: str = field(default_factory=lambda: time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))
    method: str = "nominal"            # "nominal" (from the shelf config) or "zero-pose capture"
    still_spread_deg: list[float] = field(default_factory=list)  # motion measured during capture

    @classmethod
    def nominal(cls, config: ShelfConfig) -> "Calibration":
        return cls(config.shelf_id, [float(c.nominal_zero_count) for c in config.channels],
                   [c.gain_deg_per_count for c in config.channels], [c.direction for c in config.channels])

    @staticmethod
    def path_for(shelf_id: str, directory: Path | str | None = None) -> Path:
        return Path(directory or CALIBRATION_DIR) / f"{shelf_id}.json"

    @classmethod
    def load_or_nominal(cls, config: ShelfConfig, directory: Path | str | None = None) -> "Calibration":
        path = cls.path_for(config.shelf_id, directory)
        if not path.exists():
            return cls.nominal(config)
        raw = json.loads(path.read_text())
        cal = cls(**{k: v for k, v in raw.items() if k in cls.__dataclass_fields__})
        if len(cal.zero_count) != config.n_channels:
            raise ValueError(f"{path}: {len(cal.zero_count)} channels, the shelf config has {config.n_channels}")
        return cal

    def save(self, directory: Path | str | None = None) -> Path:
        path = self.path_for(self.shelf_id, directory)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(asdict(self), indent=1))
        tmp.replace(path)
        return path

    def to_dict(self) -> dict:
        return asdict(self)


class NotStill(ValueError):
    """The arm moved during a zero-pose capture."""


class Converter:
    """counts -> validated robot joint angles, vectorised over the mapped channels."""

    def __init__(self, config: ShelfConfig, cal: Calibration):
        self.config, self.cal = config, cal
        idx = [c.channel for c in config.mapped]
        self.idx = np.array(idx, dtype=int)
        self.zero = np.array(cal.zero_count, dtype=float)[idx]
        self.k = (np.array(cal.direction, dtype=float) * np.array(cal.gain_deg_per_count, dtype=float))[idx]
        self.lo = np.array([c.limits_deg[0] for c in config.mapped])
        self.hi = np.array([c.limits_deg[1] for c in config.mapped])
        self.sign = np.array([c.sign for c in config.mapped], dtype=float)
        self.offset = np.array([c.offset_deg for c in config.mapped])
        self.rail_lo, self.rail_hi = RAIL_COUNTS, COUNT_MAX - RAIL_COUNTS

    def shelf_deg(self, counts) -> tuple[np.ndarray, np.ndarray]:
        """(shelf angles of the mapped channels in degrees, valid mask)."""
        c = np.asarray(counts, dtype=float)[self.idx]
        deg = (c - self.zero) * self.k
        valid = (c > self.rail_lo) & (c < self.rail_hi) & (deg >= self.lo) & (deg <= self.hi) & np.isfinite(deg)
        return deg, valid

    def robot_rad(self, counts) -> tuple[np.ndarray, np.ndarray]:
        deg, valid = self.shelf_deg(counts)
        return np.radians(self.sign * deg + self.offset), valid

    def robot_limits_rad(self) -> tuple[np.ndarray, np.ndarray]:
        """Range of what robot_rad can return for a valid reading."""
        a, b = self.sign * self.lo + self.offset, self.sign * self.hi + self.offset
        return np.radians(np.minimum(a, b)), np.radians(np.maximum(a, b))


def capture_zero(config: ShelfConfig, base: Calibration, counts: np.ndarray, t_s: np.ndarray,
                 max_motion_deg: float = 1.0, window_s: float = 0.25) -> Calibration:
    """A calibration whose zero counts are the mean of a still interval (frames x channels).

    Refuses (NotStill) when any mapped channel's short-window means spread more than
    max_motion_deg: noise and vibration average out within a window, a movement does not.
    Rail readings (open wiper) are left out of the mean; a channel with too few good ones refuses.
    """
    counts = np.asarray(counts, dtype=float)
    t_s = np.asarray(t_s, dtype=float)
    if len(counts) < 20 or t_s[-1] - t_s[0] < 2 * window_s:
        raise ValueError(f"zero-pose capture needs at least {2 * window_s:.1f} s of frames, got {len(counts)}")
    gain = np.abs(np.array(base.gain_deg_per_count))
    zero = list(base.zero_count)
    spread = []
    bins = np.floor((t_s - t_s[0]) / window_s).astype(int)
    moved = []
    for ch in range(config.n_channels):
        x = counts[:, ch]
        ok = (x > RAIL_COUNTS) & (x < COUNT_MAX - RAIL_COUNTS)
        if ok.sum() < 0.5 * len(x):
            raise NotStill(f"channel {ch} ({config.channels[ch].name}): {len(x) - ok.sum()} of {len(x)} "
                           f"readings at the rail; check the potentiometer before calibrating")
        means = [x[ok & (bins == b)].mean() for b in np.unique(bins[ok])
                 if (ok & (bins == b)).sum() >= 5]
        spread_deg = float((max(means) - min(means)) * gain[ch]) if means else 0.0
        spread.append(round(spread_deg, 3))
        if config.channels[ch].joint and spread_deg > max_motion_deg:
            moved.append(f"{config.channels[ch].name} moved {spread_deg:.2f} deg")
        zero[ch] = float(x[ok].mean())
    if moved:
        raise NotStill("the arm moved during the zero-pose capture (" + ", ".join(moved) +
                       f"; limit {max_motion_deg} deg); hold the arms drooping still and retry")
    return Calibration(config.shelf_id, zero, list(base.gain_deg_per_count), list(base.direction),
                       method="zero-pose capture", still_spread_deg=spread)


def robot_to_shelf_deg(config: ShelfConfig, joint_names: list[str], robot_deg: np.ndarray) -> np.ndarray:
    """Inverse mapping (synthetic recordings play robot-convention angles through it).

    robot_deg: (T, len(joint_names)) degrees -> (T, channels) shelf degrees; channels that drive
    no listed joint stay at the zero pose.
    """
    robot_deg = np.atleast_2d(np.asarray(robot_deg, dtype=float))
    shelf = np.zeros((len(robot_deg), config.n_channels))
    for c in config.mapped:
        if c.joint in joint_names:
            shelf[:, c.channel] = (robot_deg[:, joint_names.index(c.joint)] - c.offset_deg) / c.sign
    return shelf


def shelf_deg_to_counts(cal: Calibration, shelf_deg: np.ndarray) -> np.ndarray:
    """Ideal (noise-free, unquantised) counts a potentiometer with this calibration would read."""
    k = np.array(cal.direction, dtype=float) * np.array(cal.gain_deg_per_count)
    return np.array(cal.zero_count) + np.asarray(shelf_deg) / k
