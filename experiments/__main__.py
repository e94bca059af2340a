"""`python -m experiments exp1|exp2|sweep ...`: the paper's experiments (paper.py)."""
import sys

from experiments.paper import build_parser, main

if __name__ == "__main__":
    sys.exit(main(build_parser().parse_args()))
