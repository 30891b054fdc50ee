"""Protocol anchors: the noise-free expert scores high and random low under every protocol (real MuJoCo envs)."""
import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from bench.tasks.maze2d import evaluate
from bench.tasks.maze2d.envs import PointMazeBatchEnv, Task
from bench.tasks.maze2d.mazes import get_maze

# Measured with 20 episodes, seed 0 (100-episode means: expert 138.7 / 159.5 / 212.8 single-goal, 152 / 167 / 222
# multi-goal; random within ±10): thresholds sit ~10 % under the expert and well above random.
ANCHORS = {
    ("umaze", "single_goal"): 120, ("umaze", "multi_goal"): 125,
    ("medium", "single_goal"): 140, ("medium", "multi_goal"): 145, ("medium", "ogbench_tasks"): 95,
    ("large", "single_goal"): 180, ("large", "multi_goal"): 190, ("large", "ogbench_tasks"): 95,
}


@pytest.mark.parametrize("maze,protocol", sorted(ANCHORS))
def test_protocol_anchors(maze, protocol):
    key = "success" if protocol == "ogbench_tasks" else "normalized_d4rl"
    spec = get_maze(maze)
    expert = evaluate.evaluate(evaluate.expert_policy(spec), spec, protocol, 20, seed=0)
    random = evaluate.evaluate(evaluate.random_policy(0), spec, protocol, 20, seed=0)
    assert expert[key] >= ANCHORS[maze, protocol], expert[key]
    assert random[key] <= 15, random[key]
    assert expert["episodes"] == random["episodes"] >= 20


def test_env_specs_and_tasks():
    maze = get_maze("medium")
    env = PointMazeBatchEnv(maze, 3, seed=1)
    tasks = [Task((6, 6)), Task((1, 1), reset_cell=(6, 1)), Task((2, 5), goal_xy=(1.55, 1.45))]
    env.set_tasks(tasks)
    check_env_specs(env)
    env.set_tasks(tasks)
    td = env.reset()
    goal = td["goal"].numpy()
    assert np.all(goal[:, 2:] == 0)
    assert maze.xy_to_cell(goal[0, :2]) == (6, 6)
    np.testing.assert_allclose(goal[2, :2], [1.55, 1.45], atol=1e-6)
    assert np.abs(goal[0, :2] - maze.cell_to_xy((6, 6))).max() <= 0.25 + 1e-6  # the env's own goal noise
    assert maze.xy_to_cell(td["observation"][1, :2].numpy()) == (6, 1)
    rollout = env.rollout(5, break_when_any_done=False)
    assert rollout.shape == (3, 5)
    env.close()


def test_normalized_score_formula():
    returns = np.array([23.85, 161.86, 92.855])
    np.testing.assert_allclose(evaluate.normalize(returns, 23.85, 161.86), [0.0, 100.0, 50.0])


@pytest.mark.parametrize("protocol", ["single_goal", "multi_goal"])
def test_chunked_batches_run_the_same_episodes(monkeypatch, protocol):
    policy = evaluate.as_policy(_Towards())  # deterministic, so equal tasks give equal returns
    first = evaluate.evaluate(policy, get_maze("medium"), protocol, 12, seed=5)
    monkeypatch.setattr(evaluate, "MAX_BATCH", 5)  # the same 12 episodes, stepped 5 at a time
    second = evaluate.evaluate(policy, get_maze("medium"), protocol, 12, seed=5)
    assert first["episodes"] == second["episodes"] == 12
    assert first["episode_returns"] == second["episode_returns"]
    assert len(set(first["episode_returns"])) > 1  # the episodes really differ from one another


def test_unknown_protocol_is_rejected():
    with pytest.raises(ValueError, match="valid: single_goal, multi_goal, ogbench_tasks"):
        evaluate.evaluate(evaluate.random_policy(), get_maze("umaze"), "multigoal", 2)
    with pytest.raises(ValueError, match="only medium and large"):
        evaluate.evaluate(evaluate.random_policy(), get_maze("umaze"), "ogbench_tasks", 2)


def test_deterministic_policy_gets_deterministic_returns():
    policy = evaluate.as_policy(_Towards())
    a = evaluate.evaluate(policy, get_maze("umaze"), "single_goal", 6, seed=2)
    b = evaluate.evaluate(policy, get_maze("umaze"), "single_goal", 6, seed=2)
    assert a["episode_returns"] == b["episode_returns"]


class _Towards(torch.nn.Module):
    def forward(self, observation, goal):
        return (goal[:, :2] - observation[:, :2]).clamp(-1, 1)


@pytest.mark.parametrize("maze_name", ["umaze", "large"])
def test_the_batch_env_steps_its_sub_envs_exactly_as_their_own_step_does(maze_name):
    """The batch env's direct MuJoCo step (``point_maze_step``) against gymnasium-robotics' ``env.step``, bit for bit,
    on twin envs driven by the same out-of-range actions into the walls and at the velocity limit."""
    from bench.tasks.maze2d.envs import make_env, point_maze_step

    maze = get_maze(maze_name)
    own, direct = (make_env(maze, continuing_task=True, reset_target=False).unwrapped for _ in range(2))
    own.reset(seed=3)
    direct.reset(seed=3)
    rng = np.random.default_rng(0)
    pushes = np.repeat(rng.uniform(-3.0, 3.0, size=(20, 2)), 40, axis=0)  # 40 steps each way: walls, top speed
    top_speed = 0.0
    for action in pushes:
        observation = own.step(action)[0]["observation"]
        np.testing.assert_array_equal(point_maze_step(direct, action), observation)
        top_speed = max(top_speed, float(np.abs(observation[2:]).max()))
    assert top_speed > 5.0  # the clip to ±5 (before each step) was exercised
