r"""HMM recursions on log-emission tensors: forward–backward and Viterbi, batched in log space.

A chain is ``log_pi`` (K,) and ``log_T`` (K, K) (row i = from state i); a batch of sequences is
its log emissions ``log_b`` (B, T, K) and ``lengths`` (B,) (positions beyond a length ignored).

* :func:`forward_backward`: posteriors γ (B, T, K), expected transition counts ξ (B, K, K) and
  log P(x | λ) (B,), normalised per step in log space (Rabiner 1989);
* :func:`viterbi`: the most probable paths (B, T) and their log-probabilities (B,), exactly the
  sequential recursion, run on segments of long sequences at once.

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
from typing import NamedTuple

import torch
from torch import Tensor, nn

from ..core.checks import check_shape
from ..errors import InputError

__all__ = ["ForwardBackward", "forward_backward", "forward_log_likelihood", "viterbi"]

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


def forward_log_likelihood(log_pi: Tensor, log_T: Tensor, log_b: Tensor, lengths: Tensor) -> Tensor:
    """log P(x | λ) (B,) by the forward pass alone; arguments as :func:`forward_backward`."""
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

    α̂_t = log(exp(α̂_{t−1}) A) + log b_t − c_t with c_t = max_k (…), so max_k α̂_t = 0 and
    log P(x | λ) = Σ_t c_t + logsumexp α̂_{T−1}; β̂ likewise, on sequences shifted to end
    together (no per-step masking); γ_t ∝ exp(α̂_t + β̂_t); the ξ sums are one batched matrix
    product, accumulated in float64.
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

    δ_t(j) = max_i [δ_{t−1}(i) + log A_ij] + log b_t(j), backtracked along the path only
    (q_{t−1} = argmax_i δ_{t−1}(i) + log A_{i q_t}, as hmmlearn). A long sequence is cut into
    segments run as one batch, each started from a guess and re-run from its predecessor's
    final δ only until it meets its stored values (max-plus products forget their start:
    "rank convergence", Maleki, Musuvathi & Mytkowicz, PPoPP 2014); the backtrack likewise.
    The result is the sequential one (states exactly; δ up to ``_TOL_ULPS`` ulps).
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
