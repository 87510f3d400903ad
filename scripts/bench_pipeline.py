"""End-to-end speed and memory of ``facetorch animate`` (issue 7): audio file → mp4 + npz at 256 × 256.

Target: 3 minutes of audio with the parent approximation, end to end (model and audio
loading, mouth animation, face fitting, rendering, H.264 + AAC encoding), at least 20×
faster than real time on 2 cores; peak memory printed; a longer audio (``--long-seconds``,
3600 for the hour) shows whether memory stays bounded.

The model is trained once on a synthetic corpus at 256 px (cached under /tmp, not timed).
The driving audio is held-out speech of the same speaker, tiled to the length wanted.
Each measurement runs :func:`facetorch.pipeline.animate_file` in a fresh process, so its
peak resident memory (``ru_maxrss``) is its own. The named peer measured in the same run is
the encoder alone: ``write_video`` of as many pre-rendered 256 × 256 frames with the same
audio (the floor any renderer feeding libx264 has).

    .venv/bin/python scripts/bench_pipeline.py [--seconds 180] [--long-seconds 720] [--threads 2]

The LAST printed line is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

CACHE = Path(os.environ.get("FACETORCH_CACHE", "/tmp/facetorch-corpora"))
SIZE = 256


def _model(train_seconds: float) -> Path:
    from facetorch.errors import ModelFileError
    from facetorch.model import TalkingHead
    from facetorch.synthetic import make_corpus

    path = CACHE / f"bench-pipeline-{train_seconds:g}s-{SIZE}px.pt"
    try:
        TalkingHead.load(path)
    except ModelFileError:
        CACHE.mkdir(parents=True, exist_ok=True)
        TalkingHead.fit(make_corpus(seconds=train_seconds, size=SIZE, speaker=0, seed=1), states=16, seed=0).save(path)
    return path


def _audio(seconds: float, folder: Path) -> Path:
    from facetorch.audio import SAMPLE_RATE, save_wav
    from facetorch.synthetic import make_corpus

    voice = make_corpus(seconds=20.0, size=32, speaker=0, seed=2).audio  # held-out speech (the voice does not depend on size)
    n = int(seconds * SAMPLE_RATE)
    path = folder / f"speech-{seconds:g}s.wav"
    save_wav(path, voice.repeat(n // voice.numel() + 1)[:n], SAMPLE_RATE)
    return path


def _child(model: str, audio: str, out: str, threads: int) -> None:
    torch.set_num_threads(threads)
    from facetorch.pipeline import animate_file

    summary = animate_file(model, audio, out, Path(out).with_suffix(".npz"))
    summary["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(summary))


def _encoder_child(audio: str, out: str, frames: int, threads: int) -> None:
    torch.set_num_threads(threads)
    from facetorch.audio import load_audio
    from facetorch.video import write_video

    wave, _ = load_audio(audio)
    g = torch.Generator().manual_seed(0)
    still = (torch.rand(1, SIZE, SIZE, 3, generator=g) * 255).to(torch.uint8)
    chunk = still.expand(64, -1, -1, -1).clone()
    shifts = lambda: (torch.roll(chunk, s, 2)[: min(64, frames - s * 64)] for s in range(0, (frames + 63) // 64))  # noqa: E731
    start = time.perf_counter()
    write_video(out, shifts(), wave, fps=25.0)
    print(json.dumps({"seconds": time.perf_counter() - start, "frames": frames,
                      "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))


def _run(*args: str) -> dict:
    done = subprocess.run([sys.executable, __file__, *args], check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=180.0, help="audio of the main measurement")
    p.add_argument("--long-seconds", type=float, default=720.0, help="audio of the memory check (3600: the hour); 0 skips it")
    p.add_argument("--train-seconds", type=float, default=30.0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--child", nargs=3, metavar=("MODEL", "AUDIO", "OUT"), help=argparse.SUPPRESS)
    p.add_argument("--encoder-child", nargs=3, metavar=("AUDIO", "OUT", "FRAMES"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        return _child(*args.child, args.threads)
    if args.encoder_child:
        audio, out, frames = args.encoder_child
        return _encoder_child(audio, out, int(frames), args.threads)

    model = _model(args.train_seconds)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        runs = {}
        for seconds in [args.seconds] + ([args.long_seconds] if args.long_seconds > 0 else []):
            audio = _audio(seconds, folder)
            ours = _run("--child", str(model), str(audio), str(folder / "out.mp4"), "--threads", str(args.threads))
            encoder = _run("--encoder-child", str(audio), str(folder / "enc.mp4"), str(ours["frames"]), "--threads", str(args.threads))
            runs[seconds] = (ours, encoder)
    cpu = os.cpu_count()
    print(f"model: {model.name}; {SIZE}x{SIZE}, parent approximation, dp trellis; {args.threads} torch threads, {cpu} cores; "
          f"load average {os.getloadavg()[0]:.1f}")
    for seconds, (ours, encoder) in runs.items():
        print(f"{seconds:6.0f} s of audio: animate_file {ours['seconds']:7.1f} s = {ours['realtime_factor']:6.1f}x real time "
              f"(target >= 20x: {'met' if ours['realtime_factor'] >= 20 else 'NOT met'}), peak RSS {ours['peak_rss_mb']:.0f} MB; "
              f"peer encoder alone {encoder['seconds']:.1f} s ({seconds / encoder['seconds']:.1f}x real time), "
              f"ours / encoder = {ours['seconds'] / encoder['seconds']:.2f}")
    main_run, encoder = runs[args.seconds]
    figures = {"bench": "pipeline", "size": SIZE, "threads": args.threads, "audio_s": args.seconds,
               "seconds": round(main_run["seconds"], 2), "realtime_factor": round(main_run["realtime_factor"], 2),
               "peak_rss_mb": round(main_run["peak_rss_mb"]), "encoder_s": round(encoder["seconds"], 2),
               "ours_vs_encoder": round(main_run["seconds"] / encoder["seconds"], 2), "target_realtime": 20.0,
               "load_average": round(os.getloadavg()[0], 1)}
    if args.long_seconds > 0:
        long_run = runs[args.long_seconds][0]
        figures.update({"long_audio_s": args.long_seconds, "long_realtime_factor": round(long_run["realtime_factor"], 2),
                        "long_peak_rss_mb": round(long_run["peak_rss_mb"])})
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
