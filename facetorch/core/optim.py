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

__all__ = ["Objective", "nelder_mead", "lbfgs", "bfgs"]

_HALVINGS = 10
"""Most step halvings of a batched BFGS line search: a direction no 2⁻¹⁰ of which decreases f is spent."""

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


def _value_and_grad(f: Objective, x: torch.Tensor, rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``f(x, rows)`` (R,) and its gradient (R, n): one backward of the sum (the rows are independent)."""
    with torch.enable_grad():
        x = x.detach().requires_grad_(True)
        value = f(x, rows)
        (grad,) = torch.autograd.grad(value.sum(), x)
    return value.detach(), grad


def bfgs(
    f: Objective,
    x0: torch.Tensor,
    max_iter: int = 50,
    xtol: float = 1e-3,
    trace: list[torch.Tensor] | None = None,
    probe: float = 1.0,
) -> torch.Tensor:
    """Batched BFGS: B independent minimisations, each with its own inverse Hessian, step and stop.

    The inverse Hessian starts from the central difference of the gradient at the first
    problem's start, ``±probe`` along every axis (2n points in one evaluation), symmetrised,
    its eigenvalues floored at 1e-3 of the largest: where the problems' Hessians hardly
    differ (whitened least squares of similar frames) every first step is nearly Newton's.
    A problem stops once its quasi-Newton step ``H⁻¹ ∇f`` moves no coordinate by more than
    ``xtol`` (it is then about that far from its minimum), after ``max_iter`` steps, or when
    10 halvings of a step (Armijo backtracking, per problem) find no decrease. Only downhill
    steps are taken, so no problem ends worse than its start. ``f`` must be differentiable.

    Args:
        f: objective ``f(x (R, n), rows (R,)) → (R,)``.
        x0: (B, n) starting points.
        max_iter: most steps per problem.
        xtol: the step (max-norm, in x's units) below which a problem has converged.
        trace: if a list, the values (B,) at the start and after every step are appended.
        probe: the central difference's step.

    Returns:
        (B, n) the minimisers (detached).
    """
    batch, n = x0.shape
    rows = torch.arange(batch, device=x0.device)
    x = x0.detach().clone()
    fx, grad = _value_and_grad(f, x, rows)
    if trace is not None:
        trace.append(fx.clone())
    eye = torch.eye(n, dtype=x0.dtype, device=x0.device)
    _, probed = _value_and_grad(f, x[:1] + probe * torch.cat([eye, -eye]), rows[:1].expand(2 * n))
    hessian = (probed[:n] - probed[n:]) / (2 * probe)
    lam, vec = torch.linalg.eigh((hessian + hessian.T) / 2)
    lam = lam.clamp_min(1e-3 * float(lam.abs().max().clamp_min(torch.finfo(x0.dtype).tiny)))
    inverse = ((vec / lam) @ vec.T).expand(batch, n, n).clone()
    live = torch.ones(batch, dtype=torch.bool, device=x0.device)
    for _ in range(max_iter):
        at = live.nonzero().squeeze(1)
        g = grad[at]
        direction = -(inverse[at] @ g[:, :, None])[..., 0]
        slope = (g * direction).sum(1)
        flip = slope >= 0  # not a descent direction (a poor inverse): fall back to the gradient
        direction = torch.where(flip[:, None], -g, direction)
        slope = torch.where(flip, -(g * g).sum(1), slope)
        going = direction.abs().amax(1) > xtol
        live[at[~going]] = False
        at, g, direction, slope = at[going], g[going], direction[going], slope[going]
        if at.numel() == 0:
            break
        step = torch.ones_like(slope)
        new_x, new_f, new_g = x[at].clone(), fx[at].clone(), g.clone()
        pending = torch.arange(at.numel(), device=x0.device)
        for _ in range(_HALVINGS):  # backtracking: each try evaluates only the problems still without a step
            trial = x[at[pending]] + step[pending, None] * direction[pending]
            value, gradient = _value_and_grad(f, trial, at[pending])
            accept = value <= fx[at[pending]] + 1e-4 * step[pending] * slope[pending]
            done = pending[accept]
            new_x[done], new_f[done], new_g[done] = trial[accept], value[accept], gradient[accept]
            pending = pending[~accept]
            if pending.numel() == 0:
                break
            step[pending] /= 2
        moved = torch.ones(at.numel(), dtype=torch.bool, device=x0.device)
        moved[pending] = False
        s, y = new_x - x[at], new_g - g
        sy = (s * y).sum(1)
        update = moved & (sy > 1e-12 * (s.norm(dim=1) * y.norm(dim=1)).clamp_min(torch.finfo(x0.dtype).tiny))
        rho = torch.where(update, 1 / torch.where(update, sy, 1.0), 0.0)[:, None, None]
        left = eye - rho * s[:, :, None] * y[:, None, :]
        inverse[at] = left @ inverse[at] @ left.transpose(1, 2) + rho * s[:, :, None] * s[:, None, :]
        x[at], fx[at], grad[at] = new_x, new_f, new_g
        live[at[~moved]] = False
        if trace is not None:
            trace.append(fx.clone())
    return x
