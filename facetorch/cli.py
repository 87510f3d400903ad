"""The ``facetorch`` command line: a thin layer over the library.

Each subcommand is one ``_add_<name>(subparsers)`` block that declares its arguments
and one ``_<name>(args) -> str`` function that does the work through the library and
returns a one-line summary. ``main`` prints that line and returns 0; any
``FacetorchError`` (or an ``OSError`` on a user's path) becomes the single line
``facetorch: error: <message>`` on stderr and exit status 2, without a traceback.
Long work shows tqdm progress bars on stderr. Commands import the library when they
run, so that ``facetorch --help`` answers at once.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

from .errors import FacetorchError, InputError

if TYPE_CHECKING:
    from .corpus import Corpus

__all__ = ["main", "build_parser"]


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; return the exit status (0 success, 2 error)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help (0) or a usage error (2), already printed by argparse
        return int(e.code or 0)
    try:
        summary = args.run(args)
    except FacetorchError as e:
        return _fail(str(e))
    except OSError as e:
        return _fail(f"{e.filename}: {e.strerror}" if e.filename and e.strerror else str(e))
    except KeyboardInterrupt:  # outputs are written atomically: nothing half-done is left
        _fail("interrupted")
        return 130
    print(summary)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand."""
    parser = argparse.ArgumentParser(
        prog="facetorch",
        description="Hierarchical image-based speech-driven facial animation, in PyTorch.",
        epilog="Run 'facetorch COMMAND --help' for the options of a command.",
    )
    sub = parser.add_subparsers(title="commands", metavar="COMMAND", required=True)
    for add in (_add_synth, _add_import, _add_demo, _add_train, _add_animate, _add_evaluate, _add_annotate, _add_track):
        add(sub)
    return parser


def _command(
    sub: argparse._SubParsersAction, name: str, run: Callable[[argparse.Namespace], str],
    summary: str, description: str, example: str,
) -> argparse.ArgumentParser:
    """Declare a subcommand with its help text and an example in the epilog."""
    parser = sub.add_parser(
        name, help=summary, description=description, epilog=f"example:\n  {example}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.set_defaults(run=run)
    return parser


# --- facetorch synth ------------------------------------------------------------------------


def _add_synth(sub: argparse._SubParsersAction) -> None:
    p = _command(
        sub, "synth", _synth, "generate a synthetic talking-head corpus",
        "Generate a synthetic speaker saying random speech: 25 fps colour video, 32 kHz audio,\n"
        "68 iBUG landmarks that are exactly the drawn face, and the ground truth (phone\n"
        "segments, mouth controls) in meta.json. --speaker fixes the identity (face, colours,\n"
        "voice); --seed fixes what is said. Writes a corpus folder that 'facetorch train' reads.",
        "facetorch synth corpus/ --seconds 60 --size 256 --speaker 0 --seed 1",
    )
    p.add_argument("out_dir", metavar="OUT_DIR", help="corpus folder to write (replaced if it is a corpus)")
    p.add_argument("--seconds", type=_positive(float), default=60.0, help="duration in seconds (default 60)")
    p.add_argument("--size", type=_positive(int), default=256, help="frame height and width in pixels (default 256)")
    p.add_argument("--speaker", type=int, default=0, help="identity of the speaker (default 0)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the speech (default 0)")


def _synth(args: argparse.Namespace) -> str:
    from .corpus import save_corpus
    from .synthetic import make_corpus

    _check_parent(args.out_dir)
    corpus = make_corpus(seconds=args.seconds, size=args.size, speaker=args.speaker, seed=args.seed, fps=25.0, progress=True)
    save_corpus(corpus, args.out_dir, progress=True)
    return f"wrote {args.out_dir}: {_describe(corpus)} (speaker {args.speaker}, seed {args.seed})"


# --- facetorch import -----------------------------------------------------------------------


def _add_import(sub: argparse._SubParsersAction) -> None:
    p = _command(
        sub, "import", _import, "make a corpus from a video and its landmarks",
        "Make a corpus folder from a video of a speaker (with sound) and per-frame landmarks\n"
        "(a .npy of shape frames x 68 x 2, pixel x, y; NaN where no face was found, such frames\n"
        "are marked invalid). The audio track is mixed to mono and resampled to 32 kHz; a\n"
        "variable-frame-rate video is resampled to a constant rate by its timestamps.",
        "facetorch import talk.mp4 --landmarks talk.dlib68.npy -o corpus/",
    )
    p.add_argument("video", metavar="VIDEO", help="video file with an audio track")
    p.add_argument("--landmarks", required=True, metavar="L.npy", help="(T, 68, 2) landmarks, one row per frame")
    p.add_argument("-o", "--out", required=True, metavar="DIR", help="corpus folder to write")
    p.add_argument("--layout", default="ibug68", help="landmark layout (default ibug68)")


def _import(args: argparse.Namespace) -> str:
    from .corpus import Corpus, save_corpus

    _check_parent(args.out)
    corpus = Corpus.from_video(args.video, args.landmarks, layout=args.layout, progress=True)
    save_corpus(corpus, args.out, progress=True)
    return f"wrote {args.out}: {_describe(corpus)}, {corpus.meta['invalid_frames']} invalid frames"


# --- facetorch demo -------------------------------------------------------------------------


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = _command(
        sub, "demo", _demo, "the whole pipeline on a synthetic speaker",
        "Make a synthetic speaker, train on one recording of it, animate another recording's\n"
        "audio alone, and write OUT_DIR/demo.mp4 (the animation, with sound),\n"
        "OUT_DIR/comparison.mp4 (recording left, animation right), OUT_DIR/speaker.pt and\n"
        "OUT_DIR/lipsync.json; prints the held-out lip-sync table. No data needed.",
        "facetorch demo demo/ --train-seconds 40 --size 128",
    )
    p.add_argument("out_dir", metavar="OUT_DIR", nargs="?", default="demo", help="output folder (default ./demo)")
    p.add_argument("--train-seconds", type=_positive(float), default=40.0, help="training recording length (default 40)")
    p.add_argument("--test-seconds", type=_positive(float), default=10.0, help="test recording length (default 10)")
    p.add_argument("--size", type=_positive(int), default=128, help="frame size in pixels (default 128)")
    p.add_argument("--states", type=_positive(int), default=16, help="dual-HMM states (default 16)")
    p.add_argument("--speaker", type=int, default=0, help="synthetic identity (default 0)")


def _demo(args: argparse.Namespace) -> str:
    from .demo import run_demo

    _check_parent(args.out_dir)
    result = run_demo(args.out_dir, args.train_seconds, args.test_seconds, args.size, args.states, args.speaker, progress=True)
    print(result.evaluation.table())
    return f"wrote {result.video}, {result.comparison}, {result.model} and {result.scores}"


# --- facetorch train ------------------------------------------------------------------------


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = _command(
        sub, "train", _train, "train a talking head on a corpus",
        "Train a speaker's model on a corpus folder (from 'facetorch synth' or 'facetorch import'):\n"
        "the face -> mouth hierarchy of appearance and colour models, the speech model (MFCC,\n"
        "CMN, PCA) and the dual HMM of mouth states. Writes one .pt file of plain tensors.",
        "facetorch train corpus/ -o speaker.pt --states 16 --range 0:60",
    )
    p.add_argument("corpus", metavar="CORPUS_DIR", help="corpus folder")
    p.add_argument("-o", "--out", required=True, metavar="MODEL.pt", help="model file to write")
    p.add_argument("--states", type=_positive(int), default=16, help="dual-HMM states V (default 16)")
    p.add_argument("--seed", type=int, default=0, help="seed of the HMM initialisation (default 0)")
    p.add_argument("--range", type=_time_range, default=None, metavar="START:END",
                   help="train on this part of the corpus only, in seconds (e.g. 0:6; either side may be empty)")


def _train(args: argparse.Namespace) -> str:
    from .model import TalkingHead

    _check_parent(args.out)
    corpus = _load_range(args)
    head = TalkingHead.fit(corpus, states=args.states, seed=args.seed, progress=True)
    head.save(args.out)
    return f"wrote {args.out}: {head.n_states} states, {head.dual.train_app.shape[0]} training frames at 50 Hz, from {_describe(corpus)}"


# --- facetorch animate ----------------------------------------------------------------------


def _add_animate(sub: argparse._SubParsersAction) -> None:
    p = _command(
        sub, "animate", _animate, "animate a trained talking head from speech",
        "Drive a trained model with new speech: the dual HMM and the trellis pick the mouth,\n"
        "the mouth drives the whole face (parent approximation, downhill simplex or gradient\n"
        "fitting), and the face is rendered over the model's background into an H.264 + AAC\n"
        "video with the speech as its sound. AUDIO is a WAV/FLAC of any rate and width or any\n"
        "media file whose audio track is used. --params writes per-frame face_landmarks\n"
        "(T, 68, 2), mouth_landmarks (T, 20, 2), mouth_c and face_c to an .npz.",
        "facetorch animate speaker.pt speech.wav -o talk.mp4 --params talk.npz",
    )
    p.add_argument("model", metavar="MODEL.pt", help="model file from 'facetorch train'")
    p.add_argument("audio", metavar="AUDIO", help="speech: WAV/FLAC, or a video/audio file with a sound track")
    p.add_argument("-o", "--out", required=True, metavar="OUT.mp4", help="video to write")
    p.add_argument("--trellis", choices=("paper", "dp"), default="dp", help="mouth trellis: eq. 4-5 as printed, or dynamic programme (default dp)")
    p.add_argument("--parent", choices=("approximation", "simplex", "gradient"), default="approximation",
                   help="how the mouth drives the face (default approximation, the fastest)")
    p.add_argument("--params", metavar="OUT.npz", default=None, help="also write the per-frame landmarks and parameters here")


def _animate(args: argparse.Namespace) -> str:
    from .pipeline import animate_file

    for out in (args.out, args.params):
        if out is not None:
            _check_parent(out)
    s = animate_file(args.model, args.audio, args.out, args.params, trellis=args.trellis, parent=args.parent, progress=True)
    also = f" and {args.params}" if args.params else ""
    return (f"wrote {args.out}{also}: {s['frames']} frames at {s['fps']:g} fps from {s['audio_seconds']:.2f} s of audio "
            f"in {s['seconds']:.1f} s ({s['realtime_factor']:.1f}x real time)")


# --- facetorch evaluate ---------------------------------------------------------------------


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = _command(
        sub, "evaluate", _evaluate, "score lip-sync on a held-out corpus",
        "Drive a trained model with a held-out corpus's audio and compare its mouth with the\n"
        "recording's: mouth-opening correlation, mouth-landmark distance, per-component\n"
        "correlation of the appearance parameters; for both trellises and four baselines\n"
        "(mean mouth, HMM state means, nearest speech frame, ridge regression). Prints the\n"
        "table; writes all figures as JSON.",
        "facetorch evaluate speaker.pt heldout/ --json scores.json",
    )
    p.add_argument("model", metavar="MODEL.pt", help="model file from 'facetorch train'")
    p.add_argument("corpus", metavar="CORPUS_DIR", help="held-out corpus folder with landmarks")
    p.add_argument("--range", type=_time_range, default=None, metavar="START:END", help="evaluate on this part only, in seconds")
    p.add_argument("--json", metavar="OUT.json", default=None, help="write the figures here (default: beside the model, MODEL.eval.json)")


def _evaluate(args: argparse.Namespace) -> str:
    from .audio import atomic_file
    from .evaluate import evaluate
    from .model import TalkingHead

    head = TalkingHead.load(args.model)
    corpus = _load_range(args)
    result = evaluate(head, corpus)
    out = Path(args.json) if args.json else Path(args.model).with_suffix(".eval.json")
    with atomic_file(out) as tmp:
        tmp.write_text(result.to_json())
    print(result.table())
    return f"wrote {out}: {result.n_frames} frames scored"


# --- facetorch annotate ---------------------------------------------------------------------


def _add_annotate(sub: argparse._SubParsersAction) -> None:
    p = _command(
        sub, "annotate", _annotate, "68 landmarks on every frame with dlib",
        "Find the face in every frame of a video with dlib's detector and put the 68 iBUG\n"
        "points on it with dlib's shape predictor. Frames without a face get NaN (and count\n"
        "as invalid in 'facetorch import'). Needs the extra: pip install 'facetorch[landmarks]'.",
        "facetorch annotate talk.mp4 -o talk.dlib68.npy",
    )
    p.add_argument("video", metavar="VIDEO", help="video file")
    p.add_argument("-o", "--out", required=True, metavar="L.npy", help="(T, 68, 2) landmarks to write")
    p.add_argument("--upsample", type=int, default=1, help="detector upsampling: 0 for close-ups (faster), 1 (default) finds smaller faces")


def _annotate(args: argparse.Namespace) -> str:
    import numpy as np

    from .annotate import annotate_video
    from .audio import atomic_file

    _check_parent(args.out)
    landmarks, report = annotate_video(args.video, upsample=args.upsample, progress=True)
    with atomic_file(args.out) as tmp, open(tmp, "wb") as f:
        np.save(f, landmarks.numpy())
    return f"wrote {args.out}: {report}"


# --- facetorch track ------------------------------------------------------------------------


def _add_track(sub: argparse._SubParsersAction) -> None:
    p = _command(
        sub, "track", _track, "track 68 landmarks from a few keyframes (appearance model)",
        "Build an appearance model of the face from a few annotated keyframes (K.npz with\n"
        "'frames' (K,) and 'landmarks' (K, 68, 2)) and fit it to every frame, each from the\n"
        "previous one. With --refine, fit every frame near another annotation (e.g. the output\n"
        "of 'facetorch annotate') to remove its jitter; keyframes then default to varied\n"
        "frames of it. Frames whose fit fails are written as NaN (invalid for 'facetorch import').",
        "facetorch track talk.mp4 --keyframes keys.npz -o talk.npy",
    )
    p.add_argument("video", metavar="VIDEO", help="video file")
    p.add_argument("--keyframes", metavar="K.npz", help="annotated keyframes (required without --refine)")
    p.add_argument("-o", "--out", required=True, metavar="L.npy", help="(T, 68, 2) landmarks to write")
    p.add_argument("--method", choices=("gradient", "simplex"), default="gradient", help="optimiser (default gradient)")
    p.add_argument("--refine", metavar="L.npy", help="(T, 68, 2) landmarks to refine")


def _track(args: argparse.Namespace) -> str:
    import numpy as np

    from .audio import atomic_file
    from .corpus import _load_landmarks
    from .errors import LandmarkError
    from .track import load_keyframes, select_keyframes, track
    from .video import read_video

    if args.keyframes is None and args.refine is None:
        raise InputError("track needs --keyframes K.npz (or --refine L.npy to take them from)")
    _check_parent(args.out)
    frames, _, _ = read_video(args.video, progress=True)
    n_frames, size = frames.shape[0], tuple(frames.shape[1:3])
    guide = None
    if args.refine is not None:
        guide, name = _load_landmarks(args.refine)
        if tuple(guide.shape[:2]) != (n_frames, 68):
            raise LandmarkError(f"{name} has shape {tuple(guide.shape)}, video {args.video} needs ({n_frames}, 68, 2)")
    if args.keyframes is not None:
        keys, marks = load_keyframes(args.keyframes, n_frames, size)
    else:
        keys = select_keyframes(guide, min(100, max(2, n_frames // 2)))
        marks = guide[keys]
    result = track(frames, keys, marks, method=args.method, refine=guide, progress=True)
    landmarks = result.landmarks.clone()
    landmarks[result.failed] = float("nan")
    with atomic_file(args.out) as tmp, open(tmp, "wb") as f:
        np.save(f, landmarks.numpy())
    return (f"wrote {args.out}: {n_frames} frames from {keys.numel()} keyframes ({args.method}), "
            f"median fit error {float(result.error.nanmedian()):.2f} grey levels, {int(result.failed.sum())} failed frames")


# --- helpers --------------------------------------------------------------------------------


def _describe(corpus: Corpus) -> str:
    h, w = corpus.size
    return f"{corpus.n_frames} frames {w}x{h} at {corpus.fps:g} fps, {corpus.audio.shape[0] / corpus.sample_rate:.2f} s of audio"


def _load_range(args: argparse.Namespace) -> Corpus:
    """The corpus of ``args.corpus``, cut to ``args.range`` (START, END or None) if given."""
    from .corpus import load_corpus

    corpus = load_corpus(args.corpus, progress=True)
    if args.range is None:
        return corpus
    start, end = args.range
    return corpus.slice(start, corpus.duration if end is None else end)


def _check_parent(path: str) -> None:
    """Fail before the long work, not after it, when an output's folder does not exist."""
    parent = Path(path).resolve().parent
    if not parent.is_dir():
        raise InputError(f"cannot write {path}: folder {parent} does not exist")


def _positive(kind: type) -> Callable[[str], float | int]:
    def parse(text: str) -> float | int:
        try:
            value = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not value > 0:
            raise argparse.ArgumentTypeError(f"must be positive, got {text}")
        return value

    parse.__name__ = kind.__name__
    return parse


def _time_range(text: str) -> tuple[float, float | None]:
    """``START:END`` in seconds; an empty START is 0, an empty END the end of the corpus."""
    start, sep, end = text.partition(":")
    try:
        if not sep:
            raise ValueError
        a = float(start) if start else 0.0
        b = float(end) if end else None
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:END in seconds, got {text!r}") from None
    if a < 0 or (b is not None and b <= a):
        raise argparse.ArgumentTypeError(f"range must have 0 <= START < END, got {text!r}")
    return a, b


def _fail(message: str) -> int:
    print(f"facetorch: error: {' '.join(message.split())}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
