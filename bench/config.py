"""The suite's one config system: plain nested dicts, an algorithm profile over the shared base, dotted overrides.

``resolve("qrl", "large", "quick", seed=1, overrides=["train.steps=5000", "model.hidden=[128,128]"])`` gives the
resolved config every run saves in its record. Paper hyperparameters live only in each algorithm's ``PROFILES``.
"""
from __future__ import annotations

import copy
import json
from typing import Any, Iterable

import algos
from bench.datasets import PROFILE_SIZES
from bench.mazes import MAZES, get_maze
from bench.records import SCHEMA_VERSION, config_hash  # noqa: F401  (re-exported: part of this module's API)

PROFILES = ("paper", "quick", "smoke")

# Shared defaults per profile; an algorithm's profile is merged over these.
_EVAL_EPISODES = {"paper": 500, "quick": 500, "smoke": 10}
_CURVE_EPISODES = {"paper": 100, "quick": 50, "smoke": 5}


def base_config(profile: str) -> dict:
    return {
        "schema": SCHEMA_VERSION,
        "device": "cpu",
        "threads": 1,
        "dataset": {"size": None, "seed": 0, "root": None},
        "train": {"steps": 1000, "batch_size": 256, "eval_every": 0, "log_every": 100, "checkpoint_every": 0},
        "sampler": {"goals": {}, "success_radius": 0.45},
        "eval": {"protocols": None, "episodes": _EVAL_EPISODES[profile],  # None: every protocol the maze has
                 "curve_episodes": _CURVE_EPISODES[profile], "seed": 10_000},
        "logger": {"backend": "csv"},
    }


def check_profile(profile: str) -> str:
    if profile not in PROFILES:
        raise ValueError(f"unknown profile {profile!r}; valid: {', '.join(PROFILES)}")
    return profile


def deep_merge(base: dict, update: dict) -> dict:
    out = copy.deepcopy(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def parse_value(text: str) -> Any:
    """JSON literals (numbers, true/false/null, lists, objects); anything else is a string."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


# Sub-trees whose keys are free-form (new entries allowed from the command line).
_OPEN_KEYS = {("sampler", "goals")}


def optional_keys(algo: str | None) -> dict:
    """An algorithm module's ``OPTIONAL_CONFIG``: dotted keys that may be set from the command line although no
    profile lists them (their documented off value is what the module uses when they are absent)."""
    if not algo:
        return {}
    module, _ = algos.get(algo)
    return getattr(module, "OPTIONAL_CONFIG", {})


def apply_override(cfg: dict, assignment: str) -> None:
    if "=" not in assignment:
        raise ValueError(f"override {assignment!r} must look like key.sub=value")
    dotted, text = assignment.split("=", 1)
    path = dotted.strip().split(".")
    node = cfg
    for depth, key in enumerate(path[:-1]):
        if not isinstance(node, dict) or key not in node:
            where = ".".join(path[:depth]) or "<top>"
            valid = ", ".join(sorted(node)) if isinstance(node, dict) else "(not a section)"
            raise KeyError(f"unknown config key {dotted!r}: {key!r} is not in {where}; valid: {valid}")
        node = node[key]
        if not isinstance(node, dict):
            raise KeyError(f"unknown config key {dotted!r}: {'.'.join(path[:depth + 1])} is a value, not a section")
    last, where = path[-1], ".".join(path[:-1]) or "<top>"
    # opt-in switches (OPTIONAL_CONFIG) are accepted although no profile lists them
    opt_in = sorted(k.rsplit(".", 1)[-1] for k in optional_keys(cfg.get("algo")) if k.rsplit(".", 1)[0] == where)
    if last not in node and last not in opt_in and tuple(path[:-1]) not in _OPEN_KEYS:
        raise KeyError(f"unknown config key {dotted!r}: {last!r} is not in {where}; valid: "
                       f"{', '.join(sorted(node) + opt_in)}")
    node[last] = parse_value(text)


def resolve(algo: str, maze: str, profile: str, seed: int = 0, overrides: Iterable[str] = ()) -> dict:
    """The full config of one run (algorithm profile over the shared base, then the overrides)."""
    _, profiles = algos.get(algo)
    get_maze(maze)
    check_profile(profile)
    if profile not in profiles:
        raise ValueError(f"algorithm {algo!r} has no profile {profile!r}; valid: {', '.join(profiles)}")
    cfg = deep_merge(base_config(profile), profiles[profile])
    cfg.update({"algo": algo, "maze": maze, "profile": profile, "seed": int(seed)})
    cfg["dataset"]["size"] = cfg["dataset"]["size"] or PROFILE_SIZES[profile][maze]
    for assignment in overrides:
        apply_override(cfg, assignment)
    if cfg["maze"] not in MAZES:
        raise ValueError(f"unknown maze {cfg['maze']!r}; valid: {', '.join(MAZES)}")
    if cfg["eval"]["protocols"] is None:
        has_tasks = bool(MAZES[cfg["maze"]].ogbench_tasks)
        cfg["eval"]["protocols"] = ["single_goal", "multi_goal"] + (["ogbench_tasks"] if has_tasks else [])
    return cfg
