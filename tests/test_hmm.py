"""Tests of facetorch.speech.hmm against brute force over all paths, closed forms, and hmmlearn."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
import torch
from hmmlearn.hmm import GaussianHMM as HmmlearnHMM

from facetorch.errors import FitError, InputError
from facetorch.speech import recursions
from facetorch.speech.hmm import GaussianHMM, forward_backward, viterbi

F64 = torch.float64


def random_chain(k: int, generator: torch.Generator, sharp: float = 2.0) -> tuple[torch.Tensor, torch.Tensor]:
    log_pi = (sharp * torch.randn(k, generator=generator, dtype=F64)).log_softmax(0)
    log_T = (sharp * torch.randn(k, k, generator=generator, dtype=F64)).log_softmax(1)
    return log_pi, log_T


def all_paths(log_pi: torch.Tensor, log_T: torch.Tensor, lb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Every state path of lb (T, K) and its joint log-probability: (K^T, T), (K^T,)."""
    n_t, k = lb.shape
    paths = torch.tensor(list(itertools.product(range(k), repeat=n_t)))
    score = log_pi[paths[:, 0]] + lb[torch.arange(n_t), paths].sum(1)
    score = score + log_T[paths[:, :-1], paths[:, 1:]].sum(1)
    return paths, score


def random_gaussians(k: int, d: int, generator: torch.Generator, spread: float = 3.0):
    means = spread * torch.randn(k, d, generator=generator, dtype=F64)
    a = torch.randn(k, d, d, generator=generator, dtype=F64) / math.sqrt(d)
    return means, a @ a.mT + 0.2 * torch.eye(d, dtype=F64)


def sample(log_pi, log_T, means, covars, n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames (n, D) and states (n,) drawn from the model."""
    states = [int(torch.multinomial(log_pi.exp(), 1, generator=generator))]
    for _ in range(n - 1):
        states.append(int(torch.multinomial(log_T[states[-1]].exp(), 1, generator=generator)))
    q = torch.tensor(states)
    noise = torch.randn(n, means.shape[1], generator=generator, dtype=means.dtype)
    x = means[q] + (torch.linalg.cholesky(covars)[q] @ noise[..., None])[..., 0]
    return x, q


def hmmlearn_of(model: GaussianHMM) -> HmmlearnHMM:
    ref = HmmlearnHMM(n_components=model.n_states, covariance_type="full", init_params="")
    ref.startprob_ = model.log_pi.exp().double().numpy()
    ref.transmat_ = model.log_T.exp().double().numpy()
    ref.means_ = model.means.double().numpy()
    ref.covars_ = model.covars.double().numpy()
    return ref


# ----------------------------------------------------------------------------- brute force


@pytest.mark.parametrize("k, n_t", [(2, 1), (2, 6), (3, 5), (4, 4)])
def test_viterbi_and_forward_equal_brute_force(k: int, n_t: int) -> None:
    g = torch.Generator().manual_seed(k * 10 + n_t)
    for _ in range(12):
        log_pi, log_T = random_chain(k, g)
        lb = 2 * torch.randn(3, n_t, k, generator=g, dtype=F64)
        path, log_prob = viterbi(log_pi, log_T, lb)
        fb = forward_backward(log_pi, log_T, lb)
        for i in range(3):
            paths, score = all_paths(log_pi, log_T, lb[i])
            assert path[i].tolist() == paths[score.argmax()].tolist()
            assert float(log_prob[i]) == pytest.approx(float(score.max()), abs=1e-12)
            total = torch.logsumexp(score, 0)
            assert float(fb.log_likelihood[i]) == pytest.approx(float(total), abs=1e-12)
            post = (score - total).exp()
            gamma = torch.zeros(n_t, k, dtype=F64).index_put_(
                (torch.arange(n_t).expand_as(paths), paths), post.expand(n_t, -1).T, accumulate=True
            )
            torch.testing.assert_close(fb.log_gamma[i].exp(), gamma, atol=1e-12, rtol=0)
            xi = torch.zeros(k, k, dtype=F64)
            for t in range(1, n_t):
                xi.index_put_((paths[:, t - 1], paths[:, t]), post, accumulate=True)
            torch.testing.assert_close(fb.xi_sum[i], xi, atol=1e-12, rtol=0)


def test_mixed_lengths_equal_brute_force() -> None:
    """Each sequence of a padded batch is decoded from its own end (no per-step masking): every
    prefix must still give the brute-force best path, score and likelihood."""
    g = torch.Generator().manual_seed(11)
    k, n_t = 3, 6
    lengths = torch.tensor([6, 1, 4, 2, 5, 3])
    for _ in range(8):
        log_pi, log_T = random_chain(k, g)
        lb = 2 * torch.randn(len(lengths), n_t, k, generator=g, dtype=F64)
        lb[torch.arange(n_t) >= lengths[:, None]] = float("nan")
        path, log_prob = viterbi(log_pi, log_T, lb, lengths)
        fb = forward_backward(log_pi, log_T, lb, lengths)
        for i, n in enumerate(lengths.tolist()):
            paths, score = all_paths(log_pi, log_T, lb[i, :n])
            assert path[i].tolist() == paths[score.argmax()].tolist() + [-1] * (n_t - n)
            assert float(log_prob[i]) == pytest.approx(float(score.max()), abs=1e-12)
            assert float(fb.log_likelihood[i]) == pytest.approx(float(torch.logsumexp(score, 0)), abs=1e-12)


def test_wikipedia_reference_values() -> None:
    """The forward-backward example of Wikipedia as used in hmmlearn's own tests."""
    log_pi = torch.tensor([0.5, 0.5], dtype=F64).log()
    log_T = torch.tensor([[0.7, 0.3], [0.3, 0.7]], dtype=F64).log()
    lb = torch.tensor([[0.9, 0.2], [0.9, 0.2], [0.1, 0.8], [0.9, 0.2], [0.9, 0.2]], dtype=F64).log()[None]
    fwd = torch.tensor(
        [[0.4500, 0.1000], [0.3105, 0.0410], [0.0230, 0.0975], [0.0408, 0.0150], [0.0298, 0.0046]], dtype=F64
    )
    bwd = torch.tensor([[0.0661, 0.0455], [0.0906, 0.1503], [0.4593, 0.2437], [0.6900, 0.4100], [1.0, 1.0]], dtype=F64)
    fb = forward_backward(log_pi, log_T, lb)
    # the reference values are printed to 4 decimals: within half a unit of the last digit, not rounded equal
    assert float(fb.log_likelihood) == pytest.approx(-3.3725, abs=5e-5)
    torch.testing.assert_close(fb.log_gamma[0].exp(), fwd * bwd / (fwd * bwd).sum(1, keepdim=True), atol=2e-3, rtol=0)
    path, log_prob = viterbi(log_pi, log_T, lb)
    assert path[0].tolist() == [0, 0, 1, 0, 0]
    assert float(log_prob) == pytest.approx(-4.4590, abs=5e-5)


# ----------------------------------------------------------------------------- batching, long sequences


def test_batch_of_mixed_lengths_equals_single_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    g = torch.Generator().manual_seed(1)
    k = 4
    log_pi, log_T = random_chain(k, g, sharp=1.0)
    lengths = torch.tensor([700, 1, 37, 300])
    lb = 3 * torch.randn(4, 700, k, generator=g, dtype=F64)
    lb[torch.arange(700) >= lengths[:, None]] = float("nan")  # padding must be ignored
    fb = forward_backward(log_pi, log_T, lb, lengths)
    path, log_prob = viterbi(log_pi, log_T, lb, lengths)
    monkeypatch.setattr(recursions, "_GRAIN", 0)  # no segmentation: the plain sequential recursion
    for i, n in enumerate(lengths.tolist()):
        one = forward_backward(log_pi, log_T, lb[i : i + 1, :n])
        torch.testing.assert_close(fb.log_gamma[i, :n], one.log_gamma[0])
        assert bool((fb.log_gamma[i, n:] == -math.inf).all())
        torch.testing.assert_close(fb.xi_sum[i], one.xi_sum[0])
        torch.testing.assert_close(fb.log_likelihood[i], one.log_likelihood[0])
        p, lp = viterbi(log_pi, log_T, lb[i : i + 1, :n])
        assert path[i, :n].tolist() == p[0].tolist()
        assert bool((path[i, n:] == -1).all())
        torch.testing.assert_close(log_prob[i], lp[0])


@pytest.mark.parametrize("sharp", [0.3, 4.0])
def test_segmented_viterbi_equals_sequential(monkeypatch: pytest.MonkeyPatch, sharp: float) -> None:
    """Long sequences are decoded in segments; the path must be the sequential one, also for a
    chain that forgets its start slowly (sharp, nearly deterministic transitions)."""
    g = torch.Generator().manual_seed(2)
    k = 6
    log_pi, log_T = random_chain(k, g, sharp=sharp)
    lb = torch.randn(2, 6000, k, generator=g, dtype=F64)
    path, log_prob = viterbi(log_pi, log_T, lb, torch.tensor([6000, 4321]))
    monkeypatch.setattr(recursions, "_GRAIN", 0)
    ref, ref_lp = viterbi(log_pi, log_T, lb, torch.tensor([6000, 4321]))
    assert bool((path == ref).all())
    torch.testing.assert_close(log_prob, ref_lp)


def test_long_sequence_stays_finite_and_exact() -> None:
    """T = 100 000, K = 64 in float32. With every row of A equal to π the states are i.i.d., so
    log-likelihood, posteriors and Viterbi path have closed forms."""
    g = torch.Generator().manual_seed(3)
    k, n_t = 64, 100_000
    log_pi = torch.randn(k, generator=g).log_softmax(0)
    log_T = log_pi.expand(k, k).clone()
    lb = -40 + 10 * torch.randn(1, n_t, k, generator=g)  # probability space would underflow at once
    fb = forward_backward(log_pi, log_T, lb)
    joint = (log_pi + lb[0]).double()
    exact = torch.logsumexp(joint, -1)
    assert math.isfinite(float(fb.log_likelihood))
    assert float(fb.log_likelihood) == pytest.approx(float(exact.sum()), rel=1e-6)
    torch.testing.assert_close(fb.log_gamma[0].exp().double(), (joint - exact[:, None]).exp(), atol=1e-4, rtol=0)
    path, log_prob = viterbi(log_pi, log_T, lb)
    chosen = joint.gather(1, path[0, :, None])[:, 0]
    assert bool((chosen >= joint.amax(-1) - 1e-4).all())  # the argmax, up to float32 rounding
    assert float(log_prob) == pytest.approx(float(joint.amax(-1).sum()), rel=1e-6)


# ----------------------------------------------------------------------------- the model


@pytest.fixture(scope="module")
def known() -> dict:
    g = torch.Generator().manual_seed(6)
    log_pi = torch.tensor([0.6, 0.3, 0.1], dtype=F64).log()
    log_T = torch.tensor([[0.9, 0.08, 0.02], [0.05, 0.9, 0.05], [0.1, 0.1, 0.8]], dtype=F64).log()
    means = torch.tensor([[0.0, 0.0], [4.0, 1.0], [-2.0, 5.0]], dtype=F64)
    covars = torch.stack([torch.eye(2), torch.tensor([[1.0, 0.6], [0.6, 0.8]]), 0.5 * torch.eye(2)]).double()
    seqs = [sample(log_pi, log_T, means, covars, n, g) for n in (400, 250, 350, 1)]
    return {
        "log_pi": log_pi,
        "log_T": log_T,
        "means": means,
        "covars": covars,
        "x": [s[0] for s in seqs],
        "q": [s[1] for s in seqs],
    }


def test_fit_recovers_a_known_model_and_em_never_decreases(known: dict) -> None:
    model = GaussianHMM.fit(known["x"], n_states=3, n_iter=100, tol=1e-6, seed=0)
    order = torch.cdist(known["means"], model.means.double()).argmin(1)
    assert sorted(order.tolist()) == [0, 1, 2]
    torch.testing.assert_close(model.means.double()[order], known["means"], atol=0.15, rtol=0)
    counts = torch.zeros(3, 3, dtype=F64)
    for q in known["q"]:
        counts.index_put_((q[:-1], q[1:]), torch.ones(len(q) - 1, dtype=F64), accumulate=True)
    seen = counts / counts.sum(1, keepdim=True)  # the transitions the sample actually made
    torch.testing.assert_close(model.log_T.exp().double()[order][:, order], seen, atol=0.03, rtol=0)
    history = model.monitor.log_likelihood
    assert model.monitor.converged and len(history) > 3
    assert all(b >= a - 1e-6 * abs(a) for a, b in itertools.pairwise(history))
    assert not any(model.monitor.reseeded)
    assert json.loads(json.dumps(model.monitor.to_dict()))["n_frames"] == 1001
    path, _ = model.viterbi(known["x"][0])
    assert float((order[known["q"][0]] == path[0]).double().mean()) > 0.97


def test_reseeding_is_neither_convergence_nor_returned() -> None:
    """Two clusters, eight states: a state dies and is re-seeded, which lowers the likelihood.
    That drop must not count as convergence, and the model returned must be a plain EM update
    of the last one measured (it explains the data at least as well)."""
    g = torch.Generator().manual_seed(101)
    x = torch.tensor([[0.0, 0.0], [6.0, 0.0]])[torch.arange(60) // 10 % 2] + 0.3 * torch.randn(60, 2, generator=g)
    on = GaussianHMM.fit(x, n_states=8, seed=101, n_iter=50, tol=-math.inf)  # EM run to the end
    for n_iter in (13, 14, 50):  # the first M-step to re-seed here is the 13th
        model = GaussianHMM.fit(x, n_states=8, seed=101, n_iter=n_iter)
        monitor = model.monitor
        assert not any(monitor.reseeded[:12]) and monitor.reseeded[-1] == []
        assert float(model.log_likelihood(x)) >= monitor.log_likelihood[-1] - 1e-4 * abs(monitor.log_likelihood[-1])
        if monitor.converged:
            assert monitor.reseeded[-2] == []
            assert monitor.log_likelihood[-1] >= float(on.log_likelihood(x)) - 1e-3 * len(x)
    assert any(on.monitor.reseeded) and on.monitor.reseeded[-1] == [] and not on.monitor.converged


def test_negative_gain_counts_as_converged(known: dict) -> None:
    """As in hmmlearn's ConvergenceMonitor, a gain below tol includes a fall: with tol = 0 EM
    stops at the first step that does not raise the likelihood (rounding, at the optimum)."""
    model = GaussianHMM.fit(known["x"], n_states=3, n_iter=500, tol=0.0, seed=0)
    history = model.monitor.log_likelihood
    assert model.monitor.converged and len(history) < 500
    assert history[-1] < history[-2] and all(b >= a for a, b in itertools.pairwise(history[:-1]))


def test_model_agrees_with_hmmlearn(known: dict) -> None:
    g = torch.Generator().manual_seed(7)
    log_pi, log_T = random_chain(5, g, sharp=1.0)
    model = GaussianHMM(log_pi, log_T, *random_gaussians(5, 3, g, spread=1.5))
    xs = [sample(model.log_pi, model.log_T, model.means, model.covars, n, g)[0] for n in (300, 120, 1)]
    ref = hmmlearn_of(model)
    flat, lengths = torch.cat(xs).numpy(), [len(s) for s in xs]
    log_prob, path = ref.decode(flat, lengths, algorithm="viterbi")
    ours_path, ours_lp = model.viterbi(xs)
    valid = ours_path >= 0
    assert ours_path[valid].tolist() == path.tolist()
    assert float(ours_lp.sum()) == pytest.approx(log_prob, rel=1e-12)
    assert float(model.log_likelihood(xs).sum()) == pytest.approx(ref.score(flat, lengths), rel=1e-12)
    np.testing.assert_allclose(model.posteriors(xs)[valid].numpy(), ref.predict_proba(flat, lengths), atol=1e-10)


def test_em_step_agrees_with_hmmlearn(known: dict) -> None:
    """Same start, one Baum-Welch iteration each (hmmlearn without its covariance prior)."""
    start = GaussianHMM.fit(known["x"], n_states=3, n_iter=0, covar_floor=1e-12)
    ours = GaussianHMM.fit(known["x"], n_states=3, n_iter=1, covar_floor=1e-12)
    ref = hmmlearn_of(start)
    ref.set_params(n_iter=1, covars_prior=0.0, tol=0.0)
    ref.fit(torch.cat(known["x"]).numpy(), [len(s) for s in known["x"]])
    np.testing.assert_allclose(ours.log_pi.exp().numpy(), ref.startprob_, atol=1e-10)
    np.testing.assert_allclose(ours.log_T.exp().numpy(), ref.transmat_, atol=1e-10)
    np.testing.assert_allclose(ours.means.numpy(), ref.means_, atol=1e-9)
    np.testing.assert_allclose(ours.covars.numpy(), ref.covars_, atol=1e-9)
    assert ours.monitor.log_likelihood[0] == pytest.approx(ref.monitor_.history[0], rel=1e-12)


def test_state_dict_round_trip_and_dtypes(known: dict) -> None:
    model = GaussianHMM.fit([s.float() for s in known["x"]], n_states=3, n_iter=5)
    assert model.means.dtype == torch.float32
    again = GaussianHMM.from_state(model.state_dict())
    empty = GaussianHMM.empty(3, 2)
    empty.load_state_dict(model.state_dict())
    x = known["x"][1].float()
    for other in (again, empty):
        assert other.viterbi(x)[0].tolist() == model.viterbi(x)[0].tolist()
        torch.testing.assert_close(other.log_likelihood(x), model.log_likelihood(x))
    wide = model.to(F64)
    assert wide.viterbi(known["x"][1])[0].tolist() == model.viterbi(x)[0].tolist()


# ----------------------------------------------------------------------------- bad input


def test_bad_sequences_are_refused(known: dict) -> None:
    model = GaussianHMM(known["log_pi"], known["log_T"], known["means"], known["covars"])
    x = known["x"][0]
    with pytest.raises(InputError, match="at least one frame"):
        model.viterbi([x, x[:0]])
    with pytest.raises(InputError, match="at least one frame"):
        model.log_likelihood(x[None], torch.tensor([0]))
    with pytest.raises(InputError, match=r"lengths must lie in \[1, 5\]"):
        viterbi(known["log_pi"], known["log_T"], torch.zeros(2, 5, 3, dtype=F64), torch.tensor([5, 6]))
    with pytest.raises(InputError, match="shape"):
        model.posteriors(torch.zeros(10, 3, dtype=F64))
    nan = x.clone()
    nan[17, 1] = float("nan")
    with pytest.raises(InputError, match="1 frames with NaN"):
        model.viterbi(nan)
    with pytest.raises(InputError, match="NaN"):
        GaussianHMM.fit([nan], n_states=2)
    with pytest.raises(FitError, match="2 frames cannot fit 3 states"):
        GaussianHMM.fit(x[:2], n_states=3)
    with pytest.raises(InputError, match="NaN"):
        forward_backward(known["log_pi"], known["log_T"], torch.full((1, 4, 3), float("nan"), dtype=F64))


def test_impossible_sequences_are_refused_not_nan() -> None:
    """A sequence of probability 0 has no posteriors: forward_backward names it and its first
    unreachable step; the forward likelihood is −inf, Viterbi's path probability too; +inf is refused."""
    inf = math.inf
    log_pi, log_T = torch.tensor([0.0, -inf]), torch.eye(2).log()  # stays in state 0
    fine = torch.zeros(1, 3, 2)
    impossible = torch.tensor([[[0.0, 0.0], [0.0, 0.0], [-inf, 0.0]]])  # state 0 cannot emit frame 2
    with pytest.raises(InputError, match="sequence 0 has probability 0.*time step 2"):
        forward_backward(log_pi, log_T, impossible)
    batch = torch.cat([fine, impossible, impossible])
    with pytest.raises(InputError, match="sequence 1 has probability 0.*time step 2"):
        forward_backward(log_pi, log_T, batch)
    # beyond its length the impossible frame is padding: the short sequence is fine
    fb = forward_backward(log_pi, log_T, batch, torch.tensor([3, 2, 2]))
    assert fb.log_likelihood.tolist() == [0.0, 0.0, 0.0]
    assert recursions.forward_log_likelihood(log_pi, log_T, batch, torch.tensor([3, 3, 2])).tolist() == [0.0, -inf, 0.0]
    path, log_prob = viterbi(log_pi, log_T, batch)
    assert log_prob.tolist() == [0.0, -inf, -inf] and bool(((path >= 0) & (path < 2)).all())
    for args in (
        (log_pi, log_T, fine.index_fill(1, torch.tensor([1]), inf)),
        (log_pi, log_T.index_fill(0, torch.tensor([0]), inf), fine),
    ):
        for f in (forward_backward, viterbi):
            with pytest.raises(InputError, match=r"\+inf"):
                f(*args)


def test_singular_and_constant_data_are_regularised(known: dict) -> None:
    """Features on a line (singular covariances) and silence-like constant frames: the floor keeps
    every covariance positive definite and every output finite."""
    x = known["x"][0].float()
    on_a_line = torch.cat([x[:, :1], 2 * x[:, :1], torch.full_like(x[:, :1], 7.0)], 1)
    for data in (on_a_line, torch.full((200, 3), -80.0), torch.cat([x[:, :1], torch.zeros(400, 2)], 1)):
        model = GaussianHMM.fit(data, n_states=4, n_iter=10)
        assert bool(torch.isfinite(model.covars).all())
        assert bool((torch.linalg.eigvalsh(model.covars) > 0).all())
        post = model.posteriors(data)
        path, log_prob = model.viterbi(data)
        assert bool(torch.isfinite(post).all()) and bool(torch.isfinite(log_prob).all())
        torch.testing.assert_close(post.sum(-1), torch.ones(1, len(data)))
        assert bool(((path >= 0) & (path < 4)).all())
        assert all(math.isfinite(v) for v in model.monitor.log_likelihood)
