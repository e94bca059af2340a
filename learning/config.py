"""Learner configuration: one dataclass, defaults from configs/<name>.toml, every field a CLI flag.

    cfg = load_config("exp2")                   # Table 4 values
    add_config_args(parser)                     # --actor-lr, --gamma, ... one per field
    cfg = config_from_args(args)                # --config exp1 (or a path) + overrides
"""
from __future__ import annotations

import argparse
import dataclasses
import re
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent / "configs"
# The learners of the batched framework (ddpg.py, td3.py, sac.py, rlpd.py), and how each explores by default:
# DDPG with OU noise (the paper's eq. 5), TD3 with Gaussian noise (Fujimoto et al. 2018, section 6.1),
# SAC and RLPD (SAC with prior data, Ball et al. 2023) by sampling their own stochastic policy.
ALGOS = ("ddpg", "td3", "sac", "rlpd")
EXPLORATION = {"ddpg": "ou", "td3": "gaussian", "sac": "policy", "rlpd": "policy"}
# Gradient updates per env step past learning_starts when cfg.utd_ratio is 0: one, except RLPD's, whose
# sample efficiency is many (Ball et al. 2023 section 4.3: 20 there; 10 here, which keeps a CPU run of
# 10 agents at exp2's sizes affordable).
UTD_RATIO = {"rlpd": 10}
DEVICE_FORMS = "cpu, cuda, cuda:N or auto"


class DeviceUnavailable(ValueError):
    """cfg.device names a CUDA device this machine does not have (the CLI says so in one line)."""


def resolve_device(device: str):
    """The torch.device of cfg.device: auto is cuda where torch.cuda.is_available(), else cpu;
    cuda is the current CUDA device (cuda:0 unless set). Raises DeviceUnavailable when cuda is
    asked for and absent."""
    import torch                                   # here, so reading a config does not import torch
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    dev = torch.device(device)
    if dev.type != "cuda":
        return dev
    if not torch.cuda.is_available():
        raise DeviceUnavailable(f"--device {device}: no CUDA device here (torch.cuda.is_available() is False); "
                                f"use --device cpu, or auto to take a GPU only where there is one")
    count = torch.cuda.device_count()
    if dev.index is not None and dev.index >= count:
        raise DeviceUnavailable(f"--device {device}: this machine has {count} CUDA device(s), cuda:0..cuda:{count - 1}")
    return torch.device("cuda", torch.cuda.current_device() if dev.index is None else dev.index)


def _f(default, help: str, choices: tuple | None = None):
    meta = {"help": help} if choices is None else {"help": help, "choices": choices}
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class LearnerConfig:
    """The learner (DDPG as in the paper's section 3.3, Algorithm 1; or TD3, SAC, RLPD) and the env it trains on."""
    algo: str = _f("ddpg", "learner: ddpg (the paper's), td3 (Fujimoto et al. 2018), sac (Haarnoja et al. 2018) or "
                           "rlpd (Ball et al. 2023: sac with a LayerNorm critic ensemble, a high UTD and every batch "
                           "half from the demo memory, see rlpd.py); the TSC reward shapes any of them",
                   choices=ALGOS)
    env_id: str = _f("tsc/BHRSteer-v0", "gymnasium id of the env (twin.envs registers tsc/*)")
    task: str = _f("steer_left_30", "task passed to the env (empty: the env's default)")
    tsc: bool = _f(True, "shape the reward with the demonstration (TSC, eq. 6); false is the vanilla learner")
    demo: str = _f("", "demonstration file (.demo.pb) for the TSC reward; empty: the env's default demo")
    episodes: int = _f(500, "training episodes per agent")
    max_episode_steps: int = _f(0, "cap on steps per episode (0: the env's own limit)")
    hidden: int = _f(300, "units of the one hidden ReLU layer of actor and critic")
    actor_lr: float = _f(1e-3, "actor Adam learning rate")
    critic_lr: float = _f(1e-3, "critic Adam learning rate")
    gamma: float = _f(0.9, "reward discount factor (eq. 3)")
    tau: float = _f(0.001, "soft replacement of the target networks")
    batch_size: int = _f(32, "transitions per update")
    memory_capacity: int = _f(15000, "replay memory size (oldest transitions are overwritten)")
    learning_starts: int = _f(1000, "env steps collected before the first update; then utd_ratio updates per step")
    utd_ratio: int = _f(0, "update-to-data ratio: gradient updates per env step past learning_starts, each on a "
                           "fresh batch; 0: the algo's own (rlpd 10, the others 1). rlpd's actor and temperature "
                           "move once per env step whatever it is (its critics utd_ratio times)")
    tsc_lambda: float | None = _f(None, "TSC reward weight lambda (eq. 6); unset: the task file's tsc.lambda")
    tsc_eta: list | None = _f(None, "TSC per-joint weights eta (eq. 6, one per joint); unset: the task file's tsc.eta")
    tsc_anneal_episodes: int = _f(0, "TSC lambda falls linearly to 0 over this many episodes (0: never), so the "
                                     "task's own reward alone shapes the end of training (twin.tsc.TSCReward)")
    tsc_eps: float | None = _f(None, "TSC floor epsilon of the mean error inside ln (eq. 6, deg or deg^2); "
                                     "unset: the task file's tsc.eps")
    reward_scale: float = _f(1.0, "rewards are multiplied by this before they enter the replay memory "
                                  "(keeps Q near 1; metrics stay unscaled)")
    exploration: str = _f("", "training-action noise: ou, gaussian (ddpg, td3) or policy (sac: samples its own "
                              "policy); empty: the algo's own (ddpg ou, td3 gaussian, sac policy)",
                          choices=("", "ou", "gaussian", "policy"))
    exploration_std: float = _f(0.1, "std of the gaussian exploration noise, a fraction of the action bound "
                                     "(TD3 paper: 0.1)")
    ou_theta: float = _f(0.15, "Ornstein-Uhlenbeck mean reversion theta (eq. 5)")
    ou_sigma: float = _f(0.3, "OU noise scale sigma, as a fraction of the action bound")
    ou_dt: float = _f(1.0, "OU time step dt (eq. 5 discretised per control step)")
    noise_decay: float = _f(0.99, "the exploration noise's sigma (ou or gaussian) is multiplied by this after "
                                  "every episode")
    noise_min: float = _f(0.02, "sigma never decays below this fraction of the action bound")
    policy_delay: int = _f(2, "td3: actor and target updates once every this many critic updates (delayed policy "
                              "updates, Fujimoto et al. 2018 section 5.2)")
    target_noise: float = _f(0.2, "td3: std of the target policy smoothing noise, a fraction of the action bound "
                                  "(section 5.3)")
    target_noise_clip: float = _f(0.5, "td3: the smoothing noise is clipped to +-this fraction of the action bound")
    sac_alpha: float = _f(1.0, "sac, rlpd: entropy temperature alpha at the start (fixed there if sac_autotune is "
                               "false)")
    sac_autotune: bool = _f(True, "sac, rlpd: tune alpha towards SAC's target entropy (Haarnoja et al. 2018b, "
                                  "section 5)")
    critic_ensemble: int = _f(10, "rlpd: critics per agent, LayerNorm'd; the Bellman target takes the smaller of a "
                                  "random 2 of their targets, the actor their mean (Ball et al. 2023 section 4.3)")
    demo_learning: str = _f("", "learn from the demonstration besides (or instead of) TSC's reward: fd (DDPGfD-style: "
                                "the demo's transitions in a memory of their own, joining every batch, plus a "
                                "Q-filtered behaviour-cloning loss) or bc (behaviour-cloning pretraining, then the "
                                "learner as usual); ddpg only, see from_demo.py (rlpd has a demo memory of its "
                                "own, without this)", choices=("", "fd", "bc"))
    demo_batch_size: int = _f(8, "fd: demo transitions drawn into every update, on top of batch_size (rlpd draws "
                                 "batch_size of them: half of every batch)")
    bc_weight: float = _f(1.0, "fd: weight of the Q-filtered behaviour-cloning loss (per demo row, ||pi(s) - a||^2 "
                               "in units of the action bound)")
    bc_pretrain_steps: int = _f(2000, "bc: actor Adam steps on the demo's actions before the first env step")
    success_is_terminal: bool = _f(True, "an episode the env ends on success (exp2's success_hold_steps) is stored "
                                         "as terminal, so the value stops there; false: it is stored as not "
                                         "terminal and the value bootstraps through it, since a step reward "
                                         "that is positive near the goal (r2, TSC's r3) would otherwise make "
                                         "hovering just outside the tolerance pay more than arriving "
                                         "(experiments.compare's protocol; these envs end on nothing else)")
    seeds: list = _f([0], "one agent per seed (all trained at once, batched)")
    torch_threads: int = _f(1, "torch intra-op threads (1 is fastest for these small MLPs)")
    vec_env: bool = _f(False, "exp2 (tsc/BHRSteer-v0 envs): step all agents' twins in one call (twin.vec_bhr: "
                              "MuJoCo's batch of one model, the rest numpy over the agents), bit-identical to "
                              "stepping each env; other envs are stepped one by one as without it")
    vec_overlap: bool = _f(True, "vec_env: step the twin on a second thread while the learner updates (the update "
                                 "reads only rows stored before the step; an agent whose mini-batch reads the row "
                                 "being written steps first), bit-identical to stepping first")
    vec_process: bool = _f(True, "vec_env with vec_overlap: step the twin in a child process of its own "
                                 "(twin.vec_process, forked: the learner's thread and the twin's numpy then share "
                                 "no GIL), bit-identical to stepping it on a thread of this one")
    vec_threads: int = _f(2, "threads the vectorised twin (vec_env) steps its worlds on, the caller's included "
                             "(at most this machine's CPUs and the number of agents)")
    device: str = _f("cpu", "where the learner's tensors live (weights, targets, Adam moments, replay memory, "
                            "batches): cpu, cuda, cuda:N, or auto (cuda if torch.cuda.is_available(), else cpu); "
                            "the random streams stay on the host, so cpu and cuda start from the same weights")

    def __post_init__(self):
        if self.algo not in ALGOS:
            raise ValueError(f"algo {self.algo!r}: not one of {', '.join(ALGOS)}")
        kind = self.exploration_kind
        if (kind == "policy") != (EXPLORATION[self.algo] == "policy"):
            raise ValueError(f"exploration {kind!r} does not go with algo {self.algo!r}: sac and rlpd explore by "
                             f"sampling their policy ('policy'), ddpg and td3 add noise ('ou' or 'gaussian')")
        if self.demo_learning and self.algo != "ddpg":
            raise ValueError(f"demo_learning {self.demo_learning!r} is built for ddpg (DDPGfD, BC then DDPG), "
                             f"not {self.algo}" + (" (rlpd learns from the demo memory without it)"
                                                   if self.algo == "rlpd" else ""))
        if self.utd_ratio < 0:
            raise ValueError(f"utd_ratio {self.utd_ratio}: must be >= 1, or 0 for the algo's own")
        if self.algo == "rlpd" and self.critic_ensemble < 2:
            raise ValueError(f"critic_ensemble {self.critic_ensemble}: rlpd's target takes the smaller of 2 of them, "
                             f"so it needs at least 2")
        # Only the form here: whether this machine has the device is resolve_device's business, so a
        # config (or checkpoint) written on a GPU machine still reads on another.
        if not re.fullmatch(r"cpu|auto|cuda(:\d+)?", self.device):
            raise ValueError(f"device {self.device!r}: not one of {DEVICE_FORMS}")

    @property
    def exploration_kind(self) -> str:
        """The exploration noise in effect: the field, or the algo's own when it is empty."""
        return self.exploration or EXPLORATION.get(self.algo, "")

    @property
    def updates_per_step(self) -> int:
        """The UTD ratio in effect: the field, or the algo's own when it is 0."""
        return self.utd_ratio or UTD_RATIO.get(self.algo, 1)

    @property
    def demo_memory(self) -> bool:
        """Whether the Trainer builds the demo memory (from_demo.DemoReplay of each agent's played demo):
        for fd and bc (demo_learning), and for rlpd, whose every batch is half demo (rlpd.py). rlpd is an
        algo of its own, not a demo_learning mode, because its demo use is not an add-on to another
        learner's update but the learner itself (fd and bc wrap ddpg)."""
        return bool(self.demo_learning) or self.algo == "rlpd"

    @property
    def n_agents(self) -> int:
        return len(self.seeds)

    def replace(self, **kw) -> "LearnerConfig":
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def load_config(name_or_path: str = "exp2", **overrides) -> LearnerConfig:
    """Defaults of the dataclass, then configs/<name>.toml (or a path), then overrides."""
    path = Path(name_or_path)
    if not path.suffix:
        path = CONFIG_DIR / f"{name_or_path}.toml"
    if not path.exists():
        raise FileNotFoundError(f"learner config {name_or_path!r}: no file {path} "
                                f"(known: {', '.join(p.stem for p in CONFIG_DIR.glob('*.toml'))})")
    values = tomllib.loads(path.read_text())
    known = {f.name for f in dataclasses.fields(LearnerConfig)}
    unknown = set(values) - known
    if unknown:
        raise ValueError(f"{path}: unknown learner settings {sorted(unknown)}")
    values.update({k: v for k, v in overrides.items() if v is not None})
    return LearnerConfig(**values)


def _bool(text: str) -> bool:
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"not a boolean: {text!r}")


def field_kind(f: dataclasses.Field) -> str:
    """A LearnerConfig field's type as a word: int, float, str, bool or list (" | None" dropped)."""
    kind = f.type if isinstance(f.type, str) else f.type.__name__
    return kind.replace(" | None", "")


def field_parser(f: dataclasses.Field):
    """The parser of one value of a scalar LearnerConfig field from text (the CLI's, and compare's --set);
    None for a list field, whose flag takes several values."""
    kind = field_kind(f)
    if kind == "list":
        return None
    return _bool if kind == "bool" else {"int": int, "float": float, "str": str}[kind]


def add_config_args(parser: argparse.ArgumentParser, default_config: str = "exp2") -> None:
    g = parser.add_argument_group("learner and env (defaults: the --config file; each flag overrides it)")
    g.add_argument("--config", default=default_config,
                   help="config name in learning/configs/ or a .toml path (default %(default)s)")
    for f in dataclasses.fields(LearnerConfig):
        flag = "--" + f.name.replace("_", "-")
        if f.name == "seeds":
            g.add_argument(flag, type=int, nargs="+", default=None, help=f.metadata["help"])
        elif field_kind(f) == "list":
            g.add_argument(flag, type=float, nargs="+", default=None, help=f.metadata["help"])
        elif field_kind(f) == "bool":
            g.add_argument(flag, type=_bool, default=None, metavar="true|false", help=f.metadata["help"])
        else:
            g.add_argument(flag, type=field_parser(f), default=None, choices=f.metadata.get("choices"),
                           help=f.metadata["help"])


def config_from_args(args: argparse.Namespace, **overrides) -> LearnerConfig:
    """The config of a command line. One that can't stand (a misspelt --device, td3 with ddpg's OU
    noise, --demo-learning for sac) or a --device this machine lacks ends the command with one line,
    exit 2, as argparse's own refusals do."""
    given = {f.name: getattr(args, f.name, None) for f in dataclasses.fields(LearnerConfig)}
    given.update({k: v for k, v in overrides.items() if v is not None})
    try:
        cfg = load_config(args.config, **given)
        resolve_device(cfg.device)
    except (ValueError, FileNotFoundError) as e:       # DeviceUnavailable is a ValueError
        print(f"learner: {e}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
    return cfg
