"""Experiments on a Ray cluster (experiments/cluster.py).

Without Ray (make test): the split into groups; grouped training merged back gives the local run
directory; a group retried after its node was lost resumes from its checkpoint with every episode
once. With Ray (make soak): a real cluster, a head and a second node as processes of their own, a
quick experiment across both, the second node killed mid-run; the run completes all the same.
"""
from __future__ import annotations

import collections
import csv
import importlib.util
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench.processes import RayNode, alive_process
from conftest import wait_until
from experiments import cluster, paper
from learning.config import load_config
from learning.train import Trainer

ROOT = Path(__file__).resolve().parent.parent


# ---- without Ray -------------------------------------------------------------------------------

def test_split_keeps_whole_agents_in_a_fixed_order():
    for n_agents in (1, 4, 7, 34):
        for n_groups in (1, 2, 3, 5, 40):
            parts = cluster.split(n_agents, n_groups)
            assert parts == cluster.split(n_agents, n_groups)                  # deterministic
            assert [i for p in parts for i in p] == list(range(n_agents))      # all, once, in order
            assert len(parts) == min(n_groups, n_agents) and all(parts)
            assert max(map(len, parts)) - min(map(len, parts)) <= 1
    assert cluster.split(3, 0) == [[0, 1, 2]]                                 # at least one group


def run_groups_here(address, make_groups, run_dir, resume=False, progress=True, on_episode=None,
                    checkpoint_every_s=cluster.CHECKPOINT_EVERY_S, **_):
    """cluster.run_groups without Ray: the same group tasks (cluster.train), one after another here."""
    results = []
    for g in make_groups(3):
        ckpt = Path(run_dir) / "groups" / f"group-{g.index}.pt"
        results.append(cluster.train(g, str(ckpt), checkpoint_every_s, lambda item: None))
    return results


def without_wall_times(x):
    """Everything but the clocks (which differ between any two runs, local or not)."""
    if isinstance(x, dict):
        return {k: without_wall_times(v) for k, v in x.items()
                if k not in ("wall_s", "steps_per_s", "training time", "train_wall_s_batch", "trainers")}
    if isinstance(x, list):
        return [without_wall_times(v) for v in x]
    return x


def assert_close(a, b, where: str = "") -> None:
    """a == b, numbers (also numbers in CSV text) to 1e-6 relative; structure, names, counts exactly."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), where
        for k in a:
            assert_close(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, list):
        assert isinstance(b, list) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_close(x, y, f"{where}[{i}]")
    elif isinstance(a, str) and isinstance(b, str) and a != b:
        assert float(a) == pytest.approx(float(b), rel=1e-6, abs=1e-9), where
    elif isinstance(a, float) and isinstance(b, float):
        assert a == pytest.approx(b, rel=1e-6, abs=1e-9, nan_ok=True), where
    else:
        assert a == b, where


def test_groups_merged_back_give_the_local_run_directory(tmp_path, monkeypatch):
    """4 agents in 3 groups (2 + 1 + 1) give the local run's episodes.csv (rows in the same order),
    rollouts.json and summary.json. Equal up to float rounding, not bit for bit: each agent computes
    what it would alone "up to float summation order" (learning/batched.py), and a batch of one agent takes
    another matmul kernel than a batch of four (here the first episodes differ in the 11th digit)."""
    cfg = load_config("exp2", episodes=2, seeds=[0, 1], max_episode_steps=30, learning_starts=10, hidden=16)
    had_ray = "ray" in sys.modules
    paper.run_experiment("exp2", cfg, tmp_path / "local", progress=False)
    assert had_ray or "ray" not in sys.modules, "the local path imported ray"
    monkeypatch.setattr(cluster, "run_groups", run_groups_here)
    paper.run_experiment("exp2", cfg, tmp_path / "grouped", progress=False, ray="here")
    local, grouped = tmp_path / "local", tmp_path / "grouped"
    assert sorted((grouped / "groups").iterdir()) == [grouped / "groups" / f"group-{k}.pt" for k in range(3)]
    rows_l = paper.read_episodes_csv(local / "episodes.csv")
    rows_g = paper.read_episodes_csv(grouped / "episodes.csv")
    assert len(rows_l) == 8
    assert [(r["agent"], r["episode"], r["steps"], r["total_steps"]) for r in rows_g] == \
        [(r["agent"], r["episode"], r["steps"], r["total_steps"]) for r in rows_l]
    assert_close(without_wall_times(rows_g), without_wall_times(rows_l), "episodes.csv")
    assert_close(*(json.loads((d / "rollouts.json").read_text()) for d in (grouped, local)), "rollouts.json")
    s_g, s_l = (json.loads((d / "summary.json").read_text()) for d in (grouped, local))
    assert_close(without_wall_times(s_g), without_wall_times(s_l), "summary.json")
    assert s_g["variants"]["tsc"]["seeds"][0]["wall_s"] > 0
    assert (s_g["trainers"], s_l["trainers"]) == (3, 1)     # three clocks, and the report says so
    assert "in 3 batched groups on a Ray cluster" in (grouped / "report.md").read_text()
    assert "its group's clock (3 Ray groups" in (grouped / "report.md").read_text()
    assert "the batch's shared clock" in (local / "report.md").read_text()
    assert sorted(p.name for p in grouped.glob("fig*.png")) == sorted(p.name for p in local.glob("fig*.png"))
    assert "IQM" in (grouped / "report.md").read_text()


def test_ray_workers_import_this_checkout():
    """The PYTHONPATH a Ray worker gets is this repository's root (it was the folder above it once the
    module moved up a level, so workers imported whatever checkout the venv's editable install named)."""
    assert cluster.ROOT == ROOT and (cluster.ROOT / "experiments" / "cluster.py").exists()


def test_compare_splits_each_learner_into_groups_and_merges_them_back(tmp_path, monkeypatch):
    """compare on a cluster of 3 CPUs: each learner's 3 agents in 2 groups (2 + 1), never a group of two
    learners; agents.csv and episodes.csv are the local run's, row for row (to float rounding)."""
    from experiments import compare
    argv = ["--methods", "ddpg+tsc", "td3", "--demos", "oracle", "--seeds", "0", "1", "2", "--episodes", "2",
            "--max-episode-steps", "20", "--learning-starts", "10", "--hidden", "16", "--out"]
    assert compare.main(compare.build_parser().parse_args([*argv, str(tmp_path / "local")])) == 0
    tasks = []

    def here(address, make_groups, run_dir, **kw):
        return run_groups_here(address, lambda cpus: tasks.extend(make_groups(cpus)) or tasks, run_dir, **kw)

    monkeypatch.setattr(cluster, "run_groups", here)
    monkeypatch.setattr(cluster, "require_ray", lambda address: None)   # the groups run here, Ray or not
    assert compare.main(compare.build_parser().parse_args([*argv, str(tmp_path / "grouped"), "--ray", "here"])) == 0
    assert [(t.agents, t.cfg.algo, [s.tsc for s in t.specs]) for t in tasks] == \
        [([0, 1], "ddpg", [True, True]), ([2], "ddpg", [True]), ([3, 4], "td3", [False, False]), ([5], "td3", [False])]
    for name in ("agents.csv", "episodes.csv"):
        local, grouped = (list(csv.DictReader((tmp_path / d / name).open())) for d in ("local", "grouped"))
        assert len(local) == (6 if name == "agents.csv" else 12)
        assert_close(without_wall_times(grouped), without_wall_times(local), name)


def test_a_group_retried_after_a_lost_node_resumes_with_every_episode_once(tmp_path):
    """What Ray's retry meets: the checkpoint the lost attempt wrote mid-episode. The retry carries
    its records over and trains the rest; episodes finished before the checkpoint are the
    uninterrupted run's, and no (agent, episode) appears twice, in the records or on the progress."""
    cfg = load_config("exp2", episodes=4, seeds=[0, 1], max_episode_steps=20, learning_starts=10, hidden=16)
    specs = paper.agent_specs(cfg, ("tsc",))
    group = cluster.Group(0, [5, 6], cfg, specs, lambda: paper.experiment_envs(cfg, [True, True]))
    straight = cluster.train(group, str(tmp_path / "straight.pt"), 60.0, lambda item: None)
    assert straight.resumed_at is None
    # the lost attempt: its last checkpoint half-way through episode 2, then it finished episode 2
    # (reported, not checkpointed) before its node was gone
    lost = Trainer(cfg, specs, group.make_envs())
    lost.run(checkpoint=tmp_path / "lost.pt", max_steps=50)
    lost.run(max_steps=70)
    assert sorted({r.episode for r in lost.records}) == [0, 1, 2]
    told = []
    retried = cluster.train(group, str(tmp_path / "lost.pt"), 60.0, told.append)
    assert retried.resumed_at == [2, 2] and told[0] == ("started", 0, "", [2, 2])
    keys = collections.Counter((r.agent, r.episode) for r in retried.records)
    assert keys == {(a, e): 1 for a in (0, 1) for e in range(4)}
    same = lambda r: (r.agent, r.episode, r.episode_return, r.steps, r.total_steps, r.reward_terms)  # noqa: E731
    assert [same(r) for r in retried.records if r.episode < 2] == [same(r) for r in straight.records if r.episode < 2]
    # the driver's tally (the group is agents 5 and 6 of a 7-agent experiment): the lost attempt's
    # episodes, then the retry's; episode 2, reported by both, counts once
    merged, per_agent = cluster.merge(cfg, [specs[0]] * 7, [retried])
    assert [r.agent for r in merged.records][:2] == [5, 6] and per_agent[5] is retried.results[0]
    tally = cluster._Tally(merged, progress=False, every_s=10.0)
    firsts = [tally.episode(cluster.renumbered(r, group.agents), 0) for r in lost.records]
    tally.done_before(group.agents, retried.resumed_at)
    firsts += [tally.episode(cluster.renumbered(rec, group.agents), u) for kind, _, rec, u in told[1:]
               if kind == "episode"]
    assert len(firsts) == 6 + 4 and firsts.count(False) == 2
    assert sorted(tally.seen) == [(a, e) for a in (5, 6) for e in range(4)]


def test_episodes_reach_the_bus_as_the_viewer_reads_them(bus, zenoh_port, tmp_path):
    """--bus: every finished episode as tsc.LearnerEpisode (the publisher the cluster's driver uses too)."""
    from schemas import topics
    got = []
    bus.subscribe(topics.LEARNER_EPISODE, lambda msg, meta: got.append(msg))
    args = ["exp2", "--quick", "--no-progress", "--out", str(tmp_path / "run"), "--episodes", "2", "--seeds", "0",
            "--max-episode-steps", "20", "--learning-starts", "10", "--hidden", "16", "--bus",
            "--zenoh-port", str(zenoh_port)]
    assert paper.main(paper.build_parser().parse_args(args)) == 0
    wait_until(lambda: len(got) == 4, 10, "4 episodes on the bus")
    rows = paper.read_episodes_csv(tmp_path / "run" / "episodes.csv")
    assert [(m.run, m.agent, m.episode, m.variant, m.seed) for m in got] == \
        [("run", int(r["agent"]), int(r["episode"]), r["label"], 0) for r in rows]
    assert [m.episode_return for m in got] == [float(r["episode_return"]) for r in rows]
    assert [m.updates for m in got] == [11, 11, 31, 31] and got[0].reward_terms["r3"] != 0


# Runs a module as `python -m` would, with `import ray` failing as it does where Ray is not installed.
WITHOUT_RAY = "import runpy, sys; sys.modules['ray'] = None; sys.argv[0] = sys.argv[1]; del sys.argv[1]; " \
              "runpy.run_module(sys.argv[0], run_name='__main__', alter_sys=True)"


@pytest.mark.parametrize("ray_here", [True, False], ids=["ray as installed", "ray missing"])
@pytest.mark.parametrize("command", [["experiments", "exp2"], ["experiments.compare"]])
def test_no_cluster_to_join_is_one_line_and_exit_2(command, ray_here, tmp_path):
    """--ray at an address Ray cannot read, or with Ray not installed: one line naming the flag, exit 2,
    no traceback, nothing trained. (Where Ray is not installed, as under make test, both cases are the
    second.) TMPDIR: so that no cluster `ray start` left on this machine is found."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), TMPDIR=str(tmp_path), RAY_TMPDIR=str(tmp_path))
    run = ["-m", command[0]] if ray_here else ["-c", WITHOUT_RAY, command[0]]
    r = subprocess.run([sys.executable, *run, *command[1:], "--quick", "--no-progress", "--out", str(tmp_path / "run"),
                        "--ray", "here"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stdout[-2000:] + r.stderr[-2000:]
    assert "Traceback" not in r.stderr, r.stderr[-2000:]
    line = r.stderr.strip().splitlines()[-1]
    missing = ray_missing or not ray_here
    want = "Ray is not installed here" if missing else "no Ray cluster to join: Invalid address format: here"
    assert line.startswith("cluster: --ray here: ") and want in line, line
    assert not (tmp_path / "run" / "summary.json").exists()
    if missing and command[0].endswith("compare"):
        assert "taking" not in r.stdout      # refused before the shelf takes


# ---- on a real Ray cluster (make soak) ----------------------------------------------------------

ray_missing = importlib.util.find_spec("ray") is None


@pytest.fixture
def ray_cluster():
    """A head and a second node on this machine, 1 CPU each, fresh ports, temp dirs of their own
    (short: Ray's socket paths must fit 107 bytes); everything they started is killed afterwards."""
    tmp = RayNode.temp_dir()
    port = RayNode.port()
    nodes = {}
    seen: list = []
    try:
        nodes["head"] = RayNode.head(tmp, port)
        nodes["head"].wait_started()
        nodes["worker"] = RayNode.worker("worker", tmp, port)
        nodes["worker"].wait_started()
        yield f"127.0.0.1:{port}", nodes, seen, tmp
    finally:
        for node in nodes.values():
            if node.proc.returncode is None:
                seen += node.kill()
        alive = [p for p in seen if alive_process(p)]
        shutil.rmtree(tmp, ignore_errors=True)
        assert not alive, f"Ray processes left running: {[p.pid for p in alive]}"


@pytest.mark.soak
@pytest.mark.timeout(900)
@pytest.mark.skipif(ray_missing, reason="ray is not installed (the [ray] extra: pip install -e '.[ray]'; "
                                        "make soak installs it)")
def test_cluster_run_survives_losing_a_worker_node(ray_cluster, bus, zenoh_port, tmp_path):
    address, nodes, seen, tmp = ray_cluster
    from schemas import topics
    published = collections.Counter()
    bus.subscribe(topics.LEARNER_EPISODE, lambda msg, meta: published.update([(msg.agent, msg.episode)]))
    out = tmp_path / "ray"
    log = open(tmp_path / "driver.log", "wb")
    driver = subprocess.Popen(
        [sys.executable, "-m", "experiments", "exp2", "--quick", "--no-progress", "--out", str(out),
         "--ray", address, "--ray-checkpoint-s", "1", "--bus", "--zenoh-port", str(zenoh_port)],
        cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg", RAY_USAGE_STATS_ENABLED="0"),
        stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    text = lambda: (tmp_path / "driver.log").read_text(errors="replace")  # noqa: E731
    try:
        # both groups training, one on each node, each with a checkpoint: now lose the second node
        wait_until(lambda: text().count(") started") == 2 or driver.poll() is not None, 240, "both groups to start")
        wait_until(lambda: all((out / "groups" / f"group-{k}.pt").exists() for k in (0, 1)) or driver.poll() is not None,
                   120, "both groups' checkpoints")
        assert driver.poll() is None, text()[-3000:]
        seen += nodes["worker"].kill()
        t_kill = time.monotonic()
        assert driver.wait(600) == 0, text()[-4000:]
        took = time.monotonic() - t_kill
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
            driver.wait(10)
        log.close()
    out_text = text()
    resumed = re.findall(r"group (\d) \(agents (\d)-(\d) on node \w+\) resumed from its checkpoint at "
                         r"episodes \[(\d+), (\d+)\]", out_text)
    assert len(resumed) == 1, out_text[-4000:]                       # the lost node's group, and only it
    lost_agents = {int(resumed[0][1]), int(resumed[0][2])}
    k = int(resumed[0][3])
    assert 0 < k < 15, out_text[-3000:]                               # it was lost mid-run, after a checkpoint
    # every agent's episodes exactly once, and the report of a local run
    rows = paper.read_episodes_csv(out / "episodes.csv")
    assert collections.Counter((int(r["agent"]), int(r["episode"])) for r in rows) == \
        {(a, e): 1 for a in range(4) for e in range(15)}
    summary = json.loads((out / "summary.json").read_text())
    assert summary["agents"] == 4 and "acceptance" in summary
    assert "IQM" in (out / "report.md").read_text() and (out / "fig32_policy.png").exists()
    # the driver put every episode on the bus (those the lost node redid, again)
    wait_until(lambda: set(published) >= {(a, e) for a in range(4) for e in range(15)}, 30, "every episode on the bus")
    # what survived is what an uninterrupted local run computes: the other group's episodes all, the
    # lost group's up to its checkpoint (what came after was trained again from there)
    local = tmp_path / "local"
    assert paper.main(paper.build_parser().parse_args(
        ["exp2", "--quick", "--no-progress", "--out", str(local)])) == 0
    rows_l = paper.read_episodes_csv(local / "episodes.csv")
    # (to float rounding: batches of 2 and of 4 agents may round alike or not, see the test above)
    kept = lambda rs: sorted([{k_: v for k_, v in r.items() if k_ != "wall_s"} for r in rs  # noqa: E731
                              if int(r["agent"]) not in lost_agents or int(r["episode"]) < k],
                             key=lambda r: (int(r["agent"]), int(r["episode"])))
    assert len(kept(rows)) == 30 + 2 * k
    assert_close(kept(rows), kept(rows_l), "episodes.csv")
    print(f"lost node's group resumed at episode {k}; the run finished {took:.0f} s after the kill")
