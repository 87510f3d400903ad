"""Benchmark: fitting the face + mouth hierarchy on a 3-minute 256 px synthetic corpus.

Target: ``Hierarchy.fit`` on 4500 frames (3 min at 25 fps) of 256 × 256 video in
under 60 s on 2 cores. The corpus is generated once in a child process and cached
(``--cache``), so the peak memory reported (``resource.getrusage``, this process)
is that of loading the corpus and fitting, not of rendering it.

Also measured, on the face node's luminance texture matrix (T frames × P pixels,
both large): our ``PCA.fit`` (``method="auto"``: the randomised range finder at
this size) against the exact ``torch.linalg.svd`` of the centred data and the
Gram-matrix route (``eigh`` of the T × T Gram matrix), with the agreement of the
components and eigenvalues. CPU time and the load average are printed too: on a
shared machine wall time alone says little.

Usage::

    python scripts/bench_fit.py [--seconds 180] [--size 256] [--cache /tmp/facetorch_bench_corpus.pt]

The last line printed is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import resource
import time
from pathlib import Path

import torch

from facetorch.appearance.hierarchy import Hierarchy
from facetorch.core.pca import PCA
from facetorch.io.corpus import Corpus


def _generate(seconds: float, size: int, path: str) -> None:
    from facetorch.synthetic import make_corpus

    corpus = make_corpus(seconds=seconds, size=size, speaker=0, seed=0)
    torch.save({"frames": corpus.frames, "landmarks": corpus.landmarks, "valid": corpus.valid, "fps": corpus.fps}, path)


def _corpus(seconds: float, size: int, cache: Path) -> Corpus:
    if not cache.exists():
        child = multiprocessing.get_context("spawn").Process(target=_generate, args=(seconds, size, str(cache)))
        child.start()
        child.join()
        if child.exitcode != 0:
            raise SystemExit(f"corpus generation failed (exit code {child.exitcode})")
    data = torch.load(cache, weights_only=True)
    frames = data["frames"]
    expected = (round(seconds * 25), size, size, 3)
    if tuple(frames.shape) != expected:
        raise SystemExit(
            f"{cache} holds frames {tuple(frames.shape)}, expected {expected}; delete it or pass another --cache"
        )
    return Corpus(frames, data["fps"], torch.zeros(1), data["landmarks"], data["valid"])


def _subspace_gap(a: torch.Tensor, b: torch.Tensor) -> float:
    """Sine of the largest principal angle between two row spaces (orthonormal rows)."""
    return float(torch.linalg.matrix_norm(a.double().T @ a.double() - b.double().T @ b.double(), ord=2))


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=180.0)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--cache", type=Path, default=Path("/tmp/facetorch_bench_corpus.pt"))
    parser.add_argument("--no-peers", action="store_true", help="skip the exact-SVD and Gram comparisons")
    args = parser.parse_args()

    corpus = _corpus(args.seconds, args.size, args.cache)
    loaded_mb = _peak_mb()
    print(
        f"corpus: {corpus.n_frames} frames of {corpus.size[1]}x{corpus.size[0]}, "
        f"threads={torch.get_num_threads()}, cpus={os.cpu_count()}"
    )

    start, cpu = time.perf_counter(), time.process_time()
    model = Hierarchy.fit(corpus)
    fit_s, fit_cpu_s = time.perf_counter() - start, time.process_time() - cpu
    fit_mb = _peak_mb()
    print(
        f"Hierarchy.fit: {fit_s:.1f} s wall, {fit_cpu_s:.1f} s CPU, load average {os.getloadavg()[0]:.1f}, "
        f"peak RSS {fit_mb:.0f} MB (after loading the corpus: {loaded_mb:.0f} MB)"
    )
    figures: dict[str, object] = {
        "bench": "fit",
        "frames": corpus.n_frames,
        "size": args.size,
        "fit_s": round(fit_s, 2),
        "fit_cpu_s": round(fit_cpu_s, 2),
    }
    for node in model.nodes():
        sizes = {
            "pixels": node.frame.n_pixels,
            "shape": node.appearance.shape.n_components,
            "lum": node.appearance.texture.n_components,
            "c": node.appearance.n_components,
            "hue": node.colour.hue.n_components,
            "sat": node.colour.sat.n_components,
            "kept_lum": round(float(node.appearance.texture.explained_variance_ratio.sum()), 3),
            "kept_hue": round(float(node.colour.hue.explained_variance_ratio.sum()), 3),
            "kept_sat": round(float(node.colour.sat.explained_variance_ratio.sum()), 3),
        }
        print(f"  {node.name}: " + ", ".join(f"{k} {v}" for k, v in sizes.items()))
        figures[node.name] = sizes
    figures["peak_rss_mb"] = round(fit_mb)
    figures["target_s"] = 60.0
    figures["within_target"] = fit_s < 60.0
    figures["load_average"] = round(os.getloadavg()[0], 1)

    if not args.no_peers:
        face = model.root
        lum = torch.cat(
            [
                face.extract(corpus.frames[i : i + 500], corpus.landmarks[i : i + 500])["lum"]
                for i in range(0, corpus.n_frames, 500)
            ]
        )
        k = face.appearance.texture.n_components
        start = time.perf_counter()
        ours = PCA.fit(lum, variance=0.98)
        ours_s = time.perf_counter() - start
        x = lum - lum.mean(0)
        start = time.perf_counter()
        _, s, vh = torch.linalg.svd(x, full_matrices=False)
        svd_s = time.perf_counter() - start
        start = time.perf_counter()
        evals, evecs = torch.linalg.eigh(x.double() @ x.double().T)
        gram_components = (evecs[:, -k:].T @ x.double()) / evals[-k:].sqrt()[:, None]
        gram_s = time.perf_counter() - start
        gap_svd = _subspace_gap(ours.components, vh[:k])
        gap_gram = _subspace_gap(ours.components, gram_components)
        eig_err = float(((ours.eigenvalues - s[:k] ** 2 / (len(x) - 1)).abs() / (s[:k] ** 2 / (len(x) - 1))).max())
        print(
            f"face luminance PCA ({tuple(lum.shape)}, {k} components): ours {ours_s:.2f} s, "
            f"exact SVD {svd_s:.2f} s ({svd_s / ours_s:.1f}x), Gram eigh {gram_s:.2f} s ({gram_s / ours_s:.1f}x); "
            f"subspace gap vs SVD {gap_svd:.1e}, vs Gram {gap_gram:.1e}, eigenvalue rel. error {eig_err:.1e}"
        )
        figures.update(
            pca_ours_s=round(ours_s, 3),
            pca_svd_s=round(svd_s, 3),
            pca_gram_s=round(gram_s, 3),
            speedup_vs_svd=round(svd_s / ours_s, 2),
            speedup_vs_gram=round(gram_s / ours_s, 2),
            subspace_gap_vs_svd=gap_svd,
            eigenvalue_rel_error=eig_err,
        )
        figures["peak_rss_mb"] = round(_peak_mb())
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
