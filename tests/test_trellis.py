"""The trellis against direct loop implementations of eq. 4–5, a brute-force search over all paths,
and plain moving means; batching, dtypes and bad input."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

import facetorch.animation.smoothing
import facetorch.animation.trellis
from facetorch.animation.trellis import column_confidence, columns, smooth, trellis, trellis_dp, trellis_paper
from facetorch.errors import InputError
from facetorch.speech.dual_hmm import Allocation, DualHMM


def _spd(k: int, d: int, gen: torch.Generator) -> torch.Tensor:
    a = torch.randn(k, d, d, generator=gen, dtype=torch.float64)
    return a @ a.transpose(1, 2) / d + 0.5 * torch.eye(d, dtype=torch.float64)


def _problem(seed: int, b: int = 3, m: int = 7, k: int = 4, n: int = 30, ds: int = 3, dc: int = 2):
    """Random inputs where every state owns at least one training frame."""
    gen = torch.Generator().manual_seed(seed)
    alloc = torch.cat([torch.arange(k), torch.randint(0, k, (n - k,), generator=gen)])
    alloc = alloc[torch.randperm(n, generator=gen)]
    lengths = torch.randint(1, m + 1, (b,), generator=gen)
    lengths[0] = m
    states = torch.randint(0, k, (b, m), generator=gen)
    states[torch.arange(m) >= lengths[:, None]] = -1
    speech_covars, app_covars = _spd(k, ds, gen), _spd(k, dc, gen)
    return dict(
        states=states,
        lengths=lengths,
        speech=torch.randn(b, m, ds, generator=gen, dtype=torch.float64),
        train_speech=torch.randn(n, ds, generator=gen, dtype=torch.float64),
        train_app=torch.randn(n, dc, generator=gen, dtype=torch.float64),
        alloc=alloc,
        speech_covars=speech_covars,
        app_covars=app_covars,
        speech_icov=torch.linalg.inv(speech_covars),  # the references' metrics
        app_icov=torch.linalg.inv(app_covars),
    )


def _args(p: dict) -> tuple:
    """(states, lengths, speech, allocation) of a problem: the trellis's arguments."""
    frames = Allocation.from_covariances(
        p["train_speech"], p["train_app"], p["alloc"], p["speech_covars"], p["app_covars"]
    )
    return p["states"], p["lengths"], p["speech"], frames


def _run(p: dict, method: str, weight: float = 1.0, return_costs: bool = False):
    if method == "paper":
        return trellis_paper(*_args(p), return_costs=return_costs)
    return trellis_dp(*_args(p), weight=weight, return_costs=return_costs)


def _quad(x: torch.Tensor, a: torch.Tensor) -> float:
    return float(x @ a @ x)


def _column(p: dict, state: int) -> list[int]:
    return [i for i in range(len(p["alloc"])) if int(p["alloc"][i]) == state]


def _speech_distance(p: dict, b: int, t: int, j: int) -> float:
    q = int(p["states"][b, t])
    return _quad(p["train_speech"][j] - p["speech"][b, t], p["speech_icov"][q])


def _app_distance(p: dict, q: int, i: int, j: int) -> float:
    return _quad(p["train_app"][i] - p["train_app"][j], p["app_icov"][q])


def test_columns_group_frames_by_state():
    alloc = torch.tensor([2, 0, 2, 2, 1, 0])
    cols = columns(alloc, 4)
    assert cols.counts.tolist() == [2, 1, 3, 0]
    assert cols.members.tolist() == [[1, 5, -1], [4, -1, -1], [0, 2, 3], [-1, -1, -1]]
    with pytest.raises(InputError):
        columns(torch.tensor([0, 4]), 4)


@pytest.mark.parametrize("seed", range(5))
def test_paper_costs_equal_loop_of_eq_4_and_5(seed):
    p = _problem(seed)
    result = trellis_paper(*_args(p), return_costs=True)
    for b in range(len(p["lengths"])):
        for t in range(int(p["lengths"][b])):
            q = int(p["states"][b, t])
            col = _column(p, q)
            expected = []
            for j in col:
                e = _speech_distance(p, b, t, j)
                if t > 0:
                    prev = _column(p, int(p["states"][b, t - 1]))
                    e *= sum(_app_distance(p, q, i, j) for i in prev)
                expected.append(e)
            np.testing.assert_allclose(result.costs[b, t, : len(col)].numpy(), expected, rtol=1e-10)
            assert bool(torch.isinf(result.costs[b, t, len(col) :]).all())
            assert int(result.index[b, t]) == col[int(np.argmin(expected))]
            assert float(result.cost[b, t]) == pytest.approx(min(expected), rel=1e-10)
        assert bool((result.index[b, int(p["lengths"][b]) :] == -1).all())


def _brute_force(p: dict, b: int, weight: float):
    """All paths of utterance b: (best path, its total, the columns)."""
    length = int(p["lengths"][b])
    cols = [_column(p, int(p["states"][b, t])) for t in range(length)]
    best_total, best_path = float("inf"), None
    for path in itertools.product(*cols):
        total = 0.0
        for t, j in enumerate(path):
            total += _speech_distance(p, b, t, j)
            if t:
                total += weight * _app_distance(p, int(p["states"][b, t]), path[t - 1], j)
        if total < best_total:
            best_total, best_path = total, path
    return best_path, best_total, cols


@pytest.mark.parametrize("seed, weight", [(s, w) for s in range(8) for w in (0.0, 0.3, 1.0, 5.0)])
def test_dp_equals_brute_force_over_all_paths(seed, weight):
    p = _problem(seed, b=2, m=4, k=3, n=9, ds=2, dc=2)
    result = trellis_dp(*_args(p), weight=weight, return_costs=True)
    for b in range(2):
        path, total, cols = _brute_force(p, b, weight)
        length = len(path)
        assert result.index[b, :length].tolist() == list(path)
        assert float(result.cost[b].sum()) == pytest.approx(total, rel=1e-10)
        # each cell's cost given the chosen predecessor
        for t in range(length):
            q = int(p["states"][b, t])
            for slot, j in enumerate(cols[t]):
                expected = _speech_distance(p, b, t, j)
                if t:
                    expected += weight * _app_distance(p, q, path[t - 1], j)
                assert float(result.costs[b, t, slot]) == pytest.approx(expected, rel=1e-9, abs=1e-12)


def _beam_brute_force(p: dict, b: int, weight: float, beam: int):
    """The best path of utterance b over each step's ``beam`` cells nearest in speech: (path, total)."""
    length = int(p["lengths"][b])
    cells = []
    for t in range(length):
        col = _column(p, int(p["states"][b, t]))
        cells.append(sorted(col, key=lambda j: _speech_distance(p, b, t, j))[:beam])
    best_total, best_path = float("inf"), None
    for path in itertools.product(*cells):
        total = sum(_speech_distance(p, b, t, j) for t, j in enumerate(path))
        total += weight * sum(_app_distance(p, int(p["states"][b, t]), path[t - 1], path[t]) for t in range(1, length))
        if total < best_total:
            best_total, best_path = total, path
    return best_path, best_total


@pytest.mark.parametrize("seed, weight", [(s, w) for s in range(6) for w in (0.0, 0.5, 3.0)])
@pytest.mark.parametrize("beam", [1, 2, 3])
def test_beam_dp_is_the_best_path_within_the_beam(seed, weight, beam):
    """The pruned programme is the exact optimum over the paths through each step's ``beam``
    cells nearest in speech (brute force), so its total lies between the exact optimum's and
    the nearest-speech path's."""
    p = _problem(seed, b=2, m=4, k=2, n=12, ds=2, dc=2)
    assert int(torch.bincount(p["alloc"]).max()) > beam  # the beam prunes
    result = trellis_dp(*_args(p), weight=weight, beam=beam)
    for b in range(2):
        path, total = _beam_brute_force(p, b, weight, beam)
        assert result.index[b, : len(path)].tolist() == list(path)
        assert float(result.cost[b].sum()) == pytest.approx(total, rel=1e-10)
        exact = _brute_force(p, b, weight)[1]
        nearest = _beam_brute_force(p, b, 0.0, 1)[0]
        nearest_total = sum(_speech_distance(p, b, t, j) for t, j in enumerate(nearest)) + weight * sum(
            _app_distance(p, int(p["states"][b, t]), nearest[t - 1], nearest[t]) for t in range(1, len(nearest))
        )
        assert exact - 1e-9 <= total <= nearest_total + 1e-9


def test_beam_as_wide_as_the_columns_is_the_exact_dp():
    p = _problem(4, b=3, m=12, k=4, n=80, ds=3, dc=3)
    width = int(torch.bincount(p["alloc"]).max())
    exact = trellis_dp(*_args(p), weight=0.8, return_costs=True)
    for beam in (width - 1, width):
        wide = trellis_dp(*_args(p), weight=0.8, return_costs=True, beam=beam)
        if beam == width:  # the exact programme itself
            for a, b in zip(wide, exact, strict=True):
                torch.testing.assert_close(a, b, rtol=0, atol=0)
        assert float(wide.cost.sum()) >= float(exact.cost.sum()) - 1e-9


@pytest.mark.parametrize("steps", [1, 3])
def test_beam_dp_in_blocks_of_steps_and_batches(steps, monkeypatch):
    p = _problem(13, b=3, m=11, k=4, n=60, ds=3, dc=2)
    whole = trellis_dp(*_args(p), weight=0.7, beam=4)
    for b in range(3):
        n = int(p["lengths"][b])
        single = dict(
            p, states=p["states"][b : b + 1, :n], lengths=p["lengths"][b : b + 1], speech=p["speech"][b : b + 1, :n]
        )
        assert trellis_dp(*_args(single), weight=0.7, beam=4).index[0].tolist() == whole.index[b, :n].tolist()
    width = int(torch.bincount(p["alloc"]).max())
    monkeypatch.setattr(facetorch.animation.trellis, "_BLOCK_CELLS", steps * 3 * width)
    blocked = trellis_dp(*_args(p), weight=0.7, beam=4)
    assert blocked.index.tolist() == whole.index.tolist()


@pytest.mark.parametrize("method", ["paper", "dp"])
def test_batch_of_mixed_lengths_equals_one_by_one(method):
    p = _problem(11, b=4, m=9, k=5, n=60, ds=4, dc=3)
    batch = _run(p, method, weight=0.7, return_costs=True)
    for b in range(4):
        n = int(p["lengths"][b])
        single = dict(
            p, states=p["states"][b : b + 1, :n], lengths=p["lengths"][b : b + 1], speech=p["speech"][b : b + 1, :n]
        )
        one = _run(single, method, weight=0.7, return_costs=True)
        assert batch.index[b, :n].tolist() == one.index[0].tolist()
        torch.testing.assert_close(batch.cost[b, :n], one.cost[0])
        torch.testing.assert_close(batch.confidence[b, :n], one.confidence[0])
        width = one.costs.shape[-1]
        torch.testing.assert_close(batch.costs[b, :n, :width], one.costs[0])
        assert bool((batch.index[b, n:] == -1).all()) and bool((batch.confidence[b, n:] == 0).all())


@pytest.mark.parametrize("method, keep", [("paper", True), ("dp", True), ("dp", False)])
@pytest.mark.parametrize("steps", [1, 2, 3, 5])
def test_blocks_of_steps_equal_one_block(method, keep, steps, monkeypatch):
    """Long input is taken a block of steps at a time (the dp keeping its values, or, beyond
    _KEEP_CELLS, recomputing them from checkpoints on the way back): any block size gives the
    one-block result."""
    p = _problem(12, b=3, m=11, k=4, n=40, ds=3, dc=2)
    whole = _run(p, method, weight=0.7, return_costs=True)
    p_width = int(torch.bincount(p["alloc"]).max())
    monkeypatch.setattr(facetorch.animation.trellis, "_BLOCK_CELLS", steps * 3 * p_width)
    if not keep:
        monkeypatch.setattr(facetorch.animation.trellis, "_KEEP_CELLS", 0)
    blocked = _run(p, method, weight=0.7, return_costs=True)
    assert blocked.index.tolist() == whole.index.tolist()
    for a, b in zip(blocked, whole, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    assert _run(p, method, weight=0.7).costs is None  # the tables only when asked for


@pytest.mark.parametrize("method", ["paper", "dp"])
def test_float32_agrees_with_float64(method):
    p = _problem(3, b=2, m=30, k=4, n=200, ds=6, dc=5)
    ref = _run(p, method)
    p32 = {k: v.float() if v.is_floating_point() else v for k, v in p.items()}
    ours = _run(p32, method)
    assert ours.cost.dtype == torch.float32
    agree = (ours.index == ref.index).double().mean()
    assert float(agree) > 0.95
    same = ours.index == ref.index
    torch.testing.assert_close(ours.cost.double()[same], ref.cost[same], rtol=1e-4, atol=1e-4)


def test_dp_total_is_no_worse_than_paper_path():
    p = _problem(5, b=2, m=20, k=4, n=80, ds=3, dc=3)
    dp, paper = trellis_dp(*_args(p)), trellis_paper(*_args(p))

    def path_cost(index, b):
        n = int(p["lengths"][b])
        total = sum(_speech_distance(p, b, t, int(index[b, t])) for t in range(n))
        return total + sum(
            _app_distance(p, int(p["states"][b, t]), int(index[b, t - 1]), int(index[b, t])) for t in range(1, n)
        )

    for b in range(2):
        assert path_cost(dp.index, b) == pytest.approx(float(dp.cost[b].sum()), rel=1e-10)
        assert path_cost(dp.index, b) <= path_cost(paper.index, b) + 1e-9


def test_confidence_in_unit_interval_and_sums_to_one():
    gen = torch.Generator().manual_seed(0)
    costs = torch.rand(3, 6, 5, generator=gen, dtype=torch.float64) * 10
    counts = torch.randint(0, 6, (3, 6), generator=gen)
    counts[0, 0], counts[0, 1] = 1, 5
    mask = torch.arange(5) < counts[..., None]
    costs[0, 2] = 0.0  # an all-zero column
    conf = column_confidence(costs.masked_fill(~mask, float("inf")), mask)
    assert bool(((conf >= 0) & (conf <= 1)).all())
    sums = conf.sum(-1)
    torch.testing.assert_close(sums[counts > 0], torch.ones_like(sums[counts > 0]))
    assert bool((sums[counts == 0] == 0).all()) and bool((conf[~mask] == 0).all())
    # exact: the softmax of one cell is exp(0) / exp(0)
    assert float(conf[0, 0, 0]) == 1.0  # a one-cell column is certain
    for b, t in zip(*torch.nonzero(counts >= 2, as_tuple=True), strict=True):
        e = costs[b, t, : counts[b, t]].numpy()
        n = e.size
        share = e / e.sum() if e.sum() > 0 else np.full(n, 1 / n)
        expected = (1 - share) / (1 - share).sum()
        np.testing.assert_allclose(conf[b, t, :n].numpy(), expected, rtol=1e-12)
    # the cheapest cell is the most confident
    assert int(conf[0, 1].argmax()) == int(costs[0, 1].argmin())


@pytest.mark.parametrize("window", [1, 3, 5, 7])
def test_smoothing_with_equal_confidences_is_a_moving_mean(window):
    x = torch.randn(2, 40, 3, dtype=torch.float64)
    out = smooth(x, torch.full((2, 40), 0.2, dtype=torch.float64), window=window)
    h = window // 2
    for b in range(2):
        for d in range(3):
            ref = np.convolve(x[b, :, d].numpy(), np.ones(window) / window, mode="valid")
            np.testing.assert_allclose(out[b, h : 40 - h, d].numpy(), ref, rtol=1e-12)
        # the window shrinks at the edges
        torch.testing.assert_close(out[b, 0], x[b, : h + 1].mean(0))


def test_weighted_smoothing_respects_lengths():
    x = torch.randn(3, 12, 2, dtype=torch.float64)
    w = torch.rand(3, 12, dtype=torch.float64)
    w[1, 4:7] = 0.0  # a window with no confidence at all
    lengths = torch.tensor([12, 8, 3])
    out = smooth(x, w, window=5, lengths=lengths)
    for b in range(3):
        n = int(lengths[b])
        for t in range(n):
            s = slice(max(t - 2, 0), min(t + 3, n))
            ws = w[b, s]
            ref = (ws[:, None] * x[b, s]).sum(0) / ws.sum() if ws.sum() > 0 else x[b, s].mean(0)
            torch.testing.assert_close(out[b, t], ref)
        assert bool((out[b, n:] == 0).all())
        single = smooth(x[b : b + 1, :n], w[b : b + 1, :n], window=5)
        torch.testing.assert_close(out[b, :n], single[0])
    with pytest.raises(InputError, match="odd"):
        smooth(x, w, window=4)


@pytest.mark.parametrize("window", [1, 3, 7])
@pytest.mark.parametrize("steps", [1, 2, 5])
def test_smoothing_in_blocks_of_steps_equals_one_block(window, steps, monkeypatch):
    gen = torch.Generator().manual_seed(window * 10 + steps)
    c = torch.randn(3, 17, 4, generator=gen, dtype=torch.float64)
    confidence = torch.rand(3, 17, generator=gen, dtype=torch.float64)
    confidence[1, 4:9] = 0.0  # windows with no weight fall back to the plain mean
    lengths = torch.tensor([17, 12, 3])
    whole = smooth(c, confidence, window, lengths)
    monkeypatch.setattr(facetorch.animation.smoothing, "_SMOOTH_STEPS", steps)
    torch.testing.assert_close(smooth(c, confidence, window, lengths), whole, rtol=1e-12, atol=1e-12)


def test_smoothing_keeps_constant_and_linear_trajectories():
    t = torch.arange(30, dtype=torch.float64)
    x = torch.stack([torch.full_like(t, 2.0), 3 * t - 1], -1)[None]
    out = smooth(x, torch.ones(1, 30, dtype=torch.float64))
    torch.testing.assert_close(out[0, :, 0], x[0, :, 0])
    torch.testing.assert_close(out[0, 2:-2, 1], x[0, 2:-2, 1])


def test_bad_input():
    p = _problem(0)
    empty = dict(p, alloc=torch.where(p["alloc"] == 2, 1, p["alloc"]))
    states = p["states"].clone()
    states[0, 0] = 2
    with pytest.raises(InputError, match=r"states \[2\] have no allocated training frame"):
        _run(dict(empty, states=states), "paper")
    with pytest.raises(InputError, match=r"app_covars\[0\] is not positive definite"):
        _run(dict(p, app_covars=-p["app_covars"]), "dp")
    with pytest.raises(InputError, match="lengths"):
        _run(dict(p, lengths=torch.tensor([0, 1, 1])), "paper")
    with pytest.raises(InputError, match="states must lie"):
        _run(dict(p, states=torch.full_like(p["states"], 9)), "paper")
    bad = p["speech"].clone()
    bad[0, 0, 0] = float("nan")
    with pytest.raises(InputError, match="NaN"):
        _run(dict(p, speech=bad), "paper")
    for beam in (0, 2.5):
        with pytest.raises(InputError, match="beam must be a positive number"):
            trellis_dp(*_args(p), beam=beam)
    with pytest.raises(InputError, match="shape"):
        _run(dict(p, speech=p["speech"][..., :2]), "paper")


@pytest.fixture(scope="module")
def dual() -> DualHMM:
    g = torch.Generator().manual_seed(0)
    labels = (torch.arange(600) // 15) % 3
    app = torch.randn(600, 2, generator=g, dtype=torch.float64) + 3.0 * labels[:, None]
    speech = torch.randn(600, 3, generator=g, dtype=torch.float64) - 2.0 * labels[:, None]
    return DualHMM.fit([app], [speech], n_states=3, seed=0)


@pytest.mark.parametrize("weight", [0.0, 0.5, 2.0])
def test_front_door_is_the_dual_hmms_trellis_with_the_spread_weight(dual, weight):
    """trellis(decoded, dual, speech) is trellis_paper / trellis_dp of the dual's allocation, the dp
    weight relative to the typical within-state distances (spread), over the decoded lengths."""
    g = torch.Generator().manual_seed(1)
    speech = dual.train_speech[:40].reshape(2, 20, 3) + 0.3 * torch.randn(2, 20, 3, generator=g, dtype=torch.float64)
    lengths = torch.tensor([20, 13])
    decoded = dual.viterbi(speech, lengths)
    frames = dual.allocation()
    relative = weight * float(dual.spread[0] / dual.spread[1])
    for method, direct in (
        ("paper", trellis_paper(decoded.states, lengths, speech, frames, return_costs=True)),
        ("dp", trellis_dp(decoded.states, lengths, speech, frames, weight=relative, return_costs=True)),
    ):
        ours = trellis(decoded, dual, speech, method=method, weight=weight, return_costs=True)
        assert ours.index.tolist() == direct.index.tolist()
        for a, b in zip(ours, direct, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
        assert bool((ours.index[1, 13:] == -1).all())
    with pytest.raises(InputError, match="method"):
        trellis(decoded, dual, speech, method="beam")
    with pytest.raises(InputError, match="weight"):
        trellis(decoded, dual, speech, method="paper", weight=-1.0)
