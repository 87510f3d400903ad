"""The hierarchical face model: one appearance + colour model per facial area.

A :class:`Node` models one area (a set of the layout's landmarks): its shapes are rigidly aligned
(:mod:`~facetorch.appearance.shape`), its frames warped to the reference frame of its mean shape
(:mod:`~facetorch.appearance.warp`) and converted to YIQ, and the combined, hue and saturation
models are fitted (:mod:`~facetorch.appearance.models`); it keeps its mean pose, which places the
aligned mean shape where the area sits on average. A node may low-pass the frames by a Gaussian
of ``texture_sigma`` px (:data:`LOWPASS_SIGMA` = 1) before sampling, in fitting and encoding
alike; the default 0 samples them as they are. A :class:`Hierarchy` is a tree of nodes, by
default the paper's face (root, 68 points) → mouth (48–67), all fitted from the valid frames
whose needed landmarks are finite and inside the image. Learned state is in buffers:
``Hierarchy.from_state(h.state_dict(), h.config)`` rebuilds a model.

Example:
    >>> import torch
    >>> from facetorch.io.corpus import Corpus
    >>> g = torch.Generator().manual_seed(0)
    >>> marks = torch.rand(68, 2, generator=g) * 30 + 17 + torch.randn(12, 68, 2, generator=g) * 0.5
    >>> frames = (torch.rand(12, 64, 64, 3, generator=g) * 255).to(torch.uint8)
    >>> model = Hierarchy.fit(Corpus(frames, 25.0, torch.zeros(12 * 1280), marks, torch.ones(12, dtype=torch.bool)))
    >>> [node.name for node in model.nodes()], model["mouth"].indices[:3].tolist()
    (['face', 'mouth'], [48, 49, 50])
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from typing import Any

import torch
from kornia.filters import gaussian_blur2d
from torch import nn
from tqdm.auto import tqdm

from ..core.buffers import BufferModule
from ..core.checks import check_finite, check_shape
from ..errors import FitError, InputError, LandmarkError
from ..io.corpus import Corpus
from .color import circular_mean, hue_saturation, iq_from_hue_saturation, rgb_to_yiq, yiq_to_rgb
from .models import AppearanceModel, ColourModel
from .shape import generalized_procrustes, inside_image, place, procrustes, rotation_angle, rotation_matrix
from .warp import ReferenceFrame, to_reference

__all__ = ["Node", "Hierarchy", "MAX_COMPONENTS", "LOWPASS_SIGMA", "node_config", "node_state"]

_BATCH = 256
"""Frames warped at once while fitting or encoding many frames."""

MAX_COMPONENTS = 100
"""Default cap on the components of every PCA of a fitted hierarchy (see :meth:`Hierarchy.fit`)."""

LOWPASS_SIGMA = 1.0
"""σ (pixels) of the Gaussian low-pass that band-limits frames before their textures are sampled."""


def _images(frames: torch.Tensor) -> torch.Tensor:
    """(B, H, W, 3) uint8 or (B, 3, H, W) float in [0, 1] → (B, 3, H, W) float."""
    if frames.dtype == torch.uint8:
        check_shape(frames, ["B", "H", "W", "3"], "frames")
        return frames.permute(0, 3, 1, 2).float() / 255.0
    if not frames.is_floating_point():
        raise InputError(f"frames must be uint8 (B, H, W, 3) or float (B, 3, H, W), got {frames.dtype}")
    check_shape(frames, ["B", "3", "H", "W"], "frames")
    return frames


def _check_sigma(sigma: float) -> float:
    """A texture low-pass σ in pixels, checked: finite and ≥ 0."""
    if not (math.isfinite(sigma) and sigma >= 0):
        raise InputError(f"texture_sigma must be a finite number >= 0 pixels, got {sigma!r}")
    return float(sigma)


def _radius(sigma: float) -> int:
    """Half-width in pixels of the Gaussian low-pass kernel of ``sigma``: truncated at 3σ, as
    ``scipy.ndimage.gaussian_filter(..., truncate=3)`` (scipy's default is 4σ)."""
    return int(3 * sigma + 0.5)


def _crop(
    frames: torch.Tensor, points: torch.Tensor, channels_last: bool, margin: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Crop a batch of frames to the pixels bilinear sampling inside the points' hull can read,
    and ``margin`` more on every side (within the image).

    Returns the cropped frames and the points shifted into them; warping the crop (low-passed
    by a kernel of half-width ≤ ``margin``, its borders replicated) gives exactly the texture of
    the full frames, at a fraction of the conversion cost.
    """
    height, width = (frames.shape[1], frames.shape[2]) if channels_last else frames.shape[-2:]
    lo = (points.detach().amin((0, 1)).floor() - margin).clamp_min(0).long()
    hi = (points.detach().amax((0, 1)).floor() + 2 + margin).long()
    x0, y0 = min(int(lo[0]), width - 2), min(int(lo[1]), height - 2)
    x1, y1 = max(min(int(hi[0]), width), x0 + 2), max(min(int(hi[1]), height), y0 + 2)
    crop = frames[:, y0:y1, x0:x1] if channels_last else frames[..., y0:y1, x0:x1]
    return crop, points - points.new_tensor([x0, y0])


class Node(BufferModule):
    """One facial area: landmark indices, reference frame, appearance and colour models, mean pose.

    Attribute ``texture_sigma``: σ in pixels of the Gaussian low-pass of the frames before their
    textures are sampled (part of :attr:`Hierarchy.config`).
    Buffers: ``indices (N,)`` long, the area's points in the layout;
    ``mean_rotation (2, 2)`` and ``mean_translation (2,)``, the mean pose (image →
    aligned, see :mod:`facetorch.appearance.shape`); ``unexplained (k,)`` for a child, the mean
    square per appearance mode of its c less its parent's reading of it over training frames
    (:func:`facetorch.animation.region.fit_noise`), or ``(0,)`` when not measured (the root,
    files before format 11). Submodules: ``frame``
    (:class:`~facetorch.appearance.warp.ReferenceFrame` of the mean shape), ``appearance``
    (:class:`~facetorch.appearance.models.AppearanceModel`), ``colour``
    (:class:`~facetorch.appearance.models.ColourModel`), ``subnodes`` (``nn.ModuleDict``
    name → child Node; not ``children``, which ``nn.Module`` uses for its own traversal).
    """

    indices: torch.Tensor
    mean_rotation: torch.Tensor
    mean_translation: torch.Tensor
    unexplained: torch.Tensor

    def __init__(
        self,
        name: str,
        indices: torch.Tensor,
        frame: ReferenceFrame,
        appearance: AppearanceModel,
        colour: ColourModel,
        mean_rotation: torch.Tensor,
        mean_translation: torch.Tensor,
        subnodes: dict[str, Node] | None = None,
        texture_sigma: float = 0.0,
    ) -> None:
        super().__init__()
        self.name = name
        self.texture_sigma = _check_sigma(texture_sigma)
        self.register_buffer("indices", indices.long())
        self.frame = frame
        self.appearance = appearance
        self.colour = colour
        self.register_buffer("mean_rotation", mean_rotation)
        self.register_buffer("mean_translation", mean_translation)
        self.register_buffer("unexplained", mean_translation.new_zeros(0))
        self.subnodes = nn.ModuleDict(subnodes or {})

    @property
    def n_points(self) -> int:
        """Landmarks of this area N."""
        return int(self.indices.numel())

    @property
    def mean_shape(self) -> torch.Tensor:
        """(N, 2) the mean aligned shape (centred at the origin)."""
        return self.appearance.shape.mean.view(-1, 2)

    def positions(self, indices: torch.Tensor | Sequence[int]) -> torch.Tensor:
        """Where layout points ``indices`` sit in this node's shapes, e.g. a child's points in its parent.

        Raises:
            InputError: if a point is not part of this node.
        """
        wanted = torch.as_tensor(indices, dtype=torch.long)
        match = wanted[:, None] == self.indices[None, :]
        if not bool(match.any(1).all()):
            raise InputError(f"node {self.name!r} does not contain layout points {wanted[~match.any(1)].tolist()}")
        return match.long().argmax(1)

    # ------------------------------------------------------------------ fitting

    @classmethod
    def fit(
        cls,
        name: str,
        indices: Sequence[int],
        frames: torch.Tensor,
        landmarks: torch.Tensor,
        variance: float = 0.98,
        max_components: int | None = None,
        progress: bool = False,
        texture_sigma: float = 0.0,
        rows: torch.Tensor | None = None,
    ) -> Node:
        """Fit one node from training frames (all assumed usable; see :meth:`Hierarchy.fit`).

        Args:
            name: node name.
            indices: the area's points in the layout.
            frames: (T, H, W, 3) uint8 or (T, 3, H, W) float RGB; with ``rows``, (T_all, ...) a video.
            landmarks: (T, L, 2) pixel x, y of the training frames.
            variance: fraction of variance kept by every PCA.
            max_components: at most this many components in every PCA.
            progress: show a tqdm bar over the texture extraction.
            texture_sigma: σ (pixels) of the Gaussian low-pass before texture sampling (0: none).
            rows: (T,) long, the training frames' indices in ``frames`` (None: all of them, in
                order); they are read a batch at a time, so the video is never copied whole.
        """
        _check_sigma(texture_sigma)  # before the work
        index = torch.as_tensor(list(indices), dtype=torch.long)
        points = landmarks[:, index]
        try:
            aligned, mean, rotation, _ = generalized_procrustes(points.double())
        except InputError as err:
            raise FitError(f"node {name!r}: cannot align the training shapes: {err}") from None
        aligned = aligned.to(landmarks.dtype)
        mean = aligned.mean(0)  # the shape PCA's mean, the model's mean shape
        try:
            frame = ReferenceFrame.from_shape(mean)
        except InputError as err:
            raise FitError(f"node {name!r}: the mean shape cannot be triangulated: {err}") from None
        textures = torch.empty(3, points.shape[0], frame.n_pixels, dtype=points.dtype)
        starts = range(0, points.shape[0], _BATCH)
        for start in tqdm(starts, desc=f"{name} textures", disable=not progress):
            chunk = slice(start, start + _BATCH)
            batch = frames[chunk] if rows is None else frames[rows[chunk]]
            textures[:, chunk] = _textures(batch, points[chunk], frame, texture_sigma).transpose(0, 1)
        lum, hue, sat = textures
        try:
            appearance = AppearanceModel.fit(aligned, lum, variance=variance, max_components=max_components)
            colour = ColourModel.fit(hue, sat, variance=variance, max_components=max_components)
        except FitError as err:
            raise FitError(f"node {name!r}: {err} ({points.shape[0]} training frames)") from None
        # mean pose: circular-mean rotation, about the mean image centroid of the area
        angle = circular_mean(rotation_angle(rotation).to(landmarks.dtype))
        mean_rotation = rotation_matrix(angle)
        mean_translation = -(mean_rotation @ points.mean((0, 1)))
        return cls(name, index, frame, appearance, colour, mean_rotation, mean_translation, texture_sigma=texture_sigma)

    @classmethod
    def from_state(cls, state_dict: dict[str, torch.Tensor], config: dict[str, Any]) -> Node:
        """Rebuild a node (and its children) from its ``state_dict()`` and :func:`node_config`."""
        node = _skeleton(state_dict, config, "")
        node.load_state_dict(node_state(state_dict, config, ""))
        return node

    # ------------------------------------------------------------------ analysis

    def extract(self, frames: torch.Tensor, landmarks: torch.Tensor) -> dict[str, torch.Tensor]:
        """The node's data in frames.

        Args:
            frames: (B, H, W, 3) uint8 or (B, 3, H, W) float RGB in [0, 1].
            landmarks: (B, L, 2) pixel x, y of the whole layout.

        Returns:
            dict with ``shape`` (B, N, 2) aligned to the mean shape, ``lum``, ``hue``,
            ``sat`` (B, P) shape-free textures, ``rotation`` (B, 2, 2) and ``translation``
            (B, 2), the poses (``shape = points @ Rᵀ + t``).

        Raises:
            LandmarkError: on a wrong landmark shape, or points that are not finite or
                lie outside the image (their texture would be undefined).
        """
        points = self._points(frames, landmarks)
        shape, rotation, translation = procrustes(points, self.mean_shape.to(points.dtype))
        lum, hue, sat = _textures(frames, points, self.frame, self.texture_sigma).unbind(1)
        return {"shape": shape, "lum": lum, "hue": hue, "sat": sat, "rotation": rotation, "translation": translation}

    def encode(
        self, frames: torch.Tensor, landmarks: torch.Tensor, rows: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Model parameters of frames: ``(c, b_hue, b_sat)``, (B, k), (B, K_hue), (B, K_sat).

        ``frames`` (B, ...) as :meth:`extract`'s, or with ``rows`` (B,) long a video whose frames
        ``rows`` are encoded (``landmarks`` (B, L, 2) are theirs), read a batch at a time so the
        video is never copied whole.
        """
        if rows is None:
            return self._encode(frames, landmarks)
        check_shape(rows, [str(landmarks.shape[0])], "rows")
        blocks = [
            self._encode(frames[rows[a : a + _BATCH]], landmarks[a : a + _BATCH])
            for a in range(0, max(rows.numel(), 1), _BATCH)
        ]
        c, b_hue, b_sat = (torch.cat(part) for part in zip(*blocks, strict=True))
        return c, b_hue, b_sat

    def _encode(self, frames: torch.Tensor, landmarks: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        data = self.extract(frames, landmarks)
        c = self.appearance.encode(data["shape"], data["lum"])
        return (c, *self.colour.encode(data["hue"], data["sat"]))

    def _points(self, frames: torch.Tensor, landmarks: torch.Tensor) -> torch.Tensor:
        check_shape(landmarks, ["B", "L", "2"], "landmarks")
        if landmarks.shape[1] <= int(self.indices.max()):
            raise LandmarkError(
                f"landmarks have {landmarks.shape[1]} points, node {self.name!r} needs point {int(self.indices.max())}"
            )
        if landmarks.shape[0] != frames.shape[0]:
            raise LandmarkError(f"landmarks are for {landmarks.shape[0]} frames, got {frames.shape[0]} frames")
        points = landmarks[:, self.indices].to(self.mean_shape.dtype)  # e.g. float64 from numpy, on a float32 model
        size = tuple(frames.shape[1:3]) if frames.dtype == torch.uint8 else tuple(frames.shape[-2:])
        bad = ~inside_image(points, size)
        if bool(bad.any()):
            raise LandmarkError(
                f"node {self.name!r}: {int(bad.sum())} of {len(bad)} frames have landmarks that are "
                f"not finite or outside the {size[1]}x{size[0]} image (first: frame {int(bad.nonzero()[0])})"
            )
        return points

    # ------------------------------------------------------------------ synthesis

    def check_parameters(
        self, c: torch.Tensor, b_hue: torch.Tensor | None = None, b_sat: torch.Tensor | None = None, who: str = ""
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """This node's parameters checked against its models; missing colour weights become the mean (zeros).

        Args:
            c: (B, k) appearance parameters.
            b_hue, b_sat: (B, K_hue), (B, K_sat) colour weights, or None.
            who: what the parameters are called in an error (default: the node's name).

        Returns:
            ``(c, b_hue, b_sat)``.

        Raises:
            InputError: on a non-float tensor, the wrong size (another model's), a frame-count
                mismatch, or a value that is not finite.
        """
        who = who or self.name
        sizes = {
            "c": self.appearance.n_components,
            "b_hue": self.colour.hue.n_components,
            "b_sat": self.colour.sat.n_components,
        }
        out = []
        for name, value in (("c", c), ("b_hue", b_hue), ("b_sat", b_sat)):
            if value is None and name != "c":
                value = c.new_zeros(c.shape[0], sizes[name])
            if not isinstance(value, torch.Tensor) or not value.is_floating_point():
                raise InputError(
                    f"{who} {name} must be a floating-point tensor, got {getattr(value, 'dtype', type(value).__name__)}"
                )
            check_shape(value, ["B", str(sizes[name])], f"{who} {name} (node {self.name!r}: {sizes[name]} weights)")
            if value.shape[0] != c.shape[0]:
                raise InputError(f"{who} {name} has {value.shape[0]} frames, c has {c.shape[0]}")
            check_finite(value, f"{who} {name}")
            out.append(value)
        return out[0], out[1], out[2]

    def synthesize(
        self, c: torch.Tensor, b_hue: torch.Tensor, b_sat: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Shape and RGB texture of model parameters (eq. 1–3), differentiable.

        Args:
            c: (B, k) appearance parameters.
            b_hue, b_sat: (B, K_hue), (B, K_sat) colour weights.

        Returns:
            ``(shape, texture)``: (B, N, 2) the aligned shape and (B, 3, h, w) RGB in the
            reference frame (zero outside its mask, not clamped to [0, 1]), in the order of
            :meth:`AppearanceModel.decode`.
        """
        shape, rgb = self.synthesize_pixels(c, b_hue, b_sat)
        return shape, self.frame.unvectorize(rgb)

    def synthesize_pixels(
        self, c: torch.Tensor, b_hue: torch.Tensor, b_sat: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`synthesize` with the texture as its mask pixels: (B, N, 2) and (B, 3, P) RGB in
        :meth:`~facetorch.appearance.warp.ReferenceFrame.vectorize` order (the colour converted there alone)."""
        shape, lum = self.appearance.decode(c)
        hue, sat = self.colour.decode(b_hue, b_sat)
        i, q = iq_from_hue_saturation(hue, sat)
        return shape, yiq_to_rgb(torch.stack([lum, i, q], 1)[..., None])[..., 0]

    def place(
        self, shape: torch.Tensor, rotation: torch.Tensor | None = None, translation: torch.Tensor | None = None
    ) -> torch.Tensor:
        """(B, N, 2) aligned shapes → image landmarks, at the given pose or the mean pose."""
        rotation = self.mean_rotation if rotation is None else rotation
        translation = self.mean_translation if translation is None else translation
        return place(shape, rotation.to(shape.dtype), translation.to(shape.dtype))

    def extra_repr(self) -> str:
        return f"name={self.name!r}, n_points={self.n_points}, texture_sigma={self.texture_sigma:g}"


def _textures(frames: torch.Tensor, points: torch.Tensor, frame: ReferenceFrame, sigma: float = 0.0) -> torch.Tensor:
    """(B, 3, P) shape-free Y, hue, saturation of frames, low-passed by a Gaussian of ``sigma`` px
    (borders replicated), at their node points."""
    channels_last = frames.dtype == torch.uint8
    radius = _radius(sigma)
    crop, points = _crop(frames, points, channels_last, radius)
    images = _images(crop).to(points.dtype)
    if radius > 0:
        images = gaussian_blur2d(images, 2 * radius + 1, (sigma, sigma), border_type="replicate")
    rgb = to_reference(images, points, frame)
    y, i, q = frame.vectorize(rgb_to_yiq(rgb)).unbind(1)
    hue, sat = hue_saturation(i, q)
    return torch.stack([y, hue, sat], 1)


def node_config(node: Node) -> dict[str, Any]:
    """JSON-able structure of a node and its children (names, low-pass) for :meth:`Node.from_state`."""
    children = [node_config(child) for child in node.subnodes.values()]
    return {"name": node.name, "texture_sigma": node.texture_sigma, "children": children}


def _skeleton(state_dict: dict[str, torch.Tensor], tree: dict[str, Any], prefix: str) -> Node:
    """A node (and its children) of the right structure and frame, ready to load ``state_dict``."""
    dtype = state_dict[prefix + "appearance.shape.mean"].dtype
    children = {c["name"]: _skeleton(state_dict, c, f"{prefix}subnodes.{c['name']}.") for c in tree["children"]}
    return Node(
        tree["name"],
        torch.zeros(0, dtype=torch.long),
        ReferenceFrame.from_state_dict(state_dict, prefix + "frame."),
        AppearanceModel.empty(dtype=dtype),
        ColourModel.empty(dtype=dtype),
        torch.eye(2, dtype=dtype),
        torch.zeros(2, dtype=dtype),
        children,
        tree.get("texture_sigma", 0.0),  # files from before the low-pass sampled the frames as they were
    )


def node_state(state_dict: dict[str, torch.Tensor], tree: dict[str, Any], prefix: str) -> dict[str, torch.Tensor]:
    """``state_dict`` with the buffers that older files lack of the node tree (:func:`node_config`)
    under ``prefix``: ``unexplained`` (none before format 11), empty."""

    def defaults(tree: dict[str, Any], prefix: str) -> dict[str, torch.Tensor]:
        empty = {f"{prefix}unexplained": state_dict[prefix + "appearance.shape.mean"].new_zeros(0)}
        for child in tree["children"]:
            empty |= defaults(child, f"{prefix}subnodes.{child['name']}.")
        return empty

    return defaults(tree, prefix) | state_dict


class Hierarchy(BufferModule):
    """A tree of :class:`Node` models; ``hierarchy["mouth"]`` finds a node by name.

    Buffers: ``training_frames (T,)`` long, the corpus frames the models were fitted on.
    """

    training_frames: torch.Tensor

    def __init__(self, root: Node, layout: str = "ibug68", training_frames: torch.Tensor | None = None) -> None:
        super().__init__()
        self.root = root
        self.layout = layout
        self.register_buffer(
            "training_frames", torch.zeros(0, dtype=torch.long) if training_frames is None else training_frames
        )

    @classmethod
    def fit(
        cls,
        corpus: Corpus,
        leaves: Sequence[str] = ("mouth",),
        variance: float = 0.98,
        max_components: int | None = MAX_COMPONENTS,
        progress: bool = False,
        root: str = "face",
        texture_sigma: float = 0.0,
    ) -> Hierarchy:
        """Fit the root and its leaves from a corpus.

        The leaves' ``unexplained`` variances are left unmeasured (``(0,)``):
        :func:`facetorch.animation.region.fit_noise` measures them (as
        :meth:`facetorch.model.TalkingHead.fit` does).

        Args:
            corpus: training corpus; node points come from ``corpus.regions``.
            leaves: region names of the root's children.
            variance: fraction of variance kept by every PCA.
            max_components: at most this many components in every PCA (None: no cap).
                Hue and saturation textures are dominated by quantisation noise where
                colour is flat, so a high variance fraction would need nearly one
                component per frame; :attr:`~facetorch.core.pca.PCA.explained_variance_ratio` tells what
                each model reached.
            progress: tqdm bars over the texture extraction.
            root: region of the root node.
            texture_sigma: σ in pixels of the Gaussian low-pass of the frames before every
                node's textures are sampled (see the module notes; 0: none).

        Raises:
            FitError: if a region is unknown, or too few frames are usable for a model.
        """
        names = [root, *leaves]
        missing = [n for n in names if n not in corpus.regions]
        if missing:
            raise FitError(f"corpus has no region {missing[0]!r}; known: {sorted(corpus.regions)}")
        needed = sorted({i for n in names for i in corpus.regions[n]})
        usable = corpus.valid.bool() & inside_image(corpus.landmarks[:, needed], corpus.size)
        used = usable.nonzero().squeeze(1)
        if used.numel() < 2:
            raise FitError(f"corpus has {used.numel()} usable frames of {corpus.n_frames}; a model needs at least 2")
        landmarks = corpus.landmarks[used].float()

        def fit(name: str) -> Node:
            return Node.fit(
                name,
                corpus.regions[name],
                corpus.frames,
                landmarks,
                variance,
                max_components,
                progress,
                texture_sigma,
                rows=used,
            )

        top = fit(root)
        for leaf in leaves:
            top.subnodes[leaf] = fit(leaf)
        return cls(top, corpus.layout, used)

    @property
    def config(self) -> dict[str, Any]:
        """JSON-able structure (layout, node tree) that with the state dict rebuilds the model."""
        return {"layout": self.layout, "tree": node_config(self.root)}

    @classmethod
    def from_state(cls, state_dict: dict[str, torch.Tensor], config: dict[str, Any]) -> Hierarchy:
        """Rebuild a hierarchy from ``state_dict()`` and :attr:`config`."""
        model = cls(_skeleton(state_dict, config["tree"], "root."), config["layout"])
        model.load_state_dict(node_state(state_dict, config["tree"], "root."))
        return model

    def nodes(self) -> Iterator[Node]:
        """All nodes, parents before children."""
        stack = [self.root]
        while stack:
            node = stack.pop()
            yield node
            stack.extend(reversed(list(node.subnodes.values())))

    def __getitem__(self, name: str) -> Node:
        for node in self.nodes():
            if node.name == name:
                return node
        raise KeyError(f"hierarchy has no node {name!r}; known: {[n.name for n in self.nodes()]}")

    def parent(self, name: str) -> Node | None:
        """The parent of node ``name`` (None for the root)."""
        for node in self.nodes():
            if name in node.subnodes:
                return node
        self[name]  # raises KeyError for unknown names
        return None

    def encode(
        self, frames: torch.Tensor, landmarks: torch.Tensor, progress: bool = False, rows: torch.Tensor | None = None
    ) -> dict[str, tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
        """Every node's ``(c, b_hue, b_sat)`` of many frames, a batch at a time.

        Args:
            frames: (T, H, W, 3) uint8 or (T, 3, H, W) float RGB; with ``rows``, a video whose
                frames ``rows`` are encoded (read a batch at a time: the video is never copied whole).
            landmarks: (T, L, 2), the encoded frames'.
            progress: a tqdm bar.
            rows: (T,) long, or None for every frame.

        Returns:
            node name → ((T, k), (T, K_hue), (T, K_sat)).
        """
        if rows is not None:
            check_shape(rows, [str(landmarks.shape[0])], "rows")
        parts: dict[str, list[tuple[torch.Tensor, ...]]] = {node.name: [] for node in self.nodes()}
        for start in tqdm(
            range(0, (frames if rows is None else rows).shape[0], _BATCH), desc="encode", disable=not progress
        ):
            chunk = slice(start, start + _BATCH)
            batch = frames[chunk] if rows is None else frames[rows[chunk]]
            for node in self.nodes():
                parts[node.name].append(node.encode(batch, landmarks[chunk]))
        return {name: tuple(torch.cat(p, 0) for p in zip(*chunks, strict=True)) for name, chunks in parts.items()}  # type: ignore[misc]

    def extra_repr(self) -> str:
        return f"layout={self.layout!r}, training_frames={self.training_frames.numel()}"
