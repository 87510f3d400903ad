"""Benchmark the synthetic talking head: a 60 s corpus at 256 and 128 px against the 30 s target.

Usage::

    .venv/bin/python scripts/bench_synth.py [--seconds 60] [--repeats 1] [--threads N]

Prints one line per size and, last, one JSON object with the figures: wall time of
``make_corpus`` (best of ``--repeats``), of its voice alone, frames per second, and the
ratio of the 30 s target to the time (> 1 means faster than the target), and the CPU
time of the process (with one thread, the wall time it would take on an idle core). The machine's
load average is included because the renderer shares its cores with whatever else runs:
on an oversubscribed machine torch's intra-op threads wait for each other at every
operation, and ``--threads 1`` is then much faster than the default.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from functools import partial

import torch

from facetorch.io.corpus import SAMPLE_RATE
from facetorch.synthetic import make_corpus, make_speaker
from facetorch.synthetic.phones import sample_script
from facetorch.synthetic.voice import synthesize

TARGET_S = 30.0
"""Issue 2: a 60 s, 256 px corpus in under 30 s on 2 cores."""


def best_of(repeats: int, fn) -> tuple[float, float]:
    """Best wall time and the process CPU time of that run, in seconds."""
    runs = []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        runs.append((time.perf_counter() - t0, time.process_time() - c0))
    return min(runs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (default: torch's choice)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    frames = round(args.seconds * 25)
    scale = 60.0 / args.seconds  # report as if 60 s

    make_corpus(seconds=1.0, size=64)  # warm-up
    voice_s, _ = best_of(
        args.repeats,
        lambda: synthesize(
            sample_script(args.seconds, 0), make_speaker(0), 0, round(args.seconds * SAMPLE_RATE), SAMPLE_RATE
        ),
    )
    out = {
        "bench": "synth",
        "seconds": args.seconds,
        "threads": torch.get_num_threads(),
        "load_avg_1min": os.getloadavg()[0],
        "voice_s": round(voice_s, 3),
    }
    for size in (256, 128):
        t, cpu = best_of(args.repeats, partial(make_corpus, seconds=args.seconds, size=size, speaker=0, seed=0))
        out[f"ours_s_{size}"] = round(t, 3)
        out[f"cpu_s_{size}"] = round(cpu, 3)
        out[f"frames_per_s_{size}"] = round(frames / t, 1)
        out[f"target_ratio_{size}"] = round(TARGET_S / (t * scale), 2)
        print(
            f"{args.seconds:g} s at {size} px: {t:.2f} s, {frames / t:.0f} frames/s, "
            f"target/time {TARGET_S / (t * scale):.2f}"
        )
    print(json.dumps(out))


if __name__ == "__main__":
    main()
