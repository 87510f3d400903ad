import math

import pytest
import torch

from facetorch.appearance.shape import generalized_procrustes, place, procrustes, rotation_angle, rotation_matrix
from facetorch.errors import InputError


def _shape(n=12, dtype=torch.float64):
    return torch.randn(n, 2, dtype=dtype) * 10


def _moved(shape, angles, shifts):
    r = rotation_matrix(angles)
    return shape @ r.transpose(-1, -2) + shifts[:, None, :]


def test_procrustes_recovers_rotation_and_translation():
    target = _shape()
    angles = torch.tensor([0.0, 0.4, -2.5, 3.1], dtype=torch.float64)
    shifts = torch.randn(4, 2, dtype=torch.float64) * 30
    source = _moved(target, angles, shifts)
    aligned, rotation, translation = procrustes(source, target)
    assert torch.allclose(aligned, target.expand_as(aligned), atol=1e-10)
    # the recovered pose is the inverse motion
    assert torch.allclose(rotation_angle(rotation), -angles, atol=1e-10)
    assert torch.allclose(place(target.expand(4, -1, -1), rotation, translation), source, atol=1e-10)
    assert torch.allclose(torch.linalg.det(rotation), torch.ones(4, dtype=torch.float64))


def test_procrustes_never_scales():
    target = _shape()
    source = _moved(
        target * 1.7, torch.tensor([0.9], dtype=torch.float64), torch.tensor([[3.0, 4.0]], dtype=torch.float64)
    )
    aligned, _, _ = procrustes(source, target)

    def spread(p):
        return (p - p.mean(-2, keepdim=True)).norm()

    assert torch.allclose(spread(aligned[0]), spread(source[0]))
    assert torch.allclose(spread(aligned[0]), 1.7 * spread(target))
    # and the orientation still matches: aligned / 1.7 sits on the centred target
    assert torch.allclose(aligned[0] - aligned[0].mean(0), 1.7 * (target - target.mean(0)), atol=1e-10)


def test_procrustes_matches_brute_force_angle_search():
    target, source = _shape(), _shape()
    aligned, _, _ = procrustes(source[None], target)
    best = ((aligned[0] - target) ** 2).sum()
    thetas = torch.linspace(-math.pi, math.pi, 20001, dtype=torch.float64)
    s = source - source.mean(0)
    t = target - target.mean(0)
    cost = ((s @ rotation_matrix(thetas).transpose(-1, -2) - t) ** 2).sum((-1, -2))
    assert float(best) <= float(cost.min()) + 1e-9


def test_procrustes_weights_and_batched_targets():
    target = _shape()
    source = _moved(target, torch.tensor([0.7], dtype=torch.float64), torch.tensor([[1.0, 2.0]], dtype=torch.float64))
    noisy = source.clone()
    noisy[0, 0] += 50.0  # an outlier given weight 0
    w = torch.ones(12, dtype=torch.float64)
    w[0] = 0
    aligned, _, _ = procrustes(noisy, target, weights=w)
    assert torch.allclose(aligned[0, 1:], target[1:], atol=1e-10)
    # batch of targets == stacked singles
    targets = torch.stack([_shape(), _shape()])
    sources = torch.stack([_shape(), _shape()])
    batched = procrustes(sources, targets)[0]
    singles = torch.cat([procrustes(sources[i : i + 1], targets[i])[0] for i in range(2)])
    assert torch.allclose(batched, singles)


def test_procrustes_float32_and_gradients():
    target = _shape(dtype=torch.float32)
    aligned, rotation, _ = procrustes(_shape(dtype=torch.float32)[None], target)
    assert aligned.dtype == rotation.dtype == torch.float32
    source = _shape()[None].requires_grad_()
    assert torch.autograd.gradcheck(lambda s: procrustes(s, target.double())[0], (source,))


def test_generalized_procrustes_of_copies_is_identical():
    base = _shape(16)
    angles = torch.rand(20, dtype=torch.float64) * 2 * math.pi - math.pi
    shifts = torch.randn(20, 2, dtype=torch.float64) * 40
    shapes = _moved(base, angles, shifts)
    aligned, mean, rotation, translation = generalized_procrustes(shapes)
    assert torch.allclose(aligned, aligned[:1].expand_as(aligned), atol=1e-9)
    assert torch.allclose(mean.mean(0), torch.zeros(2, dtype=torch.float64), atol=1e-9)
    # oriented like the first shape, and scale kept
    assert torch.allclose(mean, shapes[0] - shapes[0].mean(0), atol=1e-9)
    assert torch.allclose(place(aligned, rotation, translation), shapes, atol=1e-9)


def test_generalized_procrustes_mean_is_mean_of_aligned():
    base = _shape(10)
    shapes = _moved(
        base + 0.5 * torch.randn(30, 10, 2, dtype=torch.float64),
        torch.randn(30, dtype=torch.float64),
        torch.randn(30, 2, dtype=torch.float64),
    )
    aligned, mean, _, _ = generalized_procrustes(shapes, tol=1e-12, max_iter=500)
    # at convergence each aligned shape is the best rigid fit to the mean and the mean
    # is (a rotation of) the average of the aligned shapes
    avg = aligned.mean(0)
    assert torch.allclose(procrustes(avg[None], mean)[0][0], mean, atol=1e-8)
    again = procrustes(aligned, mean)[0]
    assert torch.allclose(again, aligned, atol=1e-8)
    # the spread about the mean is no worse than after aligning everything to the first shape
    first = procrustes(shapes, shapes[0])[0]
    assert float((aligned - avg).pow(2).sum()) <= float((first - first.mean(0)).pow(2).sum()) + 1e-12


def test_bad_input():
    with pytest.raises(InputError, match="source must have shape"):
        procrustes(torch.zeros(5, 2), torch.zeros(5, 2))
    with pytest.raises(InputError, match="target must have shape"):
        procrustes(torch.zeros(1, 5, 2), torch.zeros(4, 2))
    bad = torch.zeros(1, 5, 2)
    bad[0, 2, 0] = float("nan")
    with pytest.raises(InputError, match="NaN"):
        procrustes(bad, torch.zeros(5, 2))
    with pytest.raises(InputError, match="one place"):
        generalized_procrustes(torch.ones(3, 5, 2))


def test_procrustes_batch_sizes_and_bad_weights():
    target = _shape()
    sources = torch.stack([_shape(), _shape(), _shape()])
    # a batch of 1 in target or weights is shared by all shapes, as (N, 2) and (N,) are
    w = torch.rand(12, dtype=torch.float64) + 0.1
    shared = procrustes(sources, target, w)
    for got, want in zip(procrustes(sources, target[None], w[None]), shared, strict=True):
        torch.testing.assert_close(got, want)
    with pytest.raises(InputError, match="target must have shape"):
        procrustes(sources, target.expand(2, -1, -1))
    for bad in (w.expand(3, -1)[None], w.expand(2, -1)):
        with pytest.raises(InputError, match="weights must have shape"):
            procrustes(sources, target, bad)
    with pytest.raises(InputError, match="weights must have shape"):
        procrustes(sources[:1], target, w.expand(3, -1))  # would have given three shapes for one
    zero_row = w.expand(3, -1).clone()
    zero_row[1] = 0
    negative = w.clone()
    negative[4] = -0.5
    nan = w.clone()
    nan[0] = float("nan")
    for bad in (torch.zeros(12, dtype=torch.float64), zero_row, negative, -w, nan):
        with pytest.raises(InputError, match="weights must be finite and ≥ 0"):
            procrustes(sources, target, bad)
