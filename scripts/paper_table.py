"""The paper's table (section 6): face parameters recovered from ground-truth mouth parameters.

For 100 evenly spaced training frames, the mouth's own parameters (c, b_hue, b_sat,
encoded from the frame) drive each parent-fitting method of ``facetorch.animation.parent``; the
recovered face c is compared with the frame's own face c by the Mahalanobis distance
under the face model's combined eigenvalues, d = sqrt(Σ (ĉ_k − c_k)² / λ_k). Reported:
mean and variance of d (and of d²), seconds per frame (the fastest of repeated runs
for the approximation, one run for the searches).

The face c also holds what the mouth does not determine (the synthetic speaker's
blinks and head motion, the real speaker's eyes and brows), so no method that sees only
the mouth can reach d = 0. Reference rows bound what is achievable: the mean face
(c = 0); the best *linear* prediction of the face c from the mouth c, least squares on
all training frames (in-sample, the empirical conditional mean under a joint Gaussian),
and the same held out (each evaluated frame predicted from a fit without it and its
two neighbours either side); the mean face c of the k nearest training frames in mouth
c (whitened by the mouth's eigenvalues; held out the same way), a nonlinear bound.
On the synthetic speaker the mean d is also split into frames with a blink under way
(ground-truth blink > 0.05) and the rest.

Frame by frame, the mean difference of d between the approximation and the simplex (and
between the gradient fit and the approximation) is printed with its standard error, so a
tie can be told from an ordering. ``--modes`` prints, per face mode, its eigenvalue, how much
of it the mouth c (and on the synthetic speaker the blink) explains, and each method's share
of d² in it: where the distance comes from.

Usage:
    python scripts/paper_table.py [--seconds 60] [--size 128] [--frames 100] [--no-real | --no-synthetic] [--modes]

The last printed line is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from facetorch import parent
from facetorch.animation.region import fit_noise
from facetorch.appearance.hierarchy import Hierarchy
from facetorch.io.corpus import Corpus
from facetorch.synthetic import make_corpus

REAL = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real"
PAPER = {"simplex": (32.81, 168.01), "approximation": (31.15, 118.87)}
PAIRS = (("approximation", "simplex"), ("gradient", "approximation"))
"""Methods compared frame by frame: the mean difference of d and its standard error."""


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
    fit_noise(model, corpus)  # the data terms' variances, measured on the training frames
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
    for method, c in _oracles(face[0], mouth[0], model["mouth"].appearance.combined.eigenvalues, pick).items():
        rows[method] = (c, float("nan"))

    blink = corpus.meta.get("synthetic", {}).get("blink")
    blinking = None if blink is None else torch.tensor(blink)[model.training_frames][pick] > 0.05

    table, distances = {}, {}
    for method, (c, seconds) in rows.items():
        d = distances[method] = metric.mahalanobis(c - truth)
        table[method] = {
            "d_mean": float(d.mean()),
            "d_var": float(d.var()),
            "d2_mean": float(d.pow(2).mean()),
            "d2_var": float(d.pow(2).var()),
            "s_per_frame": seconds / n_frames,
            "frames_per_s": n_frames / seconds if seconds == seconds else None,
            "d2_per_mode": ((c - truth).pow(2) / metric.eigenvalues).mean(0).tolist(),
        }
        if blinking is not None:
            table[method] |= {"d_mean_blink": float(d[blinking].mean()), "d_mean_rest": float(d[~blinking].mean())}
    return {
        "name": name,
        "frames": corpus.n_frames,
        "size": list(corpus.size),
        "fit_s": fit_s,
        "k_face": metric.n_components,
        "k_mouth": model["mouth"].appearance.n_components,
        "face_pixels": model.root.frame.n_pixels,
        "mouth_pixels": model["mouth"].frame.n_pixels,
        "blink_frames": None if blinking is None else int(blinking.sum()),
        "methods": table,
        "paired": {f"{a} - {b}": _paired(distances[a], distances[b]) for a, b in PAIRS},
        "eigenvalues": metric.eigenvalues.tolist(),
        "r2_from_mouth": _r2(mouth[0], face[0]).tolist(),
        "r2_from_blink": None
        if blink is None
        else _r2(torch.tensor(blink)[model.training_frames, None], face[0]).tolist(),
    }


def _r2(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Per column of ``y (T, k)``: the variance fraction a least-squares affine map from ``x (T, m)`` explains."""
    design = torch.cat([x, torch.ones(x.shape[0], 1, dtype=x.dtype)], 1).double()
    residual = y.double() - design @ torch.linalg.lstsq(design, y.double()).solution
    return 1 - residual.var(0) / y.double().var(0)


def _paired(a: torch.Tensor, b: torch.Tensor) -> dict[str, float]:
    """Mean of the per-frame difference ``a − b`` (F,) and its standard error (the frames are the same)."""
    diff = (a - b).double()
    return {"mean": float(diff.mean()), "se": float(diff.std() / diff.numel() ** 0.5)}


def _oracles(
    face_c: torch.Tensor, mouth_c: torch.Tensor, mouth_eig: torch.Tensor, pick: torch.Tensor, knn: int = 20
) -> dict[str, torch.Tensor]:
    """Reference predictions of the face c at ``pick`` from the mouth c of all T training frames.

    ``face_c (T, k)``, ``mouth_c (T, k_l)`` → name → (len(pick), k). Held-out fits leave out
    each evaluated frame and its two neighbours either side (one least squares per frame, batched).
    """
    design = torch.cat([mouth_c, torch.ones(mouth_c.shape[0], 1)], 1).double()
    target = face_c.double()
    weights = torch.linalg.lstsq(design, target).solution
    frames = torch.arange(face_c.shape[0])
    keep = ((frames[None] - pick[:, None]).abs() > 2).double()[..., None]  # (F, T, 1)
    held = torch.linalg.lstsq(keep * design, keep * target).solution  # (F, k_l + 1, k)
    z = mouth_c / mouth_eig.sqrt()
    distance = torch.cdist(z[pick], z).masked_fill(keep[..., 0] == 0, float("inf"))
    near = distance.topk(knn, largest=False).indices
    return {
        "mean face (c = 0)": torch.zeros_like(face_c[pick]),
        "oracle linear (in-sample)": (design[pick] @ weights).to(face_c.dtype),
        "oracle linear (held out)": torch.einsum("fi,fik->fk", design[pick], held).to(face_c.dtype),
        f"oracle {knn}-NN (held out)": face_c[near].mean(1),
    }


def show_modes(result: dict) -> None:
    """Each face mode's eigenvalue, R² from the mouth c (and the blink), and each method's mean d² in it."""
    methods = ["approximation", "simplex", "gradient", "oracle linear (in-sample)"]
    blink = result["r2_from_blink"]
    print("\nper face mode: mean (ĉ − c)²/λ over the frames (these add up to the mean d²)")
    print(
        f"{'mode':>4s} {'λ':>8s} {'R² mouth':>9s}"
        + (f" {'R² blink':>9s}" if blink else "")
        + "".join(f" {m[:13]:>13s}" for m in methods)
    )
    for k, eig in enumerate(result["eigenvalues"]):
        row = f"{k:4d} {eig:8.3g} {result['r2_from_mouth'][k]:9.3f}" + (f" {blink[k]:9.3f}" if blink else "")
        print(row + "".join(f" {result['methods'][m]['d2_per_mode'][k]:13.3f}" for m in methods))


def show(result: dict) -> None:
    print(
        f"\n{result['name']}: {result['frames']} frames {result['size'][1]}x{result['size'][0]}, "
        f"face k={result['k_face']} ({result['face_pixels']} px), "
        f"mouth k={result['k_mouth']} ({result['mouth_pixels']} px)"
    )
    split = result["blink_frames"] is not None
    extra = f" {'d blink':>8s} {'d rest':>8s}" if split else ""
    print(f"{'method':31s} {'mean d':>8s} {'var d':>8s} {'mean d²':>9s} {'var d²':>9s} {'s/frame':>10s}{extra}")
    for method, row in result["methods"].items():
        extra = f" {row['d_mean_blink']:8.3f} {row['d_mean_rest']:8.3f}" if split else ""
        print(
            f"{method:31s} {row['d_mean']:8.3f} {row['d_var']:8.3f} {row['d2_mean']:9.3f} {row['d2_var']:9.3f} "
            f"{row['s_per_frame']:10.2e}{extra}"
        )
    if split:
        print(f"({result['blink_frames']} of the frames have a blink under way)")
    m = result["methods"]

    def lower(method: str) -> float:  # % by which the method's mean d is below the approximation's
        return 100 * (1 - m[method]["d_mean"] / m["approximation"]["d_mean"])

    print(
        f"approximation {m['approximation']['frames_per_s']:.0f} frames/s "
        f"({m['approximation (warps prebuilt)']['frames_per_s']:.0f} with the warps built once)"
    )
    print(
        f"mean d lower than the approximation's: gradient {lower('gradient'):+.1f} %; in-sample linear oracle "
        f"{lower('oracle linear (in-sample)'):+.1f} %, held-out linear {lower('oracle linear (held out)'):+.1f} %, "
        f"held-out k-NN {lower('oracle 20-NN (held out)'):+.1f} %"
    )
    print(
        "frame by frame, mean difference of d ± its standard error: "
        + "; ".join(f"{pair} {p['mean']:+.3f} ± {p['se']:.3f}" for pair, p in result["paired"].items())
    )
    best = max(lower(k) for k in m if k.startswith("oracle"))
    if best < 20:
        print(
            "-> 20 % below the approximation is out of reach here: "
            f"the best oracle from the mouth c is only {best:.1f} % below it"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--frames", type=int, default=100)
    parser.add_argument("--simplex-iter", type=int, default=1000)
    parser.add_argument("--gradient-iter", type=int, default=100)
    parser.add_argument("--no-real", action="store_true", help="skip the real clip")
    parser.add_argument("--no-synthetic", action="store_true", help="skip the synthetic speaker")
    parser.add_argument("--modes", action="store_true", help="also print each face mode's share of d² per method")
    args = parser.parse_args()
    torch.manual_seed(0)

    results = []
    if not args.no_synthetic:
        synthetic = make_corpus(seconds=args.seconds, size=args.size, speaker=0, seed=0)
        results.append(
            evaluate(
                f"synthetic speaker 0, {args.seconds:g} s",
                synthetic,
                args.frames,
                args.simplex_iter,
                args.gradient_iter,
            )
        )
        show(results[-1])
        if args.modes:
            show_modes(results[-1])
    if not args.no_real:
        real = Corpus.from_video(
            REAL / "video" / "WDA_KatieHill_000.mp4", REAL / "landmarks" / "WDA_KatieHill_000.dlib68.npy"
        )
        results.append(evaluate("WDA_KatieHill_000", real, args.frames, args.simplex_iter, args.gradient_iter))
        show(results[-1])
        if args.modes:
            show_modes(results[-1])
    print(
        "\npaper (own data, 3 min):",
        ", ".join(f"{k} mean {m} var {v}" for k, (m, v) in PAPER.items()),
        "(the paper does not say whether it reports d or d²)",
    )
    print(
        json.dumps(
            {
                "bench": "paper_table",
                "distance": "Mahalanobis d under the face's combined eigenvalues",
                "results": results,
            }
        )
    )


if __name__ == "__main__":
    main()
