"""The command line: one-line errors with status 2, import and synth write loadable corpora, --help."""

from __future__ import annotations

import importlib.util
import sys
import types

import pytest
import torch

from facetorch.cli import build_parser, main
from facetorch.corpus import Corpus, load_corpus


def _subcommands() -> list[str]:
    parser = build_parser()
    return sorted(parser._subparsers._group_actions[0].choices)


def test_every_subcommand_explains_itself(capsys):
    names = _subcommands()
    assert {"synth", "import"} <= set(names)
    for name in names:
        assert main([name, "--help"]) == 0
        out = capsys.readouterr().out
        assert f"usage: facetorch {name}" in out and "example:\n  facetorch " + name in out


def test_missing_video_is_one_line_on_stderr_and_status_2(tmp_path, real, capsys):
    missing = tmp_path / "nothing.mp4"
    status = main(["import", str(missing), "--landmarks", str(real / "landmarks" / "WDA_KatieHill_000.dlib68.npy"),
                   "-o", str(tmp_path / "c")])
    out, err = capsys.readouterr()
    assert status == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("facetorch: error: ") and str(missing) in err
    assert not (tmp_path / "c").exists()


def test_missing_output_folder_fails_before_the_work(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "facetorch.synthetic", types.SimpleNamespace(make_corpus=None))
    assert main(["synth", str(tmp_path / "no" / "corpus"), "--seconds", "1"]) == 2  # make_corpus never called
    assert "does not exist" in capsys.readouterr().err


def test_bad_arguments_are_status_2(capsys):
    assert main(["synth", "out", "--seconds", "-1"]) == 2
    assert "must be positive" in capsys.readouterr().err


def test_import_writes_a_corpus_that_loads(tmp_path, real, capsys):
    out_dir = tmp_path / "katie"
    status = main(["import", str(real / "video" / "WDA_KatieHill_000.mp4"),
                   "--landmarks", str(real / "landmarks" / "WDA_KatieHill_000.dlib68.npy"), "-o", str(out_dir)])
    out = capsys.readouterr().out
    assert status == 0 and out.count("\n") == 1 and out.startswith(f"wrote {out_dir}: 200 frames 512x512 at 25 fps")
    corpus = load_corpus(out_dir)
    assert corpus.n_frames == 200 and corpus.fps == 25.0 and corpus.meta["invalid_frames"] == 0


def _tiny_corpus(seconds: float, size: int, fps: float) -> Corpus:
    t = round(seconds * fps)
    return Corpus(
        frames=torch.zeros(t, size, size, 3, dtype=torch.uint8), fps=fps,
        audio=torch.zeros(round(seconds * 32_000)), landmarks=torch.zeros(t, 68, 2),
        valid=torch.ones(t, dtype=torch.bool),
    )


def test_synth_calls_make_corpus_and_saves_it(tmp_path, monkeypatch, capsys):
    """The wiring, against the agreed ``make_corpus`` signature (a stand-in generator)."""
    calls = []

    def make_corpus(*, seconds, size, speaker, seed, fps, progress):
        calls.append(dict(seconds=seconds, size=size, speaker=speaker, seed=seed, fps=fps, progress=progress))
        return _tiny_corpus(seconds, size, fps)

    monkeypatch.setitem(sys.modules, "facetorch.synthetic", types.SimpleNamespace(make_corpus=make_corpus))
    status = main(["synth", str(tmp_path / "s"), "--seconds", "0.4", "--size", "32", "--speaker", "2", "--seed", "7"])
    assert status == 0
    assert calls == [dict(seconds=0.4, size=32, speaker=2, seed=7, fps=25.0, progress=True)]
    assert load_corpus(tmp_path / "s").n_frames == 10
    assert capsys.readouterr().out.startswith(f"wrote {tmp_path / 's'}: 10 frames 32x32 at 25 fps")


@pytest.mark.skipif(importlib.util.find_spec("facetorch.synthetic") is None, reason="facetorch.synthetic not written yet")
def test_synth_with_the_real_generator(tmp_path):
    assert main(["synth", str(tmp_path / "s"), "--seconds", "1", "--size", "64"]) == 0
    corpus = load_corpus(tmp_path / "s")
    assert corpus.n_frames == 25 and corpus.size == (64, 64)
