"""The VIP-table pipeline: Fetch demo sets + pre-training corpus (bench/tasks/fetch/data.py), one run
(bench/experiments/vip.py), and their artefacts: tampered, killed and unbuilt sets, the verified encoder cache."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from bench.core import artifacts
from bench.core.artifacts import ArtifactError
from bench.core.records import read_record
from bench.experiments import vip as vip_train
from bench.tasks.fetch import data as vip_data
from tests.conftest import VIP_SMOKE_TASKS

torch.set_num_threads(1)

SMOKE_TASKS = VIP_SMOKE_TASKS


def _checksums(root, tasks=SMOKE_TASKS) -> dict:
    out = {}
    for task in tasks:
        out[task] = json.loads(vip_data.manifest_path(vip_data.demo_name(task, "smoke"), root).read_text())["sha256"]
    out["corpus"] = json.loads(vip_data.manifest_path(vip_data.corpus_name("smoke"), root).read_text())["sha256"]
    return out


@pytest.fixture(scope="module")
def smoke_root(vip_smoke_root):
    return vip_smoke_root


# ------------------------------------------------------------------------------------------------- data
def test_smoke_build_is_deterministic(smoke_root, tmp_path):
    vip_data.build_all("smoke", seed=0, root=tmp_path, tasks=("reach",), quiet=True)  # reach + corpus: seconds
    first, second = _checksums(smoke_root, ("reach",)), _checksums(tmp_path, ("reach",))
    assert first == second
    assert set(first["reach"]) == set(vip_data.ARRAY_KEYS_DEMOS)
    assert set(first["corpus"]) == set(vip_data.ARRAY_KEYS_CORPUS)
    # and the stored frames are real renders, not blank: frames vary over time within an episode
    demos, _ = vip_data.load_demos("reach", "smoke", root=smoke_root)
    assert demos["frames"].dtype == torch.uint8 and demos["frames"].shape[1:] == (51, 3, 64, 64)
    assert (demos["frames"][:, 0].float() - demos["frames"][:, -1].float()).abs().mean() > 0.5


def test_tampered_or_missing_data_is_refused(smoke_root, tmp_path):
    name = vip_data.demo_name("reach", "smoke")
    shutil.copytree(smoke_root / "vip", tmp_path / "vip")
    shutil.copytree(smoke_root / "manifests", tmp_path / "manifests")
    vip_data.load_demos("reach", "smoke", root=tmp_path)  # the intact copy loads
    frames_file = next(p for p in (tmp_path / "vip" / name).rglob("frames*") if p.is_file())
    raw = bytearray(frames_file.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    frames_file.write_bytes(bytes(raw))
    with pytest.raises(ArtifactError, match=r"frames.*sha256.*python -m bench.tasks.fetch.data build --what demos "
                                            r"--tasks reach --profile smoke --seed 0"):
        vip_data.load_demos("reach", "smoke", root=tmp_path)
    with pytest.raises(ArtifactError, match="not built.*python -m bench.tasks.fetch.data build --what corpus"):
        vip_data.load_corpus("smoke", seed=3, root=tmp_path)
    corpus_file = next(p for p in (tmp_path / "vip" / vip_data.corpus_name("smoke")).rglob("frames*") if p.is_file())
    _flip(corpus_file)
    with pytest.raises(ArtifactError, match=r"array 'frames'.*does not match its manifest.*python -m "
                                            r"bench.tasks.fetch.data build --what corpus --profile smoke --seed 0"):
        vip_data.load_corpus("smoke", root=tmp_path)


def _flip(path) -> None:
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))


def _copy(smoke_root, root):
    shutil.copytree(smoke_root / "vip", root / "vip", ignore=shutil.ignore_patterns("encoders"))
    shutil.copytree(smoke_root / "manifests", root / "manifests")


def test_killed_or_unbuilt_sets_are_rebuilt_by_ensure(smoke_root, tmp_path, capsys, monkeypatch):
    """A set whose build was killed before its manifest (data, no manifest), one whose committed manifest is there
    without its data (a fresh clone), and one whose publish was interrupted are not "built"; ensure rebuilds exactly
    those, saying so, and they equal a clean build. (SIGKILL at random write steps: tests/test_artifacts.py.)"""
    _copy(smoke_root, tmp_path)
    reach, corpus = vip_data.demo_name("reach", "smoke"), vip_data.corpus_name("smoke")
    vip_data.manifest_path(reach, tmp_path).unlink()
    shutil.rmtree(vip_data.data_dir(corpus, tmp_path))
    assert vip_data.state(reach, tmp_path) == vip_data.state(corpus, tmp_path) == "incomplete"
    with pytest.raises(ArtifactError, match=r"incomplete.*build it with: python -m bench.tasks.fetch.data build "
                                            r"--what demos --tasks reach"):
        vip_data.load_demos("reach", "smoke", root=tmp_path)
    slide_files = {p: p.stat().st_mtime_ns for p in vip_data.data_dir(vip_data.demo_name("slide", "smoke"),
                                                                          tmp_path).rglob("*")}
    vip_data.ensure("smoke", root=tmp_path, tasks=SMOKE_TASKS)
    err = capsys.readouterr().err
    assert f"{reach} is incomplete" in err and f"{corpus} is not built here" in err and "slide" not in err
    assert {p: p.stat().st_mtime_ns for p in slide_files} == slide_files  # a built set is left alone
    assert _checksums(tmp_path) == _checksums(smoke_root)
    for task in SMOKE_TASKS:
        assert (vip_data.load_demos(task, "smoke", root=tmp_path)[0] ==
                vip_data.load_demos(task, "smoke", root=smoke_root)[0]).all()
    # a rebuild stopped between the old manifest's removal and the new data's install
    monkeypatch.setattr(artifacts, "install", lambda src, dst: (_ for _ in ()).throw(KeyboardInterrupt()))
    with pytest.raises(KeyboardInterrupt):
        vip_data.build_demos("reach", "smoke", root=tmp_path, quiet=True)
    monkeypatch.undo()
    assert vip_data.state(reach, tmp_path) == "incomplete"
    assert not [p for p in (tmp_path / "vip").iterdir() if p.name.startswith(".")]  # its scratch is gone
    vip_data.ensure("smoke", root=tmp_path, tasks=("reach",))
    assert vip_data.state(reach, tmp_path) == "built" and _checksums(tmp_path) == _checksums(smoke_root)


def test_tampered_cached_encoder_is_discarded_and_retrained(smoke_root, tmp_path, capsys):
    """The encoder cache is verified before unpickling; a damaged or half-written entry is a cache miss (one warning
    line, trained again, the same weights), not an error: it is rebuilt from its key alone."""
    cfg = vip_train.resolve("vip_rwr", "reach", "smoke", 0, [f"data.root={smoke_root}", f"cache.dir={tmp_path}",
                                                             "repr.steps=5", "repr.batch_size=4"])
    torch.manual_seed(0)  # pretrain builds its encoder before it seeds (as a fresh run's process would be)
    first, info, _ = vip_train.pretrain(cfg)
    path = Path(info["path"])
    sidecar = path.with_suffix(".json")
    assert not info["cached"] and json.loads(sidecar.read_text())["sha256"] == artifacts.sha256_file(path)
    assert vip_train.pretrain(cfg)[1]["cached"]
    capsys.readouterr()
    _flip(path)
    torch.manual_seed(0)
    again, info, _ = vip_train.pretrain(cfg)
    err = capsys.readouterr().err
    assert not info["cached"] and "does not match its manifest" in err and "training it again" in err
    assert len(err.strip().splitlines()) == 1
    assert all(torch.equal(a, b) for a, b in zip(first.state_dict().values(), again.state_dict().values()))
    assert json.loads(sidecar.read_text())["sha256"] == artifacts.sha256_file(path)
    sidecar.unlink()  # a cache written but killed before its manifest
    assert not vip_train.pretrain(cfg)[1]["cached"] and "incomplete" in capsys.readouterr().err
    assert vip_train.pretrain(cfg)[1]["cached"]


def test_corpus_is_disjoint_from_demos(smoke_root, tmp_path):
    corpus, manifest = vip_data.load_corpus("smoke", root=smoke_root)
    assert set(corpus.keys()) == set(vip_data.ARRAY_KEYS_CORPUS)  # action-free: no actions / proprio / success
    corpus_eps = set(zip(corpus["task_id"].tolist(), corpus["episode_seed"].tolist()))
    assert len(corpus_eps) == corpus.batch_size[0]  # every corpus episode distinct
    assert set(corpus["task_id"].tolist()) == set(range(len(vip_data.TASK_NAMES)))  # all four tasks
    for task in SMOKE_TASKS:
        demos, _ = vip_data.load_demos(task, "smoke", root=smoke_root)
        demo_eps = set(zip(demos["task_id"].tolist(), demos["episode_seed"].tolist()))
        assert not demo_eps & corpus_eps
        # no corpus frame equals a demo frame (different episodes, not a copy)
        demo_first = {bytes(f.numpy()) for f in demos["frames"][:, 1]}
        assert not demo_first & {bytes(f.numpy()) for f in corpus["frames"][:, 1]}
    # the loader's own check fires when a demo set claims a corpus episode
    shutil.copytree(smoke_root / "vip", tmp_path / "vip")
    shutil.copytree(smoke_root / "manifests", tmp_path / "manifests")
    path = vip_data.manifest_path(vip_data.demo_name("reach", "smoke"), tmp_path)
    m = json.loads(path.read_text())
    m["episode_seeds"]["success"].append(int(corpus["episode_seed"][0]))
    path.write_text(json.dumps(m))
    with pytest.raises(ArtifactError, match="disjoint"):
        vip_data.load_corpus("smoke", root=tmp_path)


def _check_recipe_counts(tasks):
    assert vip_data.RECIPES["quick"]["demos"] == vip_data.RECIPES["paper"]["demos"]
    for task in tasks:
        chosen = vip_data.screen_demo_seeds(task, "quick")
        n = {k: len(v) for k, v in chosen.items()}
        if task == vip_data.FAILURE_TASK:
            assert n == {"success": 10, "natural_failure": 10, "decoy_failure": 10}
        else:
            assert n == {"success": 20, "natural_failure": 0, "decoy_failure": 0}
        seeds = [s for v in chosen.values() for s in v]
        assert len(set(seeds)) == len(seeds)
        lo = vip_data.seed_block(task, 0, vip_data.DEMO_SEED_OFFSET)
        assert all(lo <= s < lo + vip_data.CORPUS_SEED_OFFSET for s in seeds)


def test_demo_counts_of_the_recipe():
    """The quick / paper recipe: 20 successful demos (Reach); Slide 10 successes + 20 failures (screening only)."""
    _check_recipe_counts(("reach", "slide"))


@pytest.mark.slow
def test_demo_counts_of_the_recipe_all_tasks():
    _check_recipe_counts(vip_data.TASK_NAMES)


def test_smoke_demo_sets_match_their_counts_and_flags(smoke_root):
    for task in SMOKE_TASKS:
        demos, manifest = vip_data.load_demos(task, "smoke", root=smoke_root)
        counts = vip_data.demo_counts(task, "smoke")
        assert manifest["counts"] == counts
        kinds = demos["kind"].tolist()
        assert {k: kinds.count(i) for i, k in enumerate(vip_data.DEMO_KINDS)} == counts
        success = demos["success"]
        assert success.tolist() == [k == 0 for k in kinds]  # successes succeed, failures fail
        assert demos["action"].shape[1:] == (50, 4) and demos["proprio"].shape[1:] == (51, 10)
        assert bool((demos["action"].abs() <= 1).all())


# ------------------------------------------------------------------------------------------------- config
def test_resolve_methods_taus_and_errors():
    assert vip_train.resolve("vip_rwr", "reach", "smoke")["policy"]["tau"] == pytest.approx(0.1)
    assert vip_train.resolve("vip_rwr", "slide", "smoke")["policy"]["tau"] == pytest.approx(1.0)
    assert vip_train.resolve("r3m_rwr", "slide", "quick")["policy"]["tau"] == pytest.approx(1.0)
    assert vip_train.resolve("vip_bc", "slide", "smoke")["policy"]["tau"] == 0.0
    assert vip_train.resolve("indomain_vip_rwr", "push", "smoke")["repr"]["source"] == "demos"
    assert vip_train.resolve("scratch_bc", "push", "smoke")["repr"]["kind"] == "none"
    assert vip_train.resolve("r3m_bc", "push", "paper")["repr"]["l1_weight"] == pytest.approx(1e-5)
    cfg = vip_train.resolve("vip_rwr", "reach", "quick", 2, ["repr.steps=7", "policy.hidden=[64,64]"])
    assert cfg["repr"]["steps"] == 7 and cfg["policy"]["hidden"] == [64, 64] and cfg["seed"] == 2
    with pytest.raises(ValueError, match="unknown method 'vip_rl' of suite vip_offline_rl.*vip_rwr.*scratch_bc"):
        vip_train.resolve("vip_rl", "reach", "smoke")
    with pytest.raises(ValueError, match="unknown Fetch task 'drawer'.*reach.*slide"):
        vip_train.resolve("vip_rwr", "drawer", "smoke")
    with pytest.raises(ValueError, match="unknown profile"):
        vip_train.resolve("vip_rwr", "reach", "huge")
    with pytest.raises(KeyError, match="'stepz' is not in repr; valid: .*steps"):
        vip_train.resolve("vip_rwr", "reach", "smoke", 0, ["repr.stepz=3"])


# ------------------------------------------------------------------------------------------------- runs
def test_policy_fit_reduces_the_bc_loss(smoke_root):
    demos, _ = vip_data.load_demos("slide", "smoke", root=smoke_root)
    cfg = vip_train.resolve("vip_rwr", "slide", "smoke", 0, ["policy.steps=300", "policy.log_every=50"])
    encoder = vip_train.vip_mod.ConvEncoder(32)
    _, curve, info = vip_train.train_policy(cfg, demos, encoder, torch.Generator().manual_seed(0))
    assert curve[-1]["loss_rwr"] < 0.6 * curve[0]["loss_rwr"]
    assert curve[0]["weight_max"] > 1.0  # τ = 1 on the failure task: weights actually vary
    assert "reward_mean_failure" in info


def test_smoke_end_to_end_run_writes_a_valid_record(smoke_root, tmp_path):
    common = [f"data.root={smoke_root}", f"cache.dir={tmp_path / 'enc'}", "repr.steps=20", "policy.steps=20"]
    cfg = vip_train.resolve("vip_rwr", "reach", "smoke", 0, common)
    path = tmp_path / "runs" / "vip_rwr.json"
    record = vip_train.run(cfg, path)
    on_disk = read_record(path)
    assert on_disk is not None and on_disk["status"] == "ok" and on_disk == json.loads(json.dumps(record))
    m = on_disk["metrics"]
    goal = m["fixed_goal"]
    assert goal["episodes"] == 2 and len(goal["episode_success"]) == 2
    assert 0.0 <= goal["success"] <= 100.0 and goal["success"] == pytest.approx(100.0 * np.mean(goal["episode_success"]))
    assert goal["success_se"] >= 0.0 and m["repr"]["cached"] is False
    assert (on_disk["suite"], on_disk["method"], on_disk["column"]) == ("vip_offline_rl", "vip_rwr", "reach")
    assert {"data_s", "repr_s", "policy_s", "eval_s"} <= set(on_disk["timing"])
    assert {p["phase"] for p in on_disk["curve"]} == {"repr", "policy"}
    assert all(np.isfinite(p["loss_vip"]) for p in on_disk["curve"] if p["phase"] == "repr")
    assert on_disk["config"]["method"] == "vip_rwr" and on_disk["wall_time_s"] > 0
    assert vip_data.corpus_name("smoke") in on_disk["data"] and "torch" in on_disk["versions"]
    # a second policy method on the same corpus reuses the cached encoder; Scratch-BC trains none
    bc = vip_train.run(vip_train.resolve("vip_bc", "reach", "smoke", 0, common), tmp_path / "runs" / "vip_bc.json")
    assert bc["metrics"]["repr"]["cached"] is True and bc["metrics"]["repr"]["path"] == m["repr"]["path"]
    scratch = vip_train.run(vip_train.resolve("scratch_bc", "reach", "smoke", 0, common),
                            tmp_path / "runs" / "scratch.json")
    assert scratch["status"] == "ok" and not any(p["phase"] == "repr" for p in scratch["curve"])


def test_run_without_data_writes_a_failed_record(tmp_path):
    cfg = vip_train.resolve("vip_rwr", "push", "smoke", 0, [f"data.root={tmp_path / 'none'}"])
    returned = vip_train.run(cfg, tmp_path / "r.json")
    record = read_record(tmp_path / "r.json")
    assert record == json.loads(json.dumps(returned, default=str))  # the job returns what it wrote (the runner stamps it)
    assert record["status"] == "failed" and record["failure"]["phase"] == "data"
    assert "ArtifactError" in record["failure"]["reason"]
    assert "python -m bench.tasks.fetch.data build" in record["failure"]["reason"]


@pytest.mark.slow
def test_quick_slide_demo_set_has_10_successes_and_20_failures(tmp_path):
    manifest = vip_data.build_demos("slide", "quick", root=tmp_path, quiet=True)
    demos, _ = vip_data.load_demos("slide", "quick", root=tmp_path)
    assert manifest["episodes"] == 30 and int(demos["success"].sum()) == 10
