"""A run's progress for the sweep's live display: the training loop's step and phase, as a small JSON file.

Runs execute in worker processes (local pool, submitit, Ray), so the display cannot ask them; instead the runner
names a file in ``BENCH_PROGRESS_FILE`` (:func:`path_for`: beside the run's record), :func:`report` rewrites it at
most once a second and the display reads it with :func:`read`. The file is no record: it has no ``schema`` nor
``status`` (:func:`bench.core.records.read_record` refuses it), and its name does not end in ``.json``, so the
readers that walk ``runs/**/*.json`` (the report's, the migrations') never meet it, even one a killed run left.
"""
from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path

ENV = "BENCH_PROGRESS_FILE"
EVERY_S = 1.0  # the least time between two writes of one run (the display refreshes twice a second)

def path_for(record_path: str | os.PathLike) -> str:
    """The progress file of the run whose record is at ``record_path``: ``<record>.progress`` (JSON)."""
    return f"{os.fspath(record_path)}.progress"


_last: list = [None, 0.0]  # the (path, phase, total) last written and its time.monotonic()


def report(step: int, total: int, phase: str | None = None) -> None:
    """Write ``{"step", "total", "phase", "time"}`` to ``$BENCH_PROGRESS_FILE`` when it is set: at most once per
    :data:`EVERY_S` for one (file, phase, total), always for the last step (``step == total``). Atomic (a temporary
    file in the same folder, then a rename), not durable: no fsync, the file lives only as long as its run. A write
    that fails is dropped (a progress line never stops a run)."""
    path = os.environ.get(ENV)
    if not path:
        return
    key, now = (path, phase, total), time.monotonic()
    if step != total and _last[0] == key and now - _last[1] < EVERY_S:
        return
    _last[:] = key, now
    target = Path(path)
    tmp = target.with_name(f".{target.name}.{os.getpid()}.tmp")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(json.dumps({"step": int(step), "total": int(total), "phase": phase, "time": time.time()}))
        os.replace(tmp, target)
    except OSError:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)


def read(path: str | os.PathLike) -> dict | None:
    """The progress at ``path``, or None when it is missing, unreadable or not a progress file."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or not {"step", "total"} <= data.keys():
        return None
    return data
