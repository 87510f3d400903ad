r"""The training pairs of a talking head: 50 Hz mouth runs paired with speech, and the lag.

The mouth's c and colour weights of every run of consecutive usable frames are interpolated
from the video rate onto the run's 50 Hz speech frames (:mod:`facetorch.core.rates`), beside
the speech parameters b_S of the same frames (:func:`paired_runs`); each clip's speech is
analysed on its own and no run crosses a clip boundary. :func:`estimate_lag` finds the
audio-visual lag L at which the speech at t + L best predicts the mouth at t.

Example:
    >>> g = torch.Generator().manual_seed(0)
    >>> s = torch.randn(300, 2, generator=g)
    >>> c = torch.cat([s[3:] @ torch.tensor([[1.0], [-1.0]]), torch.zeros(3, 1)])   # c(t) = f(b(t + 3))
    >>> estimate_lag([c], [s], 1)
    3
"""

from __future__ import annotations

import bisect
import math

import torch
from torch import Tensor

from .appearance.hierarchy import Hierarchy, Node
from .core.rates import SPEECH_RATE, interpolate_at
from .io.corpus import SAMPLE_RATE, Corpus
from .speech.speech_model import SpeechModel

__all__ = ["LEAF", "MAX_LAG", "estimate_lag", "paired_runs"]

LEAF = "mouth"
"""The hierarchy's leaf that speech drives."""


def _runs(used: Tensor) -> list[tuple[int, int]]:
    """Maximal runs ``[a, b)`` of consecutive integers in a sorted index tensor."""
    if used.numel() == 0:
        return []
    breaks = (torch.diff(used) != 1).nonzero().squeeze(1) + 1
    starts = torch.cat([torch.zeros(1, dtype=torch.long), breaks])
    ends = torch.cat([breaks, torch.tensor([used.numel()])])
    return [(int(used[s]), int(used[e - 1]) + 1) for s, e in zip(starts, ends, strict=True)]


def _speech_frames_in_run(a: int, b: int, fps: float, n_speech: int) -> Tensor:
    """Speech frames j with a/fps ≤ j/50 ≤ (b−1)/fps (and j < n_speech)."""
    j0 = math.ceil(a * SPEECH_RATE / fps - 1e-9)
    j1 = min(math.floor((b - 1) * SPEECH_RATE / fps + 1e-9), n_speech - 1)
    return torch.arange(j0, j1 + 1)


MAX_LAG = 6
"""Largest audio-visual lag :func:`estimate_lag` considers: 6 frames at 50 Hz = 120 ms."""


def estimate_lag(app_runs: list[Tensor], speech_runs: list[Tensor], n_app: int, max_lag: int = MAX_LAG) -> int:
    """The audio-visual lag L (50 Hz frames) at which one speech frame best predicts the mouth.

    For L = 0 … ``max_lag`` the mouth parameters c(t) (first ``n_app`` columns of the runs)
    are regressed linearly on [b_S(t + L), 1] by least squares, pooled over the runs; the L
    with the smallest residual variance relative to the variance of c wins.

    Args:
        app_runs: runs of 50 Hz mouth parameters (T_i, ≥ n_app).
        speech_runs: the same frames' speech parameters (T_i, ds).
        n_app: how many leading columns of ``app_runs`` are c.
        max_lag: largest lag tried.

    Example:
        >>> g = torch.Generator().manual_seed(0)
        >>> s = torch.randn(300, 2, generator=g)
        >>> c = torch.cat([s[2:] @ torch.tensor([[1.0], [2.0]]), torch.zeros(2, 1)])   # c(t) = f(b(t + 2))
        >>> estimate_lag([c], [s], 1)
        2
    """

    def unexplained(lag: int) -> float:
        pairs = [
            (a[: a.shape[0] - lag, :n_app], b[lag:])
            for a, b in zip(app_runs, speech_runs, strict=True)
            if a.shape[0] - lag >= 2
        ]
        y = torch.cat([a for a, _ in pairs]).double()
        x = torch.cat([b for _, b in pairs]).double()
        x = torch.cat([x, torch.ones_like(x[:, :1])], 1)
        residual = y - x @ torch.linalg.lstsq(x, y).solution
        return float(residual.square().sum() / (y - y.mean(0)).square().sum())

    lags = [lag for lag in range(max_lag + 1) if any(a.shape[0] - lag >= 2 for a in app_runs)]
    return min(lags, key=unexplained)


def paired_runs(
    corpus: Corpus, hierarchy: Hierarchy, speech: SpeechModel, observed: Node
) -> tuple[list[Tensor], list[Tensor], list[Tensor]]:
    """Per run of consecutive usable frames of one clip: mouth ``[c, b_hue, b_sat]`` and the
    observed mouth's c interpolated onto the run's 50 Hz speech frames, and those frames' b_S
    (runs shorter than 2 speech frames dropped). Each clip's speech is analysed (MFCC, CMN) on
    its own and no run crosses a clip boundary."""
    used = hierarchy.training_frames
    landmarks = corpus.landmarks[used].float()
    c, b_hue, b_sat = hierarchy[LEAF].encode(corpus.frames, landmarks, rows=used)
    seen = observed.encode(corpus.frames, landmarks, rows=used)[0]
    params = torch.cat([c, b_hue, b_sat, seen], 1)  # (T_used, k + K_hue + K_sat + k_seen), in `used` order
    starts = [clip.start for clip in corpus.clips]
    b_s: dict[int, Tensor] = {}  # clip → its (M_i, ds), analysed when first needed
    runs, speech_runs = [], []
    offset = 0
    for a, b in _runs(used):
        for i in range(bisect.bisect_right(starts, a) - 1, bisect.bisect_left(starts, b)):
            clip = corpus.clips[i]
            lo, hi = max(a, clip.start), min(b, clip.end)
            if i not in b_s:
                wave = corpus.clip_audio(i)
                b_s[i] = speech(wave)[0] if wave.numel() >= SAMPLE_RATE // SPEECH_RATE else wave.new_zeros(0, 0)
            j = _speech_frames_in_run(lo - clip.start, hi - clip.start, corpus.fps, b_s[i].shape[0])
            if j.numel() < 2:
                continue
            run = params[offset + lo - a : offset + hi - a]
            runs.append(interpolate_at(run, j * corpus.fps / SPEECH_RATE - (lo - clip.start)))
            speech_runs.append(b_s[i][j])
        offset += b - a
    width = params.shape[1] - seen.shape[1]
    return [r[:, :width] for r in runs], [r[:, width:] for r in runs], speech_runs
