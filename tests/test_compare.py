"""``bench compare``: cells of a git revision's records against the working tree's, with the pooled-std shift."""
import json
import math
import subprocess

import pytest

from bench.report import compare
from bench.suites import suite as suites


def _record(tmp_path, algo, maze, seed, single, multi):
    path = tmp_path / "results" / "runs" / "qrl_maze2d" / algo / maze / f"quick-seed{seed}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    rec = {"schema": suites.current_schema(), "status": "ok", "method": algo, "column": maze, "profile": "quick",
           "seed": seed, "metrics": {"single_goal": {"normalized_d4rl": single},
                                     "multi_goal": {"normalized_d4rl": multi}}}
    path.write_text(json.dumps(rec))


def _git(tmp_path, *args):
    subprocess.run(["git", "-C", str(tmp_path), *args], check=True, capture_output=True)


@pytest.fixture
def repo(tmp_path):
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "config", "user.email", "t@t")
    _git(tmp_path, "config", "user.name", "t")
    for seed, (single, multi) in enumerate([(10.0, 50.0), (20.0, 52.0), (30.0, 54.0)]):
        _record(tmp_path, "crl", "umaze", seed, single, multi)
    _record(tmp_path, "crl", "large", 0, 1.0, 2.0)  # not rerun since: not an "after" record by default
    _git(tmp_path, "add", "-A")
    _git(tmp_path, "commit", "-qm", "before")
    for seed, (single, multi) in enumerate([(12.0, 40.0), (22.0, 42.0), (32.0, 44.0)]):
        _record(tmp_path, "crl", "umaze", seed, single, multi)
    _record(tmp_path, "crl", "medium", 0, 5.0, 6.0)  # new since the revision: one seed, no shift
    return tmp_path


def test_compare_reads_the_revision_and_the_tree(repo):
    rows = compare.compare("qrl_maze2d", "HEAD", ["crl"], results_dir=repo / "results")
    by_cell = {(r["column"], r["setting"]): r for r in rows}
    single, multi = by_cell["umaze", "single-goal"], by_cell["umaze", "multi-goal"]
    assert single["before"] == (20.0, 10.0, 3) and single["after"] == (22.0, 10.0, 3)
    assert single["shift"] == pytest.approx(0.2)
    assert multi["shift"] == pytest.approx(-10.0 / 2.0)
    medium = by_cell["medium", "single-goal"]
    assert medium["before"][2] == 0 and medium["after"][2] == 1 and math.isnan(medium["shift"])
    table = compare.markdown(rows, "HEAD")
    assert "| crl | umaze | multi-goal | 52.0 ± 2.0 (3) | 42.0 ± 2.0 (3) | -5.0 |" in table


def test_compare_refuses_bad_input_in_one_line(repo):
    with pytest.raises(ValueError, match="--methods: nope not in suite qrl_maze2d"):
        compare.compare("qrl_maze2d", "HEAD", ["nope"], results_dir=repo / "results")
    with pytest.raises(ValueError, match="--against: 'no-such-rev' is not a git revision"):
        compare.compare("qrl_maze2d", "no-such-rev", ["crl"], results_dir=repo / "results")


def test_after_holds_only_the_records_rerun_since_the_revision_unless_all_records(repo):
    rows = compare.compare("qrl_maze2d", "HEAD", ["crl"], results_dir=repo / "results")
    large = {r["setting"]: r for r in rows if r["column"] == "large"}
    assert large["single-goal"]["before"] == (1.0, pytest.approx(float("nan"), nan_ok=True), 1)
    assert large["single-goal"]["after"][2] == 0
    rows = compare.compare("qrl_maze2d", "HEAD", ["crl"], results_dir=repo / "results", changed_only=False)
    large = {r["setting"]: r for r in rows if r["column"] == "large"}
    assert large["single-goal"]["after"][:1] == (1.0,) and large["single-goal"]["after"][2] == 1
