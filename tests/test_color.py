import colorsys
import math

import pytest
import torch

from facetorch.appearance.color import (
    RgbToYiq,
    YiqToRgb,
    circular_mean,
    hue_saturation,
    iq_from_hue_saturation,
    rgb_to_yiq,
    wrap_angle,
    yiq_to_rgb,
)
from facetorch.errors import InputError


def test_yiq_matches_colorsys():
    rgb = torch.rand(2, 3, 5, 7, dtype=torch.float64)
    yiq = rgb_to_yiq(rgb)
    ref = torch.tensor(
        [colorsys.rgb_to_yiq(*rgb[b, :, y, x].tolist()) for b in range(2) for y in range(5) for x in range(7)],
        dtype=torch.float64,
    )
    assert torch.allclose(yiq.permute(0, 2, 3, 1).reshape(-1, 3), ref, atol=1e-12)


def test_yiq_inverse_matches_colorsys_in_gamut():
    # colorsys clamps its output to [0, 1]; in gamut the two inverses agree.
    rgb = torch.rand(50, 3, dtype=torch.float64)
    yiq = rgb_to_yiq(rgb.view(50, 3, 1, 1)).view(50, 3)
    ref = torch.tensor([colorsys.yiq_to_rgb(*v.tolist()) for v in yiq], dtype=torch.float64)
    assert torch.allclose(yiq_to_rgb(yiq.view(50, 3, 1, 1)).view(50, 3), ref, atol=1e-12)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_yiq_round_trip_and_modules(dtype):
    rgb = torch.rand(3, 2, 3, 8, 9, dtype=dtype)  # extra leading dim
    yiq = RgbToYiq()(rgb)
    assert yiq.dtype == dtype and yiq.shape == rgb.shape
    tol = 1e-6 if dtype == torch.float32 else 1e-12
    assert torch.allclose(YiqToRgb()(yiq), rgb, atol=tol)
    # grey has no chroma
    grey = torch.rand(1, 1, 4, 4, dtype=dtype).expand(1, 3, 4, 4)
    assert torch.allclose(rgb_to_yiq(grey)[:, 1:], torch.zeros((), dtype=dtype), atol=tol)


def test_yiq_bad_shape():
    with pytest.raises(InputError, match="image must have shape"):
        rgb_to_yiq(torch.rand(2, 4, 5, 5))


def test_hue_saturation_round_trip():
    i, q = torch.randn(2, 1000, dtype=torch.float64)
    hue, sat = hue_saturation(i, q)
    assert bool(((hue > -math.pi) & (hue <= math.pi)).all()) and bool((sat >= 0).all())
    i2, q2 = iq_from_hue_saturation(hue, sat)
    assert torch.allclose(i2, i, atol=1e-12) and torch.allclose(q2, q, atol=1e-12)
    assert torch.allclose(sat, torch.sqrt(i**2 + q**2))


def test_wrap_angle():
    x = torch.linspace(-20, 20, 2001, dtype=torch.float64)
    w = wrap_angle(x)
    assert bool(((w > -math.pi) & (w <= math.pi)).all())
    k = (x - w) / (2 * math.pi)  # an integer number of turns removed
    assert torch.allclose(k, k.round(), atol=1e-9)
    assert torch.allclose(wrap_angle(w), w)


def test_circular_mean_known_values():
    deg = math.pi / 180
    a = torch.tensor([[350.0, 10.0], [170.0, -170.0], [30.0, 90.0]], dtype=torch.float64) * deg
    m = circular_mean(a, dim=1)
    assert torch.allclose(m, torch.tensor([0.0, 180.0, 60.0], dtype=torch.float64) * deg, atol=1e-12)
    # weights: a zero-weight angle does not count
    w = torch.tensor([[1.0, 0.0], [0.0, 2.0], [1.0, 1.0]], dtype=torch.float64)
    m = circular_mean(a, w, dim=1)
    assert torch.allclose(m, torch.tensor([-10.0, -170.0, 60.0], dtype=torch.float64) * deg, atol=1e-12)
    assert circular_mean(a, w, dim=1, keepdim=True).shape == (3, 1)
