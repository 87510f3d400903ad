"""Audio in and out: any file → mono float32 at 32 kHz, and WAV writing.

Every waveform inside facetorch is a (N,) float32 tensor at ``SAMPLE_RATE`` = 32 kHz, full
scale ±1. Reading is three steps, each usable alone: decode (WAV / FLAC / AIFF through
soundfile, integer PCM scaled by 2^-(bits-1); any other container through PyAV's FFmpeg),
:func:`to_mono` (the mean of the channels) and :func:`resample_to` (torchaudio's band-limited
sinc, skipped at the target rate, so a 32 kHz mono float file loads bit-exactly).
:func:`stream_audio` yields the same signal in fixed blocks (30 s by default), holding about
one block however long the file, with the resampling carried exactly across block edges;
:func:`load_audio` is the concatenation of its blocks.

Example:
    >>> import torch
    >>> stereo = torch.stack([torch.ones(480), -torch.ones(480)])  # (C, N) at 48 kHz
    >>> to_mono(stereo).abs().max().item()
    0.0
    >>> resample_to(torch.zeros(480), 48_000).shape  # 10 ms at 32 kHz
    torch.Size([320])
"""

from __future__ import annotations

import itertools
import math
import os
import sys
from collections.abc import Iterable, Iterator
from pathlib import Path

import av
import numpy as np
import soundfile as sf
import torch
import torchaudio
import torchaudio.functional as AF

from ..core.rates import SAMPLE_RATE
from ..errors import InputError, MediaError
from .files import atomic_file, one_line, positive_int

__all__ = [
    "SAMPLE_RATE",
    "load_audio",
    "stream_audio",
    "read_audio_channels",
    "save_wav",
    "to_mono",
    "resample_to",
]

_SOUNDFILE_SUFFIXES = frozenset({".wav", ".flac", ".aif", ".aiff"})

_READ_FRAMES = 1 << 16
"""Frames per piece read from a file (about 1.4 s at 48 kHz): the unit of checks and resampling."""


def to_mono(wave: torch.Tensor) -> torch.Tensor:
    """Mix channels down to one by their mean.

    Args:
        wave: (C, N) channels first, or (N,) already mono (returned as is).

    Returns:
        (N,) mono waveform, same dtype; a view of ``wave`` when it has one channel.
    """
    if wave.ndim == 1:
        return wave
    if wave.ndim != 2:
        raise InputError(f"wave must have shape (N,) or (C, N), got {tuple(wave.shape)}")
    return wave[0] if wave.shape[0] == 1 else wave.mean(dim=0)


def resample_to(wave: torch.Tensor, sr: int, target: int = SAMPLE_RATE) -> torch.Tensor:
    """Resample from ``sr`` to ``target`` Hz along the last dimension.

    Args:
        wave: (..., N) float waveform at ``sr`` Hz.
        sr: its sample rate (a positive integer).
        target: the rate wanted.

    Returns:
        (..., ceil(N · target / sr)) float waveform; ``wave`` itself if ``sr == target``.
    """
    sr, target = positive_int(sr, "sample rate"), positive_int(target, "target sample rate")
    if sr == target:
        return wave
    return AF.resample(wave, sr, target)


def load_audio(path: str | os.PathLike, sample_rate: int = SAMPLE_RATE) -> tuple[torch.Tensor, int]:
    """Read an audio file (or a video's audio track) as mono float32 at ``sample_rate``.

    The concatenation of ``stream_audio``'s blocks: the file is decoded and resampled a
    block at a time, so only the result is ever whole.

    Args:
        path: WAV/FLAC/AIFF of any width and rate, or any container FFmpeg reads
            (mp4, m4a, mkv, ...) whose first audio stream is used.
        sample_rate: output rate (default 32 kHz).

    Returns:
        (wave, sample_rate): wave is (N,) float32.

    Raises:
        MediaError: naming the file, if it is missing, unreadable or corrupt, has no
            audio stream, holds no samples, or holds NaN / infinite samples.
    """
    blocks = list(stream_audio(path, sample_rate))
    return (blocks[0] if len(blocks) == 1 else torch.cat(blocks)), int(sample_rate)


def stream_audio(
    path: str | os.PathLike, sample_rate: int = SAMPLE_RATE, block_samples: int = 960_000
) -> Iterator[torch.Tensor]:
    """Read an audio file (or a video's audio track) as consecutive mono float32 blocks.

    The same signal as ``load_audio(path, sample_rate)[0]`` (to float32 rounding), cut
    into blocks of exactly ``block_samples`` samples but the last. The file is read,
    mixed and resampled ``_READ_FRAMES`` (65 536) frames at a time, so what is held is
    the block being filled and a read, however long the file. The default block, 30 s
    at 32 kHz, is a whole number of 20 ms speech frames (1500 × 640 samples).

    Args:
        path: as ``load_audio``.
        sample_rate: output rate (default 32 kHz).
        block_samples: samples per block.

    Yields:
        (n,) float32 blocks at ``sample_rate``, n = ``block_samples`` but for the last.

    Raises:
        InputError: on the first ``next``, for a rate or block length that is not a
            positive integer.
        MediaError: as ``load_audio``: on the first ``next`` if the file is missing,
            unreadable or has no audio stream; NaN / infinite samples when the block
            holding them is reached; a file without samples at the end.
    """
    sample_rate = positive_int(sample_rate, f"sample_rate for {path}")
    block_samples = positive_int(block_samples, f"block_samples for {path}")
    pieces = _decode(Path(path))
    sr, _ = next(pieces)
    mono = (to_mono(piece) for piece in pieces)
    yield from _regroup(_resample_stream(mono, sr, sample_rate), block_samples)


def read_audio_channels(path: str | os.PathLike) -> tuple[np.ndarray, int, float]:
    """Decode a file's audio as it is stored, checked but not mixed or resampled.

    Returns:
        (data, sr, start): data (C, N) float32, its rate, and the presentation time in
        seconds of the first sample (0 for plain audio files; a container's audio track
        may start later or earlier than its video).

    Raises:
        MediaError: as ``load_audio``.
    """
    pieces = _decode(Path(path))
    sr, start = next(pieces)
    return torch.cat(list(pieces), dim=1).numpy(), sr, start


def _resample_stream(pieces: Iterable[torch.Tensor], sr: int, target: int) -> Iterator[torch.Tensor]:
    """``resample_to`` of the concatenation of (n,) float32 pieces, computed piece by piece.

    torchaudio's resampler is a strided convolution: with o = sr / g and m = target / g
    (g their gcd), output samples j·m … j·m + m − 1 ("group" j) are m filters applied to
    the input samples x[j·o − w, j·o + o + w) of the zero-padded signal, w the filter's
    half-width. So group j can be made once the input reaches j·o + o + w; and resampling
    a segment that starts at a multiple of o, s = i·o, gives for its k-th group the whole
    signal's group i + k, the filter phase being the same, as soon as k·o ≥ w (its own
    zero padding is out of reach). The stream keeps the input from ⌈w / o⌉ groups before
    the next one to emit, resamples it with each new piece, and emits the groups complete
    so far; at the end, the rest up to ⌈N · target / sr⌉ samples.
    """
    if sr == target:
        yield from pieces
        return
    resample = torchaudio.transforms.Resample(sr, target, dtype=torch.float32)  # AF.resample's kernel
    o, m = sr // resample.gcd, target // resample.gcd
    reach, held = math.ceil(resample.width / o), torch.zeros(0, dtype=torch.float32)
    first = done = total = 0  # group at which ``held`` starts, groups emitted, input samples seen
    for piece in pieces:
        held, total = torch.cat([held, piece]), total + piece.shape[0]
        ready = (total - resample.width) // o  # groups with all their input
        if ready > done:
            yield resample(held)[(done - first) * m : (ready - first) * m]
            done, start = ready, max(0, ready - reach)
            held, first = held[(start - first) * o :], start
    end = -(-total * m // o)  # ⌈N · target / sr⌉
    if end > done * m:
        yield resample(held)[(done - first) * m : end - first * m]


def _regroup(pieces: Iterable[torch.Tensor], size: int) -> Iterator[torch.Tensor]:
    """Consecutive pieces of any lengths (last dimension) as blocks of ``size``, the last one shorter."""
    held: list[torch.Tensor] = []
    count = 0
    for piece in pieces:
        while piece.shape[-1]:
            take = piece[..., : size - count]
            held.append(take)
            count += take.shape[-1]
            piece = piece[..., take.shape[-1] :]
            if count == size:
                yield held[0] if len(held) == 1 else torch.cat(held, dim=-1)
                held, count = [], 0
    if held:
        yield torch.cat(held, dim=-1)


def _decode(path: Path) -> Iterator[tuple[int, float] | torch.Tensor]:
    """Yield ``(sr, start)``, then the file's audio as stored: checked (C, n) float32 pieces.

    ``start`` is the presentation time of the first sample in seconds (see
    ``read_audio_channels``); pieces are ``_READ_FRAMES`` long but the last.
    """
    if not path.is_file():
        raise MediaError(f"{path}: no such audio file")
    pieces = _read_soundfile(path) if path.suffix.lower() in _SOUNDFILE_SUFFIXES else _read_av(path)
    sr, start = next(pieces)
    yield sr, start
    count = 0
    for piece in pieces:
        finite = torch.isfinite(piece).all(dim=0)
        if not bool(finite.all()):  # an error: the rest is read only to count them
            at = count + int((~finite).nonzero()[0])
            bad = sum(int((~torch.isfinite(p)).sum()) for p in itertools.chain([piece], pieces))
            raise MediaError(f"{path}: audio holds {bad} NaN or infinite samples (the first at {at / sr:.3f} s)")
        count += piece.shape[1]
        yield piece
    if count == 0:
        raise MediaError(f"{path}: audio holds no samples")


def _read_soundfile(path: Path) -> Iterator[tuple[int, float] | torch.Tensor]:
    try:
        with sf.SoundFile(path) as file:
            yield int(file.samplerate), 0.0
            for data in file.blocks(_READ_FRAMES, dtype="float32", always_2d=True):
                yield torch.from_numpy(data).T
    except (sf.LibsndfileError, RuntimeError) as e:
        raise MediaError(f"{path}: unreadable or corrupt audio file ({one_line(e)})") from None


def _read_av(path: Path) -> Iterator[tuple[int, float] | torch.Tensor]:
    try:
        with av.open(str(path)) as container:
            if not container.streams.audio:
                raise MediaError(f"{path}: has no audio stream")
            stream = container.streams.audio[0]
            sr = int(stream.rate)
            # AAC decoders emit whole 1024-sample frames: the padding past the stream's end is cut
            # (only AAC's: an MPEG program stream's MP2 duration ends at its last frame's start)
            known = stream.duration is not None and stream.time_base is not None and stream.codec_context.name == "aac"
            left = max(1, round(float(stream.duration * stream.time_base) * sr)) if known else sys.maxsize
            frames = container.decode(stream)
            first = next(frames, None)  # the track starts at its time
            yield sr, float(first.time or 0.0) if first is not None else 0.0
            frames = itertools.chain([] if first is None else [first], frames, [None])  # None: flush
            # planar float, channels kept: mixing and rate conversion are ours (see module docs)
            to_float = av.AudioResampler(format="fltp", layout=stream.layout, rate=sr)
            decoded = (torch.from_numpy(out.to_ndarray()) for frame in frames for out in to_float.resample(frame))
            for piece in _regroup(decoded, _READ_FRAMES):
                piece = piece[:, :left]
                left -= piece.shape[1]
                if piece.shape[1]:
                    yield piece
    except MediaError:
        raise
    except (av.error.FFmpegError, OSError, ValueError) as e:
        raise MediaError(f"{path}: unreadable or corrupt media file ({one_line(e)})") from None


def save_wav(path: str | os.PathLike, wave: torch.Tensor, sr: int) -> None:
    """Write a float32 WAV atomically (a temporary file beside ``path``, then renamed).

    Float samples are stored as they are, so ``load_audio`` of a 32 kHz mono file
    returns exactly ``wave``.

    Args:
        path: output file.
        wave: (N,) mono or (C, N) channels-first float waveform, finite.
        sr: its sample rate, a positive integer (a WAV header holds no fraction).

    Raises:
        InputError: wave of the wrong shape, empty, or not finite; a rate that is not a
            positive integer (nothing is written).
        MediaError: if the file cannot be written (nothing is left behind).
    """
    sr = positive_int(sr, f"sample rate for {path}")
    if wave.ndim not in (1, 2) or wave.shape[-1] == 0:
        raise InputError(f"wave must be a non-empty (N,) or (C, N) tensor, got {tuple(wave.shape)}")
    if not bool(torch.isfinite(wave).all()):
        raise InputError(f"wave for {path} holds NaN or infinite samples")
    data = wave.detach().to("cpu", torch.float32).numpy()
    data = data if data.ndim == 1 else data.T
    with atomic_file(path) as tmp:
        sf.write(tmp, data, sr, subtype="FLOAT", format="WAV")
