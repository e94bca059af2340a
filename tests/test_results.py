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
