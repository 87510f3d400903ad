"""Appearance: colour spaces, shape alignment, piecewise-affine warps, appearance models, the hierarchy.

``facetorch.appearance`` re-exports the combined appearance model and the colour model of
:mod:`facetorch.appearance.models`; the pieces are submodules (``color``, ``shape``, ``raster``,
``warp``, ``models``, ``hierarchy``).
"""

from .models import *  # noqa: F403 — the package re-exports the module's __all__
from .models import __all__ as __all__
