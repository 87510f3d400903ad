"""Dual-HMM state agreement on the synthetic speaker (issue 4).

Trains the talking head on 60 s of the synthetic speaker (seed 1, 64 px, 16 states; corpora
cached as in lipsync_table.py) and decodes the training speech of every run through λS: how
often is the Viterbi state the very state the frame was allocated to? For comparison, the same
for λA's own Viterbi path on the mouth parameters. The LAST printed line is one JSON object.

    .venv/bin/python scripts/dual_hmm_agreement.py [--seconds 60] [--size 64] [--states 16]
"""

from __future__ import annotations

import argparse
import json

import torch

from _corpora import synthetic_corpus
from facetorch.model import TalkingHead


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--states", type=int, default=16)
    args = p.parse_args()
    head = TalkingHead.fit(synthetic_corpus(args.seconds, args.size, 0, 1), states=args.states, seed=0)
    dual = head.dual
    runs = head.run_lengths.tolist()
    speech_states = torch.cat([dual.decode(r[None]).states[0] for r in dual.train_speech.split(runs)])
    mouth_states = torch.cat([dual.appearance.decode(r[None])[0][0] for r in dual.train_app.split(runs)])
    n = dual.alloc.numel()
    speech_hits = int((speech_states == dual.alloc).sum())
    mouth_hits = int((mouth_states == dual.alloc).sum())
    print(f"{n} training frames at 50 Hz, {dual.n_states} states")
    print(f"lambda_S Viterbi of the training speech = allocated state: {speech_hits / n:.3f}")
    print(f"lambda_A Viterbi of the mouth parameters = allocated state: {mouth_hits / n:.3f}")
    print(json.dumps({"table": "dual_hmm_agreement", "frames": n, "states": dual.n_states,
                      "speech_agreement": round(speech_hits / n, 4), "mouth_agreement": round(mouth_hits / n, 4)}))


if __name__ == "__main__":
    main()
