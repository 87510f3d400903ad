"""Movements that speech does not drive: eye blinks and a small rigid head motion.

**Blinks** come at random intervals of 1.5–6 s (the first within 0.3–3 s). Each
lasts 150–300 ms: the lid closes in the first 35 % (a smoothstep) and reopens,
more slowly, in the rest::

    blink(t) = S(τ / c)              0 ≤ τ < c          S(x) = 3x² − 2x³
             = 1 − S((τ − c)/(D − c))  c ≤ τ < D          τ = t − onset, c = 0.35 D

**Head motion** is a sum of three slow sinusoids (0.05–0.6 Hz) per degree of
freedom, with amplitudes summing to at most ``MAX_SHIFT`` pixels for the
translations and ``MAX_ANGLE`` degrees for the in-plane rotation, so the bounds
hold by construction.

Example:
    >>> t = torch.arange(250, dtype=torch.float64) / 25
    >>> pose = head_pose(t, seed=0)
    >>> bool(pose[:, :2].abs().max() <= MAX_SHIFT), bool(pose[:, 2].abs().max() <= MAX_ANGLE)
    (True, True)
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["MAX_SHIFT", "MAX_ANGLE", "blinks", "head_pose"]

MAX_SHIFT = 1.5
"""Largest head translation along x or y, pixels."""
MAX_ANGLE = 1.5
"""Largest in-plane head rotation, degrees."""


def _smoothstep(x: torch.Tensor) -> torch.Tensor:
    x = x.clamp(0, 1)
    return x * x * (3 - 2 * x)


def blinks(times: torch.Tensor, seed: int) -> torch.Tensor:
    """Eyelid closure at ``times``: (T,) seconds → (T,) in [0, 1], 0 = open, 1 = closed."""
    rng = np.random.default_rng([int(seed), 4])
    horizon = float(times.max()) if times.numel() else 0.0
    onsets = [rng.uniform(0.3, 3.0)]
    while onsets[-1] < horizon:
        onsets.append(onsets[-1] + rng.uniform(1.5, 6.0))
    onset = torch.tensor(onsets, dtype=times.dtype)
    length = torch.from_numpy(rng.uniform(0.15, 0.3, len(onsets))).to(times.dtype)
    close = 0.35 * length
    tau = times[:, None] - onset  # (T, E)
    shape = torch.where(tau < close, _smoothstep(tau / close), 1 - _smoothstep((tau - close) / (length - close)))
    return torch.where((tau >= 0) & (tau < length), shape, 0.0).amax(1)


def head_pose(times: torch.Tensor, seed: int) -> torch.Tensor:
    """Rigid head motion at ``times``: (T,) seconds → (T, 3) dx, dy (pixels), angle (degrees)."""
    rng = np.random.default_rng([int(seed), 5])
    freq = torch.from_numpy(rng.uniform(0.05, 0.6, (3, 3))).to(times.dtype)
    phase = torch.from_numpy(rng.uniform(0, 2 * math.pi, (3, 3))).to(times.dtype)
    weight = torch.from_numpy(rng.dirichlet(np.ones(3), 3) * rng.uniform(0.4, 1.0, (3, 1))).to(times.dtype)
    scale = torch.tensor([MAX_SHIFT, MAX_SHIFT, MAX_ANGLE], dtype=times.dtype)
    waves = torch.sin(2 * math.pi * freq * times[:, None, None] + phase)  # (T, 3, 3)
    return (weight * waves).sum(-1) * scale
