"""VIP, R3M-without-language, RWR/BC, the VIP reward transform, and the Fetch pixel tasks (bench/fetch.py)."""
from __future__ import annotations

import functools
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from scipy.stats import spearmanr
from tensordict import TensorDict
from torch import nn

from algos import r3m as r3m_mod
from algos.r3m import R3MLoss, language_indices, r3m_indices, sample_r3m_batch, tcn_objective
from algos.vip import (PROFILES, ConvEncoder, RWRLoss, VIPLoss, VIPRewardTransform, center_crop, embedding_reward,
                       make_policy, random_resized_crop, rwr_weights, sample_vip_batch, vip_indices, vip_objective)

torch.set_num_threads(1)

# Measured (tests/test_vip.py::_train_on_chains, 200 updates, batch 16, seeds 0-5, one thread):
# reference sign: mean Spearman 0.785-0.912 (seed 0: 0.895), embedding norm 10.5-29.6;
# printed (opposite) sign: mean Spearman 0.09-0.42, embedding norm 0.002 (collapsed). Threshold between the two.
CHAIN_RHO_MIN = 0.65
COLLAPSED_NORM = 0.05


class PixelLookup(nn.Module):
    """Test encoder: the embedding of a frame is its first ``embed_dim`` pixel values (a known φ)."""

    def __init__(self, embed_dim: int = 2):
        super().__init__()
        self.embed_dim = embed_dim
        self.dummy = nn.Parameter(torch.zeros(()))

    def forward(self, frames):
        return frames.flatten(-3)[..., : self.embed_dim].float() + 0.0 * self.dummy


def frames_with(embeddings: torch.Tensor, size: int = 4) -> torch.Tensor:
    """Frames ``[..., 3, size, size]`` whose PixelLookup embedding is ``embeddings`` ``[..., D]``."""
    out = torch.zeros(*embeddings.shape[:-1], 3 * size * size)
    out[..., : embeddings.shape[-1]] = embeddings
    return out.reshape(*embeddings.shape[:-1], 3, size, size)


# ------------------------------------------------------------------------------------------------- VIP loss
def test_vip_loss_single_sample_by_hand():
    # φ(o_0)=(3,4), φ(g)=(0,0), φ(o_t)=(0,2), φ(o_t+1)=(0,1): d0=5, d=2, d'=1, γ=0.98, r=−1
    # initial = 0.02·5 = 0.1; main = 1 + 0.98·1 − 2 = −0.02 (log-mean-exp of one value); negatives = −0.02 (B=1)
    # L1 norms 7,0,2,1 → 0.001·2.5; L2 norms 5,0,2,1 → 0.001·2
    emb = torch.tensor([[[3.0, 4.0], [0.0, 0.0], [0.0, 2.0], [0.0, 1.0]]])
    out = VIPLoss(PixelLookup(), augment=False)(TensorDict({"frames": frames_with(emb)}, batch_size=[1]))
    assert out["vip_initial"].item() == pytest.approx(0.1, abs=1e-6)
    assert out["vip_main"].item() == pytest.approx(-0.02, abs=1e-6)
    assert out["vip_negatives"].item() == pytest.approx(-0.02, abs=1e-6)
    assert out["loss_vip"].item() == pytest.approx(0.06, abs=1e-6)
    assert out["loss_l1"].item() == pytest.approx(0.0025, abs=1e-7)
    assert out["loss_l2"].item() == pytest.approx(0.002, abs=1e-7)


def test_vip_loss_tiny_batch_matches_hand_computation():
    g = torch.Generator().manual_seed(3)
    emb = torch.randn(3, 4, 2, generator=g)  # B=3 samples × (o_0, g, o_t, o_t+1) × D=2
    reward = torch.tensor([-1.0, -1.0, 0.0])
    gamma, K = 0.98, 3
    out = VIPLoss(PixelLookup(), gamma=gamma, num_negatives=K, augment=False,
                  generator=torch.Generator().manual_seed(11))(
        TensorDict({"frames": frames_with(emb), "reward": reward}, batch_size=[3]))

    # by hand, in plain Python: the negatives use the same permutations (same generator seed)
    gen = torch.Generator().manual_seed(11)
    perms = [torch.randperm(3, generator=gen).tolist() for _ in range(K)]
    e = emb.tolist()

    def dist(a, b):
        return math.hypot(a[0] - b[0], a[1] - b[1])

    def lme(xs):
        return math.log(sum(math.exp(x) for x in xs) / len(xs))

    d0 = [dist(s[0], s[1]) for s in e]
    d = [dist(s[2], s[1]) for s in e]
    dn = [dist(s[3], s[1]) for s in e]
    initial = (1 - gamma) * sum(d0) / 3
    main = lme([-r + gamma * dn[i] - d[i] for i, r in enumerate(reward.tolist())])
    neg = lme([1 + gamma * dist(e[p[i]][3], e[i][1]) - dist(e[p[i]][2], e[i][1]) for p in perms for i in range(3)])
    flat = [v for s in e for v in s]
    l1 = 1e-3 * sum(abs(v[0]) + abs(v[1]) for v in flat) / len(flat)
    l2 = 1e-3 * sum(math.hypot(*v) for v in flat) / len(flat)
    assert out["vip_initial"].item() == pytest.approx(initial, rel=1e-5)
    assert out["vip_main"].item() == pytest.approx(main, rel=1e-5)
    assert out["vip_negatives"].item() == pytest.approx(neg, rel=1e-5)
    assert out["loss_vip"].item() == pytest.approx(initial + main + neg, rel=1e-5)
    assert out["loss_l1"].item() == pytest.approx(l1, rel=1e-5)
    assert out["loss_l2"].item() == pytest.approx(l2, rel=1e-5)


def test_vip_printed_sign_flips_the_exponent():
    e0, eg, es, en = (torch.tensor([[3.0, 4.0]]), torch.zeros(1, 2), torch.tensor([[0.0, 2.0]]),
                      torch.tensor([[0.0, 1.0]]))
    ref = vip_objective(e0, eg, es, en, torch.tensor([-1.0]), 0.98, 0, 0.0, 0.0)
    printed = vip_objective(e0, eg, es, en, torch.tensor([-1.0]), 0.98, 0, 0.0, 0.0, sign=-1.0)
    assert ref["main"].item() == pytest.approx(-0.02, abs=1e-6)  # 1 + γ·d' − d
    assert printed["main"].item() == pytest.approx(0.02, abs=1e-6)  # −1 − γ·d' + d


def test_vip_sampling_follows_the_authors_ranges():
    lengths = torch.tensor([3, 10, 50])
    video, start, end, t, t_next = vip_indices(lengths, 4000, torch.Generator().manual_seed(0))
    T = lengths[video]
    assert (start >= 0).all() and (start < T - 2).all()
    assert (end > start).all() and (end < T).all()
    assert (t >= start).all() and (t < end).all() and (t_next == t + 1).all()
    videos = torch.arange(3 * 50).reshape(3, 50, 1, 1, 1).expand(3, 50, 3, 2, 2).to(torch.uint8)
    batch = sample_vip_batch(videos, lengths, 8, torch.Generator().manual_seed(1))
    assert batch["frames"].shape == (8, 4, 3, 2, 2) and (batch["reward"] == -1).all()


def test_random_crop_is_shared_across_a_samples_frames():
    g = torch.Generator().manual_seed(0)
    one = torch.randint(0, 256, (2, 1, 3, 64, 64), generator=g, dtype=torch.uint8)
    frames = one.expand(2, 4, 3, 64, 64)  # four identical frames per sample
    out = random_resized_crop(frames, (0.2, 1.0), generator=torch.Generator().manual_seed(5))
    assert out.shape == frames.shape
    assert torch.equal(out[:, 0], out[:, 3]) and torch.equal(out[:, 1], out[:, 2])  # same crop on all frames
    assert not torch.allclose(out[0, 0], frames[0, 0].float())  # and it did crop
    full = random_resized_crop(frames, (1.0, 1.0), ratio=(1.0, 1.0))  # the whole frame: identity
    assert torch.allclose(full, frames.float(), atol=1e-3)


def _ramp(size: int, batch: int = 1, k: int = 1, wy: float = 1000.0) -> torch.Tensor:
    """Frames ``[batch, k, 3, size, size]`` whose value is x + wy·y (bilinear resampling of it is exact)."""
    y, x = torch.meshgrid(torch.arange(size, dtype=torch.float32), torch.arange(size, dtype=torch.float32),
                          indexing="ij")
    return (x + wy * y).expand(batch, k, 3, size, size).clone()


def test_center_crop_is_the_authors_resize_256_then_center_crop_224():
    # the authors' VIPBuffer.preprocess after their 224-px crop: bilinear Resize(256), then CenterCrop(224) = rows and
    # columns 16..239 of the 256-px image. On a linear ramp both resamplings are exact, so the two must agree.
    frames = _ramp(224)
    up = F.interpolate(frames[:, 0], size=(256, 256), mode="bilinear", align_corners=False)
    authors = up[..., 16:240, 16:240]
    ours = random_resized_crop(frames, (1.0, 1.0), ratio=(1.0, 1.0), center=224 / 256)[:, 0]
    assert torch.allclose(ours, authors, atol=0.05), (ours - authors).abs().max()
    assert torch.allclose(center_crop(frames, 224 / 256)[:, 0], authors, atol=0.05)
    # on 64-px frames: the central 0.875, centred: column j shows x = 31.5 + 0.875·(j − 31.5)
    small = center_crop(_ramp(64, wy=0.0), 0.875)[0, 0, 0]
    assert small.shape == (64, 64)
    assert torch.allclose(small, 31.5 + 0.875 * (torch.arange(64.0) - 31.5), atol=1e-3)  # every row
    assert small[0, 0].item() == pytest.approx(3.9375, abs=1e-3)  # the crop starts 4 px in from the border
    single = _ramp(64)[0, 0]  # one frame [3, H, W], as a policy embeds it
    assert torch.allclose(center_crop(single, 0.875), center_crop(_ramp(64), 0.875)[0, 0])


def test_random_crop_center_shrinks_each_crop_about_its_own_centre():
    frames = _ramp(64, batch=8, k=2)
    full = random_resized_crop(frames, (0.2, 1.0), generator=torch.Generator().manual_seed(3))
    shrunk = random_resized_crop(frames, (0.2, 1.0), generator=torch.Generator().manual_seed(3), center=0.875)
    assert shrunk.shape == frames.shape and torch.equal(shrunk[:, 0], shrunk[:, 1])  # still one crop per sample
    mid = full.mean(dim=(-2, -1), keepdim=True)  # the crop's centre value (the ramp is linear)
    assert torch.allclose(shrunk, mid + 0.875 * (full - mid), atol=0.5)
    assert not torch.allclose(shrunk, full, atol=1.0)


class RecordingEncoder(nn.Module):
    """Test encoder: remembers its input frames; embeds every frame as zeros."""

    def __init__(self):
        super().__init__()
        self.embed_dim, self.seen = 2, None
        self.dummy = nn.Parameter(torch.zeros(()))

    def forward(self, frames):
        self.seen = frames.detach().clone()
        return torch.zeros(*frames.shape[:-3], 2) + 0.0 * self.dummy


def test_vip_loss_applies_the_center_crop_with_and_without_augmentation():
    frames = _ramp(16, batch=4, k=4)
    td = TensorDict({"frames": frames}, batch_size=[4])
    enc = RecordingEncoder()
    VIPLoss(enc, augment=False, center_crop=0.875)(td)
    assert torch.allclose(enc.seen, center_crop(frames, 0.875))  # the authors' preprocess runs without aug too
    VIPLoss(enc, center_crop=0.875, generator=torch.Generator().manual_seed(7))(td)
    expected = random_resized_crop(frames, (0.2, 1.0), generator=torch.Generator().manual_seed(7), center=0.875)
    assert torch.allclose(enc.seen, expected)
    VIPLoss(enc, augment=False)(td)  # default: no centre crop
    assert torch.equal(enc.seen, frames)
    # paper does the authors' crop; quick / smoke say they do none (the committed records ran without it)
    assert PROFILES["paper"]["repr"]["center_crop"] == pytest.approx(224 / 256)
    assert PROFILES["quick"]["repr"]["center_crop"] == PROFILES["smoke"]["repr"]["center_crop"] == 1.0


def _chains(n: int, T: int, gen: torch.Generator, size: int = 64, square: int = 10) -> torch.Tensor:
    """n synthetic videos ``[n, T, 3, size, size]``: a bright square moving in a straight line between two random
    points over a dark random background (the goal is the last frame)."""
    v = torch.zeros(n, T, 3, size, size, dtype=torch.uint8)
    p0 = torch.randint(0, size - square, (n, 2), generator=gen).float()
    p1 = torch.randint(0, size - square, (n, 2), generator=gen).float()
    bg = torch.randint(0, 80, (n, 3), generator=gen, dtype=torch.uint8)
    colour = torch.randint(160, 256, (n, 3), generator=gen, dtype=torch.uint8)
    for i in range(n):
        v[i] = bg[i][None, :, None, None]
        for t in range(T):
            x, y = (p0[i] + (p1[i] - p0[i]) * t / (T - 1)).round().long().tolist()
            v[i, t, :, y:y + square, x:x + square] = colour[i][:, None, None]
    return v


def _train_on_chains(sign: float, steps: int = 200, seed: int = 0, T: int = 20):
    """Train VIP (or its printed-sign variant) on 64 chains; → (mean Spearman on 16 held-out chains, mean ‖φ‖)."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    videos = _chains(64, T, gen)
    lengths = torch.full((64,), T)
    encoder = ConvEncoder(embed_dim=32)
    loss = VIPLoss(encoder, sign=sign, generator=gen)
    opt = torch.optim.Adam(encoder.parameters(), lr=3e-4)
    for _ in range(steps):
        out = loss(TensorDict(sample_vip_batch(videos, lengths, 16, gen), batch_size=[16]))
        opt.zero_grad()
        (out["loss_vip"] + out["loss_l1"] + out["loss_l2"]).backward()
        opt.step()
    test = _chains(16, T, torch.Generator().manual_seed(1000 + seed))
    steps_to_goal = np.arange(T - 1, 0, -1)
    with torch.no_grad():
        rhos = []
        for video in test:
            e = encoder(video)
            d = torch.linalg.norm(e[:-1] - e[-1], dim=-1).numpy()
            rhos.append(spearmanr(d, steps_to_goal).statistic)
        norm = encoder(test.flatten(0, 1)).norm(dim=-1).mean().item()
    return float(np.mean(rhos)), norm


def test_vip_distance_decreases_along_a_chain():
    rho, norm = _train_on_chains(sign=1.0)
    assert rho > CHAIN_RHO_MIN, f"Spearman(d(o_t, g), steps to goal) = {rho:.3f}"
    assert norm > 10 * COLLAPSED_NORM


def test_vip_printed_sign_collapses():
    rho, norm = _train_on_chains(sign=-1.0)
    assert norm < COLLAPSED_NORM, f"embedding norm {norm:.4f} did not collapse"
    assert rho < CHAIN_RHO_MIN


# ------------------------------------------------------------------------------------------------- R3M
def test_r3m_tcn_by_hand_and_sampling():
    e0, e1, e2 = torch.tensor([[0.0, 0.0]]), torch.tensor([[1.0, 0.0]]), torch.tensor([[3.0, 0.0]])
    # B=1: every shuffled negative is the frame itself, S = 0
    # loss1 = −log(e^{−2} / (e^{−3} + e^{−2} + 3)), loss2 = −log(e^{−1} / (e^{−1} + e^{−3} + 3))
    l1 = -math.log(math.exp(-2) / (math.exp(-3) + math.exp(-2) + 3))
    l2 = -math.log(math.exp(-1) / (math.exp(-1) + math.exp(-3) + 3))
    assert tcn_objective(e0, e1, e2, 3).item() == pytest.approx((l1 + l2) / 2, rel=1e-6)
    video, t0, t1, t2 = r3m_indices(torch.tensor([3, 7]), 500, torch.Generator().manual_seed(0))
    assert (t0 < t1).all() and (t1 < t2).all() and (t2 < torch.tensor([3, 7])[video]).all()
    frames = frames_with(torch.stack([e0, e1, e2], dim=1))
    out = R3MLoss(PixelLookup(), augment=False)(TensorDict({"frames": frames}, batch_size=[1]))
    assert out["loss_tcn"].item() == pytest.approx((l1 + l2) / 2, rel=1e-6)
    assert out["loss_l1"].item() == pytest.approx(1e-5 * 4 / 3, rel=1e-5)
    assert out["aligned"].item() == 1.0


def test_r3m_authors_frame_law_allows_t2_equal_t1():
    # the authors' R3MBuffer._sample, 0-based: t1 ~ U{1..T-2}, t0 ~ U{0..t1-1}, t2 ~ U{t1..T-1}. T = 4:
    # t1 = 1 (p 1/2): t0 = 0, t2 in {1, 2, 3}; t1 = 2 (p 1/2): t0 in {0, 1}, t2 in {2, 3}
    exact = {(0, 1, 1): 1 / 6, (0, 1, 2): 1 / 6, (0, 1, 3): 1 / 6,
             (0, 2, 2): 1 / 8, (0, 2, 3): 1 / 8, (1, 2, 2): 1 / 8, (1, 2, 3): 1 / 8}
    n = 40_000
    _, t0, t1, t2 = r3m_indices(torch.tensor([4]), n, torch.Generator().manual_seed(0), frame_law="authors")
    triples, counts = torch.unique(torch.stack([t0, t1, t2], 1), dim=0, return_counts=True)
    seen = {tuple(t.tolist()): c.item() / n for t, c in zip(triples, counts)}
    assert set(seen) == set(exact)
    for triple, p in exact.items():  # 5 binomial standard errors
        assert seen[triple] == pytest.approx(p, abs=5 * math.sqrt(p * (1 - p) / n)), triple
    lengths = torch.tensor([3, 7, 50])
    video, t0, t1, t2 = r3m_indices(lengths, 5000, torch.Generator().manual_seed(1), frame_law="authors")
    assert (t0 >= 0).all() and (t0 < t1).all() and (t1 <= t2).all() and (t2 < lengths[video]).all()
    assert (t1 == t2).any() and (t2 == lengths[video] - 1).any()
    with pytest.raises(ValueError, match="frame law"):
        r3m_indices(lengths, 2, frame_law="uniform")


def test_r3m_five_frame_batch_draws_the_authors_start_and_end():
    lengths = torch.tensor([10, 50])
    video = torch.tensor([0] * 4000)
    start, end = language_indices(lengths, video, torch.Generator().manual_seed(0))
    # T = 10, α = 0.2: start ~ randint(1, 2 + 2) − 1 = {0, 1, 2}; end ~ randint(8 − 1, 10) − 1 = {6, 7, 8}
    assert set(start.tolist()) == {0, 1, 2} and set(end.tolist()) == {6, 7, 8}
    videos = torch.arange(2 * 50).reshape(2, 50, 1, 1, 1).expand(2, 50, 3, 2, 2).to(torch.uint8)  # pixel = index
    batch = sample_r3m_batch(videos, lengths, 500, torch.Generator().manual_seed(1), frame_law="authors",
                             penalty_frames=5)
    assert batch["frames"].shape == (500, 5, 3, 2, 2)
    idx = batch["frames"][:, :, 0, 0, 0].long() % 50
    T = torch.where(batch["frames"][:, 0, 0, 0, 0] >= 50, 50, 10)
    assert (idx[:, 0] <= (0.2 * T).floor()).all() and (idx[:, 1] >= (0.8 * T).floor() - 2).all()
    assert (idx[:, 1] <= T - 2).all() and (idx[:, 2] < idx[:, 3]).all() and (idx[:, 3] <= idx[:, 4]).all()
    assert sample_r3m_batch(videos, lengths, 8, torch.Generator().manual_seed(1))["frames"].shape[1] == 3


def test_r3m_penalties_cover_all_five_frames_and_tcn_the_last_three():
    e0, e1, e2 = torch.tensor([[0.0, 0.0]]), torch.tensor([[1.0, 0.0]]), torch.tensor([[3.0, 0.0]])
    start, end = torch.tensor([[3.0, 4.0]]), torch.tensor([[0.0, 20.0]])
    three = R3MLoss(PixelLookup(), augment=False)(TensorDict({"frames": frames_with(torch.stack(
        [e0, e1, e2], dim=1))}, batch_size=[1]))
    five = R3MLoss(PixelLookup(), augment=False)(TensorDict({"frames": frames_with(torch.stack(
        [start, end, e0, e1, e2], dim=1))}, batch_size=[1]))
    assert five["loss_tcn"].item() == pytest.approx(three["loss_tcn"].item(), rel=1e-6)
    assert five["aligned"].item() == 1.0
    # L1 norms 7, 20, 0, 1, 3; L2 norms 5, 20, 0, 1, 3 (means over the five embeddings, as the authors' `alles`)
    assert five["loss_l1"].item() == pytest.approx(1e-5 * 31 / 5, rel=1e-5)
    assert five["loss_l2"].item() == pytest.approx(1e-5 * 29 / 5, rel=1e-5)
    assert three["loss_l2"].item() == pytest.approx(1e-5 * 4 / 3, rel=1e-5)


def test_r3m_paper_profile_is_the_authors_and_quick_is_as_committed():
    paper = r3m_mod.PROFILES["paper"]["repr"]
    assert paper["embed_dim"] == 2048  # ResNet-50's pooled features (models_r3m.py: convnet.fc = Identity)
    assert paper["frame_law"] == "authors" and paper["penalty_frames"] == 5
    for profile in ("quick", "smoke"):  # what the committed quick records ran with, stated (no implicit default)
        repr_cfg = r3m_mod.PROFILES[profile]["repr"]
        assert (repr_cfg["frame_law"], repr_cfg["penalty_frames"], repr_cfg["center_crop"]) == ("distinct", 3, 1.0)


# ------------------------------------------------------------------------------------------------- RWR / BC
def test_rwr_weights_on_known_inputs():
    reward = torch.tensor([-1.0, 0.0, 2.0, 0.5])
    assert torch.allclose(rwr_weights(reward, 0.1), torch.tensor([math.exp(-0.1), 1.0, math.exp(0.2),
                                                                  math.exp(0.05)]))
    assert torch.equal(rwr_weights(reward, 0.0), torch.ones(4))


def _policy_batch(B=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({
        "pixels": torch.randint(0, 256, (B, 3, 64, 64), generator=g, dtype=torch.uint8),
        "proprio": torch.randn(B, 10, generator=g),
        "action": torch.rand(B, 4, generator=g) * 2 - 1,
        "reward": torch.randn(B, generator=g),
    }, batch_size=[B])


def test_rwr_loss_is_weighted_regression_and_bc_is_tau_zero():
    torch.manual_seed(0)
    policy = make_policy(ConvEncoder(16), proprio_dim=10, act_dim=4, hidden=(32, 32))
    batch = _policy_batch()
    policy.eval()  # BatchNorm in inference mode: the prediction does not depend on the batch composition
    with torch.no_grad():
        pred = policy(batch.clone())["action"]
    sq = ((pred - batch["action"]) ** 2).sum(-1)
    w = torch.exp(0.1 * batch["reward"])
    assert RWRLoss(policy, tau=0.1)(batch)["loss_rwr"].item() == pytest.approx((w * sq).mean().item(), rel=1e-5)
    bc = RWRLoss(policy, tau=0.0)(batch)["loss_rwr"]
    assert bc.item() == pytest.approx(sq.mean().item(), rel=1e-5)
    zero_r = batch.clone()
    zero_r["reward"] = torch.zeros(6)
    assert RWRLoss(policy, tau=0.1)(zero_r)["loss_rwr"].item() == pytest.approx(bc.item(), rel=1e-6)
    # BC needs no reward at all
    assert RWRLoss(policy, tau=0.0)(batch.exclude("reward"))["loss_rwr"].item() == pytest.approx(bc.item())


def test_frozen_encoder_gets_no_gradient_and_scratch_bc_trains_it():
    torch.manual_seed(0)
    batch = _policy_batch()
    frozen = make_policy(ConvEncoder(16), 10, 4, hidden=(32, 32), freeze_encoder=True)
    RWRLoss(frozen, 0.1)(batch)["loss_rwr"].backward()
    assert all(p.grad is None for p in frozen.module.encoder.parameters())
    assert frozen.module.head[1].weight.grad is not None
    scratch = make_policy(ConvEncoder(16), 10, 4, hidden=(32, 32), freeze_encoder=False)
    RWRLoss(scratch, 0.0)(batch)["loss_rwr"].backward()
    assert all(p.grad is not None for p in scratch.module.encoder.parameters())


def test_embedding_reward_is_d_o_minus_d_next():
    enc = PixelLookup()
    goal = torch.tensor([0.0, 0.0])
    o, o_next = frames_with(torch.tensor([[3.0, 4.0]])), frames_with(torch.tensor([[0.0, 1.0]]))
    assert embedding_reward(enc, o, o_next, goal).item() == pytest.approx(5.0 - 1.0)


def test_profiles_are_plain_data():
    import json

    assert set(PROFILES) == {"paper", "quick", "smoke"}
    json.dumps(PROFILES)
    assert PROFILES["paper"]["repr"]["gamma"] == 0.98 and PROFILES["paper"]["policy"]["tau"] == 0.1


# ------------------------------------------------------------------------------------------------- transform
def _chain_env(frames):
    from torchrl.data import Bounded, Composite, Unbounded
    from torchrl.envs import EnvBase

    class ChainEnv(EnvBase):
        """Emits ``frames[t]`` as pixels; t advances by one per step."""

        def __init__(self):
            super().__init__(batch_size=[])
            self.observation_spec = Composite(pixels=Unbounded(shape=frames.shape[1:], dtype=torch.float32))
            self.action_spec = Bounded(-1.0, 1.0, shape=(1,))
            self.reward_spec = Unbounded(shape=(1,))
            self.t = 0

        def _reset(self, tensordict=None):
            self.t = 0
            return TensorDict({"pixels": frames[0], "done": torch.tensor([False]),
                               "terminated": torch.tensor([False])}, batch_size=[])

        def _step(self, tensordict):
            self.t += 1
            done = torch.tensor([self.t >= len(frames) - 1])
            return TensorDict({"pixels": frames[self.t], "reward": torch.full((1,), 7.0), "done": done,
                               "terminated": done}, batch_size=[])

        def _set_seed(self, seed):
            return seed

    return ChainEnv()


def test_vip_reward_transform_gives_d_o_minus_d_next():
    from torchrl.envs import TransformedEnv

    emb = torch.tensor([[4.0, 0.0], [3.0, 0.0], [3.0, 1.0], [1.0, 1.0], [0.0, 0.0]])
    frames = frames_with(emb)
    goal = frames_with(torch.tensor([[0.0, 0.0], [0.0, 0.0]]))  # two goal images; their mean embedding
    env = TransformedEnv(_chain_env(frames), VIPRewardTransform(PixelLookup(), goal_frames=goal))
    td = env.rollout(10)
    d = emb.norm(dim=-1)
    assert td.shape == (4,)
    assert torch.allclose(td["next", "reward"].squeeze(-1), d[:-1] - d[1:])
    # a new goal before the next reset: d measured against frame 2's embedding (3, 1)
    env.transform.set_goal(frames[2])
    td2 = env.rollout(10)
    d2 = (emb - emb[2]).norm(dim=-1)
    assert torch.allclose(td2["next", "reward"].squeeze(-1), d2[:-1] - d2[1:])
    with pytest.raises(RuntimeError, match="needs goal"):
        TransformedEnv(_chain_env(frames), VIPRewardTransform(PixelLookup())).reset()


# ------------------------------------------------------------------------------------------------- Fetch
from bench.tasks.fetch import envs as fetch


@functools.lru_cache(maxsize=1)
def _renderer_available() -> str | None:
    try:
        env = fetch.make_env("reach", render=True, size=16)
        env.reset(seed=0)
        env.render()
        env.close()
        return None
    except Exception as exc:  # noqa: BLE001 - report why, then skip
        return f"{type(exc).__name__}: {exc}"


def test_mujoco4_shim_is_idempotent_and_needed():
    import mujoco

    hinge = mujoco.mjtJoint.mjJNT_HINGE
    needed = not (np.int32(int(hinge)) in (hinge,))
    assert fetch.apply_mujoco4_shim() == needed
    assert fetch.apply_mujoco4_shim() == needed  # second call: no-op, same answer
    from gymnasium_robotics.utils import mujoco_utils

    if needed:
        assert mujoco_utils.mujoco.mjtJoint.mjJNT_HINGE == 3 and mujoco_utils.mujoco.mj_name2id is mujoco.mj_name2id
    assert mujoco.mjtJoint.mjJNT_HINGE is hinge  # the real module is untouched


@pytest.mark.parametrize("task", list(fetch.TASKS))
def test_fetch_env_creates_steps_and_renders(task):
    reason = _renderer_available()
    if reason is not None:
        pytest.skip(f"no offscreen renderer (MUJOCO_GL={__import__('os').environ.get('MUJOCO_GL')}): {reason}")
    env = fetch.make_env(task, render=True, size=64)
    obs, _ = env.reset(seed=0)
    first = env.render()
    for _ in range(5):
        obs, *_ = env.step(env.action_space.sample())
    frame = env.render()
    env.close()
    assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
    assert frame.std() > 5 and not np.array_equal(first, frame)  # a real image, and the arm moved
    assert fetch.proprioception(task, obs["observation"]).shape == (fetch.PROPRIO_DIM,)


def test_reach_expert_reaches_the_goal_in_most_episodes():
    out = fetch.rollout("reach", 10, seed=100, noise=0.1, render=False)
    assert out["action"].shape == (10, fetch.HORIZON, 4) and out["proprio"].shape == (10, fetch.HORIZON + 1, 10)
    assert out["success"].mean() >= 0.9  # measured 1.0 over 100 episodes
    decoy = fetch.rollout("reach", 10, seed=100, noise=0.1, render=False, decoy_goal=True)
    assert decoy["success"].mean() <= 0.3  # chasing another goal fails (the failure demos)
    assert np.allclose(decoy["desired_goal"], out["desired_goal"])  # same episodes, same real goals


def test_rollout_returns_frames():
    if _renderer_available() is not None:
        pytest.skip("no offscreen renderer")
    out = fetch.rollout("push", 1, seed=0, render=True)
    assert out["frames"].shape == (1, fetch.HORIZON + 1, 64, 64, 3) and out["frames"].dtype == np.uint8
    assert out["is_success"].shape == (1, fetch.HORIZON) and out["success"].dtype == bool


@pytest.mark.slow
@pytest.mark.parametrize("task,minimum", [("reach", 0.9), ("push", 0.8), ("pick_and_place", 0.8),
                                          ("slide", 0.05)])
def test_expert_success_rates(task, minimum):
    out = fetch.rollout(task, 50, seed=10_000, noise=0.1, render=False)
    assert out["success"].mean() >= minimum


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2])
def test_vip_chain_other_seeds(seed):
    rho, norm = _train_on_chains(sign=1.0, seed=seed)
    assert rho > CHAIN_RHO_MIN
    rho_neg, norm_neg = _train_on_chains(sign=-1.0, seed=seed)
    assert norm_neg < COLLAPSED_NORM
