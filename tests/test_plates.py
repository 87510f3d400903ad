"""Background plates: the similarity fit, the face placed at a plate's pose, calm stretches, a smooth sequence,
and a frame's own parameters rendered into itself (seam matching, detail)."""

from __future__ import annotations

import copy
import functools
import math

import kornia
import pytest
import torch

from facetorch.animation import render
from facetorch.animation.blend import (
    _jacobi,
    _membrane,
    bilinear_matrix,
    detail_layer,
    match_seam,
    ring_mask,
    seam_offsets,
)
from facetorch.animation.plates import (
    MOUTH_AGREEMENT,
    STABLE_POINTS,
    Plates,
    landmark_steps,
    mouth_agreement,
    on_plates,
    plate_pose,
)
from facetorch.animation.render import LOWER_FACE, NEAR_MOUTH, _keep_mask, _texture_alpha, render_chunks
from facetorch.appearance import hierarchy
from facetorch.appearance.hierarchy import Hierarchy
from facetorch.appearance.shape import similarity
from facetorch.appearance.warp import from_reference
from facetorch.errors import InputError
from facetorch.io.layout import mouth_opening
from facetorch.synthetic import make_corpus

DETAIL_SIGMA = 4.0
"""σ (px) of the detail layer kept (the pipeline's default)."""

PSNR_FLOOR_DB = 29.0
"""A frame's own parameters at its own pose on itself, seam-matched with its detail kept: measured
38.4-39.1 dB mean, 31.6-32.1 dB worst frame inside the face hull over corpus seeds 4-6 (96 px, 40
frames; 33.5-33.8 / 30.2-31.4 dB without the detail layer)."""


@pytest.fixture(scope="module")
def fitted():
    corpus = make_corpus(seconds=1.6, size=96, speaker=1, seed=4)
    model = Hierarchy.fit(corpus)
    return corpus, model, model.root.encode(corpus.frames, corpus.landmarks)


def _rotation(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s], [s, c]], dtype=torch.float64)


def test_similarity_inverts_a_known_transform_and_is_the_least_squares_fit():
    g = torch.Generator().manual_seed(0)
    source = torch.randn(3, 12, 2, generator=g, dtype=torch.float64) * 20
    scale, angle, shift = torch.tensor([0.7, 1.0, 1.9]), (-0.4, 0.0, 2.5), torch.tensor([[3.0, -1.0], [0, 0], [50, 7]])
    linear = torch.stack([s * _rotation(a) for s, a in zip(scale.tolist(), angle, strict=True)])
    target = source @ linear.transpose(-1, -2) + shift.double()[:, None]
    fit, t = similarity(source, target)
    assert torch.allclose(fit, linear, atol=1e-12) and torch.allclose(t, shift.double(), atol=1e-10)
    # with noise: a generic least-squares solve for (a, b, tx, ty), x' = a x − b y + tx, y' = b x + a y + ty
    noisy = target + torch.randn(target.shape, generator=g, dtype=torch.float64)
    fit, t = similarity(source, noisy)
    for i in range(3):
        x, y = source[i].unbind(-1)
        one, zero = torch.ones_like(x), torch.zeros_like(x)
        design = torch.cat([torch.stack([x, -y, one, zero], 1), torch.stack([y, x, zero, one], 1)])
        a, b, tx, ty = torch.linalg.lstsq(design, torch.cat([noisy[i, :, 0], noisy[i, :, 1]])).solution.tolist()
        assert torch.allclose(fit[i], torch.tensor([[a, -b], [b, a]], dtype=torch.float64), atol=1e-10)
        assert torch.allclose(t[i], torch.tensor([tx, ty], dtype=torch.float64), atol=1e-8)


def test_plate_pose_puts_a_shape_back_where_a_known_similarity_took_it(fitted):
    corpus, model, (c, _, _) = fitted
    root = model.root
    shape = root.appearance.decode_shape(c[:3]).double()
    root = copy.deepcopy(root).double()  # the fixture stays float32
    moved = torch.stack(
        [
            s * shape[i] @ _rotation(a).T + torch.tensor(u)
            for i, (s, a, u) in enumerate(
                [(0.8, 0.3, (40.0, 30.0)), (1.0, 0.0, (48.0, 50.0)), (1.3, -0.2, (45.0, 44.0))]
            )
        ]
    )
    rotation, translation = plate_pose(root, shape, moved)
    assert torch.allclose(root.place(shape, rotation, translation), moved, atol=1e-9)
    # on_plates: the stable points land on the plate's own, and the mouth stays where the similarity put it
    plate = moved.clone()
    plate[:, list(STABLE_POINTS)] += 0.5
    points, _, _ = on_plates(root, shape, plate)
    fitted_place = root.place(shape, *plate_pose(root, shape, plate))
    assert torch.allclose(points[:, list(STABLE_POINTS)], plate[:, list(STABLE_POINTS)], atol=1e-9)
    assert torch.allclose(points[:, 48:68], fitted_place[:, 48:68], atol=1e-9)


def _wandering_face(n: int, seed: int) -> torch.Tensor:
    """(n, 68, 2) landmarks of a head that sways about a rest pose (an AR(1) walk) and opens its mouth now and then."""
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(68, 2, generator=g) * 40 - 20
    noise = torch.randn(n, 3, generator=g) * torch.tensor([0.8, 0.8, 0.01])
    walk = torch.zeros(n, 3)
    for t in range(1, n):
        walk[t] = 0.95 * walk[t - 1] + noise[t]
    marks = torch.stack([(base @ _rotation(float(w[2])).float().T) + w[:2] + 60 for w in walk])
    opening = torch.sin(torch.arange(n) / 3.0).clamp_min(0) * 4
    marks[:, 57:60, 1] += opening[:, None]
    marks[:, 65:68, 1] += opening[:, None]
    return marks


def test_select_keeps_the_calmest_window_of_each_part():
    marks = _wandering_face(300, 1)
    frames = torch.zeros(300, 2, 2, 3, dtype=torch.uint8)
    usable = torch.cat([torch.arange(0, 140), torch.arange(150, 300)])  # a gap the stretches cannot span
    plates = Plates.select(frames, marks, usable, max_frames=96, stretch=24)
    assert plates.run_lengths.tolist() == [24] * 4 and len(plates) == 96
    opening = mouth_opening(marks.double())
    starts = [int(((marks == plates.landmarks[i]).all(-1).all(-1)).nonzero()[0]) for i in range(0, 96, 24)]
    ok = torch.zeros(300, dtype=torch.bool)
    ok[usable] = True
    bounds = torch.linspace(0, 300 - 24 + 1, 5).round().long().tolist()
    for s, a, b in zip(starts, bounds[:-1], bounds[1:], strict=True):
        candidates = [w for w in range(a, b) if bool(ok[w : w + 24].all())]
        best = min(candidates, key=lambda w: float(opening[w : w + 24].mean()))
        assert s == best  # brute force over the part's windows
        assert torch.equal(plates.landmarks[starts.index(s) * 24 :][:24], marks[s : s + 24])


def test_plates_store_their_frames_encoded_and_read_raw_version_6_state():
    corpus = make_corpus(seconds=1.2, size=64, seed=2)
    plates = Plates.select(corpus.frames, corpus.landmarks, torch.arange(30), max_frames=20, stretch=10)
    assert "frames" not in plates.state_dict() and plates.video.numel() < plates.frames.numel() / 10
    starts = [int(((corpus.landmarks == plates.landmarks[i]).all(-1).all(-1)).nonzero()[0]) for i in (0, 10)]
    raw = torch.cat([corpus.frames[s : s + 10] for s in starts])
    assert plates.frames.shape == raw.shape
    mse = (plates.frames.double() - raw.double()).square().mean()
    assert float(10 * torch.log10(255**2 / mse)) > 38.0  # test_video's floor of the codec
    loaded = Plates.empty()
    loaded.load_state_dict(plates.state_dict())
    assert torch.equal(loaded.frames, plates.frames)  # bitwise: the same stream decoded
    old = {k: v for k, v in plates.state_dict().items() if k not in ("video", "packets")}
    older = Plates.empty()
    older.load_state_dict({**old, "frames": raw})  # format versions 6 and 7: the frames raw
    assert torch.equal(older.video, plates.video) and torch.equal(older.frames, plates.frames)


def test_plate_faces_are_the_plates_encoded_once_per_node(fitted, monkeypatch):
    corpus, model, _ = fitted
    plates = Plates.select(corpus.frames, corpus.landmarks, torch.arange(40), max_frames=20, stretch=10)
    face = model.root
    expected = face.encode(plates.frames, plates.landmarks)
    monkeypatch.setattr(hierarchy, "_BATCH", 7)  # blocks of 7, 7 and 6 frames
    got = plates.faces(face)
    for g, e in zip(got, expected, strict=True):
        torch.testing.assert_close(g, e, atol=1e-5, rtol=1e-5)
    assert plates.faces(face) is got  # kept
    assert plates.faces(copy.deepcopy(face))[0] is not got[0]  # another node: encoded again
    other = Plates.select(corpus.frames, corpus.landmarks, torch.arange(20, 40), max_frames=20, stretch=10)
    assert not torch.equal(other.landmarks, plates.landmarks)
    plates.load_state_dict(other.state_dict())  # new frames: the kept faces go with the old ones
    torch.testing.assert_close(
        plates.faces(face)[0], face.encode(other.frames, other.landmarks)[0], atol=1e-5, rtol=1e-5
    )
    with pytest.raises(InputError, match="no background plates"):
        Plates.empty().faces(face)


@pytest.mark.parametrize("seed", [1, 2])
def test_the_plate_sequence_has_no_jump(seed):
    marks = _wandering_face(300, seed)
    plates = Plates.select(torch.zeros(300, 2, 2, 3, dtype=torch.uint8), marks, torch.arange(300))
    sequence = plates.sequence(400)
    assert sequence.shape == (400,) and 0 <= int(sequence.min()) and int(sequence.max()) < len(plates)
    steps = landmark_steps(plates.landmarks[sequence])
    recording = landmark_steps(marks)
    assert float(steps.max()) <= float(recording.max())
    # every step is either one along the recording (forward or back) or a cut within the threshold
    along = (sequence[1:] - sequence[:-1]).abs() == 1
    within = torch.tensor([int(a) // 48 == int(b) // 48 for a, b in zip(sequence[:-1], sequence[1:], strict=True)])
    assert bool((along & within).logical_or(steps <= plates.threshold).all())
    assert len(set((sequence // 48).tolist())) == 2  # both stretches are played
    assert plates.sequence(0).shape == (0,)


def _on_own_plates(fitted, chunk: int, lower_detail=None) -> tuple[torch.Tensor, torch.Tensor]:
    """Every fixture frame rendered at its own parameters over the seam path, on itself as the plate:
    the frames (N, H, W, 3) uint8 and the face's landmarks placed on them (N, 68, 2)."""
    corpus, model, codes = fitted
    shape = model.root.appearance.decode_shape(codes[0])
    points, rotation, translation = on_plates(model.root, shape, corpus.landmarks)
    chunks = render_chunks(
        model,
        *codes,
        corpus.frames,
        rotation,
        translation,
        background_index=torch.arange(corpus.n_frames),
        blend="seam",
        detail=DETAIL_SIGMA,
        landmarks=points,
        chunk=chunk,
        lower_detail=lower_detail,
    )
    return torch.cat(list(chunks)), points


def test_a_frame_rendered_at_its_own_parameters_on_itself_reproduces_it(fitted):
    corpus, model, _ = fitted
    root, n = model.root, corpus.n_frames
    out, _ = _on_own_plates(fitted, chunk=16)
    hull = from_reference(torch.ones(n, 1, *root.frame.size), corpus.landmarks, root.frame, corpus.size)[1][:, 0]
    mse = ((out.float() - corpus.frames.float()).pow(2).mean(-1) * hull).sum((1, 2)) / hull.sum((1, 2))
    psnr = 10 * torch.log10(255.0**2 / mse)
    assert float(psnr.min()) > PSNR_FLOOR_DB
    # pixels beyond the face's bounding box are the plate's own bytes (nothing is blended there)
    far = torch.ones(n, *corpus.size, dtype=torch.bool)
    lo, hi = corpus.landmarks.amin((0, 1)).floor().long(), corpus.landmarks.amax((0, 1)).ceil().long()
    far[:, max(int(lo[1]), 0) : int(hi[1]) + 2, max(int(lo[0]), 0) : int(hi[0]) + 2] = False
    assert torch.equal(out[far], corpus.frames[far])


def test_painting_in_blocks_of_frames_gives_the_batchs_frames(fitted, monkeypatch):
    # the warp, the ring reads and the blends work frame by frame and the seam grid is the batch's
    # (solved once for all blocks), so the block size leaves every byte as it is: bitwise equal
    monkeypatch.setattr(render, "_PAINT_BLOCK", fitted[0].n_frames)  # one block
    whole, _ = _on_own_plates(fitted, chunk=fitted[0].n_frames)
    monkeypatch.setattr(render, "_PAINT_BLOCK", 3)
    blocks, _ = _on_own_plates(fitted, chunk=fitted[0].n_frames)
    assert torch.equal(blocks, whole)


def test_match_seam_is_the_membrane_of_the_ring_difference():
    face, frame = torch.zeros(2, 3, 40, 48), torch.zeros(2, 3, 40, 48)
    frame[0] += 0.1  # a constant offset is matched everywhere
    frame[1, :, :, :24] += 0.1  # left half brighter, right half darker: the offset ramps between
    frame[1, :, :, 24:] -= 0.1
    alpha = torch.zeros(2, 1, 40, 48)
    alpha[..., 5:35, 5:43] = 1
    offset = match_seam(face, frame, alpha, ring=2)
    assert torch.allclose(offset[0, :, 10:30, 10:38], torch.full((3, 20, 28), 0.1), atol=1e-3)
    row = offset[1, 0, 20]
    assert float(row[8]) > 0.07 and float(row[40]) < -0.07 and abs(float(row[24])) < 0.03
    assert bool((row[8:40].diff() <= 1e-4).all())  # monotone across the face, as a harmonic function is here
    # ring pixels that are not the same skin (beyond the tolerance) are not used
    frame[0, :, 5:7] = 1.0
    assert torch.allclose(
        match_seam(face, frame, alpha, ring=2)[0, :, 10:30, 10:38], torch.full((3, 20, 28), 0.1), atol=0.02
    )


@pytest.mark.parametrize("ring", [1, 3])
def test_ring_mask_is_the_inside_within_ring_px_of_an_outside_pixel(ring):
    torch.manual_seed(ring)
    alpha = (torch.rand(2, 1, 17, 23) < 0.7).float()
    inside = alpha > 0.5
    brute = torch.zeros_like(alpha)
    for b, y, x in inside[:, 0].nonzero().tolist():  # the image's own border does not count as outside
        window = inside[b, 0, max(y - ring, 0) : y + ring + 1, max(x - ring, 0) : x + ring + 1]
        brute[b, 0, y, x] = float(not bool(window.all()))
    assert torch.equal(ring_mask(alpha, ring), brute)  # {0, 1} values: exact


def test_jacobi_sweeps_are_the_replicate_padded_four_neighbour_mean():
    torch.manual_seed(0)
    u, value = torch.rand(2, 3, 9, 7, dtype=torch.float64), torch.rand(2, 3, 9, 7, dtype=torch.float64)
    known = torch.rand(2, 1, 9, 7) < 0.3
    expected = u
    for _ in range(5):
        p = torch.nn.functional.pad(expected, (1, 1, 1, 1), mode="replicate")
        mean = (p[..., :-2, 1:-1] + p[..., 2:, 1:-1] + p[..., 1:-1, :-2] + p[..., 1:-1, 2:]) / 4
        expected = torch.where(known, value, mean)
    assert torch.allclose(_jacobi(u, value, known, 5), expected, rtol=0, atol=1e-12)


def test_detail_layer_is_linear():
    torch.manual_seed(0)
    a, b = torch.rand(2, 3, 30, 30, dtype=torch.float64), torch.rand(2, 3, 30, 30, dtype=torch.float64)
    w = torch.rand(2, 1, 30, 30, dtype=torch.float64)
    # what the renderer relies on: D(a) - D(lerp(a, b, w)) = D(w (a - b))
    assert torch.allclose(detail_layer(a, 2.0) - detail_layer(torch.lerp(a, b, w), 2.0), detail_layer(w * (a - b), 2.0))


def test_seam_offsets_equal_the_dense_average_pool_of_the_ring_difference():
    torch.manual_seed(0)
    face, frame = torch.rand(3, 3, 45, 70, dtype=torch.float64), torch.rand(3, 3, 45, 70, dtype=torch.float64)
    alpha = torch.zeros(3, 1, 45, 70, dtype=torch.float64)
    alpha[0, :, 4:40, 6:60], alpha[1, :, 10:45, 0:30] = 1, 1  # frame 1 touches the image's border; frame 2 has no ring
    diff = frame - face
    weight = ring_mask(alpha, 2) * (diff.abs().mean(1, keepdim=True) <= 0.4)
    factor = math.ceil(70 / 32)  # cells of 3 × 3 px, the last row and column cut off by the image
    pool = functools.partial(torch.nn.functional.avg_pool2d, kernel_size=factor, ceil_mode=True)
    dense = _membrane(pool(diff * weight), pool(weight)) * weight.flatten(1).any(1)[:, None, None, None]
    coarse = seam_offsets(face, frame, alpha, ring=2, tolerance=0.4)
    assert coarse.shape == (3, 3, 15, 24) and torch.allclose(coarse, dense, rtol=0, atol=1e-12)
    # no ring: no offset; exact, since such a frame's offset is zeroed by a mask, not computed
    assert torch.equal(coarse[2], torch.zeros_like(coarse[2]))


def _dense_seam_render(model, codes, plates, points, ring, sigma, lower_detail=None):
    """The seam composite written densely over the batch's landmark box (the renderer's form before it
    finished each frame on its own box, read the ring sparsely and blurred only where the detail is kept)."""
    root = model.root
    _, texture = root.synthesize(*codes)
    height, width = plates.shape[1:3]
    x0, y0 = (max(int(v), 0) for v in points.amin((0, 1)).floor().tolist())
    x1, y1 = min(int(points[..., 0].max().ceil()) + 1, width), min(int(points[..., 1].max().ceil()) + 1, height)
    n = texture.shape[0]
    rgba = torch.cat(
        [
            texture.clamp(0, 1) * 255 + 0.5,
            _texture_alpha(root, 3.0).expand(n, -1, -1, -1),
            _keep_mask(root, 2.0 * ring).expand(n, -1, -1, -1),
            _keep_mask(root, 2.0 * ring, LOWER_FACE + NEAR_MOUTH).expand(n, -1, -1, -1),
        ],
        1,
    )
    corner = torch.tensor([x0, y0], dtype=points.dtype)
    image = from_reference(rgba, points - corner, root.frame, (y1 - y0, x1 - x0))[0]
    colour, weight, keep = image[:, :3], image[:, 3:4], image[:, 4:5]
    if lower_detail is not None:  # keep_upper + w (keep − keep_upper), frame by frame
        keep = image[:, 5:6] + lower_detail[:, None, None, None] * (keep - image[:, 5:6])
    base = plates[:, y0:y1, x0:x1].permute(0, 3, 1, 2).float() + 0.5
    diff = base - colour
    inside = (weight > 0.5).float()
    near = torch.nn.functional.max_pool2d(1 - inside, 2 * ring + 1, stride=1, padding=ring)
    used = inside * near * (diff.abs().mean(1, keepdim=True) <= 0.15 * 255)
    factor = max(1, math.ceil(max(y1 - y0, x1 - x0) / 32))
    pool = functools.partial(torch.nn.functional.avg_pool2d, kernel_size=factor, ceil_mode=True)
    offset = torch.nn.functional.interpolate(
        _membrane(pool(diff * used), pool(used)), size=(y1 - y0, x1 - x0), mode="bilinear", align_corners=False
    )
    colour = colour + offset * used.flatten(1).any(1)[:, None, None, None]
    colour = colour + keep.clamp(0, 1) * detail_layer(weight * (base - colour), sigma)
    out = plates.clone()
    out[:, y0:y1, x0:x1] = torch.lerp(base, colour.clamp(0.5, 255.5), weight).permute(0, 2, 3, 1).to(torch.uint8)
    return out


@pytest.mark.parametrize("lower", [None, "ramp"])
def test_the_seam_path_equals_its_dense_form(fitted, lower):
    corpus, model, codes = fitted
    lower_detail = None if lower is None else torch.linspace(0, 1, corpus.n_frames)
    out, points = _on_own_plates(fitted, chunk=corpus.n_frames, lower_detail=lower_detail)  # one chunk
    with torch.no_grad():
        dense = _dense_seam_render(model, codes, corpus.frames, points, 3, DETAIL_SIGMA, lower_detail)
    # float32 sums in another order (and, on a frame's own box, the blur's replicated edge where the
    # weight is ~0): none differ on this fixture; on a 512 px model, 0.006 % of values by at most 3 levels
    d = (out.int() - dense.int()).abs()
    assert int(d.max()) <= 3 and float((d > 0).float().mean()) < 1e-3


def test_lower_detail_only_changes_the_frame_beside_the_mouth(fitted):
    corpus, model, _ = fitted
    n, root = corpus.n_frames, model.root
    kept, points = _on_own_plates(fitted, chunk=16)
    full, _ = _on_own_plates(fitted, chunk=16, lower_detail=torch.ones(n, dtype=torch.float64))  # any float dtype
    none, _ = _on_own_plates(fitted, chunk=16, lower_detail=torch.zeros(n))
    assert int((kept.int() - full.int()).abs().max()) <= 1  # 1: the detail kept as without the weights
    # 0: the plate's detail leaves the zone between the nose base and the mouth, and only there
    ring = 3
    zone = _keep_mask(root, 2.0 * ring) - _keep_mask(root, 2.0 * ring, LOWER_FACE + NEAR_MOUTH)
    beside = from_reference(zone.expand(n, -1, -1, -1), points, root.frame, corpus.size)[0][:, 0] > 1e-3
    changed = (none.int() - kept.int()).abs().amax(-1) > 1
    assert bool(changed.any()) and not bool((changed & ~beside).any())


def test_mouth_agreement_is_one_on_the_plates_own_mouth_and_falls_with_distance():
    plate = make_corpus(seconds=0.2, size=96, speaker=0, seed=0).landmarks[:1].float()
    width = float((plate[0, 54] - plate[0, 48]).norm())
    lo, hi = MOUTH_AGREEMENT
    shifts = torch.tensor([0.0, 0.5 * lo, lo, 0.5 * (lo + hi), hi, 2 * hi]) * width
    face = plate.repeat(len(shifts), 1, 1)
    face[:, 54, 1] += shifts  # the right corner moved by the shift (straight down), the left by half of it
    face[:, 48, 1] -= shifts / 2
    got = mouth_agreement(face, plate.expand_as(face))
    torch.testing.assert_close(got, torch.tensor([1.0, 1.0, 1.0, 0.5, 0.0, 0.0]), atol=1e-5, rtol=0)
    other = face.clone()
    other[:, :48] += 5.0  # the rest of the face and the other mouth points do not count
    other[:, 55:68] += 5.0
    torch.testing.assert_close(mouth_agreement(other, plate.expand_as(face)), got)


@pytest.mark.parametrize(("size", "out"), [((5, 7), (23, 40)), ((31, 29), (307, 282)), ((4, 4), (4, 9))])
def test_bilinear_matrices_resample_as_interpolate(size, out):
    torch.manual_seed(1)
    image = torch.randn(2, 3, *size, dtype=torch.float64)
    rows, cols = bilinear_matrix(size[0], out[0], torch.float64), bilinear_matrix(size[1], out[1], torch.float64)
    expected = torch.nn.functional.interpolate(image, size=out, mode="bilinear", align_corners=False)
    assert torch.allclose(rows @ image @ cols.T, expected, rtol=0, atol=1e-12)
    assert torch.allclose(rows.sum(1), torch.ones(out[0], dtype=torch.float64))  # weights sum to one


@pytest.mark.parametrize(("shape", "sigma"), [((2, 3, 70, 45), 4.0), ((1, 2, 9, 30), 4.0), ((1, 1, 40, 33), 1.5)])
def test_detail_layer_is_the_image_less_kornias_replicate_padded_gaussian_blur(shape, sigma):
    torch.manual_seed(2)
    image = torch.randn(shape, dtype=torch.float64) * 50
    size = 2 * math.ceil(3 * sigma) + 1  # (frames smaller than the kernel are replicated beyond their edge)
    blurred = kornia.filters.gaussian_blur2d(image, (size, size), (sigma, sigma), border_type="replicate")
    assert torch.allclose(detail_layer(image, sigma), image - blurred, rtol=0, atol=1e-10)
