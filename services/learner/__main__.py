"""Learner service: a demonstration arrives on tsc/demo/*, a learner trains on it, a plan goes out
(DDPG+TSC by default; --algo, --tsc and --demo-learning pick another).

    python -m services.learner                          # wait for demos, one plan per demo
    python -m services.learner --once --budget-steps 4000 --remote-sim

Each take defines its task (twin.teach: the wheel angle its arms reached in the twin, the rest from
--template; --task-from config trains the config's --task instead). A take that teaches nothing is
refused with the reason and kept in <skills>/_refused/. Training (exp2 config) starts from the kept
skill nearest in target, publishes tsc/learner/step (decimated) and tsc/learner/episode, and stops
once a seed's noise-free plan passes the twin's own gate (checked every --check-every-steps), or at
the budget. That plan goes out as tsc.Trajectory on tsc/plan/candidate, carrying its SkillRef, saved
to recordings/plans/<name>.plan.pb and kept with the skill in --skills (recordings/skills/<task>/).
tsc/skill/request (list, show, perform, delete) serves the library: `tsc perform NAME` re-verifies
and plays a kept skill, several names one composed motion. The chatter an actor can learn (its action flipping every step) is
taken out first (twin.trajectory.smooth_chatter, a zero-phase [1, 2, 1]/4 pass; --raw-plan skips
it), and the plan is stretched in time, where it must be, until the
set-points the drives will play keep the robot config's velocity and acceleration limits
(twin.trajectory.stretch_for_limits; --robot names the config, the one the twin's gate checks).
A demonstration that does not load is counted, logged and skipped; the service keeps waiting.

Before training it rolls out the untrained actors the same way, so every plan comes with the
evidence that training happened and helped: `<run-dir>/<demo>/summary.json` (DDPG updates per
agent, untrained and trained returns, the chosen seed), the same figures in the "plan published"
line, and `updates` on every tsc/learner/episode.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import math
import os
import queue
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.bus import Bus, add_bus_args, config_from_args, setup_logging
from learning.config import LearnerConfig, add_config_args, config_from_args as learner_config
from learning.from_demo import demo_transitions
from learning.plan import (GateCheck, best_agent, keep_drive_limits, plan_message, plan_timing, rollout_path,
                           take_rollout)
from learning.train import EpisodeRecord, Trainer, agent_specs, make_env
from twin import bhr as bhr_world
from twin.demo import Demo, load as load_demo
from twin.envs import _config
from twin import robot_config
from twin.paths import RECORDINGS_DIR
from twin.plan_check import plan_digest
from twin.plan_verifier import PlanVerifier
from twin.skills import SKILL_DIR, Skill, SkillError, SkillLibrary, compose
from twin.task import load_task
from twin.teach import TakeRefused, task_from_demo

PLAN_DIR = RECORDINGS_DIR / "plans"
RUN_DIR = RECORDINGS_DIR / "runs" / "learner"
PLAN_SUFFIX = ".plan.pb"
# The one default training budget (env steps per agent per demonstration): a few minutes on 2 cores.
# `make up` passes BUDGET through the environment; the launcher sets no default of its own.
DEFAULT_BUDGET_STEPS = 20000


def demo_from_message(msg: tsc.Demonstration) -> Demo:
    """The demo itself, or the file it was saved to when the message only carries the path."""
    if not msg.samples and msg.path:
        return load_demo(msg.path)
    return Demo.from_proto(msg)


def safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name) or "demo"


def save_plan(traj: tsc.Trajectory, plan_dir: Path) -> Path:
    plan_dir.mkdir(parents=True, exist_ok=True)
    path = plan_dir / f"{safe_name(traj.name)}{PLAN_SUFFIX}"
    traj.path = str(path)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(traj.SerializeToString())
    tmp.replace(path)
    return path


def provenance(cfg: LearnerConfig, seeds: list[int]) -> dict:
    """What made a skill: the commit, the whole config, the seeds (skill.json's provenance)."""
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=Path(__file__).resolve().parent, text=True,
                                capture_output=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return {"commit": commit or "unknown", "config": cfg.to_dict(), "seeds": seeds, "host": os.uname().nodename}


def train_on_demo(bus: Bus, cfg: LearnerConfig, robot: robot_config.RobotConfig, demo: Demo, demo_path: Path,
                  args, library: SkillLibrary | None = None, demo_msg: tsc.Demonstration | None = None,
                  arrived: float | None = None) -> tsc.Trajectory | None:
    """One demonstration to one plan. With a library (the default), the take defines the task
    (twin.teach.task_from_demo), training starts from the nearest kept skill and stops once a
    noise-free rollout passes the twin's gate, and the result is kept as a skill; a take that
    defines no task raises TakeRefused."""
    arrived = arrived or time.perf_counter()
    run = f"learner-{safe_name(demo.name)}"
    run_dir = Path(args.run_dir) / safe_name(demo.name)
    run_dir.mkdir(parents=True, exist_ok=True)
    template = load_task(args.template)
    task, ref = None, None
    if library is not None:
        task, ref = taught(demo, demo_msg, template, args.template)
        # the task travels as its JSON, to a sim on another host too (twin.task.load_task)
        cfg = cfg.replace(task=task.to_json())
    # The envs get the Demo itself (a remote sim with the reset request); cfg.demo names the copy on
    # disk for the checkpoint's record of what this run trained on.
    cfg = cfg.replace(demo=str(demo_path))
    if args.budget_steps:
        steps_per_episode = cfg.max_episode_steps or 200
        cfg = cfg.replace(episodes=max(1, math.ceil(args.budget_steps / steps_per_episode)))
    specs = agent_specs(cfg, variants=("tsc",))
    envs = [make_env(cfg, True, bus if args.remote_sim else None, demo) for _ in specs]
    step_pub, ep_pub = bus.publisher(topics.LEARNER_STEP), bus.publisher(topics.LEARNER_EPISODE)
    t0 = [time.perf_counter(), 0]

    def on_step(agent: int, step: int, reward: float, terms: dict, closs: float, aloss: float) -> None:
        now = time.perf_counter()
        sps = (step - t0[1]) / max(now - t0[0], 1e-9)
        t0[:] = [now, step]
        msg = tsc.LearnerStep(run=run, agent=agent, global_step=step, episode=int(trainer.episode[agent]),
                              reward=reward, critic_loss=closs, actor_loss=aloss, steps_per_s=sps,
                              variant=specs[agent].label, seed=specs[agent].seed)
        msg.reward_terms.update({k: float(v) for k, v in terms.items()})
        step_pub.put(msg)

    def on_episode(rec: EpisodeRecord) -> None:
        # NaN, not 0, where the env has no such figure: 0 m would read as palms exactly on the grips
        msg = tsc.LearnerEpisode(run=run, agent=rec.agent, episode=rec.episode, episode_return=rec.episode_return,
                                 steps=rec.steps, wall_s=rec.wall_s,
                                 final_wheel_deg=rec.final_info.get("wheel_deg", math.nan),
                                 final_palm_dist_m=rec.final_info.get("palm_dist_m", math.nan),
                                 updates=int(trainer.updates[rec.agent]),
                                 variant=specs[rec.agent].label, seed=specs[rec.agent].seed)
        msg.reward_terms.update(rec.reward_terms)
        ep_pub.put(msg)

    demos = None
    if cfg.demo_learning:    # from_demo.py: the demo that arrived, played through a local twin like the agents'
        demos = [demo_transitions(make_env(cfg, True, None, demo), demo, seed=20_000_000 + s.seed) for s in specs]
    trainer = Trainer(cfg, specs, envs, on_step=on_step, on_episode=on_episode, step_every=args.step_every,
                      demos=demos)
    # The untrained actors (the weights every seed starts from), rolled out before any checkpoint is
    # loaded: the baseline the plan must beat. Rollouts reset the envs with their own seeds and touch
    # no learning state, so training afterwards is what it would be without them.
    untrained = trainer.evaluate()
    ckpt = run_dir / "checkpoint.pt"
    warm = None
    if args.resume and ckpt.exists():
        trainer.load(ckpt)
        print(f"learner: resumed {ckpt} at episode {trainer.episode.tolist()}", flush=True)
    elif library is not None and args.warm_start:
        warm = library.nearest(ref.wheel_target_deg, ref.template)    # the same task taught again: itself
        if warm is not None:
            try:
                trainer.warm_start(warm.path("policy"))
                print(f"learner: warm start from skill {warm.name} (target {warm.wheel_target_deg:+.1f} deg)", flush=True)
            except (ValueError, OSError, RuntimeError) as e:
                bus.log(logging.WARNING, f"warm start from skill {warm.name} refused ({e}); training from scratch")
                warm = None
    check = None
    if library is not None and args.check_every_steps > 0:
        # The acceptance training stops on: the twin's own gate, on each seed's noise-free plan.
        verifier = PlanVerifier(robot, template, _config(bhr_world.BHRConfig, template.world_config))
        check = GateCheck(trainer, [make_env(cfg, False, None, demo) for _ in specs], verifier, robot,
                          safe_name(demo.name), ref, smooth=not args.raw_plan)
    print(f"learner: training on demo {demo.name!r}: {len(specs)} agent(s), at most {cfg.episodes} episodes, "
          f"env {cfg.env_id} task {task.name if task else cfg.task or '-'}"
          f"{f', stopping once a plan passes the twin (checked every {args.check_every_steps} steps)' if check else ''}",
          flush=True)
    trainer.run(progress=args.progress, checkpoint=ckpt, checkpoint_every_s=args.checkpoint_every_s,
                should_stop=bus.shutdown.is_set, max_steps=args.budget_steps, progress_every_s=args.progress_every_s,
                accept=check, accept_every_steps=args.check_every_steps if check else 0)
    if bus.shutdown.is_set():
        print(f"learner: interrupted; checkpoint in {ckpt} (--resume continues)", flush=True)
        return None
    passed = check.best_passing() if check is not None else None
    time_to_skill = (time.perf_counter() - arrived) if passed is not None else math.nan
    period, start = plan_timing(envs[0])
    if passed is not None:
        best, rollouts = passed, check.rollouts
        traj = check.plans[best]
        print(f"learner: seed {specs[best].seed} passed the twin's gate after {int(trainer.total_steps[best])} steps "
              f"({time_to_skill:.1f} s since the take arrived)", flush=True)
    else:
        rollouts = trainer.evaluate()
        best = best_agent(rollouts)
        traj = plan_message(rollouts[best], f"{safe_name(demo.name)}", f"{run}:seed{specs[best].seed}", period,
                            start, smooth=not args.raw_plan)
        if ref is not None:
            traj.skill.CopyFrom(ref)
        if check is not None:
            why = "; ".join(check.verdicts.get(best, tsc.PlanVerdict()).reasons) or "no check ran"
            bus.log(logging.ERROR, f"{task.name}: no seed passed the twin's gate within {args.budget_steps} steps; "
                                   f"the best seed's plan goes to the twin anyway, which will say why ({why})")
    if len(traj.points) == 0:
        bus.log(logging.ERROR, f"env {cfg.env_id} reported no joints_rad; no plan for {demo.name}")
        return None
    # the smoothing's mark, before the stretch changes the times (it never changes the positions)
    raw = rollout_path(rollouts[best], start)
    smoothed_deg = float(np.degrees(np.abs(np.array([p.positions_rad for p in traj.points]) - raw).max()))
    stretch = traj.period_s / period if passed is not None else keep_drive_limits(traj, robot)
    path = save_plan(traj, Path(args.plan_dir))
    final = rollouts[best]["final"]
    summary = {"demo": demo.name, "run": run, "plan": str(path), "plan_points": len(traj.points),
               "plan_period_s": traj.period_s, "plan_stretch": stretch, "plan_smoothed_max_deg": smoothed_deg,
               "episodes": trainer.episode.tolist(), "env_steps": trainer.total_steps.tolist(),
               "updates": trainer.updates.tolist(), "seeds": [s.seed for s in specs],
               "best_agent": best, "best_seed": specs[best].seed,
               "untrained_return": [r["return"] for r in untrained],
               "trained_return": [r["return"] for r in rollouts],
               "plan_return": rollouts[best]["return"], "untrained_plan_return": untrained[best]["return"],
               "final": final, "untrained_final": untrained[best]["final"], "wall_s": trainer.wall_s,
               "task": task.name if task else cfg.task, "passed_gate": passed is not None,
               "passed_at_step": trainer.passed_at_step.tolist(), "time_to_skill_s": time_to_skill,
               "gate_checks": check.checks if check else 0, "gate_check_s": check.check_s if check else 0.0,
               "warm_start_from": warm.name if warm else ""}
    tmp = run_dir / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=1))
    tmp.replace(run_dir / "summary.json")
    if library is not None:
        policy = run_dir / "policy.pt"
        trainer.save_policy(policy, best)
        skill = Skill(name=task.name, folder=library.root, origin=ref.origin, wheel_target_deg=ref.wheel_target_deg,
                      template=ref.template, verdict="not verified yet", time_to_skill_s=time_to_skill,
                      training={k: summary[k] for k in ("env_steps", "episodes", "updates", "passed_gate",
                                                        "passed_at_step", "time_to_skill_s", "wall_s",
                                                        "warm_start_from", "best_seed", "plan_return")},
                      provenance=provenance(cfg, [s.seed for s in specs]))
        skill.plan_sha256 = plan_digest(traj)
        library.save(skill, task.to_json(), demo_msg or demo.to_proto(), traj, summary, policy)
        print(f"learner: skill {task.name} kept in {skill.folder}", flush=True)
    bus.publisher(topics.PLAN_CANDIDATE).put(traj)
    tempo = f", stretched x{stretch:.3f} to keep the drives' limits" if stretch != 1.0 else ""
    shape = "raw rollout" if args.raw_plan else f"smoothed, at most {smoothed_deg:.2f} deg off the rollout"
    print(f"learner: plan published {traj.name} ({len(traj.points)} points, {shape}, {traj.period_s:g} s apart{tempo}, seed "
          f"{specs[best].seed}, return {rollouts[best]['return']:.2f} (untrained {untrained[best]['return']:.2f}), "
          f"{int(trainer.updates[best])} updates, wheel {final.get('wheel_deg', float('nan')):.1f} deg, "
          f"palms {final.get('palm_dist_m', float('nan')):.3f} m) -> {path}", flush=True)
    return traj


def taught(demo: Demo, demo_msg: tsc.Demonstration | None, template, template_arg: str) -> tuple:
    """The task a take teaches and the SkillRef its plans carry (the template as the user named it:
    the twin loads it by that name, or that path); TakeRefused when it teaches none (the caller keeps
    the take and says why)."""
    task = task_from_demo(demo, template)
    ref = tsc.SkillRef(name=task.name, origin=f"take:{demo.name} {demo_sha(demo_msg)[:12]}",
                       wheel_target_deg=float(task.target["wheel_deg"]), template=str(template_arg))
    print(f"learner: take {demo.name!r} teaches {task.name}: the wheel {task.target['wheel_deg']:+.1f} deg "
          f"in the twin (template {template.name})", flush=True)
    return task, ref


def plan_from_take(bus: Bus, cfg: LearnerConfig, robot: robot_config.RobotConfig, demo: Demo, args,
                   library: SkillLibrary, demo_msg: tsc.Demonstration | None, arrived: float) -> tsc.Trajectory:
    """--plan-from take: no training; the take itself, played open loop in the twin
    (learning.plan.take_rollout), is the plan and the skill. The trivial planner every learned plan
    is measured against, and a lab that needs a motion now."""
    template = load_task(args.template)
    task, ref = taught(demo, demo_msg, template, args.template)
    cfg = cfg.replace(task=task.to_json())
    env = make_env(cfg, False, None, demo)
    rollout = take_rollout(env, demo)
    period, start = plan_timing(env)
    traj = plan_message(rollout, safe_name(demo.name), f"take:{demo.name}", period, start, smooth=not args.raw_plan)
    traj.skill.CopyFrom(ref)
    stretch = keep_drive_limits(traj, robot)
    path = save_plan(traj, Path(args.plan_dir))
    elapsed = time.perf_counter() - arrived
    summary = {"demo": demo.name, "plan": str(path), "plan_points": len(traj.points), "plan_stretch": stretch,
               "plan_from": "take", "final": rollout["final"], "task": task.name, "time_to_skill_s": elapsed}
    skill = Skill(name=task.name, folder=library.root, origin=ref.origin, wheel_target_deg=ref.wheel_target_deg,
                  template=ref.template, verdict="not verified yet", time_to_skill_s=elapsed,
                  training={"plan_from": "take"}, provenance=provenance(cfg, []), plan_sha256=plan_digest(traj))
    library.save(skill, task.to_json(), demo_msg or demo.to_proto(), traj, summary)
    print(f"learner: skill {task.name} kept in {skill.folder} (the take as its plan, no training)", flush=True)
    bus.publisher(topics.PLAN_CANDIDATE).put(traj)
    print(f"learner: plan published {traj.name} ({len(traj.points)} points, the take played open loop, "
          f"{traj.period_s:g} s apart, wheel {rollout['final'].get('wheel_deg', float('nan')):.1f} deg) -> {path}",
          flush=True)
    return traj


def demo_sha(msg: tsc.Demonstration | None) -> str:
    return hashlib.sha256(msg.SerializeToString(deterministic=True)).hexdigest() if msg is not None else ""


class SkillDesk:
    """tsc/skill/request: list, show, perform and delete the library's skills while the learner runs.

    PERFORM sends the skill's plan (or several skills composed into one, twin.skills.compose) as a
    new candidate with a fresh request id, so the twin verifies it again through the same gate and
    the drives play it only on that verdict; the reply waits for the verdict and carries it. Every
    verdict on a skill's plan is kept in its folder. Requests that name no skill, or a composition
    that does not join, are answered with the reason; nothing is sent."""

    def __init__(self, bus: Bus, library: SkillLibrary):
        self.bus, self.library = bus, library
        self.candidates = bus.publisher(topics.PLAN_CANDIDATE)
        self._lock = threading.Lock()
        self._waiting: dict[str, tuple[threading.Event, list]] = {}
        self.counters = {"requests": 0, "performed": 0, "refused": 0}

    def on_verdict(self, v: tsc.PlanVerdict, meta) -> None:
        with self._lock:
            w = self._waiting.get(v.plan_sha256)
        if w is not None:
            w[1].append(v)
            w[0].set()
        name = v.skill.name
        if name and not v.skill.parts and name in self.library.names():
            try:
                self.library.set_verdict(name, v)
            except SkillError as e:
                self.bus.log(logging.WARNING, f"skill {name}: verdict not kept ({e})")

    def handle(self, req: tsc.SkillRequest) -> tsc.SkillReply:
        self.counters["requests"] += 1
        try:
            if req.command == tsc.SkillRequest.LIST:
                skills, bad = self.library.skills()
                return tsc.SkillReply(ok=True, message="; ".join(bad) or f"{len(skills)} skill(s) in {self.library.root}",
                                      skills=[s.info() for s in skills])
            if not req.names:
                raise SkillError("name a skill")
            if req.command == tsc.SkillRequest.SHOW:
                return tsc.SkillReply(ok=True, skills=[self.library.get(n).info() for n in req.names])
            if req.command == tsc.SkillRequest.DELETE:
                gone = [str(self.library.delete(n)) for n in req.names]
                self.bus.log(logging.INFO, f"skills deleted: {', '.join(gone)}")
                return tsc.SkillReply(ok=True, message=f"deleted {', '.join(gone)}")
            if req.command == tsc.SkillRequest.PERFORM:
                return self.perform(list(req.names), req.wait_s or 5.0)
            raise SkillError(f"unknown command {req.command}")
        except SkillError as e:
            self.counters["refused"] += 1
            self.bus.log(logging.WARNING, f"skill request refused: {e}")
            return tsc.SkillReply(ok=False, message=str(e))

    def perform(self, names: list[str], wait_s: float) -> tsc.SkillReply:
        traj = compose(self.library, names)
        digest = plan_digest(traj)
        done = (threading.Event(), [])
        with self._lock:
            self._waiting[digest] = done
        try:
            self.candidates.put(traj)
            self.bus.log(logging.INFO, f"perform {traj.skill.name} ({digest[:12]}, {len(traj.points)} points): "
                                       "sent to the twin")
            if not done[0].wait(wait_s):
                self.counters["refused"] += 1
                return tsc.SkillReply(ok=False, plan_sha256=digest,
                                      message=f"no verdict from the twin within {wait_s:g} s: is the sim running?")
        finally:
            with self._lock:
                self._waiting.pop(digest, None)
        v = done[1][0]
        if not v.approved:
            self.counters["refused"] += 1
            return tsc.SkillReply(ok=False, plan_sha256=digest, verdict=v,
                                  message=f"the twin rejected {traj.skill.name}; it will not play: " + "; ".join(v.reasons))
        self.counters["performed"] += 1
        return tsc.SkillReply(ok=True, plan_sha256=digest, verdict=v,
                              message=f"{traj.skill.name} approved by the twin ({v.verify_s * 1000:.0f} ms); "
                                      "the drives play it")


def main(args: argparse.Namespace) -> int:
    setup_logging("learner", args.verbose)
    cfg = learner_config(args, seeds=args.seeds or [0])
    try:
        robot = robot_config.load(args.robot)
    except (OSError, ValueError) as e:
        print(f"learner: robot config {args.robot}: {e}", file=sys.stderr)
        return 2
    try:
        load_task(args.template)
    except ValueError as e:
        print(f"learner: --template {args.template}: {e}", file=sys.stderr)
        return 2
    demos: queue.Queue[tuple[tsc.Demonstration, float]] = queue.Queue()
    # --task-from demo (the default): each take defines its task and is kept as a skill
    library = SkillLibrary(args.skills) if args.task_from == "demo" else None
    with Bus.open("learner", config_from_args(args)) as bus:
        bus.install_signal_handlers()
        rejected = 0

        def on_demo(msg: tsc.Demonstration, meta) -> None:
            demos.put((msg, time.perf_counter()))

        bus.subscribe(topics.DEMO, on_demo)
        if library is not None:
            desk = SkillDesk(bus, library)
            bus.subscribe(topics.PLAN_VERDICT, desk.on_verdict)
            bus.serve(topics.SKILL_REQUEST, desk.handle)
        if args.demo_file:
            demos.put((load_demo(args.demo_file).to_proto(str(args.demo_file)), time.perf_counter()))
        print("learner: waiting for demonstrations", flush=True)
        while not bus.shutdown.is_set():
            try:
                msg, arrived = demos.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                demo = demo_from_message(msg)
            except (ValueError, OSError) as e:
                rejected += 1
                bus.log(logging.WARNING, f"rejected demonstration {msg.name!r}: {e} ({rejected} rejected so far)")
                continue
            demo_path = Path(msg.path) if msg.path and Path(msg.path).exists() else None
            if demo_path is None:
                demo_path = demo.save(Path(args.run_dir) / safe_name(demo.name) / f"{safe_name(demo.name)}.demo.pb")
            try:
                if args.plan_from == "take" and library is not None:
                    traj = plan_from_take(bus, cfg, robot, demo, args, library, msg, arrived)
                else:
                    traj = train_on_demo(bus, cfg, robot, demo, demo_path, args, library, msg, arrived)
            except TakeRefused as e:   # the take teaches no task: kept, with the reason, and nothing trained
                rejected += 1
                kept = library.keep_refused(msg if msg.samples else demo.to_proto(str(demo_path)), str(e))
                bus.log(logging.WARNING, f"{e}; the take is kept in {kept} ({rejected} rejected so far)")
                continue
            except Exception as e:  # a demo the env refuses must not end the service
                rejected += 1
                logging.getLogger("tsc.learner").exception("training on %s failed", demo.name)
                bus.log(logging.ERROR, f"training on demonstration {demo.name!r} failed: {type(e).__name__}: {e} "
                                       f"({rejected} rejected so far)")
                continue
            if traj is not None and args.once:
                break
            if not bus.shutdown.is_set():
                print("learner: waiting for demonstrations", flush=True)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m services.learner", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--budget-steps", type=int, default=int(os.environ.get("BUDGET") or DEFAULT_BUDGET_STEPS),
                    help="env steps per agent for each demonstration (env BUDGET; default %(default)s, a few "
                         "minutes on 2 cores); episodes = budget / steps per episode")
    ap.add_argument("--remote-sim", action="store_true",
                    help="step the sim service over the bus (tsc/sim/reset, tsc/sim/step) instead of an in-process env")
    ap.add_argument("--once", action="store_true", help="exit after the first plan is published")
    ap.add_argument("--resume", action="store_true",
                    help="continue from the run's checkpoint.pt when the same demo arrives again")
    ap.add_argument("--demo-file", metavar="PATH", help="also train on this .demo.pb at start-up")
    ap.add_argument("--robot", default=str(robot_config.DEFAULT_ROBOT),
                    help="robot config whose velocity and acceleration limits the plan's tempo keeps "
                         "(default %(default)s; the sim's --robot, which the twin's gate checks)")
    ap.add_argument("--raw-plan", action="store_true",
                    help="publish the rollout as it is, without taking the chatter out (twin.trajectory.smooth_chatter); "
                         "still stretched to the drives' limits")
    ap.add_argument("--task-from", choices=("demo", "config"), default="demo",
                    help="demo: each take defines its task (twin.teach: the wheel angle it reached in the twin, "
                         "the rest from --template), training stops once the twin's gate passes, and the result "
                         "is kept as a skill in --skills; config: train the config's --task whatever the take "
                         "did, to the full budget, and keep nothing (the paper's fixed task) (default %(default)s)")
    ap.add_argument("--plan-from", choices=("policy", "take"), default="policy",
                    help="policy: train, and the best seed's noise-free rollout is the plan; take: no training, "
                         "the take played open loop in the twin is the plan (the trivial baseline; with "
                         "--task-from demo only) (default %(default)s)")
    ap.add_argument("--template", default="steer_left_30",
                    help="the task a take's task takes its rewards, TSC settings, tolerances and episode from "
                         "(default %(default)s)")
    ap.add_argument("--skills", default=str(SKILL_DIR),
                    help="the skill library: one folder per taught skill (default %(default)s)")
    ap.add_argument("--warm-start", action=argparse.BooleanOptionalAction, default=True,
                    help="start a new task from the kept skill nearest in target (default on)")
    ap.add_argument("--check-every-steps", type=int, default=400, metavar="N",
                    help="every N env steps, each seed's noise-free plan goes through the twin's gate; training "
                         "stops at the first that passes (0: train to the budget) (default %(default)s)")
    ap.add_argument("--plan-dir", default=str(PLAN_DIR), help="where plans are saved (default %(default)s)")
    ap.add_argument("--run-dir", default=str(RUN_DIR), help="checkpoints and demo copies (default %(default)s)")
    ap.add_argument("--step-every", type=int, default=20, help="publish tsc/learner/step every N env steps")
    ap.add_argument("--checkpoint-every-s", type=float, default=30.0, help="seconds between checkpoints")
    ap.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True,
                    help="progress bar with episode, return and steps/s (default on); into a pipe or file, "
                         "a plain line every --progress-every-s")
    ap.add_argument("--progress-every-s", type=float, default=10.0,
                    help="seconds between progress lines when not on a terminal (default %(default)s)")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    add_config_args(ap, default_config="exp2")
    add_bus_args(ap)
    return ap


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
