"""Ground-truth PointMaze dynamics for planners: K action sequences rolled out in MuJoCo from the current state.

gymnasium-robotics' PointMaze (v3) step, which this module reproduces exactly (tests/test_mppi.py: 50 random
actions from the same state give the same observations to ~1e-14):

    a ← clip(a, −1, 1);  qvel ← clip(qvel, −5, 5) (then mj_forward);  ctrl ← a;  mj_step × frame_skip (= 1);
    obs = [qpos, qvel] = [x, y, vx, vy]

The ball's whole MuJoCo state is (qpos, qvel) (no actuator activations; the time does not enter the dynamics, and
the solver's warm start changes nothing measurable: zeroing it each step moves the result by < 1e-13), so a planner
state is the 4-d observation. ``PointMazeSimulator.rollout`` steps all N·K sequences together with MuJoCo's
batched ``mujoco.rollout`` (C, optional thread pool), one call per env step because the velocity clip happens
between steps; ``rollout_gymnasium`` is the plain per-sample gymnasium step loop kept as the reference and for
``make perf``.

Costs (``cost(trajectories [N, K, H, 4], goal [N, ≥2]) → [N, K]``, lower is better) for any planner:
``sparse_cost`` (the env's reward: −steps within the success radius, D4RL maze2d's sparse reward), ``distance_cost``
(Σ_t ‖xy_t − g‖, blind to walls) and ``GeodesicCost`` (the cell-BFS geodesic, an oracle that sees the walls).
``run_planner_episodes`` runs a planner policy on the evaluation protocols' episodes (evaluate.run_episodes).
"""
from __future__ import annotations

import mujoco
import numpy as np
import torch
from mujoco import rollout as mj_rollout

from bench.tasks.maze2d.envs import make_env
from bench.tasks.maze2d.evaluate import run_episodes
from bench.tasks.maze2d.mazes import SUCCESS_RADIUS, Maze, cell_distances

VELOCITY_LIMIT = 5.0  # gymnasium_robotics PointEnv._clip_velocity
_FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS.value


class PointMazeSimulator:
    """Batched exact PointMaze dynamics of one maze (its MjModel taken from ``make_env(maze).unwrapped``).

    ``nthread`` > 0 runs ``mujoco.rollout`` on a thread pool of that many MjData; 0 steps on the calling thread.
    """

    def __init__(self, maze: Maze, nthread: int = 0):
        self.maze = maze
        self.env = make_env(maze, continuing_task=True, reset_target=False).unwrapped
        self.env.reset(seed=0)  # sets a goal, which the env's step needs (rollout_gymnasium)
        point = self.env.point_env
        self.model = point.model
        self.frame_skip = int(point.frame_skip)
        self.nq, self.nv, self.nu = self.model.nq, self.model.nv, self.model.nu
        if (self.nq, self.nv, self.nu) != (2, 2, 2):
            raise RuntimeError(f"unexpected PointMaze model sizes nq={self.nq} nv={self.nv} nu={self.nu}")
        self.nstate = mujoco.mj_stateSize(self.model, _FULL)
        # FULLPHYSICS layout: [time, qpos, qvel, (act, history, plugin: empty here)]
        if self.nstate != 1 + self.nq + self.nv:
            raise RuntimeError(f"unexpected MuJoCo state size {self.nstate}")
        self.nthread = int(nthread)
        self._datas = [mujoco.MjData(self.model) for _ in range(max(1, self.nthread))]
        self._pool = mj_rollout.Rollout(nthread=self.nthread)
        self._buffers: dict[int, tuple] = {}

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def _buffers_for(self, batch: int):
        if batch not in self._buffers:
            self._buffers = {batch: (np.zeros((batch, self.nstate)), np.zeros((batch, self.frame_skip, self.nu)),
                                     np.zeros((batch, self.frame_skip, self.nstate)),
                                     np.zeros((batch, self.frame_skip, self.model.nsensordata)),
                                     np.zeros((batch, self.nv)))}
        return self._buffers[batch]

    def rollout(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """``states`` ``[..., 4]`` (x, y, vx, vy), ``actions`` ``[..., K, H, 2]`` → observations ``[..., K, H, 4]``.

        The leading dims of ``states`` and of ``actions`` (before K) must match (e.g. N environments × K samples).
        """
        states = np.asarray(states, dtype=np.float64)
        actions = np.asarray(actions, dtype=np.float64)
        lead, (samples, horizon, _) = actions.shape[:-3], actions.shape[-3:]
        if states.shape[:-1] != lead:
            raise ValueError(f"states {states.shape} do not match actions {actions.shape}")
        batch = int(np.prod(lead, dtype=np.int64)) * samples
        state, control, out, sensors, warmstart = self._buffers_for(batch)
        flat = np.broadcast_to(states[..., None, :], lead + (samples, 4)).reshape(batch, 4)
        state[:, 0] = 0.0
        state[:, 1:] = flat
        steps = np.clip(actions.reshape(batch, horizon, 2), -1.0, 1.0)
        result = np.empty((batch, horizon, 4))
        qvel = slice(1 + self.nq, 1 + self.nq + self.nv)
        for t in range(horizon):
            np.clip(state[:, qvel], -VELOCITY_LIMIT, VELOCITY_LIMIT, out=state[:, qvel])
            control[:] = steps[:, t, None, :]
            # skip_checks: the buffers have the shapes and dtype rollout.cc expects (the test against the
            # gymnasium env would fail otherwise); the warm start is zeroed each step (changes nothing measurable)
            self._pool.rollout(self._models(batch), self._datas, state, control, nstep=self.frame_skip,
                               initial_warmstart=warmstart, state=out, sensordata=sensors, skip_checks=True)
            state[:] = out[:, -1]
            result[:, t] = state[:, 1:]
        return result.reshape(lead + (samples, horizon, 4))

    def _models(self, batch: int) -> list:
        if getattr(self, "_model_list", None) is None or len(self._model_list) != batch:
            self._model_list = [self.model] * batch
        return self._model_list

    def rollout_gymnasium(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The same as ``rollout`` with the gymnasium env's own ``step``, one sample after another (reference)."""
        states = np.asarray(states, dtype=np.float64)
        actions = np.asarray(actions, dtype=np.float64)
        lead, (samples, horizon, _) = actions.shape[:-3], actions.shape[-3:]
        flat_states = np.broadcast_to(states[..., None, :], lead + (samples, 4)).reshape(-1, 4)
        flat_actions = actions.reshape(-1, horizon, 2)
        result = np.empty((len(flat_actions), horizon, 4))
        point = self.env.point_env
        for index, (start, sequence) in enumerate(zip(flat_states, flat_actions)):
            point.set_state(start[:2].copy(), start[2:].copy())
            for t, action in enumerate(sequence):
                obs, *_ = self.env.step(action)
                result[index, t] = obs["observation"]
        return result.reshape(lead + (samples, horizon, 4))

    def model_fn(self, states: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The planner's ``model(state, actions) → trajectories`` on torch tensors (float64, on the input device)."""
        out = self.rollout(states.detach().cpu().numpy(), actions.detach().cpu().numpy())
        return torch.as_tensor(out, dtype=torch.float64, device=actions.device)


def sparse_cost(trajectories: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """−(steps within the success radius of the goal): minus the env's own reward summed over the horizon."""
    distance = torch.linalg.vector_norm(trajectories[..., :2] - goal[:, None, None, :2], dim=-1)
    return -(distance <= SUCCESS_RADIUS).to(trajectories.dtype).sum(-1)


def distance_cost(trajectories: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """Σ_t ‖xy_t − g‖: a dense cost that does not see the walls."""
    return torch.linalg.vector_norm(trajectories[..., :2] - goal[:, None, None, :2], dim=-1).sum(-1)


class GeodesicCost:
    """Oracle cost Σ_t [D(cell(xy_t), cell(g)) + w·‖xy_t − n_t‖]: ``D`` is the cell-BFS geodesic
    (``mazes.geodesic_distance``, vectorised over the same table) and ``n_t`` the centre of the next cell on a
    shortest cell path to the goal's cell (the goal itself inside that cell), so the tie-break inside a cell points
    at the opening the path leaves by, not through the wall at the goal (with the Euclidean distance to the goal as
    the tie-break, MPPI stalls against umaze's inner wall exactly as the greedy controller does)."""

    def __init__(self, maze: Maze, weight: float = 1.0):
        self.maze = maze
        h, w = self.maze.height, self.maze.width
        table = cell_distances(maze)
        full = np.full((h, w, h, w), -1, dtype=np.int64)
        for (i, j), dist in table.items():
            full[i, j] = dist
        # a wall cell (a point grazes one within its radius) or an unreachable one: farther than any open cell
        far = full.max() + 1
        full[full < 0] = far
        # next cell centre on a shortest path: the open 4-neighbour with the smallest distance to the goal cell
        target = np.zeros((h, w, h, w, 2))
        for i in range(h):
            for j in range(w):
                best = []
                for di, dj in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                    ni, nj = min(max(i + di, 0), h - 1), min(max(j + dj, 0), w - 1)
                    best.append((full[ni, nj], ni, nj))
                for gi in range(h):
                    for gj in range(w):
                        _, ni, nj = min(best, key=lambda b: b[0][gi, gj])
                        target[i, j, gi, gj] = self.maze.cell_to_xy((ni, nj))
        self.table = torch.as_tensor(full, dtype=torch.float64)
        self.target = torch.as_tensor(target, dtype=torch.float64)
        self.weight = float(weight)

    def cells(self, xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        rows = torch.floor(self.maze.height / 2 - xy[..., 1]).long().clamp(0, self.maze.height - 1)
        cols = torch.floor(xy[..., 0] + self.maze.width / 2).long().clamp(0, self.maze.width - 1)
        return rows, cols

    def geodesic(self, xy_a: torch.Tensor, xy_b: torch.Tensor) -> torch.Tensor:
        """``geodesic_distance`` on tensors (open cells; a wall cell counts as farther than every open cell)."""
        (ra, ca), (rb, cb) = self.cells(xy_a), self.cells(xy_b)
        return self.table.to(xy_a.device)[ra, ca, rb, cb]

    def __call__(self, trajectories: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        xy = trajectories[..., :2].to(torch.float64)
        g = goal[:, None, None, :2].to(torch.float64).expand_as(xy)
        (ra, ca), (rb, cb) = self.cells(xy), self.cells(g)
        geodesic = self.table.to(xy.device)[ra, ca, rb, cb]
        target = torch.where((geodesic == 0)[..., None], g, self.target.to(xy.device)[ra, ca, rb, cb])
        return (geodesic + self.weight * torch.linalg.vector_norm(xy - target, dim=-1)).sum(-1)


COSTS = {"sparse": lambda maze: sparse_cost, "distance": lambda maze: distance_cost, "geodesic": GeodesicCost}


def make_cost(name: str, maze: Maze):
    if name not in COSTS:
        raise ValueError(f"unknown planner cost {name!r}; valid: {', '.join(COSTS)}")
    return COSTS[name](maze)


class PlannerPolicy(torch.nn.Module):
    """``(observation [N, 4], goal [N, 4]) → action [N, 2]`` from a planner with ``plan(state, goal)`` and
    ``reset(n)`` (e.g. algos.mppi.MPPIPlanner over ``PointMazeSimulator.model_fn``). The planner's start state is
    the observation as the env hands it to every policy (float32)."""

    def __init__(self, planner):
        super().__init__()
        self.planner = planner

    def reset(self, num_envs: int | None = None) -> None:
        self.planner.reset(num_envs)

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        action = self.planner.plan(observation.to(torch.float64), goal.to(torch.float64))
        return action.to(observation.dtype)


def run_planner_episodes(policy: PlannerPolicy, maze: Maze, tasks: list, seed: int) -> dict[str, np.ndarray]:
    """``evaluate.run_episodes`` for a planner policy: the same batches, start states and seeds (run_episodes clears
    the planner's warm start before each batch through its ``reset``)."""
    from tensordict.nn import TensorDictModule

    module = TensorDictModule(policy, in_keys=["observation", "goal"], out_keys=["action"])
    result = run_episodes(module, maze, tasks, seed=seed)
    return {"returns": result["returns"], "successes": result["successes"]}
