"""A lab of hosts on one machine: Linux network namespaces joined by veth pairs to one switch.

    with Lab(["shelf-pc", "trainer", "robot", "intruder"]) as lab:
        p = lab.spawn("robot", [sys.executable, "-m", "emulators.drives"])
        lab.cut("trainer")            # the trainer's cable out of the switch (ip link set down)
        lab.mend("trainer")
        lab.shape("trainer", "1mbit")  # tc tbf on the trainer's port

Every host is a namespace with one interface, `eth0`, addressed 10.77.0.<n>/24, whose peer sits in
the switch namespace on a bridge. Nothing is joined to the machine's own namespace, so traffic stays
inside the lab. Names carry this process's pid, so labs of concurrent runs never meet. Leaving the
`with` (or a crash: atexit) kills every process the lab spawned and deletes its namespaces, which
takes their interfaces with them.

Needs root (or CAP_NET_ADMIN + CAP_SYS_ADMIN) and iproute2; `Lab.unavailable()` says why not.
The tests (tests/test_deploy.py) and the deployment bench (bench/bench_deploy.py) use it.
"""
from __future__ import annotations

import atexit
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

SUBNET = "10.77.0"


def _ip(*args: str, ns: str | None = None, check: bool = True) -> subprocess.CompletedProcess:
    cmd = ["ip", *(["-n", ns] if ns else []), *args]
    r = subprocess.run(cmd, capture_output=True, text=True)
    if check and r.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {r.stderr.strip()}")
    return r


class Lab:
    def __init__(self, hosts: list[str], tag: str | None = None):
        self.tag = tag or f"tsc{os.getpid()}"
        self.hosts = list(hosts)
        self.switch = f"{self.tag}-switch"
        self.procs: list[subprocess.Popen] = []
        self._made: list[str] = []

    # ---- where a lab can be made ----------------------------------------------------------
    @staticmethod
    def unavailable() -> str | None:
        """Why no lab can be made here (None: it can)."""
        if sys.platform != "linux":
            return "network namespaces are Linux only"
        if shutil.which("ip") is None:
            return "iproute2's `ip` is not installed"
        if os.geteuid() != 0:
            return "making network namespaces needs root (CAP_NET_ADMIN + CAP_SYS_ADMIN)"
        probe = f"tscprobe{os.getpid()}"
        r = _ip("netns", "add", probe, check=False)
        if r.returncode != 0:
            return f"`ip netns add` fails here: {r.stderr.strip()}"
        _ip("netns", "del", probe, check=False)
        return None

    # ---- names ------------------------------------------------------------------------------
    def ns(self, host: str) -> str:
        return f"{self.tag}-{host}"

    def address(self, host: str) -> str:
        return f"{SUBNET}.{self.hosts.index(host) + 1}"

    def port_of(self, host: str) -> str:
        """The switch-side end of the host's cable (interface names have at most 15 characters)."""
        return f"sw{os.getpid() % 100000}h{self.hosts.index(host)}"

    # ---- life -------------------------------------------------------------------------------
    def __enter__(self) -> "Lab":
        atexit.register(self.close)
        try:
            self._add_ns(self.switch)
            _ip("link", "add", "br0", "type", "bridge", ns=self.switch)
            _ip("link", "set", "br0", "up", ns=self.switch)
            for h in self.hosts:
                ns, port = self.ns(h), self.port_of(h)
                self._add_ns(ns)
                # Made in the host's namespace, the switch end moved out: never in the machine's own.
                _ip("link", "add", "eth0", "type", "veth", "peer", "name", port, ns=ns)
                _ip("link", "set", port, "netns", self.switch, ns=ns)
                _ip("link", "set", port, "master", "br0", ns=self.switch)
                _ip("link", "set", port, "up", ns=self.switch)
                _ip("addr", "add", f"{self.address(h)}/24", "dev", "eth0", ns=ns)
                _ip("link", "set", "eth0", "up", ns=ns)
                _ip("link", "set", "lo", "up", ns=ns)
                # A host's own multicast (its emulated drives' CAN bus, services/canbus.py) stays on
                # the host: routed to loopback, never out on the lab's switch (and not cut with it).
                _ip("link", "set", "lo", "multicast", "on", ns=ns)
                _ip("route", "add", "224.0.0.0/4", "dev", "lo", ns=ns)
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _add_ns(self, ns: str) -> None:
        _ip("netns", "add", ns)
        self._made.append(ns)

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:   # the whole process group: a launcher's services go with it
                    os.killpg(p.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        for p in self.procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                pass
        self.procs.clear()
        for ns in reversed(self._made):
            # A namespace's processes are gone; anything else still inside would keep it, so kill it.
            pids = subprocess.run(["ip", "netns", "pids", ns], capture_output=True, text=True).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
            _ip("netns", "del", ns, check=False)
        self._made.clear()

    # ---- processes ----------------------------------------------------------------------------
    def spawn(self, host: str, argv: list[str], env: dict | None = None, cwd: str | Path | None = None,
              **popen) -> subprocess.Popen:
        """`argv` inside the host's namespace, in a process group of its own (killed with the lab)."""
        popen.setdefault("stdout", subprocess.PIPE)
        popen.setdefault("stderr", subprocess.STDOUT)
        p = subprocess.Popen(["ip", "netns", "exec", self.ns(host), *argv], env=env, cwd=cwd,
                             start_new_session=True, text=True, **popen)
        self.procs.append(p)
        return p

    def run(self, host: str, argv: list[str], timeout: float = 60, **kw) -> subprocess.CompletedProcess:
        return subprocess.run(["ip", "netns", "exec", self.ns(host), *argv], capture_output=True, text=True,
                              timeout=timeout, **kw)

    # ---- faults -------------------------------------------------------------------------------
    def cut(self, host: str) -> float:
        """Pull the host's cable at the switch; returns the moment (time.monotonic())."""
        _ip("link", "set", self.port_of(host), "down", ns=self.switch)
        return time.monotonic()

    def mend(self, host: str) -> float:
        _ip("link", "set", self.port_of(host), "up", ns=self.switch)
        return time.monotonic()

    def shape(self, host: str, rate: str, burst: str = "32kbit", latency: str = "50ms") -> None:
        """Limit what the switch sends the host to `rate` (tc tbf; this kernel has no netem)."""
        _ip("link", "show", self.port_of(host), ns=self.switch)
        subprocess.run(["ip", "netns", "exec", self.switch, "tc", "qdisc", "replace", "dev", self.port_of(host),
                        "root", "tbf", "rate", rate, "burst", burst, "latency", latency], check=True,
                       capture_output=True)

    def namespaces(self) -> list[str]:
        return list(self._made)


def leftovers(tag_prefix: str = "tsc") -> list[str]:
    """Namespaces of labs whose process is gone (a SIGKILLed test): `python -m bench.lab clean`."""
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout.split("\n")
    names = [line.split()[0] for line in out if line.strip()]
    dead = []
    for n in names:
        head = n.split("-")[0]
        if head.startswith(tag_prefix) and head[len(tag_prefix):].isdigit():
            if not Path(f"/proc/{head[len(tag_prefix):]}").exists():
                dead.append(n)
    return dead


if __name__ == "__main__":
    if sys.argv[1:] == ["clean"]:
        for n in leftovers():
            _ip("netns", "del", n, check=False)
            print(f"lab: deleted {n}")
    else:
        why = Lab.unavailable()
        print(f"lab: {why}" if why else "lab: network namespaces can be made here")
        sys.exit(1 if why else 0)


def faketime_env(shift: str) -> dict[str, str]:
    """The environment of a process whose wall clock runs `shift` off ("+0.2": 200 ms ahead, "-10"): the
    pinned libfaketime wheel's bundled library, preloaded; the monotonic clock left alone, as a real host's
    offset would leave it. Python's clock and zenoh's (Rust, through libc) are both shifted."""
    import libfaketime
    lib = Path(libfaketime.__file__).parent / "vendor" / "libfaketime" / "src" / "libfaketime.so.1"
    if not lib.exists():
        raise FileNotFoundError(f"no libfaketime library at {lib} (pip install libfaketime, the dev extra)")
    return {"LD_PRELOAD": str(lib), "FAKETIME": shift, "FAKETIME_DONT_FAKE_MONOTONIC": "1"}
