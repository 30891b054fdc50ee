"""algos.registry: one entry per method of every table, and the only place the experiments learn what a method is."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from algos import registry
from bench.suites import suite as suites

REPO = Path(__file__).resolve().parents[1]


def test_every_suite_row_is_a_registry_method_of_that_suite_and_back():
    for name in suites.available_suites():
        rows = [m["method"] for m in suites.load_suite(name)["methods"]]
        assert len(rows) == len(set(rows)) and set(rows) == set(registry.of_suite(name)), name


@pytest.mark.parametrize("name", list(registry.METHODS))
def test_each_entry_loads_its_profiles_rows_and_declared_hooks(name):
    spec = registry.METHODS[name]
    assert set(spec.profile_table()) == {"paper", "quick", "smoke"}
    assert spec.deviations(), f"{name} has no deviation rows"
    for hook in spec.hooks:
        assert callable(spec.hook(hook)), (name, hook)
    with pytest.raises(KeyError, match="declares no hook"):
        spec.hook("not_a_hook")
    needed = {registry.TRAINED: {"make_agent"} if spec.suite == "qrl_maze2d" else set(),
              registry.PLANNER: {"make_planner"}, registry.ACTS_WITH: {"make_agent"},
              registry.HEURISTIC: {"make_heuristic"}}[spec.kind]
    assert needed <= set(spec.hooks), (name, spec.kind)
    if spec.kind == registry.ACTS_WITH:
        assert spec.acts_with in spec.needs and registry.get(spec.acts_with).kind == registry.TRAINED
    for dep in spec.needs:
        assert registry.get(dep).suite == spec.suite
    assert (spec.representation is not None) == (spec.suite == "vip_offline_rl")


def test_no_module_has_a_hook_function_that_no_entry_of_it_declares():
    """A hook nobody declares would be silently ignored, as ``hasattr`` discovery used to hide them."""
    by_module: dict[tuple[str, str], set[str]] = {}
    for spec in registry.METHODS.values():
        by_module.setdefault((spec.module, spec.suite), set()).update(spec.hooks)
    for (module, suite), declared in by_module.items():
        defined = {h for h in registry.HOOKS[suite] if callable(vars(__import__(module, fromlist=["x"])).get(h))}
        assert defined <= declared, (module, sorted(defined - declared))


def test_bad_entries_and_names_are_refused_in_one_line():
    with pytest.raises(ValueError, match="kind 'magic'; valid: trained, planner, acts_with, heuristic"):
        registry.Method("x", "qrl_maze2d", "algos.gcbc", kind="magic")
    with pytest.raises(ValueError, match="acts_with is set exactly"):
        registry.Method("x", "qrl_maze2d", "algos.gcbc", kind=registry.ACTS_WITH)
    with pytest.raises(ValueError, match="not hooks of suite vip_offline_rl"):
        registry.Method("x", "vip_offline_rl", "algos.vip", hooks=("make_agent",))
    with pytest.raises(ValueError, match="unknown method 'vip_rwr' of suite qrl_maze2d; valid: qrl, crl"):
        registry.get("vip_rwr", "qrl_maze2d")
    with pytest.raises(ValueError, match="unknown suite"):
        registry.of_suite("nope")


def test_the_experiments_and_the_runner_discover_nothing_by_attribute_lookup():
    """The issue's check: no ``hasattr`` / ``getattr`` in bench/experiments and bench/suites."""
    found = [f"{path.relative_to(REPO)}:{i}" for folder in ("bench/experiments", "bench/suites")
             for path in sorted((REPO / folder).glob("*.py"))
             for i, line in enumerate(path.read_text().splitlines(), 1) if re.search(r"\b(hasattr|getattr)\(", line)]
    assert not found, found
