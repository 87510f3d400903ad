"""Determinism: the same corpus and seed, trained and animated twice, give byte-identical files; across
what differs between machines (torch threads, the SIMD kernels torch dispatches to), how far apart.

Each run is ``facetorch train`` then ``facetorch animate --params`` in a fresh process, under one
environment: threads (OMP_NUM_THREADS / MKL_NUM_THREADS) and ATEN_CPU_CAPABILITY. The first
environment runs twice; every other is compared with the first: byte-identical model and params,
or the largest difference of the model's buffers (relative to each buffer's largest magnitude),
of the face landmarks (px) and of the mouth parameters.

    .venv/bin/python scripts/determinism.py [--seconds 4] [--size 64] [--states 8]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from facetorch.io.audio import SAMPLE_RATE, save_wav
from facetorch.io.corpus import save_corpus
from facetorch.model import TalkingHead
from facetorch.synthetic import make_corpus

ENVIRONMENTS = {
    "2 threads, avx2": {"OMP_NUM_THREADS": "2", "MKL_NUM_THREADS": "2", "ATEN_CPU_CAPABILITY": "avx2"},
    "1 thread, avx2": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "ATEN_CPU_CAPABILITY": "avx2"},
    "2 threads, default": {"OMP_NUM_THREADS": "2", "MKL_NUM_THREADS": "2", "ATEN_CPU_CAPABILITY": "default"},
    "1 thread, default": {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "ATEN_CPU_CAPABILITY": "default"},
}


def run(root: Path, name: str, env: dict[str, str], states: int) -> tuple[Path, Path]:
    out = root / name.replace(" ", "_").replace(",", "")
    out.mkdir()
    full = dict(os.environ, TQDM_DISABLE="1", **env)
    cli = [sys.executable, "-m", "facetorch.cli"]
    model, params = out / "model.pt", out / "anim.npz"
    for args in (
        ["train", str(root / "corpus"), "-o", str(model), "--states", str(states), "--seed", "0"],
        ["animate", str(model), str(root / "speech.wav"), "-o", str(out / "anim.mp4"), "--params", str(params)],
    ):
        subprocess.run([*cli, *args], env=full, check=True, capture_output=True)
    return model, params


def compare(a: tuple[Path, Path], b: tuple[Path, Path]) -> str:
    if a[0].read_bytes() == b[0].read_bytes() and a[1].read_bytes() == b[1].read_bytes():
        return "model and params byte-identical"
    x, y = TalkingHead.load(a[0]).state_dict(), TalkingHead.load(b[0]).state_dict()
    if any(x[k].shape != y[k].shape for k in x):
        return "models of different shapes (another number of components)"
    floats = [k for k in x if x[k].is_floating_point() and x[k].numel()]
    differ = [k for k in floats if not torch.equal(x[k], y[k])]
    scale = {
        k: float((x[k].double() - y[k].double()).abs().max() / x[k].double().abs().max().clamp_min(1e-30))
        for k in differ
    }
    worst = max(scale, key=scale.get) if scale else None
    rel = scale[worst] if worst else 0.0
    p, q = np.load(a[1]), np.load(b[1])
    face = float(np.abs(p["face_landmarks"] - q["face_landmarks"]).max())
    mouth = float(np.abs(p["mouth_c"] - q["mouth_c"]).max() / np.abs(p["mouth_c"]).max())
    return (
        f"{len(differ)} of {len(floats)} model buffers differ, by up to {rel:.1e} of their scale ({worst}); "
        f"face landmarks by up to {face:.2e} px, mouth c by {mouth:.1e} of its scale"
    )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=4.0, help="training corpus length (default 4)")
    p.add_argument("--size", type=int, default=64, help="frame size (default 64)")
    p.add_argument("--states", type=int, default=8, help="dual-HMM states (default 8)")
    args = p.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="facetorch-determinism-") as tmp:
        root = Path(tmp)
        save_corpus(make_corpus(seconds=args.seconds, size=args.size, speaker=0, seed=1), root / "corpus")
        save_wav(root / "speech.wav", make_corpus(seconds=2.0, size=args.size, speaker=0, seed=2).audio, SAMPLE_RATE)
        names = list(ENVIRONMENTS)
        first = run(root, names[0], ENVIRONMENTS[names[0]], args.states)
        again = run(root, names[0] + " again", ENVIRONMENTS[names[0]], args.states)
        print(f"{names[0]} twice: {compare(first, again)}", flush=True)
        for name in names[1:]:
            print(
                f"{name} vs {names[0]}: {compare(first, run(root, name, ENVIRONMENTS[name], args.states))}", flush=True
            )
    return 0


if __name__ == "__main__":
    torch.set_num_threads(1)
    sys.exit(main())
