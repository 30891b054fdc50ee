"""Throughput of the shared parts: dataset generation, goal-conditioned sampling, batched evaluation, GCBC updates."""
from __future__ import annotations

import time

import numpy as np

from bench.perf.common import median_ms, synthetic_transitions


def generation(quick: bool) -> list[dict]:
    from bench.tasks.maze2d.datasets import generate_stream
    from bench.tasks.maze2d.mazes import get_maze

    steps = 10_000 if quick else 50_000
    rows = []
    for name in ("umaze", "large"):
        maze = get_maze(name)
        ms = median_ms(lambda: generate_stream(maze, steps, seed=0), reps=3, warmup=0)
        rows.append({"group": "generation", "name": f"D4RL recipe stream, {name}", "config": f"{steps} steps",
                     "median_ms": ms, "rate": f"{steps / ms * 1e3:,.0f} steps/s", "target": "≥ 15,000 steps/s"})
    from bench.tasks.maze2d.envs import make_env

    env = make_env(get_maze("umaze"), continuing_task=True, reset_target=True).unwrapped
    env.reset(seed=0)
    action = np.zeros(2)
    raw = median_ms(lambda: [env.step(action) for _ in range(steps)], reps=3, warmup=0)
    rows.append({"group": "generation", "name": "raw env.step (reference)", "config": f"{steps} steps",
                 "median_ms": raw, "rate": f"{steps / raw * 1e3:,.0f} steps/s", "target": ""})
    return rows


def sampling(quick: bool) -> list[dict]:
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

    from bench.tasks.maze2d.replay import GoalConditionedSampler

    n = 1_000_000 if quick else 4_000_000
    data = synthetic_transitions(n)
    rows = []
    specs = {
        "future goal": {"goal": {"kind": "future", "gamma": 0.99}},
        "future + random goals (QRL/CRL)": {"goal": {"kind": "future", "gamma": 0.99}, "random_goal": {"kind": "random"}},
        "OGBench mixture": {"g": {"kind": "mixture", "p_current": 0.2, "p_future": 0.5, "p_random": 0.3}},
    }
    for name, goals in specs.items():
        sampler = GoalConditionedSampler(data, goals, 4096, seed=0)
        ms = median_ms(sampler.sample, reps=50, warmup=5)
        rows.append({"group": "sampling", "name": name, "config": f"batch 4096 from {n:,}", "median_ms": ms,
                     "rate": f"{4096 / ms * 1e3:,.0f} samples/s", "target": "< 2 ms"})
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(n), batch_size=4096)
    buffer.extend(data)
    ms = median_ms(buffer.sample, reps=50, warmup=5)
    rows.append({"group": "sampling", "name": "TorchRL TensorDictReplayBuffer.sample (no goals, reference)",
                 "config": f"batch 4096 from {n:,}", "median_ms": ms, "rate": f"{4096 / ms * 1e3:,.0f} samples/s",
                 "target": ""})
    return rows


def evaluation(quick: bool) -> list[dict]:
    from bench.tasks.maze2d import evaluate
    from bench.tasks.maze2d.mazes import get_maze

    episodes = 100 if quick else 500
    rows = []
    for name in ("umaze", "large"):
        maze = get_maze(name)
        horizon = maze.horizon
        evaluate.evaluate(evaluate.random_policy(0), maze, "single_goal", episodes, seed=0)  # builds the env pool
        ms = median_ms(lambda: evaluate.evaluate(evaluate.random_policy(0), maze, "single_goal", episodes, seed=0),
                       reps=3, warmup=0)
        rows.append({"group": "evaluation", "name": f"batched episodes, random policy, {name}",
                     "config": f"{episodes} episodes × {horizon} steps", "median_ms": ms,
                     "rate": f"{episodes * horizon / ms * 1e3:,.0f} env steps/s", "target": ""})
    return rows


def gcbc_updates(quick: bool) -> list[dict]:
    from algos import registry
    from bench.experiments import maze2d
    from bench.tasks.maze2d.replay import GoalConditionedSampler
    from bench.core.loop import update

    rows = []
    make_agent = registry.get("gcbc").hook("make_agent")
    data = synthetic_transitions(200_000)
    for profile in ("quick", "paper"):
        cfg = maze2d.resolve("gcbc", "umaze", profile)
        agent = make_agent(cfg, 4, 4, 2, "cpu")
        sampler = GoalConditionedSampler(data, cfg["sampler"]["goals"], cfg["train"]["batch_size"], seed=0)
        batch = sampler.sample()

        ms = median_ms(lambda: update(agent, batch), reps=20, warmup=3)
        hidden, b = cfg["model"]["hidden"], cfg["train"]["batch_size"]
        sizes = [8, *hidden, 2]
        flops = 6 * b * sum(i * o for i, o in zip(sizes[:-1], sizes[1:]))  # fwd 2·MAC, bwd 4·MAC
        rows.append({"group": "gcbc", "name": f"GCBC update ({profile})", "config": f"batch {b}, hidden {hidden}",
                     "median_ms": ms, "rate": f"{1e3 / ms:,.0f} steps/s", "gflop": flops / 1e9,
                     "gflops": flops / (ms * 1e-3) / 1e9, "target": ""})
    return rows


def run(quick: bool = False) -> list[dict]:
    started = time.perf_counter()
    rows = generation(quick) + sampling(quick) + evaluation(quick) + gcbc_updates(quick)
    for row in rows:
        row.setdefault("elapsed_s", time.perf_counter() - started)
    return rows
