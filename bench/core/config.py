"""The suite's one config system: plain nested dicts, a method's profile over a task's base, dotted overrides.

Generic parts only (no task, no algorithm): profile names, merging, parsing and applying ``key.sub=value``
overrides. Each experiment (bench/experiments/) resolves its runs' configs with these; paper hyperparameters live
only in each method's ``PROFILES``.
"""
from __future__ import annotations

import copy
import json
from typing import Any, Iterable

PROFILES = ("paper", "quick", "smoke")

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
OPEN_SECTIONS = (("sampler", "goals"),)


def apply_override(cfg: dict, assignment: str, opt_in_keys: Iterable[str] = (),
                   open_sections: Iterable[tuple[str, ...]] = OPEN_SECTIONS) -> None:
    """Set one ``key.sub=value`` in ``cfg``; an unknown key is an error naming the valid ones at its level.

    ``opt_in_keys``: dotted keys a method accepts although no profile lists them (its ``OPTIONAL_CONFIG``);
    ``open_sections``: sections whose keys are free-form."""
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
    opt_in = sorted(k.rsplit(".", 1)[-1] for k in opt_in_keys if k.rsplit(".", 1)[0] == where)
    if last not in node and last not in opt_in and tuple(path[:-1]) not in set(map(tuple, open_sections)):
        raise KeyError(f"unknown config key {dotted!r}: {last!r} is not in {where}; valid: "
                       f"{', '.join(sorted(node) + opt_in)}")
    node[last] = parse_value(text)


