"""`python -m services.shelf calibrate --port PATH`: capture the zero pose and write the calibration.

It opens the port itself, so the service must be stopped. The demonstrator stands with the arms
drooping naturally and still; --duration s of frames are averaged per channel (refused if a joint
moved more than --max-motion-deg) and written to <calibration dir>/<shelf id>.json.
"""
from __future__ import annotations

import argparse
import sys

import numpy as np
import serial

from services.bus import setup_logging
from services.shelf.link import capture, why_port_refused
from twin.shelf_model import Calibration, NotStill, ShelfConfig, capture_zero


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=float, default=2.0,
                   help="seconds of still pose to average, by the board's clock (default %(default)s)")
    p.add_argument("--max-motion-deg", type=float, default=1.0,
                   help="refuse if a joint's 0.25 s means spread more than this (default %(default)s)")


def main(args: argparse.Namespace) -> int:
    """0: written; 1: refused (the arm moved, or a worn track); 2: no frames from the port."""
    setup_logging("shelf-calibrate", args.verbose)
    shelf = ShelfConfig.load(args.shelf)
    base = Calibration.load_or_nominal(shelf, args.calibration_dir)
    counts, t = [], []
    try:
        for f in capture(args.port, args.duration, args.rate, args.baud):
            if len(f.values) == shelf.n_channels:
                counts.append(f.values)
                t.append(f.time_us / 1e6)
    except (serial.SerialException, OSError) as e:
        print(f"calibrate: {why_port_refused(args.port, e) or f'cannot read {args.port}: {e}'}", file=sys.stderr)
        return 2
    if not counts:
        print(f"calibrate: no frames from {args.port} in {args.duration} s", file=sys.stderr)
        return 2
    t_arr = np.unwrap(np.array(t), period=2**32 / 1e6)
    try:
        cal = capture_zero(shelf, base, np.array(counts), t_arr, max_motion_deg=args.max_motion_deg)
    except (NotStill, ValueError) as e:
        print(f"calibrate: refused: {e}", file=sys.stderr)
        return 1
    path = cal.save(args.calibration_dir)
    for c in shelf.mapped:
        d = (cal.zero_count[c.channel] - base.zero_count[c.channel]) * abs(base.gain_deg_per_count[c.channel])
        print(f"  {c.name:22s} -> {c.joint:18s} zero {cal.zero_count[c.channel]:8.1f} counts "
              f"({d:+.2f} deg from before, still within {cal.still_spread_deg[c.channel]:.2f} deg)")
    print(f"calibrate: {len(counts)} frames over {t_arr[-1] - t_arr[0]:.2f} s; wrote {path}")
    return 0
