"""Intra-op threads for work made of many small tensor operations.

:func:`one_thread` runs a block (or, as a decorator, a function) on one intra-op thread and gives
the caller's thread count back afterwards. Work whose tensors are small (one frame's fit in the
tracker, a small net's training steps) pays for a second thread's wake-up at every operation and
gains little from it; on a machine whose other core is busy it pays many times over (README:
Speed).

Example:
    >>> import torch
    >>> before = torch.get_num_threads()
    >>> with one_thread():
    ...     torch.get_num_threads()
    1
    >>> torch.get_num_threads() == before
    True
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch

__all__ = ["one_thread"]


@contextlib.contextmanager
def one_thread() -> Iterator[None]:
    """Run on one intra-op thread; the caller's count is restored on exit, also after an error."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)
