r"""Model Predictive Path Integral control (MPPI) — Williams, Aldrich, Theodorou, *Model Predictive Path Integral
Control using Covariance Variable Importance Sampling*, arXiv:1509.01149 (2015); Williams et al., *Information
Theoretic MPC for Model-Based Reinforcement Learning*, ICRA 2017. The seed's "MPPI with GT Dynamics" row comes from
the Diffuser paper (Janner et al., ICML 2022), which reports MPPI with the ground-truth simulator on Maze2D and gives
no hyperparameters; its code (jannerm/diffuser, every branch) has no MPPI. Sources, searches and measurements:
docs/methods/mppi.md.

A sampling-based receding-horizon planner, model-agnostic: ``model(state [N, …], actions [N, K, H, A]) →
trajectories`` (any tensor the cost reads, e.g. ``[N, K, H, 4]`` observations) and ``cost(trajectories, goal [N, …])
→ [N, K]`` (lower is better). Each ``plan`` call, for every one of the N environments at once:

1. Perturb the mean sequence ``U ∈ R^{H×A}`` (the previous plan, shifted):
   :math:`V_k = \mathrm{clip}(U + ε_k,\ a_{low}, a_{high})`, :math:`ε_k \sim \mathcal N(0, σ^2 I)`, ``k = 1..K``
   (sample 1 is the noise-free mean, so a good plan is never lost to the noise).
2. Roll out and score: :math:`S_k = \mathrm{cost}(\mathrm{model}(s, V_k), g)`.
3. Path-integral weights and mean update (with the min subtracted for numerical range):

   .. math:: w_k = \frac{\exp(-(S_k - \min_j S_j)/λ)}{\sum_i \exp(-(S_i - \min_j S_j)/λ)}, \qquad
             U \leftarrow \sum_k w_k V_k .

   Repeated ``iterations`` times from the updated mean (iteration > 1 is the iterated form, as in TD-MPC).
4. Execute :math:`a = U_0`, then shift (warm start for the next call):
   :math:`U \leftarrow [U_1, …, U_{H-1}, 0]`.

Knobs: ``planner.horizon`` (H), ``planner.samples`` (K), ``planner.temperature`` (λ), ``planner.noise_std`` (σ),
``planner.iterations``, ``planner.cost`` (the task's cost name: ``sparse`` = the env's reward, the seed's setting).

Deviations (the paper gives none of K, H, λ, σ; ``paper`` holds the values chosen here, see docs/methods/mppi.md):

[deviations]
"""
from __future__ import annotations

from typing import Callable

import torch
from bench.core import deviations

_ROWS = deviations.rows(
    ('``planner.samples = 1000``, ``horizon = 64``, ``temperature = 1``, ``noise_std = 0.5``, ``iterations = 1`` '
     '(paper)',
     'not reported',
     'Chosen: a common MPPI sample count, one update per step (plain MPPI); H = 64 steps = 0.64 s, up to ~2.7 m '
     'from rest under the 5 m/s velocity clip (a few cells); σ = 0.5, half the action box; λ = 1 on a cost '
     'counted in steps.'),
    ('cost: −(steps within 0.45 of the goal) (every profile)',
     "the env's sparse reward (within 0.5, D4RL v1)",
     "gymnasium-robotics' PointMaze success radius (bench.tasks.maze2d.mazes.SUCCESS_RADIUS)."),
    ('no control-cost term ``λ Σ_t u_tᵀΣ⁻¹ε_t`` in ``S_k``',
     'part of the information-theoretic MPPI cost',
     'Actions are clipped boxes and the task reward does not price effort; the term only biases towards the old '
     'mean.'),
    ('sample 1 = the noise-free mean', 'not specified', 'Keeps the warm-started plan among the candidates.'),
    ('quick: ``samples = 32``, ``horizon = 24``',
     '1000 / 64',
     '2-core CPU budget (docs/methods/mppi.md: episodes/s).'),
    ('smoke: ``samples = 8``, ``horizon = 8``', '1000 / 64', 'Plumbing check in seconds, not meant to score.'),
    ('quick: ``eval.episodes = 50`` per protocol (suite methods: 500)',
     'a few hundred episodes',
     "Planning is the evaluation's cost (≈ 0.1–0.3 episodes/s here at quick, docs/methods/mppi.md)."),
)
_QRL_ROWS = deviations.rows(
    ('MPPI with QRL value: cost Σ_t max_c d_c(ẑ_t, f_c(g)) over the horizon, all critics',
     '"the quasimetric as the cost" (QRL paper, Sec. 5), horizon sum and critic reduction not stated',
     "The actor's own objective (max over critics of d from the predicted latent to the goal), summed over the "
     'planned steps.'),
    ('MPPI with QRL value: the QRL run of the same maze, seed and profile (suite ``needs``)',
     'a trained QRL',
     'The runner runs it first when missing and refuses its weights when their checksum or config differ.'),
)
DEVIATIONS = {"mppi": _ROWS, "mppi_qrl": _ROWS + _QRL_ROWS}
__doc__ = deviations.docstring(__doc__, DEVIATIONS)


PROFILES = {
    "paper": {"planner": {"model": "simulator", "horizon": 64, "samples": 1000, "temperature": 1.0,
                          "noise_std": 0.5, "iterations": 1, "cost": "sparse"},
              "train": {"steps": 0}},
    "quick": {"planner": {"model": "simulator", "horizon": 24, "samples": 32, "temperature": 1.0,
                          "noise_std": 0.5, "iterations": 1, "cost": "sparse"},
              "train": {"steps": 0}, "eval": {"episodes": 50}},
    "smoke": {"planner": {"model": "simulator", "horizon": 8, "samples": 8, "temperature": 1.0, "noise_std": 0.5,
                          "iterations": 1, "cost": "sparse"},
              "train": {"steps": 0}, "eval": {"episodes": 4}},
}
# MPPI with QRL value: the same planner on a trained QRL run's latent dynamics, its quasimetric as the cost (the
# registry's ``needs``: the experiment fills ``needs.qrl``, that run's config hash, and ``inputs.qrl``, its record).
QRL_PROFILES = {name: {**profile, "planner": {**profile["planner"], "model": "qrl", "cost": "qrl"}}
                for name, profile in PROFILES.items()}


class QRLValue:
    """A trained QRL's latent model and cost for the planner (QRL paper, Sec. 5: MPPI on the learned latent
    dynamics with the quasimetric as the cost), over all of its critics:

    - ``model(s [N, 4], a [N, K, H, 2]) → ẑ [N, K, H, C, Z]``: z₀ = f_c(s), ẑ_{t+1} = T_c(ẑ_t, a_t) for each critic c;
    - ``cost(ẑ, g [N, 4]) → [N, K]``: Σ_t max_c d_c(ẑ_{c,t}, f_c(g)), the actor's objective (the max over critics
      of the quasimetric from the predicted next latent to the goal) summed over the horizon.
    """

    def __init__(self, loss_module):
        self.critics = list(loss_module.critics)

    @torch.no_grad()
    def model(self, state: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        n, k, h, _ = actions.shape
        actions = actions.float()
        per_critic = []
        for critic in self.critics:
            z = critic.encoder(state.float()).unsqueeze(1).expand(n, k, -1).reshape(n * k, -1)
            steps = []
            for t in range(h):
                z = critic.predict_next(z, actions[:, :, t].reshape(n * k, -1))
                steps.append(z.reshape(n, k, -1))
            per_critic.append(torch.stack(steps, 2))
        return torch.stack(per_critic, 3)

    @torch.no_grad()
    def cost(self, latents: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        n, k, h, _, width = latents.shape
        distances = []
        for c, critic in enumerate(self.critics):
            goal_p = critic.projector(critic.encoder(goal.float()))  # [N, P]
            pred_p = critic.projector(latents[:, :, :, c].reshape(-1, width))
            goal_p = goal_p[:, None, None].expand(n, k, h, -1).reshape(pred_p.shape[0], -1)
            distances.append(critic.iqe(pred_p, goal_p).reshape(n, k, h))
        return torch.stack(distances, -1).amax(-1).sum(-1)


def make_planner(cfg: dict, model: Callable, cost: Callable, generator: torch.Generator) -> "MPPIPlanner":
    """The planner of a resolved config over a task's ``model`` and ``cost``."""
    p = cfg["planner"]
    return MPPIPlanner(model, cost, horizon=int(p["horizon"]), samples=int(p["samples"]),
                       temperature=float(p["temperature"]), noise_std=float(p["noise_std"]),
                       iterations=int(p["iterations"]), generator=generator)


class MPPIPlanner:
    """MPPI over N environments at once; keeps each environment's shifted mean sequence between ``plan`` calls.

    Args:
        model: ``model(state [N, …], actions [N, K, H, A]) → trajectories``.
        cost: ``cost(trajectories, goal [N, …]) → [N, K]``, lower is better.
        horizon: H, planned steps.
        samples: K, action sequences per environment and iteration (the first is the noise-free mean).
        temperature: λ > 0 of the path-integral weights.
        noise_std: σ of the Gaussian action perturbations.
        iterations: weight-and-update rounds per ``plan`` call.
        action_low, action_high: the action box (samples are clipped to it).
        action_dim: A.
        generator: the torch generator the perturbations are drawn from (seeded by the caller).
        device, dtype: where and in what precision the sequences live.
    """

    def __init__(self, model: Callable, cost: Callable, horizon: int, samples: int, temperature: float,
                 noise_std: float, iterations: int = 1, action_low: float = -1.0, action_high: float = 1.0,
                 action_dim: int = 2, generator: torch.Generator | None = None, device="cpu",
                 dtype: torch.dtype = torch.float64):
        if horizon < 1 or samples < 1 or iterations < 1:
            raise ValueError(f"horizon, samples and iterations must be >= 1, got {horizon}, {samples}, {iterations}")
        if temperature <= 0 or noise_std < 0:
            raise ValueError(f"temperature must be > 0 and noise_std >= 0, got {temperature}, {noise_std}")
        self.model, self.cost = model, cost
        self.horizon, self.samples, self.iterations = int(horizon), int(samples), int(iterations)
        self.temperature, self.noise_std = float(temperature), float(noise_std)
        self.action_low, self.action_high, self.action_dim = float(action_low), float(action_high), int(action_dim)
        self.device, self.dtype = torch.device(device), dtype
        self.generator = generator if generator is not None else torch.Generator(device=self.device).manual_seed(0)
        self.mean: torch.Tensor | None = None  # [N, H, A]

    def reset(self, num_envs: int | None = None) -> None:
        """Forget the warm start (a new episode); the next ``plan`` starts from the zero sequence."""
        self.mean = None if num_envs is None else torch.zeros(num_envs, self.horizon, self.action_dim,
                                                              device=self.device, dtype=self.dtype)

    def plan(self, state: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The first action of the optimised sequence for each environment: ``state [N, …]`` → ``[N, A]``
        (unbatched ``state`` → ``[A]``)."""
        unbatched = state.dim() == 1
        if unbatched:
            state, goal = state.unsqueeze(0), goal.unsqueeze(0)
        n = state.shape[0]
        if self.mean is None or self.mean.shape[0] != n:
            self.reset(n)
        mean = self.mean
        for _ in range(self.iterations):
            noise = torch.randn(n, self.samples, self.horizon, self.action_dim, generator=self.generator,
                                device=self.device, dtype=self.dtype) * self.noise_std
            noise[:, 0] = 0.0
            actions = (mean.unsqueeze(1) + noise).clamp(self.action_low, self.action_high)
            scores = self.cost(self.model(state, actions), goal).to(self.dtype)  # [N, K]
            weights = torch.softmax(-(scores - scores.min(dim=1, keepdim=True).values) / self.temperature, dim=1)
            mean = (weights[..., None, None] * actions).sum(dim=1)
        action = mean[:, 0].clone()
        self.mean = torch.cat([mean[:, 1:], torch.zeros_like(mean[:, :1])], dim=1)
        return action[0] if unbatched else action
