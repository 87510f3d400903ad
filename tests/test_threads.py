"""core.threads: one intra-op thread inside, the caller's count back afterwards, errors included."""

from __future__ import annotations

import pytest
import torch

from facetorch.core.threads import one_thread


def test_one_thread_restores_the_callers_count_also_after_an_error() -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        with pytest.raises(ValueError), one_thread():
            assert torch.get_num_threads() == 1
            raise ValueError("inside")
        assert torch.get_num_threads() == 2

        @one_thread()
        def inner() -> int:
            return torch.get_num_threads()

        assert (inner(), inner(), torch.get_num_threads()) == (1, 1, 2)  # a decorator re-enters each call
    finally:
        torch.set_num_threads(threads)
