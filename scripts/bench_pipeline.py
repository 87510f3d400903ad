"""End-to-end speed and memory of ``facetorch animate`` (issues 7, 16): audio file → mp4 + npz.

Target: 3 minutes of audio with the parent approximation, end to end (model and audio
loading, mouth animation, face fitting, rendering, H.264 + AAC encoding), at least 20×
faster than real time on 2 cores (≤ 9 s); peak memory printed; a longer audio
(``--long-seconds 3600``: the hour) shows whether memory stays bounded.

The model is trained once on a synthetic corpus at 256 px (``--size``; cached under /tmp,
not timed), or is a trained model file (``--model``, e.g. one of a real 512 px speaker). The
driving audio is held-out speech of the same speaker, tiled to the length wanted, or a file
(``--audio``). ``--parent gradient`` times the gradient fit of the face instead of the
approximation (issue 16's target for it: at least real time at 512 px; the approximation's
at least 20×).
Every measurement runs in a fresh process, so its peak resident memory (``VmHWM``) is
its own:

* the **breakdown**: each stage of the job timed on its own (wall and CPU seconds, the
  rendering also per frame on one thread; over the plates the face is fitted into each plate's
  own face, as the job does); the video stages (RGB → yuv420p by swscale,
  H.264, AAC and muxing) on 256 of the rendered frames cycled to the full length;
* **ours**: :func:`facetorch.pipeline.animate_file`, the whole job;
* the named peer: the encoder alone, ``write_video`` of as many pre-rendered frames with
  the same audio (the floor any renderer feeding libx264 has);
* the **floor** a frame (with the breakdown, for the approximation): the encoding of the
  rendered frames, the two steps this renderer cannot do without (the face's texture from its
  parameters, and bilinear samples of it at as many positions as the face's reference frame
  has pixels, each bare on one thread), and the fixed stages (model load, plate decoding: once
  per process, as a batch pays them) spread over the audio, against the CPU a frame the target allows.

Other processes on the machine inflate wall times (and two-thread runs most): the load
average is printed with the figures.

    .venv/bin/python scripts/bench_pipeline.py [--seconds 180] [--long-seconds 3600] [--threads 2]
        [--trellis dp|paper] [--background still|video] [--size 256] [--parent approximation|gradient]
        [--model M.pt] [--audio A.wav]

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
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _corpora import CACHE, openmp_as_the_cli

SIZE = 256
"""Frame size of the synthetic model (``--size``)."""
SAMPLE = 256
"""Rendered frames the video stages are timed on, cycled to the full length."""


def _model(train_seconds: float, size: int) -> Path:
    from facetorch.errors import ModelFileError
    from facetorch.model import FORMAT_VERSION, TalkingHead
    from facetorch.synthetic import VERSION, make_corpus

    path = CACHE / f"bench-pipeline-{train_seconds:g}s-{size}px-v{VERSION}-model{FORMAT_VERSION}.pt"
    try:
        TalkingHead.load(path)
    except ModelFileError:
        CACHE.mkdir(parents=True, exist_ok=True)
        TalkingHead.fit(make_corpus(seconds=train_seconds, size=size, speaker=0, seed=1), states=16, seed=0).save(path)
    return path


def _audio(seconds: float, folder: Path) -> Path:
    from facetorch.io.audio import SAMPLE_RATE, save_wav
    from facetorch.synthetic import make_corpus

    voice = make_corpus(
        seconds=20.0, size=32, speaker=0, seed=2
    ).audio  # held-out speech (the voice does not depend on size)
    n = int(seconds * SAMPLE_RATE)
    path = folder / f"speech-{seconds:g}s.wav"
    save_wav(path, voice.repeat(n // voice.numel() + 1)[:n], SAMPLE_RATE)
    return path


def _peak_rss_mb() -> float:
    """This process's peak resident memory since it started its program, MB.

    Linux's ``ru_maxrss`` survives ``exec``: a child started by a large parent (this script,
    after writing an hour of audio) would report the parent's peak. ``VmHWM`` is the peak of
    the child's own address space.
    """
    try:
        with open("/proc/self/status") as status:
            return next(int(line.split()[1]) for line in status if line.startswith("VmHWM:")) / 1024
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _timed(stages: dict[str, dict[str, float]], name: str, fn: Callable[[], Any]) -> Any:
    wall, cpu = time.perf_counter(), time.process_time()
    result = fn()
    stages[name] = {
        "wall_s": time.perf_counter() - wall,
        "cpu_s": time.process_time() - cpu,
        "peak_rss_mb": _peak_rss_mb(),
    }
    return result


def _breakdown_child(
    model: str, audio: str, folder: str, threads: int, trellis: str, background: str | None, parent: str
) -> None:
    """Each stage of animate_file on its own, in the order the job runs them."""
    torch.set_num_threads(threads)
    import av
    import numpy as np

    from facetorch.animation.parent import ParentFit, fit_parent
    from facetorch.io.audio import SAMPLE_RATE, load_audio
    from facetorch.model import TalkingHead
    from facetorch.pipeline import animate, background_for, render_animation

    stages: dict[str, dict[str, float]] = {}
    with torch.no_grad():
        head = _timed(stages, "model load", lambda: TalkingHead.load(model))
        wave, _ = _timed(stages, "audio load", lambda: load_audio(audio))
        n_frames = round(wave.numel() / SAMPLE_RATE * head.fps)
        b_s = _timed(stages, "speech features", lambda: head.speech_parameters(wave))
        _timed(stages, "state decoding", lambda: head.dual.viterbi(head.aligned(b_s)))
        mouth = _timed(stages, "decoding + trellis dp + smoothing", lambda: head.animate_speech(b_s, n_frames, "dp"))
        _timed(stages, "decoding + trellis paper + smoothing", lambda: head.animate_speech(b_s, n_frames, "paper"))
        drive = (mouth.mouth_c, mouth.mouth_hue, mouth.mouth_sat)
        base = None
        if background_for(head, background) == "video":  # the job fits the face into each plate's own
            _timed(stages, "plates decoded", lambda: head.plates.frames)
            faces = _timed(
                stages, "plate faces (from the file, or encoded)", lambda: head.plates.faces(head.hierarchy.root)
            )
            base = ParentFit(*(x[head.plates.sequence(mouth.mouth_c.shape[0])] for x in faces))
        for method in dict.fromkeys(("approximation", parent)):
            _timed(
                stages, f"parent {method}", lambda method=method: fit_parent(method, head.hierarchy, *drive, base=base)
            )
        # the renderer's work does not depend on the face fit
        anim = animate(head, wave, trellis=trellis, background=background)
        sample: list[torch.Tensor] = []

        def render_all(workers: int) -> None:
            for chunk in render_animation(head, anim, workers=workers):
                if sum(map(len, sample)) < SAMPLE:
                    sample.append(chunk)

        torch.set_num_threads(1)
        _timed(stages, "render, 1 thread", lambda: render_all(1))
        torch.set_num_threads(threads)
        _timed(stages, f"render, {threads} worker threads", lambda: render_all(threads))
        positions = _floor_stages(stages, head, anim)
    frames = torch.cat(sample)[:SAMPLE].numpy()
    cycle = [frames[i % len(frames)] for i in range(n_frames)]
    _timed(
        stages,
        "RGB -> yuv420p (swscale)",
        lambda: [av.VideoFrame.from_ndarray(f, format="rgb24").reformat(format="yuv420p") for f in cycle[:SAMPLE]],
    )
    for key in ("wall_s", "cpu_s"):
        stages["RGB -> yuv420p (swscale)"][key] *= n_frames / SAMPLE
    yuv = [av.VideoFrame.from_ndarray(f, format="rgb24").reformat(format="yuv420p") for f in frames]

    def h264() -> None:
        with av.open(str(Path(folder) / "video-only.mp4"), "w") as out:
            stream = out.add_stream("libx264", rate=25)
            stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
            stream.options = {"crf": "18", "preset": "ultrafast", "threads": "1"}  # as animate_file
            for i in range(n_frames):
                frame = yuv[i % len(yuv)]
                frame.pts = i
                out.mux(stream.encode(frame))
            out.mux(stream.encode(None))

    def aac() -> None:
        sound = wave.numpy()[None]
        with av.open(str(Path(folder) / "audio-only.mp4"), "w") as out:
            track = out.add_stream("aac", rate=SAMPLE_RATE)
            track.layout = "mono"
            track.options = {"aac_coder": "fast"}
            step = SAMPLE_RATE // 25 * 32
            for start in range(0, sound.shape[1], step):
                frame = av.AudioFrame.from_ndarray(
                    np.ascontiguousarray(sound[:, start : start + step]), format="flt", layout="mono"
                )
                frame.sample_rate, frame.pts = SAMPLE_RATE, start
                out.mux(track.encode(frame))
            out.mux(track.encode(None))

    _timed(stages, "H.264 encode + mux (yuv420p in)", h264)
    _timed(stages, "AAC encode + mux", aac)
    print(json.dumps({"frames": n_frames, "stages": stages, "positions": positions, "peak_rss_mb": _peak_rss_mb()}))


def _floor_stages(stages: dict[str, dict[str, float]], head: Any, anim: Any) -> int:
    """The two steps this renderer takes per frame besides encoding, each bare, on one thread.

    The face's texture from its parameters (the model's basis products and colour conversion,
    as the library computes them), and bilinear samples of a colour + alpha texture at as many
    positions as the face's reference frame has pixels, read in order (precomputed positions:
    no scan conversion, no blend). Returns that number of positions.
    """
    from facetorch.core.threads import one_thread

    node, chunk = head.hierarchy.root, 32
    frames = anim.n_frames
    height, width = node.frame.size
    pixels = node.frame.pixels
    xy = torch.stack([pixels % width, pixels // width], 1).float()
    grid = (xy * torch.tensor([2 / (width - 1), 2 / (height - 1)]) - 1).expand(chunk, 1, -1, -1)
    texture = torch.rand(chunk, 4, height, width, generator=torch.Generator().manual_seed(0))

    def synthesis() -> None:
        for i in range(0, frames, chunk):  # each result let go, as the render does
            node.synthesize_pixels(*(x[i : i + chunk] for x in anim.face))

    def sampling() -> None:
        for i in range(0, frames, chunk):
            torch.nn.functional.grid_sample(texture[: frames - i], grid[: frames - i], align_corners=True)

    with one_thread():
        _timed(stages, "floor: texture synthesis alone", synthesis)
        _timed(stages, "floor: bilinear sampling alone", sampling)
    return pixels.numel()


def _child(model: str, audio: str, out: str, threads: int, trellis: str, background: str | None, parent: str) -> None:
    torch.set_num_threads(threads)
    from facetorch.pipeline import animate_file

    cpu = time.process_time()
    summary = animate_file(
        model, audio, out, Path(out).with_suffix(".npz"), trellis=trellis, background=background, parent=parent
    )
    summary["cpu_s"] = time.process_time() - cpu
    summary["peak_rss_mb"] = _peak_rss_mb()
    with np.load(Path(out).with_suffix(".npz")) as arrays:
        summary["kept_kb_per_frame"] = sum(arrays[k].nbytes for k in arrays.files) / 1024 / summary["frames"]
    print(json.dumps(summary))


def _encoder_child(audio: str, out: str, frames: int, threads: int, size: int) -> None:
    torch.set_num_threads(threads)
    from facetorch.io.audio import load_audio
    from facetorch.io.video import write_video

    wave, _ = load_audio(audio)
    g = torch.Generator().manual_seed(0)
    still = (torch.rand(1, size, size, 3, generator=g) * 255).to(torch.uint8)
    chunk = still.expand(64, -1, -1, -1).clone()

    def shifts():
        return (torch.roll(chunk, s, 2)[: min(64, frames - s * 64)] for s in range(0, (frames + 63) // 64))

    start, cpu = time.perf_counter(), time.process_time()
    write_video(out, shifts(), wave, fps=25.0, preset="ultrafast", threads=1)  # animate_file's settings
    print(
        json.dumps(
            {
                "seconds": time.perf_counter() - start,
                "cpu_s": time.process_time() - cpu,
                "frames": frames,
                "peak_rss_mb": _peak_rss_mb(),
            }
        )
    )


def _floor(
    stages: dict[str, dict[str, float]], frames: int, seconds: float, goal: float, threads: int
) -> dict[str, float]:
    """CPU ms a frame: what the job cannot do without, against what ``goal``× real time on ``threads`` cores allows."""

    def cpu(prefix: str) -> float:
        return sum(t["cpu_s"] for name, t in stages.items() if name.startswith(prefix)) * 1000 / frames

    parts = {
        "encoder_ms": cpu("RGB") + cpu("H.264") + cpu("AAC"),  # on the rendered frames
        "synthesis_ms": cpu("floor: texture"),
        "sampling_ms": cpu("floor: bilinear"),
        "fixed_ms": cpu("model load") + cpu("plates decoded"),
    }
    budget = threads * seconds * 1000 / (goal * frames)
    return {**parts, "floor_ms": sum(parts.values()), "budget_ms": budget, "render_ms": cpu("render, 1 thread")}


def _run(*args: str) -> dict:
    done = subprocess.run([sys.executable, __file__, *args], check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    policy = openmp_as_the_cli()  # as `facetorch animate` runs (children inherit it)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=180.0, help="audio of the main measurement")
    p.add_argument(
        "--long-seconds", type=float, default=0.0, help="audio of the memory check (3600: the hour); 0 skips it"
    )
    p.add_argument("--train-seconds", type=float, default=30.0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--trellis", choices=["dp", "paper"], default="dp", help="trellis of the end-to-end runs")
    p.add_argument(
        "--background",
        choices=["still", "video"],
        default=None,
        help="background of the end-to-end runs (default: the model's)",
    )
    p.add_argument("--no-breakdown", action="store_true", help="only the end-to-end runs")
    p.add_argument("--size", type=int, default=SIZE, help="frame size of the synthetic model (default 256)")
    p.add_argument("--parent", choices=["approximation", "gradient"], default="approximation", help="face fit")
    p.add_argument("--model", type=Path, help="a trained model file instead of the synthetic one")
    p.add_argument("--audio", type=Path, help="an audio file instead of the synthetic speech (--seconds ignored)")
    p.add_argument("--child", nargs=3, metavar=("MODEL", "AUDIO", "OUT"), help=argparse.SUPPRESS)
    p.add_argument("--breakdown-child", nargs=3, metavar=("MODEL", "AUDIO", "FOLDER"), help=argparse.SUPPRESS)
    p.add_argument("--encoder-child", nargs=3, metavar=("AUDIO", "OUT", "FRAMES"), help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        return _child(*args.child, args.threads, args.trellis, args.background, args.parent)
    if args.breakdown_child:
        return _breakdown_child(*args.breakdown_child, args.threads, args.trellis, args.background, args.parent)
    if args.encoder_child:
        audio, out, frames = args.encoder_child
        return _encoder_child(audio, out, int(frames), args.threads, args.size)

    size = args.size
    if args.model:  # its own frame size
        from facetorch.model import TalkingHead

        size = TalkingHead.load(args.model).size[0]
    model = args.model or _model(args.train_seconds, size)
    threads = ["--threads", str(args.threads), "--trellis", args.trellis, "--parent", args.parent, "--size", str(size)]
    threads += ["--background", args.background] if args.background else []
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        audio = args.audio or _audio(args.seconds, folder)
        breakdown = (
            None if args.no_breakdown else _run("--breakdown-child", str(model), str(audio), str(folder), *threads)
        )
        ours = _run("--child", str(model), str(audio), str(folder / "out.mp4"), *threads)
        encoder = _run("--encoder-child", str(audio), str(folder / "enc.mp4"), str(ours["frames"]), *threads)
        long_run = None
        if args.long_seconds > 0:
            long_run = _run(
                "--child", str(model), str(_audio(args.long_seconds, folder)), str(folder / "long.mp4"), *threads
            )
    load_after = os.getloadavg()[0]

    frames = ours["frames"]
    seconds = ours["realtime_factor"] * ours["seconds"]  # of audio
    goal = 20.0 if args.parent == "approximation" else 1.0
    print(
        f"model: {model.name}; {size}x{size}, parent {args.parent}, {args.trellis} trellis; "
        f"{args.threads} torch threads, {os.cpu_count()} cores, OMP_WAIT_POLICY={policy}; "
        f"load average {load_before:.1f} before, {load_after:.1f} after"
    )
    if breakdown is not None:
        print(f"breakdown, each stage on its own ({frames} frames, {seconds:g} s of audio):")
        for name, t in breakdown["stages"].items():
            per_frame = (
                f"  {t['cpu_s'] / frames * 1000:5.2f} ms CPU/frame"
                if name.startswith(("render", "RGB", "H.264", "floor"))
                else ""
            )
            print(
                f"  {name:40s} {t['wall_s']:7.2f} s wall {t['cpu_s']:7.2f} s CPU  "
                f"peak RSS so far {t['peak_rss_mb']:5.0f} MB{per_frame}"
            )
    print(
        f"{seconds:6.0f} s of audio: animate_file {ours['seconds']:6.2f} s wall ({ours['cpu_s']:.1f} s CPU) = "
        f"{ours['realtime_factor']:5.1f}x real time (target >= {goal:g}x, <= {seconds / goal:.1f} s: "
        f"{'met' if ours['realtime_factor'] >= goal else 'NOT met'}), peak RSS {ours['peak_rss_mb']:.0f} MB"
    )
    print(
        f"peer, encoder alone on {frames} frames + AAC (x264 ultrafast, 1 thread, as animate_file): "
        f"{encoder['seconds']:.2f} s, {encoder['cpu_s'] / frames * 1000:.2f} ms CPU a frame "
        f"({seconds / encoder['seconds']:.1f}x real time); "
        f"ours / encoder = {ours['seconds'] / encoder['seconds']:.2f}"
    )
    floor = None
    if breakdown is not None and args.parent == "approximation":  # the gradient fit is not in the floor
        floor = _floor(breakdown["stages"], frames, seconds, goal, args.threads)
        print(
            f"floor a frame: encoding (swscale, H.264, AAC) {floor['encoder_ms']:.2f} + texture synthesis "
            f"{floor['synthesis_ms']:.2f} + bare sampling at {breakdown['positions']} positions "
            f"{floor['sampling_ms']:.2f} + the fixed stages (model load, plates; once per process) "
            f"{floor['fixed_ms']:.2f} over this audio = {floor['floor_ms']:.2f} ms CPU; "
            f"{goal:g}x on {args.threads} cores allows {floor['budget_ms']:.2f} ms CPU a frame for the whole job: "
            f"{floor['budget_ms'] - floor['floor_ms']:.2f} ms left for pose, seam, detail and blend "
            f"(the render takes {floor['render_ms']:.2f} on one thread)"
        )
    if long_run is not None:
        growth_kb = (long_run["peak_rss_mb"] - ours["peak_rss_mb"]) * 1024 / (long_run["frames"] - frames)
        print(
            f"{args.long_seconds:6.0f} s of audio: animate_file {long_run['seconds']:6.1f} s = "
            f"{long_run['realtime_factor']:5.1f}x real time, "
            f"peak RSS {long_run['peak_rss_mb']:.0f} MB ({long_run['peak_rss_mb'] / ours['peak_rss_mb']:.2f}x the "
            f"{seconds:g} s run's, for {args.long_seconds / seconds:.0f}x the audio: "
            f"{growth_kb:.1f} KB more per extra video frame; "
            f"the .npz's own arrays are {long_run['kept_kb_per_frame']:.1f} KB a frame)"
        )
    figures: dict[str, Any] = {
        "bench": "pipeline",
        "size": size,
        "parent": args.parent,
        "model": str(model),
        "threads": args.threads,
        "trellis": args.trellis,
        "audio_s": seconds,
        "frames": frames,
        "seconds": round(ours["seconds"], 2),
        "cpu_s": round(ours["cpu_s"], 2),
        "realtime_factor": round(ours["realtime_factor"], 2),
        "peak_rss_mb": round(ours["peak_rss_mb"]),
        "encoder_s": round(encoder["seconds"], 2),
        "ours_vs_encoder": round(ours["seconds"] / encoder["seconds"], 2),
        "target_realtime": goal,
        "load_average_before": round(load_before, 1),
        "omp_wait_policy": policy,
        "load_average_after": round(load_after, 1),
    }
    if breakdown is not None:
        figures["stages_wall_s"] = {k: round(v["wall_s"], 3) for k, v in breakdown["stages"].items()}
        figures["stages_cpu_s"] = {k: round(v["cpu_s"], 3) for k, v in breakdown["stages"].items()}
    if floor is not None:
        figures["floor"] = {k: round(v, 3) for k, v in floor.items()}
    if long_run is not None:
        figures.update(
            {
                "long_audio_s": args.long_seconds,
                "long_seconds": round(long_run["seconds"], 1),
                "long_realtime_factor": round(long_run["realtime_factor"], 2),
                "long_peak_rss_mb": round(long_run["peak_rss_mb"]),
                "long_growth_kb_per_frame": round(growth_kb, 2),
                "kept_kb_per_frame": round(long_run["kept_kb_per_frame"], 2),
            }
        )
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
