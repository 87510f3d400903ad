r"""Hidden Markov models with full-covariance Gaussian emissions: :class:`GaussianHMM`.

A model λ = (π, A, {μ_k, Σ_k}) of K states emits a D-dimensional frame from the Gaussian of its
state (:func:`facetorch.core.gaussian.gaussian_log_prob`); its recursions are those of
:mod:`facetorch.speech.recursions` (:func:`forward_backward`, :func:`viterbi`, re-exported here).
Sequences are a padded (B, T, D) tensor with ``lengths`` (B,), one (T, D) sequence, or a list.

**Baum–Welch** (:meth:`GaussianHMM.fit`): k-means++ initial means from a seed, the data
covariance for every state, uniform π and A; then EM. Covariances are kept ⪰ ``covar_floor`` ·
diag(σ²), σ² the per-feature variance of the training frames (the exact constrained maximiser,
so EM stays monotone). A state with less than one frame of posterior mass is re-seeded at the
frames the model explains worst; the last M-step never re-seeds.

Example:
    >>> import torch
    >>> x = torch.cat([torch.zeros(50, 2), torch.full((50, 2), 5.0)]) + 0.1 * torch.randn(100, 2)
    >>> model = GaussianHMM.fit(x, n_states=2, seed=0)
    >>> path, log_prob = model.viterbi(x)
    >>> bool((path[0, :50] == path[0, 0]).all() and (path[0, 50:] != path[0, 0]).all())
    True
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import torch
from torch import Tensor, nn

from ..core.checks import check_shape
from ..core.gaussian import gaussian_log_prob, gaussian_mstep
from ..errors import FitError, InputError
from .recursions import ForwardBackward, forward_backward, forward_log_likelihood, viterbi

__all__ = [
    "ForwardBackward",
    "FitMonitor",
    "GaussianHMM",
    "forward_backward",
    "viterbi",
]


@dataclass
class FitMonitor:
    """What happened during :meth:`GaussianHMM.fit` (JSON-able through :meth:`to_dict`)."""

    log_likelihood: list[float] = field(default_factory=list)
    """Total log-likelihood of the training data before each M-step (the E-step's)."""
    n_frames: int = 0
    converged: bool = False
    """The per-frame gain fell below ``tol`` before ``n_iter`` iterations, measured only across
    an M-step that re-seeded nothing. A negative gain counts as below ``tol``, as in hmmlearn's
    ``ConvergenceMonitor``: such an EM step cannot lower the likelihood beyond rounding. Unlike
    hmmlearn, running out of iterations does not count as converging."""
    reseeded: list[list[int]] = field(default_factory=list)
    """Per iteration, the states re-seeded after its M-step (never after the last one)."""

    def to_dict(self) -> dict:
        return asdict(self)


def _batch(
    x: Tensor | Sequence[Tensor],
    lengths: Tensor | Sequence[int] | None,
    n_features: int | None,
    dtype: torch.dtype | None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Padded frames (B, T, D), lengths (B,) and valid mask (B, T) from any accepted input."""
    if isinstance(x, Tensor):
        if x.dim() == 2:
            x = x[None]
        check_shape(x, ["B", "T", "D" if n_features is None else str(n_features)], "x")
        if lengths is None:
            lengths = torch.full((x.shape[0],), x.shape[1], dtype=torch.long)
    else:
        seqs = list(x)
        if not seqs:
            raise InputError("x holds no sequences")
        for i, s in enumerate(seqs):
            check_shape(s, ["T", "D" if n_features is None else str(n_features)], f"x[{i}]")
        if lengths is not None:
            raise InputError("lengths must be None when x is a list of sequences")
        lengths = torch.tensor([len(s) for s in seqs], dtype=torch.long)
        x = nn.utils.rnn.pad_sequence([torch.as_tensor(s) for s in seqs], batch_first=True)
    lengths = torch.as_tensor(lengths, dtype=torch.long, device=x.device)
    check_shape(lengths, [str(x.shape[0])], "lengths")
    if x.shape[1] == 0 or bool((lengths < 1).any()) or bool((lengths > x.shape[1]).any()):
        raise InputError(
            f"every sequence needs at least one frame and lengths within [1, {x.shape[1]}], got {lengths.tolist()}"
        )
    if not x.is_floating_point():
        x = x.float()
    if dtype is not None:
        x = x.to(dtype)
    valid = torch.arange(x.shape[1], device=x.device) < lengths[:, None]
    if not bool(valid.all()):
        x = torch.where(valid[..., None], x, 0)
    if not bool(torch.stack([x.amax(), x.amin()]).isfinite().all()):  # max and min propagate NaN
        bad = ~torch.isfinite(x).all(-1)
        raise InputError(f"x holds {int(bad.sum())} frames with NaN or infinite features")
    return x, lengths, valid


def _kmeans(x: Tensor, k: int, generator: torch.Generator, n_iter: int = 25) -> Tensor:
    """k-means++ seeding (Arthur & Vassilvitskii 2007) and Lloyd iterations: centres (k, D)."""
    n = x.shape[0]
    centres = x[torch.randint(n, (1,), generator=generator)]
    d2 = (x - centres).square().sum(-1)
    for _ in range(1, k):
        p = d2 if bool(d2.sum() > 0) else torch.ones_like(d2)
        pick = x[torch.multinomial(p, 1, generator=generator)]
        centres = torch.cat([centres, pick])
        d2 = torch.minimum(d2, (x - pick).square().sum(-1))
    for _ in range(n_iter):
        assign = torch.cdist(x, centres).argmin(1)
        counts = torch.bincount(assign, minlength=k)
        sums = torch.zeros_like(centres).index_add_(0, assign, x)
        moved = torch.where(counts[:, None] > 0, sums / counts.clamp_min(1)[:, None], centres)
        if bool((moved == centres).all()):
            break
        centres = moved
    return centres


class GaussianHMM(nn.Module):
    """A hidden Markov model with full-covariance Gaussian emissions.

    Buffers:
        log_pi: (K,) log initial state probabilities.
        log_T: (K, K) log transition probabilities, row i = from state i.
        means: (K, D) state means.
        covars: (K, D, D) state covariances.

    Construct with :meth:`fit`; from parameters, ``GaussianHMM(log_pi, log_T, means, covars)``
    (e.g. the dual HMM's λS); with :meth:`empty` (K, D), then ``load_state_dict``; or with
    :meth:`from_state`. After :meth:`fit`, ``monitor`` is the :class:`FitMonitor` of the run
    (not part of the state).

    Sequences are passed as a padded tensor (B, T, D) with ``lengths`` (B,), a single
    sequence (T, D), or a list of (T_i, D) tensors.

    Example:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> states = torch.arange(300) // 20 % 3                         # blocks of 20 frames
        >>> x = torch.tensor([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]])[states] + torch.randn(300, 2, generator=g)
        >>> model = GaussianHMM.fit(x, n_states=3, seed=0)
        >>> path, log_prob = model.viterbi(x)
        >>> path.shape, model.posteriors(x).shape
        (torch.Size([1, 300]), torch.Size([1, 300, 3]))
        >>> label = path[0, [10, 30, 50]]                  # the decoded names of true states 0, 1, 2
        >>> int((path[0] == label[states]).sum()), model.monitor.converged    # frames decoded right
        (299, True)
    """

    log_pi: Tensor
    log_T: Tensor
    means: Tensor
    covars: Tensor

    def __init__(self, log_pi: Tensor, log_T: Tensor, means: Tensor, covars: Tensor) -> None:
        super().__init__()
        check_shape(means, ["K", "D"], "means")
        k, d = means.shape
        check_shape(log_pi, [str(k)], "log_pi")
        check_shape(log_T, [str(k), str(k)], "log_T")
        check_shape(covars, [str(k), str(d), str(d)], "covars")
        self.register_buffer("log_pi", log_pi)
        self.register_buffer("log_T", log_T)
        self.register_buffer("means", means)
        self.register_buffer("covars", covars)
        self.monitor = FitMonitor()

    @classmethod
    def empty(cls, n_states: int, n_features: int, dtype: torch.dtype | None = None) -> GaussianHMM:
        """A model of the given size (uniform chain, unit Gaussians at 0), to ``load_state_dict`` into."""
        flat = torch.full((n_states,), -math.log(n_states), dtype=dtype)
        eye = torch.eye(n_features, dtype=dtype).expand(n_states, n_features, n_features)
        return cls(
            flat, flat.expand(n_states, n_states).clone(), torch.zeros(n_states, n_features, dtype=dtype), eye.clone()
        )

    @classmethod
    def from_state(cls, state_dict: dict[str, Tensor]) -> GaussianHMM:
        """Rebuild a model from its ``state_dict()``."""
        k, d = state_dict["means"].shape
        model = cls.empty(k, d, dtype=state_dict["means"].dtype)
        model.load_state_dict(state_dict)
        return model

    @property
    def n_states(self) -> int:
        return self.means.shape[0]

    @property
    def n_features(self) -> int:
        return self.means.shape[1]

    @classmethod
    @torch.no_grad()
    def fit(
        cls,
        x: Tensor | Sequence[Tensor],
        lengths: Tensor | Sequence[int] | None = None,
        n_states: int = 16,
        n_iter: int = 50,
        tol: float = 1e-3,
        seed: int = 0,
        covar_floor: float = 1e-3,
        progress: bool = False,
    ) -> GaussianHMM:
        """Baum–Welch on many sequences (see the module docstring for initialisation and floor).

        Args:
            x: (B, T, D) padded frames with ``lengths``, one (T, D) sequence, or a list of (T_i, D).
            lengths: (B,) frames per sequence, None for all T.
            n_states: K.
            n_iter: maximum number of EM iterations.
            tol: stop when the mean log-likelihood per frame improves by less than this (or
                falls) across an M-step that re-seeded no state (see :class:`FitMonitor`).
            seed: seeds the k-means++ initialisation.
            covar_floor: relative covariance floor, > 0.
            progress: show a tqdm bar over iterations.

        Returns:
            The model after the last M-step, which never re-seeds (so it explains the data at
            least as well as the last likelihood in ``monitor``); ``monitor`` says how it went.

        Raises:
            InputError: malformed frames or lengths, NaN, or bad arguments.
            FitError: fewer valid frames than states.
        """
        if n_states < 1 or n_iter < 0 or covar_floor <= 0:
            raise InputError(
                f"need n_states >= 1, n_iter >= 0, covar_floor > 0; got {n_states}, {n_iter}, {covar_floor}"
            )
        x, lengths, valid = _batch(x, lengths, None, None)
        frames = x[valid]
        if frames.shape[0] < n_states:
            raise FitError(f"{frames.shape[0]} frames cannot fit {n_states} states")
        generator = torch.Generator().manual_seed(seed)
        means = _kmeans(frames, n_states, generator)
        pooled = gaussian_mstep(frames, torch.ones_like(frames[:, :1]), covar_floor)[1]
        model = cls.empty(n_states, frames.shape[1], dtype=x.dtype)
        model.means.copy_(means)
        model.covars.copy_(pooled.expand_as(model.covars))
        monitor = FitMonitor(n_frames=frames.shape[0])
        steps = range(n_iter)
        if progress:
            from tqdm.auto import tqdm

            steps = tqdm(steps, desc="Baum-Welch", unit="iter")
        for step in steps:
            log_b = model.log_emission(x)
            fb = forward_backward(model.log_pi, model.log_T, log_b, lengths)
            history = monitor.log_likelihood
            history.append(float(fb.log_likelihood.double().sum()))
            # a re-seed may lower the likelihood: the gain after one says nothing about convergence
            monitor.converged = (
                len(history) > 1 and not monitor.reseeded[-1] and history[-1] - history[-2] < tol * monitor.n_frames
            )
            last = monitor.converged or step == n_iter - 1
            gamma = fb.log_gamma.exp()
            model.log_pi.copy_((gamma[:, 0].sum(0) / gamma.shape[0]).log())
            counts = fb.xi_sum.sum(0)
            rows = counts.sum(1, keepdim=True)
            model.log_T.copy_(torch.where(rows > 0, counts / rows, 1 / n_states).log())
            weights = gamma[valid]
            means, covars = gaussian_mstep(frames, weights, covar_floor)
            dead = ((weights.sum(0) < 1) & (not last)).nonzero()[:, 0]  # the last M-step is plain EM
            if len(dead):
                worst = log_b[valid].amax(-1).argsort()[: len(dead)]
                means[dead] = frames[worst]
                covars[dead] = pooled
                model.log_T[dead] = -math.log(n_states)
            monitor.reseeded.append(dead.tolist())
            model.means.copy_(means)
            model.covars.copy_(covars)
            if monitor.converged:
                break
        model.monitor = monitor
        return model

    def log_emission(self, x: Tensor) -> Tensor:
        """log b (..., K) of frames x (..., D)."""
        return gaussian_log_prob(x.to(self.means.dtype), self.means, self.covars)

    def _prepare(self, x: Tensor | Sequence[Tensor], lengths: Tensor | Sequence[int] | None) -> tuple[Tensor, Tensor]:
        x, lengths, _ = _batch(x, lengths, self.n_features, self.means.dtype)
        return self.log_emission(x), lengths

    def log_likelihood(self, x: Tensor | Sequence[Tensor], lengths: Tensor | Sequence[int] | None = None) -> Tensor:
        """log P(x | λ) (B,) of each sequence."""
        log_b, lengths = self._prepare(x, lengths)
        return forward_log_likelihood(self.log_pi, self.log_T, log_b, lengths)

    def viterbi(
        self, x: Tensor | Sequence[Tensor], lengths: Tensor | Sequence[int] | None = None
    ) -> tuple[Tensor, Tensor]:
        """Viterbi paths (B, T) (−1 beyond each length) and their log-probabilities (B,)."""
        log_b, lengths = self._prepare(x, lengths)
        return viterbi(self.log_pi, self.log_T, log_b, lengths)

    def posteriors(self, x: Tensor | Sequence[Tensor], lengths: Tensor | Sequence[int] | None = None) -> Tensor:
        """State posteriors γ (B, T, K); 0 beyond each length."""
        log_b, lengths = self._prepare(x, lengths)
        return forward_backward(self.log_pi, self.log_T, log_b, lengths).log_gamma.exp()

    def extra_repr(self) -> str:
        return f"n_states={self.n_states}, n_features={self.n_features}"
