"""The learning library: the algorithms (DDPG, TD3, SAC, DDPG from demonstrations), their config and
the batched training loop, on the twin's environments (twin/).

It opens no bus and imports no service, so the learner service (services/learner), the experiments
(experiments/) and the bench all train through the same code. See algorithm.py for what an algorithm
provides.
"""
