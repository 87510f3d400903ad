"""CMN with the silence fallback (facetorch.speech.cmn), against brute force per utterance."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
import torch
import torchaudio.functional as AF

from facetorch.errors import InputError
from facetorch.speech.cmn import (
    MIN_SPEECH_FRACTION,
    QUIET_QUANTILE,
    SPEECH_DB,
    cepstral_mean_norm,
    silence_offset,
    speech_activity,
)
from facetorch.speech.features import mfcc
from facetorch.speech.speech_model import SpeechModel
from facetorch.synthetic import make_corpus

SR = 32000
REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"


def _batch(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(3, 40, 5) float64 features, (3, 40) energies, lengths (40, 23, 31)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(3, 40, 5, generator=g, dtype=torch.float64)
    energy = 40 * torch.rand(3, 40, generator=g, dtype=torch.float64)
    energy[1] = 3 * torch.rand(40, generator=g, dtype=torch.float64)  # no speech: within 3 dB
    return x, energy, torch.tensor([40, 23, 31])


def test_speech_activity_is_the_quantile_rule_per_utterance():
    x, energy, lengths = _batch()
    active = speech_activity(energy, lengths)
    for b, n in enumerate(lengths.tolist()):
        e = energy[b, :n].numpy()
        floor = np.quantile(e, QUIET_QUANTILE, method="lower")
        assert active[b, :n].tolist() == (e >= floor + SPEECH_DB).tolist()
        assert not active[b, n:].any()
    assert not active[1].any() and active[0].any()
    with pytest.raises(InputError, match=r"\(B, T\)"):
        speech_activity(energy[0])


def test_cmn_with_speech_is_plain_and_without_is_anchored_on_the_quiet_frames():
    x, energy, lengths = _batch()
    active = speech_activity(energy, lengths)
    offset = torch.tensor([1.0, -2.0, 0.5, 0.0, 3.0], dtype=torch.float64)
    got = cepstral_mean_norm(x, lengths, active, offset)
    for b, n in enumerate(lengths.tolist()):
        xs, speech = x[b, :n], active[b, :n]
        if speech.double().mean() >= MIN_SPEECH_FRACTION:
            want = xs - xs.mean(0)
        else:
            want = xs - xs[~speech].mean(0) - offset
        torch.testing.assert_close(got[b, :n], want)
        assert (got[b, n:] == 0).all()
    # no activity or no offset (a model without one): plain CMN for every utterance
    plain = cepstral_mean_norm(x, lengths)
    for b, n in enumerate(lengths.tolist()):
        torch.testing.assert_close(plain[b, :n], x[b, :n] - x[b, :n].mean(0))
    torch.testing.assert_close(cepstral_mean_norm(x, lengths, active, offset[:0]), plain)


def test_silence_offset_is_the_mean_gap_of_the_utterances_with_speech():
    x, energy, lengths = _batch()
    active = speech_activity(energy, lengths)
    want = []
    for b, n in enumerate(lengths.tolist()):
        xs, speech = x[b, :n], active[b, :n]
        if MIN_SPEECH_FRACTION <= speech.double().mean() < 1:
            want.append(xs.mean(0) - xs[~speech].mean(0))
    assert len(want) == 2  # utterance 1 has no speech
    torch.testing.assert_close(silence_offset(x, active, lengths), torch.stack(want).mean(0))
    assert silence_offset(x[1:2], active[1:2]).shape == (0,)


def _real_speech() -> torch.Tensor:
    data, sr = sf.read(REAL / "audio" / "RD_Radio31_000.wav", dtype="float32", always_2d=True)
    return AF.resample(torch.from_numpy(data.mean(1)[: 4 * sr]), sr, SR)


def test_a_speech_model_puts_silence_where_its_training_silences_are():
    """The synthetic speaker (pauses between words): digital silence or faint noise, CMN'd with the
    fallback, lands near the training clips' quiet frames (0.08 of the distance plain CMN leaves
    with this seed, at most 0.26 over seeds 0-3), where plain CMN would put it at zero."""
    wave = make_corpus(seconds=4.0, size=64, speaker=0, seed=0).audio
    clips = [wave[: 2 * SR], wave[2 * SR :]]
    model = SpeechModel.fit(clips, n_components=6)
    assert model.silence_offset.shape == (12,)
    for clip in clips:
        # a training clip holds speech: plain CMN
        cepstra, energy = mfcc(clip, energy=True)
        features = model.features(clip)[0]
        torch.testing.assert_close(features, (cepstra - cepstra.mean(1, keepdim=True))[0])
        quiet = features[~speech_activity(energy)[0]].mean(0)
        for silence in (torch.zeros(3 * SR), 1e-4 * torch.randn(3 * SR, generator=torch.Generator().manual_seed(0))):
            landed = model.features(silence)[0].mean(0)
            assert (landed - quiet).norm() < 0.5 * quiet.norm(), ((landed - quiet).norm(), quiet.norm())
    torch.testing.assert_close(model.features(torch.zeros(SR))[0], -model.silence_offset.expand(51, 12))
    # streamed in pieces, the fallback is the same
    whole = model(torch.zeros(3 * SR))
    streamed, n = model.stream(torch.zeros(3 * SR).split(7000))
    assert n == 3 * SR
    torch.testing.assert_close(streamed, whole)


def test_real_speech_gets_plain_cmn_and_old_models_no_fallback():
    wave = _real_speech()
    model = SpeechModel.fit([wave[: 2 * SR], wave[2 * SR :]], n_components=6)
    cepstra = mfcc(wave)
    torch.testing.assert_close(model.features(wave), cepstra - cepstra.mean(1, keepdim=True))
    # a model without an offset (a file older than format version 7) keeps plain CMN, even for silence
    old = SpeechModel(model.pca, silence_offset=None)
    torch.testing.assert_close(old.features(torch.zeros(SR)), torch.zeros(1, 51, 12))
