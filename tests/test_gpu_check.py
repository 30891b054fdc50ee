"""The prepared device check in its dry mode (``--device cpu``): every case builds at the paper widths, updates, is
compared across "devices" and written to a report; bad flags are one line."""
from __future__ import annotations

import json

from bench.perf import gpu_check


def test_dry_mode_runs_every_case_and_writes_the_report(tmp_path):
    out = tmp_path / "perf-cpu.md"
    cases = ["gcbc", "qrl", "msg", "mc_crl_quasimetric"]  # deterministic and stochastic losses (the image
    # methods' paper networks are built and updated in tests/test_paper_shapes.py; here they would cost 15 s)
    code = gpu_check.main(["--device", "cpu", "--max-batch", "8", "--reps", "1", "--out", str(out),
                           *[f"--only={c}" for c in cases]])
    data = json.loads(out.with_suffix(".json").read_text())
    assert code == 0, [r for r in data["compare"] if r["verdict"].startswith("FAIL")]
    names = {r["name"] for r in data["updates"]}
    assert names == {"gcbc update", "qrl update", "msg update", "mc_crl_quasimetric update"}
    assert all(r["gflop_per_step"] > 0 and r["median_ms"] > 0 for r in data["updates"])
    # CPU against CPU: a deterministic loss agrees exactly, a stochastic one is recognised as such
    assert all(r["max_rel_diff"] == 0 or r["stochastic"] for r in data["compare"])
    assert {r["name"] for r in data["compare"] if not r["stochastic"]}, "no deterministic loss was compared"
    text = out.read_text()
    assert "larger than 8 are capped" in text and "## updates" in text and "## compare" in text


def test_every_method_of_every_table_has_a_case():
    from bench.experiments import value_recovery

    from algos import registry

    names = [name for name, _ in gpu_check.all_cases("cpu", 8, None)]
    assert names == [*gpu_check.MAZE_METHODS, *registry.of_suite(value_recovery.SUITE), "nav", "vip"]


def test_a_case_that_raises_is_reported_and_the_check_goes_on(tmp_path, monkeypatch):
    def broken(algo, device, max_batch):
        if algo == "qrl":
            raise RuntimeError("a CUDA-only failure")
        return real(algo, device, max_batch)

    real = gpu_check.maze_case
    monkeypatch.setattr(gpu_check, "maze_case", broken)
    out = tmp_path / "perf.md"
    assert gpu_check.main(["--device", "cpu", "--max-batch", "8", "--reps", "1", "--out", str(out), "--only=qrl",
                           "--only=gcbc"]) == 1
    data = json.loads(out.with_suffix(".json").read_text())
    assert [r["name"] for r in data["updates"]] == ["gcbc update"]
    assert data["errors"] == [{"name": "qrl", "error": "RuntimeError: a CUDA-only failure"}]


def test_bad_flags_are_one_line(capsys):
    assert gpu_check.main(["--device", "tpu"]) == 2
    assert "--device tpu: valid: cuda" in capsys.readouterr().err
    assert gpu_check.main(["--device", "cpu", "--reps", "0"]) == 2
