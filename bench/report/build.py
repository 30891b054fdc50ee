"""``bench report``: the tidy CSV and the Markdown report of a suite, from its result records only.

Reads ``<results>/runs/<suite>/**/*.json`` (records of the current schema; records of another schema and unreadable
files are listed, never mixed in), the suite definition (bench/suites/<suite>.json) and the seed document's table
(bench/data/<seed_table>). It never imports an algorithm or opens a dataset: whether a method is "not implemented" is
decided from the suite (``algo: null``) and from whether its module file exists; the methods' "Deviations" sections
come from the records (the runner stores them), falling back to reading — not running — the module's source.

Outputs:
- ``<results>/<suite>.csv``: tidy, one row per run x protocol x scalar metric (all profiles);
- ``<results>/<suite>.md``: the seed's table layout for one profile (rows = methods, columns = setting x maze, cells
  ``mean ± std (n seeds)``, best of ours per column in bold, the seed's published value beside each cell, per-setting
  averages computed as in the seed: the mean over mazes of the per-maze means), IQM and mean with stratified-bootstrap
  95 % CIs (bench/stats.py), learning curves and a bar chart (PNG under ``<results>/figures/<suite>/``), a header
  (profile, seeds, hardware, versions, total compute, the commands that regenerate it) and a deviations section.
  Other profiles found get ``<results>/<suite>-<profile>.md``.

Suites laid out otherwise use the same tables through a few optional suite keys: ``tasks`` / ``column_noun`` (columns
that are not mazes, bench.suites.suites.load_suite), ``column_labels`` (column headers), ``group_label`` (a column showing
each method's ``group``), ``seed_table_layout`` (a seed table with other column names, mapped onto
setting/maze/method/mean/std by :func:`canonical_seed_table`, each method's row chosen by its ``seed_row``), a
method's ``module`` (where its "Deviations" docstring section lives) and ``setting_notes`` (a module whose
"Differences from the paper" docstring section the report quotes).
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import math
import re
import shlex
import sys
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
import pandas as pd

from bench.suites import suite as suites
from bench.report import stats

DATA_DIR = Path(__file__).resolve().parent / "data"
PROFILE_ORDER = ("paper", "quick", "smoke")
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


def module_exists(algo: str | None, module: str | None = None) -> bool:
    """Whether the method's module file exists (``module``, else the registry's; algos/__init__.py imports none)."""
    module = suites.method_module(algo, module) if algo else None
    try:
        return module is not None and importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


# ------------------------------------------------------------------------------------------------------ tidy CSV
def tidy(records: list[dict], suite: dict) -> pd.DataFrame:
    by_algo = {m["algo"]: m["display"] for m in suite["methods"] if m.get("algo")}
    rows = []
    for rec in records:
        if rec.get("status") != "ok":
            continue
        method = (rec.get("runner") or {}).get("method") or by_algo.get(rec.get("algo"), rec.get("algo"))
        for proto, metrics in (rec.get("metrics") or {}).items():
            if not isinstance(metrics, dict):
                continue
            for metric, value in metrics.items():
                if isinstance(value, bool) or not isinstance(value, (int, float)):
                    continue
                rows.append({"suite": suite["name"], "method": method, "algo": rec.get("algo"),
                             "maze": rec.get("maze"), "profile": rec.get("profile"), "seed": rec.get("seed"),
                             "protocol": proto, "metric": metric, "value": float(value),
                             "config_hash": suites.record_hash(rec), "wall_time_s": rec.get("wall_time_s"),
                             "record": rec.get("_path")})
    cols = ["suite", "method", "algo", "maze", "profile", "seed", "protocol", "metric", "value", "config_hash",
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
        if rec.get("status") == "ok" and rec.get("algo") == algo and rec.get("maze") == maze:
            v = ((rec.get("metrics") or {}).get(protocol) or {}).get(metric)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                out.append(float(v))
    return out


def build_table(suite: dict, records: list[dict], seed: pd.DataFrame | None) -> dict:
    """The main table as data: ``rows[method] = {column: cell}``; columns = (setting, maze) and (setting, "avg")."""
    metric = suite.get("metric", "normalized_d4rl")
    mazes = suite["mazes"]
    have_records = {rec.get("algo") for rec in records}
    table: dict = {"columns": [], "rows": {}, "best": {}}
    for s in suite["settings"]:
        table["columns"] += [(s["name"], m) for m in mazes] + [(s["name"], "avg")]
    for method in suite["methods"]:
        algo = method.get("algo")
        if not algo or not (module_exists(algo, method.get("module")) or algo in have_records):
            status = "not implemented"
        elif algo not in have_records:
            status = "no runs"
        else:
            status = "ok"
        row = {"status": status}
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
                    n_failed = sum(1 for r in records if r.get("status") == "failed" and r.get("algo") == algo
                                   and r.get("maze") == maze)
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
        lines.append("| " + " | ".join([name] + ([groups[name]] if len(lead) > 1 else []) + cells) + " |")
    return "\n".join(lines)


def aggregate_rows(suite: dict, records: list[dict], reps: int = BOOTSTRAP_REPS) -> list[dict]:
    """Per implemented method x setting: IQM and mean over all (maze, seed) runs, stratified-bootstrap 95 % CIs."""
    metric = suite.get("metric", "normalized_d4rl")
    out = []
    for method in suite["methods"]:
        algo = method.get("algo")
        if not algo:
            continue
        for s in suite["settings"]:
            if s["name"] not in method["settings"]:
                continue
            per_maze = [scores(records, algo, maze, s["protocol"], metric) for maze in suite["mazes"]]
            if not any(per_maze):
                continue
            out.append({"method": method["display"], "setting": s["name"],
                        "iqm": stats.stratified_bootstrap_ci(per_maze, stats.iqm, reps=reps),
                        "mean": stats.stratified_bootstrap_ci(per_maze, stats.mean, reps=reps),
                        "mazes": [m for m, v in zip(suite["mazes"], per_maze) if v]})
    return out


# ------------------------------------------------------------------------------------------------------- plots
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_curves(suite: dict, records: list[dict], out_dir: Path, profile: str) -> list[tuple[str, Path]]:
    """One PNG per maze (a panel per setting): mean ± std over seeds of ``eval/<protocol>/<metric>`` vs step."""
    plt = _plt()
    metric = suite.get("metric", "normalized_d4rl")
    made = []
    for maze in suite["mazes"]:
        fig, axes = plt.subplots(1, len(suite["settings"]), figsize=(5.5 * len(suite["settings"]), 3.8), squeeze=False)
        any_line = False
        for ax, s in zip(axes[0], suite["settings"]):
            key = f"eval/{s['protocol']}/{metric}"
            for index, method in enumerate(suite["methods"]):
                algo = method.get("algo")
                if not algo or s["name"] not in method["settings"]:
                    continue
                color = f"C{index % 10}"  # one colour per method across all panels and figures
                points = defaultdict(list)
                for rec in records:
                    if rec.get("status") == "ok" and rec.get("algo") == algo and rec.get("maze") == maze:
                        for row in rec.get("curve") or []:
                            v = row.get(key) if isinstance(row, dict) else None
                            if isinstance(v, (int, float)) and math.isfinite(v) and "step" in row:
                                points[int(row["step"])].append(float(v))
                if not points:
                    continue
                steps = np.array(sorted(points))
                mu = np.array([np.mean(points[k]) for k in steps])
                sd = np.array([np.std(points[k]) for k in steps])
                ax.plot(steps, mu, marker="o", ms=3, label=method["display"], color=color)
                ax.fill_between(steps, mu - sd, mu + sd, alpha=0.2, color=color)
                any_line = True
            ax.set_title(f"{maze} — {s.get('label', s['name'])}")
            ax.set_xlabel("training step")
            ax.set_ylabel(suite.get("metric_label", metric))
            ax.grid(alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
        if any_line:
            path = out_dir / f"{profile}-curves-{maze}.png"
            fig.tight_layout()
            fig.savefig(path, dpi=110)
            made.append((maze, path))
        plt.close(fig)
    return made


def plot_bars(suite: dict, agg: list[dict], seed: pd.DataFrame | None, out_dir: Path, profile: str) -> Path | None:
    if not agg:
        return None
    plt = _plt()
    settings = [s for s in suite["settings"] if any(a["setting"] == s["name"] for a in agg)]
    fig, axes = plt.subplots(1, len(settings), figsize=(5.5 * len(settings), 3.8), squeeze=False)
    for ax, s in zip(axes[0], settings):
        rows = [a for a in agg if a["setting"] == s["name"]]
        x = np.arange(len(rows))
        val = np.array([a["iqm"].value for a in rows])
        err = np.array([[a["iqm"].value - a["iqm"].low for a in rows], [a["iqm"].high - a["iqm"].value for a in rows]])
        ax.bar(x, val, yerr=err, capsize=4, color="tab:blue", alpha=0.8, label="ours: IQM, 95% CI")
        seed_avgs = [seed_average(seed, s["name"], suite["mazes"], a["method"]) for a in rows]
        sx = [i for i, v in enumerate(seed_avgs) if v is not None]
        if sx:
            ax.scatter(sx, [seed_avgs[i] for i in sx], color="tab:red", marker="D", zorder=3,
                       label="seed: average over mazes")
        ax.set_xticks(x, [a["method"] for a in rows], rotation=30, ha="right", fontsize=8)
        ax.set_title(s.get("label", s["name"]))
        ax.set_ylabel(suite.get("metric_label", suite.get("metric")))
        ax.grid(axis="y", alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    path = out_dir / f"{profile}-scores.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ------------------------------------------------------------------------------------------------------ markdown
def _versions(records: list[dict]) -> str:
    seen = defaultdict(Counter)
    for rec in records:
        for k, v in (rec.get("versions") or {}).items():
            seen[k][str(v)] += 1
    if not seen:
        return "unknown (the records carry no versions)"
    parts = []
    for k in sorted(seen):
        vals = seen[k]
        parts.append(f"{k} {next(iter(vals))}" if len(vals) == 1 else
                     f"{k} {' / '.join(f'{v} ({n} runs)' for v, n in vals.most_common())}")
    return ", ".join(parts)


def _hardware(records: list[dict]) -> str:
    devs = Counter(str(r.get("device", "?")) for r in records)
    thr = Counter(str(r.get("threads", (r.get("runner") or {}).get("threads", "?"))) for r in records)
    hosts = Counter(str((r.get("runner") or {}).get("host", "?")) for r in records)
    fmt = lambda c: ", ".join(f"{k} ({n} runs)" for k, n in c.most_common())  # noqa: E731
    return f"device: {fmt(devs)}; threads per run: {fmt(thr)}; hosts: {fmt(hosts)}"


def _hours(seconds: float) -> str:
    return f"{seconds:.0f} s ({seconds / 3600:.2f} h)"


def markdown(suite: dict, profile: str, records: list[dict], problems: dict, seed: pd.DataFrame | None,
             results_dir: Path, other_profiles: list[str], reps: int = BOOTSTRAP_REPS) -> str:
    fig_dir = results_dir / "figures" / suite["name"]
    fig_dir.mkdir(parents=True, exist_ok=True)
    ok = [r for r in records if r.get("status") == "ok"]
    failed = [r for r in records if r.get("status") == "failed"]
    table = build_table(suite, records, seed)
    agg = aggregate_rows(suite, records, reps=reps)
    seeds = sorted({r.get("seed") for r in ok})
    compute = sum(float(r.get("wall_time_s") or 0.0) for r in records)
    report_cmd = " ".join([suites.CLI, "report", "--suite", shlex.quote(suite["name"]), "--results-dir",
                           shlex.quote(str(results_dir)), "--profile", profile])
    sweep_cmds = Counter((r.get("runner") or {}).get("command") or "" for r in records)
    noun = suite["column_noun"]
    overrides = Counter(json.dumps((r.get("runner") or {}).get("overrides") or []) for r in records)
    L = [f"# {suite.get('title', suite['name'])}", ""]
    if profile == "smoke":
        L += ["> **smoke profile**: tiny budgets that only check the plumbing; these numbers say nothing about the "
              "methods.", ""]
    L += [f"- **suite**: `{suite['name']}` — {suite.get('source', '')}",
          f"- **profile**: `{profile}`" + (f" (other profiles on disk: {', '.join(other_profiles)})" if other_profiles else ""),
          f"- **seeds**: {', '.join(map(str, seeds)) or 'none'}; runs: {len(ok)} ok, {len(failed)} failed",
          f"- **metric**: {suite.get('metric_label', suite.get('metric'))} (`{suite.get('metric')}` of each protocol)",
          f"- **hardware**: {_hardware(records) if records else 'no runs'}",
          f"- **versions**: {_versions(records)}",
          f"- **total compute**: {_hours(compute)} (sum of the runs' wall_time_s, failed runs included)",
          f"- **overrides** (`--set`): " + "; ".join(f"`{o}` ({n} runs)" for o, n in overrides.most_common()),
          f"- **regenerate this report**: `{report_cmd}`"]
    cmds = [c for c in sweep_cmds if c]
    if cmds:
        L.append("- **regenerate the runs**: " + "; ".join(f"`{c}`" for c in cmds))
    L.append(f"- generated {time.strftime('%Y-%m-%d %H:%M:%S %Z')} from result records only")
    L += ["", f"## Results ({suite.get('metric_label', '')})", "",
          "Each cell: ours `mean ± std (n seeds; eval se)` (sample std over seeds; *eval se*: the standard error of the mean from the evaluation episodes alone) · the seed document's published value. "
          f"Best of ours per column in **bold**. *Average* = mean over {noun}s of the per-{noun} means, as in the "
          f"seed (bold only when all {noun}s ran). `—`: the method is not evaluated in that setting; *not implemented*: no "
          "module in this suite; *no runs*: implemented but no finished record.", "",
          table_markdown(suite, table), ""]
    L += [f"## Aggregates: IQM and mean over {noun}s × seeds", "",
          f"Stratified bootstrap over runs within each {noun} ({reps} replicates, percentile 95 % CIs; our own numpy "
          "implementation in bench/stats.py, rliable's definitions).", ""]
    if agg:
        L += [f"| Method | Setting | IQM [95% CI] | Mean [95% CI] | runs | {noun}s |", "|---|---|---|---|---|---|"]
        for a in agg:
            L.append(f"| {a['method']} | {a['setting']} | {a['iqm'].fmt(2)} | {a['mean'].fmt(2)} | "
                     f"{a['iqm'].n_runs} | {', '.join(a['mazes'])} |")
    else:
        L.append("No finished runs.")
    L.append("")
    bars = plot_bars(suite, agg, seed, fig_dir, profile)
    curves = plot_curves(suite, records, fig_dir, profile)
    if bars or curves:
        L += ["## Plots", ""]
        if bars:
            L += [f"![IQM per method with 95% CIs]({bars.relative_to(results_dir).as_posix()})", ""]
        for maze, path in curves:
            L += [f"![learning curves, {maze}]({path.relative_to(results_dir).as_posix()})", ""]
    not_impl = [(n, r) for n, r in table["rows"].items() if r["status"] == "not implemented"]
    no_runs = [n for n, r in table["rows"].items() if r["status"] == "no runs"]
    if not_impl or no_runs:
        L += ["## Methods without results", ""]
        L += [f"- {n}: not implemented" for n, _ in not_impl]
        L += [f"- {n}: implemented, no finished runs at profile `{profile}`" for n in no_runs]
        L.append("")
    if failed:
        L += ["## Failed runs", "", f"Rerun them with `--retry-failed`.", ""]
        for r in failed:
            reason = ((r.get("failure") or {}).get("reason") or "").strip().splitlines()
            step = (r.get("failure") or {}).get("step")
            L.append(f"- `{r['_path']}` (step {step}): {reason[0] if reason else 'no reason given'}")
        L.append("")
    if problems["corrupt"] or problems["schema"] or problems["side"]:
        L += ["## Records not used", ""]
        L += [f"- `{p}`: unreadable or partial" for p in problems["corrupt"]]
        L += [f"- `{p}`: a failed attempt written beside an existing record" for p in problems["side"]]
        L += [f"- `{p}`: schema {s!r}, current is {suites.current_schema()}" for p, s in problems["schema"]]
        L.append("")
    L += setting_markdown(suite)
    L += deviations_markdown(suite, records)
    return "\n".join(L) + "\n"


def setting_markdown(suite: dict) -> list[str]:
    """The suite's "Differences from the paper" section (``setting_notes``: the module whose docstring holds it)."""
    if not suite.get("setting_notes"):
        return []
    text = suites.module_section(suite["setting_notes"], "Differences from the paper")
    if not text:
        return ["## What differs from the paper's setting", "",
                f"No \"Differences from the paper\" section in `{suite['setting_notes']}`'s docstring.", ""]
    body = text.partition("\n\n")[2]  # without its heading line
    return ["## What differs from the paper's setting", "",
            f"*quoted from the docstring of `{suite['setting_notes']}`*", "", body.strip(), ""]


def deviations_markdown(suite: dict, records: list[dict]) -> list[str]:
    L = ["## Deviations (quoted from each implemented method's module docstring)", ""]
    any_section, shown = False, {}
    for method in suite["methods"]:
        algo = method.get("algo")
        recs = [r for r in records if r.get("algo") == algo]
        if not algo or not (recs or module_exists(algo, method.get("module"))):
            continue
        texts = Counter((r.get("runner") or {}).get("deviations") for r in recs if (r.get("runner") or {}).get("deviations"))
        source = "as recorded with the runs"
        if texts:
            text = texts.most_common(1)[0][0]
            if len(texts) > 1:
                source += f" ({len(texts)} different versions among the runs; the most common shown)"
        else:
            text = suites.deviations_section(algo, method.get("module"))
            source = "from the module's current source (not recorded with the runs)"
        L.append(f"### {method['display']} (`{algo}`)")
        L.append("")
        if text and text in shown:  # methods of one module (the VIP table's five VIP-encoder rows): quote it once
            any_section = True
            L += [f"Same section as {shown[text]} above ({source}).", ""]
            continue
        if text:
            shown[text] = method["display"]
            any_section = True
            L += [f"*{source}*", ""]
            if re.search(r"^=+( +=+)+\s*$", text, flags=re.M):  # a reST table: keep its layout verbatim
                L += ["```text", text, "```"]
            else:
                L += ["> " + line if line.strip() else ">" for line in text.splitlines()]
        else:
            L.append("No \"Deviations\" section in the module docstring.")
        L.append("")
    if not any_section and len(L) == 2:
        L.append("No implemented methods.")
        L.append("")
    return L


# ------------------------------------------------------------------------------------------------------ generate
def generate(suite_name: str, results_dir: str | Path = "results", profile: str | None = None, console=None,
             reps: int = BOOTSTRAP_REPS) -> dict:
    """Write ``<results>/<suite>.csv`` and the Markdown report(s); returns their paths."""
    suite = suites.load_suite(suite_name)
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    records, problems = load_records(results_dir, suite["name"])
    seed = load_seed_table(suite)
    df = tidy(records, suite)
    csv_path = results_dir / f"{suite['name']}.csv"
    df.to_csv(csv_path, index=False)
    found = sorted({r.get("profile") for r in records if r.get("profile")},
                   key=lambda p: PROFILE_ORDER.index(p) if p in PROFILE_ORDER else 99)
    if profile is not None:
        suites.check_profile(suite, profile)
        main_profile = profile
    else:
        main_profile = found[0] if found else suite["profiles"][0]
    others = [p for p in found if p != main_profile]
    paths = {}
    for p in [main_profile] + others:
        recs = [r for r in records if r.get("profile") == p]
        md = markdown(suite, p, recs, problems, seed, results_dir, [o for o in found if o != p], reps=reps)
        path = results_dir / (f"{suite['name']}.md" if p == main_profile else f"{suite['name']}-{p}.md")
        path.write_text(md)
        paths[p] = path
    if console is not None and (problems["corrupt"] or problems["schema"]):
        console.print(f"[yellow]{len(problems['corrupt'])} unreadable and {len(problems['schema'])} other-schema "
                      f"record(s) not used (listed in the report)")
    return {"csv": csv_path, "markdown": paths[main_profile], "markdowns": paths, "profile": main_profile,
            "records": len(records)}


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--suite", required=True, help=f"suite name ({', '.join(suites.available_suites())})")
    parser.add_argument("--results-dir", default="results")
    parser.add_argument("--profile", default=None,
                        help="profile of the main report (default: the largest on disk: paper > quick > smoke)")
    return parser


def main(args: argparse.Namespace, console=None) -> int:
    from rich.console import Console

    console = console or Console(stderr=True)
    try:
        out = generate(args.suite, args.results_dir, profile=getattr(args, "profile", None), console=console)
    except suites.UsageError as e:
        console.print(f"[red]error: {e}")
        return 2
    console.print(f"{out['records']} records -> {out['markdown']} and {out['csv']}")
    for p, path in out["markdowns"].items():
        if path != out["markdown"]:
            console.print(f"  profile {p}: {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main(add_arguments(argparse.ArgumentParser(prog="bench report")).parse_args()))
