"""The convolution mouth map: batching by length, state round trips, determinism, and a nonlinear
mapping it learns where ridge regression cannot; then the speech model that holds it."""

from __future__ import annotations

import pytest
import soundfile as sf
import torch
import torchaudio.functional as AF
from _batches import assert_padded_batch_is_clips_one_by_one

from facetorch.core.pca import PCA
from facetorch.core.ridge import RidgeRegression, context_stack
from facetorch.errors import FitError, InputError
from facetorch.speech.features import n_speech_frames
from facetorch.speech.mouth_net import PLAIN, REGULARISED, REGULARISED_FROM, ConvMouthMap, Training, band_mask
from facetorch.speech.speech_model import SpeechModel

SR = 32000


def _speech(n_runs: int, frames: int, seed: int, k: int = 3) -> list[torch.Tensor]:
    """Smooth random speech-like runs (T, k): white noise through a 5-frame moving average."""
    g = torch.Generator().manual_seed(seed)
    noise = torch.randn(n_runs, k, frames + 4, generator=g)
    return list(torch.nn.functional.avg_pool1d(noise, 5, 1).transpose(1, 2) * 5**0.5)


def _mouth(b: torch.Tensor, lag: int) -> torch.Tensor:
    """A mouth (T, 2) that is a nonlinear function of the speech at t + lag ± 2, which no linear
    map approaches: |b₀| of the frame ahead (even) and b₁·b₂ two frames behind (a product)."""
    ahead = b[(torch.arange(b.shape[0]) + lag + 1).clamp(max=b.shape[0] - 1)]
    behind = b[(torch.arange(b.shape[0]) + lag - 2).clamp(0, b.shape[0] - 1)]
    return torch.stack([ahead[:, 0].abs(), behind[:, 1] * behind[:, 2]], 1)


def _relative_error(predicted: torch.Tensor, truth: torch.Tensor) -> float:
    return float((predicted - truth).square().mean() / truth.var(0).mean())


@pytest.fixture(scope="module")
def fitted() -> tuple[ConvMouthMap, list[torch.Tensor]]:
    b = _speech(24, 150, seed=0)
    return ConvMouthMap.fit(b, [_mouth(r, 2) for r in b], lag=2, seed=0, width=32, epochs=60), b


def test_conv_map_learns_a_nonlinear_mouth_that_ridge_cannot(fitted) -> None:
    net, b = fitted
    lag, held = 2, _speech(8, 150, seed=1)
    truth = torch.cat([_mouth(r, lag)[: r.shape[0] - lag] for r in held])
    with torch.no_grad():
        conv = torch.cat([net(r[None])[0, lag:] for r in held])
    # the linear map on the same ±5 frames around t + lag, fitted on the same runs
    x = torch.cat([context_stack(r, 5)[lag:] for r in b])
    ridge = RidgeRegression.fit(x, torch.cat([_mouth(r, lag)[: r.shape[0] - lag] for r in b]))
    linear = ridge(torch.cat([context_stack(r, 5)[lag:] for r in held]))
    conv_err, linear_err = _relative_error(conv, truth), _relative_error(linear, truth)
    # an even function and a product: a line sees almost nothing (measured 0.99–1.01 over five
    # seeds of data and net), the net most of it (0.035–0.046)
    assert linear_err > 0.8, linear_err
    assert conv_err < 0.2, conv_err


def test_conv_map_batches_by_length_and_reads_no_frame_beyond_it(fitted) -> None:
    net, b = fitted
    one, two = b[0], b[1][:37]
    batch = torch.stack([one, torch.nn.functional.pad(two, (0, 0, 0, one.shape[0] - two.shape[0]))])
    with torch.no_grad():
        out = net(batch, torch.tensor([one.shape[0], two.shape[0]]))
        torch.testing.assert_close(out[0], net(one[None])[0])
        torch.testing.assert_close(out[1, :37], net(two[None])[0])
        assert not out[1, 37:].any()
        # what lies beyond a length changes nothing within it
        noisy = batch.clone()
        noisy[1, 37:] = 1e3
        torch.testing.assert_close(net(noisy, torch.tensor([one.shape[0], 37])), out)
    with pytest.raises(InputError):
        net(batch[..., :2])


def test_conv_map_state_round_trips_bitwise_and_training_is_seeded(fitted) -> None:
    net, b = fitted
    restored = ConvMouthMap(**net.config)
    restored.load_state_dict(net.state_dict())
    with torch.no_grad():
        # bitwise is the contract: the same buffers through the same ops
        assert torch.equal(restored(b[0][None]), net(b[0][None]))
    runs, mouths = b[:6], [_mouth(r, 0) for r in b[:6]]
    state = torch.get_rng_state()
    first, again, other = (ConvMouthMap.fit(runs, mouths, 0, seed=s, width=8, epochs=3) for s in (4, 4, 5))
    assert torch.equal(torch.get_rng_state(), state)  # its own generator: the global one untouched
    for name, value in first.state_dict().items():
        assert torch.equal(value, again.state_dict()[name]), name  # bitwise: the contract of a seed
    assert not torch.equal(first.conv_weight, other.conv_weight)
    # training runs on one intra-op thread whatever the caller's, and gives the caller's count back
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        two = ConvMouthMap.fit(runs, mouths, 0, seed=4, width=8, epochs=3)
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)
    for name, value in first.state_dict().items():
        assert torch.equal(value, two.state_dict()[name]), name  # bitwise: the same kernels on one thread


def test_conv_map_refuses_runs_that_do_not_pair() -> None:
    b = _speech(2, 20, seed=0)
    with pytest.raises(InputError, match="same frames"):
        ConvMouthMap.fit(b, [r[:-1] for r in b], 0)
    with pytest.raises(FitError, match="longer than the audio-visual lag"):
        ConvMouthMap.fit(b, b, 20)


def test_speech_model_with_a_conv_map_batches_streams_and_round_trips(real) -> None:
    data, sr = sf.read(real / "audio" / "RD_Radio31_000.wav", dtype="float64", always_2d=True)
    wave = AF.resample(torch.from_numpy(data.mean(1)[: 6 * sr]), sr, SR).float()
    clips = [wave[i * SR : (i + 1) * SR] for i in range(6)]
    plain = SpeechModel.fit(clips, variance=1.0, kind="fbank")
    b = [plain(c)[0] for c in clips]
    mapped = plain.with_mouth_map(b, [_mouth(r, 1) for r in b], lag=1, context=8, max_dims=2, mouth_map="conv")
    assert mapped.mapped and mapped.mouth_map == "conv" and mapped.context == mapped.net.radius
    assert mapped(wave).shape == (1, n_speech_frames(wave.numel()), 2)
    assert_padded_batch_is_clips_one_by_one(mapped, wave, SR)
    streamed, _ = mapped.stream(wave.split(11_111))
    torch.testing.assert_close(streamed, mapped(wave), rtol=1e-5, atol=1e-6)
    restored = SpeechModel(PCA.empty(), **mapped.config)
    restored.load_state_dict(mapped.state_dict())
    assert restored.net is not None
    assert torch.equal(restored(wave), mapped(wave))  # bitwise: a round trip restores the buffers exactly
    with pytest.raises(InputError, match="mouth map must be one of"):
        SpeechModel(PCA.empty(), kind="fbank", mouth_map="mlp")


@pytest.mark.parametrize(("n_runs", "epochs"), [(3, 100), (12, 67), (40, 30)])
def test_conv_map_trains_more_epochs_on_fewer_runs(n_runs: int, epochs: int) -> None:
    # PLAIN: 200 steps of 4 runs, within 30–100 epochs: 1 step an epoch → 100 epochs (capped),
    # 3 → 67, 10 → 30 (at least); the default is then that many explicit epochs, bit for bit
    assert PLAIN == Training(band=0.0, members=1, steps=200, epochs=(30, 100))
    b = _speech(n_runs, 12, seed=3)
    mouths = [_mouth(r, 0) for r in b]
    default, explicit = (ConvMouthMap.fit(b, mouths, 0, width=4, epochs=e) for e in (None, epochs))
    for name, value in default.state_dict().items():
        assert torch.equal(value, explicit.state_dict()[name]), name
    with pytest.raises(InputError, match="epochs"):
        ConvMouthMap.fit(b, mouths, 0, epochs=0)


def test_band_mask_zeroes_whole_bands_with_the_chances_counted_by_hand() -> None:
    k, width, n = 7, 3, 20000
    x = torch.randn(n, 2, k, generator=torch.Generator().manual_seed(0)) + 10  # no zero but the masked
    one = band_mask(x, width, 1, torch.Generator().manual_seed(1))
    zero = one == 0
    assert torch.equal(zero[:, 0], zero[:, 1])  # the same coordinates at every frame
    assert torch.equal(one[~zero], x[~zero])  # the rest untouched
    runs = zero[:, 0].int().diff(dim=1, prepend=torch.zeros(n, 1, dtype=torch.int)).clamp(min=0).sum(1)
    assert int(runs.max()) == 1 and int(zero[:, 0].sum(1).max()) == width  # one band, at most `width` wide
    # P(coordinate j masked) = Σ_w 1/(width+1) · #{first ∈ [0, k−w] : first ≤ j < first + w} / (k − w + 1)
    chance = torch.tensor(
        [
            sum(sum(f <= j < f + w for f in range(k - w + 1)) / (k - w + 1) for w in range(width + 1)) / (width + 1)
            for j in range(k)
        ]
    )
    assert torch.allclose(zero[:, 0].double().mean(0), chance.double(), atol=0.015)  # 4 SE at n = 20 000
    two = band_mask(x, width, 2, torch.Generator().manual_seed(1)) == 0
    assert torch.allclose(two[:, 0].double().mean(0), 1 - (1 - chance.double()) ** 2, atol=0.015)  # independent bands
    assert band_mask(x, 0, 2) is x and band_mask(x, 3, 0) is x
    again = band_mask(x, width, 1, torch.Generator().manual_seed(1))
    assert torch.equal(again, one)  # seeded


def test_conv_map_refuses_bands_and_members_it_cannot_train() -> None:
    b = _speech(2, 12, seed=3)
    for kwargs in ({"band": 1.0}, {"band": -0.1}, {"bands": -1}, {"members": 0}):
        with pytest.raises(InputError, match="band|members"):
            ConvMouthMap.fit(b, b, 0, **kwargs)


def test_an_ensemble_is_the_mean_of_its_members_trained_alone() -> None:
    b = _speech(6, 40, seed=5, k=10)
    mouths = [_mouth(r, 1) for r in b]
    kwargs = {"width": 8, "epochs": 4, "band": 0.3}
    both = ConvMouthMap.fit(b, mouths, 1, seed=7, members=2, **kwargs)
    alone = [ConvMouthMap.fit(b, mouths, 1, seed=s, members=1, **kwargs) for s in (7, 1007)]
    assert both.members == 2 and all(net.members == 1 for net in alone)
    for name, value in both.state_dict().items():  # member e is the net of seed + 1000 e, bit for bit
        expected = (
            torch.cat([net.state_dict()[name] for net in alone]) if value.dim() > 1 else alone[0].state_dict()[name]
        )
        assert torch.equal(value, expected), name
    with torch.no_grad():
        batch = torch.stack(b)
        mean = (alone[0](batch) + alone[1](batch)) / 2
        torch.testing.assert_close(both(batch), mean)
        short = b[1][:25]
        padded = both(torch.stack([b[0], torch.nn.functional.pad(short, (0, 0, 0, 15))]), torch.tensor([40, 25]))
        torch.testing.assert_close(padded[1, :25], both(short[None])[0])
        assert torch.equal(padded[1, 25:], torch.zeros(15, 2))


def test_nets_are_regularised_by_the_data_and_old_states_load_as_one_net() -> None:
    assert (REGULARISED, REGULARISED_FROM) == (Training(band=0.3, members=2, steps=600, epochs=(30, 300)), 1500)
    few, many = _speech(2, 100, seed=6, k=10), _speech(8, 188, seed=6, k=10)  # 200 and 1504 targets
    # many: 8 runs, 2 steps an epoch → 300 epochs (600 steps); few: 1 step → 100 (PLAIN's cap)
    for runs, schedule, epochs in ((few, PLAIN, 100), (many, REGULARISED, 300)):
        mouths = [_mouth(r, 0) for r in runs]
        default = ConvMouthMap.fit(runs, mouths, 0, width=2, dilations=(1,))
        explicit = ConvMouthMap.fit(
            runs, mouths, 0, width=2, dilations=(1,), epochs=epochs, band=schedule.band, members=schedule.members
        )
        assert default.members == schedule.members
        for name, value in default.state_dict().items():
            assert torch.equal(value, explicit.state_dict()[name]), name
    net = ConvMouthMap.fit(few, [_mouth(r, 0) for r in few], 0, width=4, epochs=2)
    old = {k: v[0] if k.endswith(("_weight", "_bias")) else v for k, v in net.state_dict().items()}  # format 11
    assert old["in_weight"].dim() == 2
    restored = ConvMouthMap(**net.config)
    restored.load_state_dict(old)
    assert restored.members == 1
    with torch.no_grad():
        assert torch.equal(restored(few[0][None]), net(few[0][None]))
