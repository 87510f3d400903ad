"""Benchmark facetorch.track: frames per second and accuracy of both optimisers at 256 px.

Material: the synthetic speaker (speaker 0, seed 0) at 256 × 256, 4 s (100 frames), with
exact landmarks. 5 keyframes are picked by ``select_keyframes`` on the ground truth;
the other 95 frames are tracked by

* ``gradient`` — L-BFGS through the differentiable warp (the default),
* ``simplex`` — Nelder–Mead per frame (the paper's downhill simplex; scipy's steps, by :mod:`facetorch.core.optim`),

each at its default budget. A second run of each on the same material gives the
best-of-2 time (the machine may be shared: the least disturbed run is the closest to the
code's own cost). Model fitting is included in the time (it is part of tracking a
video), decoding is not. Accuracy: mean landmark error (pixels) on the tracked frames.
The load average at the start is printed, as the figures depend on it.

Run: ``.venv/bin/python scripts/bench_track.py`` (about a minute on 2 idle cores).
The last line is a JSON object with the figures.
"""

from __future__ import annotations

import json
import os
import time

import torch

from facetorch.synthetic import make_corpus
from facetorch.track import select_keyframes, track

SIZE, SECONDS, KEYFRAMES, REPEATS = 256, 4.0, 5, 2


def main() -> None:
    corpus = make_corpus(seconds=SECONDS, size=SIZE, speaker=0, seed=0)
    truth = corpus.landmarks
    keys = select_keyframes(truth, KEYFRAMES)
    tracked = torch.ones(corpus.n_frames, dtype=torch.bool)
    tracked[keys] = False
    n = int(tracked.sum())
    figures: dict[str, float | int | str] = {
        "bench": "track",
        "size": SIZE,
        "frames": n,
        "keyframes": KEYFRAMES,
        "load_average": round(os.getloadavg()[0], 2),
    }
    print(f"{n} frames of {SIZE} px tracked from {KEYFRAMES} keyframes; load average {figures['load_average']}")
    for method in ("gradient", "simplex"):
        times = []
        for _ in range(REPEATS):
            start = time.perf_counter()
            result = track(corpus.frames, keys, truth[keys], method=method)
            times.append(time.perf_counter() - start)
        error = (result.landmarks - truth).norm(dim=-1).mean(-1)[tracked]
        fps = n / min(times)
        figures[f"{method}_fps"] = round(fps, 2)
        figures[f"{method}_error_px"] = round(float(error.mean()), 4)
        figures[f"{method}_max_error_px"] = round(float(error.max()), 4)
        figures[f"{method}_failed"] = int(result.failed.sum())
        print(
            f"{method:>8}: {fps:6.2f} frames/s, mean error {float(error.mean()):.3f} px "
            f"(max {float(error.max()):.3f}), "
            f"{int(result.failed.sum())} failed"
        )
    figures["gradient_speedup_vs_simplex"] = round(float(figures["gradient_fps"]) / float(figures["simplex_fps"]), 2)
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
