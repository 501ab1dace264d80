"""Shared fixtures of the model tests."""
import pytest
import torch

from coff.model.detector import CooperativeDetector
from coff.train.synthetic import tiny_model_config


@pytest.fixture(autouse=True)
def one_thread():
    # The shared 2-core CPU is oversubscribed during tests: one thread avoids OpenMP spin waits.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture
def make_detector():
    """A seeded tiny detector: ``make_detector(**ModelConfig overrides)``."""
    def build(**overrides) -> CooperativeDetector:
        torch.manual_seed(0)
        return CooperativeDetector(tiny_model_config(**overrides))
    return build
