"""Hostile inputs, counted: damaged files through the command line and the API, and hard speech.

Each trial takes one good file (a model, a corpus's meta.json or landmarks.npy, a WAV, an MP4,
a keyframes file), flips 1-8 random bytes or cuts it short at a random length, and hands it
to a command (``facetorch animate/train/evaluate/import/track``) and to the library call that
reads it. Either must refuse it in one line naming the file (CLI: ``facetorch: error: ...``
on stderr, exit 2; API: a ``FacetorchError``), or accept it with the right result (the same
as the intact file's where the damage is provably harmless, finite and of the right shape
otherwise). A traceback, an exit status other than 0 and 2, a time-out or a NaN out counts
against it. It prints one table row per kind:

    kind  tried  refused cleanly  accepted correctly  tracebacks  hangs  NaN  wrong

``--speech`` also animates hard real-world speech (10 min of silence, clipping, a DC offset,
8 kHz telephone audio, a 1 kHz tone, white noise, speech at -40 dBFS): no NaN, and in silence
the mouth opens no wider than in the training silences. Exit status 1 if anything failed.

    .venv/bin/python scripts/fuzz_inputs.py --seed 0 --count 20 --speech
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import random
import shutil
import signal
import subprocess
import sys
import tempfile
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from facetorch import cli
from facetorch.errors import FacetorchError
from facetorch.io.audio import SAMPLE_RATE, load_audio, save_wav
from facetorch.io.corpus import Corpus, load_corpus, save_corpus
from facetorch.io.layout import mouth_opening
from facetorch.io.video import write_video
from facetorch.model import TalkingHead
from facetorch.pipeline import animate as animate_face
from facetorch.synthetic import make_corpus
from facetorch.track import load_keyframes

KINDS = ("model", "meta", "landmarks", "wav", "mp4", "keyframes")
OUTCOMES = ("refused", "accepted", "traceback", "hang", "nan", "wrong")


class _Hang(BaseException):
    """Raised by SIGALRM in an in-process trial that runs past its time."""


@dataclass
class Setup:
    """The intact files every trial starts from, and what reading them gives."""

    root: Path
    corpus: Path  # a saved corpus folder (meta.json, landmarks.npy, video.mp4, audio.wav)
    model: Path
    wav: Path
    mp4: Path  # a video with sound, and its landmarks, for import
    mp4_landmarks: Path
    keyframes: Path  # keyframes of mp4 for track
    head: TalkingHead
    loaded: Corpus
    params: dict[str, np.ndarray]  # animate's --params of the intact model and WAV


def build(root: Path, seed: int) -> Setup:
    """Make the intact files under ``root``: a 3 s 64 px corpus, a 4-state model of it, 1 s of speech."""
    corpus = make_corpus(seconds=3.0, size=64, speaker=0, seed=seed)
    save_corpus(corpus, root / "corpus")
    head = TalkingHead.fit(corpus, states=4, seed=0, n_iter=5)
    head.save(root / "model.pt")
    speech = make_corpus(seconds=1.0, size=64, speaker=0, seed=seed + 1)
    save_wav(root / "speech.wav", speech.audio, SAMPLE_RATE)
    short = corpus.slice(0.0, 0.6)
    write_video(root / "talk.mp4", short.frames, short.audio, fps=short.fps)
    np.save(root / "talk.npy", short.landmarks.numpy())
    np.savez(root / "keys.npz", frames=np.array([0, 10]), landmarks=short.landmarks[[0, 10]].numpy())
    setup = Setup(
        root, root / "corpus", root / "model.pt", root / "speech.wav", root / "talk.mp4", root / "talk.npy",
        root / "keys.npz", head, load_corpus(root / "corpus"), {},
    )  # fmt: skip
    out = root / "intact"
    out.mkdir()
    status, _, _ = run_cli(
        ["animate", str(setup.model), str(setup.wav), "-o", str(out / "a.mp4"), "--params", str(out / "a.npz")],
        600,
        True,
    )
    assert status == 0, "the intact files do not animate"
    setup.params = dict(np.load(out / "a.npz"))
    return setup


def damage(data: bytes, rng: random.Random) -> tuple[bytes, str]:
    """Flip 1-8 random bytes (XOR with a non-zero byte), or cut the file short."""
    if rng.random() < 0.5 and len(data) > 1:
        n = rng.randrange(len(data))
        return data[:n], f"truncated to {n} of {len(data)} bytes"
    out = bytearray(data)
    at = sorted(rng.randrange(len(out)) for _ in range(rng.randint(1, 8)))
    for i in at:
        out[i] ^= rng.randint(1, 255)
    return bytes(out), f"bytes {','.join(map(str, at))} flipped"


def run_cli(argv: list[str], timeout: float, in_process: bool) -> tuple[int | str, str, str]:
    """Run ``facetorch ARGV``: (exit status, or 'traceback' / 'hang'; stderr; stdout)."""
    if not in_process:
        try:
            p = subprocess.run(
                [sys.executable, "-m", "facetorch.cli", *argv], capture_output=True, text=True, timeout=timeout
            )
        except subprocess.TimeoutExpired:
            return "hang", "", ""
        return ("traceback" if "Traceback" in p.stderr else p.returncode), _without_bars(p.stderr), p.stdout
    err, out = io.StringIO(), io.StringIO()
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            status: int | str = cli.main(argv)
    except _Hang:
        status = "hang"
    except Exception as e:  # an exception out of main is a traceback for a user
        status, err = "traceback", io.StringIO(f"{type(e).__name__}: {e}")
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    return status, _without_bars(err.getvalue()), out.getvalue()


def _without_bars(stderr: str) -> str:
    """``stderr`` less its tqdm progress bars (the commands show them on long work, before any error)."""
    return "\n".join(s for s in stderr.replace("\r", "\n").splitlines() if s.strip() and "|" not in s)


def _alarm(signum: int, frame: object) -> None:
    raise _Hang


def run_api(call: Callable[[], object], timeout: float) -> tuple[str, object]:
    """('ok', result) | ('refused', message) | ('traceback', message) | ('hang', None)."""
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, timeout)
    try:
        return "ok", call()
    except FacetorchError as e:
        return "refused", str(e)
    except _Hang:
        return "hang", None
    except Exception as e:
        return "traceback", f"{type(e).__name__}: {e}"
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def _finite(*arrays: object) -> bool:
    return all(bool(np.isfinite(np.asarray(a, dtype=np.float64)).all()) for a in arrays)


def _same_corpus(a: Corpus, b: Corpus) -> bool:
    return (
        a.fps == b.fps
        and torch.equal(a.frames, b.frames)
        and torch.equal(a.audio, b.audio)
        and torch.equal(a.valid, b.valid)
        and torch.equal(a.landmarks.nan_to_num(-1), b.landmarks.nan_to_num(-1))
        and a.regions == b.regions
    )


class Trial:
    """One damaged file of one kind: where it goes, the command that reads it and the API call."""

    def __init__(self, setup: Setup, kind: str, folder: Path, data: bytes) -> None:
        self.setup, self.kind, self.folder = setup, kind, folder
        s = setup
        if kind in ("meta", "landmarks"):
            shutil.copytree(s.corpus, folder / "corpus")
            self.file = folder / "corpus" / ("meta.json" if kind == "meta" else "landmarks.npy")
        else:
            source = {"model": s.model, "wav": s.wav, "mp4": s.mp4, "keyframes": s.keyframes}[kind]
            self.file = folder / source.name
        self.file.write_bytes(data)

    def argv(self) -> list[str]:
        s, f, o = self.setup, str(self.file), self.folder
        return {
            "model": ["animate", f, str(s.wav), "-o", str(o / "out.mp4"), "--params", str(o / "out.npz")],
            "wav": ["animate", str(s.model), f, "-o", str(o / "out.mp4"), "--params", str(o / "out.npz")],
            "meta": ["train", str(o / "corpus"), "-o", str(o / "out.pt"), "--states", "4"],
            "landmarks": ["evaluate", str(s.model), str(o / "corpus"), "--json", str(o / "out.json")],
            "mp4": ["import", f, "--landmarks", str(s.mp4_landmarks), "-o", str(o / "out")],
            "keyframes": ["track", str(s.mp4), "--keyframes", f, "-o", str(o / "out.npy")],
        }[self.kind]

    def named(self) -> str:
        """What a refusal must name: the damaged file, or its corpus folder."""
        return str(self.file.parent) if self.kind in ("meta", "landmarks") else str(self.file)

    def cli_accepted(self) -> str:
        """'accepted' if the command's output is right for what the file holds, else 'nan' or 'wrong'."""
        s, o = self.setup, self.folder
        if self.kind in ("model", "wav"):
            params = dict(np.load(o / "out.npz"))
            if not _finite(*params.values()):
                return "nan"
            if self.kind == "model":  # a model that passes its checksum is the intact one
                return "accepted" if all(np.array_equal(params[k], v) for k, v in s.params.items()) else "wrong"
            frames = round(load_audio(self.file)[0].numel() / SAMPLE_RATE * s.head.fps)
            return "accepted" if params["face_landmarks"].shape == (frames, 68, 2) else "wrong"
        if self.kind == "meta":
            head = TalkingHead.load(o / "out.pt")
            return "accepted" if _finite(*head.state_dict().values()) else "nan"
        if self.kind == "landmarks":
            scores = json.loads((o / "out.json").read_text())
            return "accepted" if "NaN" not in json.dumps(scores) else "nan"
        if self.kind == "mp4":
            corpus = load_corpus(o / "out")
            ok = corpus.n_frames == np.load(s.mp4_landmarks).shape[0] and bool(torch.isfinite(corpus.audio).all())
            return "accepted" if ok else "wrong"
        landmarks = np.load(o / "out.npy")
        return "accepted" if landmarks.shape[1:] == (68, 2) and not np.isinf(landmarks).any() else "nan"

    def api(self) -> Callable[[], object]:
        s, f = self.setup, self.file
        return {
            "model": lambda: TalkingHead.load(f),
            "wav": lambda: load_audio(f)[0],
            "meta": lambda: load_corpus(f.parent),
            "landmarks": lambda: load_corpus(f.parent),
            "mp4": lambda: Corpus.from_video(f, s.mp4_landmarks),
            "keyframes": lambda: load_keyframes(f, s.loaded.slice(0.0, 0.6).n_frames, s.loaded.size),
        }[self.kind]

    def api_accepted(self, result: object) -> str:
        s = self.setup
        if self.kind == "model":
            a, b = result.state_dict(), s.head.state_dict()
            return "accepted" if a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a) else "wrong"
        if self.kind == "wav":
            return "accepted" if _finite(result) else "nan"
        if self.kind == "meta":  # meta.json holds no data of the corpus's own but fps, n_frames, the invalid frames
            if not _finite(result.audio) or not bool(torch.isfinite(result.landmarks[result.valid]).all()):
                return "nan"
            return "accepted"
        if self.kind == "landmarks":
            ok = torch.equal(result.frames, s.loaded.frames) and bool(
                torch.isfinite(result.landmarks[result.valid]).all()
            )
            return "accepted" if ok else "wrong"
        if self.kind == "mp4":
            return "accepted" if _finite(result.audio) else "nan"
        frames, landmarks = result
        return "accepted" if _finite(landmarks) and frames.numel() == landmarks.shape[0] else "nan"


def fuzz(setup: Setup, kind: str, count: int, rng: random.Random, timeout: float, in_process: bool, log) -> Counter:
    """``count`` damaged files of ``kind``, each through the command and the API: a Counter of outcomes."""
    source = {
        "model": setup.model,
        "meta": setup.corpus / "meta.json",
        "landmarks": setup.corpus / "landmarks.npy",
        "wav": setup.wav,
        "mp4": setup.mp4,
        "keyframes": setup.keyframes,
    }[kind]
    intact = source.read_bytes()
    counts: Counter = Counter()
    for i in range(count):
        data, how = damage(intact, rng)
        folder = Path(tempfile.mkdtemp(prefix=f"{kind}-{i}-", dir=setup.root))
        trial = Trial(setup, kind, folder, data)
        status, err, _ = run_cli(trial.argv(), timeout, in_process)
        if status == 0:
            cli_outcome = trial.cli_accepted()
        elif status == 2 and "\n" not in err.strip() and err.startswith("facetorch: error: ") and trial.named() in err:
            cli_outcome = "refused"
        elif status == "hang":
            cli_outcome = "hang"
        else:
            cli_outcome = "traceback"
        state, result = run_api(trial.api(), timeout)
        if state == "ok":
            api_outcome = trial.api_accepted(result)
        elif state == "refused":
            api_outcome = "refused" if "\n" not in result and trial.named() in result else "traceback"
        else:
            api_outcome = state
        for where, outcome in (("cli", cli_outcome), ("api", api_outcome)):
            counts[outcome] += 1
            if outcome not in ("refused", "accepted"):
                said = err if where == "cli" else result
                log(f"{kind} {where} {outcome}: {how}: {' '.join(trial.argv())}\n    {said}")
        shutil.rmtree(folder, ignore_errors=True)
    return counts


# --- hard speech ------------------------------------------------------------------------


def hard_speech(seconds_silence: float, seed: int) -> dict[str, torch.Tensor]:
    """Real-world speech that is hard: (N,) float32 waves at 32 kHz."""
    g = torch.Generator().manual_seed(seed)
    speech = make_corpus(seconds=3.0, size=64, speaker=0, seed=seed + 7).audio
    t = torch.arange(3 * SAMPLE_RATE) / SAMPLE_RATE
    peak = speech.abs().max()
    phone = torch.from_numpy(
        np.interp(np.arange(0, speech.numel(), 4), np.arange(speech.numel()), speech.numpy())
    ).float()  # 8 kHz
    import torchaudio.functional as AF

    phone = AF.resample(AF.lowpass_biquad(AF.highpass_biquad(phone, 8000, 300.0), 8000, 3400.0), 8000, SAMPLE_RATE)
    return {
        f"silence {seconds_silence:g} s": torch.zeros(round(seconds_silence * SAMPLE_RATE)),
        "clipped speech (x8)": (speech * 8 / peak).clamp(-1, 1),
        "DC offset +0.5": (speech * 0.4 / peak + 0.5),
        "8 kHz telephone": phone.float(),
        "1 kHz tone": 0.5 * torch.sin(2 * torch.pi * 1000 * t),
        "white noise": 0.3 * torch.randn(3 * SAMPLE_RATE, generator=g),
        "speech at -40 dBFS": speech * (10 ** (-40 / 20)) / peak,
    }


def silence_opening(head: TalkingHead, corpus: Corpus) -> float:
    """The widest mouth opening (inner-lip gap / mouth width) of the training frames the ground truth calls silent."""
    phones = corpus.meta["synthetic"]["phones"]
    times = torch.arange(corpus.n_frames) / corpus.fps
    silent = torch.zeros(corpus.n_frames, dtype=torch.bool)
    for start, end, label in phones:
        if label == "sil":
            silent |= (times >= start) & (times < end)
    return float(mouth_opening(corpus.landmarks[silent & corpus.valid]).max())


def speech_rows(
    setup: Setup, corpus: Corpus, seconds_silence: float, seed: int, log, only: str = ""
) -> list[tuple[str, str, bool]]:
    """(name, what happened, ok) per hard speech (those whose name starts with ``only``)."""
    limit = silence_opening(setup.head, corpus)
    rows = []
    for name, wave in hard_speech(seconds_silence, seed).items():
        if not name.startswith(only):
            continue
        anim = animate_face(setup.head, wave)
        finite = all(bool(torch.isfinite(x).all()) for x in (anim.face_c, anim.face_landmarks, anim.mouth_c))
        opening = float(mouth_opening(anim.face_landmarks).max())
        ok = finite and (not name.startswith("silence") or opening <= limit + 1e-3)
        what = f"{anim.n_frames} frames, {'finite' if finite else 'NaN'}, widest mouth opening {opening:.3f}"
        if name.startswith("silence"):
            what += f" (training silences: {limit:.3f})"
        rows.append((name, what, ok))
        if not ok:
            log(f"speech {name}: {what}")
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n")[-1].strip(),
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="seed of the damage and of the intact files (default 0)")
    p.add_argument("--count", type=int, default=20, help="damaged files per kind (default 20)")
    p.add_argument("--kinds", default=",".join(KINDS), help=f"comma-separated subset of {','.join(KINDS)}")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds before a trial counts as a hang (300)")
    p.add_argument("--in-process", action="store_true", help="run the commands in this process (faster)")
    p.add_argument("--speech", action="store_true", help="also animate the hard speech")
    p.add_argument("--silence-seconds", type=float, default=600.0, help="length of the silence (default 600)")
    args = p.parse_args(argv)
    kinds = [k for k in args.kinds.split(",") if k]
    unknown = set(kinds) - set(KINDS)
    if unknown:
        p.error(f"unknown kinds {sorted(unknown)}; choose from {','.join(KINDS)}")
    rng = random.Random(args.seed)
    torch.manual_seed(args.seed)
    failed = False
    with tempfile.TemporaryDirectory(prefix="facetorch-fuzz-") as tmp:
        setup = build(Path(tmp), args.seed)
        print(f"{'kind':10s} {'tried':>5s} {'refused cleanly':>15s} {'accepted correctly':>18s} "
              f"{'tracebacks':>10s} {'hangs':>5s} {'NaN':>3s} {'wrong':>5s}")  # fmt: skip
        for kind in kinds:
            c = fuzz(setup, kind, args.count, rng, args.timeout, args.in_process, lambda m: print(m, file=sys.stderr))
            print(f"{kind:10s} {sum(c.values()):5d} {c['refused']:15d} {c['accepted']:18d} "
                  f"{c['traceback']:10d} {c['hang']:5d} {c['nan']:3d} {c['wrong']:5d}", flush=True)  # fmt: skip
            failed |= any(c[k] for k in ("traceback", "hang", "nan", "wrong"))
        if args.speech:
            corpus = load_corpus(setup.corpus)
            for name, what, ok in speech_rows(setup, corpus, args.silence_seconds, args.seed, print):
                print(f"{name:22s} {what}  {'ok' if ok else 'FAIL'}")
                failed |= not ok
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
