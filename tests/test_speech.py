"""Speech features: MFCC against an independent float64 NumPy/SciPy computation, tones, silence,
CMN, frame-rate conversion, batching, and the speech PCA model."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.fft
import soundfile as sf
import torch
import torchaudio.functional as AF
from _batches import assert_padded_batch_is_clips_one_by_one

from facetorch.core.pca import PCA
from facetorch.core.rates import interpolate_at, resample_frames
from facetorch.core.ridge import context_stack
from facetorch.errors import FitError, InputError
from facetorch.speech.cmn import cepstral_mean_norm
from facetorch.speech.features import (
    FBANK_MELS,
    MFCC,
    N_MELS,
    LogMel,
    deltas,
    mfcc,
    n_speech_frames,
    with_deltas,
)
from facetorch.speech.speech_model import SpeechModel, mouth_map_dims

SR = 32000
HOP = 640
N_FFT = 1024


def _hz_to_mel(f):
    return 2595.0 * np.log10(1.0 + f / 700.0)


def _mel_to_hz(m):
    return 700.0 * (10.0 ** (m / 2595.0) - 1.0)


def _mel_filterbank(n_mels: int = N_MELS, sr: int = SR, n_fft: int = N_FFT) -> np.ndarray:
    """(n_fft // 2 + 1, n_mels) HTK triangles, peak 1, written from the textbook definition."""
    edges = _mel_to_hz(np.linspace(_hz_to_mel(0.0), _hz_to_mel(sr / 2), n_mels + 2))
    freqs = np.linspace(0, sr / 2, n_fft // 2 + 1)
    fb = np.zeros((freqs.size, n_mels))
    for m in range(n_mels):
        lo, mid, hi = edges[m], edges[m + 1], edges[m + 2]
        up = (freqs - lo) / (mid - lo)
        down = (hi - freqs) / (hi - mid)
        fb[:, m] = np.clip(np.minimum(up, down), 0, None)
    return fb


def _reference_log_mel(wave: np.ndarray, n_mels: int = N_MELS) -> np.ndarray:
    """(T, n_mels) float64: centred 20 ms symmetric-Hamming frames, |rfft|², mel, log."""
    padded = np.pad(wave, N_FFT // 2, mode="reflect")
    n_frames = 1 + wave.size // HOP
    window = np.zeros(N_FFT)
    start = (N_FFT - HOP) // 2
    window[start : start + HOP] = np.hamming(HOP)
    frames = np.stack([padded[j * HOP : j * HOP + N_FFT] * window for j in range(n_frames)])
    power = np.abs(np.fft.rfft(frames, axis=1)) ** 2
    return np.log(power @ _mel_filterbank(n_mels) + 1e-6)


def _reference_mfcc(wave: np.ndarray, n_coeffs: int = 12) -> np.ndarray:
    """(T, n_coeffs) float64: the log mel energies' DCT-II, c0 dropped."""
    return scipy.fft.dct(_reference_log_mel(wave), type=2, norm="ortho", axis=1)[:, 1 : n_coeffs + 1]


def test_mfcc_is_torchaudios_transform_and_the_module_is_the_functional():
    """mfcc() computes torchaudio.transforms.MFCC(log_mels=True) of the paper's analysis from its
    constants; MFCC.forward calls mfcc() with the constants it holds (bitwise the same: the
    contract), which are not part of its state."""
    import torchaudio

    wave = 0.1 * torch.randn(2, SR // 2 + 77, generator=torch.Generator().manual_seed(3))
    transform = torchaudio.transforms.MFCC(
        sample_rate=SR,
        n_mfcc=13,
        dct_type=2,
        norm="ortho",
        log_mels=True,
        melkwargs=dict(
            n_fft=N_FFT,
            win_length=HOP,
            hop_length=HOP,
            f_min=0.0,
            f_max=SR / 2,
            n_mels=N_MELS,
            window_fn=torch.hamming_window,
            wkwargs={"periodic": False},
            power=2.0,
            center=True,
            pad_mode="reflect",
            mel_scale="htk",
            norm=None,
        ),
    )
    ref = transform(wave)[:, 1:].transpose(1, 2)
    torch.testing.assert_close(mfcc(wave), ref, rtol=0, atol=1e-5)
    assert torch.equal(MFCC()(wave), mfcc(wave))
    assert torch.equal(MFCC().double()(wave.double()), mfcc(wave.double()))
    assert MFCC().state_dict() == {}


def _tone(freq: float, seconds: float = 1.0, amp: float = 0.3) -> torch.Tensor:
    t = torch.arange(int(seconds * SR), dtype=torch.float64) / SR
    return amp * torch.sin(2 * torch.pi * freq * t)


def test_mfcc_matches_float64_reference():
    rng = np.random.default_rng(1)
    wave = 0.1 * rng.standard_normal(SR + 123)  # not a whole number of frames
    wave[4000:9000] += 0.5 * np.sin(2 * np.pi * 700 * np.arange(5000) / SR)
    ours = mfcc(torch.from_numpy(wave))[0].numpy()
    ref = _reference_mfcc(wave)
    assert ours.shape == ref.shape == (n_speech_frames(wave.size, SR), 12)
    np.testing.assert_allclose(ours, ref, atol=1e-4, rtol=0)
    ours32 = mfcc(torch.from_numpy(wave).float())[0].numpy()
    np.testing.assert_allclose(ours32, ref, atol=5e-3, rtol=0)


def test_log_mel_matches_float64_reference_and_streams():
    rng = np.random.default_rng(2)
    wave = 0.1 * rng.standard_normal(SR + 321)
    wave[5000:12000] += 0.5 * np.sin(2 * np.pi * 300 * np.arange(7000) / SR)
    analysis = LogMel().double()
    ours = analysis(torch.from_numpy(wave))[0].numpy()
    ref = _reference_log_mel(wave, FBANK_MELS)
    assert ours.shape == ref.shape == (n_speech_frames(wave.size, SR), FBANK_MELS)
    np.testing.assert_allclose(ours, ref, atol=1e-4, rtol=0)  # the filters are made in float32, as torchaudio's
    pieces, n = analysis.stream(torch.from_numpy(wave).split(9_000))
    assert n == wave.size
    torch.testing.assert_close(pieces[0], torch.from_numpy(ours), rtol=0, atol=1e-9)
    assert LogMel().state_dict() == {}


def test_filterbank_matches_torchaudio():
    ta = AF.melscale_fbanks(N_FFT // 2 + 1, 0.0, SR / 2, N_MELS, SR, norm=None, mel_scale="htk")
    np.testing.assert_allclose(ta.double().numpy(), _mel_filterbank(), atol=1e-5)  # torchaudio builds it in float32


@pytest.mark.parametrize("freq", [300.0, 1000.0, 4000.0])
def test_tone_frames_are_stable_and_peak_in_its_mel_band(freq):
    coeffs = mfcc(_tone(freq))[0]
    interior = coeffs[1:-1]
    assert float(interior.std(0).max()) < 1e-3 * float(interior.abs().max())
    # cepstrally smoothed log-mel spectrum (c0 only shifts it): its peak is the tone's band
    smooth = scipy.fft.idct(np.concatenate([[0.0], interior[0].numpy(), np.zeros(N_MELS - 13)]), norm="ortho")
    centres = _mel_to_hz(np.linspace(_hz_to_mel(0.0), _hz_to_mel(SR / 2), N_MELS + 2))[1:-1]
    assert abs(int(np.argmax(smooth)) - int(np.argmin(np.abs(centres - freq)))) <= 1


def test_tones_are_told_apart():
    low, high = mfcc(_tone(300.0))[0, 5], mfcc(_tone(4000.0))[0, 5]
    assert float((low - high).norm()) > 5.0


def test_silence_is_finite_and_constant_with_no_cepstrum():
    coeffs = mfcc(torch.zeros(SR // 2, dtype=torch.float64))
    assert torch.isfinite(coeffs).all()
    # a constant log-mel spectrum (the floor) has all its energy in c0, which is dropped;
    # what remains is the float32 rounding of torchaudio's DCT matrix times log(1e-6)
    assert float(coeffs.abs().max()) < 1e-4
    # every frame is the same input, so the frames agree to float64 rounding of that ~1e-5
    # residue (the matmul kernel may round row blocks differently: not bitwise)
    torch.testing.assert_close(coeffs, coeffs[:, :1].expand_as(coeffs), atol=1e-12, rtol=0)


def test_bad_audio_raises():
    with pytest.raises(InputError, match="shorter than one speech frame"):
        mfcc(torch.zeros(HOP - 1))
    with pytest.raises(InputError, match="NaN or infinite"):
        mfcc(torch.tensor([0.0, float("nan")]).repeat(HOP))
    with pytest.raises(InputError, match="NaN or infinite"):
        mfcc(torch.full((2 * HOP,), float("inf")))
    with pytest.raises(InputError, match="floating-point"):
        mfcc(torch.zeros(2 * HOP, dtype=torch.int16))
    # a corrupt float file's sample of 1e30 would square to inf in the power spectrum: refused, not NaN
    huge = torch.zeros(4 * HOP)
    huge[HOP] = 1e30
    with pytest.raises(InputError, match="beyond 1e\\+06 times full scale"):
        mfcc(huge)
    with pytest.raises(InputError, match="beyond"):
        MFCC().stream(huge.split(HOP))
    huge[HOP] = 32768.0  # a float file in 16-bit units is sound: finite features
    assert bool(torch.isfinite(mfcc(huge)).all())
    with pytest.raises(InputError, match="convert one with"):
        MFCC()(torch.zeros(2 * HOP, dtype=torch.float64))


def test_padded_batch_equals_one_by_one():
    a = 0.1 * torch.randn(SR // 2, dtype=torch.float64)
    b = 0.1 * torch.randn(SR // 3 + 77, dtype=torch.float64)
    batch = torch.zeros(2, a.numel(), dtype=torch.float64)
    batch[0], batch[1, : b.numel()] = a, b
    out = MFCC().double()(batch, torch.tensor([a.numel(), b.numel()]))
    na, nb = n_speech_frames(a.numel()), n_speech_frames(b.numel())
    torch.testing.assert_close(out[0, :na], mfcc(a)[0], atol=1e-10, rtol=0)
    torch.testing.assert_close(out[1, :nb], mfcc(b)[0], atol=1e-10, rtol=0)
    assert bool((out[1, nb:] == 0).all())
    stacked = torch.stack([a, a.flip(0)])
    torch.testing.assert_close(mfcc(stacked), torch.cat([mfcc(a), mfcc(a.flip(0))]))


@pytest.mark.parametrize("block", [2, 3, 7])
def test_blocks_give_the_frames_of_one_whole_analysis(block):
    g = torch.Generator().manual_seed(3)
    batch = 0.1 * torch.randn(2, SR // 2 + 123, dtype=torch.float64, generator=g)
    lengths = torch.tensor([batch.shape[1], SR // 4 + 5])
    whole = MFCC().double()
    whole.block_frames = 10**9
    blocked = MFCC().double()
    blocked.block_frames = block
    torch.testing.assert_close(blocked(batch, lengths), whole(batch, lengths), atol=1e-10, rtol=0)


@pytest.mark.parametrize("block", [2, 3, 7])
@pytest.mark.parametrize("tail", [0, 1, 319, 320, 321, 639])
def test_stream_of_pieces_gives_the_frames_of_the_whole_clip(block, tail):
    """Pieces of any size (one sample, part of a frame, several blocks), clip ends at every phase of
    the frame grid: the streamed analysis is the whole one."""
    g = torch.Generator().manual_seed(tail)
    wave = 0.1 * torch.randn(20 * 640 + tail, dtype=torch.float64, generator=g)
    whole = MFCC().double()
    streamed = MFCC().double()
    streamed.block_frames = block
    sizes = [1, 640, 5, 3000, 641, 2]
    pieces = list(wave.split([*sizes, wave.numel() - sum(sizes)]))
    frames, n = streamed.stream(iter(pieces))
    assert n == wave.numel()
    torch.testing.assert_close(frames, whole(wave), atol=1e-10, rtol=0)


def test_stream_bad_pieces():
    mfcc = MFCC()
    with pytest.raises(InputError, match="shorter than one speech frame"):
        mfcc.stream([torch.zeros(300), torch.zeros(300)])
    with pytest.raises(InputError, match="NaN"):
        mfcc.stream([torch.zeros(3000), torch.tensor([0.0, float("nan")])])
    with pytest.raises(InputError, match="float64 but this MFCC module is torch.float32"):
        mfcc.stream([torch.zeros(3000, dtype=torch.float64)])
    with pytest.raises(InputError, match=r"\(n,\) tensors"):
        mfcc.stream([torch.zeros(2, 3000)])


def test_cmn_is_zero_mean_per_utterance_respecting_lengths():
    x = torch.randn(3, 20, 12, dtype=torch.float64) + 5.0
    lengths = torch.tensor([20, 7, 13])
    y = cepstral_mean_norm(x, lengths)
    for i, n in enumerate(lengths.tolist()):
        ref = x[i, :n].numpy() - x[i, :n].numpy().mean(0)
        np.testing.assert_allclose(y[i, :n].numpy(), ref, atol=1e-12)
        assert bool((y[i, n:] == 0).all())
    torch.testing.assert_close(cepstral_mean_norm(x), x - x.mean(1, keepdim=True))


@pytest.mark.parametrize("src, dst", [(25, 50), (50, 25), (30, 50), (29.97, 50)])
def test_resample_is_exact_on_linear_signals(src, dst):
    t_in = torch.arange(40, dtype=torch.float64) / src
    signal = torch.stack([3.0 - 2.0 * t_in, 0.5 * t_in], -1)  # (T, 2), linear in time
    out = resample_frames(signal, src, dst)
    t_out = torch.arange(out.shape[0], dtype=torch.float64) / dst
    inside = t_out <= t_in[-1] + 1e-12
    expected = torch.stack([3.0 - 2.0 * t_out, 0.5 * t_out], -1)
    torch.testing.assert_close(out[inside], expected[inside], atol=1e-12, rtol=0)
    torch.testing.assert_close(out[~inside], signal[-1].expand_as(out[~inside]))  # held at the end


def test_resample_round_trip_and_pairing():
    x = torch.randn(2, 17, 5, dtype=torch.float64)
    up = resample_frames(x, 25, 50, n_out=2 * 17 + 1)
    torch.testing.assert_close(up[:, 0:34:2], x)  # video frame i is speech frame 2i
    torch.testing.assert_close(up[:, 1:33:2], (x[:, :-1] + x[:, 1:]) / 2)
    torch.testing.assert_close(resample_frames(up, 50, 25, n_out=17), x)
    torch.testing.assert_close(resample_frames(x[0], 25, 50), resample_frames(x, 25, 50)[0])
    assert resample_frames(x, 25, 50).shape == (2, 34, 5)


def test_interpolate_at_matches_numpy_and_batches():
    x = torch.randn(2, 7, 3, dtype=torch.float64)
    pos = torch.tensor([0.0, 0.5, 2.25, 5.9, 6.0, 3.0], dtype=torch.float64)
    ref = np.stack([np.interp(pos.numpy(), np.arange(7), x[0, :, d].numpy()) for d in range(3)], 1)
    torch.testing.assert_close(interpolate_at(x[0], pos), torch.from_numpy(ref), atol=1e-12, rtol=0)
    # bitwise is the contract: each clip of the float64 batch is computed alone
    assert torch.equal(interpolate_at(x, pos), torch.stack([interpolate_at(x[0], pos), interpolate_at(x[1], pos)]))
    assert torch.equal(
        interpolate_at(x[0, :1], torch.zeros(2, dtype=torch.float64)), x[0, :1].expand(2, -1)
    )  # one frame
    # resample_frames is the interpolation at the other rate's times, held past the end
    times = (torch.arange(15, dtype=torch.float64) * 0.5).clamp(max=6)
    assert torch.equal(resample_frames(x, 25, 50, 15), interpolate_at(x, times))


def test_n_speech_frames_matches_mfcc_and_tensors():
    for n in (HOP, HOP + 1, 2 * HOP - 1, 5 * HOP):
        assert mfcc(torch.zeros(n)).shape[1] == n_speech_frames(n, SR)
    assert n_speech_frames(torch.tensor([640, 1280]), SR).tolist() == [2, 3]
    assert n_speech_frames(48000, 48000) == 51


def test_other_sample_rate():
    wave = torch.randn(16000, dtype=torch.float64)
    assert mfcc(wave, sample_rate=16000).shape == (1, 51, 12)


def test_speech_model_fit_forward_and_state(real):
    data, sr = sf.read(real / "audio" / "RD_Radio31_000.wav", dtype="float64", always_2d=True)
    wave = AF.resample(torch.from_numpy(data.mean(1)[: 3 * sr]), sr, SR)
    model = SpeechModel.fit([wave[: 2 * SR], wave[2 * SR :]], variance=0.98)
    assert 1 <= model.pca.n_components <= 12
    feats = model.features(wave)
    assert torch.isfinite(feats).all()
    torch.testing.assert_close(model(wave), model.pca.project(cepstral_mean_norm(mfcc(wave))))
    # a zero-padded batch of two clips equals the clips one by one
    a, b = wave[:SR], wave[SR : SR + SR // 2]
    batch = torch.stack([a, torch.nn.functional.pad(b, (0, SR - b.numel()))])
    out = model(batch, torch.tensor([SR, b.numel()]))
    torch.testing.assert_close(out[0], model(a)[0])
    nb = n_speech_frames(b.numel())
    torch.testing.assert_close(out[1, :nb], model(b)[0])
    assert bool((out[1, nb:] == 0).all())
    # the state restores through plain tensors; float32 follows .to()
    restored = SpeechModel(PCA.empty(dtype=torch.float64)).double()
    restored.load_state_dict(model.state_dict())
    torch.testing.assert_close(restored(wave), model(wave))
    assert model.float()(wave.float()).dtype == torch.float32


def _mouth_of(b: torch.Tensor, lag: int, weight: torch.Tensor) -> torch.Tensor:
    """A mouth run (T, m) that is an exact linear function of the speech at t + lag ± 1 (its end repeated)."""
    return context_stack(b, 1)[(torch.arange(b.shape[0]) + lag).clamp(max=b.shape[0] - 1)] @ weight + 0.5


def test_mouth_map_recovers_a_linear_mouth_and_reads_like_the_pairs(real):
    data, sr = sf.read(real / "audio" / "RD_Radio31_000.wav", dtype="float64", always_2d=True)
    wave = AF.resample(torch.from_numpy(data.mean(1)[: 6 * sr]), sr, SR)
    clips = [wave[: 3 * SR], wave[3 * SR :]]
    plain = SpeechModel.fit(clips, variance=1.0, kind="fbank")
    assert not plain.mapped and plain.pca.dim == FBANK_MELS
    b = [plain(c)[0] for c in clips]  # (151, 40) each: 300 pairs for 120 weights a mouth parameter
    weight = torch.randn(3, FBANK_MELS, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    weight[:, 8:] = 0  # the mouth reads the leading components, which the smallest penalty hardly shrinks
    mouths = [_mouth_of(r, 2, weight.flatten(0, 1)) for r in b]
    mapped = plain.with_mouth_map(b, mouths, lag=2, context=1, mouth_map="linear")
    assert mapped.mapped and mapped.context == 1 and mapped.map_weight.shape == (3 * FBANK_MELS, 3)
    for clip, mouth in zip(clips, mouths, strict=True):  # b_S(t + lag) of the whole clip predicts the mouth at t
        out = mapped(clip)[0]
        assert out.shape == (n_speech_frames(clip.numel()), 3)
        # every direction kept: b_S are the predicted mouths' coordinates in an orthonormal basis
        ones = torch.ones(out.shape[0] - 2, 1, dtype=out.dtype)
        fit = torch.linalg.lstsq(torch.cat([out[2:], ones], 1), mouth[:-2]).solution
        # (up to ridge's shrinkage, a few per cent; a frame off in the pairing misses by more than the mouth's sd)
        torch.testing.assert_close(fit[:3] @ fit[:3].T, torch.eye(3, dtype=fit.dtype), rtol=0, atol=0.1)
        err = (torch.cat([out[2:], ones], 1) @ fit - mouth[:-2]).square().mean().sqrt() / mouth.std()
        assert err < 0.05, err
    # one direction kept: the predicted mouths' leading one, so the mouths' own leading one
    leading = plain.with_mouth_map(b, mouths, lag=2, context=1, max_dims=1, mouth_map="linear")
    out, mouth = leading(clips[0])[0], mouths[0]
    main = torch.linalg.svd(torch.cat(mouths) - torch.cat(mouths).mean(0), full_matrices=False).Vh[0]
    assert out.shape[1] == 1 and abs(float(torch.corrcoef(torch.stack([out[2:, 0], mouth[:-2] @ main]))[0, 1])) > 0.99
    # a zero-padded batch equals the clips one by one; the stream equals the whole clip
    assert_padded_batch_is_clips_one_by_one(mapped, wave, SR)
    streamed, n = mapped.stream(wave.split(11_111))
    assert n == wave.numel()
    torch.testing.assert_close(streamed, mapped(wave), rtol=1e-6, atol=1e-8)
    # the map and its context are state and config
    restored = SpeechModel(PCA.empty(dtype=torch.float64), **mapped.config).double()
    restored.load_state_dict(mapped.state_dict())
    torch.testing.assert_close(restored(wave), mapped(wave))
    with pytest.raises(InputError, match="already has a mouth map"):
        mapped.with_mouth_map(b, b, 2, 1)
    with pytest.raises(InputError, match="same frames"):
        plain.with_mouth_map(b, [m[:-1] for m in mouths], 2, 1)
    with pytest.raises(FitError, match="longer than the audio-visual lag"):
        plain.with_mouth_map([r[:3] for r in b], [m[:3] for m in mouths], 3, 1)
    with pytest.raises(InputError, match="at least 1 direction"):
        plain.with_mouth_map(b, mouths, 2, 1, max_dims=0)
    with pytest.raises(InputError, match="mouth map must be one of"):
        plain.with_mouth_map(b, mouths, 2, 1, mouth_map="mlp")
    # a file of version 9 names no mouth map: its map is linear
    old = {k: v for k, v in mapped.config.items() if k != "mouth_map"}
    restored = SpeechModel(PCA.empty(dtype=torch.float64), **old).double()
    restored.load_state_dict(mapped.state_dict())
    assert restored.mouth_map == "linear" and restored.net is None
    torch.testing.assert_close(restored(wave), mapped(wave))


def test_mouth_map_dims_is_the_largest_covariance_the_frames_per_state_estimate():
    for n_pairs, n_states in [(24_000, 16), (3_000, 16), (750, 16), (10, 16), (1_000_000, 4)]:
        d = mouth_map_dims(n_pairs, n_states)
        per_state = n_pairs / n_states
        assert d == 1 or d * (d + 1) / 2 <= per_state  # brute force: d fits, d + 1 does not
        assert (d + 1) * (d + 2) / 2 > per_state


def test_speech_model_on_silence_is_finite():
    model = SpeechModel.fit(0.1 * torch.randn(SR, dtype=torch.float64), n_components=3)
    assert torch.isfinite(model(torch.zeros(SR // 4, dtype=torch.float64))).all()


@pytest.mark.parametrize("radius", [1, 2, 3])
def test_deltas_match_torchaudio_and_batch_by_length(radius):
    x = torch.randn(3, 25, 4, dtype=torch.float64)
    lengths = torch.tensor([25, 9, 1])
    out = deltas(x, lengths, radius)
    for i, n in enumerate(lengths.tolist()):
        ref = AF.compute_deltas(x[i, :n].T, win_length=2 * radius + 1, mode="replicate").T
        torch.testing.assert_close(out[i, :n], ref, atol=1e-12, rtol=0)
        assert bool((out[i, n:] == 0).all())
    # a linear ramp has Δ = its slope wherever the window stays inside
    ramp = (3.0 * torch.arange(12, dtype=torch.float64) - 1.0).reshape(1, 12, 1)
    torch.testing.assert_close(
        deltas(ramp, radius=radius)[0, radius:-radius, 0], torch.full((12 - 2 * radius,), 3.0, dtype=torch.float64)
    )


def test_with_deltas_orders_and_bad_input():
    x = torch.randn(2, 10, 3, dtype=torch.float64)
    lengths = torch.tensor([10, 6])
    torch.testing.assert_close(with_deltas(x, 0), x)
    full = with_deltas(x, 2, lengths)
    assert full.shape == (2, 10, 9)
    d1 = deltas(x, lengths)
    torch.testing.assert_close(full[..., 3:6], d1)
    torch.testing.assert_close(full[..., 6:], deltas(d1, lengths))
    torch.testing.assert_close(with_deltas(x, 1, lengths), full[..., :6])
    assert bool((full[1, 6:] == 0).all())
    with pytest.raises(InputError, match="order"):
        with_deltas(x, 3)
    with pytest.raises(InputError, match="shape"):
        with_deltas(x[0], 1)
    with pytest.raises(InputError, match="radius"):
        deltas(x, radius=0)


def test_speech_model_fit_takes_utterances_not_batches():
    g = torch.Generator().manual_seed(0)
    two = 0.1 * torch.randn(2, SR, generator=g, dtype=torch.float64)
    # a list of utterances: each its own CMN, the frames pooled
    model = SpeechModel.fit(list(two), n_components=4)
    pooled = torch.cat([cepstral_mean_norm(mfcc(w))[0] for w in two])
    torch.testing.assert_close(model.pca.eigenvalues, PCA.fit(pooled, n_components=4).eigenvalues)
    # a (B, N) or (C, N) tensor is not one utterance joined end to end
    for wrong in (two, [two[0], two[1:]], [two[0], two[0, 0]]):
        with pytest.raises(InputError, match=r"\(N,\) waveforms"):
            SpeechModel.fit(wrong, n_components=4)
