"""The README's results section is what the committed reference summaries say (experiments/results.py),
and each committed reference report regenerates from its summary."""
from __future__ import annotations

import json
from pathlib import Path

from experiments import results
from conftest import assert_report_regenerates

ROOT = Path(__file__).resolve().parents[1]


def test_the_readme_results_are_the_committed_summaries():
    """Regenerated from recordings/reference/*/summary.json, the block is in README.md unchanged: a figure
    edited by hand, or a reference rerun without `python -m experiments.results --write`, fails here."""
    readme = (ROOT / "README.md").read_text()
    assert results.block() in readme


def test_a_changed_summary_changes_the_block(tmp_path):
    """The check can fail: one success rate moved in a copy of the summary gives another block."""
    ref = results.REFERENCE / results.COMPARE
    summary = json.loads((ref / "summary.json").read_text())
    summary["table"][0]["ever_paper"] = [0.5, 0.2, 0.8]
    (tmp_path / results.COMPARE).mkdir()
    (tmp_path / results.COMPARE / "summary.json").write_text(json.dumps(summary))
    assert results.block(tmp_path) != results.block()


def test_the_comparison_reference_regenerates_from_its_summary(tmp_path):
    ref = results.REFERENCE / results.COMPARE
    assert_report_regenerates(ref, tmp_path, ["experiments.compare"])
    summary = json.loads((ref / "summary.json").read_text())
    # the reference is the protocol's: success at both criteria, baselines beside the learners, 10 seeds
    assert summary["protocol"]["starts"] >= 5 and len(summary["seeds"]) >= 10
    assert {"zero", "replay", "track", "bc"} <= {c["method"] for c in summary["table"]}
    assert (ref / "evaluations.csv").exists() and (ref / "agents.csv").exists()


def test_the_demo_sweep_reference_regenerates_and_its_table_is_the_papers(tmp_path):
    """recordings/reference/demo-sweep (issue 30: the calibration offset 0-8 deg, the pace 0.5-2x, as
    shelf:offset=D and shelf:pace=S takes): its report.md regenerates from its summary, and docs/paper.md's
    table is what that summary says; a rate moved in a copy of the summary gives another table."""
    ref = results.REFERENCE / results.SWEEP
    assert_report_regenerates(ref, tmp_path, ["experiments.compare"])
    summary = json.loads((ref / "summary.json").read_text())
    values = lambda kind: sorted(float(d.split("=")[1]) for d in summary["demos"] if d.startswith(f"shelf:{kind}="))  # noqa: E731
    assert "shelf:oracle" in summary["demos"] and values("offset") == [2, 4, 6, 8]
    assert values("pace") == [0.5, 0.75, 1.5, 2]
    assert {"zero", "replay", "ddpg", "ddpg+tsc"} <= {c["method"] for c in summary["table"]}
    assert results.sweep() in results.SWEEP_PAGE.read_text()
    cell = next(c for c in summary["table"] if c["method"] == "ddpg+tsc")
    cell["ever_paper"] = [0.5, 0.2, 0.8] if cell["ever_paper"][0] != 0.5 else [0.4, 0.1, 0.7]
    (tmp_path / "edited" / results.SWEEP).mkdir(parents=True)
    (tmp_path / "edited" / results.SWEEP / "summary.json").write_text(json.dumps(summary))
    assert results.sweep(tmp_path / "edited") != results.sweep()
