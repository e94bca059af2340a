"""Recorder figures: sustained small messages/s across 10 keys with zero loss, and its CPU share.

A publisher process floods 10 keys at a fixed total rate (reliable + BLOCK, as registered
streams that must not be lost); the recorder runs as its own process; afterwards the MCAP is
read back and every sequence number checked. The baseline is the same publisher with a bare
zenoh subscriber that only counts (no decoding, no MCAP), measured in the same run.

Read-back: the same file through twin.recording.read_messages (the one crash-tolerant reader of
replay and the offline viewer: streamed, CRCs checked) against mcap's own summary-indexed
reader (`make_reader(...).iter_messages()`, which needs a complete file) and its non-seeking
reader with CRCs (the offline viewer's reader before), in this process.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

from schemas import topics
from services.bus import free_port

ROOT = Path(__file__).resolve().parent.parent
KEYS = [topics.SHELF_STATUS if i == 0 else topics.log_key(f"bench{i}") for i in range(10)]

PUBLISHER = r"""
import sys, time, struct, zenoh
from services.bus import make_config, pack_attachment
from schemas.gen import tsc_pb2 as tsc
from foxglove_schemas_protobuf.Log_pb2 import Log
port, rate, duration = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
keys = sys.argv[4].split(",")
s = zenoh.open(make_config(port=port))
pubs = [s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK,
                            reliability=zenoh.Reliability.RELIABLE) for k in keys]
payloads = [(tsc.ShelfStatus(frames_good=7, port="x" * 20) if k.endswith("status") else
             Log(message="m" * 30, name="bench")).SerializeToString() for k in keys]
time.sleep(1.5)
print("go", flush=True)
n = 0
batch = 100
t0 = time.perf_counter()
end = t0 + duration
while True:
    now = time.perf_counter()
    if now >= end:
        break
    due = int((now - t0) * rate)
    while n < due:
        for _ in range(batch):
            i = n % len(keys)
            pubs[i].put(payloads[i], attachment=pack_attachment(n // len(keys), time.time_ns()))
            n += 1
    time.sleep(0.0005)
elapsed = time.perf_counter() - t0
print(f"sent {n} in {elapsed:.2f}", flush=True)
time.sleep(1.0)
s.close()
"""

COUNTER = r"""
import sys, time, zenoh
from schemas import topics
from services.bus import make_config
port = int(sys.argv[1])
s = zenoh.open(make_config(port=port))
n = [0]
def cb(sample): n[0] += 1
sub = s.declare_subscriber(topics.ALL, cb)
import signal, threading
stop = threading.Event()
signal.signal(signal.SIGINT, lambda *a: stop.set())
print("ready", flush=True)
stop.wait()
print(f"received {n[0]}", flush=True)
s.close()  # an open session keeps the interpreter from exiting
"""


def run(consumer_cmd: list[str], rate: float, duration: float, ready: str) -> dict:
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT), TSC_ZENOH_PORT=str(port))
    cons = subprocess.Popen(consumer_cmd + ["--zenoh-port", str(port)] if "services.recorder" in consumer_cmd
                            else consumer_cmd + [str(port)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    while ready not in (line := cons.stdout.readline()):
        if not line and cons.poll() is not None:
            raise RuntimeError("consumer died")
    ps = psutil.Process(cons.pid)
    pub = subprocess.Popen([sys.executable, "-c", PUBLISHER, str(port), str(rate), str(duration), ",".join(KEYS)],
                           cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
    assert pub.stdout.readline().strip() == "go"
    cpu0, t0 = ps.cpu_times(), time.perf_counter()
    sent_line = pub.stdout.readline().strip()
    cpu1, t1 = ps.cpu_times(), time.perf_counter()
    pub.wait()
    time.sleep(1.0)
    cons.send_signal(signal.SIGINT)
    out = cons.communicate(timeout=60)[0]
    sent = int(sent_line.split()[1])
    cpu = (cpu1.user - cpu0.user + cpu1.system - cpu0.system) / (t1 - t0)
    return {"sent": sent, "elapsed_s": t1 - t0, "cpu_share": cpu, "out": out}


def readback(path: Path) -> dict:
    """msg/s of our tolerant reader vs mcap's indexed reader on one file (best of 3 each)."""
    from mcap.reader import NonSeekingReader, make_reader

    from twin.recording import read_messages

    def ours() -> int:
        return sum(1 for _ in read_messages(path))

    def indexed() -> int:
        with open(path, "rb") as f:
            return sum(1 for _ in make_reader(f).iter_messages(log_time_order=False))

    def streamed() -> int:   # what the offline viewer used before twin/recording.py
        with open(path, "rb") as f:
            return sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False))

    rates = {}
    for name, fn in (("mcap_indexed_reader", indexed), ("mcap_nonseeking_reader", streamed),
                     ("twin_recording_reader", ours)):
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            n = fn()
            best = min(best, time.perf_counter() - t0)
        rates[name] = n / best
    return {"readback_msgs": n, **{f"readback_{k}_msgs_per_s": round(v) for k, v in rates.items()},
            "readback_ratio": round(rates["twin_recording_reader"] / rates["mcap_indexed_reader"], 3)}


def main(quick: bool = False) -> dict:
    duration = 1.5 if quick == "smoke" else 10.0 if quick else 60.0
    rate = 50_000.0
    base = run([sys.executable, "-c", COUNTER], rate, duration, "ready")
    received = int(base["out"].strip().splitlines()[-1].split()[1])
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.mcap"
        rec = run([sys.executable, "-m", "services.recorder", "--out", str(out)], rate, duration, "recorder: recording")
        from twin.recording import read_messages
        seqs: dict[str, list[int]] = {}
        for m in read_messages(out):
            seqs.setdefault(m.key, []).append(m.sequence)
        recorded = sum(len(v) for k, v in seqs.items() if k in KEYS)
        lost = rec["sent"] - recorded
        in_order = all(v == list(range(len(v))) for k, v in seqs.items() if k in KEYS)
        size_mb = out.stat().st_size / 1e6
        rb = readback(out)
    res = {
        "offered_msgs_per_s": rate,
        "duration_s": duration,
        "baseline_counter_received": received, "baseline_sent": base["sent"],
        "baseline_cpu_share": round(base["cpu_share"], 3),
        "recorder_sent": rec["sent"], "recorder_recorded": recorded, "recorder_lost": lost,
        "recorder_in_order_no_gaps": in_order,
        "recorder_msgs_per_s": round(recorded / rec["elapsed_s"]),
        "recorder_cpu_share": round(rec["cpu_share"], 3),
        "cpu_ratio_vs_bare_subscriber": round(rec["cpu_share"] / max(base["cpu_share"], 1e-9), 2),
        "mcap_mb": round(size_mb, 2),
        **rb,
    }
    print(f"recorder over {duration:.0f} s at {rate:.0f} msg/s offered across {len(KEYS)} keys:")
    print(f"  bare zenoh counter : received {received}/{base['sent']}, CPU {base['cpu_share']:.0%} of a core")
    print(f"  recorder           : recorded {recorded}/{rec['sent']} (lost {lost}, in order: {in_order}), "
          f"{res['recorder_msgs_per_s']} msg/s, CPU {rec['cpu_share']:.0%} of a core "
          f"({res['cpu_ratio_vs_bare_subscriber']}x the bare subscriber), {size_mb:.1f} MB")
    print(f"  read back {rb['readback_msgs']} messages: twin.recording "
          f"{rb['readback_twin_recording_reader_msgs_per_s']} msg/s vs mcap's indexed reader "
          f"{rb['readback_mcap_indexed_reader_msgs_per_s']} msg/s ({rb['readback_ratio']}x), its non-seeking "
          f"reader {rb['readback_mcap_nonseeking_reader_msgs_per_s']} msg/s")
    return res


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
