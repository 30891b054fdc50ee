"""The sweep's live display tells its cost: an ETA that ticks between runs (from the runner's estimate before the
first run finishes), each run's training step and phase (bench.core.progress, written by the one loop in the
worker, read by the display), and one line per finished run when the console is a log file."""
import io
import json
import re
import time
import types

import pytest
from rich.console import Console

from bench.core import loop, progress
from bench.core.records import read_record
from bench.suites import ui
from tests.test_loop import make


@pytest.fixture
def clock(monkeypatch):
    now = [1000.0]
    monkeypatch.setattr(time, "monotonic", lambda: now[0])
    monkeypatch.setattr(progress, "_last", [None, 0.0])
    return now


def rendered(sweep_ui) -> str:
    out = Console(file=io.StringIO(), width=200)
    out.print(sweep_ui._render())
    return out.file.getvalue()


def spec_at(tmp_path, key="qrl/umaze/seed0"):
    return types.SimpleNamespace(key=key, record_path=str(tmp_path / f"{key.replace('/', '-')}.json"))


def test_eta_before_the_first_run_is_the_estimate_ticking_down():
    assert ui.eta_text(0, 0, 6) == "after the first run"
    assert ui.eta_text(100, 0, 6, estimate_s=3600) == "0:58:20"
    assert ui.eta_text(160, 0, 6, estimate_s=3600) == "0:57:20"
    assert ui.eta_text(4000, 0, 6, estimate_s=3600) == "0:00:00"  # overdue: never negative


def test_eta_after_a_run_blends_the_pace_with_the_estimate_by_the_share_done_and_ticks():
    # two of six done at 600 s: pace projects 1800 s, the estimate 3000 s; a third of the weight on the pace
    assert ui.eta_text(600, 2, 6, estimate_s=3000, finished_at_s=600) == "0:33:20"  # 2600 - 600
    assert ui.eta_text(700, 2, 6, estimate_s=3000, finished_at_s=600) == "0:31:40"  # 100 s later, 100 s less
    assert ui.eta_text(700, 2, 6, finished_at_s=600) == "0:18:20"  # no estimate: the pace alone, ticking
    assert ui.eta_text(600, 2, 6) == "0:20:00"
    assert ui.eta_text(1500, 5, 6, estimate_s=100, finished_at_s=1500) == "0:00:17"  # 5/6 of 1800 + 1/6 of 100
    assert ui.eta_text(2000, 5, 6, estimate_s=100, finished_at_s=1500) == "0:00:00"  # late: never negative
    assert ui.eta_text(10, 3, 3, estimate_s=5000) == "0:00:00"


def test_the_display_recomputes_the_eta_on_every_render(clock):
    console = Console(file=io.StringIO(), width=200)
    with ui.SweepUI(4, console=console, estimate_s=1200) as sweep_ui:
        assert "ETA 0:20:00" in rendered(sweep_ui)
        clock[0] += 90
        assert "ETA 0:18:30" in rendered(sweep_ui)
        spec = types.SimpleNamespace(key="gcbc/umaze/seed0")
        sweep_ui.started(spec)
        clock[0] += 210  # the first run, 300 s in: pace 1200 s, estimate 1200 s
        sweep_ui.done(spec, {"status": "ok", "scores": {}, "wall_time_s": 300})
        assert "ETA 0:15:00" in rendered(sweep_ui)
        clock[0] += 60  # no run finishes: it ticks on
        assert "ETA 0:14:00" in rendered(sweep_ui)


def test_report_does_nothing_without_the_variable(tmp_path, monkeypatch, clock):
    monkeypatch.delenv(progress.ENV, raising=False)
    monkeypatch.chdir(tmp_path)
    progress.report(5, 5, "fit")
    assert list(tmp_path.iterdir()) == []


def test_report_writes_atomically_at_most_once_a_second_and_always_the_last_step(tmp_path, monkeypatch, clock):
    path = progress.path_for(tmp_path / "runs" / "quick-seed0.json")
    monkeypatch.setenv(progress.ENV, path)
    progress.report(1, 10, "fit")
    assert progress.read(path)["step"] == 1
    clock[0] += 0.5
    progress.report(2, 10, "fit")
    assert progress.read(path)["step"] == 1  # throttled
    clock[0] += 0.6
    progress.report(3, 10, "fit")
    state = progress.read(path)
    assert {k: state[k] for k in ("step", "total", "phase")} == {"step": 3, "total": 10, "phase": "fit"}
    assert abs(state["time"] - time.time()) < 60
    clock[0] += 0.1
    progress.report(10, 10, "fit")
    assert progress.read(path)["step"] == 10  # the last step, however soon
    progress.report(1, 4, "policy")
    assert progress.read(path)["phase"] == "policy"  # a new phase is written at once
    assert [p.name for p in (tmp_path / "runs").iterdir()] == ["quick-seed0.json.progress"]  # no temporary left


def test_progress_file_is_no_record_and_no_json_a_record_reader_walks(tmp_path, monkeypatch, clock):
    path = progress.path_for(tmp_path / "quick-seed0.json")
    monkeypatch.setenv(progress.ENV, path)
    progress.report(7, 9, None)
    assert read_record(path) is None and not path.endswith(".json") and list(tmp_path.rglob("*.json")) == []
    assert progress.read(tmp_path / "missing") is None
    (tmp_path / "bad").write_text("{\"step\": 3")
    (tmp_path / "list").write_text(json.dumps([1, 2]))
    assert progress.read(tmp_path / "bad") is None and progress.read(tmp_path / "list") is None


def test_a_failing_write_never_stops_the_run(tmp_path, monkeypatch, clock):
    (tmp_path / "file").write_text("")
    monkeypatch.setenv(progress.ENV, str(tmp_path / "file" / "below" / "x.progress"))
    progress.report(1, 1, None)  # its folder cannot be made: dropped, no error
    assert [p.name for p in tmp_path.iterdir()] == ["file"]


def test_the_loop_reports_its_step_and_phase(tmp_path, monkeypatch):
    monkeypatch.setattr(progress, "_last", [None, 0.0])
    path = progress.path_for(tmp_path / "quick-seed0.json")
    monkeypatch.setenv(progress.ENV, path)
    seen = {}
    agent, sample, _ = make()
    agent.on_step = lambda step: seen.setdefault(step, progress.read(path))
    loop.train(agent, sample, 30, label="t", log_every=10, phase="fit", quiet=True)
    assert seen[1] is None and seen[2]["step"] == 1 and seen[3]["step"] == 1  # written at once, then throttled
    assert {k: progress.read(path)[k] for k in ("step", "total", "phase")} == {"step": 30, "total": 30, "phase": "fit"}


def test_in_flight_rows_show_each_runs_step_and_phase_from_its_progress_file(tmp_path, monkeypatch, clock):
    reporting, silent = spec_at(tmp_path, "qrl/umaze/seed0"), spec_at(tmp_path, "crl/umaze/seed0")
    with ui.SweepUI(3, console=Console(file=io.StringIO(), width=200)) as sweep_ui:
        sweep_ui.started(reporting)
        sweep_ui.started(silent)
        assert re.search(r"qrl/umaze/seed0 +│ +0 +│ +│ +│", rendered(sweep_ui))  # no file yet: blank
        monkeypatch.setenv(progress.ENV, progress.path_for(reporting.record_path))
        progress.report(1200, 5000, "policy")
        clock[0] += 12
        text = rendered(sweep_ui)
        assert re.search(r"qrl/umaze/seed0 +│ +12 +│ +1,200 / 5,000 +│ +policy +│", text)
        assert re.search(r"crl/umaze/seed0 +│ +12 +│ +│ +│", text)
        progress.report(5000, 5000, None)
        assert re.search(r"qrl/umaze/seed0 +│ +12 +│ +5,000 / 5,000 +│ +train +│", rendered(sweep_ui))


def test_one_line_per_finished_run_on_a_log_file_and_no_live_frames():
    console = Console(file=io.StringIO(), width=200)  # not a terminal
    keys = ["gcbc/umaze/seed0", "qrl/umaze/seed0", "crl/large/seed1"]
    with ui.SweepUI(len(keys), console=console, estimate_s=100) as sweep_ui:
        for key in keys:
            sweep_ui.started(types.SimpleNamespace(key=key))
        time.sleep(0.6)  # rich's own refresh runs at least once
        for i, key in enumerate(keys):
            sweep_ui.done(types.SimpleNamespace(key=key), {"status": "ok", "scores": {"single_goal": 10.0 * i},
                                                           "wall_time_s": 12})
    text = console.file.getvalue()
    assert "\x1b" not in text
    for i, key in enumerate(keys, 1):
        assert len(re.findall(rf"^\[{i}/3\] {re.escape(key)} ok single_goal", text, flags=re.M)) == 1
    assert len(re.findall(r"^\[\d/3\] ", text, flags=re.M)) == 3
    assert text.count("ETA") == 1  # the final picture only, not a frame per refresh


def test_the_runner_names_each_runs_progress_file_and_removes_it_after(tmp_path):
    """``bench.suites.runner.execute`` points ``BENCH_PROGRESS_FILE`` beside the run's record while its job runs (the
    in-flight table reads it there) and removes the file and the variable afterwards."""
    import json
    import os

    from bench.core import progress as run_progress
    from bench.core import records
    from bench.suites import runner

    seen = {}

    def job(cfg, record_path):
        seen["env"] = os.environ.get(run_progress.ENV)
        run_progress.report(3, 3, "train")
        seen["file"] = run_progress.read(run_progress.path_for(record_path))
        record = {"schema": records.SCHEMA_VERSION, "status": "ok", "suite": "qrl_maze2d", "method": "gcbc",
                  "column": "umaze", "profile": "smoke", "seed": 0, "config": cfg, "metrics": {}, "curve": []}
        records.write_record(record_path, record)
        return record

    path = tmp_path / "runs" / "smoke-seed0.json"
    spec = runner.RunSpec(suite="qrl_maze2d", display="GCBC", method="gcbc", column="umaze", profile="smoke", seed=0,
                          protocols=["single_goal"], overrides=[], cfg={"threads": 1}, config_hash="h",
                          record_path=str(path), job=job)
    assert runner.execute(spec)["status"] == "ok"
    assert seen["env"] == run_progress.path_for(path) and seen["file"]["step"] == seen["file"]["total"] == 3
    assert run_progress.ENV not in os.environ and not os.path.exists(run_progress.path_for(path))
    assert json.loads(path.read_text())["runner"]["config_hash"] == "h"
