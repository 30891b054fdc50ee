"""Shared fixtures: one small real umaze dataset per test session (D4RL recipe, Minari on disk)."""
from __future__ import annotations

import os

import pytest
import torch

torch.set_num_threads(1)

SMOKE_SIZE = 30_000  # = bench.tasks.maze2d.datasets.PROFILE_SIZES["smoke"]


@pytest.fixture(scope="session")
def datasets_root(tmp_path_factory):
    """A datasets root for the whole session; ``$GCRL_DATASETS`` points at it so configs find it by default."""
    root = tmp_path_factory.mktemp("datasets")
    previous = os.environ.get("GCRL_DATASETS")
    os.environ["GCRL_DATASETS"] = str(root)
    yield root
    if previous is None:
        os.environ.pop("GCRL_DATASETS", None)
    else:
        os.environ["GCRL_DATASETS"] = previous


@pytest.fixture(scope="session")
def umaze_name(datasets_root):
    from bench.tasks.maze2d import datasets
    from bench.tasks.maze2d.mazes import get_maze

    datasets.build(get_maze("umaze"), SMOKE_SIZE, seed=0, root=datasets_root, reference_episodes=20, force=True, quiet=True)
    return datasets.dataset_name("umaze", SMOKE_SIZE, 0)


@pytest.fixture(scope="session")
def umaze_data(umaze_name, datasets_root):
    """The flat transition TensorDict (docs/interfaces.md) of a 30k-step umaze dataset."""
    from bench.tasks.maze2d import datasets

    return datasets.load(umaze_name, root=datasets_root)
