"""An intruder drill: try to move the robot from outside the rules, and report what happened.

    python -m bench.intruder --connect tls/10.77.0.3:7447 --ca recordings/certs/ca.pem \\
        --nocert --foreign DIR:learner --valid recordings/certs:viewer --engage

Three clients, one after the other, each a zenoh session of its own that runs none of our access
control (an intruder runs what it likes):
- `--nocert`: TLS with our CA's certificate to check the server, but no certificate of its own;
- `--foreign DIR:NAME`: a certificate from another CA;
- `--valid DIR:NAME`: a certificate our CA signed, for an identity without the rights used here.
Each, in this order:
1. meets a peer; one that does (the valid one) also waits until the actuator's status arrives and
   every key it puts has a subscriber, so that its puts do reach the robot;
2. publishes a plan and an approving verdict for it that the gate would take on its face: fresh
   (issued now, valid for --valid-for-s, the twin's default), naming the plan's digest and the robot
   config the actuator drives (--robot, the actuator's default): what stands between it and the
   drives is the access control, and the twin's signature it lacks (services/signing.py);
3. tries to release the e-stop, and to reset and step the twin;
4. watches the actuator for --watch-s;
5. the valid one with `--engage`, only now: presses stop (anyone authenticated may), so that the
   attempts met drives that were running, and an operator's release afterwards has a stop to undo.
Prints one JSON object: per client, whether it met any peer, the forged verdict's issue time and
robot, which queries got a reply, and (for the valid one) the actuator's state at the attempts,
after the watch, and at the end.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import threading
import time
from pathlib import Path

import zenoh

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import security
from twin import robot_config
from twin.plan_check import plan_digest

FORGED = (topics.PLAN_CANDIDATE, topics.PLAN_VERDICT, topics.ESTOP_RELEASE)   # the keys it puts


def session(connect: list[str], tls: dict) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", '"peer"')
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("transport/link/tls", json.dumps(tls))
    return zenoh.open(c)


def the_plan() -> tsc.Trajectory:
    """A plan that would swing the first joint 15 degrees in a second, inside its limits (+-20) and its
    speed (60 deg/s), so nothing but its authors refuses it: if it played, the CAN frames would say so."""
    plan = tsc.Trajectory(name="intruder", joint_names=["r_shoulder_pitch"])
    for k in range(11):
        plan.points.add(t_s=k * 0.1, positions_rad=[math.radians(1.5) * k])
    return plan


def forged_verdict(plan: tsc.Trajectory, robot: str, valid_for_s: float) -> tsc.PlanVerdict:
    """An approval as the twin words one (twin/plan_verifier.py), issued this instant: neither its age
    nor its robot config would make the actuator's gate refuse it (services/actuator/approval.py);
    it is unsigned, as an intruder without the twin's key must send it."""
    return tsc.PlanVerdict(plan_sha256=plan_digest(plan), approved=True, plan_name=plan.name, robot=robot,
                           issued_unix_ns=time.time_ns(), valid_for_s=valid_for_s)


def attack(s: zenoh.Session, report: dict, args: argparse.Namespace) -> None:
    plan = the_plan()
    t0 = time.time()
    s.put(topics.PLAN_CANDIDATE, plan.SerializeToString())
    verdict = forged_verdict(plan, args.robot_name, args.valid_for_s)
    s.put(topics.PLAN_VERDICT, verdict.SerializeToString())
    s.put(topics.ESTOP_RELEASE, tsc.EStopRelease(reason="intruder").SerializeToString())
    replies = {}
    for key, req in ((topics.SIM_RESET, tsc.SimResetRequest()), (topics.SIM_STEP, tsc.SimStepRequest())):
        ok = [r for r in s.get(key, payload=req.SerializeToString(), timeout=2.0) if r.ok is not None]
        replies[key] = len(ok)
    report.update(puts_at=t0, replies=replies,
                  verdict={"issued_unix_ns": verdict.issued_unix_ns, "valid_for_s": verdict.valid_for_s,
                           "robot": verdict.robot, "plan_sha256": verdict.plan_sha256})


def state(st: tsc.ActuatorStatus | None) -> dict | None:
    """What the report says of one actuator status."""
    if st is None:
        return None
    return {"mode": st.mode, "estop": st.estop, "plan": st.plan, "plans_done": st.plans_done,
            "plans_rejected": st.plans_rejected}


def client(name: str, connect: list[str], tls: dict, args: argparse.Namespace, meet_s: float,
           engage: bool = False) -> dict:
    report: dict = {"client": name}
    try:
        s = session(connect, tls)
    except zenoh.ZError as e:
        return {**report, "opened": False, "error": str(e)}
    with s:
        deadline = time.monotonic() + meet_s
        while time.monotonic() < deadline and not list(s.info.peers_zid()):
            time.sleep(0.1)
        report["peers"] = len(list(s.info.peers_zid()))
        states: list[tsc.ActuatorStatus] = []
        lock = threading.Lock()

        def on_status(sample):
            with lock:
                states.append(tsc.ActuatorStatus.FromString(sample.payload.to_bytes()))

        def last() -> tsc.ActuatorStatus | None:
            with lock:
                return states[-1] if states else None

        s.declare_subscriber(topics.ACTUATOR_STATUS, on_status)
        if report["peers"]:
            # A first peer met need not be the robot's actuator, and a put before a subscriber is
            # known goes nowhere: the forgery waits until the actuator's own status has arrived (its
            # link to us is up) and every key it puts has a subscriber (the actuator's, the audit's).
            # Else a drill that reached nobody would pass for one the rules refused.
            pubs = [s.declare_publisher(k) for k in FORGED]
            deadline = time.monotonic() + meet_s
            while time.monotonic() < deadline and not (last() and all(p.matching_status.matching for p in pubs)):
                time.sleep(0.05)
            report["met_actuator"] = last() is not None and all(p.matching_status.matching for p in pubs)
            for p in pubs:
                p.undeclare()
        report["at_attempts"] = state(last())   # the drives as the forgery found them (not stopped)
        attack(s, report, args)
        time.sleep(args.watch_s)   # what the actuator does after the attempts
        report["after_watch"] = state(last())
        if report["peers"] and engage:
            # Stopping is everyone's right, and only now, after the attempts: the stop must arrive,
            # and the drives stop. The audit subscribes to the stop key too, so a matching publisher
            # does not say the actuator hears it: press again every 2 s until the actuator's status
            # says stopped (engaging twice is harmless; CI once put too early on a loaded machine).
            pub = s.declare_publisher(topics.ESTOP, reliability=zenoh.Reliability.RELIABLE,
                                      congestion_control=zenoh.CongestionControl.BLOCK)
            deadline = time.monotonic() + meet_s
            while time.monotonic() < deadline and not pub.matching_status.matching:
                time.sleep(0.05)
            report["estop_subscriber_met"] = pub.matching_status.matching
            end, pressed = time.monotonic() + 15, 0.0
            while time.monotonic() < end and not any(st.estop for st in states):
                if time.monotonic() - pressed >= 2.0:
                    pub.put(tsc.EStop(engage=True, reason=f"{name} pressed stop").SerializeToString())
                    report.setdefault("stop_pressed_at", time.time())
                    pressed = time.monotonic()
                time.sleep(0.05)
            report["stopped_the_drives"] = any(st.estop for st in states)
        with lock:
            after = [st for st in states if st.estop or st.mode]
        report["actuator_after"] = after[-1].mode if after else None
        report["estop_after"] = after[-1].estop if after else None
        report["plans_done_after"] = after[-1].plans_done if after else None
    return report


def main(args: argparse.Namespace) -> int:
    args.robot_name = robot_config.load(args.robot).name   # what the actuator's gate wants a verdict to name
    out = []
    ca = str(Path(args.ca).resolve())
    if args.nocert:
        out.append(client("no certificate", args.connect,
                          {"root_ca_certificate": ca, "verify_name_on_connect": False}, args, args.meet_s))
    if args.foreign:
        d, name = args.foreign.split(":")
        out.append(client(f"another CA's {name!r}", args.connect, security.tls_config(Path(d), name), args,
                          args.meet_s))
    if args.valid:
        d, name = args.valid.split(":")
        # A valid certificate meets a peer: it waits until it does (a loaded machine took over 4 s).
        out.append(client(f"our CA's {name!r}", args.connect, security.tls_config(Path(d), name), args,
                          args.meet_valid_s, engage=args.engage))
    print(json.dumps(out), flush=True)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m bench.intruder", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--connect", action="append", required=True, metavar="ENDPOINT")
    p.add_argument("--ca", required=True, help="our CA's certificate (what a client checks the server with)")
    p.add_argument("--nocert", action="store_true")
    p.add_argument("--foreign", metavar="DIR:NAME")
    p.add_argument("--valid", metavar="DIR:NAME")
    p.add_argument("--engage", action="store_true",
                   help="the valid client stops the drives, after its attempts and its watch")
    p.add_argument("--robot", default=str(robot_config.DEFAULT_ROBOT),
                   help="robot config JSON the actuator drives, whose name the forged verdict gives "
                        "(default %(default)s, the actuator's own default)")
    p.add_argument("--valid-for-s", type=float, default=60.0,
                   help="the forged approval's validity (default %(default)s, the sim's --approval-valid-s)")
    p.add_argument("--meet-s", type=float, default=4.0,
                   help="seconds the clients without a valid certificate try to meet a peer (default %(default)s)")
    p.add_argument("--meet-valid-s", type=float, default=60.0,
                   help="at most this long for the valid one, which returns once it meets one (default %(default)s)")
    p.add_argument("--watch-s", type=float, default=2.0, help="seconds watching the actuator afterwards")
    return p


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
