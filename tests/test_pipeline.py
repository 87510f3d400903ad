"""The product chain: animate (lengths, landmarks on the rendered face), render (chunks), animate_file
(video frames, fps and sound read back with PyAV; the npz), and the ``facetorch animate`` command."""

from __future__ import annotations

import functools
from pathlib import Path

import av
import numpy as np
import pytest
import soundfile as sf
import torch
from test_render import same_frames

from facetorch.animation.parent import ParentFit, approximation
from facetorch.animation.plates import on_plates
from facetorch.animation.region import LeafRegion
from facetorch.animation.render import _texture_alpha, render_chunks
from facetorch.appearance.warp import from_reference
from facetorch.cli import main
from facetorch.errors import InputError, MediaError
from facetorch.io.audio import SAMPLE_RATE, load_audio
from facetorch.io.layout import mouth_opening
from facetorch.model import TalkingHead
from facetorch.pipeline import NPZ_KEYS, animate, animate_file, render_animation


@functools.cache
def tiny_head(synth) -> TalkingHead:
    """4 s of the synthetic speaker at 64 px, 4 states (shared with test_batch.py)."""
    return TalkingHead.fit(synth(4.0, 64, 0, 0), states=4, seed=0, n_iter=10)


def cut(src: Path, dst: Path, seconds: float) -> Path:
    """The first ``seconds`` of a sound file, with its rate, channels and sample width kept."""
    info = sf.info(src)
    data, sr = sf.read(src, frames=int(seconds * info.samplerate), dtype="float64", always_2d=True)
    sf.write(dst, data, sr, subtype=info.subtype)
    return dst


@pytest.fixture(scope="module")
def head(synth) -> TalkingHead:
    return tiny_head(synth)


@pytest.fixture(scope="module")
def model_path(head, tmp_path_factory) -> Path:
    return head.save(tmp_path_factory.mktemp("model") / "tiny.pt")


@pytest.fixture(scope="module")
def imagine(real, tmp_path_factory) -> Path:
    """2 s of the real 48 kHz 24-bit stereo recording."""
    return cut(real / "audio" / "imagine_48k_24bit_stereo.wav", tmp_path_factory.mktemp("audio") / "imagine.wav", 2.0)


def test_animate_lengths_and_landmarks(head, synth):
    wave = synth(4.0, 64, 0, 0).audio[: int(1.7 * SAMPLE_RATE)]
    anim = animate(head, wave, background="still")
    t = round(1.7 * head.fps)
    assert anim.n_frames == t and anim.fps == head.fps == 25.0
    assert anim.face_c.shape[0] == anim.face_hue.shape[0] == anim.face_sat.shape[0] == anim.mouth_c.shape[0] == t
    assert anim.face_landmarks.shape == (t, 68, 2) and bool(torch.isfinite(anim.face_landmarks).all())
    # the face is the approximation of the mouth trajectory, its landmarks its shape at the mean pose
    expected = approximation(head.hierarchy, anim.mouth_c, anim.mouth.mouth_hue, anim.mouth.mouth_sat)
    for got, want in zip(anim.face, expected, strict=True):
        torch.testing.assert_close(got, want)
    root = head.hierarchy.root
    torch.testing.assert_close(anim.face_landmarks, root.place(root.appearance.decode(expected.c)[0]))
    assert torch.equal(anim.mouth_landmarks, anim.face_landmarks[:, 48:68])
    # the face's mouth lies on the mouth the speech generated, placed at the mouth's mean pose
    # (within a pixel or two at 64 px) ...
    generated = head.mouth.place(anim.mouth.mouth_shape)
    error = (anim.mouth_landmarks - generated).norm(dim=-1).mean()
    assert error < 1.5
    # ... and follows its movement: closer to it than the mean mouth is
    mean_mouth = generated.mean(0)
    assert error < (generated - mean_mouth).norm(dim=-1).mean() or error < 0.3
    # over the video background (the default of a model with plates) the mouth is pasted into each frame's
    # plate's own face, the face's mouth points are the generated mouth's, and it sits at the plate's pose
    moving = animate(head, wave)
    assert moving.background == "video" and moving.plate_index.shape == (t,)
    plate_faces = ParentFit(*(x[moving.plate_index] for x in head.plates.faces(root)))
    expected = approximation(head.hierarchy, anim.mouth_c, anim.mouth.mouth_hue, anim.mouth.mouth_sat, base=plate_faces)
    for got, want in zip(moving.face, expected, strict=True):
        torch.testing.assert_close(got, want)
    assert not torch.allclose(moving.face_c, anim.face_c, atol=1e-3)  # the plates' faces are not the mean
    shape = root.appearance.decode_shape(expected.c)
    region = LeafRegion(root, head.mouth)
    shape[:, region.positions] = region.place_shape(anim.mouth.mouth_shape)
    points, _, _ = on_plates(root, shape, head.plates.landmarks[moving.plate_index])
    torch.testing.assert_close(moving.face_landmarks, points)
    assert torch.equal(moving.mouth_landmarks, moving.face_landmarks[:, 48:68])
    # so the rendered mouth opens as the generated one does: the same opening ratio, frame by frame
    torch.testing.assert_close(mouth_opening(moving.mouth_landmarks), mouth_opening(generated), atol=1e-4, rtol=1e-4)


def test_animate_other_methods_and_options(head, synth):
    wave = synth(4.0, 64, 0, 0).audio[SAMPLE_RATE : SAMPLE_RATE + 19200]
    base = animate(head, wave)
    for parent in ("simplex", "gradient"):
        anim = animate(head, wave, trellis="paper", parent=parent, max_iter=3)
        assert anim.face_landmarks.shape == (15, 68, 2) and bool(torch.isfinite(anim.face_c).all())
    fitted = animate(head, wave, parent="gradient", max_iter=8)
    assert not torch.equal(fitted.face_c, base.face_c)  # the option reached the fit
    with pytest.raises(InputError, match="method must be one of"):
        animate(head, wave, parent="nearest")
    with pytest.raises(InputError, match="shorter than one video frame"):
        animate(head, wave[:100])


def test_render_streams_the_frames(head, synth):
    anim = animate(head, synth(4.0, 64, 0, 0).audio[:SAMPLE_RATE], background="still")
    chunks = list(render_animation(head, anim, chunk=10))
    assert [c.shape[0] for c in chunks] == [10, 10, 5]
    whole = torch.cat(chunks)
    assert whole.shape == (25, 64, 64, 3) and whole.dtype == torch.uint8
    reference = torch.cat(
        list(render_chunks(head.hierarchy, anim.face_c, anim.face_hue, anim.face_sat, head.background, chunk=25))
    )
    assert same_frames(whole, reference)  # up to float32 rounding: chunks of 10 against one of 25
    assert not torch.equal(whole[0], head.background)  # a face was drawn


def test_the_still_background_reproduces_the_alpha_blend_at_the_mean_pose(head, synth):
    """``background="still"`` is the renderer before plates: the face at its mean pose over the model's one
    frame, blended by its feathered alpha; checked against that blend computed here on the whole frame."""
    anim = animate(head, synth(4.0, 64, 0, 0).audio[:SAMPLE_RATE], background="still")
    whole = torch.cat(list(render_animation(head, anim, chunk=10)))
    root = head.hierarchy.root
    shape, texture = root.synthesize(anim.face_c, anim.face_hue, anim.face_sat)
    alpha = _texture_alpha(root, 3.0).expand(texture.shape[0], -1, -1, -1)
    image, _ = from_reference(torch.cat([texture.clamp(0, 1), alpha], 1), root.place(shape), root.frame, head.size)
    under = head.background.permute(2, 0, 1).float() / 255
    expected = torch.lerp(under.expand_as(image[:, :3]), image[:, :3], image[:, 3:]) * 255
    diff = (whole.permute(0, 3, 1, 2).float() - expected).abs()
    assert float(diff.max()) <= 1.0  # rounding (the renderer warps the face's bounding box, not the frame)
    torch.testing.assert_close(anim.face_landmarks, root.place(shape))  # decode_shape against decode: rounding


def _read_back(path: Path) -> tuple[int, float, float, float]:
    """(frames, fps, audio seconds, video seconds) of a written file, decoded with PyAV."""
    with av.open(str(path)) as c:
        v, a = c.streams.video[0], c.streams.audio[0]
        assert (v.codec_context.name, a.codec_context.name) == ("h264", "aac")
        fps = float(v.average_rate)
        n = sum(1 for _ in c.decode(video=0))
    wave, _ = load_audio(path)
    return n, fps, wave.numel() / SAMPLE_RATE, n / fps


def test_animate_file_writes_video_and_parameters(model_path, head, imagine, tmp_path):
    out, npz = tmp_path / "talk.mp4", tmp_path / "talk.npz"
    summary = animate_file(model_path, imagine, out, npz)
    wave, _ = load_audio(imagine)
    t = round(wave.numel() / SAMPLE_RATE * 25)
    assert t == 50 and summary["frames"] == t and summary["realtime_factor"] > 0
    frames, fps, audio_s, video_s = _read_back(out)
    assert (frames, fps) == (t, 25.0)
    assert abs(audio_s - wave.numel() / SAMPLE_RATE) <= 1 / 25 and abs(audio_s - video_s) <= 1 / 25
    saved = np.load(npz)
    assert sorted(saved.files) == sorted(NPZ_KEYS)
    assert saved["face_landmarks"].shape == (t, 68, 2) and saved["mouth_landmarks"].shape == (t, 20, 2)
    reference = animate(head, wave)
    for key in NPZ_KEYS:
        np.testing.assert_allclose(saved[key], getattr(reference, key).numpy(), rtol=1e-5, atol=1e-4)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["talk.mp4", "talk.npz"]  # no temporary left


def test_animate_file_errors_name_the_file_and_leave_nothing(model_path, tmp_path):
    broken = tmp_path / "broken.wav"
    broken.write_bytes(b"RIFF not really a wave file")
    with pytest.raises(MediaError, match="broken.wav"):
        animate_file(model_path, broken, tmp_path / "b.mp4", tmp_path / "b.npz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["broken.wav"]


def test_cli_animate_end_to_end(model_path, real, tmp_path, capsys):
    out, npz = tmp_path / "cli.mp4", tmp_path / "cli.npz"
    video = real / "video" / "retalking_face_5.mp4"  # the audio track of a video (4.87 s, 44.1 kHz AAC)
    status = main(["animate", str(model_path), str(video), "-o", str(out), "--trellis", "paper", "--params", str(npz)])
    captured = capsys.readouterr()
    assert status == 0, captured.err
    assert captured.out.count("\n") == 1 and captured.out.startswith(f"wrote {out} and {npz}: ")
    t = round(load_audio(video)[0].numel() / SAMPLE_RATE * 25)
    assert _read_back(out)[:2] == (t, 25.0) and np.load(npz)["face_c"].shape[0] == t


def test_cli_animate_missing_audio_is_one_line(model_path, tmp_path, capsys):
    missing = tmp_path / "nothing.wav"
    status = main(["animate", str(model_path), str(missing), "-o", str(tmp_path / "x.mp4")])
    out, err = capsys.readouterr()
    assert status == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("facetorch: error: ") and str(missing) in err
    assert list(tmp_path.iterdir()) == []


def _older_file(head: TalkingHead, path: Path, version: int = 5) -> Path:
    """The model as a file of an older format version would hold it: version 5 without plates (nor
    a plates entry in the config), version 6 with the plates' frames raw."""
    import json

    from facetorch.io.model_file import digest

    state = {k: v for k, v in head.state_dict().items() if not k.startswith("plates.")}
    config = {k: v for k, v in head.config.items() if k != "plates"}
    if version == 6:
        kept = ("landmarks", "run_lengths", "threshold")
        state |= {f"plates.{k}": getattr(head.plates, k) for k in kept} | {"plates.frames": head.plates.frames}
        config["plates"] = True
    config["format_version"] = version
    text = json.dumps(config)
    payload = {"format": "facetorch.TalkingHead", "format_version": version, "config": text, "state": state}
    torch.save({**payload, "sha256": digest(text, state)}, path)
    return path


def test_a_version_6_model_with_raw_plates_loads_them_encoded(head, tmp_path):
    loaded = TalkingHead.load(_older_file(head, tmp_path / "v6.pt", version=6))
    assert torch.equal(loaded.plates.landmarks, head.plates.landmarks)
    # the raw frames re-encoded and decoded: within the codec's loss of them (test_video's floor)
    mse = (loaded.plates.frames.double() - head.plates.frames.double()).square().mean()
    assert float(10 * torch.log10(255**2 / mse)) > 38.0
    assert "plates.frames" not in loaded.state_dict() and "plates.video" in loaded.state_dict()  # saved encoded


def test_an_older_model_animates_over_the_still_background_and_says_so(head, imagine, tmp_path, capsys):
    old = _older_file(head, tmp_path / "old.pt")
    assert TalkingHead.load(old).plates is None
    out = tmp_path / "old.mp4"
    status = main(["animate", str(old), str(imagine), "-o", str(out)])
    captured = capsys.readouterr()
    assert status == 0, captured.err
    notes = [line for line in captured.err.splitlines() if line.startswith("facetorch: note:")]
    assert len(notes) == 1 and "no background plates" in notes[0] and "still" in notes[0]
    # --background video is refused in one line, before any work
    refused = tmp_path / "refused.mp4"
    status = main(["animate", str(old), str(imagine), "-o", str(refused), "--background", "video"])
    captured = capsys.readouterr()
    assert status == 2 and captured.out == ""
    assert captured.err.count("\n") == 1 and captured.err.startswith("facetorch: error: ")
    assert "no background plates" in captured.err and not refused.exists()
    # the current model: the plates by default, the still frame when asked, and no note
    for background, expected in ((None, "video"), ("still", "still")):
        summary = animate_file(
            tmp_path / "new.pt" if (tmp_path / "new.pt").exists() else head.save(tmp_path / "new.pt"),
            imagine,
            tmp_path / f"{expected}.mp4",
            background=background,
        )
        assert summary["background"] == expected
