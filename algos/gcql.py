r"""Goal-conditioned Q-learning with discrete actions, by temporal differences: with an MLP critic
(``mc_qlearning``) or a quasimetric critic (``mc_qlearning_quasimetric``: the seed's "quasimetric with TD", the QRL
paper's "Q-Learning + Quasimetric"). The baselines of the value-recovery experiment, which ask whether TD finds V*
where QRL does.

Both learn the discounted cost-to-go ``C(s, a, g) = (1 − γ^{d(s,a,g)}) / (1 − γ)``, the negated Q-value of reward −1
per step until the goal is reached (``d`` = the steps to reach ``g`` after taking ``a`` in ``s``), by the
goal-conditioned Bellman optimality backup with hindsight-relabelled goals and a Polyak-averaged target critic::

    y = 1 + γ · (1 − reached') · min_{a'} C_target(s', a', g),   reached' = [cell(s') = cell(g)]
    L = mean_i huber(C(s_i, a_i, g_i) − y_i)        (δ = 1; the target is held fixed)

Critics (inputs normalised to [−1, 1]², actions one-hot):

- ``model.critic = "mlp"``: ``C(s, ·, g) = MLP([s, g]) ∈ R^3``, one output per action.
- ``model.critic = "quasimetric"``: ``C(s, a, g) = IQE(h(z_s + T([z_s, a])), h(z_g))`` with ``z = f(·)`` an encoder, ``T``
  a residual action step (last layer zero-initialised) and ``h`` a projector into the IQE head of
  :class:`algos.qrl.IQE`: a quasimetric in the state embedding, ``C(s, a, s') ≥ 0`` and the triangle inequality
  by construction. A concave increasing transform of a quasimetric is one, so ``C`` (not only ``d``) can be a
  quasimetric: the model class holds the optimum, and only the objective (TD) differs from QRL's.

The distance the measures read back is ``d = log(1 − (1 − γ) · C) / log γ``, with ``C`` clipped below ``1/(1 − γ)``;
the state-to-goal value is ``V(s, g) = min_a C(s, a, g)`` and the greedy action ``argmin_a C(s, a, g)``.

Goals (``sampler.goals``): a mixture, per sample, of the transition's own next state (``p_next``: the only targets
that ground the backup, ``reached' = 1``), a future state of the same episode (``p_future``, geometric γ) and a
uniformly random dataset state (``p_random``).

Deviations:

[deviations]
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import LossModule, SoftUpdate

from algos.qrl import IQE, mlp
from bench.core import deviations
from bench.core.agent import Agent

CRITICS = ("mlp", "quasimetric")
ACTIONS = 3

_SHARED = deviations.rows(
    ("discounted cost-to-go ``C`` with ``loss.gamma = 0.99``, Huber TD, target critic with ``optim.target_tau = "
     "0.005``", "not available here (the QRL paper's MountainCar appendix could not be read)",
     "The standard goal-conditioned DQN form (Kaelbling 1993; Andrychowicz et al. 2017); declared, not the authors'."),
    ("goals: 20 % next state, 50 % future (γ = 0.99), 30 % random dataset state", "not available here",
     "The next-state share grounds the backup; the rest is OGBench's value-goal mixture."),
    ("``train.steps = 10,000``, ``train.batch_size = 256``, ``optim.lr = 3e-4`` (quick, paper)",
     "not available here", "A 2-core CPU budget; the same steps as every method of the table."),
    ("smoke: 40 steps, batch 64, width 32", "the quick configuration", "Plumbing check in seconds, not meant to learn."),
)
DEVIATIONS = {
    "mc_qlearning": _SHARED + deviations.rows(
        ("``model.hidden = [256, 256]`` (quick, paper)", "not available here",
         "The width of the quasimetric variant's encoder, so the two critics differ in their head only."),
    ),
    "mc_qlearning_quasimetric": _SHARED + deviations.rows(
        ("encoder and action step ``[256, 256]`` → latent 64, projector ``[256]`` → IQE 8 × 16 (quick, paper)",
         "QRL's defaults (encoder 512 × 2 → 128, IQE 64 × 32), sizes of the MountainCar run not available",
         "A small MDP; the same encoder as ``qrl``'s value-recovery profile, so only the objective differs."),
    ),
}
__doc__ = deviations.docstring(__doc__, DEVIATIONS)


class MLPCostCritic(nn.Module):
    """``C(s, ·, g) = MLP([s, g])`` → ``[..., 3]``. The first layer on ``[s, g]`` is held as its two blocks,
    ``W [s, g] = W_s s + W_g g``, so that all pairs of P states and Q goals cost one first layer per state and per goal
    (with one-hot states, the concatenated all-pairs input would not fit in memory); the same function and init."""

    def __init__(self, obs_dim: int, hidden):
        super().__init__()
        net = mlp(2 * obs_dim, hidden, ACTIONS)
        first = net[0]
        self.state_in = nn.Linear(obs_dim, first.out_features)
        self.goal_in = nn.Linear(obs_dim, first.out_features, bias=False)
        with torch.no_grad():
            self.state_in.weight.copy_(first.weight[:, :obs_dim])
            self.goal_in.weight.copy_(first.weight[:, obs_dim:])
            self.state_in.bias.copy_(first.bias)
        self.rest = net[1:]

    def forward(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """``s`` and ``g`` of broadcastable leading shapes (``[P, 1, F]`` and ``[1, Q, F]`` give all pairs)."""
        return self.rest(self.state_in(s) + self.goal_in(g))

    def pairwise(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """``C(s_i, ·, g_j)`` ``[P, Q, 3]`` for every state ``s`` ``[P, F]`` and goal ``g`` ``[Q, F]``."""
        return self(s[:, None, :], g[None, :, :])


class QuasimetricCostCritic(nn.Module):
    """``C(s, a, g) = IQE(h(z_s + T([z_s, onehot a])), h(z_g))`` for every action a → ``[..., 3]``."""

    def __init__(self, obs_dim: int, hidden, latent_dim: int, projector_hidden, components: int, dim_per_component: int):
        super().__init__()
        self.iqe = IQE(components, dim_per_component)
        self.encoder = mlp(obs_dim, hidden, latent_dim)
        self.step = mlp(latent_dim + ACTIONS, hidden, latent_dim, zero_last=True)
        self.projector = mlp(latent_dim, projector_hidden, self.iqe.input_size)

    def after_each_action(self, s: torch.Tensor) -> torch.Tensor:
        """``h(z_s + T([z_s, onehot a]))`` for every action a: ``[..., 3, K·D]``."""
        z = self.encoder(s)
        eye = torch.eye(ACTIONS, dtype=z.dtype, device=z.device)
        z_a = z.unsqueeze(-2).expand(*z.shape[:-1], ACTIONS, z.shape[-1])
        return self.projector(z_a + self.step(torch.cat([z_a, eye.expand(*z.shape[:-1], ACTIONS, ACTIONS)], -1)))

    def forward(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """``s`` and ``g`` of broadcastable leading shapes (``[P, 1, 2]`` and ``[1, Q, 2]`` give all pairs)."""
        return self.iqe(self.after_each_action(s), self.projector(self.encoder(g)).unsqueeze(-2))

    def pairwise(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """``C(s_i, ·, g_j)`` ``[P, Q, 3]`` for every state ``s`` ``[P, F]`` and goal ``g`` ``[Q, F]``: each
        (state, action)'s IQE starts are sorted once for all Q goals."""
        return self.iqe.pairwise(self.after_each_action(s), self.projector(self.encoder(g))).transpose(1, 2)


class GoalConditionedQLoss(LossModule):
    """``loss_td`` (the equation above) and detached metrics. Batch keys: ``observation``, ``action`` (int64),
    ``("next", "observation")``, ``goal``, ``goal_next_reached`` (``[B]`` bool)."""

    @dataclass
    class _AcceptedKeys:
        observation: str = "observation"
        action: str = "action"
        next_observation: tuple = ("next", "observation")
        goal: str = "goal"
        goal_next_reached: str = "goal_next_reached"

    default_keys = _AcceptedKeys
    critic_network: nn.Module

    def __init__(self, critic: nn.Module, gamma: float):
        super().__init__()
        self.convert_to_functional(critic, "critic_network", create_target_params=True)
        self.gamma = float(gamma)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def cost(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """``C(s, ·, g)`` of the online critic, ``[..., 3]``."""
        return self.critic_network(s, g)

    def distance(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """The steps ``d(s, ·, g)`` implied by ``C`` (``[..., 3]``), the quantity compared with V*."""
        return self.steps(self.cost(s, g))

    def pairwise_distance(self, s: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
        """``d(s_i, ·, g_j)`` ``[P, Q, 3]`` for every state ``s`` ``[P, F]`` and goal ``g`` ``[Q, F]``."""
        return self.steps(self.critic_network.pairwise(s, g))

    def steps(self, cost: torch.Tensor) -> torch.Tensor:
        """``C = (1 − γ^d) / (1 − γ)`` solved for ``d``."""
        ceiling = 1.0 / (1.0 - self.gamma)
        c = cost.clamp(0.0, ceiling * (1 - 1e-6))
        return torch.log1p(-(1.0 - self.gamma) * c) / torch.log(torch.tensor(self.gamma))

    def forward(self, td: TensorDictBase) -> TensorDict:
        keys = self.tensor_keys
        s, s_next, g = td.get(keys.observation), td.get(keys.next_observation), td.get(keys.goal)
        a = td.get(keys.action).long()
        reached = td.get(keys.goal_next_reached).reshape(-1).to(s.dtype)
        with torch.no_grad(), self.target_critic_network_params.to_module(self.critic_network):
            next_cost = self.critic_network(s_next, g).min(-1).values
        target = 1.0 + self.gamma * (1.0 - reached) * next_cost
        predicted = self.critic_network(s, g).gather(-1, a.unsqueeze(-1)).squeeze(-1)
        loss = F.huber_loss(predicted, target, delta=1.0)
        return TensorDict({"loss_td": loss, "cost_mean": predicted.detach().mean(),
                           "target_mean": target.mean(), "reached_fraction": reached.mean()}, batch_size=[])


def build_critic(cfg: dict, obs_dim: int) -> nn.Module:
    m = cfg["model"]
    if m["critic"] not in CRITICS:
        raise ValueError(f"model.critic={m['critic']!r}; valid: {', '.join(CRITICS)}")
    if m["critic"] == "mlp":
        return MLPCostCritic(obs_dim, m["hidden"])
    return QuasimetricCostCritic(obs_dim, m["hidden"], m["latent_dim"], m["projector_hidden"], m["iqe_components"],
                                 m["iqe_dim_per_component"])


def make_value_agent(cfg: dict, obs_dim: int, act_dim: int, device) -> Agent:
    """A value-only agent (no policy network: the greedy action is ``argmin_a C``); the value-recovery signature
    of ``algos.qrl`` and ``algos.crl`` (the critics have one output per action: ``act_dim`` must be 3)."""
    if act_dim != ACTIONS:
        raise ValueError(f"act_dim={act_dim}: the critics of algos.gcql have {ACTIONS} outputs, one per action")
    loss = GoalConditionedQLoss(build_critic(cfg, obs_dim), cfg["loss"]["gamma"]).to(device)
    optimizer = torch.optim.Adam(loss.critic_network_params.values(True, True), lr=cfg["optim"]["lr"])
    updater = SoftUpdate(loss, tau=cfg["optim"]["target_tau"])
    return Agent(loss_module=loss, optimizers=[optimizer], target_updaters=[updater])


_GOALS = {"goal": {"kind": "mixture", "p_next": 0.2, "p_future": 0.5, "p_random": 0.3, "gamma": 0.99}}


def _profile(steps: int, batch: int, critic: str, width: int, latent: int, components: int, dims: int) -> dict:
    model = {"critic": critic, "hidden": [width, width]}
    if critic == "quasimetric":
        model.update(latent_dim=latent, projector_hidden=[width], iqe_components=components,
                     iqe_dim_per_component=dims)
    return {"train": {"steps": steps, "batch_size": batch, "eval_every": max(steps // 5, 1),
                      "log_every": max(steps // 40, 1)},
            "sampler": {"goals": _GOALS}, "model": model,
            "optim": {"lr": 3e-4, "target_tau": 0.005}, "loss": {"gamma": 0.99}}


def _profiles(critic: str) -> dict[str, dict]:
    return {"paper": _profile(10_000, 256, critic, 256, 64, 8, 16),
            "quick": _profile(10_000, 256, critic, 256, 64, 8, 16),
            "smoke": _profile(40, 64, critic, 32, 16, 4, 8)}


PROFILES = _profiles("mlp")
QUASIMETRIC_PROFILES = _profiles("quasimetric")


class CostReadout:
    """The value-recovery measures' view of a trained critic (:class:`bench.tasks.mountaincar.evaluate.ValueReadout`):
    the steps implied by ``C`` after each action, and their minimum over actions."""

    def __init__(self, loss: GoalConditionedQLoss):
        self.loss = loss

    def distances(self, s: torch.Tensor, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(min_a d, d(s, a, g))`` for every state × goal: ``[P, Q]``, ``[P, Q, 3]``."""
        per_action = self.loss.pairwise_distance(s, g)
        return per_action.min(-1).values, per_action


def value_readout(agent: Agent, num_actions: int = ACTIONS) -> CostReadout:
    return CostReadout(agent.loss_module)

