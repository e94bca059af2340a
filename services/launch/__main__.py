"""Launcher: start the service set, prefix each process's log lines, stop them all together.

    python -m services.launch up        # the whole run, emulated hardware unless told otherwise
    python -m services.launch mirror    # live synchro-control: shelf -> twin -> drives, until Ctrl-C
    python -m services.launch record    # just the recorder

Process supervision is honcho's (a Python Foreman): every process gets a coloured name prefix;
when one exits, the others get SIGTERM, then SIGKILL after KILL_WAIT seconds. In `up`, the
conductor is the process that exits when the run is done, so its clean exit ends the set.
A process that dies on its own with a non-zero code makes the launcher exit non-zero and say which.

Hardware is a variable away: SHELF_PORT=/dev/ttyUSB0 (else the shelf emulator on a pty),
CAN=socketcan:can0 (else emulated CiA 402 drives in a process of their own, emulators/drives.py,
on this run's udp_multicast bus). FOXGLOVE=1 (or --foxglove [PORT]) adds the live Foxglove bridge
to `up` and `mirror`: ws://localhost:8765.

The drives' 4 ms cycle comes first on a small machine: the learner and the viewer run niced
(+NICE_BATCH); the actuator's cycle thread and the emulated drives run SCHED_FIFO, with memory
locked, where this user may ask for it; a bare loop at the same priority measures what the machine
gives any 4 ms loop, for the run's summary to set beside the cycle's figures.
"""
from __future__ import annotations

import argparse
import importlib.util
import os
import re
import shlex
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import honcho.manager
import honcho.process

from schemas import topics
from services import canbus, security
from services.launch import deploy
from twin.paths import RECORDINGS_DIR

ROOT = Path(__file__).resolve().parents[2]
# Ctrl-C must stop everything within 5 s (issue acceptance): SIGTERM, then SIGKILL after 4 s.
honcho.manager.KILL_WAIT = 4
# Batch work (training, drawing) yields to the drives' cycle: nice +10 gives a nice-0 process about
# 10x its share of a contended core (CFS weights 1024 vs 110). Raising niceness needs no privilege.
NICE_BATCH = 10
# SCHED_FIFO priority of the actuator's cycle thread (and of the emulated drives) when permitted:
# above every normal process, below the kernel's own threaded IRQs (50) so the CAN interface's
# interrupts still get through.
RT_PRIORITY = 40

_EOL = re.compile(rb"\r\n|\r|\n")


def split_lines(buf: bytes) -> tuple[list[bytes], bytes]:
    """The complete lines in `buf` and the unfinished rest.

    A line ends at \\n, \\r\\n or a lone \\r: a progress bar redrawn in place (tqdm into a pipe
    writes "\\r" + bar and no newline) is a line each time it is drawn. The empty piece before a
    redraw's \\r is no line; a \\r at the very end waits for the next byte (it may be half a \\r\\n).
    """
    lines, start = [], 0
    for m in _EOL.finditer(buf):
        if m.group() == b"\r" and m.end() == len(buf):
            break
        piece = buf[start:m.start()]
        if piece or m.group() != b"\r":
            lines.append(piece)
        start = m.end()
    return lines, buf[start:]


class Process(honcho.process.Process):
    """honcho's Process, but it passes on each line as it is written, a carriage return ending one.

    honcho reads with readline(), which waits for a newline: the learner's progress bar, redrawn
    with \\r, reached `make up`'s output only when training ended, all at once.
    """

    def run(self, events=None, ignore_signals=False):
        self._events = events
        self._child = self._child_ctor(self.cmd, env=self.env, cwd=self.cwd)
        self._send_message({"pid": self._child.pid}, type="start")
        if ignore_signals:  # as honcho's: this helper ends when its child does
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
        fd, rest = self._child.stdout.fileno(), b""
        shown = False   # the last read ended with a redraw, passed on at once
        while chunk := os.read(fd, 65536):   # returns what is there, without waiting for a newline
            buf = rest + chunk
            lines, rest = split_lines(buf)
            if shown and lines and lines[0] == b"":
                lines = lines[1:]   # the newline that ends a redraw already shown is no blank line
            shown = False
            if rest and buf[:len(buf) - len(rest)].endswith(b"\r") and not rest.endswith(b"\r"):
                # A redraw ("\r" + bar, flushed in one write): shown now, not when the next one begins.
                lines, rest, shown = lines + [rest], b"", True
            if not self.quiet:
                for line in lines:
                    self._send_message(line + b"\n")
        if rest.strip(b"\r") and not self.quiet:
            self._send_message(rest.rstrip(b"\r") + b"\n")
        self._child.stdout.close()
        self._child.wait()
        self._send_message({"returncode": self._child.returncode}, type="stop")


class Manager(honcho.manager.Manager):
    """honcho's Manager, safe against a Ctrl-C at any moment of start-up.

    A terminal's Ctrl-C goes to the whole process group. honcho forks one helper per service
    that ignores SIGINT only once its service is spawned, and a service still importing or
    opening its Zenoh session dies of it untidily (a KeyboardInterrupt inside zenoh.open aborts
    the process). So helpers and services start with SIGINT ignored, and only this process
    acts on it: it sends each service SIGTERM, which every service handles from its first line
    on (the default action until its handler is installed). A SIGTERM for a service whose pid
    honcho has not heard of yet is sent once the pid arrives.
    """

    def __init__(self, printer=None):
        super().__init__(printer)
        self._process_ctor = Process
        self.niced: set[str] = set()   # services started under nice(1): un-niced when stopped

    def _start(self):
        handler = signal.signal(signal.SIGINT, signal.SIG_IGN)   # inherited through fork and exec
        try:
            super()._start()
        finally:
            signal.signal(signal.SIGINT, handler)

    def _killall(self, force=False):
        """honcho's, except that a service whose pid has not arrived yet is stopped once it does."""
        signame = "SIGKILL" if force else "SIGTERM"
        for name, p in self._processes.items():
            if "returncode" in p:
                continue
            if p.get("pid") is None:
                p["stop_on_start"] = signame
            else:
                self._send(name, p, signame)

    def _system_print(self, data):
        super()._system_print(data)
        # honcho prints "<name> started (pid=N)" right after it learns a pid: the moment to
        # deliver a stop that came before it.
        for name, p in self._processes.items():
            if p.get("pid") is not None and "stop_on_start" in p:
                self._send(name, p, p.pop("stop_on_start"), " (stopped during start-up)")

    def _send(self, name: str, p: dict, signame: str, why: str = "") -> None:
        if signame == "SIGKILL":
            if p.get("killed"):
                return           # honcho's loop asks again every 0.1 s until the stop arrives: once is enough
            p["killed"] = True   # by us, after KILL_WAIT: named as such in the failure
        if name in self.niced:
            # Stopping is everyone's business now (5 s for the whole set): a niced viewer saving its
            # .rrd on a loaded machine would otherwise miss its own stop timeout.
            unnice(p["pid"])
        super()._system_print(f"sending {signame} to {name} (pid {p['pid']}){why}\n")
        (self._procmgr.kill if signame == "SIGKILL" else self._procmgr.terminate)(p["pid"])


def unnice(pid: int) -> None:
    """Niceness 0 for every thread of a process (Linux keeps one per thread), where permitted:
    lowering niceness needs CAP_SYS_NICE or an RLIMIT_NICE; without, the process stays niced."""
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
    except OSError:
        return
    for tid in tids:
        try:
            os.setpriority(os.PRIO_PROCESS, tid, 0)
        except OSError:
            pass


@dataclass
class Proc:
    name: str                  # honcho's line prefix
    module: str
    args: list[str]
    nice: int = 0              # added niceness (batch work: NICE_BATCH)

    stands_in_for: str = ""    # stand-in hardware (emulators/): the service whose host it runs on

    @property
    def service(self) -> str:
        """The registry's name for it (a producer/consumer in schemas/topics.py): its package; for
        stand-in hardware, the service it stands in front of (it runs where that one does)."""
        return self.stands_in_for or self.module.split(".")[1]

    def exists(self) -> bool:
        return importlib.util.find_spec(self.module) is not None

    def command(self) -> str:
        # exec: honcho runs commands through /bin/sh; without it, signals would hit the shell only.
        # nice(1) sets the niceness and execs python, so the service keeps the pid honcho signals,
        # and every thread it starts (torch's, zenoh's) inherits the niceness.
        argv = [sys.executable, "-u", "-m", self.module, *self.args]
        if self.nice:
            argv = ["nice", "-n", str(self.nice), *argv]
        return "exec " + shlex.join(argv)


def fifo_permitted() -> bool:
    """Whether this user may put a thread under SCHED_FIFO (root, CAP_SYS_NICE or RLIMIT_RTPRIO).

    Asked of the kernel itself, in a throwaway child: capabilities in a container and rlimits
    make anything short of trying a guess.
    """
    pid = os.fork()
    if pid == 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            os._exit(0)
        except BaseException:
            os._exit(1)
    return os.waitpid(pid, 0)[1] == 0


# The modes the conductor runs: up (one take, one plan, the summary) and lab (the same, then it stays up).
CONDUCTED = ("up", "lab")


def service_set(mode: str, args: argparse.Namespace, stamp: str, signed: bool = False) -> list[Proc]:
    """signed: the deployment has a CA, so the twin signs its verdicts and the actuator checks them."""
    rec_dir = Path(args.out_dir)
    mcap = rec_dir / f"{stamp}.mcap"
    rec_args = ["--out", str(mcap)]
    if mode in CONDUCTED:   # the gate as the actuator's status names it (services/actuator/approval.py label)
        gate = "off (--no-twin)" if args.no_twin else "twin, signed" if signed else "twin"
        rec_args += ["--meta", f"plan_gate={gate}"]
    procs = [Proc("recorder", "services.recorder", rec_args)]
    if mode == "record":
        return procs
    # What the access control refuses, visible (with TLS; without, it says there is nothing to audit).
    procs.append(Proc("audit", "services.audit", []))
    shelf_port = args.shelf_port or f"/tmp/tsc-shelf-{args.zenoh_port}"
    if not args.shelf_port:
        # The demonstrator stands still for 2.5 s, turns the wheel (twin/demos/steer_left_30.csv), then
        # holds the pose: the conductor's take, begun as soon as the shelf connects, gets all of it.
        procs.append(Proc("shelf-emu", "emulators.shelf", ["--link", shelf_port, "--seed", str(args.seed),
                                                            "--lead-in", "2.5", "--at-end", "hold"],
                          stands_in_for="shelf"))
    procs.append(Proc("shelf", "services.shelf", ["--port", shelf_port, "--demo-dir", str(rec_dir / "demos")]))
    # Mirror: the twin forwards every shelf pose that passes it (200 Hz); its 3D (tf, task) at 50 Hz.
    # Up: nothing follows the twin's joints (the drives play the approved plan), so the view's 8 Hz.
    procs.append(Proc("sim", "services.sim", ["--publish-hz", "50"] if mode == "mirror" else ["--mirror-hz", "8"]))
    rt = ["--rt-priority", str(args.rt_priority)] if args.rt_priority > 0 else []
    can_spec = args.can or canbus.emulated_spec(args.zenoh_port)
    if not args.can and mode_has_actuator(mode):
        # As real drives are: another process, on a bus of this run's own (its port), at the cycle's priority.
        procs.append(Proc("drives-emu", "emulators.drives", ["--can", can_spec, *rt], stands_in_for="actuator"))
    act_args = ["--can", can_spec, "--bare-loop", *rt]
    if mode == "mirror":
        act_args += ["--mode", "mirror"]
    if args.no_twin:
        act_args += ["--no-twin"]
    if mode in CONDUCTED:
        # Not --once: a service that exits ends the whole set; the conductor decides when we're done.
        learner_args = ["--plan-dir", str(rec_dir / "plans"), "--run-dir", str(rec_dir / "runs" / f"up-{stamp}"),
                        "--skills", str(rec_dir / "skills")]
        if args.budget:   # else the learner's own default (services/learner), named once there
            learner_args += ["--budget-steps", str(args.budget)]
        if args.plan_from:
            learner_args += ["--plan-from", args.plan_from]
        procs.append(Proc("learner", "services.learner", learner_args, nice=args.nice))
    procs.append(Proc("actuator", "services.actuator", act_args))
    if not args.no_viewer:
        procs.append(Proc("viewer", "services.viewer", ["--save", str(rec_dir / f"{stamp}.rrd")], nice=args.nice))
    if args.foxglove:   # optional (topics.OPTIONAL): only when asked; its port, else the bridge's own default
        # niced as the viewer is: it takes every stream too, and the drives' cycle comes first
        procs.append(Proc("foxglove", "services.foxglove", [] if args.foxglove == "on" else ["--ws-port", args.foxglove],
                          nice=args.nice))
    if mode in CONDUCTED:
        procs.append(Proc("conductor", "services.launch.conductor",
                          ["--mcap", str(mcap), "--rrd", "" if args.no_viewer else str(rec_dir / f"{stamp}.rrd"),
                           "--take-duration", str(args.take_duration), "--up-timeout", str(args.up_timeout),
                           "--train-timeout", str(args.train_timeout)] + (["--lab"] if mode == "lab" else [])))
    return procs


def registry_disagreements(procs: list[Proc]) -> list[str]:
    """How a service set and the topic registry disagree (empty: they agree).

    Every service the registry names as a producer, consumer or queryable server/client must be
    started, and every started service must be one the registry knows ("any" is anyone), an optional
    one (topics.OPTIONAL) included.
    """
    named = set(topics.services_named())
    started = {p.service for p in procs}
    out = [f"the registry names {s!r}, which the launcher does not start" for s in sorted(named - started)]
    out += [f"the launcher starts {s!r}, which the registry does not name"
            for s in sorted(started - named - set(topics.OPTIONAL))]
    return out


def host_share(procs: list[Proc], args: argparse.Namespace, deployment: deploy.Deployment) -> list[Proc]:
    """The processes of one host of a deployment. A host without the conductor follows the run's
    summary instead, so every host's `make up` ends with the run."""
    host = deployment.host(args.host)
    share = [p for p in procs if p.service in host.services]
    if args.mode in CONDUCTED and deploy.CONDUCTOR not in host.services:
        share.append(Proc("follow", "services.launch.conductor", ["--follow"]))
    return share


def bus_env(args: argparse.Namespace, deployment: deploy.Deployment | None) -> dict[str, str]:
    """What every service's bus reads: the port, and with a deployment or --tls, addresses and identity."""
    if deployment:
        return deployment.env(args.host)
    env = {"TSC_ZENOH_PORT": str(args.zenoh_port)}
    if args.tls:
        tls = Path(args.tls).resolve()
        if not (tls / "ca.pem").exists():   # a single host's own CA, made once and reused
            security.make_certs(tls)
            print(f"launch: made a CA and an identity per service in {tls}", flush=True)
        env["TSC_TLS_DIR"] = str(tls)
    return env


def main(args: argparse.Namespace) -> int:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    deployment = None
    if args.hosts:
        try:
            deployment = deploy.load(args.hosts)
            deployment.host(args.host or "")
        except deploy.DeploymentError as e:
            print(f"launch: {e}", file=sys.stderr, flush=True)
            return 2
    if args.rt_priority > 0 and mode_has_actuator(args.mode) and not fifo_permitted():
        print(f"launch: SCHED_FIFO not permitted for this user (needs root, CAP_SYS_NICE or an RLIMIT_RTPRIO "
              f">= {args.rt_priority}); the actuator's cycle runs at normal priority, learner and viewer niced "
              f"+{args.nice}", flush=True)
        args.rt_priority = 0
    if deployment:
        # An optional service runs where the deployment file puts it (FOXGLOVE then only picks the port),
        # and listens on that host's address, as every service there does.
        here = deployment.host(args.host)
        if "foxglove" in here.services and not args.foxglove:
            args.foxglove = "on"
        elif args.foxglove and not any("foxglove" in h.services for h in deployment.hosts.values()):
            print(f"launch: FOXGLOVE is set, but no host of {deployment.path} runs foxglove: name it in one "
                  f"host's services", flush=True)
    procs = service_set(args.mode, args, stamp, signed=bool(deployment.tls if deployment else args.tls))
    if deployment:
        procs = host_share(procs, args, deployment)
        for p in procs:
            if p.service == "foxglove":
                p.args += ["--ws-host", here.address]
        if not procs:
            print(f"launch: host {args.host} runs nothing in {args.mode} mode", flush=True)
            return 0
        print(f"launch: host {args.host} of {deployment.path}: {', '.join(p.name for p in procs)} "
              f"({'mutual TLS' if deployment.tls else 'plain TCP'}, meeting on {', '.join(deployment.endpoints())})",
              flush=True)
    missing = [p for p in procs if not p.exists()]
    procs = [p for p in procs if p.exists()]
    for p in missing:
        print(f"launch: {p.name} ({p.module}) is not built yet; starting without it", flush=True)
    env = dict(os.environ, **bus_env(args, deployment), PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1",
               MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    env.pop("BUDGET", None)   # the budget reaches the learner as a flag, or not at all (its own default)
    Path(args.out_dir).mkdir(parents=True, exist_ok=True)
    manager = Manager()
    for p in procs:
        manager.add_process(p.name, p.command(), env=env, cwd=str(ROOT))
        if p.nice:
            manager.niced.add(p.name)
    manager.loop()
    # honcho keeps the first exit code only; look at every process to say who failed.
    # (Manager has no public accessor for per-process return codes.)
    codes = {name: info.get("returncode") for name, info in manager._processes.items()}
    clean = {0, -15, 143, -2, 130}   # exited, or stopped by our SIGTERM / the user's Ctrl-C
    # SIGKILLed by us KILL_WAIT s after its SIGTERM: the 5 s promise held, but the service failed to
    # stop on its own (a viewer that had to be killed has not saved its .rrd): a failure, named as such.
    late = sorted(n for n, info in manager._processes.items() if info.get("killed") and codes[n] == -9)
    failed = {n: c for n, c in codes.items() if c not in clean}
    if failed:
        print("launch: FAILED: " + ", ".join(
            f"{n} did not stop within {honcho.manager.KILL_WAIT} s of SIGTERM and was killed" if n in late
            else f"{n} exited with code {c}" for n, c in failed.items()), file=sys.stderr, flush=True)
        return 1
    if args.mode in CONDUCTED and "conductor" in codes and codes["conductor"] != 0:
        print("launch: the run was interrupted before it finished", file=sys.stderr)
        return 130 if manager.returncode == 130 else 1
    print("launch: all processes stopped cleanly", flush=True)
    return 0


def mode_has_actuator(mode: str) -> bool:
    return mode in (*CONDUCTED, "mirror")


def foxglove_setting(text: str) -> str:
    """FOXGLOVE / --foxglove: "" (off: unset, 0, no, off), "on" (1, yes, on, true: the bridge's own
    default port) or a port number."""
    value = text.strip().lower()
    if value in ("", "0", "no", "off", "false"):
        return ""
    if value in ("1", "yes", "on", "true"):
        return "on"
    if value.isdigit() and 0 < int(value) < 65536:
        return value
    raise argparse.ArgumentTypeError(f"FOXGLOVE / --foxglove {text!r}: 1 (the default port, 8765) or a port number")


def _env_int(name: str) -> int | None:
    text = os.environ.get(name, "").strip()   # make passes BUDGET="" when the user set none
    return int(text) if text else None


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m services.launch", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=["up", "lab", "mirror", "record"],
                    help="which service set to run (lab: up, staying up as a lab session until Ctrl-C)")
    ap.add_argument("--shelf-port", default=os.environ.get("SHELF_PORT", ""),
                    help="serial port of a real shelf (env SHELF_PORT); empty: start the emulator")
    ap.add_argument("--can", default=os.environ.get("CAN", ""),
                    help="the drives' CAN bus, e.g. socketcan:can0 (env CAN; services/canbus.py); empty: emulated "
                         "drives (python -m emulators.drives) on this run's own udp_multicast bus")
    ap.add_argument("--budget", type=int, default=_env_int("BUDGET"),
                    help="learner training budget in env steps per agent (env BUDGET); unset: the learner's "
                         "default (python -m services.learner --help)")
    ap.add_argument("--plan-from", choices=("policy", "take"), default=os.environ.get("PLAN_FROM") or None,
                    help="what the learner makes a take's plan from (env PLAN_FROM): policy, by training (its "
                         "default), or take: the take itself played open loop, no training (a motion now)")
    ap.add_argument("--take-duration", type=float, default=float(os.environ.get("TAKE_DURATION") or 8.0),
                    help="seconds of demonstration to capture (env TAKE_DURATION, default %(default)s)")
    ap.add_argument("--up-timeout", type=float, default=90.0,
                    help="seconds the conductor waits for every service to come up (default %(default)s)")
    ap.add_argument("--train-timeout", type=float, default=1800.0,
                    help="seconds the conductor waits for the learner's plan (default %(default)s)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the emulated demonstrator")
    ap.add_argument("--no-viewer", action="store_true", help="don't start the Rerun viewer")
    ap.add_argument("--foxglove", nargs="?", const="on", type=foxglove_setting, metavar="PORT",
                    default=os.environ.get("FOXGLOVE", ""),
                    help="also start the live Foxglove bridge (services/foxglove; up and mirror) on ws://localhost:PORT "
                         "(default: the bridge's, 8765); env FOXGLOVE=1 or FOXGLOVE=PORT (make up FOXGLOVE=1)")
    ap.add_argument("--no-twin", action="store_true", default=bool(os.environ.get("NO_TWIN")),
                    help="the drives play the learner's plan without the twin's approval (env NO_TWIN=1; shown "
                         "in the summary and the recording's metadata)")
    ap.add_argument("--nice", type=int, default=NICE_BATCH,
                    help="niceness added to the learner and viewer, so the drives' cycle comes first "
                         "(default %(default)s; 0: none)")
    ap.add_argument("--rt-priority", type=int, default=RT_PRIORITY, metavar="N",
                    help="SCHED_FIFO priority of the actuator's cycle thread and the emulated drives where permitted "
                         "(root or CAP_SYS_NICE; else normal priority, said at start), default %(default)s; 0: never")
    ap.add_argument("--out-dir", default=str(RECORDINGS_DIR), help="where the MCAP and .rrd go")
    ap.add_argument("--zenoh-port", type=int, default=int(os.environ.get("TSC_ZENOH_PORT", 7447)),
                    help="loopback port the services meet on (env TSC_ZENOH_PORT)")
    ap.add_argument("--tls", metavar="DIR", default=os.environ.get("TLS_DIR") or None,
                    help="mutual TLS and the registry's access control on one host: every service's identity "
                         "from DIR, made there first if DIR has no CA (env TLS_DIR; make up TLS=DIR)")
    ap.add_argument("--hosts", metavar="FILE.json5", default=os.environ.get("HOSTS") or None,
                    help="a deployment file: run this host's share of the set (env HOSTS; see "
                         "python -m services.launch.deploy --help)")
    ap.add_argument("--host", default=os.environ.get("HOST") or None,
                    help="which host of --hosts this is (env HOST)")
    return ap


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
