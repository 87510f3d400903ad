"""Speed of the phone features (issue 17): real speech → phone classes at 50 Hz, target ≥ 10× real time.

Speech: the first ``--clips`` GRID s1 clips (``../shared/data/grid_s1``, 3 s each), each its
own utterance, as ``facetorch train`` analyses a corpus of clips. Timed (best of ``--repeat``):
:func:`facetorch.speech.phones.phone_features` over all clips, and the named peer measured in
the same run, the MFCC analysis (:class:`facetorch.speech.features.MFCC`) of the same clips.
Needs the phones extra.

    .venv/bin/python scripts/bench_phones.py [--clips 20] [--repeat 3]

The LAST printed line is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch
from _corpora import grid_videos, openmp_as_the_cli

from facetorch.io.audio import SAMPLE_RATE, load_audio
from facetorch.speech.features import MFCC
from facetorch.speech.phones import phone_features


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clips", type=int, default=20)
    p.add_argument("--repeat", type=int, default=3)
    args = p.parse_args()
    policy = openmp_as_the_cli()
    torch.set_num_threads(2)
    waves = [load_audio(f)[0] for f in grid_videos()[: args.clips]]
    seconds = sum(w.numel() for w in waves) / SAMPLE_RATE
    phone_features(waves[0])  # the decoder is made once per process (not timed)
    mfcc = MFCC()
    t_phones = best(lambda: [phone_features(w) for w in waves], args.repeat)
    t_mfcc = best(lambda: [mfcc(w) for w in waves], args.repeat)
    print(
        f"{len(waves)} clips, {seconds:.1f} s of speech; threads {torch.get_num_threads()}, OMP_WAIT_POLICY {policy}; "
        f"load average {os.getloadavg()[0]:.1f}"
    )
    print(f"phone features  {t_phones:7.3f} s   {seconds / t_phones:6.1f}x real time (target >= 10x)")
    ratio = t_phones / t_mfcc
    print(f"peer MFCC       {t_mfcc:7.3f} s   {seconds / t_mfcc:6.1f}x real time; phones / MFCC = {ratio:.1f}x")
    print(
        json.dumps(
            {
                "bench": "phones",
                "speech_s": round(seconds, 1),
                "phones_s": round(t_phones, 3),
                "mfcc_s": round(t_mfcc, 3),
                "realtime_phones": round(seconds / t_phones, 1),
                "realtime_mfcc": round(seconds / t_mfcc, 1),
                "load_average": round(os.getloadavg()[0], 1),
                "omp_wait_policy": policy,
            }
        )
    )


if __name__ == "__main__":
    main()
