"""Demonstrations as they really come: the oracle's motion with a person's imperfections.

    python -m twin.demo_variants --out recordings/demos/variants     # one CSV per variant + errors.json

The shipped `steer_left_30` demonstration is an oracle: the twin's own grip IK at every sample, so
its angles are exactly the robot's. A person on the shelf is not. Each variant below is the motion
a demonstrator makes (what the shelf emulator plays with `--trajectory`, or a person would), with
one imperfection the TSC comparison measures its benefit against:

  oracle       the shipped IK solution (twin.make_demos.steer_demo(30))
  offset       a calibration offset: every joint reads `offset_deg` (3) off, the same sign on all
  slow         a late start (2 s still) and the turn at 0.6x the oracle's pace
  fast         the turn at 1.6x the oracle's pace, then 3 s still before the take is stopped: TSC
               resamples the whole take to the episode's 200 steps, so a take's timing moves every
               demonstrated angle onto another step
  hesitant     the turn stops for `pause_s` (1.5 s) halfway, then goes on
  kinematics   the demonstrator's body: forearms `forearm_scale` (1.15) x the robot's, so the angles
               that grip the wheel for them miss the robot's grips
  angle25      the demonstration of another task: 25 deg shown for the 30 deg task

Two of them also come with their parameter in the name (`variant(name)`, `PARAMETERISED`), for sweeps:

  offset=D     the calibration offset at D deg (offset=3 is `offset`; offset=0 is the oracle)
  pace=S       the turn at S x the oracle's pace, still HOLD_S (0.5 s) before and after it (pace=1 is the
               oracle). TSC resamples a whole take to the episode's steps, so a pace moves the turn's share
               of the take (and of the episode), not its speed alone

`demo_error_deg` is the one figure of how wrong a demonstration is: the mean absolute joint error
(deg) against the oracle, both resampled to the env's steps as TSC compares them (twin/tsc.py).
"""
from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from twin import bhr
from twin.demo import Demo, save_csv
from twin.make_demos import steer_demo

TARGET_DEG = 30.0
HOLD_S, TURN_S, DT = 0.5, 4.0, 0.02     # twin.make_demos' human-like turn: still, turn, still
N_STEPS = 200                            # exp2's episode: TSC resamples a demo to this many steps


def oracle(name: str = "oracle") -> Demo:
    return steer_demo(TARGET_DEG, name)[0]


def offset(demo: Demo, offset_deg: float = 3.0, name: str = "offset") -> Demo:
    """A calibration offset: each joint reads offset_deg more than it is."""
    return _renamed(demo, name, positions=demo.positions_rad + math.radians(offset_deg),
                    why=f"calibration offset {offset_deg:+g} deg on every joint")


def paced(speed: float, name: str, before_s: float = HOLD_S, after_s: float = HOLD_S) -> Demo:
    """The oracle's turn at `speed` x its pace (a turn of TURN_S / speed), still before_s before it
    and after_s after it."""
    d, _ = steer_demo(TARGET_DEG, name, hold_s=before_s, turn_s=TURN_S / speed, dt=DT)
    if after_s != before_s:   # steer_demo holds before_s at both ends: move the end to after_s
        turn_end = before_s + TURN_S / speed
        keep = d.t_s <= turn_end + 1e-9
        tail = np.arange(1, int(round(after_s / DT)) + 1) * DT + d.t_s[keep][-1]
        d = Demo(name, d.joint_names, np.concatenate([d.t_s[keep], tail]),
                 np.concatenate([d.positions_rad[keep], np.repeat(d.positions_rad[keep][-1:], len(tail), axis=0)]),
                 source=d.source, metadata=dict(d.metadata))
    d.metadata["imperfection"] = f"still {before_s:g} s, the turn at {speed:g}x the oracle's pace, still {after_s:g} s"
    return d


def hesitant(demo: Demo, pause_s: float = 1.5, name: str = "hesitant") -> Demo:
    """The turn stops halfway (at the middle of the take) for pause_s, then goes on."""
    mid = demo.t_s[0] + demo.duration_s / 2
    k = int(np.searchsorted(demo.t_s, mid))
    dt = float(np.median(np.diff(demo.t_s)))
    n_pause = max(1, int(round(pause_s / dt)))
    t = np.concatenate([demo.t_s[:k], demo.t_s[k - 1] + dt * np.arange(1, n_pause + 1),
                        demo.t_s[k:] + n_pause * dt])
    q = np.concatenate([demo.positions_rad[:k], np.repeat(demo.positions_rad[k - 1:k], n_pause, axis=0),
                        demo.positions_rad[k:]])
    return _renamed(demo, name, t_s=t, positions=q, why=f"pauses {pause_s:g} s halfway through the turn")


def kinematics(forearm_scale: float = 1.15, name: str = "kinematics") -> Demo:
    """The grip IK solved in the demonstrator's body (forearms forearm_scale x the robot's)."""
    body = replace(bhr.BHRConfig(), forearm_m=bhr.BHRConfig().forearm_m * forearm_scale)
    d, _ = steer_demo(TARGET_DEG, name, hold_s=HOLD_S, turn_s=TURN_S, dt=DT, cfg=body)
    d.metadata["imperfection"] = f"the demonstrator's forearms are {forearm_scale:g}x the robot's"
    return d


def other_angle(wheel_deg: float = 25.0, name: str = "angle25") -> Demo:
    d, _ = steer_demo(wheel_deg, name, hold_s=HOLD_S, turn_s=TURN_S, dt=DT)
    d.metadata["imperfection"] = f"a {wheel_deg:g} deg turn shown for the {TARGET_DEG:g} deg task"
    return d


def _renamed(demo: Demo, name: str, t_s=None, positions=None, why: str = "") -> Demo:
    return Demo(name, list(demo.joint_names), demo.t_s if t_s is None else t_s,
                demo.positions_rad if positions is None else positions, source=f"variant:{name}",
                metadata={**demo.metadata, "imperfection": why})


# Every named variant of the module doc, oracle first: each made from the oracle's motion (some
# solve their own), so one variant costs its own IK solve and not every variant's.
_MAKERS = {
    "oracle": lambda o: o,
    "offset": offset,
    "slow": lambda o: paced(0.6, "slow", before_s=2.0),
    "fast": lambda o: paced(1.6, "fast", after_s=3.0),
    "hesitant": hesitant,
    "kinematics": lambda o: kinematics(),
    "angle25": lambda o: other_angle(),
}
NAMED = tuple(_MAKERS)


def variants() -> dict[str, Demo]:
    """Every variant of the module doc, by name, oracle first."""
    o = oracle()
    return {name: make(o) for name, make in _MAKERS.items()}


# Parameterised variants: kind -> (what the value is, its (lowest, highest), the motion at that value)
PARAMETERISED = {
    "offset": ("deg on every joint", (-30.0, 30.0), lambda v, name: offset(oracle(), v, name)),
    "pace": ("x the oracle's pace", (0.1, 10.0), lambda v, name: paced(v, name)),
}


def parse(name: str) -> tuple[str, float | None]:
    """A variant's name as (kind, value): ("fast", None) for a named one of variants(), ("offset", 4.0)
    for "offset=4". ValueError, saying what is wanted, for anything else (an unknown kind, a value that
    is no finite number or outside its range)."""
    forms = f"one of {', '.join(NAMED)}, or " + ", ".join(
        f"{k}=VALUE ({what}, {lo:g} to {hi:g})" for k, (what, (lo, hi), _) in PARAMETERISED.items())
    kind, eq, text = name.partition("=")
    if not eq:
        if name in NAMED:
            return name, None
        raise ValueError(f"no demo variant {name!r}: want {forms}")
    if kind not in PARAMETERISED:
        raise ValueError(f"no parameterised variant {kind!r} in {name!r}: want {forms}")
    what, (lo, hi), _ = PARAMETERISED[kind]
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"variant {name!r}: {text!r} is not a number (want {kind}=VALUE, {what})") from None
    if not math.isfinite(value) or not lo <= value <= hi:
        raise ValueError(f"variant {name!r}: {kind} must be a number from {lo:g} to {hi:g} ({what})")
    return kind, value


def canonical(name: str) -> str:
    """The variant's name as results carry it: "offset=4.0" and "offset=+4" are "offset=4"."""
    kind, value = parse(name)
    return kind if value is None else f"{kind}={value:g}"


def variant(name: str) -> Demo:
    """The motion of one variant by name: a named one (variants()) or a parameterised one ("offset=4",
    "pace=0.5"), named canonically. ValueError for a name parse() refuses."""
    kind, value = parse(name)
    if value is None:
        return _MAKERS[kind](oracle())
    return PARAMETERISED[kind][2](value, canonical(name))


def demo_error_deg(demo: Demo, reference: Demo, n: int = N_STEPS) -> float:
    """Mean |joint error| (deg) of `demo` against `reference`, both resampled to n steps (as TSC does)."""
    a, b = demo.select(reference.joint_names).resample(n), reference.resample(n)
    return float(np.degrees(np.abs(a - b)).mean())


def main(args: argparse.Namespace) -> int:
    out = Path(args.out)
    vs = variants()
    errors = {}
    for name, d in vs.items():
        path = save_csv(d, out / f"{name}.csv")
        errors[name] = {"error_deg": demo_error_deg(d, vs["oracle"]), "imperfection": d.metadata.get("imperfection", ""),
                        "duration_s": d.duration_s, "csv": str(path)}
        print(f"{path}: {errors[name]['error_deg']:.2f} deg from the oracle ({errors[name]['imperfection'] or 'the oracle'})")
    (out / "errors.json").write_text(json.dumps(errors, indent=1))
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(prog="python -m twin.demo_variants", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="recordings/demos/variants", help="folder for the CSVs (default %(default)s)")
    raise SystemExit(main(ap.parse_args()))
