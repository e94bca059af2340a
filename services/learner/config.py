"""Learner configuration: one dataclass, defaults from configs/<name>.toml, every field a CLI flag.

    cfg = load_config("exp2")                   # Table 4 values
    add_config_args(parser)                     # --actor-lr, --gamma, ... one per field
    cfg = config_from_args(args)                # --config exp1 (or a path) + overrides
"""
from __future__ import annotations

import argparse
import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

CONFIG_DIR = Path(__file__).resolve().parent / "configs"


def _f(default, help: str):
    if isinstance(default, list):
        return field(default_factory=lambda: list(default), metadata={"help": help})
    return field(default=default, metadata={"help": help})


@dataclass
class LearnerConfig:
    """DDPG (paper section 3.3, Algorithm 1) and the env it trains on."""
    env_id: str = _f("tsc/BHRSteer-v0", "gymnasium id of the env (twin.envs registers tsc/*)")
    task: str = _f("steer_left_30", "task passed to the env (empty: the env's default)")
    tsc: bool = _f(True, "shape the reward with the demonstration (TSC, eq. 6); false is vanilla DDPG")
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
    learning_starts: int = _f(1000, "env steps collected before the first update; then one update per step")
    tsc_lambda: float | None = _f(None, "TSC reward weight lambda (eq. 6); unset: the task file's tsc.lambda")
    tsc_eta: list | None = _f(None, "TSC per-joint weights eta (eq. 6, one per joint); unset: the task file's tsc.eta")
    tsc_eps: float | None = _f(None, "TSC floor epsilon of the mean error inside ln (eq. 6, deg or deg^2); "
                                     "unset: the task file's tsc.eps")
    reward_scale: float = _f(1.0, "rewards are multiplied by this before they enter the replay memory "
                                  "(keeps Q near 1; metrics stay unscaled)")
    ou_theta: float = _f(0.15, "Ornstein-Uhlenbeck mean reversion theta (eq. 5)")
    ou_sigma: float = _f(0.3, "OU noise scale sigma, as a fraction of the action bound")
    ou_dt: float = _f(1.0, "OU time step dt (eq. 5 discretised per control step)")
    noise_decay: float = _f(0.99, "sigma is multiplied by this after every episode")
    noise_min: float = _f(0.02, "sigma never decays below this fraction of the action bound")
    seeds: list = _f([0], "one agent per seed (all trained at once, batched)")
    torch_threads: int = _f(1, "torch intra-op threads (1 is fastest for these small MLPs)")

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


def add_config_args(parser: argparse.ArgumentParser, default_config: str = "exp2") -> None:
    g = parser.add_argument_group("DDPG and env (defaults: the --config file; each flag overrides it)")
    g.add_argument("--config", default=default_config,
                   help="config name in services/learner/configs/ or a .toml path (default %(default)s)")
    for f in dataclasses.fields(LearnerConfig):
        flag = "--" + f.name.replace("_", "-")
        kind = f.type if isinstance(f.type, str) else f.type.__name__
        kind = kind.replace(" | None", "")
        if f.name == "seeds":
            g.add_argument(flag, type=int, nargs="+", default=None, help=f.metadata["help"])
        elif kind == "list":
            g.add_argument(flag, type=float, nargs="+", default=None, help=f.metadata["help"])
        elif f.type in ("bool", bool):
            g.add_argument(flag, type=_bool, default=None, metavar="true|false", help=f.metadata["help"])
        else:
            g.add_argument(flag, type={"int": int, "float": float, "str": str}[kind], default=None,
                           help=f.metadata["help"])


def config_from_args(args: argparse.Namespace, **overrides) -> LearnerConfig:
    given = {f.name: getattr(args, f.name, None) for f in dataclasses.fields(LearnerConfig)}
    given.update({k: v for k, v in overrides.items() if v is not None})
    return load_config(args.config, **given)
