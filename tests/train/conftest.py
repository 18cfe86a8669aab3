"""Fixtures of the training tests: fake demonstrations on disk, their dataset, one tiny run."""

from __future__ import annotations

import pytest
from tiny_train import CHARS, fake_demo, tiny_config

import calligrax  # noqa: F401  (XLA flags before jax)
from calligrax.data import demo as data_demo
from calligrax.data import recordings
from calligrax.train import dataset as train_dataset
from calligrax.train import run as train_run


@pytest.fixture(scope="session")
def demos_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("demos")
    for c in CHARS:
        for i in range(3):
            recordings.write_demo(data_demo.demo_path(path, c, i), fake_demo(c, i))
    return path


@pytest.fixture(scope="session")
def dataset(demos_dir):
    return train_dataset.load_dataset(tiny_config(demos_dir), progress=False)


@pytest.fixture(scope="session")
def straight(demos_dir, dataset, tmp_path_factory):
    """Six steps straight through."""
    run_dir = tmp_path_factory.mktemp("runs") / "straight"
    result = train_run.run(tiny_config(demos_dir), run_dir, progress=False, dataset=dataset)
    return result
