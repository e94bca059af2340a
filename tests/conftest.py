"""Shared fixtures: a fresh Zenoh port per test, a bus on it, and real service processes."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from services.bus import Bus, free_port, make_config  # noqa: E402


def wait_until(predicate, timeout: float = 20.0, what: str = "condition", interval: float = 0.02):
    """Poll `predicate()` until it is truthy and return its value; fail naming `what` after `timeout` s.

    Tests wait on an observable fact (a first sample, a counter, liveliness), never on a guessed sleep.
    """
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


def wait_matched(publisher, timeout: float = 20.0) -> None:
    """Wait until a subscriber matches a TypedPublisher (instead of a 'let the peers meet' sleep)."""
    assert publisher.wait_matched(timeout), f"no subscriber matched {publisher.key} within {timeout} s"


@pytest.fixture
def zenoh_port() -> int:
    return free_port()


@pytest.fixture
def bus(zenoh_port):
    b = Bus.open("test", make_config(port=zenoh_port))
    yield b
    b.close()


class ServiceProcess:
    """A service started as a real process (`python -m services.X ...`) on the test's port."""

    def __init__(self, module: str, args: list[str], port: int, log_path: Path, env: dict | None = None):
        self.module, self.log_path = module, log_path
        full_env = dict(os.environ, TSC_ZENOH_PORT=str(port), PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1",
                        MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
        full_env.update(env or {})
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen([sys.executable, "-m", module, *args], cwd=ROOT, env=full_env,
                                     stdout=self._log, stderr=subprocess.STDOUT)

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def wait_for_output(self, text: str, timeout: float = 20.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            out = self.output()
            if text in out:
                return out
            if self.proc.poll() is not None:
                raise AssertionError(f"{self.module} exited with {self.proc.returncode} before printing "
                                     f"{text!r}:\n{out[-3000:]}")
            time.sleep(0.05)
        raise AssertionError(f"{self.module} did not print {text!r} within {timeout} s:\n{self.output()[-3000:]}")

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


@pytest.fixture
def start_service(zenoh_port, tmp_path):
    """start_service("services.recorder", "--out", str(path)) -> ServiceProcess; all stopped at teardown."""
    started: list[ServiceProcess] = []

    def start(module: str, *args: str, env: dict | None = None) -> ServiceProcess:
        log = tmp_path / f"{module.replace('.', '_')}-{len(started)}.log"
        p = ServiceProcess(module, list(args), zenoh_port, log, env)
        started.append(p)
        return p

    yield start
    for p in reversed(started):
        p.stop()
