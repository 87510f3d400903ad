"""What each ``facetorch`` subcommand does: ``<name>_command(args) -> str``, and the checks before the work.

:mod:`facetorch.cli` declares the arguments and hands the parsed ``args`` to one of these; it
returns what to print (a one-line summary, after the table for demo and evaluate). What can be
checked is checked before the work: every output's folder takes new files, no output is a
folder, the same file as another argument or inside a corpus folder the command reads (nor an
input inside the corpus folder it replaces), a video's name picks a container of H.264 + AAC,
an input of the wrong kind (a folder for a file) is called so. A library error whose message
names no file gets the file it came from in front (:func:`_naming`). The library is imported
when a command runs, so that ``facetorch --help`` loads no torch.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

from .errors import FacetorchError, InputError, LandmarkError

if TYPE_CHECKING:
    from .io.corpus import Corpus

__all__ = [
    "VIDEO_SUFFIXES",
    "synth_command",
    "import_command",
    "demo_command",
    "train_command",
    "animate_command",
    "evaluate_command",
    "annotate_command",
    "track_command",
]

VIDEO_SUFFIXES = (".mp4", ".m4v", ".mov", ".mkv")
"""Endings of the names 'animate' writes: the containers that hold its H.264 + AAC streams
(:func:`facetorch.io.video.write_video` picks the container by the suffix)."""


def synth_command(args: argparse.Namespace) -> str:
    from .core.rates import VIDEO_FPS
    from .io.corpus import save_corpus
    from .synthetic import make_corpus

    _output_folder(args.out_dir)
    corpus = make_corpus(
        seconds=args.seconds, size=args.size, speaker=args.speaker, seed=args.seed, fps=VIDEO_FPS, progress=True
    )
    save_corpus(corpus, args.out_dir, progress=True)
    return f"wrote {args.out_dir}: {_describe(corpus)} (speaker {args.speaker}, seed {args.seed})"


def import_command(args: argparse.Namespace) -> str:
    from .io.corpus import Corpus, save_corpus

    several = len(args.video) > 1 or Path(args.video[0]).is_dir()
    if several and not Path(args.landmarks).is_dir():
        raise InputError(f"{args.landmarks}: several videos need --landmarks to be a folder of <stem>.npy files")
    if not several:
        _input_file(args.video[0], "a video file")
    _output_folder(args.out)
    for video in args.video:
        _outside(("VIDEO", video), ("-o", args.out), replaced=True)
    _outside(("--landmarks", args.landmarks), ("-o", args.out), replaced=True)
    corpus = Corpus.from_videos(args.video, args.landmarks, layout=args.layout, progress=True)
    if not bool(corpus.valid.any()):
        raise LandmarkError(
            f"{args.landmarks}: no frame has finite landmarks (all {corpus.n_frames} are NaN); "
            "a corpus needs valid frames to train on"
        )
    save_corpus(corpus, args.out, progress=True)
    clips = f"{_count(len(corpus.clips), 'clip')}, " if len(corpus.clips) > 1 else ""
    return f"wrote {args.out}: {clips}{_describe(corpus)}, {_count(corpus.meta['invalid_frames'], 'invalid frame')}"


def demo_command(args: argparse.Namespace) -> str:
    from .demo import run_demo

    _output_folder(args.out_dir, inside=True)
    result = run_demo(
        args.out_dir, args.train_seconds, args.test_seconds, args.size, args.states, args.speaker, progress=True
    )
    return f"{result.evaluation.table()}\nwrote {result.video}, {result.comparison}, {result.model} and {result.scores}"


def train_command(args: argparse.Namespace) -> str:
    from .model import TalkingHead
    from .speech.phones import require_phones

    _input_folder(args.corpus, "a corpus folder")
    _output_file(args.out)
    _outside(("-o", args.out), ("CORPUS_DIR", args.corpus))
    if "phones" in args.speech:
        require_phones()
    corpus = _load_range(args, held_out=False)
    with _naming(args.corpus):
        head = TalkingHead.fit(
            corpus,
            states=args.states,
            seed=args.seed,
            speech_kind=args.speech,
            speech_context=args.speech_context,
            speech_covariance=args.speech_covariance,
            mouth_map=args.mouth_map,
            progress=True,
        )
    head.save(args.out)
    return (
        f"wrote {args.out}: {_count(head.n_states, 'state')}, {_count(head.dual.train_app.shape[0], 'training frame')} "
        f"at 50 Hz, from {_describe(corpus)}"
    )


def animate_command(args: argparse.Namespace) -> str:
    from .pipeline import animate_file, load_model

    _input_file(args.model, "a model file")
    _input_file(args.audio, "an audio file")
    _output_video(args.out)
    if args.params is not None:
        _output_file(args.params)
    _distinct(("MODEL.pt", args.model), ("AUDIO", args.audio), ("-o", args.out), ("--params", args.params))
    with _naming(args.audio, args.model, args.out, args.params):
        if args.background is None:
            if load_model(args.model).plates is None:
                print(
                    f"facetorch: note: {args.model} has no background plates (format version < 6): "
                    "animating over the still background",
                    file=sys.stderr,
                )
        s = animate_file(
            args.model,
            args.audio,
            args.out,
            args.params,
            trellis=args.trellis,
            parent=args.parent,
            progress=True,
            background=args.background,
        )
    also = f" and {args.params}" if args.params else ""
    return (
        f"wrote {args.out}{also}: {_count(s['frames'], 'frame')} at {s['fps']:g} fps "
        f"from {s['audio_seconds']:.2f} s of audio "
        f"in {s['seconds']:.1f} s ({s['realtime_factor']:.1f}x real time)"
    )


def evaluate_command(args: argparse.Namespace) -> str:
    from .evaluate import evaluate
    from .io.files import atomic_file
    from .model import TalkingHead

    _input_file(args.model, "a model file")
    _input_folder(args.corpus, "a corpus folder")
    out = Path(args.json) if args.json else Path(args.model).with_suffix(".eval.json")
    _output_file(str(out))
    _distinct(("MODEL.pt", args.model), ("--json", str(out)))
    _outside(("--json" if args.json else "--json, by default beside MODEL.pt", str(out)), ("CORPUS_DIR", args.corpus))
    head = TalkingHead.load(args.model)
    corpus = _load_range(args, held_out=True)
    if tuple(corpus.size) != head.size:  # evaluate checks it too; here the message can name both files
        raise InputError(
            f"{args.corpus}: frames are {corpus.size[1]}x{corpus.size[0]}, "
            f"the model {args.model} was trained on {head.size[1]}x{head.size[0]}"
        )
    with _naming(args.corpus, args.model):
        result = evaluate(head, corpus)
    with atomic_file(out) as tmp:
        tmp.write_text(result.to_json())
    return f"{result.table()}\nwrote {out}: {_count(result.n_frames, 'frame')} scored"


def annotate_command(args: argparse.Namespace) -> str:
    import numpy as np

    from .annotate import annotate_video
    from .io.files import atomic_file

    _input_file(args.video, "a video file")
    _output_file(args.out)
    _distinct(("VIDEO", args.video), ("-o", args.out))
    landmarks, report = annotate_video(args.video, upsample=args.upsample, progress=True)
    with atomic_file(args.out) as tmp, open(tmp, "wb") as f:
        np.save(f, landmarks.numpy())
    return f"wrote {args.out}: {report}"


def track_command(args: argparse.Namespace) -> str:
    import numpy as np

    from .errors import LandmarkError
    from .io.clips import load_landmarks
    from .io.files import atomic_file
    from .io.video import read_video
    from .track import check_keyframes, load_keyframes, select_keyframes, track

    if args.keyframes is None and args.refine is None:
        raise InputError("track needs --keyframes K.npz (or --refine L.npy to take them from)")
    _input_file(args.video, "a video file")
    for given in (args.keyframes, args.refine):
        if given is not None:
            _input_file(given, "a landmarks file")
    _output_file(args.out)
    _distinct(("VIDEO", args.video), ("--keyframes", args.keyframes), ("--refine", args.refine), ("-o", args.out))
    # the small files first: a damaged one is refused before the video is decoded
    guide, guide_name = load_landmarks(args.refine) if args.refine is not None else (None, "")
    keyframes = load_keyframes(args.keyframes) if args.keyframes is not None else None
    frames, _, _ = read_video(args.video, progress=True)
    n_frames, size = frames.shape[0], tuple(frames.shape[1:3])
    if guide is not None and tuple(guide.shape[:2]) != (n_frames, 68):
        raise LandmarkError(
            f"{guide_name} has shape {tuple(guide.shape)}, video {args.video} needs ({n_frames}, 68, 2)"
        )
    if keyframes is not None:
        keys, marks = check_keyframes(*keyframes, (n_frames, *size), str(args.keyframes))
    else:
        with _naming(args.refine):
            keys = select_keyframes(guide, min(100, max(2, n_frames // 2)))
        marks = guide[keys]
    with _naming(args.video, args.keyframes, args.refine):
        result = track(frames, keys, marks, method=args.method, refine=guide, progress=True)
    landmarks = result.landmarks.clone()
    landmarks[result.failed] = float("nan")
    with atomic_file(args.out) as tmp, open(tmp, "wb") as f:
        np.save(f, landmarks.numpy())
    return (
        f"wrote {args.out}: {_count(n_frames, 'frame')} from {_count(keys.numel(), 'keyframe')} ({args.method}), "
        f"median fit error {float(result.error.nanmedian()):.2f} grey levels, "
        f"{_count(int(result.failed.sum()), 'failed frame')}"
    )


def _describe(corpus: Corpus) -> str:
    h, w = corpus.size
    seconds = corpus.audio.shape[0] / corpus.sample_rate
    return f"{_count(corpus.n_frames, 'frame')} {w}x{h} at {corpus.fps:g} fps, {seconds:.2f} s of audio"


def _load_range(args: argparse.Namespace, held_out: bool) -> Corpus:
    """The corpus of ``args.corpus``, cut to ``args.range`` (START, END or None) or to the clips of
    ``args.clips`` and ``args.holdout_every`` (``held_out``: the held-out clips, else the others)."""
    from .io.corpus import clip_names, load_corpus

    if args.range is not None and args.holdout_every is not None:
        raise InputError("--holdout-every selects clips; it goes with --clips, not --range")
    with _naming(args.corpus):
        if args.clips is not None or args.holdout_every is not None:
            n = len(clip_names(args.corpus))
            start, end = args.clips or (0, None)
            end = n if end is None else end
            if start >= n or end > n:
                raise InputError(
                    f"{args.corpus}: --clips {start}:{end} goes past its {_count(n, 'clip')} (0 to {n - 1})"
                )
            k = args.holdout_every
            chosen = [i for i in range(start, end) if k is None or ((i % k == k - 1) == held_out)]
            if not chosen:
                raise InputError(
                    f"{args.corpus}: no clip is left by --clips / --holdout-every of its {_count(n, 'clip')}"
                )
            return load_corpus(args.corpus, clips=chosen, progress=True)  # the others' frames never held
        corpus = load_corpus(args.corpus, progress=True)
        if args.range is None:
            return corpus
        start, end = args.range
        if start >= corpus.duration:
            raise InputError(
                f"{args.corpus}: --range starts at {start:g} s, at or after the end of its {corpus.duration:.2f} s"
            )
        if end is not None and math.floor(end * corpus.fps + 0.5) > corpus.n_frames:  # past the last frame
            raise InputError(
                f"{args.corpus}: --range ends at {end:g} s, after the end of its {corpus.duration:.2f} s "
                "(leave END empty for the end)"
            )
        return corpus.slice(start, corpus.duration if end is None else end)


@contextmanager
def _naming(*paths: str | None) -> Iterator[None]:
    """Put the first path in front of a library error whose message names none of ``paths``
    (nor a file inside one of them: ``c/meta.json`` names the corpus folder ``c``).

    Library code deep in a computation (``corpus has 0 usable frames of 122``) does not
    know which file its data came from; the command does.
    """
    try:
        yield
    except FacetorchError as err:
        message = str(err)
        if any(_names(message, p) for p in paths if p is not None):
            raise
        raise type(err)(f"{paths[0]}: {message}") from None


def _names(message: str, path: str) -> bool:
    """Whether ``message`` names ``path`` (as given, or resolved), or a path inside it, as a word of its own."""
    spellings = {path, str(Path(path)), str(Path(path).resolve())}
    inside = rf"(?:{re.escape(os.sep)}[^\s:;,'\")]*)?"
    return any(
        re.search(rf"(^|[\s'\"(]){re.escape(s.rstrip(os.sep) or os.sep)}{inside}($|[\s:;,'\")])", message)
        for s in spellings
    )


def _input_file(path: str, kind: str) -> None:
    """Refuse a folder where a file is read (the library would say 'no such file')."""
    if Path(path).is_dir():
        raise InputError(f"{path}: is a folder, not {kind}")


def _input_folder(path: str, kind: str) -> None:
    """Refuse a file where a folder is read (the library would say 'no such folder')."""
    if Path(path).exists() and not Path(path).is_dir():
        raise InputError(f"{path}: is a file, not {kind}")


def _output_file(path: str) -> None:
    """Fail before the long work, not after it, when ``path`` cannot be written as a file."""
    if path.endswith(("/", os.sep)) or Path(path).is_dir():
        raise InputError(f"cannot write {path}: it is a folder, give a file name")
    _writable_folder(Path(path).parent, path)


def _output_video(path: str) -> None:
    """:func:`_output_file` for a video, whose name must pick a container of H.264 + AAC."""
    _output_file(path)
    if Path(path).suffix.lower() not in VIDEO_SUFFIXES:
        raise InputError(
            f"cannot write {path}: H.264 + AAC video goes in a file whose name ends in "
            f"{', '.join(VIDEO_SUFFIXES[:-1])} or {VIDEO_SUFFIXES[-1]}"
        )


def _output_folder(path: str, inside: bool = False) -> None:
    """Fail before the long work when the folder ``path`` cannot be written.

    A corpus folder is written beside itself and renamed (its parent must take it); with
    ``inside``, files are written in the folder, made if need be.
    """
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise InputError(f"cannot write {path}: it is a file, not a folder")
    _writable_folder(folder if inside and folder.is_dir() else folder.parent, path)


def _writable_folder(folder: Path, path: str) -> None:
    """``folder`` exists, is a folder, and a file can be made in it (as the outputs are)."""
    folder = folder.resolve()
    existing = next(p for p in (folder, *folder.parents) if p.exists())
    if not existing.is_dir():
        raise InputError(f"cannot write {path}: {existing} is a file, not a folder")
    if existing != folder:
        raise InputError(f"cannot write {path}: folder {folder} does not exist")
    try:  # os.access alone says yes to root on /proc and on read-only mounts
        if not os.access(folder, os.W_OK | os.X_OK):
            raise PermissionError(13, "Permission denied")
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".facetorch-probe.")
        os.close(fd)
        os.unlink(probe)
    except OSError:
        raise InputError(f"cannot write {path}: folder {folder} is not writable") from None


def _distinct(*named: tuple[str, str | None]) -> None:
    """Refuse one path given twice (an output over an input, or two outputs on one file)."""
    seen: dict[Path, str] = {}
    for option, path in named:
        if path is None:
            continue
        key = Path(path).resolve()
        if key in seen:
            raise InputError(f"{path} is given as both {seen[key]} and {option}; they need different files")
        seen[key] = option


def _outside(named: tuple[str, str | None], folder: tuple[str, str], replaced: bool = False) -> None:
    """Refuse a path inside a corpus folder: an output written into the corpus a command
    reads (``train c -o c/audio.wav``), or (``replaced``) an input inside the corpus folder
    it replaces."""
    (option, path), (folder_option, folder_path) = named, folder
    if path is None:
        return
    inner, outer = Path(path).resolve(), Path(folder_path).resolve()
    if inner == outer or outer in inner.parents:
        why = (
            f"which is replaced; move it out or give {folder_option} another folder"
            if replaced
            else "which the command reads; write it outside"
        )
        raise InputError(f"{path} ({option}) is inside the corpus folder {folder_path} ({folder_option}), {why}")


def _count(n: int, noun: str) -> str:
    """``1 failed frame``, ``2 failed frames``."""
    return f"{n} {noun}{'' if n == 1 else 's'}"
