"""Generate Python code from schemas/proto/*.proto (`make schemas`).

The generated modules are committed so the services run without protoc; a test
regenerates them into a temp dir and fails if they differ (stale generated code).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import grpc_tools
from grpc_tools import protoc

PROTO_DIR = Path(__file__).parent / "proto"
GEN_DIR = Path(__file__).parent / "gen"


def generate(out_dir: Path) -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    protos = sorted(PROTO_DIR.glob("*.proto"))
    include = Path(grpc_tools.__file__).parent / "_proto"  # google/protobuf/*.proto
    args = ["protoc", f"-I{PROTO_DIR}", f"-I{include}", f"--python_out={out_dir}", f"--pyi_out={out_dir}"]
    rc = protoc.main(args + [str(p) for p in protos])
    if rc != 0:
        raise SystemExit(f"protoc failed with exit code {rc}")
    return sorted(out_dir.glob("*_pb2.py*"))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=GEN_DIR, help="output folder (default: schemas/gen)")
    args = ap.parse_args(argv)
    for path in generate(args.out):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
