"""Maze datasets, built locally from the D4RL maze2d recipe and written as real Minari datasets.

Recipe (D4RL ``generate_maze2d_datasets.py``, Minari's pointmaze regeneration): one continuous stream in a
gymnasium-robotics PointMaze with ``continuing_task=True, reset_target=True``; the D4RL Q-iteration planner + PD
waypoint controller (`bench.tasks.maze2d.mazes.WaypointController`) steers to the current goal, each action gets N(0, 0.5) noise
and is clipped to [−1, 1]; a new random goal is drawn when the goal is reached (the env does this) or after the
maze's horizon without reaching it; episodes are split at every goal change.

Layout under the datasets root (``MINARI_DATASETS_PATH`` points here when Minari is called):
``gcrl/<name>-v0/`` (the Minari dataset), ``manifests/<name>.json`` (kept in git: recipe, seed, size, checksums,
reference scores), ``cache/<name>/`` (the flat TensorDict as memmap, made on first load).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from bench.tasks.maze2d import evaluate
from bench.tasks.maze2d.envs import make_env
from bench.tasks.maze2d.mazes import SUCCESS_RADIUS, WaypointController, get_maze

NAMESPACE = "gcrl"
RECIPE = "d4rl-maze2d-noisy"
RECIPE_VERSION = 1
ACTION_NOISE_STD = 0.5
DEFAULT_ROOT = Path(__file__).resolve().parent.parent / "datasets"

# Transitions per maze for each profile: paper = D4RL's sizes.
PROFILE_SIZES = {
    "paper": {"umaze": 1_000_000, "medium": 2_000_000, "large": 4_000_000},
    "quick": {"umaze": 1_000_000, "medium": 1_000_000, "large": 1_000_000},
    "smoke": {"umaze": 30_000, "medium": 30_000, "large": 30_000},
}

FLAT_KEYS = ("observation", "action", ("next", "observation"), ("next", "done"), "episode", "step", "episode_end",
             "desired_goal")


class DatasetError(RuntimeError):
    """A dataset is missing, corrupt, or does not match its manifest."""


def size_tag(size: int) -> str:
    if size % 1_000_000 == 0:
        return f"{size // 1_000_000}M"
    if size % 1_000 == 0:
        return f"{size // 1_000}k"
    return str(size)


def dataset_name(maze: str, size: int, seed: int) -> str:
    get_maze(maze)
    return f"pointmaze-{maze}-{size_tag(size)}-s{seed}"


def dataset_root(root: str | Path | None = None) -> Path:
    return Path(root) if root is not None else Path(os.environ.get("GCRL_DATASETS", DEFAULT_ROOT))


def minari_id(name: str) -> str:
    return f"{NAMESPACE}/{name}-v0"


def manifest_path(name: str, root=None) -> Path:
    return dataset_root(root) / "manifests" / f"{name}.json"


def _hdf5_path(name: str, root=None) -> Path:
    return dataset_root(root) / NAMESPACE / f"{name}-v0" / "data" / "main_data.hdf5"


@contextlib.contextmanager
def _minari_path(root):
    previous = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(dataset_root(root).resolve())
    try:
        yield
    finally:
        if previous is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = previous


def generate_stream(maze: str, size: int, seed: int, progress=None) -> dict[str, np.ndarray]:
    """Roll the noisy controller for ``size`` steps; returns the stream and its episode boundaries."""
    spec = get_maze(maze)
    env = make_env(maze, continuing_task=True, reset_target=True).unwrapped
    rng = np.random.default_rng(seed)
    controller = WaypointController(maze, rng=rng, jitter=True)
    obs_dict, _ = env.reset(seed=seed)
    observations = np.empty((size + 1, 4), dtype=np.float64)
    actions = np.empty((size, 2), dtype=np.float64)
    goals = np.empty((size, 2), dtype=np.float64)
    reached = np.zeros(size, dtype=bool)
    ends = np.zeros(size, dtype=bool)
    noise = rng.normal(0.0, ACTION_NOISE_STD, size=(size, 2))
    step = env.step
    observations[0] = obs_dict["observation"]
    steps_on_goal = 0
    chunk = max(size // 200, 1)
    for t in range(size):
        goal = env.goal.copy()
        action = controller(observations[t], goal)
        action += noise[t]
        np.clip(action, -1.0, 1.0, out=action)
        obs_dict, _, _, _, info = step(action)
        observations[t + 1] = obs_dict["observation"]
        actions[t], goals[t] = action, goal
        steps_on_goal += 1
        if info["success"]:  # the env has already drawn the next goal
            reached[t] = ends[t] = True
            steps_on_goal = 0
        elif steps_on_goal >= spec.horizon:
            env.goal = env.add_xy_position_noise(env.generate_target_goal())
            env.update_target_site_pos()
            ends[t] = True
            steps_on_goal = 0
        if progress is not None and (t + 1) % chunk == 0:
            progress(chunk)
    ends[-1] = True
    return {"observations": observations, "actions": actions, "goals": goals, "reached": reached, "ends": ends}


def flat_from_stream(stream: dict[str, np.ndarray]) -> TensorDict:
    """The flat transition TensorDict (docs/interfaces.md) from a generated stream."""
    ends = stream["ends"]
    n = len(ends)
    episode = np.concatenate([[0], np.cumsum(ends[:-1])]).astype(np.int64)
    starts = np.flatnonzero(np.concatenate([[True], ends[:-1]]))
    step = np.arange(n) - starts[episode]
    episode_end = np.flatnonzero(ends)[episode]
    obs = stream["observations"].astype(np.float32)
    return TensorDict(
        {
            "observation": torch.from_numpy(obs[:-1].copy()),
            "action": torch.from_numpy(stream["actions"].astype(np.float32)),
            "next": {"observation": torch.from_numpy(obs[1:].copy()),
                     "done": torch.from_numpy(ends.copy()).unsqueeze(-1)},
            "episode": torch.from_numpy(episode),
            "step": torch.from_numpy(step),
            "episode_end": torch.from_numpy(episode_end),
            "desired_goal": torch.from_numpy(stream["goals"].astype(np.float32)),
        },
        batch_size=[n],
    )


def flat_checksum(data: TensorDict) -> str:
    """sha256 over the flat arrays in a fixed key order (what training actually reads)."""
    digest = hashlib.sha256()
    for key in FLAT_KEYS:
        digest.update(repr(key).encode())
        digest.update(np.ascontiguousarray(data.get(key).cpu().numpy()).tobytes())
    return digest.hexdigest()


def file_checksum(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 22), b""):
            digest.update(block)
    return digest.hexdigest()


def _episode_buffers(stream: dict[str, np.ndarray]):
    from minari.data_collector import EpisodeBuffer

    ends = np.flatnonzero(stream["ends"])
    start = 0
    for index, end in enumerate(ends):
        obs = stream["observations"][start:end + 2]
        length = end + 1 - start
        goal = np.repeat(stream["goals"][start:start + 1], length + 1, axis=0)
        truncations = np.zeros(length, dtype=bool)
        truncations[-1] = True
        yield EpisodeBuffer(
            id=index,
            observations={"achieved_goal": obs[:, :2].copy(), "desired_goal": goal, "observation": obs.copy()},
            actions=stream["actions"][start:end + 1].copy(),
            rewards=stream["reached"][start:end + 1].astype(np.float64),
            terminations=np.zeros(length, dtype=bool),
            truncations=truncations,
        )
        start = end + 1


def build(maze: str, size: int, seed: int = 0, root=None, reference_episodes: int = 100, force: bool = False,
          quiet: bool = False) -> dict:
    """Generate, write (Minari) and manifest one dataset; returns the manifest. Deterministic from ``seed``."""
    import minari
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    spec = get_maze(maze)
    name = dataset_name(maze, size, seed)
    root = dataset_root(root)
    target = root / NAMESPACE / f"{name}-v0"
    previous = read_manifest(name, root) if manifest_path(name, root).exists() else None
    if target.exists():
        if not force:
            raise DatasetError(f"dataset {name} already exists at {target}; pass force=True (--force) to rebuild")
        shutil.rmtree(target)
    shutil.rmtree(root / "cache" / name, ignore_errors=True)

    started = time.perf_counter()
    with Progress(TextColumn(f"[bold]{name}[/]"), BarColumn(), TextColumn("{task.completed:,}/{task.total:,} steps"),
                  TimeRemainingColumn(), disable=quiet) as progress:
        task = progress.add_task("generate", total=size)
        stream = generate_stream(maze, size, seed, progress=lambda n: progress.advance(task, n))
    generate_s = time.perf_counter() - started

    flat = flat_from_stream(stream)
    refs = evaluate.local_reference_scores(maze, episodes=reference_episodes)
    env = make_env(maze, continuing_task=True, reset_target=True)
    eval_env = make_env(maze, continuing_task=True, reset_target=False, max_episode_steps=spec.horizon)
    written = time.perf_counter()
    with _minari_path(root):
        minari.create_dataset_from_buffers(
            dataset_id=minari_id(name),
            buffer=list(_episode_buffers(stream)),
            env=env,
            eval_env=eval_env,
            algorithm_name=f"{RECIPE} (Q-iteration planner + PD waypoint controller, N(0, {ACTION_NOISE_STD}) noise)",
            author="gcrl-bench",
            code_permalink="bench/tasks/maze2d/datasets.py",
            ref_min_score=refs["random"],
            ref_max_score=refs["expert"],
            description=f"PointMaze {maze}: {size} transitions of the D4RL maze2d noisy recipe, seed {seed}.",
        )
    write_s = time.perf_counter() - written
    manifest = {
        "name": name,
        "minari_id": minari_id(name),
        "recipe": RECIPE,
        "recipe_version": RECIPE_VERSION,
        "maze": maze,
        "env_id": spec.gym_id,
        "seed": seed,
        "size": size,
        "episodes": int(stream["ends"].sum()),
        "goals_reached": int(stream["reached"].sum()),
        "action_noise_std": ACTION_NOISE_STD,
        "success_radius": SUCCESS_RADIUS,
        "file_sha256": file_checksum(_hdf5_path(name, root)),
        "flat_sha256": flat_checksum(flat),
        "reference_scores": {
            "d4rl": {"min": spec.d4rl_ref[0], "max": spec.d4rl_ref[1]},
            "local": {"min": refs["random"], "max": refs["expert"], "episodes": reference_episodes,
                      "protocol": "single_goal", "first_reset_seed": evaluate.REFERENCE_SEED},
        },
        "timing_s": {"generate": round(generate_s, 2), "write": round(write_s, 2)},
        "generation_steps_per_s": round(size / generate_s, 1),
    }
    if previous is not None and previous.get("flat_sha256") not in (None, manifest["flat_sha256"]):
        manifest["previous_flat_sha256"] = previous["flat_sha256"]
        print(f"warning: {name} rebuilt with different contents than its committed manifest "
              f"({previous['flat_sha256'][:12]} → {manifest['flat_sha256'][:12]}); the manifest is updated")
    _write_json_atomic(manifest_path(name, root), manifest)
    _write_cache(name, flat, manifest, root)
    return manifest


def _write_json_atomic(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + f".tmp{os.getpid()}")
    tmp.write_text(json.dumps(payload, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def read_manifest(name: str, root=None) -> dict:
    path = manifest_path(name, root)
    if not path.exists():
        raise DatasetError(f"no manifest for dataset {name} at {path}")
    return json.loads(path.read_text())


def _build_command(name: str) -> str:
    _, maze, tag, seed = name.split("-")
    return f"python -m bench build --maze {maze} --size {tag} --seed {seed[1:]}"


def _write_cache(name: str, flat: TensorDict, manifest: dict, root) -> None:
    cache = dataset_root(root) / "cache" / name
    tmp = cache.with_name(cache.name + f".tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    flat.memmap(tmp)
    (tmp / "source.json").write_text(json.dumps({"flat_sha256": manifest["flat_sha256"]}))
    shutil.rmtree(cache, ignore_errors=True)
    os.replace(tmp, cache)


def load_minari(name: str, root=None) -> TensorDict:
    """Read the Minari dataset episode by episode into the flat TensorDict (no cache)."""
    import minari

    with _minari_path(root):
        dataset = minari.load_dataset(minari_id(name))
        observations, next_observations, actions, goals, lengths = [], [], [], [], []
        for episode in dataset.iterate_episodes():
            obs = episode.observations["observation"]
            observations.append(obs[:-1])
            next_observations.append(obs[1:])
            actions.append(episode.actions)
            goals.append(episode.observations["desired_goal"][:-1])
            lengths.append(len(episode.actions))
    lengths = np.asarray(lengths)
    ends = np.zeros(lengths.sum(), dtype=bool)
    ends[np.cumsum(lengths) - 1] = True
    stream = {
        "observations": np.concatenate([np.concatenate(observations), next_observations[-1][-1:]]),
        "actions": np.concatenate(actions),
        "goals": np.concatenate(goals),
        "ends": ends,
    }
    flat = flat_from_stream(stream)
    # next observations come from the episodes themselves (the stream shortcut above would be wrong at ends
    # only if episodes were not contiguous; set them exactly anyway)
    flat.set(("next", "observation"), torch.from_numpy(np.concatenate(next_observations).astype(np.float32)))
    return flat


def load(name: str, device: str | torch.device = "cpu", root=None) -> TensorDict:
    """The verified flat TensorDict of dataset ``name`` on ``device`` (memmap cache after the first load)."""
    root = dataset_root(root)
    hdf5 = _hdf5_path(name, root)
    if not manifest_path(name, root).exists() or not hdf5.exists():
        raise DatasetError(f"dataset {name} is not built under {root}; build it with: {_build_command(name)}")
    manifest = read_manifest(name, root)
    cache = root / "cache" / name
    flat = None
    if (cache / "source.json").exists():
        source = json.loads((cache / "source.json").read_text())
        if source.get("flat_sha256") == manifest["flat_sha256"]:
            flat = TensorDict.load_memmap(cache)
            if flat_checksum(flat) != manifest["flat_sha256"]:
                flat = None  # a damaged cache is rebuilt from the verified Minari file
    if flat is None:
        if file_checksum(hdf5) != manifest["file_sha256"]:
            raise DatasetError(
                f"dataset {name}: {hdf5} does not match its manifest checksum; the file is corrupt or was edited. "
                f"Rebuild it with: {_build_command(name)} --force")
        flat = load_minari(name, root)
        if flat_checksum(flat) != manifest["flat_sha256"]:
            raise DatasetError(f"dataset {name}: the data read from Minari does not match the manifest")
        _write_cache(name, flat, manifest, root)
        flat = TensorDict.load_memmap(cache)
    return flat.to(device) if torch.device(device).type != "cpu" else flat.clone()


def ensure(maze: str, size: int, seed: int = 0, root=None, quiet: bool = False) -> str:
    """Build the dataset if it is not on disk yet; returns its name."""
    name = dataset_name(maze, size, seed)
    if not _hdf5_path(name, root).exists():
        build(maze, size, seed, root=root, force=True, quiet=quiet)
    return name


def parse_size(text: str | int) -> int:
    if isinstance(text, int):
        return text
    text = str(text).strip().upper()
    factor = {"K": 1_000, "M": 1_000_000}.get(text[-1:], 1)
    digits = text[:-1] if factor > 1 else text
    try:
        value = int(float(digits) * factor)
    except ValueError:
        raise ValueError(f"invalid dataset size {text!r}; use an integer or a suffix k/M, e.g. 30k, 1M") from None
    if value <= 0:
        raise ValueError(f"dataset size must be positive, got {text!r}")
    return value
