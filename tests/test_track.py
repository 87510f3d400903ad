"""The AAM tracker: synthetic ground truth, the objective's gradient, real refinement, keyframe errors, CLI."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from facetorch.cli import main
from facetorch.errors import FitError, InputError, LandmarkError
from facetorch.io.corpus import Corpus
from facetorch.io.video import read_video, write_video
from facetorch.track import TrackerModel, load_keyframes, select_keyframes, track


def _errors(result, truth: torch.Tensor) -> torch.Tensor:
    """(T,) mean landmark error per frame, pixels."""
    return (result.landmarks - truth).norm(dim=-1).mean(-1)


def test_tracks_the_synthetic_speaker_from_5_keyframes_within_a_pixel(synth):
    corpus = synth(seconds=2.0, size=128)
    truth = corpus.landmarks
    keys = select_keyframes(truth, 5)  # varied frames, as a user would pick them
    frames = corpus.frames.clone()
    broken = 30  # a frame of noise: the fit must fail there, and the tracker recover after it
    assert broken not in keys.tolist()
    frames[broken] = torch.randint(0, 256, frames[broken].shape, dtype=torch.uint8)
    result = track(frames, keys, truth[keys])
    error = _errors(result, truth)
    tracked = torch.ones(corpus.n_frames, dtype=torch.bool)
    tracked[keys] = False
    tracked[broken] = False
    assert float(error[tracked].mean()) < 1.0
    assert torch.equal(result.landmarks[keys], truth[keys])  # keyframes are kept as given
    assert bool(result.failed[broken]) and int(result.failed.sum()) <= 2
    assert float(error[broken + 2 :].mean()) < 1.0  # recovered


def test_simplex_tracks_too(synth):
    corpus = synth(seconds=1.0, size=64)
    keys = select_keyframes(corpus.landmarks, 5)
    result = track(corpus.frames, keys, corpus.landmarks[keys], method="simplex")
    rest = torch.ones(corpus.n_frames, dtype=torch.bool)
    rest[keys] = False
    assert float(_errors(result, corpus.landmarks)[rest].mean()) < 1.0 and result.method == "simplex"


def _model(synth) -> tuple[TrackerModel, torch.Tensor, torch.Tensor]:
    corpus = synth(seconds=1.0, size=64)
    keys = torch.tensor([0, 6, 12, 18, 24])
    return TrackerModel.fit(corpus.frames[keys], corpus.landmarks[keys]).double(), corpus.frames, corpus.landmarks


def test_parameters_and_landmarks_round_trip(synth):
    model, _, _ = _model(synth)
    params = torch.randn(3, 3 + model.n_modes, dtype=torch.float64)
    assert torch.allclose(model.params(model.landmarks(params)), params, atol=1e-8)


def test_objective_gradient_through_the_warp_matches_finite_differences(synth):
    model, frames, landmarks = _model(synth)
    grey, points = model.crop(frames[3], landmarks[3])
    grey = grey.double()
    guide = points.double() + 0.7
    x = model.params(points.double()[None]).requires_grad_(True)

    def energy(p):
        return model.objective(grey, p, 1e-3, guide, 1e-2, 0.5)

    energy(x).sum().backward()
    step = 1e-5
    numeric = torch.stack(
        [
            (energy(x.detach() + step * e) - energy(x.detach() - step * e)).squeeze() / (2 * step)
            for e in torch.eye(x.shape[1], dtype=torch.float64)[:, None]
        ]
    )
    assert torch.allclose(x.grad[0], numeric, rtol=1e-4, atol=1e-9)


def _jitter(points: torch.Tensor) -> float:
    """Mean |second difference| over time of the mouth points (48-67), pixels."""
    mouth = points[:, 48:68]
    return float((mouth[2:] - 2 * mouth[1:-1] + mouth[:-2]).norm(dim=-1).mean())


def test_refinement_lowers_dlib_jitter_on_a_real_clip_and_stays_near_it(real):
    # the first 40 frames (1.6 s) of the 512 px clip, to keep the test fast; the tracker
    # works on a crop resized to ~3000 face pixels, so resolution costs only the crop
    frames, _, _ = read_video(real / "video" / "WDA_KatieHill_000.mp4")
    dlib = torch.from_numpy(np.load(real / "landmarks" / "WDA_KatieHill_000.dlib68.npy"))
    frames, dlib = frames[:40], dlib[:40]
    keys = select_keyframes(dlib, 20)
    result = track(frames, keys, dlib[keys], refine=dlib)
    distance = (result.landmarks - dlib).norm(dim=-1)
    assert _jitter(result.landmarks) < _jitter(dlib)
    assert float(distance.mean()) < 2.0
    assert not bool(result.failed.any())


def test_select_keyframes_picks_the_extremes_and_skips_missing_frames():
    base = torch.randn(1, 10, 2, dtype=torch.float64) * 10
    shapes = base.repeat(30, 1, 1)
    shapes[7, :3] += 4.0
    shapes[19, 5:] -= 4.0
    shapes[11] = float("nan")
    picked = select_keyframes(shapes, 3).tolist()
    assert 7 in picked and 19 in picked and 11 not in picked and picked == sorted(picked)
    with pytest.raises(LandmarkError, match="cannot select 40"):
        select_keyframes(shapes, 40)


def test_select_keyframes_never_repeats_a_frame_on_near_static_footage():
    """10 frames of 2 shapes, 3 keyframes asked: one frame of each shape, not a repeat (which
    ``track`` refuses); a single shape cannot give varied keyframes."""
    g = torch.Generator().manual_seed(0)
    shapes = (torch.randn(1, 68, 2, generator=g) * 8 + 48).repeat(10, 1, 1)
    shapes[5:] += torch.randn(68, 2, generator=g)
    for k in (3, 10):
        picked = select_keyframes(shapes, k)
        assert len(picked) == 2 and int(picked[0]) < 5 <= int(picked[1])
    frames = torch.randint(0, 256, (1, 96, 96, 3), generator=g, dtype=torch.uint8).repeat(10, 1, 1, 1)
    keys = select_keyframes(shapes, 3)
    assert track(frames, keys, shapes[keys], refine=shapes).landmarks.shape == (10, 68, 2)
    every = torch.randn(6, 68, 2, generator=g, dtype=torch.float64)
    assert select_keyframes(every, 6).tolist() == list(range(6))  # all shapes distinct: every frame
    assert select_keyframes(shapes[:5], 1).numel() == 1
    with pytest.raises(LandmarkError, match="the 5 annotated frames all have the same shape"):
        select_keyframes(shapes[:5], 2)


def _keyframes(path, frames, landmarks) -> None:
    np.savez(path, frames=np.asarray(frames), landmarks=np.asarray(landmarks, dtype=np.float32))


@pytest.mark.parametrize(
    "frames, landmarks, message",
    [
        ([0, 5], np.full((2, 5, 2), 10.0), r"'landmarks' must be \(K, 68, 2\)"),  # another layout
        ([0, 30], np.full((2, 68, 2), 10.0), "keyframe 30 is outside the video's 25 frames"),
        ([0, 0], np.full((2, 68, 2), 10.0), "repeated"),
        ([0, 5, 9], np.full((2, 68, 2), 10.0), "3 keyframes but landmarks of shape"),
        ([0, 5], np.full((2, 68, 2), 90.0), "outside the 64x64 frame"),
        ([0.0, 5.0], np.full((2, 68, 2), 10.0), "'frames' must be a \\(K,\\) integer array"),
    ],
)
def test_bad_keyframes_are_one_line_errors_naming_the_file(tmp_path, frames, landmarks, message):
    path = tmp_path / "keys.npz"
    _keyframes(path, frames, landmarks)
    with pytest.raises(LandmarkError, match=message) as info:
        load_keyframes(path, 25, (64, 64))
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_a_keyframes_file_alone_is_checked_for_all_but_the_video(tmp_path):
    path = tmp_path / "keys.npz"
    _keyframes(path, [0, 30], np.full((2, 68, 2), 90.0))  # beyond a 25-frame, 64 px video: fine alone
    frames, marks = load_keyframes(path)
    assert frames.tolist() == [0, 30] and marks.shape == (2, 68, 2)
    with pytest.raises(LandmarkError, match="outside the video's 25 frames"):
        load_keyframes(path, 25, (64, 64))
    for frames, landmarks, message in (
        ([0, 0], np.full((2, 68, 2), 10.0), "repeated"),
        ([-1, 5], np.full((2, 68, 2), 10.0), "negative"),
        ([0, 5], np.full((2, 68, 2), np.nan), "not finite"),
        ([0], np.full((1, 68, 2), 10.0), "at least 2 keyframes"),
    ):
        _keyframes(path, frames, landmarks)
        with pytest.raises(LandmarkError, match=message) as info:
            load_keyframes(path)
        assert str(path) in str(info.value)
    with pytest.raises(InputError, match="both n_frames and size"):
        load_keyframes(path, 25)


def test_keyframes_file_missing_or_incomplete(tmp_path):
    with pytest.raises(LandmarkError, match="no such keyframes file"):
        load_keyframes(tmp_path / "none.npz", 25, (64, 64))
    np.savez(tmp_path / "half.npz", frames=np.arange(2))
    with pytest.raises(LandmarkError, match="lacks the array 'landmarks'"):
        load_keyframes(tmp_path / "half.npz", 25, (64, 64))


def test_every_byte_of_a_keyframes_file_flipped_is_refused_in_one_line_or_read(tmp_path):
    """Each byte inverted in turn (headers, sizes, CRCs, data): a LandmarkError naming the file, or
    keyframes read (a flip in the data changes a landmark or a frame number, not the shapes)."""
    _keyframes(tmp_path / "keys.npz", [0, 5], np.full((2, 68, 2), 10.0))
    whole = (tmp_path / "keys.npz").read_bytes()
    refused = 0
    for i in range(len(whole)):
        path = tmp_path / "flipped.npz"
        path.write_bytes(whole[:i] + bytes([whole[i] ^ 0xFF]) + whole[i + 1 :])
        try:
            frames, marks = load_keyframes(path, 25, (64, 64))
        except LandmarkError as e:
            assert str(path) in str(e) and "\n" not in str(e), i
            refused += 1
        else:
            assert frames.shape == (2,) and marks.shape == (2, 68, 2), i
    assert refused > len(whole) // 2  # most bytes are structure, not data


def test_keyframes_file_of_another_kind_says_so(tmp_path):
    _keyframes(tmp_path / "keys.npz", [0, 5], np.full((2, 68, 2), 10.0))
    whole = (tmp_path / "keys.npz").read_bytes()
    (tmp_path / "truncated.npz").write_bytes(whole[: len(whole) // 2])
    member = whole.index(b"NUMPY", whole.index(b"landmarks.npy")) + 200  # in the landmarks' data: fails its CRC
    (tmp_path / "crc.npz").write_bytes(whole[:member] + bytes([whole[member] ^ 0xFF]) + whole[member + 1 :])
    (tmp_path / "text.npz").write_text("hello\n")
    (tmp_path / "folder.npz").mkdir()
    np.save(tmp_path / "array.npy", np.zeros((2, 68, 2)))
    cases = {
        "truncated.npz": "not a .npz keyframes file",
        "crc.npz": "unreadable keyframes file .*CRC",
        "text.npz": "not a .npz keyframes file",
        "folder.npz": "is a folder",
        "array.npy": "not a .npz keyframes file",
    }
    for name, message in cases.items():
        with pytest.raises(LandmarkError, match=message) as info:
            load_keyframes(tmp_path / name, 25, (64, 64))
        assert str(tmp_path / name) in str(info.value) and "pickle" not in str(info.value)
    assert load_keyframes(tmp_path / "keys.npz", 25, (64, 64))[0].tolist() == [0, 5]


def test_unknown_method_and_too_few_keyframes(synth):
    corpus = synth(seconds=1.0, size=64)
    with pytest.raises(InputError, match="method must be one of"):
        track(corpus.frames, torch.tensor([0, 5]), corpus.landmarks[[0, 5]], method="newton")
    with pytest.raises(LandmarkError, match="at least 2 keyframes"):
        track(corpus.frames, torch.tensor([3]), corpus.landmarks[[3]])


def test_flat_keyframes_are_a_fit_error(synth):
    """Flat grey keyframes: their textures differ only by the warp's float32 rounding, which is
    no texture variation (no noise basis for the tracker); any real texture gives a model."""
    g = torch.Generator().manual_seed(0)
    landmarks = torch.rand(68, 2, generator=g) * 30 + 17 + torch.randn(4, 68, 2, generator=g)
    flat = torch.full((4, 64, 64, 3), 128, dtype=torch.uint8)
    with pytest.raises(FitError, match="keyframe textures do not vary"):
        TrackerModel.fit(flat, landmarks)
    corpus = synth(seconds=0.4, size=64)
    keys = select_keyframes(corpus.landmarks, 4)
    assert TrackerModel.fit(corpus.frames[keys], corpus.landmarks[keys]).texture_basis.shape[1] >= 2


def test_cli_track_writes_landmarks_that_import_accepts(tmp_path, synth, capsys):
    corpus = synth(seconds=1.0, size=64)
    video = tmp_path / "talk.mp4"
    write_video(video, corpus.frames, corpus.audio, fps=corpus.fps, lossless=True)
    keys = [0, 8, 16, 24]
    _keyframes(tmp_path / "keys.npz", keys, corpus.landmarks[keys].numpy())
    out = tmp_path / "talk.npy"
    assert main(["track", str(video), "--keyframes", str(tmp_path / "keys.npz"), "-o", str(out)]) == 0
    summary = capsys.readouterr().out
    assert "25 frames from 4 keyframes" in summary and "failed frames" in summary
    landmarks = np.load(out)
    assert landmarks.shape == (25, 68, 2) and landmarks.dtype == np.float32
    assert float(np.nanmean(np.linalg.norm(landmarks - corpus.landmarks.numpy(), axis=-1))) < 1.0
    imported = Corpus.from_video(video, out)
    assert imported.n_frames == 25 and torch.allclose(imported.landmarks, torch.from_numpy(landmarks), equal_nan=True)


def test_cli_track_refuses_a_damaged_keyframes_file_before_decoding_the_video(tmp_path, synth, capsys):
    corpus = synth(seconds=1.0, size=64)
    video = tmp_path / "talk.mp4"
    write_video(video, corpus.frames, corpus.audio, fps=corpus.fps, lossless=True)
    _keyframes(tmp_path / "keys.npz", [0, 8], corpus.landmarks[[0, 8]].numpy())
    whole = (tmp_path / "keys.npz").read_bytes()
    (tmp_path / "keys.npz").write_bytes(whole[: len(whole) // 2])
    status = main(["track", str(video), "--keyframes", str(tmp_path / "keys.npz"), "-o", str(tmp_path / "o.npy")])
    err = capsys.readouterr().err
    assert status == 2 and err.count("\n") == 1 and "decode" not in err  # one line, no progress bar before it
    assert err.startswith("facetorch: error: ") and "keys.npz" in err and "not a .npz keyframes file" in err
    assert not (tmp_path / "o.npy").exists()


def test_cli_track_refuses_keyframes_of_another_video(tmp_path, synth, capsys):
    corpus = synth(seconds=1.0, size=64)
    video = tmp_path / "talk.mp4"
    write_video(video, corpus.frames, corpus.audio, fps=corpus.fps, lossless=True)
    _keyframes(tmp_path / "keys.npz", [0, 40], corpus.landmarks[[0, 1]].numpy())
    status = main(["track", str(video), "--keyframes", str(tmp_path / "keys.npz"), "-o", str(tmp_path / "o.npy")])
    err = capsys.readouterr().err
    last = err.strip().split("\r")[-1].splitlines()[-1]  # after the decoding progress bar
    assert (
        status == 2
        and last.startswith("facetorch: error: ")
        and "keys.npz" in last
        and "outside the video's 25 frames" in last
    )
    assert not (tmp_path / "o.npy").exists()
    assert main(["track", str(video), "-o", str(tmp_path / "o.npy")]) == 2
    assert "needs --keyframes" in capsys.readouterr().err
