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

_SUBMODULES = {
    "annotate": "annotate",
    "animation": "animation",
    "appearance": "appearance",
    "core": "core",
    "demo": "demo",
    "errors": "errors",
    "evaluate": "evaluate",
    "io": "io",
    "model": "model",
    "pairs": "pairs",
    "pipeline": "pipeline",
    "speech": "speech",
    "synthetic": "synthetic",
    "track": "track",
    # the stages by their short names (ft.warp, ft.hmm, ...), wherever their layer keeps them
    "audio": "io.audio",
    "clips": "io.clips",
    "corpus": "io.corpus",
    "layout": "io.layout",
    "video": "io.video",
    "files": "io.files",
    "model_file": "io.model_file",
    "color": "appearance.color",
    "shape": "appearance.shape",
    "raster": "appearance.raster",
    "warp": "appearance.warp",
    "hierarchy": "appearance.hierarchy",
    "pca": "core.pca",
    "ridge": "core.ridge",
    "buffers": "core.buffers",
    "gaussian": "core.gaussian",
    "rates": "core.rates",
    "threads": "core.threads",
    "cmn": "speech.cmn",
    "speech_model": "speech.speech_model",
    "mouth_net": "speech.mouth_net",
    "hmm": "speech.hmm",
    "recursions": "speech.recursions",
    "dual_hmm": "speech.dual_hmm",
    "phones": "speech.phones",
    "trellis": "animation.trellis",
    "smoothing": "animation.smoothing",
    "parent": "animation.parent",
    "render": "animation.render",
    "plates": "animation.plates",
    "blend": "animation.blend",
}
"""Each submodule name of the package and the module (under ``facetorch``) it stands for."""
_EXPORTS = {
    "load_audio": "io.audio",
    "stream_audio": "io.audio",
    "Corpus": "io.corpus",
    "load_corpus": "io.corpus",
    "save_corpus": "io.corpus",
    "FacetorchError": "errors",
    "Hierarchy": "appearance.hierarchy",
    "TalkingHead": "model",
    "read_video": "io.video",
    "write_video": "io.video",
}
"""Where each re-exported name lives. Submodules and names are imported on first use (PEP 562),
so that ``import facetorch.cli`` (and ``facetorch --help``) does not load torch."""


def __getattr__(name: str):
    if name in _SUBMODULES:
        value = importlib.import_module(f".{_SUBMODULES[name]}", __name__)
    elif name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    else:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_SUBMODULES) | set(_EXPORTS))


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
    "animation",
    "annotate",
    "appearance",
    "audio",
    "blend",
    "buffers",
    "clips",
    "cmn",
    "color",
    "core",
    "corpus",
    "demo",
    "dual_hmm",
    "errors",
    "evaluate",
    "files",
    "gaussian",
    "hierarchy",
    "hmm",
    "io",
    "layout",
    "model",
    "model_file",
    "mouth_net",
    "pairs",
    "parent",
    "pca",
    "phones",
    "pipeline",
    "plates",
    "raster",
    "rates",
    "recursions",
    "render",
    "ridge",
    "shape",
    "smoothing",
    "speech",
    "speech_model",
    "synthetic",
    "threads",
    "track",
    "trellis",
    "video",
    "warp",
]
