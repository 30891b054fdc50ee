"""VIP-table throughput: representation updates/s (VIP and R3M losses on the conv encoder) and Fetch offscreen
rendering frames/s.

Encoder rows time one full update (sample a batch from synthetic padded videos, random crops, encoder forward,
loss, backward, Adam step) at the ``quick`` and ``paper`` repr configs of algos.vip / algos.r3m; FLOPs per update are
counted with ``torch.utils.flop_counter`` so the row can be compared with the fp32 GEMM peak of the same run.
Rendering rows step a real gymnasium-robotics Fetch env with random actions and render ``rgb_array`` frames at the
suite's 64² (and 128²) size, i.e. what demo / corpus generation and pixel evaluation pay per frame.
"""
from __future__ import annotations

import time

import numpy as np
import torch
from tensordict import TensorDict
from torch.utils.flop_counter import FlopCounterMode

from algos import r3m, vip
from bench.perf.common import gemm_peak_gflops, median_ms


def _videos(n_videos: int = 16, length: int = 50, size: int = 64, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    videos = torch.randint(0, 256, (n_videos, length, 3, size, size), dtype=torch.uint8, generator=g)
    return videos, torch.full((n_videos,), length, dtype=torch.long)


def _encoder_update(kind: str, profile: str):
    """A closure doing one representation update, and its FLOPs."""
    cfg = (r3m.PROFILES if kind == "r3m" else vip.PROFILES)[profile]["repr"]
    torch.manual_seed(0)
    encoder = vip.ConvEncoder(embed_dim=int(cfg["embed_dim"]))
    gen = torch.Generator().manual_seed(0)
    if kind == "r3m":
        loss = r3m.R3MLoss(encoder, generator=gen)
        sample = r3m.sample_r3m_batch
    else:
        loss = vip.VIPLoss(encoder, gamma=cfg["gamma"], num_negatives=cfg["num_negatives"], generator=gen)
        sample = vip.sample_vip_batch
    opt = torch.optim.Adam(encoder.parameters(), lr=float(cfg["lr"]))
    videos, lengths = _videos()
    batch_size = int(cfg["batch_size"])

    def step():
        td = TensorDict(sample(videos, lengths, batch_size, gen), batch_size=[batch_size])
        out = loss(td)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()

    with FlopCounterMode(display=False) as counter:
        step()
    return step, counter.get_total_flops(), batch_size


def _render_fps(task: str, size: int, frames: int = 60) -> float:
    from bench.tasks.fetch import envs as fetch

    env = fetch.make_env(task, render=True, size=size)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    env.render()
    start = time.perf_counter()
    for _ in range(frames):
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        env.render()
        if term or trunc:
            env.reset()
    fps = frames / (time.perf_counter() - start)
    env.close()
    return fps


def run(quick: bool = False) -> list[dict]:
    rows = []
    peak = gemm_peak_gflops(reps=1 if quick else 3)
    for kind in ("vip", "r3m"):
        for profile in (["quick"] if quick else ["quick", "paper"]):
            step, flops, batch = _encoder_update(kind, profile)
            ms = median_ms(step, reps=3 if quick else 7, warmup=1)
            achieved = flops / (ms * 1e-3) / 1e9
            rows.append({"name": f"{kind}/{profile} encoder update", "batch": batch, "median_ms": round(ms, 1),
                         "updates_per_s": round(1e3 / ms, 2), "gflop_per_step": round(flops / 1e9, 2),
                         "achieved_gflops": round(achieved, 1), "peak_gflops": round(peak, 1),
                         "frac_of_peak": round(achieved / peak, 3), "threads": torch.get_num_threads()})
    for task in (["push"] if quick else ["reach", "push", "pick_and_place", "slide"]):
        for size in ([64] if quick else [64, 128]):
            fps = [_render_fps(task, size) for _ in range(1 if quick else 3)]
            rows.append({"name": f"render {task} {size}²", "frames_per_s": round(float(np.median(fps)), 1),
                         "threads": torch.get_num_threads()})
    return rows
