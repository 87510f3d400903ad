"""The command line: one-line errors naming the file with status 2, checked before the work and leaving
nothing behind; import and synth write loadable corpora; --help states defaults, choices, an example."""

from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import types
from pathlib import Path

import av
import numpy as np
import pytest
import torch
from test_pipeline import tiny_head

from facetorch.cli import MAX_UPSAMPLE, VIDEO_SUFFIXES, build_parser, main
from facetorch.io.audio import SAMPLE_RATE, save_wav
from facetorch.io.corpus import Corpus, load_corpus, save_corpus
from facetorch.io.video import write_video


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


def test_help_states_the_library_defaults_it_spells_out(capsys):
    # cli spells these out so that --help imports no torch: they must stay the library's own
    from facetorch import cli, model
    from facetorch.io import corpus
    from facetorch.speech import dual_hmm
    from facetorch.speech import speech_model as features

    assert cli.LENGTH_TOLERANCE == corpus.LENGTH_TOLERANCE
    assert main(["import", "--help"]) == 0
    assert f"up to {corpus.LENGTH_TOLERANCE} frames" in " ".join(capsys.readouterr().out.split())
    commands = build_parser()._subparsers._group_actions[0].choices
    assert commands["animate"].get_default("trellis") == model.TRELLIS
    assert cli.SPEECH_KINDS == features.SPEECH_KINDS and cli.MOUTH_CONTEXT == features.MOUTH_CONTEXT
    assert cli.MOUTH_MAPS == features.MOUTH_MAPS and commands["train"].get_default("mouth_map") == features.MOUTH_MAP
    assert commands["train"].get_default("speech") == model.SPEECH_KIND == cli.SPEECH_KIND
    assert main(["train", "--help"]) == 0
    assert cli.COVARIANCES == dual_hmm.COVARIANCES and cli.DIAGONAL_BELOW == dual_hmm.DIAGONAL_BELOW
    assert commands["train"].get_default("speech_covariance") is None
    out = " ".join(capsys.readouterr().out.split())
    assert f"default {features.MOUTH_CONTEXT} for fbank kinds" in out
    assert f"diagonal below {dual_hmm.DIAGONAL_BELOW} training frames" in out


def test_missing_video_is_one_line_on_stderr_and_status_2(tmp_path, real, capsys):
    missing = tmp_path / "nothing.mp4"
    status = main(
        [
            "import",
            str(missing),
            "--landmarks",
            str(real / "landmarks" / "WDA_KatieHill_000.dlib68.npy"),
            "-o",
            str(tmp_path / "c"),
        ]
    )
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
    status = main(
        [
            "import",
            str(real / "video" / "WDA_KatieHill_000.mp4"),
            "--landmarks",
            str(real / "landmarks" / "WDA_KatieHill_000.dlib68.npy"),
            "-o",
            str(out_dir),
        ]
    )
    out = capsys.readouterr().out
    assert status == 0 and out.count("\n") == 1 and out.startswith(f"wrote {out_dir}: 200 frames 512x512 at 25 fps")
    corpus = load_corpus(out_dir)
    assert corpus.n_frames == 200 and corpus.fps == 25.0 and corpus.meta["invalid_frames"] == 0


def _tiny_corpus(seconds: float, size: int, fps: float) -> Corpus:
    t = round(seconds * fps)
    return Corpus(
        frames=torch.zeros(t, size, size, 3, dtype=torch.uint8),
        fps=fps,
        audio=torch.zeros(round(seconds * 32_000)),
        landmarks=torch.zeros(t, 68, 2),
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


@pytest.mark.skipif(
    importlib.util.find_spec("facetorch.synthetic") is None, reason="facetorch.synthetic not written yet"
)
def test_synth_with_the_real_generator(tmp_path):
    assert main(["synth", str(tmp_path / "s"), "--seconds", "1", "--size", "64"]) == 0
    corpus = load_corpus(tmp_path / "s")
    assert corpus.n_frames == 25 and corpus.size == (64, 64)


# --- outputs are checked before the work ---------------------------------------------------------


def _never(*args, **kwargs):
    raise AssertionError("the work started although the arguments were bad")


def _one_error_line(capsys, *names: str) -> str:
    """The one error line (after any progress bars), holding each of ``names``."""
    out, err = capsys.readouterr()
    line = err.splitlines()[-1] if err else ""
    assert out == "" and err.endswith("\n") and err.count("facetorch: error: ") == 1, err
    assert line.startswith("facetorch: error: ") and "Traceback" not in err and all(n in line for n in names), err
    return line


@pytest.fixture(scope="module")
def model_path(synth, tmp_path_factory) -> Path:
    """The 64 px, 4-state model of test_pipeline."""
    return tiny_head(synth).save(tmp_path_factory.mktemp("model") / "tiny.pt")


@pytest.fixture
def speech(synth, tmp_path) -> Path:
    """One second of the synthetic speaker's voice."""
    path = tmp_path / "speech.wav"
    save_wav(path, synth(4.0, 64, 0, 0).audio[:SAMPLE_RATE], SAMPLE_RATE)
    return path


@pytest.mark.parametrize("suffix", VIDEO_SUFFIXES)
def test_every_accepted_video_suffix_holds_h264_and_aac(tmp_path, suffix):
    """The list 'animate' accepts against PyAV itself: each container takes write_video's streams."""
    path = tmp_path / f"v{suffix}"
    write_video(path, torch.zeros(3, 16, 16, 3, dtype=torch.uint8), torch.zeros(SAMPLE_RATE // 10), fps=25.0)
    with av.open(str(path)) as f:
        assert sorted(s.codec_context.name for s in f.streams) == ["aac", "h264"]


@pytest.mark.parametrize("suffix", [".webm", ".wav"])
def test_a_refused_suffix_is_one_pyav_cannot_write(tmp_path, suffix):
    assert suffix not in VIDEO_SUFFIXES
    with pytest.raises(ValueError):  # PyAV's own ValueError today (MediaError is one too)
        write_video(tmp_path / f"v{suffix}", torch.zeros(3, 16, 16, 3, dtype=torch.uint8), fps=25.0)


def _bad_outputs(tmp: Path) -> list[tuple[str, str]]:
    """(output name, words the error must hold) for names that cannot be written as a video."""
    (tmp / "afile").write_text("a file")
    (tmp / "somefolder").mkdir()
    bad = [
        ("out", "ends in .mp4"),
        ("out.xyz", "ends in .mp4"),
        ("o.wav", "ends in .mp4"),
        ("out.webm", "ends in .mp4"),
        (f"{tmp}/somefolder/", "is a folder"),
        (f"{tmp}/somefolder", "is a folder"),
        (f"{tmp}/afile/x.mp4", "afile is a file, not a folder"),
        (f"{tmp}/nodir/x.mp4", "does not exist"),
    ]
    if Path("/proc").is_dir():  # refuses new files even to root, whom os.access says yes to
        bad.append(("/proc/x.mp4", "not writable"))
    return bad


def test_animate_refuses_an_unwritable_video_before_the_work(model_path, speech, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("facetorch.pipeline.animate_file", _never)
    for out, words in _bad_outputs(tmp_path):
        assert main(["animate", str(model_path), str(speech), "-o", out]) == 2, out
        _one_error_line(capsys, out, words)
    assert (
        main(["animate", str(model_path), str(speech), "-o", str(tmp_path / "x.mp4"), "--params", "/proc/x.npz"]) == 2
    )
    _one_error_line(capsys, "/proc/x.npz", "not writable")


def test_train_and_demo_refuse_unwritable_outputs_before_the_work(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("facetorch.io.corpus.load_corpus", _never)
    monkeypatch.setattr("facetorch.demo.run_demo", _never)
    (tmp_path / "corpus").mkdir()
    for out, words in _bad_outputs(tmp_path)[4:]:  # the folder and writability cases
        assert main(["train", str(tmp_path / "corpus"), "-o", out]) == 2, out
        _one_error_line(capsys, out, words)
    assert main(["demo", str(tmp_path / "afile")]) == 2
    _one_error_line(capsys, "afile", "is a file, not a folder")
    assert main(["synth", str(tmp_path / "afile" / "c")]) == 2
    _one_error_line(capsys, "afile is a file, not a folder")


def test_one_path_cannot_be_two_outputs_or_an_input(model_path, speech, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("facetorch.pipeline.animate_file", _never)
    out = tmp_path / "out.mp4"
    assert main(["animate", str(model_path), str(speech), "-o", str(out), "--params", f"{tmp_path}/./out.mp4"]) == 2
    _one_error_line(capsys, "out.mp4", "both -o and --params")
    copy = tmp_path / "speech.mp4"
    write_video(copy, torch.zeros(3, 16, 16, 3, dtype=torch.uint8), torch.zeros(SAMPLE_RATE // 10), fps=25.0)
    assert main(["animate", str(model_path), str(copy), "-o", str(copy)]) == 2
    _one_error_line(capsys, "both AUDIO and -o")
    monkeypatch.setattr("facetorch.io.corpus.load_corpus", _never)
    assert main(["evaluate", str(model_path), str(tmp_path), "--json", str(model_path)]) == 2
    _one_error_line(capsys, "both MODEL.pt and --json")


# --- the demo writes all of its files or none ----------------------------------------------------


def test_demo_too_short_a_test_fails_before_anything(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("facetorch.demo.make_corpus", _never)
    out = tmp_path / "d"
    assert main(["demo", str(out), "--test-seconds", "0.1", "--size", "64", "--states", "4"]) == 2
    _one_error_line(capsys, "0.1 s test recording has 2 frames", "at least 3")
    assert not out.exists()


def test_demo_that_fails_while_writing_leaves_the_folder_as_it_was(tmp_path, monkeypatch):
    import facetorch.demo as demo
    from facetorch.errors import MediaError

    real_write = demo.write_video
    calls = []

    def write_once(path, *args, **kwargs):  # the second video cannot be written
        calls.append(path)
        if len(calls) == 2:
            raise MediaError(f"cannot encode {path}: disk full")
        return real_write(path, *args, **kwargs)

    monkeypatch.setattr(demo, "write_video", write_once)
    out = tmp_path / "d"
    out.mkdir()
    (out / "demo.mp4").write_bytes(b"an earlier run's video")
    with pytest.raises(MediaError, match="disk full"):
        demo.run_demo(out, train_seconds=3.0, test_seconds=1.0, size=64, states=2)
    assert len(calls) == 2 and sorted(p.name for p in out.iterdir()) == ["demo.mp4"]
    assert (out / "demo.mp4").read_bytes() == b"an earlier run's video"


def test_demo_refuses_a_folder_in_the_place_of_an_output_before_the_work(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("facetorch.demo.make_corpus", _never)
    out = tmp_path / "d"
    (out / "comparison.mp4").mkdir(parents=True)
    assert main(["demo", str(out), "--train-seconds", "6", "--test-seconds", "1", "--size", "64", "--states", "4"]) == 2
    _one_error_line(capsys, f"cannot write {out / 'comparison.mp4'}: it is a folder")
    assert [p.name for p in out.iterdir()] == ["comparison.mp4"]


def test_demo_replaces_its_files_together_or_not_at_all(tmp_path):
    """A rename that fails late (a folder appeared at the third name) puts the earlier files back."""
    from facetorch.demo import _replace_together

    targets = [tmp_path / n for n in ("a.mp4", "b.pt", "c.json", "d.json")]
    targets[0].write_text("old a")
    targets[2].mkdir()
    sources = [tmp_path / f".new{i}" for i in range(4)]
    for i, source in enumerate(sources):
        source.write_text(f"new {i}")
    with pytest.raises(OSError):
        _replace_together(sources, targets)
    assert targets[0].read_text() == "old a" and not targets[1].exists() and targets[2].is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == [".new2", ".new3", "a.mp4", "c.json"]  # nothing set aside left
    targets[2].rmdir()
    for i, source in enumerate(sources):
        source.write_text(f"new {i}")
    _replace_together(sources, targets)
    assert [t.read_text() for t in targets] == ["new 0", "new 1", "new 2", "new 3"]
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(t.name for t in targets)


# --- argument ranges and help --------------------------------------------------------------------


@pytest.mark.parametrize("value", ["-1", str(MAX_UPSAMPLE + 1), "50", "one"])
def test_annotate_upsample_out_of_range_is_a_usage_error(tmp_path, value, monkeypatch, capsys):
    monkeypatch.setattr("facetorch.annotate.annotate_video", _never)
    assert main(["annotate", "talk.mp4", "-o", str(tmp_path / "l.npy"), "--upsample", value]) == 2
    assert "--upsample" in capsys.readouterr().err


def test_help_states_defaults_and_choices(capsys):
    for name in ("train", "evaluate"):
        main([name, "--help"])
        assert "default: the whole corpus" in " ".join(capsys.readouterr().out.split())
    main(["evaluate", "--help"])
    assert "either side may be empty" in " ".join(capsys.readouterr().out.split())
    main(["import", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "{ibug68}" in text and "replaced if it is a corpus" in text
    main(["annotate", "--help"])
    assert f"0..{MAX_UPSAMPLE}" in capsys.readouterr().out
    assert main(["import", "v.mp4", "--landmarks", "l.npy", "-o", "c", "--layout", "dlib5"]) == 2
    assert "invalid choice: 'dlib5'" in capsys.readouterr().err


def test_interrupt_is_status_130_and_one_line(monkeypatch, capsys):
    def interrupted(**kwargs):
        raise KeyboardInterrupt

    monkeypatch.setitem(sys.modules, "facetorch.synthetic", types.SimpleNamespace(make_corpus=interrupted))
    assert main(["synth", "never-written", "--seconds", "1"]) == 130
    assert capsys.readouterr().err == "facetorch: error: interrupted\n"


_TERMINATED_MIDWAY = """
import sys, time
from pathlib import Path
import facetorch.io.corpus
from facetorch.io.files import atomic_file
from facetorch.cli import main

def saving_slowly(corpus, out, progress=False):
    with atomic_file(Path(out).parent / "half.bin") as tmp:
        tmp.write_bytes(b"half")
        print("writing", flush=True)
        time.sleep(60)

facetorch.corpus.save_corpus = saving_slowly
sys.exit(main(["synth", sys.argv[1], "--seconds", "0.2", "--size", "32"]))
"""


def test_sigterm_midway_is_status_143_and_leaves_no_temporary(tmp_path):
    run = subprocess.Popen(
        [sys.executable, "-c", _TERMINATED_MIDWAY, str(tmp_path / "corpus")],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert run.stdout.readline() == "writing\n"
    assert [p.name for p in tmp_path.iterdir()][0].startswith(".half.bin.")  # the temporary exists
    run.send_signal(signal.SIGTERM)
    _, err = run.communicate(timeout=30)
    assert run.returncode == 143 and err.endswith("facetorch: error: terminated\n")
    assert list(tmp_path.iterdir()) == []


_WAIT_POLICY = """
import os, sys
from facetorch.cli import main
assert "torch" not in sys.modules  # the command loads torch, after main has set the policy
main(["synth", sys.argv[1], "--seconds", "0.2", "--size", "32"])
assert "torch" in sys.modules
print(os.environ.get("OMP_WAIT_POLICY"))
"""


@pytest.mark.parametrize("given, expected", [(None, "PASSIVE"), ("ACTIVE", "ACTIVE")])
def test_the_command_line_lets_openmp_threads_sleep_unless_told(tmp_path, given, expected):
    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    if given is not None:
        env["OMP_WAIT_POLICY"] = given
    run = subprocess.run(
        [sys.executable, "-c", _WAIT_POLICY, str(tmp_path / "c")], capture_output=True, text=True, env=env, timeout=120
    )
    assert run.returncode == 0, run.stderr
    assert run.stdout.splitlines()[-1] == expected


# --- errors name the file ------------------------------------------------------------------------


def test_a_folder_given_as_a_file_is_called_a_folder(model_path, speech, tmp_path, capsys):
    folder = tmp_path / "folder"
    folder.mkdir()
    assert main(["animate", str(folder), str(speech), "-o", str(tmp_path / "o.mp4")]) == 2
    _one_error_line(capsys, f"{folder}: is a folder, not a model file")
    assert main(["animate", str(model_path), str(folder), "-o", str(tmp_path / "o.mp4")]) == 2
    _one_error_line(capsys, f"{folder}: is a folder, not an audio file")
    assert main(["evaluate", str(model_path), str(speech)]) == 2
    _one_error_line(capsys, f"{speech}: is a file, not a corpus folder")


def test_too_short_audio_is_named(model_path, tmp_path, capsys):
    short = tmp_path / "short.wav"
    save_wav(short, torch.zeros(200), SAMPLE_RATE)
    assert main(["animate", str(model_path), str(short), "-o", str(tmp_path / "o.mp4")]) == 2
    err = _one_error_line(capsys, f"{short}: ", "200 samples")
    assert not (tmp_path / "o.mp4").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["short.wav"], err


def test_a_corpus_without_usable_frames_is_named(tmp_path, capsys):
    corpus = _tiny_corpus(1.0, 32, 25.0)
    corpus.valid[:] = False
    corpus.landmarks[:] = float("nan")
    save_corpus(corpus, tmp_path / "c")
    assert main(["train", str(tmp_path / "c"), "-o", str(tmp_path / "m.pt")]) == 2
    _one_error_line(capsys, f"{tmp_path / 'c'}: ", "0 usable frames")
    assert not (tmp_path / "m.pt").exists()


def test_a_range_past_the_end_is_named(tmp_path, capsys):
    save_corpus(_tiny_corpus(1.0, 32, 25.0), tmp_path / "c")
    assert main(["train", str(tmp_path / "c"), "-o", str(tmp_path / "m.pt"), "--range", "100:"]) == 2
    _one_error_line(capsys, f"{tmp_path / 'c'}: --range starts at 100 s", "1.00 s")


def test_evaluate_refuses_a_corpus_of_another_frame_size(model_path, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("facetorch.evaluate.evaluate", _never)
    save_corpus(_tiny_corpus(1.0, 48, 25.0), tmp_path / "c48")
    assert main(["evaluate", str(model_path), str(tmp_path / "c48")]) == 2
    _one_error_line(capsys, str(tmp_path / "c48"), "48x48", "64x64", str(model_path))
    assert not model_path.with_suffix(".eval.json").exists()


@pytest.fixture
def small_video(tmp_path) -> Path:
    path = tmp_path / "talk.mp4"
    write_video(path, torch.zeros(10, 32, 32, 3, dtype=torch.uint8), torch.zeros(SAMPLE_RATE * 10 // 25), fps=25.0)
    return path


def test_import_refuses_landmarks_without_a_valid_frame(small_video, tmp_path, capsys):
    marks = tmp_path / "nan.npy"
    np.save(marks, np.full((10, 68, 2), np.nan, np.float32))
    assert main(["import", str(small_video), "--landmarks", str(marks), "-o", str(tmp_path / "c")]) == 2
    _one_error_line(capsys, f"{marks}: no frame has finite landmarks")
    assert not (tmp_path / "c").exists()


def test_track_names_the_annotation_it_cannot_take_keyframes_from(small_video, tmp_path, capsys):
    marks = tmp_path / "nan.npy"
    np.save(marks, np.full((10, 68, 2), np.nan, np.float32))
    assert main(["track", str(small_video), "--refine", str(marks), "-o", str(tmp_path / "t.npy")]) == 2
    _one_error_line(capsys, f"{marks}: ", "keyframes")
    assert not (tmp_path / "t.npy").exists()


# --- outputs never land in a corpus folder being read, inputs never in one being replaced --------


def test_train_and_evaluate_refuse_an_output_inside_the_corpus(model_path, tmp_path, monkeypatch, capsys):
    corpus = tmp_path / "c"
    save_corpus(_tiny_corpus(1.0, 64, 25.0), corpus)
    before = {p.name: p.read_bytes() for p in corpus.iterdir()}
    monkeypatch.setattr("facetorch.io.corpus.load_corpus", _never)
    assert main(["train", str(corpus), "-o", str(corpus / "audio.wav")]) == 2
    _one_error_line(capsys, f"{corpus / 'audio.wav'} (-o) is inside the corpus folder {corpus}")
    assert main(["train", str(corpus), "-o", f"{tmp_path}/./c/new.pt"]) == 2  # a new file in it is refused too
    _one_error_line(capsys, "inside the corpus folder")
    for name in ("meta.json", "landmarks.npy"):
        assert main(["evaluate", str(model_path), str(corpus), "--json", str(corpus / name)]) == 2
        _one_error_line(capsys, f"{corpus / name} (--json) is inside the corpus folder")
    assert {p.name: p.read_bytes() for p in corpus.iterdir()} == before
    (corpus / "m.pt").write_bytes(model_path.read_bytes())  # the default --json, beside the model, is in it too
    assert main(["evaluate", str(corpus / "m.pt"), str(corpus)]) == 2
    _one_error_line(
        capsys, f"{corpus / 'm.eval.json'} (--json, by default beside MODEL.pt) is inside the corpus folder"
    )


def test_import_refuses_an_input_inside_the_corpus_it_replaces(small_video, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("facetorch.io.corpus.Corpus.from_video", _never)
    corpus = tmp_path / "c"
    save_corpus(_tiny_corpus(0.4, 32, 25.0), corpus)
    marks = corpus / "landmarks.npy"
    assert main(["import", str(small_video), "--landmarks", str(marks), "-o", str(corpus)]) == 2
    _one_error_line(capsys, f"{marks} (--landmarks) is inside the corpus folder {corpus} (-o)")
    assert main(["import", str(corpus / "video.mp4"), "--landmarks", str(marks), "-o", f"{corpus}/"]) == 2
    _one_error_line(capsys, "(VIDEO) is inside the corpus folder")
    assert load_corpus(corpus).n_frames == 10


def test_an_error_naming_a_file_of_the_corpus_is_not_prefixed_again(tmp_path, capsys):
    corpus = tmp_path / "c"
    save_corpus(_tiny_corpus(0.4, 32, 25.0), corpus)
    (corpus / "meta.json").write_text("{}")
    assert main(["train", str(corpus), "-o", str(tmp_path / "m.pt")]) == 2
    line = _one_error_line(capsys, f"facetorch: error: {corpus / 'meta.json'} ")
    assert line.count(str(corpus)) == 1, line


def test_a_range_ending_past_the_end_is_refused(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr("facetorch.model.TalkingHead.fit", _never)
    save_corpus(_tiny_corpus(1.0, 32, 25.0), tmp_path / "c")
    assert main(["train", str(tmp_path / "c"), "-o", str(tmp_path / "m.pt"), "--range", "0:150"]) == 2
    _one_error_line(capsys, f"{tmp_path / 'c'}: --range ends at 150 s", "its 1.00 s")


def test_one_invalid_frame_is_singular(small_video, tmp_path, capsys):
    marks = tmp_path / "marks.npy"
    points = np.random.default_rng(0).uniform(8, 24, (10, 68, 2)).astype(np.float32)
    points[3] = np.nan
    np.save(marks, points)
    assert main(["import", str(small_video), "--landmarks", str(marks), "-o", str(tmp_path / "c")]) == 0
    assert capsys.readouterr().out.rstrip().endswith(", 1 invalid frame")


# --- standard output closed or full ---------------------------------------------------------------


class Unwritable:
    def __init__(self, error: OSError):
        self.error = error

    def write(self, text: str) -> int:
        raise self.error

    def flush(self) -> None:
        pass


def _stub_synth(monkeypatch):
    monkeypatch.setitem(
        sys.modules,
        "facetorch.synthetic",
        types.SimpleNamespace(make_corpus=lambda *, seconds, size, fps, **_: _tiny_corpus(seconds, size, fps)),
    )


def test_a_full_stdout_is_one_error_line_and_a_closed_one_is_quiet(tmp_path, monkeypatch, capsys):
    import errno

    _stub_synth(monkeypatch)
    args = ["synth", str(tmp_path / "s"), "--seconds", "0.4", "--size", "32"]
    with monkeypatch.context() as m:
        m.setattr(sys, "stdout", Unwritable(OSError(errno.ENOSPC, "No space left on device")))
        assert main(args) == 2
    err = capsys.readouterr().err  # progress bars, then the one line
    assert err.endswith("\nfacetorch: error: cannot write to standard output: No space left on device\n"), err
    assert err.count("facetorch: error") == 1 and "Traceback" not in err
    with monkeypatch.context() as m:
        m.setattr(sys, "stdout", Unwritable(BrokenPipeError(errno.EPIPE, "Broken pipe")))
        assert main(args) == 141
    assert "error" not in capsys.readouterr().err
    assert load_corpus(tmp_path / "s").n_frames == 10  # the work was done before the summary


def test_a_reader_that_has_gone_ends_the_process_quietly(tmp_path):
    """In a real process, where the flush at interpreter exit would fail a second time."""
    import os
    import subprocess

    code = (
        "import sys, types, torch; from facetorch.io.corpus import Corpus; from facetorch.cli import main\n"
        "sys.modules['facetorch.synthetic'] = types.SimpleNamespace(make_corpus=lambda **k: Corpus("
        "frames=torch.zeros(2, 16, 16, 3, dtype=torch.uint8), fps=25.0, audio=torch.zeros(2560), "
        "landmarks=torch.zeros(2, 68, 2), valid=torch.ones(2, dtype=torch.bool)))\n"
        f"sys.exit(main(['synth', {str(tmp_path / 's')!r}]))"
    )
    read, write = os.pipe()
    os.close(read)
    try:
        done = subprocess.run(
            [sys.executable, "-c", code], stdout=write, stderr=subprocess.PIPE, text=True, timeout=120
        )
    finally:
        os.close(write)
    assert done.returncode == 141 and "Error" not in done.stderr and "error" not in done.stderr, done.stderr
