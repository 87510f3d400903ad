"""Parent fitting (paper 5.1, 5.2 and gradient fitting) on a small synthetic speaker."""

from __future__ import annotations

import copy
from contextlib import contextmanager
from itertools import pairwise

import numpy as np
import pytest
import scipy.optimize
import torch

from facetorch import parent
from facetorch.animation.region import LeafRegion, fit_noise
from facetorch.appearance.color import hue_saturation, iq_from_hue_saturation
from facetorch.appearance.hierarchy import Hierarchy
from facetorch.appearance.warp import from_reference
from facetorch.errors import InputError
from facetorch.synthetic import make_corpus


@pytest.fixture(scope="module")
def fitted():
    corpus = make_corpus(seconds=3.0, size=80, speaker=0, seed=3)
    model = Hierarchy.fit(corpus, leaves=("mouth", "eyes"))
    codes = model.encode(corpus.frames, corpus.landmarks)
    return model, codes


def _distance(model, a, b):
    return model.root.appearance.combined.mahalanobis(a - b)


@contextmanager
def _float64(model):
    """The shared fixture's model in float64 for a block, back in float32 after it."""
    model.double()
    try:
        yield model
    finally:
        model.float()


# --------------------------------------------------------------------------- approximation


def test_approximation_recovers_the_frames_own_face(fitted):
    model, codes = fitted
    face_c = codes["face"][0]
    fit = parent.approximation(model, *codes["mouth"])
    d_fit = _distance(model, fit.c, face_c).mean()
    d_mean = _distance(model, torch.zeros_like(face_c), face_c).mean()
    d_other = _distance(model, face_c.roll(9, 0), face_c).mean()
    assert d_fit < 0.9 * d_mean and d_fit < 0.7 * d_other
    # the synthesised face holds the given mouth far better than the mean face does
    mouth_c = codes["mouth"][0]
    assert parent.objective(model, fit.c, mouth_c).mean() < 0.2 * parent.objective(model, 0 * fit.c, mouth_c).mean()
    # and its colour in the mouth region (as chroma I, Q) is far closer to the frame's than the mean's
    face = model.root
    pixels = LeafRegion(face, model["mouth"]).paste_pixels

    def chroma(b_hue, b_sat):
        return torch.stack(iq_from_hue_saturation(*face.colour.decode(b_hue, b_sat)), 1)[..., pixels]

    truth = chroma(*codes["face"][1:])
    error = (chroma(fit.b_hue, fit.b_sat) - truth).pow(2).mean()
    assert error < 0.25 * (chroma(0 * fit.b_hue, 0 * fit.b_sat) - truth).pow(2).mean()


def test_paste_warp_matches_from_reference(fitted):
    model, _ = fitted
    face, mouth = model.root, model["mouth"]
    region = LeafRegion(face, mouth)
    texture = torch.rand(2, 1, mouth.frame.n_pixels, dtype=torch.float64)
    mine = region.paste(texture)
    image = mouth.frame.unvectorize(texture)
    dst = face.frame.points.double()[region.positions].expand(2, -1, -1)
    reference, mask = from_reference(image, dst, mouth.frame, face.frame.size)
    flat = face.frame.pixels[region.paste_pixels]
    assert bool(mask.flatten(1)[:, flat].all())
    torch.testing.assert_close(mine[:, 0], reference.flatten(2)[:, 0, flat], atol=1e-6, rtol=0)


def test_approximation_batch_equals_singles_and_float64(fitted):
    model, codes = fitted
    mouth = [x[:4] for x in codes["mouth"]]
    batch = parent.approximation(model, *mouth)
    singles = [parent.approximation(model, *(x[i : i + 1] for x in mouth)) for i in range(4)]
    for k in range(3):
        torch.testing.assert_close(batch[k], torch.cat([s[k] for s in singles]), atol=1e-5, rtol=1e-5)
    double = parent.approximation(model.double(), *(x.double() for x in mouth))
    model.float()
    torch.testing.assert_close(batch.c.double(), double.c, atol=1e-3, rtol=1e-3)


@pytest.mark.parametrize("block", [1, 3])
def test_approximation_in_blocks_of_frames_equals_one_block(fitted, block, monkeypatch):
    model, codes = fitted
    mouth = [x[:7] for x in codes["mouth"]]
    whole = parent.approximation(model, *mouth)
    monkeypatch.setattr(parent, "_BLOCK", block)
    for a, b in zip(parent.approximation(model, *mouth), whole, strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


def test_joint_approximation_of_two_leaves_uses_both(fitted):
    model, codes = fitted
    joint = parent.ParentApproximation(model.root, ("mouth", "eyes"))({n: codes[n] for n in ("mouth", "eyes")})
    mouth_only = parent.approximation(model, *codes["mouth"])
    face_c = codes["face"][0]
    assert _distance(model, joint.c, face_c).mean() < _distance(model, mouth_only.c, face_c).mean()


def test_approximation_into_a_base_is_the_base_with_the_leaf_pasted_then_encoded(fitted):
    # brute force: synthesise the base parent, overwrite its leaf points and pixels with the placed,
    # pasted leaf, and encode the result with the parent's own models
    model, codes = fitted
    face, mouth = model.root, model["mouth"]
    leaf = [x[:6] for x in codes["mouth"]]
    base = parent.ParentFit(*(x[:6].roll(3, 0) for x in codes["face"]))  # other frames' faces
    got = parent.approximation(model, *leaf, base=base)
    region = LeafRegion(face, mouth)
    shape, lum = face.appearance.decode(base.c)
    hue, sat = face.colour.decode(base.b_hue, base.b_sat)
    leaf_shape, leaf_lum = mouth.appearance.decode(leaf[0])
    chroma = torch.stack(iq_from_hue_saturation(*mouth.colour.decode(*leaf[1:])), 1)
    pasted_lum, i, q = region.paste(torch.cat([leaf_lum[:, None], chroma], 1)).unbind(1)
    shape[:, region.positions] = region.place_shape(leaf_shape)
    lum[:, region.paste_pixels] = pasted_lum
    hue[:, region.paste_pixels], sat[:, region.paste_pixels] = hue_saturation(i, q)
    expected = (face.appearance.encode(shape, lum), *face.colour.encode(hue, sat))
    for g, e in zip(got, expected, strict=True):
        torch.testing.assert_close(g, e, atol=2e-5, rtol=1e-4)
    # a base of zeros is the mean parent (the paper's approximation), up to rounding
    zeros = parent.ParentFit(*(torch.zeros_like(x) for x in base))
    for g, e in zip(parent.approximation(model, *leaf, base=zeros), parent.approximation(model, *leaf), strict=True):
        torch.testing.assert_close(g, e, atol=1e-5, rtol=1e-4)
    # each frame its own base: frames are independent (the block of one frame gives the same)
    one = parent.approximation(model, *(x[2:3] for x in leaf), base=parent.ParentFit(*(x[2:3] for x in base)))
    for g, e in zip(one, got, strict=True):
        torch.testing.assert_close(g, e[2:3], atol=1e-5, rtol=1e-5)
    # a base that repeats faces (as the plates' do), each read once: the same as frame by frame
    plates = torch.tensor([3, 0, 3, 3, 1, 0])
    repeated = parent.approximation(model, *leaf, base=parent.ParentFit(*(x[plates] for x in base)))
    for t, p in enumerate(plates.tolist()):
        alone = parent.approximation(
            model, *(x[t : t + 1] for x in leaf), base=parent.ParentFit(*(x[p : p + 1] for x in base))
        )
        for g, e in zip(repeated, alone, strict=True):
            torch.testing.assert_close(g[t : t + 1], e, atol=1e-5, rtol=1e-5)
    empty = parent.approximation(model, *(x[:0] for x in leaf), base=parent.ParentFit(*(x[:0] for x in base)))
    assert [tuple(x.shape) for x in empty] == [(0, x.shape[1]) for x in base]
    with pytest.raises(InputError, match="base has 5 frames"):
        parent.approximation(model, *leaf, base=parent.ParentFit(*(x[:5] for x in base)))


# --------------------------------------------------------------------------- objective


def test_objective_is_differentiable(fitted):
    model, codes = fitted
    with _float64(model):
        c = codes["face"][0][:2].double().clone().requires_grad_(True)
        mouth_c = codes["mouth"][0][:2].double()
        problem = parent._Problem(model.root, model["mouth"], mouth_c, None, None)  # objective's terms, built once
        rows = torch.arange(2)

        def f(x):
            return problem.appearance(x, rows, 1.0)

        assert torch.autograd.gradcheck(f, (c,), eps=1e-6, atol=1e-4, rtol=1e-3)
        full = parent.objective(model, c, mouth_c, prior=2.0, shape_weight=1.0)
        torch.testing.assert_close(full, f(c) + 2.0 * model.root.appearance.combined.mahalanobis(c, squared=True))
        assert bool((f(c) < f(torch.zeros_like(c))).all())  # the frame's own face fits its mouth better


# --------------------------------------------------------------------------- downhill simplex


def test_simplex_agrees_with_scipy_on_the_face(fitted):
    model, codes = fitted
    with _float64(model):
        mouth_c = codes["mouth"][0][:3].double()
        face = model.root
        scale = face.appearance.combined.eigenvalues.sqrt()
        trace: list[torch.Tensor] = []
        fit = parent.simplex(
            model, mouth_c, leaf="mouth", max_iter=40, threshold=0.0, xatol=1e-6, fatol=1e-6, trace=trace
        )
        torch.testing.assert_close(parent.objective(model, fit.c, mouth_c), trace[-1])
        problem = parent._Problem(face, model["mouth"], mouth_c, None, None)  # the objective, built once
        k = scale.numel()
        for i in range(3):

            def fun(z, i=i):
                c = torch.from_numpy(z)[None] * scale
                return float(problem.appearance(c, torch.tensor([i]), 0.0))

            simplex = np.vstack([np.zeros(k), np.eye(k)])
            ref = scipy.optimize.minimize(
                fun,
                np.zeros(k),
                method="Nelder-Mead",
                options={"initial_simplex": simplex, "maxiter": 41, "maxfev": 10**9, "xatol": 1e-6, "fatol": 1e-6},
            )
            np.testing.assert_allclose((fit.c[i] / scale).numpy(), ref.x, atol=1e-6)
        assert all(bool((b <= a).all()) for a, b in pairwise(trace))  # the best vertex never worsens


def test_simplex_never_ends_worse_than_its_start(fitted):
    model, codes = fitted
    mouth = [x[:4] for x in codes["mouth"]]
    start = parent.approximation(model, *mouth)
    for init in (None, start):
        fit = parent.simplex(model, *mouth, init=init, max_iter=30)
        begin = parent.objective(model, torch.zeros_like(fit.c) if init is None else init.c, mouth[0])
        assert bool((parent.objective(model, fit.c, mouth[0]) <= begin + 1e-4).all())


# --------------------------------------------------------------------------- gradient fitting


def test_noise_is_the_leaf_variance_the_parent_leaves_unexplained(fitted):
    model, codes = fitted
    with _float64(model):
        face, mouth = model.root, model["mouth"]
        region = LeafRegion(face, mouth)
        lam = face.appearance.combined.eigenvalues

        def m(c):
            return region.leaf_parameters(c[None])[0]

        jac = torch.autograd.functional.jacobian(m, torch.zeros_like(lam))  # (k_l, k)
        eig = mouth.appearance.combined_eigenvalues
        explained = (jac.pow(2) * lam).sum(1)  # diag(J Λ Jᵀ): exact for a linear reading
        torch.testing.assert_close(
            region.noise["leaf"], (eig - explained).clamp_min(0.01 * eig), rtol=0.05, atol=1e-3 * float(eig.max())
        )
        torch.testing.assert_close(region.leaf_offset, m(torch.zeros_like(lam)))
        # calibrated: the frames' own face c fits their mouths' luminance at about one unit per pixel
        per_pixel = (
            parent.objective(model, codes["face"][0].double(), codes["mouth"][0].double()).mean() / mouth.frame.n_pixels
        )
        assert 0.3 < float(per_pixel) < 3.0


def test_measured_noise_is_each_frames_residual_brute_force():
    # fit_noise against a loop over frames, one reading at a time, of the frames the model was fitted on
    corpus = make_corpus(seconds=2.0, size=64, speaker=0, seed=5)
    model = Hierarchy.fit(corpus, leaves=("mouth", "eyes"))
    estimated = {name: LeafRegion(model.root, model[name]).noise for name in ("mouth", "eyes")}
    assert model["mouth"].unexplained.numel() == 0 and model.root.unexplained.numel() == 0
    fit_noise(model, corpus)
    assert model.root.unexplained.numel() == 0  # the root has no parent
    codes = model.encode(corpus.frames, corpus.landmarks)
    for name in ("mouth", "eyes"):
        node = model[name]
        region = LeafRegion(model.root, node)
        zero = region.leaf_parameters(codes["face"][0][:1] * 0)[0]
        with torch.no_grad():
            squares = [
                (codes[name][0][t] - region.leaf_parameters(codes["face"][0][t : t + 1])[0] + zero).pow(2)
                for t in range(corpus.n_frames)
            ]
        torch.testing.assert_close(node.unexplained, torch.stack(squares).mean(0), rtol=1e-4, atol=1e-7)
        eig = node.appearance.combined_eigenvalues
        torch.testing.assert_close(region.noise["leaf"], node.unexplained.clamp_min(0.01 * eig))
        assert not torch.allclose(region.noise["leaf"], estimated[name]["leaf"])  # it replaced the estimate
        for term in ("lum", "shape", "hue", "sat"):  # the pixel terms keep the estimate
            torch.testing.assert_close(region.noise[term], estimated[name][term])
    # the measurement is part of the model's state
    loaded = Hierarchy.from_state(model.state_dict(), model.config)
    assert torch.equal(loaded["mouth"].unexplained, model["mouth"].unexplained)
    # an evenly spaced subset measures nearly the same
    subset = copy.deepcopy(model)
    fit_noise(subset, corpus, max_frames=25)
    ratio = subset["mouth"].unexplained / model["mouth"].unexplained
    assert float(ratio.min()) > 0.5 and float(ratio.max()) < 2


def test_leaf_objective_is_differentiable_and_the_truth_fits(fitted):
    model, codes = fitted
    with _float64(model):
        c = codes["face"][0][:2].double().clone().requires_grad_(True)
        mouth_c = codes["mouth"][0][:2].double()
        problem = parent._Problem(model.root, model["mouth"], mouth_c, None, None)

        def f(x):
            return problem.leaf(x, torch.arange(2))

        assert torch.autograd.gradcheck(f, (c,), eps=1e-6, atol=1e-4, rtol=1e-3)
        prior = 0.5 * model.root.appearance.combined.mahalanobis(c, squared=True)
        torch.testing.assert_close(parent.leaf_objective(model, c, mouth_c, prior=0.5), f(c) + prior)
        # the frames' own face c: about a χ² with k_l + k degrees of freedom, far below the mean face's
        face_c, leaf_c = codes["face"][0].double(), codes["mouth"][0].double()
        at_truth = parent.leaf_objective(model, face_c, leaf_c).mean()
        dof = face_c.shape[1] + leaf_c.shape[1]
        assert 0.3 * dof < float(at_truth) < 3 * dof
        assert float(at_truth) < 0.5 * float(parent.leaf_objective(model, 0 * face_c, leaf_c).mean())


def test_gradient_lowers_its_objective_and_beats_the_approximation(fitted):
    model, codes = fitted
    mouth = [x[:10] for x in codes["mouth"]]
    face_c = codes["face"][0][:10]
    start = parent.approximation(model, *mouth)
    trace: list[torch.Tensor] = []
    fit = parent.gradient(model, *mouth, trace=trace, max_iter=40)

    def objective(c):
        return parent.leaf_objective(model, c, mouth[0])

    before, after = objective(start.c), objective(fit.c)
    torch.testing.assert_close(trace[0], before, rtol=1e-4, atol=1e-3)
    torch.testing.assert_close(trace[-1], after, rtol=1e-4, atol=1e-3)
    assert bool((after <= before + 1e-3).all()) and float(after.sum()) < 0.9 * float(before.sum())
    assert all(bool((b <= a).all()) for a, b in pairwise(trace))  # every frame's steps only go downhill
    assert _distance(model, fit.c, face_c).mean() < _distance(model, start.c, face_c).mean()


def test_gradient_reaches_the_linear_gaussian_posterior_mean(fitted):
    # the leaf's reading of the parent is nearly linear, m(c) ≈ m(0) + J c; with the prior
    # c ~ N(0, Λ) and noise N(0, diag ν) the minimiser is (Jᵀ N⁻¹ J + Λ⁻¹)⁻¹ Jᵀ N⁻¹ c_l
    model, codes = fitted
    with _float64(model):
        mouth_c = codes["mouth"][0][:6].double()
        region = LeafRegion(model.root, model["mouth"])
        lam = model.root.appearance.combined.eigenvalues
        jac = torch.autograd.functional.jacobian(lambda c: region.leaf_parameters(c[None])[0], torch.zeros_like(lam))
        weighted = jac.T / region.noise["leaf"]
        closed = torch.linalg.solve(weighted @ jac + torch.diag(1 / lam), weighted @ mouth_c.T).T
        fit = parent.gradient(model, mouth_c, colour=False)
        whitened = (fit.c - closed) / lam.sqrt()
        assert float(whitened.abs().max()) < 0.1
        assert bool(
            (parent.leaf_objective(model, fit.c, mouth_c) <= parent.leaf_objective(model, closed, mouth_c) + 1e-6).all()
        )
        # into a base b, its outline observed (H): (Jᵀ N⁻¹ J + Λ⁻¹ + H)⁻¹ (Jᵀ N⁻¹ c_l + (Λ⁻¹ + H) b)
        base = parent.ParentFit(*(x[:6].roll(2, 0).double() for x in codes["face"]))
        outline = region.outline_precision
        around = torch.diag(1 / lam) + outline
        closed = torch.linalg.solve(weighted @ jac + around, (weighted @ mouth_c.T) + around @ base.c.T).T
        fit = parent.gradient(model, mouth_c, base=base, colour=False)
        assert float(((fit.c - closed) / lam.sqrt()).abs().max()) < 0.1
        assert float(((fit.c - closed) / lam.sqrt()).abs().max()) < 0.2 * float(
            ((base.c - closed) / lam.sqrt()).abs().max()
        )
        # its objective: the leaf term, the prior's Mahalanobis distance from the base and the outline's χ²
        leaf_term = parent.leaf_objective(model, fit.c, mouth_c, prior=0.0)
        prior = model.root.appearance.combined.mahalanobis(fit.c - base.c, squared=True)
        held = (((fit.c - base.c) @ outline) * (fit.c - base.c)).sum(-1)
        torch.testing.assert_close(parent.leaf_objective(model, fit.c, mouth_c, base=base.c), leaf_term + prior + held)


def test_outline_precision_is_the_chi2_of_the_shape_off_the_leaf_brute_force(fitted):
    model, codes = fitted
    with _float64(model):
        region = LeafRegion(model.root, model["mouth"])
        app = model.root.appearance
        c, b = (codes["face"][0][:5].double(), codes["face"][0][5:10].double())
        off = torch.ones(model.root.n_points, dtype=torch.bool)
        off[region.positions] = False
        miss = (app.decode_shape(c) - app.decode_shape(b))[:, off]  # (5, N − N_l, 2) aligned
        pca = app.shape
        unexplained = max((pca.total_variance - pca.eigenvalues.sum()) / pca.dim, 0.01 * pca.total_variance / pca.dim)
        brute = miss.pow(2).sum((1, 2)) / unexplained
        quadratic = (((c - b) @ region.outline_precision) * (c - b)).sum(-1)
        torch.testing.assert_close(quadratic, brute, rtol=1e-9, atol=1e-9)
        assert bool((brute > 0).all())


def test_simplex_starts_from_the_base(fitted, monkeypatch):
    model, codes = fitted
    leaf = [x[:3] for x in codes["mouth"]]
    base = parent.ParentFit(*(x[3:6] for x in codes["face"]))
    starts = []

    def record(f, x0, trace=None, **options):
        starts.append(x0)
        return x0, f(x0, torch.arange(x0.shape[0]))

    monkeypatch.setattr(parent, "nelder_mead", record)
    fit = parent.simplex(model, *leaf, base=base)
    face = model.root
    scales = [m.floored_eigenvalues.sqrt() for m in (face.appearance.combined, face.colour.hue, face.colour.sat)]
    for start, scale, want, got in zip(starts, scales, base, fit, strict=True):
        torch.testing.assert_close(start * scale, want)
        torch.testing.assert_close(got, want)


WARM_TOLERANCE = {"c": 0.005, "b_hue": 0.02, "b_sat": 0.001}
"""Most whitened difference (prior standard deviations) between a warm-started and a cold gradient fit,
per stage. Each frame's BFGS stops within ``xtol`` = 1e-3 of its minimum; over corpus seeds 0-4 the worst
were 0.00069, 0.0048 and 0.00009 (seed 3, this test's: 0.00002, 0.0023, 0.00009)."""

REFERENCE_TOLERANCE = {"c": 0.005, "b_hue": 0.02, "b_sat": 0.001}
"""Most whitened difference between the (float32) gradient fit and scipy's BFGS run to convergence on
each frame's float64 objective, per stage; over corpus seeds 0-4 the worst were 0.00044, 0.0046, 0.00003."""


def _scipy_minimiser(f, x0):
    # the per-frame reference: scipy's BFGS to a tight gradient tolerance, one frame at a time
    out = []
    for i in range(x0.shape[0]):

        def fun(z, i=i):
            x = torch.from_numpy(z)[None].requires_grad_(True)
            value = f(x, torch.tensor([i]))
            (grad,) = torch.autograd.grad(value.sum(), x)
            return float(value.detach()), grad[0].numpy()

        result = scipy.optimize.minimize(fun, x0[i].numpy(), jac=True, method="BFGS", options={"gtol": 1e-9})
        out.append(torch.from_numpy(result.x))
    return torch.stack(out)


def test_gradient_lands_within_tolerance_of_each_frames_minimum(fitted):
    model, codes = fitted
    mouth = [x[:8] for x in codes["mouth"]]
    fit = parent.gradient(model, *mouth)
    with _float64(model):
        face, drive = model.root, [x.double() for x in mouth]
        problem = parent._Problem(face, model["mouth"], *drive)
        start = parent._start(face, drive[0], parent.approximation(face, *drive))
        with torch.enable_grad():
            reference = parent._fit(
                face, problem, start, lambda f, x0, tr: _scipy_minimiser(f, x0), problem.leaf, None, 1.0
            )
        models = (face.appearance.combined, face.colour.hue, face.colour.sat)
        for name, pca, a, b in zip(parent.ParentFit._fields, models, fit, reference, strict=True):
            assert float(((a.double() - b) / pca.floored_eigenvalues.sqrt()).abs().max()) < REFERENCE_TOLERANCE[name]
        moved = (start.b_hue - reference.b_hue) / face.colour.hue.floored_eigenvalues.sqrt()
        assert float(moved.abs().amax(1).min()) > 10 * REFERENCE_TOLERANCE["b_hue"]  # the colour was fitted, too


def test_fixed_reads_equal_sampling_the_whole_region(fitted):
    model, codes = fitted
    face, mouth = model.root, model["mouth"]
    region = LeafRegion(face, mouth)
    shape = face.appearance.decode_shape(codes["face"][0][:5])
    positions = region.parent_positions(shape)
    reads = region.fixed_reads(positions)
    b_hue, b_sat = codes["face"][1][:5], codes["face"][2][:5]
    rows = torch.tensor([4, 0, 2])
    hue = region.parent_hue(b_hue[rows])
    whole = region.sample(torch.stack([torch.cos(hue), torch.sin(hue)], 1), positions[rows])
    torch.testing.assert_close(reads.hue(b_hue[rows], rows), whole, atol=1e-6, rtol=1e-6)
    whole = region.sample(region.parent_sat(b_sat[rows])[:, None], positions[rows])[:, 0]
    torch.testing.assert_close(reads.sat(b_sat[rows], rows), whole, atol=1e-6, rtol=1e-6)
    assert reads.hue_basis.shape[1] < region.sub_pixels.numel()  # fewer entries than the whole region
    # the colour reading (the noise model's) reads the whole region at the mean shape as the leaf sees it
    mean = region.parent_positions(face.mean_shape[None]).expand(3, -1, -1)
    hue, sat = region.parent_hue(b_hue[rows]), region.parent_sat(b_sat[rows])
    cos, sin, sat = region.sample(torch.stack([torch.cos(hue), torch.sin(hue), sat], 1), mean).unbind(1)
    got_hue, got_sat = region.colour_reading(b_hue[rows], b_sat[rows])
    torch.testing.assert_close(got_sat, sat, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(got_hue, mouth.colour.hue_difference(torch.atan2(sin, cos), sat), atol=1e-5, rtol=1e-5)


def test_warm_started_gradient_lands_within_tolerance_of_the_cold_fit(fitted):
    # warm: every frame starts from the previous frame's cold fit instead of its own approximation
    model, codes = fitted
    mouth = [x[:12] for x in codes["mouth"]]
    cold = parent.gradient(model, *mouth)
    first = parent.approximation(model, *[x[:1] for x in mouth])
    init = parent.ParentFit(*(torch.cat([f, c[:-1]]) for f, c in zip(first, cold, strict=True)))
    warm = parent.gradient(model, *mouth, init=init)
    face = model.root
    models = (face.appearance.combined, face.colour.hue, face.colour.sat)
    for name, pca, w, c in zip(parent.ParentFit._fields, models, warm, cold, strict=True):
        assert float(((w - c) / pca.floored_eigenvalues.sqrt()).abs().max()) < WARM_TOLERANCE[name]
    start = (init.c - cold.c) / face.appearance.combined.floored_eigenvalues.sqrt()
    assert float(start[1:].abs().amax(1).min()) > 2 * WARM_TOLERANCE["c"]  # the warm starts were not the answers


def test_fit_parent_front_door(fitted):
    model, codes = fitted
    mouth = [x[:2] for x in codes["mouth"]]
    direct = parent.approximation(model, *mouth)
    via = parent.fit_parent("approximation", model, *mouth)
    assert all(torch.equal(a, b) for a, b in zip(direct, via, strict=True))
    out = parent.fit_parent("gradient", model.root, *mouth, max_iter=5)
    assert out.c.shape == direct.c.shape and out.b_hue.shape == direct.b_hue.shape


# --------------------------------------------------------------------------- bad input


def test_bad_input(fitted):
    model, codes = fitted
    mouth_c, mouth_hue, mouth_sat = (x[:3] for x in codes["mouth"])
    with pytest.raises(InputError, match="weights"):  # another model's mouth (other size)
        parent.approximation(model, torch.zeros(3, mouth_c.shape[1] + 1), mouth_hue, mouth_sat)
    with pytest.raises(InputError, match="b_hue"):
        parent.approximation(model, mouth_c, mouth_hue[:, :-1], mouth_sat)
    with pytest.raises(InputError, match="frames"):
        parent.simplex(model, mouth_c, mouth_hue[:2], mouth_sat)
    nan = mouth_c.clone()
    nan[1, 0] = float("nan")
    for method in ("approximation", "simplex", "gradient"):
        with pytest.raises(InputError, match="NaN"):
            parent.fit_parent(method, model, nan, mouth_hue, mouth_sat)
    with pytest.raises(InputError, match="brows"):
        parent.approximation(model, mouth_c, leaf="brows")
    with pytest.raises(InputError, match="root"):
        parent.approximation(model, mouth_c, leaf="face")
    with pytest.raises(InputError, match="method"):
        parent.fit_parent("newton", model, mouth_c)
    with pytest.raises(InputError, match="integer|floating"):
        parent.approximation(model, mouth_c.long())
