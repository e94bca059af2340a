"""The experiments floor: the paper's reproductions, the comparison against the alternatives, and the
machinery they share (Ray groups, statistics, figures, reports, the shelf takes they train on).

    python -m experiments exp1|exp2|sweep [--quick] ...   # the paper (paper.py; make exp1|exp2|sweep)
    python -m experiments.compare --quick                  # TSC against the alternatives (make compare)
    python -m experiments.shelf_takes --out DIR            # demonstrations recorded through the shelf

This floor sits above the services: it drives the learning library and may start services (the
shelf for its takes, a bus to publish episodes on). Nothing in services/, learning/ or twin/ imports
it (pyproject.toml's import contracts).
"""
