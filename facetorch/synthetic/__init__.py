"""A synthetic talking-head speaker: ground-truth corpora for demos, tests and benchmarks.

``make_corpus(seconds, size, speaker, seed)`` returns a :class:`~facetorch.io.corpus.Corpus`
whose every part is known: what is said (``seed``: a random phone script, :mod:`.phones`), how
it sounds (a source–filter voice at 32 kHz, :mod:`.voice`), how the mouth moves (phone targets
blended by Cohen–Massaro dominance, leading the sound by the speaker's ``lead_ms``), what is
seen (a colour face drawn analytically at 25 fps with blinks and a small head motion,
:mod:`.face`, :mod:`.motion`) and where its 68 landmarks are (points of the drawn curves). The
ground truth goes into ``corpus.meta["synthetic"]`` as JSON-able lists.

Example:
    >>> corpus = make_corpus(seconds=1.0, size=64, speaker=0, seed=0)
    >>> corpus.frames.shape, corpus.audio.shape, corpus.landmarks.shape
    (torch.Size([25, 64, 64, 3]), torch.Size([32000]), torch.Size([25, 68, 2]))
    >>> sorted(corpus.meta["synthetic"])
    ['blink', 'controls', 'lead_ms', 'phones', 'pose', 'seed', 'size', 'speaker']
"""

from __future__ import annotations

import math

import torch

from ..core.rates import SAMPLE_RATE, VIDEO_FPS
from ..errors import InputError
from ..io.corpus import Corpus
from ..io.layout import IBUG68
from .face import FaceMotion, draw_face, landmarks
from .motion import blinks, head_pose
from .phones import CONTROLS, PHONE_NAMES, PHONES, coarticulate, sample_script
from .speaker import Speaker, make_speaker
from .voice import synthesize

__all__ = ["make_corpus", "make_speaker", "Speaker", "PHONES", "PHONE_NAMES", "CONTROLS", "MIN_SIZE", "VERSION"]

VERSION = 2
"""Bumped whenever the same arguments make a different corpus, so caches can key on it.

2: the small features are box-filtered."""

MIN_SIZE = 32
"""Smallest image size the face can be drawn at."""


def _check(seconds: float, size: int, speaker: int, seed: int, fps: float) -> None:
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise InputError(f"seconds must be a positive finite number, got {seconds!r}")
    if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise InputError(f"fps must be a positive finite number, got {fps!r}")
    if round(seconds * fps) < 1:
        raise InputError(f"{seconds} s at {fps} fps is less than one frame")
    if not isinstance(size, int) or isinstance(size, bool) or size < MIN_SIZE:
        raise InputError(f"size must be an integer of at least {MIN_SIZE} pixels, got {size!r}")
    for name, value in (("speaker", speaker), ("seed", seed)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise InputError(f"{name} must be a non-negative integer, got {value!r}")


def make_corpus(
    seconds: float = 60.0,
    size: int = 128,
    speaker: int = 0,
    seed: int = 0,
    fps: float = VIDEO_FPS,
    progress: bool = False,
) -> Corpus:
    """Generate a synthetic talking-head corpus with exact ground truth.

    Args:
        seconds: duration; T = round(seconds · fps) frames and N = round(seconds · 32000) samples.
        size: frame height and width in pixels (≥ ``MIN_SIZE``).
        speaker: identity (face geometry, colours, voice, audio–visual lead).
        seed: what is said, and the blinks and head motion.
        fps: video frame rate; frame i shows the face at t = i / fps.
        progress: show a tqdm bar while rendering.

    Returns:
        A :class:`~facetorch.io.corpus.Corpus` with layout ``"ibug68"``, all frames valid and
        ``meta["synthetic"]`` holding ``speaker``, ``seed``, ``size``, ``phones``
        ([[start_s, end_s, name], ...]), per-frame ``controls`` (opening, width, rounding,
        jaw), ``blink`` (0 open … 1 closed), ``pose`` (dx, dy in pixels, angle_deg) and
        ``lead_ms``.

    Raises:
        InputError: on a non-positive duration or frame rate, a too small size, or a
            negative speaker or seed.
    """
    _check(seconds, size, speaker, seed, fps)
    identity = make_speaker(speaker)
    script = sample_script(float(seconds), seed)
    n_frames, n_samples = round(seconds * fps), round(seconds * SAMPLE_RATE)
    times = torch.arange(n_frames, dtype=torch.float64) / fps
    motion = FaceMotion(
        controls=coarticulate(script, times + identity.lead_ms / 1000),
        blink=blinks(times, seed),
        pose=head_pose(times, seed),
    )
    frames = draw_face(identity, motion, size, progress=progress)
    points = landmarks(identity, motion.to(torch.float32), size)
    audio = synthesize(script, identity, seed, n_samples, SAMPLE_RATE)
    meta = {
        "speaker": speaker,
        "seed": seed,
        "size": size,
        "phones": script.segments(),
        "controls": {name: motion.controls[:, i].tolist() for i, name in enumerate(CONTROLS)},
        "blink": motion.blink.tolist(),
        "pose": {name: motion.pose[:, i].tolist() for i, name in enumerate(("dx", "dy", "angle_deg"))},
        "lead_ms": identity.lead_ms,
    }
    return Corpus(
        frames=frames,
        fps=float(fps),
        audio=audio,
        landmarks=points,
        valid=torch.ones(n_frames, dtype=torch.bool),
        layout=IBUG68.name,
        meta={"synthetic": meta},
    )
