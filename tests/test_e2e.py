"""End to end: the whole `make up` flow, headless, on emulated hardware, with a short budget.

One run of the launcher (the same `python -m services.launch up` that `make up` runs) is shared
by the checks below; a second test interrupts a run with Ctrl-C.
"""
from __future__ import annotations

import math
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.bus import free_port
from services.replay.recording import read_messages, scan

ROOT = Path(__file__).resolve().parent.parent
BUDGET = os.environ.get("E2E_BUDGET", "600")

# Streams a normal `make up` run does not produce: the e-stop is only sent on demand.
NOT_IN_A_NORMAL_RUN = {"tsc/actuator/estop"}


def rerun_env(tmp: Path) -> dict:
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp / "xdg-config"), XDG_DATA_HOME=str(tmp / "xdg-data"))
    subprocess.run([str(Path(sys.executable).parent / "rerun"), "analytics", "disable"], env=env,
                   capture_output=True, timeout=60)
    return env


def rerun(*args: str, env: dict, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run([str(Path(sys.executable).parent / "rerun"), *args], env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def up_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("up")
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT), TSC_ZENOH_PORT=str(port), BUDGET=BUDGET, MUJOCO_GL="egl",
               XDG_CONFIG_HOME=str(out / "xdg-config"), XDG_DATA_HOME=str(out / "xdg-data"))
    t0 = time.time()
    proc = subprocess.run([sys.executable, "-m", "services.launch", "up", "--out-dir", str(out),
                           "--zenoh-port", str(port), "--budget", BUDGET], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=900)
    wall = time.time() - t0
    (out / "launch.log").write_text(proc.stdout + proc.stderr)
    return {"out": out, "proc": proc, "log": proc.stdout + proc.stderr, "wall": wall}


def test_up_finishes_with_a_summary(up_run):
    log = up_run["log"]
    assert up_run["proc"].returncode == 0, log[-6000:]
    assert "tsc-twin run summary" in log
    for field in ("demo", "training_time_s", "final_wheel_deg", "palm_dist_m", "drive_tracking_error_max_deg",
                  "frames_recorded", "mcap"):
        assert field in log, f"summary lacks {field}"
    assert "launch: all processes stopped cleanly" in log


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


def test_mcap_holds_every_stream_without_gaps(up_run):
    path = recording(up_run)
    stats = scan(path)
    assert stats.complete, stats.describe()
    env = rerun_env(up_run["out"])
    check = rerun("mcap", "check", str(path), env=env)
    assert check.returncode == 0, check.stdout[-3000:] + check.stderr[-3000:]
    expected = {t.key for t in topics.TOPICS if "*" not in t.key} - NOT_IN_A_NORMAL_RUN
    missing = expected - set(stats.channels)
    assert not missing, f"streams missing from the recording: {sorted(missing)}"
    assert any(k.startswith("tsc/demo/") for k in stats.channels)
    gaps = {k: int(v) for k, v in stats.metadata["tsc.gaps"].items() if int(v)}
    assert not gaps, f"gaps: {gaps}"
    # ...and check sequence numbers ourselves rather than trusting the recorder's word.
    last: dict[str, int] = {}
    for m in read_messages(path):
        if m.key in last:
            assert m.sequence == last[m.key] + 1, f"{m.key}: seq {last[m.key]} -> {m.sequence}"
        last[m.key] = m.sequence


def test_drives_reached_the_plans_final_pose(up_run):
    path = recording(up_run)
    plan = feedback = None
    for m in read_messages(path):
        if m.key == "tsc/plan/trajectory":
            plan = tsc.Trajectory.FromString(m.data)
        elif m.key == "tsc/actuator/feedback":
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
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    live = set(inspect.entities(next(up_run["out"].glob("*.rrd"))))
    offline = set(inspect.entities(rrd))
    assert live == offline, sorted(live ^ offline)[:20]


def test_ctrl_c_at_any_moment_stops_within_5_s(tmp_path):
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT), TSC_ZENOH_PORT=str(port), MUJOCO_GL="egl",
               XDG_CONFIG_HOME=str(tmp_path / "c"), XDG_DATA_HOME=str(tmp_path / "d"))
    proc = subprocess.Popen([sys.executable, "-m", "services.launch", "up", "--out-dir", str(tmp_path),
                             "--zenoh-port", str(port), "--budget", BUDGET], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines: list[str] = []
    recording_opened = threading.Event()

    def read_output():
        for line in proc.stdout:
            lines.append(line)
            if "recorder INFO recording to " in line:
                recording_opened.set()

    reader = threading.Thread(target=read_output, daemon=True)
    reader.start()
    # The moment is counted from the recorder opening its file (before that there is no MCAP to
    # leave): the other services are then still importing and opening sessions, and 25 s reach
    # through the take into training. E2E_CTRL_C_AT=seconds pins it, to reproduce a failure CI
    # found at a random one.
    assert recording_opened.wait(30), "".join(lines)[-4000:]
    at = float(os.environ.get("E2E_CTRL_C_AT") or random.Random().uniform(0.0, 25))
    print(f"Ctrl-C at {at:.2f} s after the recording was opened")
    time.sleep(at)
    t0 = time.time()
    os.killpg(proc.pid, signal.SIGINT)
    proc.wait(timeout=30)
    reader.join(10)
    out = "".join(lines)
    assert time.time() - t0 < 5.0, out[-4000:]
    assert proc.returncode in (0, 130), out[-4000:]
    # Nothing of that run is left behind (the shelf pair carries the port in its link name).
    leftovers = subprocess.run(["pgrep", "-f", f"tsc-shelf-{port}"], capture_output=True, text=True).stdout
    assert not leftovers.strip(), f"processes still running: {leftovers}"
    mcap = next(tmp_path.glob("*.mcap"))
    stats = scan(mcap)
    assert stats.complete and not stats.error, stats.describe()
    if at >= 8:  # by then every service is up and streaming (the take starts ~5 s in)
        assert stats.messages > 0, stats.describe()
    check = rerun("mcap", "check", str(mcap), env=rerun_env(tmp_path))
    assert check.returncode == 0, check.stdout[-3000:] + check.stderr[-3000:]
