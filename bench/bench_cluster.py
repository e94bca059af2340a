"""The Table 5 sweep on a Ray cluster of 1 and of 2 nodes on this machine, against a local run.

    python -m bench cluster [--quick]          # make bench installs the [ray] extra it needs

Three ways of one reduced sweep (34 agents, fewer episodes; `experiments sweep`), each timed whole,
interpreter start to report.md, as a user runs it:
- local: one batched process (no Ray);
- 1 node: a Ray head of 1 CPU, so one group of all 34 agents, one task: what Ray adds to a run;
- 2 nodes: that head and a second node (1 CPU each, processes of their own): two groups of 17.
The nodes start once (their start-up is timed apart) and stay up between runs. The ratios are against
the local run of this same process; on these 2 shared cores the 2-node run is the most a second
machine could buy here, and the rest is Ray's overhead (connecting, a worker per group importing
torch and MuJoCo, a checkpoint per group every 10 s).
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench.processes import ROOT, RayNode

# Per level: the sweep's budget (34 agents x episodes x max_episode_steps) and how many times each way runs.
LEVELS = {
    False: dict(args=["--episodes", "20", "--max-episode-steps", "100", "--learning-starts", "50"], rounds=2),
    True: dict(args=["--quick"], rounds=1),
    "smoke": dict(args=["--quick", "--episodes", "1", "--max-episode-steps", "20", "--learning-starts", "10"], rounds=1),
}


def timed_sweep(args: list[str], out: Path, ray: str | None = None) -> tuple[float, int]:
    """Seconds of `python -m experiments sweep ARGS --out OUT [--ray ADDRESS]`, and
    the groups it trained in (the driver's "N agents in G groups" line; 0: local)."""
    cmd = [sys.executable, "-m", "experiments", "sweep", *args, "--no-progress", "--out", str(out)]
    if ray:
        cmd += ["--ray", ray]
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg", RAY_USAGE_STATS_ENABLED="0")
    t = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=3600)
    wall = time.perf_counter() - t
    if p.returncode != 0 or not (out / "report.md").exists():
        raise RuntimeError(f"{' '.join(cmd)} exited {p.returncode}:\n{p.stdout[-2000:]}\n{p.stderr[-2000:]}")
    found = re.search(r"cluster: \d+ agents in (\d+) groups", p.stdout)
    if ray and not found:
        raise RuntimeError(f"{' '.join(cmd)} did not say how it split the agents:\n{p.stdout[-2000:]}")
    return wall, int(found.group(1)) if found else 0


def main(quick: bool | str = False) -> dict:
    level = LEVELS[quick]
    work = Path(tempfile.mkdtemp(prefix="bench-cluster-"))
    tmp = RayNode.temp_dir()
    nodes: list[RayNode] = []
    runs: dict[str, list[float]] = {"local": [], "1_node": [], "2_nodes": []}
    groups: dict[str, int] = {}
    try:
        port = RayNode.port()
        address = f"127.0.0.1:{port}"
        t = time.perf_counter()
        nodes.append(RayNode.head(tmp, port))
        nodes[0].wait_started()
        head_s = time.perf_counter() - t
        for r in range(level["rounds"]):
            runs["local"].append(timed_sweep(level["args"], work / f"local-{r}")[0])
            wall, groups["1_node"] = timed_sweep(level["args"], work / f"one-{r}", address)
            runs["1_node"].append(wall)
        t = time.perf_counter()
        nodes.append(RayNode.worker("worker", tmp, port))
        nodes[1].wait_started()
        worker_s = time.perf_counter() - t
        time.sleep(2.0)     # the head's resource view catches up with the new node's CPU
        for r in range(level["rounds"]):
            wall, groups["2_nodes"] = timed_sweep(level["args"], work / f"two-{r}", address)
            runs["2_nodes"].append(wall)
            runs["local"].append(timed_sweep(level["args"], work / f"local-b{r}")[0])
    finally:
        for node in reversed(nodes):
            node.kill()
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(work, ignore_errors=True)
    best = {k: min(v) for k, v in runs.items()}
    res = {"runs_s": {k: {f"run{i}": x for i, x in enumerate(v)} for k, v in runs.items()}, "best_s": best, "groups": groups,
           "node_start_s": {"head": head_s, "worker": worker_s},
           # one group = one task, so all of the difference is Ray's: each 1-node run against the local run
           # just before it (the machine's pace drifts by more than the overhead over a bench's minutes)
           "ray_overhead_s": sum(o - x for o, x in zip(runs["1_node"], runs["local"])) / len(runs["1_node"]),
           "speedup_2_nodes_over_1": best["1_node"] / best["2_nodes"],
           "speedup_2_nodes_over_local": best["local"] / best["2_nodes"]}
    print(f"sweep {' '.join(level['args'])} (34 agents), best of {level['rounds']} (local: of {2 * level['rounds']}):")
    print(f"  local {best['local']:.1f} s | 1 node ({groups['1_node']} group) {best['1_node']:.1f} s | "
          f"2 nodes ({groups['2_nodes']} groups) {best['2_nodes']:.1f} s")
    print(f"  2 nodes vs 1: {res['speedup_2_nodes_over_1']:.2f}x; vs local: {res['speedup_2_nodes_over_local']:.2f}x; "
          f"Ray's overhead in a run: {res['ray_overhead_s']:.1f} s; nodes started in {head_s:.1f} + {worker_s:.1f} s")
    return res
