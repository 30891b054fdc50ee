"""VIP — Value-Implicit Pre-training (Ma et al., ICLR 2023; facebookresearch/vip: vip/trainer.py), and the
few-shot offline policies built on it (VIP-RWR, VIP-BC, Scratch-BC).

VIP pre-trains a visual embedding on action-free videos so that the negated distance to a goal frame's embedding is
a goal-conditioned value (a dual, "implicit" value objective with a reward of −1 per step); the few-shot policies
then regress demonstration actions on the frozen embedding, weighted by the value's improvement.

**Representation.** An image encoder φ (here a Nature-DQN-style conv net on 64-px frames) is trained on action-free
videos. Each sample is one video's sub-trajectory: start frame o_0, goal g = a later frame (index ``end``), o_t with
t uniform in [start, end) and o_{t+1}. With d(x) = ‖φ(x) − φ(g)‖₂ (the value is V = −d), γ = 0.98 and reward −1 at
every step (r = 1[o_t = g] − 1, which is always −1 since t < end):

    L(φ) = (1−γ)·E[d(o_0)] + log E[exp(1 + γ·d(o_{t+1}) − d(o_t))]
           + log E_neg[exp(1 + γ·d(õ_{t+1}) − d(õ_t))]
           + 0.001·E‖φ‖₁ + 0.001·E‖φ‖₂

The negatives (õ_t, õ_{t+1}) are the batch's (o_t, o_{t+1}) pairs shuffled across the batch (3 permutations,
concatenated), the goal kept; the penalties are the mean L1 and L2 norms of every embedding in the batch (all four
frames). "log E" is a log-mean-exp, computed as logsumexp − log N.

**Sign warning.** The paper's Eq. 6 as printed has the opposite sign inside the exp (exp(r + γV(o') − V(o)) =
exp(−1 − γ·d(o') + d(o))). The authors' code (``exp(-(r + γ·V_s_next − V_s))``) and the paper's own pseudo-code
use the sign above; the printed sign collapses the embedding (``tests/test_vip.py`` shows both). ``VIPLoss(sign=-1)``
exists only for that check.

Augmentation: one random resized crop (area scale 0.2–1, aspect 3/4–4/3, resized back to the frame size) per sample,
the same crop on all of the sample's frames (the authors' ``doaug="rctraj"``). The authors then resize every training
sample to 256 and centre-crop 224 (``VIPBuffer.preprocess``), i.e. keep the central 224/256 = 0.875 of the crop's
width and height; ``repr.center_crop = 0.875`` does that at any frame size (``paper``), composed into the crop's one
resample; absent (= 1, no centre crop) in ``quick`` / ``smoke``. On 64-px frames it is a fixed 8/7 zoom: a border of
4 px on each side of every crop is dropped, the crop's area range becomes 0.15–0.77 of the frame, and no training
sample shows the whole frame. The authors centre-crop at inference too (``VIP.forward`` on any frame that is not
already 3×224×224); :func:`center_crop` is that step for the frames a policy or reward embeds.

**Policies** (VIP-RWR / VIP-BC / R3M-RWR / R3M-BC / Scratch-BC). π(x) with x = [φ(o), proprioception], an MLP
(256, 256) with BatchNorm on its input and a tanh output, fitted by reward-weighted regression:

    L(π) = mean_i w_i·‖π(x_i) − a_i‖²,   w_i = exp(τ·R_i),   R_i = V(o'_i, g) − V(o_i, g) = d(o_i) − d(o'_i)

with the goal embedding φ(g) the mean of the task's goal images' embeddings. τ = 0.1 (1 for the task with failures);
τ = 0 gives w ≡ 1, i.e. behaviour cloning (VIP-BC / R3M-BC). φ is frozen for the pre-trained variants ("In-Domain" =
φ trained on the task demos only) and trained end to end with π for Scratch-BC.

:class:`VIPRewardTransform` is the VIP reward as a TorchRL transform: goal embedding at reset, reward d(o) − d(o').

Profiles: ``paper`` keeps the published embedding width, optimiser and step counts; ``quick`` shrinks widths and
step counts for one seed of the whole VIP suite in ~30–40 min on one CPU thread; ``smoke`` runs in seconds. Knobs:
``repr.*`` (pre-training: steps, ``indomain_steps``, batch, lr, ``embed_dim``, γ, negatives, L1/L2 weights, crop
scale, ``center_crop``) and ``policy.*`` (steps, widths, lr, batch, τ, ``tau_with_failures``). Measurements:
docs/methods/vip.md.

Deviations:

[deviations]
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import Unbounded
from torchrl.envs import Transform
from torchrl.objectives import LossModule
from bench.core import deviations

_ROWS = deviations.rows(
    ('encoder: Nature-DQN-style conv net on 64-px renders, input x/255 − 0.5 (all profiles)',
     'ResNet50 + a 2048→1024 linear layer on 224-px frames, ImageNet mean/std normalisation (facebookresearch/vip'
     ' ``vip/models/model_vip.py``)',
     '2-core CPU budget.'),
    ('pre-training corpus: our own simulated Fetch videos (all profiles)',
     'Ego4D',
     "2-core CPU budget; the suite's tasks are simulated Fetch scenes."),
    ('``repr.steps = 4,000`` (quick) / ``200`` (smoke), corpus VIP (R3M alike)',
     '2,000,000',
     'CPU budget (docs/methods/vip.md).'),
    ('``repr.embed_dim = 128`` (quick) / ``32`` (smoke)', '1024', 'CPU budget.'),
    ('``policy.steps = 5,000`` (quick) / ``100`` (smoke)', '20,000', 'CPU budget.'),
    ('"log E" as logsumexp − log N (all profiles)',
     "authors' ``log(1e-8 + mean(exp(·)))`` (``vip/trainer.py``)",
     'No 1e-8 term: the two agree to ~1e-8 relative.'),
    ('no centre crop after the random crop (quick, smoke: ``repr.center_crop = 1``)',
     'Resize(256) + CenterCrop(224) of every training sample after the 224-px crop (``vip/utils/data_loaders.py``'
     ' ``VIPBuffer.preprocess``) = ``repr.center_crop = 0.875`` (paper)',
     "The committed quick records were run without it; it drops 4 px per side of 64-px frames."),
    ('crop and centre crop in one bilinear resample at sub-pixel positions; w, h clamped to the frame (all '
     'profiles)',
     'torchvision ``RandomResizedCrop``: integer boxes, 10 tries then a centre-crop fallback, then bilinear '
     'Resize(256) and an integer CenterCrop(224) (``vip/utils/data_loaders.py``)',
     'The same region law up to the clamp (which only bites at area > 3/4 with aspect ≠ 1) and rounding; one '
     'interpolation instead of two.'),
)
_INDOMAIN_ROWS = deviations.rows(
    ('``repr.indomain_steps = 2,000`` (quick; paper and smoke: = ``repr.steps``), In-Domain VIP',
     '= ``repr.steps``',
     'CPU budget: 4 tasks per seed, 20–30 videos each.'),
)
DEVIATIONS = {**{m: _ROWS for m in ("vip_rwr", "vip_bc", "scratch_bc")},
              **{m: _ROWS + _INDOMAIN_ROWS for m in ("indomain_vip_rwr", "indomain_vip_bc")}}
__doc__ = deviations.docstring(__doc__, DEVIATIONS)

_REPR = {"gamma": 0.98, "num_negatives": 3, "l1_weight": 1e-3, "l2_weight": 1e-3, "crop_scale": [0.2, 1.0]}
_POLICY = {"hidden": [256, 256], "lr": 1e-3, "batch_size": 32, "tau": 0.1, "tau_with_failures": 1.0}

PROFILES = {
    "paper": {
        "repr": {**_REPR, "steps": 2_000_000, "batch_size": 32, "lr": 1e-4, "embed_dim": 1024, "log_every": 1000,
                 "center_crop": 224 / 256},
        "policy": {**_POLICY, "steps": 20_000},
    },
    "quick": {
        "repr": {**_REPR, "steps": 4_000, "indomain_steps": 2_000, "batch_size": 32, "lr": 1e-4, "embed_dim": 128,
                 "log_every": 200, "center_crop": 1.0},
        "policy": {**_POLICY, "steps": 5_000},
    },
    "smoke": {
        "repr": {**_REPR, "steps": 200, "batch_size": 16, "lr": 3e-4, "embed_dim": 32, "log_every": 50,
                 "center_crop": 1.0},
        "policy": {**_POLICY, "steps": 100},
    },
}


# ------------------------------------------------------------------------------------------------- encoder, crops
class ConvEncoder(nn.Module):
    """Nature-DQN conv stack (32·8×8/4, 64·4×4/2, 64·3×3/1, ReLU) + a linear layer to ``embed_dim``.

    Input: frames ``[..., 3, H, W]``, uint8 or float in [0, 255]; output ``[..., embed_dim]``.
    """

    def __init__(self, embed_dim: int = 128, frame_size: int = 64):
        super().__init__()
        self.embed_dim = embed_dim
        self.conv = nn.Sequential(
            nn.Conv2d(3, 32, 8, stride=4), nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1), nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            n_flat = self.conv(torch.zeros(1, 3, frame_size, frame_size)).shape[-1]
        self.fc = nn.Linear(n_flat, embed_dim)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        lead = frames.shape[:-3]
        x = frames.reshape(-1, *frames.shape[-3:]).float() / 255.0 - 0.5
        return self.fc(self.conv(x)).reshape(*lead, self.embed_dim)


def _resample(frames: torch.Tensor, w, h, cx, cy) -> torch.Tensor:
    """Bilinear resample of the region (width ``w``, height ``h`` as fractions of the frame, centre ``cx, cy`` in
    [-1, 1] coordinates; tensors ``[B]``) of each sample's frames ``[B, K, C, H, W]`` back to H×W (float)."""
    B, K, C, H, W = frames.shape
    theta = torch.zeros(B, 2, 3, device=frames.device)
    theta[:, 0, 0], theta[:, 0, 2], theta[:, 1, 1], theta[:, 1, 2] = w, cx, h, cy
    grid = F.affine_grid(theta, (B, K * C, H, W), align_corners=False)
    out = F.grid_sample(frames.reshape(B, K * C, H, W).float(), grid, mode="bilinear", align_corners=False)
    return out.reshape(B, K, C, H, W)


def random_resized_crop(frames: torch.Tensor, scale=(0.2, 1.0), ratio=(3 / 4, 4 / 3),
                        generator: torch.Generator | None = None, center: float = 1.0) -> torch.Tensor:
    """One random resized crop per sample, shared by all its frames: ``[B, K, C, H, W]`` → same shape (float).

    Area fraction ~ U(scale), aspect ratio log-uniform in ``ratio``, position uniform; bilinear resize back to H×W.
    ``center < 1`` then keeps the central ``center`` of the crop's width and height (the authors' Resize(256) +
    CenterCrop(224) after their 224-px crop is ``center = 224/256``), composed into the same single resample.
    """
    B = frames.shape[0]
    u = torch.rand(B, 4, generator=generator, device="cpu").to(frames.device)
    area = scale[0] + (scale[1] - scale[0]) * u[:, 0]
    log_r = math.log(ratio[0]) + (math.log(ratio[1]) - math.log(ratio[0])) * u[:, 1]
    aspect = torch.exp(log_r)
    w = torch.sqrt(area * aspect).clamp(max=1.0)  # fractions of the full width / height
    h = torch.sqrt(area / aspect).clamp(max=1.0)
    cx = (1 - w) * (2 * u[:, 2] - 1)  # crop centre in [-1, 1] coordinates, crop inside the frame
    cy = (1 - h) * (2 * u[:, 3] - 1)
    return _resample(frames, w * center, h * center, cx, cy)


def center_crop(frames: torch.Tensor, center: float) -> torch.Tensor:
    """The central ``center`` of every frame's width and height, resized back: ``[..., C, H, W]`` → same (float)."""
    flat = frames.reshape(-1, 1, *frames.shape[-3:])
    full = torch.full((flat.shape[0],), float(center), device=frames.device)
    return _resample(flat, full, full, torch.zeros_like(full), torch.zeros_like(full)).reshape(frames.shape)


# ------------------------------------------------------------------------------------------------- sampling
def vip_indices(lengths: torch.Tensor, batch_size: int, generator: torch.Generator | None = None):
    """The authors' VIP sub-trajectory sampling, vectorised: video v ~ U, start ~ U[0, T−2), end ~ U[start+1, T),
    t ~ U[start, end), t+1. Returns ``(video, start, end, t, t_next)`` int64 ``[B]`` each; needs T ≥ 3."""
    lengths = torch.as_tensor(lengths, dtype=torch.int64)
    if (lengths < 3).any():
        raise ValueError("VIP sampling needs videos of at least 3 frames")

    def uniform(lo, hi):  # integer in [lo, hi)
        return lo + (torch.rand(lo.shape, generator=generator) * (hi - lo)).long().clamp(max=hi - lo - 1)

    video = torch.randint(len(lengths), (batch_size,), generator=generator)
    T = lengths[video]
    start = uniform(torch.zeros_like(T), T - 2)
    end = uniform(start + 1, T)
    t = uniform(start, end)
    return video, start, end, t, torch.minimum(t + 1, end)


def gather(videos: torch.Tensor, video: torch.Tensor, *indices: torch.Tensor) -> torch.Tensor:
    """Frames ``[B, len(indices), C, H, W]`` from padded ``videos`` ``[V, T_max, C, H, W]``."""
    return torch.stack([videos[video, idx] for idx in indices], dim=1)


def sample_vip_batch(videos: torch.Tensor, lengths: torch.Tensor, batch_size: int,
                     generator: torch.Generator | None = None) -> dict:
    """``{"frames": [B, 4, C, H, W] (o_0, g, o_t, o_{t+1}), "reward": [B] (= 1[t = end] − 1)}``."""
    video, start, end, t, t_next = vip_indices(lengths, batch_size, generator)
    return {"frames": gather(videos, video, start, end, t, t_next), "reward": (t == end).float() - 1.0}


# ------------------------------------------------------------------------------------------------- VIP loss
def log_mean_exp(x: torch.Tensor) -> torch.Tensor:
    return torch.logsumexp(x.flatten(), dim=0) - math.log(x.numel())


def vip_objective(e0, eg, es, es_next, reward, gamma: float, num_negatives: int, l1_weight: float,
                  l2_weight: float, all_embeddings=None, sign: float = 1.0, generator=None) -> dict:
    """The VIP objective's terms from embeddings ``[B, D]`` (see the module docstring); returns a dict of scalars.

    ``sign=+1`` is the reference (authors' code); ``sign=-1`` is the paper's Eq. 6 as printed (collapses).
    """
    d0 = torch.linalg.norm(e0 - eg, dim=-1)
    d = torch.linalg.norm(es - eg, dim=-1)
    d_next = torch.linalg.norm(es_next - eg, dim=-1)
    # exp(-(r + γ V(o') − V(o))) with V = −d
    main = log_mean_exp(sign * (-reward + gamma * d_next - d))
    out = {"initial": (1 - gamma) * d0.mean(), "main": main, "negatives": torch.zeros((), device=e0.device)}
    if num_negatives > 0:
        B = es.shape[0]
        perms = [torch.randperm(B, generator=generator).to(es.device) for _ in range(num_negatives)]
        d_neg = torch.cat([torch.linalg.norm(es[p] - eg, dim=-1) for p in perms])
        d_next_neg = torch.cat([torch.linalg.norm(es_next[p] - eg, dim=-1) for p in perms])
        r_neg = -torch.ones_like(d_neg)
        out["negatives"] = log_mean_exp(sign * (-r_neg + gamma * d_next_neg - d_neg))
    emb = torch.cat([e0, eg, es, es_next]) if all_embeddings is None else all_embeddings
    out["l1"] = l1_weight * torch.linalg.norm(emb, ord=1, dim=-1).mean()
    out["l2"] = l2_weight * torch.linalg.norm(emb, ord=2, dim=-1).mean()
    out["vip"] = out["initial"] + out["main"] + out["negatives"]
    return out


class VIPLoss(LossModule):
    """VIP representation loss (module docstring). Reads ``frames`` ``[B, 4, 3, H, W]`` = (o_0, g, o_t, o_{t+1})
    and optionally ``reward`` ``[B]`` (default −1); ``center_crop`` (``repr.center_crop``) as
    :func:`random_resized_crop`'s ``center``. Writes ``loss_vip`` (initial + main + negatives), ``loss_l1``,
    ``loss_l2`` (weighted penalties) and metrics ``vip_initial``, ``vip_main``, ``vip_negatives``, ``d_goal``."""

    def __init__(self, encoder: nn.Module, gamma: float = 0.98, num_negatives: int = 3, l1_weight: float = 1e-3,
                 l2_weight: float = 1e-3, crop_scale=(0.2, 1.0), augment: bool = True, sign: float = 1.0,
                 generator: torch.Generator | None = None, center_crop: float = 1.0):
        super().__init__()
        self.encoder = encoder
        self.gamma, self.num_negatives = gamma, num_negatives
        self.l1_weight, self.l2_weight = l1_weight, l2_weight
        self.crop_scale, self.augment, self.sign = tuple(crop_scale), augment, sign
        self.generator, self.center_crop = generator, float(center_crop)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        frames = tensordict.get("frames")
        B = frames.shape[0]
        if self.augment:
            frames = random_resized_crop(frames, self.crop_scale, generator=self.generator, center=self.center_crop)
        elif self.center_crop < 1.0:  # the authors' preprocess runs with or without augmentation
            frames = center_crop(frames, self.center_crop)
        emb = self.encoder(frames)  # [B, 4, D]
        reward = tensordict.get("reward", None)
        reward = -torch.ones(B, device=emb.device) if reward is None else reward.reshape(B).float()
        terms = vip_objective(emb[:, 0], emb[:, 1], emb[:, 2], emb[:, 3], reward, self.gamma, self.num_negatives,
                              self.l1_weight, self.l2_weight, all_embeddings=emb.reshape(-1, emb.shape[-1]),
                              sign=self.sign, generator=self.generator)
        from tensordict import TensorDict

        return TensorDict({
            "loss_vip": terms["vip"], "loss_l1": terms["l1"], "loss_l2": terms["l2"],
            "vip_initial": terms["initial"].detach(), "vip_main": terms["main"].detach(),
            "vip_negatives": terms["negatives"].detach(),
            "d_goal": torch.linalg.norm(emb[:, 2] - emb[:, 1], dim=-1).mean().detach(),
        }, batch_size=[])


# ------------------------------------------------------------------------------------------------- rewards
@torch.no_grad()
def goal_embedding(encoder: nn.Module, goal_frames: torch.Tensor) -> torch.Tensor:
    """Mean embedding of one or several goal images ``[G, 3, H, W]`` (or ``[3, H, W]``) → ``[D]``."""
    emb = encoder(goal_frames)
    return emb.reshape(-1, emb.shape[-1]).mean(0)


@torch.no_grad()
def embedding_reward(encoder: nn.Module, frames: torch.Tensor, next_frames: torch.Tensor,
                     goal_emb: torch.Tensor) -> torch.Tensor:
    """R = V(o', g) − V(o, g) = d(o) − d(o') for frames ``[..., 3, H, W]`` → ``[...]``."""
    d = torch.linalg.norm(encoder(frames) - goal_emb, dim=-1)
    d_next = torch.linalg.norm(encoder(next_frames) - goal_emb, dim=-1)
    return d - d_next


def rwr_weights(reward: torch.Tensor, tau: float) -> torch.Tensor:
    """w = exp(τ·R); τ = 0 gives w ≡ 1 (behaviour cloning)."""
    return torch.exp(tau * reward)


# ------------------------------------------------------------------------------------------------- policies
class VisuomotorPolicy(nn.Module):
    """a = tanh(MLP(BatchNorm([φ(o), proprio]))); φ frozen (pre-trained / in-domain) or trained (Scratch-BC)."""

    def __init__(self, encoder: nn.Module, proprio_dim: int, act_dim: int, hidden=(256, 256),
                 freeze_encoder: bool = True):
        super().__init__()
        self.encoder, self.freeze_encoder = encoder, freeze_encoder
        if freeze_encoder:
            for p in encoder.parameters():
                p.requires_grad_(False)
        in_dim = encoder.embed_dim + proprio_dim
        layers: list[nn.Module] = [nn.BatchNorm1d(in_dim)]
        for fan_in, fan_out in zip([in_dim, *hidden[:-1]], hidden):
            layers += [nn.Linear(fan_in, fan_out), nn.ReLU()]
        layers += [nn.Linear(hidden[-1], act_dim), nn.Tanh()]
        self.head = nn.Sequential(*layers)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.freeze_encoder:
            self.encoder.eval()
        return self

    def forward(self, pixels: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        if self.freeze_encoder:
            with torch.no_grad():
                z = self.encoder(pixels)
        else:
            z = self.encoder(pixels)
        return self.head(torch.cat([z, proprio.float()], dim=-1))


def make_policy(encoder: nn.Module, proprio_dim: int, act_dim: int, hidden=(256, 256),
                freeze_encoder: bool = True) -> TensorDictModule:
    """A ``TensorDictModule`` reading ``pixels`` ``[N, 3, H, W]`` and ``proprio`` ``[N, P]``, writing ``action``."""
    net = VisuomotorPolicy(encoder, proprio_dim, act_dim, list(hidden), freeze_encoder)
    return TensorDictModule(net, in_keys=["pixels", "proprio"], out_keys=["action"])


class RWRLoss(LossModule):
    """Reward-weighted regression: mean_i exp(τ·R_i)·‖π(x_i) − a_i‖² (τ = 0: BC).

    Reads ``pixels``, ``proprio``, ``action`` and (when τ ≠ 0) ``reward`` ``[B]`` or ``[B, 1]`` — the embedding
    reward d(o) − d(o') precomputed with the frozen representation (:func:`embedding_reward`). Writes ``loss_rwr``
    and the metrics ``weight_mean`` / ``weight_max``.
    """

    def __init__(self, policy: TensorDictModule, tau: float = 0.1):
        super().__init__()
        self.policy, self.tau = policy, tau

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        from tensordict import TensorDict

        action = tensordict.get("action")
        pred = self.policy.module(tensordict.get("pixels"), tensordict.get("proprio"))
        sq = ((pred - action) ** 2).sum(-1)
        if self.tau == 0:
            w = torch.ones_like(sq)
        else:
            w = rwr_weights(tensordict.get("reward").reshape(sq.shape).float(), self.tau)
        return TensorDict({"loss_rwr": (w * sq).mean(), "weight_mean": w.mean().detach(),
                           "weight_max": w.max().detach()}, batch_size=[])


# ------------------------------------------------------------------------------------------------- transform
class VIPRewardTransform(Transform):
    """Replaces the env reward by the VIP reward d(o) − d(o'), d(x) = ‖φ(x) − φ(g)‖₂, from a frozen encoder.

    The goal: ``goal_frames`` given at construction or by :meth:`set_goal` before a reset (one or several images;
    their mean embedding), or the goal image(s) an env itself writes as ``goal_key`` in its reset tensordict.
    Observation ``in_key`` holds pixels ``[*batch, 3, H, W]`` (uint8 or float 0–255). The distance d(o) is carried in the tensordict as ``distance_key``
    so the reward needs one encoder call per step.
    """

    def __init__(self, encoder: nn.Module, goal_frames: torch.Tensor | None = None, in_key: str = "pixels",
                 goal_key: str = "goal_pixels", distance_key: str = "vip_distance"):
        super().__init__(in_keys=[in_key], out_keys=["reward"])
        self.encoder = encoder.eval()
        for p in self.encoder.parameters():
            p.requires_grad_(False)
        self.goal_key, self.distance_key = goal_key, distance_key
        self.goal_emb = None if goal_frames is None else goal_embedding(encoder, goal_frames)

    def set_goal(self, goal_frames: torch.Tensor) -> None:
        """Use the mean embedding of ``goal_frames`` (``[G, 3, H, W]`` or ``[3, H, W]``) from the next reset on."""
        self.goal_emb = goal_embedding(self.encoder, goal_frames)

    @torch.no_grad()
    def _distance(self, pixels: torch.Tensor) -> torch.Tensor:
        return torch.linalg.norm(self.encoder(pixels) - self.goal_emb, dim=-1, keepdim=True)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        goal = tensordict_reset.get(self.goal_key, None)  # an env that emits its goal image at reset
        if goal is not None:
            self.goal_emb = goal_embedding(self.encoder, goal)
        if self.goal_emb is None:
            raise RuntimeError(f"VIPRewardTransform needs goal_frames, set_goal(...) or {self.goal_key!r} at reset")
        tensordict_reset.set(self.distance_key, self._distance(tensordict_reset.get(self.in_keys[0])))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        d = tensordict.get(self.distance_key)
        d_next = self._distance(next_tensordict.get(self.in_keys[0]))
        next_tensordict.set("reward", (d - d_next).to(torch.float32))
        next_tensordict.set(self.distance_key, d_next)
        return next_tensordict

    def transform_observation_spec(self, observation_spec):
        batch = observation_spec.shape
        observation_spec[self.distance_key] = Unbounded(shape=(*batch, 1), dtype=torch.float32,
                                                        device=observation_spec.device)
        return observation_spec

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:  # offline use: d(o) of the stored pixels
        if self.goal_emb is None:
            raise RuntimeError("VIPRewardTransform has no goal yet")
        tensordict.set(self.distance_key, self._distance(tensordict.get(self.in_keys[0])))
        return tensordict
