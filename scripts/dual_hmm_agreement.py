"""Dual-HMM state agreement on the synthetic speaker (issue 4): how often λS, decoding speech,
lands in the λA state the mouth of that frame is allocated to.

Trains the talking head on 60 s of the synthetic speaker (seed 1, 64 px; corpora cached as in
lipsync_table.py) with TalkingHead.fit's defaults (or ``--states``), then reports, for the
default and, in a table, for other numbers of states and for λS observing the deltas of b_S
(``speech_deltas``; the hierarchy, speech model, lag and training pairs are shared):

* ``train``: the training speech of every run decoded through λS = the frame's allocated state;
* ``±2``: the same, allowing the allocated state of any frame within ±2 frames (40 ms);
* ``mouth``: λA's own Viterbi path on the training mouth = the allocated state;
* ``held-out``: 20 s of other speech by the same speaker (seed 2): λS's Viterbi states of its
  speech (aligned by the lag) = the λA state nearest (Mahalanobis) to its own mouth, encoded
  by the trained mouth model. The training figure of a λS that observes many dimensions can
  be high because each state's Gaussian fits its own ~200 training frames; this one cannot.

Beside the table, the ``articulation bound``: the training figure of a dual HMM whose λA is
fitted, instead of on c, on the part of c that the synthetic speaker's true articulatory
controls explain (c regressed on a cubic polynomial of opening, width, rounding and jaw,
interpolated to 50 Hz like c): what the speech could reach if the mouth parameters held
nothing but articulation. Mouth components that follow something else (the sub-pixel head
pose, say) lower the real figure below it. And the ``phone bound``: λS's Gaussians replaced
by the exact phone (of the synthetic speaker's 14) of each paired speech frame, P(phone |
state) γ-weighted as λS's moments are: what speech that named every frame's phone would
reach. Both are training-frame figures of the default number of states.

The LAST printed line is one JSON object.

    .venv/bin/python scripts/dual_hmm_agreement.py [--seconds 60] [--test-seconds 20] [--size 64] [--states 16]
"""

from __future__ import annotations

import argparse
import json

import torch
from _corpora import synthetic_corpus

from facetorch.core.gaussian import cholesky, mahalanobis
from facetorch.core.rates import SPEECH_RATE, resample_frames
from facetorch.io.corpus import Corpus
from facetorch.model import TalkingHead
from facetorch.speech.dual_hmm import DualHMM
from facetorch.speech.hmm import forward_backward, viterbi
from facetorch.synthetic import CONTROLS, PHONE_NAMES

ALTERNATIVES = ((4, 0), (8, 0), (8, 2), (16, 1), (16, 2), (32, 0), (32, 2))
"""(states, speech_deltas) fitted beside the default."""


def agreement(head: TalkingHead, dual: DualHMM, test: Corpus) -> dict[str, float]:
    """The four figures of the module docstring for one dual HMM trained on ``head``'s pairs."""
    runs = head.run_lengths.tolist()
    alloc = dual.alloc
    speech = torch.cat([dual.viterbi(r[None]).states[0] for r in dual.train_speech.split(runs)])
    mouth = torch.cat([dual.appearance.viterbi(r[None])[0][0] for r in dual.train_app.split(runs)])
    near = torch.zeros_like(alloc, dtype=torch.bool)
    for run in torch.arange(alloc.numel()).split(runs):
        for shift in range(-2, 3):
            near[run] |= speech[run] == alloc[run[(torch.arange(run.numel()) + shift).clamp(0, run.numel() - 1)]]
    # held out: the test mouth encoded by the trained model, at 50 Hz, beside its speech at t + lag
    c = head.observed_mouth.encode(test.frames, test.landmarks.float())[0][:, : dual.train_app.shape[1]]
    b = head.aligned(head.speech_parameters(test.audio))[0]
    n = min(resample_frames(c, test.fps, SPEECH_RATE).shape[0], b.shape[0] - head.lag)
    c50 = resample_frames(c, test.fps, SPEECH_RATE, n_out=n).to(dual.train_app.dtype)
    test_alloc = mahalanobis(c50, dual.appearance.means, cholesky(dual.appearance.covars)).argmin(1)
    test_speech = dual.viterbi(b[None, :n]).states[0]
    return {
        "train": float((speech == alloc).double().mean()),
        "within_2": float(near.double().mean()),
        "mouth": float((mouth == alloc).double().mean()),
        "held_out": float((test_speech == test_alloc).double().mean()),
    }


def _one_run(head: TalkingHead, train: Corpus) -> None:
    if head.run_lengths.numel() != 1 or head.hierarchy.training_frames.numel() != train.n_frames:
        raise SystemExit("the bounds need every training frame usable (one run of 50 Hz frames 0 … n − 1)")


def articulation_bound(head: TalkingHead, train: Corpus) -> tuple[float, float]:
    """The articulation bound of the module docstring, and the R² of c from the controls (pooled)."""
    _one_run(head, train)
    controls = torch.tensor([train.meta["synthetic"]["controls"][name] for name in CONTROLS], dtype=torch.float64).T
    n = head.dual.alloc.numel()  # the paired mouths are 50 Hz frames 0 … n − 1 (speech at + lag)
    u = resample_frames(controls, train.fps, SPEECH_RATE, n_out=n)
    terms = [torch.ones(n, 1, dtype=u.dtype), u]
    terms += [
        (u[:, :, None] * u[:, None]).flatten(1),
        (u[:, :, None, None] * u[:, None, :, None] * u[:, None, None]).flatten(1),
    ]
    x = torch.cat(terms, 1)
    c = head.dual.train_app.double()
    explained = x @ torch.linalg.lstsq(x, c).solution
    r2 = 1 - float((c - explained).square().sum() / (c - c.mean(0)).square().sum())
    dual = DualHMM.fit(
        [explained.to(head.dual.train_app.dtype)],
        [head.dual.train_speech],
        n_states=head.n_states,
        seed=0,
        speech_deltas=head.dual.speech_deltas,
    )
    return float((dual.viterbi(dual.train_speech[None]).states[0] == dual.alloc).double().mean()), r2


def phone_bound(head: TalkingHead, train: Corpus) -> float:
    """The phone bound of the module docstring."""
    _one_run(head, train)
    lam, n = head.dual.appearance, head.dual.alloc.numel()
    segments = train.meta["synthetic"]["phones"]  # [[start_s, end_s, name], ...] in order
    ends = torch.tensor([end for _, end, _ in segments], dtype=torch.float64)
    names = torch.tensor([PHONE_NAMES.index(name) for _, _, name in segments])
    speech_time = (torch.arange(n) + head.lag).double() / SPEECH_RATE  # mouth t is paired with speech t + lag
    phone = names[torch.searchsorted(ends, speech_time, right=True).clamp(max=len(names) - 1)]
    gamma = forward_backward(lam.log_pi, lam.log_T, lam.log_emission(head.dual.train_app)[None]).log_gamma[0].exp()
    counts = torch.zeros(len(PHONE_NAMES), lam.n_states, dtype=gamma.dtype).index_add_(0, phone, gamma) + 1e-3
    log_b = (counts / counts.sum(0)).log()[phone]  # (n, K) log P(phone_t | state)
    path, _ = viterbi(lam.log_pi, lam.log_T, log_b[None].to(lam.log_T.dtype))
    return float((path[0] == head.dual.alloc).double().mean())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--test-seconds", type=float, default=20.0)
    p.add_argument("--size", type=int, default=64)
    p.add_argument("--states", type=int, default=None, help="dual-HMM states (default: TalkingHead.fit's)")
    args = p.parse_args()
    options = {} if args.states is None else {"states": args.states}
    train = synthetic_corpus(args.seconds, args.size, 0, 1)
    head = TalkingHead.fit(train, seed=0, **options)
    test = synthetic_corpus(args.test_seconds, args.size, 0, 2)
    default_deltas = head.dual.speech_deltas
    rows = {(head.n_states, default_deltas): agreement(head, head.dual, test)}
    # the alternatives share the default's hierarchy, speech model and (already lag-paired) runs
    app_runs = list(torch.cat([head.train_c, head.train_hue, head.train_sat], 1).split(head.run_lengths.tolist()))
    speech_runs = list(head.dual.train_speech.split(head.run_lengths.tolist()))
    seen_runs = list(head.dual.train_app.split(head.run_lengths.tolist()))
    for states, deltas in ALTERNATIVES:
        if (states, deltas) not in rows:
            other = TalkingHead.from_pairs(
                head.hierarchy,
                head.speech,
                app_runs,
                speech_runs,
                head.background,
                head.fps,
                states=states,
                seed=0,
                lag=0,
                speech_deltas=deltas,
                observed=head.observed,
                observed_runs=seen_runs,
            )
            rows[(states, deltas)] = agreement(head, other.dual, test)
    n = head.dual.alloc.numel()
    default = rows[(head.n_states, default_deltas)]
    bound, r2 = articulation_bound(head, train)
    phones = phone_bound(head, train)
    print(
        f"{n} training frames at 50 Hz ({args.seconds:g} s, seed 1), held out {args.test_seconds:g} s (seed 2), "
        f"{args.size} px, audio-visual lag {head.lag} frames"
    )
    print(
        f"default ({head.n_states} states, speech_deltas={default_deltas}): lambda_S Viterbi of the training speech "
        f"= allocated state on {default['train']:.3f} of frames (lambda_A on the mouth: {default['mouth']:.3f}); "
        f"held-out speech {default['held_out']:.3f}"
    )
    print(
        f"articulation bound (lambda_A on the part of c the true controls explain, R2 {r2:.3f} of c): {bound:.3f}; "
        f"phone bound (lambda_S observing each frame's exact phone): {phones:.3f}"
    )
    print(f"\n{'states':>6} {'deltas':>6} {'train':>7} {'±2':>7} {'mouth':>7} {'held-out':>9}")
    for (states, deltas), r in sorted(rows.items()):
        mark = "  <- default" if (states, deltas) == (head.n_states, default_deltas) else ""
        print(
            f"{states:>6} {deltas:>6} {r['train']:>7.3f} {r['within_2']:>7.3f} {r['mouth']:>7.3f} "
            f"{r['held_out']:>9.3f}{mark}"
        )
    print(
        json.dumps(
            {
                "table": "dual_hmm_agreement",
                "frames": n,
                "states": head.n_states,
                "speech_deltas": default_deltas,
                "speech_agreement": round(default["train"], 4),
                "mouth_agreement": round(default["mouth"], 4),
                "held_out_agreement": round(default["held_out"], 4),
                "articulation_bound": round(bound, 4),
                "articulation_r2": round(r2, 4),
                "phone_bound": round(phones, 4),
                "rows": [
                    {"states": s, "speech_deltas": d, **{k: round(v, 4) for k, v in r.items()}}
                    for (s, d), r in sorted(rows.items())
                ],
            }
        )
    )


if __name__ == "__main__":
    main()
