"""The value-recovery experiment (the seed's "only QRL recovers the optimal goal-reaching value function", the QRL
paper's discretised MountainCar): one method's goal-conditioned value learned offline from random-action data, read
back over every (state, goal) pair of the exact grid MDP and compared with V*.

``resolve(method, column, profile, seed, overrides) -> cfg`` and ``run(cfg, record_path) -> record`` (the runner's
backend, bench/suites/value_recovery.json): the dataset (:mod:`bench.tasks.mountaincar.data`, verified), the
method's agent (its registry entry: its module's value-recovery profile and ``make_value_agent``), the goal sampler
(:mod:`bench.tasks.mountaincar.replay`), the one loop (curve points: Spearman and greedy-action optimality over all
states × 64 fixed goal cells), then the measures (:mod:`bench.tasks.mountaincar.evaluate`) and the arrays the
report draws (each method's learned value to the hilltop and to two single cells, V* beside them), in one record.

Record (``results/runs/value_recovery/<method>/mountaincar/<profile>-seed<k>.json``): the one record shape
(bench/core/run.py, ``column`` = ``mountaincar``), ``metrics.value_recovery`` (``spearman``, ``affine_rmse``,
``affine_r2``, ``greedy_optimal``, ``chance``, ``pairs``, ``hilltop_spearman``, ``hilltop_success``,
``hilltop_steps``, ``optimal_steps``), ``arrays`` (per picture goal: ``learned`` and ``truth`` over the grid, and the
greedy paths to the hilltop), ``curve``, ``weights`` (kept beside the record, git-ignored), ``timing``.

Differences from the paper's setting:

[differences]
"""
from __future__ import annotations

import copy
from typing import Iterable

import numpy as np
import torch

from algos import registry
from bench.core import artifacts, loop
from bench.core import deviations as deviations_data
from bench.core.config import PRECISION, apply_override, check_common, check_ranges
from bench.core.records import SCHEMA_VERSION
from bench.core.run import Run, execute
from bench.tasks.mountaincar import data as mc_data
from bench.tasks.mountaincar import evaluate as mc_eval
from bench.tasks.mountaincar.mdp import ACTIONS, FEATURES, DiscreteMountainCar
from bench.tasks.mountaincar.replay import GoalSampler

SUITE = "value_recovery"
COLUMN = "mountaincar"
PROTOCOL = "value_recovery"
CURVE_GOALS = 64  # goal cells of the learning curve's measures (all states to each)
CURVE_GOAL_SEED = 12345
# the picture's goals besides the hilltop: the valley floor at rest, and a cell left of it moving right
PICTURE_GOALS = {"valley_floor": (-0.525, 0.0), "left_slope_moving_right": (-0.9, 0.028)}

# What the networks see of a cell: its normalised centre (position, velocity), or its one-hot indicator (a tabular
# input, ``--set state_features=onehot``: any value over the cells is representable; 2.5-10x the update cost).
STATE_FEATURES = "coordinates"
# ``measure_goals``: the goal cells of the final measures (None: every cell; smoke: a fixed subset, for seconds)
EVAL = {"paper": {"protocols": [PROTOCOL], "curve_goals": CURVE_GOALS, "measure_goals": None},
        "quick": {"protocols": [PROTOCOL], "curve_goals": CURVE_GOALS, "measure_goals": None},
        "smoke": {"protocols": [PROTOCOL], "curve_goals": 8, "measure_goals": 64}}
RANGES = {"seed": (0, None), "threads": (1, None), "data.seed": (0, None), "train.steps": (1, 10_000_000),
          "train.batch_size": (2, 1_000_000), "train.log_every": (1, None), "train.eval_every": (0, None),
          "train.checkpoint_every": (0, None), "eval.curve_goals": (1, None), "eval.measure_goals": (1, None)}

DIFFERENCES = deviations_data.rows(
    ("MDP: MountainCar-v0's dynamics on a 51 × 51 (position × velocity) grid, each action held for 3 MountainCar "
     "steps from the cell centre and snapped to the nearest centre; 3 actions; 2,601 states, 27–34 MDP steps from "
     "MountainCar's start region to the hilltop",
     "a discretised MountainCar whose grid, step and snapping are in the QRL paper's appendix, which could not be "
     "read here",
     "Chosen so that every cell can reach the hilltop and one step moves the car by at least a cell; an odd grid "
     "puts v = 0 on a cell centre."),
    ("data: 4,000 episodes × 50 uniformly random actions from uniformly random cells (200,000 transitions, 91.6 % "
     "of the (cell, action) pairs)", "a random-action dataset of a size not available here",
     "The behaviour the paper's figure names (\"offline\" random data); sized so that almost every transition is "
     "seen."),
    ("goals read: the hilltop set (p ≥ 0.5, v ≥ 0: MountainCar's termination) and two single cells (the valley "
     "floor at rest; (−0.9, +0.028))", "the figure's rows: distance to the top of the hill, to some state, to "
     "another state", "The two states of the figure are not named; these are two whose V* is finite from most "
     "cells."),
    ("measures: Spearman ρ and affine-fit RMSE over all 4.5M reachable pairs, greedy-action optimality, greedy "
     "success from MountainCar's 6 start cells within its 200-step limit (67 MDP steps)",
     "heatmaps only (the project page's figure); the paper's control numbers could not be read here",
     "The issue's measures: V* is exact here, so the recovery is measured, not only drawn."),
    ("methods: QRL, Q-learning (MLP), Q-learning + quasimetric (IQE), Contrastive RL (MLP), Contrastive RL + "
     "quasimetric (IQE)", "also QRL with an ℓ2 metric and CQL (MSG)",
     "The issue's five; the ℓ2 ablation and CQL are not built yet."),
)
__doc__ = deviations_data.docstring(__doc__, {"setting": DIFFERENCES}, marker="[differences]")


def resolve(method: str, column: str, profile: str, seed: int = 0, overrides: Iterable[str] = ()) -> dict:
    """The full config of one run: the method's value-recovery profile, the data, then dotted ``overrides``."""
    if column != COLUMN:
        raise ValueError(f"unknown value-recovery column {column!r}; valid: {COLUMN}")
    mc_data.check_profile(profile)
    method_profiles = registry.get(method, SUITE).profile_table()
    if profile not in method_profiles:
        raise ValueError(f"method {method!r} has no profile {profile!r}; valid: {', '.join(method_profiles)}")
    cfg = {"schema": SCHEMA_VERSION, "suite": SUITE, "method": method, "column": column, "profile": profile,
           "seed": int(seed), "device": "cpu", "threads": 1, "precision": dict(PRECISION), "data": {"profile": profile, "seed": 0, "root": None},
           "state_features": STATE_FEATURES,
           **copy.deepcopy(method_profiles[profile]), "eval": copy.deepcopy(EVAL[profile])}
    cfg["train"].setdefault("checkpoint_every", max(int(cfg["train"]["steps"]) // 10, 1))
    for assignment in overrides:
        apply_override(cfg, assignment)
    registry.get(cfg["method"], SUITE)
    if cfg["state_features"] not in FEATURES:
        raise ValueError(f"state_features={cfg['state_features']!r}; valid: {', '.join(FEATURES)}")
    if list(cfg["eval"]["protocols"]) != [PROTOCOL]:
        raise ValueError(f"eval.protocols of a value-recovery run must be [{PROTOCOL!r}], got "
                         f"{cfg['eval']['protocols']}")
    check_ranges(cfg, RANGES)
    check_common(cfg)
    return cfg


# ------------------------------------------------------------------------------------------------- run
def _curve_goal_cells(mdp: DiscreteMountainCar, count: int) -> np.ndarray:
    return np.sort(np.random.default_rng(CURVE_GOAL_SEED).choice(mdp.num_states, size=min(count, mdp.num_states),
                                                                  replace=False))


def picture_goal_cells(mdp: DiscreteMountainCar) -> dict[str, int]:
    return {name: int(mdp.cell(p, v)) for name, (p, v) in PICTURE_GOALS.items()}


def readout(method: str, agent):
    return registry.get(method, SUITE).hook("value_readout")(agent, ACTIONS)


def agent_and_batches(cfg: dict, flat, mdp: DiscreteMountainCar, generator: torch.Generator, device):
    """``(agent, sample)``: the method's value-only agent and a callable drawing its training batches."""
    spec = registry.get(cfg["method"], SUITE)
    features = cfg["state_features"]
    agent = spec.hook("make_value_agent")(cfg, mdp.features(features).shape[1], ACTIONS, device)
    sampler = GoalSampler(flat, mdp, cfg["sampler"]["goals"], int(cfg["train"]["batch_size"]), generator, device,
                          features)

    def sample():
        batch = sampler.sample()
        if spec.action_input != "action":  # a method whose networks read the action one-hot
            batch.set("action", batch.get(spec.action_input))
        return batch

    return agent, sample


def run(cfg: dict, record_path, quiet: bool = True) -> dict:
    """Train, measure, write the record (atomically) and return it (bench/core/run.py: a failure inside is a
    returned failed record)."""
    return execute(cfg, record_path, _body, loop.device_description(cfg["device"]), quiet)


def _body(run: Run, quiet: bool) -> None:
    cfg, record = run.cfg, run.record
    with run.phase("data"):
        d = cfg["data"]
        flat, manifest = mc_data.load(d["profile"], d["seed"], d["root"])
        record["data"][manifest["name"]] = manifest["flat_sha256"]
        mdp = DiscreteMountainCar(**manifest["grid"])
    device = torch.device(cfg["device"])
    with run.phase("train"):
        loop.seed_everything(int(cfg["seed"]))
        generator = torch.Generator().manual_seed(int(cfg["seed"]) * 1000 + 7)
        features = cfg["state_features"]
        agent, sample = agent_and_batches(cfg, flat, mdp, generator, device)
        view = readout(cfg["method"], agent)
        curve_goals = _curve_goal_cells(mdp, int(cfg["eval"]["curve_goals"]))

        def evaluate(step: int) -> dict:
            agent.loss_module.eval()
            measures = mc_eval.pair_measures(view, mdp, curve_goals, device, features)
            agent.loss_module.train()
            return {f"eval/{PROTOCOL}/spearman": measures["spearman"],
                    f"eval/{PROTOCOL}/greedy_optimal": measures["greedy_optimal"]}

        train = cfg["train"]
        checkpoint = loop.Checkpoint(run.sibling(".work") / "checkpoint.pt", int(train["checkpoint_every"]),
                                     record["config_hash"], generators=[generator])
        record["curve"], record["resumed_from_step"] = loop.train(
            agent, sample, int(train["steps"]), label=f"{cfg['method']} s{cfg['seed']}",
            log_every=int(train["log_every"]), eval_every=int(train["eval_every"]), evaluate=evaluate,
            checkpoint=checkpoint, quiet=quiet)
    with run.phase("measure"):
        agent.loss_module.eval()
        measure_goals = cfg["eval"]["measure_goals"]
        pairs = mc_eval.pair_measures(view, mdp, None if measure_goals is None else
                                      _curve_goal_cells(mdp, int(measure_goals)), device, features)
        hill, hill_arrays = mc_eval.hilltop_measures(view, mdp, device, features)
        record["metrics"][PROTOCOL] = {
            **{k: pairs[k] for k in ("spearman", "affine_rmse", "affine_r2", "greedy_optimal", "chance", "pairs",
                                     "decisive_pairs")},
            "hilltop_spearman": hill["spearman"], "hilltop_success": hill["success"],
            "hilltop_steps": hill["steps_mean"], "optimal_steps": hill["optimal_steps_mean"]}
        arrays = {"hilltop": {"learned": _rounded(hill_arrays["value"]),
                              "truth": _rounded(mdp.distance_to_set(mdp.hilltop)), "paths": hill_arrays["paths"]}}
        for name, cell in picture_goal_cells(mdp).items():
            arrays[name] = {"cell": cell,
                            "learned": _rounded(mc_eval.single_goal_values(view, mdp, cell, device, features)),
                            "truth": _rounded(mdp.optimal_distances[:, cell])}
        record["arrays"] = {"grid": dict(manifest["grid"]), **arrays}
        record["curve"].append({"step": int(train["steps"]), f"eval/{PROTOCOL}/spearman": pairs["spearman"],
                                f"eval/{PROTOCOL}/greedy_optimal": pairs["greedy_optimal"]})
    with run.phase("weights"):
        state = {"loss_module": agent.loss_module.state_dict(), "method": cfg["method"],
                 "config_hash": record["config_hash"]}
        record["weights"] = artifacts.save_kept_weights(run.sibling(".weights.pt"), state, cfg)
    checkpoint.remove()


def _rounded(values: np.ndarray) -> list:
    """A grid's values for the record: 4 significant decimals, ``None`` where infinite (JSON has no inf)."""
    return [None if not np.isfinite(v) else round(float(v), 4) for v in np.asarray(values, dtype=np.float64)]


# ------------------------------------------------------------------------------------------------- runner
def prepare(cfgs: list[dict], console) -> None:
    """Build the datasets the runs of ``cfgs`` need, once, in the parent (jobs side by side must not race)."""
    needed = {(c["data"]["profile"], int(c["data"]["seed"]), c["data"]["root"]) for c in cfgs}
    for profile, seed, root in sorted(needed, key=str):
        console.print(f"dataset {mc_data.dataset_name(profile, seed)}: checking / building")
        mc_data.ensure(profile, seed, root, quiet=True)
