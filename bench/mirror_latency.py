"""Mirror latency from a recording: how long a shelf movement takes to reach the twin, the drives'
set-points and the drives' actual positions, by cross-correlation of one joint.

    python -m bench.mirror_latency recordings/<stamp>.mcap [--joint r_shoulder_pitch]

Each stream's samples are placed at their own production stamps (the JointStates header stamp: the
shelf's frame read, the twin's publication, the actuator's cycle), resampled on a 0.5 ms grid, and
the lag that maximises the normalised correlation of their velocities (so a constant offset, like a
calibration, does not count) is the latency. The joint that moves most is taken unless one is named.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

from schemas import topics
from twin.recording import read_messages

STREAMS = {"twin": topics.TWIN_JOINTS, "command": topics.ACTUATOR_COMMAND, "actual": topics.ACTUATOR_FEEDBACK}
GRID_S = 0.0005


def joint_streams(path: str | Path) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """key -> joint -> (stamps s, positions rad), for the shelf and the STREAMS keys."""
    want = {topics.SHELF_JOINTS, *STREAMS.values()}
    rows: dict[str, dict[str, list]] = {k: {} for k in want}
    for m in read_messages(path):
        if m.key not in want:
            continue
        msg = JointStates.FromString(m.data)
        t = msg.timestamp.ToNanoseconds() / 1e9 if msg.HasField("timestamp") else m.publish_time / 1e9
        for j in msg.joints:
            rows[m.key].setdefault(j.name, []).append((t, j.position))
    out = {}
    for key, joints in rows.items():
        out[key] = {}
        for name, pts in joints.items():
            a = np.array(sorted(pts))
            out[key][name] = (a[:, 0], a[:, 1])
    return out


def lag_s(ref: tuple[np.ndarray, np.ndarray], sig: tuple[np.ndarray, np.ndarray], max_lag_s: float = 0.3) -> float:
    """The delay of `sig` behind `ref` (seconds) that best lines up their velocities."""
    t0, t1 = max(ref[0][0], sig[0][0]), min(ref[0][-1], sig[0][-1])
    if t1 - t0 < 4 * max_lag_s:
        raise ValueError(f"the streams overlap {t1 - t0:.2f} s only")
    grid = np.arange(t0, t1, GRID_S)
    a = np.gradient(np.interp(grid, *ref))
    b = np.gradient(np.interp(grid, *sig))
    n_lag = int(max_lag_s / GRID_S)
    core = slice(n_lag, len(grid) - n_lag)
    x = a[core]
    best, best_k = -np.inf, 0
    scores = []
    for k in range(0, n_lag):
        y = b[n_lag + k: len(grid) - n_lag + k]
        c = float(np.dot(x - x.mean(), y - y.mean()) / (np.std(x) * np.std(y) * len(x) + 1e-300))
        scores.append(c)
        if c > best:
            best, best_k = c, k
    # parabolic refinement around the peak
    if 0 < best_k < len(scores) - 1:
        y0, y1, y2 = scores[best_k - 1], scores[best_k], scores[best_k + 1]
        denom = y0 - 2 * y1 + y2
        shift = 0.5 * (y0 - y2) / denom if denom else 0.0
    else:
        shift = 0.0
    return (best_k + shift) * GRID_S


def mirror_latency(path: str | Path, joint: str | None = None) -> dict:
    s = joint_streams(path)
    shelf = s[topics.SHELF_JOINTS]
    if not shelf:
        raise ValueError(f"{path}: no {topics.SHELF_JOINTS} in the recording")
    if joint is None:
        joint = max(shelf, key=lambda n: np.ptp(shelf[n][1]))
    out = {"joint": joint, "shelf_samples": len(shelf[joint][0])}
    for label, key in STREAMS.items():
        if joint in s[key]:
            out[f"shelf_to_{label}_ms"] = 1000 * lag_s(shelf[joint], s[key][joint])
            out[f"{label}_samples"] = len(s[key][joint][0])
    return out


def main(args: argparse.Namespace) -> int:
    r = mirror_latency(args.mcap, args.joint)
    print(f"{args.mcap}: joint {r['joint']}")
    for label in STREAMS:
        if f"shelf_to_{label}_ms" in r:
            print(f"  shelf -> {label:8s} {r[f'shelf_to_{label}_ms']:6.1f} ms  ({r[f'{label}_samples']} samples)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m bench.mirror_latency", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mcap", help="a recording of `make mirror` (or any run with the shelf moving)")
    ap.add_argument("--joint", help="the joint to correlate (default: the one that moves most on the shelf)")
    return ap


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
