import math
from itertools import pairwise

import pytest
import torch

from facetorch.appearance.color import wrap_angle
from facetorch.appearance.models import AppearanceModel, ColourModel
from facetorch.errors import FitError, InputError


def _training_set(t=60, n=10, p=300, dtype=torch.float64):
    """Shapes and textures driven by a few shared latent factors plus small noise."""
    z = torch.randn(t, 4, dtype=dtype) * torch.tensor([3.0, 2.0, 1.0, 0.5], dtype=dtype)
    base = torch.randn(n, 2, dtype=dtype) * 20
    shapes = base + (z @ torch.randn(4, n * 2, dtype=dtype)).view(t, n, 2) + 0.05 * torch.randn(t, n, 2, dtype=dtype)
    textures = 0.5 + 0.02 * (z @ torch.randn(4, p, dtype=dtype)) + 0.01 * torch.randn(t, p, dtype=dtype)
    return shapes, textures.clamp(0, 1)


def _psnr(a, b):
    return float(10 * torch.log10(1.0 / (a - b).pow(2).mean()))


def test_reconstruction_psnr_rises_with_variance_kept():
    shapes, textures = _training_set()
    psnrs, ks = [], []
    for variance in (0.5, 0.8, 0.95, 0.99, 1.0):
        model = AppearanceModel.fit(shapes, textures, variance=variance)
        _, g = model.decode(model.encode(shapes, textures))
        psnrs.append(_psnr(g, textures))
        ks.append(model.n_components)
    assert ks == sorted(ks) and ks[0] < ks[-1]
    assert all(a < b for a, b in pairwise(psnrs)), psnrs
    assert psnrs[-1] > 100  # everything kept: exact


def test_encode_decode_consistency_and_equations():
    shapes, textures = _training_set()
    model = AppearanceModel.fit(shapes, textures, variance=0.95)
    c = torch.randn(5, model.n_components, dtype=torch.float64) * model.combined_eigenvalues.sqrt()
    x, g = model.decode(c)
    assert x.shape == (5, 10, 2) and g.shape == (5, 300)
    assert torch.allclose(model.encode(x, g), c, atol=1e-9)
    # eq. 1 and 2 written out with the printed matrices (the combined mean is zero)
    assert torch.allclose(model.combined.mean, torch.zeros_like(model.combined.mean), atol=1e-9)
    q_x, q_g = model.Q
    p_x, p_g = model.shape.components.T, model.texture.components.T
    x_eq1 = model.shape.mean[:, None] + (p_x / model.shape_weight) @ q_x @ c.T
    g_eq2 = model.texture.mean[:, None] + p_g @ q_g @ c.T
    assert torch.allclose(x.flatten(1), x_eq1.T, atol=1e-9)
    assert torch.allclose(g, g_eq2.T, atol=1e-9)
    # c of the mean shape and texture is 0
    mean_c = model.encode(model.shape.mean.view(1, 10, 2), model.texture.mean[None])
    assert torch.allclose(mean_c, torch.zeros_like(mean_c), atol=1e-9)


def test_shape_weight_formula():
    shapes, textures = _training_set()
    model = AppearanceModel.fit(shapes, textures, variance=0.9)
    r2 = model.texture.eigenvalues.sum() / model.shape.eigenvalues.sum()
    assert torch.allclose(model.shape_weight**2, r2)
    # after weighting, shape and texture weights carry the same total variance
    b_x = model.shape.project(shapes.flatten(1)) * model.shape_weight
    b_g = model.texture.project(textures)
    assert torch.allclose(b_x.var(0).sum(), b_g.var(0).sum())


def test_decode_is_differentiable_and_batched():
    shapes, textures = _training_set(t=20, n=4, p=30)
    model = AppearanceModel.fit(shapes, textures, variance=0.9)
    c = torch.randn(3, model.n_components, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda v: model.decode(v), (c,))
    singles = torch.cat([model.decode(c[i : i + 1])[1] for i in range(3)])
    assert torch.allclose(model.decode(c)[1], singles)
    torch.testing.assert_close(model.decode_shape(c), model.decode(c)[0], rtol=1e-12, atol=1e-12)
    assert torch.autograd.gradcheck(model.decode_shape, (c,))


def test_appearance_state_dict_round_trip_and_float32():
    shapes, textures = _training_set()
    model = AppearanceModel.fit(shapes.float(), textures.float())
    assert model.shape_weight.dtype == torch.float32
    loaded = AppearanceModel.empty()
    loaded.load_state_dict(model.state_dict())
    c = model.encode(shapes.float(), textures.float())
    # bitwise is the contract: a round trip restores the buffers exactly (the same ops, the same bits)
    assert torch.equal(loaded.encode(shapes.float(), textures.float()), c)
    assert torch.equal(loaded.decode(c)[0], model.decode(c)[0])


def test_appearance_bad_input():
    shapes, textures = _training_set(t=10)
    with pytest.raises(FitError, match="textures do not vary"):
        AppearanceModel.fit(shapes, torch.full_like(textures, 0.5))
    with pytest.raises(FitError, match="at least 2 samples"):
        AppearanceModel.fit(shapes[:1], textures[:1])
    with pytest.raises(InputError, match="same batch size"):
        AppearanceModel.fit(shapes, textures[:5])
    model = AppearanceModel.fit(shapes, textures)
    with pytest.raises(InputError, match="texture must have shape"):
        model.encode(shapes, textures[:, :10])
    with pytest.raises(InputError, match="c must have shape"):
        model.decode(torch.zeros(2, model.n_components + 1, dtype=torch.float64))


def _colour_set(t=50, p=200, dtype=torch.float64):
    # a reddish hue near the ±π wrap point at every pixel, varying smoothly over frames
    z = torch.randn(t, 2, dtype=dtype)
    hue = wrap_angle(math.pi - 0.05 + 0.1 * (z @ torch.randn(2, p, dtype=dtype)) / 3)
    sat = 0.2 + 0.01 * (z @ torch.randn(2, p, dtype=dtype))
    return hue, sat


def test_colour_model_round_trip_across_the_wrap():
    hue, sat = _colour_set()
    model = ColourModel.fit(hue, sat, variance=1.0)
    b_hue, b_sat = model.encode(hue, sat)
    assert b_hue.shape[1] <= 2 + 1 and b_sat.shape[1] <= 2 + 1  # two latent factors (plus the wrap's nonlinearity)
    hue2, sat2 = model.decode(b_hue, b_sat)
    assert torch.allclose(wrap_angle(hue2 - hue), torch.zeros_like(hue), atol=1e-9)
    assert torch.allclose(sat2, sat, atol=1e-9)
    # the offset is the per-pixel circular mean, near π, and the modelled differences are small
    assert bool((wrap_angle(model.hue_offset - math.pi).abs() < 0.3).all())
    assert float(model.hue_difference(hue, sat).abs().max()) < 1.0


def test_colour_model_ignores_hue_of_grey_pixels():
    hue, sat = _colour_set()
    sat[:, :20] = 0.001  # near grey: hue is noise there
    hue[:, :20] = torch.rand(hue.shape[0], 20, dtype=torch.float64) * 2 * math.pi - math.pi
    model = ColourModel.fit(hue, sat, variance=0.999)
    assert torch.allclose(model.hue.components[:, :20], torch.zeros_like(model.hue.components[:, :20]), atol=1e-12)
    assert model.hue.n_components <= 3


def test_colour_decode_differentiable_and_state_round_trip():
    hue, sat = _colour_set(t=20, p=30)
    model = ColourModel.fit(hue, sat)
    b = (
        torch.randn(2, model.hue.n_components, dtype=torch.float64, requires_grad=True),
        torch.randn(2, model.sat.n_components, dtype=torch.float64, requires_grad=True),
    )
    assert torch.autograd.gradcheck(lambda u, v: model.decode(u * 0.01, v * 0.01), b)
    loaded = ColourModel.empty(dtype=torch.float64)
    loaded.load_state_dict(model.state_dict())
    # bitwise is the contract: a round trip restores the buffers exactly (the same ops, the same bits)
    assert torch.equal(loaded.decode(*model.encode(hue, sat))[0], model.decode(*model.encode(hue, sat))[0])
    # constant colour: models with no components, decoding to the mean
    flat = ColourModel.fit(torch.full((5, 8), 0.3), torch.full((5, 8), 0.2))
    assert flat.hue.n_components == flat.sat.n_components == 0
    h, s = flat.decode(torch.zeros(1, 0), torch.zeros(1, 0))
    assert torch.allclose(h, torch.full((1, 8), 0.3)) and torch.allclose(s, torch.full((1, 8), 0.2))
