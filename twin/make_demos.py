"""Write the shipped demonstration CSVs in twin/demos/ (run: python -m twin.make_demos).

steer_left_30 / steer_right_30: a human-like wheel turn (0.5 s still, a 4 s minimum-jerk turn of
the wheel, 0.5 s still) turned into joint angles by the grip IK of twin.bhr at every sample, so
the twin following them turns its wheel with the palms on the grips. exp1_arc: the experiment 1
B-spline demonstration without noise (one row per track point).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np

from twin import bhr, planar
from twin.demo import Demo, save_csv
from twin.robot import BHR_JOINTS
from twin.task import DEMO_CSV_DIR
from twin.trajectory import minimum_jerk


def steer_demo(wheel_deg: float, name: str, hold_s: float = 0.5, turn_s: float = 4.0, dt: float = 0.02,
               cfg: bhr.BHRConfig | None = None) -> tuple[Demo, float]:
    """Joint-angle demo turning the wheel to wheel_deg; returns it and the worst l_l + l_r."""
    world = bhr.BHRWorld(cfg)
    t = np.arange(0.0, 2 * hold_s + turn_s + dt / 2, dt)
    wheel = math.radians(wheel_deg) * minimum_jerk((t - hold_s) / turn_s)
    q, rows, worst = np.zeros(6), [], 0.0
    for w in wheel:
        q, resid = bhr.solve_grip_ik(world, float(w), q)
        rows.append(q.copy())
        worst = max(worst, resid)
    return Demo(name, list(BHR_JOINTS), t, np.array(rows), source="ik:twin.bhr",
                metadata={"wheel_deg": str(wheel_deg)}), worst


def main(out_dir: Path) -> None:
    for deg, name in ((30.0, "steer_left_30"), (-30.0, "steer_right_30")):
        demo, worst = steer_demo(deg, name)
        print(f"{save_csv(demo, out_dir / f'{name}.csv')}: {len(demo.t_s)} rows, worst l_l+l_r {worst * 1000:.2f} mm")
    track = planar.make_track(planar.PlanarConfig())
    print(save_csv(planar.track_demo(track, 0.0), out_dir / "exp1_arc.csv"))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=DEMO_CSV_DIR, help="folder for the CSVs (default %(default)s)")
    main(ap.parse_args().out)
