"""Speech: features (MFCC, CMN, speech PCA), Gaussian HMMs and the dual HMM.

``facetorch.speech`` re-exports the feature functions of :mod:`facetorch.speech.features`;
the HMMs are the submodules ``hmm`` and ``dual_hmm``.
"""

from .features import *  # noqa: F403 — the package re-exports the module's __all__
from .features import __all__ as __all__
