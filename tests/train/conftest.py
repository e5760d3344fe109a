"""Shared fixtures of the training tests."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
from _train_helpers import write_tiny_dataset  # noqa: E402


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    """Path of a tiny LeRobot v3 dataset (4 training and 2 held-out episodes), written once per session."""
    return write_tiny_dataset(tmp_path_factory.mktemp("train_data"))


@pytest.fixture(scope="session")
def tiny_cache(tiny_data, tmp_path_factory):
    """A float32 feature cache of ``tiny_data`` for the tiny config (encoded once per session)."""
    from _train_helpers import tiny_config

    from duetwm.train.cache import encode_dataset

    out = tmp_path_factory.mktemp("train_cache")
    encode_dataset(tiny_config(tiny_data, cache_dtype="float32"), out, device="cpu", progress=False)
    return out


@pytest.fixture(autouse=True)
def _one_thread():
    """The tiny models here are overhead-bound: one intra-op thread is faster, above all on a busy CI box."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
