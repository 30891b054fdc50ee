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


@pytest.fixture(scope="session")
def nav_tiny_smoke(tmp_path_factory):
    """``(root, manifest)`` of the tiny street layout's smoke data set (rendered once per test worker)."""
    from bench.tasks.nav import data as nav_data

    root = tmp_path_factory.mktemp("navdata")
    return root, nav_data.build("tiny", "smoke", 0, root=root, quiet=True)


VIP_SMOKE_TASKS = ("reach", "slide")


@pytest.fixture(scope="session")
def vip_smoke_root(tmp_path_factory):
    """A root holding the VIP table's smoke demo sets of ``VIP_SMOKE_TASKS`` and its smoke corpus."""
    from bench.tasks.fetch import data as vip_data

    root = tmp_path_factory.mktemp("vip_smoke")
    vip_data.build_all("smoke", seed=0, root=root, tasks=VIP_SMOKE_TASKS, quiet=True)
    return root
