"""Shared fixtures: where the real recordings live, and small synthetic corpora."""

from __future__ import annotations

import functools
import random
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
REAL = ROOT.parent / "shared" / "data" / "real"
"""The real test material: ``../shared/data/real`` relative to the project root."""


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("facetorch", "run the suite the way another machine would")
    group.addoption(
        "--order",
        default="file",
        help="test order: file (default), reverse, or shuffle:SEED (a seeded permutation of all collected tests)",
    )
    group.addoption("--threads", type=int, default=0, help="torch.set_num_threads(N) for the session (0: torch's own)")


def pytest_configure(config: pytest.Config) -> None:
    order = config.getoption("--order")
    if order not in ("file", "reverse") and not (order.startswith("shuffle:") and order[8:].isdigit()):
        raise pytest.UsageError(f"--order {order!r}: expected file, reverse or shuffle:SEED")
    if config.getoption("--threads") > 0:
        torch.set_num_threads(config.getoption("--threads"))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    order = config.getoption("--order")
    if order == "reverse":
        items.reverse()
    elif order.startswith("shuffle:"):
        random.Random(int(order[8:])).shuffle(items)


def pytest_report_header(config: pytest.Config) -> str:
    return (
        f"facetorch: order={config.getoption('--order')} torch threads={torch.get_num_threads()} "
        f"cpu capability={torch.backends.cpu.get_cpu_capability()}"
    )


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
