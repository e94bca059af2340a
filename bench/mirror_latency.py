"""Mirror latency from a recording: how long a shelf movement takes to reach the twin, the drives'
set-points and the drives' actual positions, by cross-correlation of one joint.

    python -m bench.mirror_latency recordings/<stamp>.mcap [--joint r_shoulder_pitch] [--replay]

Each stream's samples are placed at their own production stamps (the JointStates header stamp: the
shelf's frame read, the twin's publication, the actuator's cycle), resampled on a 0.5 ms grid, and
the lag that maximises the normalised correlation of their velocities (so a constant offset, like a
calibration, does not count) is the latency. The joint that moves most is taken unless one is named.

One figure per stream over the whole recording, and the same in WINDOW_S windows (half-overlapping)
of the span the twin mirrored (its samples no further apart than GAP_S; a hold stops them): the
median and the 95th percentile of those, how steady the lag is along the take.

--replay: the recording's twin samples again through each mirror follower (services/actuator/
mirror.py) and SetpointGuard on a simulated 4 ms clock, each sample arriving REPLAY_RX_S after its
stamp: shelf -> set-point without this machine's load, the same samples for both followers.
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
WINDOW_S = 1.0      # long enough for lags to WINDOW_MAX_LAG_S (lag_s wants 4x the lag searched)
WINDOW_MAX_LAG_S = 0.1
GAP_S = 0.05        # the actuator's watchdog: the twin's samples further apart than this were a hold
REPLAY_RX_S = 0.001  # a sample's way from the twin to the actuator, in --replay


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
    twin = s[topics.TWIN_JOINTS].get(joint)
    if twin is not None:
        spans = mirrored_spans(twin[0])
        out["mirrored_s"] = sum(b - a for a, b in spans)
        pairs = {"shelf_to_twin": (shelf[joint], twin)}
        if joint in s[topics.ACTUATOR_COMMAND]:
            cmd = s[topics.ACTUATOR_COMMAND][joint]
            pairs["twin_to_command"] = (twin, cmd)
            pairs["shelf_to_command"] = (shelf[joint], cmd)
        for name, (ref, sig) in pairs.items():
            lags = windowed_lags(ref, sig, spans)
            if lags:
                out[f"{name}_ms_median"] = 1000 * float(np.median(lags))
                out[f"{name}_ms_p95"] = 1000 * float(np.percentile(lags, 95))
                out[f"{name}_windows"] = len(lags)
                out[f"{name}_ms_each"] = [1000 * x for x in lags]
    return out


def mirrored_spans(stamps: np.ndarray) -> list[tuple[float, float]]:
    """The stretches where the twin's samples came no further apart than GAP_S."""
    if len(stamps) < 2:
        return []
    breaks = np.flatnonzero(np.diff(stamps) > GAP_S)
    starts = np.r_[0, breaks + 1]
    ends = np.r_[breaks, len(stamps) - 1]
    return [(float(stamps[a]), float(stamps[b])) for a, b in zip(starts, ends) if stamps[b] > stamps[a]]


def windowed_lags(ref: tuple[np.ndarray, np.ndarray], sig: tuple[np.ndarray, np.ndarray],
                  spans: list[tuple[float, float]]) -> list[float]:
    """lag_s in each WINDOW_S window (stepped by half of it) inside the spans, seconds."""
    lags = []
    for a, b in spans:
        t = a
        while t + WINDOW_S <= b:
            cut = [(x[0][(x[0] >= t) & (x[0] <= t + WINDOW_S)], x[1][(x[0] >= t) & (x[0] <= t + WINDOW_S)])
                   for x in (ref, sig)]
            # the later stream runs on past the window by the longest lag searched
            m = (sig[0] >= t) & (sig[0] <= t + WINDOW_S + WINDOW_MAX_LAG_S)
            cut[1] = (sig[0][m], sig[1][m])
            if min(len(c[0]) for c in cut) > 10 and np.ptp(cut[0][1]) > 0:
                try:
                    lags.append(lag_s(cut[0], cut[1], WINDOW_MAX_LAG_S))
                except ValueError:
                    pass
            t += WINDOW_S / 2
    return lags


def replay(path: str | Path, kind: str, joint: str | None = None) -> dict:
    """The recording's first mirrored span of twin samples through the `kind` follower and the
    guard, cycle by cycle -> the lag shelf -> set-point, and what the guard and ruckig counted."""
    from services.actuator.mirror import MirrorFollower
    from twin import robot_config
    from twin.setpoint_guard import SetpointGuard

    cfg = robot_config.load()
    s = joint_streams(path)
    shelf, twin = s[topics.SHELF_JOINTS], s[topics.TWIN_JOINTS]
    joint = joint or max(shelf, key=lambda n: np.ptp(shelf[n][1]))
    names = [n for n in cfg.joint_names if n in twin]
    a, b = mirrored_spans(twin[names[0]][0])[0]
    t_s = twin[names[0]][0]
    keep = (t_s >= a) & (t_s <= b)
    t_s = t_s[keep]
    x_s = np.array([twin[n][1][keep] for n in names]).T
    idx = [cfg.joint_names.index(n) for n in names]
    f = MirrorFollower(cfg.cycle_s, cfg, kind=kind)
    g = SetpointGuard(cfg, np.array([x_s[0][names.index(n)] if n in names else 0.0 for n in cfg.joint_names]))
    stamps, sent, k, t = [], [], 0, a
    while t < b:
        while k < len(t_s) and t_s[k] + REPLAY_RX_S <= t:
            f.accept(dict(zip(idx, x_s[k])), t_s[k] + REPLAY_RX_S)
            k += 1
        d = f.desired(t, g.pos) if k else None
        sent.append(g.brake() if d is None else g.step(d))   # as ActuatorCore._cycle
        stamps.append(t)
        t += cfg.cycle_s
    j = cfg.joint_names.index(joint)
    m = (shelf[joint][0] >= a) & (shelf[joint][0] <= b)
    ref = (shelf[joint][0][m], shelf[joint][1][m])
    return {"joint": joint, "follower": kind, "replayed_s": b - a,
            "shelf_to_command_ms": 1000 * lag_s(ref, (np.array(stamps), np.array(sent)[:, j]), WINDOW_MAX_LAG_S),
            "guard_limited": g.limited, "guard_bound": f.guard_bound, "ruckig_errors": f.ruckig_errors}


def main(args: argparse.Namespace) -> int:
    if args.replay:
        for kind in ("linear", "ruckig"):
            r = replay(args.mcap, kind, args.joint)
            extra = f", bound ruckig in {r['guard_bound']}, ruckig failed {r['ruckig_errors']}" if kind == "ruckig" else ""
            print(f"{args.mcap}: replay of {r['replayed_s']:.1f} s, {kind:6s} follower: shelf -> command "
                  f"{r['shelf_to_command_ms']:5.1f} ms ({r['joint']}); the guard limited {r['guard_limited']} cycles{extra}")
        return 0
    r = mirror_latency(args.mcap, args.joint)
    print(f"{args.mcap}: joint {r['joint']}")
    for label in STREAMS:
        if f"shelf_to_{label}_ms" in r:
            print(f"  shelf -> {label:8s} {r[f'shelf_to_{label}_ms']:6.1f} ms  ({r[f'{label}_samples']} samples)")
    if "mirrored_s" in r:
        print(f"  in {WINDOW_S:.0f} s windows of the {r['mirrored_s']:.1f} s mirrored: median / p95")
    for name in ("shelf_to_twin", "twin_to_command", "shelf_to_command"):
        if f"{name}_ms_median" in r:
            print(f"  {name.replace('_to_', ' -> '):18s} {r[f'{name}_ms_median']:6.1f} / {r[f'{name}_ms_p95']:6.1f} ms"
                  f"  ({r[f'{name}_windows']} windows)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m bench.mirror_latency", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mcap", help="a recording of `make mirror` (or any run with the shelf moving)")
    ap.add_argument("--joint", help="the joint to correlate (default: the one that moves most on the shelf)")
    ap.add_argument("--replay", action="store_true",
                    help="replay the twin's samples through both mirror followers instead (no load, same samples)")
    return ap


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
