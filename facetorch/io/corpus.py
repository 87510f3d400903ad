"""A training corpus: colour video frames, mono 32 kHz audio and per-frame landmarks.

On disk a corpus is a folder: ``video.mp4`` (lossless RGB H.264, or ``frames/000000.png`` …,
read only), ``audio.wav`` (any rate and channels: mixed down and resampled on load),
``landmarks.npy`` ((T, L, 2) pixel x, y; NaN where no face was found) and ``meta.json`` (fps,
layout, regions, sample rate, frame count, invalid frames, and the corpus's own metadata: a
synthetic corpus's ground truth). ``load_corpus(save_corpus(c))`` gives back exactly ``c``;
saving goes through a temporary folder renamed into place, replaces an existing corpus and
refuses any other non-empty folder. Frame k covers [k / fps, (k + 1) / fps) and its audio
starts at sample round(k / fps · 32000).

Example:
    >>> import torch
    >>> c = Corpus(frames=torch.zeros(50, 8, 8, 3, dtype=torch.uint8), fps=25.0,
    ...            audio=torch.zeros(64_000), landmarks=torch.zeros(50, 68, 2),
    ...            valid=torch.ones(50, dtype=torch.bool)).validate()
    >>> part = c.slice(0.5, 1.5)
    >>> part.n_frames, part.audio.shape[0]
    (25, 32000)
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import av
import numpy as np
import torch
from tqdm.auto import tqdm

from ..errors import CorpusError, InputError, LandmarkError, MediaError
from .audio import SAMPLE_RATE, load_audio, read_audio_channels, resample_to, save_wav, to_mono
from .layout import IBUG68, get_layout
from .video import decode_video, frame_rate_plan, read_video, write_video

__all__ = ["Corpus", "SAMPLE_RATE", "load_corpus", "save_corpus"]

_RESERVED = ("fps", "layout", "regions", "sample_rate", "n_frames", "invalid_indices")
"""meta.json keys written by ``save_corpus``; the rest of meta.json is ``Corpus.meta``."""


@dataclass
class Corpus:
    """One speaker's recording.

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
        return self

    def slice(self, start_s: float, end_s: float) -> Corpus:
        """The part of the corpus between two times, in seconds, rounded to whole frames.

        Frames, landmarks and the validity mask are cut at frames ⌊start_s · fps + ½⌋ and
        ⌊end_s · fps + ½⌋, the audio at the matching samples. In ``meta``, lists of time
        segments in seconds (dicts with ``start`` and ``end``, or ``[start, end, label]``
        triples, as phone segments are) keep those that overlap the range, clipped to it and
        shifted so that the slice starts at 0; other lists with one entry per frame are cut
        like the frames; ``meta["invalid_frames"]`` is recounted and ``meta["slice"]``
        records the range taken, in seconds of the original corpus.

        Raises:
            InputError: if the range holds no frame.
        """
        t = self.n_frames
        k0, k1 = (min(max(math.floor(s * self.fps + 0.5), 0), t) for s in (start_s, end_s))
        if k1 <= k0:
            raise InputError(f"range {start_s}:{end_s} s holds no frame of a {self.duration:.2f} s corpus")
        s0, s1 = (round(k / self.fps * self.sample_rate) for k in (k0, k1))
        t0, t1 = k0 / self.fps, k1 / self.fps
        meta = _slice_meta(self.meta, t, k0, k1, t0, t1)
        valid = self.valid[k0:k1].clone()
        if "invalid_frames" in meta:
            meta["invalid_frames"] = int((~valid).sum())
        origin = self.meta.get("slice", [0.0])[0]  # a slice of a slice counts from the original
        meta["slice"] = [origin + t0, origin + t1]
        return replace(
            self,
            frames=self.frames[k0:k1].clone(),
            audio=self.audio[s0:s1].clone(),
            landmarks=self.landmarks[k0:k1].clone(),
            valid=valid,
            meta=meta,
        )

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

        Frames are read at a constant rate (a variable-rate file is resampled by its
        timestamps, see ``facetorch.video``; landmarks made on its decoded frames are
        carried along by the same index map). The audio track is mixed to mono,
        resampled to 32 kHz, aligned to the first frame's time, and cut to the video's
        length; a track shorter than the video by less than one frame is padded with
        silence. Frames whose landmarks hold NaN are marked invalid and counted in
        ``meta["invalid_frames"]``.

        Args:
            video_path: a video file with an audio track.
            landmarks: (T, L, 2) pixel x, y, or the path of a ``.npy`` holding them.
            layout: landmark layout name; L must be its number of points.
            progress: show a tqdm bar while decoding.

        Raises:
            MediaError: the video is missing, corrupt, has no audio, or its audio ends
                more than one frame before the video.
            LandmarkError: landmarks unreadable, of the wrong shape, or with a frame or
                point count that does not match (the message gives both counts).
        """
        video_path = Path(video_path)
        if not video_path.is_file():
            raise MediaError(f"{video_path}: no such video file")
        points, name = _load_landmarks(landmarks)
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
        wave = _align_audio(wave, float(times[0]) - start, frames.shape[0], fps, video_path)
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
        "fps": corpus.fps,
        "layout": corpus.layout,
        "regions": corpus.regions,
        "sample_rate": corpus.sample_rate,
        "n_frames": corpus.n_frames,
        "invalid_indices": (~corpus.valid).nonzero().flatten().tolist(),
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
        _replace_dir(tmp, directory)
    except OSError as e:
        raise MediaError(f"cannot write {directory}: {e.strerror or e}") from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return directory


def load_corpus(directory: str | os.PathLike, *, progress: bool = False) -> Corpus:
    """Read a corpus folder (see the module docs).

    Raises:
        CorpusError: the folder or a part is missing or inconsistent.
        MediaError, LandmarkError: a part is unreadable.
    """
    directory = Path(directory)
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
    fps = float(meta["fps"])
    if (directory / "video.mp4").is_file():
        frames, video_fps, _ = read_video(directory / "video.mp4", progress=progress)
        if abs(video_fps - fps) > 1e-3 * fps:
            raise CorpusError(f"{directory}: video.mp4 runs at {video_fps:g} fps, meta.json says {fps:g}")
    elif (directory / "frames").is_dir():
        frames = _read_png_frames(directory / "frames", progress)
    else:
        raise CorpusError(f"{directory}: missing video.mp4 (or frames/000000.png …)")
    if meta.get("n_frames", frames.shape[0]) != frames.shape[0]:
        raise CorpusError(f"{directory}: meta.json says {meta['n_frames']} frames, the video has {frames.shape[0]}")
    wave, sr = load_audio(directory / "audio.wav")
    wave = _align_audio(wave, 0.0, frames.shape[0], fps, directory / "audio.wav")
    points, _ = _load_landmarks(directory / "landmarks.npy")
    invalid = torch.zeros(points.shape[0], dtype=torch.bool)
    invalid[[i for i in meta.get("invalid_indices", []) if 0 <= i < len(invalid)]] = True
    layout = meta.get("layout", IBUG68.name)
    try:
        regions = meta.get("regions") or {k: list(v) for k, v in get_layout(layout).regions.items()}
    except KeyError as e:
        raise CorpusError(f"{directory}: {e.args[0]}") from None
    corpus = Corpus(
        frames=frames,
        fps=fps,
        audio=wave,
        landmarks=points,
        valid=torch.isfinite(points).flatten(1).all(1) & ~invalid,
        layout=layout,
        regions=regions,
        meta={k: v for k, v in meta.items() if k not in _RESERVED},
        sample_rate=sr,
    )
    return corpus.validate(directory)


def _read_npy(path: str | os.PathLike, name: str) -> np.ndarray:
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


def _load_landmarks(landmarks: str | os.PathLike | np.ndarray | torch.Tensor) -> tuple[torch.Tensor, str]:
    """(T, L, 2) float32 landmarks from a tensor, an array or a .npy file, and a name for messages."""
    if isinstance(landmarks, (str, os.PathLike)):
        name = str(landmarks)
        array = _read_npy(landmarks, name)
        points = torch.from_numpy(np.asarray(array))
    else:
        name = "landmarks"
        points = torch.as_tensor(landmarks)
    if points.ndim != 3 or points.shape[-1] != 2 or not (points.is_floating_point() or points.dtype.is_signed):
        raise LandmarkError(f"{name} must have shape (T, L, 2) of numbers, got {tuple(points.shape)} {points.dtype}")
    return points.to(torch.float32), name


def _align_audio(wave: torch.Tensor, offset_s: float, n_frames: int, fps: float, source: Path) -> torch.Tensor:
    """Cut a 32 kHz waveform to frames [0, T): drop ``offset_s`` seconds at the start (or
    pad silence if negative), pad less than one frame at the end, refuse a larger gap."""
    shift = round(offset_s * SAMPLE_RATE)
    wave = wave[shift:] if shift >= 0 else torch.cat([wave.new_zeros(-shift), wave])
    need = round(n_frames / fps * SAMPLE_RATE)
    short = need - wave.shape[0]
    if short >= SAMPLE_RATE / fps:
        raise MediaError(
            f"{source}: audio ends {short / SAMPLE_RATE:.2f} s before the video "
            f"({wave.shape[0] / SAMPLE_RATE:.2f} s of audio for {n_frames / fps:.2f} s of video)"
        )
    return torch.cat([wave, wave.new_zeros(short)]) if short > 0 else wave[:need]


def _read_png_frames(folder: Path, progress: bool) -> torch.Tensor:
    files = sorted(folder.glob("*.png"))
    if not files:
        raise CorpusError(f"{folder}: no frames (expected 000000.png …)")
    images = []
    for file in tqdm(files, desc=f"read {folder}", unit="frame", disable=not progress):
        try:
            with av.open(str(file)) as container:
                images.append(next(container.decode(video=0)).to_ndarray(format="rgb24"))
        except (av.error.FFmpegError, OSError, ValueError, StopIteration) as e:
            raise MediaError(f"{file}: unreadable image ({e})") from None
    if len({im.shape for im in images}) != 1:
        raise CorpusError(f"{folder}: frames differ in size")
    return torch.from_numpy(np.stack(images))


def _replace_dir(new: Path, target: Path) -> None:
    """Rename ``new`` to ``target``, replacing an existing ``target`` only once ``new`` is in place."""
    if not target.exists():
        os.rename(new, target)
        return
    old = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".old"))
    os.rename(target, old / "corpus")
    try:
        os.rename(new, target)
    except OSError:
        os.rename(old / "corpus", target)
        old.rmdir()
        raise
    shutil.rmtree(old, ignore_errors=True)


def _slice_meta(value: Any, t: int, k0: int, k1: int, t0: float, t1: float) -> Any:
    """Cut per-frame lists and time segments in a meta tree (see ``Corpus.slice``)."""
    if isinstance(value, dict):
        return {k: _slice_meta(v, t, k0, k1, t0, t1) for k, v in value.items()}
    if isinstance(value, list) and value and all(isinstance(s, dict) and {"start", "end"} <= s.keys() for s in value):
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


def _is_triple(s: Any) -> bool:
    """A segment written as ``[start, end, label]``."""
    return (
        isinstance(s, list)
        and len(s) == 3
        and isinstance(s[2], str)
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in s[:2])
    )
