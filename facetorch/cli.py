"""The ``facetorch`` command line: a thin layer over the library.

Each subcommand is one ``_add_<name>(subparsers)`` block here that declares its arguments, and
one ``<name>_command(args) -> str`` in :mod:`facetorch.commands` that checks the paths, does the
work through the library and returns what to print. ``main`` prints it and returns 0; any
``FacetorchError`` (or an ``OSError`` on a user's path) becomes the single line
``facetorch: error: <message>`` on stderr and exit status 2, without a traceback. A reader that
goes away (``| head -1``) ends the command quietly with status 141, as SIGPIPE would; a standard
output that cannot be written (a full disk) is an error line, status 2. Long work shows tqdm
progress bars on stderr. Commands import the library when they run, so that ``facetorch --help``
answers at once.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import warnings
from collections.abc import Callable, Sequence

from . import commands
from .commands import VIDEO_SUFFIXES
from .errors import FacetorchError, FacetorchWarning
from .io.layout import IBUG68

LENGTH_TOLERANCE = 3  # facetorch.io.corpus.LENGTH_TOLERANCE, spelt out so that --help imports no torch
SPEECH_KINDS = ("fbank", "mfcc", "phones", "mfcc+phones", "fbank+phones")  # facetorch.speech.speech_model's
SPEECH_KIND = "fbank"  # facetorch.model.SPEECH_KIND
MOUTH_CONTEXT = 8  # facetorch.speech.speech_model.MOUTH_CONTEXT
COVARIANCES = ("full", "diag")  # facetorch.speech.dual_hmm's
DIAGONAL_BELOW = 300  # facetorch.speech.dual_hmm.DIAGONAL_BELOW
MOUTH_MAPS = ("conv", "linear")  # facetorch.speech.speech_model.MOUTH_MAPS
MOUTH_MAP = "conv"  # facetorch.speech.speech_model.MOUTH_MAP

__all__ = [
    "main",
    "build_parser",
    "print_result",
    "VIDEO_SUFFIXES",
    "MAX_UPSAMPLE",
    "EXIT_BROKEN_PIPE",
    "EXIT_TERMINATED",
]

MAX_UPSAMPLE = 3
"""Largest ``annotate --upsample``: each step doubles the image dlib searches (3: 8x wider)."""


EXIT_BROKEN_PIPE = 128 + signal.SIGPIPE
"""Status when the reader of standard output has gone: a shell's for a death by SIGPIPE."""
EXIT_TERMINATED = 128 + signal.SIGTERM
"""Status after a SIGTERM (``kill``, ``timeout``): a shell's for a death by it."""


class _Terminated(BaseException):
    """Raised in the main thread by SIGTERM, so that the work unwinds (temporary files removed)
    like after Ctrl-C, instead of the process dying mid-write."""


def _terminate(signum: int, frame: object) -> None:
    raise _Terminated


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; return the exit status (0 success, 2 error, 130 interrupted, 141 closed
    output, 143 terminated)."""
    # read when torch loads (after this): OpenMP's threads sleep between parallel regions instead of
    # spinning, which on a busy machine makes the many small operations many times slower (README: speed)
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        status, text = _run(argv)
        unwritten = print_result(text)
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)
    return status if unwritten is None else unwritten


def print_result(text: str | None, prog: str = "facetorch") -> int | None:
    """Print a command's result (if any) and flush standard output.

    Returns:
        None once it is written; :data:`EXIT_BROKEN_PIPE` if the reader has gone
        (``… | head -1``: quietly), or 2 if it cannot be written (a full disk: one line
        ``{prog}: error: …`` on stderr). Standard output then points at /dev/null, so
        the interpreter's own flush at exit does not fail again.
    """
    try:
        if text is not None:
            print(text)
        sys.stdout.flush()  # a full disk or a closed pipe shows here, not at interpreter exit
    except BrokenPipeError:
        _stdout_to_devnull()
        return EXIT_BROKEN_PIPE
    except OSError as e:
        _stdout_to_devnull()
        print(f"{prog}: error: cannot write to standard output: {e.strerror or e}", file=sys.stderr)
        return 2
    return None


def _run(argv: Sequence[str] | None) -> tuple[int, str | None]:
    """The exit status and the text to print of one command (errors already on stderr)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help (0) or a usage error (2), already printed by argparse
        return int(e.code or 0), None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("always", FacetorchWarning)
            warnings.showwarning = _note
            return 0, args.run(args)
    except FacetorchError as e:
        return _fail(str(e)), None
    except OSError as e:
        return _fail(f"{e.filename}: {e.strerror}" if e.filename and e.strerror else str(e)), None
    except KeyboardInterrupt:  # outputs are written atomically: nothing half-done is left
        _fail("interrupted")
        return 130, None
    except _Terminated:
        _fail("terminated")
        return EXIT_TERMINATED, None


def _note(message: Warning | str, category: type[Warning], *args: object, **kwargs: object) -> None:
    """Show a warning as one line ``facetorch: note: …`` on stderr (the library's FacetorchWarning:
    something it did to the data, such as a video cut to its sound) or, for others, ``warning``."""
    from tqdm.auto import tqdm

    kind = "note" if issubclass(category, FacetorchWarning) else "warning"
    tqdm.write(f"facetorch: {kind}: {' '.join(str(message).split())}", file=sys.stderr)  # a line of its own under a bar


def _stdout_to_devnull() -> None:
    """Point standard output at /dev/null, so that the flush at exit does not fail again
    (the Python documentation's "Note on SIGPIPE")."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (AttributeError, OSError, ValueError):  # not a file (a test's stand-in): nothing to flush at exit
        pass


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
    sub: argparse._SubParsersAction,
    name: str,
    run: Callable[[argparse.Namespace], str],
    summary: str,
    description: str,
    example: str,
) -> argparse.ArgumentParser:
    """Declare a subcommand with its help text and an example in the epilog."""
    parser = sub.add_parser(
        name,
        help=summary,
        description=description,
        epilog=f"example:\n  {example}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.set_defaults(run=run)
    return parser


# --- facetorch synth ------------------------------------------------------------------------


def _add_synth(sub: argparse._SubParsersAction) -> None:
    p = _command(
        sub,
        "synth",
        commands.synth_command,
        "generate a synthetic talking-head corpus",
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


# --- facetorch import -----------------------------------------------------------------------


def _add_import(sub: argparse._SubParsersAction) -> None:
    p = _command(
        sub,
        "import",
        commands.import_command,
        "make a corpus from videos and their landmarks",
        "Make a corpus folder from one or more videos of a speaker (with sound) and per-frame\n"
        "landmarks (a .npy of shape frames x 68 x 2, pixel x, y; NaN where no face was found, such\n"
        "frames are marked invalid). Several videos (or a folder of them, taken in name order)\n"
        "become the clips of one corpus, each a recording of its own (training never pairs the end\n"
        "of one with the start of the next); --landmarks is then a folder holding <stem>.npy or\n"
        "<stem>.dlib68.npy for each video (<stem>.npy preferred). The audio is mixed to mono and\n"
        f"resampled to 32 kHz; a variable-frame-rate video is resampled to a constant rate by its\n"
        f"timestamps. Sound ending up to {LENGTH_TOLERANCE} frames before or after the picture is taken at the\n"
        "common length, with a note on stderr; more is refused.",
        "facetorch import grid_s1/video --landmarks grid_s1/landmarks -o corpus/",
    )
    p.add_argument("video", nargs="+", metavar="VIDEO", help="video files with an audio track, or folders of them")
    p.add_argument(
        "--landmarks",
        required=True,
        metavar="L",
        help="(T, 68, 2) landmarks .npy of one video, or a folder of <stem>.npy / <stem>.dlib68.npy",
    )
    p.add_argument(
        "-o", "--out", required=True, metavar="DIR", help="corpus folder to write (replaced if it is a corpus)"
    )
    p.add_argument(
        "--layout",
        choices=(IBUG68.name,),
        default=IBUG68.name,
        help=f"landmark layout: {IBUG68.name} (iBUG 68 points, the default)",
    )


# --- facetorch demo -------------------------------------------------------------------------


def _add_demo(sub: argparse._SubParsersAction) -> None:
    p = _command(
        sub,
        "demo",
        commands.demo_command,
        "the whole pipeline on a synthetic speaker",
        "Make a synthetic speaker, train on one recording of it, animate another recording's\n"
        "audio alone, and write OUT_DIR/demo.mp4 (the animation, with sound),\n"
        "OUT_DIR/comparison.mp4 (recording left, animation right), OUT_DIR/speaker.pt and\n"
        "OUT_DIR/lipsync.json; prints the held-out lip-sync table. No data needed.",
        "facetorch demo demo/ --train-seconds 40 --size 128",
    )
    p.add_argument(
        "out_dir",
        metavar="OUT_DIR",
        nargs="?",
        default="demo",
        help="output folder (default ./demo; created, its four files replaced)",
    )
    p.add_argument(
        "--train-seconds", type=_positive(float), default=40.0, help="training recording length (default 40)"
    )
    p.add_argument("--test-seconds", type=_positive(float), default=10.0, help="test recording length (default 10)")
    p.add_argument("--size", type=_positive(int), default=128, help="frame size in pixels (default 128)")
    p.add_argument("--states", type=_positive(int), default=16, help="dual-HMM states (default 16)")
    p.add_argument("--speaker", type=int, default=0, help="synthetic identity (default 0)")


# --- facetorch train ------------------------------------------------------------------------


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = _command(
        sub,
        "train",
        commands.train_command,
        "train a talking head on a corpus",
        "Train a speaker's model on a corpus folder (from 'facetorch synth' or 'facetorch import'):\n"
        "the face -> mouth hierarchy of appearance and colour models, the speech model (log mel\n"
        "energies or MFCCs, CMN, PCA, the mouth map) and the dual HMM of mouth states. Writes one\n"
        ".pt file of plain tensors. The paper's speech parameters: --speech mfcc.",
        "facetorch train corpus/ -o speaker.pt --states 16 --range 0:60",
    )
    p.add_argument("corpus", metavar="CORPUS_DIR", help="corpus folder")
    p.add_argument("-o", "--out", required=True, metavar="MODEL.pt", help="model file to write")
    p.add_argument("--states", type=_positive(int), default=16, help="dual-HMM states V (default 16)")
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the HMM initialisation and of the conv mouth map (default 0)"
    )
    _add_selection(p, "train on")
    p.add_argument(
        "--speech",
        choices=SPEECH_KINDS,
        default=SPEECH_KIND,
        help="speech features: log mel energies (fbank), MFCCs (the paper), pocketsphinx phone "
        "classes, or a spectrum and the phones (phones need the extra: pip install "
        f"'facetorch[phones]'; default {SPEECH_KIND})",
    )
    p.add_argument(
        "--speech-context",
        type=_bounded_int(0, 50),
        default=None,
        metavar="K",
        help="frames either side (20 ms each) that the linear mouth map reads (the conv map reads its own "
        "+-15); 0: no map, the speech PCA as in the paper "
        f"(default {MOUTH_CONTEXT} for fbank kinds, 0 for the others)",
    )
    p.add_argument(
        "--speech-covariance",
        choices=COVARIANCES,
        default=None,
        help="the covariances of the speech HMM's states: full (the paper) or diagonal (default: "
        f"diagonal below {DIAGONAL_BELOW} training frames of 20 ms per state, about 100 s at 16 states)",
    )
    p.add_argument(
        "--mouth-map",
        choices=MOUTH_MAPS,
        default=MOUTH_MAP,
        help="how the speech parameters predict the mouth: a dilated convolution net trained on the "
        f"corpus (conv) or ridge regression (linear; default {MOUTH_MAP})",
    )


# --- facetorch animate ----------------------------------------------------------------------


def _add_animate(sub: argparse._SubParsersAction) -> None:
    p = _command(
        sub,
        "animate",
        commands.animate_command,
        "animate a trained talking head from speech",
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
    p.add_argument(
        "-o",
        "--out",
        required=True,
        metavar="OUT.mp4",
        help=f"video to write; its name ends in {', '.join(VIDEO_SUFFIXES)} (the container)",
    )
    add_animation_options(p)
    p.add_argument(
        "--params", metavar="OUT.npz", default=None, help="also write the per-frame landmarks and parameters here"
    )


# --- facetorch evaluate ---------------------------------------------------------------------


def _add_evaluate(sub: argparse._SubParsersAction) -> None:
    p = _command(
        sub,
        "evaluate",
        commands.evaluate_command,
        "score lip-sync on a held-out corpus",
        "Drive a trained model with a held-out corpus's audio and compare its mouth with the\n"
        "recording's: mouth-opening correlation, mouth-landmark distance, per-component\n"
        "correlation of the appearance parameters; for both trellises and four baselines\n"
        "(mean mouth, HMM state means, nearest speech frame, ridge regression). Prints the\n"
        "table; writes all figures as JSON.",
        "facetorch evaluate speaker.pt heldout/ --json scores.json",
    )
    p.add_argument("model", metavar="MODEL.pt", help="model file from 'facetorch train'")
    p.add_argument("corpus", metavar="CORPUS_DIR", help="held-out corpus folder with landmarks")
    _add_selection(p, "evaluate on")
    p.add_argument(
        "--json",
        metavar="OUT.json",
        default=None,
        help="write the figures here (default: beside the model, MODEL.eval.json)",
    )


# --- facetorch annotate ---------------------------------------------------------------------


def _add_annotate(sub: argparse._SubParsersAction) -> None:
    p = _command(
        sub,
        "annotate",
        commands.annotate_command,
        "68 landmarks on every frame with dlib",
        "Find the face in every frame of a video with dlib's detector and put the 68 iBUG\n"
        "points on it with dlib's shape predictor. Frames without a face get NaN (and count\n"
        "as invalid in 'facetorch import'). Needs the extra: pip install 'facetorch[landmarks]'.",
        "facetorch annotate talk.mp4 -o talk.dlib68.npy",
    )
    p.add_argument("video", metavar="VIDEO", help="video file")
    p.add_argument("-o", "--out", required=True, metavar="L.npy", help="(T, 68, 2) landmarks to write")
    p.add_argument(
        "--upsample",
        type=_bounded_int(0, MAX_UPSAMPLE),
        default=1,
        metavar=f"0..{MAX_UPSAMPLE}",
        help="detector upsampling, each step doubling the image searched: 0 for close-ups (faster), "
        "1 (default) finds smaller faces",
    )


# --- facetorch track ------------------------------------------------------------------------


def _add_track(sub: argparse._SubParsersAction) -> None:
    p = _command(
        sub,
        "track",
        commands.track_command,
        "track 68 landmarks from a few keyframes (appearance model)",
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


# --- helpers --------------------------------------------------------------------------------


def add_animation_options(p: argparse.ArgumentParser) -> None:
    """--trellis, --parent and --background: how audio drives the face and what it is drawn over."""
    p.add_argument(
        "--trellis",
        choices=("paper", "dp"),
        default="paper",  # model.TRELLIS (not imported here: the CLI starts without torch)
        help="mouth trellis: eq. 4-5 as printed, or dynamic programme (default paper)",
    )
    p.add_argument(
        "--parent",
        choices=("approximation", "simplex", "gradient"),
        default="approximation",
        help="how the mouth drives the face (default approximation, the fastest)",
    )
    p.add_argument(
        "--background",
        choices=("still", "video"),
        default=None,
        help="render into stretches of the training video at their head pose (video, the default when the "
        "model has them), or over one still frame at the mean pose (still)",
    )


def _add_selection(p: argparse.ArgumentParser, verb: str) -> None:
    """--range, or --clips and --holdout-every: the part of the corpus a command uses."""
    group = p.add_mutually_exclusive_group()
    group.add_argument(
        "--range",
        type=_time_range,
        default=None,
        metavar="START:END",
        help=f"{verb} this part of the corpus only, in seconds (e.g. 0:150 or 150:; either side may be empty; "
        "default: the whole corpus)",
    )
    group.add_argument(
        "--clips",
        type=_clip_range,
        default=None,
        metavar="START:END",
        help=f"{verb} clips START to END-1 only (numbered from 0 in the corpus's order, as 'import' took "
        "them; e.g. 0:160 or 160:; either side may be empty)",
    )
    p.add_argument(
        "--holdout-every",
        type=_positive(int),
        default=None,
        metavar="K",
        help="hold out every K-th clip (clips K-1, 2K-1, ... of the corpus): 'train' leaves them out, "
        "'evaluate' scores only them (with --clips: those of the clips chosen)",
    )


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


def _bounded_int(low: int, high: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"must be from {low} to {high}, got {text}")
        return value

    parse.__name__ = "int"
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


def _clip_range(text: str) -> tuple[int, int | None]:
    """``START:END`` clip numbers, END excluded; an empty START is 0, an empty END the last clip."""
    start, sep, end = text.partition(":")
    try:
        if not sep:
            raise ValueError
        a = int(start) if start else 0
        b = int(end) if end else None
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:END clip numbers, got {text!r}") from None
    if a < 0 or (b is not None and b <= a):
        raise argparse.ArgumentTypeError(f"clips must have 0 <= START < END, got {text!r}")
    return a, b


def _fail(message: str) -> int:
    print(f"facetorch: error: {' '.join(message.split())}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
