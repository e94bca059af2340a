"""The launcher: service sets start, record, mirror, fail naming who, and stop cleanly on Ctrl-C.

Every test runs the real `python -m services.launch` (through the `launch` fixture of conftest,
which kills whatever a failed test leaves behind) or the real conductor.
"""
from __future__ import annotations

import math
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path


import pytest

from conftest import wait_matched, wait_until
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from schemas import topics
from services.launch.__main__ import (Manager, build_parser, fifo_permitted, registry_disagreements, service_set,
                                      split_lines, unnice)
from twin.recording import read_messages, scan

ROOT = Path(__file__).resolve().parent.parent


def test_record_set_stops_cleanly_on_ctrl_c(tmp_path, launch, bus):
    statuses = []
    bus.subscribe(topics.RECORDER_STATUS, lambda m, _: statuses.append(m))
    run = launch("record", "--out-dir", str(tmp_path))
    run.wait_for("recorder: recording", 30)
    assert any(l.split("|")[0].strip().endswith("recorder") for l in run.log.splitlines() if "|" in l), \
        "no name prefix"
    # A status that counts a written message: the recorder has stored (at least) its own first status.
    wait_until(lambda: any(s.counters.get("written", 0) >= 1 for s in statuses), 30, "a status with written >= 1")
    t0 = run.interrupt()  # what a terminal's Ctrl-C does: the whole group
    assert run.wait(15) == 0, run.log
    assert time.monotonic() - t0 < 5.0
    assert not run.leftovers()
    files = list(tmp_path.glob("*.mcap"))
    assert len(files) == 1
    stats = scan(files[0])
    assert stats.complete and stats.channels.get(topics.RECORDER_STATUS, 0) >= 1, stats.describe()


def test_launcher_reports_a_dead_service(tmp_path, launch):
    """A service that dies on its own makes the launcher exit non-zero and name it."""
    run = launch("record", "--out-dir", str(tmp_path))
    run.wait_for("recorder started (pid=", 30)
    pid = int(run.log.split("recorder started (pid=")[1].split(")")[0])
    run.wait_for("recorder: recording", 30)  # up and running, not merely forked
    os.kill(pid, 9)
    assert run.wait(15) != 0
    assert "recorder exited with code -9" in run.log, run.log[-3000:]
    assert not run.leftovers()


def test_mirror_mode_drives_follow_the_shelf(tmp_path, launch, bus):
    """`make mirror` as a whole: shelf -> twin -> drives live, viewer and recorder on, Ctrl-C ends it."""
    latest: dict[str, dict[str, float]] = {}
    twin_history: list[tuple[float, dict[str, float]]] = []
    status = []

    def keep(key):
        def on_joints(m, _):
            latest[key] = {j.name: j.position for j in m.joints}
            if key == "twin":
                twin_history.append((time.monotonic(), latest[key]))
        return on_joints

    bus.subscribe(topics.SHELF_JOINTS, keep("shelf"))
    bus.subscribe(topics.TWIN_JOINTS, keep("twin"))
    bus.subscribe(topics.ACTUATOR_COMMAND, keep("command"))
    bus.subscribe(topics.ACTUATOR_STATUS, lambda m, _: status.append(m))
    viewer = []
    bus.subscribe(topics.VIEWER_STATUS, lambda m, _: viewer.append(m))
    run = launch("mirror", "--out-dir", str(tmp_path))

    def close(a: str, b: str, tol_deg: float) -> bool:
        x, y = latest.get(a), latest.get(b)
        return bool(x and y) and set(x) == set(y) and all(abs(x[n] - y[n]) < math.radians(tol_deg) for n in x)

    def held() -> bool:
        """The twin moved the arms more than 5 deg and has kept still for 1 s: the means of its two
        half-second halves within 0.2 deg (the twin forwards every shelf sample, 200 Hz, with the
        sensor's noise: a range over 200 samples is a noise figure, a mean is the pose)."""
        if not twin_history or twin_history[-1][0] - twin_history[0][0] < 1.0:
            return False
        now = twin_history[-1][0]
        first = [q for t, q in twin_history if 0.5 < now - t <= 1.0]
        second = [q for t, q in twin_history if now - t <= 0.5]
        if len(first) < 10 or len(second) < 10:
            return False
        mean = lambda qs, n: sum(q[n] for q in qs) / len(qs)
        moved = max(abs(mean(second, n)) for n in second[-1]) > math.radians(5)
        still = all(abs(mean(first, n) - mean(second, n)) < math.radians(0.2) for n in second[-1])
        return moved and still

    # The demonstrator stands 2.5 s, then turns the wheel for 5 s, moving the arms about 10 deg
    # (twin/demos/steer_left_30.csv, at rest from 4.4 s on), and holds that pose.
    try:
        wait_until(held, 120, "the twin to follow the demonstrator's arms by more than 5 deg and hold still")
    except AssertionError as e:
        last = {n: round(math.degrees(q), 2) for n, q in (twin_history[-1][1] if twin_history else {}).items()}
        raise AssertionError(f"{e}; {len(twin_history)} twin samples, last {last}:\n{run.log[-3000:]}") from None
    # Held: the twin shows the shelf's pose and the drives' set-points are the twin's (the samples are
    # taken at slightly different moments, with the shelf's noise: 0.5 deg).
    def apart(a: str, b: str) -> str:
        x, y = latest.get(a, {}), latest.get(b, {})
        worst = max((abs(x[n] - y[n]), n) for n in set(x) & set(y)) if set(x) & set(y) else (0.0, "none")
        return f"{a} vs {b}: {math.degrees(worst[0]):.2f} deg at {worst[1]} ({len(x)}, {len(y)} joints)"

    try:
        wait_until(lambda: close("twin", "shelf", 0.5) and close("command", "twin", 0.5), 60,
                   "shelf, twin and drive set-points at one pose")
    except AssertionError as e:
        modes = [(st.mode, st.reason) for st in status[-10:]]
        raise AssertionError(f"{e}: {apart('twin', 'shelf')}, {apart('command', 'twin')}; actuator "
                             f"{modes}:\n{run.log[-3000:]}") from None
    # Mirroring: the actuator's watchdog may hold the drives for a moment when a twin sample is late on
    # a busy machine (a CI run once caught 'hold' in one status), and mirroring resumes by itself.
    wait_until(lambda: bool(status) and status[-1].mode == "mirror", 10,
               f"the actuator mirroring (last modes {[(st.mode, st.reason) for st in status[-10:]]})")
    # The niced viewer may still be starting on a loaded machine: Ctrl-C once it is drawing (its
    # status counts 1,000 messages received), not in its first second.
    wait_until(lambda: any(v.counters.get("received", 0) >= 1000 for v in viewer), 120,
               "the viewer to have drawn 1,000 messages")
    t0 = run.interrupt()
    assert run.wait(15) == 0, run.log[-4000:]
    assert time.monotonic() - t0 < 5.0, run.log[-4000:]
    assert not run.leftovers()
    assert "launch: all processes stopped cleanly" in run.log, run.log[-3000:]
    mcap = next(tmp_path.glob("*.mcap"))
    stats = scan(mcap)
    assert stats.complete, stats.describe()
    for key in (topics.SHELF_JOINTS, topics.TWIN_JOINTS, topics.ACTUATOR_COMMAND, topics.ACTUATOR_FEEDBACK):
        assert stats.channels.get(key, 0) > 0, f"{key} not recorded: {stats.describe()}"
    rrds = list(tmp_path.glob("*.rrd"))
    assert rrds and rrds[0].stat().st_size > 0, run.log[-3000:]
    # The drives' feedback in the file reached the pose the twin held (not only the set-points we saw).
    # The pose is the mean of the twin's last half second: its samples carry the shelf's noise, and a
    # lone last sample against the lagging drives read 0.502 deg once on a machine loaded twice over.
    twin_samples, actual = [], {}
    for m in read_messages(mcap):
        if m.key == topics.TWIN_JOINTS:
            twin_samples.append((m.log_time, {j.name: j.position for j in JointStates.FromString(m.data).joints}))
        elif m.key == topics.ACTUATOR_FEEDBACK:
            actual = {j.name: j.position for j in JointStates.FromString(m.data).joints}
    recent = [q for t, q in twin_samples if t >= twin_samples[-1][0] - 500_000_000]
    for name in recent[-1]:
        q = sum(r[name] for r in recent) / len(recent)
        assert abs(actual[name] - q) < math.radians(0.5), \
            f"{name}: drives at {math.degrees(actual[name]):.2f} deg, the twin's pose {math.degrees(q):.2f} deg"


def test_a_silent_service_is_named_when_the_services_come_up(tmp_path, start_service):
    """The conductor's first stage names every service whose liveliness token did not appear."""
    rec = start_service("services.recorder", "--out", str(tmp_path / "r.mcap"))
    rec.wait_for_output("recording", 30)
    # 6 s: long enough for the conductor's session to see the recorder's token on a loaded machine
    cond = start_service("services.launch.conductor", "--up-timeout", "6")
    assert cond.proc.wait(60) == 1, cond.output()
    out = cond.output()
    assert "FAILED: services not up after 6 s: actuator, learner, shelf, sim" in out, out[-3000:]


def test_a_stage_timeout_names_the_service_and_ends_the_set(tmp_path, launch):
    """A later stage, through the whole launcher: the plan does not come in time, the learner is named,
    the launcher exits non-zero naming the conductor, and nothing is left running."""
    run = launch("up", "--out-dir", str(tmp_path), "--no-viewer", "--take-duration", "1", "--train-timeout", "1")
    assert run.wait(150) == 1, run.log[-4000:]
    log = run.log
    assert f"FAILED: timed out after 1 s waiting for the learner's plan on {topics.PLAN_CANDIDATE}" in log, log[-4000:]
    failed = [line for line in log.splitlines() if line.startswith("launch: FAILED: ")]
    assert failed and "conductor exited with code 1" in failed[0], log[-4000:]
    assert not run.leftovers()


def test_service_set_agrees_with_the_registry():
    args = build_parser().parse_args(["up", "--out-dir", "/tmp/x"])
    procs = service_set("up", args, "stamp")
    assert registry_disagreements(procs) == []
    assert all(p.exists() for p in procs), [p.module for p in procs if not p.exists()]
    # ...and the check can fail, both ways.
    without = [p for p in procs if p.name != "learner"]
    assert registry_disagreements(without) == ["the registry names 'learner', which the launcher does not start"]
    extra = procs + [type(procs[0])("stray", "services.stray", [])]
    assert registry_disagreements(extra) == ["the launcher starts 'stray', which the registry does not name"]
    for mode in ("mirror", "record"):   # the smaller sets start nothing the registry doesn't know
        assert not [d for d in registry_disagreements(service_set(mode, args, "s")) if "does not name" in d]


def test_budget_is_passed_only_when_set(monkeypatch):
    monkeypatch.setenv("BUDGET", "")     # what make passes when the user set none
    args = build_parser().parse_args(["up"])
    learner = next(p for p in service_set("up", args, "s") if p.name == "learner")
    assert "--budget-steps" not in learner.args
    monkeypatch.setenv("BUDGET", "1234")
    args = build_parser().parse_args(["up"])
    learner = next(p for p in service_set("up", args, "s") if p.name == "learner")
    assert learner.args[learner.args.index("--budget-steps") + 1] == "1234"


def test_batch_work_is_niced_and_the_drive_cycle_raised():
    args = build_parser().parse_args(["up", "--zenoh-port", "47001"])
    by_name = {p.name: p for p in service_set("up", args, "s")}
    assert by_name["learner"].command().startswith("exec nice -n 10 ")
    assert by_name["viewer"].command().startswith("exec nice -n 10 ")
    for name in ("recorder", "shelf", "sim", "actuator", "conductor", "drives-emu"):
        assert " nice " not in by_name[name].command()
    # The emulated drives are a process of their own, on this run's bus, as real drives are: the
    # cycle and they both run SCHED_FIFO, and the bare loop measures beside the cycle.
    bus = "--can udp_multicast:239.74.163.2,port=47001"
    assert bus in by_name["drives-emu"].command() and "--rt-priority 40" in by_name["drives-emu"].command()
    assert bus in by_name["actuator"].command() and "--rt-priority 40" in by_name["actuator"].command()
    assert "--bare-loop" in by_name["actuator"].command()
    assert by_name["drives-emu"].service == "actuator"   # placed on the actuator's host in a deployment
    real = build_parser().parse_args(["up", "--can", "socketcan:can0"])
    procs = {p.name: p for p in service_set("up", real, "s")}
    assert "drives-emu" not in procs and "--can socketcan:can0" in procs["actuator"].command()
    assert "--rt-priority 40" in procs["actuator"].command()
    never = build_parser().parse_args(["up", "--rt-priority", "0"])
    assert not any("--rt-priority" in p.command() for p in service_set("up", never, "s"))


def test_fifo_probe_says_no_without_privileges():
    """Without root/CAP_SYS_NICE and with RLIMIT_RTPRIO 0 the probe answers False (the launcher then says so
    and runs the actuator at normal priority)."""
    code = ("import os, resource, sys\n"
            "from services.launch.__main__ import fifo_permitted   # before: nobody can't read root's python\n"
            "if os.geteuid() == 0: os.setgid(65534); os.setuid(65534)   # drops every capability\n"
            "resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))\n"
            "sys.exit(0 if fifo_permitted() is False else 1)\n")
    r = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert isinstance(fifo_permitted(), bool)


def test_split_lines_ends_a_line_at_a_carriage_return():
    assert split_lines(b"a\nb\r\n\rbar 1\rbar 2\r") == ([b"a", b"b", b"bar 1"], b"bar 2\r")
    assert split_lines(b"bar 2\r" + b"\n") == ([b"bar 2"], b"")   # \r\n split across two reads
    assert split_lines(b"\n\n") == ([b"", b""], b"")               # blank lines stay
    assert split_lines(b"half") == ([], b"half")


class ListPrinter:
    """A honcho printer that keeps (arrival time, name, text)."""
    width = 0

    def __init__(self):
        self.got: list[tuple[float, str, str]] = []

    def write(self, message):
        data = message.data.decode() if isinstance(message.data, bytes) else message.data
        for line in data.splitlines():
            self.got.append((time.monotonic(), message.name, line))


def test_a_progress_bar_redrawn_in_place_reaches_the_log_as_it_is_drawn(tmp_path):
    """tqdm into a pipe redraws with \\r and no newline; each redraw must come through when drawn,
    not all at once at the end (as with honcho's readline). The child draws the next state only once
    the launcher's printer has passed on the last one (it touches got-<k>), so with line-at-a-newline
    reading it would wait in vain and exit 1."""
    bar = ("import pathlib, sys, time\n"
           f"d = pathlib.Path({str(tmp_path)!r})\n"
           "for k in range(4):\n"
           "    sys.stderr.write(f'\\rprogress {k}'); sys.stderr.flush()\n"
           "    deadline = time.monotonic() + 30\n"
           "    while not (d / f'got-{k}').exists():\n"
           "        if time.monotonic() > deadline: sys.exit(1)\n"
           "        time.sleep(0.01)\n"
           "sys.stderr.write('\\n')\n")

    class Acking(ListPrinter):
        def write(self, message):
            super().write(message)
            for _, name, line in self.got:
                if name == "bar" and line.startswith("progress "):
                    (tmp_path / f"got-{line.split()[1]}").touch()

    printer = Acking()
    manager = Manager(printer=printer)
    manager.add_process("bar", "exec " + shlex.join([sys.executable, "-c", bar]))
    manager.loop()
    assert manager._processes["bar"]["returncode"] == 0, printer.got
    assert [line for _, name, line in printer.got if name == "bar"] == [f"progress {k}" for k in range(4)]


def test_a_niced_service_is_unniced_when_stopped():
    """Stopping is everyone's business: the launcher gives a niced service niceness 0 (every thread)
    before its SIGTERM, so a niced viewer still saves within the 5 s on a loaded machine."""
    code = "import threading, time; threading.Thread(target=time.sleep, args=(30,)).start(); print('up', flush=True)"
    child = subprocess.Popen(["nice", "-n", "10", sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "up"
        tids = os.listdir(f"/proc/{child.pid}/task")
        niced = min(os.getpriority(os.PRIO_PROCESS, 0) + 10, 19)   # nice(1) adds to the runner's own niceness
        assert len(tids) == 2 and all(os.getpriority(os.PRIO_PROCESS, int(t)) == niced for t in tids)
        unnice(child.pid)
        # Lowering niceness needs CAP_SYS_NICE or RLIMIT_NICE: ask the kernel whether this user may.
        may = subprocess.run(["nice", "-n", "5", sys.executable, "-c",
                              "import os; os.setpriority(os.PRIO_PROCESS, 0, 0)"], capture_output=True).returncode == 0
        want = 0 if may else niced
        assert [os.getpriority(os.PRIO_PROCESS, int(t)) for t in tids] == [want, want]
    finally:
        child.kill()
        child.wait()


def test_a_service_that_ignores_sigterm_is_killed_and_marked_late(tmp_path):
    """KILL_WAIT (4 s) after the SIGTERM the launcher SIGKILLs what is left and marks it killed by
    us (the launcher then names it in its failure)."""
    ready = tmp_path / "ignoring"
    stubborn = (f"import pathlib, signal, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                f"pathlib.Path({str(ready)!r}).touch(); time.sleep(60)")
    # ends the set once the other one ignores SIGTERM (a fact, not a guessed delay)
    quitter = f"import pathlib, time\nwhile not pathlib.Path({str(ready)!r}).exists(): time.sleep(0.01)"
    manager = Manager(printer=ListPrinter())
    manager.add_process("stubborn", "exec " + shlex.join([sys.executable, "-c", stubborn]))
    manager.add_process("quitter", "exec " + shlex.join([sys.executable, "-c", quitter]))
    manager.loop()
    procs = manager._processes
    assert procs["quitter"]["returncode"] == 0 and "killed" not in procs["quitter"]
    assert procs["stubborn"]["returncode"] == -9 and procs["stubborn"].get("killed") is True


@pytest.mark.parametrize("result, rc", [("ok", 0), ("FAILED: the twin rejected plan 'p'; no drive moved", 1)])
def test_a_following_host_exits_with_the_runs_result(start_service, bus, result, rc):
    """`conductor --follow` (a deployment's host without the conductor) ends with the run's summary:
    0 for an ok run, 1 for a failed one, as the conductor itself does."""
    from schemas.gen import tsc_pb2 as tsc
    f = start_service("services.launch.conductor", "--follow")
    f.wait_for_output("conductor: following the run", timeout=30)
    pub = bus.publisher(topics.RUN_SUMMARY)
    wait_matched(pub)
    pub.put(tsc.RunSummary(fields={"result": result}))
    assert f.proc.wait(20) == rc, f.output()
    assert f"conductor: the run ended: {result}" in f.output()


def test_the_conductor_ends_only_once_the_recorder_and_the_viewer_hold_its_summary(start_service, bus, tmp_path,
                                                                                   capsys):
    """The set stops when the conductor returns: it waits for the recorder's and the viewer's
    status to count the summary (a fixed 0.5 s lost it to a niced viewer with a backlog), and
    says so, and stops anyway, when one of them never does."""
    import threading

    from services.launch import conductor
    xdg = {"XDG_CONFIG_HOME": str(tmp_path / "xdg-config"), "XDG_DATA_HOME": str(tmp_path / "xdg-data")}
    rec = start_service("services.recorder", "--out", str(tmp_path / "run.mcap"))
    viewer = start_service("services.viewer", "--save", str(tmp_path / "gone.rrd"), env=xdg)
    seen, never = conductor.Seen(), threading.Event()
    conductor.subscribe_all(bus, seen)
    seen.wait(lambda s: s.recorder is not None and s.viewer is not None, 60, "both statuses", never)
    assert viewer.stop() == 0                      # it reported during the run, and is gone now
    args = conductor.build_parser().parse_args(["--summary-timeout", "3"])
    t = time.monotonic()
    conductor.publish_summary(bus, seen, {"result": "ok"}, args, t, never)
    assert 3.0 <= time.monotonic() - t < 10
    assert "timed out after 3 s waiting for the recorder and the viewer to receive the summary; stopping anyway" \
        in capsys.readouterr().out
    assert seen.recorder.counters["run_summaries"] == 1

    viewer = start_service("services.viewer", "--save", str(tmp_path / "live.rrd"), env=xdg)
    old = seen.viewer
    seen.wait(lambda s: s.viewer is not old and s.viewer.counters["run_summaries"] == 0, 60, "the new viewer", never)
    args = conductor.build_parser().parse_args(["--summary-timeout", "60"])
    t = time.monotonic()
    conductor.publish_summary(bus, seen, {"result": "ok"}, args, t, never)
    assert time.monotonic() - t < 30, "the viewer's confirmation came late"
    assert seen.viewer.counters["run_summaries"] == 1
    assert "stopping anyway" not in capsys.readouterr().out
    assert viewer.stop() == 0 and rec.stop() == 0


def test_the_conductor_hears_the_actuator_refuse_an_approved_plan(bus, zenoh_port):
    """After the twin approves, the actuator may still refuse (a stale approval, another robot
    config): the conductor reads that from the actuator's status, where a refusal counted since the
    plan arrived names it, and ends the stage with the reason instead of waiting out the stream
    timeout. An older refusal, or one naming another plan, is not this plan's."""
    import threading

    from schemas.gen import tsc_pb2 as tsc
    from services.bus import Bus, make_config
    from services.launch import conductor
    seen, never = conductor.Seen(), threading.Event()
    with Bus.open("launch", make_config(zenoh_port)) as me:
        conductor.subscribe_all(me, seen)
        status, plans = bus.publisher(topics.ACTUATOR_STATUS), bus.publisher(topics.PLAN_CANDIDATE)
        wait_matched(status)
        wait_matched(plans)
        status.put(tsc.ActuatorStatus(plans_rejected=3, last_rejection="plan p: rejected by the twin: old news"))
        seen.wait(lambda s: s.actuator is not None, 10, "the first status", never)
        plan = tsc.Trajectory(name="p", joint_names=["a"])
        plan.points.add(t_s=0.0, positions_rad=[0.0])
        plans.put(plan)
        seen.wait(lambda s: s.plan is not None, 10, "the plan", never)
        assert seen.rejected_at_plan == 3 and not seen.actuator_refused
        status.put(tsc.ActuatorStatus(plans_rejected=3, last_rejection="plan p: rejected by the twin: old news"))
        status.put(tsc.ActuatorStatus(plans_rejected=4, last_rejection="plan p2: no verdict from the twin"))
        seen.wait(lambda s: s.actuator.plans_rejected == 4, 10, "another plan's refusal", never)
        assert not seen.actuator_refused
        why = "plan p: the twin approved it for robot config 'bhr-old', this actuator drives 'bhr'"
        status.put(tsc.ActuatorStatus(plans_rejected=5, last_rejection=why))
        seen.wait(lambda s: s.actuator.plans_rejected == 5, 10, "the refusal", never)
        assert seen.actuator_refused == why
