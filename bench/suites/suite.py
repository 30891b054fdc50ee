"""Suites as data: a suite file (bench/suites/<name>.json) names its rows (each a registry method with its display
name, group and the seed's row), its columns (mazes, Fetch tasks, layouts: ``"columns"``, shown under
``"column_noun"``), settings and seed table. This module loads and selects from them, and knows where a run's record lives and what state it
is in (``classify_record``). It imports nothing heavy, so the runner and the reports both build on it.

Record states (``classify_record``):

============  ==========================================================  ===================================
state         meaning                                                     the sweep
============  ==========================================================  ===================================
``ok``        status ok, config hash matches                              skips it
``failed``    status failed, config hash matches                          keeps it if it would fail again, else
                                                                          reruns it (``failed_verdict``);
                                                                          --retry-failed reruns every one
``stale``     a finished record of a *different* resolved config          moves it aside (``*.superseded-<h>``), reruns
``schema``    a record of another schema version                          reports it, moves it aside, reruns
``corrupt``   unparsable / partial / not a record                         reruns (overwrites it)
``missing``   no record                                                   runs it
============  ==========================================================  ===================================

A finished run that another planned run ``"needs"`` must also have its kept weights (``kept_weights_problem``):
weights are git-ignored, so a fresh clone has the dependency's record but not its weights, and the sweep reruns
the dependency first (its record moved aside) rather than fail the run that needs it.
"""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable

from bench.core.artifacts import kept_weights_path, sha256_file
from bench.core.config import PROFILE_NAMES
from bench.core.records import SCHEMA_VERSION, config_hash, read_record
from bench.core.run import FAILURE_CAUSES

SUITES_DIR = Path(__file__).resolve().parent
CLI = "python -m bench"  # bench/__main__.py -> bench.cli.main


def current_schema() -> int:
    return SCHEMA_VERSION


# ------------------------------------------------------------------------------------------------------ suites
class UsageError(ValueError):
    """A bad command-line choice; the message names the valid ones."""


def available_suites() -> list[str]:
    return sorted(p.stem for p in SUITES_DIR.glob("*.json"))


def load_suite(name: str) -> dict:
    path = SUITES_DIR / f"{name}.json"
    if not path.is_file():
        raise UsageError(f"unknown suite {name!r}; valid: {', '.join(available_suites())}")
    suite = json.loads(path.read_text())
    suite.setdefault("name", name)
    suite.setdefault("profiles", list(PROFILE_NAMES))  # a suite may run a subset of them
    unknown = [p for p in suite["profiles"] if p not in PROFILE_NAMES]
    if unknown:
        raise UsageError(f"suite {name}: unknown profile(s) {unknown}; valid: {', '.join(PROFILE_NAMES)}")
    for m in suite["methods"]:
        m.setdefault("settings", [s["name"] for s in suite["settings"]])
    return suite


def method_protocols(suite: dict, method: dict) -> list[str]:
    by_name = {s["name"]: s["protocol"] for s in suite["settings"]}
    protocols = [by_name[s] for s in method["settings"]]
    for p in suite.get("extra_protocols", []):
        if p not in protocols:
            protocols.append(p)
    return protocols


def select_methods(suite: dict, spec: str | None) -> list[dict]:
    methods = suite["methods"]
    if not spec:
        return list(methods)
    chosen = []
    for token in [t.strip() for t in spec.split(",") if t.strip()]:
        match = [m for m in methods if token == m["method"] or token.lower() == m["display"].lower()]
        if not match:
            valid = [m["method"] for m in methods] + [f'"{m["display"]}"' for m in methods]
            raise UsageError(f"unknown method {token!r} in suite {suite['name']}; valid: {', '.join(valid)}")
        chosen.extend(m for m in match if m not in chosen)
    return chosen


def select_columns(suite: dict, spec: str | None) -> list[str]:
    if not spec:
        return list(suite["columns"])
    columns = [t.strip() for t in spec.split(",") if t.strip()]
    for c in columns:
        if c not in suite["columns"]:
            raise UsageError(f"unknown {suite['column_noun']} {c!r} in suite {suite['name']}; "
                             f"valid: {', '.join(suite['columns'])}")
    return columns


def parse_seeds(spec: str | int | None, default: Iterable[int] = (0, 1, 2)) -> list[int]:
    """``"0,1,2"`` (a list), ``"3"`` (three seeds: 0, 1, 2), ``"5-9"`` (a range), ``"7,"`` (the single seed 7)."""
    if spec is None or spec == "":
        return list(default)
    if isinstance(spec, int):
        return list(range(spec))
    s = str(spec).strip()
    try:
        if "," in s:
            out: list[int] = []
            for part in (p.strip() for p in s.split(",")):
                if not part:
                    continue
                if "-" in part:
                    lo, hi = part.split("-")
                    out.extend(range(int(lo), int(hi) + 1))
                else:
                    out.append(int(part))
            seeds = out
        elif "-" in s:
            lo, hi = s.split("-")
            seeds = list(range(int(lo), int(hi) + 1))
        else:
            seeds = list(range(int(s)))
    except ValueError:
        raise UsageError(f"bad --seeds {spec!r}: use a count (3), a list (0,1,2), a range (0-4) or one seed (7,)")
    if not seeds:
        raise UsageError(f"bad --seeds {spec!r}: that is no seed at all; use a count of at least 1 (3), a list "
                         f"(0,1,2), an increasing range (0-4) or one seed (7,)")
    if min(seeds) < 0:
        raise UsageError(f"bad --seeds {spec!r}: seeds are non-negative")
    if len(set(seeds)) != len(seeds):
        raise UsageError(f"bad --seeds {spec!r}: seed(s) {sorted({x for x in seeds if seeds.count(x) > 1})} "
                         f"listed twice")
    return seeds


def check_profile(suite: dict, profile: str) -> None:
    if profile not in suite["profiles"]:
        raise UsageError(f"unknown profile {profile!r}; valid: {', '.join(suite['profiles'])}")


# ------------------------------------------------------------------------------------------------------ records
def record_path(results_dir: str | os.PathLike, suite: str, method: str, column: str, profile: str, seed: int) -> Path:
    return Path(results_dir) / "runs" / suite / method / column / f"{profile}-seed{seed}.json"


def record_hash(rec: dict) -> str | None:
    """The runner's hash of a record's config: stamped in ``record["runner"]["config_hash"]``, else recomputed
    from ``record["config"]`` (a record written by ``bench train`` directly); both use bench.core.records.config_hash."""
    stamped = (rec.get("runner") or {}).get("config_hash") if isinstance(rec.get("runner"), dict) else None
    if stamped:
        return stamped
    if isinstance(rec.get("config"), dict):
        return config_hash(rec["config"])
    return None


def classify_record(path: str | os.PathLike, cfg_hash: str | None, schema: int | None = None) -> tuple[str, dict | None]:
    """``(state, record)`` with state one of ok, failed, stale, schema, corrupt, missing (module docstring)."""
    schema = current_schema() if schema is None else schema
    path = Path(path)
    if not path.exists():
        return "missing", None
    rec = read_record(path)
    if rec is None:
        return "corrupt", None
    if rec.get("schema") != schema:
        return "schema", rec
    if rec.get("status") not in ("ok", "failed"):
        return "corrupt", rec
    if rec["status"] == "ok" and not isinstance(rec.get("metrics"), dict):
        return "corrupt", rec
    if cfg_hash is not None and record_hash(rec) != cfg_hash:
        return "stale", rec
    return rec["status"], rec


def failure_cause(rec: dict) -> str:
    """The failed record's cause (``bench.core.run.FAILURE_CAUSES``), set where its error was raised."""
    failure = rec.get("failure") if isinstance(rec.get("failure"), dict) else {}
    return failure["cause"] if failure.get("cause") in FAILURE_CAUSES else "run"


def failed_verdict(rec: dict, code: str) -> tuple[bool, str]:
    """``(rerun, why)`` for a failed record of the planned config, on a sweep without --retry-failed: rerun when
    the cause is gone or outside the run (its inputs are checked and rebuilt before it runs again; a lost process;
    code changed since); keep it when the same config, data and code would fail again, saying where it failed."""
    failure = rec.get("failure") if isinstance(rec.get("failure"), dict) else {}
    reason = (str(failure.get("reason") or "no reason recorded").strip().splitlines() or ["?"])[0][:160]
    cause = failure_cause(rec)
    if cause == "inputs":
        return True, f"it failed on its inputs ({reason}), which are checked and rebuilt before it runs again"
    if cause == "process":
        return True, f"its process was lost ({reason}), not a fault of the run"
    if cause == "disk":
        return True, f"its disk was full or not writable ({reason}); there is room now"
    then = (rec.get("runner") or {}).get("code")
    if then and code != "unknown" and then != code:
        return True, f"the code changed since it failed ({then[:12]} -> {code[:12]}; it failed with {reason})"
    where = " ".join(str(x) for x in (failure.get("phase"), "step" if failure.get("step") is not None else None,
                                       failure.get("step")) if x is not None)
    return False, f"failed{' at ' + where if where else ''}: {reason}"


def kept_weights_problem(path: str | os.PathLike, rec: dict) -> str | None:
    """Why the finished run at ``path`` cannot hand its weights to a run that needs them, or None when its kept
    weights file is there and matches the record's checksum."""
    kept = rec.get("weights")
    if not isinstance(kept, dict) or not kept.get("file"):
        return "its record predates kept weights"
    weights = kept_weights_path(path, kept)
    if not weights.is_file():
        return f"its weights file {weights.name} is not here (weights are git-ignored; a fresh clone has none)"
    if sha256_file(weights) != kept.get("sha256"):
        return f"its weights file {weights.name} does not match the record's sha256"
    return None


def restore_superseded(path: Path, cfg_hash: str) -> Path | None:
    """Put back at ``path`` a finished record of config ``cfg_hash`` that an earlier sweep moved aside
    (``*.superseded-<hash>``: e.g. a sweep with other ``--set`` values ran in between), moving the record there aside
    in its turn; returns where it came from, or None when no such record was kept."""
    for candidate in sorted(path.parent.glob(f"{path.name}.superseded-{cfg_hash[:10]}*")):
        rec = read_record(candidate)
        if rec and rec.get("status") == "ok" and rec.get("schema") == SCHEMA_VERSION and record_hash(rec) == cfg_hash:
            if path.exists():
                supersede(path, read_record(path))
            os.replace(candidate, path)
            return candidate
    return None


def supersede(path: Path, rec: dict | None) -> Path:
    """Move a record that is about to be replaced aside (kept, but no longer a ``*.json`` the report reads)."""
    tag = (record_hash(rec) or "nohash")[:10] if rec else "unknown"
    target = path.with_name(f"{path.name}.superseded-{tag}")
    k = 1
    while target.exists():
        target = path.with_name(f"{path.name}.superseded-{tag}.{k}")
        k += 1
    os.replace(path, target)
    return target
