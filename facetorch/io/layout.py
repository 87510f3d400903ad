"""Landmark layouts: the 68-point iBUG / Multi-PIE layout and its facial regions.

A layout names the landmark points of a face and groups them into regions.
Regions are what the hierarchy's nodes are built from (face = all points,
mouth = points 48–67, ...). Indices are 0-based.

Example:
    >>> from facetorch.io.layout import IBUG68
    >>> IBUG68.n_points, IBUG68.regions["mouth"][:3]
    (68, (48, 49, 50))
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from ..errors import InputError

if TYPE_CHECKING:
    import torch

__all__ = ["Layout", "IBUG68", "get_layout", "mouth_opening"]


@dataclass(frozen=True)
class Layout:
    """A named landmark layout.

    Attributes:
        name: layout identifier stored in corpora and model files.
        n_points: number of landmarks L.
        regions: region name → tuple of point indices (0-based, in layout order).
    """

    name: str
    n_points: int
    regions: dict[str, tuple[int, ...]] = field(default_factory=dict)

    def region(self, name: str) -> tuple[int, ...]:
        """Point indices of a region; raises ``KeyError`` naming the known regions."""
        try:
            return self.regions[name]
        except KeyError:
            raise KeyError(f"layout {self.name!r} has no region {name!r}; known: {sorted(self.regions)}") from None


def _r(a: int, b: int) -> tuple[int, ...]:
    return tuple(range(a, b))


IBUG68 = Layout(
    name="ibug68",
    n_points=68,
    regions={
        "face": _r(0, 68),
        "jaw": _r(0, 17),
        "right_brow": _r(17, 22),  # subject's right = image left
        "left_brow": _r(22, 27),
        "brows": _r(17, 27),
        "nose": _r(27, 36),
        "right_eye": _r(36, 42),
        "left_eye": _r(42, 48),
        "eyes": _r(36, 48),
        "mouth": _r(48, 68),
        "outer_lip": _r(48, 60),
        "inner_lip": _r(60, 68),
    },
)

_LAYOUTS = {IBUG68.name: IBUG68}


def get_layout(name: str) -> Layout:
    """Look a layout up by name (``"ibug68"``)."""
    try:
        return _LAYOUTS[name]
    except KeyError:
        raise KeyError(f"unknown landmark layout {name!r}; known: {sorted(_LAYOUTS)}") from None


def mouth_opening(landmarks: torch.Tensor) -> torch.Tensor:
    """Mouth opening of iBUG-68 landmarks: mean inner-lip gap divided by mouth width.

    The inner-lip gap is the mean distance of the three vertical inner-lip pairs
    (61, 67), (62, 66), (63, 65); the width is the distance between the mouth
    corners (48, 54). Scale-free, so it compares across speakers and image sizes.
    A mouth whose corners coincide has no width, so no opening ratio: it is refused
    rather than returned as inf or NaN.

    Args:
        landmarks: (..., 68, 2) pixel x, y of the whole layout, or (..., 20, 2) the mouth
            region alone (points 48–67 renumbered 0–19, as a mouth model's shapes are).

    Returns:
        (...) opening ratio (0 for closed lips); NaN where the landmarks are NaN (a
        corpus's frames without a face).

    Raises:
        InputError: landmarks of another shape, or a mouth of zero width.

    Example:
        >>> import torch
        >>> pts = torch.zeros(68, 2)
        >>> pts[48], pts[54] = torch.tensor([0.0, 0.0]), torch.tensor([10.0, 0.0])
        >>> for top, bottom in [(61, 67), (62, 66), (63, 65)]:
        ...     pts[top], pts[bottom] = torch.tensor([5.0, -1.0]), torch.tensor([5.0, 1.0])
        >>> round(float(mouth_opening(pts)), 6), round(float(mouth_opening(pts[48:])), 6)
        (0.2, 0.2)
        >>> mouth_opening(torch.stack([pts, torch.zeros(68, 2)]))
        Traceback (most recent call last):
        ...
        facetorch.errors.InputError: mouth_opening: 1 of 2 shapes have their mouth corners at one point (zero width)
    """
    import torch

    n = landmarks.shape[-2] if landmarks.ndim >= 2 else 0
    if n not in (68, 20) or landmarks.shape[-1] != 2:
        raise InputError(f"mouth_opening needs (..., 68, 2) or (..., 20, 2) landmarks, got {tuple(landmarks.shape)}")
    o = 48 if n == 68 else 0
    upper = landmarks[..., [o + 13, o + 14, o + 15], :]
    lower = landmarks[..., [o + 19, o + 18, o + 17], :]
    gap = torch.linalg.vector_norm(upper - lower, dim=-1).mean(-1)
    width = torch.linalg.vector_norm(landmarks[..., o + 6, :] - landmarks[..., o, :], dim=-1)
    closed = width == 0
    if bool(closed.any()):
        raise InputError(
            f"mouth_opening: {int(closed.sum())} of {closed.numel()} shapes have their mouth corners at one point "
            "(zero width)"
        )
    return gap / width
