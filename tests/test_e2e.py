"""End to end: the whole `make up` flow, headless, on emulated hardware, with a short budget that trains.

One run of the launcher (the same `python -m services.launch up` that `make up` runs) is shared
by the checks below; a second test interrupts a run with Ctrl-C.
"""
from __future__ import annotations

import json
import math
import os
import random
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import psutil
import pytest
import torch
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

from conftest import LaunchRun
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.bus import Bus, free_port, make_config
from services.learner.__main__ import DEFAULT_BUDGET_STEPS
from twin.recording import read_messages, scan

ROOT = Path(__file__).resolve().parent.parent
# `make up`'s own budget (the learner's default: 20,000 steps, 100 episodes, 19,001 DDPG updates from
# the 1,000th step on, ~100 s of training on 2 cores), of which training uses what it needs to pass the
# twin's gate (5,000-6,000 steps from scratch, measured). Since the twin is the gate, a plan must pass the
# task's success criteria for the run to finish: 8,000 steps (40 episodes) beat the untrained actor
# but left the wheel at 37 deg in one run of three (target 30 +- 5), and the twin rightly refused it.
BUDGET = os.environ.get("E2E_BUDGET", str(DEFAULT_BUDGET_STEPS))
# The shared run takes 1-3 min on 2 cores with one busy; on a machine loaded ~20x over, the niced
# learner trains at 5-40 steps/s and the run takes 8-10 min. Its own limit applies before pytest's
# (the module timeout below, which covers the first test's fixture setup), so a hung run is killed,
# every service with it, and reported with its log, instead of being cut off by pytest with the
# services still up.
UP_RUN_TIMEOUT_S = 720
pytestmark = pytest.mark.timeout(UP_RUN_TIMEOUT_S + 120)
# A DROP stream (reliable=False in the registry) may lose samples when the 2 cores are congested;
# the bus waits 50 ms for queue room first, so a healthy run loses a handful of its ~10^5 (0 to a
# few 2-message gaps). 1 % is a subscriber that stalls ~1 s in every 100 s of a 200 Hz stream, or a
# publisher back on zenoh's 1 ms drop: a regression, not congestion.
DROP_LOSS_BOUND = 0.01

# Streams a normal `make up` run does not produce: the e-stop and its release are only sent on demand.
# No e-stop in a normal run, and no optional service (the Foxglove bridge runs with FOXGLOVE=1 only).
NOT_IN_A_NORMAL_RUN = {topics.ESTOP, topics.ESTOP_RELEASE} | {t.key for t in topics.TOPICS if t.producer in topics.OPTIONAL}


def rerun_env(tmp: Path) -> dict:
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp / "xdg-config"), XDG_DATA_HOME=str(tmp / "xdg-data"))
    subprocess.run([str(Path(sys.executable).parent / "rerun"), "analytics", "disable"], env=env,
                   capture_output=True, timeout=60)
    return env


def rerun(*args: str, env: dict, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([str(Path(sys.executable).parent / "rerun"), *args], env=env, capture_output=True,
                          text=True, timeout=timeout)


def service_process(run: LaunchRun, module: str) -> psutil.Process:
    for p in list(run.seen.values()):
        try:
            cmd = p.cmdline()
        except psutil.NoSuchProcess:
            continue
        if "-m" in cmd and cmd[cmd.index("-m") + 1] == module:
            return p
    raise LookupError(module)


def fifo_threads(proc: psutil.Process) -> list[str]:
    """`tid name` of the process's threads that run SCHED_FIFO."""
    out = []
    for t in proc.threads():
        try:
            if os.sched_getscheduler(t.id) & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO:   # the flag: not passed on
                name = Path(f"/proc/{proc.pid}/task/{t.id}/comm").read_text().strip()
                out.append(f"{t.id} {name}")
        except OSError:
            pass
    return out


@pytest.fixture(scope="module")
def up_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("up")
    env = {"BUDGET": "", "XDG_CONFIG_HOME": str(out / "xdg-config"), "XDG_DATA_HOME": str(out / "xdg-data")}
    run = LaunchRun("up", ["--out-dir", str(out), "--budget", BUDGET], free_port(), env=env)
    facts: dict = {}
    try:
        # While it runs: the priorities the launcher gave (the drives first, batch work niced).
        run.wait_for("learner: waiting for demonstrations", 120)
        run.wait_for("actuator: drives operation enabled", 120)
        facts["learner_nice"] = service_process(run, "services.learner").nice()
        facts["viewer_nice"] = service_process(run, "services.viewer").nice()
        facts["actuator_fifo_threads"] = fifo_threads(service_process(run, "services.actuator"))
        facts["drives_fifo_threads"] = fifo_threads(service_process(run, "emulators.drives"))
        facts["bare_loop_fifo_threads"] = fifo_threads(service_process(run, "services.realtime"))
        rc = run.wait(UP_RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        run.kill()
        (out / "launch.log").write_text(run.log)
        pytest.fail(f"make up did not finish within {UP_RUN_TIMEOUT_S} s; killed it and every service:\n"
                    f"{run.log[-6000:]}")
    except BaseException:
        run.kill()
        (out / "launch.log").write_text(run.log)
        raise
    facts["leftovers"] = run.leftovers()
    run.kill()
    (out / "launch.log").write_text(run.log)
    return {"out": out, "rc": rc, "log": run.log, "lines": list(run.lines), **facts}


def summary_fields(log: str) -> dict[str, str]:
    """The conductor's printed run summary: `  key   value` lines between its rules."""
    body = log.split("tsc-twin run summary", 1)[1].split("=====\n", 1)[1]
    fields = {}
    for line in body.splitlines():
        text = line.split("| ", 1)[-1]
        if text.startswith("===="):
            break
        if text.startswith("  "):
            key, _, value = text.strip().partition(" ")
            fields[key] = value.strip()
    return fields


def test_up_finishes_with_a_summary(up_run):
    log = up_run["log"]
    assert up_run["rc"] == 0, log[-6000:]
    assert "tsc-twin run summary" in log
    fields = summary_fields(log)
    for field in ("demo", "training_time_s", "final_wheel_deg", "palm_dist_m", "drive_tracking_error_max_deg",
                  "drive_deadline_misses", "frames_recorded", "mcap", "plan_verdict", "plan_gate",
                  "twin_watch_max_divergence_deg", "plan_verify_ms", "plan_to_first_setpoint_ms",
                  "drive_lateness_us", "drive_realtime", "drive_cycle_phases_us", "bare_loop_deadline_misses",
                  "bare_loop_lateness_us"):
        assert field in fields, f"summary lacks {field}: {fields}"
    # The twin was the gate, and the recording says so.
    assert fields["plan_verdict"].startswith("approved") and fields["plan_gate"] == "twin", fields
    assert scan(recording(up_run)).metadata["tsc.recording"]["plan_gate"] == "twin"
    print(f"e2e: drive deadline misses {fields['drive_deadline_misses']}, training {fields['training_time_s']} s")
    assert "launch: all processes stopped cleanly" in log
    assert "to receive the summary" not in log   # the recorder and the viewer confirmed it in time
    assert not up_run["leftovers"], up_run["leftovers"]


def learner_summary(up_run) -> tuple[dict, Path]:
    """The learner's summary.json of the run (updates, untrained and trained returns) and its folder."""
    files = list((up_run["out"] / "runs").glob("up-*/*/summary.json"))
    assert len(files) == 1, files
    return json.loads(files[0].read_text()), files[0].parent


def test_training_happened_and_the_plan_beats_the_untrained_actor(up_run):
    from learning.config import LearnerConfig
    from learning.train import AgentSpec, Trainer, make_env
    s, run_dir = learner_summary(up_run)
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False, map_location="cpu")
    cfg = LearnerConfig(**ckpt["cfg"])
    best = s["best_agent"]
    # Updates happened: one per env step from learning_starts on, until the twin's gate passed (the
    # take defines the task, and training stops at the first check that passes) or the budget ended.
    steps = s["env_steps"][best]
    assert s["passed_gate"] and s["passed_at_step"][best] == steps <= int(BUDGET), s
    assert s["updates"][best] == steps - cfg.learning_starts + 1 > 0, s
    assert s["task"].startswith("steer_left_") and s["time_to_skill_s"] > 0, s
    # The untrained actor is computed here too, from the seed and config the learner trained with, so
    # the baseline in the learner's summary is the actor training started from and nothing else.
    specs = [AgentSpec(**d) for d in ckpt["specs"]]
    trainer = Trainer(cfg, specs, [make_env(cfg, sp.tsc) for sp in specs])
    untrained = trainer.evaluate()[best]
    assert untrained["return"] == pytest.approx(s["untrained_plan_return"], rel=1e-9), (untrained["return"], s)
    assert s["plan_return"] > untrained["return"], s
    # ...and the twin's verdict on the published plan (approved: make up finished) lands the wheel
    # nearer its target than the untrained actor does.
    check = None
    for m in read_messages(recording(up_run)):
        if m.key == topics.PLAN_VERDICT:
            check = tsc.PlanVerdict.FromString(m.data)
    assert check is not None and check.approved, f"no approving verdict from the twin: {check}"
    target = math.degrees(check.wheel_target_rad)
    plan_err = abs(math.degrees(check.final_wheel_rad) - target)
    untrained_err = abs(untrained["final"]["wheel_deg"] - target)
    print(f"e2e: {s['updates'][best]} updates; return {s['plan_return']:.1f} vs untrained {untrained['return']:.1f}; "
          f"wheel error {plan_err:.2f} deg vs untrained {untrained_err:.2f} deg")
    assert plan_err < untrained_err, (plan_err, untrained_err)


def test_progress_arrives_while_training(up_run):
    """The learner's progress lines reach the launcher's output as they are written (every 10 s),
    not all at once when training ends."""
    lines = up_run["lines"]
    progress = [t for t, line in lines if "learner: progress" in line]
    published = next(t for t, line in lines if "learner: plan published" in line)
    # A training of 20 s or so writes one or two (it runs faster on a quiet machine): the first must
    # come well before the plan, and any more 10 s apart, not bunched.
    assert progress, [line for _, line in lines if "learner" in line][-20:]
    assert published - progress[0] > 5.0, (published - progress[0])
    gaps = [b - a for a, b in zip(progress, progress[1:])]
    assert not gaps or min(gaps) > 5.0, f"progress lines arrived bunched: gaps {gaps}"


def test_drives_come_first(up_run):
    """Learner and viewer niced by the launcher; the actuator's cycle thread SCHED_FIFO, its receive
    and publish threads one below (Zenoh's stay normal), the emulated drives' process and the bare
    loop too, and the summary says which levers held."""
    assert up_run["learner_nice"] >= 10, up_run["learner_nice"]
    assert up_run["viewer_nice"] >= 10, up_run["viewer_nice"]
    fifo = sorted(t.split()[1] for t in up_run["actuator_fifo_threads"])
    assert fifo == ["actuator-cycle", "actuator-pub", "can-receive"], up_run["actuator_fifo_threads"]
    assert up_run["drives_fifo_threads"] and up_run["bare_loop_fifo_threads"]
    assert summary_fields(up_run["log"])["drive_realtime"] == \
        "SCHED_FIFO 40, gc in slack, receive and publish threads SCHED_FIFO 39"


def test_take_captured_and_plan_saved(up_run):
    out = up_run["out"]
    demos = list((out / "demos").glob("*.demo.pb"))
    plans = list((out / "plans").glob("*.plan.pb"))
    assert len(demos) == 1 and len(plans) == 1
    from twin.demo import load
    demo = load(demos[0])
    assert demo.duration_s > 3 and len(demo.joint_names) == 6
    plan = tsc.Trajectory.FromString(plans[0].read_bytes())
    assert len(plan.points) > 10


def recording(up_run) -> Path:
    files = list(up_run["out"].glob("*.mcap"))
    assert len(files) == 1
    return files[0]


def test_mcap_holds_every_stream_reliable_ones_without_gaps(up_run):
    path = recording(up_run)
    stats = scan(path)
    assert stats.complete, stats.describe()
    env = rerun_env(up_run["out"])
    check = rerun("mcap", "check", str(path), env=env)
    assert check.returncode == 0, check.stdout[-3000:] + check.stderr[-3000:]
    expected = {t.key for t in topics.TOPICS if "*" not in t.key} - NOT_IN_A_NORMAL_RUN
    missing = expected - set(stats.channels)
    assert not missing, f"streams missing from the recording: {sorted(missing)}"
    assert any(k.startswith(topics.demo_key("")) for k in stats.channels)
    # Sequence numbers checked here rather than taken on the recorder's word. BLOCK streams
    # (reliable=True) lose nothing: every seq follows the last. DROP streams may lose a few under
    # congestion; what they lose is counted, must agree with the recorder's count key by key, and
    # stays under DROP_LOSS_BOUND.
    last: dict[str, int] = {}
    lost: Counter[str] = Counter()
    got: Counter[str] = Counter()
    for m in read_messages(path):
        prev = last.get(m.key)
        if prev is not None:
            if topics.topic(m.key).reliable:
                assert m.sequence == prev + 1, f"{m.key} (reliable): seq {prev} -> {m.sequence}"
            else:
                assert m.sequence > prev, f"{m.key}: seq {prev} -> {m.sequence} (repeated or reordered)"
                lost[m.key] += m.sequence - prev - 1
        last[m.key] = m.sequence
        got[m.key] += 1
    recorded_gaps = {k: int(v) for k, v in stats.metadata["tsc.gaps"].items() if int(v)}
    assert recorded_gaps == {k: v for k, v in lost.items() if v}, (recorded_gaps, dict(lost))
    drop = sorted(k for k in got if not topics.topic(k).reliable)
    report = {k: f"{lost[k]} of {got[k] + lost[k]} ({lost[k] / (got[k] + lost[k]):.4%})" for k in drop}
    print("e2e: DROP stream loss: " + ", ".join(f"{k} {v}" for k, v in report.items()))
    for k in drop:
        assert lost[k] / (got[k] + lost[k]) < DROP_LOSS_BOUND, f"{k} lost {report[k]}"


def test_drives_reached_the_plans_final_pose(up_run):
    path = recording(up_run)
    plan = feedback = None
    for m in read_messages(path):
        if m.key == topics.PLAN_CANDIDATE:
            plan = tsc.Trajectory.FromString(m.data)
        elif m.key == topics.ACTUATOR_FEEDBACK:
            feedback = JointStates.FromString(m.data)
    assert plan is not None and feedback is not None
    final = dict(zip(plan.joint_names, plan.points[-1].positions_rad))
    actual = {j.name: j.position for j in feedback.joints}
    for name, want in final.items():
        assert abs(actual[name] - want) < math.radians(1.0), f"{name}: {actual[name]} vs plan {want}"


def test_viewer_rrd_has_the_twin_and_time_series(up_run):
    from services.viewer import inspect
    rrd = next(up_run["out"].glob("*.rrd"))
    rerun_env(up_run["out"])
    # r1, r2, r3 from the twin's task stream and the learner's steps (exp2 is what make up trains).
    missing = inspect.check(rrd, reward_terms=("r1", "r2", "r3"))
    assert not missing, "\n".join(missing)


def test_replaying_the_recording_gives_the_same_entities(up_run, tmp_path):
    from services.viewer import inspect
    path = recording(up_run)
    env = dict(rerun_env(tmp_path), PYTHONPATH=str(ROOT), MUJOCO_GL="egl")
    rrd = tmp_path / "offline.rrd"
    r = subprocess.run([sys.executable, "-m", "services.viewer", "--mcap", str(path), "--save", str(rrd)], cwd=ROOT,
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    live_rrd = next(up_run["out"].glob("*.rrd"))
    live, offline = set(inspect.entities(live_rrd)), set(inspect.entities(rrd))
    assert live <= offline, sorted(live - offline)[:20]
    # A live viewer behind sheds periodic samples (--max-lag-s) but keeps each stream's first and
    # one a second (--keep-every-s): only a plot line whose every sample came while it was behind
    # may be missing from it, never an event's, a panel or a body, and only if it said it dropped.
    dropped = {key: row["dropped"] for key, row in inspect.viewer_table(live_rrd).items() if row["dropped"]}
    missing = sorted(offline - live)
    assert not missing or (dropped and all(e.startswith("/plots/") for e in missing)), (missing, dropped)


def test_ctrl_c_at_any_moment_stops_within_5_s(tmp_path, zenoh_port):
    env = {"BUDGET": "", "XDG_CONFIG_HOME": str(tmp_path / "c"), "XDG_DATA_HOME": str(tmp_path / "d")}
    # The test watches the recorder's status on the bus: what it says it has written before the
    # Ctrl-C must be in the file after it, whatever the moment.
    written_before = [0]
    with Bus.open("test", make_config(port=zenoh_port)) as bus:
        bus.subscribe(topics.RECORDER_STATUS,
                      lambda m, _: written_before.__setitem__(0, max(written_before[0], m.counters.get("written", 0))))
        run = LaunchRun("up", ["--out-dir", str(tmp_path), "--budget", BUDGET], zenoh_port, env=env)
        try:
            # The moment is counted from the recorder opening its file (before that there is no MCAP to
            # leave): the other services are then still importing and opening sessions, and 25 s reach
            # through the take into training. E2E_CTRL_C_AT=seconds pins it, to reproduce a failure CI
            # found at a random one.
            run.wait_for("recorder INFO recording to ", 60)
            at = float(os.environ.get("E2E_CTRL_C_AT") or random.Random().uniform(0.0, 25))
            print(f"Ctrl-C at {at:.2f} s after the recording was opened")
            try:
                run.wait(at)   # a launcher that ends by itself before the moment is a failure below
            except subprocess.TimeoutExpired:
                pass
            assert run.proc.poll() is None, f"the launcher ended before the Ctrl-C:\n{run.log[-4000:]}"
            seen_written = written_before[0]
            t0 = run.interrupt()
            rc = run.wait(30)
            stopped_in = time.monotonic() - t0
            leftovers = run.leftovers()
        finally:
            run.kill()
    out = run.log
    assert stopped_in < 5.0, out[-4000:]
    assert rc in (0, 130), out[-4000:]
    assert not leftovers, f"processes still running: {leftovers}"
    mcap = next(tmp_path.glob("*.mcap"))
    stats = scan(mcap)
    assert stats.complete and not stats.error, stats.describe()
    assert stats.messages >= seen_written, (seen_written, stats.describe())
    print(f"recorder had reported {seen_written} messages written before the Ctrl-C; the file holds {stats.messages}")
    check = rerun("mcap", "check", str(mcap), env=rerun_env(tmp_path))
    assert check.returncode == 0, check.stdout[-3000:] + check.stderr[-3000:]
