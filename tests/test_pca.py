import numpy as np
import pytest
import torch

from facetorch.core.pca import PCA
from facetorch.errors import FitError, InputError


def _data(n=40, d=12, dtype=torch.float64):
    scales = torch.logspace(1, -2, d, dtype=dtype)
    basis = torch.linalg.qr(torch.randn(d, d, dtype=dtype)).Q
    return (torch.randn(n, d, dtype=dtype) * scales) @ basis.T + torch.randn(d, dtype=dtype)


def _subspace_distance(a: torch.Tensor, b: torch.Tensor) -> float:
    """Largest principal angle sine between the row spaces of a and b (orthonormal rows)."""
    return float(torch.linalg.matrix_norm(a.T @ a - b.T @ b, ord=2))


@pytest.mark.parametrize("shape", [(40, 12), (8, 30)])
def test_all_components_reconstruct_exactly(shape):
    data = _data(*shape)
    pca = PCA.fit(data, variance=1.0)
    assert pca.n_components == min(shape[0] - 1, shape[1])
    assert torch.allclose(pca.reconstruct(data), data, atol=1e-10)
    assert torch.allclose(
        pca.components @ pca.components.T, torch.eye(pca.n_components, dtype=torch.float64), atol=1e-12
    )


def test_matches_numpy_and_torch_svd():
    data = _data()
    pca = PCA.fit(data, n_components=5)
    x = data.numpy() - data.numpy().mean(0)
    evals, evecs = np.linalg.eigh(np.cov(x, rowvar=False))  # covariance route, independent of the SVD
    order = np.argsort(evals)[::-1][:5]
    assert np.allclose(pca.eigenvalues.numpy(), evals[order], rtol=1e-9)
    assert _subspace_distance(pca.components, torch.from_numpy(evecs[:, order].T.copy())) < 1e-8
    _, s, vh = torch.linalg.svd(data - data.mean(0), full_matrices=False)
    # per component, equal up to sign
    assert torch.allclose((pca.components * vh[:5]).sum(1).abs(), torch.ones(5, dtype=torch.float64), atol=1e-10)
    assert torch.allclose(pca.eigenvalues, s[:5] ** 2 / 39)
    assert torch.allclose(pca.total_variance, torch.from_numpy(np.cov(x, rowvar=False)).trace())


def test_randomized_agrees_with_exact():
    data = _data(300, 200)
    exact = PCA.fit(data, variance=0.99, method="svd")
    fast = PCA.fit(data, variance=0.99, method="randomized")
    assert fast.n_components == exact.n_components
    assert torch.allclose(fast.eigenvalues, exact.eigenvalues, rtol=1e-6)
    assert _subspace_distance(fast.components, exact.components) < 1e-4
    # a count works too, and signs are fixed the same way
    assert torch.allclose(
        PCA.fit(data, n_components=3, method="randomized").components, exact.components[:3], atol=1e-5
    )


@pytest.mark.parametrize("variance", [0.5, 0.9, 0.99])
def test_variance_fraction_respected(variance):
    pca = PCA.fit(_data(), variance=variance)
    kept = float(pca.explained_variance_ratio.sum())
    assert kept >= variance
    # one component fewer would not have been enough
    assert kept - float(pca.explained_variance_ratio[-1]) < variance


@pytest.mark.parametrize("method", ["svd", "randomized"])
def test_max_components_caps_the_variance_rule(method):
    data = _data(300, 200)
    full = PCA.fit(data, variance=0.99, method="svd")
    capped = PCA.fit(data, variance=0.99, max_components=10, method=method)
    assert full.n_components > 10 and capped.n_components == 10
    assert torch.allclose(capped.eigenvalues, full.eigenvalues[:10], rtol=1e-6)
    assert float(capped.explained_variance_ratio.sum()) < 0.99
    assert PCA.fit(data, variance=0.5, max_components=150).n_components == PCA.fit(data, variance=0.5).n_components


def test_small_but_real_components_are_kept_in_float32():
    # one strong direction and 59 with ~2e-4 of its variance, in a wide float32 matrix:
    # all real, and needed for 99.9 %
    scales = torch.cat([torch.ones(1), torch.full((59,), 0.015)])
    data = (torch.randn(400, 60) * scales) @ torch.linalg.qr(torch.randn(3000, 60)).Q.T
    pca = PCA.fit(data, variance=0.999)
    assert float(pca.explained_variance_ratio.sum()) >= 0.999


def test_project_instance_batch_and_forward():
    data = _data()
    pca = PCA.fit(data, n_components=4)
    b = pca.project(data[:6].view(2, 3, -1))
    assert b.shape == (2, 3, 4)
    assert torch.allclose(b.view(6, 4), pca(data[:6]))
    assert torch.allclose(pca.instance(torch.zeros(4, dtype=torch.float64)), data.mean(0))
    assert torch.allclose(pca.project(pca.instance(b)), b, atol=1e-12)


def test_mahalanobis_known_values():
    data = _data()
    pca = PCA.fit(data, n_components=3)
    lam = pca.eigenvalues
    b = torch.stack(
        [
            lam.sqrt() * torch.tensor([1.0, 0, 0], dtype=torch.float64),
            torch.tensor([0.0, 0, 2], dtype=torch.float64) * lam.sqrt(),
        ]
    )
    assert torch.allclose(pca.mahalanobis(b), torch.tensor([1.0, 2.0], dtype=torch.float64))
    assert torch.allclose(pca.mahalanobis(b, squared=True), torch.tensor([1.0, 4.0], dtype=torch.float64))
    # and the distance of the data to its mean matches the covariance-inverse form
    x = (data - data.mean(0)).numpy()
    cov = (pca.components.numpy().T * lam.numpy()) @ pca.components.numpy()
    ref = np.einsum("nd,de,ne->n", x, np.linalg.pinv(cov), x)
    assert np.allclose(pca.mahalanobis(pca.project(data), squared=True).numpy(), ref)


def test_float32_default_and_float64_agree():
    data = _data()
    p32 = PCA.fit(data.float(), n_components=3)
    p64 = PCA.fit(data, n_components=3)
    assert p32.components.dtype == torch.float32
    assert torch.allclose(p32.eigenvalues.double(), p64.eigenvalues, rtol=1e-4)
    assert _subspace_distance(p32.components.double(), p64.components) < 1e-4
    assert p64.to(torch.float32).mean.dtype == torch.float32


def test_state_dict_round_trip():
    pca = PCA.fit(_data(), variance=0.9)
    loaded = PCA.from_state(pca.state_dict())
    for name, value in pca.state_dict().items():
        # bitwise is the contract: a round trip restores the buffers exactly (the same ops, the same bits)
        assert torch.equal(loaded.state_dict()[name], value)
    empty = PCA.empty(dtype=torch.float32)
    empty.load_state_dict(pca.state_dict())  # resized, values cast to the receiver's dtype
    assert empty.n_components == pca.n_components and empty.mean.dtype == torch.float32
    # through torch.save with weights_only=True
    import io

    buf = io.BytesIO()
    torch.save(pca.state_dict(), buf)
    buf.seek(0)
    again = PCA.from_state(torch.load(buf, weights_only=True))
    assert torch.equal(again.components, pca.components)


def test_gradients_flow_through_instance():
    pca = PCA.fit(_data(), n_components=3)
    b = torch.randn(2, 3, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(pca.instance, (b,))
    assert torch.autograd.gradcheck(lambda v: pca.mahalanobis(v), (b,))


def test_degenerate_and_bad_input():
    with pytest.raises(FitError, match="at least 2 samples"):
        PCA.fit(torch.randn(1, 5))
    with pytest.raises(FitError, match="cannot fit 5 components to 4 samples"):
        PCA.fit(torch.randn(4, 10), n_components=5)
    with pytest.raises(InputError, match="NaN"):
        PCA.fit(torch.tensor([[1.0, float("nan")], [0.0, 1.0]]))
    with pytest.raises(InputError, match="data must have shape"):
        PCA.fit(torch.randn(4, 3, 2))
    with pytest.raises(InputError, match="floating point"):
        PCA.fit(torch.ones(4, 3, dtype=torch.long))
    with pytest.raises(InputError, match="variance"):
        PCA.fit(torch.randn(4, 3), variance=1.5)
    pca = PCA.fit(torch.randn(10, 4), n_components=2)
    with pytest.raises(InputError, match=r"x must have shape \(\.\.\., 4\)"):
        pca.project(torch.randn(3, 5))
    # constant data: no direction has variance, so nothing is kept (and nothing is NaN)
    flat = PCA.fit(torch.ones(6, 3))
    assert flat.n_components == 0
    assert torch.equal(flat.reconstruct(torch.ones(2, 3)), torch.ones(2, 3))
    assert torch.equal(flat.mahalanobis(torch.zeros(2, 0)), torch.zeros(2))
    # rank-deficient data with variance=1 keeps only the real directions
    low = PCA.fit(torch.randn(20, 2, dtype=torch.float64) @ torch.randn(2, 6, dtype=torch.float64), variance=1.0)
    assert low.n_components == 2
    assert bool(torch.isfinite(low.mahalanobis(torch.ones(2, dtype=torch.float64))))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rounding_noise_is_no_variance(dtype):
    """Constant data with a few ulps of rounding noise (as an interpolated flat image gives): no
    component, while a real direction of 1e-4 of the data's size on the same data is kept."""
    g = torch.Generator().manual_seed(0)
    flat = torch.full((20, 100), 128 / 255, dtype=dtype)
    ulps = torch.randint(-8, 9, (20, 100), generator=g).to(dtype) * torch.finfo(dtype).eps / 2
    noisy = flat + ulps
    assert noisy.unique().numel() > 10 and PCA.fit(noisy).n_components == 0
    assert PCA.fit(noisy, variance=1.0).n_components == 0
    real = noisy + 1e-4 * torch.randn(20, 1, generator=g, dtype=dtype) * torch.randn(1, 100, generator=g, dtype=dtype)
    assert PCA.fit(real).n_components == 1


def test_dtype_mismatch_is_an_input_error():
    pca = PCA.fit(torch.randn(10, 4))
    with pytest.raises(InputError, match="x is torch.float64 but the PCA model is torch.float32"):
        pca.project(torch.randn(3, 4, dtype=torch.float64))
    with pytest.raises(InputError, match="b is torch.float64 but the PCA model is torch.float32"):
        pca.instance(torch.zeros(3, pca.n_components, dtype=torch.float64))
    assert pca.double().project(torch.randn(3, 4, dtype=torch.float64)).dtype == torch.float64
