"""Ridge regression and context stacking (facetorch.core.ridge) against direct references."""

from __future__ import annotations

import pytest
import torch

from facetorch.core.ridge import RidgeRegression, context_stack
from facetorch.errors import InputError


def test_context_stack_is_a_clamped_window() -> None:
    x = torch.arange(12.0).reshape(6, 2)
    out = context_stack(x, 2)
    for t in range(6):
        ref = torch.cat([x[min(max(t + o, 0), 5)] for o in range(-2, 3)])
        assert torch.equal(out[t], ref)


def test_context_stack_of_a_padded_batch_is_each_utterance_alone() -> None:
    g = torch.Generator().manual_seed(0)
    lengths = torch.tensor([7, 3, 1])
    x = torch.randn(3, 7, 4, generator=g)
    out = context_stack(x, 2, lengths)
    assert out.shape == (3, 7, 20)
    for i, n in enumerate(lengths.tolist()):
        assert torch.equal(out[i, :n], context_stack(x[i, :n], 2))  # batch = stacked singles: a copy, exact
        assert not out[i, n:].any()  # zero beyond the length
    assert torch.equal(context_stack(x, 0), x)
    with pytest.raises(InputError, match="radius"):
        context_stack(x, -1)


def test_ridge_recovers_a_linear_map_and_matches_the_normal_equations() -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(400, 5, generator=g, dtype=torch.float64)
    w, b = torch.randn(5, 2, generator=g, dtype=torch.float64), torch.tensor([1.0, -2.0], dtype=torch.float64)
    y = x @ w + b + 0.01 * torch.randn(400, 2, generator=g, dtype=torch.float64)
    ridge = RidgeRegression.fit(x, y)
    assert ridge.alpha == 1e-2  # the least penalty wins on almost noise-free data
    xc = x - x.mean(0)
    ref = torch.linalg.solve(xc.T @ xc + ridge.alpha * 400 * torch.eye(5, dtype=torch.float64), xc.T @ (y - y.mean(0)))
    torch.testing.assert_close(ridge.weight.double(), ref, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(ridge(x).double(), x @ ref + (y.mean(0) - x.mean(0) @ ref), rtol=1e-4, atol=1e-4)


def test_ridge_penalises_more_when_the_targets_are_noise() -> None:
    g = torch.Generator().manual_seed(1)
    x = torch.randn(200, 30, generator=g, dtype=torch.float64)
    y = torch.randn(200, 1, generator=g, dtype=torch.float64)  # nothing to learn: cross-validation says so
    assert RidgeRegression.fit(x, y).alpha >= 10.0
