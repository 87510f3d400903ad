"""The main job on the built-in default: a synthetic speaker, trained and animated end to end.

:func:`run_demo` makes a synthetic speaker (:mod:`facetorch.synthetic`) saying one thing
for training and another for testing, trains a :class:`~facetorch.model.TalkingHead` on the
first, animates the second's audio alone (mouth by the ``dp`` trellis, face by the parent
approximation), renders it in colour and writes:

* ``demo.mp4`` — the animation with the test audio;
* ``comparison.mp4`` — the recording (left) beside the animation (right), with the audio;
* ``speaker.pt`` — the trained model;
* ``lipsync.json`` — the held-out lip-sync table of :func:`facetorch.evaluate.evaluate`.

The four are written together when all the work has succeeded, each under a temporary
name renamed into place at the end: a run that fails leaves the folder as it found it.
"""

from __future__ import annotations

import os
from contextlib import ExitStack
from dataclasses import dataclass
from pathlib import Path

import torch

from .audio import atomic_file
from .errors import InputError
from .evaluate import Evaluation, evaluate
from .model import TalkingHead
from .pipeline import animate, render
from .synthetic import make_corpus
from .video import write_video

__all__ = ["DemoResult", "run_demo"]

FPS = 25.0
"""Frame rate of the synthetic recordings."""

MIN_TEST_FRAMES = 3
"""Frames the held-out evaluation scores at the least (:func:`facetorch.evaluate.evaluate`)."""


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
        InputError: a test recording too short to evaluate (before any work).
        FacetorchError: from the training or the animation; nothing is written then.
    """
    test_frames = round(test_seconds * FPS)
    if test_frames < MIN_TEST_FRAMES:
        raise InputError(f"a {test_seconds:g} s test recording has {test_frames} frames at {FPS:g} fps; "
                         f"the held-out evaluation needs at least {MIN_TEST_FRAMES} ({MIN_TEST_FRAMES / FPS:g} s)")
    train = make_corpus(seconds=train_seconds, size=size, speaker=speaker, seed=1, fps=FPS, progress=progress)
    test = make_corpus(seconds=test_seconds, size=size, speaker=speaker, seed=2, fps=FPS, progress=progress)
    head = TalkingHead.fit(train, states=states, seed=0, progress=progress)
    anim = animate(head, test.audio, trellis="dp", parent="approximation")
    frames = torch.cat(list(render(head, anim, progress=progress)))
    evaluation = evaluate(head, test)

    out = Path(out_dir)
    made = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    paths = DemoResult(out / "demo.mp4", out / "comparison.mp4", out / "speaker.pt", out / "lipsync.json", evaluation)
    try:
        with ExitStack() as stack:  # every file under a temporary name; all renamed as the block ends
            video, comparison, model, scores = (stack.enter_context(atomic_file(p))
                                                for p in (paths.video, paths.comparison, paths.model, paths.scores))
            head.save(model)
            write_video(video, frames, test.audio, fps=head.fps)
            write_video(comparison, torch.cat([test.frames[: frames.shape[0]], frames], 2), test.audio, fps=head.fps)
            scores.write_text(evaluation.to_json())
    except BaseException:
        if made and not any(out.iterdir()):
            out.rmdir()
        raise
    return paths
