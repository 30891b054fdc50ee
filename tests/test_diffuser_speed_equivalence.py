"""The CPU kernels of algos/diffuser.py's temporal U-Net (every convolution one im2col GEMM, GroupNorm + one-exp Mish
in one autograd node per block, one GEMM for all blocks' time projections), the foreach EMA and the fused Adam: the
same function as before them.

The reference is a frozen copy of the module chain and of the loss as they were written before (the authors'
TemporalUnet in nn.Conv1d / nn.GroupNorm / nn.Mish modules). With the same weights, batch, timesteps and noise the loss
and every parameter gradient agree to float32 rounding: |Δ| ≤ 1e-5 of the largest gradient + 1e-4 of the entry
(measured: ≤ 1.4e-7 against gradients of 0.16 on the quick shapes), a tolerance that a change of one weight by 1e-3 of
its size already breaks. Off the fused devices (a GPU) the network is the chain, bit for bit. The state_dict keys are
the reference's, in its order, so kept weights of earlier runs load."""
from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from algos import diffuser as D


# ----------------------------------------------------------------------------------------------------------------------
# the reference: the module chain before the CPU kernels (frozen: it must not follow later edits of the module)
# ----------------------------------------------------------------------------------------------------------------------

class RefTimeEmbedding(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def forward(self, t):
        half = self.dim // 2
        freqs = torch.exp(-math.log(10000.0) * torch.arange(half) / (half - 1))
        arg = t.float()[:, None] * freqs[None, :]
        return torch.cat([arg.sin(), arg.cos()], dim=-1)


class RefConv1dBlock(nn.Sequential):
    def __init__(self, c_in, c_out, k, groups):
        super().__init__(nn.Conv1d(c_in, c_out, k, padding=k // 2), nn.GroupNorm(groups, c_out), nn.Mish())


class RefResidualBlock(nn.Module):
    def __init__(self, c_in, c_out, embed_dim, k, groups):
        super().__init__()
        self.block1, self.block2 = RefConv1dBlock(c_in, c_out, k, groups), RefConv1dBlock(c_out, c_out, k, groups)
        self.time = nn.Sequential(nn.Mish(), nn.Linear(embed_dim, c_out))
        self.skip = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x, t_emb):
        return self.block2(self.block1(x) + self.time(t_emb)[:, :, None]) + self.skip(x)


class RefTemporalUnet(nn.Module):
    def __init__(self, transition_dim, dim, dim_mults, k=5, groups=8):
        super().__init__()
        dims = [transition_dim, *(dim * m for m in dim_mults)]
        in_out = list(zip(dims[:-1], dims[1:]))
        self.time_mlp = nn.Sequential(RefTimeEmbedding(dim), nn.Linear(dim, 4 * dim), nn.Mish(),
                                      nn.Linear(4 * dim, dim))
        self.downs = nn.ModuleList(
            nn.ModuleList([RefResidualBlock(a, b, dim, k, groups), RefResidualBlock(b, b, dim, k, groups),
                           nn.Conv1d(b, b, 3, 2, 1) if i < len(in_out) - 1 else nn.Identity()])
            for i, (a, b) in enumerate(in_out))
        self.mid1 = RefResidualBlock(dims[-1], dims[-1], dim, k, groups)
        self.mid2 = RefResidualBlock(dims[-1], dims[-1], dim, k, groups)
        self.ups = nn.ModuleList(
            nn.ModuleList([RefResidualBlock(2 * b, a, dim, k, groups), RefResidualBlock(a, a, dim, k, groups),
                           nn.ConvTranspose1d(a, a, 4, 2, 1)])
            for a, b in reversed(in_out[1:]))
        self.final = nn.Sequential(RefConv1dBlock(dim, dim, k, groups), nn.Conv1d(dim, transition_dim, 1))

    def forward(self, x, t):
        x, t_emb, hs = x.transpose(1, 2), self.time_mlp(t), []
        for res1, res2, down in self.downs:
            x = res2(res1(x, t_emb), t_emb)
            hs.append(x)
            x = down(x)
        x = self.mid2(self.mid1(x, t_emb), t_emb)
        for res1, res2, up in self.ups:
            x = up(res2(res1(torch.cat([x, hs.pop()], dim=1), t_emb), t_emb))
        return self.final(x).transpose(1, 2)


def ref_loss(L: D.DiffuserLoss, net: nn.Module, x0, t, noise):
    """``DiffuserLoss.diffusion_loss`` as it was (apply_conditioning by clone and slice assignment)."""
    a = L.act_dim

    def inpaint(x, values):
        x = x.clone()
        for h, v in values.items():
            x[:, h, a:] = v
        return x

    rows = (0, x0.shape[1] - 1)
    x_t = L.sqrt_alphas_cumprod[t][:, None, None] * x0 + L.sqrt_one_minus_alphas_cumprod[t][:, None, None] * noise
    pred = net(inpaint(x_t, {h: x0[:, h, a:] for h in rows}), t)
    target = noise if L.predict_epsilon else x0
    pred = inpaint(pred, {h: target[:, h, a:] for h in rows})
    err = (pred - target) ** 2
    return (err * L.loss_weights).mean(), (err[:, 0, :a] / L.loss_weights[0, :a]).mean()


# ----------------------------------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------------------------------

A, O = 2, 4  # Maze2D: actions, observations
# (rows, dim, dim_mults, kernel, groups, batch): the quick profile's three mazes (H = 128 / 256 / 384 at stride 4),
# the smoke profile, another kernel and group count, the paper width on a short window
SHAPES = {"quick-umaze": (32, 8, (1, 4, 8), 5, 8, 16), "quick-medium": (64, 8, (1, 4, 8), 5, 8, 16),
          "quick-large": (96, 8, (1, 4, 8), 5, 8, 16), "smoke": (32, 8, (1, 2), 5, 8, 8),
          "kernel3-groups4": (16, 8, (1, 2, 4), 3, 4, 4), "paper-width": (32, 32, (1, 4, 8), 5, 8, 2)}
OTHER_KEYS = ["betas", "alphas_cumprod", "alphas_cumprod_prev", "sqrt_alphas_cumprod", "sqrt_one_minus_alphas_cumprod",
              "sqrt_recip_alphas_cumprod", "sqrt_recipm1_alphas_cumprod", "posterior_variance",
              "posterior_log_variance_clipped", "posterior_mean_coef1", "posterior_mean_coef2", "loss_weights",
              "normalizer.mins", "normalizer.maxs", "normalizer.fitted"]  # DiffuserLoss's own, before the kernels


def pair(shape: str, seed: int = 0, **loss_kw):
    """``(loss module, reference network, batch)``: random weights (GroupNorm's affine too), the reference holding the
    same values through ``load_state_dict(strict=True)``."""
    rows, dim, mults, k, groups, batch = SHAPES[shape]
    L = D.DiffuserLoss(D.TemporalUnet(rows, A + O, dim, mults, k, groups), A, O, rows, 64, **loss_kw)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in L.network.parameters():
            p.add_(0.3 * p.abs().mean() * torch.randn(p.shape, generator=g) + 0.05 * torch.randn(p.shape, generator=g))
    ref = RefTemporalUnet(A + O, dim, mults, k, groups)
    ref.load_state_dict(L.network.state_dict(), strict=True)
    x0 = torch.rand(batch, rows, A + O, generator=g) * 2 - 1
    return L, ref, x0


def draws(L, x0, seed=1):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, L.n_timesteps, (x0.shape[0],), generator=g), torch.randn(x0.shape, generator=g)


def assert_grads_close(new: dict, ref: dict):
    """Every entry within 1e-5 of the largest reference gradient plus 1e-4 of its own size."""
    assert list(new) == list(ref)
    scale = max(g.abs().max().item() for g in ref.values())
    for name, g in ref.items():
        torch.testing.assert_close(new[name], g, rtol=1e-4, atol=1e-5 * scale, msg=lambda m: f"{name}: {m}")


def grads(module: nn.Module) -> dict:
    return {n: p.grad.clone() for n, p in module.named_parameters()}


# ----------------------------------------------------------------------------------------------------------------------
# the tests
# ----------------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("shape", list(SHAPES))
def test_state_dict_keys_are_the_module_chains(shape):
    L, ref, _ = pair(shape)
    assert list(L.network.state_dict()) == list(ref.state_dict())
    assert all(L.network.state_dict()[k].shape == v.shape for k, v in ref.state_dict().items())
    nets = [f"{prefix}.{k}" for prefix in ("network", "ema_network") for k in ref.state_dict()]
    assert sorted(L.state_dict()) == sorted(nets + OTHER_KEYS)


@pytest.mark.parametrize("shape, loss_kw", [(s, {}) for s in SHAPES]
                         + [("smoke", {"predict_epsilon": True, "action_weight": 10.0})])
def test_loss_and_every_gradient_equal_the_module_chains(shape, loss_kw):
    L, ref, x0 = pair(shape, **loss_kw)
    t, noise = draws(L, x0)
    loss, a0 = L.diffusion_loss(x0, t, noise)
    loss.backward()
    ref_value, ref_a0 = ref_loss(L, ref, x0, t, noise)
    ref_value.backward()
    torch.testing.assert_close(loss, ref_value, rtol=1e-5, atol=0)
    torch.testing.assert_close(a0, ref_a0, rtol=1e-5, atol=0)
    assert_grads_close(grads(L.network), grads(ref))


def test_the_tolerance_sees_a_change_of_one_weight_by_a_thousandth():
    L, ref, x0 = pair("quick-umaze")
    t, noise = draws(L, x0)
    L.diffusion_loss(x0, t, noise)[0].backward()
    with torch.no_grad():
        ref.mid1.block2[1].weight.mul_(1.001)
    ref_loss(L, ref, x0, t, noise)[0].backward()
    with pytest.raises(AssertionError):
        assert_grads_close(grads(L.network), grads(ref))


@pytest.mark.parametrize("shape", ["quick-large", "kernel3-groups4"])
def test_the_output_and_the_inputs_gradient_equal_the_module_chains(shape):
    L, ref, x0 = pair(shape)
    t, _ = draws(L, x0)
    weight = torch.randn(x0.shape, generator=torch.Generator().manual_seed(5))
    xs = [x0.clone().requires_grad_(True) for _ in range(2)]
    outs = [net(x, t) for net, x in zip((L.network, ref), xs)]
    for out, x in zip(outs, xs):
        (out * weight).sum().backward()
    torch.testing.assert_close(outs[0], outs[1], rtol=1e-4, atol=1e-5 * outs[1].abs().max().item())
    torch.testing.assert_close(xs[0].grad, xs[1].grad, rtol=1e-4, atol=1e-5 * xs[1].grad.abs().max().item())
    assert_grads_close(grads(L.network), grads(ref))


def test_off_the_fused_devices_the_network_is_the_module_chain_bit_for_bit(monkeypatch):
    monkeypatch.setattr(D, "FUSED_DEVICES", ())  # what a GPU runs: nn.Conv1d / GroupNorm / Mish modules
    L, ref, x0 = pair("smoke")
    t, noise = draws(L, x0)
    loss, ref_value = L.diffusion_loss(x0, t, noise)[0], ref_loss(L, ref, x0, t, noise)[0]
    loss.backward()
    ref_value.backward()
    new, old = grads(L.network), grads(ref)
    assert torch.equal(loss, ref_value) and all(torch.equal(new[k], old[k]) for k in old)


def test_plans_equal_the_module_chains():
    L, ref, x0 = pair("quick-umaze")
    cond = L.window_conditions(x0[:4])
    plans = [D.sample_plans(L, cond, L.horizon, torch.Generator().manual_seed(3), 8, network=net)
             for net in (L.network, ref)]
    torch.testing.assert_close(plans[0], plans[1], rtol=0, atol=1e-4)


def test_no_double_backward_through_the_fused_blocks():
    L, _, x0 = pair("smoke")
    t, noise = draws(L, x0)
    loss = L.diffusion_loss(x0, t, noise)[0]
    with pytest.raises(RuntimeError, match="double backward"):
        torch.autograd.grad(loss, list(L.network.parameters()), create_graph=True)


def test_the_ema_step_is_bitwise_the_per_tensor_update():
    L, _, _ = pair("smoke", ema_decay=0.9, ema_every=1, ema_start=2)
    expected = [p.clone() for p in L.ema_network.parameters()]
    for step in (1, 2, 3, 4):  # update indices 0, 1 copy; 2, 3 average
        with torch.no_grad():
            for p in L.network.parameters():
                p.add_(0.01 * step)
        L.ema_step(step)
        for e, cur in zip(expected, L.network.parameters()):
            if step - 1 < 2:
                e.copy_(cur)
            else:
                e.lerp_(cur, 1.0 - 0.9)
        assert all(torch.equal(e, p) for e, p in zip(expected, L.ema_network.parameters()))


def test_the_agents_adam_step_equals_the_per_tensor_adams():
    cfg = {**D.PROFILES["smoke"], "seed": 0}
    cfg["model"] = {**cfg["model"], "horizon": 32}
    cfg["loss"] = {**cfg["loss"], "diffusion_steps": 8}
    agent = D.make_agent(cfg, O, O, A, "cpu")
    params = list(agent.loss_module.network.parameters())
    start = [p.detach().clone().requires_grad_(True) for p in params]
    reference = torch.optim.Adam(start, lr=cfg["optim"]["lr"], foreach=False)
    g = torch.Generator().manual_seed(0)
    for _ in range(3):
        for p, q in zip(params, start):
            p.grad = torch.randn(p.shape, generator=g)
            q.grad = p.grad.clone()
        agent.optimizers[0].step()
        reference.step()
    for p, q in zip(params, start):
        torch.testing.assert_close(p, q, rtol=1e-6, atol=1e-7)
