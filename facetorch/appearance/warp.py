r"""Differentiable piecewise-affine warps between images and a shape-free reference frame.

The map from shape ``dst`` to shape ``src`` (the same triangles) sends a point with barycentric
coordinates λ in triangle k of ``dst`` to Σ_a λ_a src_a: affine inside every triangle, continuous
across shared edges; a warp samples its input (bilinear) there for every output pixel.
:func:`to_reference` (image at landmarks → shape-free texture) samples the fixed pixels of a
:class:`ReferenceFrame` at ``frame.interpolation @ landmarks`` (a sparse product);
:func:`from_reference` (texture → image, a case of :func:`piecewise_affine_warp`) scan-converts
the destination every frame (:mod:`facetorch.appearance.raster`) and samples along each scan
row by its triangle's affine map.
Both are differentiable in the pixel values and in the landmarks.

Conventions: pixel ``(x, y)`` = (column, row), centres at integer coordinates; sampling as
:func:`kornia.geometry.transform.remap` with ``align_corners=True``; edges follow the top-left
rule; output pixels outside every triangle are zero and ``False`` in the mask; samples outside the
input read zeros or the edge (``padding_mode``); a reference frame's triangles have non-zero area.

Example:
    >>> shape = torch.tensor([[0., 0.], [20., 0.], [20., 16.], [0., 16.], [9., 7.]])
    >>> frame = ReferenceFrame.from_shape(shape)
    >>> image = torch.rand(1, 3, 40, 40)
    >>> tex = to_reference(image, (shape + 5)[None], frame)   # (1, 3, 21, 25)
    >>> back, mask = from_reference(tex, (shape + 5)[None], frame, (40, 40))
    >>> bool(torch.allclose(back[..., 8:20, 8:24], image[..., 8:20, 8:24], atol=1e-4))
    True
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from functools import lru_cache
from typing import TypeVar

import numpy as np
import torch
from torch import nn

from ..core.checks import check_finite, check_shape
from ..errors import InputError, ModelFileError
from .raster import (
    Raster,
    barycentric,
    check_size,
    check_triangles,
    corner_indices,
    degenerate,
    in_blocks,
    paint_in_blocks,
    rasterize,
    triangulate,
    twice_area,
)

__all__ = [
    "barycentric",
    "triangulate",
    "rasterize",
    "ReferenceFrame",
    "to_reference",
    "from_reference",
    "piecewise_affine_warp",
    "ToReference",
    "FromReference",
    "PiecewiseAffineWarp",
]

T = TypeVar("T")


# --------------------------------------------------------------------------- the warp


def _source_corners(src: torch.Tensor, triangles: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """``src (B, N, 2)`` pixel x, y in an image of ``size (H, W)`` → ``(B, M, 3, 2)`` float64 triangle corners in
    the ``[-1, 1]`` (``align_corners=True``) coordinates of ``grid_sample``."""
    height, width = size
    scale = torch.tensor([2.0 / (width - 1), 2.0 / (height - 1)], dtype=torch.float64, device=src.device)
    return (src.double() * scale - 1).index_select(1, triangles.flatten()).view(src.shape[0], -1, 3, 2)


def _affine_maps(source, dst, ok, xp=torch):
    """Per-triangle affine maps from destination pixels to normalised source coordinates.

    The map of triangle k sends ``p = (x, y)`` to ``Σ λ_a(p; dst_k) s_{k,a} = J_k p + t_k``.
    With the edge vectors ``E = (d_1 - d_0, d_2 - d_0)`` and ``F = (s_1 - s_0, s_2 - s_0)``
    as rows, ``E J^T = F``, solved in closed form (``J^T = adj(E) F / det E``), and
    ``t = s_0 - J d_0``. The destination triangles not ``ok`` (degenerate: they own no pixel)
    divide by 1 instead of their determinant, which keeps values and gradients finite.
    Tensors (``xp = torch``, differentiable in ``source`` and ``dst``) or NumPy arrays (``xp = numpy``).

    Args:
        source: ``(B or 1, M, 3, 2)`` float64, the triangles' source corners from :func:`_source_corners`.
        dst: ``(B, M, 3, 2)`` float64, the triangles' destination corners, pixel x, y.
        ok: ``(B, M)`` bool.

    Returns:
        ``(6, B, M)``: per triangle ``t``, ``∂/∂x`` and ``∂/∂y`` of the map (x, y each).
    """
    ex1, ey1, ex2, ey2 = (dst[..., i, j] - dst[..., 0, j] for i, j in ((1, 0), (1, 1), (2, 0), (2, 1)))
    fx1, fy1, fx2, fy2 = (source[..., i, j] - source[..., 0, j] for i, j in ((1, 0), (1, 1), (2, 0), (2, 1)))
    det = xp.where(ok, ex1 * ey2 - ey1 * ex2, 1.0)
    dxx, dxy = (ey2 * fx1 - ey1 * fx2) / det, (ey2 * fy1 - ey1 * fy2) / det  # ∂/∂x of the source x, y
    dyx, dyy = (ex1 * fx2 - ex2 * fx1) / det, (ex1 * fy2 - ex2 * fy1) / det  # ∂/∂y
    d0x, d0y = dst[..., 0, 0], dst[..., 0, 1]
    tx, ty = source[..., 0, 0] - d0x * dxx - d0y * dyx, source[..., 0, 1] - d0x * dxy - d0y * dyy
    return xp.stack(xp.broadcast_arrays(tx, ty, dxx, dxy, dyx, dyy) if xp is np else (tx, ty, dxx, dxy, dyx, dyy))


def _sampling_grid(source: torch.Tensor, dst: torch.Tensor, triangles: torch.Tensor, raster: Raster, dtype):
    """``(B, box_h, box_w, 2)`` normalised source position of every pixel of the raster's box.

    Along a scan row at height y the source position is affine in x: ``base + x · slope`` with
    ``base = J_k (0, y) + t_k`` and ``slope = J_k (1, 0)``. These four numbers of every scan
    row form a ``(4, 1 + R)`` table, and one gather by ``raster.key`` reads them for every
    pixel of the box (row 0, all −5, sends uncovered pixels, x ≥ 0, to −5 − 5x: outside the image).
    With autograd recording a gradient for ``source`` or ``dst`` the maps are tensors; otherwise
    the same arithmetic runs in NumPy (float64 maps, a ``dtype`` table), whose small operations cost less.
    """
    y0, y1, x0, x1 = raster.box
    if torch.is_grad_enabled() and (source.requires_grad or dst.requires_grad):
        device = dst.device
        d = dst.double().index_select(1, triangles.flatten()).view(raster.corners.shape)
        maps = _affine_maps(source, d, torch.from_numpy(raster.ok).to(device)).flatten(1)
        rows = maps.index_select(1, torch.from_numpy(raster.tri_of_row).to(device))  # (6, R): t, ∂/∂x, ∂/∂y
        base = torch.addcmul(rows[:2], rows[4:], torch.from_numpy(raster.y).to(device))
        table = nn.functional.pad(torch.cat([base, rows[2:4]]).to(dtype), (1, 0), value=-5.0)
        key = torch.from_numpy(raster.key).to(device)
        taps = table.index_select(1, key.flatten()).view(4, *key.shape)  # (4, B, box_h, box_w)
        grid = torch.addcmul(taps[:2], taps[2:], torch.arange(x0, x1, dtype=dtype, device=device))
        return grid.permute(1, 2, 3, 0)
    maps = _affine_maps(source.detach().cpu().numpy(), raster.corners, raster.ok, np).reshape(6, -1)
    rows = maps.take(raster.tri_of_row, 1)  # (6, R): t, ∂/∂x, ∂/∂y
    table = np.empty((4, rows.shape[1] + 1), np.float64 if dtype == torch.float64 else np.float32)
    table[:, 0] = -5.0
    np.multiply(rows[4:], raster.y, out=table[:2, 1:])
    table[:2, 1:] += rows[:2]
    table[2:, 1:] = rows[2:4]
    taps = table.take(raster.key, 1)  # (4, B, box_h, box_w)
    taps[2:] *= np.arange(x0, x1, dtype=table.dtype)
    taps[:2] += taps[2:]
    return torch.from_numpy(taps[:2]).permute(1, 2, 3, 0).to(device=dst.device, dtype=dtype)


def _sample(
    image: torch.Tensor,
    source: torch.Tensor,
    dst: torch.Tensor,
    triangles: torch.Tensor,
    raster: Raster,
    padding_mode: str,
) -> torch.Tensor:
    """Bilinear samples of ``image`` over the raster's box → ``(B, C, box_h, box_w)``, zero where no triangle covers.

    ``source``: the triangles' normalised source corners (:func:`_source_corners`); the
    positions from :func:`_sampling_grid`.
    """
    grid = _sampling_grid(source, dst, triangles, raster, image.dtype)
    samples = nn.functional.grid_sample(image, grid, mode="bilinear", padding_mode=padding_mode, align_corners=True)
    return samples if padding_mode == "zeros" else samples * torch.from_numpy(raster.key > 0).to(image.device)[:, None]


def piecewise_affine_warp(
    image: torch.Tensor,
    src: torch.Tensor,
    dst: torch.Tensor,
    triangles: torch.Tensor,
    size: tuple[int, int],
    padding_mode: str = "zeros",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Warp ``image`` so that its points ``src`` land on ``dst``.

    Output pixel ``p`` inside triangle ``k`` of ``dst`` samples ``image`` (bilinear) at
    Σ λ_a(p; dst_k) src_{k,a}. Only the bounding box of ``dst`` is sampled. Differentiable in
    ``image``, ``src`` and ``dst``.

    Args:
        image: ``(B, C, H, W)`` float, H, W ≥ 2.
        src: ``(B, N, 2)`` pixel x, y of the landmarks in ``image``.
        dst: ``(B, N, 2)`` pixel x, y of the landmarks in the output.
        triangles: ``(M, 3)`` long vertex indices.
        size: ``(h, w)`` of the output.
        padding_mode: ``"zeros"`` or ``"border"``, for samples outside ``image``.

    Returns:
        ``(warped, mask)``: ``(B, C, h, w)`` zero outside the triangles of ``dst``, and
        ``(B, 1, h, w)`` bool, True where a triangle covers the pixel centre.

    Example:
        >>> image = torch.rand(1, 1, 8, 8)
        >>> pts = torch.tensor([[[-0.5, -0.5], [7.5, -0.5], [-0.5, 7.5], [7.5, 7.5]]])  # the image's outline
        >>> out, mask = piecewise_affine_warp(image, pts, pts, triangulate(pts[0]), (8, 8))
        >>> bool(torch.allclose(out, image, atol=1e-5)), bool(mask.all())
        (True, True)
    """
    check_shape(image, ["B", "C", "H", "W"], "image")
    _check_image(image, "image")
    n_points = _check_landmarks(src, image.shape[0], None, "src")
    _check_landmarks(dst, image.shape[0], n_points, "dst")
    check_triangles(triangles, n_points)
    _check_padding(padding_mode)
    size = check_size(size)

    def sample(raster: Raster, block: slice) -> torch.Tensor:
        source = _source_corners(src[block], triangles, tuple(image.shape[-2:]))
        return _sample(image[block], source, dst[block], triangles, raster, padding_mode)

    return paint_in_blocks(sample, dst, corner_indices(triangles), size, image)


class ReferenceFrame(nn.Module):
    """The pixels of a node's mean shape: where shape-free textures live.

    Buffers (``state_dict``): ``points (N, 2)`` reference-frame pixel x, y,
    ``triangles (M, 3)`` long, ``mask (h, w)`` bool (pixel centres inside a triangle,
    top-left rule on the edges, as :func:`rasterize`).
    Derived, rebuilt on construction and after ``load_state_dict`` (not saved):
    ``pixels (P,)`` flat indices of the mask pixels (row-major), ``pixel_triangle (P,)``,
    ``barycentric (P, 3)`` and the dense interpolation matrix ``interpolation (P, N)``
    with ``interpolation @ points`` = the pixel centres (:func:`to_reference` multiplies by
    a sparse CSR copy spread over all frame pixels, kept per dtype until a conversion replaces the buffer).

    Args:
        points: ``(N, 2)`` vertices in frame pixel coordinates.
        triangles: ``(M, 3)`` long; ``None`` → :func:`triangulate` of ``points``.
        size: ``(h, w)`` of the frame.

    Example:
        >>> frame = ReferenceFrame.from_shape(torch.tensor([[0., 0.], [4., 0.], [0., 4.]]), margin=1)
        >>> frame.size, frame.n_pixels
        ((7, 7), 10)
        >>> frame2 = ReferenceFrame.from_state_dict(frame.state_dict())
        >>> bool((frame2.interpolation == frame.interpolation).all())
        True
    """

    points: torch.Tensor
    triangles: torch.Tensor
    mask: torch.Tensor
    pixels: torch.Tensor
    pixel_triangle: torch.Tensor
    barycentric: torch.Tensor
    interpolation: torch.Tensor

    def __init__(self, points: torch.Tensor, triangles: torch.Tensor | None, size: tuple[int, int]) -> None:
        super().__init__()
        check_shape(points, ["N", "2"], "points")
        check_finite(points, "points")
        points = points.detach().clone() if points.is_floating_point() else points.float()
        triangles = triangulate(points) if triangles is None else triangles.detach().clone()
        check_triangles(triangles, points.shape[0])
        bad = degenerate(twice_area(points.double()[triangles]), points.double()).nonzero()
        if bad.numel():
            raise InputError(f"triangles: triangle {int(bad[0])} has zero area in the reference shape")
        height, width = check_size(size)
        self.register_buffer("points", points)
        self.register_buffer("triangles", triangles.long())
        self.register_buffer("mask", torch.zeros(height, width, dtype=torch.bool))
        for name in ("pixels", "pixel_triangle", "barycentric", "interpolation"):
            self.register_buffer(name, torch.empty(0), persistent=False)
        self._build()
        self.register_load_state_dict_post_hook(ReferenceFrame._rebuild_after_load)

    @classmethod
    def from_shape(
        cls, mean_shape: torch.Tensor, triangles: torch.Tensor | None = None, margin: int = 2
    ) -> ReferenceFrame:
        """A frame holding ``mean_shape`` at its own scale, its bounding box starting at ``margin`` px.

        Args:
            mean_shape: ``(N, 2)`` x, y in any coordinates (only translated).
            triangles: ``(M, 3)``; ``None`` → :func:`triangulate` of the mean shape.
            margin: empty pixels on every side.
        """
        check_shape(mean_shape, ["N", "2"], "mean_shape")
        check_finite(mean_shape, "mean_shape")
        if margin < 0:
            raise InputError(f"margin must be >= 0, got {margin}")
        points = mean_shape - mean_shape.amin(0) + margin
        far = points.detach().double().amax(0)
        width, height = (int(math.ceil(float(f) - 1e-9)) + margin + 1 for f in far)
        return cls(points, triangles, (height, width))

    @classmethod
    def from_state_dict(cls, state_dict: dict[str, torch.Tensor], prefix: str = "") -> ReferenceFrame:
        """Rebuild a frame from its ``state_dict`` (sized from the stored buffers)."""
        try:
            points, triangles, mask = (state_dict[prefix + k] for k in ("points", "triangles", "mask"))
        except KeyError as err:
            raise ModelFileError(f"reference frame state_dict lacks {err.args[0]!r}") from None
        frame = cls(points, triangles, tuple(mask.shape))
        frame.load_state_dict({k: state_dict[prefix + k] for k in ("points", "triangles", "mask")})
        return frame

    def _build(self, expect_mask: torch.Tensor | None = None) -> None:
        """Rasterise the frame once: mask, per-pixel triangle, barycentrics, interpolation matrix."""
        height, width = self.mask.shape
        index = rasterize(self.points[None], self.triangles, (height, width))[0].to(self.points.device)
        mask = index >= 0
        if expect_mask is not None and not torch.equal(mask, expect_mask):
            raise ModelFileError("reference frame state_dict is inconsistent: mask does not match points and triangles")
        pixels = mask.flatten().nonzero().squeeze(1)
        if pixels.numel() == 0:
            raise InputError("reference frame: the triangles cover no pixel centre")
        tri = index.flatten()[pixels]
        xy = torch.stack([pixels % width, torch.div(pixels, width, rounding_mode="floor")], 1).double()
        bary = barycentric(xy, self.points.double()[self.triangles[tri]])  # (P, 3)
        interp = torch.zeros(pixels.numel(), self.points.shape[0], dtype=torch.float64, device=bary.device)
        interp.scatter_(1, self.triangles[tri], bary)
        dtype = self.points.dtype
        self.mask, self.pixels, self.pixel_triangle = mask, pixels, tri
        self.barycentric, self.interpolation = bary.to(dtype), interp.to(dtype)
        self._derived: dict[object, tuple[torch.Tensor, torch.Tensor]] = {}
        self._corners = corner_indices(self.triangles)  # (M, 9), for the scan conversion

    def __getstate__(self) -> dict:
        """Copies and pickles leave the derived matrices behind (sparse tensors cannot be deep-copied)."""
        return {**self.__dict__, "_derived": {}}

    def _cached(self, key: object, source: torch.Tensor, build: Callable[[], T]) -> T:
        """``build()``, kept under ``key`` while the buffer ``source`` it reads stays (a conversion replaces it)."""
        hit = self._derived.get(key)
        if hit is None or hit[0] is not source:
            hit = self._derived[key] = (source, build())
        return hit[1]

    def _sampler(self, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """``(weights, offset)`` of ``dtype``: ``weights (h·w, N)`` sparse CSR, the ``interpolation``'s three
        non-zeros in every mask pixel's row and empty rows elsewhere; ``offset (h·w, 1)`` −1 in the mask
        (``addmm(offset, weights, scaled landmarks)`` = the ``grid_sample`` positions, rows summing to 1),
        −5 outside it (beyond any image: those pixels read zeros)."""

        def build() -> tuple[torch.Tensor, torch.Tensor]:
            corners = self.triangles[self.pixel_triangle]  # (P, 3)
            counts = torch.zeros(self.mask.numel(), dtype=torch.long, device=corners.device)
            rows = nn.functional.pad(counts.index_fill_(0, self.pixels, 3).cumsum(0), (1, 0))
            values = self.interpolation.gather(1, corners).to(dtype).flatten()
            with warnings.catch_warnings():  # "sparse CSR support is in beta", once per process
                warnings.simplefilter("ignore", UserWarning)
                shape = (self.mask.numel(), self.points.shape[0])
                weights = torch.sparse_csr_tensor(rows, corners.flatten(), values, shape, check_invariants=False)
            offset = torch.where(self.mask.reshape(-1, 1), -1.0, -5.0).to(dtype)
            return weights, offset

        return self._cached(("sampler", dtype), self.interpolation, build)

    def _weight(self, dtype: torch.dtype) -> torch.Tensor:
        """``mask`` as ``(h, w)`` numbers of ``dtype``."""
        return self._cached(("weight", dtype), self.mask, lambda: self.mask.to(dtype))

    def _normalised_corners(self) -> torch.Tensor:
        """``(1, M, 3, 2)`` float64: the triangles' corners in the ``grid_sample`` coordinates of the frame."""
        points = self.points
        return self._cached("corners", points, lambda: _source_corners(points[None], self.triangles, self.size))

    @staticmethod
    def _rebuild_after_load(module: nn.Module, incompatible_keys: object) -> None:
        assert isinstance(module, ReferenceFrame)
        module._build(expect_mask=module.mask.clone())

    @property
    def size(self) -> tuple[int, int]:
        """``(h, w)`` of the frame."""
        return (int(self.mask.shape[0]), int(self.mask.shape[1]))

    @property
    def n_pixels(self) -> int:
        """P, the number of pixels inside the mask (the length of a texture vector)."""
        return int(self.pixels.numel())

    def vectorize(self, tex: torch.Tensor) -> torch.Tensor:
        """``(B, C, h, w)`` texture → ``(B, C, P)`` its mask pixels, row-major."""
        check_shape(tex, ["B", "C", str(self.size[0]), str(self.size[1])], "texture")
        return tex.flatten(2).index_select(2, self.pixels)

    def unvectorize(self, vec: torch.Tensor) -> torch.Tensor:
        """``(B, C, P)`` texture vector → ``(B, C, h, w)`` texture, zero outside the mask."""
        check_shape(vec, ["B", "C", str(self.n_pixels)], "texture vector")
        flat = vec.new_zeros(*vec.shape[:2], self.size[0] * self.size[1]).index_copy_(2, self.pixels, vec)
        return flat.view(*vec.shape[:2], *self.size)

    def extra_repr(self) -> str:
        n_points, n_triangles = self.points.shape[0], self.triangles.shape[0]
        return f"points={n_points}, triangles={n_triangles}, size={self.size}, pixels={self.n_pixels}"


def to_reference(
    images: torch.Tensor, landmarks: torch.Tensor, frame: ReferenceFrame, padding_mode: str = "zeros"
) -> torch.Tensor:
    """Shape-free texture: sample ``images`` at their ``landmarks`` into the frame.

    Frame pixel p (triangle k, barycentric λ) samples the image at Σ λ_a landmarks_a,
    i.e. ``frame.interpolation @ landmarks``. Differentiable in pixels and landmarks.

    Args:
        images: ``(B, C, H, W)`` float, H, W ≥ 2.
        landmarks: ``(B, N, 2)`` pixel x, y in the images (anywhere; outside samples
            read zeros or the border, see ``padding_mode``).
        frame: the reference frame.
        padding_mode: ``"zeros"`` or ``"border"``.

    Returns:
        ``(B, C, h, w)`` texture, zero outside ``frame.mask``.

    Raises:
        InputError: on a bad shape or dtype, non-finite landmarks, or a NaN or infinite pixel that
            the warp reads (pixels it does not read may hold anything).
    """
    check_shape(images, ["B", "C", "H", "W"], "images")
    _check_image(images, "images", finite=False)
    _check_landmarks(landmarks, images.shape[0], frame.points.shape[0], "landmarks")
    _check_padding(padding_mode)
    batch, n_points = landmarks.shape[:2]
    weights, offset = frame._sampler(images.dtype)
    scaled = landmarks.to(images.dtype) * _normalising_scale(tuple(images.shape[-2:]), images.dtype, images.device)
    grid = torch.addmm(offset, weights, scaled.transpose(0, 1).reshape(n_points, 2 * batch))
    grid = grid.view(*frame.size, batch, 2).permute(2, 0, 1, 3)

    def sample_block(images: torch.Tensor, grid: torch.Tensor) -> tuple[torch.Tensor]:
        samples = nn.functional.grid_sample(
            images, grid, mode="bilinear", padding_mode=padding_mode, align_corners=True
        )
        return (samples if padding_mode == "zeros" else samples * frame._weight(images.dtype),)

    textures = in_blocks(sample_block, images, grid)[0]
    _check_read(textures, images, "images")
    return textures


def from_reference(
    textures: torch.Tensor, landmarks: torch.Tensor, frame: ReferenceFrame, size: tuple[int, int]
) -> tuple[torch.Tensor, torch.Tensor]:
    """Paint shape-free textures into images of ``size`` with their shapes at ``landmarks``.

    :func:`piecewise_affine_warp` from ``frame.points`` to ``landmarks``, with the
    bilinear weights renormalised over the frame's mask, so that the hull's edge pixels
    do not fade towards the zeros outside the texture (an image pixel none of whose
    four texture neighbours is inside the mask reads 0). Differentiable in textures and
    landmarks.

    Args:
        textures: ``(B, C, h, w)`` in the frame (values outside the mask are ignored).
        landmarks: ``(B, N, 2)`` pixel x, y in the output images.
        frame: the reference frame.
        size: ``(H, W)`` of the output images.

    Returns:
        ``(images, mask)``: ``(B, C, H, W)`` zero outside the shape, ``(B, 1, H, W)`` bool.
    """
    check_shape(textures, ["B", "C", str(frame.size[0]), str(frame.size[1])], "textures")
    _check_image(textures, "textures")
    batch, channels = textures.shape[:2]
    _check_landmarks(landmarks, batch, frame.points.shape[0], "landmarks")
    size = check_size(size)
    weight = frame._weight(textures.dtype)
    source = frame._normalised_corners()

    def sample(raster: Raster, block: slice) -> torch.Tensor:
        dst = landmarks[block]
        both = torch.cat([textures[block] * weight, weight.expand(dst.shape[0], 1, -1, -1)], 1)
        value, cover = _sample(both, source, dst, frame.triangles, raster, "zeros").split([channels, 1], 1)
        return value / cover.clamp_min(1e-6)

    return paint_in_blocks(sample, landmarks, frame._corners, size, textures)


# --------------------------------------------------------------------------- modules


class ToReference(nn.Module):
    """Module form of :func:`to_reference` for a fixed frame: ``(images, landmarks) → textures``."""

    def __init__(self, frame: ReferenceFrame, padding_mode: str = "zeros") -> None:
        super().__init__()
        _check_padding(padding_mode)
        self.frame, self.padding_mode = frame, padding_mode

    def forward(self, images: torch.Tensor, landmarks: torch.Tensor) -> torch.Tensor:
        return to_reference(images, landmarks, self.frame, self.padding_mode)


class FromReference(nn.Module):
    """Module form of :func:`from_reference`: ``(textures, landmarks) → (images, mask)`` of ``size``."""

    def __init__(self, frame: ReferenceFrame, size: tuple[int, int]) -> None:
        super().__init__()
        self.frame, self.size = frame, check_size(size)

    def forward(self, textures: torch.Tensor, landmarks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return from_reference(textures, landmarks, self.frame, self.size)


class PiecewiseAffineWarp(nn.Module):
    """Module form of :func:`piecewise_affine_warp` for fixed triangles and output size."""

    triangles: torch.Tensor

    def __init__(self, triangles: torch.Tensor, size: tuple[int, int], padding_mode: str = "zeros") -> None:
        super().__init__()
        _check_padding(padding_mode)
        self.register_buffer("triangles", triangles.detach().clone().long())
        self.size, self.padding_mode = check_size(size), padding_mode

    def forward(self, image: torch.Tensor, src: torch.Tensor, dst: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return piecewise_affine_warp(image, src, dst, self.triangles, self.size, self.padding_mode)


# --------------------------------------------------------------------------- checks


def _check_image(image: torch.Tensor, name: str, finite: bool = True) -> None:
    """Floating point, at least 2 × 2; ``finite``: no NaN or infinite value (else :func:`_check_read` later)."""
    if not image.is_floating_point():
        raise InputError(f"{name} must be a floating-point tensor, got {image.dtype}")
    if image.shape[-1] < 2 or image.shape[-2] < 2:
        raise InputError(f"{name} must be at least 2 x 2 pixels, got {tuple(image.shape[-2:])}")
    if finite:
        _check_read(image, image, name)


def _check_read(samples: torch.Tensor, image: torch.Tensor, name: str) -> None:
    """Raise ``InputError`` if ``samples`` read a NaN or infinite value of ``image``.

    A sum is NaN or infinite when any of its terms is: the full check of ``image`` runs only then
    (it also tells an overflowing sum of finite values apart).
    """
    if not math.isfinite(float(samples.detach().sum())):
        check_finite(image, name)


@lru_cache(maxsize=16)
def _normalising_scale(size: tuple[int, int], dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """``(2,)`` factors ``s``: ``(x, y) · s − 1`` is pixel x, y of an image of ``size (H, W)`` in ``grid_sample``'s
    coordinates (``align_corners=True``)."""
    height, width = size
    return torch.tensor([2.0 / (width - 1), 2.0 / (height - 1)], dtype=dtype, device=device)


def _check_landmarks(landmarks: torch.Tensor, batch: int, n_points: int | None, name: str) -> int:
    check_shape(landmarks, ["B", "N", "2"], name)
    if landmarks.shape[0] != batch:
        raise InputError(f"{name} has batch {landmarks.shape[0]}, the images have {batch}")
    if n_points is not None and landmarks.shape[1] != n_points:
        raise InputError(f"{name} has {landmarks.shape[1]} points, expected {n_points}")
    if not landmarks.is_floating_point():
        raise InputError(f"{name} must be a floating-point tensor, got {landmarks.dtype}")
    check_finite(landmarks, name)
    return int(landmarks.shape[1])


def _check_padding(padding_mode: str) -> None:
    if padding_mode not in ("zeros", "border"):
        raise InputError(f"padding_mode must be 'zeros' or 'border', got {padding_mode!r}")
