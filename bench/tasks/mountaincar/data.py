"""The value-recovery experiment's offline data: uniformly random actions on the discretised MountainCar, as a
Minari dataset.

**Recipe** (the QRL paper's behaviour policy and sizes are not available here; chosen and declared): each episode
starts in a uniformly random cell and takes uniformly random actions for ``episode_length`` MDP steps (no
termination: the data is reward-free, goals are relabelled by the methods). 4,000 episodes of 50 steps (200,000
transitions) hold 91.6 % of the 7,803 (cell, action) pairs of the 51 × 51 grid, a median of 18 times each; most of the
rest leave cells that random driving rarely enters (high energy), seen only as random starts. The manifest records
the coverage. QRL's recovery theorem assumes every transition in the data; where one is missing, V* over the data's
graph can exceed the MDP's, for every method alike.

**Format.** A Minari dataset ``gcrl/<name>-v0`` under ``<root>`` (``$GCRL_DATASETS`` or ``datasets/``) recorded
against ``gcrl/DiscreteMountainCar-v0``, and ``<root>/manifests/<name>.json`` (recipe, grid, seed, sizes, the
coverage of (cell, action) pairs, sha256 of the HDF5 file and of the flat arrays). Built in a scratch folder,
installed whole, manifest last (:mod:`bench.core.artifacts`); :func:`load` verifies both checksums and refuses a
mismatch with the rebuild command. The flat TensorDict (batch ``[N]``):

| key | shape / dtype | meaning |
|---|---|---|
| ``observation``, ``("next", "observation")`` | ``[N, 2]`` float32 | the cell centre (position, velocity) |
| ``cell``, ``("next", "cell")`` | ``[N]`` int64 | the cell index |
| ``action`` | ``[N]`` int64 | 0 / 1 / 2 |
| ``("next", "done")`` | ``[N, 1]`` bool | last transition of its episode |
| ``episode``, ``step``, ``episode_end`` | ``[N]`` int64 | episode index, step in it, flat index of its last transition |
"""
from __future__ import annotations

import hashlib
import time
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from bench.core import artifacts
from bench.core.artifacts import manifest_path  # noqa: F401  (for callers)
from bench.core.config import check_profile  # noqa: F401  (for callers)
from bench.core.artifacts import ArtifactError
from bench.tasks.mountaincar.envs import make_env
from bench.tasks.mountaincar.mdp import ACTIONS, GRID, DiscreteMountainCar

NAMESPACE = "gcrl"
RECIPE = "discretised MountainCar, uniform random start cell and actions (bench.tasks.mountaincar.data)"
RECIPE_VERSION = 1
RECIPES: dict[str, dict] = {
    "paper": {"episodes": 4000, "episode_length": 50},
    "quick": {"episodes": 4000, "episode_length": 50},
    "smoke": {"episodes": 40, "episode_length": 50},
}
FLAT_KEYS = ("observation", ("next", "observation"), "cell", ("next", "cell"), "action", ("next", "done"),
             "episode", "step", "episode_end")



def dataset_name(profile: str, seed: int) -> str:
    spec = RECIPES[check_profile(profile)]
    g = GRID
    return (f"mountaincar-{g['n_position']}x{g['n_velocity']}r{g['action_repeat']}-random-"
            f"{spec['episodes']}x{spec['episode_length']}-s{int(seed)}")



def hdf5_path(name: str, root=None) -> Path:
    return artifacts.dataset_root(root) / NAMESPACE / f"{name}-v0" / "data" / "main_data.hdf5"


def build_command(profile: str, seed: int) -> str:
    return f"python -m bench build --task mountaincar --profile {profile} --seed {seed}"


def generate(mdp: DiscreteMountainCar, episodes: int, length: int, seed: int) -> dict[str, np.ndarray]:
    """``cells [E, L+1]`` and ``actions [E, L]`` of the random-action episodes (deterministic from ``seed``)."""
    rng = np.random.default_rng(seed)
    cells = np.empty((episodes, length + 1), dtype=np.int64)
    cells[:, 0] = rng.integers(mdp.num_states, size=episodes)
    actions = rng.integers(ACTIONS, size=(episodes, length))
    for t in range(length):
        cells[:, t + 1] = mdp.successors[cells[:, t], actions[:, t]]
    return {"cells": cells, "actions": actions}


def flat_from_episodes(mdp: DiscreteMountainCar, cells: np.ndarray, actions: np.ndarray) -> TensorDict:
    E, L = actions.shape
    n = E * L
    episode = np.repeat(np.arange(E), L)
    step = np.tile(np.arange(L), E)
    centres = mdp.centres.astype(np.float32)
    now, nxt = cells[:, :-1].ravel(), cells[:, 1:].ravel()
    done = np.zeros(n, dtype=bool)
    done[L - 1::L] = True
    return TensorDict({
        "observation": torch.from_numpy(centres[now]),
        "cell": torch.from_numpy(now.copy()),
        "action": torch.from_numpy(actions.ravel().astype(np.int64)),
        "next": {"observation": torch.from_numpy(centres[nxt]), "cell": torch.from_numpy(nxt.copy()),
                 "done": torch.from_numpy(done).unsqueeze(-1)},
        "episode": torch.from_numpy(episode),
        "step": torch.from_numpy(step),
        "episode_end": torch.from_numpy(episode * L + L - 1),
    }, batch_size=[n])


def flat_checksum(flat: TensorDict) -> str:
    digest = hashlib.sha256()
    for key in FLAT_KEYS:
        digest.update(repr(key).encode())
        digest.update(np.ascontiguousarray(flat.get(key).cpu().numpy()).tobytes())
    return digest.hexdigest()


def build(profile: str, seed: int = 0, root=None, quiet: bool = False) -> dict:
    """Generate, write (Minari) and manifest one dataset; returns the manifest."""
    import minari
    from minari.data_collector import EpisodeBuffer
    from rich.progress import Progress

    spec = RECIPES[check_profile(profile)]
    name = dataset_name(profile, seed)
    root = artifacts.dataset_root(root)
    target = root / NAMESPACE / f"{name}-v0"
    mdp = DiscreteMountainCar(**GRID)
    started = time.perf_counter()
    episodes = generate(mdp, spec["episodes"], spec["episode_length"], seed)
    centres = mdp.centres.astype(np.float32)
    buffers = []
    with Progress(disable=quiet) as progress:
        bar = progress.add_task(f"{name}: episodes", total=spec["episodes"])
        for index, (cells, actions) in enumerate(zip(episodes["cells"], episodes["actions"])):
            truncations = np.zeros(len(actions), dtype=bool)
            truncations[-1] = True
            buffers.append(EpisodeBuffer(id=index, observations=centres[cells], actions=actions.copy(),
                                         rewards=-np.ones(len(actions)), terminations=np.zeros(len(actions), bool),
                                         truncations=truncations, infos={"cell": cells.copy()}))
            progress.advance(bar)
    flat = flat_from_episodes(mdp, episodes["cells"], episodes["actions"])
    seen = np.zeros((mdp.num_states, ACTIONS), dtype=bool)
    seen[flat["cell"].numpy(), flat["action"].numpy()] = True
    env = make_env(**GRID, max_episode_steps=spec["episode_length"])
    with artifacts.scratch_dir(target) as scratch:
        with artifacts.minari_root(scratch):
            minari.create_dataset_from_buffers(
                dataset_id=f"{NAMESPACE}/{name}-v0", buffer=buffers, env=env, eval_env=env, algorithm_name=RECIPE,
                author="gcrl-bench", code_permalink="bench/tasks/mountaincar/data.py",
                description=f"Discretised MountainCar ({GRID}): {spec['episodes']} episodes of "
                            f"{spec['episode_length']} uniformly random actions from uniformly random cells, seed {seed}.")
        staged = scratch / NAMESPACE / f"{name}-v0"
        manifest = {
            "name": name, "minari_id": f"{NAMESPACE}/{name}-v0", "recipe": RECIPE, "recipe_version": RECIPE_VERSION,
            "grid": dict(GRID), "profile": profile, "seed": int(seed), "episodes": spec["episodes"],
            "episode_length": spec["episode_length"], "transitions": int(flat.batch_size[0]),
            "coverage": {"cell_action_pairs_seen": int(seen.sum()), "cell_action_pairs": int(seen.size)},
            "file_sha256": artifacts.sha256_file(staged / "data" / "main_data.hdf5"),
            "flat_sha256": flat_checksum(flat), "build_s": round(time.perf_counter() - started, 2),
        }
        moves = {staged: target}
        namespace_file = root / NAMESPACE / "namespace_metadata.json"
        if not namespace_file.exists() and (scratch / NAMESPACE / namespace_file.name).exists():
            moves[scratch / NAMESPACE / namespace_file.name] = namespace_file
        artifacts.publish(manifest_path(name, root), manifest, moves)
    return manifest


def read_manifest(name: str, profile: str, seed: int, root=None) -> dict:
    return artifacts.require(f"dataset {name}", manifest_path(name, root), [hdf5_path(name, root)],
                             build_command(profile, seed))


def ensure(profile: str, seed: int = 0, root=None, quiet: bool = True) -> str:
    """Build the dataset unless its manifest and file are there; returns its name."""
    name = dataset_name(profile, seed)
    files = [hdf5_path(name, root)]
    if artifacts.state(manifest_path(name, root), files) != "built":
        artifacts.note(f"dataset {name} {artifacts.describe(manifest_path(name, root), files)}: building it")
        build(profile, seed, root, quiet=quiet)
    return name


def load(profile: str, seed: int = 0, root=None) -> tuple[TensorDict, dict]:
    """``(flat TensorDict, manifest)``, read through Minari and verified against the manifest's two checksums."""
    import minari

    name = dataset_name(profile, seed)
    manifest = read_manifest(name, profile, seed, root)
    hdf5 = hdf5_path(name, root)
    rebuild = build_command(profile, seed)
    artifacts.verify(f"dataset {name}", artifacts.sha256_file(hdf5), manifest.get("file_sha256"), rebuild, hdf5)
    mdp = DiscreteMountainCar(**manifest["grid"])
    with artifacts.minari_root(artifacts.dataset_root(root)):
        dataset = minari.load_dataset(manifest["minari_id"])
        episodes = list(dataset.iterate_episodes())
    if not episodes or len({len(e.actions) for e in episodes}) != 1:
        raise ArtifactError(f"dataset {name}: episodes missing or of unequal length; rebuild it with: {rebuild}")
    cells = np.stack([mdp.cell(e.observations[:, 0], e.observations[:, 1]) for e in episodes])
    actions = np.stack([np.asarray(e.actions, dtype=np.int64) for e in episodes])
    flat = flat_from_episodes(mdp, cells, actions)
    artifacts.verify(f"dataset {name} (its flat arrays, read through Minari)", flat_checksum(flat),
                     manifest.get("flat_sha256"), rebuild, hdf5)
    return flat, manifest
