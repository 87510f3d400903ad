r"""The leaf region: the fixed geometry between a leaf node (the mouth) and its parent (the face).

:class:`LeafRegion` is built once from the two nodes and maps both ways: leaf → parent
(:meth:`~LeafRegion.paste`), leaf texture vectors warped onto the parent pixels the leaf covers at
the parent's mean shape, a fixed sparse matrix of bilinear taps; parent → leaf
(:meth:`~LeafRegion.leaf_reading`), the parent synthesised from c read at every leaf reference pixel
through the parent's triangles, differentiable in c. Aligned shapes are (B, N, 2) x, y; textures
(B, P) or (B, C, P) over a frame's mask pixels; leaf-aligned points go to the parent's aligned
frame by ``x @ Rᵀ + t``.

Example:
    >>> import torch
    >>> from facetorch.appearance.hierarchy import Hierarchy
    >>> from facetorch.synthetic import make_corpus
    >>> model = Hierarchy.fit(make_corpus(seconds=1.0, size=64, seed=1), variance=0.95)
    >>> region = LeafRegion(model.root, model["mouth"])
    >>> shape, lum = region.leaf_reading(torch.zeros(2, model.root.appearance.n_components))
    >>> tuple(shape.shape) == (2, model["mouth"].n_points, 2), lum.shape[1] == model["mouth"].frame.n_pixels
    (True, True)
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import torch

from ..appearance.hierarchy import Hierarchy, Node
from ..appearance.raster import barycentric
from ..appearance.shape import procrustes
from ..core.pca import PCA
from ..io.corpus import Corpus

__all__ = ["LeafRegion", "LeafParameters", "FixedReads", "fit_noise"]

NOISE_FRAMES = 1000
"""Most training frames :func:`fit_noise` measures on (evenly spaced)."""

_CHUNK = 256
"""Frames read at once by :meth:`LeafRegion.unexplained`."""

_INSIDE = -1e-6
"""Barycentric slack: a point whose smallest barycentric coordinate is above this is inside."""

LeafParameters = tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]
"""A node's parameters per frame: ``(c (B, k), b_hue (B, K_hue) or None, b_sat (B, K_sat) or None)``."""


# --------------------------------------------------------------------------- geometry


def _locate(points: torch.Tensor, vertices: torch.Tensor, triangles: torch.Tensor) -> torch.Tensor:
    """Triangle (of ``triangles (M, 3)``) that best holds each point: the one whose smallest barycentric
    coordinate is largest (the containing one if any). ``points (..., Q, 2)``, ``vertices (..., N, 2)``
    → (..., Q) long."""
    lam = barycentric(points[..., :, None, :], vertices[..., triangles, :][..., None, :, :, :])
    return lam.amin(-1).argmax(-1)


def _taps(xy: torch.Tensor, mask: torch.Tensor, lookup: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Bilinear taps of positions in a masked frame, renormalised over the mask.

    Args:
        xy: (..., 2) pixel x, y in the frame.
        mask: (h, w) bool, the pixels that hold values.
        lookup: (h·w,) long, the index of each masked pixel in the value vector.

    Returns:
        ``(index, weight)``, (..., 4) each: the four neighbours' value indices and their
        bilinear weights, zero off the mask and summing to 1 (0 if no neighbour is masked);
        differentiable in ``xy``.
    """
    height, width = mask.shape
    x, y = xy.unbind(-1)
    x0, y0 = x.detach().floor(), y.detach().floor()
    fx, fy = x - x0, y - y0
    xs = torch.stack([x0, x0 + 1, x0, x0 + 1], -1)
    ys = torch.stack([y0, y0, y0 + 1, y0 + 1], -1)
    weight = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    inside = (xs >= 0) & (xs <= width - 1) & (ys >= 0) & (ys <= height - 1)
    flat = (ys.clamp(0, height - 1) * width + xs.clamp(0, width - 1)).long()
    ok = inside & mask.flatten()[flat]
    weight = torch.where(ok, weight, torch.zeros_like(weight))
    weight = weight / weight.sum(-1, keepdim=True).clamp_min(1e-6)
    return torch.where(ok, lookup[flat], torch.zeros_like(flat)), weight


def _gather(values: torch.Tensor, index: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """Bilinear samples: ``values (B, C, S)`` at taps ``(B, Q, 4)`` → (B, C, Q)."""
    batch, channels = values.shape[:2]
    flat = index.reshape(batch, 1, index.shape[1] * index.shape[2]).expand(batch, channels, -1)
    taps = values.gather(2, flat).view(batch, channels, *index.shape[1:])
    return (taps * weight[:, None]).sum(-1)


def _lookup(pixels: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(h·w,) long: position of each listed pixel in ``pixels``, 0 elsewhere (masked off by the caller)."""
    table = torch.zeros(size[0] * size[1], dtype=torch.long, device=pixels.device)
    return table.index_copy_(0, pixels, torch.arange(pixels.numel(), device=pixels.device))


def _centres(frame_pixels: torch.Tensor, width: int, dtype: torch.dtype) -> torch.Tensor:
    """(P,) flat pixel indices → (P, 2) pixel-centre x, y."""
    return torch.stack([frame_pixels % width, torch.div(frame_pixels, width, rounding_mode="floor")], -1).to(dtype)


def _unexplained(read: Callable[[torch.Tensor], torch.Tensor], scale: torch.Tensor, leaf: PCA) -> torch.Tensor:
    """(K_l,) per leaf mode, the variance of a leaf's data that a parent's weights leave unexplained.

    ``read`` maps parent weights (R, K) to the parent's reading of the leaf data (R, D);
    the parent's prior has standard deviations ``scale (K,)``; ``leaf`` is the leaf's PCA
    of that data (orthonormal components U, eigenvalues λ_l). The reading's spread in the
    leaf's modes is taken at the sigma points ``±scale_k e_k``, ``δ_k = U (r(+) − r(−)) / 2``
    (exact for a linear reading), and ``ν_j = λ_l,j − Σ_k δ_k,j²``, floored at 1 % of λ_l,j.
    """
    k = scale.numel()
    eig = leaf.eigenvalues
    spread = eig.new_zeros(())
    if k:
        reading = read(torch.cat([torch.diag(scale), -torch.diag(scale)]))
        spread = (((reading[:k] - reading[k:]) / 2) @ leaf.components.T).pow(2).sum(0)
    return _floor(eig - spread, eig)


def _floor(variance: torch.Tensor, eig: torch.Tensor) -> torch.Tensor:
    """(K,) variances floored at 1 % of the leaf's eigenvalues ``eig (K,)`` (and above 0)."""
    return variance.clamp_min(0.01 * eig).clamp_min(torch.finfo(eig.dtype).tiny)


class FixedReads:
    """The parent's colour read at fixed positions in the leaf region, the taps built once.

    Built by :meth:`LeafRegion.fixed_reads` from read positions (B, P_l, 2); the bilinear taps
    of every frame are kept, and the parent's colour models only on the region's ``sub_pixels``
    entries some tap touches. :meth:`hue` and :meth:`sat` equal :meth:`LeafRegion.sample` of
    :meth:`LeafRegion.parent_hue` / :meth:`LeafRegion.parent_sat` (cos, sin of the hue) at those
    positions, within float rounding, at the cost of the touched entries.
    """

    def __init__(self, region: LeafRegion, positions: torch.Tensor) -> None:
        index, self.weight = _taps(positions, region.sub_mask, region.sub_lookup)
        entries, self.index = torch.unique(index, return_inverse=True)
        hue_base, hue_basis, sat_mean, sat_basis = region._colour_rows
        self.hue_base, self.hue_basis = hue_base[entries], hue_basis[:, entries]
        self.sat_mean, self.sat_basis = sat_mean[entries], sat_basis[:, entries]

    def hue(self, b_hue: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """(R, K_hue) parent hue weights of frames ``rows (R,)`` → (R, 2, P_l) cos, sin of the hue read there."""
        hue = self.hue_base + b_hue @ self.hue_basis
        return _gather(torch.stack([torch.cos(hue), torch.sin(hue)], 1), self.index[rows], self.weight[rows])

    def sat(self, b_sat: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """(R, K_sat) parent saturation weights of frames ``rows (R,)`` → (R, P_l) the saturation read there."""
        sat = (self.sat_mean + b_sat @ self.sat_basis).clamp_min(0)
        return _gather(sat[:, None], self.index[rows], self.weight[rows])[:, 0]


class LeafRegion:
    """The fixed geometry between a leaf and its parent node, built once from the two models.

    Attributes (tensors in the parent's dtype):
        positions: (N_l,) the leaf's points in the parent's shapes.
        rotation, translation: (2, 2), (2,), leaf-aligned → parent-aligned,
            ``x_parent = x_leaf @ Rᵀ + t`` (the leaf's mean shape onto the parent mean's leaf points).
        paste_pixels: (P_c,) parent texture entries covered by the leaf at the mean parent shape.
        paste_index, paste_weight: (P_c, 4), the bilinear taps (into leaf texture vectors) of
            those pixels: the fixed warp leaf frame → parent frame, a sparse (P_c, P_l) matrix.
        candidates: (M_c,) parent triangles with a vertex among the leaf's points.
        start_triangle: (P_l,) parent triangle holding each leaf pixel at the mean shapes.
        sub_pixels: (S,) parent texture entries the leaf region can read (a box around the
            candidates' reference triangles); ``sub_mask (h, w)``, ``sub_lookup (h·w,)``.
        noise: ``{"lum", "shape", "hue", "sat"}`` → () the per-entry variance of the leaf's data
            that the parent's parameters cannot explain (the σ² of the data terms), and
            ``"leaf"`` → (k_l,) the same per leaf mode; built on first use (:attr:`noise`).
        leaf_offset: (k_l,) the leaf parameters of the mean parent's leaf region (built on
            first use).
        outline_precision: (k, k) the χ² of the parent's shape off the leaf, in c (built on first use).
    """

    def __init__(self, parent: Node, leaf: Node) -> None:
        dtype = parent.mean_shape.dtype
        pframe, lframe = parent.frame, leaf.frame
        self.parent, self.leaf = parent, leaf
        self.positions = parent.positions(leaf.indices)
        _, rotation, translation = procrustes(
            leaf.mean_shape[None].double(), parent.mean_shape[self.positions].double()
        )
        self.rotation, self.translation = rotation[0].to(dtype), translation[0].to(dtype)

        # the fixed paste warp: parent-frame pixels inside the leaf's triangles at the parent's leaf points
        dst = pframe.points.double()[self.positions]
        centres = _centres(pframe.pixels, pframe.size[1], torch.float64)
        lo, hi = dst.amin(0) - 1, dst.amax(0) + 1
        near = ((centres >= lo) & (centres <= hi)).all(-1).nonzero().squeeze(1)
        tri = _locate(centres[near], dst, lframe.triangles)
        lam = barycentric(centres[near], dst[lframe.triangles[tri]])
        inside = lam.amin(-1) >= _INSIDE
        src = (lam[inside, :, None] * lframe.points.double()[lframe.triangles[tri[inside]]]).sum(-2)
        index, weight = _taps(src, lframe.mask, _lookup(lframe.pixels, lframe.size))
        self.paste_pixels = near[inside]
        self.paste_index, self.paste_weight = index, weight.to(dtype)

        # the leaf region of a synthesised parent: leaf pixels located in the parent's triangles
        in_leaf = torch.isin(pframe.triangles, self.positions).any(1)
        self.candidates = in_leaf.nonzero().squeeze(1)
        start = lframe.interpolation.double() @ dst  # (P_l, 2) leaf pixels at the parent mean, parent frame
        self.start_triangle = self.candidates[_locate(start, pframe.points.double(), pframe.triangles[self.candidates])]
        corners = pframe.points[pframe.triangles[self.candidates]].reshape(-1, 2).double()
        box_lo, box_hi = corners.amin(0) - 2, corners.amax(0) + 2
        every = _centres(pframe.pixels, pframe.size[1], torch.float64)
        self.sub_pixels = ((every >= box_lo) & (every <= box_hi)).all(-1).nonzero().squeeze(1)
        flat = pframe.pixels[self.sub_pixels]
        self.sub_mask = (
            torch.zeros(pframe.size[0] * pframe.size[1], dtype=torch.bool).index_fill_(0, flat, True).view(pframe.size)
        )
        self.sub_lookup = _lookup(flat, pframe.size)

    # ---------------------------------------------------------------- leaf → parent (paste)

    def place_shape(self, leaf_shape: torch.Tensor) -> torch.Tensor:
        """(B, N_l, 2) leaf-aligned shapes → (B, N_l, 2) in the parent's aligned frame."""
        return leaf_shape @ self.rotation.to(leaf_shape.dtype).T + self.translation.to(leaf_shape.dtype)

    def paste(self, leaf_values: torch.Tensor) -> torch.Tensor:
        """(B, C, P_l) leaf texture vectors → (B, C, P_c) their values at :attr:`paste_pixels`."""
        batch = leaf_values.shape[0]
        index = self.paste_index.expand(batch, -1, -1)
        return _gather(leaf_values, index, self.paste_weight.to(leaf_values.dtype).expand(batch, -1, -1))

    # ---------------------------------------------------------------- parent → leaf (sample)

    def parent_positions(self, parent_shape: torch.Tensor) -> torch.Tensor:
        """Where each leaf pixel reads the parent's reference frame, for parent shapes.

        Args:
            parent_shape: (B, N_p, 2) aligned parent shapes.

        Returns:
            (B, P_l, 2) parent reference-frame x, y; differentiable in the shape. A pixel
            outside its triangle at the mean is re-located among the candidate triangles;
            one outside all of them (a folded shape) reads by the least-outside one's map.
        """
        triangles = self.parent.frame.triangles
        q = torch.einsum(
            "pn,bnd->bpd", self.leaf.frame.interpolation.to(parent_shape.dtype), parent_shape[:, self.positions]
        )
        tri = self.start_triangle.expand(parent_shape.shape[0], -1)
        batch = torch.arange(parent_shape.shape[0])[:, None, None]
        lam = barycentric(q, parent_shape[batch, triangles[tri]])
        bad = (lam.detach().amin(-1) < _INSIDE).nonzero(as_tuple=True)
        if bad[0].numel():
            found = _locate(q.detach()[bad][:, None], parent_shape.detach()[bad[0]], triangles[self.candidates])
            tri = tri.index_put(bad, self.candidates[found[:, 0]])
            lam = barycentric(q, parent_shape[batch, triangles[tri]])
        corners = self.parent.frame.points.to(parent_shape.dtype)[triangles[tri]]  # (B, P_l, 3, 2)
        return (lam[..., None] * corners).sum(-2)

    def sample(self, parent_values: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        """(B, C, S) parent values on :attr:`sub_pixels` read at ``positions (B, P_l, 2)`` → (B, C, P_l)."""
        index, weight = _taps(positions, self.sub_mask, self.sub_lookup)
        return _gather(parent_values, index, weight)

    def fixed_reads(self, positions: torch.Tensor) -> FixedReads:
        """The parent's colour read at fixed ``positions (B, P_l, 2)`` (:class:`FixedReads`)."""
        return FixedReads(self, positions)

    def leaf_reading(self, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The leaf region of the parent synthesised from c, as the leaf's own data.

        Args:
            c: (B, k) parent appearance parameters.

        Returns:
            ``(shape, lum)``: (B, N_l, 2) the parent shape's leaf points rigidly aligned to
            the leaf's mean shape (as the leaf's own frames are), and (B, P_l) the parent
            luminance read in the leaf's reference frame (:meth:`sample`). Differentiable in c.
        """
        shape, texture = self.parent.appearance.decode(c, self.sub_pixels)
        lum = self.sample(texture[:, None], self.parent_positions(shape))[:, 0]
        return procrustes(shape[:, self.positions], self.leaf.mean_shape.to(c.dtype))[0], lum

    def leaf_parameters(self, c: torch.Tensor) -> torch.Tensor:
        """The leaf model's reading of the parent: (B, k) parent c → (B, k_l) the leaf appearance
        parameters of :meth:`leaf_reading`. Differentiable in c."""
        return self.leaf.appearance.encode(*self.leaf_reading(c))

    @functools.cached_property
    def _colour_rows(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The parent's colour models on :attr:`sub_pixels`: hue offset + mean (S,), hue basis (K_hue, S),
        saturation mean (S,), saturation basis (K_sat, S)."""
        colour, sub = self.parent.colour, self.sub_pixels
        hue, sat = colour.hue, colour.sat
        return colour.hue_offset[sub] + hue.mean[sub], hue.components[:, sub], sat.mean[sub], sat.components[:, sub]

    def parent_hue(self, b_hue: torch.Tensor) -> torch.Tensor:
        """(B, K_hue) parent hue weights → (B, S) the parent's hue on :attr:`sub_pixels` (offset + PCA, not wrapped)."""
        base, basis = self._colour_rows[:2]
        return base + b_hue @ basis

    def parent_sat(self, b_sat: torch.Tensor) -> torch.Tensor:
        """(B, K_sat) parent saturation weights → (B, S) the parent's saturation on :attr:`sub_pixels` (≥ 0)."""
        mean, basis = self._colour_rows[2:]
        return (mean + b_sat @ basis).clamp_min(0)

    def colour_reading(self, b_hue: torch.Tensor, b_sat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The parent's colour in the leaf region, as the leaf's colour data, at the mean parent shape.

        Args:
            b_hue, b_sat: (B, K_hue), (B, K_sat) parent colour weights.

        Returns:
            ``(hue, sat)``: (B, P_l) each, the hue as the leaf's hue model sees it (its
            difference from the leaf's offset, 0 where the saturation is below the leaf's
            floor) and the saturation.
        """
        rows = b_hue.new_zeros(b_hue.shape[0], dtype=torch.long)
        cos, sin = self._mean_reads.hue(b_hue, rows).unbind(1)
        sat = self._mean_reads.sat(b_sat, rows)
        return self.leaf.colour.hue_difference(torch.atan2(sin, cos), sat), sat

    @functools.cached_property
    def _mean_reads(self) -> FixedReads:
        """The reads of the parent's colour at the mean parent shape (one frame's taps)."""
        return self.fixed_reads(self.parent_positions(self.parent.mean_shape[None]).detach())

    @functools.cached_property
    def leaf_offset(self) -> torch.Tensor:
        """(k_l,) the leaf parameters of the mean parent's leaf region (the mean leaf's are 0)."""
        with torch.no_grad():
            return self.leaf_parameters(self.parent.mean_shape.new_zeros(1, self.parent.appearance.n_components))[0]

    @functools.cached_property
    def outline_precision(self) -> torch.Tensor:
        """(k, k) ``H``: ``(c − b)ᵀ H (c − b)`` is the χ² between the parent shapes of c and of b
        at every point the leaf does not hold, over the parent shape PCA's unexplained variance per
        coordinate (floored at 1 % of its variance). Shapes are linear in c, so it is exact. A fit
        into a base (a plate's face) observes the base's outline with it."""
        app, shape = self.parent.appearance, self.parent.appearance.shape
        held = torch.zeros(self.parent.n_points, dtype=torch.bool)
        held[self.positions] = True
        # Δ shape off the leaf = Δc @ jac: the combined model's shape rows, then the shape PCA's
        jac = app.combined.components[:, : shape.n_components] @ shape.components[:, (~held).repeat_interleave(2)]
        per_coordinate = shape.total_variance / shape.dim
        unexplained = (per_coordinate - shape.eigenvalues.sum() / shape.dim).clamp_min(0.01 * per_coordinate)
        return jac @ jac.T / (app.shape_weight**2 * unexplained)

    def unexplained(self, c: torch.Tensor, leaf_c: torch.Tensor) -> torch.Tensor:
        """(k_l,) the mean square per leaf mode of ``leaf_c (B, k_l)`` less the reading of the
        parents ``c (B, k)`` of the same frames (:meth:`leaf_parameters`, centred on the mean
        parent's): what the parent leaves unexplained of the leaf, measured."""
        with torch.no_grad():
            total = leaf_c.new_zeros(leaf_c.shape[1])
            for start in range(0, c.shape[0], _CHUNK):
                rows = slice(start, start + _CHUNK)
                total += (leaf_c[rows] - self.leaf_parameters(c[rows]) + self.leaf_offset).pow(2).sum(0)
            return total / c.shape[0]

    @functools.cached_property
    def noise(self) -> dict[str, torch.Tensor]:
        """The variances of the data terms: what the parent's parameters cannot explain of the leaf.

        ``"leaf"`` (k_l,): per leaf appearance mode, the leaf node's measured ``unexplained``
        (:func:`fit_noise`) floored at 1 % of the leaf's variance, or where it holds none, the
        estimate from the two models: the leaf's training variance minus the variance of
        :meth:`leaf_parameters` under the parent's prior (:func:`_unexplained`).
        ``"lum"``, ``"shape"`` (): the estimate carried to the leaf's pixels and shape
        coordinates through its model, ``Σ_j ν_j ‖Q_g,j‖² / P_l`` and
        ``Σ_j ν_j ‖Q_x,j‖² / (r² · 2 N_l)`` (the estimate's, not the measurement's: the
        simplex stops at one unit per pixel). ``"hue"``, ``"sat"`` (): per leaf pixel, the
        same estimate for the parent's colour read at the mean shape (:meth:`colour_reading`)
        against the leaf's colour PCAs, ``Σ_j ν_j / P_l``. Each per-entry variance is
        floored at 1 % of the leaf's.
        """
        app, colour = self.parent.appearance, self.parent.colour
        leaf_app, leaf_colour = self.leaf.appearance, self.leaf.colour
        dtype = self.parent.mean_shape.dtype
        scale, hue_scale, sat_scale = (
            pca.floored_eigenvalues.sqrt().to(dtype) for pca in (app.combined, colour.hue, colour.sat)
        )
        hue_zero, sat_zero = hue_scale.new_zeros(1, hue_scale.numel()), sat_scale.new_zeros(1, sat_scale.numel())
        k_l = leaf_app.n_components
        eig = leaf_app.combined_eigenvalues
        modes = PCA(scale.new_zeros(k_l), torch.eye(k_l, dtype=dtype), eig, eig.sum())
        measured = self.leaf.unexplained.to(dtype)

        def per_entry(total: torch.Tensor, pca: PCA) -> torch.Tensor:
            return (total / pca.dim).clamp_min(0.01 * pca.total_variance / pca.dim).clamp_min(torch.finfo(dtype).tiny)

        with torch.no_grad():
            estimate = _unexplained(self.leaf_parameters, scale, modes)
            q_x, q_g = leaf_app.Q
            hue = _unexplained(
                lambda b: self.colour_reading(b, sat_zero.expand(b.shape[0], -1))[0], hue_scale, leaf_colour.hue
            )
            sat = _unexplained(
                lambda b: self.colour_reading(hue_zero.expand(b.shape[0], -1), b)[1], sat_scale, leaf_colour.sat
            )
            return {
                "leaf": _floor(measured, eig) if measured.numel() == k_l else estimate,
                "lum": per_entry((estimate * q_g.pow(2).sum(0)).sum(), leaf_app.texture),
                "shape": per_entry((estimate * q_x.pow(2).sum(0)).sum() / leaf_app.shape_weight**2, leaf_app.shape),
                "hue": per_entry(hue.sum(), leaf_colour.hue),
                "sat": per_entry(sat.sum(), leaf_colour.sat),
            }


def fit_noise(hierarchy: Hierarchy, corpus: Corpus, max_frames: int = NOISE_FRAMES) -> None:
    """Measure and store every child node's ``unexplained`` variance on its training frames.

    For each (parent, child) pair, both are encoded from at most ``max_frames`` of the
    hierarchy's ``training_frames`` of ``corpus`` (evenly spaced) and the child's
    :attr:`~facetorch.appearance.hierarchy.Node.unexplained` set to
    :meth:`LeafRegion.unexplained` of their codes; :attr:`LeafRegion.noise` then uses it.

    Example:
        >>> from facetorch.synthetic import make_corpus
        >>> corpus = make_corpus(seconds=1.0, size=64, seed=1)
        >>> model = Hierarchy.fit(corpus, variance=0.95)
        >>> fit_noise(model, corpus)
        >>> model["mouth"].unexplained.shape == (model["mouth"].appearance.n_components,)
        True
    """
    used = hierarchy.training_frames
    used = used[torch.linspace(0, used.numel() - 1, min(max_frames, used.numel())).round().long().unique()]
    codes = hierarchy.encode(corpus.frames, corpus.landmarks[used].float(), rows=used)
    for parent in hierarchy.nodes():
        for leaf in parent.subnodes.values():
            leaf.unexplained = LeafRegion(parent, leaf).unexplained(codes[parent.name][0], codes[leaf.name][0])
