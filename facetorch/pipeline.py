"""The product chain as plain functions: speech → mouth → face → frames → video.

:func:`animate` runs a trained :class:`~facetorch.model.TalkingHead` on a (N,) 32 kHz waveform:
the mouth trajectory (:meth:`TalkingHead.animate`), the face parameters that carry it
(:func:`~facetorch.animation.parent.fit_parent`) and the face landmarks (T, 68, 2) of the frames:
at the mean pose over one still training frame (``background="still"``, the only one of files
older than version 6), or (``"video"``, the default with plates) on stretches of the training
video (:meth:`~facetorch.animation.plates.Plates.sequence`): the mouth fitted into each plate's
own face (the fit's ``base``, :meth:`~facetorch.animation.plates.Plates.faces`), the mouth's points
the generated ones, at the plate's pose (:func:`~facetorch.animation.plates.on_plates`), the colour
matched along the outline and the plate's detail kept away from the mouth (``blend="seam"``,
:func:`~facetorch.animation.plates.mouth_agreement`). ``Animation.mouth_landmarks`` (T, 20, 2) are
points 48–67. :func:`render_animation` streams (t, H, W, 3) uint8 chunks; :func:`animate_file` is
the whole job on paths (video and an ``.npz`` out, each atomic), a picklable top-level function.

Example:
    >>> from facetorch.model import TalkingHead
    >>> from facetorch.synthetic import make_corpus
    >>> corpus = make_corpus(seconds=4.0, size=64, speaker=0, seed=0)
    >>> head = TalkingHead.fit(corpus, states=4, seed=0, n_iter=5)
    >>> anim = animate(head, corpus.audio[:32000])
    >>> anim.face_landmarks.shape, anim.mouth_landmarks.shape, anim.face_c.shape[0]
    (torch.Size([25, 68, 2]), torch.Size([25, 20, 2]), 25)
    >>> next(render_animation(head, anim, chunk=8)).shape
    torch.Size([8, 64, 64, 3])
"""

from __future__ import annotations

import functools
import os
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from .animation.parent import ParentFit, fit_parent
from .animation.plates import mouth_agreement, on_plates
from .animation.region import LeafRegion
from .animation.render import render_chunks
from .errors import InputError
from .io.audio import stream_audio
from .io.files import atomic_file
from .io.video import write_video
from .model import TRELLIS, MouthAnimation, TalkingHead

__all__ = [
    "Animation",
    "animate",
    "render_animation",
    "animate_file",
    "load_model",
    "background_for",
    "NPZ_KEYS",
    "DETAIL_SIGMA",
]

Background = Literal["still", "video"]

DETAIL_SIGMA = 4.0
"""σ (px) of the plate's detail layer kept over the face with the ``"video"`` background."""

NPZ_KEYS = ("face_landmarks", "mouth_landmarks", "mouth_c", "face_c")
"""Arrays of the ``.npz`` that :func:`animate_file` writes, one row per video frame."""


@dataclass
class Animation:
    """A whole-face animation from speech, at the video rate.

    Attributes:
        mouth: the mouth trajectory (:class:`~facetorch.model.MouthAnimation`; 50 Hz detail too).
        face: the face parameters (c (T, k), b_hue (T, K_hue), b_sat (T, K_sat)).
        face_landmarks: (T, 68, 2) pixel x, y where the face of ``face.c`` is rendered: at the
            face's mean pose (``"still"``) or on each frame's plate (``"video"``).
        mouth_landmarks: (T, 20, 2) the mouth points of ``face_landmarks`` (see the module notes).
        fps: video frame rate.
        background: ``"still"`` or ``"video"``.
        plate_index: (T,) long, each frame's plate (``"video"``), else None.
        pose: ((T, 2, 2), (T, 2)) the face's pose on its plate (:func:`facetorch.animation.plates.on_plates`), or None.
    """

    mouth: MouthAnimation
    face: ParentFit
    face_landmarks: torch.Tensor
    mouth_landmarks: torch.Tensor
    fps: float
    background: Background = "still"
    plate_index: torch.Tensor | None = None
    pose: tuple[torch.Tensor, torch.Tensor] | None = None

    @property
    def n_frames(self) -> int:
        """Video frames T."""
        return int(self.face.c.shape[0])

    @property
    def mouth_c(self) -> torch.Tensor:
        """(T, k_mouth) mouth appearance parameters at the video rate."""
        return self.mouth.mouth_c

    @property
    def face_c(self) -> torch.Tensor:
        """(T, k_face) face appearance parameters."""
        return self.face.c

    @property
    def face_hue(self) -> torch.Tensor:
        """(T, K_hue) face hue weights."""
        return self.face.b_hue

    @property
    def face_sat(self) -> torch.Tensor:
        """(T, K_sat) face saturation weights."""
        return self.face.b_sat


def background_for(head: TalkingHead, background: Background | None) -> Background:
    """The background an animation uses: ``"video"`` when the model has plates and none is asked for.

    Raises:
        InputError: ``"video"`` asked of a model without plates, or an unknown name.
    """
    if background not in (None, "still", "video"):
        raise InputError(f"background must be 'still' or 'video', got {background!r}")
    if background == "video" and head.plates is None:
        raise InputError(
            "the model has no background plates (a file older than format version 6, or trained "
            "with plate_frames=0): use the still background"
        )
    return background or ("still" if head.plates is None else "video")


def animate(
    head: TalkingHead,
    wave: torch.Tensor | Iterable[torch.Tensor],
    trellis: Literal["paper", "dp"] = TRELLIS,
    parent: Literal["approximation", "simplex", "gradient"] = "approximation",
    background: Background | None = None,
    **parent_options: Any,
) -> Animation:
    """Animate the whole face from speech.

    Args:
        head: a trained talking head.
        wave: (N,) mono waveform at 32 kHz (:func:`facetorch.io.audio.load_audio`), or its
            consecutive pieces (:func:`facetorch.io.audio.stream_audio`), read once.
        trellis: ``"paper"`` or ``"dp"`` (:meth:`TalkingHead.animate`).
        parent: how the face is driven by the mouth (:func:`facetorch.animation.parent.fit_parent`).
        background: ``"still"``, ``"video"`` or None (:func:`background_for`; see the module notes).
        parent_options: passed to that method (e.g. ``max_iter``, ``prior``).

    Returns:
        :class:`Animation` of T = round(N / 32000 · fps) frames.

    Raises:
        InputError: audio shorter than a frame or not finite, an unknown method or option,
            ``"video"`` for a model without plates.
    """
    background = background_for(head, background)
    mouth = head.animate(wave, trellis=trellis)
    root = head.hierarchy.root
    mouth_points = root.positions(head.mouth.indices)
    leaf = (mouth.mouth_c, mouth.mouth_hue, mouth.mouth_sat)
    if background == "still":
        face = fit_parent(parent, head.hierarchy, *leaf, **parent_options)
        face_landmarks = root.place(root.appearance.decode_shape(face.c.detach()))
        return Animation(mouth, face, face_landmarks, face_landmarks[:, mouth_points], head.fps)
    index = head.plates.sequence(mouth.mouth_c.shape[0])
    base = ParentFit(*(x[index] for x in head.plates.faces(root)))
    face = fit_parent(parent, head.hierarchy, *leaf, base=base, **parent_options)
    shape = root.appearance.decode_shape(face.c.detach())
    # the mouth's points are the mouth the speech generated, placed in the face's frame
    region = LeafRegion(root, head.mouth)
    shape[:, region.positions] = region.place_shape(mouth.mouth_shape.to(shape.dtype))
    face_landmarks, rotation, translation = on_plates(root, shape, head.plates.landmarks[index])
    return Animation(
        mouth,
        face,
        face_landmarks,
        face_landmarks[:, mouth_points],
        head.fps,
        "video",
        index,
        (rotation, translation),
    )


def render_animation(
    head: TalkingHead, anim: Animation, chunk: int = 32, progress: bool = False, workers: int = 1
) -> Iterator[torch.Tensor]:
    """Frames of an animation over its background (the model's still frame or plates), a chunk at a time.

    Args:
        head, anim: the model and its animation.
        chunk: frames per chunk.
        progress: a tqdm bar.
        workers: threads rendering chunks at the same time (:func:`facetorch.animation.render.render_chunks`).

    Yields:
        (t, H, W, 3) uint8 RGB, t ≤ ``chunk``; ready for :func:`facetorch.io.video.write_video`.
    """
    if anim.background == "video":
        if head.plates is None or anim.plate_index is None or anim.pose is None:
            raise InputError("a video-background animation needs the model's plates and the animation's plate index")
        return render_chunks(
            head.hierarchy,
            anim.face.c,
            anim.face.b_hue,
            anim.face.b_sat,
            head.plates.frames,
            *anim.pose,
            chunk=chunk,
            progress=progress,
            workers=workers,
            background_index=anim.plate_index,
            blend="seam",
            detail=DETAIL_SIGMA,
            landmarks=anim.face_landmarks,
            lower_detail=mouth_agreement(anim.face_landmarks, head.plates.landmarks[anim.plate_index]),
        )
    return render_chunks(
        head.hierarchy,
        anim.face.c,
        anim.face.b_hue,
        anim.face.b_sat,
        head.background,
        chunk=chunk,
        progress=progress,
        workers=workers,
    )


@functools.lru_cache(maxsize=2)
def _cached_model(path: str, mtime_ns: int, size: int) -> TalkingHead:
    """A model file read once per worker process (keyed by path, modification time and size)."""
    return TalkingHead.load(path)


def load_model(path: str | os.PathLike) -> TalkingHead:
    """:meth:`TalkingHead.load`, read once per process (cached by path, modification time and size)."""
    path = Path(path).resolve()
    try:
        stat = path.stat()
    except OSError:
        return TalkingHead.load(path)  # raises the one-line ModelFileError
    return _cached_model(str(path), stat.st_mtime_ns, stat.st_size)


def animate_file(
    model_path: str | os.PathLike,
    audio_path: str | os.PathLike,
    out_mp4: str | os.PathLike,
    out_npz: str | os.PathLike | None = None,
    trellis: Literal["paper", "dp"] = TRELLIS,
    parent: Literal["approximation", "simplex", "gradient"] = "approximation",
    progress: bool = False,
    background: Background | None = None,
) -> dict[str, Any]:
    """One file's job: animate an audio file with a model file, write the video (and parameters).

    The audio is streamed from the file twice — for the speech analysis, then into the
    video — so an hour of it is never held whole (:func:`facetorch.io.audio.stream_audio`).
    The video (H.264 + AAC, the model's fps, streamed a chunk at a time) and the ``.npz``
    (:data:`NPZ_KEYS`, float32) are each written to a temporary file and renamed when
    complete, so an output that exists is whole; the ``.npz`` is written first, the video
    last. A model file is read once per process (cached by path and modification time).

    Args:
        model_path: a model from :meth:`TalkingHead.save`.
        audio_path: WAV/FLAC of any rate and width, or any media file with an audio track.
        out_mp4: the video to write.
        out_npz: the parameters to write, or None.
        trellis, parent, background: as :func:`animate`.
        progress: tqdm bars for the rendering.

    Returns:
        a JSON-able summary: paths, ``frames``, ``audio_seconds`` (the video's length: the
        audio's to the nearest frame), ``seconds`` (wall time) and ``realtime_factor``
        (audio seconds per wall second).

    Raises:
        ModelFileError, MediaError, InputError: one-line messages naming the file.
    """
    start = time.perf_counter()
    head = load_model(model_path)
    with torch.no_grad():  # gradient fitting re-enables autograd for its own search
        anim = animate(head, stream_audio(audio_path), trellis=trellis, parent=parent, background=background)
    if out_npz is not None:
        arrays = {
            "face_landmarks": anim.face_landmarks,
            "mouth_landmarks": anim.mouth_landmarks,
            "mouth_c": anim.mouth_c,
            "face_c": anim.face_c,
        }
        with atomic_file(out_npz) as tmp, open(tmp, "wb") as f:
            np.savez(f, **{k: v.detach().to(torch.float32).numpy() for k, v in arrays.items()})
    # as many rendering threads as torch threads, while x264 (on one thread, the least CPU a
    # frame) encodes on the encoder's thread
    chunks = render_animation(head, anim, progress=progress, workers=torch.get_num_threads())
    frames = write_video(out_mp4, chunks, stream_audio(audio_path), fps=anim.fps, preset="ultrafast", threads=1)
    seconds = time.perf_counter() - start
    audio_seconds = anim.n_frames / anim.fps
    return {
        "audio": str(audio_path),
        "video": str(out_mp4),
        "params": None if out_npz is None else str(out_npz),
        "frames": frames,
        "fps": anim.fps,
        "background": anim.background,
        "audio_seconds": audio_seconds,
        "seconds": seconds,
        "realtime_factor": audio_seconds / seconds,
    }
