"""Run the benchmarks: `python -m bench [name ...]` (default: all bench/bench_*.py).

Each module has `main(quick: bool) -> dict` that prints its own table and returns its figures;
this runner runs each in a fresh process (so one's threads and sessions don't skew another's),
and writes all figures to recordings/bench/<stamp>.json (or --out-dir).

    python -m bench                  # every bench, full durations (make bench)
    python -m bench --quick sim bus  # short durations: figures to glance at
    python -m bench --smoke          # shortest: each bench runs and returns its figures (tests/test_bench.py)

A module's main gets quick=False, True or "smoke" and picks its durations and counts by it.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from twin.paths import RECORDINGS_DIR

HERE = Path(__file__).parent


def bench_names() -> list[str]:
    return sorted(p.stem.removeprefix("bench_") for p in HERE.glob("bench_*.py"))


def main(args: argparse.Namespace) -> int:
    names = bench_names()
    unknown = sorted(set(args.names) - set(names))
    if unknown:
        print(f"unknown bench {', '.join(unknown)} (known: {', '.join(names)})", file=sys.stderr)
        return 2
    out_dir = Path(args.out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    level = "smoke" if args.smoke else args.quick
    results, failed = {}, []
    for name in args.names or names:
        out = out_dir / f"{name}.json"
        out.unlink(missing_ok=True)   # a failed run must not leave the previous run's figures behind
        cmd = [sys.executable, "-c",
               f"import json,sys; from bench.bench_{name} import main; "
               f"r = main(quick={level!r}); json.dump(r, open({str(out)!r}, 'w'), indent=1)"]
        print(f"\n=== bench {name} ===", flush=True)
        t0 = time.time()
        rc = subprocess.call(cmd, cwd=HERE.parent)
        if rc != 0:
            failed.append(name)
            continue
        results[name] = json.loads(out.read_text())
        print(f"--- {name}: {time.time() - t0:.1f} s", flush=True)
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    (out_dir / f"all-{stamp}.json").write_text(json.dumps(results, indent=1))
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("names", nargs="*", help=f"which to run (default all: {', '.join(bench_names())})")
    ap.add_argument("--quick", action="store_true", help="short durations (figures to glance at)")
    ap.add_argument("--smoke", action="store_true",
                    help="shortest durations: only that each bench runs and returns its figures (the test suite)")
    ap.add_argument("--out-dir", default=str(RECORDINGS_DIR / "bench"),
                    help="where <name>.json and all-<stamp>.json go (default %(default)s)")
    return ap


if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
