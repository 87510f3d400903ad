"""Speed of ``facetorch train`` on 8 minutes of GRID s1 (issue 17): target under 3 minutes on 2 cores.

Data: GRID s1 (``../shared/data/grid_s1``: 200 clips of 3 s at 360 × 288, 25 fps) imported once
into a corpus folder under the cache (``scripts/_corpora.py``, as ``lipsync_table.py --grid``);
``--holdout-every 5`` leaves out the lip-sync table's 40 held-out clips and trains on the other
160 (8 minutes) at the defaults. Timed (wall clock): the whole command in a child process (reading
the corpus, hierarchy, speech model, pairs and lag, dual HMM, plates, writing the model file), and
the named peers measured in the same run, around it: the speech analysis of the same 160 clips
(:meth:`facetorch.speech.speech_model.SpeechModel.fit`, before and after the command) and the
dual-HMM fit alone on the trained model's own training pairs
(:meth:`facetorch.speech.dual_hmm.DualHMM.fit`). The load average is printed with each; the
peers run under the OpenMP wait policy the command sets (``OMP_WAIT_POLICY=PASSIVE`` unless set).

    .venv/bin/python scripts/bench_train.py [--repeat 1]

The trained model is left at the path printed (for ``scripts/bench_animate.py --model``).
The LAST printed line is one JSON object with the figures.
"""

from __future__ import annotations

import argparse
import inspect
import json
import os
import subprocess
import sys
import time
from functools import partial
from pathlib import Path

import torch
from _corpora import CACHE, HOLDOUT_EVERY, grid_corpus, held_out, openmp_as_the_cli

from facetorch.io.audio import SAMPLE_RATE, load_audio
from facetorch.io.model_file import FORMAT_VERSION
from facetorch.model import TalkingHead
from facetorch.speech.dual_hmm import DualHMM
from facetorch.speech.speech_model import SpeechModel

ROOT = Path(__file__).resolve().parents[1]
FIT = {k: v.default for k, v in inspect.signature(TalkingHead.fit).parameters.items() if k not in ("cls", "corpus")}


def corpus_folder() -> Path:
    """The GRID s1 corpus folder under the cache, imported on first use (not timed)."""
    folder = CACHE / "grid_s1"
    if not (folder / "meta.json").is_file():
        grid_corpus()
    return folder


def training_waves(folder: Path) -> list[torch.Tensor]:
    """The audio of the training clips (every clip but each ``HOLDOUT_EVERY``-th), as ``Corpus.clip_audio``."""
    meta = json.loads((folder / "meta.json").read_text())
    audio, rate = load_audio(folder / "audio.wav", meta["sample_rate"])
    at = [round(c["start"] / meta["fps"] * rate) for c in meta["clips"]] + [audio.numel()]
    return [audio[at[i] : at[i + 1]] for i in range(len(meta["clips"])) if not held_out(i)]


def train(folder: Path, out: Path) -> float:
    """Wall-clock seconds of ``facetorch train`` in a child process."""
    cmd = [sys.executable, "-m", "facetorch.cli", "train", str(folder), "-o", str(out)]
    cmd += ["--holdout-every", str(HOLDOUT_EVERY)]
    start = time.perf_counter()
    run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if run.returncode != 0:
        sys.exit(f"bench_train: facetorch train failed: {run.stderr.strip().splitlines()[-1:]}")
    print(run.stdout.strip())
    return seconds


def timed(fn) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def load() -> float:
    return round(os.getloadavg()[0], 1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeat", type=int, default=1, help="runs of the command (best of), each between peers")
    args = p.parse_args()
    policy = openmp_as_the_cli()  # the peers run as the command does
    torch.set_num_threads(2)
    folder = corpus_folder()
    out = CACHE / "models" / f"bench-train-grid_s1-8min-model{FORMAT_VERSION}.pt"
    out.parent.mkdir(parents=True, exist_ok=True)
    waves = training_waves(folder)
    seconds = sum(w.numel() for w in waves) / SAMPLE_RATE

    def speech_fit() -> float:
        return timed(lambda: SpeechModel.fit(waves, variance=FIT["speech_variance"], kind=FIT["speech_kind"]))

    t_speech, t_train, t_dual, loads = [speech_fit()], [], [], [load()]
    for _ in range(args.repeat):
        t_train.append(train(folder, out))
        loads.append(load())
        head = TalkingHead.load(out)
        runs = head.run_lengths.tolist()
        app, speech = head.dual.train_app.split(runs), head.dual.train_speech.split(runs)
        options = {k: FIT[k] for k in ("n_iter", "covar_floor", "speech_deltas")}
        t_dual.append(timed(partial(DualHMM.fit, app, speech, n_states=head.n_states, seed=head.seed, **options)))
        loads.append(load())
        t_speech.append(speech_fit())
        loads.append(load())
    best_train, best_dual, best_speech = min(t_train), min(t_dual), min(t_speech)
    print(
        f"{len(waves)} clips, {seconds:.0f} s of speech ({head.dual.train_app.shape[0]} paired 50 Hz frames, "
        f"{head.n_states} states); threads {torch.get_num_threads()}; load average {loads}"
    )
    print(f"facetorch train          {best_train:7.1f} s   (target < 180 s)   runs {[round(t, 1) for t in t_train]}")
    print(f"peer dual-HMM fit        {best_dual:7.1f} s   train / dual HMM = {best_train / best_dual:.1f}x")
    print(f"peer speech analysis     {best_speech:7.1f} s   train / speech = {best_train / best_speech:.1f}x")
    print(f"model: {out}")
    print(
        json.dumps(
            {
                "bench": "train",
                "clips": len(waves),
                "speech_s": round(seconds, 1),
                "train_s": round(best_train, 1),
                "dual_hmm_s": round(best_dual, 2),
                "speech_fit_s": round(best_speech, 2),
                "train_over_dual_hmm": round(best_train / best_dual, 2),
                "train_over_speech_fit": round(best_train / best_speech, 2),
                "load_average": loads,
                "omp_wait_policy": policy,
                "model": str(out),
            }
        )
    )


if __name__ == "__main__":
    main()
