"""Many gymnasium-robotics PointMaze episodes stepped together, as one TorchRL env with batch size ``[N]``.

Each of the N sub-envs is a real MuJoCo PointMaze (``continuing_task=True, reset_target=False``: the return counts
the steps spent within the success radius). A task per sub-env (goal cell, reset cell, goal noise) is set with
``set_tasks`` before ``reset``; the whole batch then runs exactly ``horizon`` steps, so one batched policy call
serves every episode at each step.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from bench.tasks import gymnasium_robotics
from bench.tasks.maze2d.mazes import SUCCESS_RADIUS, Maze


@dataclass
class Task:
    goal_cell: tuple[int, int]
    reset_cell: tuple[int, int] | None = None  # None: the env draws a random start away from the goal
    goal_xy: tuple[float, float] | None = None  # None: the goal cell's centre with the env's own ±0.25 noise


def make_env(maze: Maze, **kwargs):
    """A gymnasium-robotics PointMaze env (the unwrapped MuJoCo env; time limits are the caller's)."""
    import gymnasium as gym

    gym.register_envs(gymnasium_robotics())
    return gym.make(maze.gym_id, **kwargs)


def point_maze_step(env, action: np.ndarray) -> np.ndarray:
    """``env.step(action)``'s observation for a continuing PointMazeEnv, by the same MuJoCo calls in the same order
    as gymnasium-robotics' ``PointEnv.step`` (the velocity clipped to ±5 and forwarded, the action applied, one step,
    ``frame_skip`` 1), in less than half of ``env.step``'s time. The reward, info and goal bookkeeping are left to
    the caller: a goal that moves on success (``reset_target=True``) moves with ``env.update_goal(observation[:2])``
    after this call. Bit-identical to ``env.step`` (tested)."""
    point = env.point_env
    model, data = point.model, point.data
    np.clip(data.qvel, -5.0, 5.0, out=data.qvel)
    mujoco.mj_forward(model, data)
    data.ctrl[:] = np.clip(action, -1.0, 1.0)
    mujoco.mj_step(model, data, nstep=point.frame_skip)
    mujoco.mj_rnePostConstraint(model, data)
    return np.concatenate([data.qpos, data.qvel])


_POOL: dict[str, list] = {}  # idle sub-envs per maze name: building one compiles its MuJoCo model (80–110 ms)


def _acquire(maze: Maze, count: int) -> list:
    """``count`` sub-envs of ``maze``; idle ones of other mazes are dropped (each holds ~12 MB of MuJoCo memory)."""
    for other in [name for name in _POOL if name != maze.name]:
        del _POOL[other]
    idle = _POOL.setdefault(maze.name, [])
    taken = [idle.pop() for _ in range(min(count, len(idle)))]
    taken += [make_env(maze, continuing_task=True, reset_target=False).unwrapped for _ in range(count - len(taken))]
    return taken


class PointMazeBatchEnv(EnvBase):
    """``observation`` = [x, y, vx, vy], ``goal`` = [gx, gy, 0, 0]; reward = 1 within the success radius."""

    batch_locked = True

    def __init__(self, maze: Maze, num_envs: int, seed: int = 0, device: str | torch.device = "cpu"):
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.maze = maze
        self.num_envs = num_envs
        self.horizon = self.maze.horizon
        self._envs = _acquire(maze, num_envs)
        self._seed = seed
        self._seeded = False
        self._tasks: list[Task] | None = None
        self._steps = 0
        self._goals = np.zeros((num_envs, 2))
        self._obs = np.zeros((num_envs, 4))
        batch = (num_envs,)
        self.observation_spec = Composite(
            observation=Unbounded(shape=batch + (4,), dtype=torch.float32, device=self.device),
            goal=Unbounded(shape=batch + (4,), dtype=torch.float32, device=self.device),
            shape=batch,
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=batch + (2,), dtype=torch.float32, device=self.device)
        self.reward_spec = Unbounded(shape=batch + (1,), dtype=torch.float32, device=self.device)
        self.done_spec = Composite(
            {key: Categorical(2, shape=batch + (1,), dtype=torch.bool, device=self.device)
             for key in ("done", "terminated", "truncated")},
            shape=batch,
        )

    def set_tasks(self, tasks: list[Task]) -> None:
        if len(tasks) != self.num_envs:
            raise ValueError(f"need {self.num_envs} tasks, got {len(tasks)}")
        self._tasks = tasks

    def _observation(self) -> TensorDict:
        goal_state = np.concatenate([self._goals, np.zeros_like(self._goals)], axis=-1)
        return TensorDict(
            {"observation": torch.as_tensor(self._obs, dtype=torch.float32, device=self.device),
             "goal": torch.as_tensor(goal_state, dtype=torch.float32, device=self.device)},
            batch_size=self.batch_size, device=self.device,
        )

    def _reset(self, tensordict=None, **kwargs):
        if self._tasks is None:
            raise RuntimeError("call set_tasks(...) before reset()")
        for index, (env, task) in enumerate(zip(self._envs, self._tasks)):
            options = {"goal_cell": np.array(task.goal_cell), "reset_cell": None if task.reset_cell is None
                       else np.array(task.reset_cell)}
            obs, _ = env.reset(seed=None if self._seeded else self._seed + index, options=options)
            if task.goal_xy is not None:
                env.goal = np.array(task.goal_xy, dtype=np.float64)
                env.update_target_site_pos()
            self._goals[index] = env.goal
            self._obs[index] = obs["observation"]
        self._seeded = True
        self._steps = 0
        out = self._observation()
        out.set("done", torch.zeros(self.batch_size + (1,), dtype=torch.bool, device=self.device))
        out.set("terminated", torch.zeros(self.batch_size + (1,), dtype=torch.bool, device=self.device))
        out.set("truncated", torch.zeros(self.batch_size + (1,), dtype=torch.bool, device=self.device))
        return out

    def _step(self, tensordict):
        actions = tensordict.get("action").detach().cpu().numpy().astype(np.float64)
        for index, env in enumerate(self._envs):
            self._obs[index] = point_maze_step(env, actions[index])  # clips the action to [-1, 1]
        self._steps += 1
        success = np.linalg.norm(self._obs[:, :2] - self._goals, axis=-1) <= SUCCESS_RADIUS
        out = self._observation()
        out.set("reward", torch.as_tensor(success, dtype=torch.float32, device=self.device).unsqueeze(-1))
        truncated = torch.full(self.batch_size + (1,), self._steps >= self.horizon, dtype=torch.bool,
                               device=self.device)
        out.set("truncated", truncated)
        out.set("terminated", torch.zeros_like(truncated))
        out.set("done", truncated.clone())
        return out

    def close(self, *args, **kwargs):
        """Return the sub-envs to the pool (each is fully re-seeded and reset on its next use)."""
        _POOL.setdefault(self.maze.name, []).extend(self._envs)
        self._envs = []
        self.is_closed = True

    def _set_seed(self, seed):
        self._seed = int(seed)
        self._seeded = False
        return seed
