"""The value-recovery experiment (bench/tasks/mountaincar, bench/experiments/value_recovery.py): one update of each
method at its quick size, with FLOPs (matmuls, forward + backward; the IQE's interval sort is not a matmul and is
not counted) against the fp32 GEMM rate of the same run; the goal sampler (batches/s); the measures over all states ×
64 goal cells (the learning curve's evaluation) per method; data generation (transitions/s) and the exact V* (all-
pairs BFS); the all-pairs IQE broadcast against ``IQE.pairwise``. One thread.

``run(quick) -> list[dict]``; quick measures the same rows with fewer repeats.
"""
from __future__ import annotations

import time

import torch

from algos import registry
from bench.core import loop
from bench.perf.common import MatmulFlops, gemm_peak_gflops, median_ms, single_threaded
from bench.tasks.mountaincar import data as mc_data
from bench.tasks.mountaincar import evaluate as mc_eval
from bench.tasks.mountaincar.mdp import ACTIONS, GRID, DiscreteMountainCar
from bench.tasks.mountaincar.replay import GoalSampler


def _dataset(mdp: DiscreteMountainCar):
    spec = mc_data.RECIPES["quick"]
    episodes = mc_data.generate(mdp, spec["episodes"], spec["episode_length"], 0)
    return mc_data.flat_from_episodes(mdp, episodes["cells"], episodes["actions"])


def method_rows(mdp, flat, peak: float, reps: int) -> list[dict]:
    from bench.experiments import value_recovery as vr

    rows = []
    goals = vr._curve_goal_cells(mdp, vr.CURVE_GOALS)
    for method, spec in registry.of_suite(vr.SUITE).items():
        cfg = vr.resolve(method, vr.COLUMN, "quick")
        agent = spec.hook("make_value_agent")(cfg, 2, ACTIONS, "cpu")
        sampler = GoalSampler(flat, mdp, cfg["sampler"]["goals"], cfg["train"]["batch_size"],
                              torch.Generator().manual_seed(0))
        batch = sampler.sample()
        if spec.action_input != "action":
            batch.set("action", batch.get(spec.action_input))
        counter = MatmulFlops()
        with counter:
            loop.update(agent, batch)
        gflop = counter.flops / 1e9
        ms = median_ms(lambda: loop.update(agent, batch), reps=reps, warmup=2)
        steps = int(cfg["train"]["steps"])
        rows.append({"name": f"{method} update, quick", "config": f"batch {cfg['train']['batch_size']}",
                     "median_ms": ms, "rate": f"{1e3 / ms:,.0f} updates/s", "gflop_per_step": gflop,
                     "achieved_gflops": gflop / (ms * 1e-3), "of_fp32_peak": f"{gflop / (ms * 1e-3) / peak:.0%}",
                     "run_updates_s": ms * steps / 1e3})
        view = vr.readout(method, agent)
        agent.loss_module.eval()
        ms = median_ms(lambda: mc_eval.pair_measures(view, mdp, goals), reps=max(reps // 3, 1), warmup=0)
        rows.append({"name": f"{method} measures (evaluation)", "config": f"{mdp.num_states} states × {len(goals)} "
                     f"goals × {ACTIONS} actions", "median_ms": ms,
                     "rate": f"{mdp.num_states * len(goals) / ms * 1e3:,.0f} pairs/s"})
    return rows


def iqe_pairs_rows(reps: int) -> list[dict]:
    """The B × B IQE of Contrastive RL + quasimetric (forward + backward, 8 × 16 components): every pair broadcast
    (each source's starts sorted once per target, as before ``IQE.pairwise``) against each source sorted once."""
    from algos.qrl import IQE

    iqe, rows = IQE(8, 16), []
    for batch in (128, 256):
        g = torch.Generator().manual_seed(0)
        x = torch.randn(batch, 128, generator=g, requires_grad=True)
        y = torch.randn(batch, 128, generator=g, requires_grad=True)
        broadcast = median_ms(lambda: torch.cat([iqe(x[i:i + 64, None], y[None])
                                                 for i in range(0, batch, 64)]).sum().backward(), reps=reps, warmup=2)
        pairwise = median_ms(lambda: iqe.pairwise(x, y).sum().backward(), reps=reps, warmup=2)
        rows += [{"name": "IQE all pairs, broadcast (64 sources at a time)", "config": f"{batch} × {batch}, fwd + bwd",
                  "median_ms": broadcast},
                 {"name": "IQE all pairs, IQE.pairwise (one sort per source)", "config": f"{batch} × {batch}, fwd + "
                  f"bwd", "median_ms": pairwise, "rate": f"{broadcast / pairwise:.2f}x the broadcast form"}]
    return rows


def sampler_rows(mdp, flat, reps: int) -> list[dict]:
    goals = {"goal": {"kind": "mixture", "p_next": 0.2, "p_future": 0.5, "p_random": 0.3, "gamma": 0.99}}
    sampler = GoalSampler(flat, mdp, goals, 256, torch.Generator().manual_seed(0))
    ms = median_ms(sampler.sample, reps=reps * 10, warmup=3)
    return [{"name": "goal sampler (mixture law)", "config": "batch 256", "median_ms": ms,
             "rate": f"{1e3 / ms:,.0f} batches/s"}]


def data_rows() -> list[dict]:
    spec = mc_data.RECIPES["quick"]
    n = spec["episodes"] * spec["episode_length"]
    ms = median_ms(lambda: mc_data.generate(DiscreteMountainCar(**GRID), spec["episodes"], spec["episode_length"], 0),
                   reps=3, warmup=1)
    started = time.perf_counter()
    fresh = DiscreteMountainCar(**GRID)
    fresh.optimal_distances
    bfs_ms = (time.perf_counter() - started) * 1e3
    return [{"name": "random-action data (generation)", "config": f"{n:,} transitions, successor table",
             "median_ms": ms, "rate": f"{n / ms * 1e3:,.0f} transitions/s"},
            {"name": "exact V* (all-pairs BFS, with the successor table)",
             "config": f"{fresh.num_states} states, scipy csgraph", "median_ms": bfs_ms,
             "rate": f"{fresh.num_states ** 2 / bfs_ms * 1e3:,.0f} pairs/s"}]


def run(quick: bool = False) -> list[dict]:
    def rows() -> list[dict]:
        peak = gemm_peak_gflops(n=2048)
        mdp = DiscreteMountainCar(**GRID)
        flat = _dataset(mdp)
        reps = 5 if quick else 15
        return ([{"name": "GEMM 2048² fp32, 1 thread", "config": "peak reference", "achieved_gflops": peak}]
                + method_rows(mdp, flat, peak, reps) + iqe_pairs_rows(reps) + sampler_rows(mdp, flat, reps)
                + data_rows())

    return single_threaded("value_recovery", rows)
