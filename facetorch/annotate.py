"""Automatic 68-point landmarks: dlib's face detector and shape predictor, frame by frame.

This is the fully automatic alternative to hand-made keyframes (and the starting point
of :mod:`facetorch.track`'s refinement). Every frame goes through dlib's HOG frontal
face detector; the largest face found is given to the 68-point shape predictor
(Kazemi & Sullivan's regression-tree ensemble, trained on iBUG 300-W), whose points come
in the iBUG / Multi-PIE order of :data:`facetorch.layout.IBUG68` (mouth = 48–67). dlib
reports integer pixel positions with pixel centres at integer coordinates, which is
facetorch's convention, so the points are used as they are. A frame without a face gets
NaN, which :meth:`facetorch.corpus.Corpus.from_video` marks invalid.

dlib is an optional extra: ``pip install 'facetorch[landmarks]'`` installs ``dlib-bin``
(prebuilt dlib wheels) and ``face-recognition-models`` (which carries
``shape_predictor_68_face_landmarks.dat``, so nothing is downloaded at run time). The
predictor file is located with :func:`importlib.util.find_spec`, without importing
``face_recognition_models`` (some versions import ``pkg_resources``, gone from recent
setuptools). Without the extra every entry point raises :class:`MissingExtraError`, a
:class:`~facetorch.errors.FacetorchError` that is also an :class:`ImportError`, with
the one-line install instruction.

The predictor's frame-to-frame jitter is a pixel or two on a 512 px face; the tracker's
``refine`` mode removes most of it.
"""

from __future__ import annotations

import functools
import importlib.util
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from .errors import FacetorchError, InputError
from .video import read_video

__all__ = ["MissingExtraError", "AnnotationReport", "annotate_image", "annotate_frames", "annotate_video", "predictor_path"]

_PREDICTOR = "shape_predictor_68_face_landmarks.dat"
_INSTALL = "pip install 'facetorch[landmarks]'"
_THRESHOLD = -0.5
"""Default detector score threshold (dlib's own default is 0)."""


class MissingExtraError(FacetorchError, ImportError):
    """An optional dependency is not installed; the message says how to install it."""


@dataclass(frozen=True)
class AnnotationReport:
    """What :func:`annotate_video` found: frame count, rate, and the frames without a face."""

    n_frames: int
    fps: float
    missing: tuple[int, ...]

    def __str__(self) -> str:
        first = f" (first: frame {self.missing[0]})" if self.missing else ""
        return f"{self.n_frames} frames at {self.fps:g} fps, {len(self.missing)} without a face{first}"


def predictor_path() -> Path:
    """Where ``face-recognition-models`` keeps the 68-point predictor.

    Raises:
        MissingExtraError: if the package (or its model file) is not installed.
    """
    spec = importlib.util.find_spec("face_recognition_models")
    for folder in (spec.submodule_search_locations or []) if spec else []:
        path = Path(folder) / "models" / _PREDICTOR
        if path.is_file():
            return path
    raise MissingExtraError(f"the 68-point predictor of face-recognition-models is not installed: {_INSTALL}")


@functools.lru_cache(maxsize=1)
def _dlib() -> tuple[Any, Any]:
    """(detector, predictor), loaded once."""
    try:
        import dlib
    except ImportError:
        raise MissingExtraError(f"dlib is not installed: {_INSTALL}") from None
    return dlib.get_frontal_face_detector(), dlib.shape_predictor(os.fspath(predictor_path()))


def annotate_image(image: np.ndarray | torch.Tensor, upsample: int = 1, threshold: float = _THRESHOLD) -> np.ndarray | None:
    """68 landmarks of the largest face in an image, or ``None`` when there is none.

    The face is the largest detection scoring above ``threshold``: the subject of a
    front-on recording is its largest face, and a threshold below dlib's default 0 finds
    harder faces (a grey archival photograph scores about −0.2) while the small, weak
    false positives it lets in lose to the subject on size.

    Args:
        image: (H, W, 3) uint8 RGB.
        upsample: times the detector doubles the image before searching (1 finds faces
            down to ~40 px; 0 is ~4x faster and enough for close-ups).
        threshold: detector score above which a detection counts.

    Returns:
        (68, 2) float32 pixel x, y in the iBUG order, or ``None``.

    Raises:
        InputError: if the image is not (H, W, 3) uint8.
        MissingExtraError: without ``facetorch[landmarks]``.
    """
    array = image.numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    if array.dtype != np.uint8 or array.ndim != 3 or array.shape[2] != 3:
        raise InputError(f"image must be (H, W, 3) uint8 RGB, got {array.shape} {array.dtype}")
    detector, predictor = _dlib()
    array = np.ascontiguousarray(array)
    faces, scores, _ = detector.run(array, upsample, threshold)
    if len(faces) == 0:
        return None
    face = max(faces, key=lambda r: r.area())
    shape = predictor(array, face)
    return np.array([[p.x, p.y] for p in shape.parts()], dtype=np.float32)


def annotate_frames(frames: torch.Tensor, upsample: int = 1, threshold: float = _THRESHOLD, progress: bool = False) -> torch.Tensor:
    """:func:`annotate_image` of every frame: (T, H, W, 3) uint8 → (T, 68, 2) float32, NaN where no face."""
    out = torch.full((frames.shape[0], 68, 2), float("nan"))
    for t in tqdm(range(frames.shape[0]), desc="annotate", disable=not progress):
        points = annotate_image(frames[t], upsample, threshold)
        if points is not None:
            out[t] = torch.from_numpy(points)
    return out


def annotate_video(
    path: str | os.PathLike, upsample: int = 1, threshold: float = _THRESHOLD, progress: bool = False
) -> tuple[torch.Tensor, AnnotationReport]:
    """Landmarks of every frame of a video, read at a constant rate (as :func:`~facetorch.video.read_video`).

    The frames are those :meth:`facetorch.corpus.Corpus.from_video` makes of the file,
    so the result can be imported with it as it is.

    Args:
        path: video file.
        upsample, threshold: see :func:`annotate_image`.
        progress: tqdm bars over decoding and annotation.

    Returns:
        ``(landmarks, report)``: (T, 68, 2) float32 (NaN rows where no face was found)
        and an :class:`AnnotationReport`.

    Raises:
        MissingExtraError: without ``facetorch[landmarks]`` (checked before decoding).
        MediaError: if the video cannot be read.
    """
    _dlib()
    frames, fps, _ = read_video(path, progress=progress)
    landmarks = annotate_frames(frames, upsample, threshold, progress)
    missing = (~torch.isfinite(landmarks).flatten(1).all(1)).nonzero().squeeze(1)
    return landmarks, AnnotationReport(int(frames.shape[0]), float(fps), tuple(missing.tolist()))
