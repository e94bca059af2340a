"""The MuJoCo twin as a bus service: lock-step envs, the shelf mirror, and the gate between a
planner and the drives, in one process.

    python -m services.sim                          # every job, twin published at 8 Hz
    python -m services.sim --no-mirror --watch-tolerance-deg 2

Lock-step (like V-REP's synchronous mode): queryables tsc/sim/reset (tsc.SimResetRequest ->
SimResetReply) and tsc/sim/step (SimStepRequest -> SimStepReply), one env per client session;
twin/remote.py's RemoteEnv is the Gymnasium side. Mirror: the twin follows tsc/shelf/joints.
Gate: every tsc/plan/candidate is verified flat out (twin/plan_verifier.py: limits of the robot
config, drive velocity and acceleration, contacts, the task's success criteria) and answered on
tsc/plan/verdict; the actuator plays only what is approved. With --tls DIR (or --signing-dir
DIR on a bus without TLS) every verdict is signed with the sim identity's key (services/signing.py),
so an actuator holding the deployment's CA believes it through any router or bridge. Watch: while the drives play, the
twin predicts their positions from the set-points and e-stops them on a divergence. All publish
tsc/twin/tf, tsc/twin/task and tsc/twin/scene (re-sent every --scene-period s); the mirror also
publishes tsc/twin/joints (lock-step only with --lockstep-joints). Counters go out on
tsc/sim/status once a second.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections import Counter
from pathlib import Path

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import security
from services.signing import VerdictSigner
from services.bus import Bus, add_bus_args, config_from_args, setup_logging
from services.sim.server import ExecutionWatch, LockStep, Mirror, TwinPublisher, VerdictService
from twin import bhr as bhr_world
from twin import robot_config
from twin.bhr import BHRWorld
from twin.envs import _config
from twin.plan_verifier import PlanVerifier
from twin.task import available, load_task


def main(args: argparse.Namespace) -> int:
    setup_logging("sim", args.verbose)
    task = load_task(args.task)
    if task.world != "bhr":
        raise SystemExit(f"--task {args.task!r}: mirror and plan check need a BHR task")
    robot = robot_config.load(args.robot)
    world_config = _config(bhr_world.BHRConfig, task.world_config)
    counters: Counter = Counter()
    signer = None
    key_dir = args.signing_dir or args.tls
    if key_dir and not args.no_plan:
        try:
            signer = VerdictSigner.from_dir(Path(key_dir), args.identity or "sim")
        except security.IdentityError as e:
            print(f"sim: cannot sign verdicts: {e}", file=sys.stderr, flush=True)
            return 2
    with Bus.open("sim", config_from_args(args)) as bus:
        bus.install_signal_handlers()
        out = TwinPublisher(bus, args.publish_hz)
        lockstep = LockStep(bus, out, counters, publish_joints=args.lockstep_joints)
        bus.serve(topics.SIM_RESET, lockstep.reset)
        bus.serve(topics.SIM_STEP, lockstep.step)
        mirror = None
        if not args.no_mirror:
            mirror = Mirror(bus, out, task, counters, robot, args.mirror_hz)
            bus.subscribe(topics.SHELF_JOINTS, mirror.on_joints)
        plans = watch = None
        if not args.no_plan:
            verifier = PlanVerifier(robot, task, world_config, valid_for_s=args.approval_valid_s)
            plans = VerdictService(bus, out, verifier, counters, signer)
            watch = ExecutionWatch(bus, out, BHRWorld(world_config), task, robot, plans.approved, counters,
                                   math.radians(args.watch_tolerance_deg))
            bus.subscribe(topics.ACTUATOR_STATUS, watch.on_status)
            bus.subscribe(topics.ACTUATOR_COMMAND, watch.on_command)
            bus.subscribe(topics.ACTUATOR_FEEDBACK, watch.on_feedback)
            bus.subscribe(topics.PLAN_CANDIDATE, plans.on_plan)
        status = bus.publisher(topics.SIM_STATUS)
        if mirror is not None:
            mirror.publish_if_dirty()   # the zero pose at once, so a viewer has a twin to draw
        print(f"sim: ready (lock-step tsc/sim/{{reset,step}}, mirror {'off' if mirror is None else 'on'}, "
              f"plan check {'off' if plans is None else 'on, signed' if signer else 'on'}, task {task.name}, zenoh port {args.zenoh_port})",
              flush=True)
        next_scene = next_status = time.monotonic()
        tick = 1.0 / args.publish_hz
        while not bus.wait_for_shutdown(tick):
            # While the drives play, the twin shows their execution (the watch), not the shelf's pose.
            if mirror is not None and (watch is None or watch.state != "watching"):
                mirror.publish_if_dirty()
            now = time.monotonic()
            if now >= next_scene:
                out.republish_scene()
                next_scene = now + args.scene_period
            if now >= next_status:
                msg = tsc.ServiceStatus(service="sim", state="running",
                                        message=f"{len(lockstep.sessions)} lock-step session(s)")
                msg.counters.update({k: int(v) for k, v in counters.items()})
                msg.counters.update({f"rejected:{k}": int(v) for k, v in bus.rejected.items()})
                status.put(msg)
                next_status = now + 1.0
        if plans is not None:
            plans.stop()
        print(f"sim: stopped; counters {dict(counters)}", flush=True)
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m services.sim", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="steer_left_30",
                    help=f"BHR task whose target and reward terms mirror/plan check report "
                         f"(one of {', '.join(available())}, or a path; default %(default)s)")
    ap.add_argument("--publish-hz", type=float, default=8.0,
                    help="most twin states published per second in every mode (default %(default)s = the 0.125 s "
                         "control period of Table 4)")
    ap.add_argument("--scene-period", type=float, default=5.0,
                    help="seconds between re-sends of tsc/twin/scene for late joiners (default %(default)s)")
    ap.add_argument("--robot", default=str(robot_config.DEFAULT_ROBOT),
                    help="robot config whose joint, velocity and acceleration limits plans must keep (the "
                         "actuator's; default %(default)s)")
    ap.add_argument("--approval-valid-s", type=float, default=60.0, metavar="S",
                    help="how long an approval holds: a plan not started by then must be verified again "
                         "(default %(default)s)")
    ap.add_argument("--signing-dir", metavar="DIR", type=Path, default=os.environ.get("TSC_SIGNING_DIR") or None,
                    help="sign every verdict with the identity's key and certificate from DIR (env TSC_SIGNING_DIR; "
                         "default with --tls DIR: DIR; without either, verdicts go unsigned)")
    ap.add_argument("--watch-tolerance-deg", type=float, default=3.0, metavar="DEG",
                    help="while the drives play: the largest distance between a drive's feedback and the twin's "
                         "prediction before the twin e-stops them (default %(default)s; the drives' own "
                         "following-error window is 6)")
    ap.add_argument("--no-mirror", action="store_true", help="do not follow tsc/shelf/joints")
    ap.add_argument("--mirror-hz", type=float, default=0.0, metavar="HZ",
                    help="judge and forward at most this many shelf poses per second on tsc/twin/joints (default "
                         "0: every one, for a mirroring actuator; `make up`, where nothing follows them, passes 8)")
    ap.add_argument("--lockstep-joints", action="store_true",
                    help="also publish tsc/twin/joints while lock-step envs train (off by default: a mirroring "
                         "actuator follows that topic, and training moves are exploration noise); tf and task "
                         "are always published")
    ap.add_argument("--no-plan", action="store_true",
                    help="no plan gate and no watch: tsc/plan/candidate gets no verdict (so no plan moves a drive "
                         "unless the actuator runs --no-twin)")
    ap.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    add_bus_args(ap)
    return ap


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
