"""Faults, counted: SIGKILL at random moments, and a full disk, for the commands that write files.

Kills: ``facetorch train``, ``animate`` (with --params), ``import`` and
``scripts/batch_synthesize.py`` are started over outputs a previous run left (another model,
another animation, another corpus; for the batch, whatever the last killed run left) and
sent SIGKILL after a random delay, up to the time a whole run takes. Every output must then
be the previous one, byte for byte, or the complete new one (equal to an uninterrupted
run's); a half-written output counts against it. After each kill the batch is run again
without one, and must finish every file (resumed). Hidden temporary files a killed process
leaves beside its outputs (``.NAME.xxxx.part.EXT``) are counted: they are never read.

Full disk: each command runs with its file size limited (RLIMIT_FSIZE, so writes fail with
EFBIG, on every Linux) and, where a tmpfs can be mounted (root), on a tiny tmpfs (ENOSPC). It
must fail in one line (``facetorch: error: ...``, exit 2) and leave the previous output as it
was and no temporary file. Exit status 1 if anything failed.

    .venv/bin/python scripts/fault_runs.py --seed 0 --kills 10
"""

from __future__ import annotations

import argparse
import contextlib
import os
import random
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from facetorch.io.audio import SAMPLE_RATE, save_wav
from facetorch.io.corpus import load_corpus, save_corpus
from facetorch.io.video import read_video, write_video
from facetorch.synthetic import make_corpus

ROOT = Path(__file__).resolve().parents[1]
COMMANDS = ("train", "animate", "import", "batch")
BATCH_FILES = 3


def _env() -> dict[str, str]:
    return dict(os.environ, TQDM_DISABLE="1", PYTHONPATH=str(ROOT), OMP_WAIT_POLICY="PASSIVE")


def facetorch(*args: str) -> list[str]:
    """The command line in a child process on this process's intra-op thread count: a complete output
    is then the same bytes as the reference made here (``OMP_NUM_THREADS`` above the core count is not
    taken, so another count gives other float rounding)."""
    threads = torch.get_num_threads()
    run_cli = f"import sys, torch; torch.set_num_threads({threads}); from facetorch.cli import main; sys.exit(main())"
    return [sys.executable, "-c", run_cli, *args]


@dataclass
class Files:
    """The inputs, the outputs of uninterrupted runs (the references) and the 'previous' outputs."""

    root: Path
    corpus: Path
    model: Path
    wav: Path
    mp4: Path
    landmarks: Path
    batch_in: Path
    reference: dict[str, Path]  # command → an uninterrupted run's output (file or folder)
    previous: dict[str, Path]  # command → another run's output, what a kill must leave if not the new one
    seconds: dict[str, float]  # command → wall time of a whole run


def argv(files: Files, command: str, out: Path) -> list[str]:
    """The command writing ``out`` (for animate: ``out`` .mp4 and ``out`` .npz; for the batch: a folder)."""
    f = files
    if command == "train":
        return facetorch("train", str(f.corpus), "-o", str(out), "--states", "4")
    if command == "animate":
        return facetorch("animate", str(f.model), str(f.wav), "-o", str(out), "--params", str(out.with_suffix(".npz")))
    if command == "import":
        return facetorch("import", str(f.mp4), "--landmarks", str(f.landmarks), "-o", str(out))
    batch = str(ROOT / "scripts" / "batch_synthesize.py")
    return [sys.executable, batch, str(f.model), str(f.batch_in), str(out), "--workers", "1"]


def outputs(command: str, out: Path) -> list[Path]:
    return [out, out.with_suffix(".npz")] if command == "animate" else [out]


def build(root: Path, seed: int) -> Files:
    """The inputs, and the reference and previous outputs made in this process (the killed runs
    are subprocesses: a complete one equal to its reference is also the same bytes across processes)."""
    from facetorch import cli

    batch_script = _batch_module()
    corpus = make_corpus(seconds=2.0, size=64, speaker=0, seed=seed)
    save_corpus(corpus, root / "corpus")
    speech = make_corpus(seconds=1.0, size=64, speaker=0, seed=seed + 1).audio
    save_wav(root / "speech.wav", speech, SAMPLE_RATE)
    part = corpus.slice(0.0, 1.0)
    write_video(root / "talk.mp4", part.frames, part.audio, fps=part.fps)
    np.save(root / "talk.npy", part.landmarks.numpy())
    (root / "batch").mkdir()
    for i in range(BATCH_FILES):
        save_wav(root / "batch" / f"s{i}.wav", speech[i * 8000 : i * 8000 + 12000], SAMPLE_RATE)
    files = Files(root, root / "corpus", root / "model.pt", root / "speech.wav", root / "talk.mp4", root / "talk.npy",
                  root / "batch", {}, {}, {})  # fmt: skip
    start = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import facetorch.cli, facetorch.pipeline"], env=_env(), check=True)
    startup = time.perf_counter() - start  # the interpreter's and the imports' share of a killed run
    for command in ("train", *COMMANDS):  # the first train makes the model the others use
        out = (
            root
            / "reference"
            / command
            / ("out.mp4" if command == "animate" else "out.pt" if command == "train" else "out")
        )
        out.parent.mkdir(parents=True, exist_ok=True)
        args = argv(files, command, out)[3 if command != "batch" else 2 :]  # the command's own arguments
        start = time.perf_counter()
        status = batch_script.main(args) if command == "batch" else cli.main(args)
        if status != 0:
            raise SystemExit(f"setup failed: {command} {' '.join(args)}")
        files.seconds[command] = startup + time.perf_counter() - start
        files.reference[command] = out
        if command == "train":
            shutil.copyfile(out, files.model)
    # previous outputs, different from the new ones
    prev = root / "previous"
    prev.mkdir()
    assert cli.main(["train", str(files.corpus), "-o", str(prev / "out.pt"), "--states", "3"]) == 0
    save_wav(prev / "other.wav", speech[: SAMPLE_RATE // 2], SAMPLE_RATE)
    other = ["animate", str(files.model), str(prev / "other.wav"), "-o", str(prev / "out.mp4")]
    assert cli.main([*other, "--params", str(prev / "out.npz")]) == 0
    save_corpus(make_corpus(seconds=1.0, size=64, speaker=1, seed=seed + 2), prev / "out")
    files.previous = {"train": prev / "out.pt", "animate": prev / "out.mp4", "import": prev / "out"}
    return files


def _batch_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("batch_synthesize", ROOT / "scripts" / "batch_synthesize.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("batch_synthesize", module)
    spec.loader.exec_module(module)
    return module


def run(command: list[str], **kw) -> subprocess.CompletedProcess:
    p = subprocess.run(command, capture_output=True, text=True, env=_env(), **kw)
    if p.returncode != 0 and not kw:
        raise SystemExit(f"setup failed: {' '.join(command)}\n{p.stderr}")
    return p


def _same_file(a: Path, b: Path) -> bool:
    return a.is_file() and b.is_file() and a.read_bytes() == b.read_bytes()


def _same_video(a: Path, b: Path) -> bool:
    """Whole: the same frames as the reference (x264 output is compared decoded, not as bytes)."""
    try:
        return a.is_file() and bool((read_video(a)[0] == read_video(b)[0]).all())
    except Exception:
        return False


def _same_corpus(a: Path, b: Path) -> bool:
    try:
        x, y = load_corpus(a), load_corpus(b)
    except Exception:
        return False
    return x.n_frames == y.n_frames and bool((x.frames == y.frames).all()) and bool((x.audio == y.audio).all())


def state(command: str, path: Path, reference: Path, previous: Path | None) -> str:
    """'absent', 'previous', 'complete' or 'half' for one output."""
    same = _same_corpus if command == "import" else _same_video if path.suffix == ".mp4" else _same_file
    if not path.exists():
        return "absent" if previous is None else "half"  # a previous output must not vanish
    if previous is not None and same(path, previous):
        return "previous"
    return "complete" if same(path, reference) else "half"


def leftovers(folder: Path) -> int:
    return sum(1 for p in folder.rglob(".*") if ".part" in p.name or ".tmp" in p.name)


def kill_run(files: Files, command: str, trial: int, rng: random.Random, log: Callable[[str], None]) -> Counter:
    """One SIGKILL at a random moment: counts of output states (and for the batch, 'resumed')."""
    folder = files.root / "kills" / f"{command}-{trial}"
    folder.mkdir(parents=True)
    name = "out.mp4" if command == "animate" else "out.pt" if command == "train" else "out"
    out = folder / name
    if command == "batch":
        out = files.root / "kills" / "batch-out"  # the same folder every time: each run resumes the last
    elif command == "import":
        shutil.copytree(files.previous[command], out)
    else:
        for p, q in zip(outputs(command, files.previous[command]), outputs(command, out), strict=True):
            shutil.copy2(p, q)
    delay = rng.uniform(0.0, files.seconds[command])
    proc = subprocess.Popen(argv(files, command, out), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(delay)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    counts: Counter = Counter(kills=1, leftovers=leftovers(out.parent))
    if command == "batch":
        for ref in sorted(files.reference["batch"].iterdir()):
            got = state("batch", out / ref.name, ref, None)
            counts[got] += 1
            if got == "half":
                log(f"batch killed after {delay:.1f} s: {ref.name} half-written")
        again = run(argv(files, command, out), check=False)
        whole = all(state("batch", out / r.name, r, None) == "complete" for r in files.reference["batch"].iterdir())
        counts["resumed" if again.returncode == 0 and whole else "not resumed"] += 1
        if not whole or again.returncode:
            log(f"batch killed after {delay:.1f} s did not resume: {again.stderr.strip()}")
        return counts
    refs = outputs(command, files.reference[command])
    prevs = outputs(command, files.previous[command])
    for path, ref, prev in zip(outputs(command, out), refs, prevs, strict=True):
        got = state(command, path, ref, prev)
        counts[got] += 1
        if got == "half":
            log(f"{command} killed after {delay:.1f} s: {path.name} half-written")
    shutil.rmtree(folder)
    return counts


FREE_BYTES = 8192
"""Space left on the tiny tmpfs when a command starts: less than any of their outputs needs."""


def fill(folder: Path, free: int) -> None:
    """Fill the file system of ``folder`` with a filler file, then give back ``free`` bytes of it."""
    filler = folder / "filler"
    with filler.open("wb", buffering=0) as f:
        with contextlib.suppress(OSError):  # ENOSPC: full
            while True:
                f.write(b"\0" * 4096)
    filler.write_bytes(b"\0" * max(filler.stat().st_size - free, 0))


def full_disk(files: Files, command: str, mechanism: str, log: Callable[[str], None]) -> str:
    """Run ``command`` on a full disk: 'clean' (one line, exit 2, previous output kept, no temporary),
    'failed' (and why, logged) or 'unavailable' (no tmpfs)."""
    with tempfile.TemporaryDirectory(dir=files.root) as tmp:
        folder = Path(tmp)
        limit: Callable[[], None] | None = None
        if mechanism == "tmpfs":
            folder = folder / "disk"
            folder.mkdir()
            size = "256k"
            if subprocess.run(
                ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)], capture_output=True
            ).returncode:
                return "unavailable"
        else:

            def limit() -> None:  # writes past 16 kB fail with EFBIG instead of killing the process
                signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
                resource.setrlimit(resource.RLIMIT_FSIZE, (16_384, 16_384))

        try:
            name = "out.mp4" if command == "animate" else "out.pt" if command == "train" else "out"
            out = folder / name
            if command == "import":
                out = folder / "out"  # a new folder: a tiny disk cannot hold the previous corpus too
            else:
                for p, q in zip(outputs(command, files.previous[command]), outputs(command, out), strict=True):
                    shutil.copyfile(p, q) if mechanism == "rlimit" else q.write_bytes(b"previous")
            if mechanism == "tmpfs":
                fill(folder, FREE_BYTES)
            before = {p: p.read_bytes() for p in outputs(command, out) if p.is_file()}
            p = subprocess.run(argv(files, command, out), capture_output=True, text=True, env=_env(), preexec_fn=limit)
            lines = [x for x in p.stderr.replace("\r", "\n").splitlines() if x.strip() and "|" not in x]  # no tqdm bars
            err = "\n".join(lines)
            problems = []
            if p.returncode != 2 or "\n" in err or not err.startswith("facetorch: error: "):
                problems.append(f"exit {p.returncode}, stderr {err[-300:]!r}")
            for q in outputs(command, out):
                if q in before and (not q.is_file() or q.read_bytes() != before[q]):
                    problems.append(f"{q.name} changed")
                if q not in before and q.exists():
                    problems.append(f"{q.name} half-written")
            if leftovers(folder):
                problems.append(f"{leftovers(folder)} temporary files left")
            if problems:
                log(f"full disk ({mechanism}) {command}: {'; '.join(problems)}")
            return "clean" if not problems else "failed"
        finally:
            if mechanism == "tmpfs":
                subprocess.run(["umount", str(folder)], capture_output=True)


def main(argv_: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n")[-1].strip(),
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--seed", type=int, default=0, help="seed of the kill moments and of the files (default 0)")
    p.add_argument("--kills", type=int, default=10, help="kills per command (default 10)")
    p.add_argument("--commands", default=",".join(COMMANDS), help=f"comma-separated subset of {','.join(COMMANDS)}")
    p.add_argument("--disk", default="rlimit,tmpfs", help="full-disk mechanisms: rlimit, tmpfs, both (default), none")
    args = p.parse_args(argv_)
    commands = [c for c in args.commands.split(",") if c]
    if set(commands) - set(COMMANDS):
        p.error(f"unknown commands {sorted(set(commands) - set(COMMANDS))}")
    rng = random.Random(args.seed)
    failed = False

    def log(message: str) -> None:
        print(message, file=sys.stderr, flush=True)

    with tempfile.TemporaryDirectory(prefix="facetorch-faults-") as tmp:
        files = build(Path(tmp), args.seed)
        print(f"{'command':8s} {'kills':>5s} {'previous kept':>13s} {'complete':>8s} {'absent':>6s} "
              f"{'half-written':>12s} {'resumed':>7s} {'temporaries left':>16s}")  # fmt: skip
        for command in commands:
            total: Counter = Counter()
            for trial in range(args.kills):
                total += kill_run(files, command, trial, rng, log)
            resumed = f"{total['resumed']}/{total['kills']}" if command == "batch" else "-"
            t = total
            print(f"{command:8s} {t['kills']:5d} {t['previous']:13d} {t['complete']:8d} {t['absent']:6d} "
                  f"{t['half']:12d} {resumed:>7s} {t['leftovers']:16d}", flush=True)  # fmt: skip
            failed |= bool(total["half"] or total["not resumed"])
        for mechanism in [m for m in args.disk.split(",") if m and m != "none"]:
            results = {c: full_disk(files, c, mechanism, log) for c in commands if c != "batch"}
            print(f"full disk ({mechanism}): " + ", ".join(f"{c} {r}" for c, r in results.items()), flush=True)
            failed |= "failed" in results.values()
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
