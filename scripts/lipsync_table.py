"""The held-out lip-sync table (issue 5): both trellises against four baselines, one run.

Synthetic (default): train on 60 s of the synthetic speaker (seed 1), test on 20 s of other
speech by the same speaker (seed 2), 25 fps. Corpora are cached under /tmp (see _corpora.py).

    .venv/bin/python scripts/lipsync_table.py [--size 64] [--states 16] [--weight 1] [--window 5]
    .venv/bin/python scripts/lipsync_table.py --real      # WDA_KatieHill_000: first 6 s / last 2 s

``--real`` also drives the trained model with every WAV in ../shared/data/real/audio/ and
reports, per file, its length, the animation's frames, the fallback count and the spread of
the mouth opening (whether the mouth moves at all). Prints the table(s); the LAST line is one
JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from _corpora import synthetic_corpus

from facetorch.evaluate import evaluate
from facetorch.io.audio import load_audio
from facetorch.io.corpus import Corpus
from facetorch.io.layout import mouth_opening
from facetorch.model import TalkingHead

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--real", action="store_true", help="the real clip instead of the synthetic speaker")
    p.add_argument("--size", type=int, default=64, help="synthetic image size (default 64)")
    p.add_argument("--train-seconds", type=float, default=60.0)
    p.add_argument("--test-seconds", type=float, default=20.0)
    p.add_argument("--states", type=int, default=None, help="dual-HMM states (default: TalkingHead.fit's)")
    p.add_argument("--weight", type=float, default=1.0, help="relative appearance weight of the dp trellis")
    p.add_argument("--window", type=int, default=5, help="smoothing window at 50 Hz")
    args = p.parse_args()
    options = {} if args.states is None else {"states": args.states}

    t0 = time.perf_counter()
    if args.real:
        video = REAL / "video" / "WDA_KatieHill_000.mp4"
        corpus = Corpus.from_video(video, REAL / "landmarks" / "WDA_KatieHill_000.dlib68.npy")
        train, test = corpus.slice(0.0, 6.0), corpus.slice(corpus.duration - 2.0, corpus.duration)
        name = f"{video.name}: train 0-6 s, test last 2 s ({corpus.duration:.2f} s, {corpus.fps:g} fps)"
    else:
        train = synthetic_corpus(args.train_seconds, args.size, speaker=0, seed=1)
        test = synthetic_corpus(args.test_seconds, args.size, speaker=0, seed=2)
        name = (
            f"synthetic speaker 0, {args.size} px: train {args.train_seconds:g} s (seed 1), "
            f"test {args.test_seconds:g} s (seed 2)"
        )
    t1 = time.perf_counter()
    head = TalkingHead.fit(train, **options)
    t2 = time.perf_counter()
    result = evaluate(head, test, weight=args.weight, window=args.window)
    t3 = time.perf_counter()
    print(name)
    print(
        f"{head.n_states} states, mouth c {head.train_c.shape[1]} dims "
        f"(lambda_A models {head.dual.train_app.shape[1]}), "
        f"speech b_S {head.dual.train_speech.shape[1]} dims, {head.dual.train_app.shape[0]} training frames at 50 Hz, "
        f"{int((head.dual.counts == 0).sum())} empty states, audio-visual lag {head.lag} frames ({head.lag * 20} ms); "
        f"{result.n_frames} test frames scored"
    )
    print(result.table())
    figures = {
        "table": "lipsync",
        "data": "real" if args.real else "synthetic",
        "size": None if args.real else args.size,
        "states": head.n_states,
        "lag_frames": head.lag,
        "weight": args.weight,
        "window": args.window,
        "opening_r": {k: round(v.opening_r, 4) for k, v in result.scores.items()},
        "landmark_px": {k: round(v.landmark_px, 3) for k, v in result.scores.items()},
        "c_r_mean": {k: round(v.c_r_mean, 4) for k, v in result.scores.items()},
        "n_fallback": result.n_fallback,
        "ridge_alpha": result.ridge_alpha,
        "seconds": {"data": round(t1 - t0, 1), "fit": round(t2 - t1, 1), "evaluate": round(t3 - t2, 1)},
    }
    if args.real:
        drives = []
        print("\ndriving the real-clip model with every WAV in", REAL / "audio")
        for wav in sorted((REAL / "audio").glob("*.wav")):
            wave, _ = load_audio(wav)
            anim = head.animate(wave)
            opening = mouth_opening(anim.mouth_shape)
            row = {
                "file": wav.name,
                "seconds": round(wave.numel() / 32000, 2),
                "frames": anim.mouth_c.shape[0],
                "n_fallback": anim.n_fallback,
                "opening_std": round(float(opening.std()), 4),
            }
            drives.append(row)
            print(
                f"  {row['file']:<36} {row['seconds']:>6.2f} s  {row['frames']:>5} frames  "
                f"fallback {row['n_fallback']:>4}  opening sd {row['opening_std']:.4f}"
            )
        figures["drives"] = drives
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
