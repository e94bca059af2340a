"""The demonstration defines the task (twin/teach.py, issue #29 point 1): takes played in the real
MuJoCo twin teach the turn they made, and takes that define no task are refused with the reason."""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from twin.demo import load_csv
from twin.task import load_task
from twin.teach import TakeRefused, play, task_from_demo

DEMOS = Path(__file__).resolve().parent.parent / "twin" / "demos"


def take(name: str, scale: float = 1.0, arm: str = "both"):
    """A shipped take, its angles scaled (a smaller or larger turn of the same motion), one arm held
    still if asked: the takes a demonstrator could make."""
    d = load_csv(DEMOS / f"{name}.csv")
    q = d.positions_rad * scale
    if arm != "both":
        q[:, [i for i, j in enumerate(d.joint_names) if j.startswith(arm)]] = 0.0
    return replace(d, name=f"{name}x{scale}{'' if arm == 'both' else '-' + arm + '-still'}", positions_rad=q)


def test_a_30_deg_left_take_teaches_the_shipped_task():
    task = task_from_demo(str(DEMOS / "steer_left_30.csv"))
    shipped = load_task("steer_left_30")
    assert task.name == "steer_left_30" and task.target["wheel_deg"] == pytest.approx(30.0, abs=0.2)
    assert (task.reward, task.tsc, task.episode, task.success) == (shipped.reward, shipped.tsc, shipped.episode,
                                                                  shipped.success)
    assert task.demo == {"path": str(DEMOS / "steer_left_30.csv")}


def test_a_15_deg_right_take_teaches_a_right_turn_of_15():
    """Turning the wheel 15 deg right at the shelf teaches 'turn 15 deg right', whatever the
    template's own target (30 left)."""
    task = task_from_demo(take("steer_right_30", 0.5), template="steer_left_30")
    assert task.target["wheel_deg"] == pytest.approx(-15.0, abs=0.5)
    assert task.name == "steer_right_15" and "right" in task.doc and task.demo == {}
    assert task.tsc == load_task("steer_left_30").tsc
    named = task_from_demo(take("steer_right_30", 0.5), name="my_turn")
    assert named.name == "my_turn"


@pytest.mark.parametrize("made, says", [
    (lambda: take("steer_left_30", 0.0), "nothing moved"),
    (lambda: take("steer_left_30", 0.1), "nothing moved"),          # 3 deg: inside the gate's 5 deg
    (lambda: take("steer_left_30", 3.0), "out of reach: l_shoulder_pitch at 24.4 deg .limit 20."),  # Table 3
    (lambda: take("steer_left_30", 1.0, arm="r_"), "off the grips"),  # one arm turns, the other holds
])
def test_a_take_that_defines_no_task_is_refused_with_its_reason(made, says):
    demo = made()
    before = demo.positions_rad.copy()
    with pytest.raises(TakeRefused, match=says):
        task_from_demo(demo)
    assert np.array_equal(demo.positions_rad, before), "the take itself is left as it was"


def test_the_outcome_is_the_physics_not_the_template():
    """The same take in two templates reaches the same wheel angle: the target comes from the
    twin, not from the template's target."""
    a, b = play(take("steer_right_30", 0.5), "steer_left_30"), play(take("steer_right_30", 0.5), "steer_right_30")
    assert a.wheel_deg == pytest.approx(b.wheel_deg) and a.wheel_deg < -10
    assert not a.beyond_limits and max(a.palm_dist_m) < 0.03


def test_the_gate_holds_a_skill_to_its_own_target_and_the_trivial_answers_hold():
    """The twin's gate (PlanVerifier) on plans that carry a skill: the take played open loop passes
    for the task it taught and fails for the template's own (30 left); a plan that does nothing fails
    the task; an untrained actor's plans fail (learning.plan.GateCheck, the check training stops on);
    a skill naming no task this twin knows is rejected, not checked against another."""
    from learning.config import load_config
    from learning.plan import GateCheck, keep_drive_limits, plan_message, take_rollout
    from learning.train import Trainer, agent_specs, make_env
    from schemas.gen import tsc_pb2 as tsc
    from twin import bhr, robot_config
    from twin.envs import BHRSteerEnv
    from twin.plan_verifier import PlanVerifier

    robot = robot_config.load(str(robot_config.DEFAULT_ROBOT))
    verifier = PlanVerifier(robot, load_task("steer_left_30"), bhr.BHRConfig())
    demo = take("steer_right_30", 0.5)
    task = task_from_demo(demo)
    ref = tsc.SkillRef(name=task.name, wheel_target_deg=task.target["wheel_deg"], template="steer_left_30")
    env = BHRSteerEnv(task)

    def plan(rollout, skill=ref):
        traj = plan_message(rollout, "p", "test", env.control_period_s, env.start_joints_rad)
        if skill is not None:
            traj.skill.CopyFrom(skill)
        keep_drive_limits(traj, robot)
        return verifier.verify(traj).verdict

    played = take_rollout(BHRSteerEnv(task), demo)
    assert plan(played).approved, plan(played).reasons
    v = plan(played, skill=None)            # the same path, held to the sim's own task (30 deg left)
    assert not v.approved and any("from the target 30" in r for r in v.reasons), v.reasons
    still = dict(played, joints_rad=[list(np.zeros(6))] * len(played["joints_rad"]))
    v = plan(still)
    assert not v.approved and any(r.startswith("task: final wheel") for r in v.reasons), v.reasons
    v = plan(played, skill=tsc.SkillRef(name="x", wheel_target_deg=-15, template="no_such_template"))
    assert not v.approved and "unknown task 'no_such_template'" in v.reasons[0], v.reasons
    cfg = load_config("exp2").replace(task=task.to_json(), seeds=[0, 1], hidden=16, vec_env=False)
    trainer = Trainer(cfg, agent_specs(cfg), [make_env(cfg, True, None, demo) for _ in range(2)])
    check = GateCheck(trainer, [make_env(cfg, False, None, demo) for _ in range(2)], verifier, robot, "untrained", ref)
    assert check(np.array([True, True])).tolist() == [False, False]
    assert check.best_passing() is None and all(v.reasons for v in check.verdicts.values())
