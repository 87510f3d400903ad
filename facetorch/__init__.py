"""facetorch: hierarchical image-based facial animation driven by speech, in PyTorch.

A re-implementation, differentiable end to end, of a hierarchical appearance-model talking
head: a face (root) and its mouth (leaf) are modelled by shape + luminance appearance models
with hue and saturation PCA models; a dual HMM maps speech (MFCC → CMN → PCA) onto mouth
states; a trellis over the training mouths picks a coarticulated trajectory; the mouth drives
the whole face.

The pieces stand alone (``facetorch.warp``, ``facetorch.hmm``, ``facetorch.trellis``, …);
the common entry points are re-exported here.
"""

import importlib

_SUBMODULES = frozenset({
    "annotate", "appearance", "audio", "color", "corpus", "dual_hmm", "errors", "evaluate", "hierarchy", "hmm",
    "layout", "model", "parent", "pca", "pipeline", "render", "shape", "speech", "synthetic", "track", "trellis",
    "video", "warp",
})
_EXPORTS = {
    "load_audio": "audio", "stream_audio": "audio",
    "Corpus": "corpus", "load_corpus": "corpus", "save_corpus": "corpus",
    "FacetorchError": "errors",
    "Hierarchy": "hierarchy",
    "TalkingHead": "model",
    "read_video": "video", "write_video": "video",
}
"""Where each re-exported name lives. Submodules and names are imported on first use (PEP 562),
so that ``import facetorch.cli`` (and ``facetorch --help``) does not load torch."""


def __getattr__(name: str):
    if name in _SUBMODULES:
        value = importlib.import_module(f".{name}", __name__)
    elif name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | _SUBMODULES | set(_EXPORTS))


__version__ = "0.1.0"

__all__ = [
    "Corpus",
    "FacetorchError",
    "Hierarchy",
    "TalkingHead",
    "load_audio",
    "load_corpus",
    "read_video",
    "save_corpus",
    "stream_audio",
    "write_video",
    "annotate",
    "appearance",
    "audio",
    "color",
    "corpus",
    "dual_hmm",
    "errors",
    "evaluate",
    "hierarchy",
    "hmm",
    "layout",
    "parent",
    "pca",
    "pipeline",
    "render",
    "shape",
    "speech",
    "synthetic",
    "track",
    "trellis",
    "video",
    "warp",
]
