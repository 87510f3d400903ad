r"""Driving a parent node from its leaves (paper section 5): face parameters from a mouth trajectory.

A leaf (the mouth) has its own parameters ``(c_l, b_hue, b_sat)`` per frame; the parent (the
face) needs parameters whose synthesised face contains that mouth. Each fit is batched over
frames and gives a :class:`ParentFit` ``(c (B, k), b_hue (B, K_hue), b_sat (B, K_sat))``;
:func:`fit_parent` picks one by name. Searches run in whitened coordinates ``z = c / √λ``.

* :func:`approximation` (5.2): paste the decoded leaf into the mean parent, project;
* :func:`simplex` (5.1): Nelder–Mead on the luminance χ² :func:`objective`, from the mean;
* :func:`gradient`: the MAP c given the leaf, batched BFGS on :func:`leaf_objective` through the sampling.

Each takes an optional ``base``, parent parameters per frame that stand in for the mean parent:
the approximation pastes the leaf into the base's parent, the searches start from it, and the
gradient fit's prior is centred on it and observes its shape off the leaf (the video background
passes each plate's own face, so the head turn, eyes and outline of the plate stay where the
mouth does not move them).

Example:
    >>> from facetorch.appearance.hierarchy import Hierarchy
    >>> from facetorch.synthetic import make_corpus
    >>> corpus = make_corpus(seconds=1.0, size=64, seed=1)
    >>> model = Hierarchy.fit(corpus, variance=0.95)
    >>> codes = model.encode(corpus.frames, corpus.landmarks)
    >>> approximation(model, *codes["mouth"]).c.shape == codes["face"][0].shape
    True
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Literal, NamedTuple

import torch

from ..appearance.color import hue_saturation, iq_from_hue_saturation
from ..appearance.hierarchy import Hierarchy, Node
from ..core.optim import Objective, bfgs, nelder_mead
from ..errors import InputError
from .region import FixedReads, LeafParameters, LeafRegion

__all__ = [
    "ParentFit",
    "ParentApproximation",
    "approximation",
    "objective",
    "leaf_objective",
    "simplex",
    "gradient",
    "fit_parent",
]

_PROBE = 0.3
"""The gradient fit's central-difference step for BFGS's first Hessian (prior standard deviations)."""

_BLOCK = 1024
"""Frames the approximation pastes and projects at once (its per-pixel temporaries are a block's)."""


class ParentFit(NamedTuple):
    """Parent parameters: ``c`` (B, k), ``b_hue`` (B, K_hue), ``b_sat`` (B, K_sat)."""

    c: torch.Tensor
    b_hue: torch.Tensor
    b_sat: torch.Tensor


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


# --------------------------------------------------------------------------- 5.2 approximation


class ParentApproximation:
    """Parent model approximation (5.2) from one or more leaves, with the fixed warps built once.

    Each leaf is decoded (eq. 1–3); its aligned shape, placed in the parent's frame
    (:meth:`LeafRegion.place_shape`), replaces the leaf points of the parent's mean shape; its
    luminance and chroma (I, Q: linear, unlike the hue angle), warped by the fixed
    :meth:`LeafRegion.paste`, replace the pixels it covers of the mean parent texture; the
    result is encoded by the parent's models (the chroma turned back into hue and saturation).

    Args:
        parent: the parent node.
        leaves: names of its children to paste, in order (a later leaf wins where two overlap).

    Calling it with ``{leaf name: (c, b_hue, b_sat)}`` (one entry per leaf; colour weights
    may be None for the leaf's mean colour) gives the parent's :class:`ParentFit`; with
    ``base``, a :class:`ParentFit` of as many frames, the leaves are pasted into the parent
    those parameters synthesise instead of the mean (e.g. the face of the plate a frame is
    rendered on: its pose, its head turn and its eyes stay). The approximation is linear in
    the pasted entries: ``c = base.c + J (leaf − base's entries)``, so a base given its own
    entries is returned. Frames are independent; they are taken ``_BLOCK`` at a time, so any
    number of them needs the memory of a block, and a base's entries are read once for each
    distinct base face (a base of plates' faces repeats them).
    """

    def __init__(self, parent: Node, leaves: Sequence[str] = ("mouth",)) -> None:
        if isinstance(leaves, str):
            leaves = (leaves,)
        self.parent = parent
        self.regions = {name: LeafRegion(*_resolve(parent, name)) for name in leaves}
        app, colour = parent.appearance, parent.colour
        zeros = [parent.mean_shape.new_zeros(1, pca.n_components) for pca in (colour.hue, colour.sat)]
        mean_hue, mean_sat = colour.decode(*zeros)
        mean_x = app.shape.project(parent.mean_shape.reshape(1, -1))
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
                "points": points,
                "shape_mean": parent.mean_shape[points],
                "shape_basis": app.shape.components[:, coords].T,
                "lum_mean": app.texture.mean[pixels],
                "lum_basis": app.texture.components[:, pixels].T,
                "pixels": pixels,
                "hue_basis": colour.hue.components[:, pixels].T,
                "hue_mean": colour.hue_difference(mean_hue[0, pixels], mean_sat[0, pixels], pixels),
                "sat_mean": mean_sat[0, pixels],
                "sat_basis": colour.sat.components[:, pixels].T,
            }
        # what the mean parent holds (:meth:`_replaced`, one frame for all)
        self.mean_replaced = [mean_x, mean_x.new_zeros(1, app.texture.n_components), *colour.encode(mean_hue, mean_sat)]
        for name in self.regions:
            self.mean_replaced += [self.rows[name][k][None] for k in ("shape_mean", "lum_mean", "hue_mean", "sat_mean")]

    def __call__(self, leaves: Mapping[str, LeafParameters], base: ParentFit | None = None) -> ParentFit:
        if set(leaves) != set(self.regions):
            raise InputError(f"expected parameters for leaves {sorted(self.regions)}, got {sorted(leaves)}")
        checked, batch = {}, None
        for name, region in self.regions.items():
            checked[name] = region.leaf.check_parameters(*leaves[name], who=f"leaf {name!r}")
            if batch is not None and checked[name][0].shape[0] != batch:
                raise InputError(f"leaf {name!r} has {checked[name][0].shape[0]} frames, another leaf has {batch}")
            batch = checked[name][0].shape[0]
        replaced, inverse = self.mean_replaced, None
        if base is not None:
            base = _start(self.parent, next(iter(checked.values()))[0], base, "base")
            # a base repeats (the plates' faces, one per frame): what its entries hold is read once per distinct face
            faces, inverse = torch.unique(torch.cat(list(base), 1), dim=0, return_inverse=True)
            distinct = [
                self._replaced(ParentFit(*faces[a : a + _BLOCK].split([x.shape[1] for x in base], 1)))
                for a in range(0, max(len(faces), 1), _BLOCK)
            ]
            replaced = [torch.cat(part) for part in zip(*distinct, strict=True)]
        fits = []
        for a in range(0, max(batch, 1), _BLOCK):
            block = {name: [x[a : a + _BLOCK] for x in params] for name, params in checked.items()}
            entries = replaced if inverse is None else [x[inverse[a : a + _BLOCK]] for x in replaced]
            fits.append(self._block(block, entries))
        return ParentFit(*(torch.cat(part) for part in zip(*fits, strict=True)))

    def _replaced(self, base: ParentFit) -> list[torch.Tensor]:
        """What a base parent (B frames) holds: its shape, texture, hue and saturation weights, then, per
        leaf, its entries the leaf replaces (points (B, ·), luminance, hue difference and saturation (B, ·))."""
        app, colour = self.parent.appearance, self.parent.colour
        b_x, b_g = app.weights(base.c)
        base_shape = app.shape_of(b_x)
        base_hue, base_sat = colour.decode(base.b_hue, base.b_sat)
        entries = [b_x, b_g, base.b_hue, base.b_sat]
        for name in self.regions:
            pixels = self.rows[name]["pixels"]
            sat0 = base_sat[:, pixels]
            hue0 = colour.hue_difference(base_hue[:, pixels], sat0, pixels)
            entries += [base_shape[:, self.rows[name]["points"]], app.texture.instance(b_g, pixels), hue0, sat0]
        return entries

    def _block(self, leaves: Mapping[str, LeafParameters], replaced: Sequence[torch.Tensor]) -> ParentFit:
        """The approximation of a block of frames of checked leaf parameters, pasted into the parent whose
        :meth:`_replaced` is given (B frames, or one for all)."""
        app, colour = self.parent.appearance, self.parent.colour
        batch = next(iter(leaves.values()))[0].shape[0]
        b_x, b_g, b_hue, b_sat = replaced[:4]
        for k, (name, region) in enumerate(self.regions.items()):
            (c, hue_w, sat_w), rows = leaves[name], self.rows[name]
            shape0, lum0, hue0, sat0 = replaced[4 + 4 * k : 8 + 4 * k]
            leaf_shape, leaf_lum = region.leaf.appearance.decode(c)
            leaf_hue, leaf_sat = region.leaf.colour.decode(hue_w, sat_w)
            chroma = torch.stack(iq_from_hue_saturation(leaf_hue, leaf_sat), 1)
            lum, i, q = region.paste(torch.cat([leaf_lum[:, None], chroma], 1))[..., rows["keep_pixels"]].unbind(1)
            placed = region.place_shape(leaf_shape)[:, rows["keep_points"]]
            b_x = b_x + (placed - shape0).flatten(1) @ rows["shape_basis"]
            b_g = b_g + (lum - lum0) @ rows["lum_basis"]
            hue, sat = hue_saturation(i, q)
            b_hue = b_hue + (colour.hue_difference(hue, sat, rows["pixels"]) - hue0) @ rows["hue_basis"]
            b_sat = b_sat + (sat - sat0) @ rows["sat_basis"]
        c = app.combined.project(torch.cat([app.shape_weight * b_x.expand(batch, -1), b_g.expand(batch, -1)], -1))
        return ParentFit(c, b_hue.expand(batch, -1), b_sat.expand(batch, -1))


def approximation(
    model: Hierarchy | Node,
    leaf_c: torch.Tensor,
    leaf_hue: torch.Tensor | None = None,
    leaf_sat: torch.Tensor | None = None,
    leaf: str = "mouth",
    base: ParentFit | None = None,
) -> ParentFit:
    """Parent model approximation (5.2): paste the leaf into the mean parent, project.

    Args:
        model: a hierarchy, or the parent node.
        leaf_c: (B, k_l) the leaf's appearance parameters.
        leaf_hue, leaf_sat: (B, K_hue), (B, K_sat) its colour weights (None: its mean colour).
        leaf: the leaf's name.
        base: the parent's parameters per frame to paste into instead of the mean
            (:class:`ParentApproximation`), e.g. the plates' own faces.

    Returns:
        the parent's :class:`ParentFit`.

    Raises:
        InputError: unknown leaf, parameters of the wrong size (another model's), or NaN.
    """
    parent, _ = _resolve(model, leaf)
    return ParentApproximation(parent, (leaf,))({leaf: (leaf_c, leaf_hue, leaf_sat)}, base)


# --------------------------------------------------------------------------- the objective


class _Problem:
    """The leaf's targets and the data terms of one (parent, leaf) pair, per frame."""

    def __init__(
        self, parent: Node, leaf: Node, c: torch.Tensor, b_hue: torch.Tensor | None, b_sat: torch.Tensor | None
    ) -> None:
        c, b_hue, b_sat = leaf.check_parameters(c, b_hue, b_sat, who=f"leaf {leaf.name!r}")
        self.region = LeafRegion(parent, leaf)
        self.target_c = c
        leaf_shape, self.target_lum = leaf.appearance.decode(c)
        hue, self.target_sat = leaf.colour.decode(b_hue, b_sat)
        self.target_dir = torch.stack([torch.cos(hue), torch.sin(hue)], 1)  # (B, 2, P_l)
        self.hue_defined = (self.target_sat >= leaf.colour.min_saturation).to(c.dtype)
        self.target_shape = self.region.place_shape(leaf_shape)
        self.noise = self.region.noise

    def appearance(self, c: torch.Tensor, rows: torch.Tensor, shape_weight: float) -> torch.Tensor:
        """(R,) luminance χ² (+ ``shape_weight`` × the leaf-shape χ²) of parent parameters
        ``c (R, k)`` against frames ``rows (R,)``."""
        shape, texture = self.region.parent.appearance.decode(c, self.region.sub_pixels)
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

    def hue(self, b_hue: torch.Tensor, rows: torch.Tensor, reads: FixedReads) -> torch.Tensor:
        """(R,) hue χ², ``2 (1 − cos Δ)`` where the leaf's hue is defined, at fixed read positions."""
        agreement = (reads.hue(b_hue, rows) * self.target_dir[rows]).sum(1)
        return (2 * (1 - agreement) * self.hue_defined[rows]).sum(-1) / self.noise["hue"]

    def sat(self, b_sat: torch.Tensor, rows: torch.Tensor, reads: FixedReads) -> torch.Tensor:
        """(R,) saturation χ² at fixed read positions."""
        return (self.target_sat[rows] - reads.sat(b_sat, rows)).pow(2).sum(-1) / self.noise["sat"]


def _frame_problem(
    model: Hierarchy | Node, c: torch.Tensor, leaf_c: torch.Tensor, leaf: str
) -> tuple[Node, _Problem, torch.Tensor]:
    """The parent node, the fitting problem of ``leaf_c`` (B, k_l) and the checked parent ``c`` (B, k)."""
    parent, node = _resolve(model, leaf)
    problem = _Problem(parent, node, leaf_c, None, None)
    c = parent.check_parameters(c, who="parent")[0]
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
    model: Hierarchy | Node,
    c: torch.Tensor,
    leaf_c: torch.Tensor,
    leaf: str = "mouth",
    prior: float = 1.0,
    base: torch.Tensor | None = None,
) -> torch.Tensor:
    """The gradient fit's objective: ``Σ_j (c_l,j − m_j(c) + m_j(0))² / ν_j + prior · d²(c − base)``, and with
    a base ``+ (c − base)ᵀ H (c − base)`` (:attr:`LeafRegion.outline_precision`: its outline observed), per frame.

    ``m(c)`` is the leaf model's reading of the parent synthesised from c (its leaf shape
    and luminance encoded by the leaf model, :meth:`LeafRegion.leaf_parameters`), centred
    on the mean parent's; ``ν`` the variance per leaf mode that the parent leaves
    unexplained (:attr:`LeafRegion.noise`); ``d²(c) = Σ c_k² / λ_k``. With ``prior = 1``
    this is twice the negative log posterior of c given the leaf parameters (and the base's
    outline), under the parent's Gaussian prior and Gaussian noise. Differentiable in c.

    Args:
        model: a hierarchy, or the parent node.
        c: (B, k) parent appearance parameters.
        leaf_c: (B, k_l) leaf appearance parameters.
        leaf: the leaf's name.
        prior: weight of the Mahalanobis prior.
        base: (B, k) the prior's centre per frame whose outline is observed (None: the mean parent, 0, and no outline).

    Returns:
        (B,) objective values.
    """
    parent, problem, c = _frame_problem(model, c, leaf_c, leaf)
    offset = c if base is None else c - base.to(c.dtype)
    value = problem.leaf(c, torch.arange(c.shape[0])) + prior * parent.appearance.combined.mahalanobis(
        offset, squared=True
    )
    if base is None:
        return value
    return value + ((offset @ problem.region.outline_precision.to(c.dtype)) * offset).sum(-1)


# --------------------------------------------------------------------------- 5.1 downhill simplex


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
    base: ParentFit | None = None,
) -> ParentFit:
    """Downhill simplex search (5.1) for the parent parameters, batched over frames.

    Nelder–Mead (:func:`facetorch.core.optim.nelder_mead`) on the luminance χ² over c, in whitened coordinates
    ``z = c / √λ``; then on the hue χ² over b_hue and the saturation χ² over b_sat (each
    whitened by its eigenvalues), the parent shape held at the found c.

    Args:
        model: a hierarchy, or the parent node.
        leaf_c, leaf_hue, leaf_sat: the leaf trajectory, (B, k_l), (B, K_hue), (B, K_sat).
        leaf: the leaf's name.
        init: starting parameters; None starts from ``base``, or from the mean (all zero) as the paper's search.
        max_iter: most simplex steps per search.
        threshold: stop once E is at or below this; None: one χ² unit per leaf pixel (the
            noise level, :attr:`LeafRegion.noise`).
        step: initial simplex edge in standard deviations.
        xatol, fatol: scipy's convergence tolerances (in whitened units and χ² units).
        shape_weight: weight of a leaf-shape term (0: the paper's luminance-only E).
        colour: also search b_hue and b_sat (else they stay at ``init``'s, or the mean).
        trace: if a list, the luminance search's best values per step (B,) are appended.
        base: (B, ·) parent parameters per frame the search starts from when ``init`` is None.

    Returns:
        the parent's :class:`ParentFit`.
    """
    parent, node = _resolve(model, leaf)
    with torch.no_grad():
        problem = _Problem(parent, node, leaf_c, leaf_hue, leaf_sat)
        given, who = (init, "init") if init is not None else (base, "base")
        start = _start(parent, leaf_c, given, who)
        if threshold is None:
            threshold = float(node.frame.n_pixels)
        options = {"step": step, "max_iter": max_iter, "threshold": threshold, "xatol": xatol, "fatol": fatol}

        def appearance(c, rows):
            return problem.appearance(c, rows, shape_weight)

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


def _start(parent: Node, leaf_c: torch.Tensor, init: ParentFit | None, who: str = "init") -> ParentFit:
    if init is None:

        def zeros(pca):
            return leaf_c.new_zeros(leaf_c.shape[0], pca.n_components)

        return ParentFit(zeros(parent.appearance.combined), zeros(parent.colour.hue), zeros(parent.colour.sat))
    c, b_hue, b_sat = parent.check_parameters(*init, who=who)
    if c.shape[0] != leaf_c.shape[0]:
        raise InputError(f"{who} has {c.shape[0]} frames, the leaf trajectory has {leaf_c.shape[0]}")
    return ParentFit(c, b_hue, b_sat)


Minimiser = Callable[[Objective, torch.Tensor, "list[torch.Tensor] | None"], torch.Tensor]
"""``minimise(f, x0 (B, n), trace) → (B, n)``: one of :mod:`facetorch.core.optim`'s drivers, options bound."""


def _fit(
    parent: Node,
    problem: _Problem,
    start: ParentFit,
    minimise: Minimiser,
    appearance: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    trace: list[torch.Tensor] | None,
    prior: float = 0.0,
    colour: bool = True,
    centre: ParentFit | None = None,
    outline: torch.Tensor | None = None,
) -> ParentFit:
    """Run a minimiser over the three stages: ``appearance(c, rows)`` over c, then (if ``colour``)
    hue, then saturation; the prior of each is centred on ``centre``'s (None: the mean, 0), and
    ``outline`` (k, k), if given, adds ``(c − centre.c)ᵀ outline (c − centre.c)`` to the first."""
    models = (parent.appearance.combined, parent.colour.hue, parent.colour.sat)
    scales = [m.floored_eigenvalues.sqrt().to(start.c.dtype) for m in models]

    def whitened(
        stage: int, term: Callable[..., torch.Tensor], *extra: torch.Tensor
    ) -> tuple[Callable[[torch.Tensor, torch.Tensor], torch.Tensor], torch.Tensor, torch.Tensor]:
        """The stage's objective over search coordinates y, and the maps ``c = y @ to_c``, ``y = c @ from_c``:
        y is c whitened by the prior, and with an outline by the Cholesky factor L of ``I + S H S`` too
        (``y = (c / S) @ L``), so that the known quadratic part is ``‖Δy‖²`` and BFGS meets a well-scaled problem."""
        scale = scales[stage]
        z0 = None if centre is None else centre[stage].to(scale.dtype) / scale
        held = None if outline is None or stage else scale[:, None] * outline.to(scale.dtype) * scale
        if held is None:
            to_c, from_c = torch.diag(scale), torch.diag(1 / scale)
        else:
            factor = torch.linalg.cholesky(torch.eye(scale.numel(), dtype=scale.dtype) + held)
            to_c, from_c = torch.linalg.inv(factor) * scale, factor / scale[:, None]

        def f(y: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
            c = y @ to_c
            value = term(c, rows, *extra)
            offset = c / scale if z0 is None else c / scale - z0[rows]
            if prior:
                value = value + prior * offset.pow(2).sum(-1)
            return value if held is None else value + ((offset @ held) * offset).sum(-1)

        return f, to_c, from_c

    f, to_c, from_c = whitened(0, appearance)
    c = minimise(f, start.c @ from_c, trace) @ to_c
    out = [c.detach()]
    if colour:
        with torch.no_grad():
            shape = parent.appearance.decode_shape(c)
            reads = problem.region.fixed_reads(problem.region.parent_positions(shape))
    for stage, term in ((1, problem.hue), (2, problem.sat)):
        x0 = start[stage]
        if colour and x0.shape[1] > 0:
            f, to_c, from_c = whitened(stage, term, reads)
            x0 = minimise(f, x0 @ from_c, None).detach() @ to_c
        out.append(x0)
    return ParentFit(*out)


# --------------------------------------------------------------------------- gradient fitting


def gradient(
    model: Hierarchy | Node,
    leaf_c: torch.Tensor,
    leaf_hue: torch.Tensor | None = None,
    leaf_sat: torch.Tensor | None = None,
    leaf: str = "mouth",
    init: ParentFit | None = None,
    prior: float = 1.0,
    max_iter: int = 50,
    colour: bool = True,
    trace: list[torch.Tensor] | None = None,
    xtol: float = 1e-3,
    base: ParentFit | None = None,
) -> ParentFit:
    """Gradient fitting: the MAP parent parameters given the leaf, by batched BFGS through the sampling.

    Minimises :func:`leaf_objective`, ``Σ_j (c_l,j − m_j(c) + m_j(0))² / ν_j + prior · Σ_k (c_k − base_k)²/λ_k``
    (with a base, ``+ (c − base)ᵀ H (c − base)``: its outline observed, :attr:`LeafRegion.outline_precision`),
    in whitened coordinates, every frame its own BFGS (:func:`facetorch.core.optim.bfgs`: its
    own steps and stop, only downhill, so none ends worse than its start). Then hue over b_hue
    and saturation over b_sat (pixel χ², the shape held at the found c, the reads' taps built
    once) with the same prior weight.

    Args:
        model: a hierarchy, or the parent node.
        leaf_c, leaf_hue, leaf_sat: the leaf trajectory.
        leaf: the leaf's name.
        init: starting parameters; None: :func:`approximation` (into ``base``).
        prior: weight of the Mahalanobis prior; 1 is the MAP estimate (the data term's
            variances are the parent model's own unexplained variances, not a tuning knob).
        max_iter: most BFGS steps per frame and stage.
        colour: also fit b_hue and b_sat (else they stay at the initialisation's).
        trace: if a list, the appearance stage's objective (B,) at the start and after every step is appended.
        xtol: a frame's stage has converged once its quasi-Newton step is below this in every
            whitened coordinate (prior standard deviations; with a base, of the prior and the
            outline together).
        base: (B, ·) parent parameters per frame the priors are centred on and whose outline (the
            shape off the leaf) is observed (None: the mean, no outline), e.g. the plates' own faces:
            the fit then keeps each plate's face where the leaf does not need it moved.

    Returns:
        the parent's :class:`ParentFit`.
    """
    parent, node = _resolve(model, leaf)
    with torch.no_grad():
        problem = _Problem(parent, node, leaf_c, leaf_hue, leaf_sat)
        if base is not None:
            base = _start(parent, leaf_c, base, "base")
        start = _start(
            parent, leaf_c, init if init is not None else approximation(parent, leaf_c, leaf_hue, leaf_sat, leaf, base)
        )
    with torch.enable_grad():
        return _fit(
            parent,
            problem,
            start,
            lambda f, x0, tr: bfgs(f, x0, max_iter, xtol, tr, _PROBE),
            problem.leaf,
            trace,
            prior,
            colour,
            base,
            None if base is None else problem.region.outline_precision,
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
