r"""Triangles on the pixel grid: barycentric coordinates, Delaunay triangulation, scan conversion.

:func:`rasterize` gives the triangle covering every pixel centre, by scan conversion (README:
Speed says how); :class:`Raster` keeps the per-scan-row tables that
:mod:`facetorch.appearance.warp` samples along, and :func:`paint_in_blocks` rasterises and paints
a batch 8 frames at a time.

Conventions: pixel ``(x, y)`` = (column, row), centres at integer coordinates; the top-left
rule of GPU rasterisers on edges (inside on a left or horizontal top edge, outside on a right
or bottom one), so a pixel on a shared edge belongs to exactly one triangle; the highest
triangle index wins an overlap (more than 8-fold overlap raises); zero-area triangles cover
nothing.

Example:
    >>> tri = triangulate(torch.tensor([[0., 0.], [4., 0.], [0., 3.], [4., 3.]]))
    >>> rasterize(torch.tensor([[[0., 0.], [4., 0.], [0., 3.], [4., 3.]]]), tri, (4, 5)).ge(0).sum().item()
    12
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from scipy.spatial import Delaunay, QhullError
from torch import nn

from ..core.checks import check_finite, check_shape
from ..errors import InputError

__all__ = ["barycentric", "triangulate", "rasterize", "Raster", "paint_in_blocks", "in_blocks"]

_MIN_AREA2 = 1e-9
"""Twice the area (px²) below which a destination triangle is treated as degenerate."""
_REL_AREA2 = 1e-10
"""Twice the area, relative to the squared extent of the shape, below which
:func:`triangulate` drops a triangle (and a reference frame refuses it)."""
_MAX_FOLD = 8
"""Most triangle-pixel entries per output pixel (shapes folded over themselves more often are refused)."""
_BLOCK = 8
"""Frames warped together: bigger batches run block by block into the full outputs, so that the
per-pixel temporaries are reused from block to block (README: Speed)."""


def twice_area(v: torch.Tensor) -> torch.Tensor:
    """Signed doubled area of triangles ``v: (..., 3, 2)`` → ``(...)``; > 0 when (x, y) turn left."""
    d = v[..., 1:, :] - v[..., :1, :]
    return d[..., 0, 0] * d[..., 1, 1] - d[..., 0, 1] * d[..., 1, 0]


def barycentric(points: torch.Tensor, vertices: torch.Tensor) -> torch.Tensor:
    """Barycentric coordinates of ``points (..., 2)`` in triangles ``vertices (..., 3, 2)`` → (..., 3).

    ``λ`` sums to 1 and ``points = Σ_a λ_a vertices_a``; differentiable in both. A degenerate
    triangle (doubled area ≤ 1e-12) gives coordinates far outside (never "inside"), without inf or NaN.

    Example:
        >>> barycentric(torch.tensor([[1.0, 1.0]]), torch.tensor([[[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]]]))
        tensor([[0.5000, 0.2500, 0.2500]])
    """
    a, b, c = vertices.unbind(-2)
    e1, e2, d = b - a, c - a, points - a

    def cross(u, v):
        return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

    area = cross(e1, e2)
    ok = area.abs() > 1e-12
    area = torch.where(ok, area, torch.ones_like(area))
    l1 = torch.where(ok, cross(d, e2) / area, torch.full_like(area, -1e6))
    l2 = torch.where(ok, cross(e1, d) / area, torch.full_like(area, -1e6))
    return torch.stack([1 - l1 - l2, l1, l2], -1)


def degenerate(area2: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Triangles whose doubled area is negligible next to the shape's squared extent."""
    extent = float((points.amax(0) - points.amin(0)).max())
    return area2.abs() <= _REL_AREA2 * max(extent, 1e-12) ** 2


def triangulate(points: torch.Tensor) -> torch.Tensor:
    """Delaunay triangulation of a shape, with a consistent orientation.

    Triangles whose area is negligible (doubled area ≤ 1e-10 × squared extent of the
    shape; qhull can return such slivers for collinear boundary points) are dropped.
    Every triangle ``(i, j, k)`` is ordered so that its signed area
    ``(x_j - x_i)(y_k - y_i) - (y_j - y_i)(x_k - x_i)`` is positive (counter-clockwise
    in a y-up frame, clockwise on screen).

    Args:
        points: ``(N, 2)`` shape, x, y; N ≥ 3, not all collinear.

    Returns:
        ``(M, 3)`` long vertex indices.

    Example:
        >>> triangulate(torch.tensor([[0., 0.], [1., 0.], [0., 1.], [1., 1.]])).shape
        torch.Size([2, 3])
    """
    check_shape(points, ["N", "2"], "points")
    check_finite(points, "points")
    if points.shape[0] < 3:
        raise InputError(f"points: a triangulation needs at least 3 points, got {points.shape[0]}")
    pts = points.detach().cpu().double()
    try:
        simplices = Delaunay(pts.numpy()).simplices
    except QhullError:
        raise InputError("points: all collinear or coincident, cannot be triangulated") from None
    triangles = torch.from_numpy(simplices).long()
    area2 = twice_area(pts[triangles])
    keep = ~degenerate(area2, pts)
    triangles, area2 = triangles[keep], area2[keep]
    flip = area2 < 0
    triangles[flip] = triangles[flip][:, [0, 2, 1]]
    return triangles


class Raster:
    """The scan row covering every pixel centre in the bounding box of the destination shapes.

    Scan conversion with the top-left rule: row ``y`` of a triangle runs over the pixel
    centres ``ceil(x_L) ≤ x < ceil(x_R)`` between the crossings of its two edges that
    span ``y`` (an edge spans ``min(y_a, y_b) ≤ y < max(y_a, y_b)``). A shared edge's
    crossing is computed from its endpoints in landmark-index order, so it is the same
    number for both triangles: neighbours neither overlap nor leave gaps, and a pixel
    centre on a shared edge belongs to exactly one of them. The scan rows of all frames
    and triangles form one flat list, and so do their pixels; every pixel takes the
    highest row number listing it (one ``scatter_reduce`` "amax"), i.e. the highest
    triangle index, which settles the overlaps of folded shapes at no extra cost.

    Attributes: ``box = (y0, y1, x0, x1)``, the rows ``y0 ≤ y < y1`` and columns
    ``x0 ≤ x < x1`` holding every frame's triangles (clamped to the image, at least one
    pixel); ``ok (B, M)``, the triangles of non-negligible area; per scan row (R,),
    ``tri_of_row`` (frame·M + triangle) and ``y`` (float64); ``key (B, y1 - y0, x1 - x0)``
    long (CPU), 1 + the number of the scan row covering each pixel, 0 where none.
    """

    def __init__(self, vertices: torch.Tensor, triangles: torch.Tensor, size: tuple[int, int]) -> None:
        height, width = size
        batch, n_tri = vertices.shape[0], triangles.shape[0]
        tri = triangles.cpu()
        with torch.no_grad():
            points = vertices.detach().cpu().double()
            v = points.index_select(1, tri.flatten()).view(batch, n_tri, 3, 2)
            self.ok = ok = twice_area(v).abs() > _MIN_AREA2  # (B, M)
            # the three edges, endpoints in landmark-index order (so that a shared edge gets
            # identical numbers), as lines x = c + k·y spanning min(y_a, y_b) ≤ y < max(y_a, y_b):
            # (B, M, 3) each; a horizontal edge spans no row, so its line (inf or NaN) is never read
            nxt = tri.roll(-1, 1)
            ends = torch.stack([torch.minimum(tri, nxt), torch.maximum(tri, nxt)])  # (2, M, 3)
            a, b = points.index_select(1, ends.flatten()).view(batch, 2, n_tri, 3, 2).unbind(1)
            (xa, ya), (xb, yb) = a.unbind(-1), b.unbind(-1)
            slope = (xb - xa) / (yb - ya)
            c = xa - slope * ya
            # every triangle's ceil(min) and ceil(max) x, y: its rows, ceil(min y) ≤ y < ceil(max y)
            # within the image, and the box holding them all
            extent = torch.stack([v.amin(2), v.amax(2)]).clamp_(-1, max(height, width) + 1).ceil_()  # (2, B, M, 2)
            x0, y0, x1, y1 = (
                int(t) for t in torch.cat([extent[0].flatten(0, 1).amin(0), extent[1].flatten(0, 1).amax(0)]).tolist()
            )
            x0, y0 = min(max(x0, 0), width - 1), min(max(y0, 0), height - 1)
            x1, y1 = max(min(x1, width), x0 + 1), max(min(y1, height), y0 + 1)
            self.box = (y0, y1, x0, x1)
            box_h, box_w = y1 - y0, x1 - x0
            first, stop = extent[..., 1].clamp_(0, height)
            n_rows = torch.where(ok, stop - first, 0).long().flatten()
            # the scan rows of all frames and triangles, one flat list: every row gathers its
            # triangle's lines, ``origin`` (its first row's y less that row's number in the list)
            # and its frame's offset in the (B, box) raster
            self.tri_of_row = torch.repeat_interleave(n_rows)
            origin = first - (torch.cumsum(n_rows, 0) - n_rows).view(batch, n_tri)
            offset = torch.arange(
                -y0 * box_w - x0, (batch * box_h - y0) * box_w - x0, box_h * box_w, dtype=torch.float64
            )
            per_triangle = [
                ya,
                yb,
                c,
                slope,
                origin[..., None].expand(-1, -1, 3),
                offset[:, None, None].expand(-1, n_tri, 3),
            ]
            ya, yb, c, slope, origin, offset = (
                torch.stack(per_triangle).view(6, batch * n_tri, 3).index_select(1, self.tri_of_row)
            )
            self.y = origin[:, 0] + torch.arange(self.tri_of_row.numel())  # (R,)
            y = self.y[:, None]
            spans = (ya <= y) ^ (yb <= y)  # (R, 3): y between the endpoints, the lower one included
            cross = torch.addcmul(c, slope, y)
            ends = torch.stack(
                [torch.where(spans, cross, math.inf).amin(1), torch.where(spans, cross, -math.inf).amax(1)]
            )
            x_left, x_right = ends.clamp_(x0, x1).ceil_()  # (R,) each
            n_pix = (x_right - x_left).clamp_(min=0).long()
            total = int(n_pix.sum())
            if total > _MAX_FOLD * batch * height * width:
                raise InputError(f"landmarks fold the shape over itself more than {_MAX_FOLD} times")
            # list the pixels: every scan row's flat index in the (B, box) raster at its first pixel,
            # less the row's first entry number; adding the entry number gives every pixel
            start = torch.add(x_left, self.y, alpha=box_w).add_(offset[:, 0]).long()
            start -= torch.cumsum(n_pix, 0) - n_pix
            row = torch.repeat_interleave(n_pix)
            flat = start.index_select(0, row).add_(torch.arange(total))
            key = torch.zeros(batch * box_h * box_w, dtype=torch.long).scatter_reduce_(0, flat, row.add_(1), "amax")
            self.key = key.view(batch, box_h, box_w)
        self.n_tri = n_tri

    def triangle_index(self, size: tuple[int, int]) -> torch.Tensor:
        """``(B, H, W)`` long: the covering triangle per pixel of the whole image, -1 where none."""
        y0, y1, x0, x1 = self.box
        index = torch.full((self.key.shape[0], *size), -1)
        label = torch.cat([torch.tensor([-1]), self.tri_of_row % self.n_tri]).index_select(0, self.key.flatten())
        index[:, y0:y1, x0:x1] = label.view_as(self.key)
        return index


def rasterize(vertices: torch.Tensor, triangles: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Index of the triangle covering each pixel centre (-1 where none does).

    Not differentiable (a discrete assignment). Pixel centres are integer ``(x, y)``;
    edges follow the top-left rule (a centre on a left or top edge is inside, on a right
    or bottom edge outside), so triangles sharing an edge never both claim a pixel;
    where a folded shape overlaps itself the highest index wins; zero-area triangles
    cover nothing; vertices may lie outside the image.

    Args:
        vertices: ``(B, N, 2)`` pixel x, y.
        triangles: ``(M, 3)`` long vertex indices.
        size: ``(H, W)`` of the output raster.

    Returns:
        ``(B, H, W)`` long triangle index.

    Example:
        >>> tri = torch.tensor([[0, 1, 2], [1, 3, 2]])
        >>> rasterize(torch.tensor([[[0., 0.], [4., 0.], [0., 3.], [4., 3.]]]), tri, (4, 5))
        tensor([[[ 0,  0,  0,  0, -1],
                 [ 0,  0,  0,  1, -1],
                 [ 0,  0,  1,  1, -1],
                 [-1, -1, -1, -1, -1]]])
    """
    check_shape(vertices, ["B", "N", "2"], "vertices")
    check_finite(vertices, "vertices")
    check_triangles(triangles, vertices.shape[1])
    size = check_size(size)
    return Raster(vertices, triangles, size).triangle_index(size).to(vertices.device)


def in_blocks(fn, *batched: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """``fn`` on blocks of ``_BLOCK`` frames of the ``batched`` tensors, results written into full-batch outputs."""
    batch = batched[0].shape[0]
    if batch <= _BLOCK:
        return fn(*batched)
    outs: tuple[torch.Tensor, ...] = ()
    for lo in range(0, batch, _BLOCK):
        results = fn(*(t[lo : lo + _BLOCK] for t in batched))
        outs = outs or tuple(r.new_empty((batch, *r.shape[1:])) for r in results)
        for out, r in zip(outs, results, strict=True):
            out[lo : lo + _BLOCK] = r
    return outs


def paint_in_blocks(
    sample, dst: torch.Tensor, triangles: torch.Tensor, size: tuple[int, int], like: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rasterise ``dst`` and paint ``sample(raster, block)``'s ``(b, C, box)`` samples, ``_BLOCK`` frames at a time.

    Every block is painted straight into its box of the ``(B, C, h, w)`` output (dtype and
    device of ``like``, C = ``like.shape[1]``); returns it and the ``(B, 1, h, w)`` mask.
    """
    batch, channels = dst.shape[0], like.shape[1]
    if batch <= _BLOCK:  # one block: pad its box out to the full size
        raster = Raster(dst, triangles, size)
        y0, y1, x0, x1 = raster.box
        margins = (x0, size[1] - x1, y0, size[0] - y1)
        mask = (raster.key > 0).to(dst.device)[:, None]
        return nn.functional.pad(sample(raster, slice(None)), margins), nn.functional.pad(mask, margins)
    out = like.new_zeros(batch, channels, *size)
    mask = torch.zeros(batch, 1, *size, dtype=torch.bool, device=dst.device)
    for lo in range(0, batch, _BLOCK):
        block = slice(lo, min(lo + _BLOCK, batch))
        raster = Raster(dst[block], triangles, size)
        y0, y1, x0, x1 = raster.box
        out[block, :, y0:y1, x0:x1] = sample(raster, block)
        mask[block, 0, y0:y1, x0:x1] = raster.key > 0
    return out, mask


# --------------------------------------------------------------------------- checks


def check_size(size: Sequence[int]) -> tuple[int, int]:
    if len(size) != 2 or any(int(s) != s or s < 1 for s in size):
        raise InputError(f"size must be two positive integers (h, w), got {tuple(size)}")
    return int(size[0]), int(size[1])


def check_triangles(triangles: torch.Tensor, n_points: int) -> None:
    check_shape(triangles, ["M", "3"], "triangles")
    if triangles.is_floating_point() or triangles.dtype == torch.bool:
        raise InputError(f"triangles must be an integer tensor, got {triangles.dtype}")
    if triangles.shape[0] == 0:
        raise InputError("triangles is empty")
    if int(triangles.min()) < 0 or int(triangles.max()) >= n_points:
        raise InputError(f"triangles index points outside [0, {n_points})")
