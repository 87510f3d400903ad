"""The seeded figures the tests hold to a threshold, measured over several seeds, so that each
threshold sits below the worst seed with a margin rather than on one measured value.

For every figure it prints the value per seed, the worst, and the test's threshold; a figure
whose worst seed is not past its threshold is marked FAIL (exit status 1).

    .venv/bin/python scripts/seed_margins.py [--seeds 5] [--figure agreement]
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

import torch

from facetorch.model import TalkingHead
from facetorch.synthetic import make_corpus


def agreement(seed: int) -> dict[str, float]:
    """test_model.test_speech_decodes_the_allocated_states_of_most_training_frames: λS's Viterbi
    states of the training speech against the λA allocation, with the low-passed mouth and the
    sharp one (60 s at 64 px, 16 states); corpus seed 1 + seed, fit seed = seed."""
    from facetorch.appearance.hierarchy import LOWPASS_SIGMA

    train = make_corpus(seconds=60.0, size=64, speaker=0, seed=1 + seed)

    def score(head: TalkingHead) -> float:
        runs = head.dual.train_speech.split(head.run_lengths.tolist())
        decoded = torch.cat([head.dual.viterbi(r[None]).states[0] for r in runs])
        return float((decoded == head.dual.alloc).double().mean())

    low, sharp = (score(TalkingHead.fit(train, seed=seed, hmm_sigma=s)) for s in (LOWPASS_SIGMA, 0.0))
    return {"low_passed": low, "low_passed - sharp": low - sharp}


def held_out(seed: int) -> dict[str, float]:
    """test_evaluate.test_every_method_is_scored_and_the_model_beats_the_mean_mouth: held-out mouth
    opening r of both trellises (a 6-state model of 5 s at 64 px, tested on 2 s of other speech);
    corpus seeds 1 + 2·seed and 2 + 2·seed, fit seed = seed."""
    from facetorch.evaluate import evaluate

    train, test = (make_corpus(seconds=s, size=64, speaker=0, seed=k + 2 * seed) for s, k in ((5.0, 1), (2.0, 2)))
    scores = evaluate(TalkingHead.fit(train, states=6, seed=seed, n_iter=10), test, baselines=False).scores
    return {"paper opening r": scores["paper"].opening_r, "dp opening r": scores["dp"].opening_r}


def silence(seed: int) -> dict[str, float]:
    """test_hostile.test_hard_speech_animates_finite: the widest mouth opening of the training silences
    minus that of 20 s of digital silence, animated by scripts/fuzz_inputs.py's model (3 s at 64 px,
    4 states) of corpus seed ``seed``."""
    from fuzz_inputs import silence_opening

    from facetorch.io.corpus import SAMPLE_RATE
    from facetorch.io.layout import mouth_opening
    from facetorch.pipeline import animate

    corpus = make_corpus(seconds=3.0, size=64, speaker=0, seed=seed)
    head = TalkingHead.fit(corpus, states=4, seed=0, n_iter=5)
    widest = float(mouth_opening(animate(head, torch.zeros(20 * SAMPLE_RATE)).face_landmarks).max())
    return {"training silences - silence": silence_opening(head, corpus) - widest}


FIGURES: dict[str, tuple[Callable[[int], dict[str, float]], dict[str, float]]] = {
    # figure: (measure(seed), {name: the test's lower bound})
    "agreement": (agreement, {"low_passed": 0.45, "low_passed - sharp": 0.0}),
    "held_out": (held_out, {"paper opening r": 0.15, "dp opening r": 0.15}),
    "silence": (silence, {"training silences - silence": -1e-3}),
}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--seeds", type=int, default=5, help="seeds 0 .. N-1 (default 5)")
    p.add_argument("--figure", choices=sorted(FIGURES), action="append", help="only these figures (default all)")
    args = p.parse_args(argv)
    failed = False
    for name in args.figure or sorted(FIGURES):
        measure, bounds = FIGURES[name]
        rows = []
        for seed in range(args.seeds):
            rows.append(measure(seed))
            print(f"{name:12s} seed {seed}: " + ", ".join(f"{k} {v:.3f}" for k, v in rows[-1].items()), flush=True)
        for key, bound in bounds.items():
            values = [r[key] for r in rows]
            worst = min(values)
            ok = worst > bound
            failed |= not ok
            print(
                f"{name:12s} {key:22s} seeds {' '.join(f'{v:.3f}' for v in values)}  worst {worst:.3f}  "
                f"test > {bound:g}  {'ok' if ok else 'FAIL'}",
                flush=True,
            )
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
