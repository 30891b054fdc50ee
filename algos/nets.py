"""Network pieces shared by the ensemble methods (MSG's 64 critics, Contrastive RL's twin encoders).

- ``EnsembleMLP``: K independently initialised MLPs as one module, run as a Python loop or as stacked-weight batched
  matmuls (``impl``); equal outputs and gradients either way (tests/test_msg.py).
- ``TanhGaussian``: a tanh-squashed diagonal Gaussian whose construction never syncs the host (torchrl 0.15's
  ``TanhNormal`` evaluates ``(high != 1).any()`` on every construction).
- ``ActorNet`` / ``make_actor``: the goal-conditioned tanh-Gaussian actor as a TorchRL ``ProbabilisticActor``.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from tensordict.nn import InteractionType, NormalParamExtractor, TensorDictModule
from torch import distributions as D
from torch import nn
from torchrl.modules import ProbabilisticActor

# Which ensemble execution is faster, per device type (measured with bench/perf/crl_msg.py; see module docstring).
ENSEMBLE_IMPL_BY_DEVICE = {"cpu": "loop", "cuda": "batched"}


# ----------------------------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------------------------
class EnsembleMLP(nn.Module):
    """K independent ReLU MLPs held as stacked weights ``W_l: [K, in, out]``, ``b_l: [K, 1, out]``.

    Input ``[B, in]`` (the same input for every member) or ``[K, B, in]`` (one input per member); output
    ``[K, B, out]``. Member k computes ``h_{l+1} = relu(h_l W_l[k] + b_l[k])`` (no activation on the last layer).
    Each member is initialised like ``nn.Linear`` (weights and biases U(−1/√fan_in, 1/√fan_in)), independently.
    ``impl="batched"`` runs all members with one ``baddbmm`` per layer; ``impl="loop"`` runs a Python loop over the
    unbound weights (same parameters, same math).
    """

    def __init__(self, num_members: int, in_dim: int, hidden, out_dim: int, impl: str = "batched", device=None):
        super().__init__()
        if impl not in ("batched", "loop"):
            raise ValueError(f"impl must be 'batched' or 'loop', got {impl!r}")
        self.num_members, self.impl = int(num_members), impl
        dims = [int(in_dim), *[int(h) for h in hidden], int(out_dim)]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(dims[:-1], dims[1:]):
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter(torch.empty(num_members, fan_in, fan_out, device=device).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(num_members, 1, fan_out, device=device).uniform_(-bound, bound)))

    @classmethod
    def from_modules(cls, mlps, impl: str = "batched") -> "EnsembleMLP":
        """Stack K ``nn.Sequential(Linear, ReLU, ..., Linear)`` modules (e.g. 64 separately built critics)."""
        linears = [[m for m in mlp.modules() if isinstance(m, nn.Linear)] for mlp in mlps]
        first = linears[0]
        dims_hidden = [lin.out_features for lin in first[:-1]]
        ens = cls(len(mlps), first[0].in_features, dims_hidden, first[-1].out_features, impl=impl,
                  device=first[0].weight.device)
        with torch.no_grad():
            for layer in range(len(first)):
                ens.weights[layer].copy_(torch.stack([lins[layer].weight.t() for lins in linears]))
                ens.biases[layer].copy_(torch.stack([lins[layer].bias[None] for lins in linears]))
        return ens

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.weights) - 1
        if self.impl == "batched":
            h = x
            for layer, (w, b) in enumerate(zip(self.weights, self.biases)):
                h = torch.matmul(h, w) + b if h.dim() == 2 else torch.baddbmm(b, h, w)
                if layer < last:
                    h = torch.relu(h)
            return h
        ws = [w.unbind(0) for w in self.weights]
        bs = [b.unbind(0) for b in self.biases]
        xs = x.unbind(0) if x.dim() == 3 else [x] * self.num_members
        outs = []
        for k in range(self.num_members):
            h = xs[k]
            for layer in range(last + 1):
                h = torch.addmm(bs[layer][k], h, ws[layer][k])
                if layer < last:
                    h = torch.relu(h)
            outs.append(h)
        return torch.stack(outs)


class TanhGaussian(D.Distribution):
    """a = tanh(u), u ~ N(loc, diag(scale²)); log π(a) = log N(u) − Σ_i log(1 − tanh(u_i)²).

    ``deterministic_sample`` (what TorchRL uses under ``ExplorationType.DETERMINISTIC``) = tanh(loc). ``log_prob`` of
    external actions clamps |a| ≤ 1 − 1e-6 before atanh (dataset actions lie on the ±1 bounds).
    """

    arg_constraints: dict = {}
    has_rsample = True

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor, eps: float = 1e-6):
        self.loc, self.scale, self.eps = loc, scale, eps
        self.base = D.Normal(loc, scale, validate_args=False)
        super().__init__(batch_shape=loc.shape[:-1], event_shape=loc.shape[-1:], validate_args=False)

    @staticmethod
    def _log_det(u: torch.Tensor) -> torch.Tensor:  # log(1 − tanh(u)²), numerically stable
        return 2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))

    def rsample_and_log_prob(self, sample_shape=torch.Size()):
        u = self.base.rsample(sample_shape)
        return torch.tanh(u), (self.base.log_prob(u) - self._log_det(u)).sum(-1)

    def rsample(self, sample_shape=torch.Size()):
        return torch.tanh(self.base.rsample(sample_shape))

    def sample(self, sample_shape=torch.Size()):
        with torch.no_grad():
            return self.rsample(sample_shape)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        value = value.clamp(-1.0 + self.eps, 1.0 - self.eps)
        u = torch.atanh(value)
        return (self.base.log_prob(u) - self._log_det(u)).sum(-1)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        return torch.tanh(self.loc)

    @property
    def mode(self) -> torch.Tensor:
        return torch.tanh(self.loc)


def _goal_index(goal_dims, device):
    return None if goal_dims is None else torch.as_tensor(list(goal_dims), dtype=torch.long, device=device)


class ActorNet(nn.Module):
    """[s, g_sel] → MLP(ReLU) → (loc, scale) of a tanh-Gaussian; ``goal_dims=None`` with ``use_goal=False`` ignores g."""

    def __init__(self, obs_dim, goal_dim, act_dim, hidden, goal_dims=None, use_goal=True, device=None):
        super().__init__()
        self.use_goal = use_goal
        self.register_buffer("goal_idx", _goal_index(goal_dims, device) if use_goal and goal_dims is not None else None)
        g_in = (len(goal_dims) if goal_dims is not None else goal_dim) if use_goal else 0
        dims = [obs_dim + g_in, *hidden]
        layers = []
        for i, o in zip(dims[:-1], dims[1:]):
            layers += [nn.Linear(i, o, device=device), nn.ReLU()]
        layers.append(nn.Linear(dims[-1], 2 * act_dim, device=device))
        self.mlp = nn.Sequential(*layers)
        self.extract = NormalParamExtractor()  # scale = biased softplus (softplus(x + b), b s.t. scale(0) = 1) + 1e-4

    def select_goal(self, goal):
        return goal if self.goal_idx is None else goal.index_select(-1, self.goal_idx)

    def forward(self, observation, goal):
        x = torch.cat([observation, self.select_goal(goal)], -1) if self.use_goal else observation
        return self.extract(self.mlp(x))


def make_actor(net: ActorNet) -> ProbabilisticActor:
    """The TorchRL policy: reads ``observation`` and ``goal``, writes ``action`` (random sample by default, tanh(loc)
    under ``set_exploration_type(ExplorationType.DETERMINISTIC)``)."""
    module = TensorDictModule(net, in_keys=["observation", "goal"], out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=["action"], distribution_class=TanhGaussian,
                              return_log_prob=False, default_interaction_type=InteractionType.RANDOM)


def _autocast(device: torch.device, mode):
    if mode in (None, "none", "fp32", False):
        return torch.autocast(device_type=device.type, enabled=False)
    if mode != "bf16":
        raise ValueError(f"autocast must be None/'fp32' or 'bf16', got {mode!r}")
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def resolve_impl(impl: str, device) -> str:
    return ENSEMBLE_IMPL_BY_DEVICE.get(torch.device(device).type, "batched") if impl == "auto" else impl

