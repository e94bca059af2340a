"""A stored skill requested -> its first set-point on CAN (issue #29's target: at most 1 s, the
twin's re-verification included), in a running lab session's core: sim (the gate), actuator
(emulated drives), learner (the skill library; --plan-from take, so the skill is taught in seconds).

    python -m bench skills [--quick]

One skill (the shipped 30 deg left take) is taught over the bus, then performed `repeats` times
through tsc/skill/request, alternating with the baseline: the same stored plan put on
tsc/plan/candidate directly (renamed, so it is a new candidate the twin verifies too), as a planner
would. Request -> first set-point = (the candidate's stamp - the request's send time) + the
actuator's plan_to_first_setpoint_ms (candidate arrival -> first set-point), one host's clock.
The ratio is perform / direct: what the library, the composition and the verdict wait add.
"""
from __future__ import annotations

import signal
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.processes import spawn, stop, wait_line
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.bus import Bus, free_port, make_config
from twin.demo import load_csv
from twin.plan_check import plan_digest
from twin.skills import SkillLibrary

ROOT = Path(__file__).resolve().parent.parent


def first_setpoint(statuses: list, digest: str, timeout: float = 30.0) -> float:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = next((s for s in reversed(statuses) if s.plan_sha256 == digest and s.mode in ("ramp", "plan")
                   and s.plan_to_first_setpoint_ms > 0), None)
        if st is not None:
            return st.plan_to_first_setpoint_ms
        time.sleep(0.005)
    raise RuntimeError(f"plan {digest[:12]} did not start within {timeout:g} s")


def main(quick: bool | str = False) -> dict:
    repeats = {False: 10, True: 4, "smoke": 2}[quick]
    port = free_port()
    tmp = Path(tempfile.mkdtemp(prefix="bench-skills-"))
    procs = [spawn(["-m", "services.sim", "--no-mirror"], port),
             spawn(["-m", "services.actuator", "--status-hz", "20"], port),
             spawn(["-m", "services.learner", "--plan-from", "take", "--skills", str(tmp / "skills"),
                    "--plan-dir", str(tmp / "plans"), "--run-dir", str(tmp / "runs"), "--no-progress"], port)]
    procs.append(spawn(["-m", "emulators.drives"], port))   # the drives, a process of their own
    try:
        wait_line(procs[0], "sim: ready", 180)
        wait_line(procs[1], "actuator: drives operation enabled", 180)
        wait_line(procs[2], "learner: waiting for demonstrations", 180)
        with Bus.open("bench-skills", make_config(port=port)) as bus:
            statuses: list = []
            stamps: dict[str, int] = {}
            bus.subscribe(topics.ACTUATOR_STATUS, lambda m, _: statuses.append(m))
            bus.subscribe(topics.PLAN_CANDIDATE, lambda m, meta: stamps.setdefault(plan_digest(m), meta.stamp_ns))
            demo = load_csv(ROOT / "twin" / "demos" / "steer_left_30.csv", name="bench_take")
            pub = bus.publisher(topics.demo_key(demo.name))
            pub.wait_matched(30)
            pub.put(demo.to_proto())
            library = SkillLibrary(tmp / "skills")
            deadline = time.monotonic() + 60
            while not library.names() and time.monotonic() < deadline:
                time.sleep(0.05)
            name = library.names()[0]
            stored = library.get(name).plan()
            candidates = bus.publisher(topics.PLAN_CANDIDATE)
            perform, direct, verify = [], [], []
            for k in range(repeats):
                time.sleep(0.5)    # each play pre-empts the last once started: let the ramp begin
                t0 = time.time_ns()
                reply = bus.call_until(topics.SKILL_REQUEST, tsc.SkillRequest(command=tsc.SkillRequest.PERFORM,
                                                                             names=[name]), 30)
                if not reply.ok:
                    raise RuntimeError(f"perform {name}: {reply.message}")
                ms = first_setpoint(statuses, reply.plan_sha256)
                perform.append((stamps[reply.plan_sha256] - t0) / 1e6 + ms)
                verify.append(reply.verdict.verify_s * 1000)
                time.sleep(0.5)
                plan = tsc.Trajectory.FromString(stored.SerializeToString())
                plan.name = f"direct{k}"
                t0 = time.time_ns()
                candidates.put(plan)
                d = plan_digest(plan)
                ms = first_setpoint(statuses, d)
                direct.append((stamps.get(d, t0) - t0) / 1e6 + ms)
    finally:
        stop(*procs, sig=signal.SIGINT)
    out = {"perform_to_first_setpoint_ms_median": float(np.median(perform)),
           "perform_to_first_setpoint_ms_max": float(np.max(perform)),
           "direct_to_first_setpoint_ms_median": float(np.median(direct)),
           "verify_ms_median": float(np.median(verify)),
           "perform_over_direct": float(np.median(perform) / max(np.median(direct), 1e-9)),
           "repeats": repeats}
    print(f"{'figure':40s} value")
    for k, v in out.items():
        print(f"{k:40s} {v:.1f}" if isinstance(v, float) else f"{k:40s} {v}")
    return out
