"""The held-out lip-sync tables (issues 5, 17): both trellises against every baseline, one run.

Synthetic (default): train on 60 s of the synthetic speaker (seed 1), test on 20 s of other
speech by the same speaker (seed 2), 25 fps. ``--real``: WDA_KatieHill_000, first 6 s / last 2 s,
then every WAV in ../shared/data/real/audio/ drives the model (length, frames, fallbacks, the
spread of the mouth opening). ``--grid``: GRID s1 (../shared/data/grid_s1, imported once into a
corpus folder under /tmp), tested on its 40 clips 4, 9, …, 199 (``--holdout-every 5``), trained
on ``--sizes`` seconds of the other 160 (clips spread evenly over them), then the small real
talkers (KatieHill 6 s → 2 s, German_20s 15 s → 5 s); trained models are cached under /tmp, keyed by
the data, every fit setting and the package's source (a code change retrains). A
model with a learned mouth map is joined by the same fit with the linear map, whose ridge baseline
(``ridge (log mel)``: owing nothing to the learned map) and ``paper`` row are columns of the table.

    .venv/bin/python scripts/lipsync_table.py [--size 64] [--states 16] [--weight 1] [--window 5]
    .venv/bin/python scripts/lipsync_table.py --real
    .venv/bin/python scripts/lipsync_table.py --grid [--sizes 15 60 180 480] [--speech mfcc] [--context K] [--lag L]
        [--mouth-map conv|linear] [--covariance full|diag]

Prints the table(s) (``--grid``: markdown, per-clip opening r as mean ± standard error); the
LAST line is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import hashlib
import inspect
import json
import math
import statistics
import time
from collections.abc import Iterator
from pathlib import Path

from _corpora import CACHE, grid_corpus, held_out, synthetic_corpus

import facetorch
from facetorch.evaluate import Evaluation, evaluate
from facetorch.io.audio import SAMPLE_RATE, load_audio
from facetorch.io.corpus import Corpus
from facetorch.io.layout import mouth_opening
from facetorch.io.model_file import FORMAT_VERSION
from facetorch.model import TalkingHead

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
REAL = DATA / "real"
SMALL = (("WDA_KatieHill_000", 6.0, 2.0), ("German_20s", 15.0, 5.0))
"""The small real talkers: name, seconds trained on (from the start), seconds tested on (the end)."""


def code_digest() -> str:
    """SHA-256 of every source file of the ``facetorch`` package (path and text), in path order."""
    package = Path(facetorch.__file__).parent
    digest = hashlib.sha256()
    for path in sorted(package.rglob("*.py")):
        digest.update(path.relative_to(package).as_posix().encode() + b"\0" + path.read_bytes())
    return digest.hexdigest()


def cached_fit(train: Corpus, name: str, options: dict) -> TalkingHead:
    """``TalkingHead.fit(train, **options)``, cached while this data, every fit setting and the code match."""
    settings = {
        k: v.default for k, v in inspect.signature(TalkingHead.fit).parameters.items() if k not in ("cls", "corpus")
    }
    settings.update(options, progress=False)
    identity = {"data": name, "clips": [c.name for c in train.clips], "format": FORMAT_VERSION, "code": code_digest()}
    key = json.dumps({**identity, **settings})
    path = CACHE / "models" / f"{name}-{hashlib.sha256(key.encode()).hexdigest()[:16]}.pt"
    if path.is_file():
        return TalkingHead.load(path)
    head = TalkingHead.fit(train, **options)
    path.parent.mkdir(parents=True, exist_ok=True)
    head.save(path)
    return head


def grid_rows(sizes: list[float]) -> Iterator[tuple[str, Corpus, Corpus]]:
    """(data, train, test) of GRID s1 for each training size, then of the small real talkers, one at a time."""
    corpus = grid_corpus()
    n = len(corpus.clips)
    test = corpus.select_clips([i for i in range(n) if held_out(i)])
    pool = [i for i in range(n) if not held_out(i)]
    for seconds in sizes:
        k = min(max(round(seconds * corpus.fps / corpus.clips[0].n_frames), 1), len(pool))
        yield "GRID s1", corpus.select_clips([pool[i * len(pool) // k] for i in range(k)]), test
    del corpus, test
    for name, train_s, test_s in SMALL:
        clip = Corpus.from_video(REAL / "video" / f"{name}.mp4", REAL / "landmarks" / f"{name}.dlib68.npy")
        yield name, clip.slice(0.0, train_s), clip.slice(clip.duration - test_s, clip.duration)


COLUMNS = ("opening_r", "clip_r", "clip_r_se", "landmark_px", "landmark_rel", "c_r_mean", "opening_spread")


def _clip_stats(values: list[float]) -> tuple[float, float]:
    """Mean and standard error of per-clip figures (SE NaN with one clip)."""
    mean = statistics.fmean(values)
    return mean, statistics.stdev(values) / len(values) ** 0.5 if len(values) > 1 else float("nan")


def _json_number(v: float | list[float]) -> float | list | None:
    """Rounded for the JSON line; NaN (no score) as null, for strict JSON."""
    if isinstance(v, list):
        return [_json_number(x) for x in v]
    return None if math.isnan(v) else round(v, 4)


def _fmt(value: float, digits: int) -> str:
    return "—" if math.isnan(value) else f"{value:.{digits}f}"


def _scores(result: Evaluation) -> dict[str, dict]:
    """Every method's figures (:data:`COLUMNS`) and its per-clip opening r (for paired differences)."""
    methods = {}
    for method, s in result.scores.items():
        mean, se = _clip_stats(result.clip_opening_r[method])
        figures_of = (s.opening_r, mean, se, s.landmark_px, s.landmark_rel, s.c_r_mean, s.opening_spread)
        methods[method] = {**dict(zip(COLUMNS, figures_of, strict=True)), "clips": result.clip_opening_r[method]}
    return methods


def grid_table(args: argparse.Namespace, options: dict) -> None:
    """Train and score every GRID size and small talker; print the markdown tables and the JSON line."""
    figures: list[dict] = []
    for data, train, test in grid_rows(args.sizes):
        t0 = time.perf_counter()
        name = data.replace(" ", "_")
        head = cached_fit(train, name, options)
        t1 = time.perf_counter()
        result: Evaluation = evaluate(head, test, weight=args.weight, window=args.window)
        methods = _scores(result)
        if head.speech.mapped and head.speech.mouth_map != "linear":
            # the baseline that owes nothing to the learned map: ridge regression on the log mel
            # energies (the linear map's b_S over ±3 frames), and the whole model over that map
            linear = evaluate(cached_fit(train, name, {**options, "mouth_map": "linear"}), test, window=args.window)
            scores = _scores(linear)
            methods["ridge (log mel)"], methods["paper (linear map)"] = scores["ridge"], scores["paper"]
        figures.append(
            {
                "data": data,
                "train_s": round(train.duration, 1),
                "train_clips": len(train.clips),
                "test_s": round(test.duration, 1),
                "test_clips": len(result.clips),
                "states": head.n_states,
                "lag_frames": head.lag,
                "seconds": {"fit": round(t1 - t0, 1), "evaluate": round(time.perf_counter() - t1, 1)},
                "methods": methods,
            }
        )
        print(
            f"# {data} {train.duration:.0f} s: fit {t1 - t0:.0f} s, evaluate {time.perf_counter() - t1:.0f} s",
            flush=True,
        )
    names = list(figures[0]["methods"])
    print("\n| data | training | " + " | ".join(names) + " |")
    print("|---|---|" + "---|" * len(names))
    for f in figures:
        best = max(names, key=lambda m: f["methods"][m]["opening_r"])
        cells = [
            (f"**{f['methods'][m]['opening_r']:.3f}**" if m == best else f"{f['methods'][m]['opening_r']:.3f}")
            for m in names
        ]
        print(
            f"| {f['data']} → {f['test_clips']} clip(s), {f['test_s']:g} s | {f['train_s']:g} s | "
            + " | ".join(cells)
            + " |"
        )
    print(
        "\n| data | training | method | opening r | per-clip r (mean ± SE) | mouth px | / mouth width | c r "
        "| opening SD / recording's |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for f in figures:
        for m, s in f["methods"].items():
            clip = _fmt(s["clip_r"], 3) + ("" if math.isnan(s["clip_r_se"]) else f" ± {s['clip_r_se']:.3f}")
            print(
                f"| {f['data']} | {f['train_s']:g} s | {m} | {s['opening_r']:.3f} | {clip} | "
                f"{_fmt(s['landmark_px'], 2)} | {_fmt(s['landmark_rel'], 3)} | {_fmt(s['c_r_mean'], 3)} | "
                f"{_fmt(s['opening_spread'], 2)} |"
            )
    info = {"table": "lipsync-grid", "options": options, "weight": args.weight, "window": args.window}
    for f in figures:
        f["methods"] = {m: {k: _json_number(v) for k, v in s.items()} for m, s in f["methods"].items()}
    print(json.dumps({**info, "rows": figures}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--real", action="store_true", help="the real clip instead of the synthetic speaker")
    p.add_argument("--grid", action="store_true", help="GRID s1 and the small real talkers (issue 17)")
    p.add_argument("--sizes", type=float, nargs="+", default=[15.0, 60.0, 180.0, 480.0], help="--grid training seconds")
    p.add_argument("--speech", default=None, help="fit's speech_kind: fbank, mfcc, phones, mfcc+phones, fbank+phones")
    p.add_argument("--context", type=int, default=None, help="fit's speech_context: the mouth map's ±frames (0: none)")
    p.add_argument("--deltas", type=int, default=None, help="fit's speech_deltas")
    p.add_argument("--mouth-map", default=None, help="fit's mouth_map: conv or linear")
    p.add_argument("--covariance", default=None, help="fit's speech_covariance: full or diag (default: by the data)")
    p.add_argument("--lag", type=int, default=None, help="audio-visual lag in 50 Hz frames (default: estimated)")
    p.add_argument("--size", type=int, default=64, help="synthetic image size (default 64)")
    p.add_argument("--train-seconds", type=float, default=60.0)
    p.add_argument("--test-seconds", type=float, default=20.0)
    p.add_argument("--states", type=int, default=None, help="dual-HMM states (default: TalkingHead.fit's)")
    p.add_argument("--weight", type=float, default=1.0, help="relative appearance weight of the dp trellis")
    p.add_argument("--window", type=int, default=5, help="smoothing window at 50 Hz")
    args = p.parse_args()
    chosen = {
        "states": args.states,
        "speech_kind": args.speech,
        "speech_context": args.context,
        "speech_deltas": args.deltas,
        "mouth_map": args.mouth_map,
        "speech_covariance": args.covariance,
        "lag": args.lag,
    }
    options = {k: v for k, v in chosen.items() if v is not None}
    if args.grid:
        grid_table(args, options)
        return

    t0 = time.perf_counter()
    if args.real:
        video = REAL / "video" / "WDA_KatieHill_000.mp4"
        corpus = Corpus.from_video(video, REAL / "landmarks" / "WDA_KatieHill_000.dlib68.npy")
        train, test = corpus.slice(0.0, 6.0), corpus.slice(corpus.duration - 2.0, corpus.duration)
        name = f"{video.name}: train 0-6 s, test last 2 s ({corpus.duration:.2f} s, {corpus.fps:g} fps)"
    else:
        train = synthetic_corpus(args.train_seconds, args.size, speaker=0, seed=1)
        test = synthetic_corpus(args.test_seconds, args.size, speaker=0, seed=2)
        name = (
            f"synthetic speaker 0, {args.size} px: train {args.train_seconds:g} s (seed 1), "
            f"test {args.test_seconds:g} s (seed 2)"
        )
    t1 = time.perf_counter()
    head = TalkingHead.fit(train, **options)
    t2 = time.perf_counter()
    result = evaluate(head, test, weight=args.weight, window=args.window)
    t3 = time.perf_counter()
    print(name)
    print(
        f"{head.n_states} states, mouth c {head.train_c.shape[1]} dims "
        f"(lambda_A models {head.dual.train_app.shape[1]}), "
        f"speech b_S {head.dual.train_speech.shape[1]} dims, {head.dual.train_app.shape[0]} training frames at 50 Hz, "
        f"{int((head.dual.counts == 0).sum())} empty states, audio-visual lag {head.lag} frames ({head.lag * 20} ms); "
        f"{result.n_frames} test frames scored"
    )
    print(result.table())
    figures = {
        "table": "lipsync",
        "data": "real" if args.real else "synthetic",
        "size": None if args.real else args.size,
        "states": head.n_states,
        "lag_frames": head.lag,
        "weight": args.weight,
        "window": args.window,
        "opening_r": {k: round(v.opening_r, 4) for k, v in result.scores.items()},
        "landmark_px": {k: round(v.landmark_px, 3) for k, v in result.scores.items()},
        "c_r_mean": {k: round(v.c_r_mean, 4) for k, v in result.scores.items()},
        "n_fallback": result.n_fallback,
        "ridge_alpha": result.ridge_alpha,
        "seconds": {"data": round(t1 - t0, 1), "fit": round(t2 - t1, 1), "evaluate": round(t3 - t2, 1)},
    }
    if args.real:
        drives = []
        print("\ndriving the real-clip model with every WAV in", REAL / "audio")
        for wav in sorted((REAL / "audio").glob("*.wav")):
            wave, _ = load_audio(wav)
            anim = head.animate(wave)
            opening = mouth_opening(anim.mouth_shape)
            row = {
                "file": wav.name,
                "seconds": round(wave.numel() / SAMPLE_RATE, 2),
                "frames": anim.mouth_c.shape[0],
                "n_fallback": anim.n_fallback,
                "opening_std": round(float(opening.std()), 4),
            }
            drives.append(row)
            print(
                f"  {row['file']:<36} {row['seconds']:>6.2f} s  {row['frames']:>5} frames  "
                f"fallback {row['n_fallback']:>4}  opening sd {row['opening_std']:.4f}"
            )
        figures["drives"] = drives
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
