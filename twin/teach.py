"""The demonstration defines the task (issue #29, point 1): a take is played in the twin's own model,
and what it achieved becomes the task's target; the rest comes from a template task.

    task = task_from_demo(demo)                         # steer_right_15 from a 15 deg right take
    task = task_from_demo(demo, template="steer_left_30", name="my_turn")

For BHR the outcome is the wheel angle the demonstrated arms reach with the palms on the grips: the
take's joint angles, resampled to the template's episode, are commanded to the position-servoed
twin as the increments its actions allow (what learning.from_demo plays too), and the wheel's final
angle is read from the physics. Reward coefficients, lambda/eta, tolerances and episode limits are
the template's. A take is refused (TakeRefused, with its reason) when
  - nothing moved: the wheel turned less than the gate's own tolerance (`wheel_tol_deg`), so no
    turn can be told from holding still;
  - it is out of reach: a joint of the take beyond the robot's limits (Table 3), where the twin
    cannot follow the demonstrator (within them, BHR's arms cannot push the wheel to its stop);
  - it is off the grips: a palm ends farther from its grip than the gate allows (`palm_end_m`),
    so the wheel angle is not what the arms were turning.
The take itself is never changed here; keeping it is its owner's business.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

from twin.demo import Demo, resolve_demo
from twin.plan_verifier import success_criteria
from twin.task import Task, load_task

# A joint of the take this far past its limit is still the twin's to follow (the shelf's calibration
# and the Kalman filter leave a fraction of a degree); farther is out of reach.
LIMIT_SLACK_DEG = 0.5


class TakeRefused(ValueError):
    """A take that cannot define a task, and why."""


@dataclass(frozen=True)
class Outcome:
    """What a take achieved in the twin."""
    wheel_deg: float                      # the wheel's final angle (+ left, as the robot sees it)
    palm_dist_m: tuple[float, float]      # each palm's distance from its grip at the end
    beyond_limits: tuple[str, ...]        # "joint at X deg (limit Y)" for each joint the take overruns
    steps: int


def play(demo: Demo | str, template: str | Task = "steer_left_30") -> Outcome:
    """The take played through the template's BHR twin, from the zero pose."""
    from twin.envs import BHRSteerEnv, follow_demo   # here: the envs import MuJoCo models, the task code need not
    env = BHRSteerEnv(template)
    reference = resolve_demo(demo, env.joint_names).resample(env.steps)     # (steps, joints) rad
    world = env.world
    beyond = []
    for j, name in enumerate(env.joint_names):
        lo, hi = math.degrees(world.lo[j]), math.degrees(world.hi[j])
        low, high = math.degrees(reference[:, j].min()), math.degrees(reference[:, j].max())
        if low < lo - LIMIT_SLACK_DEG:
            beyond.append(f"{name} at {low:.1f} deg (limit {lo:g})")
        if high > hi + LIMIT_SLACK_DEG:
            beyond.append(f"{name} at {high:.1f} deg (limit {hi:g})")
    steps = sum(1 for _ in follow_demo(env, demo))
    left, right = world.palm_distances()
    return Outcome(math.degrees(world.wheel), (float(left), float(right)), tuple(beyond), steps)


def task_from_demo(demo: Demo | str, template: str | Task = "steer_left_30", name: str | None = None) -> Task:
    """The task a take teaches: the template with the wheel angle the take reached as its target, or
    TakeRefused naming why the take defines none."""
    base = load_task(template)
    if base.world != "bhr":
        raise TakeRefused(f"template {base.name!r} is a {base.world!r} task: only BHR takes define a task yet")
    success = success_criteria(base)
    out = play(demo, base)
    label = demo.name if isinstance(demo, Demo) else str(demo)
    if out.beyond_limits:
        raise TakeRefused(f"take {label!r} is out of reach: {'; '.join(out.beyond_limits)}")
    worst = max(out.palm_dist_m)
    if worst > success["palm_end_m"]:
        raise TakeRefused(f"take {label!r} is off the grips: a palm ends {worst * 1000:.0f} mm from its grip "
                          f"(the gate allows {success['palm_end_m'] * 1000:.0f} mm)")
    if abs(out.wheel_deg) < success["wheel_tol_deg"]:
        raise TakeRefused(f"take {label!r}: nothing moved (the wheel turned {out.wheel_deg:.1f} deg, less than "
                          f"the gate's tolerance of {success['wheel_tol_deg']:g} deg)")
    wheel = round(out.wheel_deg, 1)
    side = "left" if wheel > 0 else "right"
    task_name = name or f"steer_{side}_{round(abs(wheel)):d}"
    # The task's own demonstration is the take: its file where it came from one; a take held only in
    # memory names none, and whoever trains on the task passes it (the template's would be another motion).
    return dataclasses.replace(
        base, name=task_name, target={**base.target, "wheel_deg": wheel},
        demo={"path": demo} if isinstance(demo, str) else {},
        doc=f"Taught by take {label!r}: the wheel {abs(wheel):g} deg {side} with the palms on the grips "
            f"(within {worst * 1000:.0f} mm); the rest is task {base.name!r}.")
