"""Maze datasets, built locally from the D4RL maze2d recipe and written as real Minari datasets.

Recipe (D4RL ``generate_maze2d_datasets.py``, Minari's pointmaze regeneration): one continuous stream in a
gymnasium-robotics PointMaze with ``continuing_task=True, reset_target=True``; the D4RL Q-iteration planner + PD
waypoint controller (`bench.tasks.maze2d.mazes.WaypointController`) steers to the current goal, each action gets N(0, 0.5) noise
and is clipped to [−1, 1]; a new random goal is drawn when the goal is reached (the env does this) or after the
maze's horizon without reaching it; episodes are split at every goal change.

Layout under the datasets root (``MINARI_DATASETS_PATH`` points here when Minari is called):
``gcrl/<name>-v0/`` (the Minari dataset), ``manifests/<name>.json`` (kept in git: recipe, seed, size, checksums,
reference scores), ``cache/<name>/`` (the flat TensorDict as memmap, made on first load).

Artefact rules (:mod:`bench.core.artifacts`): Minari writes into a scratch root; the finished dataset directory is
fsynced and renamed into place, then the manifest is written, last. :func:`state` is ``"built"`` only when both
are there; a dataset without its manifest (a killed build) or a manifest without its dataset (a fresh clone: the
manifests are committed) is ``"incomplete"``, which :func:`ensure` and ``bench build`` rebuild. :func:`load`
verifies the file's and the flat arrays' sha256 and refuses a mismatch, naming the command that rebuilds it.
"""
from __future__ import annotations

import hashlib
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from bench.core import artifacts
from bench.core.artifacts import manifest_path  # noqa: F401  (for callers)
from bench.core.artifacts import ArtifactError
from bench.tasks.maze2d import evaluate
from bench.tasks.maze2d.envs import make_env, point_maze_step
from bench.tasks.maze2d.mazes import SUCCESS_RADIUS, Maze, WaypointController, get_maze

NAMESPACE = "gcrl"
RECIPE = "d4rl-maze2d-noisy"
RECIPE_VERSION = 1
ACTION_NOISE_STD = 0.5
DEFAULT_ROOT = artifacts.DEFAULT_DATASETS_ROOT  # <repo>/datasets

# Transitions per maze for each profile: paper = D4RL's sizes.
PROFILE_SIZES = {
    "paper": {"umaze": 1_000_000, "medium": 2_000_000, "large": 4_000_000},
    "quick": {"umaze": 1_000_000, "medium": 1_000_000, "large": 1_000_000},
    "smoke": {"umaze": 30_000, "medium": 30_000, "large": 30_000},
}

FLAT_KEYS = ("observation", "action", ("next", "observation"), ("next", "done"), "episode", "step", "episode_end",
             "desired_goal")


def size_tag(size: int) -> str:
    if size % 1_000_000 == 0:
        return f"{size // 1_000_000}M"
    if size % 1_000 == 0:
        return f"{size // 1_000}k"
    return str(size)


def dataset_name(maze: str, size: int, seed: int) -> str:
    """The dataset's name from the maze's *name* (validated: an unknown maze raises, listing the valid ones)."""
    get_maze(maze)
    return f"pointmaze-{maze}-{size_tag(size)}-s{seed}"


def dataset_root(root: str | Path | None = None) -> Path:
    return artifacts.dataset_root(root)


def minari_id(name: str) -> str:
    return f"{NAMESPACE}/{name}-v0"



def _hdf5_path(name: str, root=None) -> Path:
    return dataset_root(root) / NAMESPACE / f"{name}-v0" / "data" / "main_data.hdf5"


def _minari_path(root):
    return artifacts.minari_root(dataset_root(root))


def generate_stream(maze: Maze, size: int, seed: int, progress=None) -> dict[str, np.ndarray]:
    """Roll the noisy controller for ``size`` steps; returns the stream and its episode boundaries."""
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
    observations[0] = obs_dict["observation"]
    steps_on_goal = 0
    chunk = max(size // 200, 1)
    for t in range(size):
        goal = env.goal.copy()
        action = controller(observations[t], goal)
        action += noise[t]
        np.clip(action, -1.0, 1.0, out=action)
        observations[t + 1] = point_maze_step(env, action)
        success = np.linalg.norm(observations[t + 1, :2] - goal) <= SUCCESS_RADIUS  # env.step's info["success"]
        env.update_goal(observations[t + 1, :2])  # on success it draws the next goal, as env.step does
        actions[t], goals[t] = action, goal
        steps_on_goal += 1
        if success:
            reached[t] = ends[t] = True
            steps_on_goal = 0
        elif steps_on_goal >= maze.horizon:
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


def build(maze: Maze, size: int, seed: int = 0, root=None, reference_episodes: int = 100, force: bool = False,
          quiet: bool = False) -> dict:
    """Generate, write (Minari) and manifest one dataset; returns the manifest. Deterministic from ``seed``.

    Minari writes into a scratch root beside the dataset; only the finished, fsynced directory replaces the old one
    (which stays whole until then), and the manifest is written last (:func:`bench.core.artifacts.publish`)."""
    import minari
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    name = dataset_name(maze.name, size, seed)
    root = dataset_root(root)
    target = root / NAMESPACE / f"{name}-v0"
    try:
        previous = read_manifest(name, root) if manifest_path(name, root).exists() else None
    except ArtifactError:  # an unreadable old manifest: the build replaces it
        previous = None
    if target.exists() and not force:
        raise ArtifactError(f"dataset {name} already exists at {target}; pass force=True (--force) to rebuild")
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
    eval_env = make_env(maze, continuing_task=True, reset_target=False, max_episode_steps=maze.horizon)
    with artifacts.scratch_dir(target) as scratch:
        written = time.perf_counter()
        with _minari_path(scratch):
            minari.create_dataset_from_buffers(
                dataset_id=minari_id(name),
                buffer=list(_episode_buffers(stream)),
                env=env,
                eval_env=eval_env,
                algorithm_name=f"{RECIPE} (Q-iteration planner + PD waypoint controller, N(0, {ACTION_NOISE_STD}) "
                               f"noise)",
                author="gcrl-bench",
                code_permalink="bench/tasks/maze2d/datasets.py",
                ref_min_score=refs["random"],
                ref_max_score=refs["expert"],
                description=f"PointMaze {maze.name}: {size} transitions of the D4RL maze2d noisy recipe, seed {seed}.",
            )
        write_s = time.perf_counter() - written
        staged = scratch / NAMESPACE / f"{name}-v0"
        manifest = _manifest(name, maze, size, seed, stream, flat, refs, reference_episodes,
                             artifacts.sha256_file(staged / "data" / "main_data.hdf5"), generate_s, write_s)
        if previous is not None and previous.get("flat_sha256") not in (None, manifest["flat_sha256"]):
            manifest["previous_flat_sha256"] = previous["flat_sha256"]
            print(f"warning: {name} rebuilt with different contents than its committed manifest "
                  f"({previous['flat_sha256'][:12]} → {manifest['flat_sha256'][:12]}); the manifest is updated")
        namespace_file = root / NAMESPACE / "namespace_metadata.json"  # what Minari's namespace listing reads
        moves = {staged: target}
        if not namespace_file.exists() and (scratch / NAMESPACE / namespace_file.name).exists():
            moves[scratch / NAMESPACE / namespace_file.name] = namespace_file
        artifacts.publish(manifest_path(name, root), manifest, moves)
    _write_cache(name, flat, manifest, root)
    return manifest


def _manifest(name: str, maze: Maze, size, seed, stream, flat, refs, reference_episodes, file_sha256, generate_s,
              write_s) -> dict:
    return {
        "name": name,
        "minari_id": minari_id(name),
        "recipe": RECIPE,
        "recipe_version": RECIPE_VERSION,
        "maze": maze.name,
        "env_id": maze.gym_id,
        "seed": seed,
        "size": size,
        "episodes": int(stream["ends"].sum()),
        "goals_reached": int(stream["reached"].sum()),
        "action_noise_std": ACTION_NOISE_STD,
        "success_radius": SUCCESS_RADIUS,
        "file_sha256": file_sha256,
        "flat_sha256": flat_checksum(flat),
        "reference_scores": {
            "d4rl": {"min": maze.d4rl_ref[0], "max": maze.d4rl_ref[1]},
            "local": {"min": refs["random"], "max": refs["expert"], "episodes": reference_episodes,
                      "protocol": "single_goal", "first_reset_seed": evaluate.REFERENCE_SEED},
        },
        "timing_s": {"generate": round(generate_s, 2), "write": round(write_s, 2)},
        "generation_steps_per_s": round(size / generate_s, 1),
    }


def read_manifest(name: str, root=None) -> dict:
    return artifacts.read_manifest(manifest_path(name, root), f"dataset {name}", build_command(name))


def build_command(name: str, force: bool = False) -> str:
    """The command that (re)builds dataset ``name`` (``--force`` for one that is there but damaged)."""
    _, maze, tag, seed = name.split("-")
    return f"python -m bench build --maze {maze} --size {tag} --seed {seed[1:]}" + (" --force" if force else "")


def state(name: str, root=None) -> str:
    """``"built"`` / ``"incomplete"`` / ``"missing"`` (:func:`bench.core.artifacts.state`; checksums not read)."""
    return artifacts.state(manifest_path(name, root), [_hdf5_path(name, root)])


def needs_build(name: str, root=None, check_file: bool = False) -> str | None:
    """``None`` when dataset ``name`` is built (and, with ``check_file``, its file matches its manifest's sha256);
    otherwise why not, as a phrase after the name ("is incomplete (…)")."""
    files = [_hdf5_path(name, root)]
    if artifacts.state(manifest_path(name, root), files) != "built":
        return artifacts.describe(manifest_path(name, root), files)
    if check_file:
        try:
            expected = read_manifest(name, root).get("file_sha256")
        except ArtifactError:
            return "has an unreadable manifest"
        if artifacts.sha256_file(files[0]) != expected:
            return "does not match its manifest's sha256 (damaged, edited, or cut short by an interrupted build)"
    return None


def _write_cache(name: str, flat: TensorDict, manifest: dict, root) -> None:
    """The flat memmap cache, built in a scratch directory and installed whole (``source.json`` names its data)."""
    cache = dataset_root(root) / "cache" / name
    with artifacts.scratch_dir(cache) as scratch:
        staged = scratch / name
        flat.memmap(staged)
        artifacts.write_manifest(staged / "source.json", {"flat_sha256": manifest["flat_sha256"]})
        artifacts.install(staged, cache)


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
    manifest = artifacts.require(f"dataset {name}", manifest_path(name, root), [hdf5], build_command(name))
    cache = root / "cache" / name
    flat = None
    try:
        source = artifacts.read_manifest(cache / "source.json", "cache", "")
    except ArtifactError:  # no cache yet, or a damaged one: made again from the verified Minari file
        source = {}
    if source.get("flat_sha256") == manifest["flat_sha256"]:
        try:
            flat = TensorDict.load_memmap(cache)
        except Exception:  # noqa: BLE001 - an unreadable cache is made again from the verified file
            flat = None
        if flat is not None and flat_checksum(flat) != manifest["flat_sha256"]:
            flat = None  # a damaged cache is rebuilt from the verified Minari file
    if flat is None:
        artifacts.verify(f"dataset {name}", artifacts.sha256_file(hdf5), manifest.get("file_sha256"),
                         build_command(name, force=True), hdf5)
        flat = load_minari(name, root)
        artifacts.verify(f"dataset {name} (its flat arrays, read through Minari)", flat_checksum(flat),
                         manifest.get("flat_sha256"), build_command(name, force=True), hdf5)
        _write_cache(name, flat, manifest, root)
        flat = TensorDict.load_memmap(cache)
    return flat.to(device) if torch.device(device).type != "cpu" else flat.clone()


def ensure(maze: str, size: int, seed: int = 0, root=None, quiet: bool = False) -> str:
    """Build the dataset unless it is built (manifest and file there: :func:`state`); an incomplete one (a killed
    build, or only its committed manifest) is rebuilt, saying so on one line. Returns its name.

    Like :func:`dataset_name` it takes the maze's *name* (what configs and run specs hold; the CLI's ``train`` and
    the runner's ``prepare`` call it) and resolves it once, for :func:`build`."""
    name = dataset_name(maze, size, seed)
    reason = needs_build(name, root)
    if reason is not None:
        artifacts.note(f"dataset {name} {reason}: building it")
        build(get_maze(maze), size, seed, root=root, force=True, quiet=quiet)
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
