"""The sweep's live display (rich): an overall bar with ETA, finished runs and the runs in flight."""
from __future__ import annotations

import time

from bench.core import progress as run_progress


def clock_text(seconds: float) -> str:
    left = max(round(seconds), 0)
    return f"{left // 3600}:{left % 3600 // 60:02d}:{left % 60:02d}"


def eta_text(elapsed_s: float, finished: int, total: int, estimate_s: float | None = None,
             finished_at_s: float | None = None) -> str:
    """The sweep's time left, recomputed on every refresh so that it ticks down between runs.

    - no run finished: ``estimate_s − elapsed`` (the runner's estimate of the whole sweep from past records; never
      below 0), or ``"after the first run"`` without one;
    - then the projected wall time of the whole sweep is the observed pace, ``finished_at_s / finished × total``
      (``finished_at_s``: the elapsed time when the last run finished, default ``elapsed_s``), blended with
      ``estimate_s`` by the share of runs done (weight ``finished / total`` on the pace): early, one burst of
      parallel runs says little and the past records most; at the end only the pace counts. Time left is that
      projection − ``elapsed_s``, never below 0.

    The mean pace, not rich's 30 s speed window: runs take minutes and finish in bursts with parallel jobs, and the
    window would forget every one of them."""
    if finished >= total:
        return clock_text(0)
    if finished == 0:
        return "after the first run" if estimate_s is None else clock_text(estimate_s - elapsed_s)
    projected = (elapsed_s if finished_at_s is None else finished_at_s) / finished * total
    if estimate_s is not None:
        share = finished / total
        projected = share * projected + (1 - share) * estimate_s
    return clock_text(projected - elapsed_s)


class SweepUI:
    """rich: an overall bar with ETA, a live table of finished runs and the runs in flight (elapsed time, training
    step and phase each, from the run's :mod:`bench.core.progress` file). Everything is recomputed on every refresh
    (rich's, twice a second, and each :meth:`refresh`), so the ETA and the elapsed times tick between runs.
    ``estimate_s``: the runner's estimate of the whole sweep's wall time (see :func:`eta_text`)."""

    def __init__(self, total: int, console=None, enabled: bool = True, max_rows: int = 20,
                 estimate_s: float | None = None):
        from rich.console import Console

        self.console = console or Console(stderr=True)
        self.enabled = enabled
        self.total = total
        self.max_rows = max_rows
        self.estimate_s = estimate_s
        self.finished: list[tuple] = []
        self.running: dict[str, tuple[float, str | None]] = {}  # key -> (time.monotonic() at start, progress file)
        self.started_at = time.monotonic()
        self.finished_at: float | None = None  # elapsed seconds when the last run finished
        self._live = None

    def __enter__(self):
        if not self.enabled:
            return self
        from rich.live import Live
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self.progress = Progress(TextColumn("[bold]sweep"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("elapsed"), TimeElapsedColumn(), TextColumn("ETA {task.fields[eta]}"),
                                 console=self.console)
        self.started_at = time.monotonic()
        self.task = self.progress.add_task("runs", total=self.total, eta=self.eta())
        self._live = Live(console=self.console, refresh_per_second=2, transient=False, get_renderable=self._render)
        self._live.__enter__()
        return self

    def __exit__(self, *exc):
        if self._live is not None:
            self._live.__exit__(*exc)
            self.console.print()
        return False

    def eta(self) -> str:
        return eta_text(time.monotonic() - self.started_at, len(self.finished), self.total, self.estimate_s,
                        self.finished_at)

    def _render(self):
        from rich.console import Group
        from rich.table import Table

        table = Table(title="finished runs", expand=False)
        for col in ("run", "status", "scores", "wall s"):
            table.add_column(col)
        for spec, s in self.finished[-self.max_rows:]:
            style = "green" if s.get("status") == "ok" else "red"
            scores = ", ".join(f"{k} {v:.1f}" for k, v in s.get("scores", {}).items()) or (
                (s.get("reason") or "").splitlines()[0][:60] if s.get("reason") else "")
            wt = s.get("wall_time_s")
            resumed = f" (resumed at step {s['resumed_from_step']})" if s.get("resumed_from_step") else ""
            table.add_row(spec.key, f"[{style}]{s.get('status')}{resumed}", scores, f"{wt:.0f}" if wt else "")
        parts = []
        if self.enabled:
            self.progress.update(self.task, eta=self.eta())
            parts.append(self.progress)
        running = list(self.running.items())[: self.max_rows]  # a copy: rich's refresh thread renders too
        if running:
            now = time.monotonic()
            run_t = Table(title="in flight", expand=False)
            for col in ("run", "elapsed s", "step", "phase"):
                run_t.add_column(col)
            for key, (t0, progress_file) in running:
                step, phase = progress_cells(run_progress.read(progress_file) if progress_file else None)
                run_t.add_row(key, f"{now - t0:.0f}", step, phase)
            parts.append(run_t)
        parts.append(table)
        return Group(*parts)

    def started(self, spec) -> None:
        record_path = vars(spec).get("record_path")
        self.running[spec.key] = (time.monotonic(), run_progress.path_for(record_path) if record_path else None)
        self.refresh()

    def done(self, spec, summary: dict) -> None:
        self.running.pop(spec.key, None)
        self.finished.append((spec, summary))
        self.finished_at = time.monotonic() - self.started_at
        if self.enabled:
            self.progress.update(self.task, advance=1)
        if not self.enabled or not self.console.is_terminal:  # a log file: one line per finished run
            scores = ", ".join(f"{k} {v:.1f}" for k, v in summary.get("scores", {}).items())
            reason = (summary.get("reason") or "").strip().splitlines()
            wt = summary.get("wall_time_s")
            resumed = f", resumed at step {summary['resumed_from_step']}" if summary.get("resumed_from_step") else ""
            self.console.print(f"[{len(self.finished)}/{self.total}] {spec.key} {summary.get('status')} "
                               f"{scores or (reason[0] if reason else '')} ({wt or 0:.0f} s{resumed})",
                               highlight=False)
        self.refresh()

    def refresh(self) -> None:
        if self._live is not None:
            self._live.refresh()


def progress_cells(state: dict | None) -> tuple[str, str]:
    """The in-flight table's ``step`` and ``phase`` cells of a run's progress (blank without one)."""
    if state is None:
        return "", ""
    try:
        step = f"{int(state['step']):,} / {int(state['total']):,}"
    except (TypeError, ValueError):
        step = ""
    return step, str(state.get("phase") or "train")
