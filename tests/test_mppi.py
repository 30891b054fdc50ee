"""MPPI with ground-truth dynamics: the batched MuJoCo simulator is the gymnasium env, and the planner solves goals.

Every threshold below was measured (docs/methods/mppi.md has the commands and the values).
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from algos.mppi import PROFILES, MPPIPlanner
from bench.tasks.maze2d.envs import Task, make_env
from bench.tasks.maze2d.evaluate import as_policy, expert_policy, run_episodes
from bench.tasks.maze2d.mazes import geodesic_distance, get_maze
from bench.tasks.maze2d.simulator import (GeodesicCost, PlannerPolicy, PointMazeSimulator, make_cost,
                                          run_planner_episodes)

UMAZE = get_maze("umaze")


@pytest.fixture(scope="module")
def sim():
    simulator = PointMazeSimulator(UMAZE)
    yield simulator
    simulator.close()


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


class Greedy(torch.nn.Module):
    """Straight-line controller ``a = clip(k·(g − xy))``, k = 10."""

    def forward(self, observation, goal):
        return (10.0 * (goal[:, :2] - observation[:, :2])).clamp(-1.0, 1.0)


def mppi_policy(sim, cost: str, samples: int, horizon: int, seed: int = 0) -> PlannerPolicy:
    planner = MPPIPlanner(sim.model_fn, make_cost(cost, UMAZE), horizon=horizon, samples=samples, temperature=1.0,
                          noise_std=0.5, iterations=1, generator=torch.Generator().manual_seed(seed))
    return PlannerPolicy(planner)


def test_rollout_reproduces_the_gymnasium_env(sim):
    env = make_env(UMAZE, continuing_task=True, reset_target=False).unwrapped
    obs, _ = env.reset(seed=3, options={"goal_cell": np.array((1, 1)), "reset_cell": np.array((3, 1))})
    actions = np.random.default_rng(0).uniform(-1.5, 1.5, size=(50, 2))  # beyond the box: the env clips
    actions[:25] = (-1.0, 1.0)  # into the corner: wall contacts and the 5 m/s velocity clip
    reference = np.array([env.step(a)[0]["observation"] for a in actions])
    assert np.abs(reference[:, 2:]).max() > 5.0  # the clip acted
    start = obs["observation"]
    assert np.abs(sim.rollout(start, actions[None])[0] - reference).max() < 1e-9
    assert np.abs(sim.rollout_gymnasium(start, actions[None])[0] - reference).max() < 1e-9
    # batched: 2 states x 6 sequences, one of them the sequence above
    batch = np.random.default_rng(1).uniform(-1, 1, size=(2, 6, 50, 2))
    batch[1, 4] = actions
    states = np.stack([start + np.array([0.3, 0.0, 0.5, -0.5]), start])
    out = sim.rollout(states, batch)
    assert out.shape == (2, 6, 50, 4)
    assert np.abs(out[1, 4] - reference).max() < 1e-9
    assert np.abs(out - sim.rollout_gymnasium(states, batch)).max() < 1e-9


def test_geodesic_cost_matches_the_cell_bfs():
    cost = GeodesicCost(UMAZE)
    rng = np.random.default_rng(0)
    a, b = rng.uniform(-2.5, 2.5, (400, 2)), rng.uniform(-1.5, 1.5, (400, 2))
    reference = geodesic_distance(UMAZE, a, b)
    mine = cost.geodesic(torch.as_tensor(a), torch.as_tensor(b)).numpy()
    open_ = reference >= 0
    assert open_.sum() > 50  # 83 of the 400 pairs have both ends in open cells
    np.testing.assert_array_equal(mine[open_], reference[open_])


def test_planner_weights_shift_and_determinism():
    """A 1-d integrator x' = x + a: with a tiny temperature the update is the best sample; the plan is shifted."""
    model = lambda state, actions: state[:, None, None, :] + actions.cumsum(dim=2)  # noqa: E731
    cost = lambda traj, goal: (traj[..., -1, 0] - goal[:, None, 0]).abs()  # noqa: E731
    kwargs = dict(horizon=5, samples=256, temperature=1e-6, noise_std=0.5, action_low=-1, action_high=1,
                  action_dim=1)
    planner = MPPIPlanner(model, cost, generator=torch.Generator().manual_seed(0), **kwargs)
    state, goal = torch.zeros(3, 1, dtype=torch.float64), torch.tensor([[2.0], [-1.0], [0.5]], dtype=torch.float64)
    action = planner.plan(state, goal)
    assert action.shape == (3, 1)
    plan = torch.cat([action[:, None], planner.mean[:, :-1]], dim=1)  # the optimised sequence before the shift
    assert torch.all(planner.mean[:, -1] == 0)
    # the best of 256 samples ends near each goal: measured 0.008 (generator seeds 1, 2: 0.019, 0.045);
    # with the weights' sign flipped it ends ~5 away
    assert (plan.sum(dim=1) - goal).abs().max() < 0.05
    again = MPPIPlanner(model, cost, generator=torch.Generator().manual_seed(0), **kwargs)
    assert torch.equal(again.plan(state, goal), action)
    single = MPPIPlanner(model, cost, generator=torch.Generator().manual_seed(0), **kwargs).plan(state[0], goal[0])
    assert single.shape == (1,)


def test_profiles_have_the_planner_knobs():
    for name in ("paper", "quick", "smoke"):
        assert set(PROFILES[name]["planner"]) == {"model", "horizon", "samples", "temperature", "noise_std",
                                                  "iterations", "cost"}


def test_mppi_reaches_a_goal_in_an_open_stretch(sim):
    """umaze's bottom corridor, (3, 1) → (3, 3): a dense distance cost suffices."""
    tasks = [Task((3, 3), reset_cell=(3, 1), goal_xy=tuple(UMAZE.cell_to_xy((3, 3))))]
    result = run_planner_episodes(mppi_policy(sim, "distance", samples=16, horizon=16), UMAZE, tasks, seed=0)
    assert result["successes"].all()
    # measured 220 / 225 / 221 (generator seeds 0 / 1 / 2): there within ~80 of the 300 steps, then held;
    # the greedy controller scores 256 here (no wall in the way)
    assert result["returns"][0] > 180


def test_mppi_goes_around_the_wall_where_greedy_fails(sim):
    """umaze (3, 1) → (1, 1): the inner wall lies between. Straight-line control and a wall-blind cost stall at the
    wall; MPPI with the cell-geodesic cost goes around."""
    tasks = [Task((1, 1), reset_cell=(3, 1), goal_xy=tuple(UMAZE.cell_to_xy((1, 1))))]
    greedy = run_episodes(as_policy(Greedy()), UMAZE, tasks, seed=0)
    assert not greedy["successes"].any()
    blind = run_planner_episodes(mppi_policy(sim, "distance", samples=16, horizon=16), UMAZE, tasks, seed=0)
    assert not blind["successes"].any()
    oracle = run_planner_episodes(mppi_policy(sim, "geodesic", samples=16, horizon=16), UMAZE, tasks, seed=0)
    assert oracle["successes"].all()
    assert oracle["returns"][0] > 80  # measured 106 / 125 / 121 (generator seeds 0 / 1 / 2); both others 0


def test_oracle_mppi_solves_umaze_single_goal_like_the_expert(sim):
    """D4RL single-goal on umaze, 3 far starts (seed 9: the greedy controller scores 0 on all three); MPPI with the
    geodesic cost at K = 32, H = 24 against the noise-free expert on the same starts."""
    tasks = [Task(UMAZE.eval_goal_cell)] * 3
    expert = run_episodes(expert_policy(UMAZE), UMAZE, tasks, seed=9)["returns"]
    greedy = run_episodes(as_policy(Greedy()), UMAZE, tasks, seed=9)["returns"]
    mppi = run_planner_episodes(mppi_policy(sim, "geodesic", samples=32, horizon=24), UMAZE, tasks, seed=9)["returns"]
    assert greedy.max() == 0
    # measured: expert 152.0, MPPI 172.0 (generator seed 0) / 165.3 (seed 1)
    assert mppi.mean() >= 0.9 * expert.mean()
    assert mppi.min() > 0
