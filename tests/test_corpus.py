"""Corpus folders (exact round trips, atomic replacement), from_video on real clips, slicing."""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
import pytest
import soundfile as sf
import torch

from facetorch.errors import CorpusError, FacetorchWarning, InputError, LandmarkError, MediaError
from facetorch.io.audio import SAMPLE_RATE
from facetorch.io.corpus import Corpus, load_corpus, save_corpus
from facetorch.io.video import write_video


def _tone(seconds: float, hz: float = 220.0) -> torch.Tensor:
    t = torch.arange(round(seconds * SAMPLE_RATE), dtype=torch.float64) / SAMPLE_RATE
    return (0.4 * torch.sin(2 * math.pi * hz * t)).float()


def _small_corpus(t: int = 10, size: int = 64) -> Corpus:
    """Random-noise frames, a tone, random landmarks; frame 3 has NaN landmarks, frame 5 (if
    t > 5) is invalid with finite ones; nested meta with per-frame lists and time segments."""
    landmarks = torch.rand(t, 68, 2) * size
    landmarks[3, 10] = float("nan")
    valid = torch.ones(t, dtype=torch.bool)
    valid[[i for i in (3, 5) if i < t]] = False
    meta = {
        "speaker": 1,
        "truth": {"opening": [i / 10 for i in range(t)], "note": "per-frame lists are cut by slice"},
        "phones": [{"label": "a", "start": 0.0, "end": 0.1}, {"label": "m", "start": 0.1, "end": 0.4}],
        "words": [[0.0, 0.2, "am"], [0.2, 0.4, "on"]],
        "ticks": [[i / 25, (i + 1) / 25, "tick"] for i in range(t)],  # segments, one per frame
    }
    return Corpus(
        frames=torch.randint(0, 256, (t, size, size, 3), dtype=torch.uint8),
        fps=25.0,
        audio=_tone(t / 25),
        landmarks=landmarks,
        valid=valid,
        meta=meta,
    ).validate()


def _assert_same(a: Corpus, b: Corpus) -> None:
    assert torch.equal(a.frames, b.frames)
    assert torch.equal(a.audio, b.audio) and a.audio.dtype == torch.float32
    assert torch.equal(a.landmarks.isnan(), b.landmarks.isnan())
    assert torch.equal(a.landmarks.nan_to_num(-1), b.landmarks.nan_to_num(-1))
    assert torch.equal(a.valid, b.valid)
    assert (a.fps, a.layout, a.regions, a.meta, a.sample_rate) == (b.fps, b.layout, b.regions, b.meta, b.sample_rate)


def test_save_load_round_trip_is_exact(tmp_path):
    corpus = _small_corpus()
    save_corpus(corpus, tmp_path / "c")
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == [
        "audio.wav",
        "landmarks.npy",
        "meta.json",
        "video.mp4",
    ]
    meta = json.loads((tmp_path / "c" / "meta.json").read_text())
    assert (meta["fps"], meta["layout"], meta["n_frames"], meta["sample_rate"]) == (25.0, "ibug68", 10, SAMPLE_RATE)
    assert meta["invalid_indices"] == [3, 5] and meta["regions"]["mouth"] == list(range(48, 68))
    _assert_same(load_corpus(tmp_path / "c"), corpus)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]  # no temporary folder left


def test_frames_folder_of_pngs_loads_too(tmp_path):
    corpus = _small_corpus(t=4, size=32)
    save_corpus(corpus, tmp_path / "c")
    (tmp_path / "c" / "video.mp4").unlink()
    (tmp_path / "c" / "frames").mkdir()
    for i, frame in enumerate(corpus.frames.numpy()):
        cv2.imwrite(str(tmp_path / "c" / "frames" / f"{i:06d}.png"), frame[..., ::-1])  # cv2 is BGR
    _assert_same(load_corpus(tmp_path / "c"), corpus)


def test_stereo_44k_audio_wav_is_mixed_and_resampled_on_load(tmp_path):
    corpus = _small_corpus()
    save_corpus(corpus, tmp_path / "c")
    t = np.arange(round(0.4 * 44_100)) / 44_100
    tone = 0.4 * np.sin(2 * np.pi * 220 * t)
    sf.write(tmp_path / "c" / "audio.wav", np.stack([tone, tone], 1), 44_100, subtype="PCM_16")
    loaded = load_corpus(tmp_path / "c")
    assert loaded.audio.shape == corpus.audio.shape
    assert (loaded.audio[200:-200] - corpus.audio[200:-200]).abs().max() < 2e-3


def test_save_replaces_a_corpus_but_never_another_folder(tmp_path):
    first, second = _small_corpus(t=5), _small_corpus(t=8)
    save_corpus(first, tmp_path / "c")
    save_corpus(second, tmp_path / "c")
    _assert_same(load_corpus(tmp_path / "c"), second)
    other = tmp_path / "mine"
    other.mkdir()
    (other / "thesis.tex").write_text("precious")
    with pytest.raises(CorpusError, match="not a corpus folder"):
        save_corpus(first, other)
    assert [p.name for p in other.iterdir()] == ["thesis.tex"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c", "mine"]


def test_failed_save_leaves_the_old_corpus_and_no_temporary(tmp_path):
    save_corpus(_small_corpus(t=5), tmp_path / "c")
    bad = _small_corpus()
    bad.meta["when"] = object()
    with pytest.raises(CorpusError, match="JSON"):
        save_corpus(bad, tmp_path / "c")
    bad.meta = {"fps": 30}
    with pytest.raises(CorpusError, match="reserved"):
        save_corpus(bad, tmp_path / "c")
    with pytest.raises(MediaError, match="cannot write"):
        save_corpus(_small_corpus(), tmp_path / "no" / "such" / "folder")
    assert load_corpus(tmp_path / "c").n_frames == 5
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c"]


def test_load_refuses_incomplete_or_inconsistent_folders(tmp_path):
    with pytest.raises(CorpusError, match="no such corpus folder"):
        load_corpus(tmp_path / "nothing")
    save_corpus(_small_corpus(), tmp_path / "c")
    meta = json.loads((tmp_path / "c" / "meta.json").read_text())
    (tmp_path / "c" / "meta.json").write_text(json.dumps({**meta, "fps": 30.0}))
    with pytest.raises(CorpusError, match="25 fps, meta.json says 30"):
        load_corpus(tmp_path / "c")
    (tmp_path / "c" / "meta.json").write_text(json.dumps(meta))
    np.save(tmp_path / "c" / "landmarks.npy", np.zeros((9, 68, 2), np.float32))
    with pytest.raises(CorpusError, match="9 frames, the video has 10"):
        load_corpus(tmp_path / "c")
    sf.write(tmp_path / "c" / "audio.wav", np.array([0.0, np.nan], np.float32), SAMPLE_RATE, subtype="FLOAT")
    with pytest.raises(MediaError, match="audio.wav: audio holds 1 NaN"):
        load_corpus(tmp_path / "c")
    (tmp_path / "c" / "meta.json").unlink()
    with pytest.raises(CorpusError, match="missing meta.json"):
        load_corpus(tmp_path / "c")


def test_validate_names_the_problem():
    corpus = _small_corpus()
    corpus.audio = corpus.audio[:-2000]
    with pytest.raises(CorpusError, match="10 frames at 25.0 fps need 12800"):
        corpus.validate()
    corpus = _small_corpus()
    corpus.valid[3] = True  # frame 3 has a NaN landmark
    with pytest.raises(CorpusError, match="marked valid have NaN"):
        corpus.validate()


def test_slice_cuts_frames_audio_and_meta_in_step():
    corpus = _small_corpus()
    part = corpus.slice(0.12, 0.28)  # frames 3..6 (0.12 · 25 = 3, 0.28 · 25 = 7)
    # bitwise: a slice copies frames and samples, it computes nothing
    assert torch.equal(part.frames, corpus.frames[3:7]) and torch.equal(part.valid, corpus.valid[3:7])
    assert torch.equal(part.audio, corpus.audio[3 * 1280 : 7 * 1280])
    assert part.meta["truth"]["opening"] == corpus.meta["truth"]["opening"][3:7]
    assert part.meta["truth"]["note"] == corpus.meta["truth"]["note"]
    assert part.meta["phones"] == [{"label": "m", "start": 0.0, "end": pytest.approx(0.16)}]
    assert np.allclose([(a, b) for a, b, _ in part.meta["ticks"]], [(i / 25, (i + 1) / 25) for i in range(4)])
    assert part.meta["words"] == [[0.0, pytest.approx(0.08), "am"], [pytest.approx(0.08), pytest.approx(0.16), "on"]]
    assert part.meta["slice"] == pytest.approx([0.12, 0.28])
    assert part.validate() is part
    again = part.slice(0.04, 0.08)
    assert torch.equal(again.frames, corpus.frames[4:5]) and again.meta["slice"] == pytest.approx([0.16, 0.2])
    with pytest.raises(InputError, match="holds no frame"):
        corpus.slice(2.0, 3.0)


def test_slice_of_a_synthetic_corpus_keeps_its_ground_truth_in_step():
    synthetic = pytest.importorskip("facetorch.synthetic", reason="facetorch.synthetic not written yet")
    corpus = synthetic.make_corpus(seconds=2.0, size=64, speaker=0, seed=0, fps=25.0)
    part = corpus.slice(0.4, 1.2)
    truth, cut = corpus.meta["synthetic"], part.meta["synthetic"]
    assert cut["controls"]["opening"] == truth["controls"]["opening"][10:30]
    assert cut["phones"][0][0] == 0.0 and cut["phones"][-1][1] == pytest.approx(0.8)
    inside = [p for p in truth["phones"] if 0.4 < p[0] and p[1] < 1.2]
    shifted = cut["phones"][1:-1]
    assert [x for _, _, x in shifted] == [x for _, _, x in inside]
    assert np.allclose([(a + 0.4, b + 0.4) for a, b, _ in shifted], [(a, b) for a, b, _ in inside])


def test_from_video_on_a_real_clip(real):
    landmarks = np.load(real / "landmarks" / "WDA_KatieHill_000.dlib68.npy")
    landmarks[[7, 50, 51]] = np.nan  # the detector found every face here: lose three
    corpus = Corpus.from_video(real / "video" / "WDA_KatieHill_000.mp4", landmarks)
    assert corpus.n_frames == 200 and corpus.fps == 25.0 and corpus.size == (512, 512)
    assert corpus.sample_rate == SAMPLE_RATE and corpus.audio.dtype == torch.float32 and corpus.audio.ndim == 1
    assert abs(corpus.audio.shape[0] - 8 * SAMPLE_RATE) <= SAMPLE_RATE / 25
    assert corpus.meta["invalid_frames"] == 3 and (~corpus.valid).nonzero().flatten().tolist() == [7, 50, 51]
    assert corpus.landmarks.dtype == torch.float32 and corpus.layout == "ibug68"


def test_from_video_takes_the_30fps_clip_whose_sound_stops_early_at_the_common_length(real):
    """Its 199 frames at 30 fps last 6.63 s, its AAC track 6.58 s: 1.7 frames short, within the
    tolerance: the two frames the sound does not reach are dropped, with a warning saying so.
    (That ``read_video`` keeps its 30 fps is in test_video.)"""
    path = real / "video" / "retalking_face_4_30fps.mp4"
    marks = torch.arange(199, dtype=torch.float32)[:, None, None].expand(199, 68, 2)
    with pytest.warns(FacetorchWarning, match=r"audio ends 0.06 s before the video .* first 197 frames \(dropped 2\)"):
        corpus = Corpus.from_video(path, marks)
    assert corpus.n_frames == 197 and corpus.landmarks[-1, 0, 0] == 196
    assert corpus.audio.shape[0] == round(197 / 30 * SAMPLE_RATE) and corpus.clips[0].end == 197


def test_from_video_carries_landmarks_of_a_vfr_clip_through_the_resampling(real):
    path = real / "video" / "retalking_face_1_vfr.mp4"
    decoded = torch.arange(135, dtype=torch.float32)[:, None, None].expand(135, 68, 2)  # frame number
    corpus = Corpus.from_video(path, decoded)
    assert corpus.fps == 30.0 and corpus.n_frames == 183 and corpus.meta["resampled_from_frames"] == 135
    number = corpus.landmarks[:, 0, 0]
    assert number[0] == 0 and number[-1] == 134 and bool((torch.diff(number) >= 0).all())
    assert corpus.audio.shape[0] == round(183 / 30 * SAMPLE_RATE)
    with pytest.raises(LandmarkError, match=r"has 150 frames, video .* has 183 \(135 decoded"):
        Corpus.from_video(path, np.zeros((150, 68, 2)))


@pytest.mark.parametrize(
    ("shape", "match"),
    [
        ((200, 68, 3), r"shape \(T, L, 2\)"),
        ((200, 67, 2), "67 points per frame, layout ibug68 has 68"),
        ((190, 68, 2), "has 190 frames, video .* has 200"),
    ],
)
def test_from_video_refuses_landmarks_of_the_wrong_shape(real, tmp_path, shape, match):
    path = tmp_path / "L.npy"
    np.save(path, np.zeros(shape, np.float32))
    with pytest.raises(LandmarkError, match=match) as err:
        Corpus.from_video(real / "video" / "WDA_KatieHill_000.mp4", path)
    assert str(path) in str(err.value)


def _clip(tmp_path, audio_seconds: float, frames: int = 50):
    path = tmp_path / "clip.mp4"
    write_video(path, torch.zeros(frames, 32, 32, 3, dtype=torch.uint8), _tone(audio_seconds), fps=25.0)
    return path


def test_audio_short_by_under_a_frame_is_padded(tmp_path):
    corpus = Corpus.from_video(_clip(tmp_path, 2.0 - 0.5 / 25), np.zeros((50, 68, 2)))
    assert corpus.audio.shape[0] == 2 * SAMPLE_RATE
    assert bool((corpus.audio[-320:] == 0).all()) and corpus.audio[:-1000].abs().max() > 0.3


def test_audio_ending_well_before_the_video_is_an_error(tmp_path):
    path = _clip(tmp_path, 1.0)
    with pytest.raises(MediaError, match=r"audio ends 1.00 s before the video") as err:
        Corpus.from_video(path, np.zeros((50, 68, 2)))
    assert str(path) in str(err.value)


@pytest.mark.parametrize("what", ["video", "landmarks"])
def test_from_video_missing_files(real, tmp_path, what):
    video = real / "video" / "WDA_KatieHill_000.mp4" if what == "landmarks" else tmp_path / "none.mp4"
    landmarks = tmp_path / "none.npy" if what == "landmarks" else real / "landmarks" / "WDA_KatieHill_000.dlib68.npy"
    with pytest.raises(MediaError if what == "video" else LandmarkError, match="no such") as err:
        Corpus.from_video(video, landmarks)
    assert "none." in str(err.value)


def _unreadable_landmarks(path):
    """Files a user might pass as landmarks by mistake, and what the error must say of each."""
    np.save(path / "ok.npy", np.zeros((50, 68, 2), np.float32))
    whole = (path / "ok.npy").read_bytes()
    (path / "truncated.npy").write_bytes(whole[: len(whole) // 2])
    (path / "header.npy").write_bytes(whole[:20])
    (path / "text.npy").write_text("hello\n")
    np.save(path / "objects.npy", np.array([{"frame": 0}], dtype=object), allow_pickle=True)
    (path / "folder.npy").mkdir()
    return {
        "truncated": "truncated or corrupt",
        "header": "not a .npy array file",
        "text": "not a .npy array file",
        "objects": "holds Python objects",
        "folder": "is a folder",
    }


def test_from_video_says_what_an_unreadable_landmarks_file_is(tmp_path):
    clip = _clip(tmp_path, 2.0)
    for stem, message in _unreadable_landmarks(tmp_path).items():
        path = tmp_path / f"{stem}.npy"
        with pytest.raises(LandmarkError, match=message) as err:
            Corpus.from_video(clip, path)
        text = str(err.value)
        assert str(path) in text and "\n" not in text and "unsafe" not in text and "allow_pickle" not in text
    assert Corpus.from_video(clip, tmp_path / "ok.npy").n_frames == 50
