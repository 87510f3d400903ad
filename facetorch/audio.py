"""Audio in and out: any file → mono float32 at 32 kHz, and atomic WAV writing.

Every waveform inside facetorch is a (N,) float32 tensor at ``SAMPLE_RATE`` = 32 kHz,
the paper's rate, with full scale at ±1. Reading a file takes three steps, each a plain
function that can be used alone:

1. decode: WAV / FLAC / AIFF through soundfile (libsndfile; 16- and 24-bit integer PCM is
   scaled by 2^-(bits-1), float files are read as they are), anything else (mp4, m4a, mkv,
   ...) through the audio track of PyAV's FFmpeg;
2. ``to_mono``: the mean of the channels, x[n] = (1/C) Σ_c x_c[n];
3. ``resample_to``: band-limited sinc resampling (``torchaudio.functional.resample``, a
   polyphase filter at the ratio target/sr reduced by their gcd), skipped when the rate
   already matches, so a 32 kHz mono float file loads bit-exactly.

Example:
    >>> import torch
    >>> stereo = torch.stack([torch.ones(480), -torch.ones(480)])      # (C, N) at 48 kHz
    >>> to_mono(stereo).abs().max().item()
    0.0
    >>> resample_to(torch.zeros(480), 48_000).shape                     # 10 ms at 32 kHz
    torch.Size([320])
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import av
import numpy as np
import soundfile as sf
import torch
import torchaudio.functional as AF

from .errors import InputError, MediaError

__all__ = ["SAMPLE_RATE", "load_audio", "read_audio_channels", "save_wav", "to_mono", "resample_to", "atomic_file"]

SAMPLE_RATE = 32_000
"""Audio rate of every corpus and of all speech analysis (the paper's 32 kHz)."""

_SOUNDFILE_SUFFIXES = frozenset({".wav", ".flac", ".aif", ".aiff"})


def to_mono(wave: torch.Tensor) -> torch.Tensor:
    """Mix channels down to one by their mean.

    Args:
        wave: (C, N) channels first, or (N,) already mono (returned as is).

    Returns:
        (N,) mono waveform, same dtype.
    """
    if wave.ndim == 1:
        return wave
    if wave.ndim != 2:
        raise InputError(f"wave must have shape (N,) or (C, N), got {tuple(wave.shape)}")
    return wave.mean(dim=0)


def resample_to(wave: torch.Tensor, sr: int, target: int = SAMPLE_RATE) -> torch.Tensor:
    """Resample from ``sr`` to ``target`` Hz along the last dimension.

    Args:
        wave: (..., N) float waveform at ``sr`` Hz.
        sr: its sample rate (a positive integer).
        target: the rate wanted.

    Returns:
        (..., ceil(N · target / sr)) float waveform; ``wave`` itself if ``sr == target``.
    """
    if int(sr) != sr or sr <= 0 or int(target) != target or target <= 0:
        raise InputError(f"sample rates must be positive integers, got {sr} → {target}")
    if sr == target:
        return wave
    return AF.resample(wave, int(sr), int(target))


def load_audio(path: str | os.PathLike, sample_rate: int = SAMPLE_RATE) -> tuple[torch.Tensor, int]:
    """Read an audio file (or a video's audio track) as mono float32 at ``sample_rate``.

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
    data, sr, _ = read_audio_channels(path)
    wave = resample_to(to_mono(torch.from_numpy(data)), sr, sample_rate)
    return wave.to(torch.float32), int(sample_rate)


def read_audio_channels(path: str | os.PathLike) -> tuple[np.ndarray, int, float]:
    """Decode a file's audio as it is stored, checked but not mixed or resampled.

    Returns:
        (data, sr, start): data (C, N) float32, its rate, and the presentation time in
        seconds of the first sample (0 for plain audio files; a container's audio track
        may start later or earlier than its video).

    Raises:
        MediaError: as ``load_audio``.
    """
    path = Path(path)
    if not path.is_file():
        raise MediaError(f"{path}: no such audio file")
    if path.suffix.lower() in _SOUNDFILE_SUFFIXES:
        data, sr, start = _read_soundfile(path)
    else:
        data, sr, start = _read_av(path)
    if data.shape[1] == 0:
        raise MediaError(f"{path}: audio holds no samples")
    bad = int(np.count_nonzero(~np.isfinite(data)))
    if bad:
        raise MediaError(f"{path}: audio holds {bad} NaN or infinite samples")
    return data, sr, start


def _read_soundfile(path: Path) -> tuple[np.ndarray, int, float]:
    try:
        data, sr = sf.read(path, dtype="float32", always_2d=True)
    except (sf.LibsndfileError, RuntimeError) as e:
        raise MediaError(f"{path}: unreadable or corrupt audio file ({_one_line(e)})") from None
    return np.ascontiguousarray(data.T), int(sr), 0.0


def _read_av(path: Path) -> tuple[np.ndarray, int, float]:
    try:
        with av.open(str(path)) as container:
            if not container.streams.audio:
                raise MediaError(f"{path}: has no audio stream")
            stream = container.streams.audio[0]
            sr = int(stream.rate)
            # planar float, channels kept: mixing and rate conversion are ours (see module docs)
            to_float = av.AudioResampler(format="fltp", layout=stream.layout, rate=sr)
            chunks, start = [], None
            for frame in container.decode(stream):
                if start is None:
                    start = float(frame.time or 0.0)
                chunks += [f.to_ndarray() for f in to_float.resample(frame)]
            chunks += [f.to_ndarray() for f in to_float.resample(None)]
            duration = stream.duration
            time_base = stream.time_base
    except MediaError:
        raise
    except (av.error.FFmpegError, OSError, ValueError) as e:
        raise MediaError(f"{path}: unreadable or corrupt media file ({_one_line(e)})") from None
    if not chunks:
        raise MediaError(f"{path}: audio holds no samples")
    data = np.concatenate(chunks, axis=1).astype(np.float32, copy=False)
    if duration is not None and time_base is not None:
        # AAC decoders emit whole 1024-sample frames: cut the padding past the stream's end
        data = data[:, : max(1, round(float(duration * time_base) * sr))]
    return data, sr, start or 0.0


def save_wav(path: str | os.PathLike, wave: torch.Tensor, sr: int) -> None:
    """Write a float32 WAV atomically (a temporary file beside ``path``, then renamed).

    Float samples are stored as they are, so ``load_audio`` of a 32 kHz mono file
    returns exactly ``wave``.

    Args:
        path: output file.
        wave: (N,) mono or (C, N) channels-first float waveform, finite.
        sr: its sample rate.

    Raises:
        InputError: wave of the wrong shape, empty, or not finite.
        MediaError: if the file cannot be written (nothing is left behind).
    """
    if wave.ndim not in (1, 2) or wave.shape[-1] == 0:
        raise InputError(f"wave must be a non-empty (N,) or (C, N) tensor, got {tuple(wave.shape)}")
    if not bool(torch.isfinite(wave).all()):
        raise InputError(f"wave for {path} holds NaN or infinite samples")
    data = wave.detach().to("cpu", torch.float32).numpy()
    data = data if data.ndim == 1 else data.T
    with atomic_file(path) as tmp:
        sf.write(tmp, data, int(sr), subtype="FLOAT", format="WAV")


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it to ``path`` if the block succeeds.

    On any error the temporary file is removed, so a reader never sees a half-written
    ``path``. The temporary name keeps the suffix (``.out.mp4.xxxx.part.mp4``) so
    that writers which guess a format from it still work.

    Raises:
        MediaError: if the folder cannot be written.
    """
    path = Path(path)
    try:
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=f".part{path.suffix}")
    except OSError as e:
        raise MediaError(f"cannot write {path}: {e.strerror or e}") from None
    os.close(fd)
    tmp = Path(name)
    os.chmod(tmp, 0o644)  # mkstemp's 0600 would otherwise survive the rename
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise MediaError(f"cannot write {path}: {e.strerror or e}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__
