"""Section 4's post-processing of a trellis: column confidences and confidence-weighted smoothing.

* :func:`column_confidence`: per column, costs normalised to sum 1, subtracted from 1 and
  renormalised: (B, M, P) values in [0, 1] that sum to 1 over each column's real cells;
* :func:`smooth`: the confidence-weighted moving mean (B, M, D) of the chosen parameters over an
  odd window, limited to each utterance, in blocks of ``_SMOOTH_STEPS`` steps.

Both are re-exported by :mod:`facetorch.animation.trellis`.

Example:
    >>> import torch
    >>> smooth(torch.tensor([[[0.0], [3.0], [6.0]]]), torch.ones(1, 3), window=3)[0, :, 0]
    tensor([1.5000, 3.0000, 4.5000])
"""

from __future__ import annotations

import torch

from ..core.checks import check_shape
from ..errors import InputError

__all__ = ["column_confidence", "smooth"]

_SMOOTH_STEPS = 1 << 13
"""Steps smoothed at once (8192, 164 s at 50 Hz)."""


def column_confidence(costs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Section 4's confidences: per column normalise costs to sum 1, subtract from 1, renormalise.

    For a column of n cells with costs e_j this is ``(1 − e_j / Σe) / (n − 1)``: values in [0, 1]
    that sum to 1, the cheapest cell the most confident. A one-cell column has confidence 1 (the
    only choice); a column whose costs are all zero is uniform (1/n); padding is 0.

    Args:
        costs: (B, M, P) non-negative costs (anything where ``mask`` is False).
        mask: (B, M, P) bool, the real cells.

    Returns:
        (B, M, P) confidences.

    Example:
        >>> column_confidence(torch.tensor([[[1.0, 3.0, 0.0]]]), torch.tensor([[[True, True, False]]]))
        tensor([[[0.7500, 0.2500, 0.0000]]])
    """
    if costs.shape != mask.shape:
        raise InputError(f"costs {tuple(costs.shape)} and mask {tuple(mask.shape)} must have the same shape")
    e = costs.masked_fill(~mask, 0.0)
    n = mask.sum(-1, keepdim=True).to(e.dtype)
    total = e.sum(-1, keepdim=True)
    share = torch.where(total > 0, e / total.clamp_min(torch.finfo(e.dtype).tiny), 1.0 / n.clamp_min(1))
    rest = (1.0 - share) * mask
    norm = rest.sum(-1, keepdim=True)
    return torch.where(norm > 0, rest / norm.clamp_min(torch.finfo(e.dtype).tiny), mask.to(e.dtype))


def smooth(
    c: torch.Tensor,
    confidence: torch.Tensor,
    window: int = 5,
    lengths: torch.Tensor | None = None,
) -> torch.Tensor:
    """Confidence-weighted moving mean over an odd window (section 4).

    ``out_t = Σ_{|s−t| ≤ h} w_s c_s / Σ_{|s−t| ≤ h} w_s`` with ``h = window // 2`` and s limited to
    the utterance (the window shrinks at the edges). Where every weight in a window is zero the
    plain mean of that window is used.

    Args:
        c: (B, M, D) the chosen appearance parameters.
        confidence: (B, M) non-negative weights (the chosen cells' confidences).
        window: odd window length in frames (5 at 50 Hz = 100 ms).
        lengths: (B,) frames per utterance, or None (all M).

    Returns:
        (B, M, D) smoothed; zero beyond each length.

    Example:
        >>> smooth(torch.tensor([[[0.0], [3.0], [6.0]]]), torch.tensor([[1.0, 1.0, 2.0]]), window=3)[0, :, 0]
        tensor([1.5000, 3.7500, 5.0000])
    """
    check_shape(c, ["B", "M", "D"], "c")
    check_shape(confidence, [str(c.shape[0]), str(c.shape[1])], "confidence")
    if window < 1 or window % 2 == 0:
        raise InputError(f"smoothing window must be a positive odd number of frames, got {window}")
    m, half = c.shape[1], window // 2
    valid = torch.ones_like(confidence, dtype=torch.bool)
    if lengths is not None:
        lengths = torch.as_tensor(lengths)
        valid = torch.arange(m, device=lengths.device) < lengths[:, None]
    v = valid.to(c.dtype)
    w = confidence.to(c.dtype) * v
    # in blocks of steps with the window's reach on each side (exact: a window about a step of
    # the block lies within it), so long utterances need a block's temporaries
    out = torch.empty_like(c)
    for t0 in range(0, m, _SMOOTH_STEPS):
        t1 = min(t0 + _SMOOTH_STEPS, m)
        a, b = max(t0 - half, 0), min(t1 + half, m)
        out[:, t0:t1] = _weighted_mean(c[:, a:b], w[:, a:b], v[:, a:b], window)[:, t0 - a : t1 - a]
    return out


def _weighted_mean(c: torch.Tensor, w: torch.Tensor, v: torch.Tensor, window: int) -> torch.Tensor:
    """:func:`smooth` of (B, S, D) steps with weights ``w`` and validity ``v`` (B, S), zero padded at both ends."""

    def window_sum(x: torch.Tensor) -> torch.Tensor:  # (B, S, E) → (B, S, E)
        return torch.nn.functional.avg_pool1d(
            x.transpose(1, 2), window, stride=1, padding=window // 2, count_include_pad=True
        ).transpose(1, 2)

    sums = window_sum(torch.cat([w[..., None] * c, w[..., None], v[..., None] * c, v[..., None]], -1))
    d = c.shape[-1]
    weighted, weight, plain, count = sums[..., :d], sums[..., d : d + 1], sums[..., d + 1 : -1], sums[..., -1:]
    tiny = torch.finfo(c.dtype).tiny
    out = torch.where(weight > 0, weighted / weight.clamp_min(tiny), plain / count.clamp_min(tiny))
    return out * v[..., None]
