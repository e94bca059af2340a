"""`make bench`: the figures each issue names, as ratios against a baseline run in the same process."""
