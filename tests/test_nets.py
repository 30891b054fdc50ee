"""algos/nets.py: acme's tanh-Gaussian likelihood (density inside ±0.999, tail mass beyond) against the closed form,
its effect on a 1-D fit to clipped actions, the weight initialisations, and the seeded sampling policy."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy import stats
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor
from torchrl.envs.utils import ExplorationType, set_exploration_type

from algos import nets


def _closed_form(loc, scale, action, threshold=0.999):
    """scipy, float64: logpdf of atanh(a) − log(1 − a²) inside; logsf / logcdf at ±atanh(t) − log(1 − t) beyond."""
    loc, scale, a = (np.asarray(x, dtype=np.float64) for x in (loc, scale, action))
    edge = math.atanh(threshold)
    inside = np.clip(a, -threshold, threshold)
    dens = stats.norm.logpdf(np.arctanh(inside), loc, scale) - np.log1p(-inside ** 2)
    right = stats.norm.logsf(edge, loc, scale) - math.log(1 - threshold)
    left = stats.norm.logcdf(-edge, loc, scale) - math.log(1 - threshold)
    return np.where(a >= threshold, right, np.where(a <= -threshold, left, dens)).sum(-1)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_clipped_log_prob_matches_the_closed_form(dtype):
    g = torch.Generator().manual_seed(0)
    n = 400
    loc = torch.randn(n, 2, generator=g, dtype=torch.float64) * 2
    scale = torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 + 0.05
    pool = torch.tensor([1.0, -1.0, 0.9995, -0.9995, 0.999, -0.999, 0.998, -0.5, 0.0, 0.3, 0.9], dtype=torch.float64)
    action = pool[torch.randint(len(pool), (n, 2), generator=g)]
    action[: n // 2] = torch.rand(n // 2, 2, generator=g, dtype=torch.float64) * 1.996 - 0.998
    ours = nets.clipped_tanh_normal_log_prob(loc.to(dtype), scale.to(dtype), action.to(dtype))
    ref = _closed_form(loc, scale, action)
    if dtype == torch.float64:
        assert np.allclose(ours.numpy(), ref, rtol=1e-10, atol=1e-10)
    else:  # float32: atanh near the threshold costs ~1e-4 absolute in the density
        assert np.allclose(ours.double().numpy(), ref, rtol=1e-4, atol=2e-3)
    # the distribution's log_prob is the same function; every saturated action is scored by its tail
    assert torch.equal(nets.TanhGaussian(loc, scale).log_prob(action), nets.clipped_tanh_normal_log_prob(loc, scale,
                                                                                                          action))
    sat = (action.abs() >= 0.999).all(-1)
    assert sat.sum() > 10
    edge = math.atanh(0.999)
    tail = np.where(action[sat] > 0, stats.norm.logsf(edge, loc[sat], scale[sat]),
                    stats.norm.logcdf(-edge, loc[sat], scale[sat])) - math.log(1e-3)
    assert np.allclose(nets.TanhGaussian(loc[sat], scale[sat]).log_prob(action[sat]).numpy(), tail.sum(-1))


def test_inside_the_threshold_it_is_the_torch_tanh_transformed_density():
    g = torch.Generator().manual_seed(1)
    loc, scale = torch.randn(50, 2, generator=g), torch.rand(50, 2, generator=g) + 0.1
    a = torch.rand(50, 2, generator=g) * 1.99 - 0.995
    ref = torch.distributions.TransformedDistribution(
        torch.distributions.Independent(torch.distributions.Normal(loc, scale), 1),
        [torch.distributions.TanhTransform()])
    assert torch.allclose(nets.TanhGaussian(loc, scale).log_prob(a), ref.log_prob(a), atol=1e-4)


def test_gradients_are_finite_at_the_bounds_and_reach_loc_and_scale():
    loc = torch.tensor([[0.3, -2.0]], requires_grad=True)
    scale = torch.tensor([[0.5, 1.5]], requires_grad=True)
    lp = nets.clipped_tanh_normal_log_prob(loc, scale, torch.tensor([[1.0, -1.0]]))
    gl, gs = torch.autograd.grad(lp.sum(), (loc, scale))
    assert torch.isfinite(gl).all() and torch.isfinite(gs).all()
    # +1 pulls loc up, −1 pulls loc down; both want mass beyond the edges
    assert gl[0, 0] > 0 and gl[0, 1] < 0


def test_threshold_is_rounded_like_the_authors_float32():
    edge32 = nets._atanh_threshold(0.999, torch.float32)
    assert edge32 == float(torch.tensor(0.999, dtype=torch.float32).atanh())
    assert abs(edge32 / math.atanh(0.999) - 1) < 1e-5


def _fit(data, likelihood, steps=1500):
    loc = torch.zeros(1, requires_grad=True)
    log_scale = torch.zeros(1, requires_grad=True)
    opt = torch.optim.Adam([loc, log_scale], lr=0.03)
    for _ in range(steps):
        loss = -likelihood(loc.expand_as(data), log_scale.exp().expand_as(data), data).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return math.tanh(loc.item()), log_scale.exp().item()


def _clamped_density(loc, scale, a):  # the former likelihood: |a| ≤ 1 − 1e-6, then the density
    a = a.clamp(-1 + 1e-6, 1 - 1e-6)
    return (torch.distributions.Normal(loc, scale).log_prob(torch.atanh(a)) - torch.log1p(-a ** 2)).sum(-1)


def test_one_d_fit_to_clipped_actions():
    """Actions clip(0.3 + N(0, 0.5²), −1, 1) (8 % on +1, 0.5 % on −1; median 0.3), fitted by maximum likelihood.
    The clamped density puts each saturated action at atanh(1 − 1e-6) ≈ 7.3 and drags the fit towards the bound
    with a wide pre-tanh std: tanh(loc) 0.67, std 2.0; the tail mass: 0.52, std 1.2. (The issue quotes 0.29 / 0.60
    against 0.67 / 2.05 for its own data; its clamped figures are reproduced here, its tail-mass figures are not: on
    this data the tail-mass maximum is 0.52 / 1.22, log-likelihood −0.736 against −1.57 at 0.29 / 0.60.)"""
    g = torch.Generator().manual_seed(0)
    data = (0.3 + 0.5 * torch.randn(5000, 1, generator=g)).clamp(-1, 1)
    m_tail, s_tail = _fit(data, nets.clipped_tanh_normal_log_prob)
    m_clamp, s_clamp = _fit(data, _clamped_density)
    assert m_clamp == pytest.approx(0.665, abs=0.02) and s_clamp == pytest.approx(2.02, abs=0.05)
    assert m_tail == pytest.approx(0.52, abs=0.02) and s_tail == pytest.approx(1.23, abs=0.05)
    assert abs(m_tail - 0.3) < abs(m_clamp - 0.3) - 0.1 and s_tail < s_clamp - 0.5


# ---------------------------------------------------------------------------------------------- initialisation
@pytest.mark.parametrize("scheme", ["fan_in_uniform", "glorot_uniform", "glorot_normal"])
def test_init_schemes_match_haiku_variance_scaling(scheme):
    torch.manual_seed(0)
    fan_in, fan_out = 300, 100
    ens = nets.EnsembleMLP(4, fan_in, [fan_out], 1, init=scheme)
    w = ens.weights[0]
    assert w.shape == (4, fan_in, fan_out) and all(b.abs().max() == 0 for b in ens.biases)
    n = fan_in if scheme == "fan_in_uniform" else (fan_in + fan_out) / 2
    assert w.std().item() == pytest.approx(math.sqrt(1 / n), rel=0.03)  # VarianceScaling(1.0): Var = 1/n
    if scheme == "glorot_normal":
        assert w.abs().max() <= 2 * math.sqrt(1 / n) / 0.8796 + 1e-6  # truncated at 2 of haiku's σ
    else:
        bound = math.sqrt(3 / n)
        assert bound * 0.99 < w.abs().max() <= bound
    lin = nets.init_linear_(torch.nn.Linear(fan_in, fan_out), scheme)
    assert lin.weight.std().item() == pytest.approx(math.sqrt(1 / n), rel=0.05) and lin.bias.abs().max() == 0
    with pytest.raises(ValueError):
        nets.EnsembleMLP(2, 3, [4], 1, init="orthogonal")


def test_torch_init_and_legacy_scale_are_unchanged():
    """Defaults rebuild what older records were trained with: nn.Linear's init and the biased-softplus scale."""
    torch.manual_seed(0)
    ens = nets.EnsembleMLP(3, 5, [7], 1)
    torch.manual_seed(0)
    b1 = 1 / math.sqrt(5)
    w0 = torch.empty(3, 5, 7).uniform_(-b1, b1)
    assert torch.equal(ens.weights[0].detach(), w0)
    net = nets.ActorNet(4, 4, 2, [8], use_goal=False)  # min_scale=None: the legacy TorchRL extractor
    x = torch.randn(3, 4)
    loc, scale = net(x, None)
    ref_loc, ref_scale = NormalParamExtractor()(net.mlp(x))
    assert torch.equal(loc, ref_loc) and torch.equal(scale, ref_scale)
    zero = NormalParamExtractor()(torch.zeros(1, 4))[1]
    assert torch.allclose(zero, torch.ones(1, 2), atol=1e-6)  # scale(0) = 1, unlike acme's softplus(0) + min_scale


# ---------------------------------------------------------------------------------------------- seeded sampling
def test_seeded_sample_policy():
    torch.manual_seed(0)
    net = nets.ActorNet(4, 4, 2, [16], goal_dims=[0, 1], min_scale=1e-2)
    policy = nets.make_actor(net, eval_action="sample", seed=3)
    td = TensorDict({"observation": torch.randn(4000, 4), "goal": torch.randn(4000, 4)}, [4000])
    td["observation"][:] = td["observation"][:1]
    td["goal"][:] = td["goal"][:1]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        policy.module.reset(4000)
        a = policy(td.clone())["action"]
        policy.module.reset(4000)
        b = policy(td.clone())["action"]
    assert torch.equal(a, b)
    loc, scale = net(td["observation"][:1], td["goal"][:1])
    u = torch.atanh(a.clamp(-1 + 1e-7, 1 - 1e-7))  # a = tanh(loc + scale·ε), ε ~ N(0, 1)
    assert torch.allclose(u.mean(0), loc[0], atol=4 * scale.max().item() / 4000 ** 0.5)
    assert torch.allclose(u.std(0), scale[0], rtol=0.06)
    other = nets.make_actor(net, eval_action="sample", seed=4)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert not torch.allclose(other(td.clone())["action"], a)
    with pytest.raises(ValueError):
        nets.make_actor(net, eval_action="argmax")
