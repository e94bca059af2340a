"""Demonstrations captured through the real shelf path, one take per twin.demo_variants motion.

    python -m experiments.shelf_takes --out recordings/demos/variants            # every variant
    python -m experiments.shelf_takes --out DIR --only oracle offset --seed 3
    python -m experiments.shelf_takes --out DIR --only offset=6 pace=0.5           # parameterised variants

Each variant's motion (a CSV of joint angles) is played by the shelf emulator (`--trajectory`: the
board's own model turns it into 12-bit A/D counts, with its sensor noise, vibration and zero
offset) over a real pty to the shelf service (calibration, Kalman filter), and taken with START and
STOP over a real bus on a port of its own, as `make up`'s conductor takes a demonstration. What
comes back is a `.demo.pb` as a person's take would be: measured, filtered, a little late.

Written per variant: <out>/<variant>.csv (the motion played), <out>/<variant>.demo.pb (the take),
and <out>/takes.json: the error (deg) of the motion and of the take against the oracle motion
(twin.demo_variants.demo_error_deg, the way TSC compares them), the samples and the take's length.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import signal
import sys
import tempfile
import time
from pathlib import Path

from schemas.gen import tsc_pb2 as tsc
from services.bus import Bus, free_port, make_config
from services.shelf.take import call
from twin import demo as demo_format
from twin import demo_variants
from twin.demo import save_csv

ROOT = Path(__file__).resolve().parents[1]
LEAD_IN_S = 1.0     # the demonstrator stands still this long after the board starts, before moving
TAIL_S = 0.5        # ... and this long after the motion before STOP



def _start(module: str, args: list[str], port: int, log: Path) -> subprocess.Popen:
    env = dict(os.environ, TSC_ZENOH_PORT=str(port), PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", module, *args], cwd=ROOT, env=env,
                            stdout=open(log, "wb"), stderr=subprocess.STDOUT)


def _wait_for(log: Path, text: str, proc: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if text in log.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise RuntimeError(f"{log.name}: exited {proc.returncode} before {text!r}:\n{log.read_text()[-2000:]}")
        time.sleep(0.05)
    raise RuntimeError(f"{log.name}: no {text!r} within {timeout} s:\n{log.read_text()[-2000:]}")


def capture(motion_csv: Path, name: str, demo_dir: Path, work: Path, seed: int = 0) -> Path:
    """One take of the motion through emulator -> pty -> shelf service, over a bus of its own."""
    port, link = free_port(), work / f"shelf-{name}"
    duration = demo_format.load_csv(motion_csv).duration_s
    emu_log, svc_log = work / f"{name}-emulator.log", work / f"{name}-shelf.log"
    emu = _start("emulators.shelf", ["--link", str(link), "--trajectory", str(motion_csv), "--at-end", "hold",
                                             "--lead-in", str(LEAD_IN_S), "--seed", str(seed)], port, emu_log)
    svc = None
    try:
        _wait_for(emu_log, str(link), emu, 30)
        svc = _start("services.shelf", ["--port", str(link), "--demo-dir", str(demo_dir)], port, svc_log)
        _wait_for(svc_log, "shelf: connected to", svc, 60)
        with Bus.open("bench-shelf-takes", make_config(port)) as bus:
            # The board starts streaming at the service's START (sent on connecting) and the
            # demonstrator stands still for LEAD_IN_S before moving: a take begun now gets the
            # whole motion, with a moment of stillness before it, as a person's take has.
            reply = call(bus, tsc.TakeRequest(command=tsc.TakeRequest.START, name=name), 10.0)
            if not reply.ok:
                raise RuntimeError(f"take {name}: START refused: {reply.message}")
            time.sleep(LEAD_IN_S + duration + TAIL_S)
            reply = call(bus, tsc.TakeRequest(command=tsc.TakeRequest.STOP, name=name), 10.0)
            if not reply.ok:
                raise RuntimeError(f"take {name}: STOP refused: {reply.message}")
            return Path(reply.path)
    finally:
        for p in (svc, emu):
            if p is not None and p.poll() is None:
                p.terminate()
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()


def main(args: argparse.Namespace) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    oracle = demo_variants.oracle()
    try:   # a named variant, or a parameterised one (offset=4, pace=0.5), by its canonical name
        names = [demo_variants.canonical(n) for n in args.only or demo_variants.NAMED]
    except ValueError as e:
        print(f"shelf_takes: {e}", file=sys.stderr)
        return 2
    variants = {n: demo_variants.variant(n) for n in dict.fromkeys(names)}
    report = {}
    with tempfile.TemporaryDirectory(prefix="tsc-takes-") as tmp:
        for name in variants:
            motion = save_csv(variants[name], out / f"{name}.csv")
            # the shelf service names takes [A-Za-z0-9_.-]: offset=4 is taken as offset_4, and filed as offset=4
            taken = capture(motion, name.replace("=", "_"), Path(tmp) / "demos", Path(tmp), args.seed)
            take = demo_format.load(taken)
            path = take.save(out / f"{name}{demo_format.SUFFIX}")
            report[name] = {"motion_error_deg": demo_variants.demo_error_deg(variants[name], oracle),
                            "take_error_deg": demo_variants.demo_error_deg(take, oracle),
                            "imperfection": variants[name].metadata.get("imperfection", ""),
                            "samples": len(take.t_s), "take_s": take.duration_s, "demo": str(path)}
            r = report[name]
            print(f"shelf_takes: {name}: {r['samples']} samples over {r['take_s']:.1f} s, {r['take_error_deg']:.2f} deg "
                  f"from the oracle (the motion alone {r['motion_error_deg']:.2f}) -> {path}", flush=True)
    # takes.json keeps the variants taken into this folder before (compare takes only the missing ones)
    earlier = json.loads((out / "takes.json").read_text()) if (out / "takes.json").exists() else {}
    (out / "takes.json").write_text(json.dumps({**earlier, **report}, indent=1))
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m experiments.shelf_takes", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / "recordings" / "demos" / "variants"),
                    help="folder for the motions, takes and takes.json (default %(default)s)")
    ap.add_argument("--only", nargs="+", metavar="VARIANT",
                    help="these variants only, named or parameterised (offset=D, pace=S; default: every named one)")
    ap.add_argument("--seed", type=int, default=0, help="the emulator's seed: its noise and offsets (default 0)")
    return ap


if __name__ == "__main__":
    # SIGTERM (kill, a CI timeout) unwinds like Ctrl-C, so the shelf takes' emulator and shelf service
    # are stopped by their finally instead of outliving this process
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    sys.exit(main(build_parser().parse_args()))
