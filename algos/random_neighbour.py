"""Random, the Plan2Vec table's floor: a uniformly random neighbour on the learned graph at every step.

Nothing is trained and no heuristic is used (``make_heuristic`` returns None; the evaluator then draws a neighbour
uniformly).

Deviations:

[deviations]
"""
from __future__ import annotations
from bench.core import deviations

_ROWS = deviations.rows(
    ('a uniformly random neighbour',
     'the authors\' "Random" ranks neighbours with an untrained, randomly initialised local-metric network '
     '(geyang/plan2vec ``plan2vec_experiments/baselines/random_streetlearn.py``): arbitrary but fixed per image '
     'pair',
     "The issue's definition (a random neighbour each step); an untrained network's ranking is a random heuristic"
     ' that is also deterministic, which can trap greedy search in loops.'),
)
DEVIATIONS = {"random": _ROWS}
__doc__ = deviations.docstring(__doc__, DEVIATIONS)


PROFILES = {profile: {"train": {"steps": 0, "batch_size": 1, "log_every": 1}} for profile in ("paper", "quick", "smoke")}


def make_heuristic(agent, images, cfg: dict, graph):
    return None
