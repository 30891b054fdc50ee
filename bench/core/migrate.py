"""Record migrations: a record of an older schema becomes a record of the current one without rerunning its run.

Schema 1 → 2 (one name per knob across methods): the config keys in :data:`RENAMES_V2` are renamed (each keeps its
place in its section), ``model.bf16`` (QRL, a bool) becomes ``model.autocast`` with the other methods' values
(``False`` → ``None``, ``True`` → ``"bf16"``), ``config["schema"]`` and ``record["schema"]`` become 2, and
``config_hash`` and ``runner.config_hash`` are recomputed with :func:`bench.core.records.config_hash` over the
migrated config, so the record's hash equals the one the resolver now gives the same run; renamed keys in the
runner's ``overrides`` (``--set`` values) are renamed too. Nothing else in the record changes (metrics, curves,
versions, the runner's command and the recorded "Deviations" text stay as they were written).

Schema 2 → 3 (one record shape across the tables, :func:`_migrate_2_to_3`): every record and its config name the
run by ``suite``, ``method`` (the registry name; was ``algo``) and ``column`` (was ``maze`` or, in the VIP table,
``task``); a Maze2D record's ``dataset`` entry becomes ``data`` ({name: sha256}, as the other tables'); the VIP
table's flat success keys go (``fixed_goal`` keeps them, with ``episode_success``); evaluation and training times
kept inside ``metrics`` move to ``timing``, and the Maze2D phase times take the one skeleton's names (``eval_s``,
``train_s`` including its ``sample_s`` and ``curve_eval_s``); ``runner.method`` (the suite's display name) becomes
``runner.display``; a failure without a ``cause`` gets the one its reason shows (``ArtifactError`` → inputs, an
executor's loss → process, else run), the only place a reason is read; the hashes are recomputed, now without the
data and cache folders (``bench.core.records.EXECUTION_KEYS``), and kept weights remember the hash they were saved
under (``weights.saved_under_hash``), so ``bench eval`` still loads them. Two sections the code used implicitly are
stated: every config's ``precision`` (torch's TF32 defaults, ``bench.core.config.PRECISION``) and the VIP table's repr
defaults.

Deviation rows (:func:`migrate_deviations`, no schema change): a suite record's ``runner.deviations`` (and, for a suite
with ``setting_notes``, ``runner.setting_differences``) that is not rows yet — the docstring text that records held
before deviations were data, or nothing — becomes the rows of its method's (its experiment's) current data. Rows
already recorded stay as they were written. ``runner`` is outside the config, so no hash changes.

``python -m bench migrate [--results-dir results]`` rewrites every record of an older schema under the results
folder in place (atomically), then gives the suite records under ``runs/`` their rows, and reports the counts per
folder. Pure data here: no algorithm is imported (the caller passes the current rows).
"""
from __future__ import annotations

import copy
import json
import os
from collections import Counter
from pathlib import Path
from typing import Any, Callable

from bench.core import deviations
from bench.core.config import parse_value
from bench.core.records import SCHEMA_VERSION, config_hash, read_record, write_json_atomic

# Old dotted key → new dotted key, per method (a maze record's config["algo"], a VIP-table record's config["method"]).
_CRL = [("model.hidden", "model.critic_hidden"), ("loss.bc_coef", "loss.bc_weight"),
        ("loss.logsumexp_coef", "loss.logsumexp_weight"), ("loss.entropy_coef", "loss.entropy_weight")]
_QRL = [("model.bf16", "model.autocast"), ("model.encoder", "model.encoder_hidden"),
        ("model.projector", "model.projector_hidden"), ("model.dynamics", "model.dynamics_hidden"),
        ("model.actor", "model.actor_hidden")]
_MSG = [("loss.alpha_init", "loss.init_alpha")]
_VIP = [("eval.rollouts", "eval.episodes")]
RENAMES_V2: dict[str, list[tuple[str, str]]] = {
    "crl": _CRL, "qrl": _QRL, "msg": _MSG, "msg_her": _MSG, "gcbc": [],
    "qrl_near": _QRL,  # results/ablations/qrl_push_near_goals: an earlier registry name of QRL + loss.push_near_goals
    **{m: _VIP for m in ("vip_rwr", "vip_bc", "r3m_rwr", "r3m_bc", "scratch_bc", "indomain_vip_rwr",
                         "indomain_vip_bc")},
}
# A renamed key whose values change too: new key → old value → new value.
VALUE_MAPS_V2: dict[str, Callable[[Any], Any]] = {
    "model.autocast": lambda old: ("bf16" if old else None) if isinstance(old, bool) else old,
}


def _rename(section: dict, old: str, new: str, convert: Callable[[Any], Any] | None) -> dict:
    """``section`` with key ``old`` renamed to ``new`` at the same position (value converted)."""
    return {(new if k == old else k): ((convert(v) if convert else v) if k == old else v) for k, v in section.items()}


def rename_keys(cfg: dict, renames: list[tuple[str, str]], value_maps: dict | None = None) -> dict:
    """A copy of ``cfg`` with dotted keys renamed (sections are created by neither; a missing key is skipped)."""
    cfg = copy.deepcopy(cfg)
    for old, new in renames:
        path, old_leaf = old.split(".")[:-1], old.split(".")[-1]
        new_path, new_leaf = new.split(".")[:-1], new.split(".")[-1]
        if new_path != path:
            raise ValueError(f"a rename stays within its section: {old} → {new}")
        parent, section = None, cfg
        for key in path:
            parent, section = section, (section.get(key) if isinstance(section, dict) else None)
        if not isinstance(section, dict) or old_leaf not in section:
            continue
        if new_leaf in section:
            raise ValueError(f"cannot rename {old} to {new}: both are in the config")
        renamed = _rename(section, old_leaf, new_leaf, (value_maps or {}).get(new))
        if parent is None:
            cfg = renamed
        else:
            parent[path[-1]] = renamed
    return cfg


def rename_overrides(overrides: list, renames: list[tuple[str, str]], value_maps: dict | None = None) -> list:
    """Command-line overrides ``key=value`` with the keys renamed (and values converted) as :func:`rename_keys`."""
    table = dict(renames)
    out = []
    for item in overrides:
        key, sep, text = str(item).partition("=")
        new = table.get(key.strip()) if sep else None
        if new is None:
            out.append(item)
            continue
        convert = (value_maps or {}).get(new)
        value = convert(parse_value(text)) if convert else None
        text = text if convert is None else (value if isinstance(value, str) else json.dumps(value))
        out.append(f"{new}={text}")
    return out


def _migrate_1_to_2(record: dict) -> dict:
    out = copy.deepcopy(record)
    cfg = out.get("config")
    if isinstance(cfg, dict):
        method = cfg.get("algo") or cfg.get("method") or out.get("algo")
        if method not in RENAMES_V2:
            raise ValueError(f"no schema-2 migration for method {method!r}; known: {', '.join(sorted(RENAMES_V2))}")
        cfg = rename_keys(cfg, RENAMES_V2[method], VALUE_MAPS_V2)
        if isinstance(out.get("runner"), dict) and isinstance(out["runner"].get("overrides"), list):
            out["runner"]["overrides"] = rename_overrides(out["runner"]["overrides"], RENAMES_V2[method],
                                                          VALUE_MAPS_V2)
        cfg["schema"] = 2
        out["config"] = cfg
        _rehash(out, add=False)
    out["schema"] = 2
    return out


def _rehash(record: dict, add: bool = True) -> str:
    """Set the record's config hash (``add``: even where it had none) and the runner's stamped one to its config's
    hash; returns it."""
    digest = config_hash(record["config"])
    if add or "config_hash" in record:
        record["config_hash"] = digest
    if isinstance(record.get("runner"), dict) and "config_hash" in record["runner"]:
        record["runner"]["config_hash"] = digest
    return digest


def _suite_of(record: dict, cfg: dict) -> str | None:
    runner = record.get("runner") if isinstance(record.get("runner"), dict) else {}
    return record.get("suite") or cfg.get("suite") or runner.get("suite") or ("qrl_maze2d" if "dataset" in cfg else None)


def _renamed(node: dict, renames: dict[str, str]) -> dict:
    """``node`` with keys renamed in place (the first of two keys that get the same name wins)."""
    out: dict = {}
    for key, value in node.items():
        out.setdefault(renames.get(key, key), value)
    return out


_IDENTITY_V3 = {"algo": "method", "maze": "column", "task": "column"}
_FAILURE_PREFIXES_V3 = (("ArtifactError", "inputs"), ("executor:", "process"))


def _migrate_2_to_3(record: dict) -> dict:
    out = copy.deepcopy(record)
    cfg = out.get("config") if isinstance(out.get("config"), dict) else None
    if cfg is not None:
        suite = _suite_of(out, cfg)
        old_hash = out.get("config_hash") or (out.get("runner") or {}).get("config_hash") or config_hash(cfg)
        if "method" in cfg and "algo" in cfg:  # the VIP table's configs named the method twice
            cfg.pop("algo")
        cfg = _renamed(cfg, _IDENTITY_V3)
        cfg.setdefault("suite", suite)
        cfg.setdefault("precision", {"matmul_tf32": False, "cudnn_tf32": True})  # torch's TF32 defaults, stated
        if suite == "vip_offline_rl" and isinstance(cfg.get("repr"), dict):  # the VIP table's implicit defaults
            cfg["repr"] = {**cfg["repr"], **{k: v for k, v in _VIP_DEFAULTS_V3[cfg["repr"].get("kind")].items()
                                             if k not in cfg["repr"]}}
        cfg["schema"] = 3
        out["config"] = cfg
        out["suite"] = suite
        digest = _rehash(out)
        if isinstance(out.get("weights"), dict) and old_hash != digest:
            out["weights"].setdefault("saved_under_hash", old_hash)
    for key in ("algo", "maze", "task"):
        value = out.pop(key, None)
        new = _IDENTITY_V3[key]
        if value is not None and new not in out:
            out[new] = value
    if isinstance(out.get("dataset"), dict) and "name" in out["dataset"]:
        dataset = out.pop("dataset")
        out["data"] = {dataset["name"]: dataset.get("flat_sha256")}
    out.setdefault("data", {})
    timing = out.setdefault("timing", {}) or {}
    if "update_s" in timing:  # the Maze2D phase times under the one skeleton's names
        timing["train_s"] = round(timing.pop("update_s") + timing.get("sample_s", 0.0) + timing.get("curve_eval_s", 0.0), 3)
    if "final_eval_s" in timing:
        timing["eval_s"] = timing.pop("final_eval_s")
    if "eval_s" in out:
        timing["eval_s"] = out.pop("eval_s")
    metrics = out.get("metrics") if isinstance(out.get("metrics"), dict) else {}
    if isinstance(metrics.get("fixed_goal"), dict) and "episode_success" in metrics:  # the VIP table's flat keys
        metrics["fixed_goal"]["episode_success"] = metrics.pop("episode_success")
        if "eval_s" in metrics:
            timing["eval_s"] = metrics.pop("eval_s")
        for flat in ("success", "success_se", "rollouts"):
            metrics.pop(flat, None)
    if isinstance(metrics.get("navigation"), dict):
        for key in ("eval_s", "train_s"):
            if key in metrics["navigation"]:
                timing[key] = metrics["navigation"].pop(key)
    out["timing"] = timing
    out.setdefault("resumed_from_step", 0)
    runner = out.get("runner")
    if isinstance(runner, dict) and "method" in runner and "display" not in runner:
        runner["display"] = runner.pop("method")
    failure = out.get("failure")
    if isinstance(failure, dict) and "cause" not in failure:
        reason = str(failure.get("reason") or "")
        failure["cause"] = next((c for prefix, c in _FAILURE_PREFIXES_V3 if reason.startswith(prefix)), "run")
        if "KeyboardInterrupt" in str(failure.get("traceback") or "") + reason:  # an interrupt a library turned into
            failure["cause"] = "process"  # its own error: not the run's fault, a plain sweep reruns it
    out["schema"] = 3
    first = [k for k in _ORDER_V3 if k in out]
    return {**{k: out[k] for k in first}, **{k: v for k, v in out.items() if k not in first}}


# what the VIP table's code used where a profile had no value (now every profile states it)
_VIP_DEFAULTS_V3 = {"r3m": {"frame_law": "distinct", "penalty_frames": 3, "center_crop": 1.0},
                    "vip": {"center_crop": 1.0}, "none": {"center_crop": 1.0}}
_ORDER_V3 = ("schema", "status", "suite", "method", "column", "profile", "seed", "config", "config_hash", "data",
             "metrics", "curve", "failure", "timing", "resumed_from_step", "versions", "device", "threads")


def relink_needs(records: dict[str, dict], renamed_hashes: dict[str, str]) -> int:
    """Point every migrated record's ``config.needs`` at its dependencies' new config hashes (``renamed_hashes``:
    old → new, of the records migrated together), recomputing its own hash, until nothing changes (a dependency of a
    dependency). Returns how many records changed."""
    changed = 0
    for _ in range(len(records) + 1):
        moved = {}
        for record in records.values():
            needs = record["config"].get("needs") if isinstance(record.get("config"), dict) else None
            if not isinstance(needs, dict) or not any(h in renamed_hashes for h in needs.values()):
                continue
            record["config"]["needs"] = {dep: renamed_hashes.get(h, h) for dep, h in needs.items()}
            old = record["config_hash"]
            moved[old] = _rehash(record)
            changed += 1
        if not moved:
            return changed
        renamed_hashes = moved
    return changed


MIGRATIONS: dict[int, Callable[[dict], dict]] = {1: _migrate_1_to_2, 2: _migrate_2_to_3}  # from schema k to k + 1


def migrate_record(record: dict) -> dict:
    """``record`` brought to :data:`SCHEMA_VERSION` (a new dict; the argument is not modified). A record of the
    current schema comes back equal; one of an unknown or newer schema is an error."""
    schema = record.get("schema")
    out = record
    while schema != SCHEMA_VERSION:
        if schema not in MIGRATIONS:
            raise ValueError(f"no migration from record schema {schema!r} (current {SCHEMA_VERSION})")
        out = MIGRATIONS[schema](out)
        schema = out["schema"]
    return copy.deepcopy(out) if out is record else out


def migrate_results(results_dir: str | os.PathLike = "results") -> dict:
    """Rewrite every record of an older schema under ``results_dir`` (``**/*.json``) in place, atomically; records
    migrated together keep their dependency links (:func:`relink_needs`).

    Returns ``{"migrated": Counter(folder → n), "current": n, "skipped": [paths that are not records],
    "errors": [(path, message)]}``; ``folder`` is the first two parts of the record's path under ``results_dir``
    (``runs/<suite>``, ``ablations/<name>``)."""
    root = Path(results_dir)
    report: dict = {"migrated": Counter(), "current": 0, "skipped": [], "errors": []}
    migrated: dict[Path, dict] = {}
    renamed_hashes: dict[str, str] = {}
    for path in sorted(root.rglob("*.json")):
        if any(part.endswith(".work") for part in path.relative_to(root).parts):
            continue
        record = read_record(path)
        if record is None or not isinstance(record.get("config"), dict):
            report["skipped"].append(str(path))
            continue
        if record.get("schema") == SCHEMA_VERSION:
            report["current"] += 1
            continue
        try:
            migrated[path] = migrate_record(record)
        except ValueError as error:
            report["errors"].append((str(path), str(error)))
            continue
        old = record.get("config_hash") or (record.get("runner") or {}).get("config_hash")
        if old:
            renamed_hashes[old] = migrated[path]["config_hash"]
    relink_needs({str(p): r for p, r in migrated.items()}, renamed_hashes)
    for path, record in migrated.items():
        write_json_atomic(path, record)
        rel = path.relative_to(root).parts
        report["migrated"]["/".join(rel[:2]) if len(rel) > 2 else rel[0]] += 1
    return report


def with_current_rows(record: dict, current: dict[str, list[dict]]) -> dict | None:
    """A copy of ``record`` whose ``runner`` holds each key of ``current`` (``"deviations"``,
    ``"setting_differences"``) as rows where it held none (text, empty, missing); None when every key has rows."""
    runner = record.get("runner")
    if not isinstance(runner, dict):
        raise ValueError("not a suite record (no runner section)")
    stale = [key for key in current if not deviations.is_rows(runner.get(key))]
    if not stale:
        return None
    out = copy.deepcopy(record)
    for key in stale:
        if not deviations.is_rows(current[key]):
            raise ValueError(f"the current {key} of this record's method are not rows: {current[key]!r}")
        out["runner"][key] = copy.deepcopy(current[key])
    return out


def migrate_deviations(results_dir: str | os.PathLike,
                       current_rows: Callable[[dict], dict[str, list[dict]]]) -> dict:
    """Give every suite record under ``<results_dir>/runs`` the rows ``current_rows(record)`` returns where it has
    none yet (:func:`with_current_rows`), written in place, atomically.

    Returns ``{"updated": Counter(runs/<suite> → n), "current": n, "errors": [(path, message)]}``."""
    root = Path(results_dir)
    report: dict = {"updated": Counter(), "current": 0, "errors": []}
    for path in sorted((root / "runs").rglob("*.json")):
        if any(part.endswith(".work") for part in path.relative_to(root).parts):
            continue
        record = read_record(path)
        if record is None or not isinstance(record.get("config"), dict):
            continue
        try:
            updated = with_current_rows(record, current_rows(record))
        except (ValueError, KeyError) as error:
            report["errors"].append((str(path), f"{type(error).__name__}: {error}"))
            continue
        if updated is None:
            report["current"] += 1
            continue
        write_json_atomic(path, updated)
        report["updated"]["/".join(path.relative_to(root).parts[:2])] += 1
    return report
