"""A check shared by the speech model's tests: a zero-padded batch equals its clips one by one."""

from __future__ import annotations

from collections.abc import Callable

import torch

from facetorch.speech.features import n_speech_frames


def assert_padded_batch_is_clips_one_by_one(model: Callable, wave: torch.Tensor, rate: int) -> None:
    """``model`` on a batch of the first second of ``wave`` and a third of a second zero-padded to it
    equals ``model`` on each alone, and is zero beyond the short clip's frames.

    Equal to float rounding of the largest output: the batch's convolutions and matrix products
    may sum in another order (another thread count, another batch shape)."""
    a, c = wave[:rate], wave[rate : rate + rate // 3]
    batch = torch.stack([a, torch.nn.functional.pad(c, (0, rate - c.numel()))])
    out = model(batch, torch.tensor([rate, c.numel()]))
    nc = n_speech_frames(c.numel())
    atol = 1e-6 * float(out.abs().max())  # 8 float32 ulps of the largest value
    torch.testing.assert_close(out[0], model(a)[0], rtol=1e-5, atol=atol)
    torch.testing.assert_close(out[1, :nc], model(c)[0], rtol=1e-5, atol=atol)
    assert not out[1, nc:].any()
