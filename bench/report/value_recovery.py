"""The value-recovery suite's report (``"report": "bench.report.value_recovery"`` in its suite file), from records
only: a table of each method's recovery of V* (mean ± std over seeds) with the QRL paper's qualitative finding
beside it, the paper's figure regenerated (heatmaps over (velocity, position) of −V* and of each method's learned
value to the hilltop and to two single cells), Spearman ρ against training steps, and the greedy policies' paths.

Every array it draws is in the records (``arrays``: the learned values and V* over the grid); it imports no method
and no task.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from bench.report.markdown import closing_lines, header_lines
from bench.report.plots import _plt, save_png, seed_band
from bench.report.tables import cell_stats, load_records, write_reports

PROTOCOL = "value_recovery"
# (metric, column header, digits, higher is better)
COLUMNS = (("spearman", "Spearman ρ (all pairs)", 3, True),
           ("affine_r2", "R² of the affine fit", 3, True),
           ("affine_rmse", "RMSE after affine fit (steps)", 2, False),
           ("greedy_optimal", "greedy action optimal (decisive pairs)", 3, True),
           ("hilltop_spearman", "Spearman ρ to the hilltop", 3, True),
           ("hilltop_success", "greedy success to the hilltop %", 1, True),
           ("hilltop_steps", "steps to the hilltop (optimal in the header)", 1, False))
PICTURE_GOALS = (("hilltop", "distance to the top of the hill"), ("valley_floor", "distance to the valley floor at rest"),
                 ("left_slope_moving_right", "distance to (−0.9, +0.028)"))


def _metric(rec: dict, key: str):
    value = ((rec.get("metrics") or {}).get(PROTOCOL) or {}).get(key)
    return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None


def _cell(values: list[float], digits: int) -> str:
    mean, std, n = cell_stats(values)
    if n == 0:
        return "—"
    spread = f" ± {std:.{digits}f}" if n > 1 else ""
    return f"{mean:.{digits}f}{spread} ({n})"


def _grid(values: list, grid: dict) -> np.ndarray:
    a = np.array([np.nan if v is None else v for v in values], dtype=float)
    return a.reshape(grid["n_position"], grid["n_velocity"])


def plot_heatmaps(suite: dict, by_method: dict[str, list[dict]], out: Path, profile: str) -> Path | None:
    """Rows: the three goals; columns: −V* and each method's −(learned distance) of its lowest seed, over
    (velocity →, position ↑) as the paper draws them, each panel on its own colour scale."""
    methods = [m for m in suite["methods"] if by_method.get(m["method"])]
    if not methods:
        return None
    first = {m["method"]: min(by_method[m["method"]], key=lambda r: r["seed"]) for m in methods}
    reference = next(iter(first.values()))["arrays"]
    grid = reference["grid"]
    extent = (-0.07, 0.07, -1.2, 0.6)
    plt = _plt()
    fig, axes = plt.subplots(len(PICTURE_GOALS), len(methods) + 1, figsize=(2.3 * (len(methods) + 1), 7.2),
                             squeeze=False)
    for row, (goal, goal_label) in enumerate(PICTURE_GOALS):
        panels = [("ground truth −V*", reference[goal]["truth"])]
        panels += [(f"{m['display']} (seed {first[m['method']]['seed']})", first[m["method"]]["arrays"][goal]["learned"])
                   for m in methods]
        for col, (title, values) in enumerate(panels):
            ax = axes[row][col]
            image = -_grid(values, grid)
            ax.imshow(np.ma.masked_invalid(image), origin="lower", aspect="auto", extent=extent, cmap="viridis")
            if goal != "hilltop":
                cell = reference[goal]["cell"]
                ax.plot(-0.07 + 0.14 * (cell % grid["n_velocity"]) / (grid["n_velocity"] - 1),
                        -1.2 + 1.8 * (cell // grid["n_velocity"]) / (grid["n_position"] - 1), "r*", ms=9)
            if row == 0:
                ax.set_title(title, fontsize=8)
            if col == 0:
                ax.set_ylabel(f"{goal_label}\nposition", fontsize=8)
            if row == len(PICTURE_GOALS) - 1:
                ax.set_xlabel("velocity", fontsize=8)
            ax.tick_params(labelsize=6)
    fig.suptitle(f"Learned value vs the optimal value on the discretised MountainCar ({profile} profile)\nwhite: goal "
                 f"unreachable; red star: the goal cell; bright: near; each panel on its own colour scale", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.94))
    path = out / "value_heatmaps.png"
    save_png(fig, path)
    plt.close(fig)
    return path


def plot_curves(suite: dict, by_method: dict[str, list[dict]], out: Path, profile: str) -> Path | None:
    key = f"eval/{PROTOCOL}/spearman"
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4))
    drawn = False
    for m in suite["methods"]:
        points: dict[int, list[float]] = {}
        for rec in by_method.get(m["method"], []):
            # one value per step and run: the final all-pairs point replaces the loop's 64-goal point of that step
            per_step = {int(p["step"]): float(p[key]) for p in rec.get("curve") or [] if isinstance(p.get(key), (int, float))}
            for step, value in per_step.items():
                points.setdefault(step, []).append(value)
        if not points:
            continue
        steps = sorted(points)
        mean = np.array([np.mean(points[s]) for s in steps])
        band = np.array([seed_band(points[s]) for s in steps])
        ax.plot(steps, mean, marker="o", ms=3, label=m["display"])
        ax.fill_between(steps, mean - band, mean + band, alpha=0.2)
        drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("gradient steps")
    ax.set_ylabel("Spearman ρ with V*")
    ax.set_title(f"Rank correlation with V* during training ({profile} profile; curve points: all states × 64 goal "
                 f"cells, last point: all pairs)", fontsize=8)
    ax.axhline(0, color="grey", lw=0.5)
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path = out / "spearman_curves.png"
    save_png(fig, path)
    plt.close(fig)
    return path


def plot_paths(suite: dict, by_method: dict[str, list[dict]], out: Path, profile: str) -> Path | None:
    """Each method's greedy paths (lowest seed) from MountainCar's start cells, over −V*(·, hilltop)."""
    methods = [m for m in suite["methods"] if by_method.get(m["method"])]
    if not methods:
        return None
    plt = _plt()
    fig, axes = plt.subplots(1, len(methods), figsize=(2.6 * len(methods), 3.2), squeeze=False)
    for ax, m in zip(axes[0], methods):
        rec = min(by_method[m["method"]], key=lambda r: r["seed"])
        arrays, grid = rec["arrays"], rec["arrays"]["grid"]
        ax.imshow(np.ma.masked_invalid(-_grid(arrays["hilltop"]["truth"], grid)), origin="lower", aspect="auto",
                  extent=(-0.07, 0.07, -1.2, 0.6), cmap="Greys", alpha=0.6)
        for k, path in enumerate(arrays["hilltop"]["paths"]):
            cells = np.asarray(path)
            v = -0.07 + 0.14 * (cells % grid["n_velocity"]) / (grid["n_velocity"] - 1)
            p = -1.2 + 1.8 * (cells // grid["n_velocity"]) / (grid["n_position"] - 1)
            reached = p[-1] >= 0.5 and v[-1] >= 0
            ax.plot(v, p, color="tab:green" if reached else "tab:red", lw=1,
                    label=("reached the hilltop" if reached else "did not reach it") if k == 0 else None)
            ax.plot(v[:1], p[:1], "ko", ms=3, label="start" if k == 0 else None)
            if not reached:  # a policy stuck on a self-loop draws no line: mark where it ends
                ax.plot(v[-1:], p[-1:], "x", color="tab:red", ms=7, mew=2)
        ax.axhline(0.5, color="tab:blue", lw=0.8, ls="--", label="hilltop (p ≥ 0.5, v ≥ 0)")
        ax.set_title(f"{m['display']} (seed {rec['seed']}): "
                     f"{rec['metrics'][PROTOCOL]['hilltop_success']:.0f} %", fontsize=8)
        ax.set_xlabel("velocity", fontsize=8)
        ax.tick_params(labelsize=6)
    axes[0][0].set_ylabel("position", fontsize=8)
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=7)
    fig.suptitle(f"Greedy policies from MountainCar's start cells to the hilltop ({profile} profile; grey: −V*)",
                 fontsize=9)
    fig.tight_layout(rect=(0, 0.08, 1, 0.93))
    path = out / "greedy_paths.png"
    save_png(fig, path)
    plt.close(fig)
    return path


def verdict(suite: dict, by_method: dict[str, list[dict]]) -> list[str]:
    """Whether the seed's claim holds here, from the numbers: QRL's Spearman against every other method's."""
    stats = {m["method"]: cell_stats([v for r in by_method.get(m["method"], []) if (v := _metric(r, "spearman")) is not None])
             for m in suite["methods"]}
    names = {m["method"]: m["display"] for m in suite["methods"]}
    qrl = suite.get("claim_method")
    if not qrl or stats.get(qrl, (0, 0, 0))[2] == 0:
        return []
    others = [(a, s) for a, s in stats.items() if a != qrl and s[2] > 0]
    if not others:
        return []
    best_other = max(others, key=lambda item: item[1][0])
    q_mean, q_std, q_n = stats[qrl]
    o_mean, o_std, o_n = best_other[1]
    holds = q_mean > o_mean
    gap = q_mean - o_mean
    pooled = np.sqrt(np.nanmean([q_std ** 2, o_std ** 2])) if q_n > 1 and o_n > 1 else float("nan")
    spread = f", {gap / pooled:.1f} pooled standard deviations over seeds" if np.isfinite(pooled) and pooled > 0 else ""
    return [f"**Does the seed's claim hold here?** {'Yes' if holds else 'No'}: {names[qrl]}'s Spearman ρ with V* is "
            f"{q_mean:.3f} ({q_n} seeds) against {o_mean:.3f} for the best other method, {names[best_other[0]]} "
            f"({o_n} seeds): a gap of {gap:+.3f}{spread}.", ""]


def markdown(suite: dict, profile: str, records: list[dict], problems: dict, results_dir: Path,
             other_profiles: list[str]) -> str:
    fig_dir = results_dir / "figures" / suite["name"] / ("" if profile == "quick" else profile)
    fig_dir.mkdir(parents=True, exist_ok=True)
    ok = [r for r in records if r.get("status") == "ok"]
    failed = [r for r in records if r.get("status") == "failed"]
    by_method: dict[str, list[dict]] = {}
    for rec in ok:
        by_method.setdefault(rec.get("method"), []).append(rec)
    optimal = sorted({v for r in ok if (v := _metric(r, "optimal_steps")) is not None})
    L = header_lines(suite, profile, records, results_dir, other_profiles)
    L += [f"- generated {time.strftime('%Y-%m-%d %H:%M:%S %Z')} from result records only", ""]
    L += ["## Recovery of V* (mean ± std over seeds (n))", "",
          "V* is exact (breadth-first search over the grid MDP). Pairs: every (state, goal) with s ≠ g and V* finite. "
          "Methods learn different scales, so ρ is a rank correlation and the RMSE is after each run's best affine "
          f"map of its learned distance onto V*. Steps to the hilltop: the mean over the greedy runs that reach it "
          f"(optimal from the same starts: {', '.join(f'{o:.1f}' for o in optimal) or '—'}). Best per column in "
          f"**bold**. *The QRL paper* is its figure's reading (no numbers are published for it).", ""]
    header = "| Method | " + " | ".join(c[1] for c in COLUMNS) + " | the QRL paper |"
    L += [header, "|" + "---|" * (len(COLUMNS) + 2)]
    means = {c[0]: {a: cell_stats([v for r in recs if (v := _metric(r, c[0])) is not None])[0]
                    for a, recs in by_method.items()} for c in COLUMNS}
    for m in suite["methods"]:
        recs = by_method.get(m["method"], [])
        cells = []
        for key, _, digits, higher in COLUMNS:
            values = [v for r in recs if (v := _metric(r, key)) is not None]
            text = _cell(values, digits)
            finite = {a: v for a, v in means[key].items() if np.isfinite(v)}
            if values and finite and means[key].get(m["method"]) == (max if higher else min)(finite.values()):
                text = f"**{text}**"
            cells.append(text)
        L.append(f"| {m['display']} | " + " | ".join(cells) + f" | {m.get('paper_finding', '—')} |")
    chance = [v for r in ok if (v := _metric(r, "chance")) is not None]
    if chance:
        L += ["", f"A uniformly random action is optimal on {np.mean(chance):.3f} of the decisive pairs."]
    L += [""] + verdict(suite, by_method)
    heat = plot_heatmaps(suite, by_method, fig_dir, profile)
    curves = plot_curves(suite, by_method, fig_dir, profile)
    paths = plot_paths(suite, by_method, fig_dir, profile)
    if heat or curves or paths:
        L += ["## Figures", ""]
        for path, caption in ((heat, "The paper's figure, regenerated: −V* and each method's negated learned "
                                     "distance, velocity across, position up."),
                              (curves, "Spearman ρ with V* against training steps: mean over seeds, band ± std."),
                              (paths, "The greedy policy of each method (lowest seed) from MountainCar's start "
                                      "cells in the exact MDP, for its 200-step limit (67 MDP steps).")):
            if path:
                L += [f"![{path.stem}]({path.relative_to(results_dir).as_posix()})", "", f"*{caption}*", ""]
    L += closing_lines(suite, records, failed, problems)
    return "\n".join(L) + "\n"


def generate(suite: dict, results_dir: str | Path = "results", profile: str | None = None) -> dict:
    """Write the Markdown and tidy CSV report(s) (``bench.report.tables.write_reports``)."""
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    records, problems = load_records(results_dir, suite["name"])
    return write_reports(suite, results_dir, records, profile, lambda p, recs, others: markdown(
        suite, p, recs, problems, results_dir, others))
