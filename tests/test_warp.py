"""Tests of facetorch.appearance.warp against brute force, analytic warps, kornia and scikit-image."""

from __future__ import annotations

import copy
import math
import warnings

import numpy as np
import pytest
import torch
from kornia.geometry.transform import remap, warp_affine
from scipy.ndimage import binary_erosion
from scipy.spatial import Delaunay
from skimage.transform import PiecewiseAffineTransform, warp

from facetorch.appearance.warp import (
    FromReference,
    PiecewiseAffineWarp,
    ReferenceFrame,
    ToReference,
    from_reference,
    piecewise_affine_warp,
    rasterize,
    to_reference,
    triangulate,
)
from facetorch.appearance.warp import barycentric as barycentric_of
from facetorch.errors import InputError, ModelFileError

# a small face-like outline: a ring of 10 points around 3 inner ones (well-conditioned Delaunay)
_ANGLES = torch.arange(10, dtype=torch.float64) * (2 * math.pi / 10)
SHAPE = torch.cat(
    [
        torch.stack([14 * torch.cos(_ANGLES), 17 * torch.sin(_ANGLES)], 1),
        torch.tensor([[-5.0, -4.0], [5.5, -3.5], [0.3, 6.2]], dtype=torch.float64),
    ]
)


def smooth_images(batch: int, channels: int, height: int, width: int, dtype=torch.float64) -> torch.Tensor:
    """Low-frequency images (bilinear resampling of them is nearly exact)."""
    y, x = torch.meshgrid(torch.arange(height, dtype=dtype), torch.arange(width, dtype=dtype), indexing="ij")
    phase = torch.rand(batch, channels, 1, 1, dtype=dtype) * 6
    return 0.5 + 0.25 * torch.sin(x / 7 + phase) * torch.cos(y / 9 - phase)


def similarity(points: torch.Tensor, angle: float, scale: float, shift: tuple[float, float]) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    rot = scale * torch.tensor([[c, -s], [s, c]], dtype=points.dtype)
    return points @ rot.T + torch.tensor(shift, dtype=points.dtype)


def barycentric(points: torch.Tensor, triangles: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """Brute force: λ of every pixel centre in every triangle, (H·W, M, 3), float64."""
    h, w = size
    y, x = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    p = torch.stack([x.flatten(), y.flatten()], 1)[:, None, :]  # (P, 1, 2)
    v = points.double()[triangles]  # (M, 3, 2)
    d1, d2, dp = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0], p - v[:, 0]
    det = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
    l1 = (dp[..., 0] * d2[:, 1] - dp[..., 1] * d2[:, 0]) / det
    l2 = (d1[:, 0] * dp[..., 1] - d1[:, 1] * dp[..., 0]) / det
    return torch.stack([1 - l1 - l2, l1, l2], -1)


@pytest.fixture
def frame() -> ReferenceFrame:
    return ReferenceFrame.from_shape(SHAPE).double()


# ------------------------------------------------------------------ triangulation and frame


def test_triangulate_is_delaunay_with_positive_orientation() -> None:
    points = torch.rand(30, 2, dtype=torch.float64) * 50
    tri = triangulate(points)
    assert {tuple(sorted(t)) for t in tri.tolist()} == {
        tuple(sorted(t)) for t in Delaunay(points.numpy()).simplices.tolist()
    }
    v = points[tri]
    area2 = (v[:, 1, 0] - v[:, 0, 0]) * (v[:, 2, 1] - v[:, 0, 1]) - (v[:, 1, 1] - v[:, 0, 1]) * (
        v[:, 2, 0] - v[:, 0, 0]
    )
    assert bool((area2 > 0).all())


def test_triangulate_rejects_too_few_or_collinear_points() -> None:
    with pytest.raises(InputError, match="at least 3"):
        triangulate(torch.zeros(2, 2))
    with pytest.raises(InputError, match="collinear"):
        triangulate(torch.tensor([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]))
    with pytest.raises(InputError, match="NaN"):
        triangulate(torch.tensor([[0.0, 0.0], [1.0, float("nan")], [2.0, 0.0]]))


def test_from_shape_places_the_mean_shape_at_the_margin(frame: ReferenceFrame) -> None:
    pts = frame.points
    assert torch.allclose(pts.amin(0), torch.full((2,), 2.0, dtype=torch.float64))
    assert torch.allclose(pts - pts[0], SHAPE - SHAPE[0])  # translated only: unit scale kept
    h, w = frame.size
    assert (w, h) == tuple(int(math.ceil(float(m))) + 3 for m in pts.amax(0))
    assert frame.n_pixels == int(frame.mask.sum())


def test_frame_mask_and_barycentrics_match_brute_force(frame: ReferenceFrame) -> None:
    lam = barycentric(frame.points, frame.triangles, frame.size)
    strictly_inside = (lam > 1e-9).all(-1).any(-1)
    strictly_outside = ((lam < -1e-9).any(-1)).all(-1)
    mask = frame.mask.flatten()
    assert bool(mask[strictly_inside].all()) and not bool(mask[strictly_outside].any())
    # every mask pixel's triangle holds it, and its barycentrics are those of the brute force
    own = lam[frame.pixels, frame.pixel_triangle]
    assert bool((own > -1e-9).all())
    assert torch.allclose(frame.barycentric, own, atol=1e-10)
    # the interpolation matrix reproduces the pixel centres from the points
    w = frame.size[1]
    centres = torch.stack([frame.pixels % w, frame.pixels // w], 1).double()
    assert torch.allclose(frame.interpolation @ frame.points, centres, atol=1e-9)


def test_rasterize_claims_shared_edges_once() -> None:
    # integer vertices: many pixel centres lie exactly on edges
    pts = torch.tensor([[[0.0, 0.0], [8.0, 0.0], [0.0, 8.0], [8.0, 8.0], [4.0, 4.0]]])
    tri = triangulate(pts[0])
    index = rasterize(pts, tri, (10, 10))[0].flatten()
    lam = barycentric(pts[0], tri, (10, 10))
    inside_closed = (lam > -1e-12).all(-1)  # (P, M): every triangle holding the centre, edges included
    claimed = index >= 0
    # a claimed pixel is held by its triangle; every strictly-interior point of the square is claimed
    assert bool(inside_closed[claimed.nonzero().squeeze(1), index[claimed]].all())
    y, x = torch.meshgrid(torch.arange(10), torch.arange(10), indexing="ij")
    interior = ((x > 0) & (x < 8) & (y > 0) & (y < 8)).flatten()
    assert bool(claimed[interior].all())
    # top-left rule: the left and top sides are in, the right and bottom sides out
    grid = claimed.view(10, 10)
    assert bool(grid[0, :8].all()) and bool(grid[:8, 0].all())
    assert not bool(grid[8, :].any()) and not bool(grid[:, 8].any())


def test_rasterize_folded_shape_gives_each_pixel_one_triangle() -> None:
    pts = torch.tensor([[[0.0, 0.0], [10.0, 0.0], [0.0, 10.0], [12.0, 12.0]]], dtype=torch.float64)
    tri = torch.tensor([[0, 1, 2], [0, 1, 3]])  # the second overlaps the first
    index = rasterize(pts, tri, (14, 14))[0].flatten()
    lam = barycentric(pts[0], tri, (14, 14))
    strictly, closed = (lam > 1e-9).all(-1), (lam > -1e-9).all(-1)  # (P, 2)
    assert bool((index[strictly[:, 1]] == 1).all())  # the highest index wins the overlap
    assert bool((index[strictly[:, 0] & ~closed[:, 1]] == 0).all())
    assert bool((index[~closed.any(1)] == -1).all())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rasterize_equals_a_per_pixel_test_on_random_and_folded_shapes(seed: int) -> None:
    # brute force: a pixel centre belongs to the highest-index triangle whose three edge
    # functions are all positive (orientation made positive first); the random vertices put
    # no centre on an edge, so the top-left rule never decides, and centres within 1e-9 px of
    # an edge are left out all the same. Frames 1-3 move every vertex by up to 9 px: triangles
    # fold over each other and flip, and some vertices leave the (34, 38) image
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(24, 2, generator=g, dtype=torch.float64) * torch.tensor([44.0, 40.0]) - 3
    tri = triangulate(base)
    pts = base + torch.cat([torch.zeros(1, 24, 2), 18 * torch.rand(3, 24, 2, generator=g) - 9]).double()
    size = (34, 38)
    index = rasterize(pts, tri, size)
    y, x = torch.meshgrid(torch.arange(size[0]), torch.arange(size[1]), indexing="ij")
    p = torch.stack([x.flatten(), y.flatten()], 1).double()[:, None, None, :]  # (P, 1, 1, 2)
    overlaps = []
    for b in range(pts.shape[0]):
        v = pts[b][tri]  # (M, 3, 2)
        d = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]
        flip = (d[0][:, 0] * d[1][:, 1] - d[0][:, 1] * d[1][:, 0]) < 0
        v = torch.where(flip[:, None, None], v[:, [0, 2, 1]], v)
        a, e = v, v.roll(-1, 1) - v  # edge a -> a + e, (M, 3, 2)
        fn = e[..., 0] * (p[..., 1] - a[..., 1]) - e[..., 1] * (p[..., 0] - a[..., 0])  # (P, M, 3)
        clear = ((fn.abs() / e.norm(dim=-1)) > 1e-9).all(-1).all(-1)  # (P,)
        inside = (fn > 0).all(-1)  # (P, M)
        highest = torch.where(inside, torch.arange(tri.shape[0]), -1).amax(1)
        assert int(clear.sum()) > 0.95 * clear.numel()
        assert torch.equal(index[b].flatten()[clear], highest[clear])
        overlaps.append(int(inside.sum(1).max()))
    assert overlaps[0] == 1 and max(overlaps[1:]) >= 2  # frame 0 tiles the plane, the moved ones fold


# ------------------------------------------------------------------ warps against references


def test_identity_landmarks_give_the_identity_image(frame: ReferenceFrame) -> None:
    h, w = frame.size
    image = torch.rand(2, 3, h, w, dtype=torch.float64)
    pts = frame.points.expand(2, -1, -1)
    tex = to_reference(image, pts, frame)
    assert torch.allclose(tex, image * frame.mask, atol=1e-12)
    out, mask = piecewise_affine_warp(image, pts, pts, frame.triangles, (h, w))
    assert torch.equal(mask[0, 0], frame.mask) and torch.allclose(out, image * mask, atol=1e-12)


def test_to_reference_equals_kornia_remap_at_the_interpolated_positions(frame: ReferenceFrame) -> None:
    image = torch.rand(2, 3, 48, 56, dtype=torch.float64)
    lm = similarity(frame.points, 0.3, 1.2, (20.0, 3.0)).expand(2, -1, -1) + torch.randn(2, 13, 2, dtype=torch.float64)
    pos = frame.interpolation @ lm  # (B, P, 2)
    expected = remap(image, pos[:, None, :, 0], pos[:, None, :, 1], align_corners=True)[:, :, 0]
    assert torch.allclose(frame.vectorize(to_reference(image, lm, frame)), expected, atol=1e-12)


def test_converted_frame_warps_with_its_own_buffers() -> None:
    # the frame keeps derived matrices per dtype; converting it must not leave the old ones in use
    frame = ReferenceFrame.from_shape(SHAPE.float())
    image = torch.rand(1, 3, 48, 56, dtype=torch.float64)
    lm = similarity(frame.points.double(), 0.3, 1.2, (20.0, 3.0))[None]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # and building them says nothing
        to_reference(image, lm, frame)  # float64 images, float32 frame: weights read in float32
        frame.double()
        tex = to_reference(image, lm, frame)
        out, _ = from_reference(tex, lm, frame, (48, 56))
    pos = frame.interpolation @ lm
    expected = remap(image, pos[:, None, :, 0], pos[:, None, :, 1], align_corners=True)[:, :, 0]
    assert torch.allclose(frame.vectorize(tex), expected, atol=1e-12)
    fresh = ReferenceFrame(frame.points, frame.triangles, frame.size)  # float64 from the start
    # bitwise: the same float64 buffers and the same operations, so the same numbers
    assert torch.equal(out, from_reference(tex, lm, fresh, (48, 56))[0])
    copied = copy.deepcopy(frame)  # with its derived matrices built: they are not copied but rebuilt
    assert torch.equal(to_reference(image, lm, copied), tex)  # bitwise: the same buffers and operations
    assert torch.equal(from_reference(tex, lm, copied, (48, 56))[0], out)


def test_a_global_affine_map_is_reproduced(frame: ReferenceFrame) -> None:
    image = torch.rand(1, 2, 64, 64, dtype=torch.float64)
    affine = torch.tensor([[1.1, 0.25, 7.0], [-0.2, 0.9, 12.0]], dtype=torch.float64)
    src = frame.points @ affine[:, :2].T + affine[:, 2]  # the frame seen through the affine map
    # image → frame: pixel p samples the image at affine(p), which kornia's warp_affine computes with the inverse
    tex = to_reference(image, src[None], frame)
    inverse = torch.linalg.inv(torch.cat([affine, torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)]))[:2]
    expected = warp_affine(image, inverse[None], frame.size, align_corners=True)
    assert torch.allclose(tex, expected * frame.mask, atol=1e-10)
    # and the general warp from src to the frame points is the same map
    out, mask = piecewise_affine_warp(image, src[None], frame.points[None], frame.triangles, frame.size)
    assert torch.equal(mask[0, 0], frame.mask) and torch.allclose(out, tex, atol=1e-10)


def test_texture_image_texture_round_trip(frame: ReferenceFrame) -> None:
    tex = smooth_images(2, 3, *frame.size) * frame.mask
    lm = torch.stack(
        [similarity(frame.points, 0.2, 1.6, (10.0, 8.0)), similarity(frame.points, -0.1, 1.4, (14.0, 12.0))]
    )
    images, mask = from_reference(tex, lm, frame, (80, 80))
    # exact zero is the contract: pixels outside the mask are never written
    assert bool(mask.any()) and float(images[~mask.expand_as(images)].abs().max()) == 0.0
    back = to_reference(images, lm, frame)
    inner = torch.from_numpy(binary_erosion(frame.mask.numpy(), iterations=2))
    assert float((back - tex)[..., inner].abs().max()) < 2e-3


def test_from_reference_does_not_fade_at_the_hull(frame: ReferenceFrame) -> None:
    # a constant texture paints a constant image: the weights are renormalised over the mask
    tex = torch.full((1, 1, *frame.size), 0.7, dtype=torch.float64)
    lm = similarity(frame.points, 0.4, 1.7, (9.0, 15.0))[None]
    images, mask = from_reference(tex, lm, frame, (80, 80))
    assert torch.allclose(images[mask], torch.full_like(images[mask], 0.7), atol=1e-12)


@pytest.mark.parametrize("direction", ["to", "from"])
def test_agrees_with_scikit_image_inside_the_hull(frame: ReferenceFrame, direction: str) -> None:
    rng = np.random.default_rng(0)
    lm = similarity(frame.points, 0.15, 1.5, (11.0, 6.0)) + torch.from_numpy(rng.normal(0, 0.2, (13, 2)))
    ref = frame.points.numpy()
    if direction == "to":
        image = torch.rand(1, 3, 70, 72, dtype=torch.float64)
        ours = to_reference(image, lm[None], frame)[0]
        mask = frame.mask.numpy()
        tform = PiecewiseAffineTransform.from_estimate(ref, lm.numpy())  # frame → image
        shape = frame.size
    else:
        image = torch.rand(1, 3, *frame.size, dtype=torch.float64) * frame.mask
        # scikit-image re-triangulates the destination: make sure it is the same triangulation
        assert {tuple(sorted(t)) for t in triangulate(lm).tolist()} == {
            tuple(sorted(t)) for t in frame.triangles.tolist()
        }
        out, m = piecewise_affine_warp(image, frame.points[None], lm[None], frame.triangles, (70, 72))
        ours, mask = out[0], m[0, 0].numpy()
        tform = PiecewiseAffineTransform.from_estimate(lm.numpy(), ref)  # image → frame
        shape = (70, 72)
    theirs = warp(image[0].permute(1, 2, 0).numpy(), tform, output_shape=shape, order=1, mode="constant", cval=0.0)
    inner = binary_erosion(mask, iterations=1)
    assert inner.sum() > 200
    assert np.abs(ours.permute(1, 2, 0).numpy() - theirs)[inner].max() < 1e-9


def test_batch_equals_stacked_singles(frame: ReferenceFrame) -> None:
    batch = 11  # more than one block of frames
    images = torch.rand(batch, 2, 60, 60, dtype=torch.float64)
    poses = torch.rand(batch, 2, dtype=torch.float64)
    lm = torch.stack([similarity(frame.points, float(a) - 0.5, 1.1 + 0.4 * float(s), (10.0, 9.0)) for a, s in poses])
    lm = lm + 0.3 * torch.randn_like(lm)
    tex = to_reference(images, lm, frame)
    singles = torch.cat([to_reference(images[b : b + 1], lm[b : b + 1], frame) for b in range(batch)])
    assert torch.allclose(tex, singles, atol=1e-12)
    out, mask = from_reference(tex, lm, frame, (60, 60))
    pairs = [from_reference(tex[b : b + 1], lm[b : b + 1], frame, (60, 60)) for b in range(batch)]
    assert torch.allclose(out, torch.cat([p[0] for p in pairs]), atol=1e-12)
    assert torch.equal(mask, torch.cat([p[1] for p in pairs]))
    # gradients flow through the blocks
    lm.requires_grad_(True)
    from_reference(tex, lm, frame, (60, 60))[0].sum().backward()
    assert bool(torch.isfinite(lm.grad).all()) and bool((lm.grad.abs().sum((1, 2)) > 0).all())


def test_the_numpy_and_the_autograd_sampling_grids_agree(frame: ReferenceFrame) -> None:
    # without a landmark gradient the maps and the sampling grid are computed in NumPy, with one
    # in tensors: the same positions, on plain and on folded destinations (the fallback raster)
    tex = smooth_images(3, 2, *frame.size)
    lm = torch.stack([similarity(frame.points, 0.1 * b, 1.2, (8.0, 6.0)) for b in range(3)])
    lm[2, 10] = lm[2, 2] + 0.6 * (lm[2, 2] - lm[2, 10])  # folds frame 2 over itself
    plain, mask = from_reference(tex, lm, frame, (60, 64))
    traced, traced_mask = from_reference(tex, lm.clone().requires_grad_(True), frame, (60, 64))
    assert torch.equal(mask, traced_mask) and bool(mask.any())
    assert torch.allclose(plain, traced.detach(), atol=1e-12, rtol=0)
    src = similarity(frame.points, -0.1, 0.9, (3.0, 2.0)).expand(3, -1, -1)
    image = smooth_images(3, 1, 50, 50)
    plain, _ = piecewise_affine_warp(image, src, lm, frame.triangles, (60, 64))
    traced, _ = piecewise_affine_warp(image, src.clone().requires_grad_(True), lm, frame.triangles, (60, 64))
    assert torch.allclose(plain, traced.detach(), atol=1e-12, rtol=0)


def test_folded_warp_samples_each_pixel_through_its_own_triangle(frame: ReferenceFrame) -> None:
    # brute force: every covered pixel samples at Σ λ_a(p; dst_k) src_{k,a} for the triangle k
    # rasterize gives it, including where the folded destination overlaps itself
    dst = similarity(frame.points, 0.2, 1.3, (9.0, 7.0))
    dst[10] = dst[2] + 0.6 * (dst[2] - dst[10])  # an inner point pulled out across the ring: triangles flip
    src = similarity(frame.points, -0.1, 1.1, (6.0, 5.0))
    v = dst[frame.triangles]
    flipped = (
        (v[:, 1, 0] - v[:, 0, 0]) * (v[:, 2, 1] - v[:, 0, 1]) - (v[:, 1, 1] - v[:, 0, 1]) * (v[:, 2, 0] - v[:, 0, 0])
    ) < 0
    assert bool(flipped.any())
    image = smooth_images(1, 2, 50, 50)
    out, mask = piecewise_affine_warp(image, src[None], dst[None], frame.triangles, (56, 56))
    index = rasterize(dst[None], frame.triangles, (56, 56))[0].flatten()
    assert torch.equal(mask.flatten(), index >= 0)
    lam = barycentric(dst, frame.triangles, (56, 56))  # (P, M, 3)
    covered = (index >= 0).nonzero().squeeze(1)
    own = lam[covered, index[covered]]  # (Q, 3)
    pos = (own[:, :, None] * src[frame.triangles[index[covered]]]).sum(1)  # (Q, 2)
    expected = remap(image, pos[None, None, :, 0], pos[None, None, :, 1], align_corners=True)[0, :, 0]
    assert torch.allclose(out.flatten(2)[0][:, covered], expected, atol=1e-10)
    # more pixel-triangle claims than covered pixels: the fold is real
    claims = ((lam > 1e-9).all(-1)).sum(1)
    assert int(claims.max()) >= 2


# ------------------------------------------------------------------ gradients


def test_gradcheck_to_reference() -> None:
    small = ReferenceFrame.from_shape(SHAPE[:6] * 0.3, margin=1).double()
    image = torch.rand(2, 2, 14, 14, dtype=torch.float64, requires_grad=True)
    lm = similarity(small.points, 0.2, 1.1, (1.3, 0.7)).expand(2, -1, -1) + 0.2 * torch.randn(
        2, 6, 2, dtype=torch.float64
    )
    lm.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda i, p: to_reference(i, p, small), (image, lm), fast_mode=True)


def test_gradcheck_from_reference_and_the_general_warp() -> None:
    small = ReferenceFrame.from_shape(SHAPE[:6] * 0.3, margin=1).double()
    batch = 10  # more than one block of frames
    tex = torch.rand(batch, 2, *small.size, dtype=torch.float64, requires_grad=True)
    lm = similarity(small.points, 0.3, 1.2, (1.1, 1.4)).expand(batch, -1, -1) + 0.2 * torch.randn(
        batch, 6, 2, dtype=torch.float64
    )
    lm.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda t, p: from_reference(t, p, small, (14, 14))[0], (tex, lm), fast_mode=True)
    src = (small.points[None] + 0.3 * torch.randn(batch, 6, 2, dtype=torch.float64)).requires_grad_(True)
    image = torch.rand(batch, 1, *small.size, dtype=torch.float64, requires_grad=True)

    def warp_(i, s, d):
        return piecewise_affine_warp(i, s, d, small.triangles, (14, 14))[0]

    assert torch.autograd.gradcheck(warp_, (image, src, lm), fast_mode=True)


def test_landmark_gradient_is_nonzero_and_finite(frame: ReferenceFrame) -> None:
    tex = smooth_images(1, 1, *frame.size)
    lm = similarity(frame.points, 0.1, 1.4, (10.0, 10.0))[None].requires_grad_(True)
    out, _ = from_reference(tex, lm, frame, (70, 70))
    out.square().sum().backward()
    assert torch.isfinite(lm.grad).all() and float(lm.grad.abs().sum()) > 0


# ------------------------------------------------------------------ state, modules, dtypes


def test_state_dict_round_trips(frame: ReferenceFrame) -> None:
    copy = ReferenceFrame.from_state_dict(frame.state_dict())
    for name in ("points", "triangles", "mask", "pixels", "pixel_triangle", "barycentric", "interpolation"):
        assert torch.equal(getattr(copy, name), getattr(frame, name)), name
    # a frame of the same shapes but other points rebuilds its derived buffers on load
    other = ReferenceFrame(frame.points + 0.01, frame.triangles, frame.size).double()
    other.load_state_dict(frame.state_dict())
    assert torch.equal(other.interpolation, frame.interpolation)
    bad = frame.state_dict()
    bad["mask"] = ~bad["mask"]
    with pytest.raises(ModelFileError, match="inconsistent"):
        ReferenceFrame.from_state_dict(bad)
    assert set(frame.state_dict()) == {"points", "triangles", "mask"}


def test_float32_default_and_modules_match_functions(frame: ReferenceFrame) -> None:
    f32 = ReferenceFrame.from_shape(SHAPE.float())
    assert f32.interpolation.dtype == torch.float32
    images = torch.rand(2, 3, 50, 50)
    lm = similarity(f32.points, 0.2, 1.3, (8.0, 6.0)).expand(2, -1, -1).contiguous()
    tex = ToReference(f32)(images, lm)
    # bitwise: the module and the function run the same ops on the same float32 buffers
    assert tex.dtype == torch.float32 and torch.equal(tex, to_reference(images, lm, f32))
    assert torch.allclose(tex.double(), to_reference(images.double(), lm.double(), f32.double()), atol=1e-5)
    out, mask = FromReference(f32, (50, 50))(tex, lm)
    ref_out, ref_mask = from_reference(tex, lm, f32, (50, 50))
    assert torch.equal(out, ref_out) and torch.equal(mask, ref_mask)
    pw = PiecewiseAffineWarp(f32.triangles, (50, 50))
    assert torch.equal(pw(images, lm, lm)[0], piecewise_affine_warp(images, lm, lm, f32.triangles, (50, 50))[0])


def test_vectorize_round_trip(frame: ReferenceFrame) -> None:
    tex = torch.rand(2, 3, *frame.size, dtype=torch.float64)
    vec = frame.vectorize(tex)
    assert vec.shape == (2, 3, frame.n_pixels)
    assert torch.equal(frame.unvectorize(vec), tex * frame.mask)


# ------------------------------------------------------------------ bad input


def test_landmarks_outside_the_image_read_zeros_or_the_border(frame: ReferenceFrame) -> None:
    image = torch.rand(1, 1, 20, 20, dtype=torch.float64) + 0.5
    far = frame.points[None] + 500.0
    assert float(to_reference(image, far, frame).abs().max()) == 0.0
    border = to_reference(image, far, frame, padding_mode="border")
    assert torch.allclose(border[..., frame.mask], image[0, 0, -1, -1].expand(frame.n_pixels))
    # the whole shape off the output: nothing covered, no NaN
    out, mask = from_reference(torch.rand(1, 1, *frame.size, dtype=torch.float64), far, frame, (20, 20))
    assert not bool(mask.any()) and float(out.abs().max()) == 0.0
    huge = frame.points[None] * 1e12
    out, mask = from_reference(torch.rand(1, 1, *frame.size, dtype=torch.float64), huge, frame, (20, 20))
    assert bool(torch.isfinite(out).all())


def test_degenerate_destination_triangles_are_finite(frame: ReferenceFrame) -> None:
    lm = similarity(frame.points, 0.0, 1.5, (5.0, 5.0))[None].clone()
    lm[0, 10:] = lm[0, 0]  # collapse the inner points onto one ring point: zero-area triangles
    lm.requires_grad_(True)
    out, _ = from_reference(torch.rand(1, 1, *frame.size, dtype=torch.float64), lm, frame, (60, 60))
    out.sum().backward()
    assert bool(torch.isfinite(out).all()) and bool(torch.isfinite(lm.grad).all())
    image = torch.rand(1, 1, 60, 60, dtype=torch.float64)
    tex = to_reference(image, lm.detach(), frame)
    assert bool(torch.isfinite(tex).all())


def test_bad_inputs_raise_input_errors(frame: ReferenceFrame) -> None:
    image = torch.rand(1, 3, 40, 40, dtype=torch.float64)
    lm = frame.points[None]
    with pytest.raises(InputError, match=r"landmarks must have shape \(B, N, 2\)"):
        to_reference(image, lm[0], frame)
    with pytest.raises(InputError, match="points, expected 13"):
        to_reference(image, lm[:, :5], frame)
    with pytest.raises(InputError, match="batch"):
        to_reference(image, lm.expand(2, -1, -1), frame)
    with pytest.raises(InputError, match="images must have shape"):
        to_reference(image[0], lm, frame)
    with pytest.raises(InputError, match="NaN"):
        to_reference(image, torch.full_like(lm, float("nan")), frame)
    # a non-finite pixel the warp reads is refused; one it does not read changes nothing
    read_y, read_x = divmod(int(frame.pixels[frame.n_pixels // 2]), frame.size[1])
    unread = (39, 39)  # the frame is 38 × 33: beyond its pixels and their bilinear neighbours
    for value in (float("nan"), float("inf")):
        bad = image.clone()
        bad[0, 1, read_y, read_x] = value
        with pytest.raises(InputError, match="images holds 1 NaN or infinite"):
            to_reference(bad, lm, frame)
        bad = image.clone()
        bad[0, 1, unread[0], unread[1]] = value
        assert torch.equal(to_reference(bad, lm, frame), to_reference(image, lm, frame))
    with pytest.raises(InputError, match="floating-point"):
        to_reference(image.to(torch.uint8), lm, frame)
    with pytest.raises(InputError, match="textures must have shape"):
        from_reference(image, lm, frame, (40, 40))
    with pytest.raises(InputError, match="size"):
        from_reference(torch.rand(1, 3, *frame.size), lm, frame, (40, 0))
    with pytest.raises(InputError, match="padding_mode"):
        to_reference(image, lm, frame, padding_mode="reflection")
    with pytest.raises(InputError, match="triangles index"):
        piecewise_affine_warp(image, lm, lm, frame.triangles + 20, (40, 40))
    with pytest.raises(InputError, match="zero area"):
        ReferenceFrame(
            torch.tensor([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [0.0, 3.0]]), torch.tensor([[0, 1, 2], [0, 2, 3]]), (5, 5)
        )
    with pytest.raises(InputError, match="texture vector"):
        frame.unvectorize(torch.zeros(1, 3, frame.n_pixels + 1))


def test_barycentric_solves_the_triangles_linear_system_and_marks_degenerate_ones_outside() -> None:
    g = torch.Generator().manual_seed(5)
    vertices = torch.rand(50, 3, 2, generator=g, dtype=torch.float64) * 100
    points = torch.rand(50, 2, generator=g, dtype=torch.float64) * 100
    lam = barycentric_of(points, vertices)
    # the independent reference: [v_0 v_1 v_2; 1 1 1] λ = [p; 1], solved by LAPACK
    system = torch.cat([vertices.transpose(1, 2), torch.ones(50, 1, 3, dtype=torch.float64)], 1)
    want = torch.linalg.solve(system, torch.cat([points, torch.ones(50, 1, dtype=torch.float64)], 1))
    torch.testing.assert_close(lam, want, rtol=0, atol=1e-9)
    flat = torch.tensor([[[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]], dtype=torch.float64)  # collinear: no area
    outside = barycentric_of(torch.tensor([[1.0, 1.0]], dtype=torch.float64), flat)
    assert bool(torch.isfinite(outside).all()) and float(outside.amin()) < -1
