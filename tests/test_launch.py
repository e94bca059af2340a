"""The launcher: the service set starts, records, and stops cleanly on Ctrl-C."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from services.replay.recording import scan

ROOT = Path(__file__).resolve().parent.parent


def test_record_set_stops_cleanly_on_ctrl_c(tmp_path, zenoh_port):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "services.launch", "record", "--out-dir", str(tmp_path),
                             "--zenoh-port", str(zenoh_port)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    lines = []
    deadline = time.time() + 30
    while time.time() < deadline:
        line = proc.stdout.readline()
        lines.append(line)
        if "recorder: recording" in line:
            break
    assert any("recorder: recording" in l for l in lines), "".join(lines)
    assert any(l.split("|")[0].strip().endswith("recorder") for l in lines if "|" in l), "no name prefix"
    time.sleep(1.5)
    t0 = time.time()
    os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole group
    out, _ = proc.communicate(timeout=15)
    assert time.time() - t0 < 5.0
    assert proc.returncode == 0, "".join(lines) + out
    files = list(tmp_path.glob("*.mcap"))
    assert len(files) == 1
    stats = scan(files[0])
    assert stats.complete and stats.channels.get("tsc/recorder/status", 0) >= 1


def test_launcher_reports_a_dead_service(tmp_path, zenoh_port):
    """A service that dies on its own makes the launcher exit non-zero and name it."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "services.launch", "record", "--out-dir", str(tmp_path),
                             "--zenoh-port", str(zenoh_port)], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    pid = None
    deadline = time.time() + 30
    while time.time() < deadline and pid is None:
        line = proc.stdout.readline()
        if "recorder started (pid=" in line:
            pid = int(line.split("pid=")[1].split(")")[0])
    assert pid
    time.sleep(1.0)
    os.kill(pid, signal.SIGKILL)
    out, _ = proc.communicate(timeout=15)
    assert proc.returncode != 0
    assert "recorder exited with code -9" in out
