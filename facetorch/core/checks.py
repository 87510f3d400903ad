"""Input checks in the spirit of ``KORNIA_CHECK_SHAPE``: one line, a clear message.

Example:
    >>> import torch
    >>> from facetorch.core.checks import check_shape
    >>> check_shape(torch.zeros(4, 68, 2), ["B", "N", "2"], "landmarks")
    >>> check_shape(torch.zeros(4, 68), ["B", "N", "2"], "landmarks")
    Traceback (most recent call last):
    ...
    facetorch.errors.InputError: landmarks must have shape (B, N, 2), got (4, 68)
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from ..errors import InputError

__all__ = ["check_shape", "check_finite"]


def check_shape(x: torch.Tensor, shape: Sequence[str], name: str = "input") -> None:
    """Check ``x.shape`` against a pattern of names and literal sizes.

    Args:
        x: tensor to check.
        shape: one entry per dimension; a decimal string is a literal size, any other
            string is a free dimension; a leading ``"*"`` allows any number of leading dims.
        name: what to call ``x`` in the message.

    Raises:
        InputError: if the number of dimensions or a literal size does not match.
    """
    dims = list(shape)
    got = tuple(x.shape)
    pattern = "(" + ", ".join(dims) + ")"
    if dims and dims[0] == "*":
        dims = dims[1:]
        ok = len(got) >= len(dims)
        tail = got[len(got) - len(dims) :] if ok else ()
    else:
        ok = len(got) == len(dims)
        tail = got
    if ok:
        ok = all(not d.isdigit() or int(d) == s for d, s in zip(dims, tail, strict=True))
    if not ok:
        raise InputError(f"{name} must have shape {pattern}, got {got}")


def check_finite(x: torch.Tensor, name: str = "input") -> None:
    """Raise ``InputError`` if ``x`` holds NaN or infinite values.

    A CPU tensor is tested by NumPy (its few microseconds against torch's tens for a small tensor).
    """
    if not x.is_floating_point():
        return
    values = x.detach()
    if values.device.type == "cpu" and values.dtype != torch.bfloat16:
        finite = bool(np.isfinite(values.numpy()).all())
    else:
        finite = bool(torch.isfinite(values).all())
    if not finite:
        bad = int((~torch.isfinite(values)).sum())
        raise InputError(f"{name} holds {bad} NaN or infinite values")
