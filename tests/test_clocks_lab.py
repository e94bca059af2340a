"""Time across hosts (#34) in the namespace lab: the twin's host runs under a shifted clock.

    robot: the reference (python -m services.launch.clock serve), emulated drives, actuator, recorder
    twin:  sim, shelf + its emulator, a planner, all under libfaketime (FAKETIME=<shift>)

Plain TCP, no TLS (no CA: the actuator's gate is the twin's verdict alone, so the test can forge one).
For each shift (+-200 ms, +-10 s) one lab (~30 s) checks, in order:

  unmeasured   the actuator starts in mirror mode before the reference exists: every twin sample is
               refused naming the unmeasured clock, and the drives never follow;
  following    the reference up, the drives follow the shifted host's twin stream within 30 s;
  mirrored     over the next 5 s they follow (mirror mode most of the time: a loaded machine may hold
               for a late sample now and then), few samples refused, the CAN targets move;
  stamps       the sim's stamps are bus time: the recorder's receive time minus the sim's stamp is
               within a quarter of the watchdog;
  offset       the recording's tsc/clock/offset/sim says the injected shift (within 5 ms);
  warning      the +-10 s host is corrected but warned ("more than 1 s: synchronise"); +-200 ms is not;
  tolerance    an actuator with --clock-tolerance-ms 0.001 refuses every sample, naming the clocks;
  fresh        plan mode, --approval-max-age |shift|/2: a candidate the planner on the twin host
               publishes is verified by the sim and plays;
  stale        a forged, unsigned approval issued |shift| ago (the planner's bus time) is refused.

The approval figures are chosen so that each needs the correction: with the twin ahead by S
uncorrected, the stale approval (S old) looks 0 s old and would play; behind by S, the fresh one looks
S old, past the S/2 limit. Every check is recorded and all are asserted at the end, so a failing run
names each that failed. With Clock.now_ns the raw wall clock, following, mirrored and stamps fail at
every shift, stale at +S and fresh at -S (and +10 s: issued ahead beyond CLOCK_SKEW_S); unmeasured,
offset, warning and tolerance are the measurement's own and hold without the correction.
"""
from __future__ import annotations

import json
import os
import statistics
import sys
import time

import pytest

from bench.lab import Lab, faketime_env
from conftest import ROOT, ServiceProcess
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.bus import free_port
from services.launch import deploy
from test_deploy import rpdo_targets
from twin.recording import read_messages

WHY_NOT = Lab.unavailable()
pytestmark = [pytest.mark.skipif(WHY_NOT is not None, reason=f"no network namespaces here: {WHY_NOT}"),
              pytest.mark.timeout(600)]

SHARES = {"robot": ["actuator", "recorder", "audit", "launch", "learner", "viewer"], "twin": ["sim", "shelf"]}
WATCHDOG_MS = 50.0           # the actuator's default mirror watchdog
WINDOW_S = 5.0               # how long the mirror is watched following


# The twin host's planner (a learner's part): once its own clock is measured, it proposes a fresh plan
# and waits for the actuator to play or refuse it; then it forges an unsigned approval issued `stale_s`
# ago by its bus time and publishes it with the candidate it names. One JSON line per plan.
PLANNER = r"""
import argparse, json, sys, time
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import clock
from services.bus import Bus, add_bus_args, config_from_args
from twin import robot_config
from twin.plan_check import plan_digest
sys.path.insert(0, "tests")
from test_plan_verifier import demo_plan
stale_s = float(sys.argv[1])
parser = argparse.ArgumentParser()
add_bus_args(parser)
args = parser.parse_args([])
with Bus.open("learner", config_from_args(args)) as bus:
    got = []
    bus.subscribe(topics.ACTUATOR_STATUS, lambda m, meta: got.append(m))
    deadline = time.monotonic() + 60
    while (clock.CLOCK.uncertainty_ns() is None or "actuator" not in bus.alive()) and time.monotonic() < deadline:
        time.sleep(0.1)
    plan, verdict = bus.publisher(topics.PLAN_CANDIDATE), bus.publisher(topics.PLAN_VERDICT)
    plan.wait_matched(30); verdict.wait_matched(30)
    time.sleep(1.0)

    def settled(before):
        end = time.monotonic() + 30
        while time.monotonic() < end:
            s = got[-1] if got else None
            if s is not None and (s.plans_done + s.plans_rejected > before and s.mode not in ("ramp", "plan")):
                return s
            time.sleep(0.05)
        return got[-1] if got else tsc.ActuatorStatus()

    def counted():
        s = got[-1] if got else tsc.ActuatorStatus()
        return s.plans_done + s.plans_rejected

    fresh = demo_plan("fresh", duration_s=2.0)
    n = counted()
    plan.put(fresh)
    s = settled(n)
    print(json.dumps({"plan": "fresh", "offset_ns": clock.CLOCK.offset_ns, "plans_done": s.plans_done,
                      "plans_rejected": s.plans_rejected, "plan_played": s.plan}), flush=True)
    stale = demo_plan("stale", duration_s=3.0)
    forged = tsc.PlanVerdict(plan_name=stale.name, plan_sha256=plan_digest(stale), approved=True,
                             robot=robot_config.load().name, valid_for_s=60.0,
                             issued_unix_ns=clock.now_ns() - int(stale_s * 1e9))
    n = counted()
    verdict.put(forged)
    plan.put(stale)
    s = settled(n)
    print(json.dumps({"plan": "stale", "plans_done": s.plans_done, "plans_rejected": s.plans_rejected,
                      "plan_played": s.plan}), flush=True)
"""


def until(predicate, timeout: float, interval: float = 0.05):
    """Like conftest.wait_until, but a timeout returns None: the check is recorded, the run goes on."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    return None


def since(text: str, mark: str) -> str:
    """`text` after the first `mark` in it ('' if absent)."""
    at = text.find(mark)
    return text[at:] if at >= 0 else ""


@pytest.mark.soak
@pytest.mark.parametrize("shift_s", [0.2, -0.2, 10.0, -10.0], ids=lambda s: f"{s:+g}s")
def test_a_shifted_host_is_measured_and_corrected(shift_s, tmp_path):
    checks: dict[str, str] = {}      # check -> '' (held) or why it failed
    figures: dict[str, object] = {"shift_s": shift_s}

    def check(name: str, ok: bool, why: str) -> None:
        checks[name] = "" if ok else why

    port = free_port()
    fake = faketime_env(f"{shift_s:+g}")
    with Lab(["robot", "twin"]) as lab:
        path = tmp_path / "lab.json5"
        path.write_text(json.dumps({"port": port, "hosts": {h: {"address": lab.address(h), "services": s}
                                                             for h, s in SHARES.items()}}))
        spec = deploy.load(path)
        started: list[ServiceProcess] = []

        def start(host: str, module: str, *args: str) -> ServiceProcess:
            env = dict(spec.env(host), **(fake if host == "twin" else {}))
            p = ServiceProcess(module, list(args), port, tmp_path / f"{host}-{module}-{len(started)}.log",
                               env=env, prefix=("ip", "netns", "exec", lab.ns(host)))
            started.append(p)
            return p

        def actuator(*args: str) -> ServiceProcess:
            act = start("robot", "services.actuator", *args)
            act.wait_for_output("actuator: drives operation enabled", 120)
            return act

        try:
            mcap = tmp_path / "robot.mcap"
            rec = start("robot", "services.recorder", "--out", str(mcap))
            start("robot", "emulators.drives")
            act = start("robot", "services.actuator", "--mode", "mirror")
            # the twin's watch (the drives against its prediction) is not under test: a loaded
            # machine's lagging drives must not stop the fresh plan
            sim = start("twin", "services.sim", "--watch-tolerance-deg", "30")
            link = f"/tmp/tsc-shelf-clock-{port}"
            start("twin", "emulators.shelf", "--link", link, "--lead-in", "1", "--at-end", "loop")
            start("twin", "services.shelf", "--port", link)
            rec.wait_for_output("recorder: recording", 90)
            act.wait_for_output("actuator: drives operation enabled", 120)

            # 1. no reference yet: nobody's clock is measured, every sample is refused saying so
            refused = until(lambda: "its age cannot be told" in act.output() and "unmeasured" in act.output(), 60)
            time.sleep(1.0)
            out = act.output()
            check("unmeasured", bool(refused) and "actuator: mirror:" not in out,
                  "before the reference: " + ("the drives followed" if "actuator: mirror:" in out
                                              else "no sample refused for an unmeasured clock") + f"\n{out[-1500:]}")

            # 2. the reference up: the drives follow the shifted host's stream
            start("robot", "services.launch.clock", "serve").wait_for_output("clock: the reference clock", 60)
            followed = until(lambda: "actuator: mirror: following" in act.output(), 30)
            window = time.time_ns()
            time.sleep(WINDOW_S)    # watched following (or not following) for this long
            window = (window, time.time_ns())
            # A loaded 2-core machine may hold the drives for a late sample now and then (the watchdog's
            # job); "mirrored" below asks that they follow for most of the window.
            figures["holds"] = since(act.output(), "actuator: mirror: following").count("actuator: hold:")
            check("following", bool(followed), f"never followed within 30 s of the reference:\n{act.output()[-2000:]}")
            figures["mirror_rejections_said"] = [line.split("tsc/twin/joints (", 1)[1][:160]
                                                 for line in act.output().splitlines()
                                                 if "rejected payload on tsc/twin/joints" in line][-2:]

            # 3. more than WARN_OFFSET_S off: corrected, and said loudly on the shifted host
            warned = until(lambda: "more than 1 s: synchronise" in sim.output(), 10 if abs(shift_s) > 1 else 1)
            check("warning", bool(warned) == (abs(shift_s) > 1),
                  f"sim's output {'lacks' if abs(shift_s) > 1 else 'has'} the warning:\n"
                  + "\n".join(line for line in sim.output().splitlines() if "clock" in line)[-1500:])

            # 4. a tolerance no measurement meets: every sample refused, naming the clocks
            act.stop()
            act = actuator("--mode", "mirror", "--clock-tolerance-ms", "0.001")
            named = until(lambda: "agree only within" in act.output(), 20)
            time.sleep(2.0)
            check("tolerance", bool(named) and "actuator: mirror:" not in act.output(),
                  f"--clock-tolerance-ms 0.001:\n{act.output()[-1500:]}")

            # 5. plan mode: a fresh approval plays, a stale one is refused, both aged in bus time
            act.stop()
            act = actuator("--mode", "plan", "--approval-max-age", f"{abs(shift_s) / 2:g}")
            planner = lab.run("twin", [sys.executable, "-c", PLANNER, f"{abs(shift_s):g}"], timeout=150, cwd=ROOT,
                              env=dict(os.environ, PYTHONPATH=str(ROOT), **spec.env("twin"), **fake))
            (tmp_path / "planner.log").write_text(planner.stdout + planner.stderr)
            plans = {p["plan"]: p for p in map(json.loads, (x for x in planner.stdout.splitlines()
                                                            if x.startswith("{")))}
            figures["planner"] = plans
            out = act.output()
            check("fresh", "actuator: plan: playing plan fresh" in out,
                  f"the fresh approval did not play:\n{since(out, 'plan gate')[-2000:] or out[-2000:]}"
                  f"\nplanner: {planner.stdout[-800:]}{planner.stderr[-1500:]}")
            check("stale", "refused plan stale: the twin's approval is" in out and "playing plan stale" not in out,
                  f"the stale approval was not refused for its age:\n{since(out, 'plan fresh')[-2000:]}"
                  f"\nplanner: {planner.stdout[-800:]}{planner.stderr[-1500:]}")
            figures["refusals"] = [line.split("actuator: refused ", 1)[1] for line in out.splitlines()
                                   if "actuator: refused " in line]
            act.stop()
            assert rec.stop() == 0
        finally:
            for p in started:
                p.stop()

    # The recording (the robot's recorder): the offset the shifted host measured, and its stamps in bus time.
    offsets, ages_ms, statuses, joints = [], [], [], 0
    for m in read_messages(mcap):
        if m.key == topics.clock_key("sim"):
            c = tsc.ClockOffset.FromString(m.data)
            if c.state == "measured":
                offsets.append(c)
        elif window[0] <= m.log_time <= window[1]:
            if m.key == topics.TWIN_JOINTS:
                joints += 1
                ages_ms.append((m.log_time - m.publish_time) / 1e6)
            elif m.key == topics.ACTUATOR_STATUS:
                statuses.append((m.log_time, tsc.ActuatorStatus.FromString(m.data)))
    if offsets:
        measured = statistics.median(c.offset_ns for c in offsets) / 1e9
        figures.update(offset_measured_s=round(-measured, 6), offset_error_ms=round((-measured - shift_s) * 1e3, 3),
                       offset_uncertainty_ms=round(max(c.uncertainty_ns for c in offsets) / 1e6, 3),
                       offset_rtt_ms=round(min(c.rtt_ns for c in offsets) / 1e6, 3))
        # offset_ns is the reference's clock minus the sim's: a host ahead by S measures -S
        check("offset", abs(-measured - shift_s) < 0.005,
              f"tsc/clock/offset/sim says {-measured:+.6f} s, shifted {shift_s:+g} s")
    else:
        check("offset", False, "no measured tsc/clock/offset/sim in the recording")
    figures["twin_samples"] = joints
    if ages_ms:
        figures.update(age_median_ms=round(statistics.median(ages_ms), 3), age_max_ms=round(max(ages_ms), 3),
                       age_min_ms=round(min(ages_ms), 3))
        # both in bus time: the sim's stamp and the recorder's receive time, within the watchdog's quarter
        check("stamps", -WATCHDOG_MS / 4 < figures["age_min_ms"] and figures["age_median_ms"] < WATCHDOG_MS / 4,
              f"the sim's stamps against the recorder's receive times: {figures}")
    else:
        check("stamps", False, "no twin samples recorded in the window")
    rejected = statuses[-1][1].samples_rejected - statuses[0][1].samples_rejected if len(statuses) > 1 else None
    in_mirror = sum(b[0] - a[0] for a, b in zip(statuses, statuses[1:]) if a[1].mode == "mirror")
    span = statuses[-1][0] - statuses[0][0] if len(statuses) > 1 else 0
    moved: dict[int, set] = {}
    for t, node, target in rpdo_targets(mcap):
        if window[0] / 1e9 <= t <= window[1] / 1e9:
            moved.setdefault(node, set()).add(target)
    figures.update(window_samples_rejected=rejected, mirror_fraction=round(in_mirror / span, 3) if span else 0.0,
                   drives_moved=sum(len(v) > 1 for v in moved.values()))
    # Without the correction every sample is refused (rejected ~ joints, fraction 0); with it, the few refused
    # are samples late past the watchdog on a loaded machine (its log says "stale joint sample, 6x ms old").
    check("mirrored", rejected is not None and rejected <= max(5, joints // 10) and figures["mirror_fraction"] >= 0.6
          and figures["drives_moved"] > 0, f"following: {figures}")
    print(f"clocks lab {shift_s:+g} s: {json.dumps(figures, default=str)}")
    print(f"clocks lab {shift_s:+g} s: checks {json.dumps({k: 'ok' if not v else 'FAIL' for k, v in checks.items()})}")
    failed = {k: v for k, v in checks.items() if v}
    assert not failed, (f"shift {shift_s:+g} s: {sorted(failed)} failed\n"
                        + "\n\n".join(f"[{k}] {v}" for k, v in failed.items()))
