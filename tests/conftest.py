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

# `make test` runs the suite in two phases: first these modules two at a time (pytest-xdist, one per
# core, a module on one worker), then every other module alone, one test after another. Here only
# what no neighbour can make fail: computation and training, lock-step services, smoke runs that
# assert no speed. Whatever asserts timing (a drive cycle, a watchdog, a viewer shedding, a
# real-time replay, a whole `make up`) or holds a fixed resource (netns, Ray) stays off the list,
# and a new module is off it until someone has looped it beside a busy neighbour. The list cuts
# the ~6 min these modules take alone to ~3.5 (BENCHMARKS.md: the suite).
PARALLEL_MODULES = {
    "test_bench",                # --smoke runs: each figure finite, no speed asserted
    "test_compare", "test_learner_experiments", "test_learner_ddpg", "test_learner_td3_sac",
    "test_learner_device", "test_algorithms", "test_from_demo", "test_tsc", "test_vec_bhr", "test_protocol",
    "test_demo_variants", "test_twin", "test_house", "test_shelf_protocol",
    "test_deploy",               # what is not soak here reads a file; the namespace lab is in make soak
    "test_sim", "test_learner_service", "test_learner_remote",   # lock-step: waits, never times
    "test_docs",                 # reads markdown files, starts nothing
    "test_teach",                # plays takes in MuJoCo, in process
    "test_multitask",            # --smoke: its takes' shelf emulator and service each on a free_port of their own
    "test_skills",               # a lab's services on a fresh port; waits on facts (plays, lines), never times
    "test_evaluation", "test_rlpd", "test_sensitivity", "test_results",   # in-process MuJoCo and files only
    "test_approval",             # the plan gate on protobufs with a test clock: no process, no wall time
    "test_firmware",             # host gcc and the parser; QEMU's timing judged by its usual step, passed loaded
    "test_clock",                # loopback sessions on a fresh port, its margins 10x what it measured: 11 of 11 at load 8-9
    # Doors, rules and signatures wait on facts (a refusal said, a counter, frames that did not move),
    # never on a time: 4 of 4 two at a time beside a busy loop and an experiment sweep (load 5-7).
    "test_security", "test_signing", "test_forgery", "test_doors",
}


@pytest.hookimpl(tryfirst=True)     # before `-m` selects: the marker must be on the items by then
def pytest_collection_modifyitems(config, items):
    for item in items:
        if item.module.__name__ in PARALLEL_MODULES:
            item.add_marker(pytest.mark.parallel)


def straight_and_loaded(cfg, trainer, checkpoint):
    """The resume tests' two runs: `trainer(cfg)` run straight through cfg.episodes, and a fresh
    `trainer(cfg)` loaded from the checkpoint of a run one episode shorter, not yet run (the caller
    runs it, after any check of the loaded state). Returns (straight, loaded)."""
    straight = trainer(cfg)
    straight.run()
    trainer(cfg.replace(episodes=cfg.episodes - 1)).run(checkpoint=checkpoint)
    loaded = trainer(cfg)
    loaded.load(checkpoint)
    assert (loaded.episode == cfg.episodes - 1).all(), loaded.episode
    return straight, loaded


def faketime_env(shift: str) -> dict[str, str]:
    """bench.lab.faketime_env, or the test skipped where the library is missing."""
    from bench.lab import faketime_env as env
    try:
        return env(shift)
    except FileNotFoundError as e:
        pytest.skip(str(e))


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


def assert_report_regenerates(ref: Path, tmp_path: Path, module: list[str]) -> None:
    """A reference run committed under recordings/reference/: its report.md is exactly what `python -m
    MODULE --report-only` writes from the rest of the run directory, and it carries no checkpoint (what a
    user compares against without rerunning must be small, and must be what the code reports)."""
    import shutil
    out = tmp_path / ref.name
    shutil.copytree(ref, out, ignore=shutil.ignore_patterns("report.md"))
    p = subprocess.run([sys.executable, "-m", *module, "--report-only", "--out", str(out)], cwd=ROOT,
                       env=dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg"),
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert (out / "report.md").read_text() == (ref / "report.md").read_text(), f"{ref}: report.md is stale"
    assert not list(ref.rglob("*.pt")), f"{ref} holds a checkpoint"


@pytest.fixture
def zenoh_port() -> int:
    return free_port()


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A deployment's CA with every identity (site/), and another CA's learner and sim (foreign/)."""
    from services import security
    base = tmp_path_factory.mktemp("pki")
    security.make_certs(base / "site")
    security.make_certs(base / "foreign", ["learner", "sim"], ca_name="another CA")
    return base


@pytest.fixture
def bus(zenoh_port):
    b = Bus.open("test", make_config(port=zenoh_port))
    yield b
    b.close()


class ServiceProcess:
    """A service started as a real process (`python -m services.X ...`) on the test's port."""

    def __init__(self, module: str, args: list[str], port: int, log_path: Path, env: dict | None = None,
                 prefix: tuple[str, ...] = ()):
        """`prefix` runs it under another command, e.g. `ip netns exec NS` (bench/lab.py)."""
        self.module, self.log_path = module, log_path
        full_env = dict(os.environ, TSC_ZENOH_PORT=str(port), PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1",
                        MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
        full_env.update(env or {})
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen([*prefix, sys.executable, "-m", module, *args], cwd=ROOT, env=full_env,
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
                self.proc.send_signal(signal.SIGUSR2)   # every thread's stack into its log (services/bus.py)
                time.sleep(1.0)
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


@pytest.fixture
def start_drives(start_service):
    """The emulated drives as a process of their own, as real drives are, on the bus of this test's
    port (services/canbus.py: udp_multicast, the port from TSC_ZENOH_PORT, as the actuator's
    default): start_drives(*args) -> ServiceProcess, once they are listening."""
    def start(*args: str, env: dict | None = None) -> ServiceProcess:
        p = start_service("emulators.drives", *args, env=env)
        p.wait_for_output("CiA 402 drives (nodes", timeout=60)
        return p
    return start


import threading  # noqa: E402  (for LaunchRun, appended below the original fixtures)


class LaunchRun:
    """`python -m services.launch MODE ...` as a real process tree, its output read as it comes.

    Each line is kept with the monotonic time it arrived, so a test can ask when something was
    said. honcho starts every service in a session of its own, so killing the launcher's process
    group alone would leave them running: a watcher thread remembers every descendant it has
    seen, and `kill()` ends them all (the launch fixture does so after any failure).
    """

    def __init__(self, mode: str, args: list[str], port: int, cwd: Path = ROOT, env: dict | None = None,
                 prefix: tuple[str, ...] = ()):
        """`prefix` runs it under another command, e.g. `ip netns exec NS` (bench/lab.py)."""
        import psutil
        self._psutil = psutil
        full_env = dict(os.environ, PYTHONPATH=str(ROOT), TSC_ZENOH_PORT=str(port),
                        MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
        full_env.update(env or {})
        self.proc = subprocess.Popen([*prefix, sys.executable, "-m", "services.launch", mode, "--zenoh-port", str(port),
                                      *args],
                                     cwd=cwd, env=full_env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                     text=True, start_new_session=True)
        self.lines: list[tuple[float, str]] = []
        self.seen: dict[int, "psutil.Process"] = {}
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self._watcher = threading.Thread(target=self._watch, daemon=True)
        self._watcher.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append((time.monotonic(), line))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def _watch(self) -> None:
        try:
            root = self._psutil.Process(self.proc.pid)
        except self._psutil.NoSuchProcess:
            return
        while self.proc.poll() is None:
            try:
                for child in root.children(recursive=True):
                    self.seen.setdefault(child.pid, child)
            except self._psutil.NoSuchProcess:
                return
            time.sleep(0.1)

    @property
    def log(self) -> str:
        with self._cond:
            return "".join(line for _, line in self.lines)

    def wait_for(self, text: str, timeout: float) -> float:
        """Block until a line containing `text` has arrived; return when it did."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for t, line in self.lines:
                    if text in line:
                        return t
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._reader.is_alive()):
                    raise AssertionError(f"launcher did not print {text!r} within {timeout} s "
                                         f"(rc={self.proc.poll()}):\n{self.log[-4000:]}")
                self._cond.wait(min(left, 0.2))

    def interrupt(self) -> float:
        """What a terminal's Ctrl-C does: SIGINT to the launcher's whole process group."""
        os.killpg(self.proc.pid, signal.SIGINT)
        return time.monotonic()

    def wait(self, timeout: float) -> int:
        """The launcher's exit code; the output is read to its end."""
        rc = self.proc.wait(timeout)
        self._reader.join(10)
        return rc

    def leftovers(self) -> list[str]:
        """Descendants of the launcher still running (after it exited, there must be none)."""
        alive = []
        for p in self.seen.values():
            try:
                if p.is_running() and p.status() != self._psutil.STATUS_ZOMBIE:
                    alive.append(f"{p.pid} {' '.join(p.cmdline())[:120]}")
            except self._psutil.NoSuchProcess:
                pass
        return alive

    def kill(self) -> None:
        """SIGKILL the launcher's group and every service it started; wait for them."""
        try:
            os.killpg(self.proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        procs = list(self.seen.values())
        for p in procs:
            try:
                p.kill()
            except self._psutil.NoSuchProcess:
                pass
        self._psutil.wait_procs(procs, timeout=10)
        self.proc.wait(10)


@pytest.fixture
def launch(zenoh_port):
    """launch("record", "--out-dir", d) -> LaunchRun on the test's port; whatever is left is killed."""
    runs: list[LaunchRun] = []

    def start(mode: str, *args: str, env: dict | None = None) -> LaunchRun:
        run = LaunchRun(mode, list(args), zenoh_port, env=env)
        runs.append(run)
        return run

    yield start
    for run in runs:
        run.kill()
