"""R3M without language (Nair et al., CoRL 2022; facebookresearch/r3m: r3m/trainer.py) — the baseline of the VIP table.

R3M's full objective is time-contrastive learning + video–language alignment + L1/L2 penalties. Without its language
annotations only the time-contrastive part and the penalties are reproducible: this is **"R3M without language"**,
and the report must say so.

Per sample: three frames s0, s1, s2 of one video (t0 < t1 ≤ t2, below); with S(x, y) = −‖φ(x) − φ(y)‖₂ and 3
cross-video negatives (the batch's frames shuffled by a random permutation each):

    L_tcn = mean_i ½·[ −log( e^{S(s2,s1)} / (e^{S(s2,s0)} + e^{S(s2,s1)} + Σ_n e^{S(s2, s̃2_n)}) )
                      −log( e^{S(s1,s0)} / (e^{S(s1,s0)} + e^{S(s2,s0)} + Σ_n e^{S(s0, s̃0_n)}) ) ]
    L = L_tcn + 1e-5·E‖φ‖₁ + 1e-5·E‖φ‖₂        (tcn weight 1, L1/L2 weights from the authors' config_rep.yaml)

(computed with log-softmax; the authors add 1e-8 inside the logs). Encoder and augmentation are VIP's
(:mod:`algos.vip`; R3M's authors have no centre crop after it), so the two representations differ only by their
objective.

Sampling (``repr.frame_law``): ``"authors"`` (``paper``) is the authors' law, t1 ~ U{1, …, T−2}, t0 ~ U{0, …, t1−1},
t2 ~ U{t1, …, T−1}, so t0 < t1 ≤ t2 with t2 = t1 allowed; ``"distinct"`` (the default, ``quick`` / ``smoke``) draws
t0 < t1 < t2 uniformly among the video's triples of distinct frames. Penalties (``repr.penalty_frames``): the
authors encode five frames per sample (the language term's start ~ U{0, …, ⌊0.2T⌋} and end ~ U{⌊0.8T⌋−2, …, T−2},
then s0, s1, s2) and their L1/L2 means run over all five, language term on or off; ``5`` (``paper``) samples and
penalises those five, ``3`` (the default) only s0, s1, s2.

Profiles: as :mod:`algos.vip` (``paper`` keeps the published embedding width and step counts; ``quick`` / ``smoke``
shrink widths and step counts). Knobs: ``repr.*`` (steps, batch, lr, ``embed_dim``, ``num_negatives``, L1/L2
weights, crop scale, ``frame_law``, ``penalty_frames``) and ``policy.*`` (VIP's policies). Measurements:
docs/methods/r3m.md.

Deviations:

[deviations]
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives import LossModule

from algos.vip import _POLICY, gather, random_resized_crop
from bench.core import deviations

_ROWS = deviations.rows(
    ('no language term: "R3M without language" (all profiles)',
     'time contrast + video–language alignment + L1/L2',
     'Our corpus has no language annotations.'),
    ("encoder: VIP's small conv net (+ a linear layer to ``embed_dim``) on 64-px renders, input x/255 − 0.5 (all "
     'profiles)',
     'ResNet50, its 2048-d pooled features as the embedding (``convnet.fc = Identity``), ImageNet mean/std '
     'normalisation (facebookresearch/r3m ``r3m/models/models_r3m.py``)',
     '2-core CPU budget.'),
    ('pre-training corpus: our simulated Fetch videos (all profiles)',
     'Ego4D',
     "2-core CPU budget; the suite's tasks are simulated Fetch scenes."),
    ('``repr.steps = 4,000`` (quick) / ``200`` (smoke)',
     '2,000,000',
     'CPU budget: one seed of the VIP suite on one thread (docs/methods/vip.md).'),
    ('``repr.embed_dim = 128`` (quick) / ``32`` (smoke)',
     "2048 = ResNet-50's output (paper); ``hidden_dim: 1024`` in ``r3m/cfgs/config_rep.yaml`` is only the "
     "language head's width (``r3m/models/models_language.py`` ``LanguageReward``)",
     'CPU budget.'),
    ('``policy.steps = 5,000`` (quick) / ``100`` (smoke)', '20,000', 'CPU budget.'),
    ('``repr.frame_law = "distinct"``: t0 < t1 < t2 uniform over distinct triples (quick, smoke)',
     '``r3m/utils/data_loaders.py`` ``R3MBuffer._sample``: s1 ~ randint(2, T), s0 ~ randint(1, s1), s2 ~ '
     'randint(s1, T+1) on 1-based frames, so s0 < s1 ≤ s2 = ``"authors"`` (paper)',
     "The committed quick records were run with it, before the authors' law was read."),
    ('``repr.penalty_frames = 3``: L1/L2 over s0, s1, s2 (quick, smoke)',
     'over all five encoded frames (``r3m/trainer.py``: ``alles`` = start, end, s0, s1, s2) = ``5`` (paper)',
     "As above; start / end are drawn with the authors' ``alpha: 0.2`` although no language term uses them."),
    ("frame indices 0-based: the authors' 1-based indices minus one",
     "1, …, T (``get_ind``'s ``{index:06}.jpg``)",
     'Assumes their frame files are numbered from 1 (as ffmpeg writes them); s2 reaches T there.'),
    ("augmentation: VIP's shared random resized crop (all profiles)",
     '``config_rep.yaml`` ``doaug: "none"``; ``r3m/__init__.py`` lists an ``r3m_noaug`` model beside ``r3m``, so '
     'the released model was augmented, in a mode its downloaded config holds',
     'Same augmentation as VIP, so the two representations differ only by their objective.'),
    ('log-softmax, no 1e-8 terms (all profiles)',
     '``−log(1e-8 + e^{pos} / (1e-8 + Σ e^{·}))`` (``r3m/trainer.py``)',
     'Equal to ~1e-8 relative.'),
)
DEVIATIONS = {"r3m_rwr": _ROWS, "r3m_bc": _ROWS}
__doc__ = deviations.docstring(__doc__, DEVIATIONS)

PROFILES = {
    "paper": {"repr": {"steps": 2_000_000, "batch_size": 32, "lr": 1e-4, "embed_dim": 2048, "num_negatives": 3,
                       "l1_weight": 1e-5, "l2_weight": 1e-5, "crop_scale": [0.2, 1.0], "log_every": 1000,
                       "frame_law": "authors", "penalty_frames": 5, "center_crop": 1.0},
              "policy": {**_POLICY, "steps": 20_000}},
    "quick": {"repr": {"steps": 4_000, "batch_size": 32, "lr": 1e-4, "embed_dim": 128, "num_negatives": 3,
                       "l1_weight": 1e-5, "l2_weight": 1e-5, "crop_scale": [0.2, 1.0], "log_every": 200,
                       "frame_law": "distinct", "penalty_frames": 3, "center_crop": 1.0},
              "policy": {**_POLICY, "steps": 5_000}},
    "smoke": {"repr": {"steps": 200, "batch_size": 16, "lr": 3e-4, "embed_dim": 32, "num_negatives": 3,
                       "l1_weight": 1e-5, "l2_weight": 1e-5, "crop_scale": [0.2, 1.0], "log_every": 50,
                       "frame_law": "distinct", "penalty_frames": 3, "center_crop": 1.0},
              "policy": {**_POLICY, "steps": 100}},
}


FRAME_LAWS = ("distinct", "authors")
ALPHA = 0.2  # the authors' config_rep.yaml ``alpha``: where the language term's start / end frames are drawn


def _randint(lo: torch.Tensor, hi: torch.Tensor, generator=None) -> torch.Tensor:
    """An integer uniform in [lo, hi) per element (int64 tensors, hi > lo)."""
    return lo + (torch.rand(lo.shape, generator=generator) * (hi - lo)).long().clamp(max=hi - lo - 1)


def r3m_indices(lengths: torch.Tensor, batch_size: int, generator: torch.Generator | None = None,
                frame_law: str = "distinct"):
    """``(video, t0, t1, t2)`` of one video of length T ≥ 3 (0-based frame indices).

    ``"distinct"``: t0 < t1 < t2, uniform over the video's triples of distinct frames. ``"authors"``
    (``R3MBuffer._sample``, its 1-based indices shifted by one): t1 ~ U{1, …, T−2}, t0 ~ U{0, …, t1−1},
    t2 ~ U{t1, …, T−1}, so t0 < t1 ≤ t2 (t2 = t1 allowed).
    """
    if frame_law not in FRAME_LAWS:
        raise ValueError(f"unknown R3M frame law {frame_law!r}; valid: {', '.join(FRAME_LAWS)}")
    lengths = torch.as_tensor(lengths, dtype=torch.int64)
    if (lengths < 3).any():
        raise ValueError("R3M sampling needs videos of at least 3 frames")
    video = torch.randint(len(lengths), (batch_size,), generator=generator)
    if frame_law == "authors":
        T = lengths[video]
        t1 = _randint(torch.ones_like(T), T - 1, generator)
        t0 = _randint(torch.zeros_like(T), t1, generator)
        t2 = _randint(t1, T, generator)
        return video, t0, t1, t2
    keys = torch.rand(batch_size, int(lengths.max()), generator=generator)
    keys[torch.arange(int(lengths.max()))[None, :] >= lengths[video][:, None]] = 2.0  # padding never chosen
    t = keys.argsort(dim=1)[:, :3].sort(dim=1).values
    return video, t[:, 0], t[:, 1], t[:, 2]


def language_indices(lengths: torch.Tensor, video: torch.Tensor, generator=None, alpha: float = ALPHA):
    """The authors' start / end frames of the (here absent) language term, 0-based: start ~ U{0, …, ⌊αT⌋},
    end ~ U{⌊(1−α)T⌋ − 2, …, T − 2} (``R3MBuffer._sample``'s ``start_ind`` / ``end_ind`` shifted by one)."""
    T = torch.as_tensor(lengths, dtype=torch.int64)[video]
    start = _randint(torch.zeros_like(T), (alpha * T.double()).floor().long() + 1, generator)
    end = _randint(((1 - alpha) * T.double()).floor().long() - 2, T - 1, generator)
    return start, end


def sample_r3m_batch(videos, lengths, batch_size, generator=None, frame_law: str = "distinct",
                     penalty_frames: int = 3) -> dict:
    """``{"frames": [B, K, C, H, W]}``: K = 3 (t0, t1, t2), or K = 5 (start, end, t0, t1, t2: the authors' five
    frames, whose first two only the L1/L2 penalties see here) with ``penalty_frames = 5``."""
    if penalty_frames not in (3, 5):
        raise ValueError(f"penalty_frames must be 3 (the time-contrastive frames) or 5 (the authors'), "
                         f"not {penalty_frames!r}")
    video, t0, t1, t2 = r3m_indices(lengths, batch_size, generator, frame_law)
    if penalty_frames == 3:
        return {"frames": gather(videos, video, t0, t1, t2)}
    start, end = language_indices(lengths, video, generator)
    return {"frames": gather(videos, video, start, end, t0, t1, t2)}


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
    """R3M without language. Reads ``frames`` ``[B, K, 3, H, W]``: K = 3 (t0, t1, t2) or K = 5 (start, end, t0, t1,
    t2, :func:`sample_r3m_batch` with ``penalty_frames = 5``); the time contrast uses the last three frames, the
    L1/L2 penalties all K. Writes ``loss_tcn``, ``loss_l1``, ``loss_l2`` and the metric ``aligned`` (fraction with
    S(s2,s1) > S(s2,s0) and S(s1,s0) > S(s2,s0))."""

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
        if frames.shape[1] not in (3, 5):
            raise ValueError(f"R3MLoss reads 3 or 5 frames per sample, got {frames.shape[1]}")
        emb = self.encoder(frames)
        e0, e1, e2 = emb[:, -3], emb[:, -2], emb[:, -1]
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
