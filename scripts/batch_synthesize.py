"""Batch synthesis: every audio file of a folder -> a talking-head video and its parameters.

    .venv/bin/python scripts/batch_synthesize.py MODEL.pt IN_DIR OUT_DIR [--workers N]
        [--executor process|dask] [--scheduler ADDRESS] [--trellis dp|paper] [--parent ...] [--background still|video]

Each audio or media file IN_DIR/<stem>.<ext> (wav, flac, mp3, m4a, mp4, ...) becomes
OUT_DIR/<stem>.mp4 (H.264 + AAC) and OUT_DIR/<stem>.npz, made by
facetorch.pipeline.animate_file, a plain function of paths. Both outputs are written to
temporary files and renamed when complete, so a file whose two outputs exist is done: a
second run skips it (resuming after an interruption never counts a half-written file). A
file that fails is reported on one line (file: reason) and the batch goes on.

Exit status: 0 when every file is done (synthesised now or before), 1 if any file failed,
2 for bad arguments (a missing or refused model, an input folder that is missing or holds
no media files, an OUT_DIR that cannot be made or is IN_DIR, a dask scheduler that cannot
be reached, the dask executor without dask installed), found before any work starts and
before OUT_DIR is created.

Executors: process (the default without --scheduler): a concurrent.futures pool of
spawned processes, each with torch.set_num_threads(max(1, cores // workers)) (one
worker, or one file to do, runs in the calling process instead); dask (the default with
--scheduler, which only it uses): the same function mapped over a dask.distributed
cluster at --scheduler ADDRESS (or, without one, a LocalCluster(n_workers=N,
threads_per_worker=1)); a failing file comes back from its task as its reason, so it
is the same one line as with processes. dask is part of the dev and dask extras
(pip install 'facetorch[dask]').

example:
  .venv/bin/python scripts/batch_synthesize.py speaker.pt speech/ videos/ --workers 2
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
import time
from collections.abc import Iterator
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from tqdm.auto import tqdm

from facetorch.cli import add_animation_options, print_result
from facetorch.errors import FacetorchError, InputError
from facetorch.io.files import one_line
from facetorch.model import TalkingHead
from facetorch.pipeline import animate_file

MEDIA_SUFFIXES = frozenset(
    {
        ".wav",
        ".flac",
        ".aif",
        ".aiff",
        ".mp3",
        ".m4a",
        ".aac",
        ".ogg",
        ".oga",
        ".opus",
        ".wma",
        ".mp4",
        ".m4v",
        ".mov",
        ".mkv",
        ".webm",
        ".avi",
    }
)
"""File name endings taken as audio (or media with an audio track)."""


@dataclass
class Job:
    """One input file and its two outputs."""

    audio: Path
    video: Path
    params: Path

    @property
    def complete(self) -> bool:
        """Both outputs exist (each is renamed into place only when whole)."""
        return self.video.is_file() and self.params.is_file()


@dataclass
class BatchSummary:
    """What a batch did. ``done``: summaries of :func:`animate_file`; ``failed``: (file, reason)."""

    done: list[dict[str, Any]] = field(default_factory=list)
    skipped: list[Path] = field(default_factory=list)
    failed: list[tuple[Path, str]] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def files_per_second(self) -> float:
        return len(self.done) / self.seconds if self.seconds > 0 else 0.0

    @property
    def exit_status(self) -> int:
        return 1 if self.failed else 0

    def line(self) -> str:
        audio = sum(d["audio_seconds"] for d in self.done)
        return (
            f"{len(self.done)} synthesised, {len(self.skipped)} skipped (already complete), {len(self.failed)} failed "
            f"in {self.seconds:.1f} s: {self.files_per_second:.3f} files/s, "
            f"{audio / self.seconds if self.seconds > 0 else 0.0:.2f}x real time over {audio:.1f} s of audio"
        )


def find_jobs(in_dir: Path, out_dir: Path) -> list[Job]:
    """The media files of ``in_dir`` (not hidden, sorted by name) with their outputs in ``out_dir``.

    Raises:
        InputError: ``in_dir`` is not a folder or holds no media file, or two inputs share a
            stem (their outputs would collide).
    """
    if in_dir.exists() and not in_dir.is_dir():
        raise InputError(f"{in_dir}: is a file, not an input folder")
    if not in_dir.is_dir():
        raise InputError(f"{in_dir}: no such input folder")
    files = sorted(
        p for p in in_dir.iterdir() if p.is_file() and not p.name.startswith(".") and p.suffix.lower() in MEDIA_SUFFIXES
    )
    stems: dict[str, Path] = {}
    for p in files:
        if p.stem in stems:
            raise InputError(f"{stems[p.stem].name} and {p.name} in {in_dir} would both write {p.stem}.mp4; rename one")
        stems[p.stem] = p
    if not files:
        raise InputError(
            f"{in_dir}: no audio or media files in it ({', '.join(sorted(MEDIA_SUFFIXES))}); nothing to do"
        )
    return [Job(p, out_dir / f"{p.stem}.mp4", out_dir / f"{p.stem}.npz") for p in files]


def _animate_or_reason(model: Path, audio: Path, video: Path, params: Path, **options: str) -> dict[str, Any] | str:
    """:func:`animate_file`'s summary, or the one-line reason it failed, returned rather than
    raised: a dask worker logs each task that raises over many lines, traceback and all."""
    try:
        return animate_file(model, audio, video, params, **options)
    except (FacetorchError, OSError) as e:
        return one_line(e)


def _serial_futures(jobs: list[Job], model: Path, options: dict[str, str]) -> Iterator[tuple[Job, Future]]:
    """One worker: the jobs in this process, one after another (no pool to spawn)."""
    for job in jobs:
        future: Future = Future()
        try:
            future.set_result(animate_file(model, job.audio, job.video, job.params, **options))
        except Exception as e:  # noqa: BLE001 — handed on like a pool's future
            future.set_exception(e)
        yield job, future


def _process_futures(
    jobs: list[Job], model: Path, workers: int, options: dict[str, str]
) -> Iterator[tuple[Job, Future]]:
    threads = max(1, (os.cpu_count() or 1) // workers)
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(
        workers, mp_context=context, initializer=torch.set_num_threads, initargs=(threads,)
    ) as pool:
        futures = {pool.submit(animate_file, model, j.audio, j.video, j.params, **options): j for j in jobs}
        for future in as_completed(futures):
            yield futures[future], future


@contextmanager
def _dask_client(workers: int, scheduler: str | None) -> Iterator[Any]:
    """A client of the scheduler at ``scheduler`` (or of a local cluster), its workers' threads set."""
    try:
        from dask.distributed import Client, LocalCluster
    except ImportError:
        raise InputError("--executor dask needs dask: pip install 'facetorch[dask]'") from None

    cluster = None if scheduler else LocalCluster(n_workers=workers, threads_per_worker=1, dashboard_address=None)
    try:
        try:
            client = Client(scheduler or cluster)
        except (OSError, TimeoutError, ValueError) as e:
            raise InputError(f"cannot reach the dask scheduler at {scheduler}: {one_line(e)}") from None
        with client:
            n_workers = max(1, len(client.scheduler_info()["workers"]))
            client.run(torch.set_num_threads, max(1, (os.cpu_count() or 1) // n_workers))
            yield client
    finally:
        if cluster is not None:
            cluster.close()


def _dask_futures(client: Any, jobs: list[Job], model: Path, options: dict[str, str]) -> Iterator[tuple[Job, Any]]:
    from dask.distributed import as_completed as dask_completed

    futures = {
        client.submit(_animate_or_reason, model, j.audio, j.video, j.params, pure=False, **options): j for j in jobs
    }
    for future in dask_completed(list(futures)):
        yield futures[future], future


def run_batch(
    model: str | os.PathLike,
    in_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    workers: int = 1,
    executor: str | None = None,
    scheduler: str | None = None,
    trellis: str = "dp",
    parent: str = "approximation",
    background: str | None = None,
    progress: bool = False,
    report=None,
) -> BatchSummary:
    """Synthesise every media file of ``in_dir`` into ``out_dir``, skipping complete outputs.

    Args:
        model: model file (:meth:`facetorch.model.TalkingHead.save`).
        in_dir, out_dir: input and output folders (``out_dir`` is created when there is work).
        workers: processes (or dask workers of a local cluster); with one (or one file to
            do) the work runs in this process, with its torch threads.
        executor: ``"process"`` or ``"dask"``; None (the default): dask if a ``scheduler``
            is given, else process.
        scheduler: a dask scheduler address (``tcp://host:8786``); None: a local cluster.
            Only the dask executor has one.
        trellis, parent, background: as :func:`facetorch.pipeline.animate_file`.
        progress: one overall tqdm bar.
        report: called with each failure's one-line message (file: reason) as it happens.

    Returns:
        :class:`BatchSummary`.

    Raises:
        InputError: a bad folder (or one without media files), worker count, executor or
            scheduler (or one given to the process executor), dask missing for the dask
            executor, or an ``out_dir`` that cannot be made; before any work starts and
            before ``out_dir`` is created.
        ModelFileError: the model file is missing or refused.
    """
    if workers < 1:
        raise InputError(f"workers must be at least 1, got {workers}")
    if executor is None:
        executor = "process" if scheduler is None else "dask"
    if executor not in ("process", "dask"):
        raise InputError(f"executor must be 'process' or 'dask', got {executor!r}")
    if executor == "process" and scheduler is not None:
        raise InputError(
            f"--scheduler {scheduler} is a dask scheduler; the process executor has none "
            "(use --executor dask, or leave out --executor)"
        )
    model, in_dir, out_dir = Path(model).resolve(), Path(in_dir), Path(out_dir)
    TalkingHead.load(model)  # a bad model file fails the batch at once, not once per file
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: is a file, not an output folder")
    if out_dir.resolve() == in_dir.resolve():
        raise InputError(
            f"{out_dir} is both IN_DIR and OUT_DIR: its .mp4 outputs would be taken for inputs; give another"
        )
    jobs = find_jobs(in_dir, out_dir)
    summary = BatchSummary(skipped=[j.audio for j in jobs if j.complete])
    todo = [j for j in jobs if not j.complete]
    start = time.perf_counter()
    options = {"trellis": trellis, "parent": parent, "background": background}
    if todo:
        with ExitStack() as stack:
            if executor == "dask":  # connected (or refused) before OUT_DIR is made
                results = _dask_futures(stack.enter_context(_dask_client(workers, scheduler)), todo, model, options)
            elif min(workers, len(todo)) == 1:
                results = _serial_futures(todo, model, options)
            else:
                results = _process_futures(todo, model, min(workers, len(todo)), options)
            try:
                out_dir.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise InputError(f"cannot make the output folder {out_dir}: {e.strerror or e}") from None
            with tqdm(total=len(todo), desc="batch", unit="file", disable=not progress) as bar:
                for job, future in results:
                    try:
                        result = future.result()
                    except (FacetorchError, OSError) as e:
                        result = one_line(e)
                    if isinstance(result, str):  # the reason it failed
                        summary.failed.append((job.audio, result))
                        if report is not None:
                            report(
                                f"failed: {result}" if str(job.audio) in result else f"failed: {job.audio}: {result}"
                            )
                    else:
                        summary.done.append(result)
                    bar.update()
    summary.seconds = time.perf_counter() - start
    return summary


def _at_least_one(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The command line's arguments, with the module docstring as description and epilog."""
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 2)[2],
    )
    p.add_argument("model", metavar="MODEL.pt", help="model file from 'facetorch train'")
    p.add_argument("in_dir", metavar="IN_DIR", help="folder of audio (or media) files")
    p.add_argument(
        "out_dir", metavar="OUT_DIR", help="folder for <stem>.mp4 and <stem>.npz (created when there is work)"
    )
    p.add_argument(
        "--workers",
        type=_at_least_one,
        default=max(1, (os.cpu_count() or 1) // 2),
        help="worker processes, or dask workers of a local cluster (default cores / 2)",
    )
    p.add_argument(
        "--executor",
        choices=("process", "dask"),
        default=None,
        help="a pool of local processes, or a dask cluster (default process; dask when --scheduler is given)",
    )
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        default=None,
        help="dask scheduler address, e.g. tcp://host:8786; implies --executor dask "
        "(default: none; --executor dask then starts a local cluster)",
    )
    add_animation_options(p)
    return p


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as e:  # --help (0) or a usage error (2), already printed by argparse
        return int(e.code or 0)
    report = lambda line: tqdm.write(f"batch_synthesize: {line}", file=sys.stderr)  # noqa: E731 (above the bar)
    try:
        summary = run_batch(
            args.model,
            args.in_dir,
            args.out_dir,
            args.workers,
            args.executor,
            args.scheduler,
            args.trellis,
            args.parent,
            args.background,
            progress=True,
            report=report,
        )
    except (FacetorchError, OSError) as e:
        reason = f"{e.filename}: {e.strerror}" if isinstance(e, OSError) and e.filename and e.strerror else one_line(e)
        print(f"batch_synthesize: error: {reason}", file=sys.stderr)
        return 2
    unwritten = print_result(summary.line(), prog="batch_synthesize")
    return summary.exit_status if unwritten is None else unwritten


if __name__ == "__main__":
    sys.exit(main())
