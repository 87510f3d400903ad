"""Ridge regression with a cross-validated penalty, and the context stacking of frames it is fed.

:class:`RidgeRegression` fits ``y ≈ x W + b`` (float64 normal equations, the penalty
``alpha · N · I`` on W, chosen from a grid by contiguous k-fold cross-validation);
:func:`context_stack` puts each frame beside its ±radius neighbours, each utterance's ends
repeated. The speech model's mouth map (:meth:`facetorch.speech.speech_model.SpeechModel.with_mouth_map`)
and the evaluation's ridge baseline are both built from them.

Example:
    >>> import torch
    >>> x = torch.randn(20, 2, generator=torch.Generator().manual_seed(0))
    >>> y = x @ torch.tensor([[1.0], [-2.0]]) + 3.0
    >>> ridge = RidgeRegression.fit(x, y, alphas=(1e-6,))
    >>> torch.allclose(ridge(x), y, atol=1e-3)
    True
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import torch
from torch import Tensor

from ..errors import InputError
from .checks import check_shape

__all__ = ["ALPHAS", "RidgeRegression", "context_stack"]

ALPHAS = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0)
"""The penalties :meth:`RidgeRegression.fit` chooses from by default."""


def context_stack(x: Tensor, radius: int, lengths: Tensor | None = None) -> Tensor:
    """Stack each frame with its ±radius neighbours, the ends of each utterance repeated.

    Args:
        x: (B, T, D) frames of B utterances, or (T, D) of one.
        radius: frames either side (0: ``x`` itself).
        lengths: (B,) valid frames of each utterance of a zero-padded batch, or None (all T):
            a neighbour beyond an utterance's end repeats its last valid frame.

    Returns:
        (B, T, (2·radius + 1)·D) (or (T, …) for (T, D) input), neighbours in time order;
        zero beyond each length.

    Example:
        >>> context_stack(torch.tensor([[1.0], [2.0], [3.0]]), 1)
        tensor([[1., 1., 2.],
                [1., 2., 3.],
                [2., 3., 3.]])
    """
    if x.ndim == 2:
        return context_stack(x[None], radius)[0]
    check_shape(x, ["B", "T", "D"], "frames")
    if radius < 0:
        raise InputError(f"context radius must be ≥ 0, got {radius}")
    b, t = x.shape[0], x.shape[1]
    n = torch.full((b,), t) if lengths is None else torch.as_tensor(lengths).long()
    index = torch.arange(t)[:, None] + torch.arange(-radius, radius + 1)  # (T, 2r + 1)
    index = torch.minimum(index.clamp_min(0)[None], (n - 1).clamp_min(0)[:, None, None])  # (B, T, 2r + 1)
    stacked = x.gather(1, index.flatten(1)[..., None].expand(-1, -1, x.shape[2])).reshape(b, t, -1)
    return stacked * (torch.arange(t) < n[:, None])[..., None]


@dataclass
class RidgeRegression:
    """Linear map with intercept, ``y ≈ x W + b``, fitted by ridge regression.

    Attributes:
        weight: (D_in, D_out); bias: (D_out,); alpha: the penalty used.
    """

    weight: Tensor
    bias: Tensor
    alpha: float

    @classmethod
    def fit(cls, x: Tensor, y: Tensor, alphas: tuple[float, ...] = ALPHAS, folds: int = 5) -> RidgeRegression:
        """Fit, choosing ``alpha`` by contiguous k-fold cross-validation (mean squared error).

        Args:
            x: (N, D_in) inputs; y: (N, D_out) targets.
            alphas: the penalties tried (the middle one when N < 2 · folds).
            folds: contiguous folds of the cross-validation. Each fold's fit is the whole data's
                moments less the fold's, so cross-validation costs about two passes over x.
        """
        x, y = x.double(), y.double()
        n = x.shape[0]
        bounds = torch.linspace(0, n, folds + 1).long().tolist()
        whole = _Moments.of(x, y)
        if n < 2 * folds:
            best = alphas[len(alphas) // 2]
        else:
            errors = torch.zeros(len(alphas), dtype=x.dtype)
            for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
                held = _Moments.of(x[lo:hi], y[lo:hi])
                for i, (w, b) in enumerate(whole.minus(held).solutions(alphas)):
                    errors[i] += (x[lo:hi] @ w + b - y[lo:hi]).square().sum()
            best = alphas[int(errors.argmin())]
        w, b = next(whole.solutions((best,)))
        return cls(w.float(), b.float(), best)

    def __call__(self, x: Tensor) -> Tensor:
        """(N, D_in) → (N, D_out)."""
        return x.to(self.weight.dtype) @ self.weight + self.bias


@dataclass
class _Moments:
    """Sums of a regression's data, (N, Σx, Σy, xᵀx, xᵀy): fits of a subset by subtraction."""

    n: int
    sx: Tensor
    sy: Tensor
    xx: Tensor
    xy: Tensor

    @classmethod
    def of(cls, x: Tensor, y: Tensor) -> _Moments:
        return cls(x.shape[0], x.sum(0), y.sum(0), x.T @ x, x.T @ y)

    def minus(self, other: _Moments) -> _Moments:
        return _Moments(
            self.n - other.n, self.sx - other.sx, self.sy - other.sy, self.xx - other.xx, self.xy - other.xy
        )

    def solutions(self, alphas: tuple[float, ...]) -> Iterator[tuple[Tensor, Tensor]]:
        """(W, b) for each penalty: ``(xcᵀxc + α N I) W = xcᵀyc`` on the centred data, one eigendecomposition."""
        mx, my = self.sx / self.n, self.sy / self.n
        cxx = self.xx - self.n * torch.outer(mx, mx)
        cxy = self.xy - self.n * torch.outer(mx, my)
        values, vectors = torch.linalg.eigh((cxx + cxx.T) / 2)
        rotated = vectors.T @ cxy
        for alpha in alphas:
            w = vectors @ (rotated / (values + alpha * self.n)[:, None])
            yield w, my - mx @ w
