"""--device of the batched learners (DDPG, TD3, SAC): the config field and its refusal of a CUDA
device that is not there, every tensor a learner holds on the configured device, checkpoints that
load onto the trainer's device and resume bit for bit, and --device cpu equal to no flag bit for bit.

Each device test runs for "cpu" and, where torch.cuda.is_available(), for "cuda" too (skipped
elsewhere), so the same checks exercise the CUDA path on a machine with a GPU.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from learning.config import (DeviceUnavailable, add_config_args, config_from_args, load_config,
                             resolve_device)
from learning.batched import Batch
from learning.train import Trainer, agent_specs, make_env

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parent.parent
HAS_CUDA = torch.cuda.is_available()
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device here"))]
ALGOS = ("ddpg", "td3", "sac")


def pendulum(algo: str = "ddpg", **kw):
    base = dict(algo=algo, seeds=[0, 1, 2], hidden=16, batch_size=16, learning_starts=40, max_episode_steps=60,
                episodes=3)
    return load_config("pendulum", **{**base, **kw})


def trainer(cfg) -> Trainer:
    return Trainer(cfg, agent_specs(cfg), [make_env(cfg, True) for _ in cfg.seeds])


# ---- (a) the field and its refusal --------------------------------------------------------------

def _parse(*argv: str):
    ap = argparse.ArgumentParser()
    add_config_args(ap, default_config="pendulum")
    return ap.parse_args(list(argv))


def test_device_field_parses_and_resolves():
    assert load_config("pendulum").device == "cpu"                   # the default: no GPU asked for
    assert config_from_args(_parse()).device == "cpu"
    assert config_from_args(_parse("--device", "cpu")).device == "cpu"
    assert config_from_args(_parse("--device", "auto")).device == "auto"
    for form in ("cuda", "cuda:1", "auto", "cpu"):
        assert load_config("pendulum", device=form).device == form    # the form is checked, not the machine
    for bad in ("gpu", "cuda:", "cuda:x", "CPU", ""):
        with pytest.raises(ValueError, match="cpu, cuda, cuda:N or auto"):
            load_config("pendulum", device=bad)
    assert resolve_device("cpu") == torch.device("cpu")
    assert resolve_device("auto") == (torch.device("cuda", torch.cuda.current_device()) if HAS_CUDA
                                      else torch.device("cpu"))


def test_a_config_that_cannot_stand_is_one_line_and_exit_2(capsys):
    """On a command line, a misspelt device (or any config that can't stand) is one line and exit 2,
    in-process here and once as a real process."""
    for argv in (["--device", "gpu"], ["--algo", "td3", "--demo-learning", "fd"], ["--config", "nonesuch"]):
        with pytest.raises(SystemExit) as e:
            config_from_args(_parse(*argv))
        err = capsys.readouterr().err
        assert e.value.code == 2 and err.count("\n") == 1 and err.startswith("learner: "), (argv, err)
    p = subprocess.run([sys.executable, "-m", "experiments", "exp2", "--quick", "--device", "gpu",
                        "--out", str(ROOT / "recordings" / "runs" / "never")], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "Traceback" not in p.stderr, p.stderr
    assert p.stderr.startswith("learner: --device gpu") or "device 'gpu'" in p.stderr, p.stderr


@pytest.mark.skipif(HAS_CUDA, reason="checks the refusal where CUDA is absent")
def test_cuda_is_refused_in_one_line_where_absent(capsys, tmp_path):
    for form in ("cuda", "cuda:0"):
        with pytest.raises(DeviceUnavailable, match=r"torch\.cuda\.is_available\(\) is False"):
            resolve_device(form)
        with pytest.raises(SystemExit) as e:
            config_from_args(_parse("--device", form))
        assert e.value.code == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "torch.cuda.is_available() is False" in err, err
    with pytest.raises(DeviceUnavailable):                             # a Trainer asked directly refuses too
        trainer(pendulum(device="cuda"))
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "experiments", "exp2", "--quick", "--device", "cuda",
                        "--out", str(out)], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, p.stderr
    assert p.stdout == "" and p.stderr.count("\n") == 1 and "Traceback" not in p.stderr, p.stderr
    assert p.stderr.startswith("learner: --device cuda: ") and "torch.cuda.is_available()" in p.stderr
    assert not out.exists()


# ---- (b) every tensor on the device -------------------------------------------------------------

def held_tensors(obj, path: str, seen: set | None = None) -> dict[str, torch.Tensor]:
    """Every tensor reachable from `obj` through lists, tuples, dicts and the attributes of the
    learner's own objects (learner, StackedAdam, Replay, Batch), by path."""
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return {}
    seen.add(id(obj))
    if isinstance(obj, torch.Tensor):
        return {path: obj}
    items = []
    if isinstance(obj, (list, tuple)):
        items = [(f"{path}[{i}]", v) for i, v in enumerate(obj)]
    elif isinstance(obj, dict):
        items = [(f"{path}.{k}", v) for k, v in obj.items()]
    elif type(obj).__module__.startswith("learning.") and hasattr(obj, "__dict__"):
        items = [(f"{path}.{k}", v) for k, v in vars(obj).items()]
    out: dict[str, torch.Tensor] = {}
    for p, v in items:
        out.update(held_tensors(v, p, seen))
    return out


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("algo", ALGOS)
def test_every_tensor_of_the_learner_is_on_the_device(algo, device):
    """After updates ran (so Adam moments, step counts, batches exist): weights, targets, Adam
    moments, step counts and rates, gamma/tau, action scale/offset, SAC's log alpha, the replay
    memory, a sampled batch (indices gathered on the device, weights) and the losses' inputs."""
    cfg = pendulum(algo, device=device, episodes=1)
    want = resolve_device(cfg.device)
    if device == "cpu":
        assert want == torch.device(cfg.device)
    t = trainer(cfg)
    t.run(max_steps=50)                                                # 11 updates each
    assert t.updates.tolist() == [11, 11, 11] and t.device == want
    batch = t.replay.sample(t.batch_sizes, np.ones(3, dtype=bool))
    assert isinstance(batch, Batch)
    held = {**held_tensors(t.agent, "agent"), **held_tensors(t.replay, "replay"), **held_tensors(batch, "batch"),
            **held_tensors(t.agent.state_dict(), "state"), **held_tensors(t.replay.state_dict(), "replay_state")}
    must = ["agent.actor[0]", "agent.critic[3]", "agent.critic_target[0]", "agent.actor_opt.m[0]",
            "agent.critic_opt.v[3]", "agent.critic_opt.step_count", "agent.actor_opt.lr", "agent.gamma", "agent.tau",
            "agent.act_scale", "agent.act_offset", "replay.obs", "replay.done", "batch.obs", "batch.weight"]
    must += {"ddpg": ["agent.actor_target[3]"], "td3": ["agent.actor_target[3]", "agent.act_low"],
             "sac": ["agent.log_alpha", "agent.alpha_opt.m[0]", "agent.entropy"]}[algo]
    assert set(must) <= held.keys(), sorted(set(must) - held.keys())
    wrong = {k: str(v.device) for k, v in held.items() if v.device != want}
    assert not wrong, f"{algo}: tensors off {want}: {wrong}"
    # the boundary: what comes out to the envs and the metrics is numpy on the host
    obs = np.zeros((3, 3))
    assert isinstance(t.agent.act(obs), np.ndarray) and t.agent.act(obs).dtype == np.float64
    losses = t.agent.update(batch, np.ones(3, dtype=bool))
    assert all(isinstance(x, np.ndarray) and x.shape == (3,) for x in losses)


@pytest.mark.skipif(not HAS_CUDA, reason="no CUDA device here")
@pytest.mark.parametrize("algo", ALGOS)
def test_cuda_starts_from_the_cpu_weights_and_stays_close(algo):
    """Init is on the CPU, then moved: a CUDA learner starts from the CPU one's weights bit for bit.
    After 21 updates in the closed loop the two agree to float tolerance (not bitwise: the GPU's
    kernels sum in another order). Unrun in this project so far (no GPU lent)."""
    cpu, gpu = trainer(pendulum(algo, episodes=1)), trainer(pendulum(algo, episodes=1, device="cuda"))
    for a, b in zip(cpu.agent.actor + cpu.agent.critic, gpu.agent.actor + gpu.agent.critic):
        assert torch.equal(a.detach(), b.detach().cpu())
    cpu.run(max_steps=60)
    gpu.run(max_steps=60)
    for a, b in zip(cpu.agent.actor + cpu.agent.critic, gpu.agent.actor + gpu.agent.critic):
        assert torch.allclose(a.detach(), b.detach().cpu(), atol=1e-3)


# ---- (c) checkpoints onto the trainer's device --------------------------------------------------

def learning_state(t: Trainer) -> dict:
    """Every tensor and array of the learning state, by path, tensors brought to the CPU to compare."""
    out = {k: v.detach().cpu() for k, v in {**held_tensors(t.agent.state_dict(), "agent"),
                                             **held_tensors(t.replay.state_dict(), "replay")}.items()}
    for k in ("episode", "total_steps", "updates"):
        out[k] = torch.from_numpy(getattr(t, k).copy())
    out["noise.x"], out["noise.sigma"] = torch.from_numpy(t.noise.x.copy()), torch.from_numpy(t.noise.sigma.copy())
    return out


def rng_states(t: Trainer) -> list:
    extra = getattr(t.agent, "rngs", [])
    return [r.bit_generator.state for r in t.noise.rngs + t.replay.rngs + extra]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("algo", ALGOS)
def test_cpu_checkpoint_loads_onto_the_trainers_device_and_resumes(tmp_path, algo, device):
    """A checkpoint written by a CPU trainer (2 of 3 episodes) loads into a trainer on `device`:
    every tensor lands on that device with the checkpoint's values bit for bit; on the CPU the
    resumed run then equals 3 episodes straight, bit for bit (on CUDA: to float tolerance)."""
    cfg = pendulum(algo, max_episode_steps=30, learning_starts=20)
    first = trainer(cfg.replace(episodes=2))
    first.run(checkpoint=tmp_path / "run.pt")
    saved = learning_state(first)
    resumed = trainer(cfg.replace(device=device))
    resumed.load(tmp_path / "run.pt")
    want = resolve_device(device)
    held = {**held_tensors(resumed.agent, "agent"), **held_tensors(resumed.replay, "replay")}
    assert all(v.device == want for v in held.values()), {k: v.device for k, v in held.items() if v.device != want}
    loaded = learning_state(resumed)
    assert loaded.keys() == saved.keys()
    for k in saved:
        assert torch.equal(saved[k], loaded[k]), f"{algo}: {k} changed on loading onto {device}"
    assert rng_states(resumed) == rng_states(first)
    resumed.run()
    straight = trainer(cfg)
    straight.run()
    assert straight.updates.tolist() == [71, 71, 71]                    # 90 steps, updates at steps 20..90
    a, b = learning_state(straight), learning_state(resumed)
    for k in a:
        if device == "cpu":
            assert torch.equal(a[k], b[k]), f"{algo}: {k} differs after resume"
        else:
            assert torch.allclose(a[k].double(), b[k].double(), atol=1e-2), f"{algo}: {k} drifted on {device}"
    if device == "cpu":
        assert rng_states(straight) == rng_states(resumed)
        assert [r.episode_return for r in straight.records] == [r.episode_return for r in resumed.records]


# ---- (d) --device cpu is the run without the flag -----------------------------------------------

@pytest.mark.parametrize("algo", ALGOS)
def test_device_cpu_flag_equals_no_flag_bit_for_bit(algo):
    """Pendulum, 3 agents, 250 steps each (211 updates), from the command line's config: with
    --device cpu and without the flag, every tensor, rng state and episode return the same."""
    common = ["--algo", algo, "--seeds", "0", "1", "2", "--hidden", "16", "--batch-size", "16",
              "--learning-starts", "40", "--max-episode-steps", "100", "--episodes", "10"]
    plain, flagged = config_from_args(_parse(*common)), config_from_args(_parse(*common, "--device", "cpu"))
    assert plain == flagged and flagged.device == "cpu"
    runs = []
    for cfg in (plain, flagged):
        t = trainer(cfg)
        t.run(max_steps=250)
        runs.append(t)
    a, b = runs
    assert a.updates.tolist() == [211, 211, 211] and len(a.records) == 6
    sa, sb = learning_state(a), learning_state(b)
    assert sa.keys() == sb.keys()
    for k in sa:
        assert torch.equal(sa[k], sb[k]), f"{algo}: {k} differs with --device cpu"
    assert rng_states(a) == rng_states(b)
    assert [r.episode_return for r in a.records] == [r.episode_return for r in b.records]
