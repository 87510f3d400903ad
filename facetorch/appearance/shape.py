"""Rigid shape alignment: Procrustes with rotation and translation, never scale.

A shape is (N, 2) landmark points x, y; a batch is (B, N, 2). Scale is kept (for the mouth it
*is* the shape information). A pose ``(R, t)`` maps image coordinates to the aligned frame, points
as row vectors: ``aligned = source @ Rᵀ + t`` with ``R = [[cos θ, −sin θ], [sin θ, cos θ]]``;
:func:`place` is its inverse. Weighted 2-D Procrustes is closed-form (centred points s̃, ỹ):
``θ = atan2(Σ wₙ s̃ₙ × ỹₙ, Σ wₙ s̃ₙ · ỹₙ)``, ``t = ȳ − R s̄`` (no SVD, never a reflection).
:func:`generalized_procrustes` aligns a set to its own mean, centred at the origin and turned
back onto the first shape each round so the frame cannot drift.

Example:
    >>> import math, torch
    >>> square = torch.tensor([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    >>> c, s = math.cos(0.3), math.sin(0.3)
    >>> moved = square @ torch.tensor([[c, -s], [s, c]]).T + torch.tensor([5.0, -1.0])
    >>> aligned, rotation, translation = procrustes(moved[None], square)
    >>> torch.allclose(aligned[0], square, atol=1e-5)
    True
    >>> torch.allclose(place(aligned, rotation, translation)[0], moved, atol=1e-5)
    True
"""

from __future__ import annotations

import torch

from ..core.checks import check_finite, check_shape
from ..errors import InputError

__all__ = [
    "rotation_matrix",
    "rotation_angle",
    "procrustes",
    "similarity",
    "generalized_procrustes",
    "place",
    "inside_image",
]


def rotation_matrix(angle: torch.Tensor) -> torch.Tensor:
    """(*) angles in radians → (*, 2, 2) rotations ``[[cos, −sin], [sin, cos]]``."""
    c, s = torch.cos(angle), torch.sin(angle)
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def rotation_angle(rotation: torch.Tensor) -> torch.Tensor:
    """(*, 2, 2) rotations → (*) angles in (−π, π]."""
    return torch.atan2(rotation[..., 1, 0], rotation[..., 0, 0])


def _centroid(points: torch.Tensor, weights: torch.Tensor | None) -> torch.Tensor:
    if weights is None:
        return points.mean(-2)
    return (points * weights[..., None]).sum(-2) / weights.sum(-1, keepdim=True)


def procrustes(
    source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rigidly align shapes to a target (rotation + translation, no scale).

    Args:
        source: (B, N, 2) shapes to align.
        target: (N, 2) or (1, N, 2) one target for all, or (B, N, 2) one per shape.
        weights: optional (N,) or (1, N) for all, or (B, N) per shape: non-negative point
            weights, not all 0 for any shape.

    Returns:
        ``(aligned, rotation, translation)``: (B, N, 2) ``source @ Rᵀ + t``,
        (B, 2, 2) R and (B, 2) t minimising the weighted squared distance to ``target``.

    Raises:
        InputError: on wrong shapes, non-finite points, or weights that are negative,
            non-finite or all 0 for a shape.
    """
    check_shape(source, ["B", "N", "2"], "source")
    check_shape(target, ["*", "N", "2"], "target")
    check_finite(source, "source")
    check_finite(target, "target")
    batch, n = source.shape[0], source.shape[1]
    if target.shape[-2] != n or target.dim() > 3 or (target.dim() == 3 and target.shape[0] not in (1, batch)):
        raise InputError(
            f"target must have shape (N, 2) or (B, N, 2), B 1 or that of source {tuple(source.shape)}, "
            f"got {tuple(target.shape)}"
        )
    if weights is not None:
        if (
            weights.dim() not in (1, 2)
            or weights.shape[-1] != n
            or (weights.dim() == 2 and weights.shape[0] not in (1, batch))
        ):
            raise InputError(
                f"weights must have shape (N,) or (B, N), B 1 or that of source {tuple(source.shape)}, "
                f"got {tuple(weights.shape)}"
            )
        if not bool(((weights >= 0) & weights.isfinite()).all() and (weights.sum(-1) > 0).all()):
            raise InputError("weights must be finite and ≥ 0, and not all 0 for any shape")
    src_c = _centroid(source, weights)
    tgt_c = _centroid(target, weights)
    s = source - src_c[..., None, :]
    y = target - tgt_c[..., None, :]
    cross = s[..., 0] * y[..., 1] - s[..., 1] * y[..., 0]
    dot = (s * y).sum(-1)
    if weights is not None:
        cross, dot = cross * weights, dot * weights
    rotation = rotation_matrix(torch.atan2(cross.sum(-1), dot.sum(-1)))
    translation = tgt_c.expand_as(src_c) - (rotation @ src_c[..., None])[..., 0]
    aligned = source @ rotation.transpose(-1, -2) + translation[..., None, :]
    return aligned, rotation, translation


def similarity(source: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares similarity (rotation, uniform scale, translation) of shapes onto targets.

    The one place scale is fitted: to put a model's shape onto another image's face
    (:mod:`facetorch.animation.plates`), never to align training shapes. In 2-D the
    Umeyama solution has a closed form: with centred points s̃, ỹ, ``a = Σ s̃·ỹ``,
    ``b = Σ s̃ × ỹ``, ``sR = [[a, −b], [b, a]] / Σ‖s̃‖²``.

    Args:
        source: (B, N, 2) shapes.
        target: (B, N, 2) the points they should land on.

    Returns:
        ``(linear, translation)``: (B, 2, 2) ``s·R`` and (B, 2) ``t`` minimising
        ``Σ ‖s·R·sₙ + t − yₙ‖²``; apply as ``source @ linearᵀ + t``.

    Raises:
        InputError: on wrong shapes, non-finite points, or a source collapsed to one point.

    Example:
        >>> sq = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]])
        >>> linear, t = similarity(sq, 2 * sq + 3)
        >>> (linear[0] + 0.0).tolist(), t[0].tolist()  # + 0.0: no negative zero
        ([[2.0, 0.0], [0.0, 2.0]], [3.0, 3.0])
    """
    check_shape(source, ["B", "N", "2"], "source")
    check_shape(target, ["B", "N", "2"], "target")
    check_finite(source, "source")
    check_finite(target, "target")
    src_c, tgt_c = source.mean(-2), target.mean(-2)
    s, y = source - src_c[:, None], target - tgt_c[:, None]
    norm = s.square().sum((-1, -2))
    if bool((norm == 0).any()):
        raise InputError("similarity: a source shape has all its points at one place")
    a = (s * y).sum((-1, -2)) / norm
    b = (s[..., 0] * y[..., 1] - s[..., 1] * y[..., 0]).sum(-1) / norm
    linear = torch.stack([torch.stack([a, -b], -1), torch.stack([b, a], -1)], -2)
    return linear, tgt_c - (linear @ src_c[..., None])[..., 0]


def place(shape: torch.Tensor, rotation: torch.Tensor, translation: torch.Tensor) -> torch.Tensor:
    """Inverse of an alignment: put aligned-frame shapes back into the image.

    Args:
        shape: (B, N, 2) shapes in the aligned frame.
        rotation: (B, 2, 2) or (2, 2) the R of the pose (image → aligned).
        translation: (B, 2) or (2,) the t of the pose.

    Returns:
        (B, N, 2) ``(shape − t) @ R``, i.e. the source of ``aligned = source @ Rᵀ + t``.
    """
    check_shape(shape, ["B", "N", "2"], "shape")
    return (shape - translation[..., None, :]) @ rotation


def generalized_procrustes(
    shapes: torch.Tensor, max_iter: int = 100, tol: float = 1e-7
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Generalised (rigid) Procrustes analysis of a training set.

    Args:
        shapes: (T, N, 2) training shapes, T ≥ 1.
        max_iter: most alignment / mean re-estimation rounds.
        tol: stop once the mean moves less than ``tol`` × its RMS radius.

    Returns:
        ``(aligned, mean, rotation, translation)``: (T, N, 2) shapes aligned to
        the mean, (N, 2) the mean (centred at the origin, oriented like
        ``shapes[0]``), (T, 2, 2) and (T, 2) the poses (``aligned = shapes @ Rᵀ + t``).

    Raises:
        InputError: on wrong shapes, non-finite points or a shape collapsed to one point.
    """
    check_shape(shapes, ["T", "N", "2"], "shapes")
    check_finite(shapes, "shapes")
    if shapes.shape[0] == 0:
        raise InputError("shapes must hold at least one shape, got 0")
    reference = shapes[0] - shapes[0].mean(0)
    radius = reference.pow(2).sum(-1).mean().sqrt()
    if float(radius) == 0.0:
        raise InputError("shapes[0] has all its points at one place; cannot define an orientation")
    mean = reference
    for _ in range(max_iter):
        aligned, _, _ = procrustes(shapes, mean)
        new_mean = aligned.mean(0)
        new_mean = procrustes(new_mean[None], reference)[0][0]
        moved = (new_mean - mean).pow(2).sum(-1).mean().sqrt()
        mean = new_mean
        if float(moved) <= tol * float(radius):
            break
    aligned, rotation, translation = procrustes(shapes, mean)
    return aligned, mean, rotation, translation


def inside_image(points: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Whether every point of each shape is finite and within an image's extent.

    Pixel centres are at integer coordinates, so the extent of an ``(H, W)`` image is
    ``[-0.5, W − 0.5] × [-0.5, H − 0.5]``; NaN compares False.

    Args:
        points: (..., N, 2) pixel x, y.
        size: (H, W) of the image.

    Returns:
        (...) bool.

    Example:
        >>> inside_image(torch.tensor([[[0.0, 0.0], [3.5, 1.0]], [[0.0, 0.0], [3.6, 1.0]]]), (2, 4))
        tensor([ True, False])
    """
    height, width = int(size[0]), int(size[1])
    x, y = points[..., 0], points[..., 1]
    return ((x >= -0.5) & (x <= width - 0.5) & (y >= -0.5) & (y <= height - 0.5)).all(-1)
