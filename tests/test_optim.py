"""The batched minimisers of facetorch.core.optim against scipy and known optima."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize
import torch

from facetorch.core.optim import bfgs, lbfgs, nelder_mead

CENTRES = torch.tensor([[1.0, -2.0, 0.5], [0.0, 3.0, -1.0], [2.0, 2.0, 2.0]], dtype=torch.float64)


def _f(x, rows):  # a rotated, badly scaled quadratic plus a quartic, one optimum per frame
    d = x - CENTRES[rows]
    return (d[:, 0] + 0.5 * d[:, 1]) ** 2 + 10 * d[:, 1] ** 2 + d[:, 2] ** 4 + d[:, 0] * d[:, 2]


def _scipy(i, maxiter, maxfev, xatol, fatol):
    fun = lambda x: float(_f(torch.from_numpy(x)[None], torch.tensor([i])))  # noqa: E731
    simplex = np.vstack([np.zeros(3), 0.5 * np.eye(3)])
    options = {"initial_simplex": simplex, "maxiter": maxiter, "maxfev": maxfev, "xatol": xatol, "fatol": fatol}
    return scipy.optimize.minimize(fun, np.zeros(3), method="Nelder-Mead", options=options)


def test_nelder_mead_takes_scipys_steps_on_a_known_function():
    x0 = torch.zeros(3, 3, dtype=torch.float64)
    ours, fours = nelder_mead(_f, x0, step=0.5, max_iter=200, xatol=1e-8, fatol=1e-10)
    for i in range(3):
        ref = _scipy(i, 201, 10**9, 1e-8, 1e-10)
        np.testing.assert_allclose(ours[i].numpy(), ref.x, atol=1e-10)
        assert float(fours[i]) == pytest.approx(ref.fun, abs=1e-12)


@pytest.mark.parametrize("max_eval", range(4, 60))
def test_nelder_mead_stops_at_scipys_maxfev(max_eval):
    # every budget: the last step is cut wherever scipy cuts it (after the reflection, in a shrink, ...)
    x0 = torch.zeros(3, 3, dtype=torch.float64)
    ours, fours = nelder_mead(_f, x0, step=0.5, max_iter=10**6, xatol=1e-12, fatol=1e-14, max_eval=max_eval)
    for i in range(3):
        ref = _scipy(i, 10**6, max_eval, 1e-12, 1e-14)
        np.testing.assert_allclose(ours[i].numpy(), ref.x, atol=1e-12)
        assert float(fours[i]) == pytest.approx(ref.fun, abs=1e-12)


def test_nelder_mead_counts_its_evaluations():
    calls = torch.zeros(3, dtype=torch.long)

    def counted(x, rows):
        calls.index_add_(0, rows, torch.ones_like(rows))
        return _f(x, rows)

    nelder_mead(counted, torch.zeros(3, 3, dtype=torch.float64), max_iter=10**6, xatol=0, fatol=0, max_eval=37)
    assert calls.tolist() == [37, 37, 37]


def test_lbfgs_reaches_each_problems_optimum_and_keeps_its_best():
    def convex(x, rows):  # badly scaled and rotated, quartic in one axis: its one optimum is the frame's centre
        d = x - CENTRES[rows]
        return (d[:, 0] + 0.5 * d[:, 1]) ** 2 + 10 * d[:, 1] ** 2 + d[:, 2] ** 4 + 0.1 * d[:, 2] ** 2

    rows = torch.arange(3)
    x0 = torch.zeros(3, 3, dtype=torch.float64)
    trace: list[torch.Tensor] = []
    x = lbfgs(convex, x0, max_iter=200, trace=trace)
    torch.testing.assert_close(x, CENTRES, atol=1e-5, rtol=0)
    torch.testing.assert_close(trace[0], convex(x0, rows))  # the start is the first evaluation
    assert bool((convex(x, rows) <= torch.stack(trace).amin(0)).all())  # the best seen, per problem
    short = lbfgs(_f, x0, max_iter=1)  # one step on the non-convex one: never worse than the start
    assert bool((_f(short, rows) <= _f(x0, rows)).all())


def test_bfgs_reaches_each_problems_optimum_and_stops_each_on_its_own():
    stretch = torch.tensor([[1.0, 1.0, 1.0], [3.0, 0.5, 1.0], [0.3, 2.0, 4.0]], dtype=torch.float64)
    centres, stretch = torch.cat([CENTRES, CENTRES[2:]]), torch.cat([stretch, stretch[2:]])
    calls = torch.zeros(4, dtype=torch.long)

    def convex(x, rows):  # lbfgs's, each problem stretched its own way: the shared first Hessian fits one
        calls.index_add_(0, rows, torch.ones_like(rows))
        d = (x - centres[rows]) * stretch[rows]
        return (d[:, 0] + 0.5 * d[:, 1]) ** 2 + 10 * d[:, 1] ** 2 + d[:, 2] ** 4 + 0.1 * d[:, 2] ** 2

    starts = torch.zeros(4, 3, dtype=torch.float64)
    starts[3] = centres[3]  # problem 3 is problem 2 started at its answer
    trace: list[torch.Tensor] = []
    x = bfgs(convex, starts, max_iter=200, xtol=1e-9, trace=trace)
    torch.testing.assert_close(x, centres, atol=1e-4, rtol=0)
    # problem 3 is evaluated once, at its start, and stops; the others step (problem 0 also gives the probes)
    assert int(calls[3]) == 1 and int(calls[1:3].min()) > 3
    assert all(bool((b <= a).all()) for a, b in zip(trace, trace[1:], strict=False))  # only downhill steps
    torch.testing.assert_close(trace[0], convex(starts, torch.arange(4)))
    x0 = torch.zeros(3, 3, dtype=torch.float64)
    short = bfgs(_f, x0, max_iter=1)  # one step on the non-convex one: never worse than the start
    assert bool((_f(short, torch.arange(3)) <= _f(x0, torch.arange(3))).all())
