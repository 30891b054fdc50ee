"""R3M without language (Nair et al., CoRL 2022; facebookresearch/r3m: r3m/trainer.py) — the baseline of the VIP table.

R3M's full objective is time-contrastive learning + video–language alignment + L1/L2 penalties. Without its language
annotations only the time-contrastive part and the penalties are reproducible: this is **"R3M without language"**,
and the report must say so.

Per sample: three frames of one video at t0 < t1 < t2; with S(x, y) = −‖φ(x) − φ(y)‖₂ and 3 cross-video negatives
(the batch's frames shuffled by a random permutation each):

    L_tcn = mean_i ½·[ −log( e^{S(s2,s1)} / (e^{S(s2,s0)} + e^{S(s2,s1)} + Σ_n e^{S(s2, s̃2_n)}) )
                      −log( e^{S(s1,s0)} / (e^{S(s1,s0)} + e^{S(s2,s0)} + Σ_n e^{S(s0, s̃0_n)}) ) ]
    L = L_tcn + 1e-5·E‖φ‖₁ + 1e-5·E‖φ‖₂        (tcn weight 1, L1/L2 weights from the authors' config_rep.yaml)

(computed with log-softmax; the authors add 1e-8 inside the logs). Encoder and augmentation are VIP's
(:mod:`algos.vip`), so the two representations differ only by their objective.
Sampling here: t0 < t1 < t2 three distinct frame indices drawn uniformly from one video.

Profiles: as :mod:`algos.vip` (``paper`` keeps the published embedding width and step counts; ``quick`` / ``smoke``
shrink widths and step counts). Knobs: ``repr.*`` (steps, batch, lr, ``embed_dim``, ``num_negatives``, L1/L2
weights, crop scale) and ``policy.*`` (VIP's policies). Measurements: docs/methods/r3m.md.

Deviations:

| value | paper value | why |
|---|---|---|
| no language term: "R3M without language" (all profiles) | time contrast + video–language alignment + L1/L2 | Our corpus has no language annotations. |
| encoder: VIP's small conv net on 64-px renders (all profiles) | ResNet50 | 2-core CPU budget. |
| pre-training corpus: our simulated Fetch videos (all profiles) | Ego4D | 2-core CPU budget; the suite's tasks are simulated Fetch scenes. |
| ``repr.steps = 4,000`` (quick) / ``200`` (smoke) | 2,000,000 | CPU budget: one seed of the VIP suite on one thread (docs/methods/vip.md). |
| ``repr.embed_dim = 128`` (quick) / ``32`` (smoke) | 1024 | CPU budget. |
| ``policy.steps = 5,000`` (quick) / ``100`` (smoke) | 20,000 | CPU budget. |
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import LossModule

from algos.vip import _POLICY, gather, random_resized_crop

PROFILES = {
    "paper": {"repr": {"steps": 2_000_000, "batch_size": 32, "lr": 1e-4, "embed_dim": 1024, "num_negatives": 3,
                       "l1_weight": 1e-5, "l2_weight": 1e-5, "crop_scale": [0.2, 1.0], "log_every": 1000},
              "policy": {**_POLICY, "steps": 20_000}},
    "quick": {"repr": {"steps": 4_000, "batch_size": 32, "lr": 1e-4, "embed_dim": 128, "num_negatives": 3,
                       "l1_weight": 1e-5, "l2_weight": 1e-5, "crop_scale": [0.2, 1.0], "log_every": 200},
              "policy": {**_POLICY, "steps": 5_000}},
    "smoke": {"repr": {"steps": 200, "batch_size": 16, "lr": 3e-4, "embed_dim": 32, "num_negatives": 3,
                       "l1_weight": 1e-5, "l2_weight": 1e-5, "crop_scale": [0.2, 1.0], "log_every": 50},
              "policy": {**_POLICY, "steps": 100}},
}


def r3m_indices(lengths: torch.Tensor, batch_size: int, generator: torch.Generator | None = None):
    """``(video, t0, t1, t2)`` with t0 < t1 < t2 uniform distinct indices of one video (T ≥ 3)."""
    lengths = torch.as_tensor(lengths, dtype=torch.int64)
    video = torch.randint(len(lengths), (batch_size,), generator=generator)
    keys = torch.rand(batch_size, int(lengths.max()), generator=generator)
    keys[torch.arange(int(lengths.max()))[None, :] >= lengths[video][:, None]] = 2.0  # padding never chosen
    t = keys.argsort(dim=1)[:, :3].sort(dim=1).values
    return video, t[:, 0], t[:, 1], t[:, 2]


def sample_r3m_batch(videos, lengths, batch_size, generator=None) -> dict:
    video, t0, t1, t2 = r3m_indices(lengths, batch_size, generator)
    return {"frames": gather(videos, video, t0, t1, t2)}


def tcn_objective(e0, e1, e2, num_negatives: int = 3, generator=None) -> torch.Tensor:
    def sim(a, b):
        return -torch.linalg.norm(a - b, dim=-1)

    B = e0.shape[0]
    neg2 = [sim(e2, e2[torch.randperm(B, generator=generator).to(e2.device)]) for _ in range(num_negatives)]
    neg0 = [sim(e0, e0[torch.randperm(B, generator=generator).to(e0.device)]) for _ in range(num_negatives)]
    s02, s12, s01 = sim(e2, e0), sim(e2, e1), sim(e1, e0)
    logits1 = torch.stack([s12, s02, *neg2], dim=-1)  # positive first
    logits2 = torch.stack([s01, s02, *neg0], dim=-1)
    loss1 = -torch.log_softmax(logits1, dim=-1)[:, 0]
    loss2 = -torch.log_softmax(logits2, dim=-1)[:, 0]
    return ((loss1 + loss2) / 2).mean()


class R3MLoss(LossModule):
    """R3M without language. Reads ``frames`` ``[B, 3, 3, H, W]`` (t0 < t1 < t2); writes ``loss_tcn``, ``loss_l1``,
    ``loss_l2`` and the metric ``aligned`` (fraction with S(s2,s1) > S(s2,s0) and S(s1,s0) > S(s2,s0))."""

    def __init__(self, encoder: nn.Module, num_negatives: int = 3, l1_weight: float = 1e-5, l2_weight: float = 1e-5,
                 crop_scale=(0.2, 1.0), augment: bool = True, generator: torch.Generator | None = None):
        super().__init__()
        self.encoder, self.num_negatives = encoder, num_negatives
        self.l1_weight, self.l2_weight = l1_weight, l2_weight
        self.crop_scale, self.augment, self.generator = tuple(crop_scale), augment, generator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        frames = tensordict.get("frames")
        if self.augment:
            frames = random_resized_crop(frames, self.crop_scale, generator=self.generator)
        emb = self.encoder(frames)
        e0, e1, e2 = emb[:, 0], emb[:, 1], emb[:, 2]
        flat = emb.reshape(-1, emb.shape[-1])
        with torch.no_grad():
            d02, d12, d01 = [torch.linalg.norm(a - b, dim=-1) for a, b in ((e2, e0), (e2, e1), (e1, e0))]
            aligned = ((d12 < d02) & (d01 < d02)).float().mean()
        return TensorDict({
            "loss_tcn": tcn_objective(e0, e1, e2, self.num_negatives, self.generator),
            "loss_l1": self.l1_weight * torch.linalg.norm(flat, ord=1, dim=-1).mean(),
            "loss_l2": self.l2_weight * torch.linalg.norm(flat, ord=2, dim=-1).mean(),
            "aligned": aligned,
        }, batch_size=[])
