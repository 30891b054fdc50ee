"""QRL (algos/qrl.py): the IQE against an independent brute force, quasimetric properties, the dual ascent of λ,
the shortest-path theory on a small directed graph, gradient routing, the policy contract, and maze checks."""
from __future__ import annotations

import copy
from collections import deque
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import spearmanr
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import TanhNormal

from algos import registry
from algos import iqe_native, qrl
from bench.core.loop import update


# ----------------------------------------------------------------------------------------------------------------------
# an independent brute force: the Lebesgue measure of a union of intervals by an elementary-segment sweep
# ----------------------------------------------------------------------------------------------------------------------

def union_length_bruteforce(x: np.ndarray, y: np.ndarray) -> float:
    """|∪_j [x_j, y_j]| over the non-empty intervals (x_j < y_j): cut the line at every endpoint and add the
    elementary segments whose midpoint some interval covers."""
    intervals = [(a, b) for a, b in zip(x.tolist(), y.tolist()) if a < b]
    cuts = sorted({p for iv in intervals for p in iv})
    total = 0.0
    for lo, hi in zip(cuts[:-1], cuts[1:]):
        mid = 0.5 * (lo + hi)
        if any(a <= mid < b for a, b in intervals):
            total += hi - lo
    return total


def iqe_bruteforce(x: np.ndarray, y: np.ndarray, dims: int) -> np.ndarray:
    """Components [N, K] of IQE for x, y [N, K·dims]."""
    n, k = x.shape[0], x.shape[1] // dims
    xr, yr = x.reshape(n, k, dims), y.reshape(n, k, dims)
    return np.array([[union_length_bruteforce(xr[i, j], yr[i, j]) for j in range(k)] for i in range(n)])


@pytest.fixture(params=["torch", "native"])
def iqe_impl(request, monkeypatch):
    """Runs a test with each CPU implementation of the interval-union length: the torch form and the C kernel
    (``native`` fails the test if the kernel cannot be built)."""
    monkeypatch.setenv("GCRL_IQE_KERNEL", request.param)
    return request.param


@pytest.mark.parametrize("kind", ["gaussian", "integer_ties"])
@pytest.mark.parametrize("rows_per_chunk", [8192, 5])  # 5: exercises the CPU chunk loop with a ragged last chunk
def test_iqe_components_equal_bruteforce_union_of_intervals(kind, rows_per_chunk, iqe_impl, monkeypatch):
    monkeypatch.setattr(qrl, "_ROWS_PER_CHUNK", rows_per_chunk)
    g = torch.Generator().manual_seed(1)
    if kind == "gaussian":
        x, y = torch.randn(13, 4 * 8, generator=g), torch.randn(13, 4 * 8, generator=g)
    else:  # many exact ties between starts, ends and empty intervals
        x = torch.randint(0, 4, (13, 4 * 8), generator=g).float()
        y = torch.randint(0, 4, (13, 4 * 8), generator=g).float()
    ours = qrl.iqe_components(x, y, 8).numpy()
    brute = iqe_bruteforce(x.numpy().astype(np.float64), y.numpy().astype(np.float64), 8)
    assert brute.max() > 1.0  # non-trivial unions
    np.testing.assert_allclose(ours, brute, rtol=1e-5, atol=1e-5)


def test_iqe_shared_source_equals_separate_calls_and_broadcasting():
    g = torch.Generator().manual_seed(2)
    x, y1, y2 = (torch.randn(6, 3 * 16, generator=g) for _ in range(3))
    a, b = qrl.iqe_components_shared(x, [y1, y2], 16)
    torch.testing.assert_close(a, qrl.iqe_components(x, y1, 16))
    torch.testing.assert_close(b, qrl.iqe_components(x, y2, 16))
    pd = qrl.iqe_components(x[:, None], x[None], 16)  # pairwise [6, 6, 3] by broadcasting
    torch.testing.assert_close(pd[2, 4], qrl.iqe_components(x[2], x[4], 16))
    assert pd.shape == (6, 6, 3)


@pytest.mark.parametrize("iqe_impl", ["native", "torch"])
def test_iqe_pairwise_equals_broadcasting_in_values_and_gradients(iqe_impl, monkeypatch):
    monkeypatch.setenv("GCRL_IQE_KERNEL", iqe_impl)
    g = torch.Generator().manual_seed(3)
    iqe = qrl.IQE(3, 16)
    x, y = torch.randn(7, 48, generator=g, requires_grad=True), torch.randn(5, 48, generator=g, requires_grad=True)
    weights = torch.randn(7, 5, generator=g)
    for max_elements in (1 << 22, 48 * 5 * 2):  # one chunk; two sources per chunk (the last one short)
        pairwise = qrl.IQE.reduce(iqe, qrl.iqe_components_pairwise(x, y, 16, max_elements=max_elements))
        broadcast = iqe(x[:, None], y[None])
        torch.testing.assert_close(pairwise, broadcast, rtol=0, atol=0)
        grads = torch.autograd.grad((pairwise * weights).sum(), (x, y))
        expected = torch.autograd.grad((broadcast * weights).sum(), (x, y))
        for got, want in zip(grads, expected):
            torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    assert iqe.pairwise(x, y).shape == (7, 5)


def test_iqe_custom_backward_passes_gradcheck():
    g = torch.Generator().manual_seed(3)
    x = torch.randn(7, 16, dtype=torch.float64, generator=g, requires_grad=True)
    y1 = torch.randn(2, 7, 16, dtype=torch.float64, generator=g, requires_grad=True)  # two partners share x's sort
    assert torch.autograd.gradcheck(qrl._IntervalUnionLength.apply, (x, y1), eps=1e-6, atol=1e-5)


def test_iqe_gradient_equals_autograd_of_plain_formula(iqe_impl):
    """The analytic backward against autograd through a plain sort + cummax formulation of the same value."""
    g = torch.Generator().manual_seed(4)
    x = torch.randn(64, 128, generator=g, requires_grad=True)
    y = torch.randn(64, 128, generator=g, requires_grad=True)
    w = torch.randn(64, 4, generator=g)
    ours = qrl.iqe_components(x, y, 32)
    gx, gy = torch.autograd.grad((ours * w).sum(), [x, y])
    s, o = x.unflatten(-1, (4, 32)).sort(-1)
    m = torch.maximum(x, y).unflatten(-1, (4, 32)).gather(-1, o).cummax(-1).values
    plain = m[..., -1] - s[..., 0] - (s[..., 1:] - m[..., :-1]).clamp_min(0).sum(-1)
    px, py = torch.autograd.grad((plain * w).sum(), [x, y])
    torch.testing.assert_close(ours, plain)
    torch.testing.assert_close(gx, px)
    torch.testing.assert_close(gy, py)


@pytest.mark.parametrize("threads", [1, 3])
def test_iqe_c_kernel_equals_torch_form_values_and_gradients(threads, monkeypatch):
    """The C kernel against the torch form on several partners sharing one sort, also with rows split over
    threads (ragged split); ties are absent, so the (sub)gradients are unique and must agree exactly."""
    monkeypatch.setattr(iqe_native, "_ROWS_PER_THREAD_MIN", 10)
    monkeypatch.setenv("GCRL_IQE_KERNEL", "native")
    g = torch.Generator().manual_seed(6)
    previous_threads = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for rows, dims, partners in [(257, 8, 1), (101, 16, 3), (64, 64, 2), (50, 13, 2), (20, 200, 1)]:
            x = torch.randn(rows, dims, generator=g, requires_grad=True)
            y = torch.randn(partners, rows, dims, generator=g, requires_grad=True)
            w = torch.randn(partners, rows, generator=g)
            native = iqe_native.interval_union_length(x, y)
            reference = qrl._IntervalUnionLength.apply(x, y)
            grads_native = torch.autograd.grad((native * w).sum(), [x, y])
            grads_reference = torch.autograd.grad((reference * w).sum(), [x, y])
            torch.testing.assert_close(native, reference, rtol=0, atol=2e-6)
            for a, b in zip(grads_native, grads_reference):
                torch.testing.assert_close(a, b, rtol=0, atol=1e-6)
            assert (native >= 0).all()
    finally:
        torch.set_num_threads(previous_threads)


def test_iqe_c_kernel_is_a_proper_torch_operator_that_compiles_without_a_graph_break(monkeypatch):
    """torch.library's own checks (schema, fake / meta implementation, autograd registration, AOT dispatch), then
    torch.compile with ``fullgraph=True`` (which raises on any graph break) gives the eager values and gradients."""
    monkeypatch.setenv("GCRL_IQE_KERNEL", "native")
    g = torch.Generator().manual_seed(3)
    x = torch.randn(40, 16, generator=g, requires_grad=True)
    y = torch.randn(2, 40, 16, generator=g, requires_grad=True)
    torch.library.opcheck(iqe_native.iqe_union_length, (x, y))

    def distance(x, y):
        return (iqe_native.interval_union_length(x, y) * 2.0).sum()

    compiled = torch.compile(distance, fullgraph=True, backend="aot_eager")
    eager_value, eager_grads = distance(x, y), torch.autograd.grad(distance(x, y), [x, y])
    value = compiled(x, y)
    grads = torch.autograd.grad(value, [x, y])
    torch.testing.assert_close(value, eager_value)
    for a, b in zip(grads, eager_grads):
        torch.testing.assert_close(a, b)


def test_iqe_kernel_selection_and_fallback(tmp_path, monkeypatch):
    monkeypatch.setenv("GCRL_IQE_KERNEL", "fast")
    with pytest.raises(ValueError, match="valid values are auto, native, torch"):
        iqe_native.mode()
    monkeypatch.setenv("GCRL_IQE_KERNEL", "torch")
    assert not iqe_native.supports(torch.zeros(2, 8))
    # a machine without a working compiler: auto falls back to the torch form with a warning, native refuses
    monkeypatch.setattr(iqe_native, "_library", None)
    monkeypatch.setattr(iqe_native, "_build_error", None)
    monkeypatch.setenv("GCRL_KERNEL_CACHE", str(tmp_path))
    monkeypatch.setenv("CC", "/bin/false")
    monkeypatch.setenv("GCRL_IQE_KERNEL", "auto")
    with pytest.warns(RuntimeWarning, match="using the torch form"):
        assert iqe_native.library() is None
    x = torch.randn(5, 16)
    torch.testing.assert_close(qrl.iqe_components(x, x.flip(0), 8).sum(-1) >= 0, torch.ones(5, dtype=torch.bool))
    monkeypatch.setenv("GCRL_IQE_KERNEL", "native")
    with pytest.raises(RuntimeError, match="IQE C kernel is unavailable"):
        iqe_native.library()


def test_iqe_maxmean_reduction_and_alpha_init():
    head = qrl.IQE(4, 8)
    assert head.raw_alpha.item() == -1.0
    g = torch.Generator().manual_seed(5)
    x, y = torch.randn(10, 32, generator=g), torch.randn(10, 32, generator=g)
    comps = torch.tensor(iqe_bruteforce(x.numpy().astype(np.float64), y.numpy().astype(np.float64), 8),
                         dtype=torch.float32)
    alpha = 1 / (1 + np.exp(1.0))
    expected = alpha * comps.max(-1).values + (1 - alpha) * comps.mean(-1)
    torch.testing.assert_close(head(x, y), expected, rtol=1e-5, atol=1e-5)


# ----------------------------------------------------------------------------------------------------------------------
# quasimetric properties (hypothesis)
# ----------------------------------------------------------------------------------------------------------------------

_vec = st.lists(st.floats(-5, 5, allow_nan=False, width=32), min_size=16, max_size=16)


@settings(max_examples=60, deadline=None)
@given(_vec, _vec, _vec)
def test_iqe_is_a_quasimetric(a, b, c):
    head = qrl.IQE(2, 8)
    x, y, z = (torch.tensor(v).view(1, 16) for v in (a, b, c))
    assert head(x, x).item() == 0.0
    assert head(x, y).item() >= 0.0
    assert head(x, z).item() <= head(x, y).item() + head(y, z).item() + 1e-4


def test_iqe_is_asymmetric():
    head = qrl.IQE(1, 4)
    x = torch.tensor([[0.0, 0.0, 0.0, 0.0]])
    y = torch.tensor([[1.0, 2.0, 0.0, 0.0]])
    # components: [0,1]∪[0,2] → 2 one way, empty the other way
    assert head(x, y).item() == pytest.approx(2.0)
    assert head(y, x).item() == 0.0


# ----------------------------------------------------------------------------------------------------------------------
# the loss: λ ascent, gradient routing, policy contract, profiles
# ----------------------------------------------------------------------------------------------------------------------

def _smoke_cfg(**loss_overrides) -> dict:
    cfg = copy.deepcopy(qrl.PROFILES["smoke"])
    cfg["method"] = "qrl"
    cfg["loss"].update(loss_overrides)
    return cfg


def _batch(b: int = 64, seed: int = 0, same_next: bool = False) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(b, 4, generator=g)
    nxt = obs.clone() if same_next else torch.randn(b, 4, generator=g) * 5
    return TensorDict({"observation": obs, "action": torch.rand(b, 2, generator=g) * 2 - 1,
                       ("next", "observation"): nxt, "goal": torch.randn(b, 4, generator=g)}, [b])


def _step(agent, batch) -> TensorDict:
    """One update exactly as the training loop does it."""
    return update(agent, batch)[0]


def test_lambda_rises_while_violated_and_falls_when_slack():
    torch.manual_seed(0)
    agent = qrl.make_agent(_smoke_cfg(), 4, 4, 2, "cpu")
    lam0 = [c.lagrange_multiplier().item() for c in agent.loss_module.critics]
    assert lam0 == pytest.approx([0.01, 0.01])
    violated = _batch(same_next=False)  # far-apart s, s': d(s, s') ≫ 1 once the push has spread the latents
    lam_opts = [o for o in agent.optimizers if any(p is c.raw_lagrange for c in agent.loss_module.critics
                                                   for p in o.param_groups[0]["params"])]
    raw0 = [c.raw_lagrange.item() for c in agent.loss_module.critics]
    trace = []
    for _ in range(30):
        out = _step(agent, violated)
        assert (out["critic0/violation"] > 0) and (out["critic1/violation"] > 0)
        trace.append([c.lagrange_multiplier().item() for c in agent.loss_module.critics])
    assert np.all(np.diff(np.array([lam0] + trace), axis=0) > 0)  # λ rises at every step while violated
    # Adam with a constant-sign gradient moves λ_raw by ≲ lr (1e-2) per step: measured 0.246–0.249 in 30 steps
    moved = [c.raw_lagrange.item() - r for c, r in zip(agent.loss_module.critics, raw0)]
    assert all(0.2 <= m <= 0.31 for m in moved), moved
    lam_hi = trace[-1]
    # slack: s' = s gives d(s, s') = 0, violation = −ε² < 0 → the dual gradient flips sign at once (exactly
    # ε²·σ(λ_raw) on λ_raw) and λ falls at every step. The λ optimizers' Adam state is reset first: the violated
    # phase's moments (gradients ~10⁴× larger) would otherwise keep λ drifting up for many steps.
    for opt in lam_opts:
        opt.state.clear()
    slack = _batch(same_next=True)
    trace = [lam_hi]
    for _ in range(10):
        for opt in agent.optimizers:
            opt.zero_grad(set_to_none=True)
        out = agent.loss_module(slack)
        sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        for c in agent.loss_module.critics:
            assert c.raw_lagrange.grad.item() == pytest.approx(0.25**2 * torch.sigmoid(c.raw_lagrange).item(),
                                                               rel=1e-4)
        for opt in lam_opts:
            opt.step()
        assert out["critic0/violation"].item() == pytest.approx(-0.25**2)
        trace.append([c.lagrange_multiplier().item() for c in agent.loss_module.critics])
    trace = np.array(trace)
    assert np.all(np.diff(trace, axis=0) < 0), trace[[0, -1]]


def test_constraint_gradient_signs_descent_for_critic_ascent_for_lambda():
    torch.manual_seed(0)
    loss = qrl.build_loss(_smoke_cfg(), 4, 4, 2, "cpu")
    out = loss(_batch())
    critic = loss.critics[0]
    (out["loss_critic0_constraint"]).backward()
    violation = out["critic0/violation"].item()
    lam = critic.lagrange_multiplier().item()
    dlam_draw = torch.sigmoid(critic.raw_lagrange).item()
    # d(−λ·v)/dλ_raw = −v·σ(λ_raw): gradient descent on λ_raw then *raises* λ when v > 0 (ascent on L)
    assert critic.raw_lagrange.grad.item() == pytest.approx(-violation * dlam_draw, rel=1e-5)
    # the critic sees +λ·∂v/∂θ: compare with the gradient of λ·v computed directly
    enc_grad = critic.encoder[0].weight.grad.clone()
    critic.zero_grad()
    d_local = critic.distance(_batch()["observation"], _batch()["next", "observation"])
    (lam * ((d_local - 1).relu().square().mean() - 0.25**2)).backward()
    torch.testing.assert_close(enc_grad, critic.encoder[0].weight.grad, rtol=1e-4, atol=1e-7)


def test_gradient_routing_between_terms():
    torch.manual_seed(0)
    agent = qrl.make_agent(_smoke_cfg(), 4, 4, 2, "cpu")
    batch = _batch()
    for _ in range(5):  # at init T is the identity (zero last layer), so the actor term has no action gradient yet
        _step(agent, batch)
    loss = agent.loss_module
    critic_params = [p for c in loss.critics for p in c.parameters()]
    actor_params = list(loss.actor.parameters())

    def grads(key):
        loss.zero_grad(set_to_none=True)
        loss(batch)[key].backward()
        return ([p.grad is not None and p.grad.abs().sum().item() > 0 for p in critic_params],
                [p.grad is not None and p.grad.abs().sum().item() > 0 for p in actor_params])

    c, a = grads("loss_actor")  # critic frozen for the actor term
    assert not any(c) and any(a)
    c, a = grads("loss_bc")
    assert not any(c) and any(a)
    c, a = grads("loss_critic0_push")  # critic 0's encoder/projector/α only; not critic 1, not the actor
    n0 = len(list(loss.critics[0].parameters()))
    assert any(c[:n0]) and not any(c[n0:]) and not any(a)
    c, a = grads("loss_critic1_dynamics")  # reaches critic 1's dynamics and encoder
    crit1 = dict(loss.critics[1].named_parameters())
    assert crit1["dynamics.0.weight"].grad.abs().sum() > 0 and crit1["encoder.0.weight"].grad.abs().sum() > 0
    assert not any(a)


def test_loss_equals_a_straightforward_implementation():
    """Every loss term equals the official computation structure (projector re-applied per distance, endpoint-sort
    IQE through plain autograd, separate actor calls): reused projections and the custom IQE change nothing."""
    from bench.perf import qrl as perf
    torch.manual_seed(0)
    agent = qrl.make_agent(_smoke_cfg(), 4, 4, 2, "cpu")
    for _ in range(3):
        _step(agent, _batch())
    ours = agent.loss_module
    ref = perf.OfficialStructureLoss(list(ours.critics), ours.actor, qrl.PROFILES["smoke"]["loss"])
    batch = _batch(seed=1)
    torch.manual_seed(1)
    a = ours(batch)
    torch.manual_seed(1)
    b = ref(batch)
    keys = [k for k in a.keys() if k.startswith("loss_")]
    assert len(keys) == 8
    for k in keys:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-5)
    ga = torch.autograd.grad(sum(a[k] for k in keys), list(ours.parameters()), allow_unused=True)
    gb = torch.autograd.grad(sum(b[k] for k in keys), list(ours.parameters()), allow_unused=True)
    for x, y in zip(ga, gb):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5)


def test_dynamics_starts_as_identity_and_actor_starts_centred():
    torch.manual_seed(0)
    loss = qrl.build_loss(_smoke_cfg(), 4, 4, 2, "cpu")
    z = torch.randn(5, 16)
    torch.testing.assert_close(loss.critics[0].predict_next(z, torch.rand(5, 2)), z)
    loc, scale = loss.actor(torch.randn(5, 4), torch.randn(5, 4))
    assert torch.all(loc == 0) and torch.allclose(scale, torch.full_like(scale, np.log(2) + 1e-4))


def test_bc_log_prob_matches_torchrl_tanh_normal_inside_the_clip():
    g = torch.Generator().manual_seed(6)
    loc, scale = torch.randn(50, 2, generator=g), torch.rand(50, 2, generator=g) + 0.1
    a = torch.rand(50, 2, generator=g) * 1.8 - 0.9
    ours = qrl.clipped_tanh_normal_log_prob(loc, scale, a)
    theirs = TanhNormal(loc, scale, low=-1.0, high=1.0).log_prob(a)
    torch.testing.assert_close(ours, theirs, rtol=1e-4, atol=1e-4)
    # at the boundary: finite, equal to the Gaussian tail mass over the clipped width
    edge = qrl.clipped_tanh_normal_log_prob(torch.zeros(1, 1), torch.ones(1, 1), torch.ones(1, 1))
    tail = torch.distributions.Normal(0.0, 1.0).cdf(torch.tensor(-np.arctanh(0.999))).log() - np.log(1e-3)
    torch.testing.assert_close(edge, tail.view(1).float(), rtol=1e-4, atol=1e-4)


def test_policy_contract_and_deterministic_mode():
    torch.manual_seed(0)
    agent = qrl.make_agent(_smoke_cfg(), 4, 4, 2, "cpu")
    for _ in range(3):
        _step(agent, _batch())
    td = TensorDict({"observation": torch.randn(8, 4), "goal": torch.randn(8, 4)}, [8])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        a1 = agent.policy(td.clone())["action"]
        a2 = agent.policy(td.clone())["action"]
    loc, _ = agent.loss_module.actor(td["observation"], td["goal"])
    assert a1.shape == (8, 2) and torch.equal(a1, a2)
    torch.testing.assert_close(a1, torch.tanh(loc))
    with set_exploration_type(ExplorationType.RANDOM):
        a3 = agent.policy(td.clone())["action"]
    assert a3.abs().max() <= 1 and not torch.equal(a3, a1)


def test_outputs_finite_and_optimizers_cover_every_parameter_once():
    torch.manual_seed(0)
    agent = qrl.make_agent(_smoke_cfg(), 4, 4, 2, "cpu")
    out = _step(agent, _batch())
    keys = {k for k in out.keys() if k.startswith("loss_")}
    assert keys == {f"loss_critic{k}_{t}" for k in (0, 1) for t in ("push", "constraint", "dynamics")} | {
        "loss_actor", "loss_bc"}
    assert all(torch.isfinite(v).all() for v in out.values())
    in_opts = [p for o in agent.optimizers for g in o.param_groups for p in g["params"]]
    assert len(in_opts) == len({id(p) for p in in_opts}) == len(list(agent.loss_module.parameters()))
    assert all(g["weight_decay"] == 0.0 for o in agent.optimizers for g in o.param_groups)


def test_actor_future_goals_adds_the_future_goal_term():
    """``loss.actor_future_goals`` (the official ``add_goal_as_future_state``): the value term averages the pessimistic
    distance over random goals and the batch's future goals, written out here step by step."""
    torch.manual_seed(0)
    agent = qrl.make_agent(_smoke_cfg(actor_future_goals=True), 4, 4, 2, "cpu")
    for _ in range(5):  # move T away from the identity so the action matters
        _step(agent, _batch())
    loss, batch = agent.loss_module, _batch(seed=3)
    s, s_next, g_future = batch["observation"], batch["next", "observation"], batch["goal"]
    torch.manual_seed(7)
    ours = loss(batch)["loss_actor"]
    torch.manual_seed(7)
    with torch.no_grad():
        loc, scale = loss.actor(torch.cat([s, s]), torch.cat([s_next.roll(1, 0), g_future]))
        action = torch.tanh(loc + scale * torch.randn_like(loc))
        per_critic = []
        for c in loss.critics:
            z = c.encoder(s)
            goals = c.projector(c.encoder(torch.cat([s_next.roll(1, 0), g_future])))
            per_critic.append(c.iqe(c.projector(c.predict_next(torch.cat([z, z]), action)), goals))
        expected = torch.stack(per_critic, -1).amax(-1).mean()
    torch.testing.assert_close(ours, expected, rtol=1e-5, atol=1e-5)
    loss.zero_grad(set_to_none=True)
    loss(batch)["loss_actor"].backward()  # still only the actor learns from the actor term
    assert all(p.grad is None or p.grad.abs().sum() == 0 for c in loss.critics for p in c.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in loss.actor.parameters())


def test_push_near_goals_adds_the_input_space_nearest_pairs():
    """``loss.push_near_goals = n``: the push averages softplus_β(o − d) over the random pairs (s_i, s'_{i−1}) and, for
    each i, the n next-states s'_j (j ≠ i) nearest to s_i in input space — found here by a brute-force search."""
    torch.manual_seed(0)
    n = 3
    agent = qrl.make_agent(_smoke_cfg(push_near_goals=n), 4, 4, 2, "cpu")
    loss, batch = agent.loss_module, _batch(b=16, seed=2)
    s, s_next = batch["observation"], batch["next", "observation"]
    out = loss(batch)
    with torch.no_grad():
        for k, c in enumerate(loss.critics):
            pairs = [(i, (i - 1) % 16) for i in range(16)]
            for i in range(16):
                gaps = sorted((float((s[i] - s_next[j]).norm()), j) for j in range(16) if j != i)
                pairs += [(i, j) for _, j in gaps[:n]]
            d = torch.stack([c.distance(s[i], s_next[j]) for i, j in pairs])
            expected = torch.nn.functional.softplus(loss.offset - d, beta=loss.beta).mean()
            torch.testing.assert_close(out[f"loss_critic{k}_push"], expected, rtol=1e-5, atol=1e-5)
    off = qrl.make_agent(_smoke_cfg(), 4, 4, 2, "cpu").loss_module
    assert off.push_near_goals == 0 and off._near_goal_indices(s, s_next) == []  # the recipe: random pairs only


def test_opt_in_switches_are_settable_but_absent_from_every_profile():
    """The registry's ``optional_keys`` of QRL can be set from the command line; no profile lists them, so a run without them keeps
    the config hash its record was written with; a misspelt key still fails and names the valid ones."""
    from bench.experiments import maze2d
    from bench.core.records import config_hash

    for dotted in registry.get("qrl").optional_keys:
        section, key = dotted.split(".")
        assert all(key not in prof[section] for prof in qrl.PROFILES.values())
    plain = maze2d.resolve("qrl", "umaze", "quick", 0)
    assert config_hash(plain) == config_hash(maze2d.resolve("qrl", "umaze", "quick", 0, []))
    cfg = maze2d.resolve("qrl", "umaze", "quick", 0, ["loss.push_near_goals=16", 'optim.cosine_decay=["actor_lr"]'])
    assert cfg["loss"]["push_near_goals"] == 16 and cfg["optim"]["cosine_decay"] == ["actor_lr"]
    assert config_hash(cfg) != config_hash(plain)
    with pytest.raises(KeyError, match="valid: .*push_near_goals"):
        maze2d.resolve("qrl", "umaze", "quick", 0, ["loss.push_near=16"])
    with pytest.raises(KeyError, match="'loss' is not in <top>"):
        maze2d.resolve("gcbc", "umaze", "quick", 0, ["loss.push_near_goals=16"])  # QRL's switches only


def test_fixed_alpha_holds_the_maxmean_mix_and_is_not_trained():
    cfg = _smoke_cfg()
    cfg["model"]["iqe_fixed_alpha"] = 0.25
    agent = qrl.make_agent(cfg, 4, 4, 2, "cpu")
    trained = {id(p) for o in agent.optimizers for g in o.param_groups for p in g["params"]}
    for critic in agent.loss_module.critics:
        assert torch.sigmoid(critic.iqe.raw_alpha).item() == pytest.approx(0.25)
        assert id(critic.iqe.raw_alpha) not in trained and not critic.iqe.raw_alpha.requires_grad
    _step(agent, _batch())
    assert all(torch.sigmoid(c.iqe.raw_alpha).item() == pytest.approx(0.25) for c in agent.loss_module.critics)
    x, y = torch.randn(5, 8 * 4), torch.randn(5, 8 * 4)
    head = agent.loss_module.critics[0].iqe
    comps = qrl.iqe_components(x, y, head.dim_per_component)
    torch.testing.assert_close(head(x, y), 0.25 * comps.amax(-1) + 0.75 * comps.mean(-1))
    cfg["model"]["iqe_fixed_alpha"] = 1.0
    with pytest.raises(ValueError, match=r"iqe_fixed_alpha must lie in \(0, 1\)"):
        qrl.make_agent(cfg, 4, 4, 2, "cpu")


def test_cosine_decay_of_chosen_learning_rates():
    cfg = _smoke_cfg()
    cfg["train"]["steps"] = 10
    cfg["optim"]["cosine_decay"] = ["actor_lr", "critic_lr"]
    agent = qrl.make_agent(cfg, 4, 4, 2, "cpu")
    lrs = qrl.effective_lrs(cfg)
    critic_opt, lambda_opt, actor_opt = agent.optimizers[0], agent.optimizers[1], agent.optimizers[-1]
    agent.on_step(5)
    assert actor_opt.param_groups[0]["lr"] == pytest.approx(lrs["actor_lr"] * 0.5)
    assert critic_opt.param_groups[0]["lr"] == pytest.approx(lrs["critic_lr"] * 0.5)
    assert lambda_opt.param_groups[0]["lr"] == pytest.approx(lrs["lambda_lr"])  # not listed: constant
    agent.on_step(10)
    assert actor_opt.param_groups[0]["lr"] == pytest.approx(0.0, abs=1e-15)
    assert qrl.make_agent(_smoke_cfg(), 4, 4, 2, "cpu").on_step is None  # paper/smoke: constant lrs, no hook
    cfg["optim"]["cosine_decay"] = ["actor"]
    with pytest.raises(ValueError, match="unknown lr.*valid: critic_lr, lambda_lr, actor_lr"):
        qrl.make_agent(cfg, 4, 4, 2, "cpu")


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="no CUDA device on this machine"))])
def test_runs_on_device_and_bf16(device):
    cfg = _smoke_cfg()
    cfg["model"]["autocast"] = "bf16"
    agent = qrl.make_agent(cfg, 4, 4, 2, device)
    out = _step(agent, _batch().to(device))
    assert all(torch.isfinite(v).all() and v.device.type == device for v in out.values())


def test_profiles_paper_is_published_and_quick_budget_rule():
    p = qrl.PROFILES["paper"]
    assert p["train"]["batch_size"] == 4096 and p["train"]["steps"] == 200_000
    assert p["model"]["encoder_hidden"] == [1024] * 3 and p["model"]["latent_dim"] == 256
    assert p["model"]["projector_hidden"] == [1024] * 2 and p["model"]["dynamics_hidden"] == [1024] * 3
    assert p["model"]["iqe_components"] * p["model"]["iqe_dim_per_component"] == 2048
    assert p["model"]["iqe_dim_per_component"] == 32 and p["model"]["actor_hidden"] == [1024] * 4
    assert p["loss"] == {"softplus_beta": 0.01, "softplus_offset": 500.0, "epsilon": 0.25, "step_cost": 1.0,
                         "init_lambda": 0.01, "dynamics_weight": 1.0, "bc_weight": 0.05, "bc_clip": 0.999}
    assert qrl.effective_lrs(p) == {"critic_lr": 5e-4, "lambda_lr": 1e-2, "actor_lr": 3e-5}
    q = copy.deepcopy(qrl.PROFILES["quick"])
    lrs = qrl.effective_lrs(q)
    assert lrs["lambda_lr"] == pytest.approx(1e-2 * 200_000 / q["train"]["steps"])
    q["train"]["steps"] = 200_000  # the rule reduces to the paper at the paper's budget
    assert qrl.effective_lrs(q)["lambda_lr"] == pytest.approx(1e-2)
    q["train"]["steps"] = 0  # an untrained baseline (the smoke-run test's reference) still builds
    assert qrl.effective_lrs(q)["lambda_lr"] == pytest.approx(1e-2 * 200_000)
    for name in ("paper", "quick", "smoke"):
        prof = qrl.PROFILES[name]
        assert {"train", "sampler", "model", "optim", "loss"} <= set(prof)
        # the authors' future-goal law (quasimetric_rl/data/base.py, Dataset.__getitem__): geometric, restricted to
        # the episode's rest and renormalised
        assert prof["sampler"]["goals"] == {"goal": {"kind": "future", "gamma": 0.99, "truncate": True}}


# ----------------------------------------------------------------------------------------------------------------------
# theory: on a deterministic directed graph with unit costs QRL's critic recovers shortest-path distances
# ----------------------------------------------------------------------------------------------------------------------

# measured bounds (see the test docstrings); a few hundredths below the worst measured seed
GRAPH_BOUNDS = {"fast_rho": 0.8, "fast_mae": 0.75, "slow_rho": 0.92, "slow_mae": 0.9}


def _graph():
    """12 nodes: a one-way ring 0→1→…→11→0 plus one-way chords; true distances by BFS."""
    n = 12
    edges = [(i, (i + 1) % n) for i in range(n)] + [(0, 6), (3, 9), (8, 2)]
    adj = {i: [b for a, b in edges if a == i] for i in range(n)}
    dist = np.full((n, n), np.inf)
    for s in range(n):
        dist[s, s] = 0
        q = deque([s])
        while q:
            u = q.popleft()
            for v in adj[u]:
                if dist[s, v] == np.inf:
                    dist[s, v] = dist[s, u] + 1
                    q.append(v)
    return n, np.array(edges), dist


def train_graph_critic(steps: int, seed: int = 0, lr: float = 3e-3, lambda_lr: float = 0.1):
    """Critic only (push + λ-constraint; no dynamics, no actor) on uniformly sampled edges of ``_graph()``."""
    n, edges, dist = _graph()
    torch.manual_seed(seed)
    cfg = _smoke_cfg(softplus_beta=0.1, softplus_offset=15.0, dynamics_weight=0.0)  # online defaults: d* ≤ 15
    cfg["model"].update({"num_critics": 1, "encoder_hidden": [64, 64], "latent_dim": 32, "projector_hidden": [64],
                         "iqe_components": 8, "iqe_dim_per_component": 8})
    loss = qrl.build_loss(cfg, n, n, 1, "cpu")
    critic = loss.critics[0]
    opt = torch.optim.AdamW(critic.model_parameters(), lr=lr, weight_decay=0.0)
    opt_lam = torch.optim.AdamW([critic.raw_lagrange], lr=lambda_lr, weight_decay=0.0)
    eye = torch.eye(n)
    g = torch.Generator().manual_seed(seed)
    edges_t = torch.as_tensor(edges)
    for _ in range(steps):
        e = edges_t[torch.randint(0, len(edges), (256,), generator=g)]
        (push, constraint, _), _, _ = loss._critic_terms(critic, eye[e[:, 0]], eye[e[:, 1]], torch.zeros(256, 1))
        opt.zero_grad()
        opt_lam.zero_grad()
        (push + constraint).backward()
        opt.step()
        opt_lam.step()
    with torch.no_grad():
        learned = critic.distance(eye[:, None].expand(n, n, n), eye[None].expand(n, n, n)).numpy()
    off = ~np.eye(n, dtype=bool)
    rho = spearmanr(learned[off], dist[off]).statistic
    mae = np.abs(learned[off] - dist[off]).mean()
    return learned, dist, rho, mae


def test_critic_recovers_shortest_paths_on_a_directed_graph():
    """Measured at 800 steps, seeds 0 / 1 / 2: Spearman 0.887 / 0.836 / 0.826, mean |error| 0.60 / 0.65 / 0.64."""
    learned, dist, rho, mae = train_graph_critic(steps=800)
    assert np.all(np.diag(learned) == 0.0)
    assert rho >= GRAPH_BOUNDS["fast_rho"], (rho, mae)
    assert mae <= GRAPH_BOUNDS["fast_mae"], (rho, mae)
    assert learned[0, 6] < 2.0 < learned[6, 0]  # chord 0→6 is one-way: d*(0,6) = 1, d*(6,0) = 6


@pytest.mark.slow
def test_critic_recovers_shortest_paths_on_a_directed_graph_long():
    """Measured at 3000 steps, seeds 0 / 1: Spearman 0.961 / 0.935, mean |error| 0.72 / 0.81 (the error grows with
    training: the ε = 0.25 slack lets one-step distances settle near 1.25, so long paths come out longer)."""
    learned, dist, rho, mae = train_graph_critic(steps=3000)
    assert rho >= GRAPH_BOUNDS["slow_rho"], (rho, mae)
    assert mae <= GRAPH_BOUNDS["slow_mae"], (rho, mae)


# ----------------------------------------------------------------------------------------------------------------------
# maze checks (fixtures from tests/conftest.py: a real 30k-step umaze dataset; bench.experiments.maze2d / bench.core.config)
# ----------------------------------------------------------------------------------------------------------------------

def test_learned_distance_tracks_maze_geodesic(umaze_data):
    """Critic-only training with the real sampler on umaze: d(s, g) orders state pairs like cell-BFS distance."""
    from bench.tasks.maze2d import replay
    from bench.tasks.maze2d import mazes
    torch.manual_seed(0)
    cfg = _smoke_cfg()
    cfg["model"].update({"num_critics": 1, "encoder_hidden": [128, 128], "latent_dim": 64, "projector_hidden": [128],
                         "iqe_components": 8, "iqe_dim_per_component": 16})
    loss = qrl.build_loss(cfg, 4, 4, 2, "cpu")
    critic = loss.critics[0]
    opt = torch.optim.AdamW(critic.model_parameters(), lr=2e-3, weight_decay=0.0)
    opt_lam = torch.optim.AdamW([critic.raw_lagrange], lr=0.1, weight_decay=0.0)
    sampler = replay.GoalConditionedSampler(umaze_data, {"goal": {"kind": "future", "gamma": 0.99}}, 256, seed=0)
    for _ in range(800):
        b = sampler.sample()
        (push, constraint, dynamics), _, _ = loss._critic_terms(critic, b["observation"], b["next", "observation"],
                                                                 b["action"])
        opt.zero_grad()
        opt_lam.zero_grad()
        (push + constraint + dynamics).backward()
        opt.step()
        opt_lam.step()
    g = torch.Generator().manual_seed(1)
    obs = umaze_data["observation"]
    i = torch.randint(0, obs.shape[0], (2000,), generator=g)
    j = torch.randint(0, obs.shape[0], (2000,), generator=g)
    with torch.no_grad():
        d = critic.distance(obs[i], obs[j]).numpy()
    geo = mazes.geodesic_distance(mazes.get_maze("umaze"), obs[i, :2].numpy(), obs[j, :2].numpy())
    rho = spearmanr(d, geo).statistic
    print(f"umaze critic-only: Spearman(d, geodesic) = {rho:.3f}")
    assert rho >= 0.85, rho  # measured 0.899 (seed 0, 800 steps, 30k-step umaze)


@pytest.mark.slow  # a learning check: 2,000 updates and 200 episodes, minutes on a busy 2-core machine
def test_qrl_smoke_run_beats_random(umaze_name, tmp_path: Path):
    """A shortened quick-profile run on the session's umaze dataset beats the untrained (centred) policy and the
    uniform-random one on multi-goal. Measured (2026-12-15, 2,000 steps, 100 episodes): 65.1 ± 9.0 (seed 0; 1,500
    steps: 59.0 / 60.0 for seeds 1 / 2) against −17.3 untrained; ~60–85 s on one thread. With the truncated goal law
    and the official update order (issue 14): 65.2 ± 8.9 (seed 0) against −17.3 untrained and −5.0 random."""
    from bench.experiments import maze2d
    common = ["dataset.size=30000", "eval.episodes=100", "train.eval_every=0", 'eval.protocols=["multi_goal"]']
    cfg = maze2d.resolve("qrl", "umaze", "quick", 0, common + ["train.steps=2000"])
    rec = maze2d.run(cfg, tmp_path / "qrl.json", quiet=True)
    cfg0 = maze2d.resolve("qrl", "umaze", "quick", 0, common + ["train.steps=0"])
    rec0 = maze2d.run(cfg0, tmp_path / "qrl0.json", quiet=True)
    assert rec["status"] == "ok", rec.get("failure")
    trained = rec["metrics"]["multi_goal"]["normalized_d4rl"]
    untrained = rec0["metrics"]["multi_goal"]["normalized_d4rl"]
    se = rec["metrics"]["multi_goal"]["normalized_d4rl_se"] + rec0["metrics"]["multi_goal"]["normalized_d4rl_se"]
    assert trained > untrained + 2 * se, (trained, untrained, se)
    from bench.tasks.maze2d import evaluate
    from bench.tasks.maze2d.mazes import get_maze
    rand = evaluate.evaluate(evaluate.random_policy(0), get_maze("umaze"), "multi_goal", 100, seed=cfg["eval"]["seed"])
    print(f"QRL smoke run (multi-goal, 100 episodes): trained {trained:.1f} ± "
          f"{rec['metrics']['multi_goal']['normalized_d4rl_se']:.1f}, untrained {untrained:.1f}, random "
          f"{rand['normalized_d4rl']:.1f}; training + evaluation {rec['wall_time_s']:.0f} s")
    assert trained > rand["normalized_d4rl"] + 2 * (rec["metrics"]["multi_goal"]["normalized_d4rl_se"]
                                                     + rand["normalized_d4rl_se"]), (trained, rand)


# ----------------------------------------------------------------------------------------------------------------------
# update order: the official trainer steps the critics before it builds the actor loss
# ----------------------------------------------------------------------------------------------------------------------

def _hand_critic_step(critics, batch, loss_cfg: dict, lrs: dict) -> None:
    """One descent–ascent step of each critic, written out: push + λ·violation + dynamics for the critic's model
    (λ held), −λ·violation for λ_raw (violation held); torch's default AdamW (not the fused one the agent uses)."""
    s, s_next, a = batch["observation"], batch["next", "observation"], batch["action"]
    beta, offset, eps = loss_cfg["softplus_beta"], loss_cfg["softplus_offset"], loss_cfg["epsilon"]
    for critic in critics:
        model = torch.optim.AdamW(critic.model_parameters(), lr=lrs["critic_lr"], weight_decay=0.0)
        dual = torch.optim.AdamW([critic.raw_lagrange], lr=lrs["lambda_lr"], weight_decay=0.0)
        h, iqe = critic.projector, critic.iqe
        z, z_next = critic.encoder(s), critic.encoder(s_next)
        push = torch.nn.functional.softplus(offset - iqe(h(z), h(z_next.roll(1, 0))), beta=beta).mean()
        violation = (iqe(h(z), h(z_next)) - loss_cfg["step_cost"]).relu().square().mean() - eps**2
        z_pred = z + critic.dynamics(torch.cat([z, a], -1))
        dyn = 0.5 * (iqe(h(z_pred), h(z_next)).square() + iqe(h(z_next), h(z_pred)).square()).mean()
        lam = critic.lagrange_multiplier()
        model.zero_grad()
        dual.zero_grad()
        (push + lam.detach() * violation + loss_cfg["dynamics_weight"] * dyn - lam * violation.detach()).backward()
        model.step()
        dual.step()


def _hand_actor_grad(actor, critics, latents, batch, xi, loss_cfg: dict) -> list[torch.Tensor]:
    """The actor's gradient against ``critics`` as given, with the latents ``(z, z')`` given: the pessimistic
    distance from ẑ' = z + T([z, tanh(μ + σξ)]) to the random goal z'_{i−1}, plus BC on the future goals."""
    s, s_next, a, g = batch["observation"], batch["next", "observation"], batch["action"], batch["goal"]
    loc, scale = actor(s, s_next.roll(1, 0))
    action = torch.tanh(loc + scale * xi)
    dists = []
    for critic, (z, z_next) in zip(critics, latents):
        z_pred = z + critic.dynamics(torch.cat([z, action], -1))
        dists.append(critic.iqe(critic.projector(z_pred), critic.projector(z_next.roll(1, 0))))
    loc_bc, scale_bc = actor(s, g)
    bc = qrl.clipped_tanh_normal_log_prob(loc_bc, scale_bc, a, loss_cfg["bc_clip"]).mean()
    loss = torch.stack(dists, -1).amax(-1).mean() - loss_cfg["bc_weight"] * bc
    return list(torch.autograd.grad(loss, list(actor.parameters())))


def test_official_update_order_actor_sees_the_stepped_critics():
    """``optim.update_order = "official"``: the actor's gradient equals one computed by hand against the critics
    after their step (latents from before it), in float64 with the same weights and batch; the joint order's equals
    the hand gradient against the critics before the step, and the two orders differ."""
    torch.manual_seed(0)
    warm = qrl.make_agent(_smoke_cfg(), 4, 4, 2, "cpu")
    for i in range(5):  # the dynamics' last layer starts at zero, so the value term has no action gradient yet
        _step(warm, _batch(seed=10 + i))
    state = copy.deepcopy(warm.loss_module.state_dict())

    def agent_with(order: str):
        cfg = _smoke_cfg()
        cfg["optim"]["update_order"] = order
        agent = qrl.make_agent(cfg, 4, 4, 2, "cpu")
        agent.loss_module.load_state_dict(state)
        agent.loss_module.double()  # the optimizers hold the same Parameter objects
        return agent, cfg

    batch = _batch(seed=1).apply(lambda t: t.double())
    grads, stepped = {}, {}
    for order in ("official", "joint"):
        agent, cfg = agent_with(order)
        assert (agent.update is not None) == (order == "official")
        before = copy.deepcopy(agent.loss_module)
        torch.manual_seed(7)  # the actor's reparameterisation noise is the step's only random draw
        _step(agent, batch)
        grads[order] = [p.grad.clone() for p in agent.loss_module.actor.parameters()]
        stepped[order] = agent.loss_module.critics
    assert all(g.dtype == torch.float64 for g in grads["official"])
    lc, lrs = cfg["loss"], qrl.effective_lrs(cfg)
    with torch.no_grad():
        latents = [(c.encoder(batch["observation"]), c.encoder(batch["next", "observation"])) for c in before.critics]
    torch.manual_seed(7)
    xi = torch.randn(batch.shape[0], 2, dtype=torch.float64)
    after = copy.deepcopy(before.critics)
    _hand_critic_step(after, batch, lc, lrs)
    for mine, hand in zip(stepped["official"].parameters(), after.parameters()):  # the critic step itself
        torch.testing.assert_close(mine, hand, rtol=1e-12, atol=1e-14)
    for p in list(after.parameters()) + list(before.critics.parameters()):
        p.requires_grad_(False)
    hand_new = _hand_actor_grad(before.actor, after, latents, batch, xi, lc)
    hand_old = _hand_actor_grad(before.actor, before.critics, latents, batch, xi, lc)

    def rel(x, y):
        return (torch.cat([a.flatten() - b.flatten() for a, b in zip(x, y)]).norm()
                / torch.cat([b.flatten() for b in y]).norm()).item()

    print(f"official vs hand (stepped critics) {rel(grads['official'], hand_new):.1e}; joint vs hand (critics "
          f"before the step) {rel(grads['joint'], hand_old):.1e}; "
          f"official vs joint {rel(grads['official'], grads['joint']):.1e}")
    for mine, hand in zip(grads["official"], hand_new):
        torch.testing.assert_close(mine, hand, rtol=1e-10, atol=1e-12)
    for mine, hand in zip(grads["joint"], hand_old):
        torch.testing.assert_close(mine, hand, rtol=1e-10, atol=1e-12)
    assert rel(grads["official"], grads["joint"]) > 1e-3


def test_update_order_is_checked_and_profiles_use_the_official_order():
    cfg = _smoke_cfg()
    cfg["optim"]["update_order"] = "sequential"
    with pytest.raises(ValueError, match="optim.update_order: unknown order 'sequential'; valid: official, joint"):
        qrl.make_agent(cfg, 4, 4, 2, "cpu")
    for name in ("paper", "quick", "smoke"):
        assert qrl.PROFILES[name]["optim"]["update_order"] == "official"
