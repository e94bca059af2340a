"""The cycle loop: one SYNC per period, one guarded set-point per drive per SYNC.

Modes: enabling -> idle -> (ramp -> plan -> done) | (mirror <-> hold); estop and fault from
anywhere. Plans and mirror samples arrive on other threads and are validated there; the
cycle thread alone decides what is sent, and every set-point it sends comes out of
`SetpointGuard` (safety.py).

One job per room:
  ActuatorCore    lifecycle, the cycle, the mode and why; hands inputs to the rooms below
  PlanPlayer      plan playback: the plan waiting, its ramp-in, one resampled row per SYNC
  MirrorFollower  mirror mode: the newest valid sample, the source's liveliness, interpolation
  DriveWatch      the drives' faults: EMCY, FAULT statusword, no TPDO (drive silent)
  CycleClock      when cycles run (absolute deadlines or the kernel's SYNC), and how late
  CycleBreakdown  where each cycle's time goes: feedback, decide, bus write, hand-off
  Tracking        following error (per drive) and tracking error (against the plan)

Timing: each cycle starts at an absolute deadline t0 + k*period; its lateness is measured
every cycle. Plan time advances one period per SYNC, not by the wall clock, so a late cycle
stretches the motion slightly instead of making it jump. A cycle later than a whole period
counts as a deadline miss and the schedule re-anchors (no burst of catch-up SYNCs).

Watchdog (mirror mode only): no valid tsc/twin/joints sample for `watchdog_s`, or the source's
liveliness token gone -> HOLD: the master keeps the drives in OPERATION ENABLED and brakes the
set-point to rest under the acceleration limit (a master-side hold, not a CiA 402 quick stop,
so the stream can resume without re-enabling). Plans are complete when accepted and play to
the end even if their publisher goes away. E-stop and drive faults use CiA 402 quick stop
(controlword 0x0002, drives decelerate at 0x6085 and stay in QUICK STOP ACTIVE). So does a
fault of the loop itself: an exception inside a cycle quick-stops every drive and puts the
actuator in fault (logged at most once a second); the loop keeps the SYNC going.
"""
from __future__ import annotations

import logging
import queue
import sys
import threading
import time
from dataclasses import dataclass
from typing import Protocol

import can
import numpy as np

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import clock, realtime
from services.actuator import plan as plan_mod
from services.actuator.cia402 import emcy_text, state_name
from services.actuator.master import DriveFault, DriveMaster
from services.actuator.safety import PlanRejected, SetpointGuard, ValidPlan, validate_plan, validate_sample
from twin.robot_config import RobotConfig
from twin.trajectory import resample

log = logging.getLogger("tsc.actuator")

STOPPED = ("estop", "fault", "enabling")   # modes in which the drives do not follow the set-point


@dataclass
class StreamConfig:
    """Run-time behaviour of the cycle loop (robot facts live in the robot config)."""
    mode: str = "plan"              # "plan": play tsc/plan/candidate; "mirror": follow tsc/twin/joints
    watchdog_s: float = 0.050       # mirror stream silence before the drives are held
    status_period_s: float = 0.5    # tsc/actuator/status rate (and at once on every mode change)
    # A drive with no TPDO for this many of our cycles (0.3 s) is treated as lost: the span of a
    # CANopen heartbeat consumer. Counted in cycles, not seconds, so a stalled host does not fault
    # the robot. 25 (0.1 s) faulted healthy emulated drives whose thread the 2-core test machine
    # starved while the learner started up.
    drive_silence_cycles: int = 75
    # Drives that answer from this process's own threads (the emulator of --can virtual) share
    # its fate: a stall of the process silences all of them at once, while the cycle thread,
    # woken by its own clock, goes on counting. Every drive silent together is then this host
    # stalling, not a lost drive: counted and reported, and a fault only after this many cycles
    # (their thread died). 0: real drives, where every drive silent at once is a lost bus.
    shared_fate_silence_cycles: int = 0
    # Those drives also answer each SYNC in turn on a thread that competes with the cycle thread
    # for this process's CPU and GIL. A fresh-clone CI run on a slow machine saw them fall up to
    # 1,700 SYNCs (7 s) behind a cycle that kept its own clock: the feedback the twin's watch
    # compared was seconds old, and it e-stopped a healthy plan. So the cycle thread waits before
    # its SYNC while they owe more than `owed_syncs_max` (at most `owed_wait_max_s` a cycle, and
    # only while they answer at all: none for `owed_stall_s` is a stall, DriveWatch's business).
    # A starved host then shows as late cycles (counted: drive_waits), not as stale feedback.
    # Real drives answer on the wire within the cycle: nothing to wait for.
    owed_syncs_max: int = 2
    owed_wait_max_s: float = 0.05
    owed_stall_s: float = 0.03     # longer than this host's usual 5-20 ms scheduling hiccups
    lateness_window: int = 15000    # cycles in the rolling lateness statistics (60 s at 250 Hz)
    rt_priority: int = 0            # >0: run the cycle thread SCHED_FIFO at this priority
    cpus: tuple[int, ...] = ()      # pin the cycle thread to these CPUs (empty: any)
    # The garbage collector runs in a cycle's slack only, when at least this much is left before the
    # next deadline (services/realtime.py: SlackCollector); 0: CPython's own automatic collection.
    gc_slack_s: float = 0.0015
    late_s: float = 0.001           # a cycle later than this counts as late
    failure_log_s: float = 1.0      # a failing cycle is logged at most once per this many seconds


def set_realtime_hints() -> None:
    """What a Python process can do for a 4 ms loop without privileges: hand the GIL over
    every 0.25 ms instead of every 5 ms, so the cycle thread waking from its sleep waits for
    the other threads (drive emulator, publisher, Zenoh) at most that long."""
    sys.setswitchinterval(0.00025)


class Sink(Protocol):
    """Where the loop's outputs go (the service: the Zenoh bus; tests: anything)."""
    def cycle(self, stamp_ns: int, command: np.ndarray, actual: np.ndarray, frames: list[can.Message]) -> None: ...
    def status(self, msg: tsc.ActuatorStatus) -> None: ...
    def say(self, level: int, text: str) -> None: ...


# ---- the rooms ---------------------------------------------------------------------------

class CycleClock:
    """When cycles run, and how late: absolute deadlines t0 + k*period (or the kernel's SYNC),
    lateness of every cycle (a rolling window), late cycles (> late_s), deadline misses (later
    than a whole period)."""

    def __init__(self, window: int, late_s: float, period_s: float):
        self.late_s, self.period_s = late_s, period_s
        self._lateness = np.zeros(window)
        self.cycles = 0
        self.late_cycles = 0
        self.deadline_misses = 0
        self.last_late = 0.0
        self.waits = 0              # cycles that waited for in-process drives to catch up
        self.wait_max_s = 0.0
        self.trace: list[tuple[float, float]] | None = None   # the bench sets a list: (start, lateness) per cycle

    def account(self, start: float, late: float) -> None:
        if self.trace is not None:
            self.trace.append((start, late))
        self._lateness[self.cycles % len(self._lateness)] = late
        self.last_late = late
        self.cycles += 1
        if late > self.late_s:
            self.late_cycles += 1
        if late > self.period_s:
            self.deadline_misses += 1

    def run(self, stop: threading.Event, cycle, ready=None, wait_max_s: float = 0.0, idle=None) -> None:
        """Call cycle(t) once per period until `stop`, t = time.monotonic() of the instant its
        lateness was measured (the cycle's decisions, e.g. the watchdog's, are as of that instant).
        A cycle later than a whole period re-anchors the schedule: no burst of catch-up cycles.
        With `ready`, a due cycle first waits (up to wait_max_s, sleeping: the GIL goes to the
        threads it waits for) until ready() is true; the wait counts in its lateness. With `idle`,
        idle(slack_s) runs after each cycle, slack_s being the time left before the next one."""
        period = self.period_s
        next_t = time.perf_counter()
        while not stop.is_set():
            delay = next_t - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            if ready is not None and not ready():
                self._wait(stop, ready, wait_max_s)
            now, wall = time.perf_counter(), time.monotonic()
            late = now - next_t
            self.account(now, late)
            if late > period:
                next_t += int(late // period) * period
            cycle(wall)
            next_t += period
            if idle is not None:
                idle(next_t - time.perf_counter())

    def _wait(self, stop: threading.Event, ready, wait_max_s: float) -> None:
        t = time.perf_counter()
        self.waits += 1
        while not stop.is_set() and time.perf_counter() - t < wait_max_s and not ready():
            time.sleep(0.0002)
        self.wait_max_s = max(self.wait_max_s, time.perf_counter() - t)

    def run_on_kernel_sync(self, stop: threading.Event, master: DriveMaster, cycle, say) -> None:
        """SocketCAN: the broadcast manager sends SYNC; each cycle runs when its loopback copy
        arrives and must get its RPDOs out before the next one. Lateness = SYNC -> cycle start."""
        warned = False
        while not stop.is_set():
            stamp = master.wait_sync(20 * self.period_s)
            if stamp is None:
                if not warned:
                    say(logging.ERROR, "actuator: no SYNC seen from the kernel broadcast manager")
                    warned = True
                continue
            now, wall = time.perf_counter(), time.monotonic()
            self.account(now, max(0.0, time.time() - stamp))
            cycle(wall)

    def fill(self, st: tsc.ActuatorStatus) -> None:
        lat = self._lateness[:min(self.cycles, len(self._lateness))]
        st.cycles, st.late_cycles, st.deadline_misses = self.cycles, self.late_cycles, self.deadline_misses
        st.drive_waits, st.drive_wait_max_ms = self.waits, self.wait_max_s * 1000.0
        if len(lat):
            st.lateness_median_us = float(np.median(lat) * 1e6)
            st.lateness_p99_us = float(np.percentile(lat, 99) * 1e6)
            st.lateness_max_us = float(lat.max() * 1e6)


class CycleBreakdown:
    """Where each cycle's time goes, per phase, over a rolling window (us in the status):
    feedback (the drives' last TPDOs read and converted), decide (requests, mode, guard),
    bus (SYNC + RPDOs packed and written), handoff (tracking, outputs queued for the publisher)."""

    PHASES = ("feedback", "decide", "bus", "handoff")

    def __init__(self, window: int):
        self._t = np.zeros((window, len(self.PHASES)))
        self._n = 0

    def add(self, marks: tuple[float, ...]) -> None:
        """marks: perf_counter() at the cycle's start and at the end of each phase."""
        self._t[self._n % len(self._t)] = np.diff(marks)
        self._n += 1

    def fill(self, st: tsc.ActuatorStatus) -> None:
        t = self._t[:min(self._n, len(self._t))]
        if not len(t):
            return
        med, p99, mx = np.median(t, axis=0), np.percentile(t, 99, axis=0), t.max(axis=0)
        for k, name in enumerate(self.PHASES):
            st.phases.add(name=name, median_us=med[k] * 1e6, p99_us=p99[k] * 1e6, max_us=mx[k] * 1e6)


class DriveWatch:
    """The drives' own faults, decided once per cycle: an EMCY, a FAULT statusword, or a drive
    silent (no TPDO) for `silence_cycles` of our cycles. With `shared_fate_cycles`, every drive
    silent at once is a host stall (`host_stalls`, the longest in `host_stall_max_cycles`) until
    it lasts that long."""

    def __init__(self, cfg: RobotConfig, silence_cycles: int, shared_fate_cycles: int = 0):
        self.cfg, self.silence_cycles, self.shared_fate_cycles = cfg, silence_cycles, shared_fate_cycles
        self.host_stalls = 0
        self.host_stall_max_cycles = 0
        self._stalled = False
        n = len(cfg.joints)
        self._index = {j.node_id: i for i, j in enumerate(cfg.joints)}
        self.statuswords = [0] * n
        self.error_codes = [0] * n
        self._tpdo_count: list[int | None] = [None] * n
        self._tpdo_age = [0] * n

    def observe(self, sw: list[int]) -> bool:
        """This cycle's statuswords; True if a drive changed state."""
        changed = sw != self.statuswords
        self.statuswords = sw
        return changed

    def check(self, faults: list[DriveFault], tpdo_counts: list[int]) -> str | None:
        """The first fault found this cycle (why, for the status), or None."""
        for fault in faults:
            self.error_codes[self._index[fault.node_id]] = fault.code
            return str(fault)
        for i, (word, count) in enumerate(zip(self.statuswords, tpdo_counts)):
            j = self.cfg.joints[i]
            if word & 0x4F in (0x08, 0x0F):
                return f"drive {j.node_id} ({j.name}) reports FAULT (statusword 0x{word:04X})"
            if count != self._tpdo_count[i]:
                self._tpdo_count[i], self._tpdo_age[i] = count, 0
            else:
                self._tpdo_age[i] += 1
        # A stall can catch the drives' thread mid-sweep, after it answered a SYNC for some drives
        # and not yet for the rest: those few are a cycle fresher. So a silent drive is lost only
        # while another answered within the last half span; if none did, all are stalled together.
        oldest, freshest = max(self._tpdo_age), min(self._tpdo_age)
        if self.shared_fate_cycles and oldest > self.silence_cycles and freshest > self.silence_cycles // 2:
            if not self._stalled:
                self._stalled = True
                self.host_stalls += 1
            self.host_stall_max_cycles = max(self.host_stall_max_cycles, oldest)
            if freshest > self.shared_fate_cycles:
                return (f"every drive silent: no TPDO for {self.shared_fate_cycles} cycles (the emulated "
                        f"drives' thread in this process stopped answering)")
            return None
        if self._stalled:
            # The stall is over: the drives' answers to its backlog arrive one by one, so the
            # rest count their silence from now (one lost for good is caught that much later).
            self._stalled = False
            self._tpdo_age = [0] * len(self._tpdo_age)
        ages = list(zip(self.cfg.joints, self._tpdo_age))
        lost = [j for j, age in ages if age > self.silence_cycles]
        if lost:
            # Every one named: all of them at once is their bus or their process gone. A process
            # killed mid-sweep answered the last SYNC for some drives and not the rest: those are a
            # cycle or so fresher now, and named too once silent for more than half the span.
            names = lambda js: ", ".join(f"{j.node_id} ({j.name})" for j in js)
            why = f"drive{'s' if len(lost) > 1 else ''} {names(lost)} silent: no TPDO for {self.silence_cycles} cycles"
            going = [(j, age) for j, age in ages if self.silence_cycles // 2 < age <= self.silence_cycles]
            if going:
                lo, hi = min(a for _, a in going), max(a for _, a in going)
                why += f"; {names(j for j, _ in going)} silent for {lo if lo == hi else f'{lo}-{hi}'} cycles too"
            return why
        return None

    def clear(self) -> None:
        """After the drives were re-enabled: old faults are gone, silence counts from now."""
        self._tpdo_age = [0] * len(self._tpdo_age)
        self.error_codes = [0] * len(self.error_codes)


class PlanPlayer:
    """Plan playback: the validated plan waiting for the cycle thread, then its minimum-jerk
    ramp-in from the current set-point, then the plan resampled to one row per SYNC."""

    def __init__(self, cfg: RobotConfig):
        self.cfg = cfg
        self._pending: tuple[ValidPlan, np.ndarray, int, str, str] | None = None
        self._ramp: np.ndarray | None = None
        self._points: np.ndarray | None = None
        self._k = 0                        # next row of whichever is playing
        self.name = ""
        self.digest = ""                   # plan_digest of the plan playing or last played
        self.skill = ""                    # the skill it performs (its SkillRef's name; "" for none)
        self.first_pending_ns = 0          # arrival stamp of a plan not yet on CAN
        self.first_setpoint_ms = 0.0
        self.done = 0
        self.rejected = 0
        self.last_rejection = ""

    def offer(self, valid: ValidPlan, points: np.ndarray, arrival_ns: int, digest: str = "", skill: str = "") -> None:
        self._pending = (valid, points, arrival_ns, digest, skill)   # a newer plan replaces one not yet begun

    def drop_pending(self) -> None:
        self._pending = None

    def begin(self, pos: np.ndarray) -> str | None:
        """Start the plan waiting, if any (pre-empting the one playing); its name."""
        if self._pending is None:
            return None
        valid, points, arrival, self.digest, self.skill = self._pending
        self._pending = None
        self._ramp = plan_mod.ramp(pos, points[0], self.cfg)
        self._points, self._k = points, 0
        self.name = valid.name
        self.first_pending_ns = arrival
        return valid.name

    def next_ramp(self) -> np.ndarray | None:
        """The ramp's next row; None once it is done (the plan proper starts from row 0)."""
        if self._ramp is not None and self._k < len(self._ramp):
            self._k += 1
            return self._ramp[self._k - 1]
        self._ramp, self._k = None, 0
        return None

    def next_point(self) -> np.ndarray | None:
        """The plan's next row; None once every row was played."""
        if self._points is not None and self._k < len(self._points):
            self._k += 1
            return self._points[self._k - 1]
        return None

    def finish(self) -> np.ndarray:
        """The plan has played: count it, return its last row (held from now on)."""
        self.done += 1
        last = self._points[-1]
        self._points = None
        return last

    def first_setpoint_sent(self, stamp_ns: int) -> bool:
        """Called once a set-point of a ramp/plan went out; True the first time for a plan."""
        if not self.first_pending_ns:
            return False
        self.first_setpoint_ms = (stamp_ns - self.first_pending_ns) / 1e6
        self.first_pending_ns = 0
        return True

    def abort(self) -> None:
        self._points = self._ramp = None
        self.first_pending_ns = 0

    def reject(self, why: str) -> None:
        self.rejected += 1
        self.last_rejection = why


from services.actuator.mirror import MirrorFollower  # noqa: E402 (mirror mode's follower: its own module, #31)


class Tracking:
    """Following error per drive (against the set-point each TPDO actually answers) and, while a
    plan plays, tracking error against the plan's reference as clamped to the limits."""

    HISTORY = 500   # cycles of set-points kept to pair with late TPDOs

    def __init__(self, n: int):
        self._hist: dict[int, tuple[np.ndarray, np.ndarray | None]] = {}   # cycle -> (set-point, plan ref)
        self.fe_now = np.zeros(n)
        self.fe_max = np.zeros(n)
        self.tracking_max = 0.0

    def following(self, actual: np.ndarray, tpdo_counts: list[int]) -> None:
        # TPDO number n answers SYNC n, which latched the set-point of cycle n-1.
        in_force = np.array([self._hist.get(c - 1, (actual, None))[0][i] for i, c in enumerate(tpdo_counts)])
        self.fe_now = in_force - actual

    def against_plan(self, actual: np.ndarray, tpdo_counts: list[int], lo: np.ndarray, hi: np.ndarray) -> None:
        refs = [self._hist.get(c - 1, (None, None))[1] for c in tpdo_counts]
        if all(r is not None for r in refs):
            ref = np.array([r[i] for i, r in enumerate(refs)])
            err = np.abs(np.clip(ref, lo, hi) - actual)
            self.fe_max = np.maximum(self.fe_max, np.abs(self.fe_now))
            self.tracking_max = max(self.tracking_max, float(err.max()))

    def record(self, cycle_no: int, setpoint: np.ndarray, plan_ref: np.ndarray | None) -> None:
        self._hist[cycle_no] = (setpoint, plan_ref)
        self._hist.pop(cycle_no - self.HISTORY, None)

    def new_plan(self) -> None:
        self.tracking_max = 0.0
        self.fe_max = np.zeros_like(self.fe_max)


# ---- the core ----------------------------------------------------------------------------

class ActuatorCore:
    """The actuator minus the bus: feed it plans, samples and e-stops; it drives the master."""

    def __init__(self, cfg: RobotConfig, master: DriveMaster, sink: Sink, scfg: StreamConfig | None = None,
                 interface: str = "virtual", approvals=None, in_process=None):
        self.cfg, self.master, self.sink = cfg, master, sink
        self.in_process = in_process           # emulated drives in this process (emulator.DriveEmulator)
        self._progress, self._progress_t = -1, 0.0
        self.approvals = approvals             # the twin's approvals (approval.ApprovalMatcher) in front of submit_plan: its label
        self.scfg = scfg or StreamConfig()
        self.interface = interface
        self.n = len(cfg.joints)
        self.mode = "enabling"
        self.reason = "bringing the drives up"
        self.guard: SetpointGuard | None = None
        self._lock = threading.Lock()          # guards everything other threads hand in
        self.player = PlanPlayer(cfg)
        self.mirror = MirrorFollower(cfg.cycle_s, cfg)   # ruckig plans within this config's limits
        self.drives = DriveWatch(cfg, self.scfg.drive_silence_cycles, self.scfg.shared_fate_silence_cycles)
        self.clock = CycleClock(self.scfg.lateness_window, self.scfg.late_s, cfg.cycle_s)
        self.breakdown = CycleBreakdown(min(self.scfg.lateness_window, 2500))
        self.gc: realtime.SlackCollector | None = None
        self.realtime = "normal priority"     # the levers in force (status), set by the cycle thread
        self._companions = ""                  # ... and the receive/publish threads' (_raise_companions)
        self.bare: dict = {}                   # the bare loop's latest figures (the service feeds them)
        self.tracking = Tracking(self.n)
        self.actual = np.zeros(self.n)
        self.cycle_failures = 0                # cycles that raised
        self._failure_logged = -1e9
        self._estop_request: tuple[bool, str] | None = None
        self._stop = threading.Event()
        self._out: queue.SimpleQueue = queue.SimpleQueue()
        self._status_due = 0.0
        self._status_now = False
        self.enabled = threading.Event()
        self._threads: list[threading.Thread] = []

    # the bench sets a list here: (start, lateness) per cycle
    @property
    def trace(self):
        return self.clock.trace

    @trace.setter
    def trace(self, value) -> None:
        self.clock.trace = value

    # ---- lifecycle -----------------------------------------------------------------------
    def start(self, enable_timeout: float = 15.0) -> None:
        actual = self.master.configure()
        self.actual = np.array([self.cfg.to_rad(c) for c in actual])
        self.guard = SetpointGuard(self.cfg, self.actual)
        self._cycle_no = 0      # SYNCs sent; TPDO n answers SYNC n
        if self.scfg.gc_slack_s > 0:
            # What start-up built lives as long as we do: frozen out of every collection, before the
            # cycle runs (a full collection here holds the GIL for tens of ms: 49 ms measured).
            realtime.freeze_gc()
        for target, name in ((self._publish_loop, "actuator-publish"), (self._run, "actuator-cycle")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        self._raise_companions()
        self.master.enable(enable_timeout)
        with self._lock:
            if self.mode == "enabling":
                self.mode, self.reason = "idle", "drives operation enabled"
                self._status_now = True
            else:   # an e-stop or fault came in during bring-up: it wins over the enabling
                self.master.quick_stop_all()
        self.enabled.set()
        self.sink.say(logging.INFO, "actuator: drives operation enabled")

    def _raise_companions(self) -> None:
        """The threads the cycle waits on for the GIL, SCHED_FIFO one below it: the frames' receive
        thread and the publisher. At normal priority, a busy loop or the learner preempts them while
        they hold the GIL, and the cycle thread, due, waits behind them (with an extra busy loop on
        one core: 49 misses in 16,150 cycles at a p99 of 103 us, the bare loop beside it 80 us)."""
        prio = self.scfg.rt_priority - 1
        if prio < 1:
            return
        threads = [(t, "actuator-pub") for t in self._threads if t.name == "actuator-publish"]
        threads += [(t, "can-receive") for t in self.master.receive_threads()]
        try:
            for t, name in threads:
                realtime.set_thread_fifo(t, prio, name)
            self._companions = f"receive and publish threads SCHED_FIFO {prio}"
        except OSError as e:
            self._companions = ""
            self.sink.say(logging.WARNING, f"actuator: SCHED_FIFO {prio} for the receive and publish threads "
                                           f"refused ({e}); they run at normal priority")

    def halt(self) -> None:
        """Stop the cycle loop, then let the publisher flush what the loop handed it."""
        self._stop.set()
        for t in reversed(self._threads):   # cycle thread first, publisher last
            t.join(5.0)
        self._threads = []
        while not self._out.empty():         # what the last cycle queued after the publisher left
            item = self._out.get()
            self.sink.cycle(*item[1:]) if item[0] == "cycle" else self.sink.status(item[1])
        # the drives' answers to the last SYNC (TPDO n answers SYNC n), or 0.2 s for a silent drive
        deadline = time.monotonic() + 0.2
        while min(self.master.feedback()[2]) < getattr(self, "_cycle_no", 0) and time.monotonic() < deadline:
            time.sleep(self.cfg.cycle_s)
        time.sleep(self.cfg.cycle_s)         # ... and the tap's copy of the last of them
        late = self.master.tap.drain()
        if late and self.guard is not None:
            self.sink.cycle(clock.now_ns(), self.guard.pos.copy(), self.actual, late)

    def stop(self) -> None:
        self.halt()
        self.master.close()

    # ---- inputs (any thread) -------------------------------------------------------------
    def refuse_verdict(self, why: str) -> None:
        """A verdict refused at the door (its signature): said, and last_rejection; no plan is decided."""
        with self._lock:
            self.player.last_rejection = why
            self._status_now = True
        self.sink.say(logging.WARNING, f"actuator: refused {why}")

    def refuse(self, why: str) -> None:
        """A plan that must not play for a reason outside the core (the ApprovalMatcher's): counted, reported."""
        with self._lock:
            self.player.reject(why)
            self._status_now = True
        self.sink.say(logging.WARNING, f"actuator: refused {why}")

    def _valid(self, traj: tsc.Trajectory) -> ValidPlan:
        if self.scfg.mode != "plan":
            raise PlanRejected(f"plan {traj.name}: actuator runs in {self.scfg.mode} mode")
        return validate_plan(traj, self.cfg)

    def check_plan(self, traj: tsc.Trajectory) -> None:
        """The house's plan rule at once, before the plan waits for anyone (the twin's verdict):
        raises PlanRejected, counted and reported like any refusal."""
        try:
            self._valid(traj)
        except PlanRejected as e:
            self.refuse(str(e))
            raise

    def submit_plan(self, traj: tsc.Trajectory, arrival_ns: int | None = None, digest: str = "") -> None:
        """Validate and queue a plan; raises PlanRejected (counted, reported) if it must not play.
        Whoever calls this has decided the plan may play (the ApprovalMatcher, in the service)."""
        arrival_ns = arrival_ns or clock.now_ns()
        try:
            valid = self._valid(traj)
            with self._lock:
                if self.mode in ("estop", "fault"):
                    raise PlanRejected(f"plan {valid.name}: drives stopped ({self.reason}); release the e-stop first")
                base = self.guard.pos.copy()
            points = resample(valid, base, self.cfg.cycle_s)
        except PlanRejected as e:
            with self._lock:
                self.player.reject(str(e))
                self._status_now = True
            self.sink.say(logging.WARNING, f"actuator: rejected {e}")
            raise
        with self._lock:
            self.player.offer(valid, points, arrival_ns, digest, traj.skill.name)
        if valid.out_of_range_points:
            self.sink.say(logging.WARNING, f"actuator: plan {valid.name}: {valid.out_of_range_points} points "
                                           "outside the joint limits, clamped")

    def mirror_sample(self, msg, stamp_ns: int = 0, clock_why: str = "") -> None:
        """A tsc/twin/joints sample; raises PlanRejected for NaN, unknown joints or stale stamps.

        Its age is bus time against bus time (services/clock.py): the sim's stamp and this clock, each
        corrected by its host's measured offset. `clock_why` says why the two clocks cannot be compared
        within the watchdog (unmeasured, or too uncertain): then no sample is believed fresh."""
        try:
            if self.scfg.mode != "mirror":
                raise PlanRejected(f"joint sample ignored: actuator runs in {self.scfg.mode} mode")
            target = validate_sample(msg, self.cfg)
            if clock_why:
                raise PlanRejected(f"joint sample refused, its age cannot be told: {clock_why}")
            age_ns = clock.now_ns() - stamp_ns
            if stamp_ns and age_ns > self.scfg.watchdog_s * 1e9:
                raise PlanRejected(f"stale joint sample, {age_ns / 1e6:.0f} ms old (bus time)")
            if stamp_ns and age_ns < -self.scfg.watchdog_s * 1e9:   # a clock ahead would pass stale samples as fresh
                raise PlanRejected(f"joint sample stamped {-age_ns / 1e6:.0f} ms ahead of this clock (bus time): "
                                   "its age cannot be told")
        except PlanRejected:
            with self._lock:
                self.mirror.samples_rejected += 1
            raise
        with self._lock:
            self.mirror.accept(target, time.monotonic())

    def set_source_alive(self, alive: bool) -> None:
        with self._lock:
            self.mirror.source_alive = alive

    def twin_gate(self, open_: bool, reason: str = "") -> None:
        """Mirror mode: the twin holds poses back (a pose outside the limits or in contact)."""
        with self._lock:
            self.mirror.twin_holds = "" if open_ else (reason or "the twin holds the poses back")

    def estop(self, engage: bool, reason: str = "") -> None:
        with self._lock:
            self._estop_request = (engage, reason or ("e-stop" if engage else "e-stop released"))

    # ---- the loop ------------------------------------------------------------------------
    def _run(self) -> None:
        realtime.name_thread("actuator-cycle")
        sc = self.scfg
        refused = realtime.apply(sc.rt_priority, list(sc.cpus))
        for why in refused:
            self.sink.say(logging.WARNING, f"actuator: {why}; the cycle goes on without it")
        levers = []
        if sc.rt_priority > 0 and not any(r.startswith("SCHED_FIFO") for r in refused):
            levers.append(f"SCHED_FIFO {sc.rt_priority}")
        if sc.cpus and not any(r.startswith("CPU") for r in refused):
            levers.append(f"cpu {','.join(map(str, sc.cpus))}")
        idle = None
        if sc.gc_slack_s > 0:
            self.gc = realtime.SlackCollector(sc.gc_slack_s)
            idle = self.gc.maybe_collect
            levers.append("gc in slack")
        self.realtime = ", ".join(levers) or "normal priority"
        try:
            if self.master.kernel_sync:
                self.clock.run_on_kernel_sync(self._stop, self.master, self._guarded_cycle, self.sink.say)
            elif self.in_process is not None:
                self.clock.run(self._stop, self._guarded_cycle, self._drives_caught_up, sc.owed_wait_max_s, idle)
            else:
                self.clock.run(self._stop, self._guarded_cycle, idle=idle)
        finally:
            if self.gc is not None:
                self.gc.close()

    def _drives_caught_up(self) -> bool:
        """In-process drives (StreamConfig.owed_syncs_max): owing at most that many SYNCs, or not
        answering at all any more (then there is nothing to wait for). Never raises: it runs
        outside the guarded cycle, on the thread that must keep the SYNC going."""
        try:
            received = self.master.tpdos_received()
            if self.in_process.owed(self.master.syncs_sent, received) <= self.scfg.owed_syncs_max:
                return True
            progress = self.in_process.syncs_answered + received
        except Exception:   # noqa: BLE001 (pacing is a courtesy to the drives; the cycle decides)
            return True
        now = time.perf_counter()
        if progress != self._progress:
            self._progress, self._progress_t = progress, now
        return now - self._progress_t > self.scfg.owed_stall_s

    def _guarded_cycle(self, now: float) -> None:
        try:
            self._cycle(now)
        except Exception as e:   # the loop that drives the motors failed: stop them, say so
            self._cycle_failed(e)

    def _cycle_failed(self, e: Exception) -> None:
        """A cycle raised: quick-stop every drive at once (the RPDOs and a SYNC go out now, not
        with a next cycle that may fail the same way), fault, and log at most once a second."""
        self.cycle_failures += 1
        now = time.monotonic()
        if now - self._failure_logged >= self.scfg.failure_log_s:
            self._failure_logged = now
            log.error("actuator: cycle failed (%d so far), drives quick-stopped", self.cycle_failures, exc_info=e)
        try:
            with self._lock:
                self._fault(f"cycle failed: {type(e).__name__}: {e}")
            self.master.transmit_controlwords()
            self.master.send_sync()
            if self._status_now:   # the cycle that would have said so did not get there
                self._status_now = False
                self._out.put(("status", self.status_msg()))
        except Exception as e2:   # the bus itself may be what failed; the loop must go on
            if now == self._failure_logged:
                log.error("actuator: quick stop after a failed cycle failed too: %s", e2)

    def _enter(self, mode: str, reason: str, level: int = logging.INFO) -> None:
        if mode != self.mode or reason != self.reason:
            self.mode, self.reason = mode, reason
            self._status_now = True
            self.sink.say(level, f"actuator: {mode}: {reason}")

    def _cycle(self, now: float) -> None:
        """One cycle as of `now` (time.monotonic() when the clock woke it)."""
        cfg, g = self.cfg, self.guard
        t0 = time.perf_counter()
        pos, sw, tpdo_counts = self.master.feedback()
        self.actual = np.array([cfg.to_rad(c) for c in pos])
        t_feedback = time.perf_counter()
        self._cycle_no = self.master.sync_count if self.master.kernel_sync else self._cycle_no + 1
        if self.drives.observe(sw):
            self._status_now = True    # a drive changed state: say so at once
        self.tracking.following(self.actual, tpdo_counts)
        with self._lock:
            self._apply_requests(now, tpdo_counts)
            desired = None if self.mode in STOPPED else self._desired(now)
            mode = self.mode
        if mode in STOPPED:
            # The drives ignore the target now, but it must meet their actual position before
            # they are enabled again: moved there at most one velocity-limited step per cycle,
            # so no step on the wire is ever larger than a moving drive's.
            sp = g.follow(self.actual)
        elif desired is None:
            sp = g.brake()
        else:
            sp = g.step(desired)
        t_decide = time.perf_counter()
        self.master.send_sync()
        self.master.send_targets([cfg.to_counts(x) for x in sp])
        t_bus = time.perf_counter()
        stamp = clock.now_ns()
        if mode in ("ramp", "plan") and self.player.first_setpoint_sent(stamp):
            self._status_now = True
        if mode == "plan":
            self.tracking.against_plan(self.actual, tpdo_counts, g.lo, g.hi)
        self.tracking.record(self._cycle_no, sp, desired if mode == "plan" else None)
        self._out.put(("cycle", stamp, sp, self.actual, self.master.tap.drain()))
        if self._status_now or now >= self._status_due:
            self._status_now = False
            self._status_due = now + self.scfg.status_period_s
            self._out.put(("status", self.status_msg()))
        self.breakdown.add((t0, t_feedback, t_decide, t_bus, time.perf_counter()))

    def _apply_requests(self, now: float, tpdo_counts: list[int]) -> None:
        """Under the lock: e-stop, faults, new plans, the watchdog; decides the mode for this cycle."""
        req, self._estop_request = self._estop_request, None
        if req is not None:
            engage, reason = req
            if engage and self.mode != "estop":
                self.master.quick_stop_all()
                self.player.abort()
                self._enter("estop", reason, logging.WARNING)
            elif not engage and self.mode in ("estop", "fault"):
                self._enter("enabling", f"re-enabling after {self.reason} ({reason})")
                threading.Thread(target=self._re_enable, daemon=True).start()
        if self.mode not in ("enabling", "fault"):
            why = self.drives.check(self.master.take_faults(), tpdo_counts)
            if why:
                self._fault(why)
        if self.mode in ("estop", "fault"):
            self.player.drop_pending()
            return
        if self.mode == "enabling":   # a plan that came early plays once the drives are up
            return
        name = self.player.begin(self.guard.pos)
        if name is not None:
            self.tracking.new_plan()
            self._enter("ramp", f"plan {name}: ramp to its first point")
        if self.scfg.mode == "mirror" and self.mode in ("idle", "mirror", "hold"):
            m = self.mirror
            silent = m.silent(now, self.scfg.watchdog_s)
            if self.mode == "mirror" and (silent or not m.source_alive or m.twin_holds):
                m.hold(now, self.clock.last_late, silent)
                why = ("source liveliness lost" if not m.source_alive
                       else f"twin: {m.twin_holds}" if m.twin_holds
                       else f"mirror stream silent for more than {self.scfg.watchdog_s * 1000:.0f} ms")
                self._enter("hold", why, logging.WARNING)
            elif self.mode == "hold" and m.twin_holds and self.reason != f"twin: {m.twin_holds}" \
                    and m.source_alive:
                # held for silence a moment before the twin said why: say the twin's reason
                self._enter("hold", f"twin: {m.twin_holds}", logging.WARNING)
            elif self.mode == "hold" and not m.source_alive and self.reason != "source liveliness lost":
                # held for silence, and now the source is gone as well: say the lasting cause
                self._enter("hold", "source liveliness lost", logging.WARNING)
            elif self.mode in ("idle", "hold") and m.fresh and not silent and m.source_alive and not m.twin_holds:
                self._enter("mirror", f"following {topics.TWIN_JOINTS}")

    def _fault(self, why: str) -> None:
        self.master.quick_stop_all()
        self.player.abort()
        self._enter("fault", why, logging.ERROR)

    def _re_enable(self) -> None:
        try:
            self.master.enable()
        except Exception as e:
            with self._lock:
                self._enter("fault", f"re-enable failed: {e}", logging.ERROR)
            return
        self.master.take_faults()   # EMCYs of the fault just cleared
        with self._lock:
            # The set-point has been following the drives' position while they were stopped
            # (SetpointGuard.follow, on the cycle thread): nothing to reset here.
            self.drives.clear()
            if self.mode == "enabling":
                self._enter("idle", "drives operation enabled")
            else:
                self.master.quick_stop_all()

    def _desired(self, now: float) -> np.ndarray | None:
        """Under the lock: this cycle's desired pose; None means brake and hold."""
        g, p = self.guard, self.player
        if self.mode == "ramp":
            d = p.next_ramp()
            if d is not None:
                return d
            self._enter("plan", f"playing plan {p.name}")
        if self.mode == "plan":
            d = p.next_point()
            if d is not None:
                return d
            last = p.finish()
            self._enter("done", f"plan {p.name} finished")
            self.sink.say(logging.INFO, f"actuator: plan {p.name} finished, max tracking error "
                                        f"{np.degrees(self.tracking.tracking_max):.3f} deg")
            return last
        if self.mode == "mirror":
            return self.mirror.desired(now, g.pos)
        if self.mode == "hold":
            return None
        return g.last_desired   # idle/done: hold the last pose asked for (None: brake)

    # ---- outputs ---------------------------------------------------------------------------
    def status_msg(self) -> tsc.ActuatorStatus:
        p, m, tr, d = self.player, self.mirror, self.tracking, self.drives
        st = tsc.ActuatorStatus(
            interface=self.interface, mode=self.mode, reason=self.reason,
            plans_rejected=p.rejected, last_rejection=p.last_rejection,
            setpoints_clamped=self.guard.clamped if self.guard else 0,
            tracking_error_max_rad=tr.tracking_max, plan=p.name,
            plan_to_first_setpoint_ms=p.first_setpoint_ms, watchdog_holds=m.holds,
            samples_rejected=m.samples_rejected, frames_sent=self.master.tap.sent,
            frames_received=self.master.tap.received, estop=self.mode == "estop",
            host_stalls=d.host_stalls, host_stall_max_ms=d.host_stall_max_cycles * self.cfg.cycle_s * 1000.0,
            sync_period_s=self.cfg.cycle_s, plans_done=p.done, plan_sha256=p.digest, skill=p.skill,
            gate=self.approvals.label if self.approvals is not None else "",
            plans_waiting=self.approvals.waiting if self.approvals else 0,
            verdicts_refused=self.approvals.verdicts_refused if self.approvals else 0)
        self.clock.fill(st)
        self.breakdown.fill(st)
        st.realtime = self.realtime + (f", {self._companions}" if self._companions else "")
        if self.gc is not None:
            st.gc_collections, st.gc_longest_ms = sum(self.gc.collections), self.gc.longest_s * 1000.0
        b = self.bare
        if b:
            st.bare_cycles, st.bare_deadline_misses = b["cycles"], b["misses"]
            st.bare_lateness_median_us, st.bare_lateness_p99_us = b["p50_us"], b["p99_us"]
            st.bare_lateness_max_us = b["max_us"]
        for i, j in enumerate(self.cfg.joints):
            sw = d.statuswords[i]
            code = d.error_codes[i] or self.master.last_emcy.get(j.node_id, 0)
            st.drives.add(node_id=j.node_id, joint=j.name, state=state_name(sw), statusword=sw,
                          fault=state_name(sw) in ("FAULT", "FAULT REACTION ACTIVE"), error_code=code,
                          error_text=emcy_text(code) if code else "", position_rad=float(self.actual[i]),
                          following_error_rad=float(tr.fe_now[i]), following_error_max_rad=float(tr.fe_max[i]))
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
