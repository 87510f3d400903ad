"""A training corpus: colour video frames, mono 32 kHz audio and per-frame landmarks.

On disk a corpus is a folder (see DESIGN.md)::

    video.mp4        (or frames/000000.png …)
    audio.wav        mono or stereo, any rate: resampled to 32 kHz and mixed down on load
    landmarks.npy    (T, L, 2) float, pixel x, y (NaN where no face was found)
    meta.json        fps, landmark layout name, node regions, ground truth for synthetic corpora
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from .layout import IBUG68

__all__ = ["Corpus", "SAMPLE_RATE"]

SAMPLE_RATE = 32_000
"""Audio rate of every corpus and of all speech analysis (the paper's 32 kHz)."""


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
