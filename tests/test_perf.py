"""`bench perf` report writing: `--only` re-measures some groups and keeps the others, each labelled with its run."""
from __future__ import annotations

import json
import types
from argparse import Namespace

import pytest

import bench.perf as perf


def _fake_groups(monkeypatch, values: dict[str, float], peak: float) -> None:
    modules = {name: types.SimpleNamespace(run=lambda quick, v=v, n=name: [{"name": n, "median_ms": v}])
               for name, v in values.items()}
    monkeypatch.setattr(perf, "GROUPS", {name: name for name in ("alpha", "beta")})
    monkeypatch.setattr(perf.importlib, "import_module", lambda name: modules[name])
    monkeypatch.setattr(perf, "gemm_peak_gflops", lambda: peak)


def test_only_updates_the_chosen_groups_and_keeps_the_rest(monkeypatch, tmp_path):
    out = tmp_path / "perf.md"
    _fake_groups(monkeypatch, {"alpha": 1.0, "beta": 2.0}, peak=100.0)
    perf.main(Namespace(only=None, full=False, out=str(out)))
    _fake_groups(monkeypatch, {"alpha": 5.0, "beta": 9.0}, peak=80.0)
    perf.main(Namespace(only=["beta"], full=False, out=str(out)))
    data = json.loads(out.with_suffix(".json").read_text())
    assert data["groups"]["alpha"][0]["median_ms"] == 1.0  # kept from the first run
    assert data["groups"]["beta"][0]["median_ms"] == 9.0  # re-measured
    assert data["meta"]["alpha"]["gemm_peak_gflops"] == 100.0 and data["meta"]["beta"]["gemm_peak_gflops"] == 80.0
    text = out.read_text()
    assert "## alpha" in text and "## beta" in text and "--only beta" in text
    assert "**100 GFLOP/s**" in text and "**80 GFLOP/s**" in text
    perf.main(Namespace(only=None, full=False, out=str(out)))  # a full run replaces everything
    data = json.loads(out.with_suffix(".json").read_text())
    assert data["groups"]["beta"][0]["median_ms"] == 9.0 and data["meta"]["alpha"]["gemm_peak_gflops"] == 80.0


def test_unknown_group_is_an_error_naming_the_valid_ones(tmp_path):
    with pytest.raises(ValueError, match="unknown perf group.*valid: foundation, qrl, crl_msg, vip"):
        perf.main(Namespace(only=["gpu"], full=False, out=str(tmp_path / "p.md")))


def test_threads_are_pinned_and_checked(monkeypatch, tmp_path):
    import torch

    _fake_groups(monkeypatch, {"alpha": 1.0, "beta": 2.0}, peak=100.0)
    before = torch.get_num_threads()
    try:
        perf.main(Namespace(only=None, full=False, out=str(tmp_path / "p.md"), threads=1))
        assert torch.get_num_threads() == 1 and "(1 torch threads)" in (tmp_path / "p.md").read_text()
    finally:
        torch.set_num_threads(before)
    with pytest.raises(ValueError, match="--threads must be >= 1"):
        perf.main(Namespace(only=None, full=False, out=str(tmp_path / "p.md"), threads=0))


@pytest.mark.parametrize("algo, batch", [("gcbc", 512), ("diffuser", 16)])
def test_the_floor_group_splits_an_update_into_gemm_and_the_rest(monkeypatch, algo, batch):
    from bench.perf import floor

    monkeypatch.setattr(floor, "METHODS", (algo,))
    (row,) = floor.rows(quick=True, peak=100.0)
    assert row["name"] == f"{algo} update (quick)" and row["gflop"] > 0 and row["batch"] == batch
    assert row["bound_ms"] == pytest.approx(row["gflop"] / 100.0 * 1e3)
    assert row["x_bound"] == pytest.approx(row["median_ms"] / row["bound_ms"])
    assert 0 < row["gemm_share"] <= 1 and row["gemm_ms"] + row["other_ms"] == pytest.approx(row["median_ms"])
    assert "aten::" in row["top_other_ops"]


@pytest.mark.slow  # a cold torch.compile: 20 s
def test_the_compiled_group_times_eager_fused_and_compiled_forms_of_one_update(monkeypatch):
    from bench.perf import compiled, floor

    monkeypatch.setattr(floor, "METHODS", ("gcbc",))
    (row,) = compiled.rows(quick=True)
    assert row["name"] == "gcbc update (quick)" and row["first_step_s"] > 0
    for form in ("fused_adam", "compiled"):
        assert row[f"speedup_{form}"] == pytest.approx(row["eager_ms"] / row[f"{form}_ms"])
    assert row["graph_breaks"] == 0 and row["first_break"] == ""  # GCBC's loss traces as one graph
