"""Held-out lip-sync evaluation: metrics against references, baselines, the trained model beats the mean mouth."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from _trained import corpora, refit, trained

from facetorch.appearance.shape import procrustes
from facetorch.core.rates import SPEECH_RATE, resample_frames
from facetorch.errors import InputError
from facetorch.evaluate import (
    BASELINES,
    Evaluation,
    _scores,
    baselines_available,
    evaluate,
    pearson,
    state_means,
)
from facetorch.io.corpus import Corpus
from facetorch.io.layout import mouth_opening
from facetorch.speech import phones


@pytest.fixture(scope="module")
def result() -> Evaluation:
    return evaluate(trained(), corpora()[1])


def test_every_method_is_scored_and_the_model_beats_the_mean_mouth(result: Evaluation) -> None:
    assert list(result.scores) == ["paper", "dp", *baselines_available()]
    assert ("phone_table" in result.scores) == phones.phones_available() and set(baselines_available()) <= set(
        BASELINES
    )
    assert result.n_frames == corpora()[1].n_frames
    mean = result.scores["mean"]
    assert mean.opening_r == 0.0  # a constant opening does not correlate
    for method in ("paper", "dp"):
        s = result.scores[method]
        # 0.925 / 0.884 with these corpora; 0.25-0.93 over corpus seeds 0-4 (scripts/seed_margins.py)
        assert s.opening_r > 0.15, (method, s.opening_r)
        assert s.c_r_mean > mean.c_r_mean
        assert np.isfinite([s.landmark_px, s.landmark_rel]).all()
    assert result.n_fallback == {"paper": 0, "dp": 0}


def test_table_and_json(result: Evaluation) -> None:
    lines = result.table().splitlines()
    assert len(lines) == 2 + len(result.scores)
    assert [line.split()[0] for line in lines[2:]] == list(result.scores)
    data = json.loads(result.to_json())
    assert data["scores"]["dp"]["opening_r"] == result.scores["dp"].opening_r
    assert len(data["scores"]["dp"]["c_r"]) == trained().train_c.shape[1]


def test_mean_mouth_scores_match_a_direct_computation(result: Evaluation) -> None:
    head, test = trained(), corpora()[1]
    truth = procrustes(test.landmarks[:, head.mouth.indices].float(), head.mouth.mean_shape)[0]
    mean_shape = head.mouth.appearance.decode(torch.zeros(1, head.train_c.shape[1]))[0]
    dist = (truth - mean_shape).norm(dim=-1).mean()
    assert result.scores["mean"].landmark_px == pytest.approx(float(dist), rel=1e-5)
    # the same shape in every frame: no spread beyond the float rounding of its mean
    assert result.scores["mean"].opening_spread == pytest.approx(0.0, abs=1e-5)


def test_opening_spread_is_the_ratio_of_the_openings_standard_deviations() -> None:
    head, test = trained(), corpora()[1]
    truth_c = head.mouth.encode(test.frames, test.landmarks.float())[0]
    truth_shape = head.mouth.appearance.decode(truth_c)[0]
    itself = _scores(truth_c, head, truth_shape, truth_c)
    assert itself.opening_r == pytest.approx(1.0) and itself.opening_spread == pytest.approx(1.0)
    # out of sync but the same movements: the same spread, another r
    reversed_ = _scores(truth_c.flip(0), head, truth_shape, truth_c)
    assert reversed_.opening_spread == pytest.approx(1.0) and reversed_.opening_r < 0.9
    # halfway to the mean mouth: the opening moves less, by the direct ratio of the two deviations
    half = _scores(truth_c / 2, head, truth_shape, truth_c)
    direct = mouth_opening(head.mouth.appearance.decode(truth_c / 2)[0]).std() / mouth_opening(truth_shape).std()
    assert half.opening_spread == pytest.approx(float(direct)) and 0.2 < half.opening_spread < 0.8


@pytest.mark.skipif(not phones.phones_available(), reason="the phones extra is not installed")
def test_phone_table_is_the_untrained_openness_of_the_raw_speech(result: Evaluation) -> None:
    """The phone table's opening r is that of the recognised phones' fixed openness, read at the
    video frames, against the recorded opening; it has no mouth, so no landmark or c score."""
    head, test = trained(), corpora()[1]
    track = phones.openness(test.audio)[:, None]
    predicted = resample_frames(track, SPEECH_RATE, test.fps, n_out=test.n_frames)[:, 0]
    truth = procrustes(test.landmarks[:, head.mouth.indices].float(), head.mouth.mean_shape)[0]
    score = result.scores["phone_table"]
    assert score.opening_r == pytest.approx(float(pearson(predicted, mouth_opening(truth))), abs=1e-5)
    assert np.isnan([score.landmark_px, score.landmark_rel, score.c_r_mean, score.opening_spread]).all()
    assert score.c_r == []
    assert result.clip_opening_r["phone_table"] == [pytest.approx(score.opening_r, abs=1e-5)]
    assert json.loads(result.to_json())["scores"]["phone_table"]["landmark_px"] is None  # strict JSON
    assert result.table().splitlines()[2 + list(result.scores).index("phone_table")].split()[2] == "—"


def test_state_means_are_the_appearance_hmm_means() -> None:
    head = trained()
    # a λA of the rendered mouth's c (no low-passed mouth of its own): the γ-weighted means of c
    # are λA's (converged) M-step means
    paper = refit(head, states=6, seed=0, n_iter=10)
    torch.testing.assert_close(
        state_means(paper), paper.dual.appearance.means, rtol=0.05, atol=0.05 * float(head.train_c.std())
    )


def test_pearson_matches_numpy() -> None:
    a, b = torch.randn(50, 3, dtype=torch.float64), torch.randn(50, 3, dtype=torch.float64)
    b[:, 1] += 2 * a[:, 1]
    ref = [np.corrcoef(a[:, i].numpy(), b[:, i].numpy())[0, 1] for i in range(3)]
    torch.testing.assert_close(pearson(a, b), torch.tensor(ref, dtype=torch.float64))
    # exact zero is the contract: a constant side is scored 0 by rule, not computed
    assert float(pearson(torch.ones(5), torch.arange(5.0))) == 0.0
    # a constant whose mean is not exact in float32 (the mean mouth's case): still 0, not rounding noise
    constant = torch.full((500, 3), 0.1234567)
    assert bool((constant - constant.mean(0) != 0).any())
    assert bool((pearson(constant, torch.randn(500, 3)) == 0).all())
    tiny = torch.randn(500, dtype=torch.float64) * 1e-9  # small but real variation is kept
    assert float(pearson(tiny, 2 * tiny + 1)) == pytest.approx(1.0)


def test_bad_held_out_corpus() -> None:
    head, test = trained(), corpora()[1]
    with pytest.raises(InputError, match="fps"):
        evaluate(head, type(test)(test.frames, 30.0, test.audio, test.landmarks, test.valid))
    with pytest.raises(InputError, match=r"frames are 32x32, the model's 64x64"):
        evaluate(head, type(test)(test.frames[:, :32, :32], test.fps, test.audio, test.landmarks, test.valid))
    few = test.slice(0, 0.08)
    with pytest.raises(InputError, match="usable frames"):
        evaluate(head, few)


def test_each_clip_of_a_held_out_corpus_is_driven_as_a_recording_of_its_own(result: Evaluation) -> None:
    """Two clips in one held-out corpus score each as the clip alone does (speech analysed and
    the trellis run per clip), and pooled over both frames."""
    head, test = trained(), corpora()[1]
    other = corpora()[0].slice(1.0, 2.2)
    both = evaluate(head, Corpus.concatenate([test, other]))
    second = evaluate(head, other)
    assert both.clips == ["clip", "clip#2"] and both.n_frames == result.n_frames + second.n_frames
    for method in result.scores:
        want = [result.scores[method].opening_r, second.scores[method].opening_r]
        np.testing.assert_allclose(both.clip_opening_r[method], want, atol=1e-5)
    assert both.n_fallback["dp"] == result.n_fallback["dp"] + second.n_fallback["dp"]
