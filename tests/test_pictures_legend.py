"""The pictures read on their own: a rollout picture has a legend below its panels (start, goal, a path that
reached its goal, one that did not, a planner's plan where there is one) and each goal numbered as its episode's
start; the report's figures name the profile of the runs they draw."""
import types

import numpy as np
import pytest

from bench.report import plots
from bench.tasks.maze2d import pictures
from bench.tasks.maze2d.mazes import get_maze


@pytest.fixture(autouse=True)
def close_figures():
    yield
    plots._plt().close("all")


def panel(maze, successes, plans=False):
    free = [maze.cell_to_xy((i, j)) for i, row in enumerate(maze.grid) for j, wall in enumerate(row) if not wall]
    n = len(successes)
    starts, goals = np.array(free[:n]), np.array(free[-n:])
    t = np.linspace(0, 1, 12)[None, :, None]
    paths = starts[:, None] + (goals - starts)[:, None] * t
    result = {"paths": paths, "goals": goals, "successes": np.array(successes), "returns": np.zeros(n)}
    if plans:
        result["plans"] = paths[:, ::2]
    return result


def legend_labels(fig):
    (legend,) = fig.legends
    return [t.get_text() for t in legend.get_texts()]


def test_draw_paths_writes_a_png_whose_legend_names_every_mark_and_hides_no_panel(tmp_path):
    maze = get_maze("umaze")
    fig = pictures.paths_figure(maze, [("single-goal", panel(maze, [True, False, True])),
                                       ("ogbench-tasks", panel(maze, [False, False]))], title="qrl on umaze")
    assert legend_labels(fig) == ["start (n: episode)", "goal (n: its episode)", "path: reached its goal",
                                  "path: did not reach it"]
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    box = fig.legends[0].get_window_extent(renderer)
    assert all(not box.overlaps(ax.get_window_extent(renderer)) for ax in fig.axes), "the legend covers a panel"
    out = pictures.draw_paths(maze, [("single-goal", panel(maze, [True, False]))], tmp_path / "r.png", title="t")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 5000


def test_each_goal_carries_its_episodes_number_and_colour_as_its_start_does():
    maze = get_maze("medium")
    result = panel(maze, [True, False, True])
    fig = pictures.paths_figure(maze, [("single-goal", result)])
    (ax,) = fig.axes
    labels = [(t.get_text(), tuple(np.round(t.xy, 6)), t.get_color()) for t in ax.texts]
    for k, (start, goal, reached) in enumerate(zip(result["paths"][:, 0], result["goals"], result["successes"])):
        color = "tab:green" if reached else "tab:red"
        assert (str(k + 1), tuple(np.round(start, 6)), color) in labels
        assert (str(k + 1), tuple(np.round(goal, 6)), color) in labels
    assert len(labels) == 2 * len(result["goals"])


def test_a_planners_plan_has_its_legend_entry_only_where_plans_are_drawn():
    maze = get_maze("umaze")
    with_plans = pictures.paths_figure(maze, [("a", panel(maze, [True])), ("b", panel(maze, [False], plans=True))])
    assert legend_labels(with_plans)[-1] == "planner's plan"
    assert "planner's plan" not in legend_labels(pictures.paths_figure(maze, [("a", panel(maze, [True]))]))


def test_report_figures_name_their_profile():
    # each key in both spellings (algo/method, maze/column): the names the report reads are being renamed
    suite = {"name": "qrl_maze2d", "mazes": ["umaze"], "columns": ["umaze"],
             "methods": [{"algo": "qrl", "method": "qrl", "settings": ["s"], "display": "QRL"}],
             "settings": [{"name": "s", "protocol": "single_goal", "label": "single goal"}]}
    records = [{"status": "ok", "algo": "qrl", "method": "qrl", "maze": "umaze", "column": "umaze",
                "curve": [{"step": k, "eval/single_goal/normalized_d4rl": 10.0 * k} for k in (1, 2)]}]
    ci = types.SimpleNamespace(value=50.0, low=40.0, high=60.0)
    curves = plots.curves_figure(suite, records, "umaze", "quick")
    bars = plots.bars_figure(suite, [{"setting": "s", "method": "qrl", "label": "QRL", "iqm": ci}], None, "paper")
    assert curves.get_suptitle() == "qrl_maze2d: learning curves on umaze (quick profile)"
    assert bars.get_suptitle() == "qrl_maze2d: scores (paper profile)"
