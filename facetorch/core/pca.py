"""Principal components analysis as an ``nn.Module`` (the P, b of eq. 1–3).

Data are (B, D). A model keeps the mean x̄ (D,), the K leading directions as orthonormal rows
of ``components`` (K, D) (P = componentsᵀ) and their unbiased variances λ₁ ≥ … ≥ λ_K::

    b = Pᵀ (x − x̄)    x ≈ x̄ + P b    d(b) = sqrt(Σ b_k² / λ_k)  (Mahalanobis)

K is given, or the fewest components holding ``variance`` of the total; fitting is an exact
SVD or, for large data, a seeded randomised one (:meth:`PCA.fit`); component signs are fixed
(largest-magnitude entry positive). Learned state is in buffers that take the shapes of a
loaded state (:class:`~facetorch.core.buffers.BufferModule`): ``PCA.from_state(state)``
rebuilds a model.

Example:
    >>> import torch
    >>> data = torch.randn(50, 3, dtype=torch.float64) * torch.tensor([3.0, 1.0, 0.01], dtype=torch.float64)
    >>> pca = PCA.fit(data, variance=0.98)
    >>> pca.n_components, pca.dim, pca.project(data).shape
    (2, 3, torch.Size([50, 2]))
    >>> PCA.from_state(pca.state_dict()).n_components
    2
"""

from __future__ import annotations

from typing import Literal

import torch

from ..errors import FitError, InputError
from .buffers import BufferModule
from .checks import check_finite, check_shape

__all__ = ["PCA"]

_EXACT_MAX = 256
"""``method="auto"`` uses the exact SVD when min(N, D) is at most this."""

_OVERSAMPLE = 10
_POWER_ITERATIONS = 2


def _fix_signs(components: torch.Tensor) -> torch.Tensor:
    """Flip each row so that its largest-magnitude entry is positive."""
    pivot = components.gather(1, components.abs().argmax(1, keepdim=True))
    return components * torch.where(pivot < 0, -1.0, 1.0).to(components.dtype)


def _exact_svd(x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Singular values (r,) and right vectors (r, D) of x (N, D), r = min(N, D).

    The long side is first reduced by a QR decomposition, and the SVD taken of the
    small triangular factor: the same result as ``torch.linalg.svd(x)``, faster for
    the very tall or wide matrices of frames × pixels.
    """
    if x.shape[0] >= x.shape[1]:
        _, s, vh = torch.linalg.svd(torch.linalg.qr(x).R)
        return s, vh
    q, r = torch.linalg.qr(x.T)
    _, s, vh = torch.linalg.svd(r.T)
    return s, vh @ q.T


def _randomized_svd(x: torch.Tensor, rank: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Leading ``rank`` singular values (rank,) and right vectors (rank, D) of x (N, D)."""
    generator = torch.Generator(device=x.device).manual_seed(0)
    omega = torch.randn(x.shape[1], rank + _OVERSAMPLE, generator=generator, dtype=x.dtype, device=x.device)
    q = torch.linalg.qr(x @ omega).Q
    for _ in range(_POWER_ITERATIONS):
        q = torch.linalg.qr(x @ torch.linalg.qr(x.T @ q).Q).Q
    _, s, vh = torch.linalg.svd(q.T @ x, full_matrices=False)
    return s[:rank], vh[:rank]


def _n_for_variance(eigenvalues: torch.Tensor, total: float, variance: float) -> int | None:
    """Smallest k with Σ_{≤k} λ ≥ variance · total, or None if these λ do not reach it."""
    reached = torch.cumsum(eigenvalues, 0) >= variance * total * (1 - 1e-12)
    return int(reached.to(torch.int8).argmax()) + 1 if bool(reached.any()) else None


class PCA(BufferModule):
    """A fitted PCA model.

    Buffers:
        mean: (D,) x̄.
        components: (K, D) orthonormal rows, in order of decreasing variance.
        eigenvalues: (K,) variances λ along the components (decreasing, ≥ 0).
        total_variance: () total variance of the training data (sum over all D).

    Construct with :meth:`fit`, :meth:`empty` (then ``load_state_dict``) or :meth:`from_state`.
    """

    mean: torch.Tensor
    components: torch.Tensor
    eigenvalues: torch.Tensor
    total_variance: torch.Tensor

    def __init__(
        self, mean: torch.Tensor, components: torch.Tensor, eigenvalues: torch.Tensor, total_variance: torch.Tensor
    ) -> None:
        super().__init__()
        self.register_buffer("mean", mean)
        self.register_buffer("components", components)
        self.register_buffer("eigenvalues", eigenvalues)
        self.register_buffer("total_variance", total_variance)

    @classmethod
    def empty(cls, dim: int = 0, n_components: int = 0, dtype: torch.dtype | None = None) -> PCA:
        """A zero model of the given size, to ``load_state_dict`` into."""

        def z(*s):
            return torch.zeros(*s, dtype=dtype)

        return cls(z(dim), z(n_components, dim), z(n_components), z(()))

    @classmethod
    def from_state(cls, state_dict: dict[str, torch.Tensor]) -> PCA:
        """Rebuild a model from its ``state_dict()``."""
        model = cls.empty(dtype=state_dict["mean"].dtype)
        model.load_state_dict(state_dict)
        return model

    @classmethod
    def fit(
        cls,
        data: torch.Tensor,
        variance: float = 0.98,
        n_components: int | None = None,
        method: Literal["auto", "svd", "randomized"] = "auto",
        max_components: int | None = None,
    ) -> PCA:
        """Fit to data.

        Args:
            data: (N, D) floating point, one sample per row, N ≥ 2.
            variance: fraction in (0, 1] of the total variance to keep (ignored
                when ``n_components`` is given). Directions of (numerically) zero
                variance are never kept: none whose eigenvalue is below eps · max(N, D)
                relative to λ₁, or within what rounding noise of 16 eps (1 + max |x̄|) per
                entry could produce. So data without variance, even with float rounding
                noise on it, gives K = 0.
            n_components: keep exactly this many components, 1 ≤ K ≤ min(N − 1, D).
            method: ``"svd"`` exact (after a QR of the long side); ``"randomized"`` a range
                finder (Halko, Martinsson & Tropp 2011; two power iterations, seeded) of rank
                at least 64 and twice the components kept, doubled until the variance fraction
                is reached within its first half, and the exact SVD once that rank nears
                min(N, D); ``"auto"`` exact when min(N, D) ≤ 256, else randomised.
            max_components: with ``variance``, keep at most this many components
                (noise-dominated data can need nearly min(N, D) for a high fraction;
                :attr:`explained_variance_ratio` tells what was reached).

        Returns:
            the fitted :class:`PCA` in ``data``'s dtype and device.

        Raises:
            InputError: on a wrong shape, integer dtype, NaN/inf, or bad arguments.
            FitError: if there are too few samples for the components asked for.
        """
        check_shape(data, ["N", "D"], "data")
        if not data.is_floating_point():
            raise InputError(f"data must be floating point, got {data.dtype}")
        check_finite(data, "data")
        if method not in ("auto", "svd", "randomized"):
            raise InputError(f"method must be 'auto', 'svd' or 'randomized', got {method!r}")
        n, d = data.shape
        if n < 2:
            raise FitError(f"PCA needs at least 2 samples, got {n}")
        if n_components is not None and not 1 <= n_components <= min(n - 1, d):
            raise FitError(
                f"cannot fit {n_components} components to {n} samples of dimension {d} "
                f"(at most min(N − 1, D) = {min(n - 1, d)})"
            )
        if n_components is None and not 0.0 < variance <= 1.0:
            raise InputError(f"variance must be a fraction in (0, 1], got {variance}")
        if max_components is not None and max_components < 1:
            raise InputError(f"max_components must be at least 1, got {max_components}")

        mean = data.mean(0)
        x = data - mean
        total = float(x.pow(2).sum()) / (n - 1)
        max_rank = min(n - 1, d)
        if method == "auto":
            method = "svd" if min(n, d) <= _EXACT_MAX else "randomized"

        s = vh = None
        if method == "randomized":
            rank = max(2 * (n_components or 0), 64)
            rank = min(rank, max_rank)
            while True:
                s, vh = _randomized_svd(x, rank)
                if n_components is not None:
                    break
                k = _n_for_variance(s.pow(2) / (n - 1), total, variance)
                if k is not None and 2 * k <= rank:  # the trailing half of a sketch is inaccurate
                    break
                if max_components is not None and 2 * max_components <= rank:
                    break
                if rank >= max_rank // 2:
                    s = vh = None  # needs most of the spectrum: the exact SVD is cheaper
                    break
                rank = min(2 * rank, max_rank)
        if s is None:
            s, vh = _exact_svd(x)

        eigenvalues = s.pow(2) / (n - 1)
        # numerically zero: singular values below eps · max(N, D) · s₁ (so eigenvalues below its square),
        # or no larger than those of rounding noise of σ = 16 eps (1 + max |x̄|) per entry (as after
        # interpolating, or computing from unit-scale values, in the data's dtype), whose eigenvalues
        # stay below σ² (√N + √D)² / (N − 1) (the Marchenko–Pastur edge)
        eps = torch.finfo(data.dtype).eps
        tiny = (eps * max(n, d)) ** 2 * float(eigenvalues[0]) if len(eigenvalues) else 0.0
        rounding = (16 * eps * (1 + float(mean.abs().max()))) ** 2 * (n**0.5 + d**0.5) ** 2 / (n - 1)
        if n_components is not None:
            k = n_components
        elif total == 0.0:
            k = 0
        else:
            real = int((eigenvalues > max(tiny, rounding)).sum())
            k = min(_n_for_variance(eigenvalues, total, variance) or len(eigenvalues), real)
            k = min(k, max_components or k)
        components = _fix_signs(vh[:k]) if k else vh[:0]
        return cls(mean, components.contiguous(), eigenvalues[:k].clone(), torch.tensor(total, dtype=data.dtype))

    @property
    def n_components(self) -> int:
        """Number of components K."""
        return int(self.components.shape[0])

    @property
    def dim(self) -> int:
        """Data dimension D."""
        return int(self.components.shape[1])

    @property
    def explained_variance_ratio(self) -> torch.Tensor:
        """(K,) fraction of the training set's total variance along each component."""
        return self.eigenvalues / self.total_variance

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """(…, D) data → (…, K) weights ``b = Pᵀ (x − x̄)``."""
        self._check(x, self.dim, "x")
        return (x - self.mean) @ self.components.T

    def instance(self, b: torch.Tensor, entries: torch.Tensor | None = None) -> torch.Tensor:
        """(…, K) weights → (…, D) data ``x̄ + P b``; with ``entries`` (E,) long, only those → (…, E)."""
        self._check(b, self.n_components, "b")
        if entries is None:
            return self.mean + b @ self.components
        return self.mean[entries] + b @ self.components[:, entries]

    def reconstruct(self, x: torch.Tensor) -> torch.Tensor:
        """(…, D) data → (…, D) its projection onto the model, ``instance(project(x))``."""
        return self.instance(self.project(x))

    @property
    def floored_eigenvalues(self) -> torch.Tensor:
        """(K,) the eigenvalues floored at ``eps · λ₁`` (and the dtype's smallest normal number).

        The variances to divide by (Mahalanobis distances, whitening): a direction of
        (numerically) zero variance cannot produce inf or NaN.
        """
        finfo = torch.finfo(self.eigenvalues.dtype)
        floor = (finfo.eps * self.eigenvalues.max()).clamp_min(finfo.tiny) if self.n_components else finfo.tiny
        return self.eigenvalues.clamp_min(floor)

    def mahalanobis(self, b: torch.Tensor, squared: bool = False) -> torch.Tensor:
        """(…, K) weights → (…) Mahalanobis distance ``sqrt(Σ b_k² / λ_k)`` from the mean, λ floored
        (:attr:`floored_eigenvalues`)."""
        self._check(b, self.n_components, "b")
        d2 = (b.pow(2) / self.floored_eigenvalues).sum(-1)
        return d2 if squared else d2.sqrt()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Same as :meth:`project`."""
        return self.project(x)

    def _check(self, x: torch.Tensor, size: int, name: str) -> None:
        if x.dim() == 0 or x.shape[-1] != size:
            raise InputError(f"{name} must have shape (..., {size}), got {tuple(x.shape)}")
        if x.is_floating_point() and x.dtype != self.mean.dtype:
            raise InputError(f"{name} is {x.dtype} but the PCA model is {self.mean.dtype} (cast one with .to)")

    def extra_repr(self) -> str:
        return f"dim={self.dim}, n_components={self.n_components}"
