"""Audio I/O: decoding, mixing, resampling against scipy, WAV round trips, bad files."""

from __future__ import annotations

import math

import av
import numpy as np
import pytest
import scipy.signal
import soundfile as sf
import torch
import torchaudio.functional as AF

import facetorch.io.audio
from facetorch.errors import InputError, MediaError
from facetorch.io.audio import (
    SAMPLE_RATE,
    load_audio,
    read_audio_channels,
    resample_to,
    save_wav,
    stream_audio,
    to_mono,
)
from facetorch.io.video import write_video


def _tone(seconds: float, sr: int, hz: float = 440.0) -> torch.Tensor:
    t = torch.arange(round(seconds * sr), dtype=torch.float64) / sr
    return (0.5 * torch.sin(2 * math.pi * hz * t)).float()


def test_to_mono_is_the_channel_mean():
    wave = torch.randn(3, 100, dtype=torch.float64)
    torch.testing.assert_close(to_mono(wave), (wave[0] + wave[1] + wave[2]) / 3)
    mono = wave[0]
    assert to_mono(mono) is mono
    assert to_mono(mono[None]).data_ptr() == mono.data_ptr()  # one channel: a view, not a copy
    with pytest.raises(InputError):
        to_mono(torch.zeros(2, 2, 2))


@pytest.mark.parametrize("sr", [16_000, 44_100, 48_000])
def test_resample_to_keeps_a_tone(sr):
    """A 440 Hz tone resampled to 32 kHz is the 440 Hz tone sampled at 32 kHz (away from the ends)."""
    out = resample_to(_tone(1.0, sr).double(), sr)
    ref = _tone(1.0, SAMPLE_RATE).double()
    assert out.shape[0] == math.ceil(sr * 1.0 * SAMPLE_RATE / sr)
    mid = slice(1000, -1000)
    assert (out[mid] - ref[mid]).abs().max() < 2e-3
    same = torch.zeros(10)
    assert resample_to(same, SAMPLE_RATE) is same


def test_48k_24bit_stereo_wav_matches_scipy(real):
    """The 24-bit 48 kHz stereo file loads as 32 kHz mono that agrees with resample_poly (2/3)."""
    path = real / "audio" / "imagine_48k_24bit_stereo.wav"
    info = sf.info(path)
    assert (info.samplerate, info.channels, info.subtype) == (48_000, 2, "PCM_24")
    wave, sr = load_audio(path)
    assert sr == SAMPLE_RATE and wave.dtype == torch.float32 and wave.ndim == 1
    assert abs(wave.shape[0] / sr - info.duration) < 1 / sr * 2
    data, _ = sf.read(path, dtype="float64")
    ref = scipy.signal.resample_poly(data.mean(axis=1), 2, 3)
    n = min(len(ref), wave.shape[0])
    r = np.corrcoef(wave[:n].numpy(), ref[:n])[0, 1]
    assert r > 0.999
    assert np.abs(wave[:n].numpy() - ref[:n]).max() < 0.02


def test_video_audio_track_loads_as_32k_mono(real):
    wave, sr = load_audio(real / "video" / "WDA_KatieHill_000.mp4")  # AAC 16 kHz stereo, 8 s
    assert sr == SAMPLE_RATE and wave.shape == (8 * SAMPLE_RATE,)
    assert 0.001 < float(wave.abs().mean()) < 1


def test_save_wav_round_trip_is_exact(tmp_path):
    wave = torch.rand(1000) * 2 - 1
    save_wav(tmp_path / "a.wav", wave, SAMPLE_RATE)
    back, sr = load_audio(tmp_path / "a.wav")
    # bitwise is the contract: float32 WAV stores the samples as they are; a 2-channel mean is one rounding either way
    assert sr == SAMPLE_RATE and torch.equal(back, wave)
    stereo = torch.rand(2, 1000) * 2 - 1
    save_wav(tmp_path / "s.wav", stereo, SAMPLE_RATE)
    assert torch.equal(load_audio(tmp_path / "s.wav")[0], stereo.mean(0))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.wav", "s.wav"]  # no temporary left


def test_save_wav_refuses_bad_input_and_leaves_nothing(tmp_path):
    with pytest.raises(InputError, match="NaN"):
        save_wav(tmp_path / "a.wav", torch.tensor([0.0, float("nan")]), SAMPLE_RATE)
    with pytest.raises(MediaError, match="nowhere"):
        save_wav(tmp_path / "nowhere" / "a.wav", torch.zeros(10), SAMPLE_RATE)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("sr", [0, -8000, 32000.7, math.inf, math.nan, "32000"])
def test_save_wav_refuses_a_rate_that_is_not_a_positive_integer(tmp_path, sr):
    target = tmp_path / "a.wav"
    with pytest.raises(InputError, match=r"^sample rate for .*a\.wav must be a positive integer, got [^\n]*$"):
        save_wav(target, torch.zeros(10), sr)
    assert list(tmp_path.iterdir()) == []
    save_wav(target, torch.ones(10), SAMPLE_RATE)  # an existing file is left as it was
    with pytest.raises(InputError, match="positive integer"):
        save_wav(target, torch.zeros(10), sr)
    # bitwise: float32 WAV stores the samples as they are
    assert [p.name for p in tmp_path.iterdir()] == ["a.wav"] and torch.equal(load_audio(target)[0], torch.ones(10))


def test_save_wav_takes_a_whole_float_rate_as_that_rate(tmp_path):
    save_wav(tmp_path / "a.wav", torch.zeros(10), 32000.0)
    assert sf.info(tmp_path / "a.wav").samplerate == SAMPLE_RATE


@pytest.mark.parametrize("bad", [0, 2.5, math.inf, math.nan])
def test_stream_audio_and_resample_refuse_rates_that_are_not_positive_integers(tmp_path, bad):
    path = _write_float_wav(tmp_path / "a.wav", np.zeros(100))
    for call in (
        lambda: next(stream_audio(path, bad)),
        lambda: next(stream_audio(path, SAMPLE_RATE, bad)),
        lambda: resample_to(torch.zeros(10), bad),
        lambda: resample_to(torch.zeros(10), SAMPLE_RATE, bad),
    ):
        with pytest.raises(InputError, match="must be a positive integer"):
            call()


def _garbage(path):
    path.write_bytes(b"RIFF\x00garbage" * 50)
    return path


def _write_float_wav(path, data):
    sf.write(path, np.asarray(data, np.float32), SAMPLE_RATE, subtype="FLOAT")
    return path


def _blocks(path, block_samples, sample_rate=SAMPLE_RATE):
    """stream_audio's blocks, checked to be block_samples long but the last, and concatenated."""
    blocks = list(stream_audio(path, sample_rate, block_samples))
    assert all(b.shape == (block_samples,) and b.dtype == torch.float32 for b in blocks[:-1])
    assert 0 < blocks[-1].shape[0] <= block_samples
    return torch.cat(blocks)


@pytest.mark.parametrize("channels", [1, 2])
@pytest.mark.parametrize("sr", [44_100, 48_000, 16_000, 22_050])
def test_stream_audio_blocks_are_the_whole_file_resampled(tmp_path, monkeypatch, sr, channels):
    """Read 3 frames at a time (less than the filter's reach) into blocks of 5, or 100 into
    64, or as shipped: all equal torchaudio's resampling of the whole file's channel mean."""
    data = np.random.default_rng(sr + channels).uniform(-1, 1, (sr // 20 + 7, channels)).astype(np.float32)
    path = tmp_path / "noise.wav"
    sf.write(path, data, sr, subtype="FLOAT")
    whole = AF.resample(torch.from_numpy(data).mean(dim=1), sr, SAMPLE_RATE)
    assert whole.shape == (math.ceil(data.shape[0] * SAMPLE_RATE / sr),)
    torch.testing.assert_close(load_audio(path)[0], whole, atol=1e-6, rtol=0)
    for reads, block_samples in ((3, 5), (100, 64)):
        monkeypatch.setattr(facetorch.io.audio, "_READ_FRAMES", reads)
        torch.testing.assert_close(_blocks(path, block_samples), whole, atol=1e-6, rtol=0)


def test_stream_audio_of_the_24bit_48k_stereo_file(real):
    path = real / "audio" / "imagine_48k_24bit_stereo.wav"
    data, sr = sf.read(path, dtype="float32", always_2d=True)
    channels, sr_stored, start = read_audio_channels(path)
    assert (sr_stored, start) == (sr, 0.0) and np.array_equal(channels, data.T)
    whole = AF.resample(torch.from_numpy(data).mean(dim=1), sr, SAMPLE_RATE)
    torch.testing.assert_close(_blocks(path, 32_000), whole, atol=1e-6, rtol=0)
    torch.testing.assert_close(load_audio(path)[0], whole, atol=1e-6, rtol=0)


def _pyav_track(path) -> tuple[torch.Tensor, int]:
    """Independent decode of a container's first audio track, whole: (C, N) float32 and its rate."""
    with av.open(str(path)) as c:
        stream = c.streams.audio[0]
        planar = av.AudioResampler(format="fltp", layout=stream.layout, rate=stream.rate)
        parts = [f.to_ndarray() for frame in c.decode(stream) for f in planar.resample(frame)]
        parts += [f.to_ndarray() for f in planar.resample(None)]
        keep = round(float(stream.duration * stream.time_base) * stream.rate)  # AAC padding cut
        return torch.from_numpy(np.concatenate(parts, axis=1)[:, :keep]), stream.rate


@pytest.mark.parametrize("sample_rate", [SAMPLE_RATE, 44_100])
def test_stream_audio_of_a_video_track(tmp_path, monkeypatch, real, sample_rate):
    """A written mp4's AAC track (32 kHz mono) and a real one (16 kHz stereo), read in
    pieces across the 1024-sample AAC frames, equal the whole decoded track mixed and resampled."""
    monkeypatch.setattr(facetorch.io.audio, "_READ_FRAMES", 5000)
    written = tmp_path / "tone.mp4"
    write_video(written, torch.zeros(30, 16, 16, 3, dtype=torch.uint8), _tone(1.2, SAMPLE_RATE))
    for path in (written, real / "video" / "WDA_KatieHill_000.mp4"):
        track, sr = _pyav_track(path)
        whole = resample_to(track.mean(dim=0), sr, sample_rate)
        torch.testing.assert_close(_blocks(path, 5000, sample_rate), whole, atol=1e-6, rtol=0)
    assert whole.shape == (8 * sample_rate,)


def test_stream_audio_raises_at_the_block_holding_a_nan(tmp_path):
    data = np.asarray(_tone(7.0, SAMPLE_RATE))
    data[5 * SAMPLE_RATE] = data[int(6.5 * SAMPLE_RATE)] = np.nan  # in two different reads
    path = _write_float_wav(tmp_path / "nan-inside.wav", data)
    blocks = stream_audio(path, block_samples=SAMPLE_RATE)
    assert next(blocks).shape == (SAMPLE_RATE,)  # the first seconds are clean and come out
    with pytest.raises(MediaError, match=r"holds 2 NaN or infinite samples \(the first at 5\.000 s\)") as err:
        list(blocks)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("read", [load_audio, lambda p: list(stream_audio(p))], ids=["load", "stream"])
@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda p: p / "missing.wav", "no such audio file"),
        (lambda p: _garbage(p / "x.wav"), "corrupt"),
        (lambda p: _garbage(p / "x.mp4"), "corrupt"),
        (lambda p: _write_float_wav(p / "empty.wav", []), "no samples"),
        (lambda p: _write_float_wav(p / "nan.wav", [0.0, np.nan, 0.1]), "NaN or infinite"),
        (lambda p: _write_float_wav(p / "inf.wav", [0.0, np.inf]), "NaN or infinite"),
    ],
    ids=["missing", "corrupt-wav", "corrupt-mp4", "empty", "nan", "inf"],
)
def test_bad_audio_files_raise_one_line_naming_the_file(tmp_path, read, make, match):
    path = make(tmp_path)
    with pytest.raises(MediaError, match=match) as err:
        read(path)
    message = str(err.value)
    assert message.count(str(path)) == 1 and "\n" not in message and "Errno" not in message


def test_video_without_sound_has_no_audio_stream(tmp_path):
    path = tmp_path / "silent.mp4"
    write_video(path, torch.zeros(5, 16, 16, 3, dtype=torch.uint8))
    with pytest.raises(MediaError, match="no audio stream"):
        load_audio(path)
