"""The cycle loop: one SYNC per period, one guarded set-point per drive per SYNC.

Modes: enabling -> idle -> (ramp -> plan -> done) | (mirror <-> hold); estop and fault from
anywhere. Plans and mirror samples arrive on other threads and are validated there; the
cycle thread alone decides what is sent, and every set-point it sends comes out of
`SetpointGuard` (safety.py).

Timing: each cycle starts at an absolute deadline t0 + k*period; its lateness is measured
every cycle. Plan time advances one period per SYNC, not by the wall clock, so a late cycle
stretches the motion slightly instead of making it jump. A cycle later than a whole period
counts as a deadline miss and the schedule re-anchors (no burst of catch-up SYNCs).

Watchdog (mirror mode only): no valid tsc/twin/joints sample for `watchdog_s`, or the source's
liveliness token gone -> HOLD: the master keeps the drives in OPERATION ENABLED and brakes the
set-point to rest under the acceleration limit (a master-side hold, not a CiA 402 quick stop,
so the stream can resume without re-enabling). Plans are complete when accepted and play to
the end even if their publisher goes away. E-stop and drive faults use CiA 402 quick stop
(controlword 0x0002, drives decelerate at 0x6085 and stay in QUICK STOP ACTIVE).
"""
from __future__ import annotations

import logging
import os
import queue
import sys
import threading
import time
from dataclasses import dataclass
from typing import Protocol

import can
import numpy as np

from schemas.gen import tsc_pb2 as tsc
from services.actuator import plan as plan_mod
from services.actuator.config import RobotConfig
from services.actuator.cia402 import emcy_text, state_name
from services.actuator.master import DriveMaster
from services.actuator.safety import PlanRejected, SetpointGuard, validate_plan, validate_sample

log = logging.getLogger("tsc.actuator")


@dataclass
class StreamConfig:
    """Run-time behaviour of the cycle loop (robot facts live in the robot config)."""
    mode: str = "plan"              # "plan": play tsc/plan/trajectory; "mirror": follow tsc/twin/joints
    watchdog_s: float = 0.050       # mirror stream silence before the drives are held
    status_period_s: float = 0.5    # tsc/actuator/status rate (and at once on every mode change)
    # A drive with no TPDO for this many of our cycles (0.3 s) is treated as lost: the span of a
    # CANopen heartbeat consumer. Counted in cycles, not seconds, so a stalled host does not fault
    # the robot. 25 (0.1 s) faulted healthy emulated drives whose thread the 2-core test machine
    # starved while the learner started up.
    drive_silence_cycles: int = 75
    lateness_window: int = 15000    # cycles in the rolling lateness statistics (60 s at 250 Hz)
    rt_priority: int = 0            # >0: run the cycle thread SCHED_FIFO at this priority (deployments)
    late_s: float = 0.001           # a cycle later than this counts as late


def set_realtime_hints() -> None:
    """What a Python process can do for a 4 ms loop without privileges: hand the GIL over
    every 0.25 ms instead of every 5 ms, so the cycle thread waking from its sleep waits for
    the other threads (drive emulator, publisher, Zenoh) at most that long."""
    sys.setswitchinterval(0.00025)


def set_fifo_priority(priority: int) -> None:
    """SCHED_FIFO for the calling thread (the cycle thread); needs CAP_SYS_NICE or root."""
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))


class Sink(Protocol):
    """Where the loop's outputs go (the service: the Zenoh bus; tests: anything)."""
    def cycle(self, stamp_ns: int, command: np.ndarray, actual: np.ndarray, frames: list[can.Message]) -> None: ...
    def status(self, msg: tsc.ActuatorStatus) -> None: ...
    def say(self, level: int, text: str) -> None: ...


class ActuatorCore:
    """The actuator minus the bus: feed it plans, samples and e-stops; it drives the master."""

    def __init__(self, cfg: RobotConfig, master: DriveMaster, sink: Sink, scfg: StreamConfig | None = None,
                 interface: str = "virtual"):
        self.cfg, self.master, self.sink = cfg, master, sink
        self.scfg = scfg or StreamConfig()
        self.interface = interface
        self.n = len(cfg.joints)
        self.mode = "enabling"
        self.reason = "bringing the drives up"
        self.guard: SetpointGuard | None = None
        self._lock = threading.Lock()          # guards everything other threads hand in
        self._pending_plan = None
        self._ramp_points: np.ndarray | None = None   # playing: ramp-in, then the resampled plan
        self._plan_points: np.ndarray | None = None
        self._plan_k = 0                               # next row of whichever is playing
        self._first_pending = 0                        # arrival stamp (ns) of a plan not yet on CAN
        self._mirror_target: dict[int, float] = {}
        self._mirror_rx = 0.0                  # monotonic time of the last valid sample
        self._mirror_fresh = False
        self._mirror_seq = 0                   # valid samples so far
        self._mirror_used = 0                  # the sample the interpolation runs toward
        self._mirror_interval = 0.0            # smoothed time between samples
        self._mir_from = self._mir_to = self._mir_cur = None
        self._mir_t0 = 0.0
        self.source_alive = True
        self._estop_request: tuple[bool, str] | None = None
        self._stop = threading.Event()
        self._out: queue.SimpleQueue = queue.SimpleQueue()
        # figures
        self.cycles = 0
        self.late_cycles = 0
        self.deadline_misses = 0
        self._lateness = np.zeros(self.scfg.lateness_window)
        self.trace: list[tuple[float, float]] | None = None   # the bench sets a list: (start, lateness) per cycle
        self.plans_rejected = 0
        self.plans_done = 0
        self.last_rejection = ""
        self.samples_rejected = 0
        self.watchdog_holds = 0
        # (decided at, last valid sample at, that cycle's lateness, stream silent?) per hold
        self.hold_events: list[tuple[float, float, float, bool]] = []
        self._last_late = 0.0
        self.plan_name = ""
        self.first_setpoint_ms = 0.0
        self.tracking_max = 0.0
        self.fe_max = np.zeros(self.n)
        self.fe_now = np.zeros(self.n)
        self.actual = np.zeros(self.n)
        self.statuswords = [0] * self.n
        self.error_codes = [0] * self.n
        self._status_due = 0.0
        self._status_now = False
        self.enabled = threading.Event()
        self._threads: list[threading.Thread] = []

    # ---- lifecycle -----------------------------------------------------------------------
    def start(self, enable_timeout: float = 5.0) -> None:
        actual = self.master.configure()
        self.actual = np.array([self.cfg.to_rad(c) for c in actual])
        self.guard = SetpointGuard(self.cfg, self.actual)
        self._cycle_no = 0      # SYNCs sent; TPDO n answers SYNC n
        self._hist: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}   # cycle -> (set-point, plan ref)
        self._tpdo_stamp = [None] * self.n
        self._tpdo_age = [0] * self.n
        for target, name in ((self._publish_loop, "actuator-publish"), (self._run, "actuator-cycle")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        self.master.enable(enable_timeout)
        with self._lock:
            if self.mode == "enabling":
                self.mode, self.reason = "idle", "drives operation enabled"
                self._status_now = True
            else:   # an e-stop or fault came in during bring-up: it wins over the enabling
                self.master.quick_stop_all()
        self.enabled.set()
        self.sink.say(logging.INFO, "actuator: drives operation enabled")

    def halt(self) -> None:
        """Stop the cycle loop, then let the publisher flush what the loop handed it."""
        self._stop.set()
        for t in reversed(self._threads):   # cycle thread first, publisher last
            t.join(5.0)
        self._threads = []
        while not self._out.empty():         # what the last cycle queued after the publisher left
            item = self._out.get()
            self.sink.cycle(*item[1:]) if item[0] == "cycle" else self.sink.status(item[1])
        time.sleep(3 * self.cfg.cycle_s)     # the drives' answers to the last SYNC
        late = self.master.tap.drain()
        if late and self.guard is not None:
            self.sink.cycle(time.time_ns(), self.guard.pos.copy(), self.actual, late)

    def stop(self) -> None:
        self.halt()
        self.master.close()

    # ---- inputs (any thread) -------------------------------------------------------------
    def submit_plan(self, traj: tsc.Trajectory, arrival_ns: int | None = None) -> None:
        """Validate and queue a plan; raises PlanRejected (counted, reported) if it must not play."""
        arrival_ns = arrival_ns or time.time_ns()
        try:
            if self.scfg.mode != "plan":
                raise PlanRejected(f"plan {traj.name}: actuator runs in {self.scfg.mode} mode")
            valid = validate_plan(traj, self.cfg)
            with self._lock:
                if self.mode in ("estop", "fault"):
                    raise PlanRejected(f"plan {valid.name}: drives stopped ({self.reason}); release the e-stop first")
                base = self.guard.pos.copy()
            points = plan_mod.resample(valid, base, self.cfg.cycle_s)
        except PlanRejected as e:
            with self._lock:
                self.plans_rejected += 1
                self.last_rejection = str(e)
                self._status_now = True
            self.sink.say(logging.WARNING, f"actuator: rejected {e}")
            raise
        with self._lock:
            self._pending_plan = (valid, points, arrival_ns)
        if valid.out_of_range_points:
            self.sink.say(logging.WARNING, f"actuator: plan {valid.name}: {valid.out_of_range_points} points "
                                           "outside the joint limits, clamped")

    def mirror_sample(self, msg, stamp_ns: int = 0) -> None:
        """A tsc/twin/joints sample; raises PlanRejected for NaN, unknown joints or stale stamps."""
        try:
            if self.scfg.mode != "mirror":
                raise PlanRejected(f"joint sample ignored: actuator runs in {self.scfg.mode} mode")
            target = validate_sample(msg, self.cfg)
            if stamp_ns and time.time_ns() - stamp_ns > self.scfg.watchdog_s * 1e9:
                raise PlanRejected(f"stale joint sample, {(time.time_ns() - stamp_ns) / 1e6:.0f} ms old")
        except PlanRejected:
            with self._lock:
                self.samples_rejected += 1
            raise
        with self._lock:
            self._mirror_target.update(target)
            now = time.monotonic()
            gap = now - self._mirror_rx
            if gap < 1.0:
                self._mirror_interval = gap if not self._mirror_interval else 0.7 * self._mirror_interval + 0.3 * gap
            self._mirror_rx = now
            self._mirror_fresh = True
            self._mirror_seq += 1

    def set_source_alive(self, alive: bool) -> None:
        with self._lock:
            self.source_alive = alive

    def estop(self, engage: bool, reason: str = "") -> None:
        with self._lock:
            self._estop_request = (engage, reason or ("e-stop" if engage else "e-stop released"))

    # ---- the loop ------------------------------------------------------------------------
    def _account(self, k: int, start: float, late: float) -> None:
        if self.trace is not None:
            self.trace.append((start, late))
        self._lateness[k % len(self._lateness)] = late
        self._last_late = late
        self.cycles += 1
        if late > self.scfg.late_s:
            self.late_cycles += 1
        if late > self.cfg.cycle_s:
            self.deadline_misses += 1

    def _run_on_kernel_sync(self) -> None:
        """SocketCAN: the broadcast manager sends SYNC; each cycle runs when its loopback copy
        arrives and must get its RPDOs out before the next one. Lateness = SYNC -> cycle start."""
        period, k, warned = self.cfg.cycle_s, 0, False
        while not self._stop.is_set():
            stamp = self.master.wait_sync(20 * period)
            if stamp is None:
                if not warned:
                    self.sink.say(logging.ERROR, "actuator: no SYNC seen from the kernel broadcast manager")
                    warned = True
                continue
            self._account(k, time.perf_counter(), max(0.0, time.time() - stamp))
            k += 1
            try:
                self._cycle()
            except Exception:
                log.exception("actuator: cycle failed")

    def _run(self) -> None:
        if self.scfg.rt_priority > 0:
            try:
                set_fifo_priority(self.scfg.rt_priority)
            except OSError as e:
                self.sink.say(logging.WARNING, f"actuator: SCHED_FIFO {self.scfg.rt_priority} refused ({e}); "
                                               "running at normal priority")
        if self.master.kernel_sync:
            return self._run_on_kernel_sync()
        period = self.cfg.cycle_s
        next_t = time.perf_counter()
        k = 0
        while not self._stop.is_set():
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            now = time.perf_counter()
            late = now - next_t
            self._account(k, now, late)
            k += 1
            if late > period:
                next_t += int(late // period) * period
            try:
                self._cycle()
            except Exception:   # a bug must not leave the drives without SYNC silently
                log.exception("actuator: cycle failed")
            next_t += period

    def _enter(self, mode: str, reason: str, level: int = logging.INFO) -> None:
        if mode != self.mode or reason != self.reason:
            self.mode, self.reason = mode, reason
            self._status_now = True
            self.sink.say(level, f"actuator: {mode}: {reason}")

    def _cycle(self) -> None:
        cfg, g = self.cfg, self.guard
        now = time.monotonic()
        pos, sw, stamps = self.master.feedback()
        self.actual = np.array([cfg.to_rad(c) for c in pos])
        self._cycle_no = self.master.sync_count if self.master.kernel_sync else self._cycle_no + 1
        if sw != self.statuswords:
            self._status_now = True    # a drive changed state: say so at once
        self.statuswords = sw
        # Following error: TPDO number n answers SYNC n, which latched the set-point of cycle n-1.
        in_force = np.array([self._hist.get(c - 1, (self.actual, None))[0][i] for i, c in enumerate(stamps)])
        self.fe_now = in_force - self.actual
        with self._lock:
            self._apply_requests(now, sw, stamps)
            desired = self._desired(now)
        if self.mode in ("estop", "fault", "enabling"):
            g.reset(self.actual)
            sp = self.actual.copy()
        elif desired is None:
            sp = g.brake()
        else:
            sp = g.step(desired)
        self.master.send_sync()
        self.master.send_targets([cfg.to_counts(x) for x in sp])
        stamp = time.time_ns()
        if self._first_pending and self.mode in ("ramp", "plan"):
            self.first_setpoint_ms = (stamp - self._first_pending) / 1e6
            self._first_pending = 0
            self._status_now = True
        if self.mode == "plan":
            # against the plan's reference as clamped to the limits (the drives are never sent more)
            refs = [self._hist.get(c - 1, (None, None))[1] for c in stamps]
            if all(r is not None for r in refs):
                ref = np.array([r[i] for i, r in enumerate(refs)])
                err = np.abs(np.clip(ref, g.lo, g.hi) - self.actual)
                self.fe_max = np.maximum(self.fe_max, np.abs(self.fe_now))
                self.tracking_max = max(self.tracking_max, float(err.max()))
        self._hist[self._cycle_no] = (sp, desired if self.mode == "plan" else None)
        self._hist.pop(self._cycle_no - 500, None)
        self._out.put(("cycle", stamp, sp, self.actual, self.master.tap.drain()))
        if self._status_now or now >= self._status_due:
            self._status_now = False
            self._status_due = now + self.scfg.status_period_s
            self._out.put(("status", self.status_msg()))

    def _apply_requests(self, now: float, sw: list[int], stamps: list) -> None:
        """Under the lock: e-stop, faults, new plans; decides the mode for this cycle."""
        req, self._estop_request = self._estop_request, None
        if req is not None:
            engage, reason = req
            if engage and self.mode != "estop":
                self.master.quick_stop_all()
                self._abort_plan()
                self._enter("estop", reason, logging.WARNING)
            elif not engage and self.mode in ("estop", "fault"):
                self._enter("enabling", f"re-enabling after {self.reason} ({reason})")
                threading.Thread(target=self._re_enable, daemon=True).start()
        if self.mode not in ("enabling", "fault"):
            for fault in self.master.take_faults():
                self.error_codes[[j.node_id for j in self.cfg.joints].index(fault.node_id)] = fault.code
                self._fault(str(fault))
                break
            else:
                for i, (word, stamp) in enumerate(zip(sw, stamps)):   # stamp: TPDO count
                    j = self.cfg.joints[i]
                    if word & 0x4F in (0x08, 0x0F):
                        self._fault(f"drive {j.node_id} ({j.name}) reports FAULT (statusword 0x{word:04X})")
                        break
                    if stamp != self._tpdo_stamp[i]:
                        self._tpdo_stamp[i], self._tpdo_age[i] = stamp, 0
                    else:
                        self._tpdo_age[i] += 1
                    if self._tpdo_age[i] > self.scfg.drive_silence_cycles:
                        self._fault(f"drive {j.node_id} ({j.name}) silent: no TPDO for "
                                    f"{self.scfg.drive_silence_cycles} cycles")
                        break
        if self.mode in ("estop", "fault"):
            self._pending_plan = None
            return
        if self.mode == "enabling":   # a plan that came early plays once the drives are up
            return
        if self._pending_plan is not None:
            valid, points, arrival = self._pending_plan
            self._pending_plan = None
            goal = points[0]
            self._ramp_points = plan_mod.ramp(self.guard.pos, goal, self.cfg)
            self._plan_points, self._plan_k = points, 0
            self.plan_name = valid.name
            self._first_pending = arrival
            self.tracking_max = 0.0
            self.fe_max = np.zeros(self.n)
            self._enter("ramp", f"plan {valid.name}: ramp to its first point")
        if self.scfg.mode == "mirror" and self.mode in ("idle", "mirror", "hold"):
            silent = now - self._mirror_rx > self.scfg.watchdog_s
            if self.mode == "mirror" and (silent or not self.source_alive):
                self.watchdog_holds += 1
                self.hold_events.append((now, self._mirror_rx, self._last_late, silent))
                why = ("source liveliness lost" if not self.source_alive
                       else f"mirror stream silent for more than {self.scfg.watchdog_s * 1000:.0f} ms")
                self._mirror_fresh = False
                self._mir_cur = self._mir_from = self._mir_to = None
                self._enter("hold", why, logging.WARNING)
            elif self.mode in ("idle", "hold") and self._mirror_fresh and not silent and self.source_alive:
                self._enter("mirror", "following tsc/twin/joints")

    def _fault(self, why: str) -> None:
        self.master.quick_stop_all()
        self._abort_plan()
        self._enter("fault", why, logging.ERROR)

    def _abort_plan(self) -> None:
        self._plan_points = self._ramp_points = None
        self._first_pending = 0

    def _re_enable(self) -> None:
        try:
            self.master.enable()
        except Exception as e:
            with self._lock:
                self._enter("fault", f"re-enable failed: {e}", logging.ERROR)
            return
        self.master.take_faults()   # EMCYs of the fault just cleared
        with self._lock:
            self._tpdo_age = [0] * self.n
            self.guard.reset(self.actual)
            self.error_codes = [0] * self.n
            if self.mode == "enabling":
                self._enter("idle", "drives operation enabled")
            else:
                self.master.quick_stop_all()

    def _desired(self, now: float) -> np.ndarray | None:
        """Under the lock: this cycle's desired pose; None means brake and hold."""
        g = self.guard
        if self.mode == "ramp":
            if self._ramp_points is not None and self._plan_k < len(self._ramp_points):
                d = self._ramp_points[self._plan_k]
                self._plan_k += 1
                return d
            self._plan_k = 0
            self._enter("plan", f"playing plan {self.plan_name}")
        if self.mode == "plan":
            if self._plan_k < len(self._plan_points):
                d = self._plan_points[self._plan_k]
                self._plan_k += 1
                return d
            self.plans_done += 1
            last = self._plan_points[-1]
            self._plan_points = None
            self._enter("done", f"plan {self.plan_name} finished")
            self.sink.say(logging.INFO, f"actuator: plan {self.plan_name} finished, max tracking error "
                                        f"{np.degrees(self.tracking_max):.3f} deg")
            return last
        if self.mode == "mirror":
            # The twin publishes at a few Hz (8 by default): go from the last point to the newest
            # sample linearly over one sample interval, so the drives move smoothly, one sample late.
            if self._mir_cur is None:
                self._mir_cur = g.pos.copy()
            if self._mirror_seq != self._mirror_used:
                self._mirror_used = self._mirror_seq
                self._mir_from = self._mir_cur.copy()
                self._mir_to = self._mir_cur.copy()
                for i, x in self._mirror_target.items():
                    self._mir_to[i] = x
                self._mir_t0 = self._mirror_rx
            if self._mir_to is not None:
                span = min(max(self._mirror_interval, self.cfg.cycle_s), 0.5)
                s = min(max((now - self._mir_t0) / span, 0.0), 1.0)
                self._mir_cur = self._mir_from + (self._mir_to - self._mir_from) * s
            return self._mir_cur.copy()
        if self.mode == "hold":
            return None
        return g._prev_desired if g._prev_desired is not None else None

    # ---- outputs ---------------------------------------------------------------------------
    def status_msg(self) -> tsc.ActuatorStatus:
        lat = self._lateness[:min(self.cycles, len(self._lateness))]
        st = tsc.ActuatorStatus(
            interface=self.interface, mode=self.mode, reason=self.reason, cycles=self.cycles,
            late_cycles=self.late_cycles, deadline_misses=self.deadline_misses,
            lateness_median_us=float(np.median(lat) * 1e6) if len(lat) else 0.0,
            lateness_p99_us=float(np.percentile(lat, 99) * 1e6) if len(lat) else 0.0,
            lateness_max_us=float(lat.max() * 1e6) if len(lat) else 0.0,
            plans_rejected=self.plans_rejected, last_rejection=self.last_rejection,
            setpoints_clamped=self.guard.clamped if self.guard else 0,
            tracking_error_max_rad=self.tracking_max, plan=self.plan_name,
            plan_to_first_setpoint_ms=self.first_setpoint_ms, watchdog_holds=self.watchdog_holds,
            samples_rejected=self.samples_rejected, frames_sent=self.master.tap.sent,
            frames_received=self.master.tap.received, estop=self.mode == "estop",
            sync_period_s=self.cfg.cycle_s, plans_done=self.plans_done)
        for i, j in enumerate(self.cfg.joints):
            sw = self.statuswords[i]
            code = self.error_codes[i] or self.master.last_emcy.get(j.node_id, 0)
            st.drives.add(node_id=j.node_id, joint=j.name, state=state_name(sw), statusword=sw,
                          fault=state_name(sw) in ("FAULT", "FAULT REACTION ACTIVE"), error_code=code,
                          error_text=emcy_text(code) if code else "", position_rad=float(self.actual[i]),
                          following_error_rad=float(self.fe_now[i]), following_error_max_rad=float(self.fe_max[i]))
        return st

    def _publish_loop(self) -> None:
        while not (self._stop.is_set() and self._out.empty()):
            try:
                item = self._out.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                if item[0] == "cycle":
                    self.sink.cycle(*item[1:])
                else:
                    self.sink.status(item[1])
            except Exception:
                log.exception("actuator: publishing failed")
