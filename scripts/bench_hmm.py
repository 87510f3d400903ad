"""Benchmark facetorch.speech.hmm against hmmlearn's GaussianHMM (full covariances, K = 32, D = 10).

Three jobs, on data sampled from a random sticky 32-state model:
  * decode one 100 000-frame sequence (Viterbi, emissions included);
  * decode 64 sequences of 1000 frames, and where that time goes: emissions (ours and
    hmmlearn's), our forward max-plus loop and our backtrack;
  * fit 20 EM iterations on those 64 × 1000 frames from the same initial model
    (our k-means++ initialisation, handed to hmmlearn with init_params=""; tol = 0 so both
    run all 20 iterations; hmmlearn without its covariance prior, ours with a negligible floor,
    so the two runs should follow the same log-likelihood path).

hmmlearn's recursions run on one core, so by default torch and numpy's BLAS do too
(``--threads``; on a busy machine multi-threaded small ops mostly wait for each other). Paths
are compared with hmmlearn's in float64 (and float32 agreement is reported). Timings are the
best of ``--repeat`` runs (hmmlearn's fit: one run), as wall time and as process CPU time (the
fairer figure on an oversubscribed machine), with the load average at the start and the end.
The last line printed is one JSON object with all figures.

    .venv/bin/python scripts/bench_hmm.py [--repeat 3] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import os
import time
import warnings
from itertools import pairwise

import numpy as np
import torch
from hmmlearn.hmm import GaussianHMM as HmmlearnHMM
from threadpoolctl import threadpool_limits

from facetorch.speech import recursions
from facetorch.speech.hmm import GaussianHMM

K, D = 32, 10


def random_model(rng: np.random.Generator) -> dict[str, np.ndarray]:
    trans = rng.dirichlet(np.ones(K), size=K) * 0.2 + np.eye(K) * 0.8
    a = rng.normal(size=(K, D, D)) / np.sqrt(D)
    return {
        "startprob": np.full(K, 1 / K),
        "transmat": trans / trans.sum(1, keepdims=True),
        "means": rng.normal(scale=2.0, size=(K, D)),
        "covars": a @ a.transpose(0, 2, 1) + 0.3 * np.eye(D),
    }


def sample(model: dict[str, np.ndarray], n: int, rng: np.random.Generator) -> np.ndarray:
    cdf = np.cumsum(model["transmat"], 1)
    u = rng.random(n)
    states = np.empty(n, dtype=np.int64)
    s = int(rng.integers(K))
    for t in range(n):
        states[t] = s
        s = min(int(np.searchsorted(cdf[s], u[t])), K - 1)
    chol = np.linalg.cholesky(model["covars"])
    noise = np.einsum("nde,ne->nd", chol[states], rng.normal(size=(n, D)))
    return model["means"][states] + noise


def hmmlearn_model(p: dict[str, np.ndarray], **kw) -> HmmlearnHMM:
    m = HmmlearnHMM(n_components=K, covariance_type="full", init_params="", **kw)
    m.startprob_, m.transmat_, m.means_, m.covars_ = p["startprob"], p["transmat"], p["means"], p["covars"]
    return m


def ours(p: dict[str, np.ndarray], dtype: torch.dtype) -> GaussianHMM:
    def t(a):
        return torch.as_tensor(a, dtype=dtype)

    return GaussianHMM(t(p["startprob"]).log(), t(p["transmat"]).log(), t(p["means"]), t(p["covars"]))


def best(fn, repeat: int) -> tuple[float, float, object]:
    """Best wall and process-CPU seconds of ``repeat`` calls, and the last result."""
    wall, cpu, out = [], [], None
    for _ in range(repeat):
        start, start_cpu = time.perf_counter(), time.process_time()
        out = fn()
        wall.append(time.perf_counter() - start)
        cpu.append(time.process_time() - start_cpu)
    return min(wall), min(cpu), out


def decode_figures(
    job: str, reference, m32: GaussianHMM, m64: GaussianHMM, x32: torch.Tensor, x64: torch.Tensor, repeat: int
) -> dict:
    """hmmlearn's Viterbi (``reference()`` → (log-prob, path)) against ours in float32 and float64 on
    the same frames: times, speed-ups, and whether the paths are hmmlearn's."""
    t_ref, c_ref, (lp_ref, path_ref) = best(reference, repeat)
    t_ours, c_ours, (path32, _) = best(lambda: m32.viterbi(x32), repeat)
    t_ours64, _, (path64, lp64) = best(lambda: m64.viterbi(x64), repeat)
    return {
        f"{job}_hmmlearn_s": t_ref,
        f"{job}_ours_s": t_ours,
        f"{job}_ours_f64_s": t_ours64,
        f"{job}_speedup": t_ref / t_ours,
        f"{job}_cpu_speedup": c_ref / c_ours,
        f"{job}_paths_identical_f64": bool((path64.reshape(-1).numpy() == path_ref).all()),
        f"{job}_log_prob_diff_f64": float(lp64.sum()) - lp_ref,
        f"{job}_agreement_f32": float((path32.reshape(-1).numpy() == path_ref).mean()),
    }


def report(fig: dict[str, object], job: str) -> None:
    print(
        f"{job:>6}: hmmlearn {fig[job + '_hmmlearn_s']:.3f} s, ours {fig[job + '_ours_s']:.3f} s, "
        f"speed-up {fig[job + '_speedup']:.2f}x wall, {fig[job + '_cpu_speedup']:.2f}x CPU time",
        flush=True,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument(
        "--threads", type=int, default=1, help="threads for torch and numpy's BLAS; 0 keeps the defaults"
    )
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    if args.threads:
        torch.set_num_threads(args.threads)
    with threadpool_limits(limits=args.threads or None):
        run(args.repeat)


def run(repeat: int) -> None:
    rng = np.random.default_rng(0)
    truth = random_model(rng)
    long_x = sample(truth, 100_000, rng)
    batch_x = sample(truth, 64_000, rng)
    lengths = np.full(64, 1000)
    fig: dict[str, object] = {
        "bench": "hmm",
        "K": K,
        "D": D,
        "torch_threads": torch.get_num_threads(),
        "loadavg_start": os.getloadavg(),
    }
    print(f"K = {K}, D = {D}, torch threads {torch.get_num_threads()}, load average {os.getloadavg()}", flush=True)

    ref = hmmlearn_model(truth)
    m32, m64 = ours(truth, torch.float32), ours(truth, torch.float64)
    long32, long64 = torch.as_tensor(long_x, dtype=torch.float32), torch.as_tensor(long_x)
    batch32 = torch.as_tensor(batch_x, dtype=torch.float32).view(64, 1000, D)
    batch64 = torch.as_tensor(batch_x).view(64, 1000, D)

    fig |= decode_figures("single", lambda: ref.decode(long_x, algorithm="viterbi"), m32, m64, long32, long64, repeat)
    report(fig, "single")
    fig |= decode_figures(
        "batch", lambda: ref.decode(batch_x, lengths, algorithm="viterbi"), m32, m64, batch32, batch64, repeat
    )
    report(fig, "batch")

    # where the batch decode's time goes (float32): emissions, the forward max-plus loop, the backtrack
    log_b = m32.log_emission(batch32)
    lb = log_b.transpose(0, 1)
    delta = recursions._viterbi_run(m32.log_pi + lb[0], m32.log_T, lb)
    last = torch.full((64,), 999)
    log_T_t = m32.log_T.T.contiguous()
    fig |= {
        "batch_hmmlearn_emissions_s": best(lambda: ref._compute_log_likelihood(batch_x), repeat)[0],
        "batch_ours_emissions_s": best(lambda: m32.log_emission(batch32), repeat)[0],
        "batch_ours_viterbi_s": best(lambda: recursions.viterbi(m32.log_pi, m32.log_T, log_b), repeat)[0],
        "batch_ours_forward_s": best(lambda: recursions._viterbi_run(m32.log_pi + lb[0], m32.log_T, lb), repeat)[0],
        "batch_ours_backtrack_s": best(lambda: recursions._backtrack(delta, log_T_t, last), repeat)[0],
    }
    print(
        "        where it goes: hmmlearn emissions {batch_hmmlearn_emissions_s:.3f} s; ours emissions "
        "{batch_ours_emissions_s:.3f} s, viterbi {batch_ours_viterbi_s:.3f} s "
        "(forward loop {batch_ours_forward_s:.3f} s, backtrack {batch_ours_backtrack_s:.3f} s)".format(**fig),
        flush=True,
    )

    init = GaussianHMM.fit(batch32, n_states=K, n_iter=0, seed=0, covar_floor=1e-6)
    start = {
        "startprob": init.log_pi.exp().double().numpy(),
        "transmat": init.log_T.exp().double().numpy(),
        "means": init.means.double().numpy(),
        "covars": init.covars.double().numpy(),
    }
    fit_ref = hmmlearn_model(start, n_iter=20, tol=0.0, covars_prior=0.0)
    t_ref, c_ref, _ = best(lambda: fit_ref.fit(batch_x, lengths), 1)
    t_ours, c_ours, fitted = best(
        lambda: GaussianHMM.fit(batch32, n_states=K, n_iter=20, tol=0.0, covar_floor=1e-6), repeat
    )
    history = fitted.monitor.log_likelihood
    fig |= {
        "fit_hmmlearn_s": t_ref,
        "fit_ours_s": t_ours,
        "fit_speedup": t_ref / t_ours,
        "fit_cpu_speedup": c_ref / c_ours,
        "fit_iterations_ours": len(history),
        "fit_final_log_likelihood_ours": history[-1],
        "fit_final_log_likelihood_hmmlearn": float(fit_ref.monitor_.history[-1]),
        "fit_monotone_ours": all(b >= a - 1e-6 * abs(a) for a, b in pairwise(history)),
    }

    report(fig, "fit")
    fig["loadavg_end"] = os.getloadavg()
    print(f"load average at the end {fig['loadavg_end']}")
    print(json.dumps(fig))


if __name__ == "__main__":
    main()
