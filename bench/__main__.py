"""Run the benchmarks: `python -m bench [name ...]` (default: all bench/bench_*.py).

Each module has `main(quick: bool) -> dict` that prints its own table and returns its figures;
this runner runs each in a fresh process (so one's threads and sessions don't skew another's),
and writes all figures to recordings/bench/<stamp>.json.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).parent


def main() -> int:
    names = sorted(p.stem.removeprefix("bench_") for p in HERE.glob("bench_*.py"))
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("names", nargs="*", help=f"which to run (default all: {', '.join(names)})")
    ap.add_argument("--quick", action="store_true", help="short durations, for a smoke check")
    args = ap.parse_args()
    out_dir = HERE.parent / "recordings" / "bench"
    out_dir.mkdir(parents=True, exist_ok=True)
    results, failed = {}, []
    for name in args.names or names:
        out = out_dir / f"{name}.json"
        cmd = [sys.executable, "-c",
               f"import json,sys; from bench.bench_{name} import main; "
               f"r = main(quick={args.quick}); json.dump(r, open({str(out)!r}, 'w'), indent=1)"]
        print(f"\n=== bench {name} ===", flush=True)
        t0 = time.time()
        rc = subprocess.call(cmd)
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


if __name__ == "__main__":
    sys.exit(main())
