"""facetorch: hierarchical image-based facial animation driven by speech, in PyTorch.

A re-implementation, differentiable end to end, of a hierarchical appearance-model talking
head: a face (root) and its mouth (leaf) are modelled by shape + luminance appearance models
with hue and saturation PCA models; a dual HMM maps speech (MFCC → CMN → PCA) onto mouth
states; a trellis over the training mouths picks a coarticulated trajectory; the mouth drives
the whole face.

The pieces stand alone (``facetorch.warp``, ``facetorch.hmm``, ``facetorch.trellis``, …);
the common entry points are re-exported here.
"""

from . import (
    annotate,
    appearance,
    audio,
    color,
    corpus,
    dual_hmm,
    errors,
    evaluate,
    hierarchy,
    hmm,
    layout,
    parent,
    pca,
    pipeline,
    render,
    shape,
    speech,
    synthetic,
    track,
    trellis,
    video,
    warp,
)
from .audio import load_audio, stream_audio
from .corpus import Corpus, load_corpus, save_corpus
from .errors import FacetorchError
from .hierarchy import Hierarchy
from .model import TalkingHead
from .video import read_video, write_video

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
