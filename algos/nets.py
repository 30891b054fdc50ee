"""Network pieces shared by the ensemble methods (MSG's 64 critics, Contrastive RL's twin encoders).

- ``EnsembleMLP``: K independently initialised MLPs as one module, run as a Python loop or as stacked-weight batched
  matmuls (``impl``); equal outputs and gradients either way (tests/test_msg.py).
- ``TanhGaussian``: a tanh-squashed diagonal Gaussian whose construction never syncs the host (torchrl 0.15's
  ``TanhNormal`` evaluates ``(high != 1).any()`` on every construction). Its ``log_prob`` is acme's
  ``TanhTransformedDistribution.log_prob`` (``clipped_tanh_normal_log_prob``): actions at or beyond ±0.999 are scored
  by the Gaussian mass beyond ±atanh(0.999) per unit width, the others by the density.
- ``ActorNet`` / ``make_actor``: the goal-conditioned tanh-Gaussian actor as a TorchRL ``ProbabilisticActor``
  (tanh(loc) under ``ExplorationType.DETERMINISTIC``), or, with ``eval_action="sample"``, a policy that always acts
  with a sample drawn from a generator it owns (``SeededSamplePolicy``).
- ``init_weight_``: the initialisations of the authors' haiku networks (``INIT_SCHEMES``).
"""
from __future__ import annotations

import functools
import hashlib
import math

import torch
import torch.nn.functional as F
from tensordict.nn import InteractionType, NormalParamExtractor, TensorDictModule
from torch import distributions as D
from torch import nn
from torchrl.modules import ProbabilisticActor

# Which ensemble execution is faster, per device type (measured with bench/perf/crl_msg.py; see module docstring).
ENSEMBLE_IMPL_BY_DEVICE = {"cpu": "loop", "cuda": "batched"}

# Weight initialisations (biases zero except "torch"), as haiku's ``VarianceScaling(1.0, mode, distribution)``:
# "fan_in_uniform": U(±√(3/fan_in)); "glorot_uniform": U(±√(6/(fan_in + fan_out))) (mode fan_avg);
# "glorot_normal": N(0, σ²) truncated to ±2σ with σ = √(1/fan_avg)/0.8796 (haiku's truncated_normal, which divides
# by the std of a standard normal truncated to ±2 so the drawn std is √(1/fan_avg)); "torch": ``nn.Linear``'s own
# U(±1/√fan_in) for weights and biases.
INIT_SCHEMES = ("torch", "fan_in_uniform", "glorot_uniform", "glorot_normal")
_TRUNC_STD = 0.87962566103423978  # std of N(0, 1) truncated to [−2, 2] (haiku's constant)


def init_weight_(weight: torch.Tensor, fan_in: int, fan_out: int, scheme: str) -> torch.Tensor:
    """Fill ``weight`` in place by ``scheme`` (any layout; the fans are given). "torch" is not handled here."""
    with torch.no_grad():
        if scheme == "fan_in_uniform":
            bound = math.sqrt(3.0 / fan_in)
            return weight.uniform_(-bound, bound)
        if scheme == "glorot_uniform":
            bound = math.sqrt(6.0 / (fan_in + fan_out))
            return weight.uniform_(-bound, bound)
        if scheme == "glorot_normal":
            std = math.sqrt(2.0 / (fan_in + fan_out)) / _TRUNC_STD
            return nn.init.trunc_normal_(weight, 0.0, std, -2.0 * std, 2.0 * std)
    raise ValueError(f"unknown init scheme {scheme!r}; valid: {', '.join(INIT_SCHEMES)}")


def init_linear_(layer: nn.Linear, scheme: str) -> nn.Linear:
    """Re-initialise an ``nn.Linear`` by ``scheme`` (zero bias); "torch" leaves its default initialisation."""
    if scheme != "torch":
        init_weight_(layer.weight, layer.in_features, layer.out_features, scheme)
        with torch.no_grad():
            layer.bias.zero_()
    return layer


# ----------------------------------------------------------------------------------------------------------------
# Networks
# ----------------------------------------------------------------------------------------------------------------
class EnsembleMLP(nn.Module):
    """K independent ReLU MLPs held as stacked weights ``W_l: [K, in, out]``, ``b_l: [K, 1, out]``.

    Input ``[B, in]`` (the same input for every member) or ``[K, B, in]`` (one input per member); output
    ``[K, B, out]``. Member k computes ``h_{l+1} = relu(h_l W_l[k] + b_l[k])`` (no activation on the last layer).
    Each member is initialised independently, every layer by ``init`` (``INIT_SCHEMES``; default "torch": like
    ``nn.Linear``, weights and biases U(−1/√fan_in, 1/√fan_in); the others with zero biases).
    ``impl="batched"`` runs all members with one ``baddbmm`` per layer; ``impl="loop"`` runs a Python loop over the
    unbound weights (same parameters, same math).
    """

    def __init__(self, num_members: int, in_dim: int, hidden, out_dim: int, impl: str = "batched", device=None,
                 init: str = "torch"):
        super().__init__()
        if impl not in ("batched", "loop"):
            raise ValueError(f"impl must be 'batched' or 'loop', got {impl!r}")
        if init not in INIT_SCHEMES:
            raise ValueError(f"unknown init scheme {init!r}; valid: {', '.join(INIT_SCHEMES)}")
        self.num_members, self.impl = int(num_members), impl
        dims = [int(in_dim), *[int(h) for h in hidden], int(out_dim)]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(dims[:-1], dims[1:]):
            w = torch.empty(num_members, fan_in, fan_out, device=device)
            b = torch.empty(num_members, 1, fan_out, device=device)
            if init == "torch":
                bound = 1.0 / math.sqrt(fan_in)
                w.uniform_(-bound, bound)
                b.uniform_(-bound, bound)
            else:
                init_weight_(w, fan_in, fan_out, init)
                b.zero_()
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))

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


TANH_THRESHOLD = 0.999  # acme's TanhTransformedDistribution(threshold=.999)


@functools.lru_cache(maxsize=None)
def _atanh_threshold(threshold: float, dtype: torch.dtype) -> float:
    """atanh of the threshold as rounded to ``dtype`` (a host constant: no tensor is made per call)."""
    return float(torch.atanh(torch.tensor(threshold, dtype=dtype)))


def clipped_tanh_normal_log_prob(loc, scale, action, threshold: float = TANH_THRESHOLD) -> torch.Tensor:
    """log π(a) of a = tanh(u), u ~ N(loc, diag(scale²)), as acme's ``TanhTransformedDistribution.log_prob``,
    summed over the last (action) dim:

    - |a_i| < t: log N(atanh a_i; loc_i, scale_i) − log(1 − a_i²)  (the density);
    - a_i ≥ t:   log P(u_i ≥ atanh t) − log(1 − t)  (the mass beyond the threshold per unit of action width);
    - a_i ≤ −t:  log P(u_i ≤ −atanh t) − log(1 − t).

    t = 0.999 by default. The comparison, clip and atanh(t) are done in the tensors' dtype (float32 here, as in
    acme's JAX code). Gradients are finite everywhere (the density is evaluated at the clipped action).
    """
    a = action.clamp(-threshold, threshold)
    edge = _atanh_threshold(float(threshold), loc.dtype)
    log_width = math.log(1.0 - threshold)
    u = torch.atanh(a)
    inner = (-0.5 * ((u - loc) / scale).square() - scale.log() - 0.5 * math.log(2 * math.pi)
             - TanhGaussian._log_det(u))
    right = torch.special.log_ndtr((loc - edge) / scale) - log_width
    left = torch.special.log_ndtr((-edge - loc) / scale) - log_width
    return torch.where(a >= threshold, right, torch.where(a <= -threshold, left, inner)).sum(-1)


class TanhGaussian(D.Distribution):
    """a = tanh(u), u ~ N(loc, diag(scale²)).

    ``log_prob(a)`` is acme's likelihood (``clipped_tanh_normal_log_prob``: the density for |a_i| < 0.999, the tail
    mass per unit width beyond it), for data actions and for the policy's own samples alike, as the Contrastive RL
    and MSG authors call it. ``rsample_and_log_prob`` returns the exact density of the pre-tanh draw instead,
    log N(u) − Σ_i log(1 − tanh(u_i)²) (not used by CRL or MSG). ``deterministic_sample`` (what TorchRL uses under
    ``ExplorationType.DETERMINISTIC``) = tanh(loc).
    """

    arg_constraints: dict = {}
    has_rsample = True

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor, threshold: float = TANH_THRESHOLD):
        self.loc, self.scale, self.threshold = loc, scale, float(threshold)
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
        return clipped_tanh_normal_log_prob(self.loc, self.scale, value, self.threshold)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        return torch.tanh(self.loc)

    @property
    def mode(self) -> torch.Tensor:
        return torch.tanh(self.loc)


def _goal_index(goal_dims, device):
    return None if goal_dims is None else torch.as_tensor(list(goal_dims), dtype=torch.long, device=device)


class ActorNet(nn.Module):
    """[s, g_sel] → MLP(ReLU) → (loc, scale) of a tanh-Gaussian; ``goal_dims=None`` with ``use_goal=False`` ignores g.

    ``min_scale`` (a number): scale = softplus(x) + min_scale, acme's ``NormalTanhDistribution`` head (loc and scale
    from one linear layer of 2·|A| outputs, equivalent to acme's two layers of |A|). ``min_scale=None``: the legacy
    TorchRL ``NormalParamExtractor`` (softplus(x + b) with scale(0) = 1, plus 1e-4), kept so that records made
    before the acme head was adopted rebuild the networks they were trained with. ``hidden_init`` / ``head_init``:
    ``INIT_SCHEMES`` of the hidden layers and of the output layer ("torch": ``nn.Linear``'s default)."""

    def __init__(self, obs_dim, goal_dim, act_dim, hidden, goal_dims=None, use_goal=True, device=None,
                 min_scale: float | None = None, hidden_init: str = "torch", head_init: str = "torch"):
        super().__init__()
        self.use_goal = use_goal
        self.register_buffer("goal_idx", _goal_index(goal_dims, device) if use_goal and goal_dims is not None else None)
        g_in = (len(goal_dims) if goal_dims is not None else goal_dim) if use_goal else 0
        dims = [obs_dim + g_in, *hidden]
        layers = []
        for i, o in zip(dims[:-1], dims[1:]):
            layers += [init_linear_(nn.Linear(i, o, device=device), hidden_init), nn.ReLU()]
        layers.append(init_linear_(nn.Linear(dims[-1], 2 * act_dim, device=device), head_init))
        self.mlp = nn.Sequential(*layers)
        self.min_scale = None if min_scale is None else float(min_scale)
        self.extract = NormalParamExtractor() if min_scale is None else None

    def select_goal(self, goal):
        return goal if self.goal_idx is None else goal.index_select(-1, self.goal_idx)

    def forward(self, observation, goal):
        x = torch.cat([observation, self.select_goal(goal)], -1) if self.use_goal else observation
        out = self.mlp(x)
        if self.extract is not None:
            return self.extract(out)
        loc, raw = out.chunk(2, -1)
        return loc, F.softplus(raw) + self.min_scale


class SeededSamplePolicy(nn.Module):
    """Acts with a sample of the actor's tanh-Gaussian, a = tanh(loc + scale·ε), ε ~ N(0, I) drawn from a generator
    this module owns, under every exploration type (the MSG authors evaluate with ``params.sample(seed=key)``).

    Reproducible: the generator is re-seeded at the first call after each ``reset(n)`` (which the maze evaluation
    calls before every batch of episodes) from ``seed`` and the bytes of that call's observations and goals, so the
    same run seed and the same evaluation tasks and seeds give the same noise, whatever was evaluated before (a
    ``bench eval`` of one protocol reproduces the record's episodes), and batches with other starts or goals get
    other noise."""

    def __init__(self, net: ActorNet, seed: int):
        super().__init__()
        self.net, self.seed = net, int(seed)
        self._generator: torch.Generator | None = None
        self._reseed = True

    def reset(self, n: int | None = None) -> None:
        self._reseed = True

    def _seed_for(self, observation: torch.Tensor, goal: torch.Tensor) -> int:
        h = hashlib.sha256(str(self.seed).encode())
        for t in (observation, goal):
            h.update(t.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
        return int.from_bytes(h.digest()[:8], "little") & ((1 << 63) - 1)

    def forward(self, observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        loc, scale = self.net(observation, goal)
        if self._generator is None or self._generator.device != loc.device:
            self._generator = torch.Generator(device=loc.device)
            self._reseed = True
        if self._reseed:
            self._generator.manual_seed(self._seed_for(observation, goal))
            self._reseed = False
        eps = torch.randn(loc.shape, generator=self._generator, device=loc.device, dtype=loc.dtype)
        return torch.tanh(loc + scale * eps)


def make_actor(net: ActorNet, eval_action: str = "mode", seed: int = 0) -> TensorDictModule:
    """The TorchRL policy: reads ``observation`` and ``goal``, writes ``action``.

    ``eval_action="mode"``: a ``ProbabilisticActor`` (random sample by default, tanh(loc) under
    ``set_exploration_type(ExplorationType.DETERMINISTIC)``, which the evaluation sets). ``"sample"``: a
    ``SeededSamplePolicy`` (a seeded sample under every exploration type)."""
    if eval_action == "sample":
        return TensorDictModule(SeededSamplePolicy(net, seed), in_keys=["observation", "goal"], out_keys=["action"])
    if eval_action != "mode":
        raise ValueError(f"eval_action must be 'mode' or 'sample', got {eval_action!r}")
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

