"""Fixtures shared by the test modules."""

from __future__ import annotations

from collections.abc import Iterator

import pytest


@pytest.fixture
def one_torch_thread() -> Iterator[None]:
    """Torch on one thread for the test: on tiny tensors and a shared 2-core machine,
    OpenMP's second thread costs far more in waiting than it saves (measured: 45 s against
    0.5 s for the toy fusion training)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
