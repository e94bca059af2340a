"""Many tasks (issue #29) as real processes: takes teach skills, the library keeps them, a lab session
performs them in any order without a restart, the twin verifies every performance again, and a
composed motion is one plan or none.

The learner runs with --plan-from take (the take itself, played open loop, is the skill's plan): these
tests are about teaching, keeping, verifying and playing, not about how fast DDPG learns (that is
make multitask, and the Trainer tests in test_algorithms.py). The template's episode is 16 steps of
0.125 s, so each play takes 2 s, not the paper's 25.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from conftest import ROOT, wait_matched, wait_until
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from twin.demo import Demo, load_csv
from twin.recording import read_messages
from twin.skills import SkillError, SkillLibrary, compose, reverse

SLOW = 240
DEMOS = ROOT / "twin" / "demos"


def short_template(tmp_path: Path) -> Path:
    raw = json.loads((ROOT / "twin" / "tasks" / "steer_left_30.json").read_text())
    raw["name"] = "short_turn"
    raw["episode"] = {**raw["episode"], "steps": 16}
    path = tmp_path / "short_turn.json"
    path.write_text(json.dumps(raw))
    return path


def take(csv: str, name: str, scale: float = 1.0) -> Demo:
    d = load_csv(DEMOS / csv, name=name)
    return Demo(name, d.joint_names, d.t_s, d.positions_rad * scale, source=f"test:{csv}x{scale:g}")


class Plays:
    """The actuator's finished plays, in order, by the skill its status names."""

    def __init__(self, bus):
        self.done: list[str] = []
        self._count = 0
        self.statuses = 0
        self.lock = threading.Lock()
        bus.subscribe(topics.ACTUATOR_STATUS, self._on)

    def _on(self, st: tsc.ActuatorStatus, meta) -> None:
        with self.lock:
            self.statuses += 1
            if st.mode == "done" and st.plans_done > self._count:
                self._count = st.plans_done
                self.done.append(st.skill)

    def wait(self, n: int, timeout: float = SLOW) -> list[str]:
        wait_until(lambda: len(self.done) >= n, timeout,
                   f"{n} finished play(s) (have {self.done}, from {self.statuses} statuses)")
        return list(self.done)


def console(port: int, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    env = {"PYTHONPATH": str(ROOT), "TSC_ZENOH_PORT": str(port), "PATH": "/usr/bin:/bin"}
    return subprocess.run([sys.executable, "-m", "services.tsc", *args, "--zenoh-port", str(port)], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=timeout)


def lab(start_service, tmp_path: Path, robot: Path | None = None, learner: bool = True):
    """sim (plan gate), actuator, learner (--plan-from take): a lab session's core, and the emulated
    drives (a process of their own, last in the list)."""
    robot_args = ["--robot", str(robot)] if robot else []
    sim = start_service("services.sim", "--no-mirror", *robot_args)
    drives = start_service("emulators.drives", *robot_args)
    act = start_service("services.actuator", "--status-hz", "10", *robot_args)
    procs = [sim, act]
    if learner:
        procs.append(start_service("services.learner", "--plan-from", "take", "--template", str(short_template(tmp_path)),
                                   "--skills", str(tmp_path / "skills"), "--plan-dir", str(tmp_path / "plans"),
                                   "--run-dir", str(tmp_path / "runs"), "--no-progress", *robot_args))
    sim.wait_for_output("sim: ready", timeout=SLOW)
    act.wait_for_output("drives operation enabled", timeout=SLOW)
    if learner:
        procs[2].wait_for_output("learner: waiting for demonstrations", timeout=SLOW)
    return [*procs, drives]


def teach(bus, demo: Demo) -> None:
    pub = bus.publisher(topics.demo_key(demo.name))
    wait_matched(pub, SLOW)
    pub.put(demo.to_proto())


@pytest.mark.timeout(900)
def test_lab_session_teaches_two_skills_and_performs_them_a_b_a(bus, zenoh_port, start_service, tmp_path):
    """Teach A (30 deg left) and B (15 deg right), then perform A, B, A from the console: five plays, no
    restart, each named by its skill in the actuator's status; a right take teaches a right turn."""
    mcap = tmp_path / "lab.mcap"
    recorder = start_service("services.recorder", "--out", str(mcap))
    sim, act, learner, drives = lab(start_service, tmp_path)
    recorder.wait_for_output("recording", timeout=SLOW)
    plays = Plays(bus)
    teach(bus, take("steer_left_30.csv", "take_a"))
    learner.wait_for_output("skill steer_left_", timeout=SLOW)
    plays.wait(1)      # a new plan pre-empts the one playing: the demonstrator waits for the robot
    teach(bus, take("steer_right_30.csv", "take_b", 0.5))
    learner.wait_for_output("skill steer_right_", timeout=SLOW)
    library = SkillLibrary(tmp_path / "skills")
    a = next(n for n in library.names() if n.startswith("steer_left_"))
    b = next(n for n in library.names() if n.startswith("steer_right_"))
    assert 25 <= library.get(a).wheel_target_deg <= 31, library.get(a).record()
    assert -17 <= library.get(b).wheel_target_deg <= -13, library.get(b).record()      # 15 deg right: a right turn
    assert plays.wait(2) == [a, b]                  # each taught skill played once, as taught
    for k, name in enumerate((a, b, a)):
        p = console(zenoh_port, "perform", name)
        assert p.returncode == 0, p.stdout + p.stderr
        assert "performing" in p.stdout
        plays.wait(3 + k)
    assert plays.done == [a, b, a, b, a]
    for proc in (sim, act, learner):
        assert proc.proc.poll() is None, proc.output()[-2000:]   # nothing restarted, nothing died
    # every verdict is kept with its skill; the folder reads offline
    assert library.get(a).approved and library.get(a).path("verdict").exists()
    listing = console(zenoh_port, "skills", "--dir", str(tmp_path / "skills"))
    assert listing.returncode == 0 and a in listing.stdout and b in listing.stdout, listing.stdout + listing.stderr
    # a composed motion: A, then A played back to the centre, verified and played as one plan
    p = console(zenoh_port, "perform", a, f"back:{a}")
    assert p.returncode == 0, p.stdout + p.stderr
    assert plays.wait(6)[-1] == f"{a}+back:{a}"
    # one whose join jumps (A ends turned, B starts from the zero pose) is refused; nothing is sent
    p = console(zenoh_port, "perform", a, b)
    assert p.returncode == 1 and "discontinuous" in p.stdout, p.stdout + p.stderr
    # a skill that is not there: said, exit 1; one deleted is not there any more
    p = console(zenoh_port, "perform", "steer_nowhere_9")
    assert p.returncode == 1 and "no skill" in p.stdout, p.stdout + p.stderr
    p = console(zenoh_port, "forget", b)
    assert p.returncode == 0 and "deleted" in p.stdout, p.stdout + p.stderr
    assert library.names() == [a]
    p = console(zenoh_port, "perform", b)
    assert p.returncode == 1 and f"no skill {b!r}" in p.stdout, p.stdout + p.stderr
    # the recording says which skill each play was: the candidates, the verdicts, the drives' status
    assert recorder.stop() == 0
    candidates, verdicts, done, last = [], [], [], 0
    for m in read_messages(mcap):
        if m.key not in (topics.PLAN_CANDIDATE, topics.PLAN_VERDICT, topics.ACTUATOR_STATUS):
            continue
        msg = topics.topic(m.key).msg.FromString(m.data)
        if m.key == topics.PLAN_CANDIDATE:
            candidates.append(msg.skill.name)
        elif m.key == topics.PLAN_VERDICT:
            verdicts.append((msg.skill.name, msg.approved))
        elif msg.mode == "done" and msg.plans_done > last:
            last = msg.plans_done
            done.append(msg.skill)
    assert candidates == [a, b, a, b, a, f"{a}+back:{a}"], candidates
    assert verdicts == [(n, True) for n in candidates], verdicts
    assert done == candidates, done


@pytest.mark.timeout(900)
def test_an_out_of_reach_take_is_refused_and_kept(bus, start_service, tmp_path):
    """A take three times the shipped one (past Table 3) teaches nothing: said with the joint, the take
    kept with the reason, nothing published, and the learner goes on to teach the next take."""
    learner = start_service("services.learner", "--plan-from", "take", "--template", str(short_template(tmp_path)),
                            "--skills", str(tmp_path / "skills"), "--plan-dir", str(tmp_path / "plans"),
                            "--run-dir", str(tmp_path / "runs"), "--no-progress")
    learner.wait_for_output("learner: waiting for demonstrations", timeout=SLOW)
    teach(bus, take("steer_left_30.csv", "too_far", 3.0))
    out = learner.wait_for_output("the take is kept in", timeout=SLOW)
    assert "out of reach" in out and "1 rejected so far" in out, out[-2000:]
    kept = tmp_path / "skills" / "_refused" / "too_far"
    assert (kept / "demo.demo.pb").exists() and "out of reach" in (kept / "refusal.txt").read_text()
    assert tsc.Demonstration.FromString((kept / "demo.demo.pb").read_bytes()).name == "too_far"
    teach(bus, take("steer_left_30.csv", "fine"))
    out = learner.wait_for_output("plan published fine", timeout=SLOW)
    assert "plan published too_far" not in out
    assert sorted(p.name for p in (tmp_path / "plans").iterdir()) == ["fine.plan.pb"]
    assert SkillLibrary(tmp_path / "skills").names() == ["steer_left_30"]     # the refused take is no skill


@pytest.mark.timeout(900)
def test_a_skill_whose_plan_no_longer_passes_the_twin_is_not_played(bus, zenoh_port, start_service, tmp_path):
    """A skill kept under one robot config, performed after the robot changed (the shoulders now pitch
    only +-5 deg; the take pitches the left one 8 deg): the twin verifies it again, rejects it with the reason, and the drives do not move."""
    sim, act, learner, drives = lab(start_service, tmp_path)
    plays = Plays(bus)
    teach(bus, take("steer_left_30.csv", "take_a"))
    learner.wait_for_output("skill steer_left_", timeout=SLOW)
    assert len(plays.wait(1)) == 1
    a = SkillLibrary(tmp_path / "skills").names()[0]
    assert SkillLibrary(tmp_path / "skills").get(a).approved
    sim.stop()
    act.stop()
    # The robot rebuilt, powered up again at its zero pose (left at 8 deg, the drives would fault
    # at once on their new +-5 deg position limits: that is not what this test is about).
    drives.stop()
    raw = json.loads((ROOT / "twin" / "robots" / "bhr.json").read_text())
    raw["eds"] = str((ROOT / "twin" / "robots" / raw["eds"]).resolve())
    for j in raw["joints"]:
        if j["name"].endswith("shoulder_pitch"):
            j["min_deg"], j["max_deg"] = -5.0, 5.0
    narrow = tmp_path / "bhr_narrow.json"
    narrow.write_text(json.dumps(raw))
    sim, act, _ = lab(start_service, tmp_path, robot=narrow, learner=False)
    statuses = []
    bus.subscribe(topics.ACTUATOR_STATUS, lambda m, _: statuses.append(m))
    p = console(zenoh_port, "perform", a)
    assert p.returncode == 1, p.stdout + p.stderr
    assert "rejected" in p.stdout and "l_shoulder_pitch" in p.stdout and "joint_limits" in p.stdout, p.stdout
    wait_until(lambda: len(statuses) >= 5, 30, "actuator statuses after the refusal")
    assert all(s.plans_done == 0 and s.mode not in ("ramp", "plan") for s in statuses), statuses[-1]
    skill = SkillLibrary(tmp_path / "skills").get(a)
    assert not skill.approved and "l_shoulder_pitch" in skill.verdict       # the library says so too


def test_compose_joins_skills_and_refuses_a_jump(tmp_path):
    """In process, on plans written by hand: times run on across a join, the join point is not doubled,
    back:NAME runs NAME backwards, the target adds up; a join that jumps names the joint; unknown names say so."""
    lib = SkillLibrary(tmp_path)
    names = ["l_shoulder_pitch", "l_shoulder_roll", "l_elbow_pitch", "r_shoulder_pitch", "r_shoulder_roll", "r_elbow_pitch"]

    def plan(name, rows):
        t = tsc.Trajectory(name=name, joint_names=names, period_s=0.5)
        for k, q in enumerate(rows):
            t.points.add(t_s=0.5 * k, positions_rad=[math.radians(v) for v in q])
        return t

    from twin.skills import Skill
    up = plan("up", [[0] * 6, [0, 0, 5, 0, 0, 0], [0, 0, 10, 0, 0, 0]])
    other = plan("other", [[0] * 6, [0, 0, 0, 0, 0, 3]])
    for name, p, w in (("up", up, 20.0), ("other", other, -5.0)):
        lib.save(Skill(name=name, folder=tmp_path, origin=f"take:{name}", wheel_target_deg=w, template="steer_left_30"),
                 json.dumps({"name": name}), tsc.Demonstration(name=name), p)
    both = compose(lib, ["up", "back:up"])
    assert [round(p.t_s, 3) for p in both.points] == [0.0, 0.5, 1.0, 1.5, 2.0]
    assert [round(math.degrees(p.positions_rad[2]), 3) for p in both.points] == [0, 5, 10, 5, 0]
    assert both.skill.name == "up+back:up" and list(both.skill.parts) == ["up", "back:up"]
    assert both.skill.wheel_target_deg == 0.0 and both.skill.request_id
    assert reverse(up).points[0].positions_rad == up.points[-1].positions_rad
    with pytest.raises(SkillError, match=r"join 1 \(up -> other\) is discontinuous: l_elbow_pitch jumps 10.0 deg"):
        compose(lib, ["up", "other"])
    with pytest.raises(SkillError, match="no skill 'nope'"):
        compose(lib, ["up", "nope"])
    one, again = compose(lib, ["up"]), compose(lib, ["up"])
    assert one.skill.name == "up" and one.skill.request_id != again.skill.request_id   # each its own candidate
    from twin.plan_check import plan_digest
    assert plan_digest(one) != plan_digest(again)


# A whole launch (two 25 s plays): make soak's, so make test keeps under 15 min; the lab's pieces are
# tested above as processes of their own.
@pytest.mark.soak
@pytest.mark.timeout(900)
def test_make_lab_stays_up_performs_and_sums_up_every_play(launch, zenoh_port, tmp_path):
    """`services.launch lab` (make lab) with the take as its plan: the first take's skill plays, the
    session stays up, a skill performed from the console plays too, and Ctrl-C ends it with a summary
    that lists both plays by skill; every process stops cleanly."""
    run = launch("lab", "--plan-from", "take", "--no-viewer", "--out-dir", str(tmp_path))
    run.wait_for("lab session: teach with", SLOW)
    skills = SkillLibrary(tmp_path / "skills").names()
    assert len(skills) == 1 and skills[0].startswith("steer_left_"), skills
    p = console(zenoh_port, "perform", skills[0])
    assert p.returncode == 0, p.stdout + p.stderr
    run.wait_for(f"'{skills[0]}' played", SLOW)
    run.interrupt()
    assert run.wait(60) in (0, 130), run.log[-4000:]
    out = run.log
    assert "plays                            2 of 2 candidates" in out, out[-3000:]
    assert out.count(f"{skills[0]} (") >= 2 and "first set-point" in out, out[-3000:]
    assert "launch: all processes stopped cleanly" in out, out[-3000:]
    assert not run.leftovers()
