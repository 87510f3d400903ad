"""The clips of a corpus: separate recordings laid end to end, and the files they come from.

A corpus of several clips (``facetorch import a.mp4 b.mp4 …``) is one timeline of frames and
audio in which clip ``i`` holds frames ``[start, end)``; nothing that looks at consecutive
frames (speech analysis, CMN, interpolation to 50 Hz, HMM sequences, the audio-visual lag)
may look across a boundary. This module holds :class:`Clip`, the files of an import (the
videos of a folder, each video's landmarks file, :func:`load_landmarks`), how much a video's
sound may differ in length from its picture (:func:`align_audio`), and the rules by which the
free metadata of clips is joined and cut (:func:`join_meta`, :func:`slice_meta`).

Example:
    >>> clips = [Clip("a", 0, 75), Clip("b", 75, 150)]
    >>> [c.n_frames for c in clips], check_clips(clips, 150)
    ([75, 75], None)
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..errors import CorpusError, FacetorchWarning, InputError, LandmarkError, MediaError
from .audio import SAMPLE_RATE

__all__ = [
    "Clip",
    "VIDEO_SUFFIXES",
    "check_clips",
    "choose_clips",
    "default_clip_name",
    "parse_clips",
    "video_files",
    "landmarks_for",
    "read_npy",
    "load_landmarks",
    "align_audio",
    "same_kind",
    "join_meta",
    "slice_meta",
]

VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".mkv", ".avi", ".mpg", ".mpeg", ".webm", ".wmv", ".flv", ".ts")
"""Endings of the files taken from a folder of videos (a file named on its own may end in anything)."""


@dataclass(frozen=True)
class Clip:
    """One recording of a corpus.

    Attributes:
        name: unique within the corpus (an imported video's stem).
        start, end: its frames ``[start, end)`` in the corpus.
        source: the file it was imported from, if any.
    """

    name: str
    start: int
    end: int
    source: str | None = None

    @property
    def n_frames(self) -> int:
        """Frames in the clip."""
        return self.end - self.start

    def shifted(self, frames: int) -> Clip:
        """The same clip ``frames`` later in a corpus."""
        return Clip(self.name, self.start + frames, self.end + frames, self.source)


def check_clips(clips: Sequence[Clip], n_frames: int) -> str | None:
    """What is wrong with clips meant to tile frames ``[0, n_frames)`` in order, or None."""
    if not clips:
        return "a corpus needs at least one clip"
    names = [c.name for c in clips]
    if not all(isinstance(n, str) and n for n in names):
        return "every clip needs a non-empty name"
    if len(set(names)) != len(names):
        twice = next(n for n in names if names.count(n) > 1)
        return f"two clips are named {twice!r}; clip names must be unique"
    at = 0
    for c in clips:
        if c.start != at or c.end <= c.start:
            return f"clip {c.name!r} spans frames {c.start}:{c.end}; clips must tile the frames in order from {at}"
        at = c.end
    if at != n_frames:
        return f"the clips end at frame {at}, the video has {n_frames}"
    return None


def choose_clips(which: Sequence[int] | slice, n: int) -> list[int]:
    """Clip indices (or a slice of them) checked against ``n`` clips; negative ones count from the end.

    Raises:
        InputError: none chosen, or an index out of range.
    """
    chosen = list(range(n))[which] if isinstance(which, slice) else [int(i) for i in which]
    if not chosen:
        raise InputError(f"no clip chosen of the corpus's {n}")
    bad = [i for i in chosen if not -n <= i < n]
    if bad:
        raise InputError(f"clip {bad[0]} does not exist; the corpus has {n} (0 to {n - 1})")
    return chosen


def default_clip_name(meta: Any) -> str:
    """The name of the one clip of a corpus that records none: its ``meta["source"]``'s stem, else ``"clip"``."""
    source = meta.get("source") if isinstance(meta, dict) else None
    return Path(source).stem if isinstance(source, str) and Path(source).stem else "clip"


def video_files(videos: Sequence[str | os.PathLike]) -> list[Path]:
    """The video files named, a folder standing for its files ending in :data:`VIDEO_SUFFIXES` (sorted).

    Raises:
        MediaError: a path that does not exist, or a folder without videos.
    """
    files: list[Path] = []
    for given in videos:
        path = Path(given)
        if path.is_dir():
            found = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES)
            if not found:
                raise MediaError(f"{path}: a folder without video files (ending in {', '.join(VIDEO_SUFFIXES)})")
            files += found
        elif path.is_file():
            files.append(path)
        else:
            raise MediaError(f"{path}: no such video file")
    if not files:
        raise MediaError("no video given")
    return files


def landmarks_for(video: Path, folder: Path) -> Path:
    """The landmarks of ``video`` in ``folder``: ``<stem>.npy`` (e.g. ``facetorch track``'s), else
    ``<stem>.dlib68.npy`` (``facetorch annotate``'s).

    Raises:
        LandmarkError: neither file exists.
    """
    for name in (f"{video.stem}.npy", f"{video.stem}.dlib68.npy"):
        if (folder / name).is_file():
            return folder / name
    raise LandmarkError(
        f"{video}: no landmarks file for it in {folder} (looked for {video.stem}.npy, {video.stem}.dlib68.npy)"
    )


def join_meta(metas: Sequence[dict[str, Any]], frames: Sequence[int], seconds: Sequence[float]) -> dict[str, Any]:
    """The free metadata of clips laid end to end, the inverse of :func:`slice_meta`.

    A key every clip has is kept when all values are equal; time segments (dicts with ``start``
    and ``end``, or ``[start, end, label]`` triples) are shifted by the clips' start times and
    joined; lists with one entry per frame are joined; nested dicts follow the same rules;
    ``invalid_frames`` is summed; anything else (``source``: the clips name theirs) is dropped.
    """
    offsets = [sum(seconds[:i]) for i in range(len(seconds))]
    return _join(list(metas), list(frames), offsets, top=True)


def _join(values: list[Any], frames: list[int], offsets: list[float], top: bool = False) -> Any:
    if all(isinstance(v, dict) for v in values):
        keys = [k for k in values[0] if all(k in v for v in values) and not (top and k == "source")]
        out = {}
        for k in keys:
            part = [v[k] for v in values]
            if top and k == "invalid_frames" and all(isinstance(p, int) for p in part):
                out[k] = sum(part)
                continue
            joined = _join(part, frames, offsets)
            if joined is not _DROP:
                out[k] = joined
        return out
    if all(_is_segments(v) for v in values):
        return [
            {**s, "start": s["start"] + t, "end": s["end"] + t} for v, t in zip(values, offsets, strict=True) for s in v
        ]
    if all(isinstance(v, list) and v and all(_is_triple(s) for s in v) for v in values):
        return [[a + t, b + t, label] for v, t in zip(values, offsets, strict=True) for a, b, label in v]
    if all(isinstance(v, list) and len(v) == n for v, n in zip(values, frames, strict=True)):
        return [x for v in values for x in v]
    if all(v == values[0] for v in values):
        return values[0]
    return _DROP


_DROP = object()
"""A meta value the clips disagree on, left out of their join."""


def slice_meta(value: Any, t: int, k0: int, k1: int, t0: float, t1: float) -> Any:
    """Cut per-frame lists and time segments in a meta tree (see ``Corpus.slice``)."""
    if isinstance(value, dict):
        return {k: slice_meta(v, t, k0, k1, t0, t1) for k, v in value.items()}
    if _is_segments(value):
        return [
            {**s, "start": max(s["start"], t0) - t0, "end": min(s["end"], t1) - t0}
            for s in value
            if s["end"] > t0 and s["start"] < t1
        ]
    if isinstance(value, list) and value and all(_is_triple(s) for s in value):
        return [[max(a, t0) - t0, min(b, t1) - t0, label] for a, b, label in value if b > t0 and a < t1]
    if isinstance(value, list) and len(value) == t:
        return value[k0:k1]
    return value


def _is_segments(value: Any) -> bool:
    """A non-empty list of segments written as dicts with ``start`` and ``end``."""
    return (
        isinstance(value, list)
        and bool(value)
        and all(isinstance(s, dict) and {"start", "end"} <= s.keys() for s in value)
    )


def _is_triple(s: Any) -> bool:
    """A segment written as ``[start, end, label]``."""
    return (
        isinstance(s, list)
        and len(s) == 3
        and isinstance(s[2], str)
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in s[:2])
    )


def parse_clips(value: Any, where: str) -> list[Clip]:
    """Clips from meta.json's ``clips`` list of ``{name, start, end[, source]}``.

    Raises:
        CorpusError: anything else, naming ``where``.
    """
    try:
        return [
            Clip(str(c["name"]), int(c["start"]), int(c["end"]), None if c.get("source") is None else str(c["source"]))
            for c in value
        ]
    except (TypeError, KeyError, ValueError, AttributeError):
        raise CorpusError(f"{where}: 'clips' must be a list of {{name, start, end}} objects") from None


def read_npy(path: str | os.PathLike, name: str) -> np.ndarray:
    """A numeric .npy array, or a one-line :class:`LandmarkError` saying what the file is instead."""
    try:
        with open(path, "rb") as file:
            try:
                version = np.lib.format.read_magic(file)
                header = (
                    np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                )
                dtype = header(file)[2]
            except ValueError:
                raise LandmarkError(f"{name}: not a .npy array file (another kind of file, or truncated)") from None
        if dtype.hasobject:
            raise LandmarkError(f"{name}: the array holds Python objects, not numbers")
        return np.load(path, allow_pickle=False)
    except LandmarkError:
        raise
    except FileNotFoundError:
        raise LandmarkError(f"{name}: no such landmarks file") from None
    except IsADirectoryError:
        raise LandmarkError(f"{name}: is a folder, not a landmarks file") from None
    except (OSError, ValueError) as e:
        raise LandmarkError(
            f"{name}: unreadable landmarks file, truncated or corrupt ({' '.join(str(e).split())})"
        ) from None


def load_landmarks(landmarks: str | os.PathLike | np.ndarray | torch.Tensor) -> tuple[torch.Tensor, str]:
    """(T, L, 2) float32 landmarks from a tensor, an array or a .npy file, and a name for messages."""
    if isinstance(landmarks, (str, os.PathLike)):
        name = str(landmarks)
        array = read_npy(landmarks, name)
        points = torch.from_numpy(np.asarray(array))
    else:
        name = "landmarks"
        points = torch.as_tensor(landmarks)
    if points.ndim != 3 or points.shape[-1] != 2 or not (points.is_floating_point() or points.dtype.is_signed):
        raise LandmarkError(f"{name} must have shape (T, L, 2) of numbers, got {tuple(points.shape)} {points.dtype}")
    return points.to(torch.float32), name


def align_audio(
    wave: torch.Tensor, offset_s: float, n_frames: int, fps: float, source: Path, tolerance: int | None = None
) -> tuple[torch.Tensor, int]:
    """Cut a 32 kHz waveform to frames [0, n) and return it with n: drop ``offset_s`` seconds
    at the start (or pad silence if negative) and pad less than one frame at the end.

    With ``tolerance`` None, n = T, longer audio is cut and a larger gap refused. Otherwise
    audio ending up to ``tolerance`` frames early drops the frames it does not reach, and
    audio running up to that much longer is cut, each with a warning; more is refused."""
    shift = round(offset_s * SAMPLE_RATE)
    wave = wave[shift:] if shift >= 0 else torch.cat([wave.new_zeros(-shift), wave])
    per_frame = SAMPLE_RATE / fps
    need = round(n_frames * per_frame)
    short = need - wave.shape[0]
    lengths = f"({wave.shape[0] / SAMPLE_RATE:.2f} s of audio for {n_frames / fps:.2f} s of video)"
    if short >= per_frame:
        if tolerance is None or short > tolerance * per_frame:
            also = "" if tolerance is None else f"; up to {tolerance} frames are tolerated"
            raise MediaError(f"{source}: audio ends {short / SAMPLE_RATE:.2f} s before the video {lengths}{also}")
        n = math.floor(wave.shape[0] / per_frame)
        warnings.warn(
            f"{source}: audio ends {short / SAMPLE_RATE:.2f} s before the video {lengths}; "
            f"imported its first {n} frames (dropped {n_frames - n})",
            FacetorchWarning,
            stacklevel=3,
        )
        return wave[: round(n * per_frame)], n
    if tolerance is not None and -short >= per_frame:
        if -short > tolerance * per_frame:
            raise MediaError(
                f"{source}: audio runs {-short / SAMPLE_RATE:.2f} s past the end of the video {lengths}; "
                f"up to {tolerance} frames are tolerated"
            )
        warnings.warn(
            f"{source}: audio runs {-short / SAMPLE_RATE:.2f} s past the end of the video {lengths}; cut to the video",
            FacetorchWarning,
            stacklevel=3,
        )
    return (torch.cat([wave, wave.new_zeros(short)]) if short > 0 else wave[:need]), n_frames


def same_kind(a: Any, b: Any) -> None:
    """Refuse (:class:`CorpusError`) to put two corpora in one if their rate, frame size, layout or regions differ."""
    name = lambda c: c.clips[0].source or c.clips[0].name  # noqa: E731
    (ha, wa), (hb, wb) = a.size, b.size
    if abs(a.fps - b.fps) > 1e-6 * a.fps:
        what = f"differ in frame rate ({a.fps:g} vs {b.fps:g} fps)"
    elif (ha, wa) != (hb, wb):
        what = f"differ in frame size ({wa}x{ha} vs {wb}x{hb})"
    elif (a.layout, a.regions, a.sample_rate) != (b.layout, b.regions, b.sample_rate):
        what = "differ in landmark layout, regions or sample rate"
    else:
        return
    raise CorpusError(f"{name(a)} and {name(b)} {what}; the clips of one corpus must agree")
