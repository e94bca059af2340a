"""Loop tests to find the ones that fail by chance: `python tests/loop.py -n 20 [--load] TEST...`.

Runs pytest on the given node ids `-n` times in a row and prints a pass count per run and in all.
`--load` keeps a busy-loop process on one core for the whole loop (the issue's "loaded machine").
A timing-sensitive test is trusted only once it passes 20 of 20 here, with and without load.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def main(args: argparse.Namespace) -> int:
    load = subprocess.Popen([sys.executable, "-c", "while True: pass"]) if args.load else None
    failures = 0
    try:
        for k in range(args.n):
            t0 = time.monotonic()
            r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider",
                                *(["-m", args.marker] if args.marker else []), *args.tests],
                               cwd=ROOT, capture_output=True, text=True)
            ok = r.returncode == 0
            failures += not ok
            print(f"run {k + 1}/{args.n}: {'pass' if ok else 'FAIL'} in {time.monotonic() - t0:.1f} s", flush=True)
            if not ok:
                print(r.stdout[-4000:] + r.stderr[-2000:], flush=True)
    finally:
        if load:
            load.kill()
    print(f"{args.n - failures} of {args.n} passed{' (one core busy)' if args.load else ''}")
    return 1 if failures else 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("tests", nargs="+", help="pytest node ids")
    p.add_argument("-n", type=int, default=20, help="runs (default 20)")
    p.add_argument("--load", action="store_true", help="keep one core busy while looping")
    p.add_argument("-m", dest="marker", metavar="MARKEXPR",
                   help="pytest -m (e.g. soak: the suite's addopts deselect those tests otherwise)")
    return p


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
