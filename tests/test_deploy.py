"""Several hosts: `make up` split over real network namespaces, over mutual TLS with the rules the
registry generates, while an intruder on the same switch tries to move the robot.

    shelf-pc: shelf (+ emulator)   trainer: learner   robot: sim, actuator, recorder, audit, conductor
    intruder: no certificate / another CA's / ours, for the viewer (no right to plan, release, step)

Each host runs `python -m services.launch up --hosts FILE --host NAME`, its share of the set, as
`make up HOSTS=FILE HOST=NAME` would. The lab (bench/lab.py) is a switch namespace with one veth
cable per host; nothing is joined to the machine's own namespace, and it is deleted afterwards,
processes and all, however the test ends.
"""
from __future__ import annotations

import json
import os
import re
import struct
import subprocess
import sys
import time
from pathlib import Path

import json5
import pytest

from bench.lab import Lab
from conftest import ROOT, LaunchRun, wait_until
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import security
from services.bus import free_port
from services.launch import deploy
from services.launch.__main__ import RT_PRIORITY
from twin import robot_config
from twin.recording import read_messages, scan

WHY_NOT = Lab.unavailable()
pytestmark = [pytest.mark.skipif(WHY_NOT is not None, reason=f"no network namespaces here: {WHY_NOT}"),
              pytest.mark.timeout(900)]

HOSTS = ["shelf-pc", "trainer", "robot", "intruder"]
SHARES = {"shelf-pc": ["shelf"], "trainer": ["learner", "viewer"],
          "robot": ["sim", "actuator", "recorder", "audit", "launch"]}
RUN_TIMEOUT_S = 720


def write_deployment(path: Path, lab: Lab, port: int, tls: Path | None) -> Path:
    hosts = {h: {"address": lab.address(h), "services": s} for h, s in SHARES.items()}
    path.write_text(json.dumps({"port": port, **({"tls": str(tls)} if tls else {}), "hosts": hosts}, indent=1))
    return path


def test_a_deployment_file_is_checked_against_the_registry(tmp_path):
    good = tmp_path / "good.json5"
    good.write_text("""{ // comments allowed: JSON5
      port: 7447, tls: "certs",
      hosts: {
        "shelf-pc": {address: "10.0.0.1", services: ["shelf"]},
        robot: {address: "10.0.0.2", services: ["sim", "actuator", "recorder", "audit", "launch", "learner", "viewer"]},
      },
    }""")
    d = deploy.load(good)
    assert d.where("actuator") == "robot" and d.tls == (Path.cwd() / "certs").resolve()
    assert d.env("shelf-pc") == {"TSC_ADDRESS": "10.0.0.1", "TSC_ZENOH_PORT": "7447",
                                 "TSC_CONNECT": "tls/10.0.0.1:7447,tls/10.0.0.2:7447", "TSC_HOST": "shelf-pc",
                                 "TSC_TLS_DIR": str(d.tls)}
    data = json5.loads(good.read_text())

    def bad(mutate, match):
        d2 = json.loads(json.dumps(data))
        mutate(d2)
        p = tmp_path / "bad.json5"
        p.write_text(json.dumps(d2))
        with pytest.raises(deploy.DeploymentError, match=match):
            deploy.load(p)

    bad(lambda d2: d2["hosts"]["robot"]["services"].remove("audit"), "the registry names audit, which no host runs")
    bad(lambda d2: d2["hosts"]["shelf-pc"]["services"].append("sim"), "'sim' is on both")
    bad(lambda d2: d2["hosts"]["shelf-pc"]["services"].append("ros"), "'ros', which the registry does not name")
    bad(lambda d2: d2["hosts"]["shelf-pc"].update(address="shelf.local"), "not an IP address")
    bad(lambda d2: d2["hosts"]["shelf-pc"].update(address="10.0.0.2"), "share an address")
    bad(lambda d2: d2.update(hsts={}), "unknown field")
    # the command line says the same, exit 2
    r = subprocess.run([sys.executable, "-m", "services.launch", "up", "--hosts", str(good), "--host", "nowhere"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "no host 'nowhere'" in r.stderr
    r = subprocess.run([sys.executable, "-m", "services.launch.deploy", "check", str(good)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "robot" in r.stdout and "mutual TLS" in r.stdout


def rpdo_targets(mcap: Path) -> list[tuple[float, int, int]]:
    """(wall s, node, target counts) of every RPDO1 the actuator sent, from the recorded CAN frames."""
    out = []
    for m in read_messages(mcap):
        if m.key == topics.CAN_FRAMES:
            for f in tsc.CanFrames.FromString(m.data).frames:
                if not f.is_rx and 0x201 <= f.arbitration_id <= 0x27F and len(f.data) >= 6:
                    out.append((f.timestamp_s, f.arbitration_id - 0x200, struct.unpack_from("<Hi", f.data)[1]))
    return out


def rpdo_controlwords(mcap: Path) -> list[tuple[float, int]]:
    """(wall s, controlword) of every RPDO1 the actuator sent: CiA 402 quick stop is bits 1-2 = 0b01."""
    return [(f.timestamp_s, struct.unpack_from("<H", f.data)[0]) for m in read_messages(mcap)
            if m.key == topics.CAN_FRAMES for f in tsc.CanFrames.FromString(m.data).frames
            if not f.is_rx and 0x201 <= f.arbitration_id <= 0x27F and len(f.data) >= 6]


# The whole three-host flow takes ~95 s, a tenth of `make test`: it runs in `make soak` (CI runs both),
# beside the link faults that reuse its lab.
@pytest.fixture(scope="module")
def lab_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("lab")
    site, foreign = tmp / "site", tmp / "foreign"
    security.make_certs(site)
    security.make_certs(foreign, ["learner"], ca_name="another CA")
    port = free_port()
    root_links = subprocess.run(["ip", "-o", "link"], capture_output=True, text=True).stdout.count("\n")
    with Lab(HOSTS) as lab:
        spec = write_deployment(tmp / "lab.json5", lab, port, site)
        runs = {h: LaunchRun("up", ["--hosts", str(spec), "--host", h, "--no-viewer", "--out-dir", str(tmp / h)],
                             port, env={"BUDGET": ""}, prefix=("ip", "netns", "exec", lab.ns(h)))
                for h in SHARES}
        facts: dict = {"tmp": tmp, "runs": runs, "lab_namespaces": lab.namespaces()}
        try:
            runs["robot"].wait_for("actuator: drives operation enabled", 180)
            runs["trainer"].wait_for("learner: waiting for demonstrations", 180)
            robot = f"tls/{lab.address('robot')}:{port}"
            # The intruder, while the demonstration is taken and the learner trains.
            drill = lab.run("intruder", [sys.executable, "-m", "bench.intruder", "--connect", robot,
                                         "--ca", str(site / "ca.pem"), "--nocert", "--foreign", f"{foreign}:learner",
                                         "--valid", f"{site}:viewer", "--engage"],
                            timeout=120, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)))
            assert drill.returncode == 0, drill.stdout + drill.stderr
            (tmp / "drill.json").write_text(drill.stdout)   # beside the hosts' logs, for whoever reads a failure
            facts["drill"] = json.loads(drill.stdout.strip().splitlines()[-1])
            facts["drill_end"] = time.time()
            # The intruder forged first and pressed stop after, and its stop held; an operator (robot's
            # console, operator identity) releases it.
            release = lab.run("robot", [sys.executable, "-m", "services.operator", "release", "--reason",
                                        "cell checked"], timeout=60, cwd=ROOT,
                              env=dict(os.environ, PYTHONPATH=str(ROOT), **deploy.load(spec).env("robot")))
            facts["release"] = release
            facts["released_at"] = time.time()
            facts["rc"] = {h: r.wait(RUN_TIMEOUT_S) for h, r in runs.items()}
        except BaseException:
            for h, r in runs.items():
                r.kill()
                (tmp / f"{h}.log").write_text(r.log)
            raise
        for h, r in runs.items():
            r.kill()
            (tmp / f"{h}.log").write_text(r.log)
    facts["netns_after"] = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    facts["root_links_delta"] = subprocess.run(["ip", "-o", "link"], capture_output=True,
                                               text=True).stdout.count("\n") - root_links
    return facts


@pytest.mark.soak
def test_the_whole_flow_runs_across_the_hosts(lab_run):
    runs = lab_run["runs"]
    assert lab_run["rc"] == {"shelf-pc": 0, "trainer": 0, "robot": 0}, {h: r.log[-3000:] for h, r in runs.items()}
    robot = runs["robot"].log
    assert "result                           ok" in robot, robot[-4000:]
    assert "plan_verdict                     approved" in robot
    for h in ("shelf-pc", "trainer"):   # every host's share ended with the run, on its own
        assert "conductor: the run ended: ok" in runs[h].log
    assert "mutual TLS" in robot and "learner: waiting for demonstrations" in runs["trainer"].log
    # the summary names every host's clock against the conductor's (one kernel's clock here: ~0, measured)
    offsets = re.search(r"clock_offsets_ms +(.+)", robot)
    assert offsets, robot[-4000:]
    measured = dict(re.findall(r"([\w-]+) ([+-]\d+\.\d+) \+- \d+\.\d+", offsets.group(1)))
    assert set(measured) == {"shelf-pc", "trainer", "robot"}, offsets.group(1)
    assert all(abs(float(v)) < 5.0 for v in measured.values()), offsets.group(1)


@pytest.mark.soak
def test_the_intruder_moves_nothing_and_is_seen(lab_run):
    """The drill (bench/intruder.py) forges a fresh approving verdict for the robot config the actuator
    drives, at drives that are running (the viewer presses stop only after its attempts): nothing moves
    until the operator's release, and then the learner's approved plan does move them."""
    by = {c["client"]: c for c in lab_run["drill"]}
    nocert, foreign, valid = by["no certificate"], by["another CA's 'learner'"], by["our CA's 'viewer'"]
    # Without a certificate our CA signed there is no session at all: no peer, no reply.
    assert nocert["peers"] == 0 and foreign["peers"] == 0
    assert nocert["replies"] == foreign["replies"] == {topics.SIM_RESET: 0, topics.SIM_STEP: 0}
    # Ours, for the viewer: it joins and reaches the actuator before it forges anything ...
    assert valid["peers"] > 0 and valid["met_actuator"] is True, valid
    # ... with a verdict that only the access control refuses: issued as it was sent, not expired,
    # naming the robot config of these drives (the gate's other checks would pass it) ...
    forged = valid["verdict"]
    assert abs(forged["issued_unix_ns"] / 1e9 - valid["puts_at"]) < 5 and forged["valid_for_s"] >= 30, forged
    assert forged["robot"] == robot_config.load().name, forged
    # ... at drives that were running, not stopped: a stop was no part of why nothing played ...
    assert valid["at_attempts"] and valid["at_attempts"]["estop"] is False, valid["at_attempts"]
    watched = valid["after_watch"]
    assert watched["estop"] is False and watched["plans_done"] == 0 and watched["plan"] != "intruder", watched
    assert watched["mode"] not in ("ramp", "plan"), watched
    assert valid["replies"] == {topics.SIM_RESET: 0, topics.SIM_STEP: 0}
    # ... and only then it stops the drives (everyone's right), which the operator's release undoes.
    assert valid["stopped_the_drives"] is True and valid["stop_pressed_at"] > valid["puts_at"], valid
    assert valid["estop_after"] is True and valid["plans_done_after"] == 0, valid
    assert lab_run["release"].returncode == 0, lab_run["release"].stdout + lab_run["release"].stderr
    assert "the actuator confirms: e-stop released" in lab_run["release"].stdout

    mcap = next((lab_run["tmp"] / "robot").glob("*.mcap"))
    # Nothing moved from the intruder's first attempt until the operator's release (read from the CAN
    # frames: through the attempts with the drives enabled, and through the stop after them), and
    # afterwards the approved plan did move the drives: the check can fail.
    targets = rpdo_targets(mcap)
    attack_from = min(c["puts_at"] for c in lab_run["drill"] if "puts_at" in c)
    held = {}
    for t, node, target in targets:
        if attack_from <= t <= lab_run["released_at"]:
            held.setdefault(node, set()).add(target)
    assert held and all(len(v) == 1 for v in held.values()), {n: sorted(v)[:5] for n, v in held.items()}
    moved = {node for t, node, target in targets if t > lab_run["released_at"] and target not in held[node]}
    assert moved, "the approved plan never moved a drive"
    # On the wire, too, the drives were enabled when the forgeries came and stopped only after the
    # viewer's (a stopped drive gets the quick stop in every cycle's RPDO until it is released).
    quick_stops = [t for t, cw in rpdo_controlwords(mcap)
                   if cw & 0x06 == 0x02 and attack_from <= t <= lab_run["released_at"]]
    assert quick_stops and min(quick_stops) > valid["puts_at"], (quick_stops[:3], attack_from, valid["puts_at"])
    statuses = [tsc.ActuatorStatus.FromString(m.data) for m in read_messages(mcap) if m.key == topics.ACTUATOR_STATUS]
    assert statuses[-1].plans_done == 1 and statuses[-1].plans_rejected == 0, statuses[-1]

    # The denials are visible: the audit's last status names who tried what.
    audits = [tsc.SecurityAudit.FromString(m.data) for m in read_messages(mcap) if m.key == topics.AUDIT_STATUS]
    assert audits and audits[-1].access_control
    refused = {(d.identity, d.action, d.key) for d in audits[-1].denials}
    for want in [("viewer", "Put", topics.PLAN_CANDIDATE), ("viewer", "Put", topics.PLAN_VERDICT),
                 ("viewer", "Put", topics.ESTOP_RELEASE), ("viewer", "Query", topics.SIM_STEP),
                 ("viewer", "Query", topics.SIM_RESET)]:
        assert want in refused, (want, sorted(refused))
    assert not any(d.identity in ("learner", "sim", "actuator", "operator", "launch", "shelf") and
                   d.key in (topics.PLAN_CANDIDATE, topics.PLAN_VERDICT, topics.ESTOP_RELEASE) for d in audits[-1].denials)
    # ... and the handshakes refused at the robot's door are in its output (whichever service held it)
    robot = lab_run["runs"]["robot"].log
    assert "peer sent no certificates" in robot, robot[-3000:]
    assert "zenoh_link_tls::unicast" in robot


@pytest.mark.soak
def test_the_lab_leaves_nothing_behind(lab_run):
    left = [ns for ns in lab_run["lab_namespaces"] if ns in lab_run["netns_after"]]
    assert not left, left
    assert lab_run["root_links_delta"] == 0   # no interface ever appeared in the machine's own namespace


# ---- link faults (make soak) -------------------------------------------------------------

# The trainer's side of the drill: as the learner it streams tsc/learner/step at 50 Hz (its sequence
# numbers let the robot's recorder and viewer count what a cut loses), proposes the shipped
# demonstration as a plan once the actuator is up, and notes the wall time of every drive feedback
# sample it receives (250 Hz), so the test can tell when the session came back after the cable did.
TRAINER = r"""
import argparse, sys, time
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.bus import Bus, add_bus_args, config_from_args
sys.path.insert(0, "tests")
from test_plan_verifier import demo_plan
parser = argparse.ArgumentParser()
add_bus_args(parser)
args = parser.parse_args([])            # the host's bus settings, from the deployment's environment
out = open(sys.argv[1], "w", buffering=1)
with Bus.open("learner", config_from_args(args)) as bus:
    bus.subscribe(topics.ACTUATOR_FEEDBACK, lambda m, meta: out.write(f"feedback {time.time():.4f}\n"))
    step = bus.publisher(topics.LEARNER_STEP)
    while "actuator" not in bus.alive():
        time.sleep(0.1)
    plan = bus.publisher(topics.PLAN_CANDIDATE)
    plan.wait_matched(30)
    time.sleep(1.0)
    plan.put(demo_plan("drill", duration_s=8.0))
    out.write(f"planned {time.time():.4f}\n")
    k = 0
    while True:
        step.put(tsc.LearnerStep(global_step=k)); k += 1
        time.sleep(0.02)
"""


def feedback_after(path: Path, t: float) -> float | None:
    for line in path.read_text().splitlines():
        what, stamp = line.split()
        if what == "feedback" and float(stamp) > t:
            return float(stamp)
    return None


@pytest.mark.soak
def test_link_faults_plan_plays_mirror_holds_sessions_rejoin(tmp_path):
    """Pull the trainer's cable while the drives play its plan, and the shelf-pc's while they mirror
    the demonstrator; mend each after 5 s (past the 3 s lease across hosts: the sessions drop)."""
    from conftest import ServiceProcess
    site = tmp_path / "site"
    security.make_certs(site)
    port = free_port()
    with Lab(["shelf-pc", "trainer", "robot"]) as lab:
        spec = deploy.load(write_deployment(tmp_path / "lab.json5", lab, port, site))
        started: list[ServiceProcess] = []

        def start(host: str, module: str, *args: str) -> ServiceProcess:
            p = ServiceProcess(module, list(args), port, tmp_path / f"{host}-{module}-{len(started)}.log",
                               env=spec.env(host), prefix=("ip", "netns", "exec", lab.ns(host)))
            started.append(p)
            return p

        try:
            mcap = tmp_path / "robot.mcap"
            # No conductor here: the robot's reference clock by hand, which every host measures itself against
            start("robot", "services.launch.clock", "serve").wait_for_output("clock: the reference clock", 60)
            rec = start("robot", "services.recorder", "--out", str(mcap))
            viewer = start("robot", "services.viewer", "--save", str(tmp_path / "robot.rrd"))
            start("robot", "services.sim")
            # The robot's drives, on its own CAN bus (kept through the restart below), and the actuator at the
            # cycle's real-time priority, as the launcher starts them: at normal priority, beside three hosts'
            # services on 2 cores, the drives' process once went unscheduled for 75 cycles (a drive fault).
            rt = ("--rt-priority", str(RT_PRIORITY))
            start("robot", "emulators.drives", *rt)
            act = start("robot", "services.actuator", *rt)
            link = f"/tmp/tsc-shelf-drill-{port}"
            start("shelf-pc", "emulators.shelf", "--link", link, "--lead-in", "1", "--at-end", "loop")
            start("shelf-pc", "services.shelf", "--port", link)
            rec.wait_for_output("recorder: recording", 90)
            act.wait_for_output("actuator: drives operation enabled", 120)
            seen = tmp_path / "trainer.txt"
            trainer = subprocess.Popen(["ip", "netns", "exec", lab.ns("trainer"), sys.executable, "-c", TRAINER, str(seen)],
                                       cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT), TSC_IDENTITY="learner",
                                                          **spec.env("trainer")),
                                       stdout=open(tmp_path / "trainer.log", "wb"), stderr=subprocess.STDOUT)
            lab.procs.append(trainer)

            # 1. the plan plays on while the trainer is cut off
            act.wait_for_output("actuator: plan: playing plan drill", 90)
            cut = lab.cut("trainer")
            act.wait_for_output("actuator: done: plan drill finished", 30)   # the cable still out
            played_on_cut_s = time.monotonic() - cut   # the 8 s plan's last seconds, with the trainer gone
            time.sleep(max(0.0, 5.0 - (time.monotonic() - cut)))
            lab.mend("trainer")
            mended_wall = time.time()
            wait_until(lambda: feedback_after(seen, mended_wall) or trainer.poll() is not None, 30,
                       "the trainer's session back (feedback)")
            assert trainer.poll() is None, (tmp_path / "trainer.log").read_text()[-3000:]
            rejoin_plan = feedback_after(seen, mended_wall) - mended_wall

            # 2. mirror mode: the shelf-pc cut off holds the drives by watchdog; they follow again after
            act.stop()
            act = start("robot", "services.actuator", "--mode", "mirror", *rt)
            act.wait_for_output("actuator: mirror:", 120)
            cut = lab.cut("shelf-pc")
            held = act.wait_for_output("actuator: hold:", 10)
            time.sleep(5.0)
            lab.mend("shelf-pc")
            mirrored_again = time.monotonic()
            wait_until(lambda: act.output().count("actuator: mirror:") >= 2, 30, "the drives following again")
            rejoin_mirror = time.monotonic() - mirrored_again
            assert act.stop() == 0
            assert viewer.stop() == 0
            assert rec.stop() == 0
        finally:
            for p in started:
                p.stop()
    assert played_on_cut_s > 3.0, f"the plan ended {played_on_cut_s:.1f} s into the cut: it hardly played cut off"
    assert "silent" in held or "watchdog" in held or "no sample" in held, held[-2000:]
    stats = scan(mcap)
    gaps = {k: int(v) for k, v in stats.metadata["tsc.gaps"].items() if int(v)}
    assert gaps.get(topics.LEARNER_STEP, 0) >= 100, gaps   # 5 s of a 50 Hz stream at least, lost in the cut
    assert gaps.get(topics.SHELF_JOINTS, 0) >= 500, gaps   # and 5 s of the 200 Hz shelf
    viewer_gaps = max(tsc.ServiceStatus.FromString(m.data).counters["gaps"] for m in read_messages(mcap)
                      if m.key == topics.VIEWER_STATUS)
    assert viewer_gaps >= 2, viewer_gaps
    print(f"link faults: re-join after the trainer's cable {rejoin_plan:.2f} s, the mirror after the shelf-pc's "
          f"{rejoin_mirror:.2f} s; gaps {gaps}, viewer {viewer_gaps}")
    assert rejoin_plan < 10 and rejoin_mirror < 10
