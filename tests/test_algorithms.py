"""What every algorithm promises (learning/algorithm.py), checked the same way for each of DDPG, TD3
and SAC: batched agents equal agents run alone, a resumed Trainer equals a straight run bit for
bit, and the checkpoint holds exactly the state the algorithm declares. Each algorithm's own
mechanism (its update against a textbook implementation) stays in test_learner_ddpg.py and
test_learner_td3_sac.py."""
from __future__ import annotations

import copy

import numpy as np
import pytest
import torch

from conftest import straight_and_loaded
from learning.algorithm import BatchedAlgorithm
from learning.batched import AgentParams, GaussianNoise, OUNoise, Replay, agent_streams
from learning.config import load_config
from learning.ddpg import BatchedDDPG
from learning.sac import BatchedSAC
from learning.td3 import BatchedTD3
from learning.train import Trainer, agent_specs, make_env

torch.set_num_threads(1)

ALGOS = {"ddpg": BatchedDDPG, "td3": BatchedTD3, "sac": BatchedSAC}
# Three agents that differ in everything per-agent: seed, learning rates, discount, tau, batch size.
SEEDS, LRS, GAMMAS, TAUS, BATCHES = [3, 11, 4], [1e-3, 5e-3, 2e-3], [0.9, 0.6, 0.99], [0.01, 0.05, 0.005], [32, 16, 24]
OBS, ACT, HID = 3, 2, 16
LOW, HIGH = np.array([-2.0, -1.0]), np.array([2.0, 3.0])        # asymmetric: scale and offset both matter


def hp(idx) -> AgentParams:
    pick = lambda v, dt=float: np.array([v[i] for i in idx], dtype=dt)  # noqa: E731
    return AgentParams([SEEDS[i] for i in idx], pick(LRS), pick(LRS) * 2, pick(GAMMAS), pick(TAUS),
                       pick(BATCHES, np.int64))


def make(algo: str, idx=(0, 1, 2)) -> BatchedAlgorithm:
    rngs = [agent_streams(SEEDS[i])[0] for i in idx]
    noise = OUNoise(rngs, ACT) if algo == "ddpg" else GaussianNoise(rngs, ACT, 0.1 if algo == "td3" else 1.0)
    return ALGOS[algo](OBS, ACT, LOW, HIGH, HID, hp(idx), noise)


def memory(idx) -> tuple[Replay, list[np.random.Generator]]:
    """Per-agent replay memories, each fed from the agent's own data stream (seed 100 + i)."""
    return Replay([agent_streams(SEEDS[i])[1] for i in idx], 500, OBS, ACT), [np.random.default_rng(100 + i) for i in idx]


def feed(rp: Replay, data: list[np.random.Generator]) -> None:
    rows = [(g.normal(size=OBS), g.uniform(LOW, HIGH), g.normal(), g.normal(size=OBS), float(g.random() < 0.05))
            for g in data]
    rp.add(np.ones(len(data), dtype=bool), *(np.array([r[k] for r in rows]) for k in range(5)))


def flat(state, prefix="") -> dict:
    """Every tensor, array and rng state of a (nested) state dict, by path."""
    out = {}
    if isinstance(state, dict) and "bit_generator" in state:
        return {prefix: state}
    if isinstance(state, dict):
        for k, v in state.items():
            out.update(flat(v, f"{prefix}.{k}"))
    elif isinstance(state, (list, tuple)):
        for j, v in enumerate(state):
            out.update(flat(v, f"{prefix}[{j}]"))
    else:
        out[prefix] = state
    return out


def agent_slice(agent: BatchedAlgorithm, i: int) -> dict:
    """Agent i's own part of the learner's state: its rows of every stacked tensor (k rows where k
    networks are stacked, as TD3's and SAC's two critics), its counters, its update rng."""
    n, out = agent.n, {}
    for k, v in flat(agent.state_dict()).items():
        if isinstance(v, torch.Tensor) and v.dim() > 0:
            out[k] = v[i::n].clone() if v.shape[0] % n == 0 else v.clone()
        elif isinstance(v, np.ndarray):
            out[k] = v[i].copy()
        elif ".rngs[" in k:
            if k.endswith(f".rngs[{i}]"):
                out[k.replace(f"[{i}]", "[0]")] = copy.deepcopy(v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def same(x, y) -> bool:
    if isinstance(x, torch.Tensor):   # NaN equals NaN here (SAC's entropy of an agent not yet updated)
        return torch.equal(x, y) or (x.is_floating_point() and torch.equal(x.isnan(), y.isnan())
                                     and torch.equal(x.nan_to_num(), y.nan_to_num()))
    return np.array_equal(x, y) if isinstance(x, np.ndarray) else x == y


# ---- a masked agent is untouched -----------------------------------------------------------------

@pytest.mark.parametrize("algo", ALGOS)
def test_a_masked_agent_is_untouched(algo):
    """Updates and exploration of the others leave a masked agent's every tensor, counter, Adam
    step, update generator and exploration stream as they were."""
    agent, (rp, data) = make(algo), memory(range(3))
    for _ in range(120):
        feed(rp, data)
    mask = np.array([True, False, True])
    before = [agent_slice(agent, i) for i in range(3)]
    noise_state = agent.noise.rngs[1].bit_generator.state
    for _ in range(4):
        agent.update(rp.sample(hp(range(3)).batch_size, mask), mask)
        agent.explore(np.zeros((3, OBS)), mask)
    after = [agent_slice(agent, i) for i in range(3)]
    assert before[1].keys() == after[1].keys()
    for k, v in before[1].items():
        assert same(v, after[1][k]), f"{algo}: masked agent's {k} changed"
    assert agent.noise.rngs[1].bit_generator.state == noise_state             # its exploration stream too
    assert not torch.equal(before[0][".actor[0]"], after[0][".actor[0]"])   # the others did learn
    if algo != "ddpg":
        assert before[2][".rngs[0]"] != after[2][".rngs[0]"]               # (agent 2's, renamed by agent_slice)
    assert agent.critic_opt.step_count.view(-1).tolist() == [4.0, 0.0, 4.0] * (agent.critic[0].shape[0] // 3)


# ---- batched agents == solo agents --------------------------------------------------------------

@pytest.mark.parametrize("algo", ALGOS)
def test_batched_agents_match_single_agents_over_200_updates(algo):
    """Agents with different seeds and hyperparameters, updated together on their own memories, end
    where each ends alone: every network, target and Adam moment within float tolerance after 200
    updates, and the update generators (TD3, SAC) in the same state."""
    together, (rp, data) = make(algo), memory(range(3))
    solo = [(make(algo, [i]), *memory([i])) for i in range(3)]
    for step in range(240):
        feed(rp, data)
        for _, r, d in solo:
            feed(r, d)
        if step >= 40:
            together.update(rp.sample(hp(range(3)).batch_size, np.ones(3, dtype=bool)), np.ones(3, dtype=bool))
            for i, (a, r, _) in enumerate(solo):
                a.update(r.sample(hp([i]).batch_size, np.ones(1, dtype=bool)), np.ones(1, dtype=bool))
    for i, (a, _, _) in enumerate(solo):
        mine, alone = agent_slice(together, i), agent_slice(a, 0)
        assert mine.keys() == alone.keys()
        for k, v in mine.items():
            if isinstance(v, torch.Tensor) and v.is_floating_point() or np.issubdtype(type(v), np.floating):
                close = torch.allclose(v, alone[k], atol=1e-5) if isinstance(v, torch.Tensor) \
                    else np.isclose(v, alone[k], rtol=1e-4, atol=1e-5)
                assert close, f"{algo} agent {i}: {k} drifted from its solo run"
            else:
                assert same(v, alone[k]), f"{algo} agent {i}: {k} differs from its solo run"
    assert not torch.allclose(together.actor[0][0], together.actor[0][2])


# ---- the checkpoint ------------------------------------------------------------------------------

@pytest.mark.parametrize("algo", ALGOS)
def test_the_checkpoint_holds_what_the_algorithm_declares(algo):
    """state_dict() has each declared network, optimiser and the update generators where the
    algorithm draws in its updates; load_state_dict() of one agent stack into a fresh one makes it
    act and update alike."""
    a, (rp, data) = make(algo), memory(range(3))
    for _ in range(60):
        feed(rp, data)
        a.update(rp.sample(hp(range(3)).batch_size, np.ones(3, dtype=bool)), np.ones(3, dtype=bool))
    s = a.state_dict()
    assert set(a.NETWORKS) | set(a.OPTIMISERS) <= s.keys()
    assert ("rngs" in s) == (algo != "ddpg")
    b = make(algo)
    b.load_state_dict(copy.deepcopy(s))
    assert all(same(x, y) for x, y in zip(flat(a.state_dict()).values(), flat(b.state_dict()).values()))
    obs = np.random.default_rng(0).normal(size=(3, OBS))
    assert np.array_equal(a.act(obs), b.act(obs))
    batch = rp.sample(hp(range(3)).batch_size, np.ones(3, dtype=bool))
    la, lb = a.update(batch, np.ones(3, dtype=bool)), b.update(batch, np.ones(3, dtype=bool))
    assert np.array_equal(la[0], lb[0]) and np.array_equal(la[1], lb[1])
    assert not torch.equal(make(algo).actor[0], b.actor[0])        # the loading did it, not the seeds


# ---- a resumed Trainer == a straight one ---------------------------------------------------------

def trainer_state(t: Trainer) -> dict:
    """Everything a resumed run must carry on with, by path: learner, memories, noise, counters."""
    return {**flat(t.agent.state_dict(), "agent"), **flat(t.replay.state_dict(), "replay"),
            "noise.x": t.noise.x, "noise.sigma": t.noise.sigma,
            **{f"noise.rngs[{j}]": r.bit_generator.state for j, r in enumerate(t.noise.rngs)},
            "episode": t.episode, "total_steps": t.total_steps, "updates": t.updates}


@pytest.mark.parametrize("algo", ALGOS)
def test_trainer_resume_equals_a_straight_run(tmp_path, algo):
    """Pendulum, 2 agents, 3 episodes of 60 steps (131 updates each): 2 episodes, checkpoint, a fresh
    Trainer resumes for the third == 3 straight, bit for bit; and a checkpoint of another algo is refused."""
    cfg = load_config("pendulum", algo=algo, episodes=3, seeds=[0, 1], max_episode_steps=60, learning_starts=50,
                      hidden=16, batch_size=16)

    def trainer(c):
        return Trainer(c, agent_specs(c), [make_env(c, True) for _ in c.seeds])

    straight, resumed = straight_and_loaded(cfg, trainer, tmp_path / "run.pt")
    resumed.run()
    assert straight.updates.tolist() == [131, 131]
    a, b = trainer_state(straight), trainer_state(resumed)
    assert a.keys() == b.keys()
    assert any(".rngs[" in k for k in a if k.startswith("agent")) == (algo != "ddpg")
    for k in a:
        assert same(a[k], b[k]), f"{algo}: {k} differs after resume"
    assert [r.episode_return for r in straight.records] == [r.episode_return for r in resumed.records]
    fresh = trainer(cfg.replace(episodes=1))
    fresh.run()
    assert not torch.equal(fresh.agent.actor[0], straight.agent.actor[0])     # resuming was not a no-op
    other = cfg.replace(algo="ddpg" if algo == "sac" else "sac")
    with pytest.raises(ValueError, match=f"made by {algo}"):
        trainer(other).load(tmp_path / "run.pt")


# ---- a kept policy and the acceptance training stops on (issue #29, point 5) --------------------

@pytest.mark.parametrize("algo", sorted(ALGOS))
def test_a_kept_policy_warm_starts_every_agent(tmp_path, algo):
    """save_policy keeps one agent's networks (a twin critic's two rows too); warm_start gives them to
    every agent of another trainer: each then acts as the kept agent did, where before it did not. A
    policy of another algorithm or for other dimensions is refused."""
    cfg = load_config("pendulum", algo=algo, episodes=1, seeds=[0, 1], max_episode_steps=60, learning_starts=30,
                      hidden=16, vec_env=False)
    first = Trainer(cfg, agent_specs(cfg), [make_env(cfg, False) for _ in range(2)])
    first.run()
    first.save_policy(tmp_path / "policy.pt", agent=1)
    cfg3 = cfg.replace(seeds=[5, 6, 7])
    other = Trainer(cfg3, agent_specs(cfg3), [make_env(cfg3, False) for _ in range(3)])
    obs = np.random.default_rng(0).normal(size=(3, 3))
    kept = first.agent.act(np.stack([obs[0]] * 2))[1]
    assert not np.allclose(other.agent.act(obs)[0], kept)
    other.warm_start(tmp_path / "policy.pt")
    same = first.agent.act(np.stack([obs[k] for k in (0, 0)]))[1], first.agent.act(np.stack([obs[k] for k in (2, 2)]))[1]
    acts = other.agent.act(obs)
    np.testing.assert_allclose(acts[0], same[0], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(acts[2], same[1], rtol=1e-6, atol=1e-6)
    for name in other.agent.NETWORKS:                  # targets and every critic row, not only the actor
        for mine, theirs in zip(getattr(other.agent, name), first.agent.agent_networks(1)[name]):
            for i in range(3):
                torch.testing.assert_close(mine[i::3].cpu(), theirs)
    wrong = "td3" if algo != "td3" else "sac"
    cfgw = cfg.replace(algo=wrong)
    with pytest.raises(ValueError, match=f"a {algo} policy"):
        Trainer(cfgw, agent_specs(cfgw), [make_env(cfgw, False) for _ in range(2)]).warm_start(tmp_path / "policy.pt")


def test_training_stops_on_acceptance_any_or_each():
    """accept is asked every accept_every_steps steps with the agents still training; "any": the first
    pass ends the run; "each": a passing agent stops and the others go on to the budget. The step of
    each agent's first pass is kept (-1: never)."""
    cfg = load_config("pendulum", episodes=10, seeds=[0, 1, 2], max_episode_steps=50, learning_starts=30,
                      hidden=16, vec_env=False)
    asked = []

    def accept(agents):        # agent 1 passes from the third check on, agent 2 from the fifth
        asked.append(agents.copy())
        k = len(asked)
        return np.array([False, k >= 3, k >= 5])

    tr = Trainer(cfg, agent_specs(cfg), [make_env(cfg, False) for _ in range(3)])
    tr.run(accept=accept, accept_every_steps=20, accept_stops="any")
    assert len(asked) == 3 and tr.passed_at_step.tolist() == [-1, 60, -1]
    assert (tr.total_steps == 60).all()
    asked.clear()
    tr = Trainer(cfg, agent_specs(cfg), [make_env(cfg, False) for _ in range(3)])
    tr.run(accept=accept, accept_every_steps=20, accept_stops="each", max_steps=200)
    assert tr.passed_at_step.tolist() == [-1, 60, 100]
    assert tr.total_steps.tolist() == [200, 60, 100]
    assert asked[3].tolist() == [True, False, True]     # a stopped agent is not asked again
    with pytest.raises(ValueError, match="accept_stops"):
        tr.run(accept=accept, accept_every_steps=20, accept_stops="all")


# ---- SAC on a small action bound (issue #30, point 1) --------------------------------------------

def test_sac_reaches_its_target_entropy_and_alpha_stays_bounded_on_a_small_action_bound():
    """exp2's twin (tsc/BHRSteer-v0): 6 joints bounded by 0.0349 rad (2 deg). (a) The entropy the
    agent's own log pi gives its widest policies (mean 0, log sigma from -1 to 1) is above the target
    -act_dim = -6: log pi is the normalised action's, at most 6 ln 2 = 4.16. In env units it was
    6 ln 0.0698 = -16 at most, the target out of reach. (b) 1,500 updates of a TSC and a vanilla
    agent in the Trainer: alpha falls from its 1.0 (to 0.32), where before it rose at every update
    (to 8.3, the entropy stuck at -16), and every episode record carries alpha and the entropy."""
    cfg = load_config("exp2", algo="sac", episodes=100, seeds=[0], max_episode_steps=100, learning_starts=100,
                      hidden=32, vec_env=False)
    specs = agent_specs(cfg, ("tsc", "vanilla"))
    tr = Trainer(cfg, specs, [make_env(cfg, s.tsc) for s in specs])
    agent = tr.agent
    assert np.allclose(tr.high, np.deg2rad(2.0)) and agent.target_entropy == -6.0

    obs = torch.zeros(agent.n, 4096, agent.obs_dim)
    eps = torch.as_tensor(np.random.default_rng(0).standard_normal((agent.n, 4096, agent.act_dim)),
                          dtype=torch.float32)
    widest = []
    with torch.no_grad():
        for log_std in np.linspace(-1.0, 1.0, 9):
            params = [p.detach().clone() for p in agent.actor]
            params[2].zero_()                                   # the output layer: mean 0, log sigma constant
            params[3].zero_()
            params[3][..., agent.act_dim:] = log_std
            widest.append(-agent.policy(params, obs, eps)[1].mean().item())
    assert max(widest) > agent.target_entropy, widest                 # (a): reachable
    assert max(widest) < agent.act_dim * np.log(2.0) + 0.05           # and [-1, 1]'s, no wider

    tr.run(max_steps=1600)
    assert tr.updates.tolist() == [1501, 1501]
    alphas = agent.alpha
    assert (alphas < 0.8).all(), alphas                                          # (b): bounded, falling
    assert (agent.entropy.cpu().numpy() > agent.target_entropy).all()
    for i in range(agent.n):
        last = [r for r in tr.records if r.agent == i][-1]
        assert last.diagnostics["alpha"] == pytest.approx(alphas[i])
        assert last.diagnostics["entropy"] == pytest.approx(float(agent.entropy[i]))
