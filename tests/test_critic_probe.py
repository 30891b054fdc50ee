"""bench.tasks.maze2d.critic_probe: the cell geodesic itself scores perfectly, straight-line distance falls into the
wall shortcuts it should, and `bench probe` reads a finished QRL run's critic (and refuses a method without one)."""
import json

import numpy as np
import pytest
import torch

from bench.cli import main
from bench.experiments import maze2d
from bench.tasks.maze2d import critic_probe
from bench.tasks.maze2d.mazes import MAZES, cell_distances


def geodesic(maze):
    table = cell_distances(maze)

    def distance(s, g):
        start, goal = maze.cells_of(s[:, :2].numpy()), maze.cells_of(g[:, :2].numpy())
        return torch.tensor([float(table[tuple(a)][tuple(b)]) for a, b in zip(start, goal)])
    return distance


def straight_line(s, g):
    return (s[:, :2] - g[:, :2]).norm(dim=-1)


@pytest.mark.parametrize("name", sorted(MAZES))
def test_the_geodesic_orders_every_pair_and_descends_from_every_cell(name):
    maze = MAZES[name]
    out = critic_probe.probe(geodesic(maze), maze)
    assert out["cells"] == len(maze.open_cells)
    assert out["spearman"] == pytest.approx(1.0)
    assert out["descent_success"] == 1.0 and out["eval_goal_reached_from"] == out["cells"] - 1
    assert out["eval_goal_traps"] == []


def test_straight_line_distance_is_trapped_by_the_walls_of_large():
    maze = MAZES["large"]
    out = critic_probe.probe(straight_line, maze)
    assert 0.3 < out["spearman"] < 0.99 and 0.2 < out["descent_success"] < 1.0
    assert 0 < out["eval_goal_reached_from"] < out["cells"] - 1 and out["eval_goal_traps"]
    for cell in out["eval_goal_traps"]:  # a trap: every open neighbour is no closer in straight line
        here = np.linalg.norm(maze.cell_to_xy(cell) - maze.cell_to_xy(maze.eval_goal_cell))
        neighbours = [(cell[0] + di, cell[1] + dj) for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1))]
        assert all(np.linalg.norm(maze.cell_to_xy(n) - maze.cell_to_xy(maze.eval_goal_cell)) >= here
                   for n in neighbours if n in maze.open_cells)


@pytest.fixture(scope="module")
def qrl_run(umaze_name, tmp_path_factory):
    path = tmp_path_factory.mktemp("probe") / "qrl.json"
    cfg = maze2d.resolve("qrl", "umaze", "smoke", 0, ["train.steps=30", "eval.episodes=2", "train.eval_every=0"])
    assert maze2d.run(cfg, path, quiet=True)["status"] == "ok"
    return path


def test_bench_probe_reads_a_kept_qrl_critic(qrl_run, capsys):
    assert main(["probe", "--record", str(qrl_run)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["record"] == str(qrl_run) and out["maze"] == "umaze" and out["cells"] == len(MAZES["umaze"].open_cells)
    assert -1.0 <= out["spearman"] <= 1.0 and 0.0 <= out["descent_success"] <= 1.0
    agent, _ = maze2d.load_agent(qrl_run)
    states = critic_probe.cell_states(MAZES["umaze"])[:3]
    by_critic = torch.stack([c.distance(states, states.flip(0)) for c in agent.loss_module.critics], -1)
    assert torch.equal(agent.loss_module.distance(states, states.flip(0)), by_critic.amax(-1))


def test_bench_probe_refuses_a_record_without_a_distance_in_one_line_before_probing_any(qrl_run, tmp_path, capsys):
    path = tmp_path / "gcbc.json"
    cfg = maze2d.resolve("gcbc", "umaze", "smoke", 0, ["train.steps=20", "eval.episodes=2", "train.eval_every=0"])
    assert maze2d.run(cfg, path, quiet=True)["status"] == "ok"
    for records, message in (([qrl_run, path], "method 'gcbc' has no learned state-to-goal distance; valid: a record "
                                               "of qrl"),
                             ([qrl_run, tmp_path / "missing.json"], "not a finished run's record")):
        assert main(["probe", *(f"--record={r}" for r in records)]) == 2
        out, err = capsys.readouterr()
        assert out == "" and err.strip().count("\n") == 0 and message in err
