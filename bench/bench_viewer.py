"""Viewer ingest: messages/s it draws without falling behind, and its CPU share live.

Figures (all from one process and one run):
- offline capacity: msg/s of decode + draw + column flush into a real .rrd file sink, over a
  synthetic `make up` stream (every registered topic at its registered rate), as a ratio to
  protobuf decoding alone (the floor any consumer pays) and to the rate `make up` offers;
- recorded (full run only): the same on a real `make up` recording, `BENCH_VIEWER_MCAP` or the
  newest recordings/*.mcap, as a ratio to that recording's own real-time message rate;
- live: the viewer as its own process listening to the bus while that stream is published at
  1x real time: its CPU share of one core and of the machine's cores, the lag and the drops it
  reports on tsc/viewer/status, against the same viewer idle (baseline).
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
from services.bus import free_port as _free_port

ROOT = Path(__file__).resolve().parent.parent


def offered_rate_hz() -> float:
    """What `make up` offers: the sum of the registered rates of the streams it runs."""
    from schemas import topics
    return sum(t.rate_hz or 0.0 for t in topics.TOPICS if t.key != topics.VIEWER_STATUS)


def offline(seconds: float, tmp: Path) -> dict:
    import rerun as rr

    from schemas import topics
    from services.bus import Meta
    from services.viewer.geometry import Kinematics
    from services.viewer.recording import TwinRecording
    from bench.synthetic import Run, write_model

    run = Run(seconds=seconds)
    msgs = [(key, msg.SerializeToString(), Meta(key, i, stamp, stamp)) for i, (key, msg, stamp) in enumerate(run.messages())]
    t0 = time.perf_counter()
    for key, payload, _ in msgs:
        topics.topic(key).msg.FromString(payload)
    decode_s = time.perf_counter() - t0

    rr.init("bench_viewer", spawn=False)
    rr.set_log_time_enabled(False)
    rr.set_log_tick_enabled(False)
    rr.save(str(tmp / "bench.rrd"))
    rec = TwinRecording([Kinematics.load(write_model(tmp / "model.xml"))])
    import pandas  # noqa: F401  rerun imports it lazily at the first box drawn: a one-time start-up cost, not ingest
    t0 = time.perf_counter()
    for i, (key, payload, meta) in enumerate(msgs):
        rec.ingest(key, payload, meta)
        if i % 5000 == 4999:
            rec.flush()
    rec.flush()
    draw_s = time.perf_counter() - t0
    rr.disconnect()
    n = len(msgs)
    return {"messages": n, "decode_msg_s": n / decode_s, "viewer_msg_s": n / draw_s,
            "rejected": sum(rec.rejected.values()), "rrd_mb": (tmp / "bench.rrd").stat().st_size / 1e6}


def recorded(path: Path, tmp: Path) -> dict:
    """Offline ingest of a real `make up` recording (the recorder's MCAP), in this process."""
    import rerun as rr

    from services.viewer.geometry import load_models
    from services.viewer.recording import TwinRecording
    from twin.recording import ReadStats, read_messages

    rr.init("bench_viewer_recorded", spawn=False)
    rr.set_log_time_enabled(False)
    rr.set_log_tick_enabled(False)
    rr.save(str(tmp / "recorded.rrd"))
    rec = TwinRecording(load_models("auto"))
    source = ReadStats(str(path))
    t0, c0 = time.perf_counter(), time.process_time()
    for i, m in enumerate(read_messages(path, source)):
        rec.ingest_recorded(m)
        if i % 5000 == 4999:
            rec.flush()
    rec.flush()
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    rr.disconnect()
    first, last = rec.first_wall_ns or 0, rec.last_wall_ns
    return {"path": str(path), "messages": source.messages, "duration_s": (last - first) / 1e9,
            "msg_s_wall": source.messages / wall, "msg_s_cpu": source.messages / max(cpu, 1e-9),
            "rejected": sum(rec.rejected.values())}


def newest_recording() -> Path | None:
    """BENCH_VIEWER_MCAP, else the newest recordings/*.mcap (what `make up` writes), else None."""
    if os.environ.get("BENCH_VIEWER_MCAP"):
        return Path(os.environ["BENCH_VIEWER_MCAP"])
    from twin.recording import RECORDINGS_DIR
    found = sorted(RECORDINGS_DIR.glob("*.mcap"), key=lambda p: p.stat().st_mtime)
    return found[-1] if found else None


def live(seconds: float, tmp: Path, extra_args: tuple[str, ...] = ()) -> dict:
    from schemas import topics
    from services.bus import Bus, make_config
    from bench.synthetic import Run, write_model

    port = _free_port()
    env = dict(os.environ, PYTHONPATH=str(ROOT), TSC_ZENOH_PORT=str(port), XDG_CONFIG_HOME=str(tmp / "cfg"),
               XDG_DATA_HOME=str(tmp / "data"))
    model = write_model(tmp / "model.xml")
    log = open(tmp / "viewer.log", "wb")
    proc = subprocess.Popen([sys.executable, "-m", "services.viewer", "--save", str(tmp / "live.rrd"),
                             "--model", str(model), *extra_args], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    ps = psutil.Process(proc.pid)
    statuses = []
    try:
        with Bus.open("bench", make_config(port=port)) as bus:
            bus.subscribe(topics.VIEWER_STATUS, lambda msg, meta: statuses.append(msg))
            deadline = time.monotonic() + 60
            while b"listening" not in (tmp / "viewer.log").read_bytes():
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise RuntimeError((tmp / "viewer.log").read_text(errors="replace"))
                time.sleep(0.05)
            time.sleep(1.0)
            # Baseline: the same viewer, idle (status heartbeat, flush loop).
            c0, t0 = ps.cpu_times(), time.perf_counter()
            time.sleep(2.0)
            c1, t1 = ps.cpu_times(), time.perf_counter()
            idle = (c1.user + c1.system - c0.user - c0.system) / (t1 - t0)
            run = Run(seconds=seconds)
            pubs, start_stamp, n = {}, None, 0
            c0, t0 = ps.cpu_times(), time.perf_counter()
            for key, msg, stamp in run.messages():
                start_stamp = stamp if start_stamp is None else start_stamp
                delay = (stamp - start_stamp) / 1e9 - (time.perf_counter() - t0)
                if delay > 0:
                    time.sleep(delay)
                if key not in pubs:
                    pubs[key] = bus.publisher(key)
                pubs[key].put(msg, stamp_ns=stamp)
                n += 1
            time.sleep(1.5)  # one more status after the stream
            c1, t1 = ps.cpu_times(), time.perf_counter()
            busy = (c1.user + c1.system - c0.user - c0.system) / (t1 - t0)
            offered = n / seconds
    finally:
        t_stop = time.perf_counter()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise RuntimeError("viewer did not stop on SIGINT:\n" + (tmp / "viewer.log").read_text(errors="replace")[-4000:])
        stop_s = time.perf_counter() - t_stop
        log.close()
    last = statuses[-1] if statuses else None
    lag = float(last.message.rsplit("lag ", 1)[1].split(" ")[0]) if last else float("nan")
    return {"published": n, "offered_msg_s": offered, "cpu_core_share": busy, "cpu_idle_core_share": idle,
            "received": int(last.counters["received"]) if last else 0,
            "dropped": int(last.counters["dropped"]) if last else -1,
            "backlog": int(last.counters["backlog"]) if last else -1, "lag_ms": lag, "stop_s": stop_s,
            "exit_code": proc.returncode}


def main(quick: bool) -> dict:
    seconds = 1.0 if quick == "smoke" else 3.0 if quick else 10.0
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        env_home = {"XDG_CONFIG_HOME": str(tmp / "cfg"), "XDG_DATA_HOME": str(tmp / "data")}
        os.environ.update(env_home)
        subprocess.run([str(Path(sys.executable).with_name("rerun")), "analytics", "disable"], capture_output=True)
        off = offline(seconds, tmp)
        real_path = None if quick else newest_recording()
        real = recorded(real_path, tmp) if real_path else None
        on = live(seconds, tmp)
    need = offered_rate_hz()
    cores = psutil.cpu_count() or 1
    rows = [
        ("offline: protobuf decode only (baseline)", f"{off['decode_msg_s']:,.0f} msg/s", "1.00"),
        ("offline: viewer decode + draw + .rrd", f"{off['viewer_msg_s']:,.0f} msg/s",
         f"{off['viewer_msg_s'] / off['decode_msg_s']:.3f} of decode"),
        ("make up's streams at full rate", f"{need:,.0f} msg/s", f"viewer capacity = {off['viewer_msg_s'] / need:.1f}x"),
        ("live: idle viewer CPU", f"{100 * on['cpu_idle_core_share']:.1f} % of a core", ""),
        ("live: viewer CPU at 1x make-up rate", f"{100 * on['cpu_core_share']:.1f} % of a core "
         f"({100 * on['cpu_core_share'] / cores:.1f} % of {cores} cores)", ""),
        ("live: CPU per message (offline = 1.00)", f"{1e6 * on['cpu_core_share'] / on['offered_msg_s']:.0f} us",
         f"{on['cpu_core_share'] / on['offered_msg_s'] * off['viewer_msg_s']:.2f}"),
        ("live: offered / received", f"{on['offered_msg_s']:,.0f} msg/s, {on['received']}/{on['published']} msgs",
         f"{on['received'] / max(on['published'], 1):.3f}"),
        ("live: dropped (behind), backlog, lag", f"{on['dropped']}, {on['backlog']}, {on['lag_ms']:.1f} ms", ""),
        ("live: SIGINT to exit (code)", f"{on['stop_s']:.2f} s ({on['exit_code']})", ""),
    ]
    if real:
        rate = real["messages"] / max(real["duration_s"], 1e-9)
        rows.insert(3, ("offline: a real make-up recording", f"{real['msg_s_cpu']:,.0f} msg/s of CPU "
                        f"({real['messages']} msgs over {real['duration_s']:.0f} s)",
                        f"{real['msg_s_cpu'] / rate:.1f}x its real-time rate"))
    w = max(len(r[0]) for r in rows)
    print(f"viewer ingest ({seconds:g} s synthetic make-up stream, {off['messages']} messages)")
    for name, value, ratio in rows:
        print(f"  {name:<{w}}  {value:<40}  {ratio}")
    return {"seconds": seconds, "offered_rate_hz": need, **{f"offline_{k}": v for k, v in off.items()},
            **{f"live_{k}": v for k, v in on.items()}, "cores": cores,
            **({f"recorded_{k}": v for k, v in real.items()} if real else {})}


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
