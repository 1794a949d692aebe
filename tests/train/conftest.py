"""Fixtures of the training tests: a fresh accelerate state per test (a process-wide singleton), small data."""

from __future__ import annotations

import pytest
import torch

from tests.data.scenes import write_scene_dataset
from tests.train.helpers import small_config


@pytest.fixture(autouse=True)
def _fresh_accelerate_state():
    from accelerate.state import AcceleratorState, GradientState

    torch.set_num_threads(1)
    yield
    AcceleratorState._reset_state(True)
    GradientState._reset_state()


@pytest.fixture(scope="module")
def scene_data(tmp_path_factory):
    """Three drawn pick-and-place episodes (32 px, proprio 4, action 4), one of each variant."""
    return write_scene_dataset(tmp_path_factory.mktemp("train") / "data", [(0, "basic"), (1, "which"), (2, "where")])


@pytest.fixture(scope="module")
def config_file(tmp_path_factory):
    """The small test config as a JSON file (for ``--config``)."""
    path = tmp_path_factory.mktemp("train_cfg") / "small.json"
    path.write_text(small_config().to_json())
    return path
