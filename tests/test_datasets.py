"""Datasets: determinism, statistics of the recipe, loader fidelity against the Minari file, manifest checks."""
import json

import h5py
import numpy as np
import pytest
import torch

from bench.core.artifacts import ArtifactError
from bench.tasks.maze2d import datasets
from bench.tasks.maze2d.mazes import SUCCESS_RADIUS, get_maze


def test_same_seed_same_bytes_other_seed_other_data(tmp_path):
    a = datasets.build(get_maze("medium"), 4000, seed=3, root=tmp_path / "a", reference_episodes=4, quiet=True)
    b = datasets.build(get_maze("medium"), 4000, seed=3, root=tmp_path / "b", reference_episodes=4, quiet=True)
    c = datasets.build(get_maze("medium"), 4000, seed=4, root=tmp_path / "c", reference_episodes=4, quiet=True)
    assert a["file_sha256"] == b["file_sha256"] and a["flat_sha256"] == b["flat_sha256"]
    name = datasets.dataset_name("medium", 4000, 3)
    files = [p / "gcrl" / f"{name}-v0" / "data" / "main_data.hdf5" for p in (tmp_path / "a", tmp_path / "b")]
    assert files[0].read_bytes() == files[1].read_bytes()
    assert c["flat_sha256"] != a["flat_sha256"]


@pytest.mark.parametrize("maze_name", ["umaze", "large"])
def test_the_stream_is_what_gymnasium_robotics_own_step_gives_for_its_actions(maze_name):
    """generate_stream steps MuJoCo directly (envs.point_maze_step) and moves the goal itself; replayed through the
    env's own ``step`` (which moves the goal on success), its actions give the same observations, goals and
    successes bit for bit."""
    from bench.tasks.maze2d.envs import make_env

    maze, size, seed = get_maze(maze_name), 6000, 5
    stream = datasets.generate_stream(maze, size, seed)
    assert stream["reached"].sum() >= 5  # the goal moved on success several times
    env = make_env(maze, continuing_task=True, reset_target=True).unwrapped
    np.testing.assert_array_equal(env.reset(seed=seed)[0]["observation"], stream["observations"][0])
    for t in range(size):
        np.testing.assert_array_equal(env.goal, stream["goals"][t])
        observation, _, _, _, info = env.step(stream["actions"][t])
        np.testing.assert_array_equal(observation["observation"], stream["observations"][t + 1])
        assert info["success"] == stream["reached"][t]
        if stream["ends"][t] and not stream["reached"][t] and t < size - 1:  # the recipe's time-out: a new goal
            env.goal = env.add_xy_position_noise(env.generate_target_goal())
            env.update_target_site_pos()


def test_recipe_statistics(umaze_data, umaze_name, datasets_root):
    data, maze = umaze_data, get_maze("umaze")
    manifest = datasets.read_manifest(umaze_name, datasets_root)
    n = data.shape[0]
    assert n == manifest["size"] == 30_000
    action = data["action"]
    assert action.abs().max() <= 1.0
    # N(0, 0.5) noise on a controller output in [-1, 1], clipped: a sizeable share of actions sits on the bounds.
    assert 0.05 < (action.abs() == 1.0).float().mean() < 0.6
    velocity = data["observation"][:, 2:]
    # the env clips qvel to ±5 before each physics step, so one step can overshoot a little (measured max 5.23)
    assert 4.0 < velocity.abs().max() <= 5.5
    cells = maze.cells_of(data["observation"][:, :2].numpy())
    assert all(maze.grid[i][j] == 0 for i, j in {tuple(c) for c in cells})  # never inside a wall
    # Episodes: contiguous stream, split exactly at goal changes (reached, or the horizon ran out).
    done = data["next", "done"].squeeze(-1)
    ends = torch.nonzero(done).squeeze(-1)
    assert int(done.sum()) == manifest["episodes"] == int(data["episode"].max()) + 1
    assert torch.equal(data["next", "observation"][:-1], data["observation"][1:])
    lengths = torch.diff(torch.cat([torch.tensor([-1]), ends]))
    assert lengths.max() <= maze.horizon
    goal = data["desired_goal"]
    for start, end in zip(torch.cat([torch.tensor([0]), ends[:-1] + 1]).tolist(), ends.tolist()):
        assert torch.all(goal[start:end + 1] == goal[start])
    final_xy, final_goal = data["next", "observation"][ends, :2], goal[ends]
    reached = torch.linalg.vector_norm(final_xy - final_goal, dim=-1) <= SUCCESS_RADIUS
    assert int(reached.sum()) == manifest["goals_reached"]
    assert torch.all(reached | (lengths == maze.horizon) | (ends == n - 1))
    assert reached.float().mean() > 0.9  # the noisy controller still reaches almost every goal
    assert torch.all(data["step"][ends] == lengths - 1)
    assert torch.all(data["episode_end"] == ends[data["episode"]])


def test_loader_matches_the_minari_file(umaze_data, umaze_name, datasets_root):
    """Values on the training path equal what the HDF5 file stores (read here with h5py, not through our loader)."""
    path = datasets_root / "gcrl" / f"{umaze_name}-v0" / "data" / "main_data.hdf5"
    with h5py.File(path, "r") as handle:
        names = sorted(handle.keys(), key=lambda k: int(k.split("_")[1]))
        obs = [handle[k]["observations"]["observation"][()] for k in names]
        actions = np.concatenate([handle[k]["actions"][()] for k in names])
    np.testing.assert_array_equal(umaze_data["action"].numpy(), actions.astype(np.float32))
    np.testing.assert_array_equal(umaze_data["observation"].numpy(),
                                  np.concatenate([o[:-1] for o in obs]).astype(np.float32))
    np.testing.assert_array_equal(umaze_data["next", "observation"].numpy(),
                                  np.concatenate([o[1:] for o in obs]).astype(np.float32))
    assert not torch.all(umaze_data["observation"] == 0)


def test_minari_can_load_it(umaze_name, datasets_root, monkeypatch):
    import minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(datasets_root))
    dataset = minari.load_dataset(datasets.minari_id(umaze_name))
    assert dataset.total_steps == 30_000
    meta = dataset.storage.metadata
    manifest = datasets.read_manifest(umaze_name, datasets_root)["reference_scores"]["local"]
    assert meta["ref_min_score"] == pytest.approx(manifest["min"]) and meta["ref_max_score"] == pytest.approx(manifest["max"])
    episode = next(dataset.iterate_episodes())
    assert episode.observations["observation"].shape[1] == 4 and episode.actions.shape[1] == 2


def test_cache_reload_equals_first_load(umaze_data, umaze_name, datasets_root):
    again = datasets.load(umaze_name, root=datasets_root)
    assert (again == umaze_data).all()


def test_corrupt_file_is_refused(tmp_path):
    datasets.build(get_maze("umaze"), 2000, seed=0, root=tmp_path, reference_episodes=2, quiet=True)
    name = datasets.dataset_name("umaze", 2000, 0)
    path = tmp_path / "gcrl" / f"{name}-v0" / "data" / "main_data.hdf5"
    (tmp_path / "cache" / name / "source.json").unlink()  # force a read of the file
    raw = bytearray(path.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(ArtifactError, match=r"does not match its manifest.*rebuild it with: python -m bench build "
                                            r"--maze umaze --size 2k --seed 0 --force"):
        datasets.load(name, root=tmp_path)


def test_tampered_cache_is_rebuilt_from_the_verified_file(tmp_path):
    datasets.build(get_maze("umaze"), 2000, seed=0, root=tmp_path, reference_episodes=2, quiet=True)
    name = datasets.dataset_name("umaze", 2000, 0)
    clean = datasets.load(name, root=tmp_path)
    cached = datasets.TensorDict.load_memmap(tmp_path / "cache" / name)
    cached["action"][0] = 123.0  # writes through the memmap
    reloaded = datasets.load(name, root=tmp_path)
    assert (reloaded == clean).all()


def test_missing_dataset_names_the_build_command(tmp_path):
    with pytest.raises(ArtifactError, match="not built.*python -m bench build --maze large --size 1M --seed 0"):
        datasets.load("pointmaze-large-1M-s0", root=tmp_path)


def test_manifest_records_recipe_and_refs(umaze_name, datasets_root):
    manifest = json.loads((datasets_root / "manifests" / f"{umaze_name}.json").read_text())
    for key in ("recipe", "seed", "size", "file_sha256", "flat_sha256", "reference_scores", "episodes"):
        assert key in manifest
    refs = manifest["reference_scores"]
    assert refs["d4rl"] == {"min": 23.85, "max": 161.86}
    assert refs["local"]["max"] > 150 > 30 > refs["local"]["min"]


@pytest.mark.parametrize("text,value", [("30k", 30_000), ("1M", 1_000_000), ("2500", 2500), (4000, 4000)])
def test_parse_size(text, value):
    assert datasets.parse_size(text) == value


def test_bad_size_and_maze():
    with pytest.raises(ValueError, match="invalid dataset size"):
        datasets.parse_size("lots")
    with pytest.raises(ValueError, match="valid: umaze, medium, large"):
        datasets.dataset_name("giant", 10, 0)
