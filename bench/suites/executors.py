"""Where the runs of a sweep execute: one small interface, four back-ends.

Every back-end runs the same pure job function (``bench.suites.runner.execute(spec) -> summary``, which writes the run's
record itself), so the runner only submits specs, waits for finished handles and reads their summaries:

- ``local``          a ``concurrent.futures.ProcessPoolExecutor`` with the *spawn* context (default);
- ``submitit-local`` submitit's ``LocalExecutor`` (one subprocess per run; the runner throttles to ``jobs``);
- ``slurm``          submitit's ``AutoExecutor(cluster="slurm")``, all runs submitted as one job array;
- ``ray``            Ray tasks (``ray.init(address=...)`` unless Ray is already initialised), ``num_cpus=threads``;
- ``serial``         one run at a time inside the calling process (debugging with pdb; quick tests).

``Executor.max_in_flight`` tells the runner how many runs to keep submitted at once (``None``: submit everything and
let the back-end schedule).
"""
from __future__ import annotations

import abc

import concurrent.futures as cf
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Sequence

from bench.suites.suite import UsageError

EXECUTORS = ("local", "submitit-local", "slurm", "ray", "serial")

REPO_ROOT = str(Path(__file__).resolve().parents[1])


def _with_repo_on_pythonpath(env: dict | None = None) -> dict:
    env = dict(os.environ if env is None else env)
    parts = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    if REPO_ROOT not in parts:
        parts.insert(0, REPO_ROOT)
    env["PYTHONPATH"] = os.pathsep.join(parts)
    return env


def thread_env(threads: int) -> dict[str, str]:
    """Environment variables that cap the native thread pools of a run (set before torch is imported)."""
    t = str(int(threads))
    return {k: t for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "NUMEXPR_NUM_THREADS")}


class Executor(abc.ABC):
    """Submit job specs, wait for finished handles, read results, cancel, close."""

    name = "base"
    max_in_flight: int | None = None

    @abc.abstractmethod
    def submit(self, fn: Callable, specs: Sequence[Any]) -> list:
        """One handle per spec."""

    @abc.abstractmethod
    def wait(self, handles: Sequence, timeout: float) -> list:
        """The handles among ``handles`` that have finished (waits up to ``timeout`` s for at least one)."""

    @abc.abstractmethod
    def result(self, handle) -> Any:
        """The job's return value; raises if the job (or its process) failed."""

    @abc.abstractmethod
    def cancel(self, handles: Sequence) -> None:
        """Stop the given jobs (those still running)."""

    def close(self, cancel: bool = False) -> None:
        pass

    def describe(self) -> str:
        return self.name


# --------------------------------------------------------------------------------------------------------- local
ORPHAN_CHECK_S = 2.0


def _exit_when_orphaned(parent: int) -> None:
    """A worker whose sweep is gone (killed, SIGTERM) stops at once: left running, it would finish its run for no
    one, hold a core, and write a record over the one the next sweep writes."""
    while True:
        time.sleep(ORPHAN_CHECK_S)
        if os.getppid() != parent:
            os._exit(1)


def _init_local_worker(threads: int, sys_path: list[str]) -> None:
    os.environ.update(thread_env(threads))
    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")
    for p in reversed(sys_path):
        if p not in sys.path:
            sys.path.insert(0, p)
    threading.Thread(target=_exit_when_orphaned, args=(os.getppid(),), daemon=True, name="orphan-check").start()


def _join_all(procs, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    for p in procs:
        p.join(timeout=max(0.0, deadline - time.monotonic()))


class LocalPoolExecutor(Executor):
    name = "local"

    def __init__(self, jobs: int, threads: int):
        self.jobs = max(1, int(jobs))
        self.threads = threads
        self.max_in_flight = self.jobs
        self._pool = cf.ProcessPoolExecutor(
            max_workers=self.jobs,
            mp_context=mp.get_context("spawn"),
            initializer=_init_local_worker,
            initargs=(threads, [REPO_ROOT]),
        )

    def submit(self, fn, specs):
        return [self._pool.submit(fn, spec) for spec in specs]

    def wait(self, handles, timeout):
        done, _ = cf.wait(handles, timeout=timeout, return_when=cf.FIRST_COMPLETED)
        return list(done)

    def result(self, handle):
        return handle.result()

    def cancel(self, handles):
        for h in handles:
            h.cancel()

    def close(self, cancel: bool = False, grace_s: float = 1.0, interrupt_s: float = 15.0) -> None:
        if not cancel:
            self._pool.shutdown(wait=True)
            return
        # Stop our own worker processes. A terminal's Ctrl-C already reached them (same process group): give them
        # ``grace_s`` to unwind by themselves; then SIGINT the rest, so a run can save its checkpoint on
        # KeyboardInterrupt (bench.experiments.maze2d does when checkpoint_every > 0), for up to ``interrupt_s``; then terminate.
        # In-flight runs leave no record (they are rerun next time); finished records are already on disk.
        procs = list((self._pool._processes or {}).values())  # ProcessPoolExecutor keeps its workers here
        self._pool.shutdown(wait=False, cancel_futures=True)
        _join_all(procs, grace_s)
        for p in procs:
            if p.is_alive() and p.pid:
                try:
                    os.kill(p.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
        _join_all(procs, interrupt_s)
        for p in procs:
            if p.is_alive():
                p.terminate()
        _join_all(procs, 5.0)

    def describe(self) -> str:
        return f"local process pool (spawn), {self.jobs} jobs x {self.threads} threads"


def _torch_threads() -> int | None:
    torch = sys.modules.get("torch")
    return torch.get_num_threads() if torch is not None else None


class SerialExecutor(Executor):
    """Runs each job in the calling process when its result is asked for (one at a time)."""

    name = "serial"
    max_in_flight = 1

    def __init__(self, threads: int):
        self.threads = threads

    class _Job:  # hashable by identity, like the other back-ends' handles
        def __init__(self, fn, spec):
            self.fn, self.spec = fn, spec

    def submit(self, fn, specs):
        return [self._Job(fn, spec) for spec in specs]

    def wait(self, handles, timeout):
        return list(handles[:1])

    def result(self, handle):
        fn, spec = handle.fn, handle.spec
        saved = _torch_threads()
        try:
            return fn(spec)
        finally:  # the job sets torch's thread count: give the calling process its own back
            if saved:
                import torch

                torch.set_num_threads(saved)

    def cancel(self, handles):
        pass

    def describe(self) -> str:
        return f"serial (in this process), {self.threads} threads"


# ------------------------------------------------------------------------------------------------------ submitit
class SubmititExecutor(Executor):
    """submitit's LocalExecutor (``cluster="local"``) or SLURM (``cluster="slurm"``)."""

    def __init__(self, cluster: str, folder: str | os.PathLike, jobs: int, threads: int, timeout_min: int = 1440,
                 gpus_per_run: int = 0, slurm_partition: str | None = None, slurm_mem_gb: float | None = None,
                 slurm_extra: dict | None = None):
        import submitit

        # the job pickles bench.suites.runner.execute by reference: its process must find this repository
        os.environ.update(_with_repo_on_pythonpath())
        self.cluster = cluster
        self.jobs = max(1, int(jobs))
        self.threads = threads
        Path(folder).mkdir(parents=True, exist_ok=True)
        if cluster == "local":
            self.name = "submitit-local"
            self._ex = submitit.LocalExecutor(folder=str(folder))
            self._ex.update_parameters(timeout_min=timeout_min)
            self.max_in_flight = self.jobs  # LocalExecutor starts everything it is given at once
        elif cluster == "slurm":
            self.name = "slurm"
            self._ex = submitit.AutoExecutor(folder=str(folder), cluster="slurm")
            params: dict[str, Any] = dict(timeout_min=timeout_min, cpus_per_task=threads, tasks_per_node=1,
                                          nodes=1, slurm_array_parallelism=self.jobs, name="gcrl-bench")
            if gpus_per_run:
                params["gpus_per_node"] = gpus_per_run
            if slurm_partition:
                params["slurm_partition"] = slurm_partition
            if slurm_mem_gb:
                params["mem_gb"] = slurm_mem_gb
            params.update(slurm_extra or {})
            self._ex.update_parameters(**params)
            self.max_in_flight = None  # one array; SLURM throttles with slurm_array_parallelism
        else:
            raise ValueError(f"unknown submitit cluster {cluster!r}; valid: local, slurm")
        self.folder = Path(folder)

    def submit(self, fn, specs):
        specs = list(specs)
        if not specs:
            return []
        if self.cluster == "slurm":
            with self._ex.batch():
                jobs = [self._ex.submit(fn, spec) for spec in specs]
            return jobs
        return [self._ex.submit(fn, spec) for spec in specs]

    def wait(self, handles, timeout):
        deadline = time.monotonic() + timeout
        while True:
            done = [h for h in handles if h.done()]
            if done or time.monotonic() >= deadline:
                return done
            time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))

    def result(self, handle):
        return handle.result()

    def cancel(self, handles):
        for h in handles:
            try:
                h.cancel(check=False)
            except Exception:  # noqa: BLE001 - best effort
                pass

    def describe(self) -> str:
        extra = f" ({self.jobs} at a time)" if self.cluster == "local" else f" (array parallelism {self.jobs})"
        return f"submitit {self.cluster}{extra}, {self.threads} threads per run, logs in {self.folder}"


# ----------------------------------------------------------------------------------------------------------- ray
class RayExecutor(Executor):
    name = "ray"

    def __init__(self, address: str | None, threads: int, gpus_per_run: float = 0, jobs: int | None = None):
        import ray

        self._ray = ray
        self._owns = not ray.is_initialized()  # shut down only a Ray this executor started
        if self._owns:
            ray.init(address=address, runtime_env={"env_vars": _ray_env(threads)}, log_to_driver=False)
        self.threads = threads
        self.gpus_per_run = gpus_per_run
        self.max_in_flight = jobs  # None: Ray schedules by num_cpus
        self._remote_cache: dict[int, Any] = {}

    def _remote(self, fn):
        key = id(fn)
        if key not in self._remote_cache:
            options: dict[str, Any] = {"num_cpus": self.threads, "max_retries": 0,
                                       "runtime_env": {"env_vars": _ray_env(self.threads)}}
            if self.gpus_per_run:
                options["num_gpus"] = self.gpus_per_run
            self._remote_cache[key] = self._ray.remote(fn).options(**options)
        return self._remote_cache[key]

    def submit(self, fn, specs):
        remote = self._remote(fn)
        return [remote.remote(spec) for spec in specs]

    def wait(self, handles, timeout):
        if not handles:
            return []
        ready, _ = self._ray.wait(list(handles), num_returns=1, timeout=timeout)
        if ready:
            more, _ = self._ray.wait(list(handles), num_returns=len(handles), timeout=0)
            ready = list({r.hex(): r for r in list(ready) + list(more)}.values())
        return ready

    def result(self, handle):
        return self._ray.get(handle)

    def cancel(self, handles):
        for h in handles:
            try:
                self._ray.cancel(h, force=True)
            except Exception:  # noqa: BLE001 - best effort
                pass

    def close(self, cancel: bool = False) -> None:
        if self._owns:
            self._ray.shutdown()

    def describe(self) -> str:
        try:
            cpus = self._ray.cluster_resources().get("CPU")
        except Exception:  # noqa: BLE001
            cpus = "?"
        return f"ray ({cpus} CPUs in the cluster), {self.threads} threads per run"


def _ray_env(threads: int) -> dict[str, str]:
    env = thread_env(threads)
    env["PYTHONPATH"] = _with_repo_on_pythonpath()["PYTHONPATH"]
    return env


# ------------------------------------------------------------------------------------------------------- factory
def make_executor(kind: str, *, jobs: int, threads: int, folder: str | os.PathLike, ray_address: str | None = None,
                  timeout_min: int = 1440, gpus_per_run: float = 0, slurm_partition: str | None = None,
                  slurm_mem_gb: float | None = None) -> Executor:
    if kind == "local":
        return LocalPoolExecutor(jobs, threads)
    if kind == "submitit-local":
        return SubmititExecutor("local", folder, jobs, threads, timeout_min=timeout_min)
    if kind == "slurm":
        return SubmititExecutor("slurm", folder, jobs, threads, timeout_min=timeout_min,
                                gpus_per_run=int(gpus_per_run), slurm_partition=slurm_partition,
                                slurm_mem_gb=slurm_mem_gb)
    if kind == "serial":
        return SerialExecutor(threads)
    if kind == "ray":
        return RayExecutor(ray_address, threads, gpus_per_run=gpus_per_run)
    raise ValueError(f"unknown executor {kind!r}; valid: {', '.join(EXECUTORS)}")


def available_cpus() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - non-Linux
        return os.cpu_count() or 1


def plan_resources(n_runs: int, jobs: int | None = None, threads: int | None = None,
                   cpus: int | None = None) -> tuple[int, int]:
    """``(jobs, threads)``: by default one thread per run and as many runs side by side as there are cores.

    One single-threaded run per core beat one run on all cores (~1.7x throughput with 2 runs on 2 cores, measured),
    so threads default to 1; ``--jobs`` alone gives each run ``cpus // jobs`` threads, ``--threads`` alone gives
    ``cpus // threads`` jobs. Jobs are capped by the number of runs.
    """
    for flag, value in (("--jobs", jobs), ("--threads", threads)):
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise UsageError(f"{flag} {value!r}: need a whole number of at least 1 (or leave it out: "
                             f"{'one run per core' if flag == '--jobs' else 'one thread per run'})")
    cpus = cpus or available_cpus()
    if jobs is None and threads is None:
        threads = 1
        jobs = cpus
    elif jobs is None:
        jobs = max(1, cpus // max(1, threads))
    elif threads is None:
        threads = max(1, cpus // max(1, jobs))
    jobs = max(1, min(int(jobs), max(1, n_runs)))
    return jobs, max(1, int(threads))
