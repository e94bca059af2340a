"""Many tasks taught from takes (issue #29, point 6): six turns of the wheel, each taught by a take
through the real shelf path, trained to the twin's gate, kept as skills and composed.

    python -m experiments.multitask                              # the reference run (15-30 min, 2 cores)
    python -m experiments.multitask --only steer_left_20 steer_left_30 --budget 4000 --seeds 0 1 2
    python -m experiments.multitask --smoke --out /tmp/mt        # a minute: the machinery (the tests)
    make multitask ARGS="--budget 12000"

1. Takes. For each target (wheel +10, +20, +30 deg left, -10, -20, -30 right) the shipped motion of
   that side (twin/demos/steer_left_30.csv or steer_right_30.csv) is scaled by a factor found by
   bisection, so that the scaled motion played in the twin (twin.teach.play) turns the wheel to the
   goal within BISECT_TOL_DEG. The motion is then taken as a person's take would be, through the
   shelf emulator, a real pty, the shelf service (calibration, Kalman filter) and a take START/STOP
   over a real bus (experiments.shelf_takes.capture). The shelf path moves the result: the board's
   zero offsets, which the nominal calibration leaves in, put a 30 deg motion's take at about 28 deg
   in the twin. With --take-tries N (default 3) a take that lands more than TAKE_TOL_DEG from its
   target is taken again with the goal moved by the miss (the demonstrator turning a little further);
   --take-tries 1 keeps the first take wherever it lands. Each take goes through
   twin.teach.task_from_demo, which names the task by the wheel angle the take reached
   (steer_left_20, ...) or refuses the take (TakeRefused: the reason is reported). A control take of
   almost no motion (CONTROL_SCALE of the left motion) goes the same way and must be refused.
2. Training. Each task is trained on exp2's config (learning/configs/exp2.toml) with the take as
   its demonstration, in four arms: {TSC, vanilla} x {scratch, warm}. Every CHECK_EVERY_STEPS steps
   each seed's noise-free rollout, made into the plan the learner service would publish, goes
   through the twin's gate (learning.plan.GateCheck with twin.plan_verifier.PlanVerifier); a seed
   that passes stops there (accept_stops="each"). Trainer.passed_at_step / passed_at_s are each
   seed's time to skill (the seeds train batched, so the seconds are those of the batch). Warm arms
   start every seed from the policy of the scratch-TSC run of the nearest other task by target
   (ties go to the larger turn); vanilla-warm starts from that same TSC policy.
3. Skills. Each task's scratch-TSC result is kept as a skill (twin.skills.SkillLibrary in
   <out>/skills): the plan of the passing seed whose passing rollout earned the most (the plan
   captured when that seed first passed; GateCheck keeps only the last check's plans), its policy,
   the take and the verdict. A task no seed passed keeps the best seed's final plan, not approved.
   Then twin.skills.compose: the +30 skill and its way back (`back:`), which the gate must approve,
   and the +30 skill followed by the -30 skill, a discontinuous join compose must refuse.
4. Sanity checks per task, through the same gate and plan shaping: the take itself replayed open
   loop (twin.envs.follow_demo: the demonstration's own joints as the plan) should pass, since the
   task was derived from it; a plan that holds every joint at zero should fail.

Writes <out>/results.json (every take, every task x arm with per-seed figures, the compositions, the
sanity checks, the commit and wall time), <out>/README.md (the tables), <out>/takes/ (the motions
and takes) and <out>/skills/ (the library). Prints the table at the end.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from experiments import shelf_takes
from learning.config import load_config
from learning.plan import GateCheck, keep_drive_limits, plan_message, plan_timing
from learning.train import Trainer, agent_specs, make_env, twin_info
from schemas.gen import tsc_pb2 as tsc
from twin import bhr as bhr_world
from twin import demo as demo_format
from twin import robot_config
from twin.demo import Demo, load_csv, save_csv
from twin.paths import RECORDINGS_DIR
from twin.plan_check import plan_digest
from twin.plan_verifier import PlanVerifier, success_criteria
from twin.skills import BACK, Skill, SkillError, SkillLibrary, compose
from twin.task import load_task
from twin.teach import TakeRefused, play, task_from_demo

ROOT = Path(__file__).resolve().parents[1]
DEMOS = ROOT / "twin" / "demos"
OUT_DIR = RECORDINGS_DIR / "reference" / "multitask"
TEMPLATE = "steer_left_30"
TARGETS_DEG = (10, 20, 30, -10, -20, -30)
SMOKE_TARGETS_DEG = (30, -30)
ARMS = ("tsc/scratch", "vanilla/scratch", "tsc/warm", "vanilla/warm")
BUDGET_STEPS = 8000
SMOKE_BUDGET_STEPS = 800
CHECK_EVERY_STEPS = 400
BISECT_TOL_DEG = 0.1          # the scaled motion's wheel angle within this of the goal
TAKE_TOL_DEG = 0.5            # a take this close to its target is kept (else taken again, --take-tries)
CONTROL_SCALE = 0.05          # the control take: 5% of the left motion (~1.5 deg), which must be refused
ROW_FIELDS = ("task", "arm", "variant", "start", "warm_from", "seeds", "passed", "passed_at_step", "passed_at_s",
              "steps_trained", "start_passed", "passed_before_update", "successes", "n", "success_rate",
              "median_time_to_skill_s", "median_steps_to_skill", "wall_s", "gate_checks", "gate_check_s")


def label(target_deg: int) -> str:
    return f"steer_{'left' if target_deg > 0 else 'right'}_{abs(target_deg)}"


def scaled(base: Demo, scale: float, name: str) -> Demo:
    return dataclasses.replace(base, name=name, positions_rad=base.positions_rad * scale,
                               source=f"{base.source} x{scale:.5f}", metadata=dict(base.metadata))


def bisect_scale(base: Demo, goal_deg: float, tol_deg: float = BISECT_TOL_DEG, max_iter: int = 40
                 ) -> tuple[float, float, int]:
    """The factor on `base`'s joint angles for which the motion played in the twin turns the wheel to
    `goal_deg` (same sign as base's own turn): (scale, wheel_deg reached, plays)."""
    sign = 1.0 if play(base, TEMPLATE).wheel_deg > 0 else -1.0
    goal = sign * goal_deg
    lo, hi, plays = 0.0, 1.0, 1

    def turn(s: float) -> float:
        nonlocal plays
        plays += 1
        return sign * play(scaled(base, s, base.name), TEMPLATE).wheel_deg

    w = turn(hi)
    while w < goal and hi < 2.0:
        lo, hi = hi, hi * 1.25
        w = turn(hi)
    if w < goal:
        raise ValueError(f"{base.name}: no scale up to {hi:g} turns the wheel {goal_deg:+g} deg "
                         f"(at most {sign * w:+.1f})")
    best = (hi, w)
    for _ in range(max_iter):
        if abs(best[1] - goal) <= tol_deg:
            break
        mid = 0.5 * (lo + hi)
        w = turn(mid)
        if abs(w - goal) < abs(best[1] - goal):
            best = (mid, w)
        lo, hi = (mid, hi) if w < goal else (lo, mid)
    return best[0], sign * best[1], plays


def take_one(target_deg: float, base: Demo, name: str, takes_dir: Path, work: Path, seed: int, tries: int,
             bisect: bool = True, scale: float | None = None):
    """A take for one target through the shelf path (experiments.shelf_takes.capture), taken again
    with the goal moved by the miss while it lands more than TAKE_TOL_DEG off (up to `tries`).
    Returns (take, its record, the task it teaches or None where it was refused)."""
    goal, attempts = float(target_deg), []
    for k in range(max(1, tries)):
        if bisect:
            s, motion_wheel, plays = bisect_scale(base, goal)
        else:
            s, plays = float(scale), 1
            motion_wheel = play(scaled(base, s, name), TEMPLATE).wheel_deg
        motion = save_csv(scaled(base, s, name), takes_dir / f"{name}.csv")
        t0 = time.perf_counter()
        taken = shelf_takes.capture(motion, f"{name}-{k + 1}", work / "demos", work, seed)
        take = dataclasses.replace(demo_format.load(taken), name=name)
        out = play(take, TEMPLATE)
        attempts.append({"goal_deg": round(goal, 3), "scale": s, "bisection_plays": plays,
                         "motion_wheel_deg": motion_wheel, "take_wheel_deg": out.wheel_deg,
                         "capture_s": time.perf_counter() - t0})
        print(f"multitask: take {name}: scale {s:.4f} turns the motion {motion_wheel:+.2f} deg, the take "
              f"{out.wheel_deg:+.2f} deg (target {target_deg:+g}, try {k + 1})", flush=True)
        if not bisect or abs(out.wheel_deg - target_deg) <= TAKE_TOL_DEG:
            break
        goal += target_deg - out.wheel_deg
    path = take.save(takes_dir / f"{name}{demo_format.SUFFIX}")
    rec = {"label": name, "target_deg": target_deg, "attempts": attempts, "take_wheel_deg": out.wheel_deg,
           "palm_dist_m": list(out.palm_dist_m), "beyond_limits": list(out.beyond_limits), "samples": len(take.t_s),
           "take_s": take.duration_s, "demo": os.path.relpath(path, takes_dir.parent), "task": None, "refused": None}
    task = None
    try:
        task = task_from_demo(take, TEMPLATE)
        rec["task"], rec["task_target_deg"] = task.name, float(task.target["wheel_deg"])
    except TakeRefused as e:
        rec["refused"] = str(e)
    return take, rec, task


class FirstPasses:
    """GateCheck as Trainer.run's accept, keeping each agent's plan and verdict from the check it
    first passed (the GateCheck itself holds only the last check's)."""

    def __init__(self, gc: GateCheck):
        self.gc = gc
        self.plans: dict[int, tsc.Trajectory] = {}
        self.verdicts: dict[int, tsc.PlanVerdict] = {}
        self.returns: dict[int, float] = {}
        self.last_reasons: dict[int, list[str]] = {}

    def __call__(self, agents: np.ndarray) -> np.ndarray:
        passed = self.gc(agents)
        for i, v in self.gc.verdicts.items():
            if v.approved and i not in self.plans:
                self.plans[i], self.verdicts[i] = self.gc.plans[i], v
                self.returns[i] = float(self.gc.rollouts[i]["return"])
            elif not v.approved:
                self.last_reasons[i] = list(v.reasons)
        return passed

    def best(self) -> int | None:
        """The passing agent whose passing rollout earned the most (GateCheck.best_passing's rule)."""
        return max(self.plans, key=lambda i: self.returns[i]) if self.plans else None


def path_plan(joints: np.ndarray, env, name: str, ref: tsc.SkillRef, robot) -> tsc.Trajectory:
    """A joint path (one row per env step) shaped into a plan as GateCheck.plan_of shapes a rollout."""
    traj = plan_message({"joints_rad": np.asarray(joints).tolist()}, name, f"multitask:{name}", *plan_timing(env))
    traj.skill.CopyFrom(ref)
    keep_drive_limits(traj, robot)
    return traj


def verdict_record(v: tsc.PlanVerdict) -> dict:
    return {"approved": bool(v.approved), "reasons": list(v.reasons), "duration_s": v.plan_duration_s,
            "final_wheel_deg": math.degrees(v.final_wheel_rad), "target_wheel_deg": math.degrees(v.wheel_target_rad)}


def sanity_checks(cfg, take: Demo, ref: tsc.SkillRef, verifier: PlanVerifier, robot) -> dict:
    """The trivial answers through the same gate: the take replayed open loop, and a plan of zeros."""
    from twin.envs import follow_demo
    env = make_env(cfg, False, None, take)
    joints = [list(twin_info(step[-1]).joints_rad) for step in follow_demo(env, take)]
    open_loop = verifier.verify(path_plan(np.array(joints), env, f"{ref.name}-open-loop", ref, robot)).verdict
    zero = verifier.verify(path_plan(np.zeros_like(np.array(joints)), env, f"{ref.name}-zero", ref, robot)).verdict
    env.close()
    return {"open_loop": {**verdict_record(open_loop), "steps": len(joints)}, "zero_motion": verdict_record(zero)}


def train_arm(cfg, task, take: Demo, variant: str, warm: Path | None, budget: int, verifier, robot) -> dict:
    """One arm of one task: every seed batched, each stopping at its first pass of the gate."""
    specs = agent_specs(cfg, variants=(variant,))
    envs = [make_env(cfg, variant == "tsc", None, take) for _ in specs]
    check_envs = [make_env(cfg, False, None, take) for _ in specs]
    trainer = Trainer(cfg, specs, envs)
    try:
        if warm is not None:
            trainer.warm_start(warm)
        ref = tsc.SkillRef(name=task.name, wheel_target_deg=float(task.target["wheel_deg"]), template=TEMPLATE)
        gc = GateCheck(trainer, check_envs, verifier, robot, task.name, ref)
        # the policy training starts from, through the gate once before any step: does a warm start
        # already pass (a neighbour's turn within the gate's tolerance) before it learns anything?
        start = gc(np.ones(len(specs), dtype=bool))
        gc.checks, gc.check_s = 0, 0.0
        first = FirstPasses(gc)
        t0 = time.perf_counter()
        trainer.run(max_steps=budget, accept=first, accept_every_steps=CHECK_EVERY_STEPS, accept_stops="each")
        wall = time.perf_counter() - t0
        out = {"trainer": trainer, "first": first, "gc": gc, "ref": ref, "wall_s": wall,
               "passed_at_step": trainer.passed_at_step.tolist(), "passed_at_s": trainer.passed_at_s.tolist(),
               "steps_trained": trainer.total_steps.tolist(), "seeds": [s.seed for s in specs],
               "start_passed": start.tolist(), "learning_starts": cfg.learning_starts}
        return out
    finally:
        vec = trainer.vec
        if vec is not None and hasattr(vec, "close"):
            vec.close()
        for e in envs + check_envs:
            e.close()


def arm_row(task_name: str, arm: str, warm_from: str, r: dict) -> dict:
    steps = np.array(r["passed_at_step"])
    secs = np.array(r["passed_at_s"], dtype=float)
    ok = steps >= 0
    return {"task": task_name, "arm": arm, "variant": arm.split("/")[0], "start": arm.split("/")[1],
            "warm_from": warm_from, "seeds": r["seeds"], "passed": ok.tolist(),
            "passed_at_step": steps.tolist(), "passed_at_s": [None if not math.isfinite(x) else x for x in secs],
            "steps_trained": r["steps_trained"], "start_passed": r["start_passed"],
            # passes at a step before the first update (cfg.learning_starts): the starting policy's, not learnt
            "passed_before_update": int((ok & (steps < r["learning_starts"])).sum()),
            "successes": int(ok.sum()), "n": len(ok),
            "success_rate": float(ok.mean()) if len(ok) else 0.0,
            "median_time_to_skill_s": float(np.median(secs[ok])) if ok.any() else None,
            "median_steps_to_skill": float(np.median(steps[ok])) if ok.any() else None,
            "wall_s": r["wall_s"], "gate_checks": r["gc"].checks, "gate_check_s": r["gc"].check_s,
            "load_avg_1min": os.getloadavg()[0],      # the machine's load as the arm ended: the seconds' context
            "never_passed_reasons": {str(r["seeds"][i]): v for i, v in r["first"].last_reasons.items() if not ok[i]}}


def keep_skill(library: SkillLibrary, task, take: Demo, r: dict, work: Path, verifier, provenance: dict) -> dict:
    """The scratch-TSC result as a skill: the best first-passing plan (or the best seed's final plan)."""
    trainer, first, gc, ref = r["trainer"], r["first"], r["gc"], r["ref"]
    best = first.best()
    if best is not None:
        plan, verdict = first.plans[best], first.verdicts[best]
    else:
        rollouts = trainer.evaluate(envs=gc.envs)
        best = int(np.argmax([x["return"] for x in rollouts]))
        plan = gc.plan_of(rollouts[best], best)
        verdict = verifier.verify(plan).verdict
    policy = work / f"{task.name}.policy.pt"
    trainer.save_policy(policy, best)
    t_s = float(trainer.passed_at_s[best])
    summary = {"task": task.name, "seeds": r["seeds"], "passed_at_step": r["passed_at_step"],
               "passed_at_s": [None if not math.isfinite(x) else x for x in r["passed_at_s"]],
               "env_steps": r["steps_trained"], "best_seed": trainer.specs[best].seed, "wall_s": r["wall_s"],
               "passed_gate": bool(verdict.approved)}
    skill = Skill(name=task.name, folder=library.root, origin=f"take:{take.name} (experiments.multitask)",
                  wheel_target_deg=ref.wheel_target_deg, template=TEMPLATE, verdict="not verified yet",
                  time_to_skill_s=t_s, training={k: summary[k] for k in ("passed_at_step", "passed_at_s", "env_steps",
                                                                         "best_seed", "wall_s", "passed_gate")},
                  provenance=provenance)
    skill.plan_sha256 = plan_digest(plan)
    library.save(skill, task.to_json(), take.to_proto(), plan, summary, policy)
    library.set_verdict(task.name, verdict)
    return {"skill": task.name, "best_seed": trainer.specs[best].seed, "approved": bool(verdict.approved),
            "reasons": list(verdict.reasons), "plan_points": len(plan.points),
            "plan_duration_s": verdict.plan_duration_s, "final_wheel_deg": math.degrees(verdict.final_wheel_rad),
            "target_wheel_deg": ref.wheel_target_deg}


def nearest_other(name: str, targets: dict[str, float], have: set[str]) -> str | None:
    """The task nearest in target among the others with a policy; ties go to the larger turn."""
    others = [n for n in targets if n != name and n in have]
    if not others:
        return None
    return min(others, key=lambda n: (abs(targets[n] - targets[name]), -abs(targets[n])))


def try_compose(library: SkillLibrary, parts: list[str], verifier: PlanVerifier, expect: str) -> dict:
    rec = {"parts": parts, "expected": expect}
    try:
        plan = compose(library, parts)
    except SkillError as e:
        rec.update(outcome="refused", reason=str(e))
    else:
        v = verifier.verify(plan).verdict
        rec.update(outcome="approved" if v.approved else "rejected", reason="; ".join(v.reasons),
                   points=len(plan.points), duration_s=v.plan_duration_s,
                   wheel_target_deg=plan.skill.wheel_target_deg, final_wheel_deg=math.degrees(v.final_wheel_rad))
    rec["as_expected"] = rec["outcome"] == expect
    print(f"multitask: compose {' + '.join(parts)}: {rec['outcome']} (expected {expect})"
          f"{': ' + rec['reason'] if rec.get('reason') else ''}", flush=True)
    return rec


def git_commit() -> dict:
    def git(*a: str) -> str:
        try:
            return subprocess.run(["git", *a], cwd=ROOT, text=True, capture_output=True, timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""
    return {"commit": git("rev-parse", "HEAD") or "unknown",
            "dirty": bool(git("status", "--porcelain", "--untracked-files=no", "--", "experiments", "learning",
                              "twin", "services", "schemas"))}


def fmt(x, spec: str = ".1f") -> str:
    return "-" if x is None else format(x, spec)


def table(rows: list[dict]) -> str:
    lines = ["| task | arm | warm from | success | median time to skill (s) | median steps to skill | "
             "steps to skill per seed | passed before training | load |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        per_seed = " ".join(str(s) if s >= 0 else "-" for s in r["passed_at_step"])
        lines.append(f"| {r['task']} | {r['arm']} | {r['warm_from'] or '-'} | {r['successes']}/{r['n']} | "
                     f"{fmt(r['median_time_to_skill_s'])} | {fmt(r['median_steps_to_skill'], '.0f')} | {per_seed} | "
                     f"{sum(r['start_passed'])}/{r['n']} | {fmt(r.get('load_avg_1min'))} |")
    return "\n".join(lines)


def readme(res: dict) -> str:
    out = ["# Many tasks taught from takes (experiments/multitask.py)", "",
           f"Commit `{res['commit']}`{' (with local changes)' if res['dirty'] else ''}, "
           f"{res['wall_s'] / 60:.1f} min on {res['host']} ({res['cpus']} CPUs, load average "
           f"{res['load_avg_at_start'][0]:.1f} at the start, {res['load_avg_at_end'][0]:.1f} at the end); "
           f"budget {res['budget_steps']} env steps per seed, "
           f"seeds {res['seeds']}, the gate checked every {res['check_every_steps']} steps; "
           f"`{res['command']}`.", "",
           "Time to skill: the env steps and seconds from the start of training to the seed's first plan the "
           "twin's gate approves (the seeds train batched, so the seconds are the batch's). Medians are over "
           "the seeds that passed; a seed that never passed within the budget is counted in the success column "
           "only. *Passed before training*: the seeds whose starting policy (a warm start's: the neighbour's "
           "skill) already passed this task's gate, checked once before the first step. *Load*: the 1-minute "
           "load average as the arm ended (the seconds are wall time on a shared machine; the steps are not).",
           "", "## Training", "", table(res["rows"]), ""]
    early = [r for r in res["rows"] if r["passed_before_update"]]
    if early:
        out += ["Passes before the first update (step < learning_starts): the starting policy passed, nothing "
                "was learnt: " + "; ".join(f"{r['task']} {r['arm']} from {r['warm_from'] or 'scratch'} "
                                          f"({r['passed_before_update']}/{r['n']})" for r in early) + ".", ""]
    out += ["## Takes", "",
           "| take | target | motion scale | motion's wheel | take's wheel | tries | task |",
           "|---|---|---|---|---|---|---|"]
    for t in res["takes"]:
        a = t["attempts"][-1]
        out.append(f"| {t['label']} | {t['target_deg']:+g} | {a['scale']:.4f} | {a['motion_wheel_deg']:+.2f} | "
                   f"{t['take_wheel_deg']:+.2f} | {len(t['attempts'])} | "
                   f"{t['task'] or 'refused: ' + (t['refused'] or '')} |")
    out += ["", "## Sanity checks (the same gate)", "",
            "| task | target | take replayed open loop | zero-motion plan | skill kept (the gate allows "
            f"{res['wheel_tol_deg']:g} deg) |", "|---|---|---|---|---|"]
    for name, t in res["tasks"].items():
        s, k = t["sanity"], t.get("skill") or {}
        ol = "approved" if s["open_loop"]["approved"] else "rejected: " + "; ".join(s["open_loop"]["reasons"])
        zm = "approved" if s["zero_motion"]["approved"] else "rejected"
        turn = k.get("final_wheel_deg", math.nan)
        kept = (("approved" if k.get("approved") else "not approved")
                + f" (seed {k.get('best_seed')}, its plan turns the wheel {turn:+.1f} deg)" if k else "-")
        out.append(f"| {name} | {t['target_deg']:+.1f} | {ol} | {zm} | {kept} |")
    out += ["", "## Compositions (twin.skills.compose, then the gate)", "",
            "| parts | expected | outcome | reason |", "|---|---|---|---|"]
    for c in res["compositions"]:
        out.append(f"| {' + '.join(c['parts'])} | {c['expected']} | {c['outcome']} | {c.get('reason') or '-'} |")
    return "\n".join(out) + "\n"


def main(args: argparse.Namespace) -> int:
    t_start = time.perf_counter()
    out = Path(args.out)
    smoke = args.smoke
    budget = args.budget or (SMOKE_BUDGET_STEPS if smoke else BUDGET_STEPS)
    seeds = args.seeds or ([0, 1] if smoke else [0, 1, 2, 3, 4])
    tries = args.take_tries if args.take_tries is not None else (1 if smoke else 3)
    targets = [t for t in (SMOKE_TARGETS_DEG if smoke else TARGETS_DEG) if not args.only or label(t) in args.only]
    if args.only and len(targets) != len(args.only):
        known = ", ".join(label(t) for t in TARGETS_DEG)
        print(f"multitask: --only {' '.join(args.only)}: the targets are {known}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    takes_dir = out / "takes"
    takes_dir.mkdir(exist_ok=True)
    library = SkillLibrary(out / "skills")
    for old in library.names():
        library.delete(old)        # a rerun into the same folder starts from an empty library
    base = {"left": load_csv(DEMOS / "steer_left_30.csv"), "right": load_csv(DEMOS / "steer_right_30.csv")}
    robot = robot_config.load(str(robot_config.DEFAULT_ROBOT))
    verifier = PlanVerifier(robot, load_task(TEMPLATE), bhr_world.BHRConfig())
    git = git_commit()
    provenance = {**git, "experiment": "experiments.multitask", "host": os.uname().nodename}
    cfg0 = load_config("exp2").replace(seeds=list(seeds), episodes=max(1, budget // 200))
    res = {"experiment": "multitask", **git, "host": os.uname().nodename,
           "command": " ".join(["python -m experiments.multitask", *sys.argv[1:]]),
           "smoke": smoke, "budget_steps": budget, "seeds": list(seeds), "check_every_steps": CHECK_EVERY_STEPS,
           "take_tries": tries, "template": TEMPLATE, "config": "exp2", "episodes": cfg0.episodes,
           "learning_starts": cfg0.learning_starts,
           "wheel_tol_deg": success_criteria(load_task(TEMPLATE))["wheel_tol_deg"],
           "cpus": os.cpu_count(), "load_avg_at_start": list(os.getloadavg()),
           "takes": [], "tasks": {}, "rows": [], "compositions": []}
    with tempfile.TemporaryDirectory(prefix="tsc-multitask-") as tmp:
        work = Path(tmp)
        # 1. takes through the shelf path, and what each teaches
        tasks, takes = {}, {}
        for target in targets:
            side = "left" if target > 0 else "right"
            take, rec, task = take_one(target, base[side], f"take_{label(target)}", takes_dir, work,
                                       args.shelf_seed, tries)
            res["takes"].append(rec)
            if task is None:
                print(f"multitask: take {rec['label']} refused: {rec['refused']}", flush=True)
                continue
            if task.name in tasks:
                print(f"multitask: take {rec['label']} teaches {task.name} again; kept the first", flush=True)
                continue
            tasks[task.name], takes[task.name] = task, take
            print(f"multitask: take {rec['label']} teaches {task.name} (wheel {task.target['wheel_deg']:+.1f} deg)",
                  flush=True)
        if not args.no_control:
            _, rec, _ = take_one(0.0, base["left"], "take_control_still", takes_dir, work, args.shelf_seed, 1,
                              bisect=False, scale=CONTROL_SCALE)
            rec["expected"] = "refused"
            res["takes"].append(rec)
            said = f"refused: {rec['refused']}" if rec["refused"] else f"NOT refused: it teaches {rec['task']}"
            print(f"multitask: control take: {said}", flush=True)
        wheel = {n: float(t.target["wheel_deg"]) for n, t in tasks.items()}
        # 2. training: scratch arms first (the warm arms start from the scratch-TSC policies)
        results: dict[str, dict[str, dict]] = {n: {} for n in tasks}
        for name, task in tasks.items():
            cfg = cfg0.replace(task=task.to_json())
            ref = tsc.SkillRef(name=task.name, wheel_target_deg=wheel[name], template=TEMPLATE)
            res["tasks"][name] = {"target_deg": wheel[name], "take": takes[name].name,
                                  "sanity": sanity_checks(cfg, takes[name], ref, verifier, robot), "arms": {}}
            s = res["tasks"][name]["sanity"]
            print(f"multitask: {name}: the take open loop {'passes' if s['open_loop']['approved'] else 'FAILS'} the "
                  f"gate, a zero-motion plan {'PASSES' if s['zero_motion']['approved'] else 'fails'}", flush=True)
            for arm in ("tsc/scratch", "vanilla/scratch"):
                if arm not in args.arms:
                    continue
                r = train_arm(cfg, task, takes[name], arm.split("/")[0], None, budget, verifier, robot)
                results[name][arm] = arm_row(name, arm, "", r)
                print(f"multitask: {name} {arm}: {results[name][arm]['successes']}/{len(seeds)} passed at steps "
                      f"{r['passed_at_step']} ({r['wall_s']:.0f} s)", flush=True)
                if arm == "tsc/scratch":
                    res["tasks"][name]["skill"] = keep_skill(library, task, takes[name], r, work, verifier, provenance)
                del r
        have = {n for n in tasks if n in library.names() and library.get(n).path("policy").exists()}
        for name, task in tasks.items():
            cfg = cfg0.replace(task=task.to_json())
            src = nearest_other(name, wheel, have)
            for arm in ("tsc/warm", "vanilla/warm"):
                if arm not in args.arms:
                    continue
                if src is None:
                    print(f"multitask: {name} {arm}: no other task to start from; skipped", flush=True)
                    continue
                r = train_arm(cfg, task, takes[name], arm.split("/")[0], library.get(src).path("policy"), budget,
                              verifier, robot)
                results[name][arm] = arm_row(name, arm, src, r)
                print(f"multitask: {name} {arm} (from {src}): {results[name][arm]['successes']}/{len(seeds)} passed "
                      f"at steps {r['passed_at_step']} ({r['wall_s']:.0f} s)", flush=True)
                del r
        for name in tasks:
            for arm in ARMS:
                if arm in results[name]:
                    res["tasks"][name]["arms"][arm] = results[name][arm]
                    res["rows"].append(results[name][arm])
    # 3. compositions of the +30 and -30 skills (the skills of the takes made for those targets)
    by_target = {rec["target_deg"]: rec["task"] for rec in res["takes"] if rec["task"] in tasks}
    left, right = by_target.get(30), by_target.get(-30)
    if left:
        res["compositions"].append(try_compose(library, [left, f"{BACK}{left}"], verifier, "approved"))
    if left and right:
        res["compositions"].append(try_compose(library, [left, right], verifier, "refused"))
    if not (left and right):
        print("multitask: compositions need the +30 and -30 skills; not all of them taught here", flush=True)
    res["wall_s"] = time.perf_counter() - t_start
    res["load_avg_at_end"] = list(os.getloadavg())
    (out / "results.json").write_text(json.dumps(res, indent=1, default=float))
    (out / "README.md").write_text(readme(res))
    print(table(res["rows"]))
    print(f"multitask: {res['wall_s']:.0f} s; results in {out / 'results.json'}, table in {out / 'README.md'}",
          flush=True)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments.multitask", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(OUT_DIR), help="results folder (default %(default)s)")
    ap.add_argument("--budget", type=int, default=0,
                    help=f"env steps per seed and arm (default {BUDGET_STEPS}; --smoke {SMOKE_BUDGET_STEPS})")
    ap.add_argument("--seeds", type=int, nargs="+", help="the seeds (default 0 1 2 3 4; --smoke 0 1)")
    ap.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS), metavar="ARM",
                    help=f"which arms to train ({', '.join(ARMS)}; default all); a warm arm needs tsc/scratch")
    ap.add_argument("--only", nargs="+", metavar="TASK",
                    help=f"these targets only, by name ({', '.join(label(t) for t in TARGETS_DEG)})")
    ap.add_argument("--take-tries", type=int, default=None,
                    help=f"takes per target while one lands more than {TAKE_TOL_DEG} deg off (default 3; --smoke 1)")
    ap.add_argument("--shelf-seed", type=int, default=0, help="the shelf emulator's seed (default 0)")
    ap.add_argument("--no-control", action="store_true", help="leave out the control take (which must be refused)")
    ap.add_argument("--smoke", action="store_true",
                    help=f"the machinery in about a minute: targets {SMOKE_TARGETS_DEG}, budget {SMOKE_BUDGET_STEPS}, "
                         "seeds 0 1, one take per target")
    return ap


if __name__ == "__main__":
    # SIGTERM unwinds like Ctrl-C, so the takes' emulator and shelf service are stopped by their finally
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    sys.exit(main(build_parser().parse_args()))
