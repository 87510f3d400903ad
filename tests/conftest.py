"""Shared fixtures: where the real recordings live, and small synthetic corpora."""

from __future__ import annotations

import functools
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"
"""The real test material: ``../shared/data/real`` relative to the project root."""


@pytest.fixture(scope="session")
def real() -> Path:
    """Folder of real recordings; the suite fails loudly (not skips) where CI lacks it."""
    assert REAL.is_dir(), f"real test data not found at {REAL} (expected ../shared/data/real beside the checkout)"
    return REAL


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


@functools.cache
def _synthetic(seconds: float, size: int, speaker: int, seed: int):
    from facetorch.synthetic import make_corpus

    return make_corpus(seconds=seconds, size=size, speaker=speaker, seed=seed)


@pytest.fixture(scope="session")
def synth():
    """``synth(seconds=4.0, size=64, speaker=0, seed=0)`` → a synthetic Corpus, generated once per
    session for each set of arguments (do not modify it in place)."""

    def make(seconds: float = 4.0, size: int = 64, speaker: int = 0, seed: int = 0):
        return _synthetic(float(seconds), int(size), int(speaker), int(seed))

    return make
