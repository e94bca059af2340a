"""Every benchmark still runs: `python -m bench --smoke NAME` returns its figures, each finite.

Speed is never asserted here (BENCHMARKS.md records it, measured with `make bench`); this only
catches a bench that no longer runs, or returns a figure that is missing, None or NaN. --smoke is
the shortest level (each bench's own smoke durations and counts), a few seconds per bench.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from bench.__main__ import bench_names
from bench.lab import Lab

ROOT = Path(__file__).resolve().parent.parent

# The figures BENCHMARKS.md reports from each bench (a bench may return more).
FIGURES = {
    "algos": {"budget_steps", "reference_return", "ddpg", "td3", "sac", "update_cost"},
    "actuator": {"bare", "actuator", "ratio", "frames_sent", "frames_received", "target_median_err_under_50us",
                 "target_late_share_within_1_5x"},
    "deploy": {"rtt_tcp_us", "rtt_tls_us", "rtt_ratio_tls_over_tcp", "throughput_tcp_msgs_s", "throughput_tls_msgs_s",
               "throughput_ratio_tls_over_tcp", "rejoin_s", "rejoin_cut_s", "rejoin_cuts_dropped",
               "tls_refused_forbidden_puts"},
    "foxglove": {"rates", "max_forwarded_msgs_per_s_under_one_core", "cpu_ratio_vs_bare_subscriber"},
    "skills": {"perform_to_first_setpoint_ms_median", "direct_to_first_setpoint_ms_median", "verify_ms_median",
               "perform_over_direct"},
    "gate": {"verify", "signing", "audit", "first_setpoint"},   # its mirror latency needs a whole `make mirror` run: not in --smoke
    "cluster": {"best_s", "groups", "ray_overhead_s", "speedup_2_nodes_over_1", "speedup_2_nodes_over_local"},
    "clock": {"accuracy", "bus_cost", "cpu"},   # per shift: measured - injected offset; bytes/s and CPU of measuring
    "bus": {"rtt_raw_us", "rtt_typed_us", "throughput_raw_msgs_s", "throughput_typed_msgs_s",
            "rtt_ratio_typed_over_raw", "throughput_ratio_typed_over_raw"},
    "learner": {"update", "agent_steps_per_s", "batched_speedup", "vec_agent_steps_per_s", "vec_speedup",
                "env_us_per_agent_step", "exp2_run_s", "interleaved"},
    "recorder": {"recorder_recorded", "recorder_lost", "recorder_in_order_no_gaps", "recorder_msgs_per_s",
                 "cpu_ratio_vs_bare_subscriber", "readback_ratio"},
    "shelf": {"baseline", "service", "unplug_soak", "ratio_raw_median_vs_baseline", "frames_lost", "target_met"},
    "sim": {"in_process", "lockstep"},
    "cycle": {"mirror"},   # smoke: 15 s of mirror; make bench: up runs, loaded, and a 10 min soak
    "timing": {"1x", "4x"},
    "viewer": {"offline_decode_msg_s", "offline_viewer_msg_s", "live_cpu_core_share", "live_received",
               "live_dropped"},
}
# Figures that are None by design: the wall time of a full `make exp1/exp2` run, "not run" when no
# such run is on disk (bench/bench_learner.py).
MAY_BE_NONE = {("learner", "make_exp1_s"), ("learner", "make_exp2_s")}


def test_every_bench_has_a_smoke_entry():
    assert set(bench_names()) == set(FIGURES)


def bad_leaves(name: str, figures: dict, root: dict | None = None, path: tuple = ()) -> list[str]:
    """`a/b/c = value` for each leaf that is not a finite number or a bool.

    A ratio may be NaN only where its baseline measured exactly 0 (the actuator's late share of a
    bare loop under SCHED_FIFO: no late cycle, so no ratio).
    """
    root = figures if root is None else root
    out = []
    for key, value in figures.items():
        here = (*path, str(key))
        if isinstance(value, dict):
            out += bad_leaves(name, value, root, here)
            continue
        if value is None and (name, "/".join(here)) in MAY_BE_NONE:
            continue
        if isinstance(value, bool):
            continue
        if isinstance(value, (int, float)) and math.isfinite(value):
            continue
        if isinstance(value, float) and math.isnan(value) and len(here) == 2 and here[0].endswith("ratio"):
            baseline = root.get(here[0].removesuffix("ratio") + "bare", {}).get(here[1])
            if baseline == 0:
                continue
        out.append(f"{'/'.join(here)} = {value!r}")
    return out


# The cluster bench starts Ray nodes: it needs the [ray] extra, which make soak installs (make test does not).
@pytest.mark.parametrize("name", [pytest.param(n, marks=[pytest.mark.soak, pytest.mark.timeout(600)])
                                  if n == "cluster" else n for n in sorted(FIGURES)])
def test_bench_smoke_run_returns_its_figures(name, tmp_path):
    if name == "deploy" and (why := Lab.unavailable()):
        pytest.skip(f"bench deploy needs network namespaces: {why}")
    r = subprocess.run([sys.executable, "-m", "bench", "--smoke", "--out-dir", str(tmp_path), name], cwd=ROOT,
                       capture_output=True, text=True, timeout=500 if name == "cluster" else 150)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    figures = json.loads((tmp_path / f"{name}.json").read_text())
    missing = FIGURES[name] - set(figures)
    assert not missing, f"bench {name} no longer returns {sorted(missing)}"
    bad = bad_leaves(name, figures)
    assert not bad, f"bench {name}: figures not finite: {bad}"


def test_the_figure_check_can_fail():
    ratios = {"bare": {"late": 0.0, "p99": 2.0}, "ratio": {"late": math.nan, "p99": math.nan}}
    assert bad_leaves("x", ratios) == ["ratio/p99 = nan"]
    assert bad_leaves("x", {"a": {"b": None}, "c": math.inf, "d": "text", "e": 3, "f": True}) == \
        ["a/b = None", "c = inf", "d = 'text'"]
    assert bad_leaves("learner", {"make_exp1_s": None}) == []
