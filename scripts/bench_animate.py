"""Speed of animation from speech (issue 5): 3 minutes of audio → mouth trajectory, target < 5 s on 2 cores.

The model is trained on a 3-minute synthetic corpus at 64 px (corpus and model cached under
/tmp; training is not timed) and driven by 3 minutes of audio (the corpus's own, so every
state's column is full size: the slow case). Timed per stage (best of ``--repeat``): speech
parameters (MFCC → CMN → PCA), the λS Viterbi decode, and the whole ``animate`` call with each
trellis. The named peers measured in the same run are the baselines of the evaluation that
also map 3 minutes of speech to mouths: ``state_means`` (decode + table look-up) and the
ridge regression (context stack + one matrix product).

    .venv/bin/python scripts/bench_animate.py [--seconds 180] [--repeat 3]

The whole ``facetorch animate`` job (face, rendering, H.264 + AAC at 256 × 256, and the hour's
memory) is measured by ``scripts/bench_pipeline.py``.

The LAST printed line is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from _corpora import CACHE, synthetic_corpus

from facetorch.errors import ModelFileError
from facetorch.evaluate import RidgeRegression, _ridge_training_pairs, context_stack
from facetorch.model import FORMAT_VERSION, TalkingHead
from facetorch.synthetic import VERSION


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=180.0)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    torch.set_num_threads(2)
    corpus = synthetic_corpus(args.seconds, 64, speaker=0, seed=3)
    path = CACHE / f"bench-animate-{args.seconds:g}s-v{VERSION}-model{FORMAT_VERSION}.pt"
    try:
        head = TalkingHead.load(path)
    except ModelFileError:
        head = TalkingHead.fit(corpus)
        head.save(path)
    wave = corpus.audio
    b_s = head.speech_parameters(wave)
    ridge = RidgeRegression.fit(*_ridge_training_pairs(head))
    with torch.inference_mode():
        t_speech = best(lambda: head.speech_parameters(wave), args.repeat)
        t_decode = best(lambda: head.dual.decode(b_s), args.repeat)
        t_dp = best(lambda: head.animate(wave, trellis="dp"), args.repeat)
        t_paper = best(lambda: head.animate(wave, trellis="paper"), args.repeat)
        t_state = best(
            lambda: head.dual.appearance.means[head.dual.decode(head.speech_parameters(wave)).states[0]], args.repeat
        )
        t_ridge = best(lambda: ridge(context_stack(head.speech_parameters(wave)[0])), args.repeat)
    n = head.dual.train_app.shape[0]
    print(
        f"model: {head.n_states} states, {n} training frames at 50 Hz (largest column {int(head.dual.counts.max())}); "
        f"audio {wave.numel() / 32000:.0f} s = {b_s.shape[1]} speech frames; threads {torch.get_num_threads()}"
    )
    print(f"speech parameters     {t_speech:7.3f} s")
    print(f"lambda_S Viterbi      {t_decode:7.3f} s")
    print(f"animate, trellis dp   {t_dp:7.3f} s   (target < 5 s: {'met' if t_dp < 5 else 'NOT met'})")
    print(f"animate, trellis paper{t_paper:7.3f} s   (target < 5 s: {'met' if t_paper < 5 else 'NOT met'})")
    print(f"peer state_means      {t_state:7.3f} s   dp / state_means = {t_dp / t_state:.1f}x")
    print(f"peer ridge            {t_ridge:7.3f} s   dp / ridge = {t_dp / t_ridge:.1f}x")
    print(
        json.dumps(
            {
                "bench": "animate",
                "audio_s": round(wave.numel() / 32000, 1),
                "train_frames_50hz": n,
                "states": head.n_states,
                "speech_s": round(t_speech, 3),
                "decode_s": round(t_decode, 3),
                "dp_s": round(t_dp, 3),
                "paper_s": round(t_paper, 3),
                "state_means_s": round(t_state, 3),
                "ridge_s": round(t_ridge, 3),
                "dp_vs_state_means": round(t_dp / t_state, 2),
                "dp_vs_ridge": round(t_dp / t_ridge, 2),
                "target_s": 5.0,
            }
        )
    )


if __name__ == "__main__":
    main()
