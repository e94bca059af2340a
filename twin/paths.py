"""Where things live on disk: the one definition of the `recordings/` root (gitignored output).

    recordings/            MCAP files of runs (recorder), .rrd files (viewer)
    recordings/demos/      saved demonstration takes          twin.demo
    recordings/calibration shelf calibrations per shelf id   twin.shelf_model
    recordings/plans/      the learner's published plans
    recordings/runs/       experiment and learner run folders
    recordings/bench/      benchmark figures
"""
from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
RECORDINGS_DIR = REPO / "recordings"
