"""How well a learned goal-conditioned distance orders a maze's cells, without rolling out a policy.

Every open cell becomes a state at its centre with zero velocity, ``[x, y, 0, 0]``; ``distance(s, g)`` is evaluated
for every ordered pair of cells and compared with the cell geodesic (BFS moves, :func:`mazes.cell_distances`):

- ``spearman``: rank correlation (ties averaged) between the learned distance and the geodesic over all pairs of
  distinct cells;
- ``descent_success``: the fraction of (start, goal) pairs of distinct cells for which greedy descent reaches the
  goal: from the current cell move to the open neighbour (four moves) of least learned distance to the goal, while
  that distance decreases strictly;
- ``eval_goal_reached_from``: from how many of the other open cells descent reaches the maze's single-goal
  evaluation cell (D4RL's goal), and ``eval_goal_traps``: the cells where those that fail stop.

A distance that fails descent toward the evaluation goal has a local minimum that a policy following it can fall into
(a shortcut through a wall); that is what the QRL method page measures with it.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch
from scipy.stats import spearmanr

from bench.tasks.maze2d.mazes import MOVES, Maze, cell_distances


def cell_states(maze: Maze) -> torch.Tensor:
    """``[n_cells, 4]``: each open cell's centre at zero velocity, in ``maze.open_cells`` order."""
    xy = np.stack([maze.cell_to_xy(cell) for cell in maze.open_cells])
    return torch.as_tensor(np.concatenate([xy, np.zeros_like(xy)], axis=1), dtype=torch.float32)


def pairwise(distance: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], states: torch.Tensor) -> np.ndarray:
    """``[n, n]`` array: ``distance(states[i], states[j])`` at row i, column j."""
    n = len(states)
    with torch.no_grad():
        d = distance(states.repeat_interleave(n, 0), states.repeat(n, 1))
    return d.reshape(n, n).double().cpu().numpy()


def _descend(learned: np.ndarray, neighbours: list[list[int]], start: int, goal: int) -> int:
    """The cell index where greedy descent from ``start`` toward ``goal`` stops."""
    here = start
    while here != goal:
        best = min(neighbours[here], key=lambda k: learned[k, goal], default=here)
        if learned[best, goal] >= learned[here, goal]:
            return here
        here = best
    return here


def probe(distance: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], maze: Maze) -> dict:
    """The rank agreement and greedy-descent measures above for ``distance`` on ``maze``."""
    cells = maze.open_cells
    index = {cell: k for k, cell in enumerate(cells)}
    learned = pairwise(distance, cell_states(maze))
    table = cell_distances(maze)
    geodesic = np.stack([table[cell][tuple(np.array(cells).T)] for cell in cells]).astype(np.float64)
    neighbours = [[index[(i + di, j + dj)] for di, dj in MOVES if (i + di, j + dj) in index] for i, j in cells]
    n = len(cells)
    off_diagonal = ~np.eye(n, dtype=bool)
    ends = np.array([[_descend(learned, neighbours, s, g) for g in range(n)] for s in range(n)])
    reached = ends == np.arange(n)[None, :]
    goal = index[maze.eval_goal_cell]
    traps = sorted({cells[ends[s, goal]] for s in range(n) if s != goal and not reached[s, goal]})
    return {"maze": maze.name, "cells": n,
            "spearman": float(spearmanr(learned[off_diagonal], geodesic[off_diagonal]).statistic),
            "descent_success": float(reached[off_diagonal].mean()),
            "eval_goal_reached_from": int(reached[:, goal].sum() - 1),
            "eval_goal_traps": [list(cell) for cell in traps]}
