"""Shared fixtures of the model tests."""
import pytest
import torch

from coff.model.detector import CooperativeDetector
from coff.train.synthetic import tiny_model_config


@pytest.fixture(autouse=True)
def _single_thread(one_thread):
    """Every test of this folder on one torch thread (tests/conftest.py)."""


@pytest.fixture
def make_detector():
    """A seeded tiny detector: ``make_detector(**ModelConfig overrides)``."""
    def build(**overrides) -> CooperativeDetector:
        torch.manual_seed(0)
        return CooperativeDetector(tiny_model_config(**overrides))
    return build
