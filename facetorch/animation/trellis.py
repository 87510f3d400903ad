r"""The trellis: one training mouth per speech frame (paper section 3.2 and section 4).

The dual HMM decodes new speech into λA states ``Q_1 … Q_M`` (50 Hz); **column t** holds the
training frames allocated to ``Q_t`` (:func:`columns`), each with its mouth c_n and speech b_n.
Distances are Mahalanobis under the states' *inverse* covariances (DESIGN.md)::

    d_S(t, j) = (b_j − b_t)ᵀ Σ_S⁻¹(Q_t) (b_j − b_t)          training cell j vs input frame t
    d_A(t; i, j) = (c_i − c_j)ᵀ Σ_A⁻¹(Q_t) (c_i − c_j)       cell i of column t−1 vs cell j

* :func:`trellis_paper`: eq. 4–5 as printed, ``E(j, t) = [Σ_{i ∈ column t−1} d_A(t; i, j)] · d_S(t, j)``,
  each column's argmin;
* :func:`trellis_dp`: the min-sum path of ``Σ_t d_S + w Σ_t d_A`` (Viterbi over the cells);
* :func:`trellis`: either, for a :class:`~facetorch.speech.dual_hmm.DualHMM`'s decoded speech;
* :func:`column_confidence`, :func:`smooth` (section 4, :mod:`facetorch.animation.smoothing`).

Results are :class:`TrellisResult` (B, M); all batched over utterances of different lengths,
in blocks of steps so that no (M, P) table is held unless asked for (``return_costs``).
See :func:`trellis_dp` for its example.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import torch

from ..core.checks import check_finite, check_shape
from ..errors import InputError
from ..speech.dual_hmm import Allocation, Decoded, DualHMM
from .smoothing import column_confidence, smooth

__all__ = [
    "Columns",
    "TrellisResult",
    "columns",
    "trellis",
    "trellis_paper",
    "trellis_dp",
    "column_confidence",
    "smooth",
]


class Columns(NamedTuple):
    """Training frames per state: the trellis columns.

    Attributes:
        members: (K, P) long, the training-frame indices allocated to each state in increasing
            order, padded with -1; P is the largest column.
        counts: (K,) long, the number of frames allocated to each state.
    """

    members: torch.Tensor
    counts: torch.Tensor


class TrellisResult(NamedTuple):
    """The chosen cells of a batch of trellises.

    Attributes:
        index: (B, M) long, the chosen training frame per speech frame; -1 beyond each length.
        cost: (B, M) the chosen cells' costs (zero beyond each length).
        confidence: (B, M) the chosen cells' confidences in [0, 1] (zero beyond each length).
        costs: (B, M, P) the per-column cost table (cell p of column t is training frame
            ``members[Q_t, p]``), +inf where ``mask`` is False; None unless asked for.
        mask: (B, M, P) bool, True for real cells of real columns; None unless asked for.
    """

    index: torch.Tensor
    cost: torch.Tensor
    confidence: torch.Tensor
    costs: torch.Tensor | None = None
    mask: torch.Tensor | None = None


def columns(alloc: torch.Tensor, n_states: int) -> Columns:
    """Group training frames by the state they were allocated to.

    Args:
        alloc: (N,) long, the λA state of every training frame, in [0, n_states).
        n_states: number of states K.

    Returns:
        :class:`Columns` with ``members`` (K, P) padded with -1 and ``counts`` (K,).

    Example:
        >>> columns(torch.tensor([1, 0, 1, 1]), 3)
        Columns(members=tensor([[ 1, -1, -1],
                [ 0,  2,  3],
                [-1, -1, -1]]), counts=tensor([1, 3, 0]))
    """
    check_shape(alloc, ["N"], "alloc")
    in_range = alloc.numel() == 0 or (0 <= int(alloc.min()) and int(alloc.max()) < n_states)
    if alloc.dtype not in (torch.int32, torch.int64) or not in_range:
        raise InputError(f"alloc must hold integer states in [0, {n_states})")
    alloc = alloc.long()
    counts = torch.bincount(alloc, minlength=n_states)
    order = torch.argsort(alloc, stable=True)
    start = torch.cumsum(counts, 0) - counts
    slot = torch.arange(alloc.numel(), device=alloc.device) - start[alloc[order]]
    width = max(int(counts.max()) if n_states else 0, 1)
    members = torch.full((n_states, width), -1, dtype=torch.long, device=alloc.device)
    members[alloc[order], slot] = order
    return Columns(members, counts)


_BLOCK_CELLS = 1 << 20
"""Cells (utterances × steps × largest column) whose costs are held at once: 1 Mi, 4 MB a table in float32."""

_KEEP_CELLS = 1 << 24
"""Largest dynamic programme whose values D are all kept for the way back (16 Mi cells, 64 MB
in float32); beyond it they are recomputed a block at a time from checkpoints."""


class _Trellis(NamedTuple):
    """Validated inputs, with what every block of steps needs (internal)."""

    states: torch.Tensor  # (B, M) long; steps beyond a length repeat its last state
    valid: torch.Tensor  # (B, M) bool, t < lengths[b]
    lengths: torch.Tensor  # (B,) long
    speech: torch.Tensor  # (B, M, ds), zero beyond each length
    cols: Columns
    speech_white: torch.Tensor  # (K, ds, ds) whitening W of each state, Σ_S⁻¹ = W Wᵀ
    speech_centre: torch.Tensor  # (K, ds) column means of b
    speech_keys: torch.Tensor  # (K, P, ds) each column's b whitened under its own state
    train_app: torch.Tensor  # (N, dc)
    app_white: torch.Tensor  # (K, dc, dc) the same for Σ_A⁻¹
    app_centre: torch.Tensor  # (K, dc) column means of c
    app_keys: torch.Tensor  # (K, P, dc) each column whitened under its own state
    steps: int  # steps per block

    def blocks(self) -> list[tuple[int, int]]:
        """The blocks of steps ``[t0, t1)`` covering 0 … M."""
        m = self.states.shape[1]
        return [(t0, min(t0 + self.steps, m)) for t0 in range(0, m, self.steps)]

    def cells(self, t0: int, t1: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Steps ``[t0, t1)``: training frame of every cell (B, S, P), -1 at padding, and the real cells."""
        cells = self.cols.members[self.states[:, t0:t1]]
        return cells, (cells >= 0) & self.valid[:, t0:t1, None]

    def speech_cost(self, t0: int, t1: int) -> torch.Tensor:
        """d_S(t, j) of steps ``[t0, t1)``: (B, S, P), +inf at padding cells (finite beyond a length)."""
        states = self.states[:, t0:t1]
        cost = _column_distances(self.speech[:, t0:t1], states, self.speech_centre, self.speech_keys, self.speech_white)
        return cost.masked_fill_(self.cols.members[states] < 0, float("inf"))


def trellis_paper(
    states: torch.Tensor,
    lengths: torch.Tensor,
    speech: torch.Tensor,
    allocation: Allocation,
    return_costs: bool = False,
) -> TrellisResult:
    """The trellis exactly as printed (eq. 4 and 5): each column's argmin of its own cost.

    Args:
        states: (B, M) long, the Viterbi states of the new speech; anything (e.g. -1) beyond
            each length.
        lengths: (B,) long, frames per utterance, 1 ≤ lengths ≤ M.
        speech: (B, M, ds) the input speech parameters b_S.
        allocation: the training frames b_n (N, ds) and c_n (N, dc), their λA states and the
            states' whitenings (:meth:`facetorch.speech.dual_hmm.DualHMM.allocation`, or
            :meth:`~facetorch.speech.dual_hmm.Allocation.from_covariances`).
        return_costs: also return the (B, M, P) tables ``costs`` (E of eq. 4 and 5) and ``mask``.

    Returns:
        :class:`TrellisResult`.

    Raises:
        InputError: wrong shapes, non-finite values, a state outside [0, K), or a state with no
            allocated training frame.

    The sum over the previous column depends on no choice: with that column's size r, mean μ
    and scatter S it is ``tr(Σ_A⁻¹(Q_t) S) + r (c_j − μ)ᵀ Σ_A⁻¹(Q_t) (c_j − μ)``, evaluated once
    per distinct pair (Q_{t−1}, Q_t): the trace from the states' scatters and precisions, the
    quadratic as ``|z_j + δ|²`` from column Q_t's whitened keys z_j and the whitened shift of
    the means δ = (μ_{Q_t} − μ) W, so a pair costs (column size × dc), not × dc².
    """
    tr = _prepare(states, lengths, speech, allocation)
    pairs, pair_of = _pairs(tr.states, len(tr.cols.counts))
    k_prev, k_cur = pairs.unbind(-1)
    present = (tr.cols.members >= 0)[..., None]
    centred = (tr.train_app[tr.cols.members.clamp_min(0)] - tr.app_centre[:, None]) * present  # (K, P, dc)
    scatter = centred.transpose(1, 2) @ centred  # (K, dc, dc)
    precision = tr.app_white @ tr.app_white.transpose(1, 2)  # Σ_A⁻¹ = W Wᵀ
    trace = (precision[k_cur] * scatter[k_prev]).sum((1, 2))  # (U,) tr(A S)
    shift = ((tr.app_centre[k_cur] - tr.app_centre[k_prev])[:, None] @ tr.app_white[k_cur])[:, 0]  # (U, dc) δ
    quad = torch.empty(len(pairs), tr.app_keys.shape[1], dtype=trace.dtype, device=trace.device)
    for state in torch.unique(k_cur).tolist():
        rows = torch.nonzero(k_cur == state).flatten()
        keys, d = tr.app_keys[state], shift[rows]  # (P, dc), (u, dc)
        quad[rows] = (keys.pow(2).sum(-1) + 2 * d @ keys.T + d.pow(2).sum(-1, keepdim=True)).clamp_min(0)
    spread = trace[:, None] + tr.cols.counts[k_prev][:, None] * quad  # (U, P)
    parts = []
    for t0, t1 in tr.blocks():
        factor = spread[pair_of[:, t0:t1]]  # (B, S, P)
        if t0 == 0:
            factor[:, 0] = 1.0  # eq. 4: the first column has speech only
        costs = tr.speech_cost(t0, t1) * factor
        parts.append(_pick(tr, t0, t1, costs, costs.argmin(-1), return_costs))
    return _join(parts)


def trellis_dp(
    states: torch.Tensor,
    lengths: torch.Tensor,
    speech: torch.Tensor,
    allocation: Allocation,
    weight: float = 1.0,
    return_costs: bool = False,
    beam: int | None = None,
) -> TrellisResult:
    """The min-sum path through the same columns: speech cost + ``weight`` × appearance jump.

    Minimises ``Σ_t d_S(t, j_t) + weight · Σ_{t≥2} d_A(t; j_{t−1}, j_t)`` over one cell per column
    (see the module docstring), batched over utterances, in blocks of steps.

    Args:
        states, lengths, speech, allocation: as in :func:`trellis_paper`.
        weight: weight of the appearance distance to the predecessor (≥ 0; 0 gives the
            per-column nearest speech).
        return_costs: also return the (B, M, P) tables ``costs`` and ``mask``;
            ``costs[b, t, j]`` is cell j's cost given the chosen predecessor ``index[b, t − 1]``.
        beam: None (exact) or the number of cells per step the path may use: the ``beam``
            cells of column t nearest to the input in speech (smallest d_S(t, ·)). The result
            is then the exact optimum over the paths that stay within these cells (the
            per-step nearest-speech path is one of them, so the total lies between the exact
            optimum and that path's), at a cost linear in the column size. A beam at least the
            largest column is the exact programme.

    Returns:
        :class:`TrellisResult`; ``cost.sum(1)`` is each utterance's optimal total.

    ``D_t(j) = d_S(t, j) + min_i [D_{t−1}(i) + w d_A(t; i, j)]``; with whitened vectors
    ``z = (c − μ_{Q_t}) W`` (``Σ_A⁻¹ = W Wᵀ``) the inner minimum is one batched matrix product of
    ``[z_j, 1]`` with ``[−2w z_i, D_{t−1}(i) + w |z_i|²]`` and a row minimum. The forward pass keeps
    only D (beyond ``_KEEP_CELLS``, only each block's last step, recomputing a block on the way
    back); back-pointers are recovered on the path. A cell's cost in the table is its cost given
    the chosen predecessor, so the chosen cells' costs sum to the optimum.

    Example:
        >>> eye = torch.eye(1)[None].repeat(2, 1, 1)
        >>> train = torch.tensor([[0.0], [0.1], [5.0], [4.0]])   # frames 0, 1 in state 0; 2, 3 in 1
        >>> frames = Allocation.from_covariances(train, train, torch.tensor([0, 0, 1, 1]), eye, eye)
        >>> states, speech = torch.tensor([[0, 1, 0]]), torch.zeros(1, 3, 1)
        >>> trellis_dp(states, torch.tensor([3]), speech, frames).index
        tensor([[1, 3, 1]])
        >>> trellis_paper(states, torch.tensor([3]), speech, frames).index
        tensor([[0, 3, 0]])
    """
    if not weight >= 0:
        raise InputError(f"weight must be ≥ 0, got {weight}")
    if beam is not None and not (isinstance(beam, int) and beam >= 1):
        raise InputError(f"beam must be a positive number of cells (or None), got {beam!r}")
    tr = _prepare(states, lengths, speech, allocation)
    b, m = tr.states.shape
    p = tr.cols.members.shape[1]
    if beam is not None and beam < p:
        return _chosen_costs(tr, _beam_path(tr, weight, beam), weight, return_costs)
    dtype, device = tr.speech.dtype, tr.states.device
    pairs, pair_of = _pairs(tr.states, len(tr.cols.counts))
    k_prev, k_cur = pairs.unbind(-1)
    # whitened under Σ_A⁻¹(Q_t) and centred on Q_t's column: z_cur for column Q_t (per state),
    # z_prev for column Q_{t−1} (per pair); zero at padding
    z_cur = tr.app_keys
    z_prev = _whiten(tr.train_app, tr.cols.members[k_prev], tr.app_centre[k_cur], tr.app_white[k_cur])
    left = torch.cat([z_cur, torch.ones(*z_cur.shape[:2], 1, dtype=dtype, device=device)], -1)  # [z_j, 1]
    right = torch.cat([-2 * weight * z_prev, weight * z_prev.pow(2).sum(-1, keepdim=True)], -1)
    cur_norm = weight * z_cur.pow(2).sum(-1)  # (K, P)
    pairwise = torch.empty(b, p, p, dtype=dtype, device=device)  # reused: no large allocation per step

    def forward(before: torch.Tensor | None, t0: int, t1: int) -> torch.Tensor:
        """D_t of steps [t0, t1) (B, S, P) from D_{t0−1} (``before``; None at t0 = 0).

        D_t(j) = d_S(t, j) + min_i D_{t−1}(i) + w d_A(t; i, j), kept relative to its column minimum
        (argmins unchanged, float32 stays accurate over long utterances). Steps beyond a length
        run on with finite garbage and are ignored.
        """
        reach = torch.empty(b, t1 - t0, p, dtype=dtype, device=device)
        own = tr.speech_cost(t0, t1)
        if t0 == 0:
            reach[:, 0] = own[:, 0] - own[:, 0].amin(-1, keepdim=True)
        own += cur_norm[tr.states[:, t0:t1]]  # d_S(t, j) + w |z_j|²
        for t in range(max(t0, 1), t1):
            rhs = right.index_select(0, pair_of[:, t])
            rhs[..., -1] += reach[:, t - 1 - t0] if t > t0 else before  # D_{t−1}(i) + w |z_i|², +inf at padding
            torch.bmm(left.index_select(0, tr.states[:, t]), rhs.transpose(1, 2), out=pairwise)
            total = own[:, t - t0] + pairwise.amin(-1)
            reach[:, t - t0] = total - total.amin(-1, keepdim=True)
        return reach

    # forward, keeping D of each block's last step (the checkpoint the next block starts from),
    # and all of D if it is small enough
    blocks = tr.blocks()
    starts: list[torch.Tensor | None] = [None]
    kept: list[torch.Tensor | None] = []
    for t0, t1 in blocks:
        reach = forward(starts[-1], t0, t1)
        starts.append(reach[:, -1])
        kept.append(reach if b * m * p <= _KEEP_CELLS else None)

    # backward, block by block from the last (whose D is still there): each utterance's best last
    # cell, then each predecessor by its back-pointer, found on the path
    ends = set((tr.lengths - 1).tolist())
    index = torch.empty(b, m, dtype=torch.long, device=device)
    j = torch.zeros(b, dtype=torch.long, device=device)
    for block in range(len(blocks) - 1, -1, -1):
        t0, t1 = blocks[block]
        if block < len(blocks) - 1:
            reach = kept[block] if kept[block] is not None else forward(starts[block], t0, t1)
        for t in range(t1 - 1, t0 - 1, -1):
            if t in ends:
                j = torch.where(tr.lengths - 1 == t, reach[:, t - t0].argmin(-1), j)
            index[:, t] = j
            if t > 0:
                jump = (z_prev[pair_of[:, t]] - z_cur[tr.states[:, t], j][:, None]).pow(2).sum(-1)
                j = ((reach[:, t - 1 - t0] if t > t0 else starts[block]) + weight * jump).argmin(-1)
    del reach, kept
    return _chosen_costs(tr, index, weight, return_costs)


def _chosen_costs(tr: _Trellis, index: torch.Tensor, weight: float, return_costs: bool) -> TrellisResult:
    """The result of a dp path (B, M) of column positions: each cell's cost given the chosen
    predecessor, ``d_S(t, j) + w d_A(t; j*_{t−1}, j)``, and the confidences over whole columns."""
    chosen = tr.train_app[tr.cols.members[tr.states, index].clamp_min(0)]  # (B, M, dc)
    before = torch.cat([chosen[:, :1], chosen[:, :-1]], 1)
    parts = []
    for t0, t1 in tr.blocks():
        jump = _column_distances(before[:, t0:t1], tr.states[:, t0:t1], tr.app_centre, tr.app_keys, tr.app_white)
        if t0 == 0:
            jump[:, 0] = 0.0
        parts.append(_pick(tr, t0, t1, tr.speech_cost(t0, t1) + weight * jump, index[:, t0:t1], return_costs))
    return _join(parts)


def _beam_path(tr: _Trellis, weight: float, beam: int) -> torch.Tensor:
    """The min-sum path over the ``beam`` cells of each step nearest in speech: (B, M) column positions.

    Per step the candidates are the ``beam`` smallest d_S(t, ·) of column Q_t (padding has
    +inf and is taken only by a column smaller than the beam, never chosen); the Viterbi
    recursion runs over candidates, whitened under Σ_A⁻¹(Q_t) as in the exact programme, and
    keeps the candidates and back-pointers (B, M, beam) for the way back.
    """
    b, m = tr.states.shape
    pairs, pair_of = _pairs(tr.states, len(tr.cols.counts))
    k_prev, k_cur = pairs.unbind(-1)
    z_prev = _whiten(tr.train_app, tr.cols.members[k_prev], tr.app_centre[k_cur], tr.app_white[k_cur])  # (U, P, dc)
    rows = torch.arange(b, device=tr.states.device)[:, None]
    cand = torch.empty(b, m, beam, dtype=torch.long, device=tr.states.device)
    back = torch.zeros(b, m, beam, dtype=torch.long, device=tr.states.device)
    ends = {}
    ends_at = set((tr.lengths - 1).tolist())
    reach = None
    for t0, t1 in tr.blocks():
        own, cand[:, t0:t1] = tr.speech_cost(t0, t1).topk(beam, -1, largest=False)  # (B, S, beam)
        for t in range(t0, t1):
            if t == 0:
                total = own[:, 0]
            else:
                z_j = tr.app_keys[tr.states[:, t][:, None], cand[:, t]]  # (B, beam, dc)
                z_i = z_prev[pair_of[:, t][:, None], cand[:, t - 1]]
                jump = z_j.pow(2).sum(-1)[:, :, None] + z_i.pow(2).sum(-1)[:, None] - 2 * z_j @ z_i.transpose(1, 2)
                best, back[:, t] = (reach[:, None] + weight * jump.clamp_min(0)).min(-1)
                total = own[:, t - t0] + best
            reach = total - total.amin(-1, keepdim=True)
            if t in ends_at:
                ends[t] = reach
    index = torch.empty(b, m, dtype=torch.long, device=tr.states.device)
    j = torch.zeros(b, dtype=torch.long, device=tr.states.device)
    for t in range(m - 1, -1, -1):
        if t in ends:
            j = torch.where(tr.lengths - 1 == t, ends[t].argmin(-1), j)
        index[:, t] = cand[rows[:, 0], t, j]
        j = back[rows[:, 0], t, j]
    return index


def trellis(
    decoded: Decoded,
    dual: DualHMM,
    speech: torch.Tensor,
    method: Literal["paper", "dp"] = "paper",
    weight: float = 1.0,
    return_costs: bool = False,
    beam: int | None = None,
) -> TrellisResult:
    """The trellis of a dual HMM's decoded speech: :func:`trellis_paper` or :func:`trellis_dp`.

    Args:
        decoded: :meth:`DualHMM.viterbi` of ``speech`` (states (B, M), -1 beyond each length).
        dual: the dual HMM, which hands over its :meth:`~DualHMM.allocation`.
        speech: (B, M, ds) the speech parameters b_S that were decoded.
        method: ``"paper"`` (eq. 4–5 as printed) or ``"dp"`` (the min-sum path).
        weight: ``"dp"`` only: the appearance weight relative to the speech distance, both
            divided by their typical within-state size (:attr:`DualHMM.spread`), so 1 weighs a
            typical jump between mouths like a typical speech mismatch.
        return_costs: also return the (B, M, P) cost tables.
        beam: ``"dp"`` only: None (exact) or the cells per step the path may use (:func:`trellis_dp`).
    """
    if not weight >= 0:
        raise InputError(f"weight must be ≥ 0, got {weight}")
    allocation = dual.allocation()
    lengths = (decoded.states >= 0).sum(1)
    if method == "paper":
        return trellis_paper(decoded.states, lengths, speech, allocation, return_costs=return_costs)
    if method == "dp":
        speech_spread, app_spread = allocation.spread.tolist()
        relative = weight * speech_spread / app_spread
        return trellis_dp(
            decoded.states, lengths, speech, allocation, weight=relative, return_costs=return_costs, beam=beam
        )
    raise InputError(f"trellis method must be 'paper' or 'dp', got {method!r}")


def _time_mask(lengths: torch.Tensor, m: int) -> torch.Tensor:
    lengths = torch.as_tensor(lengths)
    return torch.arange(m, device=lengths.device) < lengths[:, None]


def _prepare(
    states: torch.Tensor,
    lengths: torch.Tensor,
    speech: torch.Tensor,
    allocation: Allocation,
) -> _Trellis:
    """Validate, build the columns and whiten them under their states."""
    check_shape(states, ["B", "M"], "states")
    b, m = states.shape
    check_shape(speech, [str(b), str(m), "ds"], "speech")
    ds = speech.shape[-1]
    train_speech, train_app, alloc, speech_white, app_white, _ = allocation
    check_shape(train_speech, ["N", str(ds)], "allocation.speech")
    n = train_speech.shape[0]
    check_shape(train_app, [str(n), "dc"], "allocation.appearance")
    dc = train_app.shape[-1]
    check_shape(alloc, [str(n)], "allocation.alloc")
    check_shape(speech_white, ["K", str(ds), str(ds)], "allocation.speech_whitening")
    k = speech_white.shape[0]
    check_shape(app_white, [str(k), str(dc), str(dc)], "allocation.app_whitening")
    if not speech.is_floating_point():
        raise InputError(f"speech must be floating point, got {speech.dtype}")
    dtype = speech.dtype
    train_speech, train_app = train_speech.to(dtype), train_app.to(dtype)
    speech_white, app_white = speech_white.to(dtype), app_white.to(dtype)
    lengths = torch.as_tensor(lengths, dtype=torch.long, device=states.device)
    check_shape(lengths, [str(b)], "lengths")
    if b == 0 or bool(((lengths < 1) | (lengths > m)).any()):
        raise InputError(f"lengths must lie in [1, {m}], got {lengths.tolist()}")
    valid = _time_mask(lengths, m)
    speech = torch.where(valid[..., None], speech, 0.0)  # whatever pads the input is not used
    for x, name in (
        (speech, "speech"),
        (train_speech, "allocation.speech"),
        (train_app, "allocation.appearance"),
        (speech_white, "allocation.speech_whitening"),
        (app_white, "allocation.app_whitening"),
    ):
        check_finite(x, name)
    states = states.long()
    used = states[valid]
    if bool(((used < 0) | (used >= k)).any()):
        raise InputError(f"states must lie in [0, {k}) within each length")
    cols = columns(alloc, k)
    empty = torch.unique(used[cols.counts[used] == 0]).tolist()
    if empty:
        raise InputError(f"states {empty} have no allocated training frame (empty trellis column); remap them first")
    last = states.gather(1, (lengths - 1)[:, None])
    states = torch.where(valid, states, last)  # steps beyond a length repeat its last state

    # the whitened speech and appearance columns (d_S and d_A are made from them block by block)
    speech_centre, speech_keys = _column_keys(train_speech, cols.members, speech_white)
    app_centre, app_keys = _column_keys(train_app, cols.members, app_white)
    steps = max(1, _BLOCK_CELLS // (b * cols.members.shape[1]))
    return _Trellis(
        states,
        valid,
        lengths,
        speech,
        cols,
        speech_white,
        speech_centre,
        speech_keys,
        train_app,
        app_white,
        app_centre,
        app_keys,
        steps,
    )


def _pairs(states: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Distinct (Q_{t−1}, Q_t) pairs (U, 2) and the pair of every step (B, M); step 0 pairs with itself."""
    prev = torch.cat([states[:, :1], states[:, :-1]], 1)
    codes, pair_of = torch.unique(prev * k + states, return_inverse=True)
    return torch.stack([codes // k, codes % k], -1), pair_of


def _whiten(values: torch.Tensor, members: torch.Tensor, centre: torch.Tensor, white: torch.Tensor) -> torch.Tensor:
    """Columns ``members`` (n, P) of ``values`` (N, d) as ``(v − centre) W``: (n, P, d), zero at padding.

    ``centre`` (n, d) and ``white`` (n, d, d) are per column; with ``Σ⁻¹ = W Wᵀ`` Mahalanobis
    distances become Euclidean ones between whitened vectors.
    """
    return ((values[members.clamp_min(0)] - centre[:, None]) @ white) * (members >= 0)[..., None]


def _column_keys(values: torch.Tensor, members: torch.Tensor, white: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per state: the column mean (K, d) and the column whitened under its own state (K, P, d)."""
    present = (members >= 0)[..., None]
    centre = (values[members.clamp_min(0)] * present).sum(1) / present.sum(1).clamp_min(1)
    return centre, _whiten(values, members, centre, white)


def _column_distances(
    query: torch.Tensor, states: torch.Tensor, centre: torch.Tensor, keys: torch.Tensor, white: torch.Tensor
) -> torch.Tensor:
    """``(q_t − v_j)ᵀ Σ⁻¹(Q_t) (q_t − v_j)`` for every cell j of column Q_t: (B, M, P).

    ``query`` (B, M, d), ``states`` (B, M); ``centre``, ``keys``, ``white`` as in :func:`_column_keys`.
    One matrix product per state (a loop over states, not frames); padding cells hold garbage.
    """
    b, m, d = query.shape
    out = torch.empty(b * m, keys.shape[1], dtype=query.dtype, device=query.device)
    flat_states, flat_query = states.reshape(-1), query.reshape(-1, d)
    key_norm = keys.pow(2).sum(-1)
    for state in torch.unique(flat_states).tolist():
        rows = torch.nonzero(flat_states == state).flatten()
        q = (flat_query[rows] - centre[state]) @ white[state]
        out[rows] = (q.pow(2).sum(-1, keepdim=True) + key_norm[state] - 2 * q @ keys[state].T).clamp_min(0)
    return out.view(b, m, -1)


def _pick(
    tr: _Trellis, t0: int, t1: int, costs: torch.Tensor, index: torch.Tensor, return_costs: bool
) -> TrellisResult:
    """Steps ``[t0, t1)``: the chosen cells' training frames, costs and confidences from the block's costs."""
    cells, mask = tr.cells(t0, t1)
    valid = tr.valid[:, t0:t1]
    costs = costs.masked_fill(~mask, float("inf"))
    pick = index[..., None]
    frames = cells.gather(2, pick)[..., 0].masked_fill(~valid, -1)
    cost = costs.gather(2, pick)[..., 0].masked_fill(~valid, 0.0)
    confidence = column_confidence(costs, mask).gather(2, pick)[..., 0]
    return TrellisResult(frames, cost, confidence, *((costs, mask) if return_costs else ()))


def _join(parts: list[TrellisResult]) -> TrellisResult:
    """The blocks' results side by side in time."""
    return TrellisResult(*(None if field[0] is None else torch.cat(field, 1) for field in zip(*parts, strict=True)))
