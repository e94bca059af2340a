"""The skill library (issue #29, point 2): what each demonstration taught, kept in a folder of its own.

    recordings/skills/
      steer_right_15/            one skill: copy the folder to another lab and it is the same skill
        skill.json               name, origin, target, verdict, training figures, provenance
        task.json                the task (load_task reads it: `--task recordings/skills/x/task.json`)
        demo.demo.pb             the take that taught it, with the shelf's calibration and filter
        plan.pb                  the plan (tsc.Trajectory, with its SkillRef)
        verdict.pb               the twin's last verdict on the plan (tsc.PlanVerdict)
        policy.pt                the trained actor and critic of the best seed (the warm start of the next)
        summary.json             the training run's figures (learner service)
      _refused/<take>/           takes that taught nothing: the take, and refusal.txt saying why

Everything here reads offline, without a bus or torch: `tsc skills` lists and shows a library.
A skill's plan carries a SkillRef (schemas/proto/tsc.proto) everywhere it goes: the twin verifies it
against the skill's target, the actuator plays it under that name, the recording says which skill
each play was. `compose` joins several skills' plans into one motion the twin verifies as one plan;
`back:NAME` is NAME's plan played backwards, the way home from where NAME ends.
"""
from __future__ import annotations

import json
import math
import re
import shutil
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from schemas.gen import tsc_pb2 as tsc
from twin.paths import RECORDINGS_DIR

SKILL_DIR = RECORDINGS_DIR / "skills"
REFUSED = "_refused"
BACK = "back:"                 # `back:NAME`: NAME's plan reversed in time
# Where one skill's plan ends and the next begins, every joint must agree this closely: the drives
# play a composition without the ramp they get between plays, so a jump here is a jump of the arm.
JOIN_TOL_DEG = 0.5
FILES = {"skill": "skill.json", "task": "task.json", "demo": "demo.demo.pb", "plan": "plan.pb",
         "verdict": "verdict.pb", "policy": "policy.pt", "summary": "summary.json"}


class SkillError(ValueError):
    """A skill that is not there, a folder that does not read, a composition that does not join."""


def safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name) or "skill"


@dataclass
class Skill:
    """One skill folder, as read from skill.json (the files beside it are read on demand)."""
    name: str
    folder: Path
    origin: str = ""
    wheel_target_deg: float = math.nan
    template: str = ""
    approved: bool = False
    verdict: str = ""                  # "approved", or the twin's reasons
    plan_sha256: str = ""
    plan_duration_s: float = 0.0
    time_to_skill_s: float = math.nan  # the take's arrival to the first evaluation that passed the gate
    created_unix_ns: int = 0
    training: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)

    def path(self, what: str) -> Path:
        return self.folder / FILES[what]

    def plan(self) -> tsc.Trajectory:
        return _read_pb(self.path("plan"), tsc.Trajectory)

    def last_verdict(self) -> tsc.PlanVerdict | None:
        p = self.path("verdict")
        return _read_pb(p, tsc.PlanVerdict) if p.exists() else None

    def ref(self) -> tsc.SkillRef:
        return tsc.SkillRef(name=self.name, origin=self.origin, wheel_target_deg=self.wheel_target_deg,
                            template=self.template)

    def info(self) -> tsc.SkillInfo:
        return tsc.SkillInfo(name=self.name, origin=self.origin, wheel_target_deg=self.wheel_target_deg,
                             approved=self.approved, verdict=self.verdict, plan_sha256=self.plan_sha256,
                             plan_duration_s=self.plan_duration_s,
                             time_to_skill_s=self.time_to_skill_s if math.isfinite(self.time_to_skill_s) else 0.0,
                             folder=str(self.folder))

    def record(self) -> dict:
        return {"name": self.name, "origin": self.origin, "wheel_target_deg": self.wheel_target_deg,
                "template": self.template, "approved": self.approved, "verdict": self.verdict,
                "plan_sha256": self.plan_sha256, "plan_duration_s": self.plan_duration_s,
                "time_to_skill_s": None if not math.isfinite(self.time_to_skill_s) else self.time_to_skill_s,
                "created_unix_ns": self.created_unix_ns, "training": self.training, "provenance": self.provenance}


def _read_pb(path: Path, cls):
    try:
        return cls.FromString(path.read_bytes())
    except FileNotFoundError:
        raise SkillError(f"{path}: missing") from None
    except Exception as e:   # DecodeError and its kin: a truncated or foreign file
        raise SkillError(f"{path}: not a {cls.DESCRIPTOR.full_name} ({e})") from e


def _write(path: Path, data: bytes | str) -> None:
    """Atomic: a reader (another lab copying the folder, `tsc skills`) never sees half a file."""
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    tmp.replace(path)


class SkillLibrary:
    """A folder of skill folders. Reads are offline; the learner service is its one writer on a lab bus."""

    def __init__(self, root: Path | str = SKILL_DIR):
        self.root = Path(root)

    # ---- reading ----------------------------------------------------------------------
    def names(self) -> list[str]:
        if not self.root.is_dir():
            return []
        return sorted(p.name for p in self.root.iterdir()
                      if p.is_dir() and not p.name.startswith("_") and (p / FILES["skill"]).exists())

    def get(self, name: str) -> Skill:
        folder = self.root / safe_name(name)
        path = folder / FILES["skill"]
        if not path.exists():
            known = ", ".join(self.names()) or "none yet"
            raise SkillError(f"no skill {name!r} in {self.root} (skills: {known})")
        try:
            raw = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise SkillError(f"{path}: does not read ({e})") from e
        if not isinstance(raw, dict) or raw.get("name") != folder.name:
            raise SkillError(f"{path}: not a skill record of {folder.name!r}")
        ttl = raw.get("time_to_skill_s")
        return Skill(name=raw["name"], folder=folder, origin=raw.get("origin", ""),
                     wheel_target_deg=float(raw.get("wheel_target_deg", math.nan)), template=raw.get("template", ""),
                     approved=bool(raw.get("approved")), verdict=raw.get("verdict", ""),
                     plan_sha256=raw.get("plan_sha256", ""), plan_duration_s=float(raw.get("plan_duration_s", 0.0)),
                     time_to_skill_s=math.nan if ttl is None else float(ttl),
                     created_unix_ns=int(raw.get("created_unix_ns", 0)), training=raw.get("training", {}),
                     provenance=raw.get("provenance", {}))

    def skills(self) -> tuple[list[Skill], list[str]]:
        """Every skill that reads, and a line for each folder that does not (listed, never fatal)."""
        good, bad = [], []
        for n in self.names():
            try:
                good.append(self.get(n))
            except SkillError as e:
                bad.append(str(e))
        return good, bad

    def nearest(self, wheel_target_deg: float, template: str = "", exclude: str = "") -> Skill | None:
        """The kept skill closest in target with a policy to start from (same template where given):
        a new task's warm start. None when there is none."""
        best, gap = None, math.inf
        for s in self.skills()[0]:
            if s.name == exclude or not s.path("policy").exists() or (template and s.template != template):
                continue
            d = abs(s.wheel_target_deg - wheel_target_deg)
            if d < gap:
                best, gap = s, d
        return best

    # ---- writing ----------------------------------------------------------------------
    def save(self, skill: Skill, task_json: str, demo: tsc.Demonstration, plan: tsc.Trajectory,
             summary: dict | None = None, policy: Path | None = None) -> Skill:
        """Writes (or replaces) the skill's folder: task, take, plan, record; the policy file is moved in."""
        folder = self.root / safe_name(skill.name)
        folder.mkdir(parents=True, exist_ok=True)
        skill.folder = folder
        skill.created_unix_ns = skill.created_unix_ns or time.time_ns()
        task = json.loads(task_json)
        task["demo"] = {"path": FILES["demo"]}       # the take beside it: the folder is self-contained
        _write(folder / FILES["task"], json.dumps(task, indent=1, sort_keys=True))
        demo = tsc.Demonstration.FromString(demo.SerializeToString())
        demo.path = str(folder / FILES["demo"])
        _write(folder / FILES["demo"], demo.SerializeToString())
        plan = tsc.Trajectory.FromString(plan.SerializeToString())
        plan.path = str(folder / FILES["plan"])
        _write(folder / FILES["plan"], plan.SerializeToString())
        if summary is not None:
            _write(folder / FILES["summary"], json.dumps(summary, indent=1, default=float))
        if policy is not None and Path(policy).exists():
            Path(policy).replace(folder / FILES["policy"])
        self._write_record(skill)
        return skill

    def set_verdict(self, name: str, verdict: tsc.PlanVerdict) -> Skill:
        """The twin's newest verdict on the skill's plan, kept with it (and in its record)."""
        skill = self.get(name)
        _write(skill.path("verdict"), verdict.SerializeToString())
        skill.approved = verdict.approved
        skill.verdict = "approved" if verdict.approved else "; ".join(verdict.reasons) or "rejected"
        skill.plan_duration_s = verdict.plan_duration_s
        self._write_record(skill)
        return skill

    def delete(self, name: str) -> Path:
        skill = self.get(name)
        shutil.rmtree(skill.folder)
        return skill.folder

    def keep_refused(self, demo: tsc.Demonstration, why: str) -> Path:
        """A take that taught nothing is kept too, with the reason (the demonstrator's work is not lost)."""
        folder = self.root / REFUSED / safe_name(demo.name or "take")
        folder.mkdir(parents=True, exist_ok=True)
        _write(folder / FILES["demo"], demo.SerializeToString())
        _write(folder / "refusal.txt", why + "\n")
        return folder

    def _write_record(self, skill: Skill) -> None:
        _write(skill.folder / FILES["skill"], json.dumps(skill.record(), indent=1, sort_keys=True))


# ---- performing and composing ---------------------------------------------------------------

def reverse(plan: tsc.Trajectory) -> tsc.Trajectory:
    """The plan played backwards, at the same times: from where it ends to where it starts."""
    out = tsc.Trajectory(name=f"{BACK}{plan.name}", source=plan.source, joint_names=list(plan.joint_names),
                         period_s=plan.period_s)
    t = [p.t_s for p in plan.points]
    end = t[-1] if t else 0.0
    for p, tk in zip(reversed(plan.points), reversed(t)):
        out.points.add(t_s=end - tk + t[0], positions_rad=list(p.positions_rad))
    return out


def performance(plan: tsc.Trajectory, ref: tsc.SkillRef) -> tsc.Trajectory:
    """The candidate of one request to perform: the plan with its SkillRef and a fresh request id, so
    the twin verifies it again and the drives play it on that verdict only."""
    out = tsc.Trajectory.FromString(plan.SerializeToString())
    out.skill.CopyFrom(ref)
    out.skill.request_id = uuid.uuid4().hex[:16]
    out.path = ""
    return out


def compose(library: SkillLibrary, names: list[str], join_tol_deg: float = JOIN_TOL_DEG) -> tsc.Trajectory:
    """One plan of several skills, in order: each part starts where the one before ends. A join
    where a joint jumps by more than `join_tol_deg` is refused (SkillError naming the join and the
    joint); the twin checks the whole as one plan (limits, drives, contacts, the final wheel)."""
    if not names:
        raise SkillError("nothing to perform: name at least one skill")
    parts: list[tuple[str, tsc.Trajectory, float]] = []
    skills: list[Skill] = []          # each part's skill, read once
    for n in names:
        back = n.startswith(BACK)
        skill = library.get(n[len(BACK):] if back else n)
        skills.append(skill)
        plan = skill.plan()
        parts.append((n, reverse(plan) if back else plan, -skill.wheel_target_deg if back else skill.wheel_target_deg))
    if len(parts) == 1 and not names[0].startswith(BACK):
        return performance(parts[0][1], skills[0].ref())
    first = parts[0][1]
    out = tsc.Trajectory(name="+".join(names), source="compose", joint_names=list(first.joint_names),
                         period_s=first.period_s)
    end_t, end_q = None, None
    for k, (n, plan, _) in enumerate(parts):
        if list(plan.joint_names) != list(first.joint_names):
            raise SkillError(f"{n} moves {list(plan.joint_names)}, {names[0]} moves {list(first.joint_names)}")
        if len(plan.points) < 2:
            raise SkillError(f"{n}: its plan has {len(plan.points)} point(s)")
        q0 = np.asarray(plan.points[0].positions_rad)
        t0 = plan.points[0].t_s
        if end_q is not None:
            jump = np.degrees(np.abs(q0 - end_q))
            j = int(jump.argmax())
            if jump[j] > join_tol_deg:
                raise SkillError(f"join {k} ({names[k - 1]} -> {n}) is discontinuous: {plan.joint_names[j]} jumps "
                                 f"{jump[j]:.1f} deg (at most {join_tol_deg:g} deg); {n} starts where "
                                 f"{names[k - 1]} does not end")
        offset = (end_t - t0) if end_t is not None else -t0
        for i, p in enumerate(plan.points):
            if end_q is not None and i == 0:
                continue   # the join itself: the previous part's last point
            out.points.add(t_s=p.t_s + offset, positions_rad=list(p.positions_rad))
        end_t, end_q = out.points[-1].t_s, np.asarray(out.points[-1].positions_rad)
    ref = tsc.SkillRef(name=out.name, origin=" | ".join(dict.fromkeys(s.origin for s in skills)),
                       wheel_target_deg=round(sum(w for _, _, w in parts), 3), template=skills[0].template, parts=names)
    return performance(out, ref)
