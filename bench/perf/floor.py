"""How far each method's quick update is from its FLOP bound, and what the rest of the time is (per-op breakdown).

For every trained Maze2D method, the update of its ``quick`` profile exactly as a run builds it
(``bench.experiments.maze2d.resolve``, the method's ``make_agent``, the goal sampler on synthetic transitions: the
cost does not depend on the data; Diffuser: random trajectory windows of large's horizon), one torch thread:

- ``median_ms``: one full update (forward, backward, optimizer steps, target updates), median over repeats;
- ``gflop``: its matmul / convolution FLOPs (torch's formulas, ``MatmulFlops``);
- ``bound_ms`` = gflop / the run's fp32 GEMM peak (4096² matmul), ``x_bound`` = median / bound (the issue's target
  is ≤ 2);
- from one ``torch.profiler`` pass: ``gemm_share`` (the GEMM and convolution ops' share of the self time),
  ``gemm_ms`` = share × median (the share is taken within one pass, so that a noisy machine does not mix passes),
  ``gemm_gflops`` (the rate those ops reach at the method's own shapes), ``other_ms`` = median − gemm (everything
  else: pointwise ops, copies, optimizer, autograd bookkeeping) and the three costliest other ops (profiled self
  time, ms per update; the profiler's own overhead inflates these a little).

``gemm_ms`` is the floor of this update without changing its arithmetic: fusing or compiling away every other op
would leave it; below it only larger GEMMs (wider layers, bigger batches, several critics as one batched GEMM) or
fewer FLOPs go.

    python -m bench perf --only floor
"""
from __future__ import annotations

import torch

from bench.perf.common import MatmulFlops, median_ms, single_threaded, synthetic_transitions, gemm_peak_gflops

METHODS = ("gcbc", "qrl", "crl", "msg", "msg_her", "diffuser")
DIFFUSER_MAZE = "large"  # its U-Net's cost grows with the plan's length: the longest horizon
GEMM_OPS = {"aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::matmul", "aten::linear",
            "aten::convolution", "aten::_convolution", "aten::mkldnn_convolution", "aten::convolution_backward",
            "aten::_mkldnn_convolution"}


def quick_agent(algo: str, data=None, profile: str = "quick", device="cpu", batch_size: int | None = None):
    """``(agent, batch, cfg)``: ``algo``'s agent at ``profile`` (quick by default) on ``device`` and one batch from
    the real goal sampler (drawn on CPU, moved to ``device``); ``batch_size``: the profile's unless given."""
    from algos import registry
    from bench.experiments import maze2d
    from bench.tasks.maze2d.mazes import get_maze
    from bench.tasks.maze2d.replay import GoalConditionedSampler

    if algo == "diffuser":  # trained on trajectory windows, not goal-conditioned transitions
        from bench.perf.diffuser import _agent_and_batch

        return _agent_and_batch(profile, DIFFUSER_MAZE, device, batch_size)
    overrides = [f"train.batch_size={batch_size}"] if batch_size else []
    cfg = maze2d.resolve(algo, "umaze", profile, 0, overrides + ([f"device={device}"] if device != "cpu" else []))
    torch.manual_seed(0)
    agent = registry.get(algo).hook("make_agent")(cfg, 4, 4, 2, torch.device(device))
    data = synthetic_transitions(100_000) if data is None else data
    sampler = GoalConditionedSampler(data, maze2d.resolve_goal_specs(cfg, get_maze("umaze")),
                                     cfg["train"]["batch_size"], seed=0,
                                     success_radius=cfg["sampler"]["success_radius"])
    if getattr(agent, "on_step", None) and "bc_steps" in cfg.get("loss", {}):
        agent.on_step(cfg["loss"]["bc_steps"])  # MSG: time the (costlier) actor phase after behaviour cloning
    return agent, sampler.sample().to(device), cfg


def quick_update(algo: str, data=None):
    """``(step, cfg)``: one full update of ``algo``'s quick profile (:func:`quick_agent`)."""
    from bench.core.loop import update

    agent, batch, cfg = quick_agent(algo, data)
    return (lambda: update(agent, batch)), cfg


def breakdown(step, reps: int = 10) -> tuple[float, list[tuple[str, float]]]:
    """``(gemm_ms, others)`` per update from one profiler pass: self CPU time of the GEMM / convolution ops, and
    every other op's self time, costliest first (ms per update)."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(reps):
            step()
    gemm, others = 0.0, []
    for event in prof.key_averages():
        ms = event.self_cpu_time_total / 1e3 / reps
        if event.key in GEMM_OPS:
            gemm += ms
        elif ms > 0:
            others.append((event.key, ms))
    return gemm, sorted(others, key=lambda kv: -kv[1])


def rows(quick: bool, peak: float) -> list[dict]:
    data = synthetic_transitions(100_000)
    out = []
    for algo in METHODS:
        step, cfg = quick_update(algo, data)
        step()
        with MatmulFlops() as counter:
            step()
        gflop = counter.flops / 1e9
        ms = median_ms(step, reps=10 if quick else 30, warmup=3)
        gemm_profiled, others = breakdown(step, reps=5 if quick else 10)
        gemm_share = gemm_profiled / (gemm_profiled + sum(v for _, v in others))
        gemm_ms = gemm_share * ms  # the share from one profiled pass, applied to the unprofiled median
        bound = gflop / peak * 1e3
        out.append({"name": f"{algo} update (quick)", "batch": cfg["train"]["batch_size"], "median_ms": ms,
                    "gflop": gflop, "bound_ms": bound, "x_bound": ms / bound, "gemm_share": gemm_share, "gemm_ms": gemm_ms,
                    "gemm_gflops": gflop / (gemm_ms * 1e-3) if gemm_ms else float("nan"),
                    "x_bound_gemm_floor": gemm_ms / bound, "other_ms": ms - gemm_ms,
                    "top_other_ops": ", ".join(f"{k} {v:.1f}" for k, v in others[:3])})
    return out


def run(quick: bool = False) -> list[dict]:
    return single_threaded("floor", lambda: rows(quick, gemm_peak_gflops()))  # the peak on the same single thread
