"""Lip-sync evaluation on a held-out recording, against baselines measured in the same run.

:func:`evaluate` drives a model with the held-out audio alone, each clip of the corpus on its own
(its speech analysed alone, its trellis run alone), and compares its mouth with the recording's,
frame by frame at the video rate on the frames with usable landmarks (pooled over the clips,
and per clip in ``clip_opening_r``), in the
mouth model's aligned frame (rigid alignment: head motion does not count, the opening does).
Metrics: ``opening_r`` (Pearson r of the mouth opening), ``landmark_px`` / ``landmark_rel``
(mean distance of the 20 mouth points, in px and over the mean mouth width), ``c_r`` /
``c_r_mean`` (r of each mouth appearance component), ``opening_spread`` (the standard deviation of
the predicted opening over the recording's: 1 when the mouth moves as much as the person's, below
when a method averages mouths). Methods: both trellises and, fed the same
lag-aligned speech and trained on the same pairs, the baselines ``mean`` (c = 0),
``state_means`` (each λS Viterbi state's γ-weighted mean c), ``nearest`` (the training frame
nearest in b_S) and ``ridge`` (ridge regression from ±3 frames of b_S, penalty by 5-fold
cross-validation); with the phones extra also the untrained ``phone_table`` (each recognised
phone's fixed openness, :func:`~facetorch.speech.phones.openness`, of the raw speech), which
has an opening only: its landmark, c and spread scores are NaN (its openness has no scale of a mouth's).

Example:
    >>> import torch
    >>> y = torch.randn(20, generator=torch.Generator().manual_seed(0))
    >>> round(float(pearson(y, 2 * y + 1)), 4)
    1.0
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field

import torch
from torch import Tensor

from .appearance.shape import inside_image, procrustes
from .core.rates import SPEECH_RATE, resample_frames
from .core.ridge import RidgeRegression, context_stack
from .errors import InputError
from .io.corpus import SAMPLE_RATE, Corpus
from .io.layout import mouth_opening
from .model import DP_BEAM, TalkingHead
from .speech.phones import openness, phones_available

__all__ = [
    "MethodScores",
    "Evaluation",
    "evaluate",
    "pearson",
    "state_means",
    "BASELINES",
    "baselines_available",
]

BASELINES = ("mean", "state_means", "nearest", "ridge", "phone_table")
"""Every baseline; ``phone_table`` needs the phones extra (:func:`baselines_available`)."""
OPENING_ONLY = ("phone_table",)
"""Baselines that predict a mouth opening, not a mouth: scored by opening r alone."""


def baselines_available() -> tuple[str, ...]:
    """The :data:`BASELINES` this installation scores (all but ``phone_table`` without the phones extra)."""
    return BASELINES if phones_available() else tuple(b for b in BASELINES if b != "phone_table")


CONTEXT = 3
"""Frames either side of each speech frame that the ``ridge`` baseline reads (±60 ms)."""


def pearson(a: Tensor, b: Tensor) -> Tensor:
    """Pearson correlation along the first dimension.

    Args:
        a, b: (T, ...) paired samples.

    Returns:
        (...) correlation; 0 where either side is constant (varies by no more than the
        float rounding of its values, which the centring itself leaves behind).

    Example:
        >>> pearson(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([2.0, 4.0, 7.0])).round(decimals=4)
        tensor(0.9934)
        >>> pearson(torch.full((7,), 0.1), torch.arange(7.0))
        tensor(0.)
    """
    (a, a_varies), (b, b_varies) = _centred(a), _centred(b)
    den = (a.square().sum(0) * b.square().sum(0)).sqrt()
    return torch.where(
        a_varies & b_varies, (a * b).sum(0) / den.clamp(min=torch.finfo(a.dtype).tiny), torch.zeros_like(den)
    )


def _centred(x: Tensor) -> tuple[Tensor, Tensor]:
    """``x − mean`` along the first dimension, and where it varies beyond rounding: (T, ...), (...) bool."""
    centred = x - x.mean(0)
    rounding = 4 * torch.finfo(x.dtype).eps * x.abs().amax(0) * x.shape[0] ** 0.5
    return centred, centred.square().sum(0).sqrt() > rounding


@dataclass
class MethodScores:
    """Scores of one method (see the module docstring)."""

    opening_r: float
    landmark_px: float
    landmark_rel: float
    c_r_mean: float
    c_r: list[float] = field(default_factory=list)
    opening_spread: float = float("nan")


@dataclass
class Evaluation:
    """Scores of every method on one held-out recording."""

    scores: dict[str, MethodScores]
    n_frames: int
    n_fallback: dict[str, int]
    ridge_alpha: float
    clips: list[str] = field(default_factory=list)
    clip_opening_r: dict[str, list[float]] = field(default_factory=dict)
    """Per method, the opening r of each clip of :attr:`clips` (those with 3 usable frames or more)."""

    def table(self) -> str:
        """A plain-text table, one row per method (best model row first); ``—`` where a method has no score."""
        head = f"{'method':<13} {'opening r':>9} {'mouth px':>9} {'/ width':>8} {'c r':>6} {'spread':>6}"
        rows = [head, "-" * len(head)]
        for name, s in self.scores.items():
            cells = [_cell(s.landmark_px, 9, 2), _cell(s.landmark_rel, 8, 3), _cell(s.c_r_mean, 6, 3)]
            cells.append(_cell(s.opening_spread, 6, 2))
            rows.append(f"{name:<13} {s.opening_r:>9.3f} " + " ".join(cells))
        return "\n".join(rows)

    def to_json(self) -> str:
        """All figures as JSON (``null`` where a method has no score)."""
        return json.dumps(_nan_to_none(asdict(self)), indent=2)


def _cell(value: float, width: int, digits: int) -> str:
    return f"{'—':>{width}}" if math.isnan(value) else f"{value:>{width}.{digits}f}"


def _nan_to_none(value: object) -> object:
    """``value`` with every NaN float (nested in dicts and lists) replaced by None, for strict JSON."""
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, dict):
        return {k: _nan_to_none(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_nan_to_none(v) for v in value]
    return value


def _scores(c: Tensor, head: TalkingHead, truth_shape: Tensor, truth_c: Tensor) -> MethodScores:
    shape, _ = head.mouth.appearance.decode(c)
    width = (truth_shape[:, 6] - truth_shape[:, 0]).norm(dim=-1).mean()
    dist = (shape - truth_shape).norm(dim=-1).mean()
    per_c = pearson(c, truth_c)
    opening, truth = mouth_opening(shape), mouth_opening(truth_shape)
    return MethodScores(
        opening_r=float(pearson(opening, truth)),
        landmark_px=float(dist),
        landmark_rel=float(dist / width),
        c_r_mean=float(per_c.mean()),
        c_r=[round(float(v), 4) for v in per_c],
        opening_spread=float(opening.std() / truth.std()) if bool(_centred(truth)[1]) else float("nan"),
    )


def state_means(head: TalkingHead) -> Tensor:
    """(K, k) the γ-weighted mean of the training c in every λA state.

    These are λA's means when λA observes all of this c (``hmm_sigma=0``).
    """
    runs = head.dual.train_app.split(head.run_lengths.tolist())
    gamma = torch.cat([head.dual.appearance.posteriors(r[None])[0] for r in runs])  # (N, K)
    return (gamma.T @ head.train_c) / gamma.sum(0).clamp_min(torch.finfo(gamma.dtype).tiny)[:, None]


def _ridge_training_pairs(head: TalkingHead) -> tuple[Tensor, Tensor]:
    """Context-stacked training speech and the paired c, stacking within each training run."""
    runs = head.dual.train_speech.split(head.run_lengths.tolist())
    return torch.cat([context_stack(r, CONTEXT) for r in runs]), head.train_c


def evaluate(
    head: TalkingHead,
    corpus: Corpus,
    weight: float = 1.0,
    window: int = 5,
    baselines: bool = True,
    beam: int | None = DP_BEAM,
) -> Evaluation:
    """Drive the model with a held-out corpus's audio and score its mouth against the recording.

    Args:
        head: a trained model.
        corpus: a held-out recording of the same speaker with landmarks.
        weight, window, beam: the ``dp`` trellis weight, the smoothing window and the ``dp`` beam
            (as in :meth:`TalkingHead.animate`; None: the exact programme).
        baselines: also score :func:`baselines_available`.

    Returns:
        :class:`Evaluation` (``paper`` and ``dp`` rows first).

    Raises:
        InputError: if the corpus has fewer than 3 usable frames, another frame rate or frame size.
    """
    if abs(corpus.fps - head.fps) > 1e-6:
        raise InputError(f"held-out corpus is at {corpus.fps} fps, the model at {head.fps} fps")
    if tuple(corpus.size) != head.size:
        raise InputError(
            f"held-out corpus frames are {corpus.size[1]}x{corpus.size[0]}, the model's {head.size[1]}x{head.size[0]}"
        )
    mouth = head.mouth
    points = corpus.landmarks[:, mouth.indices].float()
    usable = corpus.valid.bool() & inside_image(points, corpus.size)
    frames = usable.nonzero().squeeze(1)
    if frames.numel() < 3:
        raise InputError(f"held-out corpus has {frames.numel()} usable frames; need at least 3")
    truth_c = mouth.encode(corpus.frames, corpus.landmarks[frames].float(), rows=frames)[0]
    truth_shape = procrustes(points[frames], mouth.mean_shape)[0]
    ridge = RidgeRegression.fit(*_ridge_training_pairs(head)) if baselines else None
    means = state_means(head) if baselines else None
    results: dict[str, list[Tensor]] = {}
    fallback: dict[str, int] = {"paper": 0, "dp": 0}
    driven: list[tuple[str, Tensor]] = []  # each clip driven: its name and its rows among `frames`
    offset = 0
    for i, clip in enumerate(corpus.clips):
        rows = usable[clip.start : clip.end].nonzero().squeeze(1)
        wave, at = corpus.clip_audio(i), torch.arange(offset, offset + rows.numel())
        offset += rows.numel()
        if rows.numel() == 0 or wave.numel() < max(SAMPLE_RATE / head.fps, SAMPLE_RATE // SPEECH_RATE):
            continue  # nothing to score, or too short to analyse
        driven.append((clip.name, at))
        for name, c in _clip_results(
            head, wave, clip.n_frames, rows, weight, window, beam, ridge, means, fallback
        ).items():
            results.setdefault(name, []).append(c)
    keep = torch.cat([at for _, at in driven])
    truth_c, truth_shape = truth_c[keep], truth_shape[keep]
    pooled = {name: torch.cat(parts) for name, parts in results.items()}
    scores = {
        name: _opening_scores(c[:, 0], truth_shape) if name in OPENING_ONLY else _scores(c, head, truth_shape, truth_c)
        for name, c in pooled.items()
    }
    sizes = [at.numel() for _, at in driven]
    per_clip = {
        name: [
            _opening_r(part, head, truth, name in OPENING_ONLY)
            for part, truth in zip(c.split(sizes), truth_shape.split(sizes), strict=True)
            if part.shape[0] >= 3
        ]
        for name, c in pooled.items()
    }
    alpha = float("nan") if ridge is None else ridge.alpha
    names = [name for name, at in driven if at.numel() >= 3]
    return Evaluation(scores, int(keep.numel()), fallback, alpha, names, per_clip)


def _opening_r(c: Tensor, head: TalkingHead, truth_shape: Tensor, opening_only: bool = False) -> float:
    """Mouth-opening correlation of parameters c (T, k), or of an opening (T, 1), with the true shapes (T, 20, 2)."""
    opening = c[:, 0] if opening_only else mouth_opening(head.mouth.appearance.decode(c)[0])
    return float(pearson(opening, mouth_opening(truth_shape)))


def _opening_scores(opening: Tensor, truth_shape: Tensor) -> MethodScores:
    """Scores of a predicted opening (T,): its r; no landmarks or c to score (NaN)."""
    nan = float("nan")
    return MethodScores(float(pearson(opening, mouth_opening(truth_shape))), nan, nan, nan)


def _clip_results(
    head: TalkingHead,
    wave: Tensor,
    n_video: int,
    rows: Tensor,
    weight: float,
    window: int,
    beam: int | None,
    ridge: RidgeRegression | None,
    means: Tensor | None,
    fallback: dict[str, int],
) -> dict[str, Tensor]:
    """Every method's mouth c (R, k) on one clip's usable frames ``rows``; adds to ``fallback``."""
    b_s = head.speech_parameters(wave)

    def at_video(c50: Tensor) -> Tensor:
        return resample_frames(c50, SPEECH_RATE, head.fps, n_out=n_video)[rows]

    results: dict[str, Tensor] = {}
    for method in ("paper", "dp"):
        anim = head.animate_speech(b_s, n_video, method, weight=weight, window=window, beam=beam)
        results[method] = anim.mouth_c[rows]
        fallback[method] += anim.n_fallback
    if ridge is not None and means is not None:
        b_s = head.aligned(b_s)  # the baselines see the speech exactly as the model does
        decoded = head.dual.viterbi(b_s)
        results["mean"] = torch.zeros_like(results["dp"])
        results["state_means"] = at_video(means[decoded.states[0]])
        nearest = torch.cdist(b_s[0], head.dual.train_speech).argmin(1)
        results["nearest"] = at_video(head.train_c[nearest])
        results["ridge"] = at_video(ridge(context_stack(b_s[0], CONTEXT)))
        if phones_available():
            results["phone_table"] = at_video(openness(wave)[:, None])  # the raw speech: no lag, no training
    return results
