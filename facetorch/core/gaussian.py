r"""Full-covariance Gaussians: the Cholesky factor, Mahalanobis distances, log densities, weighted fits.

Every Mahalanobis distance in facetorch goes through this module. With ``Σ_k = L_k L_kᵀ``
(:func:`cholesky`, factored once per use) and ``P_k = Σ_k⁻¹``:

* :func:`mahalanobis`: the (..., K) table ``(x − μ_k)ᵀ P_k (x − μ_k)`` of frames against K states;
* :func:`gaussian_log_prob`: ``−½ [D log 2π + log|Σ_k| + that distance]``, the same kernel;
* :func:`whitening`: ``W_k = L_k⁻ᵀ`` with ``P_k = W_k W_kᵀ``, so that ``|(x − y) W_k|²`` is the
  distance between two frames in state k's metric (the trellis's distances);
* :func:`gaussian_mstep`: weighted maximum-likelihood Gaussians with a relative covariance floor.

The table is one matrix product of each frame's D(D + 3)/2 quadratic monomials (``z_i z_j``,
i ≤ j, then z; frames relative to the centre of the means) with a fixed (D(D + 3)/2, K)
matrix, in cache-sized blocks of frames (``_BLOCK``).

Example:
    >>> import torch
    >>> means, covars = torch.zeros(1, 2), 4 * torch.eye(2)[None]
    >>> mahalanobis(torch.tensor([[2.0, 0.0]]), means, cholesky(covars))
    tensor([[1.]])
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..errors import InputError
from .checks import check_shape

__all__ = ["cholesky", "whitening", "mahalanobis", "gaussian_log_prob", "gaussian_mstep"]

_BLOCK = 1 << 18
"""Elements of the block of monomials (frames × D(D + 3)/2) built at once: it stays in cache."""


def cholesky(covars: Tensor, name: str = "covars") -> Tensor:
    """Lower Cholesky factors L (K, D, D) of covariances (K, D, D), ``Σ_k = L_k L_kᵀ``.

    Raises:
        InputError: ``"{name}[k] is not positive definite"`` for the first such k.

    Example:
        >>> cholesky(4 * torch.eye(2)[None])
        tensor([[[2., 0.],
                 [0., 2.]]])
    """
    check_shape(covars, ["K", "D", "D"], name)
    chol, info = torch.linalg.cholesky_ex(covars)
    if bool((info > 0).any()):
        raise InputError(f"{name}[{int(info.nonzero()[0])}] is not positive definite")
    return chol


def whitening(chol: Tensor) -> Tensor:
    """W (K, D, D) = L⁻ᵀ from Cholesky factors L (K, D, D): ``Σ⁻¹ = W Wᵀ``, so for row vectors
    ``|(x − y) W_k|² = (x − y)ᵀ Σ_k⁻¹ (x − y)``.

    Example:
        >>> x = torch.tensor([[2.0, 0.0]])
        >>> (x @ whitening(cholesky(4 * torch.eye(2)[None]))[0]).square().sum()
        tensor(1.)
    """
    check_shape(chol, ["K", "D", "D"], "chol")
    eye = torch.eye(chol.shape[-1], dtype=chol.dtype, device=chol.device).expand_as(chol)
    return torch.linalg.solve_triangular(chol, eye, upper=False).mT


def mahalanobis(x: Tensor, means: Tensor, chol: Tensor) -> Tensor:
    """Squared Mahalanobis distances of frames to K states, each under its own covariance.

    Args:
        x: (..., D) frames.
        means: (K, D) state means.
        chol: (K, D, D) Cholesky factors of the state covariances (:func:`cholesky`).

    Returns:
        (..., K) ``(x − μ_k)ᵀ Σ_k⁻¹ (x − μ_k)``.

    Raises:
        InputError: on shapes that do not agree or dtypes that differ.
    """
    return _quadratic_table(x, means, chol, scale=1.0, const=None)


def gaussian_log_prob(x: Tensor, means: Tensor, covars: Tensor) -> Tensor:
    """Log densities of frames under K full-covariance Gaussians.

    Args:
        x: (..., D) frames, e.g. (B, T, D) or (N, D).
        means: (K, D).
        covars: (K, D, D) symmetric positive definite.

    Returns:
        (..., K) log N(x | μ_k, Σ_k) = −½ [D log 2π + log|Σ_k| + :func:`mahalanobis`]. The
        monomial expansion (module docstring) loses a little more to rounding than whitening
        by L_k⁻¹ would, but only for states far from the frame, whose densities are negligible
        anyway. Differentiable in x, means and covars.

    Raises:
        InputError: on shape mismatches or a covariance that is not positive definite.
    """
    check_shape(means, ["K", "D"], "means")
    k, d = means.shape
    check_shape(covars, [str(k), str(d), str(d)], "covars")
    chol = cholesky(covars)
    log_det = 2 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    return _quadratic_table(x, means, chol, scale=-0.5, const=d * math.log(2 * math.pi) + log_det)


def _quadratic_table(x: Tensor, means: Tensor, chol: Tensor, scale: float, const: Tensor | None) -> Tensor:
    """``scale · (const_k + (x − μ_k)ᵀ P_k (x − μ_k))`` (..., K) by the monomial expansion.

    With frames and means relative to the centre c of the means (z = x − c, ν_k = μ_k − c)::

        (z − ν)ᵀ P (z − ν) = Σ_{i≤j} (2 − [i = j]) P_ij z_i z_j − 2 νᵀP z + νᵀP ν
    """
    check_shape(means, ["K", "D"], "means")
    k, d = means.shape
    check_shape(chol, [str(k), str(d), str(d)], "chol")
    check_shape(x, ["*", str(d)], "x")
    if not x.dtype == means.dtype == chol.dtype:
        raise InputError(f"x, means and covariances must share a dtype, got {x.dtype}, {means.dtype}, {chol.dtype}")
    prec = torch.cholesky_inverse(chol)  # P_k (K, D, D)
    centre = means.mean(0)
    nu = means - centre
    p_nu = (prec @ nu[..., None])[..., 0]  # P_k ν_k (K, D)
    i, j = torch.triu_indices(d, d, device=x.device)
    quadratic = prec[:, i, j] * torch.where(i == j, 1.0, 2.0).to(prec.dtype)  # (K, D(D+1)/2)
    weight = torch.cat([quadratic, -2 * p_nu], 1).T  # (D(D+3)/2, K)
    own = (nu * p_nu).sum(-1)
    if scale != 1.0:
        weight = scale * weight
    bias = scale * (own if const is None else const + own)
    flat = x.reshape(-1, d)
    if torch.is_grad_enabled() and (x.requires_grad or means.requires_grad or chol.requires_grad):
        # autograd cannot record the in-place blocks below: one product instead
        return torch.addmm(bias, _monomials(flat - centre), weight).view(*x.shape[:-1], k)
    out = flat.new_empty(flat.shape[0], k)
    n_quad = d * (d + 1) // 2
    chunks = _chunks(len(flat), n_quad + d)
    block = flat.new_empty(len(flat[chunks[0]]) if chunks else 0, n_quad + d)  # reused by every chunk
    for rows in chunks:
        m = block[: len(flat[rows])]
        _monomials(torch.sub(flat[rows], centre, out=m[:, n_quad:]), out=m)
        torch.addmm(bias, m, weight, out=out[rows])
    return out.view(*x.shape[:-1], k)


def _chunks(n: int, per_row: int) -> list[slice]:
    """Slices of n rows, each holding at most ``_BLOCK`` elements of per_row each (at least one row)."""
    step = max(1, _BLOCK // max(1, per_row))
    return [slice(i, i + step) for i in range(0, n, step)]


def _monomials(z: Tensor, out: Tensor | None = None) -> Tensor:
    """The D(D + 3)/2 monomials (n, ·) of frames z (n, D): z_a z_b for a ≤ b (row-major), then z.

    With ``out`` (n, D(D + 3)/2), written into it in place (autograd cannot record that); ``z``
    may then be ``out``'s own last D columns.
    """
    d = z.shape[1]
    if out is None:
        return torch.cat([z[:, a : a + 1] * z[:, a:] for a in range(d)] + [z], 1)
    col = 0
    for a in range(d):
        torch.mul(z[:, a : a + 1], z[:, a:], out=out[:, col : col + d - a])
        col += d - a
    out[:, col:].copy_(z)
    return out


def _floor_scale(x: Tensor, row_weights: Tensor) -> Tensor:
    """Per-feature variance (D,) of weighted frames, the unit of the covariance floor."""
    total = row_weights.sum().clamp_min(torch.finfo(x.dtype).tiny)
    mean = row_weights @ x / total
    var = row_weights @ (x - mean).square() / total
    eps = torch.finfo(x.dtype).eps
    noise = (16 * eps * (1 + mean.abs().max())) ** 2  # variance of a constant feature after rounding
    top = var.max()
    if top <= noise:
        return torch.ones_like(var)
    return torch.where(var > noise, var, top)


def gaussian_mstep(
    x: Tensor, weights: Tensor, covar_floor: float = 1e-3, diagonal: bool = False
) -> tuple[Tensor, Tensor]:
    """Weighted maximum-likelihood Gaussians with a relative covariance floor.

    Args:
        x: (N, D) frames.
        weights: (N, K) non-negative weights, typically posteriors γ (rows of padding = 0).
        covar_floor: every covariance is kept ⪰ covar_floor · diag(σ²), σ² the variance of
            each feature over the weighted frames: clipping the eigenvalues of the
            data-scaled covariance at it is the exact maximiser under that constraint; ≥ 0.
        diagonal: diagonal covariances (each feature's weighted variance, clipped at the same
            floor: the maximiser among diagonal Gaussians), still returned as (K, D, D).

    Returns:
        means (K, D), covars (K, D, D). A state of (almost) zero total weight gets the
        pooled mean and covariance of all frames (each weighted by its total weight).
    """
    check_shape(x, ["N", "D"], "x")
    check_shape(weights, [str(x.shape[0]), "K"], "weights")
    if covar_floor < 0:
        raise InputError(f"covar_floor must be >= 0, got {covar_floor}")
    n, d = x.shape
    k = weights.shape[1]
    row = weights.sum(1)
    scale = _floor_scale(x, row)
    empty = weights.sum(0) <= torch.finfo(x.dtype).eps * row.sum()
    safe = torch.where(empty, row[:, None], weights)  # empty states: the pooled estimate
    safe_mass = safe.sum(0).clamp_min(torch.finfo(x.dtype).tiny)
    # first and second moments about the pooled mean c of all states at once, as one product of
    # weights and monomials (z_a z_b for a ≤ b, z) per block; Σ_k = E_k[(x − c)(x − c)ᵀ] −
    # (μ_k − c)(μ_k − c)ᵀ cancels for a narrow state far from c, so the sums are taken in float64
    wide = torch.promote_types(x.dtype, torch.float64)
    centre = (row @ x / row.sum().clamp_min(torch.finfo(x.dtype).tiny)).to(wide)
    n_quad = d * (d + 1) // 2
    moments = torch.zeros(k, n_quad + d, dtype=wide, device=x.device)
    for rows in _chunks(n, n_quad + d):
        moments.addmm_(safe[rows].T.to(wide), _monomials(x[rows].to(wide) - centre))
    moments /= safe_mass.to(wide)[:, None]
    nu = moments[:, n_quad:]
    i, j = torch.triu_indices(d, d, device=x.device)
    second = moments.new_empty(k, d, d)
    second[:, i, j] = moments[:, :n_quad]
    second[:, j, i] = moments[:, :n_quad]
    covars = second - nu[:, :, None] * nu[:, None, :]
    if diagonal:
        variances = torch.maximum(torch.diagonal(covars, dim1=-2, dim2=-1), covar_floor * scale.to(wide))
        return (centre + nu).to(x.dtype), torch.diag_embed(variances).to(x.dtype)
    root = scale.to(wide).sqrt()
    unit = root[:, None] * root[None, :]
    evals, evecs = torch.linalg.eigh(covars / unit)
    covars = (evecs * evals.clamp_min(covar_floor)[..., None, :]) @ evecs.mT * unit
    return (centre + nu).to(x.dtype), ((covars + covars.mT) / 2).to(x.dtype)
