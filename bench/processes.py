"""Service processes for the benches: start one on a port, wait for a line it prints, stop them."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def spawn(args: list[str], port: int) -> subprocess.Popen:
    """`python ARGS` from the repository root, meeting the others on `port` (TSC_ZENOH_PORT)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT), TSC_ZENOH_PORT=str(port), PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, *args], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def wait_line(proc: subprocess.Popen, text: str, timeout: float = 90.0) -> None:
    """Until `proc` prints a line containing `text` (RuntimeError after `timeout` s or if it exits).
    Its output is read to the end from then on, on a thread of its own, so its pipe never fills."""
    found = threading.Event()

    def read():
        for line in proc.stdout:
            if text in line:
                found.set()
        found.set()

    threading.Thread(target=read, daemon=True).start()
    if not found.wait(timeout) or proc.poll() is not None:
        raise RuntimeError(f"{proc.args} did not print {text!r} within {timeout:g} s")


def stop(*procs: subprocess.Popen, sig: int = signal.SIGTERM, timeout: float = 15.0) -> None:
    """Signal them all, then wait for each (killed after `timeout` s)."""
    for p in procs:
        p.send_signal(sig)
    for p in procs:
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
