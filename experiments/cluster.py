"""An experiment's agents on a Ray cluster: whole agents in groups, one batched Trainer per group.

    python -m experiments exp2 --quick --ray auto        # the cluster `ray start` made here
    python -m experiments exp2 --ray 10.0.0.5:6379 --ray-groups 8
    python -m experiments.compare --quick --ray auto                 # each learner split into groups

Read top to bottom, a cluster run is:

  split()        the agents into whole, contiguous groups; the same agents always give the same groups
  Group          what a task needs to rebuild its part on any node: config, specs, a picklable env builder
  train_group()  the Ray task (1 CPU), around train(): envs and a Trainer for its agents, a checkpoint
                 every few seconds to <run dir>/groups/group-K.pt; when Ray retries it because its node
                 was lost, it resumes from that checkpoint. It returns every record (those the checkpoint
                 held and the new ones) and its per-agent results (the noise-free rollouts), so each
                 episode is recorded once
  Inbox          a small actor on the driver's node: tasks drop each finished episode there
  run_groups()   submits the tasks, turns what reaches the inbox into the driver's progress bar and the
                 caller's on_episode (the bus), and gathers the results in group order
  merge()        the groups' records and results in the agents' original order: a Trainer-like view that
                 stats, plots and the report read exactly as they read a local Trainer

Every agent computes what it would alone (the batched framework's promise, learning/batched.py), so the group an
agent trains in changes its numbers by float rounding at most (a batch of another size may round a
matmul differently; 2 + 2 agents against 4 on exp2 come out bit for bit), and the merged run
directory is a local run's.
The run directory must be one filesystem for the driver and every node (here one machine; on a real
cluster NFS or the like): the checkpoints are how a retried group finds its way back.

Ray is imported here only, and only once a cluster run starts: the local path does not need it.
"""
from __future__ import annotations

import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, NoReturn

import numpy as np

from learning.config import LearnerConfig
from learning.train import AgentSpec, EpisodeRecord, Progress, Trainer

ROOT = Path(__file__).resolve().parents[1]              # the repository (this file is experiments/cluster.py)
# A lost node costs its group one retry; three survive a few losses without hiding a task that keeps
# dying. Exceptions raised by the training itself are not retried: they would fail again alike.
MAX_RETRIES = 3
CHECKPOINT_EVERY_S = 10.0


def add_ray_args(ap, groups: bool = True) -> None:
    g = ap.add_argument_group("Ray cluster (pip install -e '.[ray]'; make installs it when ARGS has --ray)")
    g.add_argument("--ray", metavar="auto|ADDRESS",
                   help="train on the Ray cluster at ADDRESS (host:port of its head; auto: the one started on this "
                        "machine); run this on a node of it, with the run directory on a filesystem all nodes share")
    if groups:
        g.add_argument("--ray-groups", type=int, default=0, metavar="N",
                       help="split the agents into N groups, one batched trainer (one Ray task, 1 CPU) each "
                            "(default 0: as many as the cluster has CPUs, at most one per agent)")
    g.add_argument("--ray-checkpoint-s", type=float, default=CHECKPOINT_EVERY_S, metavar="S",
                   help="seconds between a group's checkpoints (<out>/groups/group-K.pt), which a group retried "
                        "after its node was lost resumes from (default %(default)s)")


# ---- the split ---------------------------------------------------------------------------------

def split(n_agents: int, n_groups: int) -> list[list[int]]:
    """Agent indices 0..n-1 in min(n_groups, n) contiguous groups whose sizes differ by at most one.

    Contiguous and deterministic, so a resumed run (--resume) finds each group's checkpoint made for
    the same agents, and the merge is a concatenation."""
    n_groups = max(1, min(n_groups, n_agents))
    return [part.tolist() for part in np.array_split(np.arange(n_agents), n_groups)]


@dataclass
class Group:
    """One batched Trainer's share of an experiment, in a form any node can rebuild."""
    index: int
    agents: list[int]                              # their indices in the experiment
    cfg: LearnerConfig
    specs: list[AgentSpec]
    make_envs: Callable[[], list]                  # runs on the node: one env per spec, in order (picklable)
    finish: Callable[[Trainer], list] | None = None  # per-agent results after training; None: Trainer.evaluate
    # with cfg.demo_learning: each agent's played demo (from_demo.py), on the node; None: the config's demo
    make_demos: Callable[[], list] | None = None
    # (trainer, state file) -> an evaluator (experiments.evaluation.Evaluator): it evaluates during
    # training (Trainer.run's accept, early stopping on success) and its finish() is the group's results
    make_evaluator: Callable | None = None


@dataclass
class GroupResult:
    """What a group task hands back; records carry the group's own agent numbers (0..len-1)."""
    index: int
    agents: list[int]
    records: list[EpisodeRecord]
    results: list
    episode: np.ndarray
    total_steps: np.ndarray
    updates: np.ndarray
    finished_wall_s: np.ndarray
    wall_s: float
    resumed_at: list[int] | None                   # the episodes the checkpoint held, when it resumed
    node: str


# ---- the task ----------------------------------------------------------------------------------

def train_group(group: Group, checkpoint: str, checkpoint_every_s: float, cwd: str, inbox) -> GroupResult:
    """The Ray task: train() on whatever node Ray chose, its news to the driver's inbox."""
    import ray
    os.chdir(cwd)        # relative paths of the config (a --demo file) mean what they meant to the driver
    node = ray.get_runtime_context().get_node_id()
    result = train(group, checkpoint, checkpoint_every_s, inbox.put.remote, node)
    # Calls from one caller to an actor run in order: once this one returns, every episode above is in
    # the inbox, so the driver's last look at it (after this result arrives) misses none for the bus.
    ray.get(inbox.put.remote(("finished", group.index, node, None)))
    return result


def train(group: Group, checkpoint: str, checkpoint_every_s: float, tell: Callable[[tuple], object],
          node: str = "") -> GroupResult:
    """Train one group to the end; resume from its checkpoint if there is one (Ray's retry after a loss).

    A checkpoint is written between loop turns and holds the records of every episode finished by
    then, so a retry carries those over and trains only what came after: episodes that were running
    when the node was lost restart, and no episode appears twice in what this returns. tell() gets
    ("started", group, node, resumed episodes or None) and ("episode", group, record, updates)."""
    trainer: Trainer

    def on_episode(rec: EpisodeRecord) -> None:
        tell(("episode", group.index, rec, int(trainer.updates[rec.agent])))

    trainer = Trainer(group.cfg, group.specs, group.make_envs(), on_episode=on_episode,
                      demos=group.make_demos() if group.make_demos else None)
    ev = group.make_evaluator(trainer, Path(checkpoint).with_suffix(".eval.json")) if group.make_evaluator else None
    resumed = None
    if Path(checkpoint).exists():
        trainer.load(checkpoint)
        resumed = trainer.episode.tolist()
        if ev is not None:
            ev.load()
    elif ev is not None and ev.state is not None:
        ev.state.unlink(missing_ok=True)       # rows of a try that left no checkpoint: it starts over
    tell(("started", group.index, node, resumed))
    trainer.run(checkpoint=checkpoint, checkpoint_every_s=checkpoint_every_s, **(ev.run_kwargs() if ev else {}))
    results = ev.finish() if ev is not None else (group.finish or Trainer.evaluate)(trainer)
    return GroupResult(group.index, group.agents, trainer.records, results, trainer.episode, trainer.total_steps,
                       trainer.updates, trainer.finished_wall_s, trainer.wall_s, resumed, node)


class Inbox:
    """Where the group tasks drop their news and the driver picks it up (a Ray actor, 0 CPUs)."""

    def __init__(self):
        self.items: list = []

    def put(self, item) -> None:
        self.items.append(item)

    def take(self) -> list:
        items, self.items = self.items, []
        return items


# ---- the driver --------------------------------------------------------------------------------

@dataclass
class Merged:
    """A Trainer as stats.summarize, plots.plot and Progress read one: agents in the experiment's order."""
    cfg: LearnerConfig
    specs: list[AgentSpec]
    records: list[EpisodeRecord] = field(default_factory=list)
    episode: np.ndarray = None
    total_steps: np.ndarray = None
    updates: np.ndarray = None
    finished_wall_s: np.ndarray = None
    wall_s: float = 0.0
    trainers: int = 1          # the groups merged: batched trainers that ran side by side, each on its own clock

    def __post_init__(self):
        n = len(self.specs)
        for name, dtype in (("episode", np.int64), ("total_steps", np.int64), ("updates", np.int64),
                            ("finished_wall_s", float)):
            if getattr(self, name) is None:
                setattr(self, name, np.zeros(n, dtype=dtype))


def merge(cfg: LearnerConfig, specs: list[AgentSpec], results: list[GroupResult]) -> tuple[Merged, list]:
    """The groups' records and per-agent results as one run of `specs` (the experiment's order).

    Records are renumbered to the experiment's agents and sorted by (env steps, agent): the order a
    local Trainer appends them in, since there every active agent steps once per loop turn."""
    m = Merged(cfg, specs)
    per_agent: list = [None] * len(specs)
    for r in results:
        for local, agent in enumerate(r.agents):
            m.episode[agent], m.total_steps[agent] = r.episode[local], r.total_steps[local]
            m.updates[agent], m.finished_wall_s[agent] = r.updates[local], r.finished_wall_s[local]
            per_agent[agent] = r.results[local]
        m.records += [renumbered(rec, r.agents) for rec in r.records]
        m.wall_s = max(m.wall_s, r.wall_s)
    m.trainers = len(results)
    m.records.sort(key=lambda rec: (rec.total_steps, rec.agent))
    return m, per_agent


def renumbered(rec: EpisodeRecord, agents: list[int]) -> EpisodeRecord:
    """An episode record numbered as the experiment (or the learner) numbers its agents."""
    return EpisodeRecord(**{**rec.__dict__, "agent": agents[rec.agent]})


class _Tally:
    """The driver's progress over all groups: each (agent, episode) counts once, even when a resumed
    group trains again the episodes its node lost after the last checkpoint."""

    def __init__(self, view: Merged, progress: bool, every_s: float):
        self.view, self.seen = view, set()
        self.bar = Progress(view, every_s) if progress else None

    def done_before(self, agents: list[int], episodes: list[int]) -> None:
        for agent, n in zip(agents, episodes):
            for e in range(n):
                self.seen.add((agent, e))
            self.view.episode[agent] = max(self.view.episode[agent], n)
        if self.bar is not None and self.bar.bar is not None:     # the tqdm bar (none into a pipe)
            self.bar.bar.n = len(self.seen)
            self.bar.bar.refresh()

    def episode(self, rec: EpisodeRecord, updates: int) -> bool:
        """Books a finished episode; True the first time this (agent, episode) is seen."""
        v = self.view
        v.total_steps[rec.agent], v.updates[rec.agent] = rec.total_steps, updates
        v.episode[rec.agent] = max(v.episode[rec.agent], rec.episode + 1)
        first = (rec.agent, rec.episode) not in self.seen
        self.seen.add((rec.agent, rec.episode))
        if first and self.bar is not None:
            self.bar.episode(rec)
        return first

    def tick(self) -> None:
        if self.bar is not None:
            self.bar.tick()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _say(text: str) -> None:
    print(f"cluster: {text}", flush=True)


def connect(address: str) -> int:
    """ray.init on the cluster at `address` ("auto": the one `ray start` made on this machine);
    returns its CPUs. Workers get this repository on their path: every node needs the checkout and
    its environment at the same path (as they have here, or from a shared filesystem).

    No Ray installed, no cluster at `address` or an address Ray cannot read ends the command with one
    line, exit 2 (as argparse's refusals and config_from_args's do), not a traceback."""
    require_ray(address)
    import ray
    env = {"PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)}
    env.update({k: os.environ[k] for k in ("MUJOCO_GL", "TSC_ZENOH_PORT") if k in os.environ})
    try:
        ray.init(address=address, runtime_env={"env_vars": env}, logging_level="warning", log_to_driver=True)
    except (ConnectionError, ValueError) as e:   # no cluster there; "Invalid address format"
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        hint = " (start one with `ray start --head`, or give its head's host:port)" if address == "auto" else ""
        _refuse(f"--ray {address}: no Ray cluster to join{hint}: {first}")
    return max(1, int(ray.cluster_resources().get("CPU", 1)))


def require_ray(address: str) -> None:
    """Ray importable, or the command ends in one line, exit 2: what a --ray command checks before
    it spends anything (compare's shelf takes, say)."""
    try:
        import ray  # noqa: F401
    except ModuleNotFoundError:
        _refuse(f"--ray {address}: Ray is not installed here (it is an extra: make ray, or pip install -e '.[ray]')")


def _refuse(line: str) -> NoReturn:
    print(f"cluster: {line}", file=sys.stderr, flush=True)
    raise SystemExit(2)


def run_groups(address: str, make_groups: Callable[[int], list[Group]], run_dir: Path, resume: bool = False,
               progress: bool = True, on_episode: Callable[[EpisodeRecord, int], None] | None = None,
               checkpoint_every_s: float = CHECKPOINT_EVERY_S, progress_every_s: float = 10.0) -> list[GroupResult]:
    """Connect, build the groups for the cluster's CPUs (make_groups(cpus)), train each as a task.

    on_episode(rec, updates) sees every episode as it finishes, numbered as in the experiment (an
    episode a lost node had finished after its last checkpoint comes again when its group redoes it;
    the records returned have it once). Results come back in group order."""
    cpus = connect(address)              # first: without Ray (or a cluster) it ends the command, in one line
    import ray
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy
    try:
        groups = make_groups(cpus)
        ckpt_dir = Path(run_dir).resolve() / "groups"
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        if not resume:       # a fresh run into an old run directory must not resume that run's groups
            for p in ckpt_dir.glob("group-*.pt"):
                p.unlink()
        # The inbox lives on the driver's node: a lost worker node must not take the progress with it.
        inbox = ray.remote(num_cpus=0)(Inbox).options(scheduling_strategy=NodeAffinitySchedulingStrategy(
            ray.get_runtime_context().get_node_id(), soft=False)).remote()
        task = ray.remote(num_cpus=1, max_retries=MAX_RETRIES, retry_exceptions=False)(train_group)
        pending = {task.remote(g, str(ckpt_dir / f"group-{g.index}.pt"), checkpoint_every_s, os.getcwd(), inbox): g
                   for g in groups}
        n_agents = sum(len(g.agents) for g in groups)
        _say(f"{n_agents} agents in {len(groups)} groups on {cpus} CPUs at {address}, checkpoints in {ckpt_dir}")
        specs = [s for g in sorted(groups, key=lambda g: g.agents[0]) for s in g.specs]
        tally = _Tally(Merged(groups[0].cfg, specs), progress, progress_every_s)
        by_index = {g.index: g for g in groups}
        results: dict[int, GroupResult] = {}

        def drain() -> None:
            for kind, k, *rest in ray.get(inbox.take.remote()):
                g = by_index[k]
                if kind == "episode":
                    rec, updates = renumbered(rest[0], g.agents), rest[1]
                    tally.episode(rec, updates)
                    if on_episode is not None:
                        on_episode(rec, updates)
                elif kind == "started":
                    node, resumed = rest
                    where = f"agents {g.agents[0]}-{g.agents[-1]} on node {node[:12]}"
                    if resumed is None:
                        _say(f"group {k} ({where}) started")
                    else:
                        _say(f"group {k} ({where}) resumed from its checkpoint at episodes {resumed}")
                        tally.done_before(g.agents, resumed)

        try:
            while pending:
                ready, _ = ray.wait(list(pending), timeout=0.5)
                for ref in ready:
                    g = pending.pop(ref)
                    try:
                        results[g.index] = ray.get(ref)
                    except Exception as e:
                        raise RuntimeError(f"cluster: group {g.index} (agents {g.agents[0]}-{g.agents[-1]}) "
                                           f"failed: {type(e).__name__}: {e}") from e
                    _say(f"group {g.index} finished")
                drain()
                tally.tick()
        finally:
            tally.close()
        return [results[g.index] for g in groups]
    finally:
        ray.shutdown()
