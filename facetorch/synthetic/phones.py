"""The synthetic speaker's phone inventory, random scripts, and coarticulated mouth controls.

:data:`PHONES` holds fourteen phone classes (silence, five vowels, two nasals, three stops, three
fricatives), each with an acoustic recipe and a visual target of the four :data:`CONTROLS`
(opening, width, rounding, jaw). :func:`sample_script` draws random structured speech: phrases of
2–5 word-like groups of 1–3 (C)V(C) syllables, with pauses, every phone 50–250 ms.
:func:`coarticulate` blends the targets by Cohen–Massaro dominance functions into (T, 4)
controls in [0, 1], so the mouth at time t depends on the neighbouring phones.

Example:
    >>> script = sample_script(3.0, seed=0)
    >>> float(script.end[-1]), bool(((script.end - script.start) >= 0.05).all())
    (3.0, True)
    >>> coarticulate(script, torch.tensor([0.5, 1.0])).shape
    torch.Size([2, 4])
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

__all__ = ["Phone", "PHONES", "PHONE_NAMES", "CONTROLS", "Script", "sample_script", "coarticulate"]

CONTROLS = ("opening", "width", "rounding", "jaw")
"""Names of the four mouth controls, in the column order of :func:`coarticulate`."""


@dataclass(frozen=True)
class Phone:
    """One phone class.

    Attributes:
        name: phone symbol.
        kind: ``"silence"``, ``"vowel"``, ``"nasal"``, ``"stop"`` or ``"fricative"``.
        voice: amplitude of the voiced (glottal) source.
        noise: amplitude of the frication noise source.
        band: centre (Hz) and width (octaves, standard deviation) of the noise spectrum.
        burst: amplitude of the release burst (stops only).
        formants: F1..F4 in Hz (for consonants: the locus the formants move towards).
        target: visual target (opening, width, rounding, jaw), each in [0, 1].
        alpha: dominance magnitude of (opening/jaw, width/rounding).
        theta: dominance decay rates (before, after) the segment centre, in 1/s.
        duration: (shortest, longest) duration in seconds.
    """

    name: str
    kind: str
    voice: float
    noise: float
    band: tuple[float, float]
    burst: float
    formants: tuple[float, float, float, float]
    target: tuple[float, float, float, float]
    alpha: tuple[float, float]
    theta: tuple[float, float]
    duration: tuple[float, float]


_NEUTRAL = (500.0, 1500.0, 2500.0, 3500.0)
_NO_BAND = (1000.0, 1.0)

PHONES: tuple[Phone, ...] = (
    Phone(
        "sil",
        "silence",
        0.0,
        0.0,
        _NO_BAND,
        0.0,
        _NEUTRAL,
        (0.0, 0.45, 0.0, 0.0),
        (2.0, 0.5),
        (25.0, 25.0),
        (0.06, 0.235),
    ),
    Phone(
        "a",
        "vowel",
        0.6,
        0.0,
        _NO_BAND,
        0.0,
        (750.0, 1250.0, 2600.0, 3500.0),
        (1.0, 0.6, 0.0, 1.0),
        (1.0, 1.0),
        (12.0, 14.0),
        (0.10, 0.22),
    ),
    Phone(
        "e",
        "vowel",
        0.9,
        0.0,
        _NO_BAND,
        0.0,
        (480.0, 1900.0, 2600.0, 3500.0),
        (0.6, 0.8, 0.0, 0.55),
        (1.0, 1.0),
        (12.0, 14.0),
        (0.09, 0.20),
    ),
    Phone(
        "i",
        "vowel",
        1.4,
        0.0,
        _NO_BAND,
        0.0,
        (290.0, 2300.0, 3000.0, 3700.0),
        (0.28, 1.0, 0.0, 0.25),
        (1.0, 1.0),
        (12.0, 14.0),
        (0.08, 0.18),
    ),
    Phone(
        "o",
        "vowel",
        0.9,
        0.0,
        _NO_BAND,
        0.0,
        (480.0, 850.0, 2500.0, 3500.0),
        (0.55, 0.3, 0.7, 0.6),
        (1.0, 1.2),
        (12.0, 14.0),
        (0.09, 0.20),
    ),
    Phone(
        "u",
        "vowel",
        1.4,
        0.0,
        _NO_BAND,
        0.0,
        (310.0, 800.0, 2250.0, 3400.0),
        (0.22, 0.1, 1.0, 0.3),
        (1.0, 1.6),
        (12.0, 14.0),
        (0.08, 0.18),
    ),
    Phone(
        "m",
        "nasal",
        0.6,
        0.0,
        _NO_BAND,
        0.0,
        (260.0, 1000.0, 2200.0, 3300.0),
        (0.0, 0.5, 0.0, 0.1),
        (8.0, 0.5),
        (35.0, 40.0),
        (0.06, 0.13),
    ),
    Phone(
        "n",
        "nasal",
        0.6,
        0.0,
        _NO_BAND,
        0.0,
        (260.0, 1500.0, 2500.0, 3400.0),
        (0.15, 0.5, 0.0, 0.15),
        (0.5, 0.2),
        (25.0, 25.0),
        (0.06, 0.13),
    ),
    Phone(
        "p",
        "stop",
        0.0,
        0.0,
        (900.0, 1.2),
        0.5,
        (500.0, 900.0, 2200.0, 3300.0),
        (0.0, 0.5, 0.0, 0.1),
        (8.0, 0.5),
        (35.0, 40.0),
        (0.06, 0.12),
    ),
    Phone(
        "t",
        "stop",
        0.0,
        0.0,
        (4500.0, 0.5),
        0.5,
        (400.0, 1800.0, 2700.0, 3500.0),
        (0.15, 0.55, 0.0, 0.15),
        (0.5, 0.2),
        (25.0, 25.0),
        (0.06, 0.12),
    ),
    Phone(
        "k",
        "stop",
        0.0,
        0.0,
        (2000.0, 0.4),
        0.5,
        (400.0, 2000.0, 2600.0, 3500.0),
        (0.25, 0.5, 0.0, 0.3),
        (0.5, 0.2),
        (25.0, 25.0),
        (0.06, 0.12),
    ),
    Phone(
        "f",
        "fricative",
        0.0,
        0.06,
        (4000.0, 1.3),
        0.0,
        (400.0, 1100.0, 2300.0, 3400.0),
        (0.08, 0.5, 0.0, 0.15),
        (3.0, 0.5),
        (30.0, 30.0),
        (0.08, 0.18),
    ),
    Phone(
        "s",
        "fricative",
        0.0,
        0.12,
        (6500.0, 0.35),
        0.0,
        (400.0, 1800.0, 2700.0, 3500.0),
        (0.12, 0.8, 0.0, 0.1),
        (2.0, 0.7),
        (25.0, 25.0),
        (0.08, 0.18),
    ),
    Phone(
        "sh",
        "fricative",
        0.0,
        0.15,
        (3000.0, 0.4),
        0.0,
        (400.0, 1900.0, 2500.0, 3400.0),
        (0.2, 0.25, 0.7, 0.15),
        (2.0, 1.5),
        (25.0, 20.0),
        (0.08, 0.18),
    ),
)
"""The phone inventory, index = phone id: an acoustic recipe (:mod:`.voice`) and a visual target.

    ======  ==========  ===============================  =========================================
    phone   class       sound                            mouth target (opening, width, round, jaw)
    ======  ==========  ===============================  =========================================
    sil     silence     background noise floor           closed, neutral           (0, .45, 0, 0)
    a       open V      F1 750 F2 1250 Hz, loudest       wide open, jaw down       (1, .60, 0, 1)
    e       mid V       F1 480 F2 1900                   half open, spread         (.6, .80, 0, .55)
    i       spread V    F1 290 F2 2300, quieter          slightly open, spread     (.28, 1, 0, .25)
    o       mid-round V F1 480 F2 850                    half open, rounded        (.55, .30, .7, .6)
    u       round V     F1 310 F2 800, quieter           small round opening       (.22, .10, 1, .3)
    m       nasal       low murmur, F2 1000              lips closed               (0, .50, 0, .1)
    n       nasal       low murmur, F2 1500              lips free (tongue)        (.15, .50, 0, .15)
    p       stop        closure + low diffuse burst      lips closed               (0, .50, 0, .1)
    t       stop        closure + high (4.5 kHz) burst   lips free                 (.15, .55, 0, .15)
    k       stop        closure + mid (2 kHz) burst      lips free                 (.25, .50, 0, .3)
    f       fricative   weak broad noise 1.5–8 kHz       lower lip to teeth        (.08, .50, 0, .15)
    s       fricative   noise around 6.5 kHz             teeth together, spread    (.12, .80, 0, .1)
    sh      fricative   noise around 3 kHz               protruded, rounded        (.2, .25, .7, .15)
    ======  ==========  ===============================  =========================================
"""

PHONE_NAMES = tuple(p.name for p in PHONES)
_ID = {name: i for i, name in enumerate(PHONE_NAMES)}
_VOWELS = [_ID[n] for n in ("a", "e", "i", "o", "u")]
_CONSONANTS = [_ID[n] for n in ("m", "n", "p", "t", "k", "f", "s", "sh")]
_MIN_DUR, _MAX_DUR = 0.05, 0.25
_WINDOW = 16  # neighbouring segments on each side that a frame's mouth can depend on


@dataclass(frozen=True)
class Script:
    """A phone sequence that fills a recording exactly.

    Attributes:
        ids: (S,) int64 phone ids into :data:`PHONES`.
        start: (S,) float64 start times in seconds; ``start[0] == 0``.
        end: (S,) float64 end times; ``end[s] == start[s + 1]``, ``end[-1]`` = duration.
        phrase: (S,) int64 phrase index of each segment (pitch declination restarts per phrase).
    """

    ids: np.ndarray
    start: np.ndarray
    end: np.ndarray
    phrase: np.ndarray

    @property
    def names(self) -> list[str]:
        """Phone names, one per segment."""
        return [PHONE_NAMES[i] for i in self.ids]

    def segments(self) -> list[list[float | str]]:
        """``[[start_s, end_s, name], ...]``, JSON-able."""
        return [[float(a), float(b), n] for a, b, n in zip(self.start, self.end, self.names, strict=True)]


def _words(rng: np.random.Generator, seconds: float) -> tuple[list[int], list[float], list[int]]:
    """Phone ids, nominal durations and phrase indices until a little past ``seconds``."""
    ids: list[int] = []
    durs: list[float] = []
    phrase: list[int] = []

    def add(i: int, k: int) -> None:
        lo, hi = PHONES[i].duration
        ids.append(i)
        durs.append(float(rng.uniform(lo, hi)))
        phrase.append(k)

    k = 0
    add(_ID["sil"], k)
    while sum(durs) < seconds + _MAX_DUR:
        for w in range(int(rng.integers(2, 6))):
            if w and rng.random() < 0.35:
                add(_ID["sil"], k)
            for _ in range(int(rng.integers(1, 4))):
                if rng.random() < 0.8:
                    add(int(rng.choice(_CONSONANTS)), k)
                add(int(rng.choice(_VOWELS)), k)
                if rng.random() < 0.3:
                    add(int(rng.choice(_CONSONANTS)), k)
        k += 1
        add(_ID["sil"], k)
    return ids, durs, phrase


def sample_script(seconds: float, seed: int) -> Script:
    """Random speech filling exactly ``seconds``, fixed by ``seed``.

    Nominal durations are drawn from each phone's range (within [60, 235] ms); the
    sequence is cut at the segment boundary nearest ``seconds`` and stretched uniformly
    to end exactly there, by a factor within ``1 ± 0.125 / seconds``, which keeps every
    phone within [50, 250] ms for recordings of 2 s or more (shorter ones are clipped to
    that range and the last phone absorbs the difference).

    Args:
        seconds: recording length, > 0.
        seed: what is said.

    Returns:
        The :class:`Script`.
    """
    rng = np.random.default_rng([int(seed), 1])
    ids, durs, phrase = _words(rng, seconds)
    ends = np.cumsum(durs)
    n = int(np.searchsorted(ends, seconds))  # ends[n] >= seconds > ends[n-1]
    if n > 0 and seconds - ends[n - 1] < ends[n] - seconds:
        n -= 1
    n = n + 1
    dur = np.clip(np.asarray(durs[:n]) * (seconds / ends[n - 1]), _MIN_DUR, _MAX_DUR)
    end = np.cumsum(dur)
    end[-1] = seconds
    start = np.concatenate([[0.0], end[:-1]])
    return Script(np.asarray(ids[:n], dtype=np.int64), start, end, np.asarray(phrase[:n], dtype=np.int64))


def _table(dtype: torch.dtype) -> dict[str, torch.Tensor]:
    """Visual parameters of the inventory as tensors: targets (P, 4), alpha (P, 4), theta (P, 2)."""
    alpha = torch.tensor([[p.alpha[0], p.alpha[1], p.alpha[1], p.alpha[0]] for p in PHONES], dtype=dtype)
    return {
        "target": torch.tensor([p.target for p in PHONES], dtype=dtype),
        "alpha": alpha,
        "theta": torch.tensor([p.theta for p in PHONES], dtype=dtype),
    }


_SHAPE_SPREAD = torch.tensor([1.0, 0.6, 0.6, 1.0])
"""Decay-rate factor per control: lip shape (width, rounding) spreads further than opening."""


def coarticulate(script: Script, times: torch.Tensor) -> torch.Tensor:
    """Mouth controls at given times by dominance blending of the phone targets (Cohen & Massaro 1993).

    Each segment ``s`` (centre ``c_s``) exerts on each control ``p`` a dominance decaying away from
    its centre, at rate θ⁻ before it (anticipation) and θ⁺ after it (carry-over)::

        D_sp(t) = α_sp · exp(−θ_s^± |t − c_s|)        p(t) = Σ_s D_sp(t) T_sp / Σ_s D_sp(t)

    Only the 16 segments on either side of the one containing ``t`` take part (the
    farther ones change the result by less than 1e-5), so the cost is linear in time.

    Args:
        script: the phone sequence.
        times: (T,) times in seconds (may lie outside the recording; the ends extend).

    Returns:
        (T, 4) controls (opening, width, rounding, jaw), each in [0, 1], dtype of ``times``.
    """
    dtype = times.dtype
    tab = _table(dtype)
    ids = torch.from_numpy(script.ids)
    centre = torch.from_numpy((script.start + script.end) / 2).to(dtype)
    here = torch.searchsorted(torch.from_numpy(script.end).to(dtype), times, right=True)
    seg = (here[:, None] + torch.arange(-_WINDOW, _WINDOW + 1)).clamp(0, len(ids) - 1)  # (T, K)
    # each segment once: clamped duplicates at the ends get zero weight
    unique = torch.ones_like(seg, dtype=torch.bool)
    unique[:, 1:] = seg[:, 1:] != seg[:, :-1]
    phone = ids[seg]
    tau = times[:, None] - centre[seg]  # (T, K)
    rate = torch.where(tau < 0, tab["theta"][phone, 0], tab["theta"][phone, 1])  # (T, K)
    dom = tab["alpha"][phone] * torch.exp(-(rate * tau.abs())[..., None] * _SHAPE_SPREAD.to(dtype))  # (T, K, 4)
    dom = dom * unique[..., None]
    return (dom * tab["target"][phone]).sum(1) / dom.sum(1)
