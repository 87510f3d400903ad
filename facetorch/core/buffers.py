"""The base of every fitted model: an ``nn.Module`` whose buffers take the shapes of a loaded state.

Fitted models have data-dependent buffer shapes (components, pixels, training frames, …), so
a model built empty must accept any fitted state of the same structure. :class:`BufferModule`
resizes each buffer to the incoming tensor before the ordinary ``load_state_dict`` copies into
it: dtype and device stay those of the receiving module, as with ordinary loading.

Example:
    >>> import torch
    >>> class Means(BufferModule):
    ...     def __init__(self):
    ...         super().__init__()
    ...         self.register_buffer("mean", torch.zeros(0))
    >>> m = Means()
    >>> _ = m.load_state_dict({"mean": torch.arange(3.0)})
    >>> m.mean
    tensor([0., 1., 2.])
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

__all__ = ["BufferModule"]


class BufferModule(nn.Module):
    """An ``nn.Module`` whose buffers are resized to the tensors of a loaded state dict."""

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any) -> None:
        for name, buffer in self._buffers.items():
            incoming = state_dict.get(prefix + name)
            if buffer is not None and isinstance(incoming, torch.Tensor) and incoming.shape != buffer.shape:
                self._buffers[name] = buffer.new_empty(incoming.shape)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
