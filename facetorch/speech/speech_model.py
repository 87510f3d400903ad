"""The speech model: waveform → speech parameters b_S (eq. 4–5), and the mouth map that reads them.

:class:`SpeechModel` analyses speech (:mod:`facetorch.speech.features`: log mel energies or
MFCCs, CMN'd per utterance by :mod:`facetorch.speech.cmn`, and/or phone classes), projects each
frame on a speech PCA (the paper's b_S), and optionally maps the PCA's b over ±``context``
frames onto the mouth parameters c it was paired with in training (:meth:`SpeechModel.with_mouth_map`,
fitted after the audio-visual lag: a dilated convolution net, :mod:`facetorch.speech.mouth_net`,
or ridge regression), so that each b_S frame is the speech's prediction of the mouth. The dual
HMM and the trellis then compare mouths, not spectra.

Example:
    >>> import torch
    >>> wave = torch.randn(32000, dtype=torch.float64)  # 1 s at 32 kHz
    >>> model = SpeechModel.fit(wave, n_components=4, kind="fbank")
    >>> model(wave).shape
    torch.Size([1, 51, 4])
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import torch

from ..core.buffers import BufferModule
from ..core.pca import PCA
from ..core.rates import SAMPLE_RATE
from ..core.ridge import RidgeRegression, context_stack
from ..errors import FitError, InputError
from .cmn import cepstral_mean_norm, frame_mask, silence_offset, speech_activity
from .features import FBANK_MELS, MFCC, LogMel, n_speech_frames
from .mouth_net import DILATIONS, ConvMouthMap

__all__ = [
    "SPEECH_KINDS",
    "MOUTH_CONTEXT",
    "MOUTH_MAPS",
    "MOUTH_MAP",
    "default_context",
    "mouth_map_dims",
    "SpeechModel",
]


SPEECH_KINDS = ("fbank", "mfcc", "phones", "mfcc+phones", "fbank+phones")
"""What :class:`SpeechModel` analyses: CMN'd log mel energies (``fbank``, :class:`LogMel`) or CMN'd
MFCCs (the paper), phone-class indicators (:func:`facetorch.speech.phones.phone_features`, the
``phones`` extra), or a spectrum and the phones side by side."""

MOUTH_CONTEXT = 8
"""Frames either side (±160 ms) that the linear mouth map of the ``fbank`` kinds reads by default."""

MOUTH_MAPS = ("conv", "linear")
"""The mouth maps: a dilated convolution net (:class:`~facetorch.speech.mouth_net.ConvMouthMap`) or
ridge regression on ±``context`` frames."""
MOUTH_MAP = "conv"
"""The mouth map :meth:`SpeechModel.with_mouth_map` fits by default."""


def mouth_map_dims(n_pairs: int, n_states: int) -> int:
    """The most directions a mouth map should keep for a dual HMM of ``n_states`` full-covariance
    states fitted on ``n_pairs`` frames: the largest d with d (d + 1) / 2 (a covariance's free
    entries) no more than the frames per state, and at least 1.

    Example:
        >>> mouth_map_dims(24_000, 16), mouth_map_dims(3_000, 16), mouth_map_dims(750, 16)
        (54, 18, 9)
    """
    per_state = n_pairs / max(n_states, 1)
    return max(1, int(((8 * per_state + 1) ** 0.5 - 1) / 2))


def default_context(kind: str) -> int:
    """The mouth map's context radius a kind of speech features gets by default: :data:`MOUTH_CONTEXT`
    for the ``fbank`` kinds, 0 (no map: the paper's speech parameters) for the others. Any context
    > 0 gives a model a map (the ``conv`` map reads its own ±15 frames)."""
    return MOUTH_CONTEXT if "fbank" in kind else 0


class SpeechModel(BufferModule):
    """Waveform → speech parameters ``b_S``: features, CMN, a speech PCA, and optionally a mouth map.

    The features are log mel energies or MFCCs, CMN'd per utterance, and/or phone classes
    (:data:`SPEECH_KINDS`); their PCA gives the paper's b_S of eq. 4–5. A model with a
    **mouth map** (:meth:`with_mouth_map`) maps the PCA's b onto the mouth parameters c they were
    paired with in training, by a convolution net (``mouth_map="conv"``, ``b_S = net(b)·W + β``)
    or linearly from ±``context`` frames (``"linear"``, ``b_S = stack(b)·W + β``) (:meth:`readout`),
    each frame the predicted mouth in the leading principal directions of the predictions.
    Build it with :meth:`fit`; the PCA and the map live in buffers, so ``state_dict`` /
    ``.to(dtype)`` work, and ``SpeechModel(PCA.empty()).load_state_dict(state)`` restores a saved one.

    Args:
        pca: the speech PCA over the features (the spectrum's, then the phone classes if
            ``kind`` has them).
        sample_rate: audio rate in Hz.
        n_coeffs: MFCC coefficients per frame (c1..c``n_coeffs``) of the ``mfcc`` kinds.
        kind: one of :data:`SPEECH_KINDS`.
        silence_offset: (D,) the speaker's silence offset for CMN
            (:func:`~facetorch.speech.cmn.silence_offset`), or None / (0,): plain CMN always.
        n_mels: mel filters of the ``fbank`` kinds.
        context: frames either side the mouth map reads (0 without a map).
        map_weight: ((2·context + 1)·K, m) the linear map's weights or (k, m) the projection of
            the net's predicted mouths (k, the mouth's components), or None / (0,): no map.
        map_bias: (m,) its intercept (with ``map_weight``).
        mouth_map: one of :data:`MOUTH_MAPS`; with ``"conv"`` the net is the ``net`` submodule.
        map_dilations: the net's dilations (``"conv"``).
    """

    silence_offset: torch.Tensor
    map_weight: torch.Tensor
    map_bias: torch.Tensor

    def __init__(
        self,
        pca: PCA,
        sample_rate: int = SAMPLE_RATE,
        n_coeffs: int = 12,
        kind: str = "mfcc",
        silence_offset: torch.Tensor | None = None,
        n_mels: int = FBANK_MELS,
        context: int = 0,
        map_weight: torch.Tensor | None = None,
        map_bias: torch.Tensor | None = None,
        mouth_map: str = "linear",
        map_dilations: Sequence[int] = DILATIONS,
    ) -> None:
        super().__init__()
        if mouth_map not in MOUTH_MAPS:
            raise InputError(f"the mouth map must be one of {', '.join(MOUTH_MAPS)}, got {mouth_map!r}")
        if kind not in SPEECH_KINDS:
            raise InputError(f"speech features must be one of {', '.join(SPEECH_KINDS)}, got {kind!r}")
        if context < 0:
            raise InputError(f"the mouth map's context must be ≥ 0 frames, got {context}")
        self.analysis = LogMel(sample_rate, n_mels) if "fbank" in kind else MFCC(sample_rate, n_coeffs)
        self.n_coeffs, self.n_mels = int(n_coeffs), int(n_mels)
        self.pca = pca
        self.kind = kind
        self.context = int(context)
        self.register_buffer("silence_offset", torch.zeros(0) if silence_offset is None else silence_offset)
        self.register_buffer("map_weight", torch.zeros(0) if map_weight is None else map_weight)
        self.register_buffer("map_bias", torch.zeros(0) if map_bias is None else map_bias)
        self.mouth_map = mouth_map
        self.net = ConvMouthMap(map_dilations) if mouth_map == "conv" else None

    @property
    def sample_rate(self) -> int:
        """Audio rate in Hz."""
        return self.analysis.sample_rate

    @property
    def mapped(self) -> bool:
        """Whether b_S is the mouth map's output (:meth:`with_mouth_map`), not the PCA's."""
        return self.map_weight.numel() > 0

    @property
    def config(self) -> dict:
        """JSON-able constructor arguments besides the PCA and the buffers."""
        return {
            "sample_rate": self.sample_rate,
            "n_coeffs": self.n_coeffs,
            "kind": self.kind,
            "n_mels": self.n_mels,
            "context": self.context,
            "mouth_map": self.mouth_map,
            **({} if self.net is None else {"map_dilations": list(self.net.dilations)}),
        }

    @classmethod
    def fit(
        cls,
        waves: torch.Tensor | Sequence[torch.Tensor],
        variance: float = 0.98,
        n_components: int | None = None,
        sample_rate: int = SAMPLE_RATE,
        n_coeffs: int = 12,
        kind: str = "mfcc",
        n_mels: int = FBANK_MELS,
    ) -> SpeechModel:
        """Fit the speech PCA on the features (:meth:`features`) of one waveform or a list of them.

        Each waveform is its own utterance for CMN, and those with speech give the silence
        offset (:mod:`facetorch.speech.cmn`); the frames of all are pooled for the PCA. The
        model has no mouth map: add one with :meth:`with_mouth_map`.

        Args:
            waves: (N,) waveform or a list of (N_i,) waveforms at ``sample_rate``.
            variance: fraction of the variance the PCA keeps (ignored if ``n_components`` given).
            n_components: number of components to keep, or None.
            kind: the features, one of :data:`SPEECH_KINDS`.
            n_coeffs, n_mels: the MFCCs' coefficients, the log mel energies' filters.

        Raises:
            InputError: a waveform that is not (N,) (a (B, N) batch or (C, N) channels would
                be analysed as one long utterance), bad audio (see :class:`MFCC`).
            FitError: too few frames for a PCA.

        Example:
            >>> wave = torch.randn(32000, dtype=torch.float64)
            >>> model = SpeechModel.fit(wave, n_components=4)
            >>> model(wave).shape
            torch.Size([1, 51, 4])
        """
        if isinstance(waves, torch.Tensor):
            waves = [waves]
        if len(waves) == 0:
            raise FitError("no training speech given")
        bad = [tuple(getattr(w, "shape", ())) for w in waves if not isinstance(w, torch.Tensor) or w.ndim != 1]
        if bad:
            raise InputError(
                f"training speech must be (N,) waveforms, one per utterance (a list for several), got shape {bad[0]}"
            )
        analysis = cls(PCA.empty(), sample_rate, n_coeffs, kind, n_mels=n_mels).to(_float_dtype(waves[0]))
        analysed = [analysis.analysis(w, energy=True) for w in waves]
        offsets = [silence_offset(c, speech_activity(e)) for c, e in analysed]
        offsets = [o for o in offsets if o.numel()]
        if offsets:
            analysis.silence_offset = torch.stack(offsets).mean(0)
        frames = torch.cat([analysis._features(w, None, c, e)[0] for w, (c, e) in zip(waves, analysed, strict=True)])
        pca = PCA.fit(frames, variance=variance, n_components=n_components)
        return cls(pca, sample_rate, n_coeffs, kind, analysis.silence_offset, n_mels).to(frames.dtype)

    def with_mouth_map(
        self,
        speech_runs: Sequence[torch.Tensor],
        mouth_runs: Sequence[torch.Tensor],
        lag: int,
        context: int,
        max_dims: int | None = None,
        mouth_map: str = MOUTH_MAP,
        seed: int = 0,
    ) -> SpeechModel:
        """This model with a mouth map: each mouth c(t) predicted from the PCA's b around t + lag.

        ``"linear"``: ridge regression on b(t + lag ± context), each run stacked on its own (its
        ends repeated), the stacked b standardised (each column's penalty relative to its
        spread), the penalty chosen by cross-validation (:class:`~facetorch.core.ridge.RidgeRegression`).
        ``"conv"``: the net of :meth:`ConvMouthMap.fit <facetorch.speech.mouth_net.ConvMouthMap.fit>`
        trained on the runs with ``seed``; it reads ±``net.radius`` frames, the model's context.
        No pair reads across runs. The map then keeps the ``max_dims`` leading principal
        directions of the predicted mouths (their PCA over the training pairs).

        Args:
            speech_runs: runs of the PCA's b (T_i, K) (the output of a model without a map).
            mouth_runs: the same frames' mouth parameters (T_i, m).
            lag: the audio-visual lag in frames: c(t) is paired with b(t + lag).
            context: frames either side that the linear map reads.
            max_dims: most directions kept (None: m, every one); :func:`mouth_map_dims` gives
                what a dual HMM can estimate from the pairs.
            mouth_map: one of :data:`MOUTH_MAPS`.
            seed: the net's seed (``"conv"``).

        Returns:
            A new :class:`SpeechModel` whose b_S are (…, min(m, max_dims)) coordinates of the
            predicted mouth.

        Raises:
            InputError: a model that already has a map, runs that do not pair up, a negative
                context, ``max_dims`` < 1, an unknown ``mouth_map``.
            FitError: no run longer than the lag.
        """
        if self.mapped:
            raise InputError("this speech model already has a mouth map")
        if len(speech_runs) != len(mouth_runs) or any(
            s.shape[0] != c.shape[0] for s, c in zip(speech_runs, mouth_runs, strict=False)
        ):
            raise InputError("speech_runs and mouth_runs must be runs of the same frames")
        if context < 0:
            raise InputError(f"the mouth map's context must be ≥ 0 frames, got {context}")
        if max_dims is not None and max_dims < 1:
            raise InputError(f"the mouth map must keep at least 1 direction, got {max_dims}")
        if mouth_map not in MOUTH_MAPS:
            raise InputError(f"the mouth map must be one of {', '.join(MOUTH_MAPS)}, got {mouth_map!r}")
        runs = [(s, c) for s, c in zip(speech_runs, mouth_runs, strict=True) if s.shape[0] > lag]
        if not runs:
            raise FitError(f"no training run is longer than the audio-visual lag of {lag} frames")
        dtype = self.pca.mean.dtype
        net = ConvMouthMap.fit(*zip(*runs, strict=True), lag, seed) if mouth_map == "conv" else None
        if net is None:
            x = torch.cat([context_stack(s, context)[lag:] for s, _ in runs]).double()
            spread = x.std(0).clamp_min(torch.finfo(x.dtype).eps)
            ridge = RidgeRegression.fit(x / spread, torch.cat([c[: c.shape[0] - lag] for _, c in runs]))
            weight = ridge.weight.double() / spread[:, None]
            x = x @ weight
        else:
            with torch.no_grad():
                x = torch.cat([net(s[None].float())[0, lag:] for s, _ in runs]).double()
            weight = torch.eye(x.shape[1], dtype=torch.float64)
            context = net.radius
        m = runs[0][1].shape[1]
        predicted = PCA.fit(x, n_components=min(m, max_dims or m, x.shape[0] - 1))
        config = {**self.config, "context": context, "mouth_map": mouth_map}
        model = type(self)(
            self.pca,
            silence_offset=self.silence_offset,
            # contiguous, as a loaded copy is: the same kernels, the same bits
            map_weight=(weight @ predicted.components.T).to(dtype).contiguous(),
            map_bias=(-predicted.mean @ predicted.components.T).to(dtype).contiguous(),
            **config,
        )
        if net is not None:
            model.net = net
        return model.to(dtype)

    def readout(self, b: torch.Tensor, lengths: torch.Tensor | None = None) -> torch.Tensor:
        """The speech parameters from the PCA's b: (B, T, K) → (B, T, m) through the mouth map,
        or ``b`` itself without one. ``lengths``: (B,) valid frames, or None; zero beyond them."""
        if not self.mapped:
            return b
        read = context_stack(b, self.context, lengths) if self.net is None else self.net(b, lengths)
        return (read @ self.map_weight + self.map_bias) * frame_mask(b, lengths)[..., None]

    def features(self, wave: torch.Tensor, lengths: torch.Tensor | None = None) -> torch.Tensor:
        """The analysis before the PCA: (B, N) or (N,) waveform → (B, T, D); zero beyond each length.

        D is the CMN'd spectrum (``n_mels`` log mel energies or ``n_coeffs`` MFCCs), the phone
        classes (``kind="phones"``), or both in that order. ``lengths``: (B,) valid samples per
        clip of a zero-padded batch, or None.

        Raises:
            MissingExtraError: phone features without the ``phones`` extra.
        """
        spectrum, energy = self.analysis(wave, lengths, energy=True)  # also checks the audio
        return self._features(wave, lengths, spectrum, energy)

    def _features(
        self, wave: torch.Tensor, lengths: torch.Tensor | None, spectrum: torch.Tensor, energy: torch.Tensor
    ) -> torch.Tensor:
        """:meth:`features` from the clip's spectrum (B, T, D) and energies (B, T)."""
        frames = None if lengths is None else n_speech_frames(torch.as_tensor(lengths), self.sample_rate)
        parts = []
        if self.kind != "phones":
            parts.append(cepstral_mean_norm(spectrum, frames, speech_activity(energy, frames), self.silence_offset))
        if "phones" in self.kind:
            from .phones import phone_features  # the optional extra, imported when used

            batch = wave if wave.ndim == 2 else wave[None]
            n = torch.full((batch.shape[0],), batch.shape[1]) if lengths is None else torch.as_tensor(lengths)
            rows = [phone_features(w[: int(k)], self.sample_rate) for w, k in zip(batch, n, strict=True)]
            phones = torch.zeros(*spectrum.shape[:2], rows[0].shape[1], dtype=spectrum.dtype)
            for i, row in enumerate(rows):
                phones[i, : row.shape[0]] = row.to(spectrum.dtype)
            parts.append(phones)
        return torch.cat(parts, -1)

    def stream(self, pieces: Iterable[torch.Tensor]) -> tuple[torch.Tensor, int]:
        """Speech parameters b_S of one clip read as consecutive pieces (:meth:`MFCC.stream`).

        The spectrum is analysed a block at a time as the pieces come; phone features need the
        whole utterance, so with them the pieces are joined first.

        Returns:
            (b_S, N): (1, T, k), as :meth:`forward` of the whole clip, and its N samples.
        """
        if "phones" in self.kind:
            held = list(pieces)
            bad = [p for p in held if not isinstance(p, torch.Tensor) or p.ndim != 1]
            if bad or not held:
                raise InputError("audio pieces must be (n,) tensors" + ("" if held else ", got none"))
            wave = torch.cat(held)
            return self(wave), wave.numel()
        frames, energy, n = self.analysis.stream(pieces, energy=True)
        b = self.pca.project(cepstral_mean_norm(frames, None, speech_activity(energy), self.silence_offset))
        return self.readout(b), n

    def forward(self, wave: torch.Tensor, lengths: torch.Tensor | None = None) -> torch.Tensor:
        """Speech parameters b_S: (B, N) or (N,) waveform → (B, T, k); zero beyond each length.

        ``lengths``: (B,) valid samples per clip of a zero-padded batch, or None.
        """
        frames = None if lengths is None else n_speech_frames(torch.as_tensor(lengths), self.sample_rate)
        b = self.pca.project(self.features(wave, lengths))
        if lengths is not None:
            b = b * frame_mask(b, frames)[..., None]
        return self.readout(b, frames)


def _float_dtype(wave: torch.Tensor) -> torch.dtype:
    return wave.dtype if wave.is_floating_point() else torch.get_default_dtype()
