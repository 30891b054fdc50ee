"""MPPI with ground-truth dynamics: simulator steps/s (MuJoCo's batched rollout vs the gymnasium step loop, same
actions) and planning speed at the quick and paper profiles (algos/mppi.py), umaze, one thread unless stated.

``run(quick) -> list[dict]``; ``--full`` adds a whole paper-profile umaze episode (minutes on one core).
"""
from __future__ import annotations

import time

import numpy as np
import torch

from algos.mppi import PROFILES, MPPIPlanner
from bench.perf.common import median_ms, single_threaded
from bench.tasks.maze2d.envs import Task
from bench.tasks.maze2d.mazes import MAZES, get_maze
from bench.tasks.maze2d.simulator import PlannerPolicy, PointMazeSimulator, make_cost, run_planner_episodes

UMAZE = get_maze("umaze")


def simulator_rows(quick: bool) -> list[dict]:
    rows = []
    sim = PointMazeSimulator(UMAZE)
    rng = np.random.default_rng(0)
    start = np.array([-1.0, -1.0, 0.0, 0.0])
    samples, horizon = 256, 32
    actions = rng.uniform(-1, 1, size=(samples, horizon, 2))
    ms = median_ms(lambda: sim.rollout(start, actions), reps=5, warmup=1)
    rows.append({"name": "simulator: mujoco.rollout, 1 thread", "config": f"K={samples} × H={horizon}",
                 "median_ms": ms, "rate": f"{samples * horizon / ms * 1e3:,.0f} steps/s"})
    threaded = PointMazeSimulator(UMAZE, nthread=2)
    ms2 = median_ms(lambda: threaded.rollout(start, actions), reps=5, warmup=1)
    rows.append({"name": "simulator: mujoco.rollout, 2 threads", "config": f"K={samples} × H={horizon}",
                 "median_ms": ms2, "rate": f"{samples * horizon / ms2 * 1e3:,.0f} steps/s"})
    threaded.close()
    few = actions[:16]  # the same actions (the first 16 sequences): the loop is ~15× slower
    msg = median_ms(lambda: sim.rollout_gymnasium(start, few), reps=3, warmup=1)
    ms_same = median_ms(lambda: sim.rollout(start, few), reps=5, warmup=1)
    rows.append({"name": "simulator: gymnasium env.step loop", "config": f"K=16 × H={horizon}",
                 "median_ms": msg, "rate": f"{16 * horizon / msg * 1e3:,.0f} steps/s",
                 "speedup": f"rollout {msg / ms_same:.1f}× (same 16 sequences)"})
    sim.close()
    return rows


def planning_rows(quick: bool) -> list[dict]:
    rows = []
    sim = PointMazeSimulator(UMAZE)
    goal = torch.tensor([[*UMAZE.cell_to_xy(UMAZE.eval_goal_cell), 0.0, 0.0]], dtype=torch.float64)
    start = torch.tensor([[1.0, -1.0, 0.0, 0.0]], dtype=torch.float64)
    for profile in ("quick", "paper"):
        knobs = PROFILES[profile]["planner"]
        for envs in ((1, 8) if profile == "quick" else (1,)):
            planner = MPPIPlanner(sim.model_fn, make_cost(knobs["cost"], UMAZE), knobs["horizon"], knobs["samples"],
                                  knobs["temperature"], knobs["noise_std"], knobs["iterations"],
                                  generator=torch.Generator().manual_seed(0))
            states, goals = start.expand(envs, 4).clone(), goal.expand(envs, 4).clone()
            ms = median_ms(lambda: planner.plan(states, goals), reps=5 if profile == "quick" else 3, warmup=1)
            per_second = envs / ms * 1e3  # env steps planned per second
            rows.append({"name": f"MPPI plan, {profile} profile", "config":
                         f"K={knobs['samples']} H={knobs['horizon']} it={knobs['iterations']}, {envs} env(s)",
                         "median_ms": ms, "rate": f"{per_second:,.1f} env steps/s",
                         "episodes_per_s": "umaze {:.3g} / medium {:.3g} / large {:.3g}".format(
                             *(per_second / MAZES[m].horizon for m in ("umaze", "medium", "large")))})
    # a real batch of single-goal umaze episodes at the quick profile (the number the suite will pay)
    knobs = PROFILES["quick"]["planner"]
    episodes = 4
    planner = MPPIPlanner(sim.model_fn, make_cost(knobs["cost"], UMAZE), knobs["horizon"], knobs["samples"],
                          knobs["temperature"], knobs["noise_std"], knobs["iterations"],
                          generator=torch.Generator().manual_seed(0))
    started = time.perf_counter()
    run_planner_episodes(PlannerPolicy(planner), UMAZE, [Task(UMAZE.eval_goal_cell)] * episodes, seed=0)
    elapsed = time.perf_counter() - started
    rows.append({"name": "MPPI episodes, quick profile", "config": f"umaze single-goal, {episodes} episodes batched",
                 "median_ms": elapsed * 1e3, "rate": f"{episodes / elapsed:.3g} episodes/s"})
    if not quick:
        knobs = PROFILES["paper"]["planner"]
        planner = MPPIPlanner(sim.model_fn, make_cost(knobs["cost"], UMAZE), knobs["horizon"], knobs["samples"],
                              knobs["temperature"], knobs["noise_std"], knobs["iterations"],
                              generator=torch.Generator().manual_seed(0))
        started = time.perf_counter()
        run_planner_episodes(PlannerPolicy(planner), UMAZE, [Task(UMAZE.eval_goal_cell)], seed=0)
        elapsed = time.perf_counter() - started
        rows.append({"name": "MPPI episodes, paper profile", "config": "umaze single-goal, 1 episode",
                     "median_ms": elapsed * 1e3, "rate": f"{1 / elapsed:.3g} episodes/s"})
    sim.close()
    return rows


def run(quick: bool = False) -> list[dict]:
    return single_threaded("mppi", lambda: simulator_rows(quick) + planning_rows(quick))
