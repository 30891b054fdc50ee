"""Trained weights are kept as a verified artefact beside the record; `bench eval` re-scores them exactly."""
import json

import pytest
import torch

from bench.core.artifacts import ArtifactError
from bench.experiments import maze2d

OVERRIDES = ["train.steps=150", "eval.episodes=6", "train.eval_every=0"]


@pytest.fixture(scope="module")
def finished_run(umaze_name, tmp_path_factory):
    path = tmp_path_factory.mktemp("kept") / "gcbc.json"
    record = maze2d.run(maze2d.resolve("gcbc", "umaze", "smoke", 0, OVERRIDES), path, quiet=True)
    assert record["status"] == "ok"
    return path, record


def test_a_finished_run_keeps_its_weights_with_their_checksum(finished_run):
    path, record = finished_run
    kept = record["weights"]
    assert (path.parent / kept["file"]).is_file() and len(kept["sha256"]) == 64
    assert json.loads(path.read_text())["weights"] == kept
    assert not (path.parent / f"{path.stem}.work" / "checkpoint.pt").exists()


def test_eval_of_a_kept_run_reproduces_the_record_exactly(finished_run):
    path, record = finished_run
    assert maze2d.rescore(path) == record["metrics"]
    other = maze2d.rescore(path, protocols=["multi_goal"], episodes=3, seed=7)
    assert list(other) == ["multi_goal"] and other["multi_goal"]["episodes"] == 3


def test_cli_eval_says_the_record_is_reproduced(finished_run, capsys):
    from bench.cli import main

    path, _ = finished_run
    assert main(["eval", "--record", str(path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["equals_record"] and all(out["equals_record"].values())


def test_tampered_or_mismatched_weights_are_refused_naming_the_run(finished_run, tmp_path):
    path, record = finished_run
    copy = tmp_path / path.name
    copy.write_text(path.read_text())
    weights = (path.parent / record["weights"]["file"]).read_bytes()
    middle = len(weights) // 2  # one flipped byte inside the archive
    (tmp_path / record["weights"]["file"]).write_bytes(weights[:middle] + bytes([weights[middle] ^ 0xFF]) +
                                                      weights[middle + 1:])
    with pytest.raises(ArtifactError, match=r"weights of run gcbc/umaze/smoke-seed0 .*does not match.*python -m bench"):
        maze2d.load_agent(copy)
    (tmp_path / record["weights"]["file"]).write_bytes(weights)
    maze2d.load_agent(copy)  # intact again: accepted
    changed = json.loads(copy.read_text())
    changed["config"]["train"]["steps"] = 151  # a record of another config than the weights
    copy.write_text(json.dumps(changed))
    with pytest.raises(ArtifactError, match="trained with another config"):
        maze2d.load_agent(copy)
    changed.pop("weights")
    copy.write_text(json.dumps(changed))
    with pytest.raises(ArtifactError, match="kept no weights"):
        maze2d.load_agent(copy)


def test_loaded_agent_has_the_trained_parameters(finished_run):
    path, record = finished_run
    agent, _ = maze2d.load_agent(path)
    state = torch.load(path.parent / record["weights"]["file"], weights_only=False)["loss_module"]
    for key, value in agent.loss_module.state_dict().items():
        assert torch.equal(value, state[key]), key


def test_a_finished_run_draws_its_episodes_and_bench_rollouts_redraws_them(finished_run, tmp_path):
    from bench.cli import main

    path, record = finished_run
    picture = path.parent / record["pictures"]["rollouts"]
    assert picture.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = tmp_path / "again.png"
    assert main(["rollouts", "--record", str(path), "--episodes", "2", "--out", str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 5_000


def test_paths_are_the_first_episodes_of_the_evaluation(finished_run):
    from bench.tasks.maze2d import evaluate
    from bench.tasks.maze2d.mazes import get_maze

    path, record = finished_run
    agent, _ = maze2d.load_agent(path)
    cfg = record["config"]
    drawn = evaluate.paths(agent.policy, get_maze("umaze"), "single_goal", 3, seed=cfg["eval"]["seed"])
    assert drawn["paths"].shape == (3, 301, 2) and drawn["goals"].shape == (3, 2)
    assert drawn["returns"].tolist() == record["metrics"]["single_goal"]["episode_returns"][:3]


def test_bench_eval_set_changes_how_a_kept_policy_acts_and_refuses_training_keys(finished_run, umaze_name, tmp_path):
    path = tmp_path / "msg.json"
    record = maze2d.run(maze2d.resolve("msg", "umaze", "smoke", 0, OVERRIDES), path, quiet=True)
    assert record["status"] == "ok" and record["config"]["model"]["eval_action"] == "sample"
    agent, _ = maze2d.load_agent(path, overrides=["model.eval_action=mode"])
    assert type(agent.policy).__name__ == "ProbabilisticActor"  # tanh(loc) under the evaluation's exploration type
    mode = maze2d.rescore(path, overrides=["model.eval_action=mode"])
    assert mode == maze2d.rescore(path, overrides=["model.eval_action=mode"])
    assert maze2d.rescore(path) == record["metrics"]
    with pytest.raises(ValueError, match="--set model.num_critics: not an evaluation-time key of msg .* valid: "
                                         "model.eval_action"):
        maze2d.rescore(path, overrides=["model.num_critics=2"])
    with pytest.raises(ValueError, match="valid: none for this method"):
        maze2d.rescore(finished_run[0], overrides=["model.hidden=[8]"])


def test_a_record_says_where_its_wall_time_went(finished_run):
    _, record = finished_run
    timing = record["timing"]
    phases = {"setup_s", "train_s", "eval_s", "weights_s", "pictures_s"}
    assert phases | {"sample_s"} <= set(timing) <= phases | {"sample_s", "curve_eval_s"}  # curve_eval_s: if it evaluates
    assert all(v >= 0 for v in timing.values()) and timing["train_s"] > 0 and timing["eval_s"] > 0
    assert timing["train_s"] >= timing["sample_s"] + timing.get("curve_eval_s", 0.0)  # its sub-phases
    phases = sum(v for k, v in timing.items() if k not in ("sample_s", "curve_eval_s"))
    assert phases == pytest.approx(record["wall_time_s"], rel=0.1, abs=0.5)
