"""The paper's table (section 6): face parameters recovered from ground-truth mouth parameters.

For 100 evenly spaced training frames, the mouth's own parameters (c, b_hue, b_sat,
encoded from the frame) drive each parent-fitting method of ``facetorch.parent``; the
recovered face c is compared with the frame's own face c by the Mahalanobis distance
under the face model's combined eigenvalues, d = sqrt(Σ (ĉ_k − c_k)² / λ_k). Reported:
mean and variance of d (and of d²), seconds per frame (the fastest of repeated runs
for the approximation, one run for the searches). For reference, the "oracle" row
is the best *linear* prediction of the face c from the mouth c, least squares fitted on
all training frames (in-sample): what any method that sees only the mouth can hope for.

Usage:
    python scripts/paper_table.py [--seconds 60] [--size 128] [--frames 100] [--no-real | --no-synthetic]

The last printed line is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from facetorch import parent
from facetorch.corpus import Corpus
from facetorch.hierarchy import Hierarchy
from facetorch.synthetic import make_corpus

REAL = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"
PAPER = {"simplex": (32.81, 168.01), "approximation": (31.15, 118.87)}


def _timed(fn, repeat: int = 1):
    """The result of ``fn()`` and its fastest wall time over ``repeat`` runs (robust to a busy machine)."""
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return out, best


def evaluate(name: str, corpus: Corpus, n_frames: int, simplex_iter: int, gradient_iter: int) -> dict:
    model, fit_s = _timed(lambda: Hierarchy.fit(corpus))
    codes = model.encode(corpus.frames[model.training_frames], corpus.landmarks[model.training_frames])
    face, mouth = codes["face"], codes["mouth"]
    pick = torch.linspace(0, face[0].shape[0] - 1, n_frames).round().long()
    truth = face[0][pick]
    drive = [x[pick] for x in mouth]
    metric = model.root.appearance.combined

    rows = {}
    fit, seconds = _timed(lambda: parent.approximation(model, *drive), repeat=20)
    rows["approximation"] = (fit.c, seconds)
    prebuilt = parent.ParentApproximation(model.root, ("mouth",))
    _, seconds = _timed(lambda: prebuilt({"mouth": drive}), repeat=20)
    rows["approximation (warps prebuilt)"] = (fit.c, seconds)
    fit, seconds = _timed(lambda: parent.simplex(model, *drive, max_iter=simplex_iter, colour=False))
    rows["simplex"] = (fit.c, seconds)
    fit, seconds = _timed(lambda: parent.gradient(model, *drive, max_iter=gradient_iter, colour=False))
    rows["gradient"] = (fit.c, seconds)
    design = torch.cat([mouth[0], torch.ones(mouth[0].shape[0], 1)], 1)
    weights = torch.linalg.lstsq(design.double(), face[0].double()).solution.float()
    rows["oracle linear (in-sample)"] = (design[pick] @ weights, float("nan"))
    rows["mean face (c = 0)"] = (torch.zeros_like(truth), float("nan"))

    table = {}
    for method, (c, seconds) in rows.items():
        d = metric.mahalanobis(c - truth)
        table[method] = {
            "d_mean": float(d.mean()), "d_var": float(d.var()),
            "d2_mean": float(d.pow(2).mean()), "d2_var": float(d.pow(2).var()),
            "s_per_frame": seconds / n_frames, "frames_per_s": n_frames / seconds if seconds == seconds else None,
        }
    return {
        "name": name, "frames": corpus.n_frames, "size": list(corpus.size), "fit_s": fit_s,
        "k_face": metric.n_components, "k_mouth": model["mouth"].appearance.n_components,
        "face_pixels": model.root.frame.n_pixels, "mouth_pixels": model["mouth"].frame.n_pixels,
        "methods": table,
    }


def show(result: dict) -> None:
    print(f"\n{result['name']}: {result['frames']} frames {result['size'][1]}x{result['size'][0]}, "
          f"face k={result['k_face']} ({result['face_pixels']} px), mouth k={result['k_mouth']} ({result['mouth_pixels']} px)")
    print(f"{'method':28s} {'mean d':>8s} {'var d':>8s} {'mean d²':>9s} {'var d²':>9s} {'s/frame':>10s}")
    for method, row in result["methods"].items():
        print(f"{method:28s} {row['d_mean']:8.3f} {row['d_var']:8.3f} {row['d2_mean']:9.3f} {row['d2_var']:9.3f} {row['s_per_frame']:10.2e}")
    m = result["methods"]
    print(f"approximation {m['approximation']['frames_per_s']:.0f} frames/s "
          f"({m['approximation (warps prebuilt)']['frames_per_s']:.0f} with the warps built once); gradient mean d "
          f"{100 * (1 - m['gradient']['d_mean'] / m['approximation']['d_mean']):+.1f} % lower than the approximation")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--simplex-iter", type=int, default=1000)
    parser.add_argument("--gradient-iter", type=int, default=100)
    parser.add_argument("--no-real", action="store_true", help="skip the real clip")
    parser.add_argument("--no-synthetic", action="store_true", help="skip the synthetic speaker")
    args = parser.parse_args()
    torch.manual_seed(0)

    results = []
    if not args.no_synthetic:
        synthetic = make_corpus(seconds=args.seconds, size=args.size, speaker=0, seed=0)
        results.append(evaluate(f"synthetic speaker 0, {args.seconds:g} s", synthetic, args.frames, args.simplex_iter, args.gradient_iter))
        show(results[-1])
    if not args.no_real:
        real = Corpus.from_video(REAL / "video" / "WDA_KatieHill_000.mp4", REAL / "landmarks" / "WDA_KatieHill_000.dlib68.npy")
        results.append(evaluate("WDA_KatieHill_000", real, args.frames, args.simplex_iter, args.gradient_iter))
        show(results[-1])
    print("\npaper (own data, 3 min):", ", ".join(f"{k} mean {m} var {v}" for k, (m, v) in PAPER.items()),
          "(the paper does not say whether it reports d or d²)")
    print(json.dumps({"bench": "paper_table", "distance": "Mahalanobis d under the face's combined eigenvalues", "results": results}))


if __name__ == "__main__":
    main()
