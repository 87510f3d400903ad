"""The nonlinear mouth map: a small dilated 1-D convolution net from speech frames to the mouth.

:class:`ConvMouthMap` reads a sequence of speech frames (the speech PCA's b, (B, T, K)) and
predicts the mouth parameters c of every frame (B, T, m): the standardised frames go through a
1×1 convolution to ``width`` channels, then residual blocks ``h + gelu(norm(conv_d(h)))`` of
kernel 3 and dilations :data:`DILATIONS` (±15 frames, ±0.3 s, at 50 Hz; ``norm`` normalises each
frame over its channels), then a 1×1 convolution to m. Every layer is zeroed beyond each clip's
length, so a padded batch reads as its clips one by one. :meth:`ConvMouthMap.fit` trains it with
AdamW on runs of paired frames (mean squared error of c, input noise, dropout, every run in every
epoch, more epochs for fewer runs: :data:`PLAIN`); from :data:`REGULARISED_FROM` frames on, with
masked bands of the input (:func:`band_mask`), longer, and as two nets of other seeds whose
predictions are averaged (:data:`REGULARISED`). Seeded: the same runs and seed give the same bits. Its
weights live in buffers (:class:`~facetorch.core.buffers.BufferModule`), as every fitted model's.

Example:
    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> b = [torch.randn(60, 3, generator=g) for _ in range(4)]
    >>> net = ConvMouthMap.fit(b, [x[:, :2].tanh() for x in b], lag=0, width=8, epochs=2)
    >>> net(torch.stack(b)).shape
    torch.Size([4, 60, 2])
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.nn.utils.rnn import pad_sequence

from ..core.buffers import BufferModule
from ..core.checks import check_shape
from ..core.threads import one_thread
from ..errors import FitError, InputError
from .cmn import frame_mask

__all__ = [
    "BANDS",
    "DILATIONS",
    "PLAIN",
    "REGULARISED",
    "REGULARISED_FROM",
    "WIDTH",
    "ConvMouthMap",
    "Training",
    "band_mask",
]

DILATIONS = (1, 2, 4, 8)
"""Dilations of the residual blocks (kernel 3): a receptive field of ±15 frames."""
WIDTH = 64
"""Channels of the hidden layers."""


class Training(NamedTuple):
    """How the nets are trained: masked bands (:func:`band_mask`), members, and how long.

    Attributes:
        band: widest masked band, as a fraction of the input's coordinates (0: none).
        members: nets of other seeds whose predictions are averaged.
        steps: optimiser steps the passes are to reach, within ``epochs``.
        epochs: the fewest and the most passes over the training runs.
    """

    band: float
    members: int
    steps: int
    epochs: tuple[int, int]


PLAIN = Training(band=0.0, members=1, steps=200, epochs=(30, 100))
"""Training on few frames: one net, no masked bands."""
REGULARISED = Training(band=0.3, members=2, steps=600, epochs=(30, 300))
"""Training from :data:`REGULARISED_FROM` frames: two masked bands of up to 30 %, two nets, more steps
(masked input is learnt slower)."""
REGULARISED_FROM = 1500
"""Frames with a target (30 s at 50 Hz) from which :meth:`ConvMouthMap.fit` trains as :data:`REGULARISED`."""
BANDS = 2
"""Masked bands per training piece and step."""
_KERNEL = 3
_SEGMENT = 256
"""Training runs longer than this are cut into about equal pieces of at most this many frames."""

_WEIGHTS = ("in_weight", "in_bias", "conv_weight", "conv_bias", "norm_weight", "norm_bias", "out_weight", "out_bias")


class ConvMouthMap(BufferModule):
    """Speech frames (B, T, K) → predicted mouth parameters (B, T, m): dilated convolution nets, averaged.

    An ensemble of E nets of one architecture (E = 1: one net), each trained alone with its own
    seed; the prediction is their mean. Build it with :meth:`fit`; ``ConvMouthMap(dilations=...)``
    is an empty one that ``load_state_dict`` fills (a state of format 11 or older, one net
    without the member axis, loads as E = 1). Buffers: ``in_mean``, ``in_std`` (K,) and
    ``out_mean``, ``out_scale`` (m,) standardise the input and scale the output; ``in_weight``
    (E, W, K), ``conv_weight`` (E, L, W, W, 3), ``norm_weight`` (E, L, W), ``out_weight`` (E, m,
    W) and their biases are the members' layers.

    Args:
        dilations: the residual blocks' dilations (their number L is fixed by the state).
    """

    in_mean: Tensor
    in_std: Tensor
    out_mean: Tensor
    out_scale: Tensor

    def __init__(self, dilations: Sequence[int] = DILATIONS) -> None:
        super().__init__()
        self.dilations = tuple(int(d) for d in dilations)
        for name in ("in_mean", "in_std", "out_mean", "out_scale", *_WEIGHTS):
            self.register_buffer(name, torch.zeros(0))

    @property
    def radius(self) -> int:
        """Frames either side that one output frame reads."""
        return sum(self.dilations) * (_KERNEL - 1) // 2

    @property
    def members(self) -> int:
        """The number E of nets averaged."""
        return self.in_weight.shape[0]

    @property
    def config(self) -> dict:
        """JSON-able constructor arguments."""
        return {"dilations": list(self.dilations)}

    def _load_from_state_dict(self, state_dict: dict, prefix: str, *args, **kwargs) -> None:
        if state_dict.get(prefix + "in_weight", torch.zeros(0, 0, 0)).dim() == 2:  # one net, format ≤ 11
            for name in _WEIGHTS:
                state_dict[prefix + name] = state_dict[prefix + name][None]
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, b: Tensor, lengths: Tensor | None = None) -> Tensor:
        """(B, T, K) speech frames → (B, T, m) predicted mouths; ``lengths``: (B,) valid frames or None.

        Zero beyond each length; frames within a length never read those beyond it (a padded
        batch gives its clips' outputs one by one).
        """
        check_shape(b, ["B", "T", str(self.in_mean.shape[0])], "speech frames")
        x = (b - self.in_mean) / self.in_std
        mask = frame_mask(b, lengths)
        members = [{name: getattr(self, name)[e] for name in _WEIGHTS} for e in range(self.members)]
        out = torch.stack([_net(x, weights, self.dilations, mask) for weights in members]).mean(0)
        return (out * self.out_scale + self.out_mean) * mask[..., None]

    @classmethod
    def fit(
        cls,
        speech_runs: Sequence[Tensor],
        mouth_runs: Sequence[Tensor],
        lag: int,
        seed: int = 0,
        width: int = WIDTH,
        dilations: Sequence[int] = DILATIONS,
        epochs: int | None = None,
        batch: int = 4,
        lr: float = 3e-3,
        weight_decay: float = 1e-2,
        dropout: float = 0.1,
        noise: float = 0.1,
        band: float | None = None,
        bands: int = BANDS,
        members: int | None = None,
    ) -> ConvMouthMap:
        """Train on runs of speech frames (T_i, K) and the same frames' mouths (T_i, m), c(t) ↔ b(t + lag).

        The output at frame t + lag is trained to the mouth of frame t (frames before ``lag``
        have no target). Targets are c less its mean over one common scale (the root mean
        variance), so each component counts by its variance. Runs longer than 256 frames are cut
        into about equal pieces; every piece is trained on in every epoch, in a shuffled order,
        with Gaussian noise of SD ``noise`` on its standardised input and ``bands`` bands of up to
        ``band`` × K consecutive input coordinates masked (:func:`band_mask`), and the last
        weights are kept. Member e is trained so with seed ``seed + 1000 e``. The schedule is
        by the data: :data:`REGULARISED` from :data:`REGULARISED_FROM` frames with a target, else
        :data:`PLAIN`; ``band``, ``members`` and ``epochs`` None take its values (``epochs``:
        enough for its steps of ``batch`` pieces, within its epochs). Deterministic for a seed (its
        own generators: the global random state is neither used nor changed). Each member trains
        on one intra-op thread (:func:`~facetorch.core.threads.one_thread`), as many side by side
        as the caller has intra-op threads; the same bits either way.

        Raises:
            InputError: runs that do not pair up, ``epochs`` < 1, ``band`` outside [0, 1),
                ``bands`` < 0, ``members`` < 1.
            FitError: no run longer than the lag.
        """
        if len(speech_runs) != len(mouth_runs) or any(
            s.shape[0] != c.shape[0] for s, c in zip(speech_runs, mouth_runs, strict=False)
        ):
            raise InputError("speech_runs and mouth_runs must be runs of the same frames")
        if epochs is not None and epochs < 1:
            raise InputError(f"epochs must be a positive number of passes, got {epochs}")
        if (band is not None and not 0 <= band < 1) or bands < 0:
            raise InputError(f"band must be in [0, 1) and bands ≥ 0, got band={band}, bands={bands}")
        if members is not None and members < 1:
            raise InputError(f"members must be at least 1 net, got {members}")
        xs, ys = [], []
        for s, c in zip(speech_runs, mouth_runs, strict=True):
            if s.shape[0] <= lag:
                continue
            target = torch.cat([c.new_full((lag, c.shape[1]), float("nan")), c[: c.shape[0] - lag]])
            n = -(-s.shape[0] // _SEGMENT)
            xs += list(s.float().tensor_split(n))
            ys += list(target.float().tensor_split(n))
        if not xs:
            raise FitError(f"no training run is longer than the audio-visual lag of {lag} frames")
        x_all, y_all = torch.cat(xs), torch.cat(ys)
        y_all = y_all[~y_all.isnan().any(1)]
        schedule = REGULARISED if y_all.shape[0] >= REGULARISED_FROM else PLAIN
        band = schedule.band if band is None else band
        members = schedule.members if members is None else members
        net = cls(dilations)
        net.in_mean, net.in_std = x_all.mean(0), x_all.std(0).clamp_min(1e-6)
        net.out_mean = y_all.mean(0)
        net.out_scale = (y_all.var(0).mean().sqrt().clamp_min(1e-6)).expand(y_all.shape[1]).clone()
        x = pad_sequence([(r - net.in_mean) / net.in_std for r in xs], batch_first=True)
        y = pad_sequence([(r - net.out_mean) / net.out_scale for r in ys], batch_first=True, padding_value=float("nan"))
        lengths = torch.tensor([r.shape[0] for r in xs])
        if epochs is None:
            fewest, most = schedule.epochs
            epochs = min(max(math.ceil(schedule.steps / math.ceil(len(xs) / batch)), fewest), most)
        train = partial(
            _train, x, y, lengths, net.dilations, width, round(band * x.shape[2]), bands,
            epochs=epochs, batch=batch, lr=lr, weight_decay=weight_decay, dropout=dropout, noise=noise,
        )  # fmt: skip
        workers = min(members, torch.get_num_threads())  # the caller's threads: one member on each
        with one_thread(), ThreadPoolExecutor(workers) as pool:
            trained = list(pool.map(train, [seed + 1000 * e for e in range(members)]))
        for name in _WEIGHTS:
            setattr(net, name, torch.stack([w[name] for w in trained]))
        return net


def _train(
    x: Tensor,
    y: Tensor,
    lengths: Tensor,
    dilations: tuple[int, ...],
    width: int,
    band: int,
    bands: int,
    seed: int,
    epochs: int,
    batch: int,
    lr: float,
    weight_decay: float,
    dropout: float,
    noise: float,
) -> dict[str, Tensor]:
    """One net's weights, trained on padded standardised pieces x (N, T, K) → y (N, T, m), NaN: no target."""
    g = torch.Generator().manual_seed(seed)
    has = ~y.isnan().any(-1)  # (N, T) frames with a target
    y = y.nan_to_num()
    weights = _init(x.shape[2], width, len(dilations), y.shape[2], g)
    opt = torch.optim.AdamW(list(weights.values()), lr=lr, weight_decay=weight_decay)
    for _ in range(epochs):
        for at in torch.randperm(x.shape[0], generator=g).split(batch):
            mask = frame_mask(x[at], lengths[at])
            xb = band_mask(x[at] + noise * torch.randn(x[at].shape, generator=g), band, bands, g)
            err = _error(_net(xb, weights, dilations, mask, dropout, g), y[at], has[at])
            opt.zero_grad()
            err.backward()
            opt.step()
    return {name: value.detach().clone() for name, value in weights.items()}


def band_mask(x: Tensor, width: int, bands: int = 1, generator: torch.Generator | None = None) -> Tensor:
    """(B, T, K) standardised frames with ``bands`` random bands of consecutive coordinates zeroed, per sequence.

    SpecAugment's frequency masking over the coordinates of each frame: for each sequence and
    band, a width w uniform in {0, …, ``width``} and a first coordinate uniform in
    {0, …, K − w}; coordinates [first, first + w) are set to 0 (their mean, for standardised
    input) at every frame of that sequence. Bands may overlap. ``width`` or ``bands`` 0: ``x``.

    Example:
        >>> x = band_mask(torch.ones(2, 5, 10), 3, generator=torch.Generator().manual_seed(0))
        >>> x.shape, bool((x == x[:, :1]).all())  # the same coordinates at every frame
        (torch.Size([2, 5, 10]), True)
    """
    check_shape(x, ["B", "T", "K"], "frames")
    if width <= 0 or bands <= 0:
        return x
    k = x.shape[2]
    at = torch.arange(k)
    masked = torch.zeros(x.shape[0], k, dtype=torch.bool)
    for _ in range(bands):
        w = torch.randint(0, min(width, k) + 1, (x.shape[0],), generator=generator)
        first = (torch.rand(x.shape[0], generator=generator) * (k - w + 1)).long()
        masked |= (at >= first[:, None]) & (at < (first + w)[:, None])
    return x.masked_fill(masked[:, None, :], 0.0)


def _net(
    x: Tensor,
    w: dict[str, Tensor],
    dilations: tuple[int, ...],
    mask: Tensor,
    dropout: float = 0.0,
    generator: torch.Generator | None = None,
) -> Tensor:
    """The net on standardised frames (B, T, K) with a (B, T) mask of valid frames → (B, T, m)."""
    keep = mask[:, None, :].to(x.dtype)
    h = F.conv1d((x * keep.transpose(1, 2)).transpose(1, 2), w["in_weight"][..., None], w["in_bias"]) * keep
    for i, d in enumerate(dilations):
        z = F.conv1d(h, w["conv_weight"][i], w["conv_bias"][i], padding=d, dilation=d)
        z = F.layer_norm(z.transpose(1, 2), (z.shape[1],), w["norm_weight"][i], w["norm_bias"][i]).transpose(1, 2)
        z = F.gelu(z)
        if dropout > 0:
            z = z * (torch.rand(z.shape, generator=generator) >= dropout) / (1 - dropout)
        h = h + z * keep
    return (F.conv1d(h, w["out_weight"][..., None], w["out_bias"]) * keep).transpose(1, 2)


def _init(k: int, width: int, blocks: int, m: int, g: torch.Generator) -> dict[str, Tensor]:
    """Leaf tensors of a fresh net: weights uniform in ±1/√fan-in (as ``nn.Conv1d``), norms at identity."""

    def uniform(*shape: int, fan_in: int) -> Tensor:
        return ((torch.rand(shape, generator=g) * 2 - 1) / fan_in**0.5).requires_grad_()

    return {
        "in_weight": uniform(width, k, fan_in=k),
        "in_bias": uniform(width, fan_in=k),
        "conv_weight": uniform(blocks, width, width, _KERNEL, fan_in=width * _KERNEL),
        "conv_bias": uniform(blocks, width, fan_in=width * _KERNEL),
        "norm_weight": torch.ones(blocks, width, requires_grad=True),
        "norm_bias": torch.zeros(blocks, width, requires_grad=True),
        "out_weight": uniform(m, width, fan_in=width),
        "out_bias": uniform(m, fan_in=width),
    }


def _error(predicted: Tensor, target: Tensor, has: Tensor) -> Tensor:
    """Mean squared error per target frame over the frames that have one."""
    return (predicted - target).square().mean(-1).mul(has).sum() / has.sum().clamp_min(1)
