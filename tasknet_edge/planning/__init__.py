"""Neural motion planning (MPNet, Qureshi et al.) as a task network: the paper's third experiment.

The pieces, in data-flow order:

* :mod:`.geometry` -- axis-aligned boxes; vectorised point and segment collision checks.
* :mod:`.envs` -- seeded environments: MPNet's simple-2D (7 boxes of 5 x 5 in [-20, 20]^2, a 1,400-point
  obstacle cloud) and out-of-domain clouds (steep cells of a seeded Mars-like height field, SYNTHETIC).
* :mod:`.expert` -- the exact expert: a visibility graph over inflated box corners + Dijkstra (networkx).
* :mod:`.dataset` -- MPNet's splits (train environments, seen and unseen test) built and cached by hash.
* :mod:`.nets` -- MPNet's networks: the contractive auto-encoder's obstacle encoder and the planning MLP.
* :mod:`.planner` -- MPNet's bidirectional neural planner, batched over many problems, and its metrics
  (success rate, path cost relative to the expert).
"""
