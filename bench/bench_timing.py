"""Plan timing (issue #31, point 5): the learner's uniform stretch (twin.trajectory.stretch_for_limits)
against toppra's time-optimal retiming (twin.trajectory.time_optimal_for_limits), on the plans the
learner committed under recordings/ (each a 25 s, 201-point plan at 0.125 s, as published).

Each plan is retimed twice as it is and twice played 4x faster (t / 4: what a quicker planner would
send, and what the drives can't follow): by the uniform stretch, by toppra never faster than the
plan's own tempo anywhere ("toppra <=1x", the retiming keep_drive_limits could use), and by toppra
free to speed up where the path asks little ("toppra", up to MAX_SPEEDUP). For each: the duration,
the worst velocity and acceleration over their limits of the set-points resampled at the drives'
4 ms cycle (twin.trajectory.limit_ratios, as the gate checks them), the time the retiming took,
and whether the twin's gate (twin.plan_verifier.PlanVerifier, the sim's) approves the result.

    python -m bench.bench_timing [--plans N]
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from schemas.gen import tsc_pb2 as tsc
from twin import robot_config
from twin.bhr import BHRConfig
from twin.plan_check import ValidPlan, plan_digest, validate_plan
from twin.plan_verifier import PlanVerifier
from twin.task import load_task
from twin.trajectory import limit_ratios, resample, stretch_for_limits, time_optimal_for_limits

ROOT = Path(__file__).resolve().parent.parent
SPEEDS = (1.0, 4.0)   # as published, and played 4x faster
METHODS = ("uniform", "toppra <=1x", "toppra")


def committed_plans() -> list[tuple[str, tsc.Trajectory]]:
    """(path, plan) of every plan the learner wrote under recordings/, one of each content."""
    out, seen = [], set()
    for f in sorted((ROOT / "recordings").rglob("*plan.pb")):
        traj = tsc.Trajectory()
        traj.ParseFromString(f.read_bytes())
        d = plan_digest(traj)
        if d not in seen:
            seen.add(d)
            out.append((str(f.relative_to(ROOT)), traj))
    return out


def with_times(traj: tsc.Trajectory, t_s: np.ndarray) -> tsc.Trajectory:
    """A copy of `traj` with its points at t_s (period_s scaled as its duration, as keep_drive_limits does)."""
    out = tsc.Trajectory()
    out.CopyFrom(traj)
    out.period_s = traj.period_s * float(t_s[-1]) / traj.points[-1].t_s
    for p, t in zip(out.points, t_s):
        p.t_s = float(t)
    return out


def retime(method: str, plan: ValidPlan, robot: robot_config.RobotConfig) -> np.ndarray:
    base = np.zeros(len(robot.joint_names))
    args = (plan, base, robot.cycle_s, robot.vmax, robot.amax)
    if method == "uniform":
        return plan.t_s * stretch_for_limits(*args)
    return time_optimal_for_limits(*args, max_speedup=1.0 if method == "toppra <=1x" else None).t_s


def bench_timing(n_plans: int | None = None) -> list[dict]:
    robot = robot_config.load()
    verifier = PlanVerifier(robot, load_task("steer_left_30"), BHRConfig())   # a skill plan brings its own task
    rows = []
    for path, traj in committed_plans()[:n_plans]:
        for speed in SPEEDS:
            fast = with_times(traj, np.array([p.t_s for p in traj.points]) / speed)
            plan = validate_plan(fast, robot.joint_names)
            row = {"plan": path, "speed": speed, "in_s": float(plan.t_s[-1])}
            for m in METHODS:
                t0 = time.perf_counter()
                t_s = retime(m, plan, robot)
                took = time.perf_counter() - t0
                out = with_times(fast, t_s)
                sp = resample(validate_plan(out, robot.joint_names), np.zeros(6), robot.cycle_s)
                rv, ra = limit_ratios(sp, robot.cycle_s, robot.vmax, robot.amax)
                v = verifier.verify(out).verdict
                assert np.array_equal([list(p.positions_rad) for p in out.points],
                                      [list(p.positions_rad) for p in fast.points]), "a retiming moved a point"
                row[m] = {"s": float(t_s[-1]), "v": float(rv.max()), "a": float(ra.max()), "ms": took * 1e3,
                          "approved": bool(v.approved), "reasons": list(v.reasons)}
            rows.append(row)
            print(line(row), flush=True)
    return rows


def line(row: dict) -> str:
    name = row["plan"].removeprefix("recordings/").removeprefix("reference/").removesuffix(".plan.pb")
    cells = [name.removesuffix("/plan.pb").replace("/skills/", "/"), f"{row['speed']:g}x", f"{row['in_s']:.2f}"]
    u = row["uniform"]["s"]
    for m in METHODS:
        r = row[m]
        cells += [f"{r['s']:.2f}", f"{r['s'] / u:.2f}", f"{r['v']:.2f}/{r['a']:.2f}", f"{r['ms']:.0f}",
                  "yes" if r["approved"] else "NO"]
    return "| " + " | ".join(cells) + " |"


HEADER = ("| plan | tempo | in s | " + " | ".join(f"{m} s | /uniform | v/a of limit | ms | gate" for m in METHODS)
          + " |\n|" + "---|" * (3 + 5 * len(METHODS)))


def summary(rows: list[dict]) -> str:
    out = []
    for speed in SPEEDS:
        rs = [r for r in rows if r["speed"] == speed]
        cells = [f"{speed:g}x, {len(rs)} plans"]
        for m in METHODS:
            ratio = np.array([r[m]["s"] / r["uniform"]["s"] for r in rs])
            ms = np.array([r[m]["ms"] for r in rs])
            ok = sum(r[m]["approved"] for r in rs)
            cells.append(f"{m}: {np.mean([r[m]['s'] for r in rs]):.2f} s mean, x{ratio.min():.2f}-{ratio.max():.2f} "
                         f"of uniform, worst v/a {max(r[m]['v'] for r in rs):.2f}/{max(r[m]['a'] for r in rs):.2f}, "
                         f"{np.median(ms):.0f} ms median, gate {ok}/{len(rs)}")
        out.append("; ".join(cells))
    return "\n".join(out)


def figures(rows: list[dict]) -> dict:
    """Per tempo and method: mean duration, its ratio to the uniform stretch (mean), the worst
    velocity/acceleration share of the limits, median retiming ms, plans the gate approved."""
    out = {}
    for speed in SPEEDS:
        rs = [r for r in rows if r["speed"] == speed]
        out[f"{speed:g}x"] = {m: {"mean_s": float(np.mean([r[m]["s"] for r in rs])),
                                  "over_uniform_mean": float(np.mean([r[m]["s"] / r["uniform"]["s"] for r in rs])),
                                  "v_worst": max(r[m]["v"] for r in rs), "a_worst": max(r[m]["a"] for r in rs),
                                  "ms_median": float(np.median([r[m]["ms"] for r in rs])),
                                  "approved": sum(r[m]["approved"] for r in rs), "plans": len(rs)}
                              for m in METHODS}
    return out


def main(quick: bool | str = False) -> dict:
    """For `python -m bench`: every committed plan (quick: 6, smoke: 1)."""
    n = {False: None, True: 6, "smoke": 1}[quick]
    print(HEADER, flush=True)
    rows = bench_timing(n)
    print()
    print(summary(rows))
    return figures(rows)


def cli() -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_timing", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--plans", type=int, default=None, help="only the first N committed plans")
    args = ap.parse_args()
    print(HEADER, flush=True)
    rows = bench_timing(args.plans)
    print()
    print(summary(rows))
    for r in rows:
        for m in METHODS:
            if not r[m]["approved"]:
                print(f"{r['plan']} {r['speed']:g}x {m}: {'; '.join(r[m]['reasons'])[:300]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(cli())
