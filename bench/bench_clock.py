"""Clock figures (services/clock.py): the offset estimate against known injected shifts, and what measuring costs.

Accuracy: this process is the reference (it serves tsc/clock/sync with `clock.answer`, as the conductor
does); four `python -m services.launch.clock measure` processes run at once, each under libfaketime with
its wall clock shifted by 0, +200 ms, -200 ms or +10 s, and publish a tsc/clock/offset/<name> per burst
(BURST exchanges every PERIOD_S, the lowest round trip kept). The injected offset is minus the shift (the
reference's clock minus theirs); per shift: measured minus injected over N bursts (mean, mean of |.|,
worst |.|), the reported uncertainty (mean, max) and the share of bursts whose error it covered.

Cost on the bus, per measuring process: exchanges/s (BURST / PERIOD_S, and as counted at the reference)
and bytes/s of payload and attachment: (request + reply) x BURST / PERIOD_S plus one status publication
(its payload + the bus's 16-byte seq/stamp attachment) per PERIOD_S; the exchange's query and reply carry
no attachment. Zenoh's own framing and key expressions are not counted.

CPU: two idle bus processes side by side over the same interval, TSC_CLOCK_SYNC=on (measuring against
this reference) and off, their process CPU time (every thread's, zenoh's too: the kernel's per-thread
run time in /proc/PID/task/*/schedstat, in ns, where psutil's 10 ms ticks are too coarse); the difference
is the measuring thread's, as a share of one core, and on / off as a ratio. This process's own CPU over
that interval is the reference's cost of answering one measurer (it does nothing else then).
"""
from __future__ import annotations

import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

from bench.lab import faketime_env
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services import clock
from services.bus import Bus, free_port, make_config

ROOT = Path(__file__).resolve().parent.parent
SHIFTS = {"0": ("+0", 0), "+200ms": ("+0.2", 200_000_000), "-200ms": ("-0.2", -200_000_000),
          "+10s": ("+10", 10_000_000_000)}
ATTACHMENT = 16   # services/bus.py: seq u64 + stamp i64 on every publication

IDLE = r"""
import sys, time
from services.bus import Bus, make_config
with Bus.open("viewer", make_config(port=int(sys.argv[1]))) as bus:
    print("up", bus.clock_sync is not None, flush=True)
    sys.stdin.read()   # until the bench closes our stdin
"""


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != clock.ENV_SYNC}
    return dict(env, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", **extra)


def accuracy(port: int, bursts: int, sizes: dict) -> tuple[dict, dict]:
    """Per shift: the errors of `bursts` published estimates; and the sizes seen (statuses)."""
    got: dict[str, list[tsc.ClockOffset]] = {label: [] for label in SHIFTS}
    lock = threading.Lock()

    def on_status(msg: tsc.ClockOffset, meta) -> None:
        label = meta.key.rsplit("/", 1)[-1].removeprefix("bench-")
        with lock:
            if label in got and msg.state == "measured":
                got[label].append(msg)
                sizes.setdefault("status", []).append(msg.ByteSize())

    procs = {}
    with Bus.open("launch-bench", make_config(port=port)) as ref:
        ref.serve(topics.CLOCK_SYNC, counting_answer(sizes))
        ref.subscribe(topics.CLOCK, on_status)
        for label, (shift, _) in SHIFTS.items():
            # one burst more than kept: the process exits right after printing its last, maybe before its status
            procs[label] = subprocess.Popen([sys.executable, "-m", "services.launch.clock", "measure", "--count",
                                             str(bursts + 1), "--identity", f"bench-{label}", "--zenoh-port", str(port)],
                                            cwd=ROOT, env=_env(**faketime_env(shift)), stdout=subprocess.PIPE,
                                            stderr=subprocess.STDOUT, text=True)
        outs = {label: p.communicate(timeout=(bursts + 2) * clock.PERIOD_S + 60)[0] for label, p in procs.items()}
        deadline = time.monotonic() + 5
        while any(len(v) < bursts for v in got.values()) and time.monotonic() < deadline:
            time.sleep(0.05)
    res = {}
    for label, (_, shift_ns) in SHIFTS.items():
        msgs = got[label][:bursts]
        if procs[label].returncode != 0 or not msgs:
            raise RuntimeError(f"bench clock: the {label} measurer got {len(msgs)} bursts, rc "
                               f"{procs[label].returncode}:\n{outs[label][-2000:]}")
        errs = [(m.offset_ns + shift_ns) / 1e6 for m in msgs]   # measured minus injected (-shift), ms
        unc = [m.uncertainty_ns / 1e6 for m in msgs]
        res[label] = {"bursts": len(msgs), "err_mean_ms": round(statistics.fmean(errs), 4),
                      "err_abs_mean_ms": round(statistics.fmean(abs(e) for e in errs), 4),
                      "err_worst_ms": round(max(abs(e) for e in errs), 4),
                      "uncertainty_mean_ms": round(statistics.fmean(unc), 4), "uncertainty_max_ms": round(max(unc), 4),
                      "rtt_median_ms": round(statistics.median(m.rtt_ns / 1e6 for m in msgs), 4),
                      "covered_share": round(sum(abs(e) <= u for e, u in zip(errs, unc)) / len(msgs), 3),
                      "unanswered": int(msgs[-1].unanswered)}
    return res, sizes


def counting_answer(sizes: dict):
    def answer(req: tsc.ClockSyncRequest) -> tsc.ClockSyncReply:
        reply = clock.answer(req)
        sizes.setdefault("request", []).append(req.ByteSize())
        sizes.setdefault("reply", []).append(reply.ByteSize())
        return reply
    return answer


def cpu_ns(pid: int) -> int:
    """CPU time of every thread of `pid` so far, in ns (the scheduler's own account)."""
    total = 0
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            total += int((task / "schedstat").read_text().split()[0])
        except (FileNotFoundError, ProcessLookupError):   # a thread that just ended
            pass
    return total


def cpu(port: int, seconds: float) -> dict:
    """Process CPU of a measuring and a non-measuring idle bus process over the same `seconds`."""
    sizes: dict = {}
    with Bus.open("launch-bench", make_config(port=port)) as ref:
        ref.serve(topics.CLOCK_SYNC, counting_answer(sizes))
        procs = {mode: subprocess.Popen([sys.executable, "-c", IDLE, str(port)], cwd=ROOT,
                                        env=_env(**{clock.ENV_SYNC: mode}), stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
                 for mode in ("on", "off")}
        try:
            for mode, p in procs.items():
                line = p.stdout.readline()
                if line.split() != ["up", str(mode == "on")]:
                    raise RuntimeError(f"bench clock: the sync-{mode} process said {line!r}")
            time.sleep(clock.PERIOD_S + 1.0)          # past the start and the first burst

            def now():
                return ({m: cpu_ns(p.pid) / 1e9 for m, p in procs.items()}, cpu_ns(os.getpid()) / 1e9,
                        time.perf_counter())
            (c0, r0, t0), n0 = now(), len(sizes.get("request", []))
            time.sleep(seconds)
            (c1, r1, t1), n1 = now(), len(sizes.get("request", []))
        finally:
            for p in procs.values():
                p.stdin.close()
            for p in procs.values():
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    dt = t1 - t0
    on, off = (c1["on"] - c0["on"]) / dt, (c1["off"] - c0["off"]) / dt
    return {"seconds": round(dt, 2), "sync_on_core_share": round(on, 5), "sync_off_core_share": round(off, 5),
            "measuring_percent_of_core": round(100 * (on - off), 3), "ratio_on_over_off": round(on / max(off, 1e-9), 2),
            "reference_percent_of_core": round(100 * (r1 - r0) / dt, 3),
            "exchanges_per_s_counted": round((n1 - n0) / dt, 3)}


def main(quick: bool = False) -> dict:
    bursts = 2 if quick == "smoke" else 10 if quick else 30
    seconds = 3.0 if quick == "smoke" else 20.0 if quick else 60.0
    acc, sizes = accuracy(free_port(), bursts, {})
    req, rep = statistics.fmean(sizes["request"]), statistics.fmean(sizes["reply"])
    status = statistics.fmean(sizes["status"]) + ATTACHMENT
    exchanges_per_s = clock.BURST / clock.PERIOD_S
    bus_cost = {"exchanges_per_s": exchanges_per_s,
                "request_bytes": round(req, 1), "reply_bytes": round(rep, 1), "status_bytes": round(status, 1),
                "bytes_per_s": round((req + rep) * exchanges_per_s + status / clock.PERIOD_S, 1)}
    res = {"accuracy": acc, "bus_cost": bus_cost, "cpu": cpu(free_port(), seconds),
           "burst": clock.BURST, "period_s": clock.PERIOD_S}
    print(f"clock, {bursts} bursts of {clock.BURST} every {clock.PERIOD_S:g} s, four shifted measurers at once "
          "against this process (loopback):")
    for label, r in acc.items():
        print(f"  shift {label:>6}: measured - injected mean {r['err_mean_ms']:+.4f} ms, worst |{r['err_worst_ms']:.4f}| ms;"
              f" uncertainty mean {r['uncertainty_mean_ms']:.4f} max {r['uncertainty_max_ms']:.4f} ms, "
              f"covered {r['covered_share']:.0%}; round trip median {r['rtt_median_ms']:.3f} ms")
    c = res["cpu"]
    print(f"  bus, per measurer: {bus_cost['exchanges_per_s']:g} exchanges/s ({c['exchanges_per_s_counted']:g} "
          f"counted over {c['seconds']:g} s), request {req:.0f} B + reply {rep:.0f} B, status {status:.0f} B every {clock.PERIOD_S:g} s: "
          f"{bus_cost['bytes_per_s']:.0f} B/s of payload and attachment")
    print(f"  CPU over {c['seconds']:g} s: sync on {100 * c['sync_on_core_share']:.2f} % of a core, off "
          f"{100 * c['sync_off_core_share']:.2f} %: measuring {c['measuring_percent_of_core']:.3f} % "
          f"({c['ratio_on_over_off']}x); the reference answering it {c['reference_percent_of_core']:.3f} %")
    return res


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
