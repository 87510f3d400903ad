"""Hostile inputs, faults and determinism: a small sample of scripts/fuzz_inputs.py (damaged files through
the command line and the API, hard speech) and of scripts/fault_runs.py (SIGKILL mid-write, a full disk
by RLIMIT_FSIZE), and the same corpus and seed giving byte-identical outputs run twice."""

from __future__ import annotations

import importlib.util
import random
import resource
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from facetorch import cli
from facetorch.io.audio import SAMPLE_RATE, save_wav
from facetorch.io.corpus import save_corpus
from facetorch.synthetic import make_corpus

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def fuzz(tmp_path_factory):
    module = _script("fuzz_inputs")
    return module, module.build(tmp_path_factory.mktemp("fuzz"), seed=0)


@pytest.mark.parametrize("kind", ["model", "meta", "landmarks", "wav", "mp4", "keyframes"])
def test_damaged_files_are_refused_in_one_line_or_read_right(fuzz, kind):
    module, setup = fuzz
    failures: list[str] = []
    counts = module.fuzz(setup, kind, 2, random.Random(kind), 300.0, True, failures.append)
    assert sum(counts.values()) == 4 and counts["refused"] + counts["accepted"] == 4, failures


def test_hard_speech_animates_finite(fuzz):
    """Silence of 20 s here (the script: 10 minutes), clipping, DC, telephone, a tone, noise, -40 dBFS."""
    module, setup = fuzz
    rows = module.speech_rows(setup, setup.loaded, 20.0, 0, print)
    assert len(rows) == 7 and all(", finite," in what for _, what, _ in rows), rows
    # in silence the mouth opens no wider than in the training silences (the CMN fallback)
    assert all(ok for name, _, ok in rows if name.startswith("silence")), rows


def _tiny(tmp_path: Path) -> tuple[Path, Path, Path]:
    corpus = make_corpus(seconds=2.0, size=64, speaker=0, seed=3)
    save_corpus(corpus, tmp_path / "corpus")
    speech = make_corpus(seconds=1.0, size=64, speaker=0, seed=4).audio
    save_wav(tmp_path / "speech.wav", speech, SAMPLE_RATE)
    save_wav(tmp_path / "other.wav", speech[: SAMPLE_RATE // 2], SAMPLE_RATE)
    assert cli.main(["train", str(tmp_path / "corpus"), "-o", str(tmp_path / "model.pt"), "--states", "4"]) == 0
    return tmp_path / "corpus", tmp_path / "model.pt", tmp_path / "speech.wav"


def test_same_corpus_and_seed_give_byte_identical_model_and_params(tmp_path):
    """Bitwise identity is the contract here: one machine, the same inputs, the same bytes out,
    whatever the global RNG state of the process."""
    corpus, model, speech = _tiny(tmp_path)
    torch.manual_seed(12345)
    assert cli.main(["train", str(corpus), "-o", str(tmp_path / "again.pt"), "--states", "4"]) == 0
    assert (tmp_path / "again.pt").read_bytes() == model.read_bytes()
    for name in ("a", "b"):
        torch.manual_seed(len(name) + ord(name))
        out = tmp_path / f"{name}.mp4"
        assert (
            cli.main(["animate", str(model), str(speech), "-o", str(out), "--params", str(out.with_suffix(".npz"))])
            == 0
        )
    a, b = np.load(tmp_path / "a.npz"), np.load(tmp_path / "b.npz")
    assert sorted(a) == sorted(b) and all(np.array_equal(a[k], b[k]) for k in a)


def test_sigkill_leaves_previous_or_complete_outputs_and_a_full_disk_one_line(tmp_path):
    faults = _script("fault_runs")
    corpus, model, speech = _tiny(tmp_path)
    files = faults.Files(tmp_path, corpus, model, speech, tmp_path / "-", tmp_path / "-", tmp_path / "-", {}, {}, {})
    for folder, wav in (("reference", speech), ("previous", tmp_path / "other.wav")):
        out = tmp_path / folder / "out.mp4"
        out.parent.mkdir()
        start = time.perf_counter()
        assert (
            cli.main(["animate", str(model), str(wav), "-o", str(out), "--params", str(out.with_suffix(".npz"))]) == 0
        )
        if folder == "reference":
            files.seconds["animate"] = time.perf_counter() - start + 5.0  # and the interpreter's start
        getattr(files, folder)["animate"] = out
    files.previous["train"] = model  # what a failed train must leave as it was
    log: list[str] = []
    counts = faults.kill_run(files, "animate", 0, random.Random(0), log.append)
    assert counts["kills"] == 1 and counts["half"] == 0 and counts["previous"] + counts["complete"] == 2, log
    if not hasattr(resource, "RLIMIT_FSIZE"):
        pytest.skip("no RLIMIT_FSIZE on this system")
    assert faults.full_disk(files, "animate", "rlimit", log.append) == "clean", log
    assert faults.full_disk(files, "train", "rlimit", log.append) == "clean", log
    # a real full file system (ENOSPC), where one can be mounted (root)
    assert faults.full_disk(files, "animate", "tmpfs", log.append) in ("clean", "unavailable"), log
