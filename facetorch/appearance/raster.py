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

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn

from ..core.checks import check_finite, check_shape
from ..errors import InputError

__all__ = ["barycentric", "triangulate", "rasterize", "Raster", "corner_indices", "paint_in_blocks", "in_blocks"]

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


def twice_area(v: torch.Tensor | np.ndarray) -> torch.Tensor | np.ndarray:
    """Signed doubled area of triangles ``v: (..., 3, 2)`` (tensor or array) → ``(...)``; > 0 when (x, y) turn left."""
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
    from scipy.spatial import Delaunay, QhullError  # here: a third of a second to import, and only fitting triangulates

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


def corner_indices(triangles: torch.Tensor) -> np.ndarray:
    """``(M, 9)`` landmark indices per triangle: its 3 vertices, then the lower and the higher index of its 3 edges.

    Edge e joins vertices e and e + 1; taking its endpoints in landmark-index order makes a
    shared edge the same numbers in both triangles. :class:`Raster` takes them.
    """
    tri = triangles.detach().cpu().numpy()
    nxt = tri[:, [1, 2, 0]]
    return np.concatenate([tri, np.minimum(tri, nxt), np.maximum(tri, nxt)], 1)


class Raster:
    """The scan row covering every pixel centre in the bounding box of the destination shapes.

    Scan conversion with the top-left rule: row ``y`` of a triangle runs over the pixel
    centres ``ceil(x_L) ≤ x < ceil(x_R)`` between the crossings of its two edges that
    span ``y`` (an edge spans ``min(y_a, y_b) ≤ y < max(y_a, y_b)``): the long edge, from
    the top vertex to the bottom one, and above the middle vertex the edge from the top,
    below it the edge to the bottom. A shared edge's crossing is computed from its
    endpoints in landmark-index order, so it is the same number for both triangles:
    neighbours neither overlap nor leave gaps, and a pixel centre on a shared edge belongs
    to exactly one of them. The scan rows of all frames and triangles form one flat list;
    each row's span is marked at its first pixel and one past its last with its number, and
    a running sum over the (B, box) raster gives every pixel the row covering it. Where spans
    overlap (a folded shape: fewer pixels covered than the spans hold) every pixel takes the
    highest row number listing it instead (one unbuffered maximum), i.e. the highest
    triangle index. Runs in NumPy (float64) on the CPU: a discrete assignment, not differentiable.

    Args: ``vertices (B, N, 2)`` tensor or array; ``corners (M, 9)`` from :func:`corner_indices`; ``size (H, W)``.

    Attributes (NumPy arrays): ``box = (y0, y1, x0, x1)``, the rows ``y0 ≤ y < y1`` and columns
    ``x0 ≤ x < x1`` holding every frame's vertices (clamped to the image, at least one
    pixel); ``corners (B, M, 3, 2)`` float64, the triangles' vertices; ``ok (B, M)``, the
    triangles of non-negligible area; per scan row (R,), ``tri_of_row`` (frame·M + triangle)
    and ``y`` (float64); ``key (B, y1 - y0, x1 - x0)`` int64, 1 + the number of the scan row
    covering each pixel, 0 where none.
    """

    def __init__(self, vertices: torch.Tensor | np.ndarray, corners: np.ndarray, size: tuple[int, int]) -> None:
        height, width = size
        if isinstance(vertices, torch.Tensor):
            vertices = vertices.detach().cpu().numpy()
        points = vertices.astype(np.float64, copy=False)
        batch, n_tri = points.shape[0], corners.shape[0]
        # x and y of every triangle's vertices, edge starts and edge ends: (B·M, 9) each
        xs, ys = (points[..., i].take(corners, 1).reshape(batch * n_tri, 9) for i in (0, 1))
        vx, vy = xs[:, :3], ys[:, :3]
        ok = np.abs((vx[:, 1] - vx[:, 0]) * (vy[:, 2] - vy[:, 0]) - (vy[:, 1] - vy[:, 0]) * (vx[:, 2] - vx[:, 0]))
        ok = ok > _MIN_AREA2
        with np.errstate(divide="ignore", invalid="ignore"):  # horizontal edges span no row: never read
            slope = (xs[:, 6:] - xs[:, 3:6]) / (ys[:, 6:] - ys[:, 3:6])
            lines = np.stack([xs[:, 3:6] - slope * ys[:, 3:6], slope], -1).reshape(-1, 2)  # x = c + k·y, per edge
        # the vertices top to bottom; edge e is opposite vertex e + 2, so the long edge is the one
        # opposite the middle vertex, the upper short one opposite the bottom, the lower one the top
        order = np.argsort(vy, axis=1, kind="stable")
        each = np.arange(batch * n_tri)
        long, upper, lower = ((order[:, i] + 1) % 3 + 3 * each for i in (1, 2, 0))
        # the box holding every vertex, within the image; a triangle's rows run from ceil(top y)
        # to before ceil(bottom y), through ceil(middle y), where the short edge changes
        (x0, y0), (x1, y1) = (np.ceil(e).tolist() for e in (points.min((0, 1)), points.max((0, 1))))
        x0, y0 = min(max(int(x0), 0), width - 1), min(max(int(y0), 0), height - 1)
        x1, y1 = max(min(int(x1), width), x0 + 1), max(min(int(y1), height), y0 + 1)
        self.box = (y0, y1, x0, x1)
        box_h, box_w = y1 - y0, x1 - x0
        steps = np.ceil(np.take_along_axis(vy, order, 1)).clip(0, height)  # (B·M, 3): top, middle, bottom
        # every triangle in two halves, above and below its middle vertex, each with one pair of
        # edges (long, short): the scan rows of all frames and triangles form one flat list, in triangle order
        n_rows = np.where(ok[:, None], steps[:, 1:] - steps[:, :2], 0).astype(np.int64).ravel()  # (2·B·M,)
        half_of_row = np.repeat(np.arange(2 * batch * n_tri), n_rows)
        pairs = lines.take(np.stack([long, upper, long, lower], 1).ravel(), 0).reshape(-1, 4)  # (2·B·M, 4)
        per_row = pairs.take(half_of_row, 0)  # (R, 4)
        origin = steps[:, :2].ravel() - (np.cumsum(n_rows) - n_rows)  # a half's first y less its first row's number
        frame_start = np.repeat((np.arange(batch) * box_h - y0) * box_w - x0, 2 * n_tri)  # in the (B, box) raster
        y = origin.take(half_of_row) + np.arange(half_of_row.size)
        cross = per_row[:, 0] + per_row[:, 1] * y, per_row[:, 2] + per_row[:, 3] * y
        x_left = np.ceil(np.minimum(*cross).clip(x0, x1))
        n_pix = (np.ceil(np.maximum(*cross).clip(x0, x1)) - x_left).astype(np.int64)
        total = int(n_pix.sum())
        if total > _MAX_FOLD * batch * height * width:
            raise InputError(f"landmarks fold the shape over itself more than {_MAX_FOLD} times")
        # every scan row's first pixel in the flat (B, box) raster; its number + 1 marked there
        # and taken off one past its last pixel: a running sum gives each pixel its row
        start = (frame_start.take(half_of_row) + y * box_w + x_left).astype(np.int64)
        size_flat, number = batch * box_h * box_w, np.arange(1.0, half_of_row.size + 1)
        marks = np.bincount(start, number, size_flat + 1) - np.bincount(start + n_pix, number, size_flat + 1)
        key = np.cumsum(marks[:size_flat].astype(np.int64))
        if np.count_nonzero(key) != total:  # spans overlap: the highest row listing a pixel takes it
            row = np.repeat(np.arange(half_of_row.size), n_pix)
            key[:] = 0
            np.maximum.at(key, (start - (np.cumsum(n_pix) - n_pix))[row] + np.arange(total), row + 1)
        self.corners = np.stack([vx, vy], -1).reshape(batch, n_tri, 3, 2)
        self.ok = ok.reshape(batch, n_tri)
        self.tri_of_row, self.y = half_of_row // 2, y
        self.key = key.reshape(batch, box_h, box_w)
        self.n_tri = n_tri

    def triangle_index(self, size: tuple[int, int]) -> torch.Tensor:
        """``(B, H, W)`` long: the covering triangle per pixel of the whole image, -1 where none."""
        y0, y1, x0, x1 = self.box
        index = torch.full((self.key.shape[0], *size), -1)
        label = np.concatenate([[-1], self.tri_of_row % self.n_tri]).take(self.key)
        index[:, y0:y1, x0:x1] = torch.from_numpy(label)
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
    return Raster(vertices, corner_indices(triangles), size).triangle_index(size).to(vertices.device)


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
    sample, dst: torch.Tensor, corners: np.ndarray, size: tuple[int, int], like: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Rasterise ``dst`` and paint ``sample(raster, block)``'s ``(b, C, box)`` samples, ``_BLOCK`` frames at a time.

    ``corners``: the triangles' :func:`corner_indices`.
    Every block is painted straight into its box of the ``(B, C, h, w)`` output (dtype and
    device of ``like``, C = ``like.shape[1]``); returns it and the ``(B, 1, h, w)`` mask.
    """
    batch, points = dst.shape[0], dst.detach().cpu().numpy()
    mask = np.zeros((batch, 1, *size), dtype=bool)
    out = None if 0 < batch <= _BLOCK else like.new_zeros(batch, like.shape[1], *size)
    for lo in range(0, batch, _BLOCK):
        block = slice(lo, min(lo + _BLOCK, batch))
        raster = Raster(points[block], corners, size)
        y0, y1, x0, x1 = raster.box
        np.greater(raster.key, 0, out=mask[block, 0, y0:y1, x0:x1])
        samples = sample(raster, block)
        if out is None:  # one block: its box padded out to the full size
            out = nn.functional.pad(samples, (x0, size[1] - x1, y0, size[0] - y1))
        else:
            out[block, :, y0:y1, x0:x1] = samples
    return out, torch.from_numpy(mask).to(dst.device)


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
