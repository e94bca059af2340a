"""Actuator cycle timing: the full 250 Hz CANopen loop vs a bare sleep loop, same run.

The actuator side is the real stack in one process: canopen master, six emulated CiA 402
drives on python-can's virtual bus, a plan streaming, command/feedback/status/frames published
on a Zenoh session. The bare loop is the same absolute-deadline sleep loop doing nothing.
They run in alternating blocks so both see the same machine weather (this box has 5-20 ms
scheduling hiccups from other work).

Figures: cycle period error |t[k+1] - t[k] - 4 ms| median and p99, share of cycles starting
more than 1 ms late, deadline misses (later than a whole period), and ratios actuator / bare.
"""
from __future__ import annotations

import logging
import math
import os
import threading
import time
import uuid

import can
import numpy as np

from schemas.gen import tsc_pb2 as tsc
from services.actuator.__main__ import BusSink
from emulators.drives import DriveEmulator
from services.actuator.master import DriveMaster, FrameTap
from services import realtime
from services.actuator.streaming import ActuatorCore, set_realtime_hints
from services.bus import Bus, make_config, free_port
from twin import robot_config


class _Quiet:
    def __init__(self, inner):
        self.inner = inner

    def cycle(self, *a):
        self.inner.cycle(*a)

    def status(self, m):
        self.inner.status(m)

    def say(self, level, text):
        pass


def bare_loop(seconds: float, period: float) -> list[tuple[float, float]]:
    out = []
    next_t = time.perf_counter()
    end = next_t + seconds
    while next_t < end:
        delay = next_t - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        now = time.perf_counter()
        late = now - next_t
        out.append((now, late))
        if late > period:
            next_t += int(late // period) * period
        next_t += period
    return out


def figures(trace: list[tuple[float, float]], period: float) -> dict:
    t = np.array([x[0] for x in trace])
    late = np.array([x[1] for x in trace])
    err = np.abs(np.diff(t) - period)
    return {"cycles": len(t), "period_err_median_us": float(np.median(err) * 1e6),
            "period_err_p99_us": float(np.percentile(err, 99) * 1e6),
            "late_1ms_share": float(np.mean(late > 0.001)), "deadline_misses": int(np.sum(late > period)),
            "lateness_median_us": float(np.median(late) * 1e6)}


def long_plan(cfg, seconds: float) -> tsc.Trajectory:
    tr = tsc.Trajectory(name="bench", joint_names=list(cfg.joint_names), period_s=0.125)
    for k in range(int(seconds / 0.125) + 1):
        s = math.sin(2 * math.pi * k * 0.125 / 4.0)
        tr.points.add(t_s=k * 0.125, positions_rad=[math.radians(3) * s for _ in cfg.joints])
    return tr


def _bare_in_thread(seconds: float, period: float, rt_priority: int) -> list:
    out: list = []

    def run():
        if rt_priority:
            realtime.set_fifo(rt_priority)
        out.extend(bare_loop(seconds, period))

    th = threading.Thread(target=run)
    th.start()
    th.join()
    return out


def _actuator_block(core: ActuatorCore, seconds: float, rt_priority: int) -> list:
    core.scfg.rt_priority = rt_priority
    core._stop.clear()
    core._threads = []
    for target, name in ((core._publish_loop, "actuator-publish"), (core._run, "actuator-cycle")):
        th = threading.Thread(target=target, name=name, daemon=True)
        th.start()
        core._threads.append(th)
    core.trace = []
    time.sleep(seconds)
    trace, core.trace = core.trace, None
    core._stop.set()   # pause the cycle (drives hold their last target) while the bare loop runs
    for th in core._threads:
        th.join(2.0)
    return trace


def rt_allowed() -> bool:
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        return True
    except (OSError, AttributeError):
        return False


def main(quick: bool = False) -> dict:
    logging.getLogger("canopen.profiles.p402").setLevel(logging.ERROR)
    set_realtime_hints()
    total = 2.0 if quick == "smoke" else 10.0 if quick else 60.0
    blocks = 2 if quick else 6
    cfg = robot_config.load()
    period = cfg.cycle_s
    channel = f"bench-{uuid.uuid4().hex[:6]}"
    bus = Bus.open("bench-actuator", make_config(port=free_port()))
    emu = DriveEmulator(cfg, can.Bus(interface="virtual", channel=channel))
    master = DriveMaster(cfg, can.Bus(interface="virtual", channel=channel), FrameTap())
    core = ActuatorCore(cfg, master, _Quiet(BusSink(bus, cfg.joint_names, f"virtual:{channel}")), in_process=emu)
    core.start()
    # normal priority (what make up runs), and SCHED_FIFO 10 for both sides where permitted
    variants = [("", 0)] + ([("rt_", 10)] if rt_allowed() else [])
    traces = {f"{v}{side}": [] for v, _ in variants for side in ("bare", "actuator")}
    block = total / blocks
    try:
        core.submit_plan(long_plan(cfg, (total + 10) * len(variants)))
        core._stop.set()
        for th in core._threads:
            th.join(2.0)
        for _ in range(blocks):
            for v, prio in variants:
                traces[f"{v}actuator"] += _actuator_block(core, block, prio)
                traces[f"{v}bare"] += _bare_in_thread(block, period, prio)
        st = core.status_msg()
    finally:
        core._stop.clear()
        core._threads = []
        core.stop()
        emu.close()
        bus.close()
    figs = {k: figures(t, period) for k, t in traces.items()}
    rows = [("cycle period error median (us)", "period_err_median_us"),
            ("cycle period error p99 (us)", "period_err_p99_us"),
            ("share of cycles > 1 ms late", "late_1ms_share"),
            ("deadline misses (> 4 ms late)", "deadline_misses"),
            ("lateness median (us)", "lateness_median_us"),
            ("cycles", "cycles")]
    result: dict = {"load_average_1min": os.getloadavg()[0], "frames_sent": st.frames_sent,
                    "frames_received": st.frames_received}
    print(f"actuator cycle timing: {total:.0f} s per side at {1 / period:.0f} Hz in {blocks} alternating blocks; "
          f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    for v, prio in variants:
        bare, act = figs[f"{v}bare"], figs[f"{v}actuator"]
        ratio = {k: (act[k] / bare[k] if bare[k] else float("nan")) for k, _ in
                 [(r[1], 0) for r in rows[:3]]}
        title = "normal priority" if not prio else f"SCHED_FIFO {prio} (both sides)"
        print(f"\n{title}")
        print(f"{'figure':34s} {'bare sleep':>12s} {'actuator':>12s} {'ratio':>8s}")
        for label, key in rows:
            r = ratio.get(key)
            print(f"{label:34s} {bare[key]:12.4g} {act[key]:12.4g} {'' if r is None else f'{r:8.2f}'}")
        result[f"{v}bare"], result[f"{v}actuator"], result[f"{v}ratio"] = bare, act, ratio
        result[f"{v}target_median_err_under_50us"] = act["period_err_median_us"] < 50
        result[f"{v}target_late_share_within_1_5x"] = act["late_1ms_share"] <= 1.5 * max(bare["late_1ms_share"], 1e-9)
    print(f"\nframes on the bus: {st.frames_sent} sent, {st.frames_received} received")
    return result
