"""Phone features at 50 Hz from pocketsphinx's all-phone recogniser (the ``facetorch[phones]`` extra).

pocketsphinx (``pip install 'facetorch[phones]'``; its wheel carries the US-English acoustic
model and the phone language model ``en-us-phone.lm.bin``, so it runs offline) segments a
waveform into phones (:func:`recognise`, 16 kHz, 10 ms frames). Its Python interface gives
no phone posteriors, so the features are **phone-class indicators**: each phone is mapped to
one of the visually distinct :data:`CLASSES` (a viseme grouping: /p b m/ together, /f v/, the
open vowels, …), the 100 Hz one-hot track of the classes is read at the 50 Hz speech frames
(frame j centred at j / 50 s, :mod:`facetorch.speech.features`'s convention; pocketsphinx's
frame k is centred at k / 100 s + 12.8 ms) by linear interpolation, and Gaussian-smoothed
along time with σ = ``sigma`` frames (0: none). Rows sum to 1.

:func:`openness` is the untrained baseline: each phone's fixed mouth openness
(:data:`OPENNESS`: open vowels 1, /p b m/ and silence 0), read and smoothed the same way.

Example (needs the extra):
    >>> wave = torch.zeros(32000)                        # one second of silence at 32 kHz
    >>> phone_features(wave).shape                       # doctest: +SKIP
    torch.Size([51, 16])
"""

from __future__ import annotations

import functools
import os
from typing import Any

import numpy as np
import torch

from ..core.checks import check_finite, check_shape
from ..core.rates import interpolate_at
from ..errors import InputError, MissingExtraError
from .features import n_speech_frames

__all__ = [
    "CLASSES",
    "PHONE_CLASS",
    "OPENNESS",
    "recognise",
    "phone_features",
    "openness",
    "require_phones",
    "phones_available",
]

INSTALL = "pip install 'facetorch[phones]'"

CLASSES = (
    "sil",
    "p b m",
    "f v",
    "th dh",
    "t d n l",
    "k g ng hh",
    "s z",
    "sh zh ch jh",
    "r er",
    "w uw uh",
    "ow ao oy",
    "aa ah",
    "aw ay",
    "ae eh",
    "ey",
    "ih iy y",
)
"""Phone classes of the indicators, each named by its phones (ARPAbet, lower case)."""

PHONE_CLASS = {phone.upper(): i for i, name in enumerate(CLASSES) for phone in name.split()}
"""ARPAbet phone (upper case, as pocketsphinx names them) → its index in :data:`CLASSES`; anything else is silence."""

OPENNESS = {
    **dict.fromkeys(("SIL", "P", "B", "M"), 0.0),
    **dict.fromkeys(("F", "V"), 0.15),
    **dict.fromkeys(("W", "UW"), 0.25),
    **dict.fromkeys(("S", "Z", "SH", "ZH", "CH", "JH", "Y"), 0.3),
    **dict.fromkeys(("T", "D", "N", "L", "TH", "DH", "R", "IY"), 0.35),
    **dict.fromkeys(("ER", "UH", "K", "G", "NG", "HH"), 0.45),
    **dict.fromkeys(("IH", "OW"), 0.55),
    **dict.fromkeys(("EY", "EH", "OY"), 0.65),
    **dict.fromkeys(("AO", "AH"), 0.8),
    **dict.fromkeys(("AE", "AW", "AY"), 0.9),
    "AA": 1.0,
}
"""A fixed mouth openness per ARPAbet phone, in [0, 1] (no training); anything else is 0."""

_RATE = 16000  # pocketsphinx's model rate
_FRAME_S, _CENTRE_S = 0.01, 0.0128  # its frame shift, and the centre of its 25.6 ms window


def require_phones() -> None:
    """Check that the ``phones`` extra is installed.

    Raises:
        MissingExtraError: one line naming ``facetorch[phones]``, if pocketsphinx is missing.
    """
    _decoder()


def phones_available() -> bool:
    """Whether the ``phones`` extra (pocketsphinx) is installed."""
    try:
        require_phones()
    except MissingExtraError:
        return False
    return True


@functools.lru_cache(maxsize=1)
def _decoder() -> Any:
    """pocketsphinx's all-phone decoder, made once per process."""
    try:
        from pocketsphinx import Config, Decoder, get_model_path
    except ImportError:
        raise MissingExtraError(f"phone features need pocketsphinx, which is not installed: {INSTALL}") from None
    model = get_model_path()
    config = Config(
        hmm=os.path.join(model, "en-us", "en-us"),
        allphone=os.path.join(model, "en-us", "en-us-phone.lm.bin"),
        lw=2.0,
        beam=1e-10,
        pbeam=1e-10,
        cmn="batch",  # CMN over the whole utterance, not a running estimate
        loglevel="FATAL",
    )
    return Decoder(config)


def recognise(wave: torch.Tensor, sample_rate: int = 32000) -> list[tuple[str, int, int]]:
    """The phone segmentation of a waveform: ``(phone, first, last)`` in 10 ms frames, inclusive.

    Args:
        wave: (N,) mono waveform in [-1, 1] at ``sample_rate``.
        sample_rate: its rate in Hz (resampled to 16 kHz for pocketsphinx).

    Returns:
        consecutive segments covering the utterance; phones in ARPAbet (``SIL`` for silence,
        ``+SPN+`` / ``+NSN+`` for noise).

    Raises:
        InputError: a waveform that is not (N,), or not finite.
        MissingExtraError: pocketsphinx is not installed.
    """
    check_shape(wave, ["N"], "wave")
    check_finite(wave, "wave")
    if not wave.is_floating_point():
        raise InputError(f"wave must be floating point, got {wave.dtype}")
    decoder = _decoder()
    import torchaudio

    low = torchaudio.functional.resample(wave.float(), sample_rate, _RATE) if sample_rate != _RATE else wave.float()
    pcm = (low.clamp(-1, 1) * 32767).round().to(torch.int16).numpy().tobytes()
    decoder.reinit_feat()  # the front end starts afresh: nothing carries over from the last utterance
    decoder.start_utt()
    decoder.process_raw(pcm, full_utt=True)
    decoder.end_utt()
    return [(seg.word, int(seg.start_frame), int(seg.end_frame)) for seg in decoder.seg()]


def _track(wave: torch.Tensor, sample_rate: int, values: dict[str, np.ndarray], default: np.ndarray) -> torch.Tensor:
    """Per 100 Hz frame the value of its phone (n_100, D): segments laid end to end."""
    segments = recognise(wave, sample_rate)
    n = max((last + 1 for _, _, last in segments), default=0)
    out = np.tile(default, (max(n, 1), 1)).astype(np.float32)
    for phone, first, last in segments:
        out[first : last + 1] = values.get(phone, default)
    return torch.from_numpy(out)


def _at_speech_frames(track: torch.Tensor, n_samples: int, sample_rate: int, sigma: float) -> torch.Tensor:
    """A 100 Hz track (n_100, D) read at the 50 Hz frame centres and Gaussian-smoothed: (M, D)."""
    m = int(n_speech_frames(n_samples, sample_rate))
    times = torch.arange(m, dtype=torch.float64) / 50
    pos = ((times - _CENTRE_S) / _FRAME_S).clamp(0, track.shape[0] - 1)
    x = interpolate_at(track, pos)
    if sigma > 0:
        radius = int(np.ceil(3 * sigma))
        kernel = torch.exp(-0.5 * (torch.arange(-radius, radius + 1, dtype=torch.float32) / sigma) ** 2)
        kernel /= kernel.sum()
        padded = torch.cat([x[:1].expand(radius, -1), x, x[-1:].expand(radius, -1)])  # ends replicated
        x = torch.nn.functional.conv1d(padded.T[:, None], kernel[None, None])[:, 0].T
    return x


def phone_features(wave: torch.Tensor, sample_rate: int = 32000, sigma: float = 1.0) -> torch.Tensor:
    """Phone-class indicators of a waveform at 50 Hz (see the module docstring).

    Args:
        wave: (N,) mono waveform at ``sample_rate``.
        sample_rate: its rate in Hz.
        sigma: σ of the Gaussian smoothing along time, in 50 Hz frames (0: none).

    Returns:
        (M, len(CLASSES)) float32, M = ``n_speech_frames(N, sample_rate)``; rows sum to 1.

    Raises:
        InputError: bad audio or ``sigma`` < 0. MissingExtraError: pocketsphinx missing.
    """
    if not sigma >= 0:
        raise InputError(f"sigma must be ≥ 0 frames, got {sigma}")
    eye = np.eye(len(CLASSES), dtype=np.float32)
    values = {phone: eye[k] for phone, k in PHONE_CLASS.items()}
    return _at_speech_frames(_track(wave, sample_rate, values, eye[0]), wave.numel(), sample_rate, sigma)


def openness(wave: torch.Tensor, sample_rate: int = 32000, sigma: float = 2.0) -> torch.Tensor:
    """The untrained baseline: :data:`OPENNESS` of the recognised phones at 50 Hz, smoothed: (M,)."""
    if not sigma >= 0:
        raise InputError(f"sigma must be ≥ 0 frames, got {sigma}")
    values = {phone: np.array([v], dtype=np.float32) for phone, v in OPENNESS.items()}
    track = _track(wave, sample_rate, values, np.zeros(1, dtype=np.float32))
    return _at_speech_frames(track, wave.numel(), sample_rate, sigma)[:, 0]
