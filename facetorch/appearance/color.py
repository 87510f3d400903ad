"""Colour: RGB ↔ YIQ, and the polar (hue, saturation) form of the YIQ chroma plane.

Images are (B, 3, H, W) with RGB in [0, 1]. YIQ is the NTSC space as the FCC defined it (and
``colorsys`` implements it): ``Y = 0.30 R + 0.59 G + 0.11 B``, ``I = 0.74 (R − Y) − 0.27 (B − Y)``,
``Q = 0.48 (R − Y) + 0.41 (B − Y)``; the inverse is the exact matrix inverse, without clamping.
Chroma in polar form is ``sat = hypot(I, Q)``, ``hue = atan2(Q, I)`` ∈ (−π, π]. Hue is an angle:
:func:`circular_mean` averages it (weighted by saturation, so grey pixels do not count) and
:func:`wrap_angle` wraps differences to (−π, π]. Everything is differentiable except
:func:`hue_saturation` at ``I = Q = 0`` and :func:`wrap_angle` at the wrap points.

Example:
    >>> import torch
    >>> rgb = torch.rand(2, 3, 4, 5)
    >>> torch.allclose(yiq_to_rgb(rgb_to_yiq(rgb)), rgb, atol=1e-6)
    True
    >>> yiq = rgb_to_yiq(torch.tensor([1.0, 0.0, 0.0]).view(1, 3, 1, 1)).flatten()
    >>> [round(v, 4) for v in yiq.tolist()]
    [0.3, 0.599, 0.213]
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ..core.checks import check_shape

__all__ = [
    "RGB_TO_YIQ",
    "YIQ_TO_RGB",
    "rgb_to_yiq",
    "yiq_to_rgb",
    "RgbToYiq",
    "YiqToRgb",
    "hue_saturation",
    "iq_from_hue_saturation",
    "wrap_angle",
    "circular_mean",
]


def _rgb_to_yiq_matrix() -> torch.Tensor:
    y = torch.tensor([0.30, 0.59, 0.11], dtype=torch.float64)
    r_minus_y = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64) - y
    b_minus_y = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64) - y
    i = 0.74 * r_minus_y - 0.27 * b_minus_y
    q = 0.48 * r_minus_y + 0.41 * b_minus_y
    return torch.stack([y, i, q])


RGB_TO_YIQ: torch.Tensor = _rgb_to_yiq_matrix()
"""(3, 3) float64: ``yiq = RGB_TO_YIQ @ rgb`` (rows Y, I, Q)."""

YIQ_TO_RGB: torch.Tensor = torch.linalg.inv(RGB_TO_YIQ)
"""(3, 3) float64: the exact inverse of :data:`RGB_TO_YIQ`."""


def _apply(matrix: torch.Tensor, image: torch.Tensor, name: str) -> torch.Tensor:
    check_shape(image, ["*", "3", "H", "W"], name)
    m = matrix.to(device=image.device, dtype=image.dtype)
    return (m @ image.flatten(-2)).unflatten(-1, image.shape[-2:])  # one matrix product over the pixels


def rgb_to_yiq(image: torch.Tensor) -> torch.Tensor:
    """Convert RGB to YIQ.

    Args:
        image: (*, 3, H, W) RGB in [0, 1], floating point.

    Returns:
        (*, 3, H, W) channels Y ∈ [0, 1], I ∈ [−0.60, 0.60], Q ∈ [−0.53, 0.53].
    """
    return _apply(RGB_TO_YIQ, image, "image")


def yiq_to_rgb(yiq: torch.Tensor) -> torch.Tensor:
    """Convert YIQ to RGB (exact inverse of :func:`rgb_to_yiq`, not clamped).

    Args:
        yiq: (*, 3, H, W) channels Y, I, Q.

    Returns:
        (*, 3, H, W) RGB.
    """
    return _apply(YIQ_TO_RGB, yiq, "yiq")


class RgbToYiq(nn.Module):
    """Module form of :func:`rgb_to_yiq`: (*, 3, H, W) RGB → (*, 3, H, W) YIQ."""

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return rgb_to_yiq(image)


class YiqToRgb(nn.Module):
    """Module form of :func:`yiq_to_rgb`: (*, 3, H, W) YIQ → (*, 3, H, W) RGB."""

    def forward(self, yiq: torch.Tensor) -> torch.Tensor:
        return yiq_to_rgb(yiq)


def hue_saturation(i: torch.Tensor, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Polar form of the chroma plane.

    Args:
        i, q: (*) the I and Q channels (same shape).

    Returns:
        ``(hue, sat)``, each (*): ``hue = atan2(q, i)`` in (−π, π] (0 where
        ``i = q = 0``), ``sat = hypot(i, q)`` ≥ 0.

    Example:
        >>> import torch
        >>> hue, sat = hue_saturation(torch.tensor([0.0, -1.0]), torch.tensor([2.0, 0.0]))
        >>> hue.tolist(), sat.tolist()
        ([1.5707963705062866, 3.1415927410125732], [2.0, 1.0])
    """
    return torch.atan2(q, i), torch.hypot(i, q)


def iq_from_hue_saturation(hue: torch.Tensor, sat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse of :func:`hue_saturation`: ``(i, q) = sat · (cos hue, sin hue)``."""
    return sat * torch.cos(hue), sat * torch.sin(hue)


def wrap_angle(x: torch.Tensor) -> torch.Tensor:
    """Wrap angles (radians) to (−π, π].

    Example:
        >>> import math, torch
        >>> x = torch.tensor([math.pi, -math.pi, 3 * math.pi / 2, 0.5], dtype=torch.float64)
        >>> [round(v, 6) for v in wrap_angle(x).tolist()]
        [3.141593, 3.141593, -1.570796, 0.5]
    """
    return x - (2 * math.pi) * torch.ceil((x - math.pi) / (2 * math.pi))


def circular_mean(
    angles: torch.Tensor, weights: torch.Tensor | None = None, dim: int = 0, keepdim: bool = False
) -> torch.Tensor:
    """Circular (weighted) mean of angles: ``atan2(Σ w sin a, Σ w cos a)``.

    Args:
        angles: (*) radians.
        weights: broadcastable to ``angles``, ≥ 0 (e.g. the saturation); None for equal weights.
        dim: dimension to average over.
        keepdim: keep ``dim`` with size 1.

    Returns:
        ``angles`` reduced over ``dim``, in (−π, π]; 0 where all weights are 0
        or the angles cancel exactly.

    Example:
        >>> import math, torch
        >>> a = torch.tensor([math.pi - 0.1, -math.pi + 0.1])   # straddling ±π
        >>> round(abs(float(circular_mean(a))), 4)
        3.1416
    """
    sin, cos = torch.sin(angles), torch.cos(angles)
    if weights is not None:
        sin, cos = sin * weights, cos * weights
    return wrap_angle(torch.atan2(sin.sum(dim, keepdim=keepdim), cos.sum(dim, keepdim=keepdim)))
