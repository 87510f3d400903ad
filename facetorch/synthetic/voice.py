"""The synthetic speaker's voice: a source–filter synthesiser run in the STFT domain.

A glottal pulse train with a pitch contour through four formant resonators, plus shaped noise
(fricatives, stop bursts, aspiration), each filtered by its own time-varying envelope that the
phones and the coarticulated mouth posture set (:func:`synthesize`); the face shows the same
posture ``lead_ms`` earlier.

Example:
    >>> from facetorch.synthetic.phones import sample_script
    >>> from facetorch.synthetic.speaker import make_speaker
    >>> wave = synthesize(sample_script(1.0, seed=0), make_speaker(0), 0, 32000, 32000)
    >>> wave.shape, wave.dtype, bool(wave.abs().max() <= 0.9)
    (torch.Size([32000]), torch.float32, True)
"""

from __future__ import annotations

import math

import numpy as np
import torch

from ..core.rates import interpolate_at
from .phones import PHONES, Script, coarticulate
from .speaker import Speaker

__all__ = ["synthesize"]

_N_FFT, _HOP = 512, 128
_GRID = 1000  # control grid, Hz
_BANDWIDTHS = (80.0, 100.0, 140.0, 200.0)
_RELEASE = 0.65  # stop closure as a fraction of the segment
_PEAK = 0.89
_FLOOR = 1.26e-4  # −78 dB re full scale


def _gauss_smooth(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Smooth (M, C) columns along time with a Gaussian of ``sigma`` grid steps (edges replicated)."""
    half = int(math.ceil(3 * sigma))
    k = torch.exp(-0.5 * (torch.arange(-half, half + 1, dtype=x.dtype) / sigma) ** 2)
    k = (k / k.sum()).expand(x.shape[1], 1, -1)
    padded = torch.nn.functional.pad(x.T[None], (half, half), mode="replicate")
    return torch.nn.functional.conv1d(padded, k, groups=x.shape[1])[0].T


def _tracks(script: Script, speaker: Speaker, seconds: float, seed: int) -> dict[str, torch.Tensor]:
    """Control tracks on the 1 ms grid: voice and noise amplitude, f0, formants (M, 4), noise band."""
    t = torch.arange(int(math.ceil(seconds * _GRID)) + 2, dtype=torch.float64) / _GRID
    end = torch.from_numpy(script.end)
    seg = torch.searchsorted(end, t, right=True).clamp(max=len(end) - 1)
    phone = torch.from_numpy(script.ids)[seg]
    start = torch.from_numpy(script.start)[seg]
    pos = (t - start) / (end[seg] - start)

    def col(attr: str) -> torch.Tensor:
        return torch.tensor([getattr(p, attr) for p in PHONES], dtype=torch.float64)[phone]

    is_stop = torch.tensor([p.kind == "stop" for p in PHONES])[phone]
    since = (pos - _RELEASE) * (end[seg] - start)  # seconds since the release
    burst = col("burst") * torch.where(since >= 0, torch.exp(-since.clamp(min=0) / 0.006) + 0.15, 0.0)
    noise = torch.where(is_stop, burst, col("noise"))
    band = torch.tensor([p.band for p in PHONES], dtype=torch.float64)[phone]
    band = torch.stack([torch.log2(band[:, 0] * speaker.formant_scale), band[:, 1]], 1)
    formants = torch.tensor([p.formants for p in PHONES], dtype=torch.float64)[phone] * speaker.formant_scale

    rng = np.random.default_rng([int(seed), 3])
    phase = rng.uniform(0, 2 * math.pi, 2)
    phrase_start = torch.from_numpy(script.start[np.searchsorted(script.phrase, script.phrase)])[seg]
    declination = 2.0 * torch.exp(-(t - phrase_start) / 1.5) - 1.0
    semitones = 1.2 * torch.sin(2 * math.pi * 0.21 * t + phase[0]) + 0.8 * torch.sin(2 * math.pi * 0.53 * t + phase[1])
    f0 = speaker.f0 * 2 ** ((semitones + declination) / 12)
    # the articulators' actual posture (coarticulated) moves the formants away from the phone's
    # canonical values: a wider opening raises F1, more rounding lowers F2; it is also louder
    posture = coarticulate(script, t)  # (M, 4) opening, width, rounding, jaw at time t
    canonical = torch.tensor([p.target for p in PHONES], dtype=torch.float64)[phone]
    deviation = _gauss_smooth(posture - canonical, 12.0)
    formants = _gauss_smooth(formants, 12.0)
    formants[:, 0] *= (1 + 0.5 * deviation[:, 0]).clamp(min=0.6)
    formants[:, 1] *= (1 - 0.25 * deviation[:, 2]).clamp(min=0.6)
    return {
        "voice": _gauss_smooth(col("voice")[:, None], 6.0)[:, 0] * (0.75 + 0.5 * posture[:, 0]),
        "noise": _gauss_smooth(noise[:, None], 1.5)[:, 0],
        "f0": f0,
        "formants": formants,
        "band": _gauss_smooth(band, 4.0),
    }


def _to_samples(x: torch.Tensor, n: int, sample_rate: int) -> torch.Tensor:
    """Linear interpolation of a 1 ms-grid track (M,) to ``n`` samples."""
    return interpolate_at(x[:, None], torch.arange(n, dtype=torch.float64) * (_GRID / sample_rate))[:, 0]


def _formant_envelope(formants: torch.Tensor, omega: torch.Tensor, sample_rate: int) -> torch.Tensor:
    """Cascade resonator magnitude: formants (F, 4) Hz, omega (K,) rad/sample → (F, K)."""
    theta = (2 * math.pi / sample_rate) * formants[..., None]  # (F, 4, 1)
    r = torch.exp(-math.pi * torch.tensor(_BANDWIDTHS, dtype=formants.dtype) / sample_rate)[:, None]
    gain = 1 - 2 * r * torch.cos(theta) + r**2
    den = torch.sqrt((1 - 2 * r * torch.cos(theta - omega) + r**2) * (1 - 2 * r * torch.cos(theta + omega) + r**2))
    return (gain / den).prod(-2)


def synthesize(script: Script, speaker: Speaker, seed: int, n_samples: int, sample_rate: int) -> torch.Tensor:
    """Speak ``script`` in ``speaker``'s voice.

    Voiced source: the phase ``φ = 2π ∫ f0`` drives a von Mises pulse ``exp(κ (cos φ − 1))``,
    ``κ = (σ_g / f0)²`` (harmonics falling off as a Gaussian of width σ_g), plus breath noise; its
    envelope is four digital formant resonators of unit DC gain times lip radiation
    ``|1 − e^{−jω}|``::

        |H_k(ω)| = (1 − 2 r cos θ_k + r²) / (|1 − r e^{j(θ_k − ω)}| · |1 − r e^{−j(θ_k + ω)}|),
        θ_k = 2π F_k / sr,  r = exp(−π B_k / sr)

    Noise source: white noise in a Gaussian band in log-frequency (fricatives, bursts,
    aspiration). The coarticulated posture moves F1 up with the opening and F2 down with the
    rounding, and a wider opening is louder (× 0.75 + 0.5 · opening). f0 is the speaker's mean
    moved by two slow sinusoids and a declination restarting each phrase; source amplitudes,
    formants and noise bands are step functions of the phones on a 1 ms grid smoothed by short
    Gaussians (formants by 12 ms); a stop is a silent closure for 65 % of its segment, then a
    6 ms burst and aspiration. Filtering multiplies each source's STFT (512-point Hann, hop
    128) by its envelope and overlap-adds; the result is scaled to a peak of 0.89 over a
    −78 dB noise floor.

    Args:
        script: phone sequence covering ``n_samples / sample_rate`` seconds.
        speaker: the identity (pitch, formant scale, glottal width, breathiness).
        seed: fixes the noise sources and the pitch contour's phases.
        n_samples: output length N.
        sample_rate: Hz.

    Returns:
        (N,) float32 waveform, peak ≤ 0.89 + floor.
    """
    tracks = _tracks(script, speaker, n_samples / sample_rate, seed)
    white = torch.from_numpy(np.random.default_rng([int(seed), 2]).standard_normal((3, n_samples), dtype=np.float32))
    f0 = _to_samples(tracks["f0"], n_samples, sample_rate)
    phi = (torch.cumsum(2 * math.pi * f0 / sample_rate, 0) % (2 * math.pi)).float()  # phase summed in float64
    kappa = ((speaker.glottal_width / f0) ** 2).float()
    pulse = (torch.exp(kappa * (torch.cos(phi) - 1)) - torch.special.i0e(kappa)) * kappa**0.25
    voiced = (pulse + speaker.breathiness * white[0]) * _to_samples(tracks["voice"], n_samples, sample_rate).float()
    noise = white[1] * _to_samples(tracks["noise"], n_samples, sample_rate).float()

    window = torch.hann_window(_N_FFT)
    spec = torch.stft(torch.stack([voiced, noise]), _N_FFT, _HOP, window=window, return_complex=True)  # (2, K, F)
    n_frames = spec.shape[-1]
    at = torch.round(torch.arange(n_frames) * (_HOP * _GRID / sample_rate)).long().clamp(max=tracks["f0"].shape[0] - 1)
    omega = torch.linspace(0, math.pi, _N_FFT // 2 + 1)
    radiation = 2 * torch.sin(omega / 2)
    v_env = _formant_envelope(tracks["formants"][at].float(), omega, sample_rate) * radiation  # (F, K)
    freq = omega * (sample_rate / (2 * math.pi))
    centre, width = tracks["band"][at].float().T
    octaves = torch.log2(freq.clamp(min=1.0))[None] - centre[:, None]
    n_env = torch.exp(-0.5 * (octaves / width[:, None]) ** 2)
    out = torch.istft(spec[0] * v_env.T + spec[1] * n_env.T, _N_FFT, _HOP, window=window, length=n_samples)
    return out * (_PEAK / out.abs().max().clamp(min=1e-12)) + _FLOOR * white[2]
