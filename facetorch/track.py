r"""The appearance-model tracker: landmarks for every frame from a few annotated keyframes.

:class:`TrackerModel` is fitted to K keyframes: a PCA of their rigidly aligned shapes, landmarks
``L(p) = (x̄ + Σ_k b_k φ_k √λ_k) R(θ)ᵀ + c`` for ``p = (θ, c_x, c_y, b_1 … b_K)``, and a luminance
subspace ``B = orth[P_g, 1]`` in the mean shape's reference frame, on a crop resized to about
``pixels`` pixels. A frame's energy is ``E(p) = mean r² + α Σ_k b_k² / P`` (plus a trust region
when refining another annotation), ``r = (I − B Bᵀ)(g(p) − ḡ)``: the texture is projected out.
:func:`track` fits each frame from its neighbour's result, forward from the first keyframe, then
backward, by ``method``: ``"gradient"`` (L-BFGS through the differentiable warp, the default) or
``"simplex"`` (Nelder–Mead, the paper's), both :mod:`facetorch.core.optim`'s. Keyframe landmarks
are kept as given. Frames (T, H, W, 3) uint8 RGB; landmarks (T, N, 2) pixel x, y.

Example:
    >>> from facetorch.synthetic import make_corpus
    >>> corpus = make_corpus(seconds=0.4, size=64, seed=0)
    >>> keys = select_keyframes(corpus.landmarks, 3)
    >>> result = track(corpus.frames, keys, corpus.landmarks[keys])
    >>> tuple(result.landmarks.shape) == tuple(corpus.landmarks.shape), int(result.failed.sum())
    (True, 0)
"""

from __future__ import annotations

import functools
import math
import os
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from scipy.spatial import ConvexHull
from tqdm.auto import tqdm

from .appearance.color import rgb_to_yiq
from .appearance.shape import generalized_procrustes, inside_image, procrustes, rotation_angle, rotation_matrix
from .appearance.warp import ReferenceFrame, to_reference
from .core.buffers import BufferModule
from .core.checks import check_shape
from .core.optim import lbfgs, nelder_mead
from .core.pca import PCA
from .core.threads import one_thread
from .errors import FitError, InputError, LandmarkError
from .io.files import one_line

__all__ = ["TrackerModel", "Track", "track", "load_keyframes", "check_keyframes", "select_keyframes", "METHODS"]

METHODS = ("gradient", "simplex")

_REFINE_TEXTURE_VARIANCE = 0.9
"""Texture variance kept when refining another annotation."""

_MARGIN = 0.25
"""Crop margin around the points, as a fraction of their extent."""


@dataclass
class Track:
    """Result of :func:`track`.

    Attributes:
        landmarks: (T, N, 2) float32 pixel x, y.
        error: (T,) RMS texture residual of each frame's fit, grey levels (0–255).
        failed: (T,) bool, frames whose fit is not trusted.
        keyframes: (K,) long, the keyframes the model was built from.
        method: the optimiser used.
    """

    landmarks: torch.Tensor
    error: torch.Tensor
    failed: torch.Tensor
    keyframes: torch.Tensor
    method: str


class TrackerModel(BufferModule):
    """Shape PCA + projected-out luminance subspace of a face, fitted from keyframes.

    Buffers: ``mean (N, 2)`` centred mean shape and ``modes (K, N, 2)`` whitened shape
    modes, in working pixels; ``texture_mean (P,)``; ``texture_basis (P, J)``
    orthonormal (texture PCA + constant); ``scale ()`` working pixels per image pixel.
    Submodule ``frame``, the reference frame of the mean shape.
    """

    mean: torch.Tensor
    modes: torch.Tensor
    texture_mean: torch.Tensor
    texture_basis: torch.Tensor
    scale: torch.Tensor

    def __init__(
        self,
        mean: torch.Tensor,
        modes: torch.Tensor,
        frame: ReferenceFrame,
        texture_mean: torch.Tensor,
        texture_basis: torch.Tensor,
        scale: torch.Tensor,
    ) -> None:
        super().__init__()
        self.frame = frame
        for name, value in (
            ("mean", mean),
            ("modes", modes),
            ("texture_mean", texture_mean),
            ("texture_basis", texture_basis),
            ("scale", scale),
        ):
            self.register_buffer(name, value)

    @classmethod
    def fit(
        cls,
        frames: torch.Tensor,
        landmarks: torch.Tensor,
        variance: float = 1.0,
        pixels: int = 3000,
        texture_variance: float | None = None,
    ) -> TrackerModel:
        """Build the model from keyframes.

        Args:
            frames: (K, H, W, 3) uint8 RGB keyframes, K ≥ 2.
            landmarks: (K, N, 2) their pixel x, y (finite, inside the image).
            variance: fraction of shape variance kept (1.0: all K − 1 modes).
            texture_variance: fraction of texture variance kept; ``None``: as ``variance``.
            pixels: about how many pixels the working face (the reference frame) has;
                faces larger than that are worked on downscaled.

        Raises:
            FitError: fewer than 2 keyframes, or keyframes whose shapes or textures do not vary.
        """
        check_shape(frames, ["K", "H", "W", "3"], "frames")
        check_shape(landmarks, ["K", "N", "2"], "landmarks")
        if frames.shape[0] < 2:
            raise FitError(f"the tracker needs at least 2 keyframes, got {frames.shape[0]}")
        aligned, mean, _, _ = generalized_procrustes(landmarks.double())
        hull = ConvexHull(mean.numpy()).volume
        scale = min(1.0, math.sqrt(pixels / max(hull, 1.0)))
        shapes = PCA.fit(aligned.flatten(1) * scale, variance=variance)
        if shapes.n_components == 0:
            raise FitError("the keyframe shapes do not vary: a tracker model needs varied keyframes")
        mean = shapes.mean.view(-1, 2)
        modes = (shapes.components * shapes.eigenvalues.sqrt()[:, None]).view(-1, *mean.shape)
        frame = ReferenceFrame.from_shape(mean)
        model = cls(
            mean,
            modes,
            frame,
            torch.zeros(frame.n_pixels, dtype=torch.float64),
            torch.zeros(frame.n_pixels, 0, dtype=torch.float64),
            torch.tensor(scale, dtype=torch.float64),
        )
        crops = [model.crop(f, p) for f, p in zip(frames, landmarks, strict=True)]
        textures = torch.cat([model.texture(grey, points[None]) for grey, points in crops])
        # fitted in the textures' own float32, so that their rounding is no variance
        texture = PCA.fit(textures, variance=variance if texture_variance is None else texture_variance)
        if texture.n_components == 0:
            raise FitError("the keyframe textures do not vary: a tracker model needs varied keyframes")
        texture = texture.double()
        ones = torch.ones(frame.n_pixels, 1, dtype=texture.components.dtype)
        basis, _ = torch.linalg.qr(torch.cat([texture.components.T, ones], 1))
        model.texture_mean, model.texture_basis = texture.mean, basis
        return model.float()

    @property
    def n_modes(self) -> int:
        """Shape modes K (parameters are 3 + K)."""
        return int(self.modes.shape[0])

    @property
    def radius(self) -> float:
        """RMS radius of the mean shape, working pixels."""
        return float(self.mean.pow(2).sum(-1).mean().sqrt())

    # ---------------------------------------------------------------- geometry

    def landmarks(self, params: torch.Tensor) -> torch.Tensor:
        """(B, 3 + K) scaled parameters → (B, N, 2) working-pixel landmarks (see the module docs)."""
        angle = params[:, 0] / self.radius
        shape = self.mean + torch.einsum("bk,knd->bnd", params[:, 3:], self.modes)
        return shape @ rotation_matrix(angle).transpose(-1, -2) + params[:, None, 1:3]

    def params(self, landmarks: torch.Tensor) -> torch.Tensor:
        """(B, N, 2) working-pixel landmarks → (B, 3 + K) the parameters of their closest model shape."""
        aligned, rotation, _ = procrustes(landmarks, self.mean)
        flat = self.modes.flatten(1)
        b = torch.linalg.lstsq(flat.T, (aligned - self.mean).flatten(1).T).solution.T
        angle = -rotation_angle(rotation) * self.radius
        return torch.cat([angle[:, None], landmarks.mean(1), b], 1)

    def crop(self, frame: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Working image of one frame around ``points``: ``(grey (1, 1, h, w), points in it)``.

        ``frame`` is (H, W, 3) uint8; the crop (points' box + margin) is converted to Y
        and resized by :attr:`scale` with antialiasing.
        """
        box = _box(points, frame.shape[:2])
        x0, y0, x1, y1 = box
        rgb = frame[y0:y1, x0:x1].permute(2, 0, 1)[None].float() / 255.0
        grey = rgb_to_yiq(rgb)[:, :1]
        return self._resize(grey), self.to_work(points, box)

    def _resize(self, grey: torch.Tensor) -> torch.Tensor:
        s = float(self.scale)
        if s >= 1.0:
            return grey
        size = [max(2, round(n * s)) for n in grey.shape[-2:]]
        return F.interpolate(grey, size=size, mode="bilinear", antialias=True, align_corners=False)

    def to_work(self, points: torch.Tensor, box: tuple[int, int, int, int]) -> torch.Tensor:
        """Image pixel x, y → working pixel x, y of the crop ``box`` (pixel centres map to pixel centres)."""
        s = float(self.scale)
        shifted = points - points.new_tensor(box[:2])
        return shifted if s >= 1.0 else (shifted + 0.5) * s - 0.5

    def to_image(self, points: torch.Tensor, box: tuple[int, int, int, int]) -> torch.Tensor:
        """Inverse of :meth:`to_work`."""
        s = float(self.scale)
        shifted = points if s >= 1.0 else (points + 0.5) / s - 0.5
        return shifted + points.new_tensor(box[:2])

    # ---------------------------------------------------------------- objective

    def texture(self, grey: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """(B, P) shape-free luminance of ``grey (1, 1, h, w)`` at ``points (B, N, 2)``."""
        image = grey.expand(points.shape[0], -1, -1, -1)
        return self.frame.vectorize(to_reference(image, points.to(grey.dtype), self.frame, "border"))[:, 0]

    def residual(self, grey: torch.Tensor, params: torch.Tensor) -> torch.Tensor:
        """(B, P) texture residual after projecting out the texture subspace, differentiable."""
        d = self.texture(grey, self.landmarks(params)) - self.texture_mean
        return d - (d @ self.texture_basis) @ self.texture_basis.T

    def objective(
        self,
        grey: torch.Tensor,
        params: torch.Tensor,
        prior: float,
        guide: torch.Tensor | None = None,
        trust: float = 0.0,
        radius: float = 0.0,
    ) -> torch.Tensor:
        """(B,) E(p) of the module docs; ``guide (N, 2)`` working-pixel points of the trust region."""
        energy = (
            self.residual(grey, params).pow(2).mean(-1) + prior * params[:, 3:].pow(2).sum(-1) / self.frame.n_pixels
        )
        if guide is not None:
            excess = ((self.landmarks(params) - guide).pow(2).sum(-1) + 1e-12).sqrt() - radius
            energy = energy + trust * excess.clamp_min(0).pow(2).mean(-1)
        return energy


# --------------------------------------------------------------------------- fitting one frame


def _fit_gradient(energy: Callable[[torch.Tensor], torch.Tensor], x0: torch.Tensor, iterations: int) -> torch.Tensor:
    """L-BFGS (strong Wolfe) from ``x0 (n,)`` on ``energy (1, n) → (1,)``, ``iterations`` iterations."""
    x = lbfgs(
        lambda x, rows: energy(x), x0[None], iterations, history_size=100, tolerance_grad=1e-7, tolerance_change=1e-10
    )
    return x[0]


def _fit_simplex(energy: Callable[[torch.Tensor], torch.Tensor], x0: torch.Tensor, iterations: int) -> torch.Tensor:
    """Nelder–Mead from ``x0 (n,)``, unit steps, ``iterations`` evaluations per parameter (in float64, as scipy's)."""
    dim = x0.numel()

    def f(x: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        return energy(x.to(x0.dtype)).double()

    with torch.no_grad():
        x, _ = nelder_mead(
            f, x0.double()[None], max_iter=200 * dim - 1, max_eval=iterations * dim, xatol=1e-2, fatol=1e-9
        )
    return x[0].to(x0.dtype)


_FITTERS = {"gradient": (_fit_gradient, 10), "simplex": (_fit_simplex, 30)}
"""method → (fitter, its default iteration budget: L-BFGS iterations, or function evaluations per parameter)."""


# --------------------------------------------------------------------------- tracking


def track(
    frames: torch.Tensor,
    keyframes: torch.Tensor,
    keyframe_landmarks: torch.Tensor,
    method: str = "gradient",
    refine: torch.Tensor | None = None,
    *,
    variance: float = 1.0,
    texture_variance: float | None = None,
    pixels: int = 3000,
    prior: float = 1e-3,
    trust: float = 1e-2,
    radius: float = 1.0,
    iterations: int | None = None,
    fail_factor: float = 3.0,
    progress: bool = False,
) -> Track:
    """Track a face through a video from a few annotated keyframes.

    Args:
        frames: (T, H, W, 3) uint8 RGB.
        keyframes: (K,) long frame indices, distinct, K ≥ 2.
        keyframe_landmarks: (K, N, 2) their pixel x, y.
        method: ``"gradient"`` (L-BFGS through the warp) or ``"simplex"`` (Nelder–Mead).
        refine: optional (T, N, 2) landmarks of another annotation (NaN rows allowed) to
            refine: every frame is fitted and held near them by the trust region.
        variance, texture_variance: shape and texture variance kept by the model;
            ``texture_variance=None`` is ``variance`` when tracking and 0.9 when refining
            (the annotation's jitter is in its textures: a smaller subspace cannot follow it).
        pixels: size of the working face, see :meth:`TrackerModel.fit`.
        prior: weight α of the shape prior.
        trust: weight β of the trust region (only with ``refine``): the squared distance
            (working pixels) by which points lie farther than ``radius`` from the annotation.
        radius: image pixels a point may move from the annotation without cost.
        iterations: optimiser budget (L-BFGS iterations, or simplex evaluations per
            parameter); ``None`` for the method's default.
        fail_factor: a fit whose error exceeds this many times the median fails.
        progress: tqdm bar over the frames.

    Returns:
        A :class:`Track`.

    Raises:
        InputError: an unknown method, or frames / landmarks of the wrong shape.
        LandmarkError: keyframes out of range, repeated, or with unusable landmarks.
    """
    if method not in _FITTERS:
        raise InputError(f"method must be one of {METHODS}, got {method!r}")
    check_shape(frames, ["T", "H", "W", "3"], "frames")
    keyframes, keyframe_landmarks = check_keyframes(keyframes, keyframe_landmarks, frames.shape[:3], "keyframes")
    n_frames = frames.shape[0]
    if refine is not None:
        check_shape(refine, [str(n_frames), str(keyframe_landmarks.shape[1]), "2"], "refine landmarks")
    fitter, budget = _FITTERS[method]
    budget = budget if iterations is None else iterations
    if texture_variance is None and refine is not None:
        texture_variance = _REFINE_TEXTURE_VARIANCE
    model = TrackerModel.fit(frames[keyframes], keyframe_landmarks, variance, pixels, texture_variance)

    out = torch.full((n_frames, keyframe_landmarks.shape[1], 2), math.nan)
    error = torch.full((n_frames,), math.nan)
    pinned = torch.zeros(n_frames, dtype=torch.bool)
    if refine is None:
        out[keyframes], pinned[keyframes] = keyframe_landmarks.float(), True
    first = int(keyframes.min())
    order = [*range(first, n_frames), *range(first - 1, -1, -1)]
    good = keyframe_landmarks[int(keyframes.argmin())].float()
    with one_thread():
        _run(
            model,
            frames,
            order,
            out,
            error,
            pinned,
            refine,
            good,
            first,
            fitter,
            budget,
            prior,
            trust,
            radius,
            progress,
            method,
        )
    fitted = ~pinned & torch.isfinite(error)
    median = error[fitted].median() if bool(fitted.any()) else torch.tensor(math.inf)
    failed = ~pinned & ((error > fail_factor * median) | ~torch.isfinite(error) | ~inside_image(out, frames.shape[1:3]))
    return Track(out, error, failed, keyframes, method)


def _run(
    model: TrackerModel,
    frames: torch.Tensor,
    order: list[int],
    out: torch.Tensor,
    error: torch.Tensor,
    pinned: torch.Tensor,
    refine: torch.Tensor | None,
    good: torch.Tensor,
    first: int,
    fitter,
    budget: int,
    prior: float,
    trust: float,
    radius: float,
    progress: bool,
    method: str,
) -> None:
    """Fit the frames in ``order``, writing ``out`` and ``error`` in place."""
    for t in tqdm(order, desc=f"track ({method})", disable=not progress):
        if t == first - 1:  # the backward pass starts again from the first keyframe
            good = out[first]
        guide = refine[t].float() if refine is not None and bool(torch.isfinite(refine[t]).all()) else None
        start = out[t] if pinned[t] else (good if guide is None else (good + guide) / 2)
        grey, init = model.crop(frames[t], start)
        box = _box(start, frames.shape[1:3])
        work_guide = None if guide is None else model.to_work(guide, box)
        energy = functools.partial(
            model.objective, grey, prior=prior, guide=work_guide, trust=trust, radius=radius * float(model.scale)
        )
        x0 = model.params(init[None])[0]
        x = x0 if pinned[t] else fitter(energy, x0, budget)
        with torch.no_grad():
            error[t] = model.residual(grey, x[None]).pow(2).mean().sqrt() * 255.0
            if not pinned[t]:
                out[t] = model.to_image(model.landmarks(x[None])[0], box)
        if bool(inside_image(out[t], frames.shape[1:3])):
            good = out[t]


# --------------------------------------------------------------------------- keyframes


def load_keyframes(
    path: str | os.PathLike,
    n_frames: int | None = None,
    size: tuple[int, int] | None = None,
    n_points: int = 68,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Read a keyframes file: ``.npz`` with ``frames`` (K,) int and ``landmarks`` (K, N, 2) float.

    Args:
        path: the file.
        n_frames: frames in the video the keyframes are for.
        size: (H, W) of its frames.
        n_points: points per shape of the layout.
        (``n_frames`` and ``size`` None: the file alone is checked, its frames against no video and
        its landmarks only for being finite, e.g. before a long video is decoded.)

    Returns:
        ``(frames (K,) long, landmarks (K, N, 2) float32)``.

    Raises:
        LandmarkError: unreadable file, missing arrays, wrong shapes or layout, frames
            out of range or repeated, landmarks not finite or outside the frame.
    """
    name = str(path)
    if Path(path).is_dir():
        raise LandmarkError(f"{name}: is a folder, not a keyframes file")
    if Path(path).is_file() and not zipfile.is_zipfile(path):
        raise LandmarkError(f"{name}: not a .npz keyframes file (another kind of file, or truncated)")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in ("frames", "landmarks") if k in data}
    except FileNotFoundError:
        raise LandmarkError(f"{name}: no such keyframes file") from None
    except Exception as e:  # a damaged archive fails in many ways: BadZipFile (a CRC), EOFError, ValueError
        raise LandmarkError(f"{name}: unreadable keyframes file ({one_line(e)})") from None
    missing = [k for k in ("frames", "landmarks") if k not in arrays]
    if missing:
        raise LandmarkError(f"{name}: keyframes file lacks the array {missing[0]!r} (needs 'frames' and 'landmarks')")
    frames, landmarks = arrays["frames"], arrays["landmarks"]
    if frames.ndim != 1 or not np.issubdtype(frames.dtype, np.integer):
        raise LandmarkError(f"{name}: 'frames' must be a (K,) integer array, got {frames.shape} {frames.dtype}")
    if landmarks.ndim != 3 or landmarks.shape[1:] != (n_points, 2) or not np.issubdtype(landmarks.dtype, np.number):
        raise LandmarkError(
            f"{name}: 'landmarks' must be (K, {n_points}, 2) numbers, got {landmarks.shape} {landmarks.dtype}"
        )
    if (n_frames is None) != (size is None):
        raise InputError("load_keyframes: give both n_frames and size (the video's), or neither")
    return check_keyframes(
        torch.from_numpy(frames.astype(np.int64)),
        torch.from_numpy(landmarks.astype(np.float32)),
        None if n_frames is None or size is None else (n_frames, *size),
        name,
    )


def check_keyframes(
    frames: torch.Tensor, landmarks: torch.Tensor, video: tuple[int, ...] | None, name: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """Keyframes ``frames (K,)`` and ``landmarks (K, N, 2)`` checked against a video of ``(T, H, W)``
    (None: their shapes, repeats and finiteness alone) → ``(frames long, landmarks float32)``.

    Raises:
        LandmarkError: naming ``name``, as :func:`load_keyframes`.
    """
    frames = torch.as_tensor(frames).long().reshape(-1)
    if landmarks.ndim != 3 or landmarks.shape[0] != frames.numel() or landmarks.shape[-1] != 2:
        raise LandmarkError(f"{name}: {frames.numel()} keyframes but landmarks of shape {tuple(landmarks.shape)}")
    if frames.numel() < 2:
        raise LandmarkError(f"{name}: the tracker needs at least 2 keyframes, got {frames.numel()}")
    if video is None:
        if frames.unique().numel() != frames.numel() or bool((frames < 0).any()):
            raise LandmarkError(f"{name}: keyframes are repeated or negative")
        if not bool(torch.isfinite(landmarks).all()):
            raise LandmarkError(f"{name}: landmarks are not finite")
        return frames, landmarks.float()
    n_frames, height, width = (int(v) for v in video)
    bad = (frames < 0) | (frames >= n_frames)
    if bool(bad.any()):
        raise LandmarkError(f"{name}: keyframe {int(frames[bad][0])} is outside the video's {n_frames} frames")
    if frames.unique().numel() != frames.numel():
        raise LandmarkError(f"{name}: keyframes are repeated")
    inside = inside_image(landmarks, (height, width))
    if not bool(inside.all()):
        k = int((~inside).nonzero()[0])
        raise LandmarkError(
            f"{name}: landmarks of keyframe {int(frames[k])} are not finite or outside the {width}x{height} frame"
        )
    return frames, landmarks.float()


def select_keyframes(landmarks: torch.Tensor, k: int) -> torch.Tensor:
    """``k`` varied frames of an annotation, to build a model from (e.g. of :mod:`facetorch.annotate`'s output).

    Farthest-point sampling of the rigidly aligned shapes, from the frame nearest the
    mean shape: each pick is the frame farthest from those picked, never one picked before.
    Frames with NaN are skipped. Sampling stops early when every frame left has the shape of
    one picked (to within 10⁻⁹ of the mean shape's size): near-static footage gives fewer
    keyframes than asked, all of different shapes, rather than repeats.

    Args:
        landmarks: (T, N, 2).
        k: keyframes wanted (at most the number of finite frames).

    Returns:
        (k',) long frame indices, sorted, k' ≤ k the number of distinct shapes found (≥ 2 when k ≥ 2).

    Raises:
        LandmarkError: k outside [1, finite frames], or k ≥ 2 and every finite frame has the same shape.

    Example:
        >>> shapes = torch.randn(1, 5, 2).repeat(10, 1, 1) * 10
        >>> shapes[3, 0] += 5.0
        >>> 3 in select_keyframes(shapes, 2).tolist(), len(select_keyframes(shapes, 4))    # two shapes only
        (True, 2)
    """
    check_shape(landmarks, ["T", "N", "2"], "landmarks")
    usable = torch.isfinite(landmarks).flatten(1).all(1).nonzero().squeeze(1)
    if k > usable.numel() or k < 1:
        raise LandmarkError(f"cannot select {k} keyframes from {usable.numel()} annotated frames")
    aligned, mean, _, _ = generalized_procrustes(landmarks[usable].double())
    flat, centre = aligned.flatten(1), mean.flatten()
    same = 1e-9 * float(centre.norm())  # farther apart than the alignment's rounding
    picked = [int((flat - centre).norm(dim=1).argmin())]
    distance = (flat - flat[picked[0]]).norm(dim=1)  # a picked frame's is 0, so it is never picked again
    for _ in range(k - 1):
        far = int(distance.argmax())
        if float(distance[far]) <= same:
            break
        picked.append(far)
        distance = torch.minimum(distance, (flat - flat[far]).norm(dim=1))
    if k >= 2 and len(picked) < 2:
        raise LandmarkError(
            f"the {usable.numel()} annotated frames all have the same shape: no varied keyframes to select"
        )
    return usable[torch.tensor(sorted(picked))]


# --------------------------------------------------------------------------- helpers


def _box(points: torch.Tensor, size: tuple[int, int]) -> tuple[int, int, int, int]:
    """Integer crop (x0, y0, x1, y1) around ``points (N, 2)`` with a margin, inside the image."""
    lo, hi = points.amin(0), points.amax(0)
    pad = (hi - lo) * _MARGIN + 2
    height, width = int(size[0]), int(size[1])
    x0 = int(max(0, math.floor(float(lo[0] - pad[0]))))
    y0 = int(max(0, math.floor(float(lo[1] - pad[1]))))
    x1 = int(min(width, math.ceil(float(hi[0] + pad[0])) + 1))
    y1 = int(min(height, math.ceil(float(hi[1] + pad[1])) + 1))
    return x0, y0, max(x1, x0 + 2), max(y1, y0 + 2)
