"""Layouts and the mouth-opening measure."""

from __future__ import annotations

import pytest
import torch

from facetorch.errors import InputError
from facetorch.io.layout import IBUG68, mouth_opening


def _brute_force(points: torch.Tensor) -> float:
    """The definition, one pair at a time in float64."""
    p = points.double()
    gap = sum(float((p[top] - p[bottom]).norm()) for top, bottom in [(61, 67), (62, 66), (63, 65)]) / 3
    return gap / float((p[54] - p[48]).norm())


def test_mouth_opening_matches_the_definition_batched_and_on_the_mouth_alone():
    torch.manual_seed(0)
    shapes = torch.rand(2, 3, 68, 2, dtype=torch.float64) * 100
    got = mouth_opening(shapes)
    assert got.shape == (2, 3)
    expected = torch.tensor([[_brute_force(s) for s in row] for row in shapes], dtype=torch.float64)
    torch.testing.assert_close(got, expected)
    torch.testing.assert_close(mouth_opening(shapes[..., list(IBUG68.regions["mouth"]), :]), got)
    torch.testing.assert_close(mouth_opening(shapes.float()), got.float())
    assert torch.autograd.gradcheck(mouth_opening, (shapes[0].requires_grad_(),))


@pytest.mark.parametrize("shape", [(5, 2), (68, 3), (68,), (3, 21, 2)])
def test_mouth_opening_refuses_other_shapes(shape):
    with pytest.raises(InputError, match=r"needs \(\.\.\., 68, 2\)"):
        mouth_opening(torch.zeros(shape))


def test_mouth_opening_refuses_a_mouth_of_zero_width_and_passes_nan_frames_through():
    shapes = torch.rand(4, 68, 2) * 100
    collapsed = shapes.clone()
    collapsed[2, 54] = collapsed[2, 48]
    with pytest.raises(InputError, match=r"1 of 4 shapes .* \(zero width\)"):
        mouth_opening(collapsed)
    with pytest.raises(InputError, match="zero width"):
        mouth_opening(collapsed[:, 48:68])
    missing = shapes.clone()
    missing[1] = float("nan")  # a frame without a face, as corpora store it
    out = mouth_opening(missing)
    assert out[1].isnan() and torch.equal(out[[0, 2, 3]], mouth_opening(shapes)[[0, 2, 3]])
