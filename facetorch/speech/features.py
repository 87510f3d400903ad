"""Speech features at 50 Hz: MFCC, log mel energies, deltas (cepstral mean normalisation beside them).

Functions with modules beside them (``torchaudio.functional`` / ``transforms`` style). **MFCC**:
20 ms symmetric Hamming windows every 20 ms (640 samples at 32 kHz, FFT 1024), power spectrum,
26 HTK-scale mel filters from 0 Hz to Nyquist, natural log with a fixed floor (1e-6),
orthonormal DCT-II; c0 dropped, c1..c12 kept, (B, T, 12): torchaudio's MFCC transform, computed
by :func:`mfcc` from its constants (:class:`MelBasis`), which :class:`MFCC` holds; **log mel
energies** (:class:`LogMel`) are the same analysis with 40 filters and no DCT. **CMN**
subtracts each utterance's mean vector (:mod:`facetorch.speech.cmn`: an utterance with almost no
speech is anchored on its quiet frames instead); the speech parameters b_S of eq. 4–5 are
:mod:`facetorch.speech.speech_model`'s. **Deltas** (optional): HTK regressions over ±2 frames, ends replicated,
``Δx[t] = Σ_{θ=1,2} θ (x[t+θ] − x[t−θ]) / 10``, and ΔΔ = Δ(Δx). **Timing**: speech frame j is
centred at j / 50 s (the first window on sample 0, reflected before it), video frame i is at
i / fps; a clip of N samples has ``1 + N // hop`` speech frames, and
:func:`facetorch.core.rates.resample_frames` converts rates by linear interpolation in time, so
video frame i lands on speech frame 2i at 25 fps.

Example:
    >>> import torch
    >>> from facetorch.speech.cmn import cepstral_mean_norm
    >>> wave = torch.randn(32000)  # 1 s at 32 kHz
    >>> feats = cepstral_mean_norm(mfcc(wave))
    >>> feats.shape, bool(feats.mean(1).abs().max() < 1e-4)
    (torch.Size([1, 51, 12]), True)
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import NamedTuple

import torch
import torchaudio
import torchaudio.functional as AF
from torch import nn
from torch.nn import functional as F

from ..core.checks import check_finite
from ..core.rates import SAMPLE_RATE, SPEECH_RATE
from ..errors import InputError
from .cmn import frame_mask

__all__ = [
    "N_MELS",
    "BLOCK_FRAMES",
    "MelBasis",
    "MFCC",
    "LogMel",
    "FBANK_MELS",
    "mfcc",
    "DELTA_RADIUS",
    "deltas",
    "with_deltas",
    "n_speech_frames",
]

N_MELS = 26
"""Number of triangular mel filters of the MFCCs (HTK's customary count)."""

FBANK_MELS = 40
"""Number of mel filters of the log mel energies (:class:`LogMel`, the ``fbank`` speech features)."""

_LOG_FLOOR = 1e-6  # torchaudio's offset inside log() with log_mels=True

ENERGY_FLOOR = 1e-10
"""Added to a frame's sample variance before its energy is taken in dB (digital silence: −100 dB)."""


def _hop(sample_rate: int) -> int:
    """Samples per speech frame (20 ms); also the window length."""
    return round(sample_rate / SPEECH_RATE)


def n_speech_frames(n_samples: int | torch.Tensor, sample_rate: int = SAMPLE_RATE) -> int | torch.Tensor:
    """Number of 50 Hz speech frames of a clip of ``n_samples`` (``1 + n_samples // hop``).

    Frame ``j`` is centred at ``j / 50`` s, so the last one straddles the clip's end.
    Works on ints and on integer tensors of lengths.

    Example:
        >>> n_speech_frames(32000, 32000)   # one second
        51
    """
    return 1 + n_samples // _hop(sample_rate)


class MelBasis(NamedTuple):
    """The constants of the mel analysis at one sample rate (see the module docstring).

    Attributes:
        window: (W,) symmetric Hamming window of 20 ms (W = hop = sample_rate / 50).
        filters: (n_fft // 2 + 1, n_mels) HTK triangular mel filters from 0 Hz to Nyquist.
        dct: (n_mels, D) what multiplies the log mel energies: the orthonormal DCT-II's rows
            c1..c``n_coeffs`` (c0 dropped) for MFCCs, the identity for log mel energies.
    """

    window: torch.Tensor
    filters: torch.Tensor
    dct: torch.Tensor

    @classmethod
    def make(
        cls,
        sample_rate: int = SAMPLE_RATE,
        n_coeffs: int = 12,
        dtype: torch.dtype | None = None,
        device=None,
        n_mels: int = N_MELS,
        cepstral: bool = True,
    ) -> MelBasis:
        """The basis in ``dtype`` (made in float32, as torchaudio's transforms are, then cast).

        ``cepstral=False`` gives the ``n_mels`` log mel energies themselves (``n_coeffs`` unused).

        Raises:
            InputError: ``n_coeffs`` outside 1 … n_mels − 1, or fewer than 2 mel filters.
        """
        if n_mels < 2:
            raise InputError(f"n_mels must be at least 2, got {n_mels}")
        if cepstral and (n_coeffs < 1 or n_coeffs + 1 > n_mels):
            raise InputError(f"n_coeffs must be in 1..{n_mels - 1}, got {n_coeffs}")
        win = _hop(sample_rate)
        n_fft = 1 << (win - 1).bit_length()
        window = torch.hamming_window(win, periodic=False, dtype=torch.float32)
        filters = AF.melscale_fbanks(n_fft // 2 + 1, 0.0, sample_rate / 2, n_mels, sample_rate, None, "htk")
        dct = AF.create_dct(n_coeffs + 1, n_mels, "ortho")[:, 1:] if cepstral else torch.eye(n_mels)
        return cls(*(t.to(device=device, dtype=dtype or torch.get_default_dtype()) for t in (window, filters, dct)))


BLOCK_FRAMES = 1500
"""Speech frames analysed at once (30 s): an hour of audio needs no hour-long STFT."""


def mfcc(
    wave: torch.Tensor,
    sample_rate: int = SAMPLE_RATE,
    n_coeffs: int = 12,
    lengths: torch.Tensor | None = None,
    basis: MelBasis | None = None,
    block_frames: int = BLOCK_FRAMES,
    energy: bool = False,
) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
    """Mel-frequency cepstral coefficients c1..c``n_coeffs`` at 50 Hz (see the module docstring).

    torchaudio's ``transforms.MFCC(log_mels=True)`` with the paper's analysis (20 ms Hamming
    windows, 20 ms hop), c0 dropped, time before coefficients, and a zero-padded batch of clips
    of different lengths treated exactly as one by one. Long audio is analysed in blocks of
    ``block_frames`` frames, which give the same frames as one whole analysis.

    Args:
        wave: (B, N) or (N,) float waveform(s) at ``sample_rate``.
        sample_rate: audio rate in Hz.
        n_coeffs: cepstral coefficients kept after dropping c0 (the paper keeps 12).
        lengths: (B,) valid samples per clip of a zero-padded batch, or None (all N).
            Each clip is then analysed as if alone (its end reflected, not the padding);
            frames beyond ``n_speech_frames(lengths)`` are zero.
        basis: the analysis constants (:class:`MFCC` passes its own); None makes them for
            ``sample_rate``, ``n_coeffs`` and the dtype of ``wave``.
        block_frames: frames analysed at once.
        energy: also return each frame's energy in dB: the variance of its samples (the DC
            removed, unwindowed) plus ``ENERGY_FLOOR``, for :func:`~facetorch.speech.cmn.speech_activity`.

    Returns:
        (B, T, n_coeffs) with ``T = n_speech_frames(N)``; with ``energy``, also (B, T).

    Raises:
        InputError: non-float or non-finite audio, a clip shorter than one 20 ms frame, or a
            basis of another dtype than the audio.

    Example:
        >>> mfcc(torch.zeros(2, 6400)).shape   # silence is fine: the log floor keeps it finite
        torch.Size([2, 11, 12])
    """
    hop = _hop(sample_rate)
    wave, lengths = _check_wave(wave, lengths, hop)
    if basis is None:
        basis = MelBasis.make(sample_rate, n_coeffs, wave.dtype, wave.device)
    if wave.dtype != basis.dct.dtype:
        raise InputError(f"audio is {wave.dtype} but the MFCC analysis is {basis.dct.dtype}: convert one with .to()")
    n_frames = n_speech_frames(wave.shape[-1], sample_rate)
    out = wave.new_empty(wave.shape[0], n_frames, basis.dct.shape[1])
    level = wave.new_empty(wave.shape[0], n_frames)
    for start in range(0, n_frames, block_frames):
        stop = min(start + block_frames, n_frames)
        out[:, start:stop], level[:, start:stop] = _mfcc_block(wave, lengths, start, stop, basis)
    valid = torch.arange(n_frames, device=wave.device) < n_speech_frames(lengths, sample_rate)[:, None]
    return (out * valid[..., None], level * valid) if energy else out * valid[..., None]


def _mfcc_block(
    wave: torch.Tensor, lengths: torch.Tensor, start: int, stop: int, basis: MelBasis, offset: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames ``start ≤ j < stop``: (B, stop − start, n_coeffs) cepstra and (B, stop − start) energies
    in dB; ``wave[:, 0]`` is sample ``offset``.

    The samples they see (±half a window about each centre ``j · hop``) are cut out with one
    frame to spare before ``start``, whose window would see the cut (it is dropped), and with
    each clip reflected about its own last sample past its end, so that padding never
    enters a window; the first block keeps the STFT's own reflection at sample 0.
    """
    hop = basis.window.shape[0]
    half = hop // 2
    first = max(start - 1, 0)
    pos = torch.arange(first * hop, (stop - 1) * hop + half, device=wave.device)
    end = lengths[:, None] - 1
    index = torch.where(pos <= end, pos, 2 * end - pos).clamp_min(0) - offset
    segment = wave.gather(1, index.expand(wave.shape[0], -1))
    n_fft = 2 * (basis.filters.shape[0] - 1)
    power = AF.spectrogram(segment, 0, basis.window, n_fft, hop, hop, 2.0, False, True, "reflect", True)
    mel = torch.matmul(power.transpose(-1, -2), basis.filters)  # (B, frames, n_mels)
    cepstra = torch.matmul(torch.log(mel + _LOG_FLOOR), basis.dct)
    frames = F.pad(segment[:, None], (half, half), mode="reflect")[:, 0].unfold(1, hop, hop)  # the windows' samples
    energy = 10 * torch.log10(frames[:, start - first : stop - first].var(-1, correction=0) + ENERGY_FLOOR)
    return cepstra[:, start - first : stop - first], energy


class MFCC(nn.Module):
    """:func:`mfcc` as a module holding its :class:`MelBasis` (non-persistent buffers, made from
    ``sample_rate`` and ``n_coeffs``), with a streaming analysis of long clips (:meth:`stream`).

    Args:
        sample_rate: audio rate in Hz.
        n_coeffs: cepstral coefficients kept after dropping c0 (the paper keeps 12).
        basis: the analysis constants, if not those of ``sample_rate`` and ``n_coeffs``
            (:class:`LogMel` passes a log-mel basis); ``n_coeffs`` is then its features per frame.

    Example:
        >>> wave = torch.sin(2 * torch.pi * 440 * torch.arange(32000) / 32000)
        >>> MFCC()(wave).shape
        torch.Size([1, 51, 12])
    """

    window: torch.Tensor
    filters: torch.Tensor
    dct: torch.Tensor

    def __init__(self, sample_rate: int = SAMPLE_RATE, n_coeffs: int = 12, basis: MelBasis | None = None) -> None:
        super().__init__()
        basis = MelBasis.make(sample_rate, n_coeffs, torch.float32) if basis is None else basis
        self.sample_rate = int(sample_rate)
        self.n_coeffs = basis.dct.shape[1]
        self.win_length = _hop(sample_rate)
        self.block_frames = BLOCK_FRAMES
        for name, value in basis._asdict().items():
            self.register_buffer(name, value, persistent=False)  # constants of the config, not learned

    @property
    def basis(self) -> MelBasis:
        """The module's analysis constants."""
        return MelBasis(self.window, self.filters, self.dct)

    def forward(
        self, wave: torch.Tensor, lengths: torch.Tensor | None = None, energy: bool = False
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """:func:`mfcc` of one clip (N,) or a batch (B, N) with ``lengths``: (B, T, n_coeffs) (and (B, T)).

        Raises:
            InputError: as :func:`mfcc`; audio of another dtype than the module's.
        """
        return mfcc(wave, self.sample_rate, self.n_coeffs, lengths, self.basis, self.block_frames, energy)

    def stream(self, pieces: Iterable[torch.Tensor], energy: bool = False) -> tuple[torch.Tensor, ...]:
        """MFCCs of one long clip read as consecutive pieces, analysed a block at a time as they come.

        The frames are those of ``self(torch.cat(list(pieces)))``, but only the samples of the
        frames not analysed yet are held (a block of frames and the piece being read), so an hour
        of audio streamed from a file (:func:`facetorch.io.audio.stream_audio`) needs the memory of
        a block.

        Args:
            pieces: (n_i,) float waveforms at ``sample_rate``, of any sizes, that make up the clip.
            energy: also return the frames' energies (as :func:`mfcc`).

        Returns:
            (mfcc, N): (1, T, n_coeffs) with ``T = n_speech_frames(N)``, and the clip's N samples;
            with ``energy``, (mfcc, energy (1, T), N).

        Raises:
            InputError: as :meth:`forward`, for any piece, or for a clip shorter than one frame.

        Example:
            >>> wave = torch.randn(40_000)
            >>> whole, (pieces, n) = MFCC()(wave), MFCC().stream(wave.split(7_000))
            >>> n, torch.allclose(whole, pieces, atol=1e-5)
            (40000, True)
        """
        hop, half, dtype, basis = self.win_length, self.win_length // 2, self.dct.dtype, self.basis
        out: list[torch.Tensor] = []
        held: list[torch.Tensor] = []  # the pieces of samples offset … total − 1
        offset, total, start = 0, 0, 0  # start: the next frame to analyse
        for piece in pieces:
            if not isinstance(piece, torch.Tensor) or piece.ndim != 1:
                got = tuple(getattr(piece, "shape", ())) or type(piece).__name__
                raise InputError(f"audio pieces must be (n,) tensors, got {got}")
            if piece.dtype != dtype:
                raise InputError(f"audio is {piece.dtype} but this MFCC module is {dtype}: convert one with .to()")
            _check_samples(piece)
            held.append(piece)
            total += piece.numel()
            ready = (total - half) // hop + 1  # frames whose windows lie in the samples read
            if ready - start < self.block_frames:
                continue
            wave, length = torch.cat(held)[None], torch.tensor([total])
            while ready - start >= self.block_frames:
                out.append(_mfcc_block(wave, length, start, start + self.block_frames, basis, offset))
                start += self.block_frames
            keep = (start - 1) * hop  # the next block starts with one frame to spare
            held, offset = [wave[0, keep - offset :]], keep
        if total < self.win_length:
            raise InputError(
                f"audio is shorter than one speech frame ({self.win_length} samples = 20 ms): {total} samples"
            )
        wave, length, n_frames = torch.cat(held)[None], torch.tensor([total]), n_speech_frames(total, self.sample_rate)
        out += [
            _mfcc_block(wave, length, t, min(t + self.block_frames, n_frames), basis, offset)
            for t in range(start, n_frames, self.block_frames)
        ]
        cepstra, level = (torch.cat(parts, 1) for parts in zip(*out, strict=True))
        return (cepstra, level, total) if energy else (cepstra, total)


class LogMel(MFCC):
    """Log mel energies at 50 Hz: :class:`MFCC`'s analysis (its windows, filters, blocks and
    :meth:`~MFCC.stream`) without the DCT, (B, T, n_mels), ``n_mels`` filters from 0 Hz to Nyquist.

    Example:
        >>> wave = torch.sin(2 * torch.pi * 440 * torch.arange(32000) / 32000)
        >>> LogMel(n_mels=40)(wave).shape
        torch.Size([1, 51, 40])
    """

    def __init__(self, sample_rate: int = SAMPLE_RATE, n_mels: int = FBANK_MELS) -> None:
        super().__init__(sample_rate, basis=MelBasis.make(sample_rate, n_mels=n_mels, cepstral=False))


DELTA_RADIUS = 2
"""Frames either side of the regression deltas (±40 ms at 50 Hz, HTK's customary window)."""


def deltas(x: torch.Tensor, lengths: torch.Tensor | None = None, radius: int = DELTA_RADIUS) -> torch.Tensor:
    """Regression deltas along time (HTK), each utterance's ends replicated.

    ``Δx[t] = Σ_{θ=1..radius} θ (x[t+θ] − x[t−θ]) / (2 Σ θ²)`` with ``t ± θ`` clamped into the
    utterance's valid frames: ``torchaudio.functional.compute_deltas(win_length=2·radius + 1)``
    with time as the middle axis, after each utterance's last frame is repeated over its
    padding, so that a zero-padded batch is treated as one by one.

    Args:
        x: (B, T, D) features.
        lengths: (B,) valid frames per utterance, or None (all T).
        radius: frames either side (≥ 1).

    Returns:
        (B, T, D); zero beyond each length.

    Example:
        >>> deltas(torch.tensor([[[0.0], [1.0], [2.0], [3.0], [4.0]]]))[0, :, 0]
        tensor([0.5000, 0.8000, 1.0000, 0.8000, 0.5000])
    """
    if x.ndim != 3:
        raise InputError(f"features must have shape (B, T, D), got {tuple(x.shape)}")
    if radius < 1:
        raise InputError(f"delta radius must be at least 1 frame, got {radius}")
    valid = frame_mask(x, lengths)
    last = (valid.sum(1, keepdim=True) - 1).clamp_min(0)  # (B, 1) each utterance's last frame
    t = torch.arange(x.shape[1], device=x.device)
    filled = x.gather(1, torch.minimum(t, last)[..., None].expand_as(x))  # its last frame over its padding
    out = torchaudio.functional.compute_deltas(filled.transpose(1, 2), win_length=2 * radius + 1)
    return out.transpose(1, 2) * valid[..., None]


def with_deltas(x: torch.Tensor, order: int, lengths: torch.Tensor | None = None) -> torch.Tensor:
    """Features followed by their first ``order`` deltas: ``[x, Δx, ΔΔx][: order + 1]`` concatenated.

    Args:
        x: (B, T, D) features.
        order: 0 (x alone), 1 (x, Δx) or 2 (x, Δx, ΔΔx).
        lengths: (B,) valid frames per utterance, or None (all T).

    Returns:
        (B, T, D · (1 + order)); zero beyond each length.

    Example:
        >>> with_deltas(torch.zeros(1, 4, 12), 2).shape
        torch.Size([1, 4, 36])
    """
    if order not in (0, 1, 2):
        raise InputError(f"delta order must be 0, 1 or 2, got {order}")
    if x.ndim != 3:
        raise InputError(f"features must have shape (B, T, D), got {tuple(x.shape)}")
    parts = [x * frame_mask(x, lengths)[..., None]]
    for _ in range(order):
        parts.append(deltas(parts[-1], lengths))
    return torch.cat(parts, -1)


MAX_AMPLITUDE = 1e6
"""Largest sample magnitude analysed, in full-scale units (±1 is full scale): far above any
recording (a float file in 16-bit units reaches 32768), far below where the float32 power
spectrum overflows (about 1e17); larger samples are a corrupt file's, refused rather than NaN."""


def _check_samples(wave: torch.Tensor) -> None:
    """Raise ``InputError`` for NaN, infinite or absurdly large samples."""
    check_finite(wave, "audio")
    peak = float(wave.abs().max()) if wave.numel() else 0.0
    if peak > MAX_AMPLITUDE:
        raise InputError(
            f"audio holds samples of magnitude up to {peak:.3g}, beyond {MAX_AMPLITUDE:g} times full scale "
            "(corrupt samples?)"
        )


def _check_wave(wave: torch.Tensor, lengths: torch.Tensor | None, win: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Validate audio; return it as (B, N) with (B,) long lengths."""
    if not isinstance(wave, torch.Tensor) or not wave.is_floating_point():
        raise InputError("audio must be a floating-point tensor")
    if wave.ndim == 1:
        wave = wave[None]
    if wave.ndim != 2:
        raise InputError(f"audio must have shape (B, N) or (N,), got {tuple(wave.shape)}")
    _check_samples(wave)
    n = wave.shape[-1]
    if lengths is None:
        lengths = torch.full((wave.shape[0],), n, dtype=torch.long, device=wave.device)
    else:
        lengths = torch.as_tensor(lengths, dtype=torch.long, device=wave.device)
        if lengths.shape != (wave.shape[0],) or bool((lengths > n).any()):
            raise InputError(f"lengths must be (B,) = ({wave.shape[0]},) and ≤ {n}, got {lengths.tolist()}")
    if wave.shape[0] == 0 or bool((lengths < win).any()):
        raise InputError(f"audio is shorter than one speech frame ({win} samples = 20 ms): lengths {lengths.tolist()}")
    return wave, lengths
