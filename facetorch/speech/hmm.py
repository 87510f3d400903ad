r"""Hidden Markov models with full-covariance Gaussian emissions, batched in log space.

A model λ = (π, A, {μ_k, Σ_k}) of K states emits a D-dimensional frame x_t from the
Gaussian of its hidden state q_t, and moves from state i to j with probability A_ij::

    log b_t(k) = −½ [D log 2π + log|Σ_k| + (x_t − μ_k)ᵀ Σ_k⁻¹ (x_t − μ_k)]     (Cholesky Σ = L Lᵀ)

which :func:`gaussian_log_prob` computes for all K states at once as one matrix product of the
frame's quadratic monomials.

Everything is batched over B sequences of different lengths, padded to (B, T, ·) with a
``lengths`` (B,) tensor; positions at or beyond a sequence's length are ignored. The
recursions loop over time only, each step a few tensor operations on all sequences.

**Forward–backward** (Rabiner 1989, with per-step normalisation kept in log space so that
float32 stays exact over 10⁵ frames and nothing can underflow)::

    α̂_0 = log π + log b_0 − c_0                    c_t = max_k (…) keeps max_k α̂_t = 0
    α̂_t = log(exp(α̂_{t−1}) A) + log b_t − c_t      log P(x | λ) = Σ_t c_t + logsumexp α̂_{T−1}
    β̂_t = log(A exp(log b_{t+1} + β̂_{t+1} − d_t))   (d_t the same kind of shift)
    γ_t(k) = P(q_t = k | x) ∝ exp(α̂_t + β̂_t)(k)
    ξ_t(i, j) ∝ exp(α̂_{t−1})_i A_ij exp(log b_t + β̂_t)_j,  normalised to Σ_ij ξ_t = 1

The backward pass runs on sequences shifted to end together, so neither pass needs
per-step masking; the ξ sums are one batched matrix product, accumulated in float64.

**Viterbi** keeps δ_t(j) = max_i [δ_{t−1}(i) + log A_ij] + log b_t(j) (one broadcast add and
a max per step) and backtracks along the path only, q_{t−1} = argmax_i δ_{t−1}(i) +
log A_{i q_t}, exactly as hmmlearn does: one (B, K) sum and argmax per step, instead of
back-pointers from an argmax over (B, K, K) in every forward step. All sequences run to the
longest length (padding emits log b = 0) and each is backtracked from its own last frame, so
neither pass masks per step. A long sequence is cut into segments that run as one batch; a
segment started from a guessed δ becomes parallel (equal up to a constant) to the true δ
once the max-plus products forget their start ("rank convergence", Maleki, Musuvathi &
Mytkowicz, PPoPP 2014), so each segment is re-run from its predecessor's final δ only until
it meets its stored values, and likewise the backtrack of each segment only until it meets
its stored path. The result is the sequential one (states are compared exactly; δ up to a
few hundred ulps); a sequence that never forgets just costs more rounds.

**Baum–Welch** (:meth:`GaussianHMM.fit`): k-means++ initial means from a seed, the data
covariance for every state, uniform π and A; then EM, where the M-step is
:func:`gaussian_mstep` for the Gaussians and normalised expected counts for π and A. The
covariance floor is a constraint Σ_k ⪰ ``covar_floor`` · diag(σ²) with σ² the per-feature
variance of the training frames (a constant feature takes the largest variance, all-constant
data unit variance): clipping the eigenvalues of the data-scaled covariance is the exact
maximiser under that constraint, so EM stays monotone while no covariance can become
singular. States that receive less than one frame of posterior mass are re-seeded at the
frames the model explains worst (the one kind of iteration that may lower the likelihood, so
the gain across it is not taken for convergence, and the last M-step never re-seeds: the
model returned is always a plain EM update of the last one measured).

The per-step tensors of the recursions are small; on a busy machine ``torch.set_num_threads(1)``
spares each op a wait for a second thread (Viterbi segments stay below ATen's parallel grain
size of their own accord).

Example (the forward–backward example of Wikipedia, as in hmmlearn's tests):
    >>> import torch
    >>> log_pi = torch.tensor([0.5, 0.5], dtype=torch.float64).log()
    >>> log_T = torch.tensor([[0.7, 0.3], [0.3, 0.7]], dtype=torch.float64).log()
    >>> b = torch.tensor([[0.9, 0.2], [0.9, 0.2], [0.1, 0.8], [0.9, 0.2], [0.9, 0.2]], dtype=torch.float64)
    >>> round(float(forward_backward(log_pi, log_T, b.log()[None]).log_likelihood), 4)
    -3.3725
    >>> path, log_prob = viterbi(log_pi, log_T, b.log()[None])
    >>> path.tolist(), round(float(log_prob), 4)
    ([[0, 0, 1, 0, 0]], -4.459)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import NamedTuple

import torch
from torch import Tensor, nn

from ..core.checks import check_shape
from ..errors import FitError, InputError

__all__ = [
    "ForwardBackward",
    "FitMonitor",
    "GaussianHMM",
    "forward_backward",
    "gaussian_log_prob",
    "gaussian_mstep",
    "viterbi",
]

_BLOCK = 1 << 18
"""Elements of the block of monomials (frames × D(D + 3)/2) built at once: it stays in cache."""

_GRAIN = 16384
"""Viterbi cuts sequences into segments until a step's (rows, K, K) tensor holds about this many
elements: below ATen's parallel grain size (32 768), because an op that wakes a second thread
costs, on a busy machine, far more than the op itself..."""

_MIN_SEGMENT = 128
"""...but never into segments shorter than this."""

_RENORM = 32
"""Viterbi subtracts the running maximum from δ every this many steps."""

_TOL_ULPS = 256
"""Two δ vectors count as equal within this many ulps (relative to 1 + |δ|)."""


# ----------------------------------------------------------------------------- emissions


def _chunks(n: int, per_row: int) -> list[slice]:
    """Slices of n rows, each holding at most ``_BLOCK`` elements of per_row each (at least one row)."""
    step = max(1, _BLOCK // max(1, per_row))
    return [slice(i, i + step) for i in range(0, n, step)]


def _monomials(z: Tensor, out: Tensor | None = None) -> Tensor:
    """The D(D + 3)/2 monomials (n, ·) of frames z (n, D): z_a z_b for a ≤ b (row-major), then z.

    With ``out`` (n, D(D + 3)/2), written into it in place (autograd cannot record that); ``z``
    may then be ``out``'s own last D columns.
    """
    d = z.shape[1]
    if out is None:
        return torch.cat([z[:, a : a + 1] * z[:, a:] for a in range(d)] + [z], 1)
    col = 0
    for a in range(d):
        torch.mul(z[:, a : a + 1], z[:, a:], out=out[:, col : col + d - a])
        col += d - a
    out[:, col:].copy_(z)
    return out


def gaussian_log_prob(x: Tensor, means: Tensor, covars: Tensor) -> Tensor:
    """Log densities of frames under K full-covariance Gaussians.

    Args:
        x: (..., D) frames, e.g. (B, T, D) or (N, D).
        means: (K, D).
        covars: (K, D, D) symmetric positive definite.

    Returns:
        (..., K) log N(x | μ_k, Σ_k). With P_k = Σ_k⁻¹ and frames and means taken relative to
        the centre c of the means (z = x − c, ν_k = μ_k − c), the quadratic form expands into
        monomials of z::

            (z − ν)ᵀ P (z − ν) = Σ_{i≤j} (2 − [i = j]) P_ij z_i z_j − 2 νᵀP z + νᵀP ν

        so all K densities of a frame are one matrix product of its D(D + 3)/2 monomials
        (z_i z_j for i ≤ j, then z) with a fixed (D(D + 3)/2, K) matrix: a small output per
        frame instead of a (K, D) whitened difference, in cache-sized blocks of frames (``_BLOCK``).
        The expansion loses a little more to rounding than whitening by L_k⁻¹ would, but only
        for states far from the frame, whose densities are negligible anyway. Differentiable
        in x, means and covars.

    Raises:
        InputError: on shape mismatches or a covariance that is not positive definite.
    """
    check_shape(means, ["K", "D"], "means")
    k, d = means.shape
    check_shape(covars, [str(k), str(d), str(d)], "covars")
    check_shape(x, ["*", str(d)], "x")
    chol, info = torch.linalg.cholesky_ex(covars)
    if bool((info > 0).any()):
        raise InputError(f"covars[{int(info.nonzero()[0])}] is not positive definite")
    prec = torch.cholesky_inverse(chol)  # P_k (K, D, D)
    centre = means.mean(0)
    nu = means - centre
    p_nu = (prec @ nu[..., None])[..., 0]  # P_k ν_k (K, D)
    i, j = torch.triu_indices(d, d, device=x.device)
    quadratic = prec[:, i, j] * torch.where(i == j, 1.0, 2.0).to(prec.dtype)  # (K, D(D+1)/2)
    weight = -0.5 * torch.cat([quadratic, -2 * p_nu], 1).T  # (D(D+3)/2, K)
    log_det = 2 * chol.diagonal(dim1=-2, dim2=-1).log().sum(-1)
    bias = -0.5 * (d * math.log(2 * math.pi) + log_det + (nu * p_nu).sum(-1))
    flat = x.reshape(-1, d)
    if torch.is_grad_enabled() and (x.requires_grad or means.requires_grad or covars.requires_grad):
        # autograd cannot record the in-place blocks below: one product instead
        return torch.addmm(bias, _monomials(flat - centre), weight).view(*x.shape[:-1], k)
    out = flat.new_empty(flat.shape[0], k)
    n_quad = d * (d + 1) // 2
    chunks = _chunks(len(flat), n_quad + d)
    block = flat.new_empty(len(flat[chunks[0]]) if chunks else 0, n_quad + d)  # reused by every chunk
    for rows in chunks:
        m = block[: len(flat[rows])]
        _monomials(torch.sub(flat[rows], centre, out=m[:, n_quad:]), out=m)
        torch.addmm(bias, m, weight, out=out[rows])
    return out.view(*x.shape[:-1], k)


def _floor_scale(x: Tensor, row_weights: Tensor) -> Tensor:
    """Per-feature variance (D,) of weighted frames, the unit of the covariance floor."""
    total = row_weights.sum().clamp_min(torch.finfo(x.dtype).tiny)
    mean = row_weights @ x / total
    var = row_weights @ (x - mean).square() / total
    eps = torch.finfo(x.dtype).eps
    noise = (16 * eps * (1 + mean.abs().max())) ** 2  # variance of a constant feature after rounding
    top = var.max()
    if top <= noise:
        return torch.ones_like(var)
    return torch.where(var > noise, var, top)


def gaussian_mstep(x: Tensor, weights: Tensor, covar_floor: float = 1e-3) -> tuple[Tensor, Tensor]:
    """Weighted maximum-likelihood Gaussians with a relative covariance floor.

    Args:
        x: (N, D) frames.
        weights: (N, K) non-negative weights, typically posteriors γ (rows of padding = 0).
        covar_floor: every covariance is kept ⪰ covar_floor · diag(σ²), σ² the variance of
            each feature over the weighted frames (see the module docstring); ≥ 0.

    Returns:
        means (K, D), covars (K, D, D). A state of (almost) zero total weight gets the
        pooled mean and covariance of all frames (each weighted by its total weight).
    """
    check_shape(x, ["N", "D"], "x")
    check_shape(weights, [str(x.shape[0]), "K"], "weights")
    if covar_floor < 0:
        raise InputError(f"covar_floor must be >= 0, got {covar_floor}")
    n, d = x.shape
    k = weights.shape[1]
    row = weights.sum(1)
    scale = _floor_scale(x, row)
    empty = weights.sum(0) <= torch.finfo(x.dtype).eps * row.sum()
    safe = torch.where(empty, row[:, None], weights)  # empty states: the pooled estimate
    safe_mass = safe.sum(0).clamp_min(torch.finfo(x.dtype).tiny)
    # first and second moments about the pooled mean c of all states at once, as one product of
    # weights and monomials (z_a z_b for a ≤ b, z) per block; Σ_k = E_k[(x − c)(x − c)ᵀ] −
    # (μ_k − c)(μ_k − c)ᵀ cancels for a narrow state far from c, so the sums are taken in float64
    wide = torch.promote_types(x.dtype, torch.float64)
    centre = (row @ x / row.sum().clamp_min(torch.finfo(x.dtype).tiny)).to(wide)
    n_quad = d * (d + 1) // 2
    moments = torch.zeros(k, n_quad + d, dtype=wide, device=x.device)
    for rows in _chunks(n, n_quad + d):
        moments.addmm_(safe[rows].T.to(wide), _monomials(x[rows].to(wide) - centre))
    moments /= safe_mass.to(wide)[:, None]
    nu = moments[:, n_quad:]
    i, j = torch.triu_indices(d, d, device=x.device)
    second = moments.new_empty(k, d, d)
    second[:, i, j] = moments[:, :n_quad]
    second[:, j, i] = moments[:, :n_quad]
    covars = second - nu[:, :, None] * nu[:, None, :]
    root = scale.to(wide).sqrt()
    unit = root[:, None] * root[None, :]
    evals, evecs = torch.linalg.eigh(covars / unit)
    covars = (evecs * evals.clamp_min(covar_floor)[..., None, :]) @ evecs.mT * unit
    return (centre + nu).to(x.dtype), ((covars + covars.mT) / 2).to(x.dtype)


# ----------------------------------------------------------------------------- recursions


class ForwardBackward(NamedTuple):
    """Result of :func:`forward_backward`."""

    log_gamma: Tensor
    """(B, T, K) log P(q_t = k | x); −inf at and beyond each length."""
    xi_sum: Tensor
    """(B, K, K) expected transition counts Σ_t P(q_{t−1} = i, q_t = j | x) per sequence."""
    log_likelihood: Tensor
    """(B,) log P(x | λ)."""


def _check_chain(log_pi: Tensor, log_T: Tensor, log_b: Tensor, lengths: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
    """Validate the arguments of the recursions: lengths (B,), valid mask (B, T), and log_b with
    its padding set to 0 (so that nothing beyond a length can produce NaN)."""
    check_shape(log_b, ["B", "T", "K"], "log_b")
    b, t, k = log_b.shape
    check_shape(log_pi, [str(k)], "log_pi")
    check_shape(log_T, [str(k), str(k)], "log_T")
    if lengths is None:
        lengths = torch.full((b,), t, dtype=torch.long, device=log_b.device)
    check_shape(lengths, [str(b)], "lengths")
    lengths = lengths.to(device=log_b.device, dtype=torch.long)
    if t == 0 or bool((lengths < 1).any()) or bool((lengths > t).any()):
        raise InputError(f"lengths must lie in [1, {t}], got {lengths.tolist()}")
    valid = torch.arange(t, device=log_b.device) < lengths[:, None]
    if not bool(valid.all()):
        log_b = torch.where(valid[..., None], log_b, 0)
    top = torch.stack([log_b.amax(), log_T.amax(), log_pi.amax()])  # max propagates NaN
    if bool(top.isnan().any() | (top == math.inf).any()):
        raise InputError("log_b, log_T or log_pi hold NaN or +inf values")
    return lengths, valid, log_b


def _shift(x: Tensor, shifts: Tensor) -> Tensor:
    """Roll each sequence of time-major x (T, B, K) forward in time by shifts (B,)."""
    t = x.shape[0]
    index = (torch.arange(t, device=x.device)[:, None] - shifts[None, :]) % t
    return x.gather(0, index[..., None].expand_as(x))


def _forward(log_pi: Tensor, trans: Tensor, lb: Tensor) -> tuple[Tensor, Tensor]:
    """Normalised forward pass over time-major lb (T, B, K) → α̂ (T, B, K), shifts c (T, B, 1)."""
    z = log_pi + lb[0]
    shift = [z.amax(-1, keepdim=True)]
    alpha = [z - shift[0]]
    for t in range(1, lb.shape[0]):
        z = torch.log(alpha[-1].exp() @ trans) + lb[t]
        shift.append(z.amax(-1, keepdim=True))
        alpha.append(z - shift[-1])
    return torch.stack(alpha), torch.stack(shift)


def _backward(trans: Tensor, lb: Tensor) -> Tensor:
    """Normalised backward pass over time-major lb (T, B, K) whose sequences all end at T − 1."""
    g = torch.zeros_like(lb[0])
    beta = [g]
    trans_t = trans.T
    for t in range(lb.shape[0] - 1, 0, -1):
        e = lb[t] + g
        g = torch.log((e - e.amax(-1, keepdim=True)).exp() @ trans_t)
        beta.append(g)
    return torch.stack(beta[::-1])


def _sequence_log_likelihood(alpha: Tensor, shift: Tensor, lengths: Tensor, valid_tm: Tensor) -> Tensor:
    """log P(x | λ) (B,) from the normalised forward pass (time-major); −inf for a sequence of
    probability 0 (whose α̂ is NaN from its first impossible step on)."""
    last = alpha.gather(0, (lengths - 1)[None, :, None].expand(1, -1, alpha.shape[2]))[0]
    total = torch.where(valid_tm, shift[..., 0], 0).to(torch.float64).sum(0)
    total = torch.where(total == -math.inf, total, total + torch.logsumexp(last, -1).to(torch.float64))
    return total.to(alpha.dtype)


def _check_possible(shift: Tensor, valid_tm: Tensor) -> None:
    """Raise on a sequence of probability 0: a step (within its length) where every α is 0."""
    zero = (shift[..., 0] == -math.inf) & valid_tm  # (T, B)
    if bool(zero.any()):
        b, t = zero.T.nonzero()[0].tolist()
        raise InputError(
            f"sequence {b} has probability 0 under the model: no state path can emit its frames up to time step {t}"
        )


def _forward_log_likelihood(log_pi: Tensor, log_T: Tensor, log_b: Tensor, lengths: Tensor) -> Tensor:
    """log P(x | λ) (B,) by the forward pass alone."""
    lengths, valid, log_b = _check_chain(log_pi, log_T, log_b, lengths)
    lb = log_b.transpose(0, 1)
    alpha, shift = _forward(log_pi, log_T.exp(), lb)
    return _sequence_log_likelihood(alpha, shift, lengths, valid.T)


def forward_backward(log_pi: Tensor, log_T: Tensor, log_b: Tensor, lengths: Tensor | None = None) -> ForwardBackward:
    """Posterior state and transition probabilities of a batch of sequences.

    Args:
        log_pi: (K,) log initial probabilities.
        log_T: (K, K) log transition probabilities, row i = from state i.
        log_b: (B, T, K) log emission probabilities (values beyond each length are ignored).
        lengths: (B,) long in [1, T]; None means all T.

    Returns:
        :class:`ForwardBackward` (log_gamma (B, T, K), xi_sum (B, K, K), log_likelihood (B,)).

    Raises:
        InputError: on shape mismatches, lengths outside [1, T], NaN or +inf, or a sequence of
            probability 0 (no path of nonzero probability; the message names the sequence and
            its first unreachable time step), whose posteriors do not exist.
    """
    lengths, valid, log_b = _check_chain(log_pi, log_T, log_b, lengths)
    n_t = log_b.shape[1]
    valid_tm = valid.T
    lb = log_b.transpose(0, 1)  # (T, B, K)
    trans = log_T.exp()
    alpha, shift = _forward(log_pi, trans, lb)
    _check_possible(shift, valid_tm)
    pad = n_t - lengths
    beta = _shift(_backward(trans, _shift(lb, pad)), -pad)
    log_likelihood = _sequence_log_likelihood(alpha, shift, lengths, valid_tm)

    s = alpha + beta
    log_gamma = torch.where(valid_tm[..., None], s - torch.logsumexp(s, -1, keepdim=True), -math.inf)

    # ξ_t for t ≥ 1: u = exp α̂_{t−1} (max 1), v = exp(log b_t + β̂_t − max), normalised per t.
    e = (lb[1:] + beta[1:]).double()
    v = (e - e.amax(-1, keepdim=True)).exp()
    u = alpha[:-1].double().exp()
    z = ((v @ trans.double().T) * u).sum(-1, keepdim=True)
    w = torch.where(valid_tm[1:, :, None], u / z, 0)
    xi_sum = trans.double() * torch.bmm(w.permute(1, 2, 0), v.transpose(0, 1))
    return ForwardBackward(log_gamma.transpose(0, 1), xi_sum.to(log_b.dtype), log_likelihood)


# ----------------------------------------------------------------------------- Viterbi


def _close(a: Tensor, b: Tensor) -> Tensor:
    """Row-wise equality of normalised δ vectors (R, K) up to ``_TOL_ULPS`` → (R,) bool."""
    tol = _TOL_ULPS * torch.finfo(a.dtype).eps
    return ((a == b) | ((a - b).abs() <= tol * (1 + b.abs()))).all(-1)


def _normalised(d: Tensor) -> Tensor:
    return d - d.amax(-1, keepdim=True)


def _maxplus(d: Tensor, log_T: Tensor) -> Tensor:
    """max_i d[:, i] + log_T[i, j] for d (R, K) → (R, K)."""
    return torch.amax(d.unsqueeze(-1) + log_T, dim=-2)


def _viterbi_run(d: Tensor, log_T: Tensor, lb: Tensor) -> Tensor:
    """δ (L, R, K) for every step of lb (L, R, K) from δ_0 = d (R, K), renormalised now and then."""
    delta = lb.new_empty(lb.shape)
    delta[0] = d
    work = lb.new_empty(d.shape[0], *log_T.shape)  # (R, K, K): δ_{t−1}(i) + log A_ij
    cols, rows, lbs = delta.unsqueeze(-1).unbind(0), delta.unbind(0), lb.unbind(0)
    for t in range(1, len(lbs)):
        torch.add(cols[t - 1], log_T, out=work)
        torch.amax(work, dim=1, out=rows[t])
        rows[t].add_(lbs[t])
        if t % _RENORM == 0:
            rows[t].sub_(rows[t].amax(-1, keepdim=True))
    return delta


def _viterbi_refine(delta: Tensor, rows: Tensor, d: Tensor, log_T: Tensor, lb: Tensor) -> None:
    """Re-run segment ``rows`` of delta (L, R, K) in place from δ_0 = d until each meets its
    stored δ (from there on the two differ by a constant, which no argmax sees)."""
    open_ = torch.ones(len(rows), dtype=torch.bool, device=rows.device)
    for t in range(delta.shape[0]):
        if t:
            d = _normalised(_maxplus(d, log_T) + lb[t, rows])
        open_ &= ~_close(d, _normalised(delta[t, rows]))
        delta[t, rows] = d
        if not bool(open_.any()):
            break


def _backtrack(delta: Tensor, log_T_t: Tensor, last: Tensor) -> Tensor:
    """States (L, R) of rows of delta (L, R, K), each backtracked from its best final state at
    its own last position ``last`` (R,) (−1: none); states after ``last`` are meaningless."""
    best = delta[last.clamp_min(0), torch.arange(delta.shape[1], device=delta.device)].argmax(-1)
    ends = {int(t): (last == t).nonzero()[:, 0] for t in last.unique()}
    path = torch.empty(delta.shape[:2], dtype=torch.long, device=delta.device)
    path[-1] = best  # any valid state for the rows that end earlier
    work = torch.empty_like(delta[0])
    states, deltas = path.unbind(0), delta.unbind(0)
    for t in range(len(states) - 1, -1, -1):
        if t in ends:  # sequences ending here start from their best final state
            states[t][ends[t]] = best[ends[t]]
        if t:
            torch.index_select(log_T_t, 0, states[t], out=work)
            work.add_(deltas[t - 1])
            torch.argmax(work, -1, out=states[t - 1])
    return path


def _backtrack_refine(delta: Tensor, log_T_t: Tensor, rows: Tensor, state: Tensor, path: Tensor) -> None:
    """Re-backtrack full segment ``rows`` of path (L, R) in place from new final states until they
    meet the stored path (from there on it is the same path)."""
    open_ = torch.ones(len(rows), dtype=torch.bool, device=rows.device)
    path[-1, rows] = state
    for t in range(delta.shape[0] - 1, 0, -1):
        state = torch.argmax(delta[t - 1, rows] + log_T_t.index_select(0, state), -1)
        open_ &= state != path[t - 1, rows]
        path[t - 1, rows] = state
        if not bool(open_.any()):
            break


def viterbi(log_pi: Tensor, log_T: Tensor, log_b: Tensor, lengths: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Most probable state sequence of each sequence of a batch.

    Args:
        log_pi: (K,) log initial probabilities.
        log_T: (K, K) log transition probabilities, row i = from state i.
        log_b: (B, T, K) log emission probabilities (values beyond each length are ignored).
        lengths: (B,) long in [1, T]; None means all T.

    Returns:
        path (B, T) long, −1 beyond each length; log_prob (B,) log P(x, path | λ) of that path
        (summed in float64). A sequence of probability 0 gets log_prob −inf and a path of
        valid states that means nothing.

    Raises:
        InputError: on shape mismatches, lengths outside [1, T], NaN or +inf.
    """
    lengths, valid, lb_bt = _check_chain(log_pi, log_T, log_b, lengths)
    b, n_t, k = log_b.shape
    n_seg = max(1, min(_GRAIN // (b * k * k), n_t // _MIN_SEGMENT))
    seg = -(-n_t // n_seg)
    r = b * n_seg
    padded = nn.functional.pad(lb_bt, (0, 0, 0, n_seg * seg - n_t)) if n_seg * seg > n_t else lb_bt
    lb = padded.view(r, seg, k).transpose(0, 1)  # time-major (seg, R, K) view
    index = torch.arange(r, device=log_b.device)
    part = index % n_seg
    last = (lengths[index // n_seg] - part * seg).clamp(0, seg) - 1  # last valid position per row, −1: none
    first = part == 0

    # Forward: every segment from a guess (its predecessor's δ unknown: all states alike), then
    # re-run each segment from its predecessor's final δ until nothing changes.
    entry = torch.zeros(r, k, dtype=log_b.dtype, device=log_b.device)
    start = torch.where(first[:, None], log_pi, _maxplus(entry, log_T))
    delta = _viterbi_run(start + lb[0], log_T, lb)
    follows = ~first & (last >= 0)
    while True:
        pending = follows.clone()
        pending[1:] &= ~_close(_normalised(delta[-1, :-1]), entry[1:])
        if not bool(pending.any()):
            break
        rows = pending.nonzero()[:, 0]
        entry[rows] = _normalised(delta[-1, rows - 1])
        _viterbi_refine(delta, rows, _normalised(_maxplus(entry[rows], log_T) + lb[0, rows]), log_T, lb)

    # Backtrack every segment from a guess (its own best final state), then re-backtrack each
    # segment from the state its successor's path asks for until nothing changes.
    log_T_t = log_T.T.contiguous()
    path = _backtrack(delta, log_T_t, last)
    leads = torch.zeros_like(first)
    leads[:-1] = follows[1:]
    while True:
        want = (delta[-1] + log_T_t[path[0].roll(-1)]).argmax(-1)
        pending = leads & (want != path[-1])
        if not bool(pending.any()):
            break
        rows = pending.nonzero()[:, 0]
        _backtrack_refine(delta, log_T_t, rows, want[rows], path)

    path = path.T.reshape(b, n_seg * seg)[:, :n_t]
    path = torch.where(valid, path, -1)
    return path, _path_log_prob(log_pi, log_T, lb_bt, path, valid)


def _path_log_prob(log_pi: Tensor, log_T: Tensor, lb: Tensor, path: Tensor, valid: Tensor) -> Tensor:
    """log P(x, path | λ) (B,) of paths (B, T), accumulated in float64."""
    p = path.clamp_min(0)
    emission = torch.where(valid, lb.gather(2, p[..., None])[..., 0], 0).double().sum(1)
    moves = torch.where(valid[:, 1:], log_T[p[:, :-1], p[:, 1:]], 0).double().sum(1)
    return (log_pi[p[:, 0]].double() + moves + emission).to(lb.dtype)


# ----------------------------------------------------------------------------- the model


@dataclass
class FitMonitor:
    """What happened during :meth:`GaussianHMM.fit` (JSON-able through :meth:`to_dict`)."""

    log_likelihood: list[float] = field(default_factory=list)
    """Total log-likelihood of the training data before each M-step (the E-step's)."""
    n_frames: int = 0
    converged: bool = False
    """The per-frame gain fell below ``tol`` before ``n_iter`` iterations, measured only across
    an M-step that re-seeded nothing. A negative gain counts as below ``tol``, as in hmmlearn's
    ``ConvergenceMonitor``: such an EM step cannot lower the likelihood beyond rounding. Unlike
    hmmlearn, running out of iterations does not count as converging."""
    reseeded: list[list[int]] = field(default_factory=list)
    """Per iteration, the states re-seeded after its M-step (never after the last one)."""

    def to_dict(self) -> dict:
        return asdict(self)


def _batch(
    x: Tensor | Sequence[Tensor],
    lengths: Tensor | Sequence[int] | None,
    n_features: int | None,
    dtype: torch.dtype | None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Padded frames (B, T, D), lengths (B,) and valid mask (B, T) from any accepted input."""
    if isinstance(x, Tensor):
        if x.dim() == 2:
            x = x[None]
        check_shape(x, ["B", "T", "D" if n_features is None else str(n_features)], "x")
        if lengths is None:
            lengths = torch.full((x.shape[0],), x.shape[1], dtype=torch.long)
    else:
        seqs = list(x)
        if not seqs:
            raise InputError("x holds no sequences")
        for i, s in enumerate(seqs):
            check_shape(s, ["T", "D" if n_features is None else str(n_features)], f"x[{i}]")
        if lengths is not None:
            raise InputError("lengths must be None when x is a list of sequences")
        lengths = torch.tensor([len(s) for s in seqs], dtype=torch.long)
        x = nn.utils.rnn.pad_sequence([torch.as_tensor(s) for s in seqs], batch_first=True)
    lengths = torch.as_tensor(lengths, dtype=torch.long, device=x.device)
    check_shape(lengths, [str(x.shape[0])], "lengths")
    if x.shape[1] == 0 or bool((lengths < 1).any()) or bool((lengths > x.shape[1]).any()):
        raise InputError(
            f"every sequence needs at least one frame and lengths within [1, {x.shape[1]}], got {lengths.tolist()}"
        )
    if not x.is_floating_point():
        x = x.float()
    if dtype is not None:
        x = x.to(dtype)
    valid = torch.arange(x.shape[1], device=x.device) < lengths[:, None]
    if not bool(valid.all()):
        x = torch.where(valid[..., None], x, 0)
    if not bool(torch.stack([x.amax(), x.amin()]).isfinite().all()):  # max and min propagate NaN
        bad = ~torch.isfinite(x).all(-1)
        raise InputError(f"x holds {int(bad.sum())} frames with NaN or infinite features")
    return x, lengths, valid


def _kmeans(x: Tensor, k: int, generator: torch.Generator, n_iter: int = 25) -> Tensor:
    """k-means++ seeding (Arthur & Vassilvitskii 2007) and Lloyd iterations: centres (k, D)."""
    n = x.shape[0]
    centres = x[torch.randint(n, (1,), generator=generator)]
    d2 = (x - centres).square().sum(-1)
    for _ in range(1, k):
        p = d2 if bool(d2.sum() > 0) else torch.ones_like(d2)
        pick = x[torch.multinomial(p, 1, generator=generator)]
        centres = torch.cat([centres, pick])
        d2 = torch.minimum(d2, (x - pick).square().sum(-1))
    for _ in range(n_iter):
        assign = torch.cdist(x, centres).argmin(1)
        counts = torch.bincount(assign, minlength=k)
        sums = torch.zeros_like(centres).index_add_(0, assign, x)
        moved = torch.where(counts[:, None] > 0, sums / counts.clamp_min(1)[:, None], centres)
        if bool((moved == centres).all()):
            break
        centres = moved
    return centres


class GaussianHMM(nn.Module):
    """A hidden Markov model with full-covariance Gaussian emissions.

    Buffers:
        log_pi: (K,) log initial state probabilities.
        log_T: (K, K) log transition probabilities, row i = from state i.
        means: (K, D) state means.
        covars: (K, D, D) state covariances.

    Construct with :meth:`fit`; from parameters, ``GaussianHMM(log_pi, log_T, means, covars)``
    (e.g. the dual HMM's λS); with :meth:`empty` (K, D), then ``load_state_dict``; or with
    :meth:`from_state`. After :meth:`fit`, ``monitor`` is the :class:`FitMonitor` of the run
    (not part of the state).

    Sequences are passed as a padded tensor (B, T, D) with ``lengths`` (B,), a single
    sequence (T, D), or a list of (T_i, D) tensors.

    Example:
        >>> import torch
        >>> g = torch.Generator().manual_seed(0)
        >>> states = torch.arange(300) // 20 % 3                         # blocks of 20 frames
        >>> x = torch.tensor([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]])[states] + torch.randn(300, 2, generator=g)
        >>> model = GaussianHMM.fit(x, n_states=3, seed=0)
        >>> path, log_prob = model.decode(x)
        >>> path.shape, model.posteriors(x).shape
        (torch.Size([1, 300]), torch.Size([1, 300, 3]))
        >>> label = path[0, [10, 30, 50]]                  # the decoded names of true states 0, 1, 2
        >>> int((path[0] == label[states]).sum()), model.monitor.converged    # frames decoded right
        (299, True)
    """

    log_pi: Tensor
    log_T: Tensor
    means: Tensor
    covars: Tensor

    def __init__(self, log_pi: Tensor, log_T: Tensor, means: Tensor, covars: Tensor) -> None:
        super().__init__()
        check_shape(means, ["K", "D"], "means")
        k, d = means.shape
        check_shape(log_pi, [str(k)], "log_pi")
        check_shape(log_T, [str(k), str(k)], "log_T")
        check_shape(covars, [str(k), str(d), str(d)], "covars")
        self.register_buffer("log_pi", log_pi)
        self.register_buffer("log_T", log_T)
        self.register_buffer("means", means)
        self.register_buffer("covars", covars)
        self.monitor = FitMonitor()

    @classmethod
    def empty(cls, n_states: int, n_features: int, dtype: torch.dtype | None = None) -> GaussianHMM:
        """A model of the given size (uniform chain, unit Gaussians at 0), to ``load_state_dict`` into."""
        flat = torch.full((n_states,), -math.log(n_states), dtype=dtype)
        eye = torch.eye(n_features, dtype=dtype).expand(n_states, n_features, n_features)
        return cls(
            flat, flat.expand(n_states, n_states).clone(), torch.zeros(n_states, n_features, dtype=dtype), eye.clone()
        )

    @classmethod
    def from_state(cls, state_dict: dict[str, Tensor]) -> GaussianHMM:
        """Rebuild a model from its ``state_dict()``."""
        k, d = state_dict["means"].shape
        model = cls.empty(k, d, dtype=state_dict["means"].dtype)
        model.load_state_dict(state_dict)
        return model

    @property
    def n_states(self) -> int:
        return self.means.shape[0]

    @property
    def n_features(self) -> int:
        return self.means.shape[1]

    @classmethod
    @torch.no_grad()
    def fit(
        cls,
        x: Tensor | Sequence[Tensor],
        lengths: Tensor | Sequence[int] | None = None,
        n_states: int = 16,
        n_iter: int = 50,
        tol: float = 1e-3,
        seed: int = 0,
        covar_floor: float = 1e-3,
        progress: bool = False,
    ) -> GaussianHMM:
        """Baum–Welch on many sequences (see the module docstring for initialisation and floor).

        Args:
            x: (B, T, D) padded frames with ``lengths``, one (T, D) sequence, or a list of (T_i, D).
            lengths: (B,) frames per sequence, None for all T.
            n_states: K.
            n_iter: maximum number of EM iterations.
            tol: stop when the mean log-likelihood per frame improves by less than this (or
                falls) across an M-step that re-seeded no state (see :class:`FitMonitor`).
            seed: seeds the k-means++ initialisation.
            covar_floor: relative covariance floor, > 0.
            progress: show a tqdm bar over iterations.

        Returns:
            The model after the last M-step, which never re-seeds (so it explains the data at
            least as well as the last likelihood in ``monitor``); ``monitor`` says how it went.

        Raises:
            InputError: malformed frames or lengths, NaN, or bad arguments.
            FitError: fewer valid frames than states.
        """
        if n_states < 1 or n_iter < 0 or covar_floor <= 0:
            raise InputError(
                f"need n_states >= 1, n_iter >= 0, covar_floor > 0; got {n_states}, {n_iter}, {covar_floor}"
            )
        x, lengths, valid = _batch(x, lengths, None, None)
        frames = x[valid]
        if frames.shape[0] < n_states:
            raise FitError(f"{frames.shape[0]} frames cannot fit {n_states} states")
        generator = torch.Generator().manual_seed(seed)
        means = _kmeans(frames, n_states, generator)
        pooled = gaussian_mstep(frames, torch.ones_like(frames[:, :1]), covar_floor)[1]
        model = cls.empty(n_states, frames.shape[1], dtype=x.dtype)
        model.means.copy_(means)
        model.covars.copy_(pooled.expand_as(model.covars))
        monitor = FitMonitor(n_frames=frames.shape[0])
        steps = range(n_iter)
        if progress:
            from tqdm.auto import tqdm

            steps = tqdm(steps, desc="Baum-Welch", unit="iter")
        for step in steps:
            log_b = model.log_emission(x)
            fb = forward_backward(model.log_pi, model.log_T, log_b, lengths)
            history = monitor.log_likelihood
            history.append(float(fb.log_likelihood.double().sum()))
            # a re-seed may lower the likelihood: the gain after one says nothing about convergence
            monitor.converged = (
                len(history) > 1 and not monitor.reseeded[-1] and history[-1] - history[-2] < tol * monitor.n_frames
            )
            last = monitor.converged or step == n_iter - 1
            gamma = fb.log_gamma.exp()
            model.log_pi.copy_((gamma[:, 0].sum(0) / gamma.shape[0]).log())
            counts = fb.xi_sum.sum(0)
            rows = counts.sum(1, keepdim=True)
            model.log_T.copy_(torch.where(rows > 0, counts / rows, 1 / n_states).log())
            weights = gamma[valid]
            means, covars = gaussian_mstep(frames, weights, covar_floor)
            dead = ((weights.sum(0) < 1) & (not last)).nonzero()[:, 0]  # the last M-step is plain EM
            if len(dead):
                worst = log_b[valid].amax(-1).argsort()[: len(dead)]
                means[dead] = frames[worst]
                covars[dead] = pooled
                model.log_T[dead] = -math.log(n_states)
            monitor.reseeded.append(dead.tolist())
            model.means.copy_(means)
            model.covars.copy_(covars)
            if monitor.converged:
                break
        model.monitor = monitor
        return model

    def log_emission(self, x: Tensor) -> Tensor:
        """log b (..., K) of frames x (..., D)."""
        return gaussian_log_prob(x.to(self.means.dtype), self.means, self.covars)

    def _prepare(self, x: Tensor | Sequence[Tensor], lengths: Tensor | Sequence[int] | None) -> tuple[Tensor, Tensor]:
        x, lengths, _ = _batch(x, lengths, self.n_features, self.means.dtype)
        return self.log_emission(x), lengths

    def log_likelihood(self, x: Tensor | Sequence[Tensor], lengths: Tensor | Sequence[int] | None = None) -> Tensor:
        """log P(x | λ) (B,) of each sequence."""
        log_b, lengths = self._prepare(x, lengths)
        return _forward_log_likelihood(self.log_pi, self.log_T, log_b, lengths)

    def decode(
        self, x: Tensor | Sequence[Tensor], lengths: Tensor | Sequence[int] | None = None
    ) -> tuple[Tensor, Tensor]:
        """Viterbi paths (B, T) (−1 beyond each length) and their log-probabilities (B,)."""
        log_b, lengths = self._prepare(x, lengths)
        return viterbi(self.log_pi, self.log_T, log_b, lengths)

    def posteriors(self, x: Tensor | Sequence[Tensor], lengths: Tensor | Sequence[int] | None = None) -> Tensor:
        """State posteriors γ (B, T, K); 0 beyond each length."""
        log_b, lengths = self._prepare(x, lengths)
        return forward_backward(self.log_pi, self.log_T, log_b, lengths).log_gamma.exp()

    def extra_repr(self) -> str:
        return f"n_states={self.n_states}, n_features={self.n_features}"
