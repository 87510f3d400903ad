"""Per-clip against per-speaker cepstral mean normalisation on GRID s1 (issue 17, item 1).

Per clip (the library's way): each clip's MFCCs have their own mean removed, in training and
on new speech. Per speaker: no per-utterance mean is removed; the speech PCA, centred on the
mean of all training frames, removes the speaker's mean from every frame, in training and on
new speech alike. The second is run here by making ``cepstral_mean_norm`` the identity for
that model's training and evaluation.

    python scripts/cmn_grid.py --train 20 60 --test 40      # 60 s and 180 s of training

Prints, per training size and CMN, the held-out opening r of both trellises and ridge (pooled
over the test clips, and the per-clip mean ± standard error).
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from facetorch.evaluate import evaluate
from facetorch.io.corpus import Corpus
from facetorch.model import TalkingHead
from facetorch.speech import features

GRID = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "grid_s1"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--train", type=int, nargs="+", default=[20, 60], help="training clips (3 s each)")
    parser.add_argument("--test", type=int, default=40, help="held-out clips: the last ones by name")
    parser.add_argument("--states", type=int, default=16)
    args = parser.parse_args()
    videos = sorted((GRID / "video").glob("*.mpg"))
    test_files, pool = videos[-args.test :], videos[: -args.test]
    test = Corpus.from_videos(test_files, GRID / "landmarks")
    original = features.cepstral_mean_norm
    for n in args.train:
        train = Corpus.from_videos(pool[:n], GRID / "landmarks")
        for cmn in ("clip", "speaker"):
            features.cepstral_mean_norm = original if cmn == "clip" else (lambda x, *_: x)
            try:
                head = TalkingHead.fit(train, states=args.states, seed=0)
                result = evaluate(head, test)
            finally:
                features.cepstral_mean_norm = original
            cells = []
            for method in ("paper", "dp", "ridge"):
                per = result.clip_opening_r[method]
                se = statistics.stdev(per) / len(per) ** 0.5
                cells.append(f"{method} {result.scores[method].opening_r:.3f} ({statistics.mean(per):.3f} ± {se:.3f})")
            print(f"{n * 3:4d} s  CMN per {cmn:<7}  lag {head.lag}  " + "  ".join(cells), flush=True)


if __name__ == "__main__":
    main()
