"""Appearance models of one facial area: combined shape + luminance (eq. 1–2), hue and saturation (eq. 3).

Shapes are (B, N, 2) aligned points (flattened x₀, y₀, x₁, …), textures (B, P) shape-free
luminance. **Combined model** (Cootes, Edwards & Taylor): a PCA each, ``x ≈ x̄ + P_x b_x`` and
``g ≈ ḡ + P_g b_g``; the shape weights are scaled by ``W_x = r·I``, ``r² = Σλ_g / Σλ_x``, and a
third PCA of ``[W_x b_x; b_g] ≈ Q c`` gives the one vector c that drives both:
``x = x̄ + P_x W_x⁻¹ Q_x c``, ``g = ḡ + P_g Q_g c`` (the third PCA's mean, zero up to rounding,
is kept). **Colour model**: a PCA each of hue and saturation textures; hue is the wrapped
difference from the training set's saturation-weighted circular mean hue, taken as 0 where the
saturation is below ``min_saturation``; decoded hue is wrapped to (−π, π], saturation clamped
at 0. Encoding and decoding are plain tensor algebra, differentiable.

Example:
    >>> import torch
    >>> shapes, textures = torch.randn(30, 5, 2, dtype=torch.float64), torch.randn(30, 40, dtype=torch.float64)
    >>> model = AppearanceModel.fit(shapes, textures, variance=1.0)
    >>> c = model.encode(shapes, textures)
    >>> x, g = model.decode(c)
    >>> torch.allclose(x, shapes) and torch.allclose(g, textures)
    True
"""

from __future__ import annotations

import torch

from ..core.buffers import BufferModule
from ..core.checks import check_finite, check_shape
from ..core.pca import PCA
from ..errors import FitError, InputError
from .color import circular_mean, wrap_angle

__all__ = ["AppearanceModel", "ColourModel"]


def _check_pair(a: torch.Tensor, b: torch.Tensor, names: tuple[str, str]) -> None:
    if a.shape[0] != b.shape[0]:
        raise InputError(f"{names[0]} and {names[1]} must have the same batch size, got {a.shape[0]} and {b.shape[0]}")


class AppearanceModel(BufferModule):
    """Combined shape + luminance appearance model (eq. 1–2).

    Submodules ``shape`` (PCA of 2N), ``texture`` (PCA of P) and ``combined``
    (PCA of K_x + K_g → k); buffer ``shape_weight`` () is r.
    """

    shape_weight: torch.Tensor

    def __init__(self, shape: PCA, texture: PCA, combined: PCA, shape_weight: torch.Tensor) -> None:
        super().__init__()
        self.shape = shape
        self.texture = texture
        self.combined = combined
        self.register_buffer("shape_weight", shape_weight)

    @classmethod
    def empty(cls, dtype: torch.dtype | None = None) -> AppearanceModel:
        """An empty model to ``load_state_dict`` into."""
        return cls(PCA.empty(dtype=dtype), PCA.empty(dtype=dtype), PCA.empty(dtype=dtype), torch.ones((), dtype=dtype))

    @classmethod
    def fit(
        cls, shapes: torch.Tensor, textures: torch.Tensor, variance: float = 0.98, max_components: int | None = None
    ) -> AppearanceModel:
        """Fit to a training set.

        Args:
            shapes: (T, N, 2) aligned shapes (see :func:`facetorch.appearance.shape.generalized_procrustes`).
            textures: (T, P) shape-free luminance textures.
            variance: fraction of variance kept by each of the three PCAs.
            max_components: at most this many components in each PCA (see :meth:`PCA.fit`).

        Raises:
            InputError: on wrong shapes or non-finite values.
            FitError: on fewer than 2 frames, or shapes or textures without any variance.
        """
        check_shape(shapes, ["T", "N", "2"], "shapes")
        check_shape(textures, ["T", "P"], "textures")
        _check_pair(shapes, textures, ("shapes", "textures"))
        check_finite(shapes, "shapes")
        check_finite(textures, "textures")
        shape = PCA.fit(shapes.flatten(1), variance=variance, max_components=max_components)
        texture = PCA.fit(textures, variance=variance, max_components=max_components)
        if shape.n_components == 0 or texture.n_components == 0:
            what = "shapes" if shape.n_components == 0 else "textures"
            raise FitError(f"the training {what} do not vary: an appearance model needs variation in shape and texture")
        r = (texture.eigenvalues.sum() / shape.eigenvalues.sum()).sqrt()
        weights = torch.cat([r * shape.project(shapes.flatten(1)), texture.project(textures)], 1)
        combined = PCA.fit(weights, variance=variance, max_components=max_components)
        return cls(shape, texture, combined, r)

    @property
    def n_points(self) -> int:
        """Landmarks per shape N."""
        return self.shape.dim // 2

    @property
    def n_pixels(self) -> int:
        """Texture size P."""
        return self.texture.dim

    @property
    def n_components(self) -> int:
        """Appearance parameters k (the length of c)."""
        return self.combined.n_components

    @property
    def combined_eigenvalues(self) -> torch.Tensor:
        """(k,) variances of the appearance parameters c (the metric of Mahalanobis distances on c)."""
        return self.combined.eigenvalues

    @property
    def Q(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(Q_x, Q_g)``: (K_x, k) and (K_g, k), the shape and texture rows of the combined eigenvectors."""
        q = self.combined.components.T
        return q[: self.shape.n_components], q[self.shape.n_components :]

    def encode(self, shape: torch.Tensor, texture: torch.Tensor) -> torch.Tensor:
        """Appearance parameters of shapes and textures.

        Args:
            shape: (B, N, 2) aligned shapes.
            texture: (B, P) shape-free luminance.

        Returns:
            (B, k) c.
        """
        check_shape(shape, ["B", str(self.n_points), "2"], "shape")
        check_shape(texture, ["B", str(self.n_pixels)], "texture")
        _check_pair(shape, texture, ("shape", "texture"))
        b_x = self.shape.project(shape.flatten(1))
        b_g = self.texture.project(texture)
        return self.combined.project(torch.cat([self.shape_weight * b_x, b_g], -1))

    def decode(self, c: torch.Tensor, pixels: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Shape and texture of appearance parameters (eq. 1–2), differentiable in c.

        Args:
            c: (B, k).
            pixels: (S,) long, the texture entries to make (None: all P; the others cost nothing).

        Returns:
            ``(shape, texture)``: (B, N, 2) aligned shapes and (B, P) or (B, S) luminance.
        """
        b_x, b_g = self.weights(c)
        return self.shape_of(b_x), self.texture.instance(b_g, pixels)

    def weights(self, c: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The shape and texture PCA weights of appearance parameters: (B, k) → ``(b_x (B, K_x), b_g (B, K_g))``."""
        check_shape(c, ["B", str(self.n_components)], "c")
        w_x, b_g = self.combined.instance(c).split([self.shape.n_components, self.texture.n_components], -1)
        return w_x / self.shape_weight, b_g

    def shape_of(self, b_x: torch.Tensor) -> torch.Tensor:
        """(B, K_x) shape PCA weights → (B, N, 2) aligned shapes (eq. 1)."""
        return self.shape.instance(b_x).unflatten(-1, (self.n_points, 2))

    def decode_shape(self, c: torch.Tensor) -> torch.Tensor:
        """The shapes alone of appearance parameters (eq. 1): (B, k) → (B, N, 2), no texture made.

        Equal to ``decode(c)[0]`` at the cost of the shape rows of Q (long animations need the
        landmarks of every frame, not a texture each).
        """
        check_shape(c, ["B", str(self.n_components)], "c")
        q_s = self.combined.components[..., : self.shape.n_components]
        return self.shape_of((self.combined.mean[: self.shape.n_components] + c @ q_s) / self.shape_weight)

    def forward(self, shape: torch.Tensor, texture: torch.Tensor) -> torch.Tensor:
        """Same as :meth:`encode`."""
        return self.encode(shape, texture)

    def extra_repr(self) -> str:
        return f"n_points={self.n_points}, n_pixels={self.n_pixels}, n_components={self.n_components}"


def _hue_difference(
    hue: torch.Tensor, sat: torch.Tensor, offset: torch.Tensor, min_saturation: torch.Tensor
) -> torch.Tensor:
    difference = wrap_angle(hue - offset)
    return torch.where(sat >= min_saturation, difference, torch.zeros_like(difference))


class ColourModel(BufferModule):
    """Hue and saturation PCA models (eq. 3) with a per-pixel hue offset.

    Submodules ``hue`` and ``sat`` (PCA of P); buffers ``hue_offset`` (P,) the
    circular mean hue per pixel and ``min_saturation`` () the saturation below
    which hue is ignored.
    """

    hue_offset: torch.Tensor
    min_saturation: torch.Tensor

    def __init__(self, hue: PCA, sat: PCA, hue_offset: torch.Tensor, min_saturation: torch.Tensor) -> None:
        super().__init__()
        self.hue = hue
        self.sat = sat
        self.register_buffer("hue_offset", hue_offset)
        self.register_buffer("min_saturation", min_saturation)

    @classmethod
    def empty(cls, dtype: torch.dtype | None = None) -> ColourModel:
        """An empty model to ``load_state_dict`` into."""
        return cls(
            PCA.empty(dtype=dtype), PCA.empty(dtype=dtype), torch.zeros(0, dtype=dtype), torch.zeros((), dtype=dtype)
        )

    @classmethod
    def fit(
        cls,
        hue: torch.Tensor,
        sat: torch.Tensor,
        variance: float = 0.98,
        min_saturation: float = 0.01,
        max_components: int | None = None,
    ) -> ColourModel:
        """Fit to a training set.

        Args:
            hue: (T, P) hue textures in radians.
            sat: (T, P) saturation textures (≥ 0).
            variance: fraction of variance kept by each PCA.
            min_saturation: below this saturation a pixel's hue counts as the mean hue.
                YIQ chroma of RGB in [0, 1] reaches about 0.6; 0.01 is ~2.5 grey levels.
            max_components: at most this many components in each PCA (see :meth:`PCA.fit`).

        A texture without any variation gives a PCA with no components (its mean alone).
        """
        check_shape(hue, ["T", "P"], "hue")
        check_shape(sat, ["T", "P"], "sat")
        if hue.shape != sat.shape:
            raise InputError(f"hue and sat must have the same shape, got {tuple(hue.shape)} and {tuple(sat.shape)}")
        check_finite(hue, "hue")
        check_finite(sat, "sat")
        offset = circular_mean(hue, weights=sat, dim=0)
        floor = torch.tensor(min_saturation, dtype=hue.dtype)
        hue_model = PCA.fit(_hue_difference(hue, sat, offset, floor), variance=variance, max_components=max_components)
        sat_model = PCA.fit(sat, variance=variance, max_components=max_components)
        return cls(hue_model, sat_model, offset, floor)

    def hue_difference(self, hue: torch.Tensor, sat: torch.Tensor, pixels: torch.Tensor | None = None) -> torch.Tensor:
        """(B, P) wrapped hue − offset, 0 where ``sat < min_saturation`` (what the hue PCA models).

        ``pixels`` (P',) long: ``hue`` and ``sat`` (B, P') hold only these texture entries
        (their offsets are used); None: all P.
        """
        offset = self.hue_offset if pixels is None else self.hue_offset[pixels]
        return _hue_difference(hue, sat, offset, self.min_saturation)

    @property
    def n_pixels(self) -> int:
        """Texture size P."""
        return int(self.hue_offset.shape[0])

    def encode(self, hue: torch.Tensor, sat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, P) hue and saturation → ``(b_hue, b_sat)``, (B, K_hue) and (B, K_sat)."""
        check_shape(hue, ["B", str(self.n_pixels)], "hue")
        check_shape(sat, ["B", str(self.n_pixels)], "sat")
        return self.hue.project(self.hue_difference(hue, sat)), self.sat.project(sat)

    def decode(self, b_hue: torch.Tensor, b_sat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(b_hue, b_sat)`` → (B, P) hue in (−π, π] and (B, P) saturation ≥ 0 (eq. 3)."""
        check_shape(b_hue, ["B", str(self.hue.n_components)], "b_hue")
        check_shape(b_sat, ["B", str(self.sat.n_components)], "b_sat")
        hue = wrap_angle(self.hue_offset + self.hue.instance(b_hue))
        return hue, self.sat.instance(b_sat).clamp_min(0.0)

    def forward(self, hue: torch.Tensor, sat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Same as :meth:`encode`."""
        return self.encode(hue, sat)

    def extra_repr(self) -> str:
        return (
            f"n_pixels={self.n_pixels}, hue_components={self.hue.n_components}, sat_components={self.sat.n_components}"
        )
