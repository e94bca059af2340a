"""Bus figures: round trip and throughput through the typed layer vs raw zenoh-python.

All variants run in this process, back to back, over two sessions on loopback TCP:
- RTT: ping on one key, the other session echoes on another, median over N round trips.
- Throughput: one session floods small messages (reliable + BLOCK) for a fixed time, the
  other counts what arrives; messages/s received.

Variants: `raw` = zenoh-python carrying the protobuf message, encoded before put and decoded in
the subscriber by hand (what a program moving the same messages without our layer does);
`bytes` = zenoh-python moving pre-encoded bytes that nobody decodes (the floor); `typed` =
Bus.publisher().put(msg) / Bus.subscribe() (registry lookup, type check, seq + stamp
attachment, decode, Meta). The target ratios (RTT <= 1.2x, throughput >= 0.8x) are typed/raw.
"""
from __future__ import annotations

import statistics
import sys
import threading
import time

import zenoh

from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from services.bus import Bus, free_port, make_config

# Raw-zenoh keys of this bench only (no registry entry: raw sessions take any key).
PING, PONG, FLOOD = (f"{topics.ROOT}/bench/{k}" for k in ("ping", "pong", "flood"))


def _wait_matched(pub, what: str, timeout: float = 20.0) -> None:
    """A raw or typed publisher has met its subscriber (instead of a guessed sleep)."""
    deadline = time.monotonic() + timeout
    matched = pub.matched if hasattr(pub, "matched") else (lambda: pub.matching_status.matching)
    while not matched():
        if time.monotonic() > deadline:
            raise TimeoutError(f"bench bus: no subscriber matched {what} within {timeout} s")
        time.sleep(0.005)


def rtt_raw(a: zenoh.Session, b: zenoh.Session, n: int, decode: bool) -> float:
    msg = tsc.RunSummary(fields={"x": "ping"})
    payload = msg.SerializeToString()
    got = threading.Event()
    pong_pub = b.declare_publisher(PONG, congestion_control=zenoh.CongestionControl.BLOCK)

    def echo(s):
        if decode:
            m = tsc.RunSummary.FromString(s.payload.to_bytes())
            pong_pub.put(tsc.EStop(reason=m.fields["x"]).SerializeToString())
        else:
            pong_pub.put(s.payload)

    def back(s):
        if decode:
            tsc.EStop.FromString(s.payload.to_bytes())
        got.set()

    s1 = b.declare_subscriber(PING, echo)
    s2 = a.declare_subscriber(PONG, back)
    ping = a.declare_publisher(PING, congestion_control=zenoh.CongestionControl.BLOCK)
    _wait_matched(ping, PING)
    _wait_matched(pong_pub, PONG)
    times = []
    for _ in range(n):
        got.clear()
        t0 = time.perf_counter()
        ping.put(msg.SerializeToString() if decode else payload)
        got.wait(2)
        times.append(time.perf_counter() - t0)
    for e in (s1, s2, ping, pong_pub):
        e.undeclare()
    return statistics.median(times)


def rtt_typed(a: Bus, b: Bus, n: int) -> float:
    # Two registered reliable keys stand in for ping/pong.
    got = threading.Event()
    pong = b.publisher(topics.ESTOP)
    subs = [b.subscribe(topics.RUN_SUMMARY, lambda m, meta: pong.put(tsc.EStop(reason=m.fields["x"]))),
            a.subscribe(topics.ESTOP, lambda m, meta: got.set())]
    ping = a.publisher(topics.RUN_SUMMARY)
    msg = tsc.RunSummary(fields={"x": "ping"})
    _wait_matched(ping, topics.RUN_SUMMARY)
    _wait_matched(pong, topics.ESTOP)
    times = []
    for _ in range(n):
        got.clear()
        t0 = time.perf_counter()
        ping.put(msg)
        got.wait(2)
        times.append(time.perf_counter() - t0)
    for sub in subs:
        sub.undeclare()
    return statistics.median(times)


def throughput_raw(a: zenoh.Session, b: zenoh.Session, seconds: float, decode: bool) -> float:
    count = [0]

    def on(s):
        if decode:
            tsc.ShelfStatus.FromString(s.payload.to_bytes())
        count[0] += 1

    sub = b.declare_subscriber(FLOOD, on)
    pub = a.declare_publisher(FLOOD, congestion_control=zenoh.CongestionControl.BLOCK,
                              reliability=zenoh.Reliability.RELIABLE)
    msg = tsc.ShelfStatus(frames_good=123456, port="/dev/ttyUSB0")
    payload = msg.SerializeToString()
    _wait_matched(pub, FLOOD)
    t0 = time.perf_counter()
    end = t0 + seconds
    while time.perf_counter() < end:
        for _ in range(200):
            pub.put(msg.SerializeToString() if decode else payload)
    time.sleep(0.3)
    n = count[0]
    sub.undeclare()
    pub.undeclare()
    return n / seconds


def throughput_typed(a: Bus, b: Bus, seconds: float) -> float:
    count = [0]
    sub = b.subscribe(topics.SHELF_STATUS, lambda m, meta: count.__setitem__(0, count[0] + 1))
    pub = a.publisher(topics.SHELF_STATUS)
    msg = tsc.ShelfStatus(frames_good=123456, port="/dev/ttyUSB0")
    _wait_matched(pub, topics.SHELF_STATUS)
    t0 = time.perf_counter()
    end = t0 + seconds
    while time.perf_counter() < end:
        for _ in range(200):
            pub.put(msg)
    time.sleep(0.3)
    sub.undeclare()
    return count[0] / seconds


def main(quick: bool = False) -> dict:
    n = 100 if quick == "smoke" else 500 if quick else 3000
    seconds = 0.5 if quick == "smoke" else 2.0 if quick else 8.0
    rounds = 1 if quick == "smoke" else 3 if quick else 5
    port = free_port()
    # One pair of sessions for every variant, the typed Bus wrapping the same sessions, and the
    # variants interleaved round by round: load from other processes hits them all alike.
    ra, rb = zenoh.open(make_config(port=port)), zenoh.open(make_config(port=port))
    ta, tb = Bus("bench-a", ra), Bus("bench-b", rb)
    acc: dict[str, list[float]] = {}
    for r in range(rounds):
        acc.setdefault("rtt_bytes_us", []).append(rtt_raw(ra, rb, n // rounds, decode=False) * 1e6)
        acc.setdefault("rtt_raw_us", []).append(rtt_raw(ra, rb, n // rounds, decode=True) * 1e6)
        acc.setdefault("rtt_typed_us", []).append(rtt_typed(ta, tb, n // rounds) * 1e6)
        acc.setdefault("throughput_bytes_msgs_s", []).append(throughput_raw(ra, rb, seconds / rounds, decode=False))
        acc.setdefault("throughput_raw_msgs_s", []).append(throughput_raw(ra, rb, seconds / rounds, decode=True))
        acc.setdefault("throughput_typed_msgs_s", []).append(throughput_typed(ta, tb, seconds / rounds))
    ta.close(); tb.close()
    res = {k: statistics.median(v) for k, v in acc.items()}
    res["rtt_ratio_typed_over_raw"] = res["rtt_typed_us"] / res["rtt_raw_us"]
    res["throughput_ratio_typed_over_raw"] = res["throughput_typed_msgs_s"] / res["throughput_raw_msgs_s"]
    res["rtt_ratio_typed_over_bytes"] = res["rtt_typed_us"] / res["rtt_bytes_us"]
    res["throughput_ratio_typed_over_bytes"] = res["throughput_typed_msgs_s"] / res["throughput_bytes_msgs_s"]
    print(f"bus, two sessions on loopback TCP, {n} round trips, {seconds:.0f} s floods:")
    print(f"  RTT median   bytes {res['rtt_bytes_us']:8.1f} us  raw {res['rtt_raw_us']:8.1f} us  "
          f"typed {res['rtt_typed_us']:8.1f} us  typed/raw {res['rtt_ratio_typed_over_raw']:.2f} (target <= 1.2), "
          f"typed/bytes {res['rtt_ratio_typed_over_bytes']:.2f}")
    print(f"  throughput   bytes {res['throughput_bytes_msgs_s']:8.0f} /s  raw {res['throughput_raw_msgs_s']:8.0f} /s  "
          f"typed {res['throughput_typed_msgs_s']:8.0f} /s  typed/raw {res['throughput_ratio_typed_over_raw']:.2f} "
          f"(target >= 0.8), typed/bytes {res['throughput_ratio_typed_over_bytes']:.2f}")
    return {k: round(v, 3) for k, v in res.items()}


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
