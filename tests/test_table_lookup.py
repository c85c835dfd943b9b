"""The engine's table-lookup gradient against torch's embedding."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from fsfnet import _bevflow
from fsfnet.errors import InputError
from fsfnet.models.table_lookup import lookup


@pytest.mark.parametrize("threads", [1, 2])
def test_lookup_matches_embedding_values_and_gradient(threads: int) -> None:
    torch.manual_seed(0)
    indices = torch.randint(0, 18, (2, 5, 8, 8, 16))
    indices[0, 0, 0, 0, 0] = 17  # the last row is looked up too
    table = torch.randn(18, 8, requires_grad=True)
    reference = table.detach().clone().requires_grad_()
    weights = torch.randn(2, 5, 8, 8, 16, 8)
    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        out = lookup(indices, table)
        (out * weights).sum().backward()
    finally:
        torch.set_num_threads(previous)
    expected = F.embedding(indices, reference)
    (expected * weights).sum().backward()
    assert torch.equal(out, expected)
    assert table.grad is not None and reference.grad is not None
    torch.testing.assert_close(table.grad, reference.grad, rtol=1e-5, atol=1e-5)


def test_lookup_takes_a_permuted_gradient_and_leaves_no_grad_paths_to_torch() -> None:
    indices = torch.randint(0, 4, (3, 5))
    table = torch.randn(4, 6, requires_grad=True)
    lookup(indices, table).permute(2, 0, 1).square().sum().backward()
    expected = torch.zeros(4, 6).index_add_(
        0, indices.reshape(-1), 2 * table.detach()[indices].reshape(-1, 6)
    )
    torch.testing.assert_close(table.grad, expected)
    with torch.no_grad():
        assert torch.equal(lookup(indices, table), table[indices])


def test_lookup_grad_names_bad_input() -> None:
    grad = np.zeros((2, 3), np.float32)
    with pytest.raises(InputError, match="index 5 at position 1"):
        _bevflow.lookup_grad(np.array([0, 5]), grad, 4)
    with pytest.raises(InputError, match="grad"):
        _bevflow.lookup_grad(np.array([0, 1, 2]), grad, 4)
    with pytest.raises(InputError, match="int64"):
        _bevflow.lookup_grad(np.array([0, 1], np.int32), grad, 4)
