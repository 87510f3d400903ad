"""The main job on the built-in default: a synthetic speaker, trained and animated end to end.

:func:`run_demo` makes a synthetic speaker (:mod:`facetorch.synthetic`) saying one thing
for training and another for testing, trains a :class:`~facetorch.model.TalkingHead` on the
first, animates the second's audio alone (mouth by the default ``paper`` trellis, face by the parent
approximation), renders it in colour and writes:

* ``demo.mp4`` — the animation with the test audio;
* ``comparison.mp4`` — the recording (left) beside the animation (right), with the audio;
* ``speaker.pt`` — the trained model;
* ``lipsync.json`` — the held-out lip-sync table of :func:`facetorch.evaluate.evaluate`.

The four names are checked before the work (none may be a folder, the folder must take
new files: their temporary files are made then). They are written when all the work has
succeeded, each under its temporary name, and renamed into place together at the end; if a
rename fails, those already made are undone (the earlier files put back), so a run that
fails leaves the folder as it found it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch

from .core.rates import VIDEO_FPS
from .errors import InputError, MediaError
from .evaluate import Evaluation, evaluate
from .io.files import temporary_beside
from .io.video import write_video
from .model import TalkingHead
from .pipeline import animate, render_animation
from .synthetic import make_corpus

__all__ = ["DemoResult", "run_demo"]

MIN_TEST_FRAMES = 3
"""Frames the held-out evaluation scores at the least (:func:`facetorch.evaluate.evaluate`)."""

NAMES = ("demo.mp4", "comparison.mp4", "speaker.pt", "lipsync.json")
"""The files :func:`run_demo` writes in its folder."""


@dataclass
class DemoResult:
    """What :func:`run_demo` wrote, and the lip-sync evaluation."""

    video: Path
    comparison: Path
    model: Path
    scores: Path
    evaluation: Evaluation


def run_demo(
    out_dir: str | os.PathLike,
    train_seconds: float = 40.0,
    test_seconds: float = 10.0,
    size: int = 128,
    states: int = 16,
    speaker: int = 0,
    progress: bool = False,
) -> DemoResult:
    """Train on one synthetic recording, animate another's audio, write the videos.

    Args:
        out_dir: folder for the outputs (created if need be; the four files are replaced,
            all of them or, when anything fails, none).
        train_seconds, test_seconds: durations of the training and test recordings.
        size: frame size in pixels.
        states: dual-HMM states.
        speaker: the synthetic identity (training uses seed 1, testing seed 2).
        progress: tqdm bars.

    Raises:
        InputError: a test recording too short to evaluate, or one of the four names taken
            by a folder (before any work).
        MediaError: the folder cannot be made or take new files (before any work), or a
            file cannot be written (nothing is left then).
        FacetorchError: from the training or the animation; nothing is written then.
    """
    test_frames = round(test_seconds * VIDEO_FPS)
    if test_frames < MIN_TEST_FRAMES:
        raise InputError(
            f"a {test_seconds:g} s test recording has {test_frames} frames at {VIDEO_FPS:g} fps; "
            f"the held-out evaluation needs at least {MIN_TEST_FRAMES} ({MIN_TEST_FRAMES / VIDEO_FPS:g} s)"
        )
    out = Path(out_dir)
    targets = [out / name for name in NAMES]
    for target in targets:
        if target.is_dir():
            raise InputError(f"cannot write {target}: it is a folder; move it away or give another OUT_DIR")
    made = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise MediaError(f"cannot write {out}: {e.strerror or e}") from None
    temporary: list[Path] = []
    try:
        temporary.extend(temporary_beside(target, f".part{target.suffix}") for target in targets)
        video, comparison, model, scores = temporary
        train = make_corpus(seconds=train_seconds, size=size, speaker=speaker, seed=1, fps=VIDEO_FPS, progress=progress)
        test = make_corpus(seconds=test_seconds, size=size, speaker=speaker, seed=2, fps=VIDEO_FPS, progress=progress)
        head = TalkingHead.fit(train, states=states, seed=0, progress=progress)
        anim = animate(head, test.audio, parent="approximation")
        frames = torch.cat(list(render_animation(head, anim, progress=progress)))
        evaluation = evaluate(head, test)
        head.save(model)
        write_video(video, frames, test.audio, fps=head.fps)
        write_video(comparison, torch.cat([test.frames[: frames.shape[0]], frames], 2), test.audio, fps=head.fps)
        scores.write_text(evaluation.to_json())
        _replace_together(temporary, targets)
    except OSError as e:
        raise MediaError(f"cannot write the demo files in {out}: {e.strerror or e}") from None
    finally:
        for tmp in temporary:
            tmp.unlink(missing_ok=True)
        if made and out.is_dir() and not any(out.iterdir()):
            out.rmdir()
    return DemoResult(*targets, evaluation)


def _replace_together(sources: list[Path], targets: list[Path]) -> None:
    """Rename each source onto its target: all of them, or (when one fails) none.

    An existing target is first moved aside; if a later rename fails, the new files are
    taken away and the earlier ones put back.
    """
    done: list[tuple[Path, Path | None]] = []  # (target, where its earlier file was put)
    try:
        for source, target in zip(sources, targets, strict=True):
            aside = None
            if target.exists():
                aside = temporary_beside(target, ".old")
                try:
                    os.replace(target, aside)
                except BaseException:
                    aside.unlink()
                    raise
            done.append((target, aside))
            os.replace(source, target)
    except BaseException:
        for target, aside in reversed(done):
            if aside is None:
                target.unlink(missing_ok=True)
            else:
                os.replace(aside, target)
        raise
    for _, aside in done:
        if aside is not None:
            aside.unlink()
