"""Shared fixtures: where the real recordings live, and small synthetic corpora."""

from __future__ import annotations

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
