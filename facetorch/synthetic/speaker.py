"""Speaker identities: everything about the synthetic speaker that does not change while it talks.

``make_speaker(k)`` draws one identity from a generator seeded by ``k`` alone: face
geometry (as fractions of the image size), skin, lip, iris, hair and background
colours, and the voice (mean pitch, vocal-tract length as a formant scale factor,
glottal spectral width, breathiness) and the audio–visual lead. What the speaker
says, and its blinks and head motion, are fixed by the corpus seed instead.

Example:
    >>> a, b = make_speaker(0), make_speaker(1)
    >>> a == make_speaker(0), a.f0 != b.f0
    (True, True)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Speaker", "make_speaker"]

RGB = tuple[float, float, float]


@dataclass(frozen=True)
class Speaker:
    """One synthetic identity. Lengths are fractions of the image size; colours RGB in [0, 1].

    Face frame: origin at the face centre, x to the image right, y down.
    """

    # voice
    f0: float  # mean pitch, Hz
    formant_scale: float  # 1 / relative vocal-tract length
    glottal_width: float  # Hz, spectral width of the glottal pulse
    breathiness: float
    lead_ms: float  # the mouth moves this long before the sound
    # head
    face_centre: tuple[float, float]  # image position of the face-frame origin
    face_width: float  # half-width of the head
    face_top: float  # centre to crown
    face_bottom: float  # centre to chin, mouth closed
    jaw_drop: float  # chin displacement at jaw = 1
    jaw_square: float  # squareness of the lower face, 0 = elliptic
    hairline: float  # y of the hairline at the face centre line (negative = above)
    neck_width: float
    # eyes and brows
    eye_x: float
    eye_y: float
    eye_width: float  # half-width
    eye_upper: float  # upper-lid height above the corner line
    eye_lower: float
    iris: float  # radius
    brow_gap: float  # brow centre line above eye_y
    brow_width: float  # half-width
    brow_thickness: float
    brow_arch: float
    # nose
    nose_tip: float  # y of the tip (landmark 30)
    nose_base: float  # y of the base line (landmarks 31..35)
    nose_width: float  # half-width of the base
    # mouth
    mouth_y: float
    mouth_width: float  # half-width at width control 0.5
    upper_lip: float  # thickness
    lower_lip: float
    cupid_bow: float  # depth of the upper-lip dip, fraction of its thickness
    max_gap: float  # inner-lip gap at opening 1
    # colours
    skin: RGB
    lip: RGB
    iris_colour: RGB
    hair: RGB
    background: tuple[RGB, RGB]  # top, bottom


def _mix(a: RGB, b: RGB, w: float) -> RGB:
    return tuple(float((1 - w) * x + w * y) for x, y in zip(a, b, strict=True))  # type: ignore[return-value]


def make_speaker(k: int) -> Speaker:
    """The identity of speaker ``k`` (any non-negative integer)."""
    rng = np.random.default_rng([int(k), 7])

    def u(lo, hi):
        return float(rng.uniform(lo, hi))

    skin = _mix((0.93, 0.76, 0.64), (0.45, 0.30, 0.22), u(0.0, 1.0))
    lip = _mix(skin, (0.72, 0.22, 0.26), u(0.45, 0.65))
    low_voice = rng.random() < 0.5
    eye_y = u(-0.11, -0.08)
    nose_tip = u(0.05, 0.07)
    return Speaker(
        f0=u(95, 140) if low_voice else u(175, 235),
        formant_scale=u(0.92, 1.0) if low_voice else u(1.05, 1.15),
        glottal_width=u(1600, 2400),
        breathiness=u(0.01, 0.05),
        lead_ms=u(40.0, 80.0),
        face_centre=(0.5 + u(-0.015, 0.015), 0.5 + u(0.0, 0.02)),
        face_width=u(0.28, 0.32),
        face_top=u(0.38, 0.42),
        face_bottom=u(0.34, 0.37),
        jaw_drop=u(0.035, 0.045),
        jaw_square=u(0.1, 0.35),
        hairline=u(-0.30, -0.22),
        neck_width=u(0.14, 0.17),
        eye_x=u(0.115, 0.135),
        eye_y=eye_y,
        eye_width=u(0.05, 0.06),
        eye_upper=u(0.026, 0.033),
        eye_lower=u(0.014, 0.019),
        iris=u(0.019, 0.022),
        brow_gap=u(0.055, 0.07),
        brow_width=u(0.065, 0.078),
        brow_thickness=u(0.014, 0.022),
        brow_arch=u(0.008, 0.016),
        nose_tip=nose_tip,
        nose_base=nose_tip + u(0.018, 0.026),
        nose_width=u(0.035, 0.045),
        mouth_y=u(0.17, 0.2),
        mouth_width=u(0.08, 0.095),
        upper_lip=u(0.016, 0.024),
        lower_lip=u(0.022, 0.03),
        cupid_bow=u(0.2, 0.45),
        max_gap=u(0.09, 0.11),
        skin=skin,
        lip=lip,
        iris_colour=_mix((0.35, 0.22, 0.12), (0.25, 0.42, 0.55), u(0.0, 1.0)),
        hair=_mix((0.08, 0.06, 0.05), (0.55, 0.38, 0.2), u(0.0, 1.0)),
        background=(
            _mix((0.55, 0.62, 0.7), (0.7, 0.66, 0.55), u(0, 1)),
            _mix((0.3, 0.34, 0.4), (0.42, 0.36, 0.3), u(0, 1)),
        ),
    )
