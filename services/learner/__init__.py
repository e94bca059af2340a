"""The learner service: a thin process over the learning library (learning/). It trains on each
demonstration that arrives on the bus and publishes the plan (issues #5, #14).

    python -m services.learner          # train on each tsc/demo/*, publish a plan

The paper's experiments and the comparison live on the floor above (experiments/: make exp1|exp2|sweep|compare).
"""
