"""The library's rates and its conversion between frame rates.

* ``SAMPLE_RATE`` = 32 000 Hz: every waveform inside facetorch (the paper's rate);
* ``SPEECH_RATE`` = 50 Hz: speech analysis frames (20 ms windows every 20 ms);
* ``VIDEO_FPS`` = 25 fps: the default video rate (synthetic corpora, the demo, a file without one).

Timing convention, used by the whole library: frame ``i`` of a sequence at rate r is at
``t = i / r`` s (speech frame ``j`` centred at ``j / 50`` s, video frame ``i`` at ``i / fps``), so
25 fps parameters land one-to-one on the even 50 Hz speech frames. :func:`resample_frames` converts
between rates by linear interpolation in time under this convention; :func:`interpolate_at` is
that interpolation at any fractional positions.

Example:
    >>> import torch
    >>> resample_frames(torch.tensor([[0.0], [2.0], [4.0]]), VIDEO_FPS, SPEECH_RATE, 6)[:, 0]
    tensor([0., 1., 2., 3., 4., 4.])
"""

from __future__ import annotations

import math

import torch

from ..errors import InputError

__all__ = ["SAMPLE_RATE", "SPEECH_RATE", "VIDEO_FPS", "resample_frames", "interpolate_at"]

SAMPLE_RATE = 32_000
"""Audio rate of every corpus and of all speech analysis (the paper's 32 kHz)."""

SPEECH_RATE = 50
"""Speech analysis rate in Hz: 20 ms windows every 20 ms."""

VIDEO_FPS = 25.0
"""Default video frame rate (synthetic corpora, the demo, a video file that states none)."""


def resample_frames(
    x: torch.Tensor,
    src_rate: float,
    dst_rate: float,
    n_out: int | None = None,
) -> torch.Tensor:
    """Linearly interpolate a frame sequence from ``src_rate`` to ``dst_rate`` (frames per second).

    Source frame ``i`` is at ``i / src_rate`` s and output frame ``k`` at ``k / dst_rate`` s (the
    module's timing convention); output times past the last source frame hold its value.

    Args:
        x: (B, T, D) or (T, D) frames.
        src_rate, dst_rate: frame rates in Hz (e.g. 25 → 50 to pair video with speech).
        n_out: number of output frames; default ``ceil(T · dst_rate / src_rate)`` (same duration).

    Returns:
        (B, n_out, D) or (n_out, D), same dtype.

    Example:
        >>> resample_frames(torch.tensor([[0.0], [2.0], [4.0]]), 25, 50, 6)[:, 0]
        tensor([0., 1., 2., 3., 4., 4.])
    """
    if x.ndim not in (2, 3) or x.shape[-2] == 0:
        raise InputError(f"frames must have shape (B, T, D) or (T, D) with T ≥ 1, got {tuple(x.shape)}")
    if src_rate <= 0 or dst_rate <= 0:
        raise InputError(f"frame rates must be positive, got {src_rate} → {dst_rate}")
    t_in = x.shape[-2]
    if n_out is None:
        n_out = math.ceil(t_in * dst_rate / src_rate - 1e-9)
    pos = (torch.arange(n_out, dtype=torch.float64, device=x.device) * (src_rate / dst_rate)).clamp(max=t_in - 1)
    return interpolate_at(x, pos)


def interpolate_at(x: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """Linear interpolation of frames at fractional positions along time.

    Position ``p`` mixes frames ``⌊p⌋`` and ``⌊p⌋ + 1`` with weights ``1 − (p − ⌊p⌋)`` and
    ``p − ⌊p⌋`` (the weights in the dtype of ``x``); :func:`resample_frames` is this at the
    times of another frame rate.

    Args:
        x: (..., T, D) frames at integer positions 0 … T − 1.
        pos: (n,) positions in [0, T − 1].

    Returns:
        (..., n, D), the dtype of ``x``.

    Example:
        >>> interpolate_at(torch.tensor([[0.0], [2.0]]), torch.tensor([0.0, 0.25, 1.0]))[:, 0]
        tensor([0.0000, 0.5000, 2.0000])
    """
    left = pos.floor().long().clamp(0, max(x.shape[-2] - 2, 0))
    right = (left + 1).clamp(max=x.shape[-2] - 1)
    w = (pos - left).to(x.dtype)[:, None]
    return x.index_select(-2, left) * (1 - w) + x.index_select(-2, right) * w
