"""QRL speed: full update steps (2 critics + actor, forward + backward + all optimizer steps) and the IQE head.

``run(quick) -> list[dict]``; one row per measurement with the median time, steps/s, analytic matmul GFLOP per step,
achieved GFLOP/s and the fraction of the fp32 GEMM peak measured in the same run (a 4096² matmul). The official
code's timings on this machine (quasimetric-rl @ 0a611a4 timed here; 2 threads, quiet machine) are quoted in
``official_ms`` for the ≥ 2× target; the IQE comparison runs both implementations here, in the same process.

    python -m bench.perf.qrl [--quick] [--threads N] [--json out.json]
"""
from __future__ import annotations

import argparse
import copy
import json
import os
from unittest import mock

import torch
from tensordict import TensorDict

from algos import qrl
from bench.perf.common import gemm_peak_gflops, median_ms
from bench.core.loop import update

# anchors: the official quasimetric-rl code @ 0a611a4 (torchqmet IQE), one full training step timed on this machine
# (2 threads, quiet machine); paper_b4096 was estimated, not timed directly; none was taken at the quick profile's size
OFFICIAL_MS = {"paper_b4096": 14_000.0, "paper_b256": 815.0, "reduced_b256": 120.0, "quick_b256": None,
               "iqe_4096x2048": 728.0}


# --------------------------------------------------------------------------------------------------------------------
# reference IQE implementations (same closed form, the straightforward way) for the IQE comparison
# --------------------------------------------------------------------------------------------------------------------

def iqe_endpoint_sort(x: torch.Tensor, y: torch.Tensor, dim_per_component: int) -> torch.Tensor:
    """The official torchqmet approach: sort all 2D endpoints, count covering intervals with a cumulative sum,
    integrate the indicator. Plain autograd."""
    x = x.unflatten(-1, (-1, dim_per_component))
    y = y.unflatten(-1, (-1, dim_per_component))
    D = dim_per_component
    valid = x < y
    points, idx = torch.cat(torch.broadcast_tensors(x, y), dim=-1).sort(dim=-1)
    # −(coverage increment) at each sorted endpoint: a start of a valid interval adds −1, its end +1
    neg_increment = torch.gather(valid, -1, idx % D) * torch.where(idx < D, -1, 1)
    neg_covered = (torch.cumsum(neg_increment, dim=-1) < 0) * (-1.0)
    neg_jump = torch.cat([neg_covered[..., :1], torch.diff(neg_covered, dim=-1)], dim=-1)
    return (points * neg_jump).sum(-1)


def iqe_start_sort_autograd(x: torch.Tensor, y: torch.Tensor, dim_per_component: int) -> torch.Tensor:
    """Sort by interval start + cumulative max, differentiated by plain autograd (no custom backward, no chunks)."""
    starts = x.unflatten(-1, (-1, dim_per_component))
    ends = torch.maximum(x, y).unflatten(-1, (-1, dim_per_component))
    starts_sorted, order = starts.sort(dim=-1)
    running_max = ends.gather(-1, order).cummax(dim=-1).values
    gaps = (starts_sorted[..., 1:] - running_max[..., :-1]).clamp_min(0).sum(-1)
    return running_max[..., -1] - starts_sorted[..., 0] - gaps


class OfficialStructureLoss(qrl.QRLLoss):
    """The same losses computed the way the official trainer does (for a same-run, same-machine baseline): the
    projector re-applied inside every distance call, the endpoint-sort IQE through plain autograd, separate actor
    calls for the actor and BC terms, critic parameters frozen with ``requires_grad_(False)``. Values match
    ``QRLLoss``; only the computation differs. Not the official code itself (that is not installed here)."""

    def _qm(self, critic, zx, zy, bidirectional=False):
        px, py = critic.projector(zx), critic.projector(zy)
        if bidirectional:
            px, py = torch.stack([px, py], -2), torch.stack([py, px], -2)
        comps = iqe_endpoint_sort(px.float(), py.float(), critic.iqe.dim_per_component)
        return critic.iqe.reduce(comps)

    def _critic_terms(self, critic, s, s_next, a, near=None):  # ``near``: unused, the recipe pushes random pairs only
        z, z_next = critic.encoder(s), critic.encoder(s_next)
        d_rand = self._qm(critic, z, z_next.roll(1, 0))
        push = torch.nn.functional.softplus(self.offset - d_rand, beta=self.beta).mean()
        d_local = self._qm(critic, z, z_next)
        violation = (d_local - self.step_cost).relu().square().mean() - self.epsilon**2
        lam = critic.lagrange_multiplier()
        constraint = qrl._GradReverse.apply(lam) * violation
        d_dyn = self._qm(critic, critic.predict_next(z, a), z_next, bidirectional=True)
        dynamics = self.dynamics_weight * d_dyn.square().mean()
        return (push, constraint, dynamics), (z, z_next), {"lambda": lam}

    def _actor_terms(self, s, s_next, g_future, a_data, critic_latents, reproject_goals: bool = False):
        # the goal latents go through the critic's projector here in any case (as in the official code), so the
        # official update order (``reproject_goals``) needs nothing more
        loc, scale = self.actor(s, s_next.roll(1, 0))
        action = torch.tanh(loc + scale * torch.randn_like(loc))
        dists = []
        for critic, (z, z_next, *_) in zip(self.critics, critic_latents):
            flags = [p.requires_grad for p in critic.parameters()]
            for p in critic.parameters():
                p.requires_grad_(False)
            z_pred = critic.predict_next(z.detach(), action)
            dists.append(self._qm(critic, z_pred, z_next.detach().roll(1, 0)))
            for p, f in zip(critic.parameters(), flags):
                p.requires_grad_(f)
        loss_actor = torch.stack(dists, -1).amax(-1).mean()
        loc_bc, scale_bc = self.actor(s, g_future)
        log_prob = qrl.clipped_tanh_normal_log_prob(loc_bc, scale_bc, a_data, self.bc_clip)
        return loss_actor, -self.bc_weight * log_prob.mean(), {}


# --------------------------------------------------------------------------------------------------------------------
# analytic matmul FLOPs of one QRL update as algos/qrl.py computes it
# --------------------------------------------------------------------------------------------------------------------

def _mlp_macs(sizes: list[int]) -> tuple[int, int]:
    """(first-layer MACs, remaining MACs) per row of an MLP with layer sizes ``sizes``."""
    macs = [a * b for a, b in zip(sizes[:-1], sizes[1:])]
    return macs[0], sum(macs[1:])


def update_flops(m: dict, batch: int, obs_dim: int = 4, act_dim: int = 2) -> float:
    """Matmul FLOPs of forward + backward: 2·MACs forward, 2·MACs for each of grad-input and grad-weight.
    First layers fed by data need no grad-input; frozen critic passes in the actor term need no grad-weight."""
    lat, iqe_in = m["latent_dim"], m["iqe_components"] * m["iqe_dim_per_component"]
    enc = _mlp_macs([obs_dim, *m["encoder_hidden"], lat])
    dyn = _mlp_macs([lat + act_dim, *m["dynamics_hidden"], lat])
    proj = _mlp_macs([lat, *m["projector_hidden"], iqe_in])
    act = _mlp_macs([2 * obs_dim, *m["actor_hidden"], 2 * act_dim])
    per_critic = (2 * batch * (4 * enc[0] + 6 * enc[1])  # encoder on [s, s']
                  + batch * 6 * sum(dyn)  # dynamics on z
                  + 3 * batch * 6 * sum(proj)  # projector on [z, z', ẑ']
                  + batch * 4 * sum(dyn) + batch * 4 * sum(proj))  # actor term through the frozen critic
    actor = 2 * batch * (4 * act[0] + 6 * act[1])  # actor on [(s, g_random), (s, g_future)]
    return float(m["num_critics"] * per_critic + actor)


# --------------------------------------------------------------------------------------------------------------------
# timing
# --------------------------------------------------------------------------------------------------------------------

def _config(widths: int, latent: int, comps: int, dims: int, actor: list[int], batch: int, bf16: bool) -> dict:
    cfg = copy.deepcopy(qrl.PROFILES["paper"])
    cfg["method"] = "qrl"
    cfg["model"].update({"encoder_hidden": [widths] * 3, "latent_dim": latent, "projector_hidden": [widths] * 2,
                         "iqe_components": comps, "iqe_dim_per_component": dims, "dynamics_hidden": [widths] * 3,
                         "actor_hidden": actor, "autocast": "bf16" if bf16 else None})
    cfg["train"]["batch_size"] = batch
    return cfg


def _random_batch(batch: int, device) -> TensorDict:
    g = torch.Generator(device="cpu").manual_seed(0)
    td = TensorDict({
        "observation": torch.randn(batch, 4, generator=g),
        "action": torch.rand(batch, 2, generator=g) * 2 - 1,
        ("next", "observation"): torch.randn(batch, 4, generator=g),
        "goal": torch.randn(batch, 4, generator=g),
    }, batch_size=[batch])
    return td.to(device)


def time_update(cfg: dict, device, reps: int, warmup: int, official_structure: bool = False) -> float:
    torch.manual_seed(0)
    agent = qrl.make_agent(cfg, 4, 4, 2, device)
    if official_structure:  # same parameters, official computation structure
        ours = agent.loss_module
        agent.loss_module = OfficialStructureLoss(list(ours.critics), ours.actor, cfg["loss"], autocast=ours.autocast)
        # and the official optimizer implementation: torch's default (for-loop) AdamW, not the fused one we use
        agent.optimizers = [torch.optim.AdamW(o.param_groups[0]["params"], lr=o.param_groups[0]["lr"],
                                              weight_decay=o.param_groups[0]["weight_decay"])
                            for o in agent.optimizers]
    batch = _random_batch(cfg["train"]["batch_size"], device)

    return median_ms(lambda: update(agent, batch), reps=reps, warmup=warmup, device=device)


def _torch_form(fn):
    """``fn`` run with ``GCRL_IQE_KERNEL=torch`` (the autograd node keeps its implementation for the backward)."""
    return lambda: mock.patch.dict(os.environ, {"GCRL_IQE_KERNEL": "torch"})(fn)()


def time_iqe(device, reps: int, batch: int = 4096, comps: int = 64, dims: int = 32) -> list[dict]:
    g = torch.Generator(device="cpu").manual_seed(0)
    x = torch.randn(batch, comps * dims, generator=g).to(device).requires_grad_()
    y = torch.randn(batch, comps * dims, generator=g).to(device).requires_grad_()
    w = torch.randn(batch, comps, generator=g).to(device)
    impls = {"ours (algos.qrl.iqe_components)": lambda: qrl.iqe_components(x, y, dims),
             "ours, torch form (GCRL_IQE_KERNEL=torch)": _torch_form(lambda: qrl.iqe_components(x, y, dims)),
             "endpoint sort + cumsum (torchqmet approach)": lambda: iqe_endpoint_sort(x, y, dims),
             "start sort + cummax, autograd": lambda: iqe_start_sort_autograd(x, y, dims)}
    # identical results (values and gradients) before timing
    outs = {}
    for name, fn in impls.items():
        d = fn()
        outs[name] = (d.detach(), *torch.autograd.grad((d * w).sum(), [x, y]))
    ref = outs["endpoint sort + cumsum (torchqmet approach)"]
    rows = []
    times = {}
    for name, fn in impls.items():
        times[name] = median_ms(lambda: fn().sum().backward(), reps=reps, warmup=1, device=device)
    for name in impls:
        err = max((a - b).abs().max().item() for a, b in zip(outs[name], ref))
        rows.append({"name": f"IQE fwd+bwd: {name}", "config": f"inputs ({batch}, {comps * dims}), {comps}x{dims}",
                     "median_ms": times[name], "steps_per_s": 1e3 / times[name],
                     "max_abs_diff_vs_endpoint_sort": err,
                     "speedup_vs_endpoint_sort": times["endpoint sort + cumsum (torchqmet approach)"] / times[name],
                     "official_ms": OFFICIAL_MS["iqe_4096x2048"]})
    return rows


def run(quick: bool = False, device: str | torch.device = "cpu") -> list[dict]:
    device = torch.device(device)
    big_reps = 2 if quick else 3
    reps = 5 if quick else 10
    peak = gemm_peak_gflops(device)
    peak_bf16 = gemm_peak_gflops(device, dtype=torch.bfloat16)
    paper_actor = [1024] * 4
    configs = [
        ("paper_b4096", "paper (widths 1024, latent 256, IQE 64x32, actor 1024x4), batch 4096",
         dict(widths=1024, latent=256, comps=64, dims=32, actor=paper_actor, batch=4096), big_reps, 1),
        ("paper_b256", "paper widths, batch 256",
         dict(widths=1024, latent=256, comps=64, dims=32, actor=paper_actor, batch=256), reps, 2),
        ("reduced_b256", "reduced (widths 256, latent 64, IQE 16x32, actor 256x3), batch 256",
         dict(widths=256, latent=64, comps=16, dims=32, actor=[256] * 3, batch=256), reps * 2, 3),
        ("quick_b256", "the quick profile (widths 128, latent 64, IQE 8x16, actor 256x3), batch 256",
         dict(widths=128, latent=64, comps=8, dims=16, actor=[256] * 3, batch=256), reps * 2, 3),
    ]
    rows = [{"name": "GEMM 4096² fp32", "config": "peak reference", "achieved_gflops": peak},
            {"name": "GEMM 4096² bf16", "config": "peak reference", "achieved_gflops": peak_bf16}]
    fp32_ms = {}
    for key, desc, kw, r, warm in configs:
        cfg = _config(bf16=False, **kw)
        base_ms = time_update(cfg, device, r, warm, official_structure=True)
        rows.append({"name": "QRL update fp32, official computation structure (same run)", "config": desc,
                     "median_ms": base_ms, "steps_per_s": 1e3 / base_ms, "official_ms": OFFICIAL_MS[key]})
        for bf16 in (False, True):
            cfg = _config(bf16=bf16, **kw)
            ms = time_update(cfg, device, r, warm)
            if not bf16:
                fp32_ms[key] = ms
            flops = update_flops(cfg["model"], kw["batch"])
            rows.append({"name": f"QRL update {'bf16 autocast' if bf16 else 'fp32'}", "config": desc,
                         "median_ms": ms, "steps_per_s": 1e3 / ms, "gflop_per_step": flops / 1e9,
                         "achieved_gflops": flops / 1e9 / (ms * 1e-3),
                         "frac_fp32_peak": flops / 1e9 / (ms * 1e-3) / peak,
                         "official_ms": OFFICIAL_MS[key],
                         "speedup_vs_official": OFFICIAL_MS[key] / ms if OFFICIAL_MS[key] else None,
                         "speedup_vs_official_structure_same_run": base_ms / ms})
    # the opt-in near-pair push (loss.push_near_goals) at the quick size: its cost over the plain quick update above
    key, desc, kw, r, warm = configs[-1]
    near_cfg = _config(bf16=False, **kw)
    near_cfg["loss"]["push_near_goals"] = 16
    near_ms = time_update(near_cfg, device, r, warm)
    rows.append({"name": "QRL update fp32, loss.push_near_goals=16 (opt-in)", "config": desc,
                 "median_ms": near_ms, "steps_per_s": 1e3 / near_ms, "cost_vs_plain_same_run": near_ms / fp32_ms[key]})
    rows += time_iqe(device, 3 if quick else 5)
    # the machine is shared: re-measure the peak at the end and normalise by the better of the two measurements
    peak_end = gemm_peak_gflops(device)
    if peak_end > peak:
        for row in rows:
            if "frac_fp32_peak" in row:
                row["frac_fp32_peak"] = row["achieved_gflops"] / peak_end
    rows.append({"name": "GEMM 4096² fp32 (end of run)", "config": "peak reference", "achieved_gflops": peak_end})
    for row in rows:
        row.setdefault("threads", torch.get_num_threads())
        row.setdefault("device", str(device))
    return rows


def _print(rows: list[dict]) -> None:
    cols = ["name", "config", "median_ms", "steps_per_s", "gflop_per_step", "achieved_gflops", "frac_fp32_peak",
            "official_ms", "speedup_vs_official", "speedup_vs_official_structure_same_run", "speedup_vs_endpoint_sort",
            "max_abs_diff_vs_endpoint_sort", "threads"]
    for row in rows:
        parts = []
        for c in cols:
            if c in row:
                v = row[c]
                parts.append(f"{c}={v:.4g}" if isinstance(v, float) else f"{c}={v}")
        print(" | ".join(parts))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    rows = run(args.quick, args.device)
    _print(rows)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
