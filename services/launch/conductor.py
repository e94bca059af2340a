"""Conductor of `make up`: walks the demonstration-to-robot run through its stages, then prints
the summary and exits, which ends the service set.

    take (shelf) -> demo announced -> learner trains DDPG+TSC -> candidate plan published
    -> the twin's verdict (sim) -> approved: streamed to the drives (actuator), watched by the
       twin -> summary;   rejected: the run fails with the twin's reasons, and nothing moved

It only talks over the bus, like any other service, so it works the same with real hardware.
Each stage has a timeout and a clear message naming the service that did not answer.
"""
from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from dataclasses import dataclass, field

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import clock
from services.bus import Bus, add_bus_args, config_from_args, setup_logging
from twin.plan_check import plan_digest


NAME = "launch"   # the registry's name for the conductor: its liveliness token, log key and TLS identity


class StageFailed(RuntimeError):
    pass


@dataclass
class Seen:
    """Everything the conductor learns from the bus, filled by subscriber callbacks."""
    cond: threading.Condition = field(default_factory=threading.Condition)
    shelf: tsc.ShelfStatus | None = None
    demo: tsc.Demonstration | None = None
    demo_at: float = 0.0
    episodes: int = 0
    last_episode: tsc.LearnerEpisode | None = None
    plan: tsc.Trajectory | None = None
    plan_sha256: str = ""          # its digest, the name verdicts and the actuator's status give it
    plan_at: float = 0.0
    verdict: tsc.PlanVerdict | None = None
    watch: tsc.TwinWatch | None = None
    actuator: tsc.ActuatorStatus | None = None
    actuator_done: tsc.ActuatorStatus | None = None
    # The actuator's refusal of the plan (after the twin approved it: a stale approval, another robot
    # config), from its status: refusals counted since the plan arrived whose text names it.
    actuator_refused: str = ""
    rejected_at_plan: int = 0
    recorder: tsc.ServiceStatus | None = None
    viewer: tsc.ServiceStatus | None = None
    can_frames: int = 0
    clocks: clock.ClockBook = field(default_factory=clock.ClockBook)   # every process's offset to ours

    def update(self, **kw) -> None:
        with self.cond:
            for k, v in kw.items():
                setattr(self, k, v)
            self.cond.notify_all()

    def wait(self, pred, timeout: float, what: str, stop: threading.Event) -> None:
        deadline = time.monotonic() + timeout
        with self.cond:
            while not pred(self):
                left = deadline - time.monotonic()
                if left <= 0:
                    raise StageFailed(f"timed out after {timeout:.0f} s waiting for {what}")
                if stop.is_set():
                    raise StageFailed(f"interrupted while waiting for {what}")
                self.cond.wait(min(left, 0.2))


def subscribe_all(bus: Bus, seen: Seen) -> None:
    bus.subscribe(topics.SHELF_STATUS, lambda m, _: seen.update(shelf=m))
    bus.subscribe(topics.DEMO, lambda m, _: seen.update(demo=m, demo_at=time.monotonic()))

    def on_episode(m, _):
        seen.update(episodes=seen.episodes + 1, last_episode=m)

    bus.subscribe(topics.LEARNER_EPISODE, on_episode)
    bus.subscribe(topics.PLAN_CANDIDATE,
                  lambda m, _: seen.update(plan=m, plan_sha256=plan_digest(m), plan_at=time.monotonic(),
                                           actuator_refused="",
                                           rejected_at_plan=seen.actuator.plans_rejected if seen.actuator else 0))

    def on_verdict(m, _):
        if seen.plan is not None and m.plan_sha256 == seen.plan_sha256:
            seen.update(verdict=m)

    bus.subscribe(topics.PLAN_VERDICT, on_verdict)
    bus.subscribe(topics.TWIN_WATCH, lambda m, _: seen.update(watch=m))


    def on_actuator(m, _):
        seen.update(actuator=m)
        if m.mode == "done" and seen.plan is not None and m.plan_sha256 == seen.plan_sha256:
            seen.update(actuator_done=m)
        if (seen.plan is not None and m.plans_rejected > seen.rejected_at_plan
                and m.last_rejection.startswith(f"plan {seen.plan.name}:")):
            seen.update(actuator_refused=m.last_rejection)

    bus.subscribe(topics.ACTUATOR_STATUS, on_actuator)
    bus.subscribe(topics.RECORDER_STATUS, lambda m, _: seen.update(recorder=m))
    bus.subscribe(topics.VIEWER_STATUS, lambda m, _: seen.update(viewer=m))

    def on_frames(m, _):
        seen.can_frames += len(m.frames)

    bus.subscribe(topics.CAN_FRAMES, on_frames)
    bus.subscribe(topics.CLOCK, seen.clocks.see)


def wait_alive(bus: Bus, services: list[str], timeout: float, stop: threading.Event) -> None:
    deadline = time.monotonic() + timeout
    while True:
        missing = sorted(set(services) - bus.alive())
        if not missing:
            return
        if time.monotonic() > deadline or stop.is_set():
            raise StageFailed(f"services not up after {timeout:.0f} s: {', '.join(missing)}")
        time.sleep(0.3)


# Consumed, as the registry says, but not waited for: the viewer's status is read only when there is
# a viewer (make up --no-viewer runs without one; publish_summary waits only for those that reported),
# and the run's summary is the conductor's own, read by its followers (--follow) on other hosts.
NOT_WAITED_FOR = ("viewer", NAME)


def needed_services() -> list[str]:
    """The services whose streams or queryables the conductor uses, as the registry says."""
    used = {t.producer for t in topics.TOPICS if NAME in t.consumers}
    used |= {s.server for s in topics.SERVICES if NAME in s.clients}
    return sorted(used - {"any", *NOT_WAITED_FOR})


def clock_summary(book: clock.ClockBook) -> dict[str, str]:
    """Across hosts: each host's measured offset to the conductor's clock (the largest of its processes'),
    and the worst, with a loud word where it is more than the hosts should ever be apart."""
    hosts: dict[str, tsc.ClockOffset] = {}
    for m in book.all().values():
        if m.state == "reference":
            continue
        if m.host not in hosts or abs(m.offset_ns) > abs(hosts[m.host].offset_ns):
            hosts[m.host] = m
    if not hosts:
        return {}
    worst = max(hosts.values(), key=lambda m: abs(m.offset_ns))
    out = {"clock_offsets_ms": "; ".join(
        f"{h} {m.offset_ns / 1e6:+.3f} +- {m.uncertainty_ns / 1e6:.3f}" if m.state == "measured" else f"{h} unmeasured"
        for h, m in sorted(hosts.items()))}
    out["clock_offset_max_ms"] = f"{abs(worst.offset_ns) / 1e6:.3f} ({worst.host})"
    if abs(worst.offset_ns) > clock.WARN_OFFSET_S * 1e9:
        out["clock_warning"] = (f"{worst.host}'s clock is {abs(worst.offset_ns) / 1e9:.1f} s off the conductor's: corrected "
                                "on the bus, but synchronise the hosts (chrony or PTP, docs/deploy.md#time-across-hosts)")
    return out


def publish_summary(bus: Bus, seen: Seen, summary: dict[str, str], args: argparse.Namespace, t_start: float,
                    stop: threading.Event) -> None:
    if seen.recorder is not None:
        summary["frames_recorded"] = str(seen.recorder.counters.get("written", 0))
        summary["recording_gaps"] = str(seen.recorder.counters.get("gaps", 0))
    summary["mcap"] = args.mcap
    if args.rrd:
        summary["rrd"] = args.rrd
    summary["wall_time_s"] = f"{time.monotonic() - t_start:.1f}"
    clocks = clock_summary(seen.clocks)
    if clocks:
        summary.update(clocks)
    bus.publish(topics.RUN_SUMMARY, tsc.RunSummary(fields=summary))
    print("\n================ tsc-twin run summary ================", flush=True)
    for k, v in summary.items():
        print(f"  {k:32s} {v}", flush=True)
    print("======================================================", flush=True)
    # Everyone is stopped once the conductor exits: first the recorder and the viewer (those that
    # reported during the run) must say they hold the summary (their status's run_summaries). A
    # fixed 0.5 s was not enough for a niced viewer working through its backlog.
    holders = [name for name in ("recorder", "viewer") if getattr(seen, name) is not None]
    try:
        seen.wait(lambda s: all(getattr(s, n).counters.get("run_summaries", 0) >= 1 for n in holders),
                  args.summary_timeout, f"the {' and the '.join(holders)} to receive the summary", stop)
    except StageFailed as e:
        print(f"conductor: {e}; stopping anyway", flush=True)


def follow(args: argparse.Namespace) -> int:
    """On a host without the conductor: wait for the run's summary, show it, and exit (0 when the run
    was ok, 1 when it failed, as the conductor does), which ends that host's share of the set with
    the run (services/launch/deploy.py)."""
    done = threading.Event()
    summary: list[tsc.RunSummary] = []
    with Bus.open(NAME, config_from_args(args)) as bus:
        stop = bus.install_signal_handlers()
        bus.subscribe(topics.RUN_SUMMARY, lambda m, _: (summary.append(m), done.set()))
        print("conductor: following the run; this host's services stop with its summary", flush=True)
        while not done.wait(0.2):
            if stop.is_set():
                return 130
    fields = summary[0].fields
    result = fields.get("result", "?")
    print(f"conductor: the run ended: {result}", flush=True)
    # Every host's `make up` says how the run went, not only the conductor's: 1 as it does on failure.
    return 0 if result == "ok" else 1


def main(args: argparse.Namespace) -> int:
    if args.follow:
        return follow(args)
    setup_logging("conductor", args.verbose)
    zconf = config_from_args(args)
    seen = Seen()
    summary: dict[str, str] = {}
    t_start = time.monotonic()
    with Bus.open(NAME, zconf) as bus:
        stop = bus.install_signal_handlers()
        clock.become_reference(bus)   # the conducting host's clock is every host's reference (services/clock.py)
        bus.serve(topics.CLOCK_SYNC, clock.answer)
        subscribe_all(bus, seen)

        def stage(text: str) -> None:
            print(f"conductor: [{time.monotonic() - t_start:6.1f} s] {text}", flush=True)

        try:
            services = needed_services()
            stage(f"waiting for {', '.join(services)}")
            wait_alive(bus, services, args.up_timeout, stop)
            seen.wait(lambda s: s.shelf is not None and s.shelf.connected, args.up_timeout,
                      "the shelf to connect to its device", stop)
            name = time.strftime("steer_left_%Y%m%dT%H%M%SZ", time.gmtime())
            stage(f"demonstration take {name!r}: recording {args.take_duration:.1f} s")
            reply = bus.call(topics.SHELF_TAKE, tsc.TakeRequest(command=tsc.TakeRequest.START, name=name))
            if not reply.ok:
                raise StageFailed(f"shelf refused to start the take: {reply.message}")
            if stop.wait(args.take_duration):
                # Ctrl-C during the take: the shelf saves what it has as it stops; we don't race it.
                raise StageFailed("interrupted during the take")
            reply = bus.call(topics.SHELF_TAKE, tsc.TakeRequest(command=tsc.TakeRequest.STOP, name=name))
            take_end = time.monotonic()
            if not reply.ok:
                raise StageFailed(f"shelf could not save the take: {reply.message}")
            stage(f"take saved: {reply.path} ({reply.samples} samples)")
            seen.wait(lambda s: s.demo is not None, 10, f"the announcement on {topics.demo_key(name)}", stop)
            demo = seen.demo
            span = demo.samples[-1].t_s - demo.samples[0].t_s if demo.samples else 0.0
            summary["demo"] = f"{demo.name}: {len(demo.samples)} samples, {span:.2f} s ({reply.path})"

            stage("learner training DDPG+TSC on the twin")
            seen.wait(lambda s: s.plan is not None, args.train_timeout, f"the learner's plan on {topics.PLAN_CANDIDATE}",
                      stop)
            plan = seen.plan
            summary["training_time_s"] = f"{seen.plan_at - seen.demo_at:.1f}"
            summary["episodes"] = str(seen.episodes)
            if seen.last_episode is not None:
                summary["last_episode_return"] = f"{seen.last_episode.episode_return:.2f}"
            summary["plan"] = f"{plan.name}: {len(plan.points)} points ({plan.path})"
            digest = seen.plan_sha256
            stage(f"candidate plan {plan.name!r} published: {len(plan.points)} points ({digest[:12]}); "
                  "the twin verifies it")

            seen.wait(lambda s: s.verdict is not None, args.verdict_timeout,
                      f"the twin's verdict on {topics.PLAN_VERDICT}", stop)
            v = seen.verdict
            summary["final_wheel_deg"] = (f"{math.degrees(v.final_wheel_rad):.2f} (target "
                                          f"{math.degrees(v.wheel_target_rad):.1f}, in the twin)")
            summary["palm_dist_m"] = (f"l_l {v.final_palm_dist_left_m:.4f}, l_r {v.final_palm_dist_right_m:.4f} at "
                                      f"the end, worst sum {v.max_palm_dist_m:.4f} (in the twin)")
            summary["plan_verify_ms"] = (f"{v.verify_s * 1000:.0f} for a {v.plan_duration_s:.1f} s plan "
                                         f"({v.plan_duration_s / max(v.verify_s, 1e-9):.0f}x real time)")
            if not v.approved:
                summary["plan_verdict"] = "REJECTED: " + "; ".join(v.reasons)
                raise StageFailed(f"the twin rejected plan {plan.name!r}; no drive moved. Reasons: "
                                  + "; ".join(v.reasons))
            summary["plan_verdict"] = f"approved ({digest[:12]})"
            stage(f"the twin approved it in {v.verify_s * 1000:.0f} ms; streaming it to the drives at 4 ms")

            def finished_or_stopped(s):
                a = s.actuator
                return s.actuator_done is not None or bool(s.actuator_refused) or (
                    a is not None and a.plan_sha256 == digest and a.mode in ("estop", "fault"))

            seen.wait(finished_or_stopped, args.stream_timeout,
                      f"the actuator to finish the plan ({topics.ACTUATOR_STATUS} mode done)", stop)
            if seen.actuator_refused and seen.actuator_done is None:
                summary["plan_gate"] = f"refused by the actuator: {seen.actuator_refused}"
                raise StageFailed(f"the actuator refused plan {plan.name!r} the twin approved; no drive moved: "
                                  f"{seen.actuator_refused}")
            if seen.actuator_done is None:
                a = seen.actuator
                summary["plan_gate"] = a.gate
                summary["drives_stopped"] = f"{a.mode}: {a.reason}"
                raise StageFailed(f"the drives stopped during plan {plan.name!r} ({a.mode}): {a.reason}")
            done = seen.actuator_done
            summary["plan_gate"] = done.gate or "(actuator did not say)"
            if seen.watch is not None and seen.watch.plan_sha256 == digest:
                summary["twin_watch_max_divergence_deg"] = (
                    f"{math.degrees(seen.watch.max_divergence_rad):.3f} over {seen.watch.samples} samples "
                    f"(tolerance {math.degrees(seen.watch.tolerance_rad):.1f})")
            summary["drive_tracking_error_max_deg"] = f"{math.degrees(done.tracking_error_max_rad):.3f}"
            summary.update(cycle_figures(done))
            # The actuator measures candidate arrival -> the plan's first set-point on CAN (the
            # twin's verification included); the conductor saw the candidate arrive too.
            summary["plan_to_first_setpoint_ms"] = f"{done.plan_to_first_setpoint_ms:.0f}"
            summary["take_end_to_first_setpoint_s"] = f"{seen.plan_at - take_end + done.plan_to_first_setpoint_ms / 1000:.2f}"
            summary["can_frames_seen"] = str(seen.can_frames)
        except (StageFailed, TimeoutError, RuntimeError) as e:
            # (TimeoutError, RuntimeError: a service that is itself stopping on the same Ctrl-C may
            # answer with an error.) A failed run gets its summary too: how far it got, and why not.
            stage(f"FAILED: {e}")
            summary["result"] = f"FAILED: {e}"
            if not stop.is_set():
                publish_summary(bus, seen, summary, args, t_start, stop)
            return 1 if not stop.is_set() else 130
        summary["result"] = "ok"
        if args.lab:
            lab_session(bus, seen, summary, stage, stop)
        time.sleep(1.2)  # one more recorder status, so the frame count includes the end of the run
        publish_summary(bus, seen, summary, args, t_start, stop)
    return 0


def cycle_figures(st) -> dict[str, str]:
    """The drive cycle's figures for the summary (an ActuatorStatus), beside the bare loop's from
    the same run: the machine's own share of the lateness, so the cycle's is told apart from it."""
    pct = lambda n, of: f"{100.0 * n / of:.2f} %" if of else "n/a"
    out = {"drive_deadline_misses": f"{st.deadline_misses} of {st.cycles} cycles ({pct(st.deadline_misses, st.cycles)})",
           "drive_lateness_us": f"median {st.lateness_median_us:.0f}, p99 {st.lateness_p99_us:.0f}, "
                                f"max {st.lateness_max_us:.0f}",
           "drive_realtime": st.realtime or "(actuator did not say)"}
    if st.bare_cycles:
        out["bare_loop_deadline_misses"] = (f"{st.bare_deadline_misses} of {st.bare_cycles} cycles "
                                            f"({pct(st.bare_deadline_misses, st.bare_cycles)})")
        out["bare_loop_lateness_us"] = (f"median {st.bare_lateness_median_us:.0f}, p99 {st.bare_lateness_p99_us:.0f}, "
                                        f"max {st.bare_lateness_max_us:.0f}")
    if st.phases:
        out["drive_cycle_phases_us"] = ", ".join(f"{p.name} {p.median_us:.0f}/{p.p99_us:.0f}" for p in st.phases) \
            + " (median/p99)"
    if st.drive_waits or st.host_stalls:   # in-process emulated drives that this host starved
        out["drive_waits"] = (f"{st.drive_waits} cycles waited for the emulated drives (longest "
                              f"{st.drive_wait_max_ms:.0f} ms); {st.host_stalls} host stalls")
    return out


@dataclass
class Play:
    """One plan the drives played (or refused) in a lab session."""
    skill: str
    plan: str
    digest: str
    result: str = "waiting for the twin"
    first_setpoint_ms: float = math.nan


def lab_session(bus: Bus, seen: Seen, summary: dict[str, str], stage, stop: threading.Event) -> None:
    """`make lab`: after the first take's skill has played, the session stays up until Ctrl-C. Every
    later candidate (a new take's plan, `tsc perform`) is followed to its end, one line per stage,
    and the summary lists every play by skill."""
    plays: list[Play] = []
    by_digest: dict[str, Play] = {}
    first = seen.actuator_done
    if first is not None:
        plays.append(Play(first.skill or first.plan, first.plan, first.plan_sha256, "played",
                          first.plan_to_first_setpoint_ms))
        by_digest[first.plan_sha256] = plays[-1]
    lock = threading.Lock()

    def on_plan(m: tsc.Trajectory, _):
        d = plan_digest(m)
        with lock:
            if d in by_digest:
                return
            by_digest[d] = play = Play(m.skill.name or m.name, m.name, d)
            plays.append(play)
        stage(f"candidate {play.skill!r} ({d[:12]}, {len(m.points)} points): the twin verifies it")

    def on_verdict(v: tsc.PlanVerdict, _):
        with lock:
            play = by_digest.get(v.plan_sha256)
        if play is None:
            return
        if play.result == "waiting for the twin":
            play.result = "approved" if v.approved else "REJECTED: " + "; ".join(v.reasons)
        stage(f"the twin {'approved' if v.approved else 'rejected'} {play.skill!r} in {v.verify_s * 1000:.0f} ms"
              + ("" if v.approved else ": " + "; ".join(v.reasons) + "; nothing moves"))

    def on_actuator(st: tsc.ActuatorStatus, _):
        with lock:
            play = by_digest.get(st.plan_sha256)
            if play is not None and st.mode in ("ramp", "plan") and play.result != "playing":
                for other in plays:        # a new plan pre-empts the one playing (the actuator's rule)
                    if other is not play and other.result == "playing":
                        other.result = f"pre-empted by {play.skill}"
                play.result = "playing"
        if play is None or play.result in ("played",) or play.result.startswith(("stopped", "pre-empted")):
            return
        if st.mode == "done":
            play.result, play.first_setpoint_ms = "played", st.plan_to_first_setpoint_ms
            stage(f"{play.skill!r} played: first set-point {st.plan_to_first_setpoint_ms:.0f} ms after the candidate, "
                  f"{st.plans_done} plays so far")
        elif st.mode in ("estop", "fault"):
            play.result = f"stopped ({st.mode}: {st.reason})"
            stage(f"the drives stopped during {play.skill!r}: {st.reason}")

    bus.subscribe(topics.PLAN_CANDIDATE, on_plan)
    bus.subscribe(topics.PLAN_VERDICT, on_verdict)
    bus.subscribe(topics.ACTUATOR_STATUS, on_actuator)
    stage("lab session: teach with `tsc teach NAME`, list with `tsc skills`, perform with `tsc perform NAME ...`; "
          "Ctrl-C ends it")
    stop.wait()
    with lock:
        done = [p for p in plays if p.result == "played"]
        summary["plays"] = f"{len(done)} of {len(plays)} candidates"
        for k, p in enumerate(plays, 1):
            ms = f", first set-point {p.first_setpoint_ms:.0f} ms" if math.isfinite(p.first_setpoint_ms) else ""
            summary[f"play_{k}"] = f"{p.skill} ({p.digest[:12]}): {p.result}{ms}"


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m services.launch.conductor", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--take-duration", type=float, default=7.0, help="seconds of demonstration to capture")
    ap.add_argument("--up-timeout", type=float, default=90.0, help="seconds for all services to come up")
    ap.add_argument("--train-timeout", type=float, default=1800.0, help="seconds the learner may train")
    ap.add_argument("--verdict-timeout", type=float, default=30.0, help="seconds the twin may take to verify the plan")
    ap.add_argument("--stream-timeout", type=float, default=120.0, help="seconds the drives may take")
    ap.add_argument("--summary-timeout", type=float, default=30.0,
                    help="seconds the recorder and the viewer may take to confirm they hold the run summary")
    ap.add_argument("--mcap", default="", help="the recording's path, for the summary")
    ap.add_argument("--rrd", default="", help="the viewer's .rrd path, for the summary")
    ap.add_argument("--lab", action="store_true",
                    help="a lab session (make lab): after the first take's skill, stay up until Ctrl-C, following "
                         "every further take and `tsc perform`")
    ap.add_argument("--follow", action="store_true",
                    help="another host conducts: wait for the run's summary on the bus, then exit")
    ap.add_argument("-v", "--verbose", action="store_true")
    add_bus_args(ap)
    return ap


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
