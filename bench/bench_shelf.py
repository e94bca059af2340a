"""Shelf acquisition at the board's maximum: 1 kHz x 20 channels through a real pty.

Serial-to-bus latency = from the moment a frame is written into the pty to the moment a Zenoh
subscriber in this process has it decoded (tsc/shelf/raw and tsc/shelf/joints); also from the
write to the service's own publish stamp. Baseline, same process, same pty writer: a bare reader
thread (pyserial + the frame parser, nothing else), i.e. what the kernel's pty and pyserial cost
before the service does any work. Frames lost = written - received on the bus; CPU share = the
service process's CPU time over the streaming window (100% = one core). Then an unplug/replug
soak (30 quick, 300 full), twice: as it was (the emulator settling 200 ms before each unplug, the
service's default 50 ms first retry) and as the soak test runs it (the exact drain alone, 10 ms); the emulator
vanishes and reboots that many times while dropping and corrupting frames, and the service's
counters are compared with the emulator's manifest each time.

    python -m bench shelf [--quick]
"""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import numpy as np
import psutil
import serial

from schemas import topics
from services.bus import Bus, free_port, make_config
from services.shelf import protocol
from twin.shelf_model import Calibration, ShelfConfig

ROOT = Path(__file__).resolve().parent.parent
RATE_HZ = 1000
CHANNELS = 20


class PtyBoard:
    """A minimal board: waits for START, then writes 1 kHz frames and remembers when."""

    def __init__(self, link: Path):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        self.link = link
        if link.is_symlink():
            link.unlink()
        link.symlink_to(os.ttyname(self.slave))
        self.sent_ns: dict[int, int] = {}
        self.started = threading.Event()

    def wait_start(self, timeout: float) -> bool:
        parser = protocol.FrameParser()
        deadline = time.monotonic() + timeout
        os.set_blocking(self.master, False)
        while time.monotonic() < deadline:
            try:
                data = os.read(self.master, 4096)
            except BlockingIOError:
                time.sleep(0.01)
                continue
            if any(f.type == protocol.START for f in parser.feed(data)):
                os.set_blocking(self.master, True)
                return True
        return False

    def stream(self, duration_s: float) -> int:
        rng = np.random.default_rng(0)
        base = np.array(Calibration.nominal(ShelfConfig.load("default")).zero_count)  # the zero pose
        n = int(duration_s * RATE_HZ)
        t0 = time.monotonic()
        for seq in range(n):
            due = t0 + seq / RATE_HZ
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)  # never spin: the baseline reader shares this process's GIL
            counts = np.rint(base + rng.integers(-8, 9, CHANNELS)).astype(int)
            frame = protocol.samples(seq, seq * 1000, counts)
            self.sent_ns[seq] = time.time_ns()
            os.write(self.master, frame)
        return n

    def close(self) -> None:
        if self.link.is_symlink():
            self.link.unlink()
        os.close(self.master)
        os.close(self.slave)


def pct(x, q) -> float:
    return float(np.percentile(x, q)) if len(x) else float("nan")


def baseline(tmp: Path, duration_s: float) -> dict:
    board = PtyBoard(tmp / "bench-shelf-base")
    got: dict[int, int] = {}
    stop = threading.Event()

    def reader():
        ser = serial.Serial(str(board.link), timeout=0.1)
        ser.write(protocol.command(protocol.START))
        parser = protocol.FrameParser()
        while not stop.is_set():
            data = ser.read(ser.in_waiting or 1)
            for f in parser.feed(data):
                got[f.seq] = time.time_ns()
        ser.close()

    th = threading.Thread(target=reader, daemon=True)
    th.start()
    board.wait_start(5)
    cpu0 = time.process_time()
    t0 = time.monotonic()
    n = board.stream(duration_s)
    time.sleep(0.2)
    cpu = (time.process_time() - cpu0) / (time.monotonic() - t0)
    stop.set()
    th.join(2)
    board.close()
    lat = np.array([(got[s] - board.sent_ns[s]) / 1e3 for s in got])
    return {"sent": n, "received": len(got), "lat_med_us": pct(lat, 50), "lat_p99_us": pct(lat, 99),
            "cpu_share_incl_writer": cpu}


def service_run(tmp: Path, duration_s: float) -> dict:
    port = free_port()
    board = PtyBoard(tmp / "bench-shelf-svc")
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    log = open(tmp / "bench-shelf-service.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "services.shelf", "--port", str(board.link), "--rate", str(RATE_HZ),
                             "--zenoh-port", str(port), "--calibration-dir", str(tmp / "cal"),
                             "--demo-dir", str(tmp / "demos"), "--shelf", "default"],
                            cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    raw_recv: dict[int, tuple[int, int]] = {}
    joints_recv: dict[int, int] = {}
    stamp_to_seq: dict[int, int] = {}
    status = []
    with Bus.open("bench-shelf", make_config(port=port)) as bus:
        def on_raw(m, meta):
            raw_recv[m.device_seq] = (meta.recv_ns, meta.stamp_ns)
            stamp_to_seq[m.host_time.ToNanoseconds()] = m.device_seq

        def on_joints(m, meta):
            joints_recv[m.timestamp.ToNanoseconds()] = meta.recv_ns

        bus.subscribe(topics.SHELF_RAW, on_raw)
        bus.subscribe(topics.SHELF_JOINTS, on_joints)
        bus.subscribe(topics.SHELF_STATUS, lambda m, _: status.append(m))
        try:
            if not board.wait_start(30):
                raise RuntimeError("the service never sent START:\n" + (tmp / "bench-shelf-service.log").read_text())
            time.sleep(1.0)  # the subscriber and the service's publishers meet
            ps = psutil.Process(proc.pid)
            c0 = ps.cpu_times()
            t0 = time.monotonic()
            n = board.stream(duration_s)
            time.sleep(0.5)
            c1 = ps.cpu_times()
            cpu = (c1.user + c1.system - c0.user - c0.system) / (time.monotonic() - t0)
            time.sleep(1.2)
        finally:
            proc.terminate()
            proc.wait(10)
            log.close()
            board.close()
    sent = board.sent_ns
    lat_bus = np.array([(r - sent[s]) / 1e3 for s, (r, _) in raw_recv.items() if s in sent])
    lat_pub = np.array([(p - sent[s]) / 1e3 for s, (_, p) in raw_recv.items() if s in sent])
    lat_j = np.array([(r - sent[stamp_to_seq[st]]) / 1e3 for st, r in joints_recv.items()
                      if st in stamp_to_seq and stamp_to_seq[st] in sent])
    st = status[-1] if status else None
    return {"sent": n, "received_raw": len(raw_recv), "received_joints": len(joints_recv),
            "service_frames_good": st.frames_good if st else 0, "service_gaps": st.gaps if st else -1,
            "lat_pub_med_us": pct(lat_pub, 50), "lat_pub_p99_us": pct(lat_pub, 99),
            "lat_raw_med_us": pct(lat_bus, 50), "lat_raw_p99_us": pct(lat_bus, 99),
            "lat_joints_med_us": pct(lat_j, 50), "lat_joints_p99_us": pct(lat_j, 99),
            "cpu_share": cpu}


def unplug_soak(tmp: Path, unplugs: int, drain_settle_s: float = 0.0, retry_first_s: float = 0.05) -> dict:
    """Emulator unplugged `unplugs` times (burst mode, with drops and corruption): counters vs manifest.

    drain_settle_s: the emulator's wait for an empty host queue before each unplug; retry_first_s:
    the service's first reconnect delay (the defaults are the programs' own).
    """
    import json
    port = free_port()
    link = tmp / "bench-shelf-soak"
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    frames_per = 50
    status = []
    logs = [open(tmp / f"soak-{n}.log", "wb") for n in ("svc", "emu")]
    svc = subprocess.Popen([sys.executable, "-m", "services.shelf", "--port", str(link), "--rate", str(RATE_HZ),
                            "--zenoh-port", str(port), "--calibration-dir", str(tmp / "cal"),
                            "--retry-first", str(retry_first_s),
                            "--demo-dir", str(tmp / "demos")], cwd=ROOT, env=env, stdout=logs[0],
                           stderr=subprocess.STDOUT)
    t0 = time.monotonic()
    with Bus.open("bench-shelf-soak", make_config(port=port)) as bus:
        bus.subscribe(topics.SHELF_STATUS, lambda m, _: status.append(m))
        emu = subprocess.run([sys.executable, "-m", "emulators.shelf", "--link", str(link), "--burst",
                              "--rate", str(RATE_HZ), "--frames", str(frames_per * (unplugs + 1)),
                              "--vanish-count", str(unplugs), "--vanish-frames", str(frames_per),
                              "--vanish-for", "0.02", "--drop-rate", "0.02", "--corrupt-rate", "0.02",
                              "--drain-settle", str(drain_settle_s),
                              "--manifest", str(tmp / "soak.json")], cwd=ROOT, env=env, stdout=logs[1],
                             stderr=subprocess.STDOUT, timeout=600)
        wall = time.monotonic() - t0
        m = json.loads((tmp / "soak.json").read_text())
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not (status and status[-1].frames_good == m["frames_intact"]):
            time.sleep(0.1)
        time.sleep(1.1)
        svc.terminate()
        svc.wait(10)
    for f in logs:
        f.close()
    st = status[-1]
    return {"unplugs": m["vanishes"], "reconnects": st.reconnects, "frames_intact": m["frames_intact"],
            "frames_good": st.frames_good, "bad_crc": st.frames_bad_crc, "corrupted": m["frames_corrupted"],
            "gaps": st.gaps, "expected_gaps": m["expected_gaps"], "emulator_rc": emu.returncode,
            "outage_per_unplug_ms": 1e3 * st.outage_s / max(1, m["vanishes"]),
            "cycle_ms": 1e3 * wall / max(1, m["vanishes"]),
            "counters_equal": bool(st.reconnects == m["vanishes"] and st.frames_good == m["frames_intact"]
                                   and st.gaps == m["expected_gaps"]
                                   and st.frames_bad_crc == m["frames_corrupted"])}


def main(quick: bool = False) -> dict:
    import tempfile
    duration = 1.0 if quick == "smoke" else 3.0 if quick else 20.0
    with tempfile.TemporaryDirectory(prefix="bench-shelf-") as d:
        tmp = Path(d)
        base = baseline(tmp, min(duration, 5.0))
        svc = service_run(tmp, duration)
        n = 3 if quick == "smoke" else 30 if quick else 300
        soak = unplug_soak(tmp, n, drain_settle_s=0.2)
        fast = unplug_soak(tmp, n, drain_settle_s=0.0, retry_first_s=0.01)
    b_med, b_p99 = base["lat_med_us"], base["lat_p99_us"]
    lost = svc["sent"] - svc["received_raw"]
    rows = [
        ("bare pty read (baseline)", b_med, b_p99, base["sent"] - base["received"], "-"),
        ("service: write -> publish", svc["lat_pub_med_us"], svc["lat_pub_p99_us"],
         svc["sent"] - svc["service_frames_good"], f"{svc['cpu_share'] * 100:.1f}%"),
        ("service: write -> bus tsc/shelf/raw", svc["lat_raw_med_us"], svc["lat_raw_p99_us"], lost, ""),
        ("service: write -> bus tsc/shelf/joints", svc["lat_joints_med_us"], svc["lat_joints_p99_us"],
         svc["sent"] - svc["received_joints"], ""),
    ]
    print(f"shelf acquisition, {RATE_HZ} Hz x {CHANNELS} channels, {svc['sent']} frames "
          f"({duration:.0f} s), latency in us (x baseline)")
    print(f"{'path':42s} {'median':>16s} {'p99':>16s} {'lost':>6s} {'CPU':>7s}")
    for name, med, p99, lost_n, cpu in rows:
        print(f"{name:42s} {med:8.0f} ({med / b_med:5.1f}x) {p99:8.0f} ({p99 / b_p99:5.1f}x) {lost_n:6d} {cpu:>7s}")
    print(f"target: median < 1000 us, none lost -> "
          f"{'met' if svc['lat_raw_med_us'] < 1000 and lost == 0 else 'NOT met'}; service gaps {svc['service_gaps']}")
    for label, r in (("drain + 200 ms settle, retry 50 ms (before)", soak),
                     ("exact drain, retry 10 ms (soak test)", fast)):
        print(f"\nunplug/replug soak, {label}: {r['unplugs']} unplugs ({r['cycle_ms']:.0f} ms per cycle, "
              f"x{r['cycle_ms'] / soak['cycle_ms']:.2f}; outage {r['outage_per_unplug_ms']:.0f} ms per unplug incl. "
              f"the emulator's 20 ms away); reconnects {r['reconnects']}, frames good {r['frames_good']}/"
              f"{r['frames_intact']}, bad CRC {r['bad_crc']}/{r['corrupted']}, gaps {r['gaps']}/{r['expected_gaps']}"
              f" -> counters {'equal' if r['counters_equal'] else 'DIFFER'}")
    return {"baseline": base, "service": svc, "unplug_soak": soak, "unplug_soak_fast": fast,
            "ratio_raw_median_vs_baseline": svc["lat_raw_med_us"] / b_med,
            "frames_lost": lost, "target_met": bool(svc["lat_raw_med_us"] < 1000 and lost == 0)}


if __name__ == "__main__":
    main("--quick" in sys.argv)
