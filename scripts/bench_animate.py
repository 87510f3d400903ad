"""Speed of animation from speech: speech → mouth trajectory, per stage, as a ratio to real time.

Default (synthetic): a model trained on a 3-minute synthetic corpus at 64 px (corpus and model
cached under /tmp; training is not timed) driven by 3 minutes of audio (the corpus's own, so
every state's column is full size: the slow case). ``--model M.pt --audio A`` times a real
model instead on real speech. ``--grid``: the 8-minute GRID s1 model that
``scripts/bench_train.py`` leaves (unless ``--model``) driven by ``--grid-seconds`` of held-out
GRID speech (the clips 4, 9, 14, … that training left out, concatenated); ``--holdout`` also
scores the ``dp`` trellis with its beam and exact on all 40 held-out clips (opening r,
:func:`facetorch.evaluate.evaluate`, with ``paper`` as the reference).

Timed per stage (best of ``--repeat``): speech parameters (MFCC → CMN → PCA, phones if the
model has them), the λS Viterbi decode, and the whole ``TalkingHead.animate`` call with each
trellis: ``paper``, ``dp`` with the default beam (:data:`facetorch.model.DP_BEAM`) and the
exact ``dp`` (``beam=None``; ``--no-exact`` skips it). Ratios: audio seconds per wall second
(target ≥ 20× with either trellis), exact dp / beam dp, and against the named peers measured
in the same run, the evaluation's baselines that also map speech to mouths: ``state_means``
(decode + table look-up) and the ridge regression (context stack + one matrix product). The
beam's loss: its total path cost over the exact programme's, and the fraction of frames
whose chosen training mouth differs.

    .venv/bin/python scripts/bench_animate.py [--seconds 180] [--repeat 3]
    .venv/bin/python scripts/bench_animate.py --model grid8.pt --audio speech30s.wav --repeat 1
    .venv/bin/python scripts/bench_animate.py --grid [--grid-seconds 30] [--holdout]

The whole ``facetorch animate`` job (face, rendering, H.264 + AAC at 256 × 256, and the hour's
memory) is measured by ``scripts/bench_pipeline.py``.

The LAST printed line is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch
from _corpora import CACHE, grid_corpus, grid_videos, held_out, openmp_as_the_cli, synthetic_corpus

from facetorch.core.ridge import RidgeRegression, context_stack
from facetorch.errors import ModelFileError
from facetorch.evaluate import CONTEXT, _ridge_training_pairs, evaluate
from facetorch.io.audio import SAMPLE_RATE, load_audio
from facetorch.model import DP_BEAM, FORMAT_VERSION, TalkingHead
from facetorch.synthetic import VERSION

GRID_MODEL = CACHE / "models" / f"bench-train-grid_s1-8min-model{FORMAT_VERSION}.pt"
"""What ``scripts/bench_train.py`` leaves: ``facetorch train`` on the 160 clips not held out."""


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def held_out_speech(seconds: float) -> torch.Tensor:
    """The held-out GRID s1 clips (``_corpora.held_out``, in order) concatenated up to ``seconds``."""
    videos = [video for i, video in enumerate(grid_videos()) if held_out(i)]
    waves, total = [], 0
    for video in videos:
        if total >= seconds * SAMPLE_RATE:
            break
        waves.append(load_audio(video)[0])
        total += waves[-1].numel()
    return torch.cat(waves)[: round(seconds * SAMPLE_RATE)]


def holdout_scores(head: TalkingHead) -> dict[str, float]:
    """Opening r on the 40 held-out GRID clips: ``paper``, ``dp`` with the beam and exact ``dp``."""
    corpus = grid_corpus()
    test = corpus.select_clips([i for i in range(len(corpus.clips)) if held_out(i)])
    del corpus
    with torch.inference_mode():
        beam = evaluate(head, test, baselines=False).scores
        exact = evaluate(head, test, baselines=False, beam=None).scores
    return {"paper": beam["paper"].opening_r, "dp_beam": beam["dp"].opening_r, "dp_exact": exact["dp"].opening_r}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=180.0, help="synthetic: corpus and audio length")
    p.add_argument("--model", help="a trained model file instead of the synthetic one")
    p.add_argument("--audio", help="the speech to animate (with --model; default: the synthetic corpus's)")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--no-exact", action="store_true", help="skip the exact dp (slow with large models)")
    p.add_argument("--grid", action="store_true", help="the 8-minute GRID s1 model on held-out GRID speech")
    p.add_argument("--grid-seconds", type=float, default=30.0, help="--grid: seconds of held-out speech")
    p.add_argument("--holdout", action="store_true", help="--grid: opening r of beam and exact dp, 40 clips")
    args = p.parse_args()
    policy = openmp_as_the_cli()
    torch.set_num_threads(2)
    t_load = float("nan")
    if args.grid:
        model = Path(args.model or GRID_MODEL)
        if not model.is_file():
            raise SystemExit(f"bench_animate: {model} is missing: run scripts/bench_train.py first (or --model)")
        t_load = best(lambda: TalkingHead.load(model), args.repeat)
        head = TalkingHead.load(model)
        wave = held_out_speech(args.grid_seconds) if args.audio is None else load_audio(args.audio)[0]
    elif args.model:
        t_load = best(lambda: TalkingHead.load(args.model), args.repeat)
        head = TalkingHead.load(args.model)
        wave = load_audio(args.audio)[0]
    else:
        corpus = synthetic_corpus(args.seconds, 64, speaker=0, seed=3)
        path = CACHE / f"bench-animate-{args.seconds:g}s-v{VERSION}-model{FORMAT_VERSION}.pt"
        try:
            head = TalkingHead.load(path)
        except ModelFileError:
            head = TalkingHead.fit(corpus)
            head.save(path)
        wave = corpus.audio if args.audio is None else load_audio(args.audio)[0]
    seconds = wave.numel() / SAMPLE_RATE
    b_s = head.speech_parameters(wave)
    ridge = RidgeRegression.fit(*_ridge_training_pairs(head))
    with torch.inference_mode():
        t_speech = best(lambda: head.speech_parameters(wave), args.repeat)
        t_decode = best(lambda: head.dual.viterbi(b_s), args.repeat)
        t_beam = best(lambda: head.animate(wave, trellis="dp"), args.repeat)
        t_paper = best(lambda: head.animate(wave, trellis="paper"), args.repeat)
        t_state = best(
            lambda: head.dual.appearance.means[head.dual.viterbi(head.speech_parameters(wave)).states[0]], args.repeat
        )
        t_ridge = best(lambda: ridge(context_stack(head.speech_parameters(wave)[0], CONTEXT)), args.repeat)
        beam = head.animate(wave, trellis="dp").trellis
        t_exact, loss, differ = float("nan"), float("nan"), float("nan")
        if not args.no_exact:
            t_exact = best(lambda: head.animate(wave, trellis="dp", beam=None), 1)
            exact = head.animate(wave, trellis="dp", beam=None).trellis
            loss = float(beam.cost.sum() / exact.cost.sum() - 1)
            differ = float((beam.index != exact.index).float().mean())
    scores = holdout_scores(head) if args.grid and args.holdout else {}
    n = head.dual.train_app.shape[0]
    print(
        f"model: {head.n_states} states, {n} training frames at 50 Hz (largest column {int(head.dual.counts.max())}); "
        f"audio {seconds:.1f} s = {b_s.shape[1]} speech frames; threads {torch.get_num_threads()}; beam {DP_BEAM}; "
        f"OMP_WAIT_POLICY {policy}; load average {os.getloadavg()[0]:.1f}"
    )
    print(f"loading the model        {t_load:7.3f} s")
    print(f"speech parameters        {t_speech:7.3f} s")
    print(f"lambda_S Viterbi         {t_decode:7.3f} s")
    for name, t in (("dp, beam", t_beam), ("dp, exact", t_exact), ("paper", t_paper)):
        print(f"animate, {name:<15} {t:7.3f} s   {seconds / t:6.1f}x real time (target >= 20x)")
    print(
        f"exact dp / beam dp       {t_exact / t_beam:7.1f}x   beam's loss: total cost +{100 * loss:.2f} %, "
        f"{100 * differ:.1f} % of frames pick another mouth"
    )
    print(f"peer state_means         {t_state:7.3f} s   beam dp / state_means = {t_beam / t_state:.1f}x")
    print(f"peer ridge               {t_ridge:7.3f} s   beam dp / ridge = {t_beam / t_ridge:.1f}x")
    if scores:
        print("held-out opening r, 40 GRID clips: " + ", ".join(f"{k} {v:.4f}" for k, v in scores.items()))
    print(
        json.dumps(
            {
                "bench": "animate",
                "model": str(model) if args.grid else args.model or "synthetic",
                "audio_s": round(seconds, 1),
                "train_frames_50hz": n,
                "largest_column": int(head.dual.counts.max()),
                "states": head.n_states,
                "beam": DP_BEAM,
                "speech_s": round(t_speech, 3),
                "decode_s": round(t_decode, 3),
                "dp_beam_s": round(t_beam, 3),
                "dp_exact_s": round(t_exact, 3),
                "paper_s": round(t_paper, 3),
                "realtime_dp_beam": round(seconds / t_beam, 1),
                "realtime_dp_exact": round(seconds / t_exact, 1),
                "realtime_paper": round(seconds / t_paper, 1),
                "beam_cost_loss": round(loss, 5),
                "beam_frames_differ": round(differ, 4),
                "state_means_s": round(t_state, 3),
                "ridge_s": round(t_ridge, 3),
                "load_s": round(t_load, 3),
                "holdout_opening_r": {k: round(v, 4) for k, v in scores.items()},
                "load_average": round(os.getloadavg()[0], 1),
                "omp_wait_policy": policy,
            }
        )
    )


if __name__ == "__main__":
    main()
