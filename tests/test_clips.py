"""Corpora of many clips: boundaries kept on disk and in training, multi-video import, selection."""

from __future__ import annotations

import argparse
import copy
import json
import math

import numpy as np
import pytest
import torch

from facetorch import cli, commands
from facetorch.appearance.hierarchy import Hierarchy
from facetorch.errors import CorpusError, InputError
from facetorch.io.audio import SAMPLE_RATE
from facetorch.io.clips import Clip
from facetorch.io.corpus import LENGTH_TOLERANCE, Corpus, clip_names, load_corpus, save_corpus
from facetorch.io.video import write_video
from facetorch.pairs import paired_runs
from facetorch.speech.speech_model import SpeechModel
from facetorch.synthetic import make_corpus


def _tone(seconds: float, hz: float) -> torch.Tensor:
    t = torch.arange(round(seconds * SAMPLE_RATE), dtype=torch.float64) / SAMPLE_RATE
    return (0.4 * torch.sin(2 * math.pi * hz * t)).float()


def _noise_corpus(t: int, seed: int, name: str | None = None) -> Corpus:
    g = torch.Generator().manual_seed(seed)
    meta = {
        "speaker": 1,
        "seed": seed,
        "opening": [float(i) for i in range(t)],
        "words": [[0.0, t / 50, f"w{seed}"], [t / 50, t / 25, f"v{seed}"]],
    }
    if name:
        meta["source"] = f"/data/{name}.mp4"
    valid = torch.ones(t, dtype=torch.bool)
    valid[1] = False
    return Corpus(
        frames=torch.randint(0, 256, (t, 16, 24, 3), dtype=torch.uint8, generator=g),
        fps=25.0,
        audio=_tone(t / 25, 200.0 + 50 * seed),
        landmarks=torch.rand(t, 68, 2, generator=g) * 16,
        valid=valid,
        meta=meta,
    ).validate()


def test_two_clips_survive_save_and_load_with_their_boundaries(tmp_path):
    a, b = _noise_corpus(10, 0, "first"), _noise_corpus(7, 1, "second")
    both = Corpus.concatenate([a, b])
    assert [(c.name, c.start, c.end, c.source) for c in both.clips] == [
        ("first", 0, 10, "/data/first.mp4"),
        ("second", 10, 17, "/data/second.mp4"),
    ]
    # meta joined: equal values kept, per-frame lists and time segments laid end to end, the rest dropped
    assert both.meta["speaker"] == 1 and "seed" not in both.meta and "source" not in both.meta
    assert both.meta["opening"] == a.meta["opening"] + b.meta["opening"]
    assert both.meta["words"][2] == [10 / 25, 10 / 25 + 7 / 50, "w1"]
    loaded = load_corpus(save_corpus(both, tmp_path / "c"))
    assert loaded.clips == both.clips and loaded.meta == both.meta
    assert torch.equal(loaded.frames, both.frames) and torch.equal(loaded.audio, both.audio)
    assert json.loads((tmp_path / "c" / "meta.json").read_text())["format_version"] == 2
    # each clip's audio and frames come back as the clip alone had them (bitwise: a lossless round trip)
    for i, part in enumerate((a, b)):
        alone = loaded.select_clips([i])
        assert torch.equal(alone.frames, part.frames) and torch.equal(alone.valid, part.valid)
        assert torch.equal(loaded.clip_audio(i), part.audio) and alone.clips[0].name == part.clips[0].name
    assert [c.name for c in loaded.select_clips([1, 0]).clips] == ["second", "first"]


def _assert_same_corpus(a: Corpus, b: Corpus) -> None:
    assert a.clips == b.clips and a.meta == b.meta and (a.fps, a.size, a.layout) == (b.fps, b.size, b.layout)
    for name in ("frames", "audio", "landmarks", "valid"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name


def test_loading_some_clips_equals_selecting_them_from_the_whole(tmp_path):
    parts = [_noise_corpus(10, 0, "a"), _noise_corpus(7, 1, "b"), _noise_corpus(9, 2, "c")]
    folder = save_corpus(Corpus.concatenate(parts), tmp_path / "c")
    whole = load_corpus(folder)
    assert clip_names(folder) == ["a", "b", "c"]
    for which in ([2, 0], [1], [0, 1, 2], [1, 1], slice(1, None), [-1]):
        some = load_corpus(folder, clips=which)
        _assert_same_corpus(some, whole.select_clips(which))
        assert some.frames.is_contiguous() and some.frames.shape[0] == some.landmarks.shape[0]
    with pytest.raises(InputError, match="clip 3 does not exist; the corpus has 3"):
        load_corpus(folder, clips=[0, 3])
    with pytest.raises(InputError, match="no clip chosen"):
        load_corpus(folder, clips=[])
    # a version 1 folder is one clip ("clip": the joined corpus has no single source)
    meta = json.loads((folder / "meta.json").read_text())
    old = {k: v for k, v in meta.items() if k not in ("format_version", "clips")}
    (folder / "meta.json").write_text(json.dumps(old))
    assert clip_names(folder) == ["clip"]
    _assert_same_corpus(load_corpus(folder, clips=[0]), load_corpus(folder).select_clips([0]))


def test_slicing_a_corpus_of_clips_keeps_the_clips_it_overlaps():
    both = Corpus.concatenate([_noise_corpus(10, 0, "a"), _noise_corpus(10, 1, "b"), _noise_corpus(10, 2, "c")])
    part = both.slice(0.2, 0.8)  # frames 5 … 19
    assert [(c.name, c.start, c.end) for c in part.clips] == [("a", 0, 5), ("b", 5, 15)]
    assert torch.equal(part.frames, both.frames[5:20])
    assert [c.name for c in both.select_clips(slice(1, None)).clips] == ["b", "c"]


def test_clip_names_met_again_are_numbered_and_bad_clips_are_refused():
    same = Corpus.concatenate([_noise_corpus(5, 0), _noise_corpus(5, 1), _noise_corpus(5, 2)])
    assert [c.name for c in same.clips] == ["clip", "clip#2", "clip#3"]
    with pytest.raises(CorpusError, match="clips must tile the frames"):
        Corpus(**{**same.__dict__, "clips": [Clip("x", 0, 7), Clip("y", 8, 15)]}).validate()
    with pytest.raises(InputError, match="clip 3 does not exist; the corpus has 3"):
        same.select_clips([0, 3])
    small = _noise_corpus(5, 0)
    small.frames = small.frames[:, :8]
    with pytest.raises(CorpusError, match=r"clip and clip differ in frame size \(24x16 vs 24x8\)"):
        Corpus.concatenate([_noise_corpus(5, 1), small])


def test_a_version_1_folder_loads_as_one_clip_and_a_later_version_is_refused(tmp_path):
    folder = save_corpus(_noise_corpus(10, 0, "talk"), tmp_path / "c")
    meta = json.loads((folder / "meta.json").read_text())
    old = {k: v for k, v in meta.items() if k not in ("format_version", "clips")}  # what version 1 wrote
    (folder / "meta.json").write_text(json.dumps(old))
    loaded = load_corpus(folder)
    assert loaded.clips == [Clip("talk", 0, 10, "/data/talk.mp4")]
    (folder / "meta.json").write_text(json.dumps({**meta, "format_version": 3}))
    with pytest.raises(CorpusError, match=r"c: corpus format version 3, this facetorch reads versions 1, 2"):
        load_corpus(folder)


def _subset(hierarchy, frames: torch.Tensor):
    """The hierarchy with other training frames (its models unchanged)."""
    other = copy.deepcopy(hierarchy)
    other.training_frames = frames
    return other


def test_no_training_pair_crosses_a_clip_boundary():
    """A corpus whose second clip is another recording (another utterance's speech under the
    same speaker's face) gives exactly the pairs of the two clips taken alone; the same frames
    taken as one recording do not (so the comparison can fail)."""
    a = make_corpus(seconds=2.0, size=64, speaker=0, seed=0)
    b = make_corpus(seconds=2.0, size=64, speaker=0, seed=1)
    b.audio = make_corpus(seconds=2.0, size=64, speaker=0, seed=2).audio
    both = Corpus.concatenate([a, b])
    hierarchy = Hierarchy.fit(both, leaves=("mouth",))
    used, n, mouth = hierarchy.training_frames, a.n_frames, hierarchy["mouth"]
    speech = SpeechModel.fit([a.audio, b.audio])
    joined = paired_runs(both, hierarchy, speech, mouth)
    alone = [
        paired_runs(part, _subset(hierarchy, frames), speech, mouth)
        for part, frames in ((a, used[used < n]), (b, used[used >= n] - n))
    ]
    for got, want in zip(joined, (x + y for x, y in zip(*alone, strict=True)), strict=True):
        assert len(got) == len(want) >= 2
        for g, w in zip(got, want, strict=True):
            torch.testing.assert_close(g, w, rtol=0, atol=1e-5)
    one = paired_runs(Corpus(**{**both.__dict__, "clips": []}), hierarchy, speech, mouth)
    assert len(one[0]) < len(joined[0]) or not all(
        torch.allclose(g, w, atol=1e-3) for g, w in zip(one[2], joined[2], strict=False)
    )


def _video(path, frames: int, size: tuple[int, int] = (32, 32), fps: float = 25.0, audio_frames: float | None = None):
    audio = None if audio_frames == 0 else _tone((frames if audio_frames is None else audio_frames) / fps, 220.0)
    write_video(path, torch.full((frames, *size, 3), 90, dtype=torch.uint8), audio, fps=fps)
    return path


def _landmarks(folder, stem: str, frames: int, suffix: str = ".npy"):
    folder.mkdir(exist_ok=True)
    np.save(folder / f"{stem}{suffix}", np.full((frames, 68, 2), 8.0, np.float32))


def _clips_folder(tmp_path, n: int = 3, frames: int = 10):
    videos, marks = tmp_path / "videos", tmp_path / "marks"
    videos.mkdir()
    for i in range(n):
        _video(videos / f"c{i}.mp4", frames + i)
        _landmarks(marks, f"c{i}", frames + i, ".dlib68.npy" if i % 2 else ".npy")
    (videos / "notes.txt").write_text("not a video")
    return videos, marks


def test_grid_clips_import_whole_with_their_mp2_sound(real):
    """GRID's MPEG-1 program streams: 75 frames and 2.98 s of MP2 sound, the last MP2 frame
    included (the stream's duration ends at its start), so no frame is dropped."""
    grid = real.parent / "grid_s1"
    videos = sorted((grid / "video").glob("*.mpg"))[:2]
    corpus = Corpus.from_videos(videos, grid / "landmarks")
    assert [(c.name, c.n_frames) for c in corpus.clips] == [(v.stem, 75) for v in videos]
    assert corpus.clips[1].start == 75 and corpus.audio.shape[0] == 150 * SAMPLE_RATE // 25
    # the 0.022 s (704 samples) of padding: written as zeros, so exactly zero (bitwise is the contract)
    assert float(corpus.clip_audio(0)[-600:].abs().max()) == 0.0
    assert float(corpus.clip_audio(0)[-2000:-800].abs().max()) > 0.0  # ... and the sound up to it


def test_import_of_a_folder_of_videos_makes_one_clip_each(tmp_path, capsys):
    videos, marks = _clips_folder(tmp_path)
    assert cli.main(["import", str(videos), "--landmarks", str(marks), "-o", str(tmp_path / "c")]) == 0
    assert "wrote" in capsys.readouterr().out
    corpus = load_corpus(tmp_path / "c")
    assert [(c.name, c.start, c.end) for c in corpus.clips] == [("c0", 0, 10), ("c1", 10, 21), ("c2", 21, 33)]
    assert corpus.clips[1].source == str(videos / "c1.mp4")
    assert corpus.audio.shape[0] == 33 * SAMPLE_RATE // 25


def _one_error_line(capsys, *parts: str) -> None:
    """One error line (after any progress bars) holding each of ``parts``."""
    out, err = capsys.readouterr()
    assert out == "" and err.endswith("\n") and err.count("facetorch: error: ") == 1 and "Traceback" not in err, err
    line = err.splitlines()[-1]
    assert line.startswith("facetorch: error: ") and all(p in line for p in parts), err


@pytest.mark.parametrize("problem", ["no sound", "no landmarks", "frame rate", "frame size", "corrupt"])
def test_import_refuses_a_bad_clip_among_several_in_one_line_naming_it(tmp_path, capsys, problem):
    videos, marks = _clips_folder(tmp_path)
    bad = videos / "c1.mp4"
    named = [str(bad)]
    if problem == "no sound":
        _video(bad, 11, audio_frames=0)
    elif problem == "no landmarks":
        (marks / "c1.dlib68.npy").unlink()
        named.append(str(marks))
    elif problem == "frame rate":
        _video(bad, 11, fps=30.0)
        named.append(str(videos / "c0.mp4"))
    elif problem == "frame size":
        _video(bad, 11, size=(32, 48))
        named.append(str(videos / "c0.mp4"))
    else:
        bad.write_bytes(bad.read_bytes()[:300])
    out = tmp_path / "c"
    assert cli.main(["import", str(videos), "--landmarks", str(marks), "-o", str(out)]) == 2
    _one_error_line(capsys, *named)
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["marks", "videos"]


@pytest.mark.parametrize("side", ["short", "long"])
def test_sound_a_few_frames_off_is_taken_at_the_common_length_with_a_note(tmp_path, capsys, side):
    off = LENGTH_TOLERANCE - 0.5
    video = _video(tmp_path / "v.mp4", 20, audio_frames=20 - off if side == "short" else 20 + off)
    _landmarks(tmp_path / "m", "v", 20)
    assert cli.main(["import", str(video), "--landmarks", str(tmp_path / "m"), "-o", str(tmp_path / "c")]) == 0
    err = capsys.readouterr().err
    notes = [line for line in err.splitlines() if line.startswith("facetorch: note: ")]
    assert len(notes) == 1 and str(video) in notes[0], err
    corpus = load_corpus(tmp_path / "c")
    # short: the frames the sound does not reach are dropped (AAC's 1024-sample frames may give a little more sound)
    assert corpus.n_frames == (20 if side == "long" else pytest.approx(20 - off, abs=1))
    assert corpus.audio.shape[0] == corpus.n_frames * SAMPLE_RATE // 25


@pytest.mark.parametrize("side", ["short", "long"])
def test_sound_further_off_is_refused(tmp_path, capsys, side):
    off = LENGTH_TOLERANCE + 1.5
    video = _video(tmp_path / "v.mp4", 20, audio_frames=20 - off if side == "short" else 20 + off)
    _landmarks(tmp_path / "m", "v", 20)
    assert cli.main(["import", str(video), "--landmarks", str(tmp_path / "m"), "-o", str(tmp_path / "c")]) == 2
    _one_error_line(capsys, str(video), "before the video" if side == "short" else "past the end of the video")
    assert not (tmp_path / "c").exists()


def test_the_command_line_states_the_library_tolerance():
    assert cli.LENGTH_TOLERANCE == LENGTH_TOLERANCE


def _selection(corpus_dir, held_out: bool, **given) -> list[str]:
    args = argparse.Namespace(
        **{"corpus": str(corpus_dir), "range": None, "clips": None, "holdout_every": None, **given}
    )
    return [c.name for c in commands._load_range(args, held_out).clips]


def test_clips_and_holdout_every_select_complementary_clips(tmp_path):
    parts = [_noise_corpus(4, i, f"u{i}") for i in range(7)]
    folder = save_corpus(Corpus.concatenate(parts), tmp_path / "c")
    everything = [f"u{i}" for i in range(7)]
    assert _selection(folder, False, clips=(2, 5)) == ["u2", "u3", "u4"]
    assert _selection(folder, False, clips=(5, None)) == ["u5", "u6"]
    train, test = _selection(folder, False, holdout_every=3), _selection(folder, True, holdout_every=3)
    assert test == ["u2", "u5"] and sorted(train + test) == everything
    assert _selection(folder, True, clips=(0, 4), holdout_every=2) == ["u1", "u3"]
    with pytest.raises(InputError, match="goes past its 7 clips"):
        _selection(folder, False, clips=(3, 9))
    with pytest.raises(argparse.ArgumentTypeError):
        cli._clip_range("4:2")
