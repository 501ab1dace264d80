"""Shared fixtures of the training tests."""
import pytest


@pytest.fixture(autouse=True)
def _single_thread(one_thread):
    """Every test of this folder on one torch thread (tests/conftest.py)."""
