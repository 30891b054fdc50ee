"""Pictures of what agents do: episode paths drawn over the maze's walls, start and goal marked (PNG)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from bench.core.records import atomic_write
from bench.tasks.maze2d.mazes import Maze


def draw_paths(maze: Maze, panels: list[tuple[str, dict]], out: str | Path, title: str = "") -> Path:
    """One panel per ``(label, paths)`` (``paths`` as :func:`bench.tasks.maze2d.evaluate.paths` returns them), as
    :func:`paths_figure` draws them, written atomically to ``out`` as a PNG."""
    import matplotlib.pyplot as plt

    fig = paths_figure(maze, panels, title)
    out = Path(out)
    atomic_write(out, lambda handle: fig.savefig(handle, format="png", dpi=110), binary=True)
    plt.close(fig)
    return out


def paths_figure(maze: Maze, panels: list[tuple[str, dict]], title: str = ""):
    """The figure of :func:`draw_paths`: walls in grey, each episode's path (green when it reached its goal, red
    otherwise), its start (white circle) and goal (gold star), both labelled with the episode's number so that a goal
    reads with its path; where ``paths`` carries ``plans`` ([N, H, 2], a planner's plans, e.g. Diffuser's), each
    episode's plan as a dashed line of the same colour. One legend below the panels (it hides no path)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.patheffects as effects
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Rectangle

    width = 3.2 * len(panels) * maze.width / maze.height + 0.4
    fig, axes = plt.subplots(1, len(panels), figsize=(width, 4.1), squeeze=False)
    halo = [effects.withStroke(linewidth=2, foreground="white")]
    any_plan = False
    for ax, (label, result) in zip(axes[0], panels):
        for i, row in enumerate(maze.grid):
            for j, wall in enumerate(row):
                if wall:
                    x, y = maze.cell_to_xy((i, j))
                    ax.add_patch(Rectangle((x - 0.5, y - 0.5), 1, 1, color="0.55", lw=0))
        colors = np.where(result["successes"], "tab:green", "tab:red")
        for k, (path, goal, color) in enumerate(zip(result["paths"], result["goals"], colors)):
            if result.get("plans") is not None:
                plan = result["plans"][k]
                ax.plot(plan[:, 0], plan[:, 1], color=color, lw=1.0, ls="--", alpha=0.6)
                any_plan = True
            ax.plot(path[:, 0], path[:, 1], color=color, lw=1.2, alpha=0.85)
            ax.plot(*path[0], "o", color=color, ms=5, mfc="white")
            ax.plot(*goal, "*", color="gold", ms=12, mec="black", mew=0.6)
            for xy in (path[0], goal):  # the episode's number at its start and at its goal
                ax.annotate(str(k + 1), xy, xytext=(4, 3), textcoords="offset points", fontsize=7,
                            fontweight="bold", color=color, path_effects=halo)
        reached = int(np.sum(result["successes"]))
        ax.set_title(f"{label}: {reached}/{len(colors)} reached", fontsize=9)
        ax.set_xlim(-maze.width / 2, maze.width / 2)
        ax.set_ylim(-maze.height / 2, maze.height / 2)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
    handles = [Line2D([], [], marker="o", ls="none", color="0.3", mfc="white", ms=5, label="start (n: episode)"),
               Line2D([], [], marker="*", ls="none", color="gold", mec="black", mew=0.6, ms=12,
                      label="goal (n: its episode)"),
               Line2D([], [], color="tab:green", lw=1.2, label="path: reached its goal"),
               Line2D([], [], color="tab:red", lw=1.2, label="path: did not reach it")]
    if any_plan:
        handles.append(Line2D([], [], color="0.3", lw=1.0, ls="--", label="planner's plan"))
    ncol = min(len(handles), max(2, int(width // 2.2)))
    rows = -(-len(handles) // ncol)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.02 + 0.06 * rows, 1, 1))
    fig.legend(handles=handles, loc="lower center", ncol=ncol, fontsize=7, frameon=False,
               bbox_to_anchor=(0.5, 0.0))
    return fig
