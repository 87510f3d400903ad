"""A training corpus: colour video frames, mono 32 kHz audio and per-frame landmarks, in clips.

On disk a corpus is a folder: ``video.mp4`` (lossless RGB H.264, or ``frames/000000.png`` …,
read only), ``audio.wav`` (any rate and channels: mixed down and resampled on load),
``landmarks.npy`` ((T, L, 2) pixel x, y; NaN where no face was found) and ``meta.json`` (format
version, fps, layout, regions, sample rate, frame count, invalid frames, clips, and the corpus's
own metadata: a synthetic corpus's ground truth). A corpus holds one or more **clips**, separate
recordings laid end to end (:class:`~facetorch.io.clips.Clip`: a name and a frame range); a
version 1 folder (no ``format_version``) holds one; ``load_corpus(dir, clips=…)`` reads some
(:func:`clip_names` lists them). ``load_corpus(save_corpus(c))`` gives back exactly ``c``; saving goes
through a temporary folder renamed into place, replaces an existing corpus and refuses any other
non-empty folder. Frame k covers [k / fps, (k + 1) / fps); its audio starts at sample round(k / fps · 32000).

Example:
    >>> import torch
    >>> c = Corpus(frames=torch.zeros(50, 8, 8, 3, dtype=torch.uint8), fps=25.0,
    ...            audio=torch.zeros(64_000), landmarks=torch.zeros(50, 68, 2),
    ...            valid=torch.ones(50, dtype=torch.bool)).validate()
    >>> two = Corpus.concatenate([c, c.slice(0.5, 1.5)])
    >>> [(clip.start, clip.end) for clip in two.clips], two.select_clips([1]).n_frames
    ([(0, 50), (50, 75)], 25)
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

from ..errors import CorpusError, InputError, LandmarkError, MediaError
from .audio import SAMPLE_RATE, load_audio, read_audio_channels, resample_to, save_wav, to_mono
from .clips import (
    Clip,
    align_audio,
    check_clips,
    choose_clips,
    default_clip_name,
    join_meta,
    landmarks_for,
    load_landmarks,
    parse_clips,
    same_kind,
    slice_meta,
    video_files,
)
from .files import replace_dir
from .layout import IBUG68, get_layout
from .video import decode_video, frame_rate_plan, read_image_folder, read_video, write_video

__all__ = [
    "Corpus",
    "Clip",
    "SAMPLE_RATE",
    "CORPUS_FORMAT_VERSION",
    "READABLE_CORPUS_VERSIONS",
    "LENGTH_TOLERANCE",
    "load_corpus",
    "clip_names",
    "save_corpus",
]

CORPUS_FORMAT_VERSION = 2
"""Version of the corpus folder layout ``save_corpus`` writes: 2 records the clips in meta.json;
version 1 (no ``format_version`` key) held one recording and loads as one clip."""

READABLE_CORPUS_VERSIONS = (1, 2)
"""Corpus folder versions ``load_corpus`` reads."""

LENGTH_TOLERANCE = 3
"""Video frames by which a video's sound may end before or after its picture and still be
imported, at the common length (with a :class:`~facetorch.errors.FacetorchWarning`)."""

_RESERVED = ("format_version", "fps", "layout", "regions", "sample_rate", "n_frames", "invalid_indices", "clips")
"""meta.json keys written by ``save_corpus``; the rest of meta.json is ``Corpus.meta``."""


@dataclass
class Corpus:
    """One speaker's recordings: one or more clips laid end to end.

    Attributes:
        frames: (T, H, W, 3) uint8 RGB video frames.
        fps: video frame rate (frames per second).
        audio: (N,) float32 mono waveform at ``sample_rate``, in [-1, 1].
        landmarks: (T, L, 2) float32 pixel coordinates (x, y); pixel centres are integers.
        valid: (T,) bool, False where a frame's landmarks are unusable (NaN / missing).
        layout: landmark layout name (``"ibug68"``).
        regions: node name → landmark indices used to build that node.
        meta: free JSON-able metadata (for synthetic corpora: the ground truth).
        sample_rate: audio rate, always ``SAMPLE_RATE`` after loading.
        clips: the recordings, tiling the frames in order (default: one clip of them all,
            named after ``meta["source"]``'s stem, else ``"clip"``); clip i's audio is
            :meth:`clip_audio`.
    """

    frames: torch.Tensor
    fps: float
    audio: torch.Tensor
    landmarks: torch.Tensor
    valid: torch.Tensor
    layout: str = IBUG68.name
    regions: dict[str, list[int]] = field(default_factory=lambda: {k: list(v) for k, v in IBUG68.regions.items()})
    meta: dict[str, Any] = field(default_factory=dict)
    sample_rate: int = SAMPLE_RATE
    clips: list[Clip] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.clips and isinstance(self.frames, torch.Tensor) and self.frames.ndim:
            source = self.meta.get("source") if isinstance(self.meta, dict) else None
            source = source if isinstance(source, str) else None
            self.clips = [Clip(default_clip_name(self.meta), 0, self.n_frames, source)]

    @property
    def n_frames(self) -> int:
        """Number of video frames T."""
        return int(self.frames.shape[0])

    @property
    def size(self) -> tuple[int, int]:
        """Frame size (H, W)."""
        return int(self.frames.shape[1]), int(self.frames.shape[2])

    @property
    def duration(self) -> float:
        """Video duration in seconds."""
        return self.n_frames / self.fps

    def validate(self, source: str | os.PathLike | None = None) -> Corpus:
        """Check that the parts fit together; return ``self``.

        Checks dtypes and shapes, that the layout is known and has L points, that region
        indices lie in [0, L), that valid frames have finite landmarks, that the audio is
        finite, at ``SAMPLE_RATE``, and as long as the video to within one frame.

        Args:
            source: what to name in the message (a folder or file), if anything.

        Raises:
            CorpusError: one line naming ``source`` and the first problem found.
        """
        where = f"{source}: " if source is not None else "corpus: "

        def fail(message: str) -> None:
            raise CorpusError(where + message)

        f, a, lm, v = self.frames, self.audio, self.landmarks, self.valid
        if f.dtype != torch.uint8 or f.ndim != 4 or f.shape[-1] != 3 or f.shape[0] == 0:
            fail(f"frames must be a non-empty (T, H, W, 3) uint8 tensor, got {tuple(f.shape)} {f.dtype}")
        t = self.n_frames
        if not (math.isfinite(self.fps) and self.fps > 0):
            fail(f"fps must be positive, got {self.fps}")
        try:
            layout = get_layout(self.layout)
        except KeyError as e:
            fail(str(e.args[0]))
        if lm.dtype != torch.float32 or lm.ndim != 3 or lm.shape[-1] != 2:
            fail(f"landmarks must be a (T, L, 2) float32 tensor, got {tuple(lm.shape)} {lm.dtype}")
        if lm.shape[0] != t:
            fail(f"landmarks have {lm.shape[0]} frames, the video has {t}")
        if lm.shape[1] != layout.n_points:
            fail(f"landmarks have {lm.shape[1]} points per frame, layout {layout.name} has {layout.n_points}")
        if v.dtype != torch.bool or tuple(v.shape) != (t,):
            fail(f"valid must be a ({t},) bool tensor, got {tuple(v.shape)} {v.dtype}")
        bad = v & ~torch.isfinite(lm).flatten(1).all(1)
        if bool(bad.any()):
            fail(
                f"{int(bad.sum())} frames marked valid have NaN or infinite landmarks (first: {int(bad.nonzero()[0])})"
            )
        for name, idx in self.regions.items():
            if not idx or min(idx) < 0 or max(idx) >= layout.n_points:
                fail(f"region {name!r} must hold point indices in [0, {layout.n_points})")
        if self.sample_rate != SAMPLE_RATE:
            fail(f"audio must be at {SAMPLE_RATE} Hz, got {self.sample_rate}")
        if a.dtype != torch.float32 or a.ndim != 1:
            fail(f"audio must be a (N,) float32 tensor, got {tuple(a.shape)} {a.dtype}")
        if not bool(torch.isfinite(a).all()):
            fail("audio holds NaN or infinite samples")
        expected = t / self.fps * self.sample_rate
        if abs(a.shape[0] - expected) > self.sample_rate / self.fps:
            fail(f"audio has {a.shape[0]} samples, {t} frames at {self.fps} fps need {round(expected)}")
        problem = check_clips(self.clips, t)
        if problem:
            fail(problem)
        return self

    def sample_at(self, frame: int) -> int:
        """The first audio sample of a frame: round(frame / fps · sample_rate)."""
        return round(frame / self.fps * self.sample_rate)

    def clip_audio(self, i: int) -> torch.Tensor:
        """(n,) the audio of clip ``i``: samples ``sample_at(start)`` to ``sample_at(end)`` (the last
        clip's to the end of the audio)."""
        clip = self.clips[i]
        end = None if clip is self.clips[-1] else self.sample_at(clip.end)
        return self.audio[self.sample_at(clip.start) : end]

    def select_clips(self, which: Sequence[int] | slice) -> Corpus:
        """The corpus of some clips (indices into :attr:`clips`, or a slice of them), in that order.

        Raises:
            InputError: no clip chosen, or an index out of range.
        """
        return self._select(choose_clips(which, len(self.clips)))

    def _select(self, chosen: list[int], frames: torch.Tensor | None = None) -> Corpus:
        """:meth:`select_clips` of checked indices; ``frames``, if given: theirs, already laid end to end."""
        once = frames is None and len(chosen) == 1  # a lone clip is copied here, the others in the join
        parts = [self._frames(self.clips[i].start, self.clips[i].end, copy=once) for i in chosen]
        return Corpus._join(parts, consume=True, frames=frames)

    def slice(self, start_s: float, end_s: float) -> Corpus:
        """The part of the corpus between two times, in seconds, rounded to whole frames.

        Frames, landmarks and the validity mask are cut at frames ⌊start_s · fps + ½⌋ and
        ⌊end_s · fps + ½⌋, the audio at the matching samples. In ``meta``, lists of time
        segments in seconds (dicts with ``start`` and ``end``, or ``[start, end, label]``
        triples, as phone segments are) keep those that overlap the range, clipped to it and
        shifted so that the slice starts at 0; other lists with one entry per frame are cut
        like the frames; ``meta["invalid_frames"]`` is recounted and ``meta["slice"]``
        records the range taken, in seconds of the original corpus. The clips that overlap
        the range are kept, cut to it.

        Raises:
            InputError: if the range holds no frame.
        """
        t = self.n_frames
        k0, k1 = (min(max(math.floor(s * self.fps + 0.5), 0), t) for s in (start_s, end_s))
        if k1 <= k0:
            raise InputError(f"range {start_s}:{end_s} s holds no frame of a {self.duration:.2f} s corpus")
        return self._frames(k0, k1)

    def _frames(self, k0: int, k1: int, copy: bool = True) -> Corpus:
        """Frames ``[k0, k1)`` (0 ≤ k0 < k1 ≤ T) as a corpus of their own (see :meth:`slice`),
        sharing this corpus's tensors unless ``copy``."""
        own = (lambda t: t.clone()) if copy else (lambda t: t)  # noqa: E731
        s0, s1 = self.sample_at(k0), self.sample_at(k1)
        t0, t1 = k0 / self.fps, k1 / self.fps
        meta = slice_meta(self.meta, self.n_frames, k0, k1, t0, t1)
        valid = own(self.valid[k0:k1])
        if "invalid_frames" in meta:
            meta["invalid_frames"] = int((~valid).sum())
        origin = self.meta.get("slice", [0.0])[0]  # a slice of a slice counts from the original
        meta["slice"] = [origin + t0, origin + t1]
        clips = [
            Clip(c.name, max(c.start, k0) - k0, min(c.end, k1) - k0, c.source)
            for c in self.clips
            if c.end > k0 and c.start < k1
        ]
        return replace(
            self,
            frames=own(self.frames[k0:k1]),
            audio=own(self.audio[s0:s1]),
            landmarks=own(self.landmarks[k0:k1]),
            valid=valid,
            meta=meta,
            clips=clips,
        )

    @classmethod
    def concatenate(cls, corpora: Sequence[Corpus]) -> Corpus:
        """Corpora of one speaker laid end to end, each clip staying a clip of its own.

        Frame rate, frame size, layout and regions must agree. Each part's audio fills its
        span of the joined timeline (cut or padded by the rounding of its last sample); a
        clip name met again gets ``#2``, ``#3`` … appended; ``meta`` is joined by
        :func:`~facetorch.io.clips.join_meta`.

        Raises:
            CorpusError: no corpus, or two that differ in rate, size, layout or regions (the
                message names both clips).
        """
        return cls._join(list(corpora))

    @classmethod
    def _join(cls, parts: list[Corpus], consume: bool = False, frames: torch.Tensor | None = None) -> Corpus:
        """:meth:`concatenate`; with ``consume``, each part's frames are let go once copied
        (``parts`` is emptied), so joining takes about the memory of the result; ``frames``,
        if given, are the parts' frames already joined (not copied again)."""
        if not parts:
            raise CorpusError("no corpus to concatenate")
        first = parts[0]
        for part in parts[1:]:
            same_kind(first, part)
        if len(parts) == 1:
            return first if frames is None else replace(first, frames=frames)
        counts = [p.n_frames for p in parts]
        starts = [sum(counts[:i]) for i in range(len(parts) + 1)]
        clips: list[Clip] = []
        taken: set[str] = set()
        for part, start in zip(parts, starts[:-1], strict=True):
            for clip in part.clips:
                name, k = clip.name, 1
                while name in taken:
                    k += 1
                    name = f"{clip.name}#{k}"
                taken.add(name)
                clips.append(Clip(name, clip.start + start, clip.end + start, clip.source))
        fps, sr, (h, w), layout, regions = first.fps, first.sample_rate, first.size, first.layout, first.regions
        del first  # with consume, each part's frames go once they are copied
        sample = [round(k / fps * sr) for k in starts]
        meta = join_meta([p.meta for p in parts], counts, [n / fps for n in counts])
        joined = frames is not None
        frames = frames if joined else torch.empty(starts[-1], h, w, 3, dtype=torch.uint8)
        audio = torch.zeros(sample[-1], dtype=torch.float32)
        landmarks, valid = [], []
        for i in range(len(counts)):
            part = parts[0] if consume else parts[i]
            if not joined:
                frames[starts[i] : starts[i + 1]] = part.frames
            n = min(sample[i + 1] - sample[i], part.audio.shape[0])
            audio[sample[i] : sample[i] + n] = part.audio[:n]
            landmarks.append(part.landmarks)
            valid.append(part.valid)
            if consume:
                parts.pop(0)
        return cls(
            frames=frames,
            fps=fps,
            audio=audio,
            landmarks=torch.cat(landmarks),
            valid=torch.cat(valid),
            layout=layout,
            regions=regions,
            meta=meta,
            sample_rate=sr,
            clips=clips,
        ).validate()

    @classmethod
    def from_video(
        cls,
        video_path: str | os.PathLike,
        landmarks: str | os.PathLike | np.ndarray | torch.Tensor,
        layout: str = IBUG68.name,
        *,
        progress: bool = False,
    ) -> Corpus:
        """Build a corpus from a video file with sound and its per-frame landmarks.

        Frames are read at a constant rate (a variable-rate file is resampled by its timestamps,
        see ``facetorch.io.video``; landmarks made on its decoded frames are carried along by the
        same index map). The audio track is mixed to mono, resampled to 32 kHz, aligned to the
        first frame's time, and cut to the video's length; a track shorter than the video by
        less than one frame is padded with silence. A track that ends up to
        :data:`LENGTH_TOLERANCE` frames before or after the picture is taken at the common length
        (the last frames dropped, or the sound cut), with a :class:`~facetorch.errors.FacetorchWarning`
        saying so. Frames whose landmarks hold NaN are marked invalid and counted in
        ``meta["invalid_frames"]``. The corpus is one clip named after the video's stem.

        Args:
            video_path: a video file with an audio track.
            landmarks: (T, L, 2) pixel x, y, or the path of a ``.npy`` holding them.
            layout: landmark layout name; L must be its number of points.
            progress: show a tqdm bar while decoding.

        Raises:
            MediaError: the video is missing, corrupt, has no audio, or its audio ends more
                than :data:`LENGTH_TOLERANCE` frames before or after the video.
            LandmarkError: landmarks unreadable, of the wrong shape, or with a frame or
                point count that does not match (the message gives both counts).
        """
        video_path = Path(video_path)
        if not video_path.is_file():
            raise MediaError(f"{video_path}: no such video file")
        points, name = load_landmarks(landmarks)
        try:
            lay = get_layout(layout)
        except KeyError as e:
            raise LandmarkError(str(e.args[0])) from None
        if points.shape[1] != lay.n_points:
            raise LandmarkError(f"{name} has {points.shape[1]} points per frame, layout {lay.name} has {lay.n_points}")
        frames, times, nominal = decode_video(video_path, progress=progress)
        index, times, fps = frame_rate_plan(times, nominal)
        decoded = frames.shape[0]
        if index is not None:
            frames = frames[index]
            if points.shape[0] == decoded:  # landmarks made on the decoded (variable-rate) frames
                points = points[index]
        if points.shape[0] != frames.shape[0]:
            also = f" ({decoded} decoded, resampled to a constant {fps:g} fps)" if index is not None else ""
            raise LandmarkError(f"{name} has {points.shape[0]} frames, video {video_path} has {frames.shape[0]}{also}")
        channels, sr, start = read_audio_channels(video_path)
        wave = resample_to(to_mono(torch.from_numpy(channels)), sr, SAMPLE_RATE).to(torch.float32)
        wave, n = align_audio(wave, float(times[0]) - start, frames.shape[0], fps, video_path, LENGTH_TOLERANCE)
        if n < frames.shape[0]:
            frames, points = frames[:n], points[:n]
        valid = torch.isfinite(points).flatten(1).all(1)
        meta = {"source": str(video_path), "invalid_frames": int((~valid).sum())}
        if index is not None:
            meta["resampled_from_frames"] = decoded
        return cls(
            frames=frames,
            fps=fps,
            audio=wave,
            landmarks=points,
            valid=valid,
            layout=lay.name,
            regions={k: list(v) for k, v in lay.regions.items()},
            meta=meta,
        ).validate(video_path)

    @classmethod
    def from_videos(
        cls,
        videos: Sequence[str | os.PathLike],
        landmarks: str | os.PathLike | Sequence[str | os.PathLike | np.ndarray | torch.Tensor],
        layout: str = IBUG68.name,
        *,
        progress: bool = False,
    ) -> Corpus:
        """A corpus of several videos of one speaker, one clip each (:meth:`from_video`), in order.

        Args:
            videos: video files with sound; a folder stands for its videos, sorted by name
                (:func:`~facetorch.io.clips.video_files`).
            landmarks: a folder holding ``<stem>.npy`` or ``<stem>.dlib68.npy`` for every video
                (:func:`~facetorch.io.clips.landmarks_for`), or one landmarks file or array per video.
            layout, progress: as in :meth:`from_video`.

        Raises:
            MediaError, LandmarkError: as :meth:`from_video`, naming the video or landmarks file.
            CorpusError: videos of different frame rates or sizes (naming both).
        """
        files = video_files(videos)
        if isinstance(landmarks, (str, os.PathLike)) and Path(landmarks).is_dir():
            marks: list = [landmarks_for(f, Path(landmarks)) for f in files]
        elif isinstance(landmarks, (str, os.PathLike)) and len(files) == 1:
            marks = [landmarks]
        elif isinstance(landmarks, (str, os.PathLike)):
            raise LandmarkError(f"{landmarks}: {len(files)} videos need a folder of landmarks files, one per video")
        else:
            marks = list(landmarks)
            if len(marks) != len(files):
                raise LandmarkError(f"{len(files)} videos but {len(marks)} landmarks")
        parts: list[Corpus] = []
        bar = tqdm(zip(files, marks, strict=True), total=len(files), desc="import", unit="clip", disable=not progress)
        for file, mark in bar:
            part = cls.from_video(file, mark, layout)
            if parts:
                same_kind(parts[0], part)
            parts.append(part)
        return cls._join(parts, consume=True)


def save_corpus(corpus: Corpus, directory: str | os.PathLike, *, progress: bool = False) -> Path:
    """Write a corpus folder atomically (see the module docs); return its path.

    Raises:
        CorpusError: the corpus is inconsistent, its meta is not JSON-able or uses a
            reserved key, or ``directory`` exists and is not a corpus folder.
        MediaError: the folder cannot be written (nothing is left behind).
    """
    directory = Path(directory)
    corpus.validate()
    clash = sorted(set(corpus.meta) & set(_RESERVED))
    if clash:
        raise CorpusError(f"corpus meta uses reserved key(s) {clash}; they are written by save_corpus")
    meta = {
        "format_version": CORPUS_FORMAT_VERSION,
        "fps": corpus.fps,
        "layout": corpus.layout,
        "regions": corpus.regions,
        "sample_rate": corpus.sample_rate,
        "n_frames": corpus.n_frames,
        "invalid_indices": (~corpus.valid).nonzero().flatten().tolist(),
        "clips": [{k: v for k, v in asdict(c).items() if v is not None} for c in corpus.clips],
        **corpus.meta,
    }
    try:
        text = json.dumps(meta, indent=1)
    except (TypeError, ValueError) as e:
        raise CorpusError(f"corpus meta is not JSON-able: {e}") from None
    if directory.exists() and not (
        directory.is_dir() and (not any(directory.iterdir()) or (directory / "meta.json").is_file())
    ):
        raise CorpusError(f"{directory} exists and is not a corpus folder; refusing to replace it")
    try:
        tmp = Path(tempfile.mkdtemp(dir=directory.parent, prefix=f".{directory.name}.", suffix=".part"))
    except OSError as e:
        raise MediaError(f"cannot write {directory}: {e.strerror or e}") from None
    try:
        write_video(
            tmp / "video.mp4", corpus.frames, fps=corpus.fps, lossless=True, preset="ultrafast", progress=progress
        )
        save_wav(tmp / "audio.wav", corpus.audio, corpus.sample_rate)
        np.save(tmp / "landmarks.npy", corpus.landmarks.numpy())
        (tmp / "meta.json").write_text(text)
        os.chmod(tmp, 0o755)
        replace_dir(tmp, directory)
    except OSError as e:
        raise MediaError(f"cannot write {directory}: {e.strerror or e}") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return directory


def load_corpus(
    directory: str | os.PathLike, *, clips: Sequence[int] | slice | None = None, progress: bool = False
) -> Corpus:
    """Read a corpus folder (see the module docs); a version 1 folder is one clip.

    Args:
        directory: the corpus folder.
        clips: read only these clips, as ``load_corpus(directory).select_clips(clips)`` gives
            them, without holding the others' frames (:func:`clip_names` lists the clips).
        progress: show a tqdm bar while decoding.

    Raises:
        CorpusError: the folder or a part is missing or inconsistent, or of a format version
            other than :data:`READABLE_CORPUS_VERSIONS`.
        InputError: ``clips`` chooses none, or one the folder lacks.
        MediaError, LandmarkError: a part is unreadable.
    """
    directory = Path(directory)
    meta = _read_meta(directory)
    recorded = parse_clips(meta["clips"], f"{directory}/meta.json") if "clips" in meta else []
    chosen = None if clips is None else choose_clips(clips, max(len(recorded), 1))
    # the chosen clips' frames alone, when meta.json's clips are sound (else the checks below say why not)
    sound = recorded and isinstance(meta.get("n_frames"), int) and not check_clips(recorded, meta["n_frames"])
    rows = [k for i in chosen for k in range(recorded[i].start, recorded[i].end)] if chosen and sound else None
    fps = float(meta["fps"])
    if (directory / "video.mp4").is_file():
        frames, video_fps, times = read_video(directory / "video.mp4", rows=rows, progress=progress)
        if abs(video_fps - fps) > 1e-3 * fps:
            raise CorpusError(f"{directory}: video.mp4 runs at {video_fps:g} fps, meta.json says {fps:g}")
        t = times.shape[0]
    elif (directory / "frames").is_dir():
        frames = read_image_folder(directory / "frames", progress=progress)
        t, rows = frames.shape[0], None
    else:
        raise CorpusError(f"{directory}: missing video.mp4 (or frames/000000.png …)")
    if meta.get("n_frames", t) != t:
        raise CorpusError(f"{directory}: meta.json says {meta['n_frames']} frames, the video has {t}")
    wave, sr = load_audio(directory / "audio.wav")
    wave, _ = align_audio(wave, 0.0, t, fps, directory / "audio.wav")
    points, _ = load_landmarks(directory / "landmarks.npy")
    invalid = torch.zeros(points.shape[0], dtype=torch.bool)
    invalid[[i for i in meta.get("invalid_indices", []) if 0 <= i < len(invalid)]] = True
    layout = meta.get("layout", IBUG68.name)
    try:
        regions = meta.get("regions") or {k: list(v) for k, v in get_layout(layout).regions.items()}
    except KeyError as e:
        raise CorpusError(f"{directory}: {e.args[0]}") from None
    corpus = Corpus(
        # with rows, a stand-in of the whole video's shape: the chosen frames are already decoded
        frames=frames if rows is None else frames[:1].expand(t, *frames.shape[1:]),
        fps=fps,
        audio=wave,
        landmarks=points,
        valid=torch.isfinite(points).flatten(1).all(1) & ~invalid,
        layout=layout,
        regions=regions,
        meta={k: v for k, v in meta.items() if k not in _RESERVED},
        sample_rate=sr,
        clips=recorded,
    ).validate(directory)
    return corpus if chosen is None else corpus._select(chosen, None if rows is None else frames)


def clip_names(directory: str | os.PathLike) -> list[str]:
    """The names of a corpus folder's clips, in order, read from its meta.json alone.

    Raises:
        CorpusError: as :func:`load_corpus`, for the folder and its meta.json.
    """
    meta = _read_meta(Path(directory))
    if "clips" not in meta:
        return [default_clip_name(meta)]
    return [c.name for c in parse_clips(meta["clips"], f"{directory}/meta.json")]


def _read_meta(directory: Path) -> dict[str, Any]:
    """A corpus folder's meta.json, checked for a numeric fps and a readable format version."""
    if not directory.is_dir():
        raise CorpusError(f"{directory}: no such corpus folder")
    try:
        meta = json.loads((directory / "meta.json").read_text())
    except FileNotFoundError:
        raise CorpusError(f"{directory}: missing meta.json") from None
    except (OSError, ValueError) as e:
        raise CorpusError(f"{directory}/meta.json: unreadable ({e})") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("fps"), (int, float)):
        raise CorpusError(f"{directory}/meta.json must be an object with a numeric 'fps'")
    version = meta.get("format_version", 1)
    if version not in READABLE_CORPUS_VERSIONS:
        raise CorpusError(
            f"{directory}: corpus format version {version}, this facetorch reads versions "
            f"{', '.join(map(str, READABLE_CORPUS_VERSIONS))}"
        )
    return meta
