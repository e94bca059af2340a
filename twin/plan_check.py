"""The one validator of plans (tsc/plan/candidate) and joint samples (tsc/twin/joints,
tsc/shelf/joints), used by every service that takes them: the actuator before anything moves,
the sim before it checks a plan or mirrors a sample.

The rule set, one for everyone:
  plans
    * joint_names: at least one, each a joint of the robot, none twice. A plan may name a
      subset: the joints it does not name hold their position (the actuator's promise).
    * at least one point and at most MAX_PLAN_POINTS; each point has one position per named
      joint; every time and position finite; times strictly increasing; last - first time at
      most MAX_PLAN_DURATION_S.
    * positions outside the joint limits are not a rejection: they are counted
      (`out_of_range_points`) and whoever plays the plan clamps them.
  samples
    * at least one joint, each a joint of the robot, none twice, every position finite.
Anything else raises PlanRejected, whose message names the plan and what is wrong with it.

`plan_digest` names a plan by its content: the twin's verdict carries it, and the actuator plays a
plan only if an approval names that very digest (a copy changed in any point has another one).
"""
from __future__ import annotations

import hashlib
import math
import struct
from dataclasses import dataclass
from typing import Sequence

import numpy as np
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

from schemas.gen import tsc_pb2 as tsc

MAX_PLAN_POINTS = 1_000_000      # bounds the memory and time validation and resampling take
MAX_PLAN_DURATION_S = 3600.0


class PlanRejected(ValueError):
    """A plan or stream sample that must not move the robot; the message says why."""


@dataclass
class ValidPlan:
    name: str
    joint_index: np.ndarray   # column j of positions drives joint joint_index[j] of the robot
    t_s: np.ndarray           # strictly increasing, starting at 0
    positions: np.ndarray     # (points, columns), rad, finite (not yet clamped)
    out_of_range_points: int  # points outside the joint limits (they get clamped)


def plan_digest(traj: tsc.Trajectory) -> str:
    """Hex SHA-256 of what a plan makes the robot do: its name, joint names, and every time and
    position as IEEE-754 float64 (little-endian), in order. Not of the protobuf bytes, whose
    encoding is not canonical across implementations; `source`, `path` and `period_s` move nothing.

    A plan that performs a skill (`skill` set) adds every field of it, after the points: the twin
    verifies it against the skill's target, so the label is part of what it approved, and each
    performance (its `request_id`) is a candidate of its own that needs a verdict of its own. A plan
    without one hashes as it always did.
    """
    h = hashlib.sha256(b"tsc-plan-v1\0")
    for text in (traj.name, *traj.joint_names):
        h.update(text.encode() + b"\0")
    h.update(struct.pack("<Q", len(traj.points)))
    for p in traj.points:
        h.update(struct.pack(f"<Id{len(p.positions_rad)}d", len(p.positions_rad), p.t_s, *p.positions_rad))
    if traj.HasField("skill"):
        s = traj.skill
        h.update(b"skill\0" + struct.pack("<dQ", s.wheel_target_deg, len(s.parts)))
        for text in (s.name, s.origin, s.template, *s.parts, s.request_id):
            h.update(text.encode() + b"\0")
    return h.hexdigest()


def validate_plan(traj: tsc.Trajectory, joint_names: Sequence[str],
                  lo: Sequence[float] | None = None, hi: Sequence[float] | None = None) -> ValidPlan:
    """`traj` against a robot with `joint_names` (limits lo/hi in rad, per robot joint, for the
    out-of-range count); raises PlanRejected."""
    name = traj.name or "(unnamed)"
    names = list(traj.joint_names)
    if not names:
        raise PlanRejected(f"plan {name}: no joint_names")
    if len(set(names)) != len(names):
        raise PlanRejected(f"plan {name}: duplicate joint names {names}")
    known = {n: i for i, n in enumerate(joint_names)}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise PlanRejected(f"plan {name}: unknown joints {unknown} (this robot has {list(joint_names)})")
    if not traj.points:
        raise PlanRejected(f"plan {name}: no points")
    if len(traj.points) > MAX_PLAN_POINTS:
        raise PlanRejected(f"plan {name}: {len(traj.points)} points, more than {MAX_PLAN_POINTS}")
    bad_len = [i for i, p in enumerate(traj.points) if len(p.positions_rad) != len(names)]
    if bad_len:
        raise PlanRejected(f"plan {name}: point {bad_len[0]} has {len(traj.points[bad_len[0]].positions_rad)} "
                           f"positions for {len(names)} joints")
    t = np.array([p.t_s for p in traj.points], dtype=float)
    q = np.array([list(p.positions_rad) for p in traj.points], dtype=float).reshape(len(t), len(names))
    if not np.all(np.isfinite(t)):
        raise PlanRejected(f"plan {name}: non-finite time at point {int(np.flatnonzero(~np.isfinite(t))[0])}")
    bad = ~np.isfinite(q)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise PlanRejected(f"plan {name}: non-finite position {q[i, j]} at point {i}, joint {names[j]}")
    if len(t) > 1:
        dt = np.diff(t)
        if np.any(dt <= 0):
            i = int(np.flatnonzero(dt <= 0)[0])
            raise PlanRejected(f"plan {name}: times not increasing at point {i + 1} "
                               f"({t[i]:.6g} s then {t[i + 1]:.6g} s)")
    if t[-1] - t[0] > MAX_PLAN_DURATION_S:
        raise PlanRejected(f"plan {name}: lasts {t[-1] - t[0]:.0f} s, more than {MAX_PLAN_DURATION_S:.0f} s")
    idx = np.array([known[n] for n in names])
    outside = 0
    if lo is not None and hi is not None:
        lo_, hi_ = np.asarray(lo, dtype=float)[idx], np.asarray(hi, dtype=float)[idx]
        outside = int(np.any((q < lo_) | (q > hi_), axis=1).sum())
    return ValidPlan(name, idx, t - t[0], q, outside)


def validate_sample(msg: JointStates, joint_names: Sequence[str]) -> dict[int, float]:
    """A joint-angle sample -> {robot joint index: rad}; raises PlanRejected on bad content."""
    if len(msg.joints) == 0:
        raise PlanRejected("joint sample with no joints")
    known = {n: i for i, n in enumerate(joint_names)}
    out: dict[int, float] = {}
    for js in msg.joints:
        if js.name not in known:
            raise PlanRejected(f"joint sample names unknown joint {js.name!r}")
        if known[js.name] in out:
            raise PlanRejected(f"joint sample names {js.name!r} twice")
        if not math.isfinite(js.position):
            raise PlanRejected(f"joint sample: non-finite position {js.position} for {js.name}")
        out[known[js.name]] = js.position
    return out
