"""Benchmark the trellis at the size of 3 minutes of speech (M = 9000 frames at 50 Hz).

Model: K = 16 states, N = 9000 training frames (~560 per column), dc = 10 appearance and
ds = 10 speech dimensions, a sticky state sequence (mean run 4 frames). Peer: a plain DP that
forms every step's P × P distances from explicit differences (what one writes first), timed
over the first 100 steps and scaled to M. Timed with 1 and with 2 torch threads (per-step
operations are small: on a busy machine OpenMP's spinning threads can make the 2-thread run
many times slower unless OMP_WAIT_POLICY=PASSIVE, which the JSON records). The last line is JSON.

    .venv/bin/python scripts/bench_trellis.py
    OMP_WAIT_POLICY=PASSIVE .venv/bin/python scripts/bench_trellis.py
"""

from __future__ import annotations

import json
import os
import time
from functools import partial

import torch

from facetorch.animation.trellis import columns, smooth, trellis_dp, trellis_paper
from facetorch.speech.dual_hmm import Allocation

K, N, M, DC, DS = 16, 9000, 9000, 10, 10
PEER_STEPS = 100


def spd(k: int, d: int, gen: torch.Generator) -> torch.Tensor:
    a = torch.randn(k, d, d, generator=gen)
    return a @ a.transpose(1, 2) / d + 0.5 * torch.eye(d)


def problem(seed: int = 0) -> dict:
    gen = torch.Generator().manual_seed(seed)
    alloc = torch.randint(0, K, (N,), generator=gen)
    stay = torch.rand(M, generator=gen) < 0.75
    jumps = torch.randint(0, K, (M,), generator=gen)
    states = torch.empty(M, dtype=torch.long)
    states[0] = jumps[0]
    for t in range(1, M):
        states[t] = states[t - 1] if stay[t] else jumps[t]
    speech_covars, app_covars = spd(K, DS, gen), spd(K, DC, gen)
    train_speech, train_app = torch.randn(N, DS, generator=gen), torch.randn(N, DC, generator=gen)
    return dict(
        states=states[None],
        lengths=torch.tensor([M]),
        speech=torch.randn(1, M, DS, generator=gen),
        allocation=Allocation.from_covariances(train_speech, train_app, alloc, speech_covars, app_covars),
        train_app=train_app,
        alloc=alloc,
        app_icov=torch.linalg.inv(app_covars),
    )


def trellis_args(p: dict) -> dict:
    return {key: p[key] for key in ("states", "lengths", "speech", "allocation")}


def naive_dp_steps(p: dict, steps: int) -> float:
    """Seconds for ``steps`` steps of a DP with explicit (P, P, dc) differences per step."""
    cols = columns(p["alloc"], K)
    q = p["states"][0]
    members = [cols.members[k][: int(cols.counts[k])] for k in range(K)]
    c = p["train_app"]
    total = torch.zeros(len(members[int(q[0])]))
    start = time.perf_counter()
    for t in range(1, steps):
        prev, cur = c[members[int(q[t - 1])]], c[members[int(q[t])]]
        diff = prev[:, None] - cur[None]
        d = torch.einsum("ijd,de,ije->ij", diff, p["app_icov"][int(q[t])], diff)
        best, _ = (total[:, None] + d).min(0)
        total = best
    return time.perf_counter() - start


def timed(fn, repeat: int = 3, warm_up: bool = True):
    """(best wall-clock s, best process-CPU s, last result) of ``repeat`` runs.

    On a busy machine the CPU time of a 1-thread run is the better estimate of its idle speed.
    """
    if warm_up:
        fn()
    wall = cpu = float("inf")
    for _ in range(repeat):
        start, start_cpu = time.perf_counter(), time.process_time()
        result = fn()
        wall = min(wall, time.perf_counter() - start)
        cpu = min(cpu, time.process_time() - start_cpu)
    return wall, cpu, result


def main() -> None:
    p = problem()
    cols = columns(p["alloc"], K)
    figures = {
        "bench": "trellis",
        "frames": M,
        "states": K,
        "train_frames": N,
        "max_column": int(cols.members.shape[1]),
    }
    print(f"M={M} K={K} N={N} P_max={cols.members.shape[1]} dc={DC} ds={DS}")
    for threads in (1, 2):
        torch.set_num_threads(threads)
        paper_s, paper_cpu, _ = timed(lambda: trellis_paper(**trellis_args(p)))  # also warms up the allocator
        dp_s, dp_cpu, result = timed(lambda: trellis_dp(**trellis_args(p)), repeat=1, warm_up=False)
        c = p["train_app"][result.index[0]][None]
        smooth_s, _, _ = timed(partial(smooth, c, result.confidence))
        naive_s = naive_dp_steps(p, PEER_STEPS) * (M / PEER_STEPS)
        print(
            f"{threads} thread(s): paper {paper_s:.3f} s (cpu {paper_cpu:.3f})   dp {dp_s:.3f} s (cpu {dp_cpu:.3f})"
            f"   smooth {smooth_s * 1e3:.1f} ms   naive dp (scaled) {naive_s:.2f} s"
            f"   dp speedup vs naive {naive_s / dp_s:.1f}x   load {os.getloadavg()[0]:.1f}"
        )
        figures.update(
            {
                f"paper_s_{threads}t": round(paper_s, 4),
                f"paper_cpu_s_{threads}t": round(paper_cpu, 4),
                f"dp_s_{threads}t": round(dp_s, 4),
                f"dp_cpu_s_{threads}t": round(dp_cpu, 4),
                f"smooth_ms_{threads}t": round(smooth_s * 1e3, 2),
                f"naive_dp_s_{threads}t": round(naive_s, 3),
                f"speedup_dp_vs_naive_{threads}t": round(naive_s / dp_s, 2),
            }
        )
    figures["load_average"] = round(os.getloadavg()[0], 1)
    figures["omp_wait_policy"] = os.environ.get("OMP_WAIT_POLICY", "default")
    print(json.dumps(figures))


if __name__ == "__main__":
    main()
