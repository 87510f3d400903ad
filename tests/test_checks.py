"""The one-line input checks: ``check_finite`` against ``torch.isfinite`` on every dtype and layout."""

from __future__ import annotations

import pytest
import torch

from facetorch.core.checks import check_finite
from facetorch.errors import InputError


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32, torch.float64])
def test_check_finite_counts_what_torch_isfinite_finds(dtype: torch.dtype) -> None:
    x = torch.randn(5, 7, dtype=dtype)
    check_finite(x, "x")
    x[1, 2], x[3, 4], x[4, 0] = float("nan"), float("inf"), -float("inf")
    bad = int((~torch.isfinite(x)).sum())
    with pytest.raises(InputError, match=f"^x holds {bad} NaN or infinite values$"):
        check_finite(x, "x")


def test_check_finite_reads_views_and_tensors_that_record_gradients() -> None:
    x = torch.randn(6, 8, dtype=torch.float64)
    x[0, 1] = float("nan")
    check_finite(x.t()[2:], "view")  # strided, and without row 0's NaN in column 1
    with pytest.raises(InputError, match="view holds 1"):
        check_finite(x.t()[:, ::2], "view")
    with pytest.raises(InputError, match="leaf holds 1"):
        check_finite(x.clone().requires_grad_(), "leaf")
    check_finite(torch.tensor([1, 2, 3]), "integers")  # nothing to test in integers
