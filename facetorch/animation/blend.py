r"""Putting a rendered face into a real frame: colour matched at the outline, the frame's detail kept.

:func:`match_seam` is gradient-domain (Poisson) cloning (Pérez et al. 2003): the face keeps its
gradients and takes the frame's values on its outline, i.e. it gains the membrane (harmonic)
interpolant of frame − face on the boundary. The difference is read on a ring just inside the
outline, ring pixels that differ too much (hair, background) are left out, and Laplace's equation
is solved on a coarse grid by cascadic multigrid (exact at 4 × 4, then Jacobi sweeps on each finer
grid from the coarser solution). :func:`detail_layer` is the frame's own high frequencies (frame −
its Gaussian blur), which replace the face's outside the mouth. README (video-realism) says why
not multi-band blending.

Example:
    >>> import torch
    >>> face, frame = torch.zeros(1, 3, 32, 32), torch.full((1, 3, 32, 32), 0.1)
    >>> alpha = torch.zeros(1, 1, 32, 32); alpha[..., 4:28, 4:28] = 1
    >>> offset = match_seam(face, frame, alpha, ring=2)
    >>> round(float(offset[0, 0, 16, 16]), 3)
    0.1
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F

__all__ = [
    "match_seam",
    "seam_offsets",
    "ring_differences",
    "coarse_offsets",
    "bilinear_matrix",
    "detail_layer",
    "ring_mask",
]

_COARSE = 32
"""Longest side of the grid the membrane is solved on."""

_SWEEPS = 30
"""Jacobi sweeps per multigrid level."""


def ring_mask(alpha: torch.Tensor, ring: int) -> torch.Tensor:
    """(B, 1, H, W) {0, 1}: pixels with ``alpha > 0.5`` that lie within ``ring`` px of its outside."""
    inside = alpha > 0.5
    outside = ~inside
    # the outside dilated by a (2 ring + 1)² square, a bool OR of shifted copies (rows, then columns);
    # the image's own border does not count as outside
    rows = outside.clone()
    for k in range(1, ring + 1):
        rows[..., k:, :] |= outside[..., :-k, :]
        rows[..., :-k, :] |= outside[..., k:, :]
    near = rows.clone()
    for k in range(1, ring + 1):
        near[..., k:] |= rows[..., :-k]
        near[..., :-k] |= rows[..., k:]
    return (inside & near).to(alpha.dtype)


def _jacobi(u: torch.Tensor, value: torch.Tensor, known: torch.Tensor, sweeps: int) -> torch.Tensor:
    """Sweeps of u ← mean of its 4 neighbours (borders replicated), held at ``value`` where ``known``.

    ``u``, ``value`` (B, C, h, w), ``known`` (B, 1 or C, h, w) bool. The sweeps run on the cells as
    rows (h·w, B·C), so that each neighbour is one row gather (no padded copy, few operations).
    """
    batch, channels, height, width = u.shape

    def rows(x: torch.Tensor) -> torch.Tensor:
        return x.expand(batch, channels, height, width).permute(2, 3, 0, 1).reshape(height * width, -1).contiguous()

    y, x = torch.arange(height).repeat_interleave(width), torch.arange(width).repeat(height)
    neighbours = (
        (y - 1).clamp_min(0) * width + x,
        (y + 1).clamp_max(height - 1) * width + x,
        y * width + (x - 1).clamp_min(0),
        y * width + (x + 1).clamp_max(width - 1),
    )
    free, fixed, cells = rows((~known).to(u.dtype) / 4), rows(torch.where(known, value, 0)), rows(u)
    for _ in range(sweeps):
        above, below, left, right = (cells.index_select(0, n) for n in neighbours)
        cells = torch.addcmul(fixed, free, above.add_(below).add_(left).add_(right))
    return cells.view(height, width, batch, channels).permute(2, 3, 0, 1)


def _membrane(weighted: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Harmonic interpolant (B, C, h, w) of ``weighted / weight`` where ``weight`` > 0, by cascadic multigrid."""
    height, width = weighted.shape[-2:]
    levels = []
    v, w = weighted, weight
    while True:
        levels.append((v, w))
        if max(v.shape[-2:]) <= 4:
            break
        v, w = F.avg_pool2d(v, 2, ceil_mode=True), F.avg_pool2d(w, 2, ceil_mode=True)
    u = None
    for v, w in reversed(levels):
        known = w > 1e-3
        target = v / w.clamp_min(1e-3)
        if u is None:
            fill = target.sum((-1, -2), keepdim=True) / known.sum((-1, -2), keepdim=True).clamp_min(1)
            u = torch.where(known, target, fill.expand_as(target))
            sweeps = 2 * _SWEEPS
        else:
            u = F.interpolate(u, size=v.shape[-2:], mode="bilinear", align_corners=False)
            sweeps = _SWEEPS
        u = _jacobi(u, target, known, sweeps)
    return F.interpolate(u, size=(height, width), mode="bilinear", align_corners=False)


def seam_offsets(
    face: torch.Tensor, frame: torch.Tensor, alpha: torch.Tensor, ring: int, tolerance: float = 0.15
) -> torch.Tensor:
    """:func:`match_seam`'s offset on its coarse grid, before the bilinear upsampling to (H, W).

    The grid's cells are ``f × f`` pixels, f = ⌈max(H, W) / 32⌉ (the last row and column of cells
    cut off by the image); each cell holds the mean of frame − face over its used ring pixels.
    Only the ring pixels are read (:func:`ring_differences`, then :func:`coarse_offsets`).

    Returns:
        (B, 3, ⌈H / f⌉, ⌈W / f⌉); 0 for a frame with no usable ring pixel.
    """
    return coarse_offsets(ring_differences(face, frame, alpha, ring, tolerance), face.shape)


def ring_differences(
    face: torch.Tensor, frame: torch.Tensor, alpha: torch.Tensor, ring: int, tolerance: float = 0.15
) -> tuple[torch.Tensor, ...]:
    """The used ring pixels of :func:`seam_offsets`: frame, row, column (n,) long and frame − face (n, C) there."""
    b, y, x = (ring_mask(alpha, max(int(ring), 1))[:, 0] > 0).nonzero(as_tuple=True)
    diff = frame[b, :, y, x] - face[b, :, y, x]  # (n, C) at the ring pixels
    used = (diff.abs().mean(1) <= tolerance).nonzero().squeeze(1)  # found once, not by each of four masks
    return b[used], y[used], x[used], diff[used]


def coarse_offsets(samples: Sequence[torch.Tensor], shape: Sequence[int]) -> torch.Tensor:
    """:func:`seam_offsets` from the ring pixels ``samples`` (:func:`ring_differences`) of a (B, C, H, W) crop.

    The frames are independent: the samples of a block of frames, their frame numbers offset,
    give the block's rows of the batch's grid.
    """
    b, y, x, diff = samples
    batch, channels, height, width = shape
    factor = max(1, math.ceil(max(height, width) / _COARSE))
    rows, cols = math.ceil(height / factor), math.ceil(width / factor)
    if not b.numel():
        return diff.new_zeros(batch, channels, rows, cols)
    cell = (b * rows + y // factor) * cols + x // factor
    summed = diff.new_zeros(batch * rows * cols, channels).index_add_(0, cell, diff)
    count = diff.new_zeros(batch * rows * cols).index_add_(0, cell, torch.ones_like(diff[:, 0]))
    # the average pool's weights: a cell's pixels inside the image
    span = torch.arange(max(rows, cols), dtype=diff.dtype, device=diff.device) * factor
    size = (height - span[:rows]).clamp(max=factor)[:, None] * (width - span[:cols]).clamp(max=factor)
    summed = summed.view(batch, rows, cols, channels).permute(0, 3, 1, 2) / size
    count = count.view(batch, 1, rows, cols) / size
    coarse = _membrane(summed, count)
    return coarse * (count.flatten(1) > 0).any(1).to(coarse.dtype)[:, None, None, None]


def match_seam(
    face: torch.Tensor, frame: torch.Tensor, alpha: torch.Tensor, ring: int, tolerance: float = 0.15
) -> torch.Tensor:
    """The smooth offset that matches a face's colour to a frame's along the face's outline.

    Args:
        face: (B, 3, H, W) the rendered face (any scale; ``tolerance`` is in its units).
        frame: (B, 3, H, W) the frame it goes into, same scale.
        alpha: (B, 1, H, W) the face's coverage; its outline is where it crosses 0.5.
        ring: width in pixels of the ring inside the outline where the difference is read.
        tolerance: ring pixels whose mean |frame − face| over the channels exceeds this are
            not used (what is there is not the same skin).

    Returns:
        (B, 3, H, W) offset to add to ``face``: harmonic inside, equal to frame − face on the
        ring (where used); 0 for a frame with no usable ring pixel. It is :func:`seam_offsets`
        upsampled bilinearly (:func:`bilinear_matrix`).
    """
    coarse = seam_offsets(face, frame, alpha, ring, tolerance)
    rows, cols = (bilinear_matrix(n, m, face.dtype) for n, m in zip(coarse.shape[-2:], face.shape[-2:], strict=True))
    return rows @ coarse @ cols.T


def bilinear_matrix(n_in: int, n_out: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(n_out, n_in) the weights of bilinear resampling along one axis, as ``F.interpolate`` (``align_corners=False``).

    Output sample i reads the input at s = (i + ½) · n_in / n_out − ½ (at least 0), between
    ⌊s⌋ and ⌊s⌋ + 1 (the last sample repeated). ``rows @ image @ colsᵀ`` resamples an image;
    a slice of the rows gives a window of the output at the cost of that window alone.
    """
    at = ((torch.arange(n_out, dtype=torch.float64) + 0.5) * (n_in / n_out) - 0.5).clamp_min(0)
    low = at.floor().long().clamp_max(n_in - 1)
    step = (at - low).to(dtype)
    weights = torch.zeros(n_out, n_in, dtype=dtype)
    out = torch.arange(n_out)
    weights.index_put_((out, low), 1 - step, accumulate=True)
    weights.index_put_((out, (low + 1).clamp_max(n_in - 1)), step, accumulate=True)
    return weights


def detail_layer(image: torch.Tensor, sigma: float) -> torch.Tensor:
    """(B, C, H, W) → its high frequencies: the image minus its Gaussian blur of σ = ``sigma`` px.

    The blur is ``kornia.filters.gaussian_blur2d``'s (2⌈3σ⌉ + 1 taps, edges replicated), taken
    as banded matrix products, :data:`_BAND` rows or columns of the output at a time (faster on
    the CPU than the convolution; README, speed).
    """
    *_, height, width = image.shape
    flat = image.reshape(-1, height, width)
    radius = math.ceil(3 * sigma)
    across, down = (_blur_matrix(n, float(sigma), image.dtype) for n in (width, height))
    rows = torch.empty_like(flat)
    for a in range(0, width, _BAND):
        b, lo, hi = min(a + _BAND, width), max(a - radius, 0), min(a + _BAND + radius, width)
        rows[..., a:b] = flat[..., lo:hi] @ across[a:b, lo:hi].T
    blurred = torch.empty_like(flat)
    for a in range(0, height, _BAND):
        b, lo, hi = min(a + _BAND, height), max(a - radius, 0), min(a + _BAND + radius, height)
        blurred[:, a:b] = down[a:b, lo:hi] @ rows[:, lo:hi]
    return image - blurred.view_as(image)


_BAND = 32
"""Output rows or columns per matrix product of :func:`detail_layer`'s blur."""


@functools.lru_cache(maxsize=16)
def _blur_matrix(n: int, sigma: float, dtype: torch.dtype) -> torch.Tensor:
    """(n, n) banded: ``(M @ v)[i] = Σ_j g_j v[clamp(i + j, 0, n − 1)]``, g the normalised Gaussian of σ on −r … r."""
    radius = math.ceil(3 * sigma)
    offsets = torch.arange(-radius, radius + 1)
    taps = torch.exp(-(offsets.double() ** 2) / (2 * sigma**2))
    rows = torch.arange(n)[:, None].expand(-1, offsets.numel())
    matrix = torch.zeros(n, n, dtype=torch.float64)
    matrix.index_put_((rows, (rows + offsets).clamp(0, n - 1)), (taps / taps.sum()).expand_as(rows), accumulate=True)
    return matrix.to(dtype)
