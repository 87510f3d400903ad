"""The main job on the built-in default: a synthetic speaker, trained and animated end to end.

:func:`run_demo` makes a synthetic speaker (:mod:`facetorch.synthetic`) saying one thing
for training and another for testing, trains a :class:`~facetorch.model.TalkingHead` on the
first, animates the second's audio alone (mouth by the ``dp`` trellis, face by the parent
approximation), renders it in colour and writes:

* ``demo.mp4`` — the animation with the test audio;
* ``comparison.mp4`` — the recording (left) beside the animation (right), with the audio;
* ``speaker.pt`` — the trained model;
* ``lipsync.json`` — the held-out lip-sync table of :func:`facetorch.evaluate.evaluate`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch

from .audio import atomic_file
from .evaluate import Evaluation, evaluate
from .model import TalkingHead
from .pipeline import animate, render
from .synthetic import make_corpus
from .video import write_video

__all__ = ["DemoResult", "run_demo"]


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
        out_dir: folder for the outputs (created; files in it are replaced atomically).
        train_seconds, test_seconds: durations of the training and test recordings.
        size: frame size in pixels.
        states: dual-HMM states.
        speaker: the synthetic identity (training uses seed 1, testing seed 2).
        progress: tqdm bars.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    train = make_corpus(seconds=train_seconds, size=size, speaker=speaker, seed=1, progress=progress)
    test = make_corpus(seconds=test_seconds, size=size, speaker=speaker, seed=2, progress=progress)
    head = TalkingHead.fit(train, states=states, seed=0, progress=progress)
    model_path = head.save(out / "speaker.pt")

    anim = animate(head, test.audio, trellis="dp", parent="approximation")
    frames = torch.cat(list(render(head, anim, progress=progress)))
    video = out / "demo.mp4"
    write_video(video, frames, test.audio, fps=head.fps)
    comparison = out / "comparison.mp4"
    write_video(comparison, torch.cat([test.frames[: frames.shape[0]], frames], 2), test.audio, fps=head.fps)

    evaluation = evaluate(head, test)
    scores = out / "lipsync.json"
    with atomic_file(scores) as tmp:
        tmp.write_text(evaluation.to_json())
    return DemoResult(video, comparison, model_path, scores, evaluation)
