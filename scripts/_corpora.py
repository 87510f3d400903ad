"""Corpora for the scripts, cached under /tmp: synthetic ones (generation is the slow part) and imported videos.

A cached corpus is ``torch.save`` of its plain tensors and JSON text, read back with
``weights_only=True``; it is rebuilt whenever the file is missing or unreadable.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import torch

from facetorch.errors import FacetorchError
from facetorch.io.corpus import Corpus, load_corpus, save_corpus
from facetorch.synthetic import VERSION, make_corpus

CACHE = Path(os.environ.get("FACETORCH_CACHE", "/tmp/facetorch-corpora"))
GRID = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid_s1"
"""GRID s1 beside the checkout: ``video/*.mpg`` (200 clips of 3 s) and ``landmarks/``."""
HOLDOUT_EVERY = 5
"""The lip-sync table's held-out GRID clips: every 5th (clips 4, 9, …, 199), :func:`held_out`."""


def openmp_as_the_cli() -> str:
    """Run this script under the OpenMP wait policy that ``facetorch``'s command line sets
    (``PASSIVE`` unless ``OMP_WAIT_POLICY`` is given): re-executes it once if unset. Returns the policy."""
    if "OMP_WAIT_POLICY" not in os.environ:  # read when torch loads: too late to set in this process
        os.execve(sys.executable, [sys.executable, *sys.argv], {**os.environ, "OMP_WAIT_POLICY": "PASSIVE"})
    return os.environ["OMP_WAIT_POLICY"]


def synthetic_corpus(seconds: float, size: int = 64, speaker: int = 0, seed: int = 0) -> Corpus:
    """``make_corpus(seconds, size, speaker, seed)``, from the cache when it is there."""
    path = CACHE / f"synthetic-v{VERSION}-{seconds:g}s-{size}px-speaker{speaker}-seed{seed}.pt"
    try:
        d = torch.load(path, weights_only=True)
        return Corpus(
            d["frames"],
            d["fps"],
            d["audio"],
            d["landmarks"],
            d["valid"],
            d["layout"],
            json.loads(d["regions"]),
            json.loads(d["meta"]),
        )
    except (OSError, RuntimeError, KeyError, EOFError):
        pass
    corpus = make_corpus(seconds=seconds, size=size, speaker=speaker, seed=seed)
    CACHE.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    torch.save(
        {
            "frames": corpus.frames,
            "fps": corpus.fps,
            "audio": corpus.audio,
            "landmarks": corpus.landmarks,
            "valid": corpus.valid,
            "layout": corpus.layout,
            "regions": json.dumps(corpus.regions),
            "meta": json.dumps(corpus.meta),
        },
        tmp,
    )
    tmp.replace(path)
    return corpus


def grid_videos() -> list[Path]:
    """GRID s1's clips in name order."""
    return sorted((GRID / "video").glob("*.mpg"))


def held_out(clip: int) -> bool:
    """Whether GRID clip number ``clip`` is one of the held-out ones (``--holdout-every 5``)."""
    return clip % HOLDOUT_EVERY == HOLDOUT_EVERY - 1


def grid_corpus() -> Corpus:
    """All of GRID s1 as one corpus of clips, imported into ``CACHE / "grid_s1"`` on first use."""
    return imported_corpus("grid_s1", grid_videos(), GRID / "landmarks")


def imported_corpus(name: str, videos: list[Path], landmarks: Path) -> Corpus:
    """``Corpus.from_videos(videos, landmarks)`` saved as a corpus folder under the cache, read back when there."""
    folder = CACHE / name
    try:
        return load_corpus(folder)
    except FacetorchError:
        pass
    corpus = Corpus.from_videos(videos, landmarks)
    CACHE.mkdir(parents=True, exist_ok=True)
    save_corpus(corpus, folder)
    return corpus
