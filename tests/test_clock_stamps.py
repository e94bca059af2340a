"""Stamps from a shifted clock, on one machine: what the recorder writes and what `tsc echo --meta`
says of a publisher whose wall clock runs 200 ms ahead (libfaketime), once it has measured itself
against the reference (services/clock.py). Without the correction both are off by the shift.

The mirror watchdog and the approval's age under a shifted host are the namespace lab's
(tests/test_clocks_lab.py); this is the recorder's times (log_time: received, publish_time: the
publisher's stamp) and the console's latency, which compare two processes' clocks the same way.
"""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from conftest import ROOT, faketime_env, wait_until
from schemas import topics
from schemas.gen import tsc_pb2 as tsc
from twin.recording import read_messages

pytestmark = pytest.mark.timeout(180)

SHIFT_MS = 200.0
MEASURED = {"TSC_CLOCK_SYNC": "on"}   # on loopback nothing is measured unless asked: one clock


def test_a_shifted_publisher_is_recorded_and_echoed_in_bus_time(start_service, tmp_path, zenoh_port, bus):
    statuses: list[tsc.ClockOffset] = []
    bus.subscribe(topics.clock_key("tsc"), lambda m, _: statuses.append(m))
    ref = start_service("services.launch.clock", "serve", env=MEASURED)
    ref.wait_for_output("clock: the reference clock", 60)
    mcap = tmp_path / "run.mcap"
    rec = start_service("services.recorder", "--out", str(mcap), env=MEASURED)
    rec.wait_for_output("recorder: recording", 60)
    # `tsc pub` under a clock 200 ms ahead: its stamps are bus time once it has measured itself
    pub = start_service("services.tsc", "pub", topics.LEARNER_STEP, '{"globalStep": 7}', "--rate", "50", "--count", "0",
                        env={**MEASURED, **faketime_env(f"+{SHIFT_MS / 1000:g}")})
    wait_until(lambda: any(st.state == "measured" for st in statuses), 30, "the shifted publisher measuring its clock")
    echo = subprocess.run([sys.executable, "-m", "services.tsc", "echo", topics.LEARNER_STEP, "--meta", "-n", "20",
                           "--zenoh-port", str(zenoh_port)], cwd=ROOT, capture_output=True, text=True, timeout=60,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})   # unshifted: its wall clock is the reference's
    assert echo.returncode == 0, echo.stdout + echo.stderr
    latencies = [float(line.split("latency ")[1].split()[0]) for line in echo.stdout.splitlines() if "latency " in line]
    assert len(latencies) >= 10, echo.stdout
    assert pub.stop() == 0 and rec.stop() == 0 and ref.stop() == 0

    measured_at = None   # the log time of the publisher's first measured status: its stamps are bus time after it
    offsets, lags = [], []
    for m in read_messages(mcap):
        if m.key == topics.clock_key("tsc"):
            st = tsc.ClockOffset.FromString(m.data)
            if st.state == "measured":
                offsets.append(st.offset_ns / 1e6)
                measured_at = measured_at or m.log_time
        elif m.key == topics.LEARNER_STEP and measured_at is not None and m.log_time > measured_at:
            lags.append((m.log_time - m.publish_time) / 1e6)   # received minus stamped: the way there
    assert offsets, "the recording has no measured tsc/clock/offset/tsc"
    # the recording shows the offset: the reference minus the shifted clock, -200 ms
    assert all(abs(o + SHIFT_MS) < 5.0 for o in offsets), offsets
    assert len(lags) >= 20, lags
    lags.sort()
    median = lags[len(lags) // 2]
    # corrected, the way from publisher to recorder is a loopback hop (ms), not the 200 ms shift
    assert abs(median) < 20.0, f"recorded publish/receive lag {median:.1f} ms (median of {len(lags)})"
    latencies.sort()
    assert abs(latencies[len(latencies) // 2]) < 20.0, f"tsc echo --meta latency {latencies}"
    print(f"shifted +{SHIFT_MS:g} ms: measured offset {offsets[-1]:+.3f} ms; recorded lag median {median:.2f} ms, "
          f"echo latency median {latencies[len(latencies) // 2]:.2f} ms")
