"""Batched minimisers: B independent problems advancing together.

Both take an objective ``f(x (R, n), rows (R,)) → (R,)``: the value of each point for
the problem (frame) ``rows`` names, so that a step evaluates only the problems still
running. Points are ``(B, n)`` in whatever coordinates the caller chose (whitened, say).

Example:
    >>> import torch
    >>> centre = torch.tensor([[1.0, -2.0], [0.5, 3.0]], dtype=torch.float64)
    >>> f = lambda x, rows: (x - centre[rows]).pow(2).sum(-1)
    >>> x, fx = nelder_mead(f, torch.zeros(2, 2, dtype=torch.float64), xatol=1e-8, fatol=1e-12)
    >>> y = lbfgs(f, torch.zeros(2, 2, dtype=torch.float64), max_iter=20)
    >>> bool(torch.allclose(x, centre, atol=1e-6)), bool(torch.allclose(y, centre))
    (True, True)
"""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["Objective", "nelder_mead", "lbfgs"]

Objective = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
"""``f(x (R, n), rows (R,)) → (R,)``: the value of every point for its problem."""


def nelder_mead(
    f: Objective,
    x0: torch.Tensor,
    step: float | torch.Tensor = 1.0,
    max_iter: int = 1000,
    threshold: float | None = None,
    xatol: float = 1e-4,
    fatol: float = 1e-4,
    trace: list[torch.Tensor] | None = None,
    max_eval: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Batched Nelder–Mead: B independent minimisations advancing together.

    The steps are those of ``scipy.optimize.minimize(method="Nelder-Mead")`` (reflection
    1, expansion 2, contraction ½, shrink ½; scipy's ``xatol``/``fatol`` convergence test),
    from the initial simplex ``x0, x0 + step_i e_i``. scipy counts the initial simplex as
    its first iteration: ``max_iter`` here equals scipy's ``maxiter − 1``, and ``max_eval``
    its ``maxfev`` (a step that would need more evaluations than are left ends as scipy's
    does: the evaluations left are made, and a replacement of the worst vertex is dropped).

    Args:
        f: objective, ``f(x (R, n), rows (R,)) → (R,)``: the value of each point for its frame.
        x0: (B, n) starting points.
        step: initial simplex edge, a scalar or (n,).
        max_iter: most steps per frame.
        threshold: a frame also stops once its best value is at or below this.
        xatol, fatol: a frame stops once every vertex is within ``xatol`` (max-norm) of the
            best and every value within ``fatol`` of the best value.
        trace: if a list, each step's best values (B,) are appended.
        max_eval: most evaluations of ``f`` per frame, the initial simplex's ``n + 1`` included
            (None: no limit).

    Returns:
        ``(x, fx)``: (B, n) best points, (B,) their values; never worse than ``f(x0)``.
    """
    batch, n = x0.shape
    rows = torch.arange(batch, device=x0.device)
    vertex = torch.arange(1, n + 1, device=x0.device)
    sim = x0[:, None].repeat(1, n + 1, 1)
    sim[:, 1:] += torch.diag(torch.as_tensor(step, dtype=x0.dtype, device=x0.device).expand(n))
    fsim = f(sim.reshape(-1, n), rows.repeat_interleave(n + 1)).view(batch, n + 1)
    order = torch.sort(fsim, dim=1, stable=True).indices
    sim, fsim = sim[rows[:, None], order], fsim.gather(1, order)
    evals = torch.full((batch,), n + 1, device=x0.device)
    budget = torch.full_like(evals, max_eval if max_eval is not None else torch.iinfo(evals.dtype).max)
    done = torch.zeros(batch, dtype=torch.bool, device=x0.device)
    for _ in range(max_iter):
        spread = (sim[:, 1:] - sim[:, :1]).abs().amax((1, 2))
        done |= (spread <= xatol) & ((fsim[:, 1:] - fsim[:, :1]).abs().amax(1) <= fatol)
        done |= evals >= budget
        if threshold is not None:
            done |= fsim[:, 0] <= threshold
        if bool(done.all()):
            break
        live = (~done).nonzero().squeeze(1)
        s, fs = sim[live], fsim[live]
        xbar, worst = s[:, :-1].sum(1) / n, s[:, -1]
        xr = 2 * xbar - worst
        fxr = f(xr, live)
        evals[live] += 1
        left = budget[live] - evals[live]  # evaluations this step may still make
        new_x, new_f = xr.clone(), fxr.clone()
        expand = fxr < fs[:, 0]
        contract = ~expand & (fxr >= fs[:, -2])
        dropped = (expand | contract) & (left == 0)  # the second evaluation is over budget
        expand, contract = expand & ~dropped, contract & ~dropped
        if bool(expand.any()):
            xe = 3 * xbar[expand] - 2 * worst[expand]
            fxe = f(xe, live[expand])
            better = fxe < fxr[expand]
            new_x[expand] = torch.where(better[:, None], xe, xr[expand])
            new_f[expand] = torch.where(better, fxe, fxr[expand])
        shrink = torch.zeros_like(contract)
        if bool(contract.any()):
            outside = fxr[contract] < fs[contract, -1]
            xb, w = xbar[contract], worst[contract]
            xc = torch.where(outside[:, None], 1.5 * xb - 0.5 * w, 0.5 * xb + 0.5 * w)
            fxc = f(xc, live[contract])
            ok = torch.where(outside, fxc <= fxr[contract], fxc < fs[contract, -1])
            new_x[contract], new_f[contract] = xc, fxc
            shrink[contract] = ~ok
        evals[live] += (expand | contract).long()
        keep = ~shrink & ~dropped
        s[keep, -1], fs[keep, -1] = new_x[keep], new_f[keep]
        if bool(shrink.any()):
            # scipy moves vertex j, then evaluates it: out of budget, the first vertex it cannot
            # evaluate is moved all the same (keeping its old value) and the rest stay put
            left = (budget[live[shrink]] - evals[live[shrink]])[:, None]
            moved_ok, valued = vertex <= left + 1, vertex <= left  # (S, n) each
            best = s[shrink, :1]
            moved = best + 0.5 * (s[shrink, 1:] - best)
            values = fs[shrink, 1:]
            values[valued] = f(moved[valued], live[shrink][:, None].expand(-1, n)[valued])
            s[shrink, 1:] = torch.where(moved_ok[..., None], moved, s[shrink, 1:])
            fs[shrink, 1:] = values
            evals[live[shrink]] += valued.sum(1)
        order = torch.sort(fs, dim=1, stable=True).indices
        sim[live], fsim[live] = s[torch.arange(live.numel())[:, None], order], fs.gather(1, order)
        if trace is not None:
            trace.append(fsim[:, 0].clone())
    return sim[:, 0], fsim[:, 0]


def lbfgs(
    f: Objective,
    x0: torch.Tensor,
    max_iter: int,
    trace: list[torch.Tensor] | None = None,
    history_size: int = 20,
    tolerance_grad: float = 1e-9,
    tolerance_change: float = 1e-12,
) -> torch.Tensor:
    """L-BFGS (``torch.optim.LBFGS``, strong Wolfe) on the sum over problems; each keeps its best point seen.

    The problems are independent, so the sum's gradient is theirs side by side; one
    line search serves all. ``f`` must be differentiable in ``x``.

    Args:
        f: objective, ``f(x (B, n), rows (B,)) → (B,)``.
        x0: (B, n) starting points.
        max_iter: L-BFGS iterations (``torch.optim.LBFGS``'s ``max_iter``).
        trace: if a list, the values (B,) of every evaluation are appended, the start first.
        history_size, tolerance_grad, tolerance_change: those of ``torch.optim.LBFGS``.

    Returns:
        (B, n) the best point each problem reached (detached); never worse than ``x0``.
    """
    rows = torch.arange(x0.shape[0], device=x0.device)
    x = x0.detach().clone().requires_grad_(True)
    best, best_f = x0.detach().clone(), torch.full(x0.shape[:1], torch.inf, dtype=x0.dtype, device=x0.device)
    optimiser = torch.optim.LBFGS(
        [x],
        lr=1.0,
        max_iter=max_iter,
        history_size=history_size,
        line_search_fn="strong_wolfe",
        tolerance_grad=tolerance_grad,
        tolerance_change=tolerance_change,
    )

    def closure() -> torch.Tensor:
        nonlocal best, best_f
        optimiser.zero_grad()
        values = f(x, rows)
        with torch.no_grad():
            better = values < best_f
            best = torch.where(better[:, None], x, best)
            best_f = torch.where(better, values, best_f)
            if trace is not None:
                trace.append(values.detach().clone())
        total = values.sum()
        total.backward()
        return total

    optimiser.step(closure)
    return best
