"""Service processes for the benches: start one on a port, wait for a line it prints, stop them; and
Ray nodes as processes of their own (RayNode: the cluster bench and tests/test_cluster.py)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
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


RAY = Path(sys.executable).with_name("ray")


class RayNode:
    """`ray start --block` as a process of its own session, 1 CPU: its raylet, agents and workers are
    its descendants, so kill() ends this node, and only this node (never `ray stop`, which would end
    every Ray process on the machine). Its temp dir must be short: Ray's socket paths fit 107 bytes."""

    # Every port this process has handed to a Ray node: free_port() may give back a port it gave a
    # moment ago (released, not yet bound), and Ray refuses two components on one port (CI saw
    # the gcs and the dashboard agent both on 36303).
    _taken: set = set()

    @classmethod
    def port(cls) -> int:
        from services.bus import free_port
        while (p := free_port()) in cls._taken:
            pass
        cls._taken.add(p)
        return p

    def __init__(self, name: str, tmp: Path, *args: str):
        self.name, self.log_path = name, Path(tmp) / f"{name}.log"
        self._log = open(self.log_path, "wb")
        env = dict(os.environ, PYTHONPATH=str(ROOT), RAY_USAGE_STATS_ENABLED="0")
        self.proc = subprocess.Popen(
            [str(RAY), "start", *args, "--node-ip-address", "127.0.0.1", "--num-cpus", "1",
             "--object-store-memory", str(100 * 1024 * 1024), "--temp-dir", str(Path(tmp) / name),
             "--dashboard-agent-listen-port", str(self.port()), "--disable-usage-stats", "--block"],
            cwd=ROOT, env=env, stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)

    @classmethod
    def head(cls, tmp: Path, port: int) -> "RayNode":
        """The head on `port` (take it from RayNode.port(), so no other component of ours gets it)."""
        cls._taken.add(port)
        return cls("head", tmp, "--head", "--port", str(port), "--include-dashboard=false",
                   "--dashboard-port", str(cls.port()), "--ray-client-server-port", str(cls.port()))

    @classmethod
    def worker(cls, name: str, tmp: Path, port: int) -> "RayNode":
        return cls(name, tmp, "--address", f"127.0.0.1:{port}")

    @staticmethod
    def temp_dir() -> Path:
        return Path(tempfile.mkdtemp(prefix="tscray-", dir="/tmp"))

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_started(self, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while "Ray runtime started" not in self.log():
            if self.proc.poll() is not None:
                raise AssertionError(f"ray start ({self.name}) exited {self.proc.returncode}:\n{self.log()[-3000:]}")
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout} s waiting for the Ray {self.name} node")
            time.sleep(0.2)

    def kill(self) -> list:
        """SIGKILL the node's whole tree (what losing the machine looks like); returns what was killed."""
        import psutil
        try:
            procs = [psutil.Process(self.proc.pid), *psutil.Process(self.proc.pid).children(recursive=True)]
        except psutil.NoSuchProcess:
            procs = []
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        for p in procs:
            try:
                p.kill()
            except psutil.NoSuchProcess:
                pass
        psutil.wait_procs(procs, timeout=15)
        self.proc.wait(15)
        self._log.close()
        return procs


def alive_process(p) -> bool:
    """A psutil.Process still running (a zombie is not)."""
    import psutil
    try:
        return p.is_running() and p.status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False
