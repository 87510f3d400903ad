"""Cepstral mean normalisation, with a fallback for utterances that hold almost no speech.

Plain CMN subtracts each utterance's mean feature vector. An utterance of silence (or steady
noise) then lands at zero, where the *average* of a speaker's speech lies, and the mouth opens.
So frames are marked as speech by energy (:func:`speech_activity`: at least ``SPEECH_DB`` above
the utterance's quiet floor, its ``QUIET_QUANTILE`` energy), and an utterance with fewer than
``MIN_SPEECH_FRACTION`` of its frames speech subtracts the mean of its quiet frames plus the
speaker's *silence offset* instead: the mean, over the training utterances, of each one's mean
minus its quiet mean (:func:`silence_offset`). Its quiet frames then fall where the training
silences fell. Utterances with enough speech get plain CMN, unchanged.

Shapes: features (B, T, D), energies (B, T) in dB, lengths (B,) valid frames per utterance.

Example:
    >>> import torch
    >>> energy = torch.tensor([[0.0, 0.0, 40.0, 40.0]])  # two quiet frames, two of speech
    >>> speech_activity(energy)
    tensor([[False, False,  True,  True]])
    >>> x = torch.tensor([[[1.0], [1.0], [5.0], [5.0]]])
    >>> silence_offset(x, speech_activity(energy))   # the mean (3) minus the quiet mean (1)
    tensor([2.])
"""

from __future__ import annotations

import torch

from ..errors import InputError

__all__ = [
    "SPEECH_DB",
    "QUIET_QUANTILE",
    "MIN_SPEECH_FRACTION",
    "speech_activity",
    "cepstral_mean_norm",
    "silence_offset",
]

SPEECH_DB = 15.0
"""A frame is speech when its energy is at least this many dB above its utterance's quiet floor."""

QUIET_QUANTILE = 0.1
"""The quiet floor of an utterance: this quantile of its frames' energies."""

MIN_SPEECH_FRACTION = 0.1
"""Fewest speech frames (a fraction of the utterance) for plain CMN."""


def frame_mask(x: torch.Tensor, lengths: torch.Tensor | None) -> torch.Tensor:
    """(B, T) bool: frame t of utterance b is within its length (``x``: (B, T, …))."""
    b, t = x.shape[0], x.shape[1]
    if lengths is None:
        return torch.ones(b, t, dtype=torch.bool, device=x.device)
    lengths = torch.as_tensor(lengths, device=x.device)
    if lengths.shape != (b,):
        raise InputError(f"lengths must have shape ({b},), got {tuple(lengths.shape)}")
    return torch.arange(t, device=x.device) < lengths[:, None]


def speech_activity(energy: torch.Tensor, lengths: torch.Tensor | None = None) -> torch.Tensor:
    """Which frames are speech: energy at least ``SPEECH_DB`` above the utterance's quiet floor.

    Args:
        energy: (B, T) frame energies in dB (:func:`facetorch.speech.features.mfcc` with ``energy=True``).
        lengths: (B,) valid frames per utterance, or None (all T).

    Returns:
        (B, T) bool; False beyond each length.
    """
    if energy.ndim != 2:
        raise InputError(f"energies must have shape (B, T), got {tuple(energy.shape)}")
    valid = frame_mask(energy, lengths)
    n = valid.sum(1).clamp_min(1)
    ranked = torch.where(valid, energy, torch.inf).sort(1).values
    floor = ranked.gather(1, ((n - 1) * QUIET_QUANTILE).long()[:, None])
    return valid & (energy >= floor + SPEECH_DB)


def _means(x: torch.Tensor, active: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """(B, D) means over the valid frames and over the quiet ones, and (B,) the share of speech."""
    valid, quiet = valid[..., None].to(x.dtype), (valid & ~active)[..., None].to(x.dtype)
    n = valid.sum(1).clamp_min(1)
    mean = (x * valid).sum(1) / n
    quiet_mean = (x * quiet).sum(1) / quiet.sum(1).clamp_min(1)
    return mean, quiet_mean, active.sum(1) / n[:, 0]


def cepstral_mean_norm(
    x: torch.Tensor,
    lengths: torch.Tensor | None = None,
    active: torch.Tensor | None = None,
    offset: torch.Tensor | None = None,
) -> torch.Tensor:
    """Subtract each utterance's mean feature vector over its valid frames (see the module notes).

    Args:
        x: (B, T, D) features.
        lengths: (B,) valid frames per utterance, or None (all T).
        active: (B, T) bool speech frames (:func:`speech_activity`), or None: plain CMN.
        offset: (D,) the speaker's silence offset (:func:`silence_offset`), or None: plain CMN.

    Returns:
        (B, T, D), zero beyond each length. An utterance with fewer than ``MIN_SPEECH_FRACTION``
        speech frames subtracts its quiet mean plus ``offset``; the others are zero-mean.

    Example:
        >>> x = torch.tensor([[[1.0], [3.0], [9.0]]])
        >>> cepstral_mean_norm(x, torch.tensor([2]))[0, :, 0]
        tensor([-1.,  1.,  0.])
    """
    if x.ndim != 3:
        raise InputError(f"features must have shape (B, T, D), got {tuple(x.shape)}")
    valid = frame_mask(x, lengths)
    if active is None or offset is None or offset.numel() == 0:
        active, offset = valid, x.new_zeros(x.shape[-1])
    mean, quiet_mean, share = _means(x, active, valid)
    silent = (share < MIN_SPEECH_FRACTION)[:, None]
    centre = torch.where(silent, quiet_mean + offset.to(x.dtype), mean)
    return (x - centre[:, None]) * valid[..., None]


def silence_offset(x: torch.Tensor, active: torch.Tensor, lengths: torch.Tensor | None = None) -> torch.Tensor:
    """The speaker's silence offset: mean over utterances with speech of (mean − quiet mean).

    Args:
        x: (B, T, D) features of the training utterances (a zero-padded batch).
        active: (B, T) bool speech frames.
        lengths: (B,) valid frames per utterance, or None (all T).

    Returns:
        (D,); (0,) when no utterance has ``MIN_SPEECH_FRACTION`` speech (no fallback then).
    """
    valid = frame_mask(x, lengths)
    mean, quiet_mean, share = _means(x, active, valid)
    spoken = (share >= MIN_SPEECH_FRACTION) & (share < 1)
    if not bool(spoken.any()):
        return x.new_zeros(0)
    return (mean - quiet_mean)[spoken].mean(0)
