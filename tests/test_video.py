"""Video I/O: constant-rate reading (VFR resampled by timestamps), H.264 + AAC writing, frames in memory as H.264."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from fractions import Fraction
from itertools import pairwise

import av
import numpy as np
import pytest
import torch

from facetorch.errors import InputError, MediaError
from facetorch.io.audio import SAMPLE_RATE, load_audio, save_wav, stream_audio
from facetorch.io.video import (
    decode_frames,
    decode_video,
    encode_frames,
    frame_rate_plan,
    read_video,
    write_video,
)
from facetorch.synthetic import make_corpus


def _smooth_frames(t: int, h: int, w: int) -> torch.Tensor:
    """Moving colour gradients: content that lossy H.264 keeps closely."""
    y, x = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    k = torch.arange(t)[:, None, None]
    rgb = [(x + 3 * k) * 2, (y + 2 * k) * 2, (x + y + k)]
    return (torch.stack(rgb, -1) % 256).to(torch.uint8)


def _nearest(source: torch.Tensor, grid: torch.Tensor) -> torch.Tensor:
    """Brute force: the closest source frame, the first (earlier) one on a tie to 1 µs."""
    distance = ((grid[:, None] - source[None, :]).abs() * 1e6).round()
    return distance.argmin(dim=1)


def test_frame_rate_plan_keeps_constant_rate_and_fills_gaps():
    cfr = torch.arange(10, dtype=torch.float64) / 25 + 0.5
    index, times, fps = frame_rate_plan(cfr, 25.0)
    assert index is None and times is cfr and fps == 25.0
    source = torch.tensor([0, 1, 2, 4, 5, 8], dtype=torch.float64) / 30  # frames 3, 6, 7 dropped
    index, times, fps = frame_rate_plan(source, 30.0)
    torch.testing.assert_close(times, torch.arange(9, dtype=torch.float64) / 30)
    assert index.tolist() == _nearest(source, times).tolist()


def test_frame_rate_plan_is_nearest_in_time_under_jitter():
    """Against brute force: jittered timestamps, converted to another rate."""
    g = torch.Generator().manual_seed(1)
    source = (torch.arange(200, dtype=torch.float64) + 0.2 * torch.rand(200, generator=g, dtype=torch.float64)) / 30
    index, times, fps = frame_rate_plan(source, 30.0, fps=25.0)
    assert fps == 25.0 and torch.allclose(torch.diff(times), torch.full_like(times[1:], 1 / 25))
    assert times[0] == source[0] and abs(float(times[-1] - source[-1])) <= 0.5 / 25
    assert torch.equal(index, _nearest(source, times))


def test_30fps_clip_keeps_its_rate(real):
    frames, fps, times = read_video(real / "video" / "retalking_face_4_30fps.mp4")
    assert fps == 30.0 and frames.shape == (199, 700, 700, 3) and frames.dtype == torch.uint8
    torch.testing.assert_close(times, torch.arange(199, dtype=torch.float64) / 30)


def test_vfr_clip_is_resampled_to_a_constant_rate_by_its_timestamps(real):
    path = real / "video" / "retalking_face_1_vfr.mp4"
    decoded, source, nominal = decode_video(path)
    gaps = torch.diff(source) * nominal
    assert decoded.shape[0] == 135 and bool((gaps > 1.5).any())  # the file really is VFR
    frames, fps, times = read_video(path)
    assert fps == nominal == 30.0
    n = round(float(source[-1] - source[0]) * 30) + 1
    assert frames.shape == (n, 700, 700, 3) == (183, 700, 700, 3)
    torch.testing.assert_close(times, source[0] + torch.arange(n, dtype=torch.float64) / 30)
    pick = _nearest(source, times)
    assert torch.equal(frames, decoded[pick])
    assert pick.unique().numel() == 135  # every decoded frame is used; dropped ones are repeats
    # rows of the resampled sequence, past the stored frame count (decoded twice)
    rows = [182, 140, 3, 3]
    kept, kept_fps, kept_times = read_video(path, rows=rows)
    assert torch.equal(kept, frames[rows]) and kept_fps == fps and torch.equal(kept_times, times)


def test_rows_keep_just_those_frames_in_their_order(tmp_path):
    frames = torch.randint(0, 256, (12, 10, 14, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    path = tmp_path / "v.mp4"
    write_video(path, frames, lossless=True, preset="ultrafast")
    rows = [11, 0, 5, 5, 2]
    kept, times, _ = decode_video(path, rows=rows)
    assert torch.equal(kept, frames[rows]) and times.shape == (12,)
    kept, fps, times = read_video(path, rows=rows)
    assert torch.equal(kept, frames[rows]) and fps == pytest.approx(25.0) and times.shape == (12,)
    for reader in (decode_video, read_video):
        with pytest.raises(MediaError, match=r"v.mp4: frame 12 asked for, the video holds 12"):
            reader(path, rows=[3, 12])
        with pytest.raises(InputError, match="no frame rows asked for"):
            reader(path, rows=[])
        with pytest.raises(InputError, match="frame rows must be ≥ 0, got -1"):
            reader(path, rows=[-1])


@pytest.mark.parametrize("preset, threads", [("superfast", 0), ("ultrafast", 1)])
def test_write_then_read_back(tmp_path, preset, threads):
    frames, fps = _smooth_frames(20, 48, 64), 25.0
    tone = (0.5 * torch.sin(2 * math.pi * 440 * torch.arange(SAMPLE_RATE * 20 // 25) / SAMPLE_RATE)).float()
    path = tmp_path / "out.mp4"
    assert write_video(path, frames, tone, fps=fps, preset=preset, threads=threads) == 20
    with av.open(str(path)) as c:
        v, a = c.streams.video[0], c.streams.audio[0]
        assert (v.codec_context.name, v.codec_context.pix_fmt, v.average_rate) == ("h264", "yuv420p", 25)
        assert (a.codec_context.name, a.rate, a.channels) == ("aac", SAMPLE_RATE, 1)
    back, back_fps, _ = read_video(path)
    assert back.shape == frames.shape and back_fps == fps
    assert (back.float() - frames.float()).abs().mean() < 3
    wave, _ = load_audio(path)
    assert abs(wave.shape[0] - tone.shape[0]) <= SAMPLE_RATE / fps
    n = min(wave.shape[0], tone.shape[0])
    assert np.corrcoef(wave[:n].numpy(), tone[:n].numpy())[0, 1] > 0.99
    assert [p.name for p in tmp_path.iterdir()] == ["out.mp4"]


def test_sound_beyond_full_scale_is_clipped(tmp_path):
    """FFmpeg's AAC encoder refuses huge samples (a corrupt float file's): the soundtrack is clipped to ±1."""
    frames = _smooth_frames(25, 16, 16)
    loud = torch.zeros(SAMPLE_RATE)
    loud[1000:1100] = 1e30
    write_video(tmp_path / "loud.mp4", frames, loud)
    back = load_audio(tmp_path / "loud.mp4")[0]
    assert bool(torch.isfinite(back).all()) and float(back.abs().max()) < 2.0  # AAC rings a little past ±1


def test_audio_blocks_equal_the_whole_waveform(tmp_path):
    """Sound given as blocks of any sizes (a generator, or stream_audio of a WAV) makes the
    same soundtrack as the whole tensor (the AAC encoder sees the same samples)."""
    frames = _smooth_frames(40, 16, 16)
    g = torch.Generator().manual_seed(0)
    tone = (0.5 * torch.sin(2 * math.pi * 440 * torch.arange(SAMPLE_RATE * 41 // 25) / SAMPLE_RATE)).float()
    tone += 0.01 * torch.randn(tone.shape, generator=g)  # a little longer than the video: all of it is kept
    save_wav(tmp_path / "tone.wav", tone, SAMPLE_RATE)
    write_video(tmp_path / "whole.mp4", frames, tone)
    cuts = [0, 5, 5, 1005, 21_005, 21_012, *range(31_011, tone.shape[0], 9999), tone.shape[0]]  # one empty
    write_video(tmp_path / "split.mp4", frames, (tone[a:b] for a, b in pairwise(cuts)))
    write_video(tmp_path / "streamed.mp4", frames, stream_audio(tmp_path / "tone.wav", block_samples=3333))
    whole = load_audio(tmp_path / "whole.mp4")[0]
    assert abs(whole.shape[0] - tone.shape[0]) < 1024  # AAC frames
    for name in ("split.mp4", "streamed.mp4"):
        back = load_audio(tmp_path / name)[0]
        assert back.shape == whole.shape
        torch.testing.assert_close(back, whole, atol=1e-6, rtol=0)


def test_audio_blocks_are_drawn_as_the_video_advances(tmp_path):
    """When chunk k of frames is asked for, the sound drawn reaches at most the end of the
    k chunks already given (plus the block in hand), not beyond; and all of it at the end."""
    per_chunk, block = 5 * SAMPLE_RATE // 25, 640  # 5 frames of sound; 20 ms blocks
    drawn, seen = [0], []

    def frames():
        for _ in range(8):
            seen.append(drawn[0])
            yield torch.zeros(5, 16, 16, 3, dtype=torch.uint8)

    def sound():
        for _ in range(8 * per_chunk // block):
            drawn[0] += block
            yield torch.zeros(block)

    write_video(tmp_path / "out.mp4", frames(), sound())
    assert all(d <= k * per_chunk + block for k, d in enumerate(seen))
    assert drawn[0] == 8 * per_chunk


def test_chunked_input_equals_tensor_input(tmp_path):
    frames = _smooth_frames(23, 32, 32)
    write_video(tmp_path / "whole.mp4", frames, lossless=True)
    write_video(tmp_path / "parts.mp4", (frames[i : i + 5] for i in range(0, 23, 5)), lossless=True)
    whole, parts = read_video(tmp_path / "whole.mp4")[0], read_video(tmp_path / "parts.mp4")[0]
    assert torch.equal(whole, frames) and torch.equal(parts, frames)  # lossless: bit-exact


def test_odd_sizes_padded_for_h264_and_kept_when_lossless(tmp_path):
    frames = _smooth_frames(4, 33, 47)
    write_video(tmp_path / "lossy.mp4", frames)
    lossy = read_video(tmp_path / "lossy.mp4")[0]
    assert lossy.shape == (4, 34, 48, 3)
    assert (lossy[:, :33, :47].float() - frames.float()).abs().mean() < 3
    write_video(tmp_path / "exact.mp4", frames, lossless=True)
    assert torch.equal(read_video(tmp_path / "exact.mp4")[0], frames)


def test_write_errors_leave_nothing_behind(tmp_path):
    good = torch.zeros(3, 16, 16, 3, dtype=torch.uint8)
    with pytest.raises(MediaError, match="cannot write"):
        write_video(tmp_path / "missing-folder" / "out.mp4", good)

    def chunks():
        yield good
        yield good.float()  # wrong dtype, discovered after encoding has begun

    with pytest.raises(InputError, match="uint8"):
        write_video(tmp_path / "out.mp4", chunks())
    with pytest.raises(InputError, match="NaN"):
        write_video(tmp_path / "out.mp4", good, torch.tensor([0.0, float("inf")]))

    def sound(bad):
        yield torch.zeros(1000)
        if isinstance(bad, Exception):
            raise bad  # the source fails midway
        yield bad  # discovered once the video reaches it

    with pytest.raises(MediaError, match="stream broke"):
        write_video(tmp_path / "out.mp4", good, sound(MediaError("stream broke")))
    with pytest.raises(InputError, match="NaN"):
        write_video(tmp_path / "out.mp4", good, sound(torch.tensor([0.0, float("nan")])))
    with pytest.raises(InputError, match=r"\(N,\) float"):
        write_video(tmp_path / "out.mp4", good, sound(torch.zeros(2, 10)))
    with pytest.raises(InputError, match="empty"):
        write_video(tmp_path / "out.mp4", good, iter([torch.zeros(0)]))
    with pytest.raises(InputError, match="no frames"):
        write_video(tmp_path / "out.mp4", iter([]))
    with pytest.raises(InputError, match="threads"):
        write_video(tmp_path / "out.mp4", good, threads=-1)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("name", "why"),
    [
        ("out", "Could not determine output format"),
        ("out.xyz", "Could not determine"),
        ("out.wav", "does not support 'libx264'"),
        ("out.webm", "does not support 'libx264'"),
    ],
)
def test_a_container_that_cannot_hold_h264_is_a_media_error_and_leaves_nothing(tmp_path, name, why):
    good = torch.zeros(3, 16, 16, 3, dtype=torch.uint8)
    with pytest.raises(MediaError, match=f"cannot write .*{name}: .*{why}.*go in .mp4") as err:
        write_video(tmp_path / name, good, torch.zeros(3000))
    assert "\n" not in str(err.value)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("fps", [0, -25.0, math.inf, -math.inf, math.nan, 1e-9, 2.0**31, 1e20, "25"])
def test_write_video_refuses_a_bad_frame_rate_and_leaves_nothing(tmp_path, fps):
    good = torch.zeros(3, 16, 16, 3, dtype=torch.uint8)
    with pytest.raises(InputError, match=r"^fps for .*out\.mp4 must be a finite frame rate"):
        write_video(tmp_path / "out.mp4", good, torch.zeros(1000), fps=fps)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("sample_rate", [0, 44_100.5, math.inf])
def test_write_video_refuses_a_bad_sample_rate_and_leaves_nothing(tmp_path, sample_rate):
    good = torch.zeros(3, 16, 16, 3, dtype=torch.uint8)
    with pytest.raises(InputError, match=r"^sample_rate for .*out\.mp4 must be a positive integer"):
        write_video(tmp_path / "out.mp4", good, torch.zeros(1000), sample_rate=sample_rate)
    assert list(tmp_path.iterdir()) == []


def test_write_video_keeps_a_fractional_frame_rate(tmp_path):
    frames = _smooth_frames(4, 16, 16)
    write_video(tmp_path / "out.mp4", frames, fps=30_000 / 1001, lossless=True)
    with av.open(str(tmp_path / "out.mp4")) as container:
        assert container.streams.video[0].average_rate == Fraction(30_000, 1001)


@pytest.mark.parametrize("kind", ["missing", "corrupt", "audio-only"])
def test_bad_video_files_raise_one_line_naming_the_file(tmp_path, real, kind):
    path = {
        "missing": tmp_path / "missing.mp4",
        "corrupt": tmp_path / "x.mp4",
        "audio-only": real / "audio" / "RD_Radio31_000.wav",
    }[kind]
    if kind == "corrupt":
        path.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)
    with pytest.raises(MediaError) as err:
        read_video(path)
    assert str(path) in str(err.value) and "\n" not in str(err.value)


ENCODED_PSNR_FLOOR_DB = 38.0
"""Frames through encode_frames at its default crf, worst frame: measured 41.0-41.4 dB on synthetic
face corpora of seeds 0-3 (64 px, 25 frames)."""


@pytest.mark.parametrize("seed", [0, 3])
def test_encoded_frames_decode_close_to_the_frames_and_are_deterministic(seed):
    frames = make_corpus(seconds=1.0, size=64, seed=seed).frames
    data, sizes = encode_frames(frames)
    assert data.dtype == torch.uint8 and sizes.shape == (frames.shape[0],) and int(sizes.sum()) == data.numel()
    assert data.numel() < frames.numel() / 10  # what it is for: the model file holds plates small
    out = decode_frames(data, sizes)
    assert out.shape == frames.shape and out.dtype == torch.uint8
    mse = (out.double() - frames.double()).square().mean((1, 2, 3))
    assert float((10 * torch.log10(255**2 / mse)).min()) > ENCODED_PSNR_FLOOR_DB
    again, sizes_again = encode_frames(frames.clone())
    assert torch.equal(again, data) and torch.equal(sizes_again, sizes)  # bitwise: a model file's bytes


def test_encoded_frames_are_the_same_bytes_whatever_the_heap_holds(real):
    """Each run under another glibc ``MALLOC_PERTURB_`` (the heap filled with another byte):
    an encoder that reads memory it never wrote gives other bytes (x264's B-frames did, on
    real footage)."""
    clip = real.parent / "grid_s1" / "video" / "bbaf3s.mpg"
    script = (
        "import hashlib, sys; from facetorch.io.video import encode_frames, read_video; "
        f"data, _ = encode_frames(read_video({str(clip)!r})[0][:20]); "
        "print(hashlib.sha256(data.numpy().tobytes()).hexdigest())"
    )
    digests = {
        subprocess.run(
            [sys.executable, "-c", script],
            env={**os.environ, "MALLOC_PERTURB_": perturb},
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        for perturb in ("0", "17", "85")
    }
    assert len(digests) == 1, digests


def test_encoded_frames_decode_to_the_same_frames_on_any_thread_count(real):
    """decode_frames threads as torch does; H.264 decoding is exact, so the plates must not depend on it."""
    frames = read_video(real.parent / "grid_s1" / "video" / "bbaf3s.mpg")[0][:30]
    data, sizes = encode_frames(frames)
    threads = torch.get_num_threads()
    try:
        decoded = []
        for n in (1, 2, 3):
            torch.set_num_threads(n)
            decoded.append(decode_frames(data, sizes))
    finally:
        torch.set_num_threads(threads)
    assert decoded[0].shape == frames.shape
    assert all(torch.equal(d, decoded[0]) for d in decoded[1:])


def test_encoded_frames_at_crf_0_lose_only_the_colour_conversion_rounding():
    """qp 0 is lossless in YUV; RGB → limited-range YUV → RGB in 8 bits moves a channel by at most 2
    (one rounding per conversion, scaled by the range's 255/219 stretch)."""
    frames = torch.randint(0, 256, (4, 9, 11, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    out = decode_frames(*encode_frames(frames, crf=0))
    assert out.shape == frames.shape and int((out.int() - frames.int()).abs().max()) <= 3


def test_encoded_frames_refuse_bad_input():
    assert decode_frames(*encode_frames(torch.zeros(0, 4, 4, 3, dtype=torch.uint8))).shape == (0, 0, 0, 3)
    with pytest.raises(InputError, match="uint8"):
        encode_frames(torch.zeros(2, 4, 4, 3))
    data, sizes = encode_frames(_smooth_frames(3, 16, 16))
    with pytest.raises(MediaError, match="packets"):
        decode_frames(data[:-1], sizes)
    with pytest.raises(MediaError, match="decode"):
        decode_frames(torch.full_like(data, 7), sizes)
