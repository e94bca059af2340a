"""Foundation: schemas, typed bus, recorder, replay (issue: skeleton, bus, MCAP, make up)."""
from __future__ import annotations

import io
import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from mcap_protobuf.decoder import DecoderFactory

from schemas import topics
from schemas.build import generate
from schemas.gen import tsc_pb2 as tsc
from conftest import wait_matched, wait_until
from services.bus import Bus, make_config, unpack_attachment
from twin.recording import ReadStats, read_messages, scan

ROOT = Path(__file__).resolve().parent.parent


# ---- schemas & registry -------------------------------------------------------------------

def test_generated_code_is_fresh(tmp_path):
    """`make schemas` output must equal what is committed; fails when a .proto was edited alone."""
    for fresh in generate(tmp_path):
        committed = ROOT / "schemas" / "gen" / fresh.name
        assert committed.exists(), f"{committed} missing: run `make schemas`"
        assert committed.read_bytes() == fresh.read_bytes(), f"{committed.name} is stale: run `make schemas`"


def test_registry_lookup_and_prefix():
    assert topics.topic("tsc/shelf/joints").msg is JointStates
    assert topics.topic("tsc/demo/take_7").msg is tsc.Demonstration
    assert topics.topic("replay/tsc/twin/tf").msg is FrameTransforms
    with pytest.raises(topics.UnknownTopic):
        topics.topic("tsc/nope")
    assert topics.service("tsc/sim/step").reply is tsc.SimStepReply
    keys = [t.key for t in topics.TOPICS]
    assert len(keys) == len(set(keys)), "duplicate key in the registry"


def test_topic_table_in_docs_matches_registry():
    page = (ROOT / "docs" / "bus.md").read_text()
    assert topics.markdown_table() in page, f"docs/bus.md's topic table is stale: run `{topics.REGENERATE}`"


# ---- bus ------------------------------------------------------------------------------------

def test_typed_bus_seq_stamp_and_rejects(bus, zenoh_port):
    got = []
    bus.subscribe("tsc/shelf/status", lambda m, meta: got.append((m, meta)))
    with Bus.open("pub", make_config(port=zenoh_port)) as other:
        pub = other.publisher("tsc/shelf/status")
        wait_matched(pub)
        with pytest.raises(TypeError):
            pub.put(JointStates())
        pub.put(tsc.ShelfStatus(frames_good=1), stamp_ns=123)
        other.session.put("tsc/shelf/status", b"\xff\xff\xff\xff not protobuf")
        pub.put(tsc.ShelfStatus(frames_good=2))
        assert {"pub", "test"} <= other.alive()
        wait_until(lambda: len(got) >= 2 and bus.rejected["tsc/shelf/status"] >= 1, 60, "two messages and a reject")
    assert [m.frames_good for m, _ in got] == [1, 2]
    assert [meta.seq for _, meta in got] == [0, 1]
    assert got[0][1].stamp_ns == 123
    assert bus.rejected["tsc/shelf/status"] == 1


def test_queryable_roundtrip_and_errors(bus, zenoh_port):
    def step(req):
        if not req.action:
            raise ValueError("empty action")
        return tsc.SimStepReply(reward=sum(req.action))

    bus.serve("tsc/sim/step", step)
    with Bus.open("client", make_config(port=zenoh_port)) as client:
        querier = client.querier("tsc/sim/step")
        wait_until(querier.matched, 60, "the client to see the queryable")
        assert client.call("tsc/sim/step", tsc.SimStepRequest(action=[1, 2])).reward == 3
        with pytest.raises(RuntimeError, match="empty action"):
            querier.call(tsc.SimStepRequest())


# ---- recorder -------------------------------------------------------------------------------

PUBLISHER = textwrap.dedent("""
    import sys, time
    from services.bus import Bus, make_config
    from schemas.gen import tsc_pb2 as tsc
    from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
    port, n, period = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
    with Bus.open("testpub", make_config(port=port)) as bus:
        pubs = [bus.publisher(k) for k in ("tsc/shelf/status", "tsc/twin/joints", "tsc/learner/episode")]
        for p in pubs:  # the recorder has met us: nothing put from here on is lost to a late match
            assert p.wait_matched(30), p.key
        print("publishing", flush=True)
        for i in range(n):
            pubs[0].put(tsc.ShelfStatus(frames_good=i, port=f"p{i}"))
            js = JointStates(); j = js.joints.add(name="j", position=i * 0.5)
            pubs[1].put(js)
            pubs[2].put(tsc.LearnerEpisode(episode=i, episode_return=-i / 3))
            if i % 50 == 0:
                bus.session.put("tsc/twin/task", b"\\xff\\xff garbage \\x00")
            time.sleep(period)
        print("done", flush=True)
""")


def run_publisher(port: int, n: int, period: float) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", PUBLISHER, str(port), str(n), str(period)], cwd=ROOT,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE, text=True)


def recorder_status(bus) -> list:
    """The recorder's counters as they arrive on tsc/recorder/status (once a second)."""
    statuses: list = []
    bus.subscribe("tsc/recorder/status", lambda msg, meta: statuses.append(msg.counters))
    return statuses


def test_record_three_keys_from_another_process(start_service, bus, zenoh_port, tmp_path):
    out = tmp_path / "rec.mcap"
    statuses = recorder_status(bus)
    rec = start_service("services.recorder", "--out", str(out))
    rec.wait_for_output("recorder: recording")
    pub = run_publisher(zenoh_port, 200, 0.002)
    assert pub.wait(60) == 0
    # All three streams are reliable (BLOCK): the recorder gets every message; stop once it has.
    wait_until(lambda: statuses and statuses[-1]["written"] >= 600 and statuses[-1]["rejected"] >= 4, 60,
               "the recorder to write 600 messages")
    assert rec.stop() == 0
    assert "rejected" in rec.output()

    stats = ReadStats(str(out))
    msgs = list(read_messages(out, stats))
    assert stats.complete and not stats.error
    by_key: dict[str, list] = {}
    decoders = DecoderFactory()
    from mcap.reader import make_reader
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[decoders])
        schemas = {ch.topic: reader.get_summary().schemas[ch.schema_id].name
                   for ch in reader.get_summary().channels.values()}
        decoded = {}
        for schema, channel, message, proto in reader.iter_decoded_messages():
            decoded.setdefault(channel.topic, []).append(proto)
    for m in msgs:
        by_key.setdefault(m.key, []).append(m)
    assert schemas["tsc/shelf/status"] == "tsc.ShelfStatus"
    assert schemas["tsc/twin/joints"] == "foxglove.JointStates"
    assert schemas["tsc/learner/episode"] == "tsc.LearnerEpisode"
    assert "tsc/twin/task" not in by_key  # only garbage was sent there
    for key in ("tsc/shelf/status", "tsc/twin/joints", "tsc/learner/episode"):
        assert [m.sequence for m in by_key[key]] == list(range(200)), key
        assert all(a.log_time <= b.log_time for a, b in zip(by_key[key], by_key[key][1:]))
    assert [p.frames_good for p in decoded["tsc/shelf/status"]] == list(range(200))
    assert [p.port for p in decoded["tsc/shelf/status"]] == [f"p{i}" for i in range(200)]
    assert [p.joints[0].position for p in decoded["tsc/twin/joints"]] == [i * 0.5 for i in range(200)]
    assert [p.episode_return for p in decoded["tsc/learner/episode"]] == [-i / 3 for i in range(200)]
    assert stats.metadata["tsc.gaps"]["tsc/shelf/status"] == "0"
    assert stats.metadata["tsc.counts"]["rejected:tsc/twin/task"] == "4"
    assert stats.metadata["tsc.recording"]["git_revision"]


# Sequence numbers a lossy stream skipped: 3 + 1 + 5 = 9 missing of 0..59.
MISSING = {10, 11, 12, 30, 45, 46, 47, 48, 49}


def test_recorder_counts_gaps_unregistered_keys_and_leaves_out_excluded(start_service, bus, tmp_path):
    """Gaps as a lossy stream's replay has them (put_bytes with skipped seqs), exactly counted;
    an unregistered key counted, not recorded; an --exclude'd key not recorded at all."""
    out = tmp_path / "gaps.mcap"
    statuses = recorder_status(bus)
    rec = start_service("services.recorder", "--out", str(out), "--exclude", "tsc/learner/**")
    rec.wait_for_output("recorder: recording")
    status = bus.publisher("tsc/shelf/status")
    episodes = bus.publisher("tsc/learner/episode")
    stray = bus.session.declare_publisher("tsc/unregistered/stream")
    wait_matched(status)
    wait_matched(episodes)
    wait_until(lambda: stray.matching_status.matching, 60, "the recorder to match tsc/unregistered/stream")
    for i in range(5):
        episodes.put(tsc.LearnerEpisode(episode=i))
    sent = [s for s in range(60) if s not in MISSING]
    for s in sent:
        status.put_bytes(tsc.ShelfStatus(frames_good=s).SerializeToString(), seq=s)
    for _ in range(7):
        stray.put(b"\x08\x01")
    # (`written` also counts the recorder's own tsc/recorder/status, once a second)
    wait_until(lambda: statuses and statuses[-1]["written"] >= len(sent) and statuses[-1]["unregistered"] == 7,
               60, "the recorder to see every message")
    assert statuses[-1]["gaps"] == len(MISSING)
    assert rec.stop() == 0
    stats = ReadStats(str(out))
    recorded = [m for m in read_messages(out, stats) if m.key != "tsc/recorder/status"]
    assert [m.sequence for m in recorded] == sent
    assert {m.key for m in recorded} == {"tsc/shelf/status"}   # excluded and unregistered keys left out
    gaps = stats.metadata["tsc.gaps"]
    assert gaps.pop("tsc/shelf/status") == str(len(MISSING)) and set(gaps.values()) <= {"0"}, gaps
    counts = stats.metadata["tsc.counts"]
    assert counts["unregistered:tsc/unregistered/stream"] == "7"
    assert counts["messages_in_file"] == counts["messages_total"] == str(stats.messages)
    assert not any("learner" in k for k in counts)
    assert "tsc/unregistered/stream: 7 messages not recorded" in rec.output()


def test_sigkill_loses_at_most_the_last_second(start_service, bus, zenoh_port, tmp_path):
    out = tmp_path / "killed.mcap"
    statuses = recorder_status(bus)
    rec = start_service("services.recorder", "--out", str(out))
    rec.wait_for_output("recorder: recording")
    pub = run_publisher(zenoh_port, 3000, 0.001)
    assert pub.stdout.readline().strip() == "publishing"
    # Kill once the recorder has written well over 1.5 s of the publisher's 1 kHz x 3 streams.
    wait_until(lambda: statuses and statuses[-1]["written"] >= 3 * 1500, 60, "the recorder to write 4500 messages")
    kill_ns = time.time_ns()
    rec.proc.send_signal(signal.SIGKILL)
    rec.proc.wait()
    pub.kill()
    pub.wait()
    stats = scan(out)
    assert not stats.complete  # no footer: the recorder never finished
    # What produced the file is in it although the recorder never closed it.
    info = stats.metadata["tsc.recording"]
    assert info["git_revision"] and info["file_index"] == "0" and info["host"]
    assert json.loads(info["config"])["out"] == str(out)
    msgs = list(read_messages(out))
    status = [m for m in msgs if m.key == "tsc/shelf/status"]
    assert status, stats.describe()
    # Every message published more than one second before the kill is in the file, none missing.
    old = [m for m in status if m.publish_time < kill_ns - 1_000_000_000]
    assert len(old) > 500
    assert [m.sequence for m in old] == list(range(len(old)))
    # ...and replay reads the file.
    r = subprocess.run([sys.executable, "-m", "services.replay", str(out), "--info"], cwd=ROOT,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and "INCOMPLETE" in r.stdout and f"read {stats.messages} messages" in r.stdout


def test_split_by_size_and_duration(start_service, bus, zenoh_port, tmp_path):
    statuses = recorder_status(bus)
    out = tmp_path / "split.mcap"
    rec = start_service("services.recorder", "--out", str(out), "--split-duration", "1", "--flush-interval", "0.2")
    rec.wait_for_output("recorder: recording")
    pub = run_publisher(zenoh_port, 1500, 0.002)
    assert pub.wait(60) == 0
    wait_until(lambda: statuses and statuses[-1]["written"] >= 3 * 1500, 60, "the recorder to write 4500 messages")
    assert rec.stop() == 0
    files = sorted(tmp_path.glob("split_*.mcap"))
    assert len(files) >= 3
    seqs = [m.sequence for f in files for m in read_messages(f) if m.key == "tsc/shelf/status"]
    assert seqs == list(range(1500))
    assert all(scan(f).complete for f in files)

    statuses.clear()
    out2 = tmp_path / "size.mcap"
    rec2 = start_service("services.recorder", "--out", str(out2), "--split-size", "0.02", "--flush-interval", "0.2")
    rec2.wait_for_output("recorder: recording")
    pub = run_publisher(zenoh_port, 1500, 0.001)
    assert pub.wait(60) == 0
    # Two recorders have published statuses on this bus; the second one's count reaches 4500 last.
    wait_until(lambda: any(s["written"] >= 3 * 1500 and s["files"] >= 2 for s in statuses), 60,
               "the second recorder to write 4500 messages")
    assert rec2.stop() == 0
    files2 = sorted(tmp_path.glob("size_*.mcap"))
    assert len(files2) >= 2
    assert [m.sequence for f in files2 for m in read_messages(f) if m.key == "tsc/twin/joints"] == list(range(1500))


# ---- replay ---------------------------------------------------------------------------------

T0 = 1_700_000_000_000_000_000


def write_recording(path: Path, n: int = 300, t0: int = T0, chunk_size: int = 1 << 20, seed: int = 4) -> list[int]:
    """A recording with irregular timing, written through the recorder's own sink; returns the log times."""
    from services.recorder.__main__ import McapSink, RecorderConfig
    from services.bus import pack_attachment
    import random
    rnd = random.Random(seed)
    sink = McapSink(RecorderConfig(out=str(path), chunk_size=chunk_size), {"test": "1"})
    t = t0
    offsets = []
    for i in range(n):
        t += int(rnd.uniform(2e6, 12e6))
        offsets.append(t)
        key = ("tsc/shelf/status", "tsc/twin/task", "tsc/learner/episode")[i % 3]
        msg = {"tsc/shelf/status": tsc.ShelfStatus(frames_good=i), "tsc/twin/task": tsc.TwinTask(step=i),
               "tsc/learner/episode": tsc.LearnerEpisode(episode=i)}[key]
        sink.write(key, msg.SerializeToString(), pack_attachment(i // 3, t), t)
    sink.finish()
    return offsets


def listen(bus, keyexpr: str) -> list[tuple[str, int, int, int]]:
    """(key, receive ns, stamp ns, seq) per sample, stamped in zenoh's own callback thread:
    arrival times that do not wait for a Python thread of the test to be scheduled."""
    got: list[tuple[str, int, int, int]] = []

    def on_sample(sample) -> None:
        now = time.perf_counter_ns()
        seq, stamp = unpack_attachment(sample.attachment)
        got.append((str(sample.key_expr), now, stamp, seq))

    bus.subscribe_raw(keyexpr, on_sample)
    return got


def published(out: str) -> int:
    m = re.search(r"replay: published (\d+) messages", out)
    assert m, out
    return int(m.group(1))


def replay_and_listen(bus, zenoh_port, paths, *flags, keyexpr="tsc/**", timeout=60):
    """Run services.replay to its end; return what arrived (all of it: the replay says how many it put)."""
    got = listen(bus, keyexpr)
    paths = [paths] if isinstance(paths, Path) else paths
    # --delay: the replay waits (at most this long) until every key's publisher has met our subscriber.
    r = subprocess.run([sys.executable, "-m", "services.replay", *map(str, paths), "--zenoh-port", str(zenoh_port),
                        "--delay", "30", *flags], cwd=ROOT, env=dict(os.environ, PYTHONPATH=str(ROOT)),
                       capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr
    n = published(r.stdout)
    wait_until(lambda: len(got) >= n, 60, f"{n} replayed messages")
    return [g for g in got if not g[0].endswith("recorder/status")], r.stdout


def intervals_ms(got) -> list[float]:
    return [(b[1] - a[1]) / 1e6 for a, b in zip(got, got[1:])]


def residuals_ms(got, stamps: list[int], rate: float = 1.0) -> list[float]:
    """Arrival minus where the replay's clock puts each message (its recorded offset / rate), in ms,
    up to a constant: flat when the clock runs at `rate`.

    The replay never sends early, and a scheduler holding back the replay or the receiver only
    makes messages late, so the clock is the lower envelope of these: timing is judged on minima
    over many messages, never on one message, which a busy machine may hold back any time."""
    return [(g[1] - (s - stamps[0]) / rate) / 1e6 for g, s in zip(got, stamps)]


def drift_ms(r: list[float]) -> float:
    """How far the clock behind residuals `r` ran slow (+) or fast (-) from their first half to the second."""
    half = len(r) // 2
    return min(r[half:]) - min(r[:half])


def test_replay_timing_at_rate_1(bus, zenoh_port, tmp_path):
    path = tmp_path / "timing.mcap"
    offsets = write_recording(path)
    got, out = replay_and_listen(bus, zenoh_port, path)
    assert len(got) == len(offsets), out
    assert [g[2] for g in got] == offsets  # stamps kept
    assert_paced(got, offsets, out)


def assert_paced(got, stamps: list[int], out: str, rate: float = 1.0) -> None:
    """The replay kept the recorded timing: the README's 2 ms median inter-message error, and no
    drift. Intervals are stamped in zenoh's callback (not the test thread's wake-ups). The first
    quartile tells a pacing bug from a busy scheduler: unpaced or at half the rate it is ~4.5 ms,
    at twice the rate ~2.3 ms, paced under 1.5 ms; a clock that drifts (relative sleeps adding up)
    shows in the lower envelope of the residuals over the whole recording. The median's bound is
    what a pacing bug breaks (~4.5 ms), not the README's 2 ms, which needs a core to spare: with
    one of the two cores busy, a fresh-clone run read 2.09 ms with a first quartile of 0.24 ms."""
    want = [(b - a) / 1e6 / rate for a, b in zip(stamps, stamps[1:])]
    errors = sorted(abs(w - h) for w, h in zip(want, intervals_ms(got)))
    q1, med = errors[len(errors) // 4], errors[len(errors) // 2]
    assert q1 < 1.5 and med < 4.0, f"inter-message error: first quartile {q1:.3f} ms, median {med:.3f} ms; {out.strip()}"
    assert abs(drift_ms(residuals_ms(got, stamps, rate))) < 5.0, f"clock drift; {out.strip()}"


def test_replay_flags(bus, zenoh_port, tmp_path):
    path = tmp_path / "flags.mcap"
    offsets = write_recording(path, 90)
    span = (offsets[-1] - offsets[0]) / 1e9
    got, _ = replay_and_listen(bus, zenoh_port, path, "--rate", "4", "--topics", "tsc/shelf/**", "--prefix", "rp",
                               keyexpr="rp/**")
    assert {g[0] for g in got} == {"rp/tsc/shelf/status"} and len(got) == 30
    assert [g[2] for g in got] == [t for i, t in enumerate(offsets) if i % 3 == 0]   # (--rate: the loop test)

    got, _ = replay_and_listen(bus, zenoh_port, path, "--exclude", "tsc/shelf/**", "tsc/twin/**",
                               "--start", str(span / 2), "--prefix", "ex", keyexpr="ex/**")
    first = next(i for i, t in enumerate(offsets) if (t - offsets[0]) / 1e9 >= span / 2)
    assert [g[3] for g in got] == [i // 3 for i in range(90) if i % 3 == 2 and i >= first]
    assert {g[0] for g in got} == {"ex/tsc/learner/episode"}

    got, _ = replay_and_listen(bus, zenoh_port, path, "--duration", str(span / 3), "--prefix", "du", keyexpr="du/**")
    assert [g[2] for g in got] == [t for t in offsets if t - offsets[0] <= span / 3 * 1e9]


def test_replay_plays_several_files_on_one_clock_and_a_torn_one_to_its_tear(bus, zenoh_port, tmp_path):
    first, torn = tmp_path / "a.mcap", tmp_path / "b.mcap"
    a = write_recording(first, 60)
    # The second file starts 50 ms after the first ends; small chunks, so a tear keeps most of it.
    b = write_recording(torn, 300, t0=a[-1] + 50_000_000, chunk_size=2_000, seed=5)
    data = torn.read_bytes()
    torn.write_bytes(data[: int(len(data) * 0.4)])  # no summary, no footer, half a chunk at the end (indexes and summary fill the last half)
    readable = scan(torn)
    assert not readable.complete and 0 < readable.messages < 300
    got, out = replay_and_listen(bus, zenoh_port, [first, torn])
    # Everything of the first file, then the torn one's messages up to its last whole chunk, in order.
    assert [g[2] for g in got] == a + b[: readable.messages], out
    assert f"{first}: read 60 messages" in out and "complete" in out
    assert f"{torn}: read {readable.messages} messages" in out and "INCOMPLETE" in out
    # One clock across files, the 50 ms between them kept: no step in the residuals at the seam.
    assert_paced(got, (a + b)[: len(got)], out)
    assert abs(drift_ms(residuals_ms(got, a + b)[30:90])) < 5.0


def test_replay_loop_repeats_with_the_recorded_timing(bus, zenoh_port, tmp_path):
    """--loop --rate 2: every pass is the recording, played at twice its pace, and the next pass
    follows at once (the clock restarts at its first message)."""
    path = tmp_path / "loop.mcap"
    offsets = write_recording(path, 180)      # 1.3 s recorded, 0.63 s a pass
    got = listen(bus, "lp/**")
    proc = subprocess.Popen([sys.executable, "-m", "services.replay", str(path), "--zenoh-port", str(zenoh_port),
                             "--loop", "--rate", "2", "--prefix", "lp", "--delay", "30"], cwd=ROOT,
                            env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE, text=True)
    try:
        wait_until(lambda: len(got) >= 3 * 180 + 1, 60, "three passes of the loop")
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0, out
    passes = [got[k * 180:(k + 1) * 180] for k in range(3)]
    play_ms = (offsets[-1] - offsets[0]) / 1e6 / 2
    starts = []
    for k, p in enumerate(passes):
        assert [g[2] for g in p] == offsets, f"pass {k} is not the recording"
        r = residuals_ms(p, offsets, rate=2)
        # At rate 1 or 4 instead of 2 the second half would be 160 ms late or early; a busy machine
        # held every message of one half-pass 5.05 ms late once (a loop run beside netns drills).
        assert abs(drift_ms(r)) < 40.0, f"pass {k} ran at the wrong rate: {drift_ms(r):.1f} ms"
        starts.append(min(r))   # when the pass's offset 0 was due, as seen by the receiver
    for k in range(2):
        pause = starts[k + 1] - (starts[k] + play_ms)
        assert -5.0 < pause < 50.0, f"pause of {pause:.1f} ms after pass {k}"
    assert int(re.search(r"in (\d+) pass\(es\)", out).group(1)) >= 4, out   # stopped in the 4th pass or later


def test_rerun_converts_frame_transforms(tmp_path):
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from services.recorder.__main__ import McapSink, RecorderConfig
    from services.bus import pack_attachment
    path = tmp_path / "tf.mcap"
    sink = McapSink(RecorderConfig(out=str(path)), {})
    t = time.time_ns()
    for i in range(20):
        msg = FrameTransforms()
        tr = msg.transforms.add(parent_frame_id="world", child_frame_id="upper_arm")
        tr.timestamp.FromNanoseconds(t + i * 10_000_000)
        tr.translation.x = 0.01 * i
        tr.rotation.w = 1.0
        sink.write("tsc/twin/tf", msg.SerializeToString(), pack_attachment(i, t + i * 10_000_000),
                   t + i * 10_000_000)
    sink.finish()
    env = dict(os.environ, XDG_CONFIG_HOME=str(tmp_path / "cfg"), XDG_DATA_HOME=str(tmp_path / "data"))
    rerun = str(Path(sys.executable).parent / "rerun")
    subprocess.run([rerun, "analytics", "disable"], env=env, capture_output=True, timeout=60)
    check = subprocess.run([rerun, "mcap", "check", str(path)], env=env, capture_output=True, text=True, timeout=60)
    assert check.returncode == 0, check.stdout + check.stderr
    rrd = tmp_path / "tf.rrd"
    conv = subprocess.run([rerun, "mcap", "convert", str(path), "-o", str(rrd)], env=env, capture_output=True,
                          text=True, timeout=120)
    assert conv.returncode == 0, conv.stderr
    printed = subprocess.run([rerun, "rrd", "print", "-vv", str(rrd)], env=env, capture_output=True, text=True,
                             timeout=120)
    assert printed.returncode == 0, printed.stderr
    assert "Transform3D" in printed.stdout


def test_no_field_names_clash_in_camel_case():
    """protoc's JSON names (camelCase) must be unique per message, or Rerun's MCAP importer
    refuses the whole recording (it did: ActuatorStatus.cycles vs cycle_s)."""
    seen_types = set()

    def walk(desc):
        if desc.full_name in seen_types:
            return
        seen_types.add(desc.full_name)
        names = [f.json_name.lower() for f in desc.fields]
        dupes = {n for n in names if names.count(n) > 1}
        assert not dupes, f"{desc.full_name}: fields clash in camelCase: {dupes}"
        for f in desc.fields:
            if f.message_type is not None:
                walk(f.message_type)

    for cls in topics.message_types().values():
        walk(cls.DESCRIPTOR)


def test_pyflakes_finds_nothing():
    """Undefined names and unused imports, everywhere (a bench once imported `free_port` only
    inside a subprocess's script string, and died with NameError when run). `# noqa` lines
    (imports kept for their side effect, such as registering the gym envs) are exempt."""
    from pyflakes import api, reporter

    class Collect(reporter.Reporter):
        def __init__(self):
            super().__init__(io.StringIO(), io.StringIO())
            self.found: list[str] = []

        def flake(self, message):
            line = Path(message.filename).read_text().splitlines()[message.lineno - 1]
            if "# noqa" not in line:
                self.found.append(str(message))

        def syntaxError(self, filename, msg, lineno, offset, text):
            self.found.append(f"{filename}:{lineno}: {msg}")

    rep = Collect()
    for top in ("services", "schemas", "twin", "bench", "tests"):
        for path in sorted((ROOT / top).rglob("*.py")):
            if "gen" not in path.relative_to(ROOT).parts:
                api.checkPath(str(path), rep)
    assert not rep.found, "\n".join(rep.found)
