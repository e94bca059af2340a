"""The real-time levers a Python process has for a 4 ms loop, each taken where the system permits.

  SCHED_FIFO     the loop's thread (or a whole process) above every normal task: needs root or
                 CAP_SYS_NICE or an RLIMIT_RTPRIO. Below the kernel's threaded IRQs (50), so the
                 CAN interface's interrupts still get through.
  mlockall       no page fault inside a cycle (MCL_ONFAULT: pages are locked as they are touched,
                 so a process with many thread stacks does not pin them all up front).
  CPU affinity   the loop on a CPU of its own (isolcpus on a robot PC).
  gc discipline  the garbage collector's pauses (a full collection: milliseconds) kept out of the
                 cycles: everything built at start-up is frozen out of collection (gc.freeze), the
                 automatic collector is off, and `SlackCollector` collects in a cycle's slack.

`apply()` returns one sentence per lever refused, for the caller to say once and go on.
Also the bare loop (`python -m services.realtime --bare-loop`): a loop that does nothing but keep
the same 4 ms deadlines at the same priority, so a run's cycle figures come with what the machine
gives a loop that does no work, measured side by side.
"""
from __future__ import annotations

import argparse
import ctypes
import ctypes.util
import gc
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

MCL_CURRENT, MCL_FUTURE, MCL_ONFAULT = 1, 2, 4


def add_args(ap: argparse.ArgumentParser, what: str) -> None:
    ap.add_argument("--rt-priority", type=int, default=0, metavar="N",
                    help=f"run {what} SCHED_FIFO at priority N (1-49; needs root or CAP_SYS_NICE), with memory "
                         "locked (mlockall); default 0: normal priority")
    ap.add_argument("--cpu", type=int, action="append", default=None, metavar="K",
                    help=f"pin {what} to CPU K (repeatable); default: any CPU")


def _libc() -> ctypes.CDLL:
    return ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)


def name_thread(name: str) -> None:
    """The calling thread's name as the kernel shows it (top -H, /proc/PID/task/TID/comm; 15 bytes):
    Python 3.11's thread names are its own only."""
    _libc().prctl(15, name.encode()[:15], 0, 0, 0)   # PR_SET_NAME


def set_fifo(priority: int, inherit: bool = True) -> None:
    """SCHED_FIFO for the calling thread; inherit=False: threads it starts later do not inherit it
    (SCHED_RESET_ON_FORK: a library's pool spawned lazily from a real-time thread stays normal)."""
    os.sched_setscheduler(0, os.SCHED_FIFO | (0 if inherit else os.SCHED_RESET_ON_FORK), os.sched_param(priority))


def set_thread_fifo(thread, priority: int, name: str = "") -> None:
    """SCHED_FIFO for another thread of this process (threading.Thread, by its kernel id), and its
    kernel name (as name_thread) where given."""
    # Not passed on: Zenoh starts its runtime's threads lazily, from whichever thread first puts.
    os.sched_setscheduler(thread.native_id, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    if name:
        try:
            Path(f"/proc/self/task/{thread.native_id}/comm").write_text(name[:15])
        except OSError:
            pass   # a name is for top -H only


def lock_memory() -> None:
    if _libc().mlockall(MCL_CURRENT | MCL_FUTURE | MCL_ONFAULT) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


def apply(rt_priority: int, cpus: list[int] | None, whole_process: bool = False) -> list[str]:
    """Take each lever asked for on the calling thread; the sentences of those refused.
    whole_process: the threads it starts later inherit the policy, and the process's memory is
    locked (the actuator's cycle thread keeps its policy to itself, and its main thread locks)."""
    refused = []
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except (OSError, ValueError) as e:
            refused.append(f"CPU affinity {cpus} refused ({e})")
    if rt_priority > 0:
        try:
            set_fifo(rt_priority, inherit=whole_process)
        except OSError as e:
            refused.append(f"SCHED_FIFO {rt_priority} refused ({e})")
        if whole_process:
            try:
                lock_memory()
            except OSError as e:
                refused.append(f"mlockall refused ({e})")
    return refused


def freeze_gc() -> None:
    """After start-up: what exists now is never collected (it lives as long as the process)."""
    gc.collect()
    gc.freeze()


class SlackCollector:
    """The collector run by the loop itself, in a cycle's slack, instead of whenever an
    allocation trips its threshold (which may be inside a cycle, on any thread: CPython collects
    on the thread that allocates, holding the GIL). Generation by generation as CPython's own
    thresholds would, but only when at least `min_slack_s` is left before the next deadline."""

    def __init__(self, min_slack_s: float):
        self.min_slack_s = min_slack_s
        self.thresholds = gc.get_threshold()
        self.collections = [0, 0, 0]
        self.longest_s = 0.0
        gc.disable()

    def maybe_collect(self, slack_s: float) -> None:
        if slack_s < self.min_slack_s:
            return
        counts = gc.get_count()
        gen = next((g for g in (2, 1, 0) if counts[g] > self.thresholds[g]), None)
        if gen is None:
            return
        t = time.perf_counter()
        gc.collect(gen)
        self.collections[gen] += 1
        self.longest_s = max(self.longest_s, time.perf_counter() - t)

    def close(self) -> None:
        gc.enable()


BIN_S = 10e-6        # the bare loop's lateness histogram: 10 us bins ...
BINS = 10_000        # ... up to 100 ms (later ones in the last bin; the max is kept exactly)


def histogram_percentile(counts: np.ndarray, q: float) -> float:
    """The q-th percentile (seconds, a bin's upper edge) of a lateness histogram."""
    cum = np.cumsum(counts)
    return float((np.searchsorted(cum, q / 100.0 * cum[-1]) + 1) * BIN_S)


def bare_loop(period_s: float, report_s: float, out=sys.stdout) -> None:
    """Keep absolute deadlines t0 + k*period, doing nothing; every report_s print the lateness
    figures of the whole run so far as one JSON line (cycles, misses: later than a whole period,
    p50/p99/max us). The lateness goes into a histogram, so a report costs the same after an hour
    as after a second and never makes the loop itself late."""
    counts = np.zeros(BINS, dtype=np.int64)
    cycles = misses = 0
    worst = 0.0
    next_t = time.perf_counter()
    report_at = next_t + report_s
    while True:
        delay = next_t - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        now = time.perf_counter()
        lateness = now - next_t
        counts[min(int(lateness / BIN_S), BINS - 1)] += 1
        cycles += 1
        worst = max(worst, lateness)
        if lateness > period_s:
            misses += 1
            next_t += int(lateness // period_s) * period_s   # re-anchor, as the cycle loop does
        next_t += period_s
        if now >= report_at:
            report_at = now + report_s
            print(json.dumps({"cycles": cycles, "misses": misses, "p50_us": histogram_percentile(counts, 50) * 1e6,
                              "p99_us": histogram_percentile(counts, 99) * 1e6, "max_us": worst * 1e6}),
                  file=out, flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m services.realtime", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bare-loop", action="store_true", help="run the bare loop until stopped")
    ap.add_argument("--period-ms", type=float, default=4.0, help="the loop's period (default %(default)s)")
    ap.add_argument("--report-s", type=float, default=1.0, help="print the figures this often (default %(default)s)")
    add_args(ap, "the bare loop")
    args = ap.parse_args()
    if not args.bare_loop:
        ap.print_help()
        return 0
    for refused in apply(args.rt_priority, args.cpu, whole_process=True):
        print(json.dumps({"refused": refused}), flush=True)
    try:
        bare_loop(args.period_ms / 1000.0, args.report_s)
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
