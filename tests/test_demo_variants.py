"""Demonstrations as they really come (twin/demo_variants.py), and taken through the real shelf path
(experiments/shelf_takes.py: emulator -> pty -> shelf service -> take over a real bus)."""
from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from twin import bhr, demo_variants as dv
from twin import demo as demo_format

ROOT = dv.Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def variants():
    return dv.variants()


def test_each_variant_has_its_own_imperfection_and_no_other(variants):
    o = variants["oracle"]
    assert dv.demo_error_deg(o, o) == 0.0
    # offset: the same motion, every joint exactly +3 deg
    off = variants["offset"]
    np.testing.assert_allclose(np.degrees(off.positions_rad - o.positions_rad), 3.0, atol=1e-9)
    assert dv.demo_error_deg(off, o) == pytest.approx(3.0)
    # slow: 2 s still first, then a turn 1/0.6 as long; fast: a short turn, then 3 s still
    still = lambda d: d.t_s[np.argmax(np.any(np.abs(np.diff(d.positions_rad, axis=0)) > 1e-9, axis=1))]  # noqa: E731
    assert still(variants["slow"]) == pytest.approx(2.0, abs=0.03) and still(o) == pytest.approx(0.5, abs=0.03)
    assert variants["slow"].duration_s == pytest.approx(2.0 + 4.0 / 0.6 + 0.5, abs=0.03)
    fast = variants["fast"]
    assert fast.duration_s == pytest.approx(0.5 + 4.0 / 1.6 + 3.0, abs=0.03)
    np.testing.assert_allclose(fast.positions_rad[-1], o.positions_rad[-1], atol=1e-6)   # same end pose
    # hesitant: a 1.5 s stretch without motion in the middle of the turn, same start and end pose
    h = variants["hesitant"]
    moving = np.any(np.abs(np.diff(h.positions_rad, axis=0)) > 1e-12, axis=1)
    runs, n = [], 0
    for m in moving:
        n = 0 if m else n + 1
        runs.append(n)
    dt = float(np.median(np.diff(h.t_s)))
    assert max(runs[len(runs) // 4: 3 * len(runs) // 4]) * dt == pytest.approx(1.5, abs=2 * dt)
    np.testing.assert_allclose(h.positions_rad[[0, -1]], o.positions_rad[[0, -1]], atol=1e-12)
    # every imperfect variant is some way from the oracle
    for name, d in variants.items():
        if name != "oracle":
            assert dv.demo_error_deg(d, o) > 0.1, name


def test_the_demonstrators_kinematics_miss_the_robots_grips_and_25_is_not_30(variants):
    """Played on the robot, the kinematics variant's end pose leaves the palms off the 30 deg grips
    (its angles grip the wheel in a body with longer forearms); angle25's grips a 25 deg wheel."""
    world = bhr.BHRWorld()
    miss = lambda q, deg: float(np.linalg.norm(bhr.palm_positions(world, q) - world.grips(math.radians(deg)),  # noqa: E731
                                               axis=1).sum())
    o, k, a = (variants[n].positions_rad[-1] for n in ("oracle", "kinematics", "angle25"))
    assert miss(o, 30.0) < 0.003
    assert miss(k, 30.0) > 0.008, "the demonstrator's angles must not quite grip the robot's wheel"
    assert miss(a, 25.0) < 0.003 and miss(a, 30.0) > 0.02


# ~22 s of real-time takes: in `make soak` (CI runs it after `make test`), which keeps `make test`
# under its 15 minutes; `make test` still takes one shelf take through the path in compare --quick.
@pytest.mark.soak
def test_takes_through_the_shelf_path_carry_the_shelfs_own_errors(tmp_path):
    """The oracle and the offset motions, each played by the emulator and taken by the shelf service
    over a real bus: the takes are measured (noise, filter lag, the take's own timing) so even the
    oracle's is off, and the offset one is off by about its 3 deg more."""
    out = tmp_path / "takes"
    p = subprocess.run([sys.executable, "-m", "experiments.shelf_takes", "--out", str(out), "--only", "oracle", "offset"],
                       cwd=ROOT, capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, (p.stdout + p.stderr)[-3000:]
    report = json.loads((out / "takes.json").read_text())
    o, off = report["oracle"], report["offset"]
    for r in (o, off):
        take = demo_format.load(r["demo"])
        assert take.source.startswith("shelf:") and len(take.t_s) == r["samples"] > 1000
        assert r["take_s"] > dv.oracle().duration_s            # the whole motion, with stillness around it
    assert o["motion_error_deg"] == 0.0 and 0.2 < o["take_error_deg"] < 3.0
    assert 2.0 < off["take_error_deg"] - o["take_error_deg"] < 4.0


def test_a_parameterised_variant_is_parsed_canonically_and_a_malformed_one_refused():
    """offset=D and pace=S carry their value in the name (written canonically, so one motion has one
    name); what is no variant, or no finite value within range, is a ValueError saying what is wanted."""
    assert dv.parse("fast") == ("fast", None) and dv.parse("offset=4") == ("offset", 4.0)
    assert dv.parse("pace=0.5") == ("pace", 0.5) and dv.parse("offset=-2.5") == ("offset", -2.5)
    assert [dv.canonical(n) for n in ("offset=4.0", "offset=+4", "pace=0.50", "pace=2", "oracle")] == \
        ["offset=4", "offset=4", "pace=0.5", "pace=2", "oracle"]
    for bad, says in (("offset=", "not a number"), ("offset=abc", "not a number"), ("offset=4=5", "not a number"),
                      ("offset=nan", "from -30 to 30"), ("offset=31", "from -30 to 30"), ("pace=0", "from 0.1 to 10"),
                      ("pace=-1", "from 0.1 to 10"), ("pace=inf", "from 0.1 to 10"), ("speed=2", "no parameterised"),
                      ("fast=2", "no parameterised"), ("offest", "no demo variant")):
        with pytest.raises(ValueError, match=says):
            dv.parse(bad)
    assert tuple(dv.variants()) == dv.NAMED


def test_a_parameterised_variant_is_its_imperfection_at_that_value(variants):
    """offset=D is the oracle with D deg on every joint (offset=3 the named offset, offset=0 the oracle);
    pace=S is the oracle's turn in 4/S s, still 0.5 s either side (pace=1 the oracle), the same end pose."""
    o = variants["oracle"]
    for d in (-2.0, 0.0, 3.0, 8.0):
        v = dv.variant(f"offset={d:g}")
        assert v.name == f"offset={d:g}" and v.source == f"variant:offset={d:g}"
        np.testing.assert_allclose(np.degrees(v.positions_rad - o.positions_rad), d, atol=1e-9)
        np.testing.assert_allclose(v.t_s, o.t_s)
    np.testing.assert_allclose(dv.variant("offset=3").positions_rad, variants["offset"].positions_rad)
    np.testing.assert_allclose(dv.variant("pace=1").positions_rad, o.positions_rad)
    moving = lambda d: d.t_s[np.flatnonzero(np.any(np.abs(np.diff(d.positions_rad, axis=0)) > 1e-9, axis=1))]  # noqa: E731
    for s in (0.5, 0.75, 1.5, 2.0):
        v = dv.variant(f"pace={s:g}")
        assert v.name == f"pace={s:g}" and f"{s:g}x" in v.metadata["imperfection"]
        assert v.duration_s == pytest.approx(0.5 + 4.0 / s + 0.5, abs=0.03)
        m = moving(v)
        assert m[0] == pytest.approx(0.5, abs=0.03) and m[-1] - m[0] == pytest.approx(4.0 / s, abs=0.05)
        np.testing.assert_allclose(v.positions_rad[-1], o.positions_rad[-1], atol=1e-6)
    # resampled to the episode's steps as TSC compares them, a pace differs only by the stills' share of
    # the take: a little (the shelf's lead-in and tail, fixed in seconds, add to it)
    for s in (0.5, 2.0):
        assert 0.02 < dv.demo_error_deg(dv.variant(f"pace={s:g}"), o) < 0.5


def test_shelf_takes_refuses_a_malformed_variant_before_taking_anything(tmp_path, capsys):
    from experiments import shelf_takes
    args = shelf_takes.build_parser().parse_args(["--out", str(tmp_path), "--only", "pace=2", "offset=x"])
    assert shelf_takes.main(args) == 2
    assert "'x' is not a number" in capsys.readouterr().err and not list(tmp_path.iterdir())
