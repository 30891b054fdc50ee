"""The report's numbers: records loaded by state, the seed's published table, the tidy frame, table cells
(mean ± std over seeds, the seed's value beside), per-setting averages and IQM rows. Reads records only."""
from __future__ import annotations

from typing import Callable

import importlib
import importlib.util
import math
import re
from pathlib import Path

import numpy as np
import pandas as pd

from algos import registry
from bench.core.config import PROFILE_NAMES
from bench.core.records import atomic_write
from bench.suites import suite as suites
from bench.report import stats

DATA_DIR = Path(__file__).resolve().parent / "data"
PROFILE_ORDER = PROFILE_NAMES  # the report's order of profiles: bench.core.config's (largest budget first)
BOOTSTRAP_REPS = 5000


# ------------------------------------------------------------------------------------------------------ loading
def load_records(results_dir: str | Path, suite: str) -> tuple[list[dict], dict]:
    """``(records, problems)``: current-schema ok/failed records (each with ``_path``), and lists of the rest."""
    root = Path(results_dir) / "runs" / suite
    schema = suites.current_schema()
    records, problems = [], {"corrupt": [], "schema": [], "side": []}
    for path in sorted(root.rglob("*.json")) if root.exists() else []:
        rel = str(path.relative_to(Path(results_dir)))
        if any(part.endswith(".work") for part in path.relative_to(root).parts[:-1]):
            continue  # a run's working folder (logs, checkpoints)
        if path.name.endswith(".failed.json"):
            problems["side"].append(rel)  # bench.experiments.maze2d's failed retry beside a record it would not replace
            continue
        rec = suites.read_record(path)
        if rec is None:
            problems["corrupt"].append(rel)
            continue
        if rec.get("schema") != schema:
            problems["schema"].append((rel, rec.get("schema")))
            continue
        if rec.get("status") not in ("ok", "failed") or (rec["status"] == "ok" and not isinstance(rec.get("metrics"), dict)):
            problems["corrupt"].append(rel)
            continue
        rec["_path"] = rel
        records.append(rec)
    return records, problems


def load_seed_table(suite: dict) -> pd.DataFrame | None:
    name = suite.get("seed_table")
    if not name or not (DATA_DIR / name).is_file():
        return None
    table = pd.read_csv(DATA_DIR / name)
    return canonical_seed_table(table, suite) if suite.get("seed_table_layout") else table


def canonical_seed_table(table: pd.DataFrame, suite: dict) -> pd.DataFrame:
    """A seed table with its own column names (e.g. the VIP table's task, method, pretraining, success_mean,
    success_std) as the columns the report reads: setting, maze (our column name), method (our display), mean, std.

    ``suite["seed_table_layout"]``: ``column`` / ``mean`` / ``std`` (the seed's column names), ``names`` (our column
    → the seed's name for it), ``setting`` (default: the suite's first); each method's ``seed_row`` ({seed column:
    value}, default ``{"method": display}``) picks its rows.
    """
    layout = suite["seed_table_layout"]
    ours = {seed_name: col for col, seed_name in layout.get("names", {}).items()}
    setting = layout.get("setting", suite["settings"][0]["name"])
    rows = []
    for method in suite["methods"]:
        chosen = table
        for column, value in method.get("seed_row", {"method": method["display"]}).items():
            chosen = chosen[chosen[column] == value]
        for _, r in chosen.iterrows():
            seed_col = r[layout.get("column", "maze")]
            rows.append({"setting": setting, "maze": ours.get(seed_col, seed_col), "method": method["display"],
                         "mean": r[layout.get("mean", "mean")], "std": r[layout.get("std", "std")]})
    return pd.DataFrame(rows, columns=["setting", "maze", "method", "mean", "std"])


def seed_value(seed: pd.DataFrame | None, setting: str, maze: str, method: str) -> tuple[float, float] | None:
    if seed is None:
        return None
    rows = seed[(seed["setting"] == setting) & (seed["maze"] == maze) & (seed["method"] == method)]
    if rows.empty:
        return None
    r = rows.iloc[0]
    return float(r["mean"]), (float(r["std"]) if pd.notna(r["std"]) else float("nan"))


def seed_average(seed: pd.DataFrame | None, setting: str, mazes: list[str], method: str) -> float | None:
    """The seed's per-setting average: the mean over mazes of the published per-maze means (all mazes needed)."""
    vals = [seed_value(seed, setting, m, method) for m in mazes]
    if any(v is None for v in vals):
        return None
    return float(np.mean([v[0] for v in vals]))


def module_exists(method: str) -> bool:
    """Whether the method is in the registry and its module file exists (nothing is imported)."""
    if method not in registry.METHODS:
        return False
    try:
        return importlib.util.find_spec(registry.METHODS[method].module) is not None
    except (ImportError, ValueError):
        return False


# ------------------------------------------------------------------------------------------------------ files
def write_reports(suite: dict, results_dir: Path, records: list[dict], profile: str | None,
                  render: Callable[[str, list[dict], list[str]], str]) -> dict:
    """The report files of ``suite``, one Markdown and one tidy CSV per profile: ``<suite>.md`` / ``.csv`` is the
    leaderboard, the largest profile on disk (paper > quick > smoke); every other profile's are
    ``<suite>-<profile>.md`` / ``.csv``, so a smoke sweep beside committed quick records never rewrites them.
    ``profile`` given (a sweep's): only that profile's files are written; else every profile's.
    ``render(profile, its records, the other profiles found)`` is the Markdown. Returns the paths."""
    found = sorted({r.get("profile") for r in records if r.get("profile")},
                   key=lambda p: PROFILE_ORDER.index(p) if p in PROFILE_ORDER else 99)
    leader = found[0] if found else (profile or suite["profiles"][0])
    shown = [profile] if profile is not None else (found or [leader])
    paths: dict = {"markdowns": {}, "csvs": {}}
    for p in shown:
        stem = suite["name"] if p == leader else f"{suite['name']}-{p}"
        recs = [r for r in records if r.get("profile") == p]
        text = render(p, recs, [o for o in found if o != p])
        df = tidy(recs, suite)
        atomic_write(results_dir / f"{stem}.csv", lambda handle, df=df: df.to_csv(handle, index=False))
        atomic_write(results_dir / f"{stem}.md", lambda handle, text=text: handle.write(text))  # whole or old
        paths["markdowns"][p], paths["csvs"][p] = results_dir / f"{stem}.md", results_dir / f"{stem}.csv"
    main = shown[0] if profile is not None else leader
    return {"csv": paths["csvs"][main], "markdown": paths["markdowns"][main], "markdowns": paths["markdowns"],
            "profile": main, "leader": leader, "records": len(records)}


# ------------------------------------------------------------------------------------------------------ tidy CSV
def tidy(records: list[dict], suite: dict) -> pd.DataFrame:
    displays = {m["method"]: m["display"] for m in suite["methods"]}
    rows = []
    for rec in records:
        if rec.get("status") != "ok":
            continue
        display = (rec.get("runner") or {}).get("display") or displays.get(rec.get("method"), rec.get("method"))
        for proto, metrics in (rec.get("metrics") or {}).items():
            if not isinstance(metrics, dict):
                continue
            for metric, value in metrics.items():
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    continue
                rows.append({"suite": suite["name"], "display": display, "method": rec.get("method"),
                             "column": rec.get("column"), "profile": rec.get("profile"), "seed": rec.get("seed"),
                             "protocol": proto, "metric": metric, "value": float(value),
                             "config_hash": suites.record_hash(rec), "wall_time_s": rec.get("wall_time_s"),
                             "record": rec.get("_path")})
    cols = ["suite", "display", "method", "column", "profile", "seed", "protocol", "metric", "value", "config_hash",
            "wall_time_s", "record"]
    return pd.DataFrame(rows, columns=cols)


# ------------------------------------------------------------------------------------------------------ tables
def _fmt(x: float, digits: int = 2) -> str:
    return "—" if x is None or not np.isfinite(x) else f"{x:.{digits}f}"


def cell_stats(values: list[float]) -> tuple[float, float, int]:
    """``(mean, std, n)``; std is the sample standard deviation over seeds (ddof=1; NaN for one seed)."""
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        return float("nan"), float("nan"), 0
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else float("nan"), int(a.size)


def evaluation_se(per_run_se: list[float]) -> float:
    """Standard error of a cell's mean from evaluation noise alone: the runs' own episode standard errors
    (``<metric>_se`` in each record), combined as sqrt(Σ se²) / n; NaN when no record carries one."""
    if not per_run_se:
        return float("nan")
    a = np.asarray(per_run_se, dtype=float)
    return float(np.sqrt(np.square(a).sum()) / a.size)


def scores(records: list[dict], algo: str, maze: str, protocol: str, metric: str) -> list[float]:
    out = []
    for rec in records:
        if rec.get("status") == "ok" and rec.get("method") == algo and rec.get("column") == maze:
            v = ((rec.get("metrics") or {}).get(protocol) or {}).get(metric)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                out.append(float(v))
    return out


_LABEL_FIELD = re.compile(r"\{([A-Za-z0-9_.]+)\}")


def _config_value(cfg: dict, dotted: str):
    node = cfg
    for key in dotted.split("."):
        if not isinstance(node, dict) or key not in node:
            return None
        node = node[key]
    return node


def method_label(method: dict, records: list[dict]) -> str:
    """What the report calls a suite method: its ``label`` template with each ``{dotted.config.key}`` filled from the
    config of its records (e.g. ``"MSG (#critic={model.num_critics})"`` → "MSG (#critic=8)" for quick runs;
    several values among the runs are joined with "/"), else its ``display`` (the seed table's name for it): also
    when it has no records, or a record lacks one of the keys."""
    template = method.get("label")
    recs = [r for r in records if r.get("method") == method["method"] and isinstance(r.get("config"), dict)]
    if not template or not recs:
        return method["display"]
    fields = {}
    for dotted in _LABEL_FIELD.findall(template):
        values = [_config_value(r["config"], dotted) for r in recs]
        if any(v is None for v in values):
            return method["display"]
        fields[dotted] = "/".join(sorted({str(v) for v in values}, key=lambda v: (len(v), v)))
    return _LABEL_FIELD.sub(lambda match: fields[match.group(1)], template)


def row_label(method: dict, records: list[dict]) -> str:
    """The table's Method cell: the label, with the seed's name beside it when they differ."""
    label = method_label(method, records)
    return label if label == method["display"] else f"{label} · seed: {method['display']}"


def build_table(suite: dict, records: list[dict], seed: pd.DataFrame | None) -> dict:
    """The main table as data: ``rows[method] = {column: cell}``; columns = (setting, maze) and (setting, "avg")."""
    metric = suite.get("metric", "normalized_d4rl")
    mazes = suite["columns"]
    have_records = {rec.get("method") for rec in records}
    table: dict = {"columns": [], "rows": {}, "best": {}}
    for s in suite["settings"]:
        table["columns"] += [(s["name"], m) for m in mazes] + [(s["name"], "avg")]
    for method in suite["methods"]:
        algo = method["method"]
        if not algo or not (module_exists(algo) or algo in have_records):
            status = "not implemented"
        elif algo not in have_records:
            status = "no runs"
        else:
            status = "ok"
        row = {"status": status, "label": row_label(method, records)}
        for s in suite["settings"]:
            maze_means = []
            for maze in mazes:
                sv = seed_value(seed, s["name"], maze, method["display"])
                if s["name"] not in method["settings"]:
                    cell = {"kind": "n/a", "seed": sv}
                elif status != "ok":
                    cell = {"kind": status, "seed": sv}
                else:
                    vals = scores(records, algo, maze, s["protocol"], metric)
                    mu, sd, n = cell_stats(vals)
                    eval_se = evaluation_se(scores(records, algo, maze, s["protocol"], f"{metric}_se"))
                    n_failed = sum(1 for r in records if r.get("status") == "failed" and r.get("method") == algo
                                   and r.get("column") == maze)
                    kind = "value" if n else (f"failed ({n_failed} run{'s' if n_failed != 1 else ''})"
                                              if n_failed else "no runs")
                    cell = {"kind": kind, "mean": mu, "std": sd, "n": n, "seed": sv, "values": vals,
                            "failed": n_failed, "eval_se": eval_se}
                    if n:
                        maze_means.append(mu)
                row[(s["name"], maze)] = cell
            sa = seed_average(seed, s["name"], mazes, method["display"])
            if s["name"] not in method["settings"]:
                row[(s["name"], "avg")] = {"kind": "n/a", "seed_avg": sa}
            elif maze_means:
                row[(s["name"], "avg")] = {"kind": "value", "mean": float(np.mean(maze_means)),
                                           "complete": len(maze_means) == len(mazes), "n_mazes": len(maze_means),
                                           "n_mazes_total": len(mazes), "noun": suite["column_noun"],
                                           "seed_avg": sa}
            else:
                row[(s["name"], "avg")] = {"kind": status if status != "ok" else "no runs", "seed_avg": sa}
        table["rows"][method["display"]] = row
    for col in table["columns"]:
        vals = [(r[col]["mean"], name) for name, r in table["rows"].items()
                if r[col].get("kind") == "value" and np.isfinite(r[col]["mean"])
                and (col[1] != "avg" or r[col].get("complete"))]
        if vals:  # ties are all bold
            top = max(v for v, _ in vals)
            table["best"][col] = {name for v, name in vals if v >= top - 1e-9}
    return table


def render_cell(cell: dict, bold: bool) -> str:
    kind = cell.get("kind")
    if "seed_avg" in cell:  # an average column
        seed_txt = f"seed {cell['seed_avg']:.2f}" if cell.get("seed_avg") is not None else "seed —"
        if kind == "value":
            ours = f"{cell['mean']:.2f}"
            if not cell.get("complete"):
                ours += f" ({cell['n_mazes']}/{cell['n_mazes_total']} {cell.get('noun', 'maze')}s)"
            ours = f"**{ours}**" if bold else ours
        else:
            ours = {"n/a": "—"}.get(kind, kind)
        return f"{ours} · {seed_txt}"
    sv = cell.get("seed")
    if sv is None:
        seed_txt = "seed —"
    elif np.isfinite(sv[1]):
        seed_txt = f"seed {sv[0]:.2f} ± {sv[1]:.2f}"
    else:
        seed_txt = f"seed {sv[0]:g}"
    if kind == "value":
        sd = f" ± {cell['std']:.2f}" if np.isfinite(cell["std"]) else ""
        ours = f"{cell['mean']:.2f}{sd}"
        ours = f"**{ours}**" if bold else ours
        failed = f", {cell['failed']} failed" if cell.get("failed") else ""
        se = f"; eval se {cell['eval_se']:.1f}" if np.isfinite(cell.get("eval_se", float("nan"))) else ""
        ours += f" ({cell['n']} seed{'s' if cell['n'] != 1 else ''}{failed}{se})"
    else:
        ours = {"n/a": "—"}.get(kind, kind)
    return f"{ours} · {seed_txt}"


def table_markdown(suite: dict, table: dict) -> str:
    labels = {s["name"]: s.get("label", s["name"]) for s in suite["settings"]}
    columns = suite.get("column_labels", {})
    groups = {m["display"]: m.get("group", "") for m in suite["methods"]}
    lead = ["Method"] + ([suite["group_label"]] if suite.get("group_label") else [])
    header = lead + [f"{labels[s]} {columns.get(m, m)}" if m != "avg" else f"{labels[s]} **Average**"
                     for s, m in table["columns"]]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for name, row in table["rows"].items():
        cells = [render_cell(row[col], name in table["best"].get(col, ())) for col in table["columns"]]
        lines.append("| " + " | ".join([row.get("label", name)] + ([groups[name]] if len(lead) > 1 else []) + cells)
                     + " |")
    return "\n".join(lines)


def aggregate_rows(suite: dict, records: list[dict], reps: int = BOOTSTRAP_REPS) -> list[dict]:
    """Per implemented method x setting: IQM and mean over all (maze, seed) runs, stratified-bootstrap 95 % CIs."""
    metric = suite.get("metric", "normalized_d4rl")
    out = []
    for method in suite["methods"]:
        algo = method["method"]
        if not algo:
            continue
        for s in suite["settings"]:
            if s["name"] not in method["settings"]:
                continue
            per_maze = [scores(records, algo, maze, s["protocol"], metric) for maze in suite["columns"]]
            if not any(per_maze):
                continue
            out.append({"method": method["display"], "label": method_label(method, records), "setting": s["name"],
                        "iqm": stats.stratified_bootstrap_ci(per_maze, stats.iqm, reps=reps),
                        "mean": stats.stratified_bootstrap_ci(per_maze, stats.mean, reps=reps),
                        "mazes": [m for m, v in zip(suite["columns"], per_maze) if v]})
    return out


# ------------------------------------------------------------------------------------------------------- plots
