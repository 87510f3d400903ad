"""The dual HMM: mouth appearance states decoded from speech (paper section 3.1).

Training pairs 50 Hz speech vectors b_n (N, d_S) with mouth appearance vectors c_n (N, d_A), the
25 fps parameters interpolated to 50 Hz. **λA** = (T_A, B_A, π_A) is a full-covariance Gaussian
HMM fitted on the c sequences by Baum–Welch, with posteriors γ_n(k). **λS** shares T_A and π_A;
its Gaussians are re-estimated from the speech with γ as weights (Brand's voice puppetry):
``μ_S,k = Σ_n γ_n(k) s_n / Σ_n γ_n(k)`` and the γ-weighted covariance about it (floored), where
s_n is b_n (``speech_deltas=0``, the paper's λS) or b_n with its deltas (1) and ΔΔ (2); the
covariances are full (the paper) or diagonal (``speech_covariance="diag"``). The
b_S block of λS (``speech_means``, ``speech_covars``) is what the trellis's speech distance
uses. **Allocation**: each training frame goes to the λA state nearest its c_n in Mahalanobis
distance; these groups are the trellis columns. **Decoding** new speech: Viterbi through λS, a
λA state per 50 Hz frame; a state without training frames is replaced by the non-empty state
whose mean is nearest in its metric, and the replacements are counted.

Example:
    >>> import torch
    >>> g = torch.Generator().manual_seed(0)
    >>> labels = (torch.arange(400) // 20) % 2  # two alternating "visemes"
    >>> app = torch.randn(400, 2, generator=g) * 0.1 + labels[:, None] * 3.0
    >>> speech = torch.randn(400, 3, generator=g) * 0.1 - labels[:, None] * 2.0
    >>> dual = DualHMM.fit([app], [speech], n_states=2, seed=0)
    >>> decoded = dual.viterbi(speech[None])
    >>> float((decoded.states[0] == dual.alloc).float().mean())
    1.0
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import torch
from torch import Tensor

from ..core.buffers import BufferModule
from ..core.checks import check_finite, check_shape
from ..core.gaussian import cholesky, gaussian_mstep, mahalanobis, whitening
from ..errors import FitError, InputError
from .features import with_deltas
from .hmm import GaussianHMM

__all__ = ["COVARIANCES", "DIAGONAL_BELOW", "Allocation", "DualHMM", "Decoded", "covariance_form"]

COVARIANCES = ("full", "diag")
"""The forms of λS's covariances: full (the paper) or diagonal."""

DIAGONAL_BELOW = 300
"""Training frames per state below which :func:`covariance_form` chooses diagonal λS covariances."""


def covariance_form(n_pairs: int, n_states: int) -> str:
    """The λS covariance form for ``n_pairs`` training frames in ``n_states`` states: ``"diag"``
    below :data:`DIAGONAL_BELOW` frames per state, else ``"full"``.

    Example:
        >>> covariance_form(2_900, 16), covariance_form(9_000, 16)
        ('diag', 'full')
    """
    return "diag" if n_pairs < DIAGONAL_BELOW * n_states else "full"


class Allocation(NamedTuple):
    """What the trellis needs of a dual HMM: the allocated training frames and each state's metric.

    Attributes:
        speech: (N, ds) the training speech vectors b_n.
        appearance: (N, dc) the training appearance vectors c_n.
        alloc: (N,) long, the λA state of every training frame.
        speech_whitening: (K, ds, ds) W with Σ_S⁻¹ = W Wᵀ per state (λS's b_S block), so that
            ``|(b − b') W_k|²`` is the speech distance under state k.
        app_whitening: (K, dc, dc) the same for λA's covariances.
        spread: (2,) the typical size of the two distances (:attr:`DualHMM.spread`).
    """

    speech: Tensor
    appearance: Tensor
    alloc: Tensor
    speech_whitening: Tensor
    app_whitening: Tensor
    spread: Tensor

    @classmethod
    def from_covariances(
        cls,
        speech: Tensor,
        appearance: Tensor,
        alloc: Tensor,
        speech_covars: Tensor,
        app_covars: Tensor,
        spread: Tensor | None = None,
    ) -> Allocation:
        """Factor each covariance (K, d, d) once into its whitening; ``spread`` defaults to ones.

        Raises:
            InputError: a covariance that is not positive definite.
        """
        speech_w = whitening(cholesky(speech_covars, "speech_covars"))
        app_w = whitening(cholesky(app_covars, "app_covars"))
        return cls(speech, appearance, alloc, speech_w, app_w, appearance.new_ones(2) if spread is None else spread)


class Decoded(NamedTuple):
    """States of a batch of new speech sequences.

    Attributes:
        states: (B, M) long, λA states with empty ones replaced (-1 beyond each length).
        viterbi: (B, M) long, the raw Viterbi states of λS (-1 beyond each length).
        n_fallback: (B,) long, how many frames had an empty state replaced.
        log_prob: (B,) log-probability of each Viterbi path under λS.
    """

    states: Tensor
    viterbi: Tensor
    n_fallback: Tensor
    log_prob: Tensor


def _as_sequences(x: Sequence[Tensor] | Tensor, name: str) -> list[Tensor]:
    seqs = [x] if isinstance(x, Tensor) and x.dim() == 2 else list(x)
    if not seqs:
        raise InputError(f"{name}: no sequences given")
    for i, s in enumerate(seqs):
        check_shape(s, ["T", "D"], f"{name}[{i}]")
        check_finite(s, f"{name}[{i}]")
    return seqs


class DualHMM(BufferModule):
    """λA on mouth appearance, λS on speech sharing λA's chain, and the training-frame allocation.

    Submodules:
        appearance: :class:`~facetorch.speech.hmm.GaussianHMM` λA over c (dimension dc).
        speech: :class:`~facetorch.speech.hmm.GaussianHMM` λS over b_S and its deltas (dimension
            ds · (1 + ``speech_deltas``)), same π and T.

    Buffers:
        train_app: (N, dc) the training appearance vectors c_n (50 Hz, all sequences concatenated).
        train_speech: (N, ds) the paired speech vectors b_n.
        alloc: (N,) long, the λA state each training frame is allocated to.
        fallback: (K,) long, the state each state is replaced by at decoding (itself if non-empty).
        spread: (2,) the mean squared Mahalanobis distance of the training frames to their
            allocated state, for speech (under λS) and for appearance (under λA): the typical
            size of the trellis's two distances, used to put them on one scale.
    """

    train_app: Tensor
    train_speech: Tensor
    alloc: Tensor
    fallback: Tensor
    spread: Tensor

    def __init__(self, appearance: GaussianHMM, speech: GaussianHMM, train_app: Tensor, train_speech: Tensor) -> None:
        super().__init__()
        self.appearance = appearance
        self.speech = speech
        self.register_buffer("train_app", train_app)
        self.register_buffer("train_speech", train_speech)
        self.register_buffer("alloc", torch.zeros(0, dtype=torch.long))
        self.register_buffer("fallback", torch.zeros(0, dtype=torch.long))
        self.register_buffer("spread", torch.ones(2, dtype=train_app.dtype))
        if train_app.numel():
            self._allocate()

    @classmethod
    def from_state(cls, state_dict: dict[str, Tensor]) -> DualHMM:
        """Rebuild a model from its ``state_dict()`` (the allocation is loaded, not recomputed)."""

        def sub(p):
            return {k[len(p) :]: v for k, v in state_dict.items() if k.startswith(p)}

        z = state_dict["train_app"].new_zeros(0, 0)
        model = cls(GaussianHMM.from_state(sub("appearance.")), GaussianHMM.from_state(sub("speech.")), z, z)
        model.load_state_dict(state_dict)
        return model

    @property
    def n_states(self) -> int:
        """Number of states K."""
        return int(self.appearance.means.shape[0])

    @property
    def speech_deltas(self) -> int:
        """Orders of deltas λS observes beside b_S (0: b_S alone, as the paper; 2: Δ and ΔΔ)."""
        return self.speech.n_features // max(self.train_speech.shape[1], 1) - 1

    @property
    def speech_means(self) -> Tensor:
        """(K, ds) λS's state means of b_S alone (the b_S block of its means)."""
        return self.speech.means[:, : self.train_speech.shape[1]]

    @property
    def speech_covars(self) -> Tensor:
        """(K, ds, ds) λS's state covariances of b_S alone (the marginal block; the trellis's Σ_S)."""
        ds = self.train_speech.shape[1]
        return self.speech.covars[:, :ds, :ds]

    def speech_observations(self, speech: Tensor, lengths: Tensor | None = None) -> Tensor:
        """(B, M, ds) b_S → (B, M, ds · (1 + speech_deltas)), what λS observes (deltas per sequence)."""
        return with_deltas(speech, self.speech_deltas, lengths)

    @property
    def counts(self) -> Tensor:
        """(K,) long, training frames allocated to each state."""
        return torch.bincount(self.alloc, minlength=self.n_states)

    @classmethod
    def fit(
        cls,
        appearance: Sequence[Tensor] | Tensor,
        speech: Sequence[Tensor] | Tensor,
        n_states: int = 16,
        n_iter: int = 50,
        tol: float = 1e-3,
        seed: int = 0,
        covar_floor: float = 1e-3,
        speech_deltas: int = 0,
        speech_covariance: str = "full",
        progress: bool = False,
    ) -> DualHMM:
        """Fit λA on appearance sequences, then λS from the paired speech, then allocate.

        Args:
            appearance: sequences of mouth appearance parameters, each (T_i, dc) at 50 Hz.
            speech: the paired speech parameter sequences, each (T_i, ds), same lengths.
            n_states: number of HMM states V.
            n_iter, tol, seed, covar_floor, progress: Baum–Welch settings of λA
                (:meth:`facetorch.speech.hmm.GaussianHMM.fit`); ``covar_floor`` floors λS too.
            speech_deltas: orders of deltas of the speech λS observes besides it: 0 (default)
                none, the paper's λS; 1 Δ; 2 Δ and ΔΔ (see the module docstring).
            speech_covariance: λS's covariances, one of :data:`COVARIANCES`: ``"full"`` (the
                paper) or ``"diag"`` (each feature's γ-weighted variance, floored alike).

        Returns:
            the model in the appearance's dtype: speech of another dtype is cast to it, as
            :meth:`viterbi` casts new speech to the model's.

        Raises:
            InputError: if the sequences do not pair up, hold NaN, or the appearance
                sequences differ in dtype; an unknown ``speech_covariance``.
            FitError: if there are fewer frames than states.
        """
        if speech_deltas not in (0, 1, 2):
            raise InputError(f"speech_deltas must be 0, 1 or 2, got {speech_deltas}")
        if speech_covariance not in COVARIANCES:
            raise InputError(f"speech_covariance must be one of {', '.join(COVARIANCES)}, got {speech_covariance!r}")
        app = _as_sequences(appearance, "appearance")
        dtypes = {a.dtype for a in app}
        if len(dtypes) > 1:
            raise InputError(f"appearance sequences must share one dtype, got {sorted(map(str, dtypes))}")
        sp = [s.to(app[0].dtype) for s in _as_sequences(speech, "speech")]
        if len(app) != len(sp) or any(a.shape[0] != s.shape[0] for a, s in zip(app, sp, strict=True)):
            raise InputError(
                f"appearance and speech sequences must pair up one to one, got lengths "
                f"{[a.shape[0] for a in app]} and {[s.shape[0] for s in sp]}"
            )
        train_app, train_speech = torch.cat(app), torch.cat(sp)
        if train_app.shape[0] < n_states:
            raise FitError(f"{train_app.shape[0]} training frames cannot fit {n_states} HMM states")
        lam_a = GaussianHMM.fit(
            app, n_states=n_states, n_iter=n_iter, tol=tol, seed=seed, covar_floor=covar_floor, progress=progress
        )
        gamma = torch.cat([lam_a.posteriors(a[None])[0] for a in app])  # (N, K)
        observed = torch.cat([with_deltas(s[None], speech_deltas)[0] for s in sp])  # (N, ds · (1 + deltas))
        means, covars = gaussian_mstep(observed, gamma, covar_floor, diagonal=speech_covariance == "diag")
        lam_s = GaussianHMM(lam_a.log_pi.clone(), lam_a.log_T.clone(), means, covars)
        return cls(lam_a, lam_s, train_app, train_speech)

    def _allocate(self) -> None:
        """Allocate training frames to their nearest λA state; compute the fallback map."""
        app_chol = cholesky(self.appearance.covars, "appearance covars")
        d = mahalanobis(self.train_app, self.appearance.means, app_chol)
        self.alloc = d.argmin(1)
        counts = torch.bincount(self.alloc, minlength=self.n_states)
        # distance from state k's mean to every state j's mean, in state k's metric; non-empty j only
        between = mahalanobis(self.appearance.means, self.appearance.means, app_chol).T
        between = torch.where(counts[None] > 0, between, torch.inf)
        self.fallback = torch.where(counts > 0, torch.arange(self.n_states), between.argmin(1))
        rows = torch.arange(self.alloc.numel())
        speech_chol = cholesky(self.speech_covars, "speech covars")
        speech = mahalanobis(self.train_speech, self.speech_means, speech_chol)[rows, self.alloc]
        self.spread = torch.stack([speech.mean(), d[rows, self.alloc].mean()])

    def allocation(self) -> Allocation:
        """The training frames, their states and metrics, for :func:`facetorch.animation.trellis.trellis`."""
        return Allocation.from_covariances(
            self.train_speech, self.train_app, self.alloc, self.speech_covars, self.appearance.covars, self.spread
        )

    def viterbi(self, speech: Tensor, lengths: Tensor | None = None) -> Decoded:
        """Viterbi through λS (of b_S and its deltas), then empty states replaced by their fallback.

        Args:
            speech: (B, M, ds) speech parameters b_S of new audio at 50 Hz.
            lengths: (B,) long valid lengths (default: all M).

        Returns:
            :class:`Decoded` with ``states`` ready for the trellis.
        """
        check_shape(speech, ["B", "M", str(self.train_speech.shape[1])], "speech")
        path, log_prob = self.speech.viterbi(self.speech_observations(speech, lengths), lengths)
        states = torch.where(path >= 0, self.fallback[path.clamp(min=0)], path)
        n_fallback = ((states != path) & (path >= 0)).sum(1)
        return Decoded(states, path, n_fallback, log_prob)
