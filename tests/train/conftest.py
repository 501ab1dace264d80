"""Shared fixtures of the training tests."""
import pytest
import torch


@pytest.fixture(autouse=True)
def one_thread():
    # The shared 2-core CPU is oversubscribed during tests: one thread avoids OpenMP spin waits.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
