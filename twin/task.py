"""Tasks are data: one JSON file in twin/tasks/ per task (world, target, reward terms, limits, demo).

A new motion ("turn the wheel 45° right", another exp1 arc) is a new file, not new code:

    {"name": "steer_left_30", "world": "bhr",                 # "bhr" (exp2) or "planar" (exp1)
     "target":  {"wheel_deg": 30.0},                          # planar: n_points, on_target_radius_m, dwell_steps
     "reward":  {"alpha": 0.5, "beta": 0.5, "dist_floor_m": 0.001},   # planar: distance_coef, dwell_reward
     "tsc":     {"lambda": 20.0, "eta": [1,1,1,1,1,1], "error": "abs", "eps": 0.1},
     "episode": {"steps": 200, "control_period_s": 0.125, "max_step_deg": 2.0},
     "demo":    {"csv": "steer_left_30.csv"},                 # or {"path": "x.demo.pb"} / {"bspline": true, ...}
     "success": {"wheel_tol_deg": 5, "palm_along_m": 0.08},   # optional: the plan gate's criteria (twin/plan_verifier.py)
     "world_config": {...}}                                   # optional overrides of BHRConfig / PlanarConfig

`task=` accepts a name from twin/tasks/ or a path to such a file. Relative demo paths resolve
against twin/demos/ first, then the task file's folder.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

TASK_DIR = Path(__file__).resolve().parent / "tasks"
DEMO_CSV_DIR = Path(__file__).resolve().parent / "demos"
WORLDS = ("bhr", "planar")


class TaskError(ValueError):
    pass


@dataclass
class Task:
    name: str
    world: str                                   # "bhr" or "planar"
    target: dict                                 # world-specific goal (see module doc)
    reward: dict                                 # coefficients of the world's own reward terms
    tsc: dict                                    # lambda, eta (one per joint), error "abs"|"square", eps
    episode: dict                                # limits: steps / max_steps_per_point, max_step_deg, ...
    demo: dict                                   # where the default demonstration comes from
    world_config: dict = field(default_factory=dict)
    success: dict = field(default_factory=dict)  # what the twin's plan gate demands (twin/plan_verifier.py)
    doc: str = ""
    path: Path | None = None

    def demo_path(self, key: str) -> Path:
        rel = Path(self.demo[key])
        for base in (DEMO_CSV_DIR, self.path.parent if self.path else TASK_DIR):
            if (base / rel).exists():
                return base / rel
        if rel.is_absolute() and rel.exists():
            return rel
        raise TaskError(f"task {self.name!r}: demo file {rel} not found in {DEMO_CSV_DIR}")


    def to_dict(self) -> dict:
        """The task file's sections: `load_task` of its JSON gives this task again (less the path)."""
        out = {"name": self.name, "doc": self.doc, "world": self.world, "target": self.target,
               "reward": self.reward, "tsc": self.tsc, "episode": self.episode, "demo": self.demo}
        if self.world_config:
            out["world_config"] = self.world_config
        if self.success:
            out["success"] = self.success
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


def available() -> list[str]:
    return sorted(p.stem for p in TASK_DIR.glob("*.json"))


def load_task(task: str | Path | Task) -> Task:
    """A Task from a shipped name, a task file's path, or the task's JSON itself (`Task.to_json`:
    a task taught by a take travels that way to a sim on another host, which has no file of it)."""
    if isinstance(task, Task):
        return task
    if isinstance(task, str) and task.lstrip().startswith("{"):
        p = None
        try:
            raw = json.loads(task)
        except json.JSONDecodeError as e:
            raise TaskError(f"task JSON does not parse ({e})") from e
        if not isinstance(raw, dict):
            raise TaskError("task JSON must be an object of the task file's sections")
    else:
        p = Path(task)
        if not p.suffix:
            p = TASK_DIR / f"{task}.json"
        if not p.exists():
            raise TaskError(f"unknown task {task!r}; shipped tasks: {', '.join(available())}")
        try:
            raw = json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise TaskError(f"{p}: not valid JSON ({e})") from e
        if not isinstance(raw, dict):
            raise TaskError(f"{p}: must hold one JSON object")
    p_label = p or f"task {raw.get('name', '?')!r}"
    missing = [k for k in ("name", "world", "target", "reward", "tsc", "episode", "demo") if k not in raw]
    if missing:
        raise TaskError(f"{p_label}: missing section(s) {', '.join(missing)}")
    if raw["world"] not in WORLDS:
        raise TaskError(f"{p_label}: world must be one of {WORLDS}, not {raw['world']!r}")
    tsc = raw["tsc"]
    if tsc.get("error") not in ("abs", "square"):
        raise TaskError(f"{p_label}: tsc.error must be 'abs' (eq. 6b) or 'square' (eq. 6a)")
    if float(tsc.get("eps", 0)) <= 0:
        raise TaskError(f"{p_label}: tsc.eps must be > 0 (it guards ln against a zero error)")
    return Task(name=raw["name"], world=raw["world"], target=raw["target"], reward=raw["reward"], tsc=tsc,
                episode=raw["episode"], demo=raw["demo"], world_config=raw.get("world_config", {}),
                success=raw.get("success", {}), doc=raw.get("doc", ""), path=p)
