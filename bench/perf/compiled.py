"""Does ``torch.compile`` or a fused optimizer pay for each method's quick update on this CPU?

For every method of the floor group (``bench.perf.floor``: the quick update exactly as a run builds it, one torch
thread), three builds of the same agent, timed in interleaved rounds in one run:

- ``eager_ms``: the update as the suite runs it (torch's default single-tensor Adam on CPU);
- ``fused_adam_ms``: the same with every Adam ``fused=True`` (one C++ kernel per parameter group);
- ``compiled_ms``: the loss module's forward compiled (``torch.compile``, inductor's CPU backend, static shapes; the
  backward is compiled with it by AOTAutograd) plus fused Adam;
- ``first_step_s``: the first compiled update, compilation included (inductor's on-disk caches off: a cold compile,
  as a fresh machine pays it) — a cost every run would pay once;
- ``break_even_steps``: updates the compiled form needs to earn its first step back (``never`` when it is slower);
- ``graph_breaks`` and the first break's reason: where the compiled graph falls back to Python.

The fused and compiled forms round differently from eager (another summation order), so adopting one in a profile
changes that profile's results; this group measures what it would buy.

    python -m bench perf --only compiled
"""
from __future__ import annotations

import statistics
import time

import torch

from bench.perf import floor
from bench.perf.common import median_ms, single_threaded, synthetic_transitions


def _fuse_adam(agent) -> None:
    for optimizer in agent.optimizers:
        for group in optimizer.param_groups:
            group["fused"], group["foreach"] = True, False


def _compiled(agent):
    """The agent with its loss module's forward compiled (the module itself, its parameters and buffers shared)."""
    from bench.core.agent import Agent

    forward = torch.compile(agent.loss_module.forward, dynamic=False)
    return Agent(loss_module=forward, optimizers=agent.optimizers, policy=agent.policy,
                 target_updaters=agent.target_updaters)


def rows(quick: bool) -> list[dict]:
    import torch._functorch.config as functorch_config
    import torch._inductor.config as inductor_config

    # first_step_s: a cold compile, as a fresh machine pays it
    with inductor_config.patch(fx_graph_cache=False), functorch_config.patch(enable_autograd_cache=False):
        return _rows(quick)


def _rows(quick: bool) -> list[dict]:
    from torch._dynamo.utils import counters

    from bench.core.loop import update

    data = synthetic_transitions(100_000)
    rounds, reps = (3, 5) if quick else (5, 10)
    out = []
    for algo in floor.METHODS:
        eager, batch, _ = floor.quick_agent(algo, data)
        fused, fused_batch, _ = floor.quick_agent(algo, data)
        _fuse_adam(fused)
        base, compiled_batch, cfg = floor.quick_agent(algo, data)
        _fuse_adam(base)
        compiled = _compiled(base)
        torch._dynamo.reset()
        counters.clear()
        start = time.perf_counter()
        update(compiled, compiled_batch)
        first_step_s = time.perf_counter() - start
        breaks = counters["graph_break"]
        steps = {"eager": lambda: update(eager, batch), "fused": lambda: update(fused, fused_batch),
                 "compiled": lambda: update(compiled, compiled_batch)}
        for step in steps.values():
            step()
        medians = {name: [] for name in steps}
        for _ in range(rounds):  # interleaved: a noisy machine slows every variant alike
            for name, step in steps.items():
                medians[name].append(median_ms(step, reps=reps, warmup=0))
        ms = {name: statistics.median(values) for name, values in medians.items()}
        saved = ms["eager"] - ms["compiled"]
        out.append({"name": f"{algo} update (quick)", "batch": cfg["train"]["batch_size"],
                    "eager_ms": ms["eager"], "fused_adam_ms": ms["fused"], "compiled_ms": ms["compiled"],
                    "speedup_fused_adam": ms["eager"] / ms["fused"], "speedup_compiled": ms["eager"] / ms["compiled"],
                    "first_step_s": first_step_s,
                    "break_even_steps": f"{first_step_s * 1e3 / saved:,.0f}" if saved > 0 else "never",
                    "graph_breaks": sum(breaks.values()),
                    "first_break": next(iter(breaks), "").splitlines()[0][:90] if breaks else ""})
    torch._dynamo.reset()
    return out


def run(quick: bool = False) -> list[dict]:
    return single_threaded("compiled", lambda: rows(quick))
