"""The drive cycle measured where it runs (#31): inside `services.launch up` with training at full
load on both cores, with an extra busy loop on one core, and over a long mirror session beside a
training run; each run beside a bare loop (services/realtime.py) of the same priority, same run.

    python -m bench.bench_cycle                                   # this tree: 3 up runs, 3 with a busy loop
    python -m bench.bench_cycle --trees /tmp/before /tmp/after    # two checkouts, runs alternated
    python -m bench.bench_cycle --busy-rounds 10                  # the "no false quick-stop in 10" check
    python -m bench.bench_cycle --soak-s 600 --rounds 0 --busy-rounds 0   # 10 min of mirror + training

Figures per run, from the actuator's own status on the run's bus (so a checkout whose summary says
less is measured the same way): deadline misses (cycles later than a whole period) of all cycles,
lateness p99/max (over the status's rolling 60 s, the whole of an `up` run's drive phase), the
cycle's phases where the actuator reports them, whether the drives ever quick-stopped (estop/fault),
and the bare loop's misses and p99. The bench runs the bare loop itself, at the priority that run's
cycle thread got (where the actuator runs its own, `--bare-loop`, its figures are the same kind).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from schemas import topics
from services.bus import Bus, free_port, make_config

ROOT = Path(__file__).resolve().parent.parent
BUSY = "while True: pass"


class Watch:
    """The actuator's statuses on a run's bus: the last one, the modes seen, the p99 of each."""

    def __init__(self, port: int):
        self.bus = Bus.open("bench-cycle", make_config(port=port))
        self.last = None
        self.modes: set[str] = set()
        self.p99s: list[float] = []
        self.bus.subscribe(topics.ACTUATOR_STATUS, self._on)

    def _on(self, st, meta) -> None:
        self.last = st
        self.modes.add(st.mode)
        if st.cycles:
            self.p99s.append(st.lateness_p99_us)

    def close(self) -> None:
        self.bus.close()


def bare_loop(priority: int) -> tuple[subprocess.Popen, dict]:
    """The bench's own bare loop: (process, latest figures dict, updated as it reports)."""
    cmd = [sys.executable, "-m", "services.realtime", "--bare-loop", "--rt-priority", str(priority)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE,
                            text=True)
    latest: dict = {}

    def read():
        for line in proc.stdout:
            figures = json.loads(line)
            if "cycles" in figures:
                latest.update(figures)

    threading.Thread(target=read, daemon=True).start()
    return proc, latest


def busy_loop(cpu: int) -> subprocess.Popen:
    """A process spinning on one core at normal priority (the issue's "extra busy loop")."""
    return subprocess.Popen(["taskset", "-c", str(cpu), sys.executable, "-c", BUSY])


def launch(tree: Path, mode: str, port: int, out: Path, extra: list[str]) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(tree), PYTHONUNBUFFERED="1", BUDGET="")
    return subprocess.Popen([str(tree / ".venv" / "bin" / "python"), "-m", "services.launch", mode, "--out-dir", str(out),
                             "--zenoh-port", str(port), *extra], cwd=tree, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


def rt_priority_of(log: str) -> int:
    """The cycle thread's priority in that run, as its launcher decided (the old one withheld
    SCHED_FIFO from emulated drives and said so)."""
    return 0 if "normal priority" in log else 40


def figures(watch: Watch, bare: dict, ok: bool, wall_s: float) -> dict:
    st = watch.last
    if st is None:
        return {"ok": False, "error": "no actuator status"}
    out = {"ok": ok, "wall_s": wall_s, "cycles": st.cycles, "deadline_misses": st.deadline_misses,
           "miss_share": st.deadline_misses / st.cycles if st.cycles else math.nan,
           "lateness_p99_us": st.lateness_p99_us, "lateness_max_us": st.lateness_max_us,
           "lateness_p99_us_worst_window": max(watch.p99s) if watch.p99s else math.nan,
           "quick_stopped": bool(watch.modes & {"estop", "fault"}), "modes": sorted(watch.modes),
           "realtime": st.realtime or "normal priority (old build: not reported)",
           "phases_p99_us": {p.name: p.p99_us for p in st.phases}}
    if bare:
        out.update(bare_cycles=bare["cycles"], bare_misses=bare["misses"], bare_miss_share=bare["misses"] / bare["cycles"],
                   bare_p99_us=bare["p99_us"], bare_max_us=bare["max_us"])
    return out


def up_run(tree: Path, busy: bool, timeout_s: float = 400.0) -> dict:
    """One `services.launch up` (training, then the plan on the drives), optionally with a busy loop."""
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        watch = Watch(port)
        hog = busy_loop(0) if busy else None
        t0 = time.monotonic()
        p = launch(tree, "up", port, Path(tmp), ["--no-viewer"])
        bare_proc, bare = None, {}
        log = []
        try:
            for line in p.stdout:
                log.append(line)
                if bare_proc is None and "drives operation enabled" in line:
                    bare_proc, bare = bare_loop(rt_priority_of("".join(log)))
            rc = p.wait(timeout_s)
        finally:
            for q in (bare_proc, hog):
                if q is not None:
                    q.terminate()
                    q.wait()
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
            watch.close()
        text = "".join(log)
        ok = rc == 0 and "result" in text and "FAILED" not in text
        out = figures(watch, bare, ok, time.monotonic() - t0)
        if not ok:   # kept, to read why (the temporary folder goes)
            fd, path = tempfile.mkstemp(prefix="bench-cycle-failed-", suffix=".log")
            os.write(fd, text.encode())
            os.close(fd)
            out["failed_log"] = path
            print(f"run failed (rc {rc}); its log: {path}", flush=True)
        return out


def soak(tree: Path, seconds: float, train: bool = True) -> dict:
    """`services.launch mirror` for `seconds` beside a training run at full load (experiments exp1,
    niced as the launcher nices its learner, on both cores); train=False: the mirror alone."""
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        watch = Watch(port)
        p = launch(tree, "mirror", port, Path(tmp), ["--no-viewer"])
        env = dict(os.environ, PYTHONPATH=str(tree))
        train = subprocess.Popen(["nice", "-n", "10", str(tree / ".venv" / "bin" / "python"), "-m", "experiments", "exp1",
                                  "--episodes", "100000", "--seeds", "0", "1", "--torch-threads", "2", "--no-progress",
                                  "--out", str(Path(tmp) / "exp1")], cwd=tree, env=env, stdout=subprocess.DEVNULL,
                                 stderr=subprocess.DEVNULL) if train else None
        bare_proc, bare = None, {}
        log: list[str] = []

        def read():
            for line in p.stdout:
                log.append(line)

        threading.Thread(target=read, daemon=True).start()
        t0 = time.monotonic()
        try:
            while time.monotonic() - t0 < 180 and not any("drives operation enabled" in x for x in log):
                if p.poll() is not None:
                    raise RuntimeError("services.launch mirror ended before the drives were enabled:\n"
                                       + "".join(log[-40:]))
                time.sleep(0.5)
            bare_proc, bare = bare_loop(rt_priority_of("".join(log)))
            time.sleep(seconds)
            ok = p.poll() is None
        finally:
            for q in (bare_proc, train):
                if q is not None:
                    q.terminate()
                    q.wait()
            os.killpg(p.pid, signal.SIGINT)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
            watch.close()
        return figures(watch, bare, ok, time.monotonic() - t0)


def summarize(runs: list[dict]) -> dict:
    good = [r for r in runs if "cycles" in r]
    if not good:
        return {"runs": len(runs)}
    cycles = sum(r["cycles"] for r in good)
    misses = sum(r["deadline_misses"] for r in good)
    out = {"runs": len(runs), "ok": sum(r["ok"] for r in runs), "quick_stops": sum(r["quick_stopped"] for r in good),
           "miss_share": misses / cycles, "miss_share_worst": max(r["miss_share"] for r in good),
           "p99_us_median": float(np.median([r["lateness_p99_us"] for r in good])),
           "max_us_worst": max(r["lateness_max_us"] for r in good)}
    bare = [r for r in good if "bare_cycles" in r]
    if bare:
        out.update(bare_miss_share=sum(r["bare_misses"] for r in bare) / sum(r["bare_cycles"] for r in bare),
                   bare_p99_us_median=float(np.median([r["bare_p99_us"] for r in bare])),
                   bare_max_us_worst=max(r["bare_max_us"] for r in bare))
    return out


def print_table(res: dict) -> None:
    print(f"{'tree / load':44s} {'runs':>4s} {'ok':>3s} {'qstop':>5s} {'misses':>8s} {'worst':>7s} {'p99 us':>7s} "
          f"{'max us':>8s} {'bare miss':>9s} {'bare p99':>8s}")
    for key, s in res["summary"].items():
        if "miss_share" not in s:
            print(f"{key:44s} {s['runs']:4d}  (no figures)")
            continue
        print(f"{key:44s} {s['runs']:4d} {s['ok']:3d} {s['quick_stops']:5d} {100 * s['miss_share']:7.2f}% "
              f"{100 * s['miss_share_worst']:6.2f}% {s['p99_us_median']:7.0f} {s['max_us_worst']:8.0f} "
              f"{100 * s.get('bare_miss_share', math.nan):8.2f}% {s.get('bare_p99_us_median', math.nan):8.0f}")


def run(trees: list[Path], rounds: int, busy_rounds: int, soak_s: float) -> dict:
    runs: dict[str, list[dict]] = {}
    for k in range(max(rounds, busy_rounds)):
        for busy in (False, True):
            if k >= (busy_rounds if busy else rounds):
                continue
            for tree in trees:   # alternated, so a drift in the machine's speed falls on every tree
                key = f"{tree} up{' + busy loop' if busy else ''}"
                r = up_run(tree, busy)
                runs.setdefault(key, []).append(r)
                print(f"{key}: {json.dumps({x: r.get(x) for x in ('ok', 'deadline_misses', 'cycles', 'lateness_p99_us', 'bare_p99_us', 'quick_stopped')})}",
                      flush=True)
    if soak_s:
        for tree in trees:
            key = f"{tree} mirror {soak_s:.0f} s + training"
            runs[key] = [soak(tree, soak_s)]
            print(f"{key}: {json.dumps(runs[key][0])}", flush=True)
    res = {"runs": runs, "summary": {k: summarize(v) for k, v in runs.items()}}
    print_table(res)
    return res


def main(quick: bool | str = False) -> dict:
    """For `python -m bench`: this tree (smoke: 15 s of mirror alone; quick: 2 up runs + 2 with a
    busy loop; full: 3 + 3 and 10 minutes of mirror beside training). Numbers only, per kind."""
    if quick == "smoke":
        res = {"runs": {"mirror": [soak(ROOT, 15.0, train=False)]}}
    else:
        n = 2 if quick else 3
        res = run([ROOT], n, n, 0.0 if quick else 600.0)
    keys = {"up": "up", "up + busy loop": "up_busy", "mirror": "mirror"}
    out = {}
    for key, runs in res["runs"].items():
        kind = next((v for k, v in sorted(keys.items(), key=lambda kv: -len(kv[0])) if key.endswith(k)), "mirror_soak")
        out[kind] = summarize(runs)
    if quick == "smoke":
        print_table({"summary": out})
    return out


if __name__ == "__main__":
    ap = argparse.ArgumentParser(prog="python -m bench.bench_cycle", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trees", nargs="+", type=Path, default=[ROOT],
                    help="checkouts to measure, each with its .venv (default: this one)")
    ap.add_argument("--rounds", type=int, default=3, help="up runs per tree (default %(default)s)")
    ap.add_argument("--busy-rounds", type=int, default=3, help="up runs per tree with a busy loop (default %(default)s)")
    ap.add_argument("--soak-s", type=float, default=0.0, help="also a mirror session this long beside training")
    ap.add_argument("--out", type=Path, help="write the figures as JSON here")
    a = ap.parse_args()
    result = run([t.resolve() for t in a.trees], a.rounds, a.busy_rounds, a.soak_s)
    if a.out:
        a.out.write_text(json.dumps(result, indent=1, default=str))
