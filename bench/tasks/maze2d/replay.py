"""Goal-conditioned batches from the flat transition TensorDict (all goal sampling is episode-aware).

Goal kinds (docs/interfaces.md), for a transition i at step t of an episode whose last transition is e:
- ``future``: state t+k of the same episode with k = 1 + Δ, P(Δ) ∝ γ^Δ (a geometric draw), clipped to the episode's
  last state (OGBench's ``GCDataset``: ``np.minimum(idx + offset, final)``); state t+k is ``next_observation[i + k −
  1]``. ``include_current`` allows k = 0. With ``truncate: true`` the geometric law is instead restricted to the
  rest of the episode and renormalised, P(k) ∝ γ^(k−1) for k = 1..R (R = e − i + 1 states ahead), so the last state
  gets only its own share of the mass (the QRL and Contrastive RL authors' samplers).
- ``future_uniform``: k uniform in 1..(e − i + 1).
- ``random``: a uniformly random dataset state.
- ``mixture``: per sample, current / future / random with probabilities (p_current, p_future, p_random) (OGBench).
- ``fixed``: one goal xy for every sample (the single-goal task), goal state [gx, gy, 0, 0].
For every goal ``name`` the batch also holds ``{name}_reached`` (goal reached at s: within the success radius of
xy(s), or g is s itself) and ``{name}_next_reached`` (reached at s').

Storage: the transitions sit in a TorchRL ``LazyTensorStorage`` on the chosen device; indices are drawn on the same
device with the sampler's own generator, so nothing crosses devices and the stream is reproducible from the seed.
(TorchRL's ``TensorDictReplayBuffer.sample`` adds ~1 ms of bookkeeping per call on this CPU — half the 2 ms
budget — so batches are gathered from the storage directly; `bench/perf` measures both.)
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage

from bench.tasks.maze2d.mazes import SUCCESS_RADIUS

TRANSITION_KEYS = ("observation", "action", ("next", "observation"), ("next", "done"), "episode", "step",
                   "episode_end")
GOAL_KINDS = ("future", "future_uniform", "random", "mixture", "fixed")


def check_goal_spec(name: str, spec: dict) -> dict:
    kind = spec.get("kind")
    if kind not in GOAL_KINDS:
        raise ValueError(f"goal {name!r}: unknown kind {kind!r}; valid: {', '.join(GOAL_KINDS)}")
    if kind in ("future", "mixture") and not 0.0 <= float(spec.get("gamma", 0.99)) < 1.0:
        raise ValueError(f"goal {name!r}: gamma must be in [0, 1), got {spec['gamma']}")
    if "truncate" in spec and (kind != "future" or not isinstance(spec["truncate"], bool)):
        raise ValueError(f"goal {name!r}: truncate must be true or false and only a 'future' goal has it, got "
                         f"{spec['truncate']!r} on kind {kind!r}")
    if kind == "mixture":
        probs = [float(spec.get(k, 0.0)) for k in ("p_current", "p_future", "p_random")]
        if min(probs) < 0 or not math.isclose(sum(probs), 1.0, abs_tol=1e-6):
            raise ValueError(f"goal {name!r}: p_current + p_future + p_random must be 1 (non-negative), got {probs}")
    if kind == "fixed" and len(spec.get("xy", ())) != 2:
        raise ValueError(f"goal {name!r}: a fixed goal needs 'xy': [x, y]")
    return spec


class GoalConditionedSampler:
    """``sample()`` → a TensorDict batch ``[B]`` of transitions plus the goals named in ``goals``."""

    def __init__(self, data: TensorDict, goals: dict[str, dict], batch_size: int, seed: int = 0,
                 success_radius: float = SUCCESS_RADIUS, device: str | torch.device | None = None):
        self.device = torch.device(device) if device is not None else data.device or torch.device("cpu")
        self.goals = {name: check_goal_spec(name, dict(spec)) for name, spec in goals.items()}
        self.batch_size = int(batch_size)
        self.success_radius = success_radius
        self.size = data.shape[0]
        self.storage = LazyTensorStorage(self.size, device=self.device)
        self.storage.set(torch.arange(self.size), data.select(*TRANSITION_KEYS).to(self.device))
        store = self.storage._storage
        self._obs = store["observation"]
        self._next_obs = store["next", "observation"]
        self._episode_end = store["episode_end"]
        # One gather per batch: the float fields and the integer fields packed row-wise (one cache line a row).
        self._floats = torch.cat([self._obs, store["action"], self._next_obs,
                                  store["next", "done"].float()], dim=-1).contiguous()
        self._ints = torch.stack([store["episode"], store["step"], self._episode_end], dim=-1).contiguous()
        self._obs_dim, self._act_dim = self._obs.shape[-1], store["action"].shape[-1]
        self.generator = torch.Generator(device=self.device).manual_seed(seed)

    def __len__(self) -> int:
        return self.size

    def _uniform(self, n: int) -> torch.Tensor:
        return torch.rand(n, generator=self.generator, device=self.device)

    def _future_offset(self, index, episode_end, gamma: float, include_current: bool,
                       truncate: bool = False) -> torch.Tensor:
        """k ≥ 1 (≥ 0 with include_current), P(k) ∝ γ^k, so that state t+k stays in the episode: clipped to its
        last state, or with ``truncate`` drawn from the law restricted to the episode's rest (inverse CDF of the
        truncated geometric)."""
        first = 0 if include_current else 1
        last = episode_end - index + 1  # the episode's last state is t + last
        if gamma == 0.0:
            return torch.full_like(index, first)
        u = self._uniform(index.shape[0]).clamp_min(torch.finfo(torch.float32).tiny)
        if truncate:  # Δ ∈ {0..m−1} with P(Δ) ∝ γ^Δ: Δ = ⌊log(1 − u(1 − γ^m)) / log γ⌋
            m = (last - first + 1).double()
            mass = -torch.expm1(m * math.log(gamma))  # 1 − γ^m
            delta = torch.floor(torch.log1p(-u.double() * mass) / math.log(gamma)).long()
            return first + torch.minimum(delta, (m - 1).long())
        k = torch.floor(torch.log(u) / math.log(gamma)).long() + first
        return torch.minimum(k, last)

    def _goal_from_offset(self, index, k: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        future = self._next_obs[(index + k - 1).clamp_min(0)]
        return torch.where((k == 0).unsqueeze(-1), obs, future)

    def _random_goal(self, n: int) -> torch.Tensor:
        return self._obs[torch.randint(self.size, (n,), generator=self.generator, device=self.device)]

    def _goals(self, spec: dict, index: torch.Tensor, obs: torch.Tensor, episode_end: torch.Tensor):
        """(goal states [B, 4], is_current [B] bool, future offset k [B] or None)."""
        n = index.shape[0]
        no = torch.zeros(n, dtype=torch.bool, device=self.device)
        kind = spec["kind"]
        if kind == "future":
            k = self._future_offset(index, episode_end, float(spec.get("gamma", 0.99)),
                                    bool(spec.get("include_current", False)), bool(spec.get("truncate", False)))
            return self._goal_from_offset(index, k, obs), k == 0, k
        if kind == "future_uniform":
            span = episode_end - index + 1
            k = 1 + torch.floor(self._uniform(n) * span).long().clamp_max(span - 1)
            return self._goal_from_offset(index, k, obs), no, k
        if kind == "random":
            return self._random_goal(n), no, None
        if kind == "fixed":
            xy = torch.as_tensor(spec["xy"], dtype=torch.float32, device=self.device)
            goal = torch.cat([xy, torch.zeros(2, device=self.device)]).expand(n, 4).clone()
            return goal, no, None
        # mixture
        u = self._uniform(n)
        p_current, p_future = float(spec.get("p_current", 0.0)), float(spec.get("p_future", 0.0))
        k = self._future_offset(index, episode_end, float(spec.get("gamma", 0.99)), False)
        goal = self._goal_from_offset(index, k, obs)
        current = u < p_current
        goal = torch.where(current.unsqueeze(-1), obs, goal)
        goal = torch.where((u >= p_current + p_future).unsqueeze(-1), self._random_goal(n), goal)
        return goal, current, None

    def sample_at(self, index: torch.Tensor) -> TensorDict:
        """The batch for given transition indices (goal draws still use the sampler's generator)."""
        floats, ints = self._floats[index], self._ints[index]
        obs, action, next_obs, done = floats.split([self._obs_dim, self._act_dim, self._obs_dim, 1], dim=-1)
        batch = TensorDict(
            {"observation": obs, "action": action, "next": {"observation": next_obs, "done": done.bool()},
             "episode": ints[:, 0], "step": ints[:, 1], "episode_end": ints[:, 2]},
            batch_size=[index.shape[0]], device=self.device,
        )
        xy, next_xy = obs[:, :2], next_obs[:, :2]
        for name, spec in self.goals.items():
            goal, is_current, offset = self._goals(spec, index, obs, ints[:, 2])
            if offset is not None:
                batch.set(f"{name}_offset", offset)
            batch.set(name, goal)
            reached = (torch.linalg.vector_norm(xy - goal[:, :2], dim=-1) <= self.success_radius) | is_current
            next_reached = torch.linalg.vector_norm(next_xy - goal[:, :2], dim=-1) <= self.success_radius
            batch.set(f"{name}_reached", reached.unsqueeze(-1))
            batch.set(f"{name}_next_reached", next_reached.unsqueeze(-1))
        return batch

    def sample(self, batch_size: int | None = None) -> TensorDict:
        n = self.batch_size if batch_size is None else batch_size
        index = torch.randint(self.size, (n,), generator=self.generator, device=self.device)
        return self.sample_at(index)
