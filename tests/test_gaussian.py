"""core.gaussian against torch.distributions, direct inverse-covariance formulas and weighted moments."""

from __future__ import annotations

import math

import pytest
import torch

from facetorch.core import gaussian
from facetorch.core.gaussian import cholesky, gaussian_log_prob, gaussian_mstep, mahalanobis, whitening
from facetorch.errors import InputError

F64 = torch.float64


def random_gaussians(k: int, d: int, generator: torch.Generator, spread: float = 3.0):
    means = spread * torch.randn(k, d, generator=generator, dtype=F64)
    a = torch.randn(k, d, d, generator=generator, dtype=F64) / math.sqrt(d)
    return means, a @ a.mT + 0.2 * torch.eye(d, dtype=F64)


def direct_mahalanobis(x: torch.Tensor, means: torch.Tensor, covars: torch.Tensor) -> torch.Tensor:
    """(N, K) (x − μ_k)ᵀ Σ_k⁻¹ (x − μ_k) by explicit inverses, one state at a time."""
    return torch.stack(
        [((x - mu) @ torch.linalg.inv(cov) * (x - mu)).sum(-1) for mu, cov in zip(means, covars, strict=True)], -1
    )


def test_mahalanobis_matches_direct_inverses_and_the_log_density(monkeypatch: pytest.MonkeyPatch) -> None:
    g = torch.Generator().manual_seed(1)
    means, covars = random_gaussians(6, 4, g)
    x = means[torch.randint(6, (300,), generator=g)] + torch.randn(300, 4, generator=g, dtype=F64)
    ref = direct_mahalanobis(x, means, covars)
    monkeypatch.setattr(gaussian, "_BLOCK", 11 * 14)  # several blocks of 11 frames (14 monomials each)
    torch.testing.assert_close(mahalanobis(x, means, cholesky(covars)), ref, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(mahalanobis(x.view(3, 100, 4), means, cholesky(covars)), ref.view(3, 100, 6))
    # the log density is −½ (D log 2π + log|Σ| + d²)
    log_det = torch.logdet(covars)
    torch.testing.assert_close(gaussian_log_prob(x, means, covars), -0.5 * (4 * math.log(2 * math.pi) + log_det + ref))


def test_whitening_turns_mahalanobis_into_euclidean_distances() -> None:
    g = torch.Generator().manual_seed(2)
    means, covars = random_gaussians(3, 5, g)
    w = whitening(cholesky(covars))
    torch.testing.assert_close(w @ w.mT, torch.linalg.inv(covars), rtol=1e-10, atol=1e-10)
    x = torch.randn(40, 5, generator=g, dtype=F64)
    for k in range(3):
        torch.testing.assert_close(((x - means[k]) @ w[k]).square().sum(-1), direct_mahalanobis(x, means, covars)[:, k])


def test_mahalanobis_and_cholesky_check_their_arguments() -> None:
    eye = torch.eye(2).expand(2, 2, 2)
    with pytest.raises(InputError, match=r"means must have shape \(K, 3\)|x must have shape"):
        mahalanobis(torch.zeros(4, 3), torch.zeros(2, 2), eye)
    with pytest.raises(InputError, match=r"chol must have shape \(2, 2, 2\)"):
        mahalanobis(torch.zeros(4, 2), torch.zeros(2, 2), torch.eye(2)[None])
    with pytest.raises(InputError, match=r"covars\[1\] is not positive definite"):
        cholesky(torch.stack([torch.eye(2), torch.zeros(2, 2)]))
    with pytest.raises(InputError, match="share a dtype"):
        mahalanobis(torch.zeros(4, 2, dtype=F64), torch.zeros(2, 2), eye)


def test_gaussian_log_prob_matches_torch_distributions(monkeypatch: pytest.MonkeyPatch) -> None:
    g = torch.Generator().manual_seed(4)
    means, covars = random_gaussians(5, 3, g)
    x = 100 + torch.randn(2, 40, 3, generator=g, dtype=F64)  # far from the origin: centring matters
    means = means + 100
    ref = torch.distributions.MultivariateNormal(means, covars).log_prob(x[..., None, :])
    monkeypatch.setattr(gaussian, "_BLOCK", 7 * 9)  # several blocks of 7 frames (9 monomials each)
    torch.testing.assert_close(gaussian_log_prob(x, means, covars), ref)
    torch.testing.assert_close(
        gaussian_log_prob(x.float(), means.float(), covars.float()), ref.float(), atol=1e-3, rtol=1e-4
    )
    with pytest.raises(InputError, match=r"covars\[2\] is not positive definite"):
        gaussian_log_prob(x, means, covars.index_fill(0, torch.tensor([2]), 0.0))
    # differentiable (through its own unblocked branch, which must give the same values)
    inputs = (
        x[0, :4].clone().requires_grad_(),
        means[:2].clone().requires_grad_(),
        covars[:2].clone().requires_grad_(),
    )
    torch.testing.assert_close(gaussian_log_prob(*inputs), ref[0, :4, :2], rtol=1e-12, atol=0)

    def sym(x, m, c):
        return gaussian_log_prob(x, m, (c + c.mT) / 2)

    assert torch.autograd.gradcheck(sym, inputs)


def test_gaussian_log_prob_float32_on_ill_conditioned_states() -> None:
    """Narrow states (covariance eigenvalues down to 1e-3, the floor's regime) far from the origin:
    where a state competes for a frame, the float32 densities are as close to float64 as those of
    torch.distributions (which whitens by Cholesky) are."""
    g = torch.Generator().manual_seed(12)
    k, d = 6, 5
    q = torch.linalg.qr(torch.randn(k, d, d, generator=g, dtype=F64))[0]
    covars = (q * torch.logspace(0, -3, d, dtype=F64)) @ q.mT
    means = 50 + 3 * torch.randn(k, d, generator=g, dtype=F64)
    pick = torch.randint(k, (800,), generator=g)
    x = means[pick] + torch.tensor([0.3, 0.03], dtype=F64).repeat(400)[:, None] * torch.randn(
        800, d, generator=g, dtype=F64
    )
    ref = torch.distributions.MultivariateNormal(means, covars).log_prob(x[:, None])
    peer = torch.distributions.MultivariateNormal(means.float(), covars.float()).log_prob(x.float()[:, None])
    ours = gaussian_log_prob(x.float(), means.float(), covars.float())
    competing = ref >= ref.amax(1, keepdim=True) - 50
    peer_err = (peer.double() - ref)[competing].abs().max()
    assert float((ours.double() - ref)[competing].abs().max()) <= 4 * float(peer_err) + 1e-3
    torch.testing.assert_close(gaussian_log_prob(x, means, covars), ref, rtol=1e-10, atol=1e-10)


def test_gaussian_mstep_weighted_estimates_and_floor() -> None:
    g = torch.Generator().manual_seed(5)
    x = torch.randn(500, 3, generator=g, dtype=F64) * torch.tensor([1.0, 10.0, 0.1], dtype=F64)
    w = torch.rand(500, 4, generator=g, dtype=F64)
    w[:, 3] = 0  # an empty state gets the pooled estimate
    means, covars = gaussian_mstep(x, w, covar_floor=0.0)
    for k in range(3):
        mean = (w[:, k : k + 1] * x).sum(0) / w[:, k].sum()
        cov = ((x - mean).T * w[:, k]) @ (x - mean) / w[:, k].sum()
        torch.testing.assert_close(means[k], mean)
        torch.testing.assert_close(covars[k], cov)
    row = w.sum(1)
    torch.testing.assert_close(means[3], (row[:, None] * x).sum(0) / row.sum())
    torch.testing.assert_close(covars[3], torch.cov(x.T, correction=0, aweights=row))
    # the floor: Σ ⪰ 0.5 · diag(σ²), with σ² the feature variances
    one = torch.zeros(500, 1, dtype=F64)
    one[:5] = 1  # five frames: a singular scatter
    w = torch.cat([one, torch.ones_like(one)], 1)
    _, floored = gaussian_mstep(x, w, covar_floor=0.5)
    scale = torch.cov(x.T, correction=0, aweights=w.sum(1)).diagonal().sqrt()  # σ of the weighted frames
    assert float(torch.linalg.eigvalsh(floored[0] / scale / scale[:, None]).min()) >= 0.5 - 1e-9


def test_gaussian_mstep_diagonal_is_the_weighted_variances_floored() -> None:
    g = torch.Generator().manual_seed(6)
    x = torch.randn(400, 3, generator=g, dtype=F64) @ torch.tensor(
        [[1.0, 0.5, 0.0], [0.0, 2.0, 0.3], [0.0, 0.0, 0.2]], dtype=F64
    )
    w = torch.rand(400, 3, generator=g, dtype=F64)
    x[1:5] = x[0] + 1e-3 * x[1:5]  # state 2 holds five nearly equal frames: below the floor
    w[5:, 2] = 0
    means, covars = gaussian_mstep(x, w, covar_floor=0.3, diagonal=True)
    full_means, _ = gaussian_mstep(x, w, covar_floor=0.3)
    torch.testing.assert_close(means, full_means)
    unit = torch.cov(x.T, correction=0, aweights=w.sum(1)).diagonal()  # σ² of the weighted frames
    for k in range(3):
        var = (w[:, k : k + 1] * (x - means[k]).square()).sum(0) / w[:, k].sum()
        torch.testing.assert_close(covars[k], torch.diag(torch.maximum(var, 0.3 * unit)))
    torch.testing.assert_close(covars[2].diagonal(), 0.3 * unit)  # the floor reached
