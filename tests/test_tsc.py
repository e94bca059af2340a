"""The `tsc` console (services/tsc) as real processes on the test's own zenoh port.

echo and hz listen to a RAW zenoh publisher (a plain session and declare_publisher, payloads of a
registered type with the bus's seq + stamp attachment), not to a Bus: the console must work with
whatever speaks the wire format. pub is checked against a Bus subscriber in the test, nodes against
a Bus's liveliness token, info against an MCAP written with twin.recording's writer.
"""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates

from conftest import faketime_env, wait_until
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.bus import Bus, make_config, pack_attachment
from twin.recording import META_RECORDING, McapFile

ROOT = Path(__file__).resolve().parent.parent
GARBAGE = b"\xff\xff\xff\xff"   # a truncated varint tag: no protobuf type decodes it


def tsc_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.tsc", *args]


def run_tsc(port: int, *args: str, timeout: float = 30, stdin: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(tsc_cmd(*args, "--zenoh-port", str(port)), cwd=ROOT, capture_output=True, text=True,
                          input=stdin, timeout=timeout, env=dict(os.environ, PYTHONPATH=str(ROOT)))


def joints(k: int) -> JointStates:
    m = JointStates()
    m.joints.add(name="wrist", position=k * 0.25, velocity=-1.5)
    return m


class RawPublisher(threading.Thread):
    """A plain zenoh publisher at a steady `rate_hz` (absolute deadlines: a late wake-up does not slow
    the average), seq k and a wall-clock stamp in the bus's attachment."""

    def __init__(self, session: zenoh.Session, key: str, rate_hz: float, payload_of):
        super().__init__(daemon=True)
        self.pub = session.declare_publisher(key, reliability=zenoh.Reliability.RELIABLE,
                                             congestion_control=zenoh.CongestionControl.BLOCK)
        self.rate_hz, self.payload_of = rate_hz, payload_of
        self.stop = threading.Event()
        self.sent = 0

    def run(self) -> None:
        t0 = time.perf_counter()
        while not self.stop.is_set():
            left = t0 + self.sent / self.rate_hz - time.perf_counter()
            if left > 0 and self.stop.wait(left):
                return
            self.pub.put(self.payload_of(self.sent), attachment=pack_attachment(self.sent, time.time_ns()))
            self.sent += 1

    def __enter__(self) -> "RawPublisher":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        self.join(5)


@pytest.fixture
def raw(zenoh_port):
    """A plain zenoh session holding the test's port (no Bus, no liveliness token)."""
    s = zenoh.open(make_config(port=zenoh_port))
    yield s
    s.close()


def test_echo_prints_decoded_messages_with_meta_and_stops_after_n(raw, zenoh_port):
    with RawPublisher(raw, topics.SHELF_JOINTS, 20, lambda k: joints(k).SerializeToString()) as pub:
        r = run_tsc(zenoh_port, "echo", topics.SHELF_JOINTS, "-n", "3", "--meta")
        assert pub.is_alive()   # echo stopped by itself, with the publisher still going
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("---") == 3, r.stdout
    heads = re.findall(rf"^# {re.escape(topics.SHELF_JOINTS)}  seq (\d+)  stamp \d{{4}}-\S+ \S+ UTC  latency",
                       r.stdout, re.M)
    positions = re.findall(r"^\s*position: (\S+)$", r.stdout, re.M)
    assert len(heads) == 3 and len(positions) == 3, r.stdout
    seqs = [int(s) for s in heads]
    assert seqs == list(range(seqs[0], seqs[0] + 3)), seqs            # in order, none lost
    assert [float(p) for p in positions] == [s * 0.25 for s in seqs]   # each body is its own message
    assert r.stdout.count('name: "wrist"') == 3 and r.stdout.count("velocity: -1.5") == 3, r.stdout
    assert "3 message(s), 0 undecodable" in r.stderr


def test_echo_json_once(raw, zenoh_port):
    with RawPublisher(raw, topics.SHELF_JOINTS, 20, lambda k: joints(k).SerializeToString()):
        r = run_tsc(zenoh_port, "echo", topics.SHELF_JOINTS, "--once", "--json")
    assert r.returncode == 0, r.stdout + r.stderr
    lines = r.stdout.splitlines()
    assert len(lines) == 1, r.stdout
    msg = json.loads(lines[0])
    assert msg["joints"][0]["name"] == "wrist" and msg["joints"][0]["velocity"] == -1.5, msg


def test_echo_reports_an_undecodable_payload_and_goes_on(raw, zenoh_port):
    # garbage, valid, garbage, valid...: between any two valid messages echo has met garbage.
    payload = (lambda k: GARBAGE if k % 2 == 0 else joints(k).SerializeToString())
    with RawPublisher(raw, topics.SHELF_JOINTS, 40, payload):
        r = run_tsc(zenoh_port, "echo", topics.SHELF_JOINTS, "-n", "2")
    assert r.returncode == 0, r.stdout + r.stderr
    assert r.stdout.count("---") == 2 and r.stdout.count('name: "wrist"') == 2, r.stdout
    errors = [line for line in r.stderr.splitlines() if "undecodable payload" in line]
    assert errors and all(f"{topics.SHELF_JOINTS}: undecodable payload of 4 bytes (not a foxglove.JointStates"
                          in line for line in errors), r.stderr
    summary = re.search(r"echo: 2 message\(s\), (\d+) undecodable", r.stderr)
    assert summary and int(summary.group(1)) == len(errors) >= 1, r.stderr


@pytest.mark.parametrize("rate_hz", [100, 50])
def test_hz_measures_a_steady_raw_publisher(raw, zenoh_port, rate_hz):
    """Within 15 % of the publisher's rate: a 50 Hz publisher must read as 50, not pass as 100."""
    payload = joints(1).SerializeToString()
    with RawPublisher(raw, topics.SHELF_JOINTS, rate_hz, lambda k: payload):
        r = run_tsc(zenoh_port, "hz", topics.SHELF_JOINTS, "-n", str(int(rate_hz * 1.2)), "--window", str(rate_hz))
    assert r.returncode == 0, r.stdout + r.stderr
    last = r.stdout.strip().splitlines()[-1]
    m = re.search(r"average rate ([\d.]+) Hz  min ([\d.]+) s  max ([\d.]+) s  std dev ([\d.]+) s  window (\d+)", last)
    assert m, r.stdout
    rate, lo, hi, std, window = float(m[1]), float(m[2]), float(m[3]), float(m[4]), int(m[5])
    assert abs(rate - rate_hz) <= 0.15 * rate_hz, last
    assert window == rate_hz and lo - 5e-5 <= 1 / rate <= hi + 5e-5 and std <= hi, last   # printed to 0.1 ms
    assert "lost 0" in last and "(publisher stamps)" in last, last


def test_topics_lists_the_registry_with_live_rates(raw, zenoh_port):
    status = tsc.ShelfStatus(shelf_id="s1").SerializeToString()
    demo = topics.demo_key("take-7")
    stray = topics.ROOT + "/nobody/knows"
    with RawPublisher(raw, topics.SHELF_STATUS, 50, lambda k: status), \
            RawPublisher(raw, demo, 10, lambda k: b""), RawPublisher(raw, stray, 10, lambda k: b""):
        r = run_tsc(zenoh_port, "topics", "--live", "1.5")
    assert r.returncode == 0, r.stdout + r.stderr
    rows = {line.split()[0]: line for line in r.stdout.splitlines() if line.strip()}
    for t in topics.TOPICS:
        assert t.key in rows and t.schema_name in rows[t.key] and t.producer in rows[t.key], t.key
    m = re.search(r"([\d.]+) Hz \((\d+)\)$", rows[topics.SHELF_STATUS])
    assert m and 40 <= float(m[1]) <= 60, rows[topics.SHELF_STATUS]
    assert re.search(r"[\d.]+ Hz \(\d+\)$", rows[demo]), r.stdout          # a family's key, under it
    assert f"not in the registry: {stray}" in r.stdout, r.stdout
    assert rows[topics.TWIN_SCENE].rstrip().endswith("-"), rows[topics.TWIN_SCENE]
    for s in topics.SERVICES:
        assert s.key in rows and s.server in rows[s.key], s.key


def test_pub_refuses_a_schema_error_and_publishes_valid_json(bus, zenoh_port):
    got = []
    bus.subscribe(topics.ESTOP, lambda msg, meta: got.append((msg, meta)))
    bad = run_tsc(zenoh_port, "pub", topics.ESTOP, '{"engaged": true, "reason": "typo"}')
    assert bad.returncode == 2, bad.stdout + bad.stderr
    assert "not a tsc.EStop" in bad.stderr and 'no field named "engaged"' in bad.stderr, bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1, bad.stderr          # one line, saying why
    unknown = run_tsc(zenoh_port, "pub", topics.ROOT + "/no/such/key", "{}")
    assert unknown.returncode == 2 and "not in the topic registry" in unknown.stderr, unknown.stderr
    # The marker proves delivery works: had the refused one been sent, it would have come first.
    ok = run_tsc(zenoh_port, "pub", topics.ESTOP, "-", "--count", "3", "--rate", "50",
                 stdin='{"engage": true, "reason": "marker"}')
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "published 3 message(s)" in ok.stderr, ok.stderr
    wait_until(lambda: len(got) >= 3, 10, "the three published e-stops")
    time.sleep(0.2)   # nothing more is due; anything that would still come in is a failure
    assert [(m.engage, m.reason) for m, _ in got] == [(True, "marker")] * 3, got
    assert [meta.seq for _, meta in got] == [0, 1, 2] and all(meta.stamp_ns > 0 for _, meta in got), got


def test_nodes_lists_tokens_and_where_they_come_from(zenoh_port):
    with Bus.open("nodeprobe", make_config(port=zenoh_port)) as probe:
        watcher = subprocess.Popen(tsc_cmd("echo", topics.SHELF_JOINTS, "--identity", "watcher",
                                           "--zenoh-port", str(zenoh_port)),
                                   cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            wait_until(lambda: "watcher" in probe.alive(), 20, "the watcher's token")
            r = run_tsc(zenoh_port, "nodes")
        finally:
            watcher.terminate()
            watcher.wait(10)
        zid = str(probe.session.info.zid())
    assert r.returncode == 0, r.stdout + r.stderr
    rows = {line.split()[0]: line for line in r.stdout.splitlines() if line.startswith("  ")}
    assert "nodeprobe" in rows and "watcher" in rows and "tsc" in rows, r.stdout
    assert "this console" in rows["tsc"], r.stdout
    # the watcher runs on this host: its process's command line names it, and says where it listens
    assert f"pid {watcher.pid}" in rows["watcher"] and "its command line" in rows["watcher"], r.stdout
    # the probe lives in pytest's process: no name to tie it to, but its session is one of the peers
    assert rows["nodeprobe"].split()[1] == "?", r.stdout
    assert re.search(rf"^  {zid} peer at tcp/127\.0\.0\.1:\d+ via lo", r.stdout, re.M), r.stdout


def test_nodes_shows_each_nodes_measured_clock(zenoh_port):
    """A reference clock (`python -m services.launch.clock serve`, as the conductor answers) and a process
    under a clock 200 ms ahead measuring itself against it: the console's CLOCK column shows the shift,
    from that process's own tsc/clock/offset/shifted, the reference as such, and its own (measured too)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), TSC_CLOCK_SYNC="on")
    port = ["--zenoh-port", str(zenoh_port)]
    ref = subprocess.Popen([sys.executable, "-m", "services.launch.clock", "serve", *port], cwd=ROOT, env=env,
                           stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    shifted = None
    try:
        assert "the reference clock" in ref.stdout.readline()
        shifted = subprocess.Popen([sys.executable, "-m", "services.launch.clock", "measure", "--count", "30",
                                    "--identity", "shifted", *port], cwd=ROOT, env=dict(env, **faketime_env("+0.2")),
                                   stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        first = shifted.stdout.readline()   # its first burst: measured, and its status follows at once
        assert "ahead of launch@" in first, first
        r = subprocess.run(tsc_cmd("nodes", *port), cwd=ROOT, env=env, capture_output=True, text=True, timeout=30)
    finally:
        for p in (shifted, ref):
            if p is not None:
                p.terminate()
                p.wait(10)
    assert r.returncode == 0, r.stdout + r.stderr
    rows = {line.split()[0]: line for line in r.stdout.splitlines() if line.startswith("  ")}
    assert r.stdout.splitlines()[1].split()[-1] == "CLOCK", r.stdout
    offset = re.search(r"([-+]\d+\.\d+) \+- (\d+\.\d+) ms", rows["shifted"])
    assert offset, r.stdout
    # 200 ms ahead: bus time is its wall clock minus 200 ms, known within the uncertainty (a loopback
    # round trip: well under a millisecond; the slack is the shift faketime applies, read at startup)
    assert abs(float(offset[1]) + 200.0) < 5.0 and float(offset[2]) < 5.0, r.stdout
    assert "reference" in rows["launch"], r.stdout
    own = re.search(r"([-+]\d+\.\d+) \+- \d+\.\d+ ms", rows["tsc"])
    assert own and abs(float(own[1])) < 5.0, r.stdout

def write_recording(path: Path, flushed_after: int | None = None) -> bytes:
    """100 joint states at 100 Hz (seq 50 missing: one gap) and 3 shelf statuses at 1 Hz. Returns the
    file as a `kill -9` after the `flushed_after`-th joint state would leave it (b"" without one)."""
    t0 = 1_700_000_000_000_000_000
    f = McapFile(path)
    f.metadata(META_RECORDING, {"host": "bench", "argv": "test"})
    j, s = topics.topic(topics.SHELF_JOINTS), topics.topic(topics.SHELF_STATUS)
    killed = b""
    for k in (k for k in range(101) if k != 50):
        f.write(topics.SHELF_JOINTS, j, joints(k).SerializeToString(), t0 + k * 10_000_000, t0 + k * 10_000_000, k)
        if k % 100 == 0 or k == 49:
            n = {0: 0, 49: 1, 100: 2}[k]
            f.write(topics.SHELF_STATUS, s, tsc.ShelfStatus(shelf_id="s1").SerializeToString(),
                    t0 + n * 1_000_000_000, t0 + n * 1_000_000_000, n)
        if k == flushed_after:
            f.flush()
            killed = path.read_bytes()
    f.close()
    return killed


def test_info_describes_a_recording(tmp_path, zenoh_port):
    path = tmp_path / "run.mcap"
    write_recording(path)
    r = run_tsc(zenoh_port, "info", str(path))
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    assert "State:      complete" in out and "Messages:   103" in out and "Channels:   2" in out, out
    assert "Start:      2023-11-14 22:13:20.000000 UTC" in out, out
    cols = {line.split()[0]: line.split() for line in out.splitlines() if line.startswith("  tsc")}
    # KEY TYPE COUNT RATE Hz NOMINAL Hz GAPS
    assert cols[topics.SHELF_JOINTS][1:4] == ["foxglove.JointStates", "100", "99"], out
    assert cols[topics.SHELF_JOINTS][-1] == "1", out                       # seq 50 missing
    assert cols[topics.SHELF_STATUS][1:3] == ["tsc.ShelfStatus", "3"] and cols[topics.SHELF_STATUS][-1] == "0", out
    assert f"  {META_RECORDING}:" in out and "host = bench" in out, out


def test_info_says_a_recording_is_truncated(tmp_path, zenoh_port):
    whole, torn = tmp_path / "whole.mcap", tmp_path / "torn.mcap"
    killed = write_recording(whole, flushed_after=30)
    # what a recorder killed mid-write leaves: the flushed chunks, then half of the next one
    torn.write_bytes(killed + whole.read_bytes()[len(killed):len(killed) + 100])
    r = run_tsc(zenoh_port, "info", str(torn))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "State:      TRUNCATED" in r.stdout, r.stdout
    assert "Messages:   32" in r.stdout, r.stdout          # joint states 0..30 and the first status
    bad = run_tsc(zenoh_port, "info", str(tmp_path / "missing.mcap"))
    assert bad.returncode == 2 and "is not a file" in bad.stderr


def test_console_script_help_from_any_directory(tmp_path):
    script = Path(sys.executable).parent / "tsc"
    if not script.exists():
        pytest.skip(f"{script} is not installed (pip install -e .)")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    r = subprocess.run([str(script), "--help"], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stdout + r.stderr
    for command in ("topics", "echo", "hz", "nodes", "pub", "info"):
        assert command in r.stdout, r.stdout
    sub = subprocess.run([str(script), "hz", "--help"], cwd=tmp_path, env=env, capture_output=True, text=True,
                         timeout=30)
    assert sub.returncode == 0 and "--zenoh-port" in sub.stdout and "--identity" in sub.stdout, sub.stdout
