"""``bench sweep``: run a suite (methods x mazes x seeds at one profile) as independent, resumable jobs.

A *run* is ``(algo, maze, seed, profile)``: one training run evaluated under every protocol its suite needs (the
runner sets them through the override ``eval.protocols=[...]``). One run is one pure job: resolved config in, one
record out, written atomically to ``<results>/runs/<suite>/<algo>/<maze>/<profile>-seed<k>.json``
(docs/interfaces.md). The runner adds two keys to the record: ``config_hash`` (sha256 of the canonical JSON of the
resolved config it passed to the job) and ``runner`` (suite, method, protocols, overrides, the sweep command and the
method's "Deviations" docstring section, so the report needs nothing but records).

Resuming: before submitting, every planned run's record is classified (``classify_record``):

============  ==========================================================  ===================================
state         meaning                                                     the sweep
============  ==========================================================  ===================================
``ok``        status ok, config hash matches                              skips it
``failed``    status failed, config hash matches                          skips it; reruns with --retry-failed
``stale``     a finished record of a *different* resolved config          moves it aside (``*.superseded-<h>``), reruns
``schema``    a record of another schema version                          reports it, moves it aside, reruns
``corrupt``   unparsable / partial / not a record                         reruns (overwrites it)
``missing``   no record                                                   runs it
============  ==========================================================  ===================================

Interrupting (Ctrl-C) or a crash of the runner loses only runs in flight: every finished run's record is on disk.
The job function and the config resolver are injectable (``Backend``), which is how tests drive the mechanics with a
fake job. A suite may name its own backend (``"backend": "module:ATTRIBUTE"``, e.g. the VIP table's
``bench.vip_train:BACKEND``); without one it runs ``bench.train`` on the maze datasets. A suite's columns are its
``"mazes"``, or its ``"tasks"`` (``column_noun`` "task"): either way they become ``RunSpec.maze`` and the ``<maze>``
folder of the record path, so the runner and the report treat both alike.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import importlib
import importlib.util
import json
import os
import shlex
import sys
import textwrap
import time
import traceback
from pathlib import Path
from typing import Any, Callable, Iterable

from bench import executors as ex
from bench.records import SCHEMA_VERSION, canonical, config_hash, package_versions, read_record
from bench.records import write_json_atomic as write_atomic

PROFILES = ("paper", "quick", "smoke")
SUITES_DIR = Path(__file__).resolve().parent / "suites"
CLI = "python -m bench"  # bench/__main__.py -> bench.cli.main
DEFAULT_JOB = "bench.train:run"


def current_schema() -> int:
    return SCHEMA_VERSION


# ------------------------------------------------------------------------------------------------------ suites
class UsageError(ValueError):
    """A bad command-line choice; the message names the valid ones."""


def available_suites() -> list[str]:
    return sorted(p.stem for p in SUITES_DIR.glob("*.json"))


def load_suite(name: str) -> dict:
    path = SUITES_DIR / f"{name}.json"
    if not path.is_file():
        raise UsageError(f"unknown suite {name!r}; valid: {', '.join(available_suites())}")
    suite = json.loads(path.read_text())
    suite.setdefault("name", name)
    suite.setdefault("profiles", list(PROFILES))
    if "tasks" in suite:  # the columns of a task suite play the role of the mazes (RunSpec.maze, record folders)
        suite.setdefault("mazes", list(suite["tasks"]))
        suite.setdefault("column_noun", "task")
    suite.setdefault("column_noun", "maze")
    for m in suite["methods"]:
        m.setdefault("settings", [s["name"] for s in suite["settings"]])
    return suite


def method_protocols(suite: dict, method: dict) -> list[str]:
    by_name = {s["name"]: s["protocol"] for s in suite["settings"]}
    protocols = [by_name[s] for s in method["settings"]]
    for p in suite.get("extra_protocols", []):
        if p not in protocols:
            protocols.append(p)
    return protocols


def select_methods(suite: dict, spec: str | None) -> list[dict]:
    methods = suite["methods"]
    if not spec:
        return list(methods)
    chosen = []
    for token in [t.strip() for t in spec.split(",") if t.strip()]:
        match = [m for m in methods if token == m.get("algo") or token.lower() == m["display"].lower()]
        if not match:
            valid = [m["algo"] for m in methods if m.get("algo")] + [f'"{m["display"]}"' for m in methods]
            raise UsageError(f"unknown method {token!r} in suite {suite['name']}; valid: {', '.join(valid)}")
        chosen.extend(m for m in match if m not in chosen)
    return chosen


def select_mazes(suite: dict, spec: str | None) -> list[str]:
    if not spec:
        return list(suite["mazes"])
    mazes = [t.strip() for t in spec.split(",") if t.strip()]
    for m in mazes:
        if m not in suite["mazes"]:
            raise UsageError(f"unknown {suite.get('column_noun', 'maze')} {m!r} in suite {suite['name']}; "
                             f"valid: {', '.join(suite['mazes'])}")
    return mazes


def parse_seeds(spec: str | int | None, default: Iterable[int] = (0, 1, 2)) -> list[int]:
    """``"0,1,2"`` (a list), ``"3"`` (three seeds: 0, 1, 2), ``"5-9"`` (a range), ``"7,"`` (the single seed 7)."""
    if spec is None or spec == "":
        return list(default)
    if isinstance(spec, int):
        return list(range(spec))
    s = str(spec).strip()
    try:
        if "," in s:
            out: list[int] = []
            for part in (p.strip() for p in s.split(",")):
                if not part:
                    continue
                if "-" in part:
                    lo, hi = part.split("-")
                    out.extend(range(int(lo), int(hi) + 1))
                else:
                    out.append(int(part))
            seeds = out
        elif "-" in s:
            lo, hi = s.split("-")
            seeds = list(range(int(lo), int(hi) + 1))
        else:
            seeds = list(range(int(s)))
    except ValueError:
        raise UsageError(f"bad --seeds {spec!r}: use a count (3), a list (0,1,2), a range (0-4) or one seed (7,)")
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise UsageError(f"bad --seeds {spec!r}: need distinct non-negative seeds")
    return seeds


def check_profile(suite: dict, profile: str) -> None:
    if profile not in suite["profiles"]:
        raise UsageError(f"unknown profile {profile!r}; valid: {', '.join(suite['profiles'])}")


# ------------------------------------------------------------------------------------------------------ records
def record_path(results_dir: str | os.PathLike, suite: str, algo: str, maze: str, profile: str, seed: int) -> Path:
    return Path(results_dir) / "runs" / suite / algo / maze / f"{profile}-seed{seed}.json"


def record_hash(rec: dict) -> str | None:
    """The runner's hash of a record's config: stamped in ``record["runner"]["config_hash"]``, else recomputed
    from ``record["config"]`` (a record written by ``bench train`` directly); both use bench.records.config_hash."""
    stamped = (rec.get("runner") or {}).get("config_hash") if isinstance(rec.get("runner"), dict) else None
    if stamped:
        return stamped
    if isinstance(rec.get("config"), dict):
        return config_hash(rec["config"])
    return None


def classify_record(path: str | os.PathLike, cfg_hash: str | None, schema: int | None = None) -> tuple[str, dict | None]:
    """``(state, record)`` with state one of ok, failed, stale, schema, corrupt, missing (module docstring)."""
    schema = current_schema() if schema is None else schema
    path = Path(path)
    if not path.exists():
        return "missing", None
    rec = read_record(path)
    if rec is None:
        return "corrupt", None
    if rec.get("schema") != schema:
        return "schema", rec
    if rec.get("status") not in ("ok", "failed"):
        return "corrupt", rec
    if rec["status"] == "ok" and not isinstance(rec.get("metrics"), dict):
        return "corrupt", rec
    if cfg_hash is not None and record_hash(rec) != cfg_hash:
        return "stale", rec
    return rec["status"], rec


def supersede(path: Path, rec: dict | None) -> Path:
    """Move a record that is about to be replaced aside (kept, but no longer a ``*.json`` the report reads)."""
    tag = (record_hash(rec) or "nohash")[:10] if rec else "unknown"
    target = path.with_name(f"{path.name}.superseded-{tag}")
    k = 1
    while target.exists():
        target = path.with_name(f"{path.name}.superseded-{tag}.{k}")
        k += 1
    os.replace(path, target)
    return target


def method_module(algo: str | None, module: str | None = None) -> str | None:
    """The module of a suite method: its ``"module"`` key when the suite gives one, else the algorithm registry's."""
    if module or not algo:
        return module
    try:
        return importlib.import_module("algos").ALGORITHMS[algo].split(":")[0]
    except (ImportError, KeyError, AttributeError, ValueError):
        return None


def module_section(module_name: str | None, title: str) -> str | None:
    """The section ``title`` of a module's docstring, read from its source (the module is not run)."""
    try:
        spec = importlib.util.find_spec(module_name) if module_name else None
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.origin or not os.path.exists(spec.origin):
        return None
    try:
        doc = ast.get_docstring(ast.parse(Path(spec.origin).read_text()))
    except (OSError, SyntaxError):
        return None
    return extract_section(doc or "", title)


def deviations_section(algo: str | None, module: str | None = None) -> str | None:
    """The "Deviations" section of the method module's docstring (``module``, else the registry's for ``algo``)."""
    return module_section(method_module(algo, module), "Deviations")


def extract_section(doc: str, title: str = "Deviations") -> str | None:
    """The section of a docstring whose heading mentions ``title`` (case-insensitive), heading line included.

    Headings recognised (at column 0): reST (a line underlined with ``=-~^``), Markdown (``# ...``), and a
    paragraph-opening line ending in ``:`` (e.g. ``Deviations from the paper, each a config value:``). The section
    ends at the next reST / Markdown heading or short ``Word:`` paragraph heading, or at the end of the docstring.
    """
    lines = doc.splitlines()
    rules = set("=-~^")

    def underlined(i: int) -> bool:
        nxt = lines[i + 1].strip() if i + 1 < len(lines) else ""
        return len(nxt) >= 3 and set(nxt) <= rules and not set(lines[i].strip()) <= rules

    def heading(i: int, start: bool) -> bool:
        line = lines[i]
        text = line.strip()
        if not text or line[0].isspace():
            return False
        if underlined(i) or text.startswith("#"):
            return True
        opens_paragraph = i == 0 or not lines[i - 1].strip()
        after_indented = i > 0 and lines[i - 1][:1].isspace()
        return text.endswith(":") and ((start and opens_paragraph) or
                                       (not start and len(text) < 40 and (opens_paragraph or after_indented)))

    start = next((i for i in range(len(lines)) if heading(i, True) and title.lower().rstrip("s") in lines[i].lower()), None)
    if start is None:
        return None
    head = lines[start].strip().lstrip("#").strip()
    body_start = start + (2 if underlined(start) else 1)
    end = next((j for j in range(body_start, len(lines)) if heading(j, False)), len(lines))
    body = textwrap.dedent("\n".join(lines[body_start:end])).strip("\n")
    return (head + "\n\n" + body).strip() if body.strip() else head


# ------------------------------------------------------------------------------------------------------- jobs
@dataclasses.dataclass
class RunSpec:
    """Everything one job needs (picklable; crosses process / cluster boundaries)."""

    suite: str
    method: str
    algo: str
    maze: str
    profile: str
    seed: int
    protocols: list[str]
    overrides: list[str]
    cfg: dict
    config_hash: str
    record_path: str
    threads: int = 1
    job: str = DEFAULT_JOB
    sys_path: list[str] = dataclasses.field(default_factory=lambda: [ex.REPO_ROOT])
    runner_meta: dict = dataclasses.field(default_factory=dict)

    @property
    def key(self) -> str:
        return f"{self.algo}/{self.maze}/seed{self.seed}"


def _import_callable(target: str | Callable) -> Callable:
    if callable(target):
        return target
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def summarize(rec: dict) -> dict:
    scores = {}
    for proto, m in (rec.get("metrics") or {}).items():
        if isinstance(m, dict):
            for k in ("normalized_d4rl", "success"):
                if isinstance(m.get(k), (int, float)):
                    scores[proto] = float(m[k])
                    break
    failure = rec.get("failure") or {}
    return {"status": rec.get("status"), "scores": scores, "wall_time_s": rec.get("wall_time_s"),
            "reason": failure.get("reason") if isinstance(failure, dict) else str(failure)}


def failed_record(spec: RunSpec, reason: str, wall_time_s: float, step: int | None = None) -> dict:
    return {"schema": current_schema(), "status": "failed", "algo": spec.algo, "maze": spec.maze,
            "profile": spec.profile, "seed": spec.seed, "config": spec.cfg, "metrics": {}, "curve": [],
            "failure": {"step": step, "reason": reason}, "versions": package_versions(), "device": "cpu",
            "threads": spec.threads, "wall_time_s": wall_time_s}



def execute(spec: RunSpec) -> dict:
    """The job: set threads, run ``spec.job(cfg, record_path)``, stamp the record, write it atomically.

    An exception inside the job becomes a ``failed`` record (with the traceback); KeyboardInterrupt / SystemExit are
    not caught, so an interrupted run leaves no record and is simply run again next time.
    """
    for p in reversed(spec.sys_path):
        if p not in sys.path:
            sys.path.insert(0, p)
    os.environ.update(ex.thread_env(spec.threads))
    os.environ.setdefault("RL_LOGGING_LEVEL", "WARNING")  # torchrl's INFO lines would break the live display
    try:
        import torch

        torch.set_num_threads(spec.threads)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    path = Path(spec.record_path)
    t0 = time.time()
    try:
        fn = _import_callable(spec.job)
        kwargs = {"quiet": True} if _accepts(fn, "quiet") else {}  # the runner's display, not one bar per run
        rec = fn(spec.cfg, str(path), **kwargs)
        if not isinstance(rec, dict):
            rec = read_record(path)
            if rec is None:
                raise RuntimeError(f"job {spec.job} returned {type(rec).__name__} and wrote no readable record")
    except Exception as e:  # noqa: BLE001 - every failure becomes a record
        tb = traceback.format_exc(limit=8)
        rec = failed_record(spec, f"{type(e).__name__}: {e}\n{tb}", time.time() - t0)
    rec.setdefault("wall_time_s", time.time() - t0)
    rec["runner"] = runner_stamp(spec)
    write_atomic(path, rec)
    return summarize(rec)


def runner_stamp(spec: RunSpec) -> dict:
    return dict(spec.runner_meta, config_hash=spec.config_hash, suite=spec.suite, method=spec.method,
                protocols=spec.protocols, overrides=spec.overrides, threads=spec.threads, job=str(spec.job),
                host=os.uname().nodename, finished_at=time.strftime("%Y-%m-%dT%H:%M:%S%z"))


def _accepts(fn: Callable, name: str) -> bool:
    import inspect

    try:
        params = inspect.signature(fn).parameters
    except (TypeError, ValueError):
        return False
    return name in params or any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())


# ----------------------------------------------------------------------------------------------------- backend
def _default_resolve(algo, maze, profile, seed, overrides):
    from bench import config

    return config.resolve(algo, maze, profile, seed, overrides)


def _default_implemented(algo: str | None) -> tuple[bool, str]:
    if not algo:
        return False, "not implemented (no algorithm in the suite: algo is null)"
    try:
        import algos

        algos.get(algo)
    except (ImportError, ModuleNotFoundError) as e:
        return False, f"not implemented ({type(e).__name__}: {e})"
    return True, ""


def _default_prepare(specs: list["RunSpec"], console) -> None:
    """Build every dataset the runs need, once, here in the parent (jobs running side by side must not race to
    build the same dataset)."""
    from bench import datasets

    needed = {}
    for spec in specs:
        d = spec.cfg.get("dataset") or {}
        key = (spec.maze, int(d.get("size")), int(d.get("seed", 0)), d.get("root"))
        needed[key] = None
    for maze, size, seed, root in needed:
        name = datasets.dataset_name(maze, size, seed)
        console.print(f"dataset {name}: checking / building")
        datasets.ensure(maze, size, seed, root=root, quiet=True)


@dataclasses.dataclass
class Backend:
    """The pieces the runner calls; tests swap in fakes."""

    resolve: Callable[..., dict] = _default_resolve
    job: str | Callable = DEFAULT_JOB
    implemented: Callable[[str | None], tuple[bool, str]] = _default_implemented
    prepare: Callable[[list, Any], None] = _default_prepare


def suite_backend(suite: dict) -> Backend:
    """The suite's own backend (``"backend": "module:ATTRIBUTE"``), else the maze backend (bench.train)."""
    return _import_callable(suite["backend"]) if suite.get("backend") else Backend()


def protocols_override(protocols: list[str]) -> str:
    return "eval.protocols=" + json.dumps(list(protocols))


@dataclasses.dataclass
class Plan:
    specs: list[RunSpec]
    not_implemented: list[tuple[str, str]]  # (display, reason)


def build_plan(suite: dict, profile: str, seeds: list[int], methods: list[dict], mazes: list[str],
               overrides: list[str], results_dir: str, backend: Backend, threads: int = 1,
               command: str = "") -> Plan:
    specs, missing = [], []
    for method in methods:
        ok, reason = backend.implemented(method.get("algo"))
        if not ok:
            missing.append((method["display"], reason))
            continue
        algo = method["algo"]
        protocols = method_protocols(suite, method)
        run_overrides = list(overrides) + [protocols_override(protocols), f"threads={int(threads)}"]
        deviations = deviations_section(algo, method.get("module"))
        for maze in mazes:
            for seed in seeds:
                try:
                    cfg = backend.resolve(algo, maze, profile, seed, run_overrides)
                except (ValueError, KeyError) as e:
                    raise UsageError(f"cannot resolve the config of {algo}/{maze}/{profile}/seed{seed}: {e}") from e
                evc = cfg.get("eval") if isinstance(cfg, dict) else None
                if isinstance(evc, dict) and list(evc.get("protocols", protocols)) != protocols:
                    raise RuntimeError(f"resolve() ignored {protocols_override(protocols)}: got {evc.get('protocols')}")
                specs.append(RunSpec(
                    suite=suite["name"], method=method["display"], algo=algo, maze=maze, profile=profile,
                    seed=seed, protocols=protocols, overrides=list(overrides), cfg=canonical(cfg),
                    config_hash=config_hash(cfg),
                    record_path=str(record_path(results_dir, suite["name"], algo, maze, profile, seed)),
                    threads=threads, job=backend.job,
                    runner_meta={"command": command, "deviations": deviations}))
    return Plan(specs, missing)


# ---------------------------------------------------------------------------------------------------------- UI
class SweepUI:
    """rich: an overall bar with ETA, a live table of finished runs and the runs in flight (elapsed time each)."""

    def __init__(self, total: int, console=None, enabled: bool = True, max_rows: int = 20):
        from rich.console import Console

        self.console = console or Console(stderr=True)
        self.enabled = enabled
        self.total = total
        self.max_rows = max_rows
        self.finished: list[tuple[RunSpec, dict]] = []
        self.running: dict[str, float] = {}
        self._live = None

    def __enter__(self):
        if not self.enabled:
            return self
        from rich.live import Live
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, \
            TimeRemainingColumn

        self.progress = Progress(TextColumn("[bold]sweep"), BarColumn(), MofNCompleteColumn(),
                                 TextColumn("elapsed"), TimeElapsedColumn(), TextColumn("ETA"),
                                 TimeRemainingColumn(), console=self.console)
        self.task = self.progress.add_task("runs", total=self.total)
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
            table.add_row(spec.key, f"[{style}]{s.get('status')}", scores, f"{wt:.0f}" if wt else "")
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

    def started(self, spec: RunSpec) -> None:
        self.running[spec.key] = time.monotonic()
        self.refresh()

    def done(self, spec: RunSpec, summary: dict) -> None:
        self.running.pop(spec.key, None)
        self.finished.append((spec, summary))
        if self.enabled:
            self.progress.advance(self.task)
        if not self.enabled or not self.console.is_terminal:  # a log file: one line per finished run
            scores = ", ".join(f"{k} {v:.1f}" for k, v in summary.get("scores", {}).items())
            reason = (summary.get("reason") or "").strip().splitlines()
            wt = summary.get("wall_time_s")
            self.console.print(f"[{len(self.finished)}/{self.total}] {spec.key} {summary.get('status')} "
                               f"{scores or (reason[0] if reason else '')} ({wt or 0:.0f} s)", highlight=False)
        self.refresh()

    def refresh(self) -> None:
        if self._live is not None:
            self._live.update(self._render())


# -------------------------------------------------------------------------------------------------------- sweep
@dataclasses.dataclass
class SweepResult:
    planned: int = 0
    skipped: int = 0
    ran: int = 0
    ok: int = 0
    failed: int = 0
    interrupted: bool = False
    not_implemented: list = dataclasses.field(default_factory=list)
    superseded: list = dataclasses.field(default_factory=list)
    schema_mismatch: list = dataclasses.field(default_factory=list)
    kept_failed: list = dataclasses.field(default_factory=list)


def run_specs(specs: list[RunSpec], executor: ex.Executor, ui: SweepUI | None = None,
              on_result: Callable[[RunSpec, dict], None] | None = None, poll_s: float = 0.5) -> list[tuple]:
    """Run specs on ``executor`` (at most ``executor.max_in_flight`` at once); ``(spec, summary)`` per finished run.

    A job that raises outside ``execute`` (its process died, the cluster lost it) gets a failed record written here,
    unless the job managed to write one. KeyboardInterrupt propagates after cancelling everything in flight.
    """
    queue = list(specs)
    in_flight: dict[Any, RunSpec] = {}
    results = []

    def fill():
        limit = executor.max_in_flight
        n = len(queue) if limit is None else max(0, limit - len(in_flight))
        batch, queue[:] = queue[:n], queue[n:]
        for spec, h in zip(batch, executor.submit(execute, batch)):
            in_flight[h] = spec
            if ui:
                ui.started(spec)

    try:
        fill()
        while in_flight:
            done = executor.wait(list(in_flight), timeout=poll_s)
            if ui:
                ui.refresh()
            for h in done:
                spec = in_flight.pop(h)
                try:
                    summary = executor.result(h)
                except Exception as e:  # noqa: BLE001 - the job's process or the executor failed
                    rec = read_record(spec.record_path)
                    if rec is not None and record_hash(rec) == spec.config_hash:
                        summary = summarize(rec)
                    else:
                        rec = failed_record(spec, f"executor: {type(e).__name__}: {e}", 0.0)
                        rec["runner"] = runner_stamp(spec)
                        write_atomic(spec.record_path, rec)
                        summary = summarize(rec)
                results.append((spec, summary))
                if ui:
                    ui.done(spec, summary)
                if on_result:
                    on_result(spec, summary)
            fill()
    except BaseException:
        executor.cancel(list(in_flight))
        executor.close(cancel=True)
        raise
    executor.close()
    return results


def sweep(suite_name: str, profile: str, seeds: list[int] | str | int | None = None, methods: str | None = None,
          mazes: str | None = None, overrides: list[str] | None = None, results_dir: str = "results",
          executor: str = "local", jobs: int | None = None, threads: int | None = None,
          ray_address: str | None = None, retry_failed: bool = False, backend: Backend | None = None,
          console=None, progress: bool = True, on_result=None, command: str = "", timeout_min: int = 1440,
          gpus_per_run: float = 0, slurm_partition: str | None = None, report: bool = True) -> SweepResult:
    from rich.console import Console

    console = console or Console(stderr=True)
    suite = load_suite(suite_name)
    backend = backend or suite_backend(suite)
    check_profile(suite, profile)
    seed_list = parse_seeds(seeds, suite.get("default_seeds", (0, 1, 2))) if not isinstance(seeds, list) else seeds
    chosen_methods = select_methods(suite, methods)
    chosen_mazes = select_mazes(suite, mazes)
    overrides = list(overrides or [])

    # threads are needed in the specs; size jobs after we know how many runs remain
    n_upper = len(chosen_methods) * len(chosen_mazes) * len(seed_list)
    n_jobs, n_threads = ex.plan_resources(n_upper, jobs, threads)
    plan = build_plan(suite, profile, seed_list, chosen_methods, chosen_mazes, overrides, results_dir, backend,
                      threads=n_threads, command=command)
    res = SweepResult(planned=len(plan.specs), not_implemented=plan.not_implemented)
    for display, reason in plan.not_implemented:
        console.print(f"[yellow]{display}: {reason} — listed in the report, not run")

    schema = current_schema()
    todo = []
    for spec in plan.specs:
        state, rec = classify_record(spec.record_path, spec.config_hash, schema)
        path = Path(spec.record_path)
        if state == "ok" or (state == "failed" and not retry_failed):
            res.skipped += 1
            if state == "failed":
                res.kept_failed.append(spec.key)
            continue
        if state == "schema":
            res.schema_mismatch.append((spec.key, rec.get("schema")))
            console.print(f"[yellow]{spec.key}: record has schema {rec.get('schema')!r} (current {schema}); "
                          f"moved to {supersede(path, rec).name}, rerunning")
        elif state == "stale":
            res.superseded.append(spec.key)
            console.print(f"[yellow]{spec.key}: finished with a different config; moved to "
                          f"{supersede(path, rec).name}, rerunning")
        elif state == "corrupt":
            console.print(f"[yellow]{spec.key}: unreadable / partial record, rerunning")
            supersede(path, None)
        elif state == "failed":  # --retry-failed
            supersede(path, rec)
        todo.append(spec)
    if res.kept_failed:
        console.print(f"[red]{len(res.kept_failed)} failed run(s) kept (rerun them with --retry-failed): "
                      f"{', '.join(res.kept_failed[:8])}{' …' if len(res.kept_failed) > 8 else ''}")

    if jobs is None and executor in ("slurm", "ray"):
        n_jobs = max(1, len(todo))  # the cluster schedules; this machine's core count is irrelevant
    n_jobs, _ = ex.plan_resources(max(1, len(todo)), n_jobs, n_threads)
    console.print(f"suite {suite['name']}, profile {profile}, seeds {seed_list}: {len(plan.specs)} runs planned, "
                  f"{res.skipped} already done, {len(todo)} to run")
    if todo:
        backend.prepare(todo, console)
        folder = Path(results_dir) / "scratch" / "submitit" / suite["name"]
        executor_obj = ex.make_executor(executor, jobs=n_jobs, threads=n_threads, folder=folder,
                                        ray_address=ray_address, timeout_min=timeout_min,
                                        gpus_per_run=gpus_per_run, slurm_partition=slurm_partition)
        console.print(f"executor: {executor_obj.describe()}")
        try:
            with SweepUI(len(todo), console=console, enabled=progress) as ui:
                results = run_specs(todo, executor_obj, ui=ui, on_result=on_result)
        except KeyboardInterrupt:
            res.interrupted = True
            done = sum(1 for s in todo if classify_record(s.record_path, s.config_hash, schema)[0] in ("ok", "failed"))
            console.print(f"[red]interrupted: {done} of {len(todo)} runs finished and kept on disk; "
                          f"run the same command again to resume")
            return res
        res.ran = len(results)
        res.ok = sum(1 for _, s in results if s.get("status") == "ok")
        res.failed = res.ran - res.ok
    console.print(f"done: {res.ok} ok, {res.failed} failed, {res.skipped} skipped, "
                  f"{len(res.not_implemented)} method(s) not implemented")
    if report:
        from bench import report as report_mod

        out = report_mod.generate(suite["name"], results_dir, profile=profile, console=console)
        console.print(f"report: {out['markdown']}  (tidy CSV: {out['csv']})")
    return res


# ---------------------------------------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    parser.add_argument("--suite", required=True, help=f"suite name ({', '.join(available_suites())})")
    parser.add_argument("--profile", default="quick", help="paper | quick | smoke (default quick)")
    parser.add_argument("--seeds", default=None,
                        help='a count ("3" = seeds 0,1,2), a list ("0,1,2"), a range ("0-4"); default: the suite\'s')
    parser.add_argument("--methods", default=None, help="comma list of registry names (qrl,gcbc) or display names")
    parser.add_argument("--mazes", "--tasks", dest="mazes", default=None,
                        help="comma list of the suite's columns, e.g. umaze,medium or reach,slide (default: all)")
    parser.add_argument("--jobs", type=int, default=None, help="runs side by side (default: cores // threads)")
    parser.add_argument("--threads", type=int, default=None, help="torch threads per run (default: 1)")
    parser.add_argument("--executor", default="local", choices=ex.EXECUTORS)
    parser.add_argument("--ray-address", default=None, help="Ray cluster address (default: start a local Ray)")
    parser.add_argument("--retry-failed", action="store_true", help="rerun runs whose record says failed")
    parser.add_argument("--results-dir", default="results")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="config override passed to every run (repeatable), e.g. --set train.steps=2000")
    parser.add_argument("--timeout-min", type=int, default=1440, help="per-run time limit (submitit / SLURM)")
    parser.add_argument("--gpus-per-run", type=float, default=0, help="GPUs per run (SLURM / Ray)")
    parser.add_argument("--slurm-partition", default=None)
    parser.add_argument("--no-progress", action="store_true", help="no live progress display")
    parser.add_argument("--no-report", action="store_true", help="do not write the report at the end")
    return parser


def sweep_command(args: argparse.Namespace) -> str:
    parts = ["sweep", "--suite", args.suite, "--profile", args.profile]
    for flag, value in (("--seeds", args.seeds), ("--methods", args.methods), ("--mazes", args.mazes)):
        if value:
            parts += [flag, str(value)]
    for o in args.overrides or []:
        parts += ["--set", o]
    if getattr(args, "results_dir", "results") != "results":
        parts += ["--results-dir", args.results_dir]
    return CLI + " " + " ".join(shlex.quote(p) for p in parts)


def main(args: argparse.Namespace, backend: Backend | None = None, console=None, on_result=None) -> int:
    from rich.console import Console

    console = console or Console(stderr=True)
    try:
        res = sweep(args.suite, args.profile, seeds=args.seeds, methods=args.methods, mazes=args.mazes,
                    overrides=args.overrides, results_dir=args.results_dir, executor=args.executor, jobs=args.jobs,
                    threads=args.threads, ray_address=args.ray_address, retry_failed=args.retry_failed,
                    backend=backend, console=console, progress=not args.no_progress, on_result=on_result,
                    command=sweep_command(args), timeout_min=args.timeout_min, gpus_per_run=args.gpus_per_run,
                    slurm_partition=args.slurm_partition, report=not args.no_report)
    except UsageError as e:
        console.print(f"[red]error: {e}")
        return 2
    if res.interrupted:
        return 130
    return 1 if res.failed else 0


if __name__ == "__main__":  # pragma: no cover
    p = add_arguments(argparse.ArgumentParser(prog="bench sweep"))
    sys.exit(main(p.parse_args()))
