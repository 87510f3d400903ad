r"""Driving a parent node from its leaves (paper section 5): face parameters from a mouth trajectory.

A leaf (the mouth) is animated by its own parameters: appearance ``c_l`` and colour
weights ``b_hue``, ``b_sat`` per frame. The parent (the face) needs parameters whose
synthesised face *contains that mouth*. Three ways to get them, each batched over frames:

**Parent approximation** (5.2, :func:`approximation`). Decode the leaf (eq. 1–3), paste it
into the *mean* parent and project the result into the parent model:

* shape: the leaf's aligned shape is moved into the parent's aligned frame by the rigid
  transform ``(R, t)`` that takes the leaf's mean shape onto the leaf points of the
  parent's mean shape (:func:`facetorch.shape.procrustes`, computed once), and replaces
  those points of the parent mean shape;
* luminance: the leaf texture is warped (piecewise-affinely, leaf triangles) from the
  leaf's reference frame onto the leaf points of the parent's reference frame and replaces
  those pixels of the mean parent texture. Source and destination are fixed, so the warp
  is a fixed sparse matrix (four bilinear taps per covered parent pixel), built once;
* ``b_x = P_xᵀ(x − x̄)``, ``b_g = P_gᵀ(g − ḡ)``, ``c = Qᵀ[W_x b_x; b_g]`` (the
  appearance model's ``encode``);
* colour: the leaf's chroma (I, Q) — linear, unlike the hue angle — is warped the same
  way over the mean parent chroma, turned back into hue and saturation and projected
  by eq. 3.

Several leaves can be pasted before one projection (:class:`ParentApproximation`), which
is one way of merging facial areas.

**The objective** (:func:`objective`). For parent parameters c, decode the parent shape
x(c) and luminance g(c); every leaf reference pixel p sits at a fixed barycentric
position in the leaf's triangles, so at ``q_p = Σ w_pa x_a(c)`` in the parent's aligned
frame (leaf points of x); find the parent triangle holding ``q_p`` in x(c), and read
g(c) there (the same barycentric position in the parent's reference frame, bilinear).
That is the leaf region of the synthesised parent, in the leaf's reference frame, in a
single interpolation. The data term is a χ²::

    E(c) = Σ_p (g_leaf,p − g_p(c))² / σ²

with σ² the leaf luminance the parent cannot explain, per pixel (below), so one unit
per pixel is the noise level: the frames' own face c sit at about that. Hue is compared
as ``2 (1 − cos Δhue)`` (≈ Δhue², smooth across ±π) where the leaf's saturation is
defined, saturation as a squared difference, each over its model's residual variance.

**The leaf's reading of the parent** (:meth:`LeafRegion.leaf_parameters`): the same
region, with the parent shape's leaf points rigidly aligned to the leaf's mean shape,
encoded by the leaf's own appearance model: ``m(c)``, (k_l,) leaf parameters, nearly
linear in c. Under the parent's prior c ~ N(0, Λ) its spread per leaf mode is
``Σ_k ((m_j(√λ_k e_k) − m_j(−√λ_k e_k)) / 2)²`` (sigma points); the leaf's own training
variance λ_l,j minus that is what the parent leaves unexplained, ν_j (floored at 1 %).
Carried to pixels through the leaf's model, ``σ² = Σ_j ν_j ‖Q_g,j‖² / P_l``.

**Downhill simplex** (5.1, :func:`simplex`): Nelder–Mead on E over c, in whitened
coordinates ``z = c / √λ`` (λ the combined eigenvalues), from the mean ``z = 0`` with an
initial simplex of one standard deviation along every axis; it stops when E falls below
a threshold (by default the noise level, one unit per leaf pixel), when the simplex has
collapsed (scipy's ``xatol``/``fatol`` test) or after an iteration cap. All frames'
simplices advance together (:func:`nelder_mead`, which takes exactly scipy's steps). Then
b_hue and b_sat the same way, the parent shape held at the found c. E has no prior: the
parent modes that barely touch the leaf region are left wherever the search puts them,
so below the noise level it only fits noise with them.

**Gradient fitting** (new, :func:`gradient`): the MAP estimate of c given the leaf
parameters (:func:`leaf_objective`)::

    Σ_j (c_l,j − m_j(c) + m_j(0))² / ν_j + prior · Σ_k c_k² / λ_k

with ``prior = 1`` twice the negative log posterior under the parent's Gaussian prior
and Gaussian noise ν per leaf mode (the leaf's shape and luminance, compared in the
leaf model's coordinates, where their residuals are nearly independent, unlike the
pixels'), minimised by L-BFGS through the differentiable sampling, initialised from
the approximation. Its target is the conditional mean of the face given the mouth, so
it cannot recover what the mouth does not determine (blinks, say). Colour: the pixel
χ² of hue and saturation with the same prior.

Example:
    >>> import torch
    >>> from facetorch.appearance.hierarchy import Hierarchy
    >>> from facetorch.synthetic import make_corpus
    >>> corpus = make_corpus(seconds=1.0, size=64, seed=1)
    >>> model = Hierarchy.fit(corpus, variance=0.95)
    >>> codes = model.encode(corpus.frames, corpus.landmarks)
    >>> fit = approximation(model, *codes["mouth"])
    >>> fit.c.shape == codes["face"][0].shape
    True
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping, Sequence
from typing import Literal, NamedTuple

import torch

from ..appearance.color import hue_saturation, iq_from_hue_saturation, wrap_angle
from ..appearance.hierarchy import Hierarchy, Node
from ..appearance.models import ColourModel
from ..appearance.shape import procrustes
from ..core.checks import check_finite, check_shape
from ..core.pca import PCA
from ..errors import InputError

__all__ = [
    "ParentFit",
    "LeafRegion",
    "ParentApproximation",
    "approximation",
    "objective",
    "leaf_objective",
    "nelder_mead",
    "simplex",
    "gradient",
    "fit_parent",
]

_BLOCK = 1024
"""Frames the approximation pastes and projects at once (its per-pixel temporaries are a block's)."""

_INSIDE = -1e-6
"""Barycentric slack: a point whose smallest barycentric coordinate is above this is inside."""

LeafParameters = tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]
"""A leaf trajectory: ``(c (B, k_l), b_hue (B, K_hue) or None, b_sat (B, K_sat) or None)``."""


class ParentFit(NamedTuple):
    """Parent parameters: ``c`` (B, k), ``b_hue`` (B, K_hue), ``b_sat`` (B, K_sat)."""

    c: torch.Tensor
    b_hue: torch.Tensor
    b_sat: torch.Tensor


# --------------------------------------------------------------------------- geometry


def _barycentric(points: torch.Tensor, vertices: torch.Tensor) -> torch.Tensor:
    """Barycentric coordinates of ``points (..., 2)`` in triangles ``vertices (..., 3, 2)`` → (..., 3).

    Degenerate triangles give coordinates far outside (never "inside"), without inf or NaN.
    """
    a, b, c = vertices.unbind(-2)
    e1, e2, d = b - a, c - a, points - a
    cross = lambda u, v: u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]  # noqa: E731
    area = cross(e1, e2)
    ok = area.abs() > 1e-12
    area = torch.where(ok, area, torch.ones_like(area))
    l1 = torch.where(ok, cross(d, e2) / area, torch.full_like(area, -1e6))
    l2 = torch.where(ok, cross(e1, d) / area, torch.full_like(area, -1e6))
    return torch.stack([1 - l1 - l2, l1, l2], -1)


def _locate(points: torch.Tensor, vertices: torch.Tensor, triangles: torch.Tensor) -> torch.Tensor:
    """Triangle (of ``triangles (M, 3)``) that best holds each point: the one whose smallest barycentric
    coordinate is largest (the containing one if any). ``points (..., Q, 2)``, ``vertices (..., N, 2)``
    → (..., Q) long."""
    lam = _barycentric(points[..., :, None, :], vertices[..., triangles, :][..., None, :, :, :])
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
    flat = index.reshape(batch, 1, -1).expand(batch, channels, -1)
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
    return (eig - spread).clamp_min(0.01 * eig).clamp_min(torch.finfo(eig.dtype).tiny)


def _scale(pca: PCA) -> torch.Tensor:
    """(K,) standard deviations of a PCA's weights (floored), the whitening of searches and priors."""
    eig = pca.eigenvalues
    floor = (
        (torch.finfo(eig.dtype).eps * eig.max()).clamp_min(torch.finfo(eig.dtype).tiny)
        if eig.numel()
        else eig.new_ones(())
    )
    return eig.clamp_min(floor).sqrt()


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
        lam = _barycentric(centres[near], dst[lframe.triangles[tri]])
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
        lam = _barycentric(q, parent_shape[batch, triangles[tri]])
        bad = (lam.detach().amin(-1) < _INSIDE).nonzero(as_tuple=True)
        if bad[0].numel():
            found = _locate(q.detach()[bad][:, None], parent_shape.detach()[bad[0]], triangles[self.candidates])
            tri = tri.index_put(bad, self.candidates[found[:, 0]])
            lam = _barycentric(q, parent_shape[batch, triangles[tri]])
        corners = self.parent.frame.points.to(parent_shape.dtype)[triangles[tri]]  # (B, P_l, 3, 2)
        return (lam[..., None] * corners).sum(-2)

    def sample(self, parent_values: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        """(B, C, S) parent values on :attr:`sub_pixels` read at ``positions (B, P_l, 2)`` → (B, C, P_l)."""
        index, weight = _taps(positions, self.sub_mask, self.sub_lookup)
        return _gather(parent_values, index, weight)

    def leaf_reading(self, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The leaf region of the parent synthesised from c, as the leaf's own data.

        Args:
            c: (B, k) parent appearance parameters.

        Returns:
            ``(shape, lum)``: (B, N_l, 2) the parent shape's leaf points rigidly aligned to
            the leaf's mean shape (as the leaf's own frames are), and (B, P_l) the parent
            luminance read in the leaf's reference frame (:meth:`sample`). Differentiable in c.
        """
        shape, texture = self.decode_parent(c)
        lum = self.sample(texture[:, None], self.parent_positions(shape))[:, 0]
        return procrustes(shape[:, self.positions], self.leaf.mean_shape.to(c.dtype))[0], lum

    def leaf_parameters(self, c: torch.Tensor) -> torch.Tensor:
        """The leaf model's reading of the parent: (B, k) parent c → (B, k_l) the leaf appearance
        parameters of :meth:`leaf_reading`. Differentiable in c."""
        return self.leaf.appearance.encode(*self.leaf_reading(c))

    def colour_reading(self, b_hue: torch.Tensor, b_sat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The parent's colour in the leaf region, as the leaf's colour data, at the mean parent shape.

        Args:
            b_hue, b_sat: (B, K_hue), (B, K_sat) parent colour weights.

        Returns:
            ``(hue, sat)``: (B, P_l) each, the hue as the leaf's hue model sees it (its
            difference from the leaf's offset, 0 where the saturation is below the leaf's
            floor) and the saturation.
        """
        colour = self.parent.colour
        sub = self.sub_pixels
        hue = colour.hue_offset[sub] + colour.hue.mean[sub] + b_hue @ colour.hue.components[:, sub]
        sat = (colour.sat.mean[sub] + b_sat @ colour.sat.components[:, sub]).clamp_min(0)
        positions = self.parent_positions(self.parent.mean_shape[None]).expand(b_hue.shape[0], -1, -1)
        cos, sin, sat = self.sample(torch.stack([torch.cos(hue), torch.sin(hue), sat], 1), positions).unbind(1)
        return self.leaf.colour.hue_difference(torch.atan2(sin, cos), sat), sat

    @functools.cached_property
    def leaf_offset(self) -> torch.Tensor:
        """(k_l,) the leaf parameters of the mean parent's leaf region (the mean leaf's are 0)."""
        with torch.no_grad():
            return self.leaf_parameters(self.parent.mean_shape.new_zeros(1, self.parent.appearance.n_components))[0]

    @functools.cached_property
    def noise(self) -> dict[str, torch.Tensor]:
        """The variances of the data terms: what the parent's parameters cannot explain of the leaf.

        ``"leaf"`` (k_l,): per leaf appearance mode, the leaf's training variance minus the
        variance of :meth:`leaf_parameters` under the parent's prior (:func:`_unexplained`).
        ``"lum"``, ``"shape"`` (): that residual carried to the leaf's pixels and shape
        coordinates through its model, ``Σ_j ν_j ‖Q_g,j‖² / P_l`` and
        ``Σ_j ν_j ‖Q_x,j‖² / (r² · 2 N_l)``. ``"hue"``, ``"sat"`` (): per leaf pixel, the
        same for the parent's colour read at the mean shape (:meth:`colour_reading`)
        against the leaf's colour PCAs, ``Σ_j ν_j / P_l``. Each per-entry variance is
        floored at 1 % of the leaf's.
        """
        app, colour = self.parent.appearance, self.parent.colour
        leaf_app, leaf_colour = self.leaf.appearance, self.leaf.colour
        dtype = self.parent.mean_shape.dtype
        scale, hue_scale, sat_scale = (_scale(pca).to(dtype) for pca in (app.combined, colour.hue, colour.sat))
        hue_zero, sat_zero = hue_scale.new_zeros(1, hue_scale.numel()), sat_scale.new_zeros(1, sat_scale.numel())
        k_l = leaf_app.n_components
        modes = PCA(
            scale.new_zeros(k_l),
            torch.eye(k_l, dtype=dtype),
            leaf_app.combined_eigenvalues,
            leaf_app.combined_eigenvalues.sum(),
        )

        def per_entry(total: torch.Tensor, pca: PCA) -> torch.Tensor:
            return (total / pca.dim).clamp_min(0.01 * pca.total_variance / pca.dim).clamp_min(torch.finfo(dtype).tiny)

        with torch.no_grad():
            leaf = _unexplained(self.leaf_parameters, scale, modes)
            q_x, q_g = leaf_app.Q
            hue = _unexplained(
                lambda b: self.colour_reading(b, sat_zero.expand(b.shape[0], -1))[0], hue_scale, leaf_colour.hue
            )
            sat = _unexplained(
                lambda b: self.colour_reading(hue_zero.expand(b.shape[0], -1), b)[1], sat_scale, leaf_colour.sat
            )
            return {
                "leaf": leaf,
                "lum": per_entry((leaf * q_g.pow(2).sum(0)).sum(), leaf_app.texture),
                "shape": per_entry((leaf * q_x.pow(2).sum(0)).sum() / leaf_app.shape_weight**2, leaf_app.shape),
                "hue": per_entry(hue.sum(), leaf_colour.hue),
                "sat": per_entry(sat.sum(), leaf_colour.sat),
            }

    def decode_parent(self, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Parent appearance parameters (B, k) → aligned shape (B, N_p, 2) and luminance on the sub pixels (B, S).

        The appearance model's ``decode`` restricted to the pixels the leaf can read.
        """
        model = self.parent.appearance
        check_shape(c, ["B", str(model.n_components)], "parent c")
        b_x, b_g = model.combined.instance(c).split([model.shape.n_components, model.texture.n_components], -1)
        shape = model.shape.instance(b_x / model.shape_weight).unflatten(-1, (model.n_points, 2))
        texture = model.texture
        return shape, texture.mean[self.sub_pixels] + b_g @ texture.components[:, self.sub_pixels]


# --------------------------------------------------------------------------- inputs


def _resolve(model: Hierarchy | Node, leaf: str) -> tuple[Node, Node]:
    """The parent node and the leaf node called ``leaf``."""
    if isinstance(model, Hierarchy):
        try:
            parent = model.parent(leaf)
        except KeyError as err:
            raise InputError(str(err.args[0])) from None
        if parent is None:
            raise InputError(f"node {leaf!r} is the root of the hierarchy; it has no parent to drive")
        return parent, parent.subnodes[leaf]
    if not isinstance(model, Node):
        raise InputError(f"expected a Hierarchy or a parent Node, got {type(model).__name__}")
    if leaf not in model.subnodes:
        raise InputError(f"node {model.name!r} has no child {leaf!r}; children: {list(model.subnodes)}")
    return model, model.subnodes[leaf]


def _check_params(
    node: Node, c: torch.Tensor, b_hue: torch.Tensor | None, b_sat: torch.Tensor | None, who: str
) -> LeafParameters:
    """Check one node's parameters against its model; missing colour weights become the mean (zeros)."""
    sizes = {
        "c": node.appearance.n_components,
        "b_hue": node.colour.hue.n_components,
        "b_sat": node.colour.sat.n_components,
    }
    out = []
    for name, value in (("c", c), ("b_hue", b_hue), ("b_sat", b_sat)):
        if value is None and name != "c":
            value = c.new_zeros(c.shape[0], sizes[name])
        if not isinstance(value, torch.Tensor) or not value.is_floating_point():
            raise InputError(
                f"{who} {name} must be a floating-point tensor, got {getattr(value, 'dtype', type(value).__name__)}"
            )
        check_shape(value, ["B", str(sizes[name])], f"{who} {name} (node {node.name!r}: {sizes[name]} weights)")
        if value.shape[0] != c.shape[0]:
            raise InputError(f"{who} {name} has {value.shape[0]} frames, c has {c.shape[0]}")
        check_finite(value, f"{who} {name}")
        out.append(value)
    return out[0], out[1], out[2]


# --------------------------------------------------------------------------- 5.2 approximation


class ParentApproximation:
    """Parent model approximation (5.2) from one or more leaves, with the fixed warps built once.

    Args:
        parent: the parent node.
        leaves: names of its children to paste, in order (a later leaf wins where two overlap).

    Calling it with ``{leaf name: (c, b_hue, b_sat)}`` (one entry per leaf; colour weights
    may be None for the leaf's mean colour) gives the parent's :class:`ParentFit`. Frames are
    independent; they are taken ``_BLOCK`` at a time, so any number of them needs the memory
    of a block.
    """

    def __init__(self, parent: Node, leaves: Sequence[str] = ("mouth",)) -> None:
        if isinstance(leaves, str):
            leaves = (leaves,)
        self.parent = parent
        self.regions = {name: LeafRegion(*_resolve(parent, name)) for name in leaves}
        app, colour = parent.appearance, parent.colour
        # the mean parent colour, and its weights: the pasted pixels' changes are added to these
        zeros = [parent.mean_shape.new_zeros(1, pca.n_components) for pca in (colour.hue, colour.sat)]
        mean_hue, mean_sat = colour.decode(*zeros)
        self.base = (app.shape.project(parent.mean_shape.reshape(1, -1)), *colour.encode(mean_hue, mean_sat))
        # per leaf, the entries it sets (a later leaf wins) and the model rows there:
        # the projection of the pasted parent is the mean's plus these rows times the change
        taken_pixels = torch.zeros(parent.frame.n_pixels, dtype=torch.bool)
        taken_points = torch.zeros(parent.n_points, dtype=torch.bool)
        self.rows: dict[str, dict[str, torch.Tensor]] = {}
        for name in reversed(list(self.regions)):
            region = self.regions[name]
            keep_pixels, keep_points = ~taken_pixels[region.paste_pixels], ~taken_points[region.positions]
            taken_pixels[region.paste_pixels] = True
            taken_points[region.positions] = True
            pixels, points = region.paste_pixels[keep_pixels], region.positions[keep_points]
            coords = torch.stack([2 * points, 2 * points + 1], 1).flatten()
            self.rows[name] = {
                "keep_pixels": keep_pixels,
                "keep_points": keep_points,
                "shape_mean": parent.mean_shape[points],
                "shape_basis": app.shape.components[:, coords].T,
                "lum_mean": app.texture.mean[pixels],
                "lum_basis": app.texture.components[:, pixels].T,
                "hue_offset": colour.hue_offset[pixels],
                "hue_basis": colour.hue.components[:, pixels].T,
                "hue_mean": _hue_difference(
                    colour, mean_hue[0, pixels], mean_sat[0, pixels], colour.hue_offset[pixels]
                ),
                "sat_mean": mean_sat[0, pixels],
                "sat_basis": colour.sat.components[:, pixels].T,
            }

    def __call__(self, leaves: Mapping[str, LeafParameters]) -> ParentFit:
        if set(leaves) != set(self.regions):
            raise InputError(f"expected parameters for leaves {sorted(self.regions)}, got {sorted(leaves)}")
        checked, batch = {}, None
        for name, region in self.regions.items():
            checked[name] = _check_params(region.leaf, *leaves[name], who=f"leaf {name!r}")
            if batch is not None and checked[name][0].shape[0] != batch:
                raise InputError(f"leaf {name!r} has {checked[name][0].shape[0]} frames, another leaf has {batch}")
            batch = checked[name][0].shape[0]
        fits = [
            self._block({name: [x[a : a + _BLOCK] for x in params] for name, params in checked.items()})
            for a in range(0, max(batch, 1), _BLOCK)
        ]
        return ParentFit(*(torch.cat(part) for part in zip(*fits)))

    def _block(self, leaves: Mapping[str, LeafParameters]) -> ParentFit:
        """The approximation of a block of frames of checked leaf parameters."""
        parent = self.parent
        app, colour = parent.appearance, parent.colour
        b_x, b_hue, b_sat = self.base
        b_g = 0.0
        batch = next(iter(leaves.values()))[0].shape[0]
        for name, region in self.regions.items():
            (c, hue_w, sat_w), rows = leaves[name], self.rows[name]
            leaf_shape, leaf_lum = region.leaf.appearance.decode(c)
            leaf_hue, leaf_sat = region.leaf.colour.decode(hue_w, sat_w)
            chroma = torch.stack(iq_from_hue_saturation(leaf_hue, leaf_sat), 1)
            lum, i, q = region.paste(torch.cat([leaf_lum[:, None], chroma], 1))[..., rows["keep_pixels"]].unbind(1)
            placed = region.place_shape(leaf_shape)[:, rows["keep_points"]]
            b_x = b_x + (placed - rows["shape_mean"]).flatten(1) @ rows["shape_basis"]
            b_g = b_g + (lum - rows["lum_mean"]) @ rows["lum_basis"]
            hue, sat = hue_saturation(i, q)
            b_hue = (
                b_hue + (_hue_difference(colour, hue, sat, rows["hue_offset"]) - rows["hue_mean"]) @ rows["hue_basis"]
            )
            b_sat = b_sat + (sat - rows["sat_mean"]) @ rows["sat_basis"]
        c = app.combined.project(torch.cat([app.shape_weight * b_x.expand(batch, -1), b_g], -1))
        return ParentFit(c, b_hue.expand(batch, -1), b_sat.expand(batch, -1))


def _hue_difference(colour: ColourModel, hue: torch.Tensor, sat: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """:meth:`ColourModel.hue_difference` on a subset of pixels (``offset`` = their hue offsets)."""
    difference = wrap_angle(hue - offset)
    return torch.where(sat >= colour.min_saturation, difference, torch.zeros_like(difference))


def approximation(
    model: Hierarchy | Node,
    leaf_c: torch.Tensor,
    leaf_hue: torch.Tensor | None = None,
    leaf_sat: torch.Tensor | None = None,
    leaf: str = "mouth",
) -> ParentFit:
    """Parent model approximation (5.2): paste the leaf into the mean parent, project.

    Args:
        model: a hierarchy, or the parent node.
        leaf_c: (B, k_l) the leaf's appearance parameters.
        leaf_hue, leaf_sat: (B, K_hue), (B, K_sat) its colour weights (None: its mean colour).
        leaf: the leaf's name.

    Returns:
        the parent's :class:`ParentFit`.

    Raises:
        InputError: unknown leaf, parameters of the wrong size (another model's), or NaN.
    """
    parent, _ = _resolve(model, leaf)
    return ParentApproximation(parent, (leaf,))({leaf: (leaf_c, leaf_hue, leaf_sat)})


# --------------------------------------------------------------------------- the objective


class _Problem:
    """The leaf's targets and the data terms of one (parent, leaf) pair, per frame."""

    def __init__(
        self, parent: Node, leaf: Node, c: torch.Tensor, b_hue: torch.Tensor | None, b_sat: torch.Tensor | None
    ) -> None:
        c, b_hue, b_sat = _check_params(leaf, c, b_hue, b_sat, who=f"leaf {leaf.name!r}")
        self.region = LeafRegion(parent, leaf)
        self.target_c = c
        leaf_shape, self.target_lum = leaf.appearance.decode(c)
        hue, self.target_sat = leaf.colour.decode(b_hue, b_sat)
        self.target_dir = torch.stack([torch.cos(hue), torch.sin(hue)], 1)  # (B, 2, P_l)
        self.hue_defined = (self.target_sat >= leaf.colour.min_saturation).to(c.dtype)
        self.target_shape = self.region.place_shape(leaf_shape)
        self.noise = self.region.noise
        colour = parent.colour
        sub = self.region.sub_pixels
        self.hue_base, self.hue_basis = colour.hue_offset[sub] + colour.hue.mean[sub], colour.hue.components[:, sub]
        self.sat_base, self.sat_basis = colour.sat.mean[sub], colour.sat.components[:, sub]

    def appearance(self, c: torch.Tensor, rows: torch.Tensor, shape_weight: float) -> torch.Tensor:
        """(R,) luminance χ² (+ ``shape_weight`` × the leaf-shape χ²) of parent parameters
        ``c (R, k)`` against frames ``rows (R,)``."""
        shape, texture = self.region.decode_parent(c)
        got = self.region.sample(texture[:, None], self.region.parent_positions(shape))[:, 0]
        value = (self.target_lum[rows] - got).pow(2).sum(-1) / self.noise["lum"]
        if shape_weight:
            miss = shape[:, self.region.positions] - self.target_shape[rows]
            value = value + shape_weight * miss.pow(2).sum((1, 2)) / self.noise["shape"]
        return value

    def leaf(self, c: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """(R,) χ² between the leaf's parameters and the leaf model's reading of the parent
        ``c (R, k)`` (centred on the mean parent's), over the unexplained variance per leaf mode."""
        miss = self.target_c[rows] - (self.region.leaf_parameters(c) - self.region.leaf_offset)
        return (miss.pow(2) / self.noise["leaf"]).sum(-1)

    def hue(self, b_hue: torch.Tensor, rows: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        """(R,) hue χ², ``2 (1 − cos Δ)`` where the leaf's hue is defined, at fixed read positions."""
        hue = self.hue_base + b_hue @ self.hue_basis
        got = self.region.sample(torch.stack([torch.cos(hue), torch.sin(hue)], 1), positions[rows])
        agreement = (got * self.target_dir[rows]).sum(1)
        return (2 * (1 - agreement) * self.hue_defined[rows]).sum(-1) / self.noise["hue"]

    def sat(self, b_sat: torch.Tensor, rows: torch.Tensor, positions: torch.Tensor) -> torch.Tensor:
        """(R,) saturation χ² at fixed read positions."""
        sat = (self.sat_base + b_sat @ self.sat_basis).clamp_min(0)
        got = self.region.sample(sat[:, None], positions[rows])[:, 0]
        return (self.target_sat[rows] - got).pow(2).sum(-1) / self.noise["sat"]


def _frame_problem(
    model: Hierarchy | Node, c: torch.Tensor, leaf_c: torch.Tensor, leaf: str
) -> tuple[Node, _Problem, torch.Tensor]:
    """The parent node, the fitting problem of ``leaf_c`` (B, k_l) and the checked parent ``c`` (B, k)."""
    parent, node = _resolve(model, leaf)
    problem = _Problem(parent, node, leaf_c, None, None)
    c = _check_params(parent, c, None, None, who="parent")[0]
    if c.shape[0] != leaf_c.shape[0]:
        raise InputError(f"parent c has {c.shape[0]} frames, leaf c has {leaf_c.shape[0]}")
    return parent, problem, c


def objective(
    model: Hierarchy | Node,
    c: torch.Tensor,
    leaf_c: torch.Tensor,
    leaf: str = "mouth",
    prior: float = 0.0,
    shape_weight: float = 0.0,
) -> torch.Tensor:
    """The objective of parent parameters: ``E(c) + shape_weight · E_x(c) + prior · d²(c)`` per frame.

    ``E`` is the χ² between the leaf's luminance and the leaf region of the parent
    synthesised from c, ``E_x`` the χ² between the leaf's shape (placed in the parent's
    frame) and the parent shape's leaf points (module docstring); ``d²(c) = Σ c_k² / λ_k``.
    Differentiable in c. The defaults are the simplex's objective (the paper's E).

    Args:
        model: a hierarchy, or the parent node.
        c: (B, k) parent appearance parameters.
        leaf_c: (B, k_l) leaf appearance parameters.
        leaf: the leaf's name.
        prior: weight of the Mahalanobis prior.
        shape_weight: weight of the shape term.

    Returns:
        (B,) objective values.
    """
    parent, problem, c = _frame_problem(model, c, leaf_c, leaf)
    value = problem.appearance(c, torch.arange(c.shape[0]), shape_weight)
    return value + prior * parent.appearance.combined.mahalanobis(c, squared=True) if prior else value


def leaf_objective(
    model: Hierarchy | Node, c: torch.Tensor, leaf_c: torch.Tensor, leaf: str = "mouth", prior: float = 1.0
) -> torch.Tensor:
    """The gradient fit's objective: ``Σ_j (c_l,j − m_j(c) + m_j(0))² / ν_j + prior · d²(c)`` per frame.

    ``m(c)`` is the leaf model's reading of the parent synthesised from c (its leaf shape
    and luminance encoded by the leaf model, :meth:`LeafRegion.leaf_parameters`), centred
    on the mean parent's; ``ν`` the variance per leaf mode that the parent leaves
    unexplained (:attr:`LeafRegion.noise`); ``d²(c) = Σ c_k² / λ_k``. With ``prior = 1``
    this is twice the negative log posterior of c given the leaf parameters, under the
    parent's Gaussian prior and Gaussian leaf-mode noise. Differentiable in c.

    Args:
        model: a hierarchy, or the parent node.
        c: (B, k) parent appearance parameters.
        leaf_c: (B, k_l) leaf appearance parameters.
        leaf: the leaf's name.
        prior: weight of the Mahalanobis prior.

    Returns:
        (B,) objective values.
    """
    parent, problem, c = _frame_problem(model, c, leaf_c, leaf)
    return problem.leaf(c, torch.arange(c.shape[0])) + prior * parent.appearance.combined.mahalanobis(c, squared=True)


# --------------------------------------------------------------------------- 5.1 downhill simplex


def nelder_mead(
    f: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    x0: torch.Tensor,
    step: float | torch.Tensor = 1.0,
    max_iter: int = 1000,
    threshold: float | None = None,
    xatol: float = 1e-4,
    fatol: float = 1e-4,
    trace: list[torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched Nelder–Mead: B independent minimisations advancing together.

    The steps are those of ``scipy.optimize.minimize(method="Nelder-Mead")`` (reflection
    1, expansion 2, contraction ½, shrink ½; scipy's ``xatol``/``fatol`` convergence test),
    from the initial simplex ``x0, x0 + step_i e_i``. scipy counts the initial simplex as
    its first iteration: ``max_iter`` here equals scipy's ``maxiter − 1`` (with ``maxfev`` unlimited).

    Args:
        f: objective, ``f(x (R, n), rows (R,)) → (R,)``: the value of each point for its frame.
        x0: (B, n) starting points.
        step: initial simplex edge, a scalar or (n,).
        max_iter: most steps per frame.
        threshold: a frame also stops once its best value is at or below this.
        xatol, fatol: a frame stops once every vertex is within ``xatol`` (max-norm) of the
            best and every value within ``fatol`` of the best value.
        trace: if a list, each step's best values (B,) are appended.

    Returns:
        ``(x, fx)``: (B, n) best points, (B,) their values; never worse than ``f(x0)``.
    """
    batch, n = x0.shape
    rows = torch.arange(batch, device=x0.device)
    sim = x0[:, None].repeat(1, n + 1, 1)
    sim[:, 1:] += torch.diag(torch.as_tensor(step, dtype=x0.dtype, device=x0.device).expand(n))
    fsim = f(sim.reshape(-1, n), rows.repeat_interleave(n + 1)).view(batch, n + 1)
    order = torch.sort(fsim, dim=1, stable=True).indices
    sim, fsim = sim[rows[:, None], order], fsim.gather(1, order)
    done = torch.zeros(batch, dtype=torch.bool, device=x0.device)
    for _ in range(max_iter):
        spread = (sim[:, 1:] - sim[:, :1]).abs().amax((1, 2))
        done |= (spread <= xatol) & ((fsim[:, 1:] - fsim[:, :1]).abs().amax(1) <= fatol)
        if threshold is not None:
            done |= fsim[:, 0] <= threshold
        if bool(done.all()):
            break
        live = (~done).nonzero().squeeze(1)
        s, fs = sim[live], fsim[live]
        xbar, worst = s[:, :-1].sum(1) / n, s[:, -1]
        xr = 2 * xbar - worst
        fxr = f(xr, live)
        new_x, new_f = xr.clone(), fxr.clone()
        expand = fxr < fs[:, 0]
        if bool(expand.any()):
            xe = 3 * xbar[expand] - 2 * worst[expand]
            fxe = f(xe, live[expand])
            better = fxe < fxr[expand]
            new_x[expand] = torch.where(better[:, None], xe, xr[expand])
            new_f[expand] = torch.where(better, fxe, fxr[expand])
        contract = ~expand & (fxr >= fs[:, -2])
        shrink = torch.zeros_like(contract)
        if bool(contract.any()):
            outside = fxr[contract] < fs[contract, -1]
            xb, w = xbar[contract], worst[contract]
            xc = torch.where(outside[:, None], 1.5 * xb - 0.5 * w, 0.5 * xb + 0.5 * w)
            fxc = f(xc, live[contract])
            ok = torch.where(outside, fxc <= fxr[contract], fxc < fs[contract, -1])
            new_x[contract], new_f[contract] = xc, fxc
            shrink[contract] = ~ok
        keep = ~shrink
        s[keep, -1], fs[keep, -1] = new_x[keep], new_f[keep]
        if bool(shrink.any()):
            best = s[shrink, :1]
            moved = best + 0.5 * (s[shrink, 1:] - best)
            s[shrink, 1:] = moved
            fs[shrink, 1:] = f(moved.reshape(-1, n), live[shrink].repeat_interleave(n)).view(-1, n)
        order = torch.sort(fs, dim=1, stable=True).indices
        sim[live], fsim[live] = s[torch.arange(live.numel())[:, None], order], fs.gather(1, order)
        if trace is not None:
            trace.append(fsim[:, 0].clone())
    return sim[:, 0], fsim[:, 0]


def simplex(
    model: Hierarchy | Node,
    leaf_c: torch.Tensor,
    leaf_hue: torch.Tensor | None = None,
    leaf_sat: torch.Tensor | None = None,
    leaf: str = "mouth",
    init: ParentFit | None = None,
    max_iter: int = 1000,
    threshold: float | None = None,
    step: float = 1.0,
    xatol: float = 1e-4,
    fatol: float = 1e-4,
    shape_weight: float = 0.0,
    colour: bool = True,
    trace: list[torch.Tensor] | None = None,
) -> ParentFit:
    """Downhill simplex search (5.1) for the parent parameters, batched over frames.

    Nelder–Mead (:func:`nelder_mead`) on the luminance χ² over c, in whitened coordinates
    ``z = c / √λ``; then on the hue χ² over b_hue and the saturation χ² over b_sat (each
    whitened by its eigenvalues), the parent shape held at the found c.

    Args:
        model: a hierarchy, or the parent node.
        leaf_c, leaf_hue, leaf_sat: the leaf trajectory, (B, k_l), (B, K_hue), (B, K_sat).
        leaf: the leaf's name.
        init: starting parameters; None starts from the mean (all zero), as the paper's search.
        max_iter: most simplex steps per search.
        threshold: stop once E is at or below this; None: one χ² unit per leaf pixel (the
            noise level, :attr:`LeafRegion.noise`).
        step: initial simplex edge in standard deviations.
        xatol, fatol: scipy's convergence tolerances (in whitened units and χ² units).
        shape_weight: weight of a leaf-shape term (0: the paper's luminance-only E).
        colour: also search b_hue and b_sat (else they stay at ``init``'s, or the mean).
        trace: if a list, the luminance search's best values per step (B,) are appended.

    Returns:
        the parent's :class:`ParentFit`.
    """
    parent, node = _resolve(model, leaf)
    with torch.no_grad():
        problem = _Problem(parent, node, leaf_c, leaf_hue, leaf_sat)
        start = _start(parent, leaf_c, init)
        if threshold is None:
            threshold = float(node.frame.n_pixels)
        options = {"step": step, "max_iter": max_iter, "threshold": threshold, "xatol": xatol, "fatol": fatol}
        appearance = lambda c, rows: problem.appearance(c, rows, shape_weight)  # noqa: E731
        return _fit(
            parent,
            problem,
            start,
            lambda f, x0, tr: nelder_mead(f, x0, trace=tr, **options)[0],
            appearance,
            trace,
            0.0,
            colour,
        )


def _start(parent: Node, leaf_c: torch.Tensor, init: ParentFit | None) -> ParentFit:
    if init is None:
        zeros = lambda pca: leaf_c.new_zeros(leaf_c.shape[0], pca.n_components)  # noqa: E731
        return ParentFit(zeros(parent.appearance.combined), zeros(parent.colour.hue), zeros(parent.colour.sat))
    c, b_hue, b_sat = _check_params(parent, *init, who="init")
    if c.shape[0] != leaf_c.shape[0]:
        raise InputError(f"init has {c.shape[0]} frames, the leaf trajectory has {leaf_c.shape[0]}")
    return ParentFit(c, b_hue, b_sat)


Minimiser = Callable[
    [Callable[[torch.Tensor, torch.Tensor], torch.Tensor], torch.Tensor, "list[torch.Tensor] | None"], torch.Tensor
]


def _fit(
    parent: Node,
    problem: _Problem,
    start: ParentFit,
    minimise: Minimiser,
    appearance: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    trace: list[torch.Tensor] | None,
    prior: float = 0.0,
    colour: bool = True,
) -> ParentFit:
    """Run a minimiser over the three stages: ``appearance(c, rows)`` over c, then (if ``colour``)
    hue, then saturation."""
    models = (parent.appearance.combined, parent.colour.hue, parent.colour.sat)
    scales = [_scale(m).to(start.c.dtype) for m in models]

    def whitened(
        term: Callable[..., torch.Tensor], scale: torch.Tensor, *extra: torch.Tensor
    ) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        def f(z: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
            value = term(z * scale, rows, *extra)
            return value + prior * z.pow(2).sum(-1) if prior else value

        return f

    c = minimise(whitened(appearance, scales[0]), start.c / scales[0], trace) * scales[0]
    with torch.no_grad():
        positions = problem.region.parent_positions(problem.region.decode_parent(c)[0])
    out = [c.detach()]
    for stage, term, scale in ((1, problem.hue, scales[1]), (2, problem.sat, scales[2])):
        x0 = start[stage]
        searched = colour and x0.shape[1] > 0
        out.append(minimise(whitened(term, scale, positions), x0 / scale, None).detach() * scale if searched else x0)
    return ParentFit(*out)


# --------------------------------------------------------------------------- gradient fitting


def _lbfgs(
    f: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    z0: torch.Tensor,
    max_iter: int,
    trace: list[torch.Tensor] | None,
) -> torch.Tensor:
    """L-BFGS (strong Wolfe) on the sum over frames; each frame keeps its best point seen.

    ``trace`` (if a list) gets the values (B,) of every evaluation, the start first.
    """
    rows = torch.arange(z0.shape[0])
    z = z0.detach().clone().requires_grad_(True)
    best, best_f = z0.detach().clone(), f(z0.detach(), rows).detach()
    if trace is not None:
        trace.append(best_f.clone())
    optimiser = torch.optim.LBFGS(
        [z],
        lr=1.0,
        max_iter=max_iter,
        history_size=20,
        line_search_fn="strong_wolfe",
        tolerance_grad=1e-9,
        tolerance_change=1e-12,
    )

    def closure() -> torch.Tensor:
        nonlocal best, best_f
        optimiser.zero_grad()
        values = f(z, rows)
        with torch.no_grad():
            better = values < best_f
            best = torch.where(better[:, None], z, best)
            best_f = torch.where(better, values, best_f)
            if trace is not None:
                trace.append(values.detach().clone())
        total = values.sum()
        total.backward()
        return total

    optimiser.step(closure)
    return best


def gradient(
    model: Hierarchy | Node,
    leaf_c: torch.Tensor,
    leaf_hue: torch.Tensor | None = None,
    leaf_sat: torch.Tensor | None = None,
    leaf: str = "mouth",
    init: ParentFit | None = None,
    prior: float = 1.0,
    max_iter: int = 100,
    colour: bool = True,
    trace: list[torch.Tensor] | None = None,
) -> ParentFit:
    """Gradient fitting: the MAP parent parameters given the leaf, by L-BFGS through the sampling.

    Minimises :func:`leaf_objective`, ``Σ_j (c_l,j − m_j(c) + m_j(0))² / ν_j + prior · Σ_k c_k²/λ_k``,
    in whitened coordinates, all frames at once (the sum of their independent objectives;
    every frame keeps the best point it has seen, so none ends worse than its start). Then
    hue over b_hue and saturation over b_sat (pixel χ², the shape held at the found c) with
    the same prior weight.

    Args:
        model: a hierarchy, or the parent node.
        leaf_c, leaf_hue, leaf_sat: the leaf trajectory.
        leaf: the leaf's name.
        init: starting parameters; None: :func:`approximation`.
        prior: weight of the Mahalanobis prior; 1 is the MAP estimate (the data term's
            variances are the parent model's own unexplained variances, not a tuning knob).
        max_iter: L-BFGS function evaluations per stage (most).
        colour: also fit b_hue and b_sat (else they stay at the initialisation's).
        trace: if a list, the appearance stage's objective at every evaluation (B,) is appended.

    Returns:
        the parent's :class:`ParentFit`.
    """
    parent, node = _resolve(model, leaf)
    with torch.no_grad():
        problem = _Problem(parent, node, leaf_c, leaf_hue, leaf_sat)
        start = _start(
            parent, leaf_c, init if init is not None else approximation(parent, leaf_c, leaf_hue, leaf_sat, leaf)
        )
    with torch.enable_grad():
        return _fit(
            parent, problem, start, lambda f, x0, tr: _lbfgs(f, x0, max_iter, tr), problem.leaf, trace, prior, colour
        )


def fit_parent(
    method: Literal["approximation", "simplex", "gradient"],
    model: Hierarchy | Node,
    leaf_c: torch.Tensor,
    leaf_hue: torch.Tensor | None = None,
    leaf_sat: torch.Tensor | None = None,
    leaf: str = "mouth",
    **options: object,
) -> ParentFit:
    """Parent parameters from a leaf trajectory by ``method`` (options go to that function)."""
    methods = {"approximation": approximation, "simplex": simplex, "gradient": gradient}
    if method not in methods:
        raise InputError(f"method must be one of {sorted(methods)}, got {method!r}")
    return methods[method](model, leaf_c, leaf_hue, leaf_sat, leaf, **options)  # type: ignore[operator]
