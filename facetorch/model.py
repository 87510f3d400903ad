r"""The trained talking head (:class:`TalkingHead`): hierarchy + speech model + dual HMM.

Training (:meth:`TalkingHead.fit`, paper sections 2–3): the hierarchy (face → mouth) is fitted
on the usable frames; the mouth's c and colour weights are interpolated from the video rate
onto the 50 Hz speech frames of each run of usable frames (:mod:`facetorch.pairs`); the
speech model gives b_S; the mouth at t is paired with the speech at t + L, L the audio-visual
lag (:func:`facetorch.pairs.estimate_lag`), and the dual HMM is fitted on the pairs. The choices beyond the
paper (the lag, log mel energies read by a mouth map fitted after it, every speech component
kept, relative dp weight, ``speech_deltas``, ``app_components``, ``hmm_sigma``) are settings of
:meth:`TalkingHead.fit`; README says why and what they measure.

Animation (:meth:`TalkingHead.animate`): b_S aligned by the lag → Viterbi through λS → the
trellis → the chosen mouths' c, hue, saturation → smoothing → the video rate (:class:`MouthAnimation`).

Example:
    >>> from facetorch.synthetic import make_corpus
    >>> corpus = make_corpus(seconds=4.0, size=64, speaker=0, seed=0)
    >>> head = TalkingHead.fit(corpus, states=4, seed=0)
    >>> anim = head.animate(corpus.audio[: 32000])
    >>> anim.mouth_c.shape[0], anim.mouth_shape.shape
    (25, torch.Size([25, 20, 2]))
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from torch import Tensor

from .animation.plates import Plates
from .animation.region import fit_noise
from .animation.trellis import TrellisResult, smooth
from .animation.trellis import trellis as run_trellis
from .appearance.hierarchy import LOWPASS_SIGMA, MAX_COMPONENTS, Hierarchy, Node, node_config, node_state
from .core.buffers import BufferModule
from .core.checks import check_finite, check_shape
from .core.pca import PCA
from .core.rates import SPEECH_RATE, VIDEO_FPS, resample_frames
from .errors import FitError, InputError, ModelFileError
from .io.corpus import SAMPLE_RATE, Corpus
from .io.files import one_line
from .io.model_file import FORMAT_VERSION, READABLE_VERSIONS, read_model_file, write_model_file
from .pairs import LEAF, MAX_LAG, estimate_lag, paired_runs
from .speech.dual_hmm import Decoded, DualHMM, covariance_form
from .speech.phones import require_phones
from .speech.speech_model import MOUTH_MAP, MOUTH_MAPS, SPEECH_KINDS, SpeechModel, default_context, mouth_map_dims

__all__ = [
    "TalkingHead",
    "SPEECH_KIND",
    "MouthAnimation",
    "FORMAT_VERSION",
    "READABLE_VERSIONS",
    "MAX_LAG",
    "DP_BEAM",
    "TRELLIS",
    "estimate_lag",
]


@dataclass
class MouthAnimation:
    """A mouth trajectory generated from speech.

    Attributes:
        decoded: the dual HMM's states of the speech (50 Hz, batch of one).
        trellis: the trellis result (chosen training frames, their costs and confidences; 50 Hz;
            the per-cell tables only with ``return_costs=True``).
        mouth_c50: (M, k) smoothed mouth appearance parameters at 50 Hz.
        mouth_c: (T, k) the same at the video rate.
        mouth_hue, mouth_sat: (T, K_hue), (T, K_sat) the chosen training frames' colour weights,
            smoothed with their confidences and resampled to the video rate as ``mouth_c`` is.
        mouth_shape: (T, 20, 2) decoded mouth shapes in the mouth's aligned frame (the landmarks
            of the face that carries them: :class:`facetorch.pipeline.Animation`).
        fps: video rate of the ``T`` frames.
    """

    decoded: Decoded
    trellis: TrellisResult
    mouth_c50: Tensor
    mouth_c: Tensor
    mouth_hue: Tensor
    mouth_sat: Tensor
    mouth_shape: Tensor
    fps: float

    @property
    def n_fallback(self) -> int:
        """Speech frames whose decoded state had no training frame and was replaced."""
        return int(self.decoded.n_fallback.sum())


DP_BEAM = 128
"""Cells per step of :meth:`TalkingHead.animate`'s ``"dp"`` trellis, nearest in speech (README: its cost)."""
TRELLIS = "paper"
"""The default trellis of :meth:`TalkingHead.animate` (README: it wins the real-speech table)."""

SPEECH_KIND = "fbank"
"""The speech features :meth:`TalkingHead.fit` analyses by default: log mel energies, read by a
mouth map over ±:data:`~facetorch.speech.speech_model.MOUTH_CONTEXT` frames (README: what it gains
on real speech over the paper's MFCCs)."""


class TalkingHead(BufferModule):
    """A speaker's trained model: :attr:`hierarchy`, :attr:`speech`, :attr:`dual`.

    Buffers:
        train_c: (N, k) mouth appearance parameters of every 50 Hz training frame (paired with
            ``dual.train_speech``), what the animation outputs.
        train_hue: (N, K_hue) mouth hue weights of the same frames.
        train_sat: (N, K_sat) the same for saturation.
        background: (H, W, 3) uint8, the frame faces are rendered onto.
        run_lengths: (R,) long, lengths of the training runs (consecutive usable frames, at
            50 Hz) whose concatenation is ``dual.train_app`` / ``dual.train_speech``.

    Submodules: :attr:`hierarchy`, :attr:`speech`, :attr:`dual`, and :attr:`observed`: the
    mouth model the dual HMM observes (``dual.train_app`` holds its c of the same frames,
    the leading ``app_components``), or None when λA observes the hierarchy's mouth itself;
    :attr:`plates`: stretches of the training video to render into
    (:class:`~facetorch.animation.plates.Plates`), or None (a model file older than version 6).

    Attributes:
        fps: the training video's frame rate (animations come out at this rate).
        n_states: number of dual-HMM states.
        seed: the seed of the HMM initialisation.
        lag: the audio-visual lag in 50 Hz frames: the mouth at time t is paired with (and
            generated from) the speech at t + lag (:func:`estimate_lag`).
    """

    observed: Node | None
    plates: Plates | None
    train_c: Tensor
    train_hue: Tensor
    train_sat: Tensor
    background: Tensor
    run_lengths: Tensor

    def __init__(
        self,
        hierarchy: Hierarchy,
        speech: SpeechModel,
        dual: DualHMM,
        train_c: Tensor,
        train_hue: Tensor,
        train_sat: Tensor,
        background: Tensor,
        run_lengths: Tensor,
        fps: float = VIDEO_FPS,
        seed: int = 0,
        lag: int = 0,
        observed: Node | None = None,
        plates: Plates | None = None,
    ) -> None:
        super().__init__()
        if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
            raise InputError(f"fps must be a positive finite frame rate, got {fps!r}")
        if not (isinstance(lag, int) and not isinstance(lag, bool) and lag >= 0):
            raise InputError(f"lag must be a non-negative number of speech frames, got {lag!r}")
        self.hierarchy = hierarchy
        self.speech = speech
        self.dual = dual
        self.observed = observed
        self.plates = plates
        self.register_buffer("train_c", train_c)
        self.register_buffer("train_hue", train_hue)
        self.register_buffer("train_sat", train_sat)
        self.register_buffer("background", background)
        self.register_buffer("run_lengths", run_lengths)
        self.fps = float(fps)
        self.seed = int(seed)
        self.lag = int(lag)

    @property
    def size(self) -> tuple[int, int]:
        """(H, W) of the frames the model was trained on and renders."""
        return tuple(self.background.shape[:2])

    @property
    def n_states(self) -> int:
        """Number of dual-HMM states."""
        return self.dual.n_states

    @property
    def mouth(self) -> Node:
        """The mouth leaf node of the hierarchy."""
        return self.hierarchy[LEAF]

    @property
    def observed_mouth(self) -> Node:
        """The mouth model whose c the dual HMM observes (:attr:`observed`, else :attr:`mouth`)."""
        return self.mouth if self.observed is None else self.observed

    # ------------------------------------------------------------------ training

    @classmethod
    def fit(
        cls,
        corpus: Corpus,
        states: int = 16,
        seed: int = 0,
        variance: float = 0.98,
        speech_variance: float = 1.0,
        speech_deltas: int = 0,
        speech_covariance: str | None = None,
        app_components: int | None = None,
        lag: int | None = None,
        n_iter: int = 50,
        covar_floor: float = 1e-3,
        hmm_sigma: float = LOWPASS_SIGMA,
        speech_kind: str = SPEECH_KIND,
        speech_context: int | None = None,
        mouth_map: str = MOUTH_MAP,
        plate_frames: int = 96,
        progress: bool = False,
    ) -> TalkingHead:
        """Train every part of the model from one corpus.

        Each clip of the corpus is a recording of its own: its speech is analysed and CMN'd
        alone, and no training pair, HMM sequence or lag estimate spans two clips.

        Args:
            corpus: the speaker's video, audio and landmarks.
            states: number of dual-HMM states V.
            seed: seed of the HMM's k-means++ initialisation and of the ``conv`` mouth map.
            variance: fraction of variance kept by the appearance and colour PCAs.
            speech_variance: fraction kept by the speech PCA (default 1: every cepstrum, see
                the module docstring).
            speech_deltas: deltas of b_S that λS observes besides b_S: 0 (default) none, the
                paper's λS; 1 Δ; 2 Δ and ΔΔ (:class:`~facetorch.speech.dual_hmm.DualHMM`).
            app_components: how many leading mouth appearance components λA models (and the
                allocation and the trellis's appearance distance use); None for all of c.
                The animation always outputs the whole c of the chosen training frames.
            lag: audio-visual lag in 50 Hz frames (mouth at t ↔ speech at t + lag); None
                estimates it from the training pairs in [0, MAX_LAG] (:func:`estimate_lag`).
            n_iter: Baum–Welch iteration cap.
            covar_floor: relative covariance floor of λA and λS.
            hmm_sigma: σ in pixels of the low-pass of the mouth the dual HMM observes
                (:attr:`observed`; see the module notes); 0 lets λA observe the hierarchy's
                mouth itself, as the paper.
            speech_kind: the speech features, one of
                :data:`~facetorch.speech.speech_model.SPEECH_KINDS` (those with ``phones`` need
                the ``phones`` extra); default :data:`SPEECH_KIND`, log mel energies;
                ``"mfcc"`` with ``speech_context=0`` is the paper's b_S.
            speech_context: frames either side that the speech model's mouth map reads
                (:meth:`~facetorch.speech.speech_model.SpeechModel.with_mouth_map`: b_S becomes
                the speech context's linear prediction of the mouth c, fitted on the training
                pairs after the lag); 0: no map, b_S is the speech PCA's, as in the paper;
                None: :func:`~facetorch.speech.speech_model.default_context` of the kind.
            mouth_map: the map, one of :data:`~facetorch.speech.speech_model.MOUTH_MAPS`:
                ``"conv"`` (default: a convolution net seeded with ``seed``, two averaged from 30 s of
                pairs, :meth:`~facetorch.speech.mouth_net.ConvMouthMap.fit`) or ``"linear"``.
            plate_frames: most training frames kept as background plates (:meth:`Plates.select`;
                0: none, the animation renders over one still frame).
            progress: tqdm bars on the long steps.

        Raises:
            FitError: too few usable frames, or too little speech paired with them.
        """
        if speech_kind not in SPEECH_KINDS:
            raise InputError(f"speech features must be one of {', '.join(SPEECH_KINDS)}, got {speech_kind!r}")
        if "phones" in speech_kind:
            require_phones()  # before the work
        if mouth_map not in MOUTH_MAPS:
            raise InputError(f"the mouth map must be one of {', '.join(MOUTH_MAPS)}, got {mouth_map!r}")
        if app_components is not None and app_components < 1:
            raise InputError(f"app_components must be at least 1 (or None for all of c), got {app_components}")
        hierarchy = Hierarchy.fit(corpus, leaves=(LEAF,), variance=variance, progress=progress)
        fit_noise(hierarchy, corpus)
        used = hierarchy.training_frames
        observed = (
            None
            if hmm_sigma == hierarchy[LEAF].texture_sigma
            else Node.fit(
                LEAF,
                corpus.regions[LEAF],
                corpus.frames,
                corpus.landmarks[used].float(),
                variance,
                MAX_COMPONENTS,
                progress,
                texture_sigma=hmm_sigma,
                rows=used,
            )
        )
        waves = [corpus.clip_audio(i) for i in range(len(corpus.clips))]
        waves = [w for w in waves if w.numel() >= SAMPLE_RATE // SPEECH_RATE]  # clips too short to analyse
        speech = SpeechModel.fit(waves, variance=speech_variance, kind=speech_kind)
        app_runs, seen_runs, speech_runs = paired_runs(corpus, hierarchy, speech, observed or hierarchy[LEAF])
        if sum(r.shape[0] for r in app_runs) < 2 * states:
            raise FitError(
                f"only {sum(r.shape[0] for r in app_runs)} speech frames pair with usable video frames; "
                f"{states} states need more"
            )
        if lag is None:
            lag = estimate_lag(seen_runs, speech_runs, seen_runs[0].shape[1])
        context = default_context(speech_kind) if speech_context is None else speech_context
        n_pairs = sum(max(r.shape[0] - lag, 0) for r in app_runs)
        if context > 0:
            k = hierarchy[LEAF].appearance.n_components
            speech = speech.with_mouth_map(
                speech_runs,
                [r[:, :k] for r in app_runs],
                lag,
                context,
                mouth_map_dims(n_pairs, states),
                mouth_map,
                seed,
            )
            speech_runs = [speech.readout(r[None])[0] for r in speech_runs]
        head = cls.from_pairs(
            hierarchy,
            speech,
            app_runs,
            speech_runs,
            corpus.frames[used[0]].clone(),
            corpus.fps,
            states=states,
            seed=seed,
            app_components=app_components,
            lag=lag,
            n_iter=n_iter,
            covar_floor=covar_floor,
            speech_deltas=speech_deltas,
            speech_covariance=speech_covariance or covariance_form(n_pairs, states),
            progress=progress,
            observed=observed,
            observed_runs=None if observed is None else seen_runs,
        )
        if plate_frames > 0 and corpus.landmarks.shape[1] == 68:
            head.plates = Plates.select(corpus.frames, corpus.landmarks, used, max_frames=max(plate_frames, 2))
            head.plates.store_faces(head.hierarchy.root)  # the file holds them: animating need not encode them
        return head

    @classmethod
    def from_pairs(
        cls,
        hierarchy: Hierarchy,
        speech: SpeechModel,
        app_runs: list[Tensor],
        speech_runs: list[Tensor],
        background: Tensor,
        fps: float,
        states: int = 16,
        seed: int = 0,
        app_components: int | None = None,
        lag: int = 0,
        n_iter: int = 50,
        covar_floor: float = 1e-3,
        speech_deltas: int = 0,
        speech_covariance: str = "full",
        progress: bool = False,
        observed: Node | None = None,
        observed_runs: list[Tensor] | None = None,
    ) -> TalkingHead:
        """The dual-HMM step of :meth:`fit`, from fitted models and paired training runs.

        Args:
            app_runs: runs of 50 Hz mouth parameters ``[c, b_hue, b_sat]`` (T_i, k + K_hue + K_sat).
            speech_runs: the speech parameters of the same 50 Hz frames (T_i, ds); each run's
                mouth at t is paired with its speech at t + ``lag`` (runs left with fewer
                than 2 pairs are dropped).
            background: (H, W, 3) uint8 frame to render onto.
            observed: the mouth model λA observes, or None for the hierarchy's mouth.
            observed_runs: its c of the same frames (T_i, k_obs), given with ``observed``.
            Others: as in :meth:`fit`.
        """
        mouth = hierarchy[LEAF]
        k = mouth.appearance.n_components
        k_hue = mouth.colour.hue.n_components
        if (observed is None) != (observed_runs is None):
            raise InputError("observed and observed_runs go together")
        seen_runs = [r[:, :k] for r in app_runs] if observed_runs is None else observed_runs
        k_seen = seen_runs[0].shape[1]
        m = k_seen if app_components is None else app_components
        if not 1 <= m <= k_seen:
            raise InputError(
                f"app_components must lie in [1, {k_seen}] (the observed mouth model's components), "
                f"got {app_components}"
            )
        if lag < 0:
            raise InputError(f"lag must be ≥ 0 frames, got {lag}")
        keep = [i for i, r in enumerate(app_runs) if r.shape[0] - lag >= 2]
        if not keep:
            raise FitError(f"no training run is longer than the audio-visual lag of {lag} frames + 1")
        app_runs = [app_runs[i][: app_runs[i].shape[0] - lag] for i in keep]
        seen_runs = [seen_runs[i][: seen_runs[i].shape[0] - lag] for i in keep]
        speech_runs = [speech_runs[i][lag:] for i in keep]
        dual = DualHMM.fit(
            [r[:, :m] for r in seen_runs],
            speech_runs,
            n_states=states,
            n_iter=n_iter,
            seed=seed,
            covar_floor=covar_floor,
            speech_deltas=speech_deltas,
            speech_covariance=speech_covariance,
            progress=progress,
        )
        paired = torch.cat(app_runs)
        run_lengths = torch.tensor([r.shape[0] for r in app_runs])
        c, hue, sat = paired[:, :k], paired[:, k : k + k_hue], paired[:, k + k_hue :]
        return cls(hierarchy, speech, dual, c, hue, sat, background, run_lengths, fps, seed, lag, observed)

    # ------------------------------------------------------------------ animation

    def speech_parameters(self, wave: Tensor | Iterable[Tensor]) -> Tensor:
        """(N,) mono waveform at 32 kHz, or its consecutive (n_i,) pieces → (1, M, ds) speech parameters b_S.

        Pieces (e.g. :func:`facetorch.io.audio.stream_audio` of a file) are analysed as they come,
        so long audio is never held whole.
        """
        return self._speech(wave)[0]

    def _speech(self, wave: Tensor | Iterable[Tensor]) -> tuple[Tensor, int]:
        """b_S (1, M, ds) and the number of samples N, checked to span a video frame."""
        dtype = self.train_hue.dtype
        if isinstance(wave, Tensor):
            check_shape(wave, ["N"], "wave")
            check_finite(wave, "wave")
            b_s, n = None, wave.numel()
        else:
            b_s, n = self.speech.stream(piece.to(dtype) if isinstance(piece, Tensor) else piece for piece in wave)
        if n < SAMPLE_RATE / self.fps:
            raise InputError(
                f"audio of {n} samples is shorter than one video frame ({SAMPLE_RATE / self.fps:.0f} samples)"
            )
        return (self.speech(wave.to(dtype)) if b_s is None else b_s), n

    def aligned(self, b_s: Tensor) -> Tensor:
        """Speech parameters (B, M, ds) moved ``lag`` frames earlier: frame t holds b_S(t + lag).

        The mouth of frame t is generated from the speech that follows it, as in training;
        the last ``lag`` frames repeat the final speech frame.
        """
        index = (torch.arange(b_s.shape[1]) + self.lag).clamp(max=b_s.shape[1] - 1)
        return b_s[:, index]

    def animate(
        self,
        wave: Tensor | Iterable[Tensor],
        trellis: Literal["paper", "dp"] = TRELLIS,
        weight: float = 1.0,
        window: int = 5,
        return_costs: bool = False,
        beam: int | None = DP_BEAM,
    ) -> MouthAnimation:
        """Mouth animation for new speech.

        Args:
            wave: (N,) mono waveform at 32 kHz (see :func:`facetorch.io.audio.load_audio`), or
                its consecutive pieces (:func:`facetorch.io.audio.stream_audio`), read once.
            trellis: ``"paper"`` (eq. 4–5 as printed; :data:`TRELLIS`, the default) or ``"dp"``
                (min-sum dynamic programme).
            weight: relative appearance weight of the ``"dp"`` trellis: both distances are
                divided by their typical within-state size (:attr:`DualHMM.spread`), so 1
                weighs a typical jump between mouths like a typical speech mismatch.
            window: odd smoothing window at 50 Hz (1 = no smoothing).
            return_costs: keep the trellis's (1, M, P) cost tables in the result, to look at
                (M speech frames × the largest column: leave off for long audio).
            beam: the ``"dp"`` trellis's cells per step, those nearest in speech
                (:func:`~facetorch.animation.trellis.trellis_dp`; default :data:`DP_BEAM`),
                or None for the exact programme, whose cost grows with the square of the
                column size.

        Returns:
            :class:`MouthAnimation` with T = round(N / 32000 · fps) video frames.

        Raises:
            InputError: audio shorter than one video frame, NaN/inf samples, bad options.
        """
        b_s, n = self._speech(wave)
        return self.animate_speech(b_s, round(n / SAMPLE_RATE * self.fps), trellis, weight, window, return_costs, beam)

    def animate_speech(
        self,
        b_s: Tensor,
        n_frames: int,
        trellis: Literal["paper", "dp"] = TRELLIS,
        weight: float = 1.0,
        window: int = 5,
        return_costs: bool = False,
        beam: int | None = DP_BEAM,
    ) -> MouthAnimation:
        """:meth:`animate` from speech parameters (1, M, ds) instead of a waveform."""
        check_shape(b_s, ["1", "M", str(self.dual.train_speech.shape[1])], "b_s")
        if n_frames < 1:
            raise InputError(f"n_frames must be at least 1, got {n_frames}")
        b_s = self.aligned(b_s)
        decoded = self.dual.viterbi(b_s)
        result = run_trellis(
            decoded, self.dual, b_s, method=trellis, weight=weight, return_costs=return_costs, beam=beam
        )
        index = result.index[0]
        chosen = torch.cat([self.train_c[index], self.train_hue[index], self.train_sat[index]], 1)
        smoothed = smooth(chosen[None], result.confidence, window=window)[0]
        at_video = resample_frames(smoothed, SPEECH_RATE, self.fps, n_out=n_frames)
        k, k_hue = self.train_c.shape[1], self.train_hue.shape[1]
        c, hue, sat = at_video[:, :k], at_video[:, k : k + k_hue], at_video[:, k + k_hue :]
        shape = self.mouth.appearance.decode_shape(c)
        return MouthAnimation(decoded, result, smoothed[:, :k], c, hue, sat, shape, self.fps)

    # ------------------------------------------------------------------ state

    @property
    def config(self) -> dict[str, Any]:
        """JSON-able structure that, with the state dict, rebuilds the model."""
        return {
            "format_version": FORMAT_VERSION,
            "fps": self.fps,
            "seed": self.seed,
            "lag": self.lag,
            "n_states": self.n_states,
            "hierarchy": self.hierarchy.config,
            "observed": None if self.observed is None else node_config(self.observed),
            "plates": self.plates is not None,
            "speech": self.speech.config,
        }

    @classmethod
    def from_state(cls, state_dict: dict[str, Tensor], config: dict[str, Any]) -> TalkingHead:
        """Rebuild a model from ``state_dict()`` and :attr:`config`."""
        legacy = "speech.mfcc."  # the analysis constants that files before version 4 stored
        state_dict = {k: v for k, v in state_dict.items() if not k.startswith(legacy)}
        prefix = "hierarchy."
        hierarchy = Hierarchy.from_state(
            {k[len(prefix) :]: v for k, v in state_dict.items() if k.startswith(prefix)}, config["hierarchy"]
        )
        dtype = state_dict["speech.pca.mean"].dtype  # loading copies into the receiving buffers' dtype
        for name in ("silence_offset", "map_weight", "map_bias"):  # (none before versions 7, 9, 9)
            state_dict.setdefault(f"speech.{name}", torch.zeros(0, dtype=dtype))
        if config.get("plates"):
            for name in ("face_c", "face_hue", "face_sat"):  # (none before version 13)
                state_dict.setdefault(f"plates.{name}", torch.zeros(0, 0, dtype=dtype))
        speech = SpeechModel(PCA.empty(dtype=dtype), **config["speech"]).to(dtype)
        dual = DualHMM.from_state({k[5:]: v for k, v in state_dict.items() if k.startswith("dual.")})
        z = torch.zeros(0, dtype=state_dict["train_hue"].dtype)
        empty_frame, no_runs = torch.zeros(0, dtype=torch.uint8), torch.zeros(0, dtype=torch.long)
        tree = config.get("observed")  # (none before version 3)
        observed = (
            None
            if tree is None
            else Node.from_state({k[9:]: v for k, v in state_dict.items() if k.startswith("observed.")}, tree)
        )
        model = cls(
            hierarchy,
            speech,
            dual,
            z,
            z,
            z,
            empty_frame,
            no_runs,
            config["fps"],
            config["seed"],
            config["lag"],
            observed,
            Plates.empty(z.dtype) if config.get("plates") else None,  # (none before version 6)
        )
        state_dict = node_state(state_dict, config["hierarchy"]["tree"], prefix + "root.")
        model.load_state_dict(state_dict if tree is None else node_state(state_dict, tree, "observed."))
        if model.plates is not None:
            model.plates.use_stored_faces(model.hierarchy.root)
        return model

    def save(self, path: str | os.PathLike) -> Path:
        """Write the model to one ``.pt`` file atomically (:func:`~facetorch.io.model_file.write_model_file`)."""
        return write_model_file(path, json.dumps(self.config), self.state_dict())

    @classmethod
    def load(cls, path: str | os.PathLike) -> TalkingHead:
        """Read a model written by :meth:`save`.

        Raises:
            ModelFileError: a missing, truncated, tampered or foreign file, another format
                version, or one holding pickled objects (refused by ``weights_only=True``).
        """
        path = Path(path)
        state, config = read_model_file(path)
        try:
            return cls.from_state(state, json.loads(config))
        except (KeyError, RuntimeError, ValueError, TypeError) as err:
            raise ModelFileError(f"{path}: inconsistent model file ({one_line(err)[:120]})") from None
