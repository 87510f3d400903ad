"""Dual HMM: λS re-estimated from speech with λA's posteriors, Mahalanobis allocation, decoding, fallback."""

from __future__ import annotations

import math

import pytest
import torch
import torchaudio.functional as AF

from facetorch.errors import FitError, InputError
from facetorch.speech.dual_hmm import DIAGONAL_BELOW, DualHMM, covariance_form
from facetorch.speech.hmm import GaussianHMM


def _problem(
    n: int = 400, seed: int = 0, dtype: torch.dtype = torch.float64
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Three "visemes" in runs of 15-40 frames: appearance (2-D) and speech (3-D) both reveal them."""
    g = torch.Generator().manual_seed(seed)
    labels, state = [], 0
    while len(labels) < n:
        labels += [state] * int(torch.randint(15, 40, (1,), generator=g))
        state = (state + 1 + int(torch.randint(0, 2, (1,), generator=g))) % 3
    labels = torch.tensor(labels[:n])
    app_centres = torch.tensor([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]], dtype=dtype)
    speech_centres = torch.tensor([[0.0, 0.0, 0.0], [-3.0, 1.0, 0.0], [1.0, -3.0, 2.0]], dtype=dtype)
    app = app_centres[labels] + 0.5 * torch.randn(n, 2, generator=g, dtype=dtype)
    speech = speech_centres[labels] + torch.randn(n, 3, generator=g, dtype=dtype) @ torch.tensor(
        [[1.0, 0.3, 0.0], [0.0, 0.8, 0.2], [0.0, 0.0, 0.6]], dtype=dtype
    )
    return app, speech, labels


@pytest.fixture(scope="module")
def fitted() -> tuple[DualHMM, list[torch.Tensor], list[torch.Tensor], torch.Tensor]:
    app, speech, labels = _problem()
    apps, speeches = list(app.split([220, 180])), list(speech.split([220, 180]))
    return DualHMM.fit(apps, speeches, n_states=3, seed=0, covar_floor=1e-6, speech_deltas=2), apps, speeches, labels


def _weighted_moments(x: torch.Tensor, w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    mean = (w[:, None] * x).sum(0) / w.sum()
    return mean, ((w[:, None] * (x - mean)).T @ (x - mean)) / w.sum()


def test_speech_model_is_gamma_weighted_moments_of_the_speech_and_its_deltas(fitted) -> None:
    dual, apps, speeches, _ = fitted
    assert dual.speech_deltas == 2 and dual.speech.n_features == 9
    gamma = torch.cat([dual.appearance.posteriors(a[None])[0] for a in apps])  # (N, K)

    # what λS observes: b, Δb, ΔΔb per run (torchaudio's deltas, ends replicated, as reference)
    def delta(x):
        return AF.compute_deltas(x.T, win_length=5, mode="replicate").T

    observed = torch.cat([torch.cat([s, delta(s), delta(delta(s))], 1) for s in speeches])
    b = torch.cat(speeches)
    for k in range(3):
        mean, cov = _weighted_moments(observed, gamma[:, k])
        torch.testing.assert_close(dual.speech.means[k], mean)
        torch.testing.assert_close(dual.speech.covars[k], cov, rtol=1e-6, atol=1e-8)
        # the b_S block, which the trellis uses, is the γ-weighted moments of b alone
        mean, cov = _weighted_moments(b, gamma[:, k])
        torch.testing.assert_close(dual.speech_means[k], mean)
        torch.testing.assert_close(dual.speech_covars[k], cov, rtol=1e-6, atol=1e-8)
    # λS shares λA's chain
    # bitwise: λS holds λA's chain itself, not a recomputation of it
    assert torch.equal(dual.speech.log_pi, dual.appearance.log_pi)
    assert torch.equal(dual.speech.log_T, dual.appearance.log_T)


def test_without_deltas_lambda_s_is_the_papers(fitted) -> None:
    dual, apps, speeches, _ = fitted
    plain = DualHMM.fit(apps, speeches, n_states=3, seed=0, covar_floor=1e-6)  # the default: no deltas
    assert plain.speech_deltas == 0 and plain.speech.n_features == 3
    # integer states: the same λA fit (same seed, same data) allocates the same frames
    assert torch.equal(plain.alloc, dual.alloc)  # λA and the allocation do not depend on the speech
    gamma = torch.cat([plain.appearance.posteriors(a[None])[0] for a in apps])
    for k in range(3):
        mean, cov = _weighted_moments(torch.cat(speeches), gamma[:, k])
        torch.testing.assert_close(plain.speech.means[k], mean)
        torch.testing.assert_close(plain.speech.covars[k], cov, rtol=1e-6, atol=1e-8)
    assert torch.equal(plain.speech_covars, plain.speech.covars)
    # decoding is Viterbi through λS of b alone
    path, _ = plain.speech.viterbi(speeches[0][None])
    assert torch.equal(plain.viterbi(speeches[0][None]).viterbi, path)


def test_allocation_is_the_argmin_of_directly_computed_mahalanobis(fitted) -> None:
    dual, apps, _, labels = fitted
    c = torch.cat(apps)
    direct = torch.stack(
        [
            ((c - mu) @ torch.linalg.inv(cov) * (c - mu)).sum(1)
            for mu, cov in zip(dual.appearance.means, dual.appearance.covars, strict=True)
        ],
        1,
    )
    assert torch.equal(dual.alloc, direct.argmin(1))
    assert torch.equal(dual.counts, torch.bincount(direct.argmin(1), minlength=3))
    # the states are the visemes (up to naming)
    naming = torch.tensor([int(torch.mode(dual.alloc[labels == v]).values) for v in range(3)])
    assert float((naming[labels] == dual.alloc).double().mean()) > 0.97
    # spread: mean distance of frames to their own state
    rows = torch.arange(c.shape[0])
    assert math.isclose(float(dual.spread[1]), float(direct[rows, dual.alloc].mean()), rel_tol=1e-9)


def test_decoding_speech_recovers_the_states_and_batches(fitted) -> None:
    dual, apps, speeches, _ = fitted
    padded = torch.nn.utils.rnn.pad_sequence(speeches, batch_first=True)
    lengths = torch.tensor([s.shape[0] for s in speeches])
    batch = dual.viterbi(padded, lengths)
    for i, s in enumerate(speeches):
        one = dual.viterbi(s[None])
        # integer states; the padded batch decodes each clip alone (its scores are the single clip's)
        assert torch.equal(batch.states[i, : lengths[i]], one.states[0])
        assert bool((batch.states[i, lengths[i] :] == -1).all())
    # the speech alone finds the state each training frame was allocated to, for most frames
    decoded = torch.cat([batch.states[i, : lengths[i]] for i in range(2)])
    assert float((decoded == dual.alloc).double().mean()) > 0.9
    assert int(batch.n_fallback.sum()) == 0 and torch.equal(batch.states, batch.viterbi)


def test_state_dict_round_trip(fitted) -> None:
    dual, _, speeches, _ = fitted
    again = DualHMM.from_state(dual.state_dict())
    for key, value in dual.state_dict().items():
        # bitwise is the contract: a round trip restores the buffers exactly (the same ops, the same bits)
        assert torch.equal(again.state_dict()[key], value), key
    assert torch.equal(again.viterbi(speeches[0][None]).states, dual.viterbi(speeches[0][None]).states)


def test_empty_state_falls_back_to_the_nearest_non_empty_state_and_is_counted() -> None:
    app, speech, labels = _problem(300, seed=1)
    eye2, eye3 = torch.eye(2, dtype=torch.float64), torch.eye(3, dtype=torch.float64)
    # four states; state 3 sits far from every frame, nearer to state 1 than to 0 or 2
    app_means = torch.tensor([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0], [30.0, 2.0]], dtype=torch.float64)
    speech_means = torch.tensor(
        [[0.0, 0.0, 0.0], [-3.0, 1.0, 0.0], [1.0, -3.0, 2.0], [10.0, 10.0, 10.0]], dtype=torch.float64
    )
    log_pi = torch.full((4,), -math.log(4), dtype=torch.float64)
    log_T = torch.full((4, 4), -math.log(4), dtype=torch.float64)
    lam_a = GaussianHMM(log_pi, log_T, app_means, 0.25 * eye2.expand(4, 2, 2).clone())
    lam_s = GaussianHMM(log_pi.clone(), log_T.clone(), speech_means, eye3.expand(4, 3, 3).clone())
    dual = DualHMM(lam_a, lam_s, app, speech)
    assert dual.counts.tolist()[3] == 0 and bool((dual.counts[:3] > 0).all())
    assert dual.fallback.tolist() == [0, 1, 2, 1]
    # speech near state 3's speech mean decodes to state 3, which is replaced by 1, and counted
    probe = torch.cat([speech[:10], speech_means[3].expand(7, 3), speech[10:20]])
    out = dual.viterbi(probe[None])
    assert int((out.viterbi[0] == 3).sum()) == 7
    assert bool((out.states[0][out.viterbi[0] == 3] == 1).all())
    assert int(out.n_fallback[0]) == 7
    assert bool((out.states[0][out.viterbi[0] != 3] == out.viterbi[0][out.viterbi[0] != 3]).all())


def test_float32_matches_float64(fitted) -> None:
    dual, apps, speeches, _ = fitted
    single = DualHMM.fit(
        [a.float() for a in apps], [s.float() for s in speeches], n_states=3, seed=0, covar_floor=1e-6, speech_deltas=2
    )
    assert single.train_app.dtype == torch.float32
    assert float((single.alloc == dual.alloc).double().mean()) > 0.99
    torch.testing.assert_close(single.speech.means.double(), dual.speech.means, rtol=1e-3, atol=1e-3)


def test_diagonal_lambda_s_is_the_weighted_variances_of_the_speech_and_its_deltas(fitted) -> None:
    dual, apps, speeches, _ = fitted
    diag = DualHMM.fit(apps, speeches, n_states=3, seed=0, covar_floor=1e-6, speech_deltas=2, speech_covariance="diag")
    assert torch.equal(diag.alloc, dual.alloc)  # λA does not depend on λS's form
    torch.testing.assert_close(diag.speech.means, dual.speech.means)
    torch.testing.assert_close(diag.speech.covars, torch.diag_embed(dual.speech.covars.diagonal(dim1=1, dim2=2)))
    assert torch.equal(diag.speech.covars, torch.diag_embed(diag.speech.covars.diagonal(dim1=1, dim2=2)))
    # decoding, allocation metrics and a round trip go through the diagonal form unchanged
    assert torch.equal(
        diag.viterbi(speeches[0][None]).viterbi, diag.speech.viterbi(diag.speech_observations(speeches[0][None]))[0]
    )
    again = DualHMM.from_state(diag.state_dict())
    assert torch.equal(again.speech.covars, diag.speech.covars)


def test_covariance_form_is_diagonal_below_the_frames_per_state() -> None:
    for n_states in (1, 8, 16):
        for n_pairs in range(DIAGONAL_BELOW * n_states - 3, DIAGONAL_BELOW * n_states + 3):
            assert covariance_form(n_pairs, n_states) == ("diag" if n_pairs / n_states < DIAGONAL_BELOW else "full")


def test_bad_input() -> None:
    app, speech, _ = _problem(100)
    with pytest.raises(InputError, match="pair up"):
        DualHMM.fit(app, speech[:-1], n_states=2)
    with pytest.raises(InputError, match="pair up"):
        DualHMM.fit([app, app], [speech], n_states=2)
    with pytest.raises(InputError, match="speech_deltas"):
        DualHMM.fit(app, speech, n_states=2, speech_deltas=3)
    with pytest.raises(InputError, match="speech_covariance"):
        DualHMM.fit(app, speech, n_states=2, speech_covariance="spherical")
    with pytest.raises(FitError, match="cannot fit"):
        DualHMM.fit(app[:3], speech[:3], n_states=4)
    bad = speech.clone()
    bad[5, 1] = float("nan")
    with pytest.raises(InputError):
        DualHMM.fit(app, bad, n_states=2)
    with pytest.raises(InputError):
        DualHMM.fit([], [], n_states=2)
    dual = DualHMM.fit(app, speech, n_states=2, seed=0)
    with pytest.raises(InputError):
        dual.viterbi(speech[None, :, :2])  # wrong speech dimension


def test_speech_of_another_dtype_is_cast_to_the_appearance_dtype(fitted) -> None:
    dual, apps, speeches, _ = fitted
    mixed = DualHMM.fit(apps, [s.float() for s in speeches], n_states=3, seed=0, covar_floor=1e-6, speech_deltas=2)
    assert mixed.train_speech.dtype == mixed.speech.means.dtype == torch.float64
    torch.testing.assert_close(mixed.speech.means, dual.speech.means, rtol=1e-5, atol=1e-5)
    assert torch.equal(mixed.alloc, dual.alloc)
    single = DualHMM.fit([a.float() for a in apps], speeches, n_states=3, seed=0, covar_floor=1e-6)
    assert single.train_speech.dtype == single.speech.means.dtype == torch.float32
    with pytest.raises(InputError, match="appearance sequences must share one dtype"):
        DualHMM.fit([apps[0], apps[1].float()], speeches, n_states=3)
