"""Appearance: colour spaces, shape alignment, piecewise-affine warps, appearance models, the hierarchy.

``facetorch.appearance`` re-exports the combined appearance model and the colour model of
:mod:`facetorch.appearance.models`; the pieces are submodules (``color``, ``shape``, ``warp``,
``models``, ``hierarchy``).
"""

from .models import *  # noqa: F403
from .models import __all__
