"""One small trained talking head shared by test_model.py and test_evaluate.py (trained once per session)."""

from __future__ import annotations

from functools import cache

import torch

from facetorch.io.corpus import Corpus
from facetorch.model import SPEECH_KIND, TalkingHead
from facetorch.synthetic import make_corpus


@cache
def corpora() -> tuple[Corpus, Corpus]:
    """5 s of the synthetic speaker to train on, 2 s of other speech by the same speaker to test on."""
    return make_corpus(seconds=5.0, size=64, speaker=0, seed=1), make_corpus(seconds=2.0, size=64, speaker=0, seed=2)


@cache
def trained(speech_kind: str = SPEECH_KIND) -> TalkingHead:
    """A 6-state model of the training corpus (``speech_kind="mfcc"``: the paper's speech parameters)."""
    return TalkingHead.fit(corpora()[0], states=6, seed=0, n_iter=10, speech_kind=speech_kind)


def refit(head: TalkingHead, **options) -> TalkingHead:
    """The dual-HMM step again on ``head``'s own training pairs (one run), with other ``from_pairs`` options."""
    return TalkingHead.from_pairs(
        head.hierarchy,
        head.speech,
        [torch.cat([head.train_c, head.train_hue, head.train_sat], 1)],
        [head.dual.train_speech],
        head.background,
        head.fps,
        **options,
    )
