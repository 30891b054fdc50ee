"""The sweep's live display (rich): an overall bar with ETA, finished runs and the runs in flight."""
from __future__ import annotations

import time


def eta_text(elapsed_s: float, finished: int, total: int) -> str:
    """The sweep's time left at its mean pace so far (runs take minutes, finish in bursts with parallel jobs, and
    rich's 30 s speed window would forget every one of them)."""
    if finished >= total:
        return "0:00:00"
    if finished == 0:
        return "after the first run"
    left = round(elapsed_s / finished * (total - finished))
    return f"{left // 3600}:{left % 3600 // 60:02d}:{left % 60:02d}"


class SweepUI:
    """rich: an overall bar with ETA, a live table of finished runs and the runs in flight (elapsed time each)."""

    def __init__(self, total: int, console=None, enabled: bool = True, max_rows: int = 20):
        from rich.console import Console

        self.console = console or Console(stderr=True)
        self.enabled = enabled
        self.total = total
        self.max_rows = max_rows
        self.finished: list[tuple] = []
        self.running: dict[str, float] = {}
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
        self.task = self.progress.add_task("runs", total=self.total, eta=eta_text(0, 0, self.total))
        self._live = Live(self._render(), console=self.console, refresh_per_second=2, transient=False)
        self._live.__enter__()
        return self

    def __exit__(self, *exc):
        if self._live is not None:
            self._live.update(self._render())
            self._live.__exit__(*exc)
            self.console.print()
        return False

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
        parts = [self.progress] if self.enabled else []
        if self.running:
            now = time.monotonic()
            run_t = Table(title="in flight", expand=False)
            run_t.add_column("run")
            run_t.add_column("elapsed s")
            for key, t0 in list(self.running.items())[: self.max_rows]:
                run_t.add_row(key, f"{now - t0:.0f}")
            parts.append(run_t)
        parts.append(table)
        return Group(*parts)

    def started(self, spec) -> None:
        self.running[spec.key] = time.monotonic()
        self.refresh()

    def done(self, spec, summary: dict) -> None:
        self.running.pop(spec.key, None)
        self.finished.append((spec, summary))
        if self.enabled:
            self.progress.update(self.task, advance=1, eta=eta_text(time.monotonic() - self.started_at,
                                                                  len(self.finished), self.total))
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
            self._live.update(self._render())
