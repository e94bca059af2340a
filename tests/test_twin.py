"""The MuJoCo twin: kinematics, solvability, envs, the TSC reward and tasks-as-data."""
from __future__ import annotations

import json
import math
import warnings

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import twin.envs  # noqa: F401  registers the ids
from twin import bhr, planar
from twin.contract import StepInfo, step_info
from twin.demo import Demo, load_csv, save_csv
from twin.envs import BHR_ID, PLANAR_ID, BHRSteerEnv, PlanarTrackEnv
from twin.robot import BHR_JOINTS, PLANAR_JOINTS, TABLE3_LIMITS_DEG
from twin.task import DEMO_CSV_DIR, TaskError, available, load_task
from twin.tsc import TSCReward, tsc_reward


# ---- experiment 1 kinematics ------------------------------------------------------------

def test_planar_mujoco_fingertip_equals_equations_9_to_11():
    env = PlanarTrackEnv("exp1_arc")
    rng = np.random.default_rng(1)
    l1, l2, l3 = env.lengths
    for _ in range(200):
        th = rng.uniform(-math.pi, math.pi, 3)
        env.data.qpos[:3] = th
        mujoco.mj_kinematics(env.model, env.data)
        to, ta, tb = th
        a = np.array([math.cos(math.pi - to), math.sin(to)]) * l1
        b = a + np.array([math.cos(math.pi - (to + ta)), math.sin(to + ta)]) * l2
        c = b + np.array([math.cos(math.pi - (to + ta + tb)), math.sin(to + ta + tb)]) * l3
        np.testing.assert_allclose(env.data.site_xpos[env.tip_site, :2], c, atol=1e-12)
        np.testing.assert_allclose(env.data.xpos[env.body_ids[1], :2], a, atol=1e-12)
        np.testing.assert_allclose(env.data.xpos[env.body_ids[2], :2], b, atol=1e-12)
        np.testing.assert_allclose(planar.fk(th, env.lengths)[2], c, atol=1e-12)


def test_exp1_track_and_demo_pass_table1_rows():
    track = planar.make_track(planar.PlanarConfig())
    deg = np.degrees(track.demo_rad)
    assert track.points.shape == (50, 2)
    np.testing.assert_allclose(deg[0], planar.TABLE1_T1, atol=1e-9)
    np.testing.assert_allclose(deg[1], planar.TABLE1_T2, atol=1e-9)
    np.testing.assert_allclose(deg[49], planar.TABLE1_T50, atol=1e-9)
    # the demonstration comes from the same curve: its FK is the track
    for k in range(50):
        np.testing.assert_allclose(planar.fk(track.demo_rad[k], (0.30, 0.25, 0.10))[2], track.points[k], atol=1e-12)
    # a smooth arc over the shoulder: the fingertip rises above O in the middle
    assert track.points[24, 1] > 0.4 and np.abs(np.diff(deg, axis=0)).max() < 12
    # the paper's noise: sigma^2 = 2 deg^2, seeded
    noisy = planar.track_demo(track, 2.0, seed=0)
    err = np.degrees(noisy.positions_rad - track.demo_rad)
    assert 1.2 < err.var() < 3.0
    np.testing.assert_array_equal(noisy.positions_rad, planar.track_demo(track, 2.0, seed=0).positions_rad)


def test_shipped_exp1_csv_is_the_noise_free_demo():
    d = load_csv(DEMO_CSV_DIR / "exp1_arc.csv")
    track = planar.make_track(planar.PlanarConfig())
    assert d.joint_names == list(PLANAR_JOINTS)
    np.testing.assert_allclose(d.positions_rad, track.demo_rad, atol=math.radians(1e-4))


# ---- experiment 2 world -------------------------------------------------------------------

def test_bhr_zero_pose_palms_on_grips_and_conventions():
    w = bhr.BHRWorld()
    w.reset()
    assert w.palm_distances().max() < 1e-9 and w.wheel == 0.0
    palms = w.palms()
    assert palms[0, 1] > 0 > palms[1, 1], "left palm at +y"
    centre, axis, radius = bhr.wheel_frame(w.cfg)
    chest_front = w.model.geom("chest").pos[0] + w.model.geom("chest").size[0]
    assert abs((centre[0] - chest_front) - 0.15) < 1e-9, "wheel ~15 cm in front of the chest"
    tilt = math.degrees(math.acos(abs(axis[0])))
    assert abs(tilt - 30.0) < 1e-9, "wheel plane 30 deg from the vertical"
    base = w.palms()
    # Joint 1 and Joint 3 positive = the arm rotates downwards
    for j in ("l_shoulder_pitch", "l_elbow_pitch"):
        q = np.zeros(6)
        q[BHR_JOINTS.index(j)] = math.radians(5)
        w.set_joints_kinematic(q, follow=False)
        assert w.palms()[0, 2] < base[0, 2]
    # Joint 2 positive = away from the trunk, on both arms
    q = np.radians([0, 5, 0, 0, 5, 0])
    w.set_joints_kinematic(q, follow=False)
    assert w.palms()[0, 1] > base[0, 1] and w.palms()[1, 1] < base[1, 1]


def test_joint_limits_hold_in_both_envs():
    env = BHRSteerEnv("steer_left_30")
    env.reset(seed=0)
    hi = env.action_space.high
    for sign in (1.0, -1.0):
        for _ in range(60):
            _, _, _, _, info = env.step(sign * 10 * hi)   # beyond the bound: clipped
        cmd = np.array(step_info(info).theta_cmd_rad)
        lo_hi = np.radians([TABLE3_LIMITS_DEG[j][0 if sign < 0 else 1] for j in BHR_JOINTS])
        np.testing.assert_allclose(cmd, lo_hi, atol=1e-12)
        assert np.all(np.abs(np.array(step_info(info).joints_rad) - lo_hi) < math.radians(0.5))
        assert abs(step_info(info).wheel_deg) <= 90.0
    p = PlanarTrackEnv("exp1_arc")
    p.reset(seed=0)
    for _ in range(300):
        _, _, _, _, info = p.step(np.full(3, 1.0))
    assert np.all(np.array(step_info(info).joints_rad) <= math.pi + 1e-12)
    assert np.allclose(np.diff(np.array([step_info(p.step(np.full(3, -1.0))[4]).joints_rad for _ in range(2)]), axis=0),
                       -p.action_space.high)


def test_coordinated_turn_left_turns_the_wheel_left():
    w = bhr.BHRWorld()
    w.reset()
    q_goal, _ = bhr.solve_grip_ik(w, math.radians(20))
    z0 = w.palms()[:, 2]
    for s in np.linspace(0, 1, 41)[1:]:
        w.set_joints_kinematic(s * q_goal)
    assert abs(math.degrees(w.wheel) - 20) < 0.1
    assert w.palm_distances().sum() < 1e-3
    assert w.palms()[0, 2] < z0[0] and w.palms()[1, 2] > z0[1], "left palm down, right palm up"


def test_pulling_one_palm_away_raises_its_distance_while_the_wheel_stays():
    w = bhr.BHRWorld()
    w.reset()
    q = np.zeros(6)
    for k in range(1, 21):                      # left shoulder up 20 deg, 1 deg at a time
        q[0] = math.radians(-k)
        w.set_joints_kinematic(q)
    d = w.palm_distances()
    assert d[0] > w.cfg.grip_reach_m and d[0] > 0.05
    assert d[1] < 1e-9
    assert abs(w.wheel) < 1e-9


@pytest.mark.parametrize("task", [t for t in available() if load_task(t).world == "bhr"])
def test_every_bhr_task_is_reachable_inside_table3(task):
    t = load_task(task)
    w = bhr.BHRWorld()
    q, dist = bhr.solve_grip_ik(w, math.radians(t.target["wheel_deg"]))
    assert dist < 0.01, f"{task}: best l_l + l_r {dist * 1000:.1f} mm"
    assert np.all(q >= w.lo - 1e-12) and np.all(q <= w.hi + 1e-12)
    # and the twin really turns the wheel there from the joints alone
    w.reset()
    for s in np.linspace(0, 1, 31)[1:]:
        w.set_joints_kinematic(s * q)
    assert abs(math.degrees(w.wheel) - t.target["wheel_deg"]) < 0.5
    assert w.palm_distances().sum() < 0.01


@pytest.mark.parametrize("task", ["steer_left_30", "steer_right_30"])
def test_shipped_steer_demo_turns_the_servoed_twin(task):
    t = load_task(task)
    demo = load_csv(t.demo_path("csv"))
    assert demo.joint_names == list(BHR_JOINTS) and 4.0 <= demo.duration_s <= 6.0
    env = BHRSteerEnv(task)
    env.reset(seed=0)
    ref = demo.resample(env.steps)
    worst = 0.0
    for k in range(env.steps):
        _, _, _, _, info = env.step(ref[k] - np.array(env.theta_cmd))
        worst = max(worst, step_info(info).palm_dist_left_m + step_info(info).palm_dist_right_m)
    assert abs(step_info(info).wheel_deg - t.target["wheel_deg"]) < 0.5
    assert worst < 0.01


# ---- envs ---------------------------------------------------------------------------------

def _tsc_layer(env):
    while not isinstance(env, TSCReward):
        env = env.env
    return env


@pytest.mark.parametrize("env_id", [BHR_ID, PLANAR_ID])
@pytest.mark.parametrize("tsc", [False, True])
def test_envs_pass_check_env(env_id, tsc):
    env = gym.make(env_id, tsc=tsc)
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # check_env only warns: make its warnings failures
        warnings.filterwarnings("ignore", message=".*different from the unwrapped version.*")
        check_env(_tsc_layer(env) if tsc else env.unwrapped, skip_render_check=True)
    env.close()


def _rollout(env_id, seed, n, **kw):
    env = gym.make(env_id, **kw)
    obs, _ = env.reset(seed=seed, options={"init_noise_deg": 1.0})
    rng = np.random.default_rng(seed)
    out = [obs]
    for _ in range(n):
        obs, r, te, tr, info = env.step(rng.uniform(env.action_space.low, env.action_space.high))
        out.append(np.r_[obs, r, te, tr, list(step_info(info).reward_terms.values())])
    return np.concatenate(out)


@pytest.mark.parametrize("env_id,n", [(BHR_ID, 60), (PLANAR_ID, 400)])
def test_seeded_rollouts_are_bit_identical(env_id, n):
    a = _rollout(env_id, 7, n, tsc=True)
    b = _rollout(env_id, 7, n, tsc=True)
    c = _rollout(env_id, 8, n, tsc=True)
    assert a.tobytes() == b.tobytes()
    assert a.tobytes() != c.tobytes()


def test_envs_vectorise():
    for env_id in (BHR_ID, PLANAR_ID):
        v = gym.make_vec(env_id, num_envs=2, vectorization_mode="sync", tsc=True)
        obs, _ = v.reset(seed=3)
        obs2, r, te, tr, info = v.step(v.action_space.sample())
        assert obs2.shape[0] == 2 and r.shape == (2,) and all(isinstance(si, StepInfo) for si in info["twin"])
        v.close()


def test_info_reports_every_term_and_task_figures():
    env = gym.make(BHR_ID, task="steer_left_30", tsc=True)
    env.reset(seed=0)
    _, r, _, _, info = env.step(np.zeros(6))
    t = step_info(info).reward_terms
    assert set(t) >= {"r1", "r2", "r3"} and t["r3"] == t["r_p"]
    assert r == pytest.approx(t["r1"] + t["r2"] + t["r3"], abs=1e-12)
    assert t["r1"] == pytest.approx(-0.5 * 30.0, abs=1e-6)        # wheel at 0, target 30 deg
    assert t["r2"] == pytest.approx(-0.5 * math.log(100 * 0.001))  # palms on the grips: the floor
    for k in ("wheel_deg", "palm_dist_left_m", "palm_dist_right_m"):
        assert isinstance(getattr(step_info(info), k), float)
    assert len(step_info(info).joints_rad) == 6
    p = gym.make(PLANAR_ID, tsc=False)
    p.reset(seed=0)
    _, r, _, _, info = p.step(np.zeros(3))
    assert set(step_info(info).reward_terms) == {"r_o", "r_d", "r_p"} and step_info(info).reward_terms["r_p"] == 0.0
    si = step_info(info)
    assert len(si.fingertip) == len(si.target) == 2 and si.track_point == 0 and len(si.joints_rad) == 3
    assert si.wheel_deg is None and si.palm_dist_m is None          # figures exp1 has not
    assert r == pytest.approx(step_info(info).reward_terms["r_o"] + step_info(info).reward_terms["r_d"])


def test_planar_track_points_advance_on_dwell():
    env = PlanarTrackEnv("exp1_arc")
    env.reset(seed=0)
    # following the noise-free demo joint by joint reaches every point after dwell_steps
    k_seen, steps = [], 0
    while True:
        k = env.k
        goal = env.track.demo_rad[min(k, env.K - 1)]
        obs, r, te, tr, info = env.step(goal - env.theta)
        steps += 1
        k_seen.append(step_info(info).track_point)
        if te:
            break
    assert step_info(info).points_reached == 50
    assert obs[-1] in (0.0, 1.0) and steps < 50 * 400
    assert sorted(set(k_seen)) == list(range(50))


# ---- TSC reward ---------------------------------------------------------------------------

def test_tsc_reward_matches_hand_computed_cases():
    d = math.radians
    # eq. 6b: errors 1, 2, 3 deg, eta 1 -> mean 2 -> -λ ln 2
    assert tsc_reward([d(1), d(2), d(3)], [0, 0, 0], [1, 1, 1], 20.0, "abs") == pytest.approx(-20 * math.log(2))
    # eq. 6a: errors 1, 2, 3 deg squared, eta (1, 2, 3) -> (1 + 8 + 27) / 3 = 12
    assert tsc_reward([d(1), d(-2), d(3)], [0, 0, 0], [1, 2, 3], 0.5, "square") == pytest.approx(-0.5 * math.log(12))
    # a mean error of exactly 1 deg gives 0, as the paper says
    assert tsc_reward([d(1)] * 6, [0] * 6, [1] * 6, 20.0, "abs") == pytest.approx(0.0, abs=1e-12)
    # the eps guard: zero error is -λ ln ε, not inf
    assert tsc_reward([0.3, 0.2], [0.3, 0.2], [1, 1], 20.0, "abs", eps=0.1) == pytest.approx(-20 * math.log(0.1))
    assert tsc_reward([0.0], [d(0.01)], [1], 1.0, "square", eps=1e-3) == pytest.approx(-math.log(1e-3))


def test_tsc_wrapper_adds_r_p_against_the_resampled_demo(tmp_path):
    t = np.linspace(0, 5, 11)
    pos = np.outer(np.linspace(0, 1, 11), np.radians([10, -4, 20, -10, -4, 5]))
    demo = Demo("ramp", list(BHR_JOINTS), t, pos)
    path = demo.save(tmp_path / "ramp.demo.pb")
    env = gym.make(BHR_ID, task="steer_left_30", tsc=True, demo=str(path), tsc_lambda=2.0,
                   tsc_eta=[1, 2, 1, 1, 1, 1])
    env.reset(seed=0)
    ref = demo.resample(200)
    a = np.radians([1, 0.5, -1, 0, 0.2, 0])
    _, _, _, _, info = env.step(a)
    err = np.abs(np.degrees(a - ref[0]))
    expected = -2.0 * math.log(max(0.1, float(np.dot([1, 2, 1, 1, 1, 1], err)) / 6))
    assert step_info(info).reward_terms["r3"] == pytest.approx(expected, rel=1e-12)
    _, _, _, _, info = env.step(a)
    err = np.abs(np.degrees(2 * a - ref[1]))
    assert step_info(info).reward_terms["r3"] == pytest.approx(-2.0 * math.log(float(np.dot([1, 2, 1, 1, 1, 1], err)) / 6))
    # the exp1 default demo is the noisy B-spline, one sample per track point, eq. 6a
    p = gym.make(PLANAR_ID, tsc=True)
    p.reset(seed=0)
    wrapper = _tsc_layer(p)
    assert wrapper.reference.shape == (50, 3) and wrapper.error == "square"
    _, _, _, _, info = p.step(np.zeros(3))
    e2 = np.degrees(np.array(step_info(info).theta_cmd_rad) - wrapper.reference[0]) ** 2
    assert step_info(info).reward_terms["r_p"] == pytest.approx(-0.1 * math.log(max(0.1, e2.mean())))


# ---- tasks are data ---------------------------------------------------------------------

def test_a_new_task_is_a_file_not_code(tmp_path):
    spec = json.loads(load_task("steer_right_30").path.read_text())
    spec.update(name="steer_right_20", target={"wheel_deg": -20.0})
    spec["reward"]["alpha"] = 1.0
    spec["demo"] = {"csv": str(DEMO_CSV_DIR / "steer_right_30.csv")}
    path = tmp_path / "steer_right_20.json"
    path.write_text(json.dumps(spec))
    env = gym.make(BHR_ID, task=str(path), tsc=True)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.zeros(6))
    assert step_info(info).target_wheel_deg == -20.0 and step_info(info).reward_terms["r1"] == pytest.approx(-20.0, abs=1e-6)
    arc = json.loads(load_task("exp1_arc").path.read_text())
    arc["world_config"]["via_points"] = [[6, 140.0, 0.40], [15, 90.0, 0.42], [24, 40.0, 0.40]]
    arc["target"]["n_points"] = 30
    (tmp_path / "arc2.json").write_text(json.dumps(arc))
    p = PlanarTrackEnv(str(tmp_path / "arc2.json"))
    assert p.K == 30 and not np.allclose(p.track.points[10], PlanarTrackEnv("exp1_arc").track.points[10])


def test_bad_task_files_get_clear_errors(tmp_path):
    with pytest.raises(TaskError, match="unknown task"):
        load_task("no_such_task")
    bad = tmp_path / "bad.json"
    bad.write_text('{"name": "x", "world": "moon"}')
    with pytest.raises(TaskError, match="missing section"):
        load_task(bad)
    spec = json.loads(load_task("steer_left_30").path.read_text())
    spec["tsc"]["eps"] = 0
    bad.write_text(json.dumps(spec))
    with pytest.raises(TaskError, match="eps"):
        load_task(bad)
    with pytest.raises(ValueError, match="not a BHR"):
        BHRSteerEnv("exp1_arc")


def test_demo_csv_roundtrip(tmp_path):
    d = Demo("x", list(PLANAR_JOINTS), [0.0, 0.1, 0.2], np.radians([[1, 2, 3], [4, 5, 6], [7, 8, 9.5]]))
    back = load_csv(save_csv(d, tmp_path / "x.csv"))
    np.testing.assert_allclose(back.positions_rad, d.positions_rad, atol=1e-9)
    (tmp_path / "bad.csv").write_text("time,a\n0,1\n")
    with pytest.raises(ValueError, match="header"):
        load_csv(tmp_path / "bad.csv")


def test_shipped_steer_csvs_are_what_make_demos_writes():
    from twin.make_demos import steer_demo

    for deg, name in ((30.0, "steer_left_30"), (-30.0, "steer_right_30")):
        fresh, worst = steer_demo(deg, name, dt=0.1)
        shipped = load_csv(DEMO_CSV_DIR / f"{name}.csv")
        np.testing.assert_allclose(shipped.resample(len(fresh.t_s)), fresh.positions_rad, atol=math.radians(0.05))
        assert worst < 1e-4
    # the right turn mirrors the left one: the arms swap
    left, right = (load_csv(DEMO_CSV_DIR / f"{n}.csv").positions_rad for n in ("steer_left_30", "steer_right_30"))
    np.testing.assert_allclose(right, left[:, [3, 4, 5, 0, 1, 2]], atol=math.radians(1e-3))


def test_lambda_annealed_over_episodes_falls_to_zero_and_the_vectoriser_refuses_it():
    """tsc_anneal_episodes K: the TSC term's lambda is the task's in episode 0, falls linearly, and is 0 from
    episode K on (r3 then pays nothing), counted by the env's resets; VecBHR, which keeps each agent's
    lambda fixed, refuses such an env (the Trainer then steps it as it is)."""
    from twin.vec_bhr import NotVectorisable, VecBHR

    def tsc_of(env):
        while not isinstance(env, TSCReward):
            env = env.env
        return env
    env = gym.make(BHR_ID, tsc=True, tsc_anneal_episodes=4)
    lams, r3 = [], []
    for _ in range(6):
        env.reset(seed=0)
        lams.append(tsc_of(env).lam)
        r3.append(step_info(env.step(np.full(6, 0.01))[4]).reward_terms["r3"])
    assert lams == pytest.approx([20.0, 15.0, 10.0, 5.0, 0.0, 0.0])
    assert r3[-1] == 0.0 and r3[0] != 0.0
    with pytest.raises(NotVectorisable, match="annealed"):
        VecBHR([gym.make(BHR_ID, tsc=True, tsc_anneal_episodes=4)])
    kept = gym.make(BHR_ID, tsc=True)
    for _ in range(3):
        kept.reset(seed=0)
    assert tsc_of(kept).lam == 20.0
