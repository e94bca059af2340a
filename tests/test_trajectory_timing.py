"""toppra's retiming (twin.trajectory.time_optimal_for_limits) against the uniform stretch
(stretch_for_limits): it keeps the drives' limits where the plan asks too much, it is no slower, and
it moves no point of the plan, only when each is reached."""
from __future__ import annotations

import numpy as np
import pytest

from twin import robot_config
from twin.plan_check import ValidPlan
from twin.robot import BHR_JOINTS
from twin.trajectory import limit_ratios, resample, stretch_for_limits, time_optimal_for_limits

CFG = robot_config.load()
BASE = np.zeros(len(BHR_JOINTS))


def fast_plan() -> ValidPlan:
    """Six joints over 3 s at 0.05 s points: a slow cosine sweep, and one joint that steps into a
    bend at 1 s, about 4x the drives' acceleration there and nowhere else."""
    t = np.arange(61) * 0.05
    s = (1 - np.cos(np.pi * t / t[-1])) / 2
    q = np.outer(s, np.radians([10.0, 5.0, 20.0, -10.0, 5.0, 20.0]))
    q[:, 4] += np.radians(8.0) * np.clip((t - 1.0) / 0.1, 0.0, 1.0)
    return ValidPlan("fast", np.arange(len(BHR_JOINTS)), t, q, 0)


def worst(plan: ValidPlan) -> tuple[float, float]:
    rv, ra = limit_ratios(resample(plan, BASE, CFG.cycle_s), CFG.cycle_s, CFG.vmax, CFG.amax)
    return float(rv.max()), float(ra.max())


@pytest.mark.parametrize("max_speedup", [1.0, None])
def test_toppra_keeps_the_limits_of_a_plan_that_breaks_them_no_slower_than_the_stretch(max_speedup):
    plan = fast_plan()
    assert max(worst(plan)) > 2.0, "the plan as it is asks far more than the drives allow"
    k = stretch_for_limits(plan, BASE, CFG.cycle_s, CFG.vmax, CFG.amax)
    out = time_optimal_for_limits(plan, BASE, CFG.cycle_s, CFG.vmax, CFG.amax, max_speedup=max_speedup)
    v, a = worst(out)
    assert v <= 1.0 and a <= 1.0, (v, a)
    assert out.t_s[-1] <= plan.t_s[-1] * k + 1e-9
    # slowed where the bend is, not everywhere: well under the uniform stretch
    assert out.t_s[-1] < 0.8 * plan.t_s[-1] * k, (out.t_s[-1], plan.t_s[-1] * k)


def test_toppra_moves_no_point_only_when_it_is_reached():
    plan = fast_plan()
    for cap in (1.0, None):
        out = time_optimal_for_limits(plan, BASE, CFG.cycle_s, CFG.vmax, CFG.amax, max_speedup=cap)
        assert np.array_equal(out.positions, plan.positions) and np.array_equal(out.joint_index, plan.joint_index)
        assert out.t_s[0] == 0.0 and np.all(np.diff(out.t_s) > 0)


def test_toppra_never_faster_than_the_plan_keeps_a_plan_within_the_limits_as_it_is():
    plan = fast_plan()
    calm = ValidPlan("calm", plan.joint_index, plan.t_s * 10.0, plan.positions, 0)
    assert max(worst(calm)) < 1.0
    out = time_optimal_for_limits(calm, BASE, CFG.cycle_s, CFG.vmax, CFG.amax, max_speedup=1.0)
    assert np.array_equal(out.t_s, calm.t_s)
    # never faster than the plan's own tempo anywhere: no segment shorter than it was
    fast = time_optimal_for_limits(plan, BASE, CFG.cycle_s, CFG.vmax, CFG.amax, max_speedup=1.0)
    assert np.all(np.diff(fast.t_s) >= np.diff(plan.t_s) * (1 - 1e-6))
    # free to speed up, it plays the calm plan faster, and still within the limits
    free = time_optimal_for_limits(calm, BASE, CFG.cycle_s, CFG.vmax, CFG.amax)
    assert free.t_s[-1] < calm.t_s[-1] and max(worst(free)) <= 1.0
