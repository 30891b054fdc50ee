"""One run's skeleton, shared by every table: the record's shape, its phase timings and the one failure rule.

An experiment's ``run(cfg, record_path, quiet)`` is ``execute(cfg, record_path, body)``: ``body(run)`` does the
work inside named phases (``with run.phase("train"): …``) and fills ``run.record`` (``metrics``, ``curve``,
``data``, ``weights``, ``pictures``, …); ``execute`` writes the record atomically and returns it.

The record (schema 3, docs/interfaces.md)::

    {"schema", "status": "ok" | "failed", "suite", "method", "column", "profile", "seed", "config", "config_hash",
     "data": {artefact name: sha256}, "metrics": {protocol: {...}}, "curve": [...], "failure": null | {...},
     "timing": {"<phase>_s": seconds}, "resumed_from_step": k, "versions": {...}, "device", "threads",
     "wall_time_s"}

The failure rule: any ``Exception`` raised in the body makes the record ``failed``, with
``failure = {"phase", "step", "reason", "traceback", "cause"}``. The cause is decided by the error's type where it
was raised (:func:`cause_of`): an ``ArtifactError`` (missing or damaged data, demos, weights) is ``inputs``, a full or
read-only disk is ``disk``, anything else is ``run`` (the same config, data and code fail the same way). An error
whose cause/context chain holds a ``KeyboardInterrupt`` (a library that turned Ctrl-C into its own error) is an
interrupt, not a failure: it is raised again as ``KeyboardInterrupt`` and no record is written.
"""
from __future__ import annotations

import contextlib
import time
import traceback
from pathlib import Path
from typing import Callable, Iterator

from bench.core.artifacts import ArtifactError
from bench.core.records import DISK_ERRNOS, SCHEMA_VERSION, config_hash, package_versions, write_record

FAILURE_CAUSES = {
    "inputs": "its data, demo set or a dependency's weights were missing or damaged (ArtifactError)",
    "process": "its process or the executor was lost (killed, out of memory, cluster)",
    "disk": "its results folder was full or not writable (checked again before it reruns)",
    "run": "the run itself raised (a non-finite loss, a bug): the same config, data and code fail the same way",
}


def cause_of(error: BaseException) -> str:
    """The failure cause (:data:`FAILURE_CAUSES`) of an error, from its type."""
    if isinstance(error, ArtifactError):
        return "inputs"
    if isinstance(error, OSError) and error.errno in DISK_ERRNOS:
        return "disk"
    return "run"


def interrupted(error: BaseException) -> bool:
    """Whether ``error`` is, or was caused by, a ``KeyboardInterrupt`` (followed through ``__cause__`` and
    ``__context__``)."""
    seen = set()
    while error is not None and id(error) not in seen:
        if isinstance(error, KeyboardInterrupt):
            return True
        seen.add(id(error))
        error = error.__cause__ or error.__context__
    return False


def failure(error: BaseException, phase: str | None = None, step: int | None = None, cause: str | None = None) -> dict:
    """The ``"failure"`` entry of a failed record: where it failed, why, its cause and the end of the traceback. An
    error that knows its step and phase (``bench.core.loop.NonFiniteLoss``) gives them."""
    step = getattr(error, "step", None) if step is None else step
    phase = getattr(error, "phase", None) or phase
    return {"phase": phase, "step": step, "reason": f"{type(error).__name__}: {error}", "cause": cause or cause_of(error),
            "traceback": "".join(traceback.format_exception(error))[-4000:]}


def record_start(suite: str, method: str, column: str, profile: str, seed: int, config: dict, device: str,
                 threads: int) -> dict:
    """A run's record before it has results: the keys every table's records share."""
    return {"schema": SCHEMA_VERSION, "status": "running", "suite": suite, "method": method, "column": column,
            "profile": profile, "seed": int(seed), "config": config, "config_hash": config_hash(config), "data": {},
            "metrics": {}, "curve": [], "failure": None, "timing": {}, "resumed_from_step": 0,
            "versions": package_versions(), "device": device, "threads": int(threads)}


def new_record(cfg: dict, device: str) -> dict:
    """:func:`record_start` of a resolved config (it holds the run's suite, method, column, profile, seed, threads)."""
    return record_start(cfg["suite"], cfg["method"], cfg["column"], cfg["profile"], cfg["seed"], cfg, device,
                        cfg["threads"])


class Run:
    """The record being filled and the phase the run is in; :meth:`phase` and :meth:`timed` add to
    ``record["timing"]`` (seconds of this sitting: a resumed run counts from its restart; host wall time, so on
    CUDA an asynchronous kernel is counted in whichever phase waits for it)."""

    def __init__(self, cfg: dict, record_path: str | Path, device: str):
        self.cfg, self.record_path = cfg, Path(record_path)
        self.record = new_record(cfg, device)
        self.current: str | None = None

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        self.current = name
        started = time.perf_counter()
        try:
            yield
        finally:
            self._add(name, time.perf_counter() - started)

    def timed(self, name: str, fn: Callable) -> Callable:
        """``fn`` with its calls' time added to phase ``name`` (a sub-phase: drawing batches inside training)."""
        def call(*args, **kwargs):
            started = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self._add(name, time.perf_counter() - started)
        return call

    def _add(self, name: str, seconds: float) -> None:
        timing = self.record["timing"]
        timing[f"{name}_s"] = round(timing.get(f"{name}_s", 0.0) + seconds, 3)

    def sibling(self, suffix: str) -> Path:
        """A file beside the record: ``<stem><suffix>`` (``.weights.pt``, ``.rollouts.png``, ``.work``)."""
        return self.record_path.with_name(self.record_path.name[:-len(".json")] + suffix)


def execute(cfg: dict, record_path: str | Path, body: Callable[[Run, bool], None], device: str,
            quiet: bool = True) -> dict:
    """``body(run, quiet)`` with ``cfg["threads"]`` torch threads and its ``precision`` (TF32 on CUDA or not), under
    the failure rule (module docstring); the
    record written atomically (a failed record never replaces an existing one: ``bench.core.records.write_record``)
    and returned."""
    import torch

    torch.set_num_threads(int(cfg["threads"]))
    torch.backends.cuda.matmul.allow_tf32 = bool(cfg["precision"]["matmul_tf32"])  # bench.core.config.PRECISION
    torch.backends.cudnn.allow_tf32 = bool(cfg["precision"]["cudnn_tf32"])
    started = time.perf_counter()
    run = Run(cfg, record_path, device)
    try:
        body(run, quiet)
        run.record["status"] = "ok"
    except Exception as error:  # noqa: BLE001 - every failure becomes the run's failed record
        if interrupted(error):
            raise KeyboardInterrupt(f"interrupted in phase {run.current}") from error
        run.record["status"] = "failed"
        run.record["failure"] = failure(error, run.current)
    run.record["wall_time_s"] = time.perf_counter() - started
    write_record(record_path, run.record)
    return run.record
