"""The report's PNG figures: learning curves per column and a score chart with the published values."""
from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import numpy as np
import pandas as pd

from bench.report.tables import method_label, seed_average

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
                ax.plot(steps, mu, marker="o", ms=3, label=method_label(method, records), color=color)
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
        ax.set_xticks(x, [a.get("label", a["method"]) for a in rows], rotation=30, ha="right", fontsize=8)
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
