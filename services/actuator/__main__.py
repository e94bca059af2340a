"""Actuator: streams planned or mirrored joint angles to CiA 402 servo drives over CANopen.

Every 4 ms (the robot config's cycle) it sends a SYNC and one RPDO per drive carrying the
controlword and a target position (0x607A, cyclic synchronous position mode), and reads
statusword and actual position back from the drives' TPDOs. Every set-point goes through one
safety guard (joint limits, velocity and acceleration limits); plans with NaN/inf, times that
don't increase or unknown joints are rejected before anything moves.

The twin is the gate (approval.py): a candidate on tsc/plan/candidate plays only once the sim's
verdict on tsc/plan/verdict approves its content digest for this --robot config; a rejection is
refused with the twin's reasons, one on another robot config with the names of both configs,
and a candidate without a verdict within --approval-wait s is refused too. Where the deployment
has a CA (--tls DIR, or --approval-ca FILE on a bus without TLS), a verdict counts only with the
twin's signature (services/signing.py): unsigned, forged or altered ones are refused as they arrive
and counted (verdicts_refused). --no-twin plays every valid candidate, and says so in the status. While a plan plays, the twin watches the drives'
feedback and sends tsc/actuator/estop when they diverge from its prediction.

  in:  tsc/plan/candidate + tsc/plan/verdict (plan mode), tsc/twin/joints + tsc/twin/gate
       (mirror mode), tsc/actuator/estop
  out: tsc/actuator/command, tsc/actuator/feedback, tsc/actuator/status, tsc/can/frames

The drives are another process, real or emulated: by default this run's emulated bus
(python-can udp_multicast on the run's port, services/canbus.py), where `python -m
emulators.drives` answers as real drives would; --can socketcan:can0 is the real robot.

    python -m emulators.drives & python -m services.actuator  # emulated drives, plan mode
    python -m services.actuator --mode mirror                 # follow the twin live
    python -m services.actuator --can socketcan:can0 --rt-priority 40 --cpu 1   # the real robot
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.JointState_pb2 import JointState
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.Log_pb2 import Log

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import canbus, clock, realtime
from services.actuator.approval import ApprovalMatcher
from services.actuator.master import BringUpError, DriveMaster, FrameTap
from services.actuator.safety import PlanRejected
from services.actuator.streaming import ActuatorCore, StreamConfig, set_realtime_hints
from services.signing import CLOCK_SKEW_S, MAX_AGE_S, SignatureError, VerdictVerifier
from services.bus import FOXGLOVE_LEVEL, Bus, add_bus_args, config_from_args, setup_logging
from twin import robot_config

log = logging.getLogger("tsc.actuator")


class BusSink:
    """ActuatorCore outputs -> the Zenoh bus."""

    def __init__(self, bus: Bus, names: tuple[str, ...], channel: str):
        self.bus, self.names, self.channel = bus, names, channel
        self.command = bus.publisher(topics.ACTUATOR_COMMAND)
        self.feedback = bus.publisher(topics.ACTUATOR_FEEDBACK)
        self.frames = bus.publisher(topics.CAN_FRAMES)
        self.status_pub = bus.publisher(topics.ACTUATOR_STATUS)
        self.log = bus.publisher(topics.log_key("actuator"))

    def _joints(self, stamp_ns: int, values: np.ndarray) -> JointStates:
        msg = JointStates(joints=[JointState(name=n, position=float(v)) for n, v in zip(self.names, values)])
        msg.timestamp.FromNanoseconds(stamp_ns)
        return msg

    def cycle(self, stamp_ns, command, actual, frames) -> None:
        self.command.put(self._joints(stamp_ns, command), stamp_ns)
        self.feedback.put(self._joints(stamp_ns, actual), stamp_ns)
        if frames:
            batch = tsc.CanFrames(channel=self.channel)
            for f in frames:
                batch.frames.add(arbitration_id=f.arbitration_id, is_extended_id=f.is_extended_id,
                                 data=bytes(f.data), is_rx=f.is_rx, timestamp_s=f.timestamp)
            self.frames.put(batch, stamp_ns)

    def status(self, msg) -> None:
        self.status_pub.put(msg)

    def say(self, level: int, text: str) -> None:
        # One clean line on stdout (the launcher waits for some of them) and one on tsc/log/actuator;
        # not bus.log(), which would print it a second time through logging.
        print(text, flush=True)
        msg = Log(level=FOXGLOVE_LEVEL.get(level, Log.INFO), message=text, name="actuator")
        msg.timestamp.FromNanoseconds(clock.now_ns())
        self.log.put(msg)


def parse_fault_drill(spec: str) -> tuple[int, float, int]:
    """NODE@SECONDS[:CODE] -> (node id, seconds after enable, EMCY code)."""
    node, _, rest = spec.partition("@")
    at, _, code = rest.partition(":")
    return int(node), float(at), int(code, 0) if code else 0x2310


DRILLS = ("block", "silence")


def parse_plan_drill(spec: str) -> tuple[str, int, float]:
    """KIND:NODE@SECONDS -> (block|silence, node id, seconds after the first plan starts playing)."""
    kind, _, rest = spec.partition(":")
    node, _, at = rest.partition("@")
    if kind not in DRILLS or not node or not at:
        raise argparse.ArgumentTypeError(f"--drill {spec!r}: expected KIND:NODE@SECONDS, KIND one of {DRILLS}")
    return kind, int(node), float(at)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m services.actuator", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default=str(robot_config.DEFAULT_ROBOT),
                    help="robot config JSON: node id, EDS file and limits per joint (default %(default)s)")
    ap.add_argument("--can", default="",
                    help="the drives' bus, INTERFACE[:CHANNEL][,KEY=VALUE...]: socketcan:can0 (real drives; SYNC "
                         "from the kernel's broadcast manager), any python-can interface, e.g. "
                         "pcan:PCAN_USBBUS1,bitrate=1000000; default: this run's emulated bus, " + canbus.RUN_SPEC_HELP)
    ap.add_argument("--bitrate", type=int, default=0,
                    help="CAN bitrate in bit/s for interfaces that set it (SocketCAN: set with `ip link`)")
    ap.add_argument("--mode", choices=("plan", "mirror"), default="plan",
                    help="plan: play each tsc/plan/candidate; mirror: follow tsc/twin/joints live (default %(default)s)")
    ap.add_argument("--watchdog-ms", type=float, default=50.0,
                    help="mirror mode: hold the drives when no valid sample came for this long (default %(default)s)")
    ap.add_argument("--clock-tolerance-ms", type=float, default=None, metavar="MS",
                    help="across hosts, mirror mode: the most this clock and the source's may disagree, measured "
                         "(services/clock.py), before samples are refused (default: a quarter of --watchdog-ms)")
    ap.add_argument("--mirror-source", default="sim",
                    help=f"mirror mode: service whose liveliness token {topics.ALIVE}/<name> must stay (default %(default)s)")
    ap.add_argument("--status-hz", type=float, default=2.0, help=f"{topics.ACTUATOR_STATUS} rate (default %(default)s)")
    ap.add_argument("--can-log", metavar="FILE",
                    help="also write every CAN frame to a python-can log (.log, .asc, .blf), replayable "
                         "with `python -m can.player FILE`")
    ap.add_argument("--no-kernel-sync", action="store_true",
                    help="socketcan: send SYNC from the cycle thread instead of the kernel broadcast manager")
    realtime.add_args(ap, "the cycle thread")
    ap.add_argument("--no-gc-in-slack", action="store_true",
                    help="leave Python's garbage collector automatic (by default it runs only in a cycle's slack)")
    ap.add_argument("--bare-loop", action="store_true",
                    help="also run the bare loop (python -m services.realtime --bare-loop) at the cycle's priority "
                         "and CPU, and report its figures beside the cycle's in the status")
    ap.add_argument("--drive-silence-ms", type=float, default=300.0, metavar="MS",
                    help="a drive with no TPDO for this long is lost: the drives stop (default %(default)s, a "
                         "CANopen heartbeat consumer's span)")
    ap.add_argument("--boot-wait", type=float, default=20.0, metavar="S",
                    help="how long a drive may take to answer its first SDO (drives powered up with the actuator, "
                         "or their emulator started beside it, are still booting) (default %(default)s)")
    ap.add_argument("--fault-drill", metavar="NODE@SECONDS[:CODE]",
                    help="emulated drives only: make drive NODE fault SECONDS after enable with EMCY CODE "
                         "(default 0x2310 over-current; written by SDO to the emulator's 0x2001), to exercise "
                         "the fault path")
    ap.add_argument("--drill", type=parse_plan_drill, metavar="KIND:NODE@SECONDS",
                    help="emulated drives only: SECONDS into the first plan, drive NODE is blocked (block: the "
                         "joint jams; SDO 0x2002) or stops answering (silence; SDO 0x2003), to exercise the twin's watch")
    ap.add_argument("--no-twin", action="store_true",
                    help="plan mode without the twin's approval: every valid candidate plays (shown in the status, "
                         "the run summary and the recording); for bench work on drives only")
    ap.add_argument("--approval-wait", type=float, default=10.0, metavar="S",
                    help="seconds a candidate waits for the twin's verdict before it is refused (default %(default)s)")
    ap.add_argument("--approval-max-age", type=float, default=MAX_AGE_S, metavar="S",
                    help="an approval older than this is refused whatever its own validity (default %(default)s)")
    ap.add_argument("--approval-ca", metavar="FILE", type=Path, default=os.environ.get("TSC_APPROVAL_CA") or None,
                    help="only verdicts signed by a twin certificate of this CA count (env TSC_APPROVAL_CA; "
                         "default with --tls DIR: DIR/ca.pem; without either, the access control, if any, is the "
                         "only check)")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    add_bus_args(ap)
    return ap


def main(args: argparse.Namespace) -> int:
    setup_logging("actuator", args.verbose)
    if not args.verbose:   # canopen and python-can log every SDO and NMT step at INFO
        logging.getLogger("canopen").setLevel(logging.WARNING)
        logging.getLogger("can").setLevel(logging.WARNING)
        # an SDO that times out is logged by canopen as an ERROR ("Transfer aborted by client"), once per
        # try of a booting drive: the master names each failed SDO itself, with the drive and the fix
        logging.getLogger("canopen.sdo.client").setLevel(logging.CRITICAL)
    logging.getLogger("canopen.profiles.p402").setLevel(logging.ERROR)  # we set 0x6060 by SDO on purpose
    set_realtime_hints()
    cfg = robot_config.load(args.robot)
    try:
        spec = canbus.parse_can(args.can or canbus.emulated_spec(args.zenoh_port))
    except ValueError as e:
        print(f"actuator: {e}", file=sys.stderr, flush=True)
        return 2
    if spec.interface == "virtual":
        print("actuator: --can virtual reaches only buses inside this process, where no drive answers: run "
              "`python -m emulators.drives` and leave --can out (this run's emulated bus), or name real drives",
              file=sys.stderr, flush=True)
        return 2
    if (args.fault_drill or args.drill) and not spec.emulated_elsewhere:
        print(f"actuator: --fault-drill and --drill are for emulated drives only, not {spec}", file=sys.stderr, flush=True)
        return 2
    iface_name = str(spec)
    try:
        can_bus = canbus.open_bus(spec, **({"bitrate": args.bitrate} if args.bitrate else {}))
    except canbus.BusOpenError as e:   # one line: the cause and its fix
        print(f"actuator: {e}", file=sys.stderr, flush=True)
        return 2
    if args.rt_priority > 0:   # the cycle thread takes its own levers; memory is the process's
        try:
            realtime.lock_memory()
        except OSError as e:
            print(f"actuator: mlockall refused ({e}); going on without it", flush=True)
    tap = FrameTap(args.can_log)
    master = DriveMaster(cfg, can_bus, tap, kernel_sync=spec.interface == "socketcan" and not args.no_kernel_sync,
                         boot_wait_s=args.boot_wait)
    cycles = lambda ms: max(1, round(ms / 1000.0 / cfg.cycle_s))
    scfg = StreamConfig(mode=args.mode, watchdog_s=args.watchdog_ms / 1000.0, status_period_s=1.0 / args.status_hz,
                        rt_priority=args.rt_priority, cpus=tuple(args.cpu or ()),
                        gc_slack_s=0.0 if args.no_gc_in_slack else StreamConfig.gc_slack_s,
                        drive_silence_cycles=cycles(args.drive_silence_ms))

    ca = args.approval_ca or (Path(args.tls) / "ca.pem" if args.tls else None)
    try:
        verifier = VerdictVerifier.from_file(ca) if ca is not None and not args.no_twin else None
    except SignatureError as e:
        print(f"actuator: {e}", file=sys.stderr, flush=True)
        return 2
    with Bus.open("actuator", config_from_args(args)) as bus:
        shutdown = bus.install_signal_handlers()
        # Across hosts the twin's stamps are believed only as far as both clocks are measured (services/clock.py).
        clocks = clock.ClockBook()
        bus.subscribe(topics.CLOCK, clocks.see)
        twin = topics.topic(topics.PLAN_VERDICT).producer
        approvals = ApprovalMatcher(cfg.name, required=not args.no_twin, wait_s=args.approval_wait,
                                    max_age_s=args.approval_max_age, verifier=verifier, clock=clock.now_ns,
                                    clock_why=lambda: clocks.why_not(twin, int(CLOCK_SKEW_S * 1e9)))
        mirror_tolerance_ns = int((args.clock_tolerance_ms if args.clock_tolerance_ms is not None
                                   else args.watchdog_ms / 4) * 1e6)
        if bus.clock_sync is not None:   # published with our own figures: what our checks tolerate
            bus.clock_sync.tolerance_ns = lambda: mirror_tolerance_ns if args.mode == "mirror" else int(CLOCK_SKEW_S * 1e9)
        core = ActuatorCore(cfg, master, BusSink(bus, cfg.joint_names, iface_name), scfg, iface_name, approvals)

        def decide(decisions):
            for d in decisions:
                if d.verdict_only:
                    core.refuse_verdict(d.refused)
                    continue
                if d.refused:
                    core.refuse(d.refused)
                    continue
                try:
                    core.submit_plan(d.traj, d.arrival_ns, d.digest)
                except PlanRejected:
                    pass  # counted and reported by the core

        def on_plan(msg, meta):
            try:
                core.check_plan(msg)   # malformed: refused at once, it waits for no verdict
            except PlanRejected:
                return
            decide(approvals.candidate(msg, meta.recv_ns))

        def on_verdict(msg, meta):
            decide(approvals.verdict(msg))

        def on_joints(msg, meta):
            try:
                core.mirror_sample(msg, meta.stamp_ns, clocks.why_not(args.mirror_source, mirror_tolerance_ns))
            except PlanRejected as e:
                bus.reject(topics.TWIN_JOINTS, e)

        def on_estop(msg, meta):
            if not msg.engage:   # a release on the stop key would let anyone undo anyone's stop
                bus.reject(topics.ESTOP, f"engage=false on {topics.ESTOP} ignored: a release goes on "
                                         f"{topics.ESTOP_RELEASE} (operators only)")
                return
            core.estop(True, msg.reason)

        def on_release(msg, meta):
            core.estop(False, msg.reason or "released by an operator")

        bus.subscribe(topics.ESTOP, on_estop)
        bus.subscribe(topics.ESTOP_RELEASE, on_release)
        if args.mode == "plan":
            # Before bring-up: once "drives operation enabled" is printed, a plan published at that
            # moment must find us subscribed (a plan arriving early waits for the drives).
            bus.subscribe(topics.PLAN_VERDICT, on_verdict)
            bus.subscribe(topics.PLAN_CANDIDATE, on_plan)
            if args.no_twin:
                core.sink.say(logging.WARNING, "actuator: --no-twin: plans play without the twin's approval")
            elif verifier is not None:
                core.sink.say(logging.INFO, f"actuator: plan gate: only verdicts signed by "
                                            f"{', '.join(verifier.signers)} under {ca} count")
        def stop_bring_up(signum, _frame):
            # A stop during bring-up must not wait out its SDO timeouts (up to --boot-wait, 20 s, or the
            # enable's 15 s: the drives' process is often stopped in the same moment, so nothing answers).
            shutdown.set()
            if not core.enabled.is_set():
                raise BringUpAborted(signal.Signals(signum).name)

        signal.signal(signal.SIGINT, stop_bring_up)
        signal.signal(signal.SIGTERM, stop_bring_up)
        print(f"actuator: bringing up {len(cfg.joints)} drives on {iface_name} (each may take {args.boot_wait:g} s "
              "to boot)", flush=True)
        try:
            core.start()
        except BringUpError as e:
            print(f"actuator: bring-up failed: {e}", file=sys.stderr, flush=True)
            master.close()
            return 2
        except BringUpAborted as e:
            print(f"actuator: {e} during bring-up: stopped before the drives were enabled", flush=True)
            core.stop()
            return 0
        bare = start_bare_loop(core, args) if args.bare_loop else None
        if bus.clock_sync is not None:   # across hosts: say which stamps are believed, and how closely
            within = (f"within {mirror_tolerance_ns / 1e6:g} ms of this clock" if args.mode == "mirror"
                      else f"within {CLOCK_SKEW_S:g} s")
            print(f"actuator: clock: across hosts, {args.mirror_source if args.mode == 'mirror' else twin}'s stamps "
                  f"count only while both clocks are measured {within} (services/clock.py); this clock: "
                  f"{clock.CLOCK.describe()}", flush=True)
        if args.mode == "mirror":
            # The source's liveliness first: once a publisher of the joints has matched us, the
            # watch is in place too, so the source's going away is never missed.
            bus.watch_alive(args.mirror_source, lambda name, alive: core.set_source_alive(alive))
            bus.subscribe(topics.TWIN_GATE, lambda msg, meta: core.twin_gate(msg.open, msg.reason))
            bus.subscribe(topics.TWIN_JOINTS, on_joints)
        drill = parse_fault_drill(args.fault_drill) if args.fault_drill else None
        plan_drill, plan_started = args.drill, None
        t_enabled = time.monotonic()
        try:
            while not shutdown.wait(0.01):
                decide(approvals.expire())
                if drill and time.monotonic() - t_enabled >= drill[1]:
                    run_drill(master, drill[0], 0x2001, drill[2])
                    drill = None
                if plan_drill:
                    if plan_started is None and core.mode == "plan":
                        plan_started = time.monotonic()
                    if plan_started is not None and time.monotonic() - plan_started >= plan_drill[2]:
                        kind, node, _ = plan_drill
                        run_drill(master, node, DRILL_OBJECT[kind], 1)
                        plan_drill = None
        finally:
            core.stop()
            if bare is not None:
                bare.terminate()
    return 0


class BringUpAborted(Exception):
    """SIGINT/SIGTERM while the drives were being brought up."""


DRILL_OBJECT = {"block": 0x2002, "silence": 0x2003}   # the emulated drive's drill objects (its EDS)


def run_drill(master: DriveMaster, node_id: int, index: int, value: int) -> None:
    """A drill is an SDO write to the emulated drive's manufacturer object, as a bench tool would."""
    node = next(n for n in master.nodes if n.id == node_id)
    try:
        node.sdo[index].raw = value
    except Exception as e:   # noqa: BLE001 (a drill that did not land is said, never fatal)
        print(f"actuator: drill 0x{index:04X}={value} on drive {node_id} failed: {e}", flush=True)


def start_bare_loop(core: ActuatorCore, args: argparse.Namespace) -> subprocess.Popen:
    """The bare loop beside the cycle, at its priority and on its CPU; its figures into the status."""
    cmd = [sys.executable, "-m", "services.realtime", "--bare-loop", "--rt-priority", str(args.rt_priority)]
    for cpu in args.cpu or ():
        cmd += ["--cpu", str(cpu)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)

    def read():
        for line in proc.stdout:
            figures = json.loads(line)
            if "refused" in figures:
                print(f"actuator: bare loop: {figures['refused']}", flush=True)
            else:
                core.bare = figures

    threading.Thread(target=read, name="bare-loop", daemon=True).start()
    return proc


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
