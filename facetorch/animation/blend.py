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

import math

import torch
import torch.nn.functional as F
from kornia.filters import gaussian_blur2d

__all__ = ["match_seam", "detail_layer", "ring_mask"]

_COARSE = 32
"""Longest side of the grid the membrane is solved on."""

_SWEEPS = 30
"""Jacobi sweeps per multigrid level."""


def ring_mask(alpha: torch.Tensor, ring: int) -> torch.Tensor:
    """(B, 1, H, W) {0, 1}: pixels with ``alpha > 0.5`` that lie within ``ring`` px of its outside."""
    inside = (alpha > 0.5).to(alpha.dtype)
    size = 2 * ring + 1  # a square window's maximum is its rows' maximum of its columns' maximum
    outside = F.max_pool2d(1 - inside, (size, 1), stride=1, padding=(ring, 0))
    outside = F.max_pool2d(outside, (1, size), stride=1, padding=(0, ring))
    return inside - (1 - outside)


def _jacobi(u: torch.Tensor, value: torch.Tensor, known: torch.Tensor, sweeps: int) -> torch.Tensor:
    """Sweeps of u ← mean of its 4 neighbours (borders replicated), held at ``value`` where ``known``."""
    mean = torch.empty_like(u)
    for _ in range(sweeps):  # the four shifted neighbours summed in place, as a replicate pad would give them
        mean[..., 1:, :] = u[..., :-1, :]
        mean[..., :1, :] = u[..., :1, :]
        mean[..., :-1, :] += u[..., 1:, :]
        mean[..., -1:, :] += u[..., -1:, :]
        mean[..., :, 1:] += u[..., :, :-1]
        mean[..., :, :1] += u[..., :, :1]
        mean[..., :, :-1] += u[..., :, 1:]
        mean[..., :, -1:] += u[..., :, -1:]
        u = torch.where(known, value, mean / 4)
    return u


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
        ring (where used); 0 for a frame with no usable ring pixel.
    """
    diff = frame - face
    weight = ring_mask(alpha, max(int(ring), 1)) * (diff.abs().mean(1, keepdim=True) <= tolerance).to(diff.dtype)
    if not bool(weight.any()):
        return torch.zeros_like(face)
    factor = max(1, math.ceil(max(face.shape[-2:]) / _COARSE))
    coarse = _membrane(
        F.avg_pool2d(diff * weight, factor, ceil_mode=True), F.avg_pool2d(weight, factor, ceil_mode=True)
    )
    offset = F.interpolate(coarse, size=face.shape[-2:], mode="bilinear", align_corners=False)
    return offset * weight.flatten(1).any(1).to(offset.dtype)[:, None, None, None]


def detail_layer(image: torch.Tensor, sigma: float) -> torch.Tensor:
    """(B, C, H, W) → its high frequencies: the image minus its Gaussian blur of σ = ``sigma`` px."""
    size = 2 * math.ceil(3 * sigma) + 1
    return image - gaussian_blur2d(image, (size, size), (sigma, sigma), border_type="replicate")
