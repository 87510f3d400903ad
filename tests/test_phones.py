"""Phone features (the phones extra): shape, rate, determinism, the missing extra, the speech model's kinds."""

from __future__ import annotations

import sys

import pytest
import torch

from facetorch.errors import MissingExtraError
from facetorch.io.audio import load_audio
from facetorch.speech import phones
from facetorch.speech.features import n_speech_frames
from facetorch.speech.speech_model import SpeechModel

needs_extra = pytest.mark.skipif(
    not phones.phones_available(), reason="the phones extra is not installed: pip install 'facetorch[phones]'"
)


@pytest.fixture(scope="module")
def speech(real):
    """A real English utterance (8 s of one talker) at 32 kHz."""
    wave, _ = load_audio(real / "video" / "WDA_KatieHill_000.mp4")
    return wave[: 8 * 32000]


def test_missing_extra_is_one_line_naming_it(monkeypatch):
    phones._decoder.cache_clear()
    monkeypatch.setitem(sys.modules, "pocketsphinx", None)  # import pocketsphinx now fails
    try:
        for call in (
            lambda: phones.phone_features(torch.zeros(3200)),
            lambda: SpeechModel.fit(torch.zeros(32000), kind="phones"),
            phones.require_phones,
        ):
            with pytest.raises(MissingExtraError, match=r"pip install 'facetorch\[phones\]'") as info:
                call()
            assert "\n" not in str(info.value)
        assert not phones.phones_available()
    finally:
        phones._decoder.cache_clear()


def test_phone_table_covers_the_classes():
    assert set(phones.PHONE_CLASS) <= set(phones.OPENNESS)
    assert phones.OPENNESS["AA"] == 1.0 and phones.OPENNESS["M"] == 0.0
    assert sorted(set(phones.PHONE_CLASS.values())) == list(range(len(phones.CLASSES)))  # no class is empty


@needs_extra
@pytest.mark.parametrize("seconds", [1.0, 3.3])
def test_features_have_one_row_per_speech_frame(speech, seconds):
    wave = speech[: int(seconds * 32000)]
    x = phones.phone_features(wave)
    assert x.shape == (n_speech_frames(wave.numel()), len(phones.CLASSES)) and x.dtype == torch.float32
    torch.testing.assert_close(x.sum(1), torch.ones(x.shape[0]))
    assert bool((x >= 0).all())
    assert phones.openness(wave).shape == (x.shape[0],)


@needs_extra
def test_features_are_deterministic(speech):
    # the same decoder on the same samples gives the same segmentation: bitwise identity is the contract
    assert torch.equal(phones.phone_features(speech), phones.phone_features(speech.clone()))


@needs_extra
def test_time_axis_follows_the_audio(speech):
    """Speech delayed by 0.4 s of silence gives the same phones 20 frames (at 50 Hz) later, and
    the recogniser's 16 kHz input gives the same frames as 32 kHz."""
    plain = phones.phone_features(speech, sigma=0).argmax(1)
    delayed = phones.phone_features(torch.cat([torch.zeros(12800), speech]), sigma=0).argmax(1)
    assert delayed.shape[0] == plain.shape[0] + 20
    agree = (delayed[20:] == plain).float().mean()
    assert agree > 0.8, float(agree)
    low = torch.nn.functional.avg_pool1d(speech[None, None], 2)[0, 0]  # a crude 16 kHz version
    assert phones.phone_features(low, sample_rate=16000).shape[0] == n_speech_frames(low.numel(), 16000)


@needs_extra
def test_speech_model_of_phones_and_both(speech):
    for kind, width in (("phones", len(phones.CLASSES)), ("mfcc+phones", 12 + len(phones.CLASSES))):
        model = SpeechModel.fit([speech[: 4 * 32000], speech[4 * 32000 :]], variance=1.0, kind=kind)
        features = model.features(speech)
        assert features.shape == (1, n_speech_frames(speech.numel()), width)
        torch.testing.assert_close(features[0, :, -len(phones.CLASSES) :], phones.phone_features(speech))
        streamed, n = model.stream(speech.split(10_000))
        assert n == speech.numel()
        torch.testing.assert_close(streamed, model(speech))


@needs_extra
def test_model_of_mfcc_and_phones_round_trips(synth, tmp_path):
    from facetorch.model import TalkingHead

    corpus = synth(seconds=6.0, size=64)
    head = TalkingHead.fit(corpus, states=4, n_iter=5, speech_kind="mfcc+phones")
    assert head.speech.kind == "mfcc+phones"
    loaded = TalkingHead.load(head.save(tmp_path / "phones.pt"))
    assert loaded.speech.kind == "mfcc+phones"
    wave = corpus.audio[: 2 * 32000]
    torch.testing.assert_close(loaded.speech_parameters(wave), head.speech_parameters(wave))
    assert torch.equal(loaded.animate(wave).trellis.index, head.animate(wave).trellis.index)


def test_train_without_the_extra_is_one_line(synth, tmp_path, monkeypatch, capsys):
    from facetorch.cli import main
    from facetorch.io.corpus import save_corpus

    folder = save_corpus(synth(seconds=2.0, size=64), tmp_path / "c")
    phones._decoder.cache_clear()
    monkeypatch.setitem(sys.modules, "pocketsphinx", None)
    try:
        code = main(["train", str(folder), "-o", str(tmp_path / "m.pt"), "--speech", "phones"])
    finally:
        phones._decoder.cache_clear()
    err = capsys.readouterr().err.strip()
    assert code == 2 and err.count("\n") == 0 and "facetorch[phones]" in err, err
    assert not (tmp_path / "m.pt").exists()
