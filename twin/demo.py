"""The one demonstration format.

A demonstration is a `tsc.Demonstration` protobuf (schemas/proto/tsc.proto) saved as
`recordings/demos/<name>.demo.pb`. Shelf takes and generated demos (the exp1 B-spline arc)
alike are written and read only through this module, and the TSC reward resamples it to
the env's steps or track points. Angles are radians in robot joint convention. A file is read
by `load` (.demo.pb), `load_csv` (degrees) or `load_any` (either, by its suffix); `resolve_demo`
gives an env its demonstration (a Demo or a file) restricted to the env's joints.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from schemas.gen import tsc_pb2 as tsc
from twin.paths import RECORDINGS_DIR

SUFFIX = ".demo.pb"
DEMO_DIR = RECORDINGS_DIR / "demos"


@dataclass
class Demo:
    name: str
    joint_names: list[str]
    t_s: np.ndarray                 # (T,) seconds since the take started, increasing
    positions_rad: np.ndarray       # (T, n)
    velocities_rad_s: np.ndarray | None = None
    source: str = ""
    calibration: dict = field(default_factory=dict)
    filter: dict = field(default_factory=dict)
    metadata: dict[str, str] = field(default_factory=dict)
    created_ns: int = field(default_factory=time.time_ns)

    def __post_init__(self) -> None:
        self.t_s = np.asarray(self.t_s, dtype=float)
        self.positions_rad = np.asarray(self.positions_rad, dtype=float).reshape(len(self.t_s), -1)
        if self.positions_rad.shape[1] != len(self.joint_names):
            raise ValueError(f"demo {self.name!r}: {self.positions_rad.shape[1]} columns for "
                             f"{len(self.joint_names)} joint names")
        if len(self.t_s) > 1 and np.any(np.diff(self.t_s) <= 0):
            raise ValueError(f"demo {self.name!r}: sample times must increase")
        if not np.all(np.isfinite(self.positions_rad)):
            raise ValueError(f"demo {self.name!r}: positions contain NaN or inf")

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if len(self.t_s) else 0.0

    def resample(self, n: int) -> np.ndarray:
        """(n, joints) positions at n evenly spaced instants over the take (linear interpolation).

        The TSC reward compares step k of an episode (or track point k) with sample k of this.
        """
        if len(self.t_s) == 1:
            return np.repeat(self.positions_rad, n, axis=0)
        tq = np.linspace(self.t_s[0], self.t_s[-1], n)
        return np.stack([np.interp(tq, self.t_s, self.positions_rad[:, j])
                         for j in range(len(self.joint_names))], axis=1)

    def select(self, joint_names: list[str]) -> "Demo":
        """The same demo restricted/reordered to the given joints (KeyError if one is missing)."""
        idx = [self.joint_names.index(j) for j in joint_names]
        vel = None if self.velocities_rad_s is None else self.velocities_rad_s[:, idx]
        return Demo(self.name, list(joint_names), self.t_s, self.positions_rad[:, idx], vel, self.source,
                    self.calibration, self.filter, dict(self.metadata), self.created_ns)

    # protobuf
    def to_proto(self, path: str = "") -> tsc.Demonstration:
        msg = tsc.Demonstration(name=self.name, source=self.source, joint_names=self.joint_names,
                                calibration_json=json.dumps(self.calibration, sort_keys=True),
                                filter_json=json.dumps(self.filter, sort_keys=True), path=path)
        msg.metadata.update(self.metadata)
        msg.created.FromNanoseconds(self.created_ns)
        for i, t in enumerate(self.t_s):
            s = msg.samples.add(t_s=float(t), positions_rad=self.positions_rad[i].tolist())
            if self.velocities_rad_s is not None:
                s.velocities_rad_s.extend(self.velocities_rad_s[i].tolist())
        return msg

    @classmethod
    def from_proto(cls, msg: tsc.Demonstration) -> "Demo":
        if not msg.samples:
            raise ValueError(f"demo {msg.name!r} has no samples")
        t = np.array([s.t_s for s in msg.samples])
        pos = np.array([list(s.positions_rad) for s in msg.samples])
        vel = None
        if all(len(s.velocities_rad_s) == len(msg.joint_names) for s in msg.samples):
            vel = np.array([list(s.velocities_rad_s) for s in msg.samples])
        return cls(msg.name, list(msg.joint_names), t, pos, vel, msg.source,
                   json.loads(msg.calibration_json or "{}"), json.loads(msg.filter_json or "{}"),
                   dict(msg.metadata), msg.created.ToNanoseconds())

    # files
    def save(self, path: Path | str | None = None) -> Path:
        path = Path(path) if path else DEMO_DIR / f"{self.name}{SUFFIX}"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(path.suffix + ".tmp")
        tmp.write_bytes(self.to_proto(str(path)).SerializeToString())
        tmp.replace(path)  # atomic: a reader never sees half a demo
        return path


def load(path: Path | str) -> Demo:
    path = Path(path)
    try:
        msg = tsc.Demonstration.FromString(path.read_bytes())
    except Exception as e:
        raise ValueError(f"{path}: not a tsc.Demonstration file ({e})") from e
    return Demo.from_proto(msg)


# CSV (human-editable; the shelf emulator plays these): header `t_s,<joint names...>`, angles in DEGREES.

def load_csv(path: Path | str, name: str | None = None) -> Demo:
    path = Path(path)
    lines = [ln for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    if not lines:
        raise ValueError(f"{path}: empty demo CSV")
    header = [h.strip() for h in lines[0].split(",")]
    if header[0] != "t_s" or len(header) < 2:
        raise ValueError(f"{path}: header must be 't_s,<joint names...>', got {lines[0]!r}")
    try:
        rows = np.array([[float(v) for v in ln.split(",")] for ln in lines[1:]])
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e
    if rows.ndim != 2 or rows.shape[1] != len(header):
        raise ValueError(f"{path}: every row needs {len(header)} values")
    if len(rows) < 2 or np.any(np.diff(rows[:, 0]) <= 0):
        raise ValueError(f"{path}: needs at least two rows with increasing t_s")
    return Demo(name or path.stem, header[1:], rows[:, 0], np.radians(rows[:, 1:]), source=f"file:{path}")


def save_csv(demo: Demo, path: Path | str, decimals: int = 4) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    deg = np.degrees(demo.positions_rad)
    out = [",".join(["t_s", *demo.joint_names])]
    out += [",".join([f"{t:.4f}", *(f"{v:.{decimals}f}" for v in row)]) for t, row in zip(demo.t_s, deg)]
    path.write_text("\n".join(out) + "\n")
    return path


# Either file, by its suffix.

def load_any(path: Path | str) -> Demo:
    """A .csv (load_csv, degrees) or any other file as a tsc.Demonstration (load)."""
    path = Path(path)
    return load_csv(path) if path.suffix == ".csv" else load(path)


def resolve_demo(spec, joint_names: list[str]) -> Demo:
    """A Demo from a Demo, a .demo.pb path or a .csv path (degrees), restricted to joint_names."""
    d = spec if isinstance(spec, Demo) else load_any(spec)
    try:
        return d.select(list(joint_names))
    except (KeyError, ValueError) as e:
        raise ValueError(f"demo {d.name!r} has joints {d.joint_names}, this env needs {list(joint_names)}") from e
