import io
import json
import math

import pytest
import torch
from scipy import ndimage
from skimage.draw import polygon

from facetorch.appearance import hierarchy
from facetorch.appearance.color import rgb_to_yiq
from facetorch.appearance.hierarchy import LOWPASS_SIGMA, Hierarchy, Node
from facetorch.appearance.shape import rotation_matrix
from facetorch.appearance.warp import to_reference
from facetorch.errors import FitError, InputError, LandmarkError
from facetorch.io.corpus import Corpus
from facetorch.io.layout import mouth_opening


def _landmarks(opening: torch.Tensor, size: int) -> torch.Tensor:
    """(T,) opening in [0, 1] → (T, 68, 2) iBUG-68-ordered points of a cartoon face, in a 96 px frame scaled to size."""
    t = opening.shape[0]
    o = opening[:, None]

    def xy(x, y):
        x, y = torch.broadcast_tensors(torch.as_tensor(x), torch.as_tensor(y))
        return torch.stack([x, y], -1).expand(t, -1, -1)

    pts = torch.zeros(t, 68, 2)
    th = torch.linspace(math.pi, 0, 17)
    pts[:, 0:17] = xy(48 + 30 * torch.cos(th), 45 + (35 + 4 * o) * torch.sin(th))  # the jaw drops
    bx = torch.linspace(-8, 8, 5)
    for k, cx in ((17, 33.0), (22, 63.0)):
        pts[:, k : k + 5] = xy(cx + bx, 30 - 2 * torch.cos(bx / 8))
    pts[:, 27:31] = xy(48.0, torch.linspace(36, 54, 4))
    pts[:, 31:36] = xy(torch.linspace(42, 54, 5), 57.0)
    ring = torch.linspace(math.pi, -math.pi, 7)[:6]
    for k, cx in ((36, 35.0), (42, 61.0)):
        pts[:, k : k + 6] = xy(cx + 6 * torch.cos(ring), 40 - 2.5 * torch.sin(ring))
    # outer lip 48..59: left corner, upper lip, right corner, lower lip back
    a = torch.linspace(math.pi, -math.pi, 13)[:12]
    pts[:, 48:60] = xy(48 + 13 * torch.cos(a), 68 - 5 * torch.sin(a) + (a < 0).float() * 6 * o)
    # inner lip 60..67: corner, 3 upper, corner, 3 lower; the lower lip drops with the opening
    b = torch.linspace(math.pi, -math.pi, 9)[:8]
    pts[:, 60:68] = xy(48 + 9 * torch.cos(b), 68 - 0.3 * torch.sin(b) + 6 * o * (-torch.sin(b)).clamp_min(0) ** 0.5)
    return pts * (size / 96)


def _corpus(t: int = 48, size: int = 96, seed: int = 0) -> tuple[Corpus, torch.Tensor]:
    """A hand-made talking cartoon: skin, red lips, dark mouth interior, small head motion."""
    g = torch.Generator().manual_seed(seed)
    opening = 0.5 + 0.5 * torch.sin(torch.arange(t) * 0.7 + torch.rand(1, generator=g) * 6)
    pts = _landmarks(opening, size)
    centre = torch.tensor([48.0, 55.0]) * (size / 96)
    angle = 0.05 * torch.randn(t, generator=g)
    shift = 2.0 * torch.randn(t, 2, generator=g)
    pts = (pts - centre) @ rotation_matrix(angle).transpose(-1, -2) + centre + shift[:, None]
    frames = torch.zeros(t, size, size, 3)
    frames[:] = torch.tensor([0.3, 0.4, 0.6])
    for i in range(t):
        p = pts[i].numpy()
        face = list(range(17)) + [26, 25, 24, 23, 22, 21, 20, 19, 18, 17]
        for idx, colour in (
            (face, (0.85, 0.62, 0.5)),
            (list(range(48, 60)), (0.75, 0.3, 0.32)),
            (list(range(60, 68)), (0.2, 0.05, 0.08)),
        ):
            rr, cc = polygon(p[idx, 1], p[idx, 0], (size, size))
            frames[i, rr, cc] = torch.tensor(colour)
    frames = (frames + 0.01 * torch.randn(frames.shape, generator=g)).clamp(0, 1)
    frames = (frames * 255).round().to(torch.uint8)
    corpus = Corpus(frames, 25.0, torch.zeros(t * 1280), pts, torch.ones(t, dtype=torch.bool))
    return corpus, opening


@pytest.fixture(scope="module")
def fitted():
    corpus, opening = _corpus()
    return Hierarchy.fit(corpus, texture_sigma=LOWPASS_SIGMA), corpus, opening


def test_structure_and_access(fitted):
    model, corpus, _ = fitted
    assert [n.name for n in model.nodes()] == ["face", "mouth"]
    assert model["face"] is model.root and model.parent("mouth") is model.root and model.parent("face") is None
    assert model["mouth"].indices.tolist() == list(range(48, 68)) and model["face"].n_points == 68
    assert model.training_frames.tolist() == list(range(corpus.n_frames))
    mouth = model["mouth"]
    assert torch.equal(model.root.positions(mouth.indices), torch.arange(48, 68))
    with pytest.raises(KeyError, match="no node 'eyes'"):
        model["eyes"]


@pytest.fixture(scope="module")
def speaker():
    from facetorch.synthetic import make_corpus

    corpus = make_corpus(seconds=4.0, size=64, speaker=0, seed=0)
    return (
        Hierarchy.fit(corpus, texture_sigma=LOWPASS_SIGMA),
        corpus,
        torch.tensor(corpus.meta["synthetic"]["controls"]["opening"]),
    )


@pytest.mark.parametrize("data", ["handmade", "synthetic"])
def test_decoded_mouth_opening_tracks_ground_truth(data, request):
    model, corpus, opening = request.getfixturevalue("fitted" if data == "handmade" else "speaker")
    mouth = model["mouth"]
    c, _, _ = mouth.encode(corpus.frames, corpus.landmarks)
    shape, _ = mouth.appearance.decode(c)
    full = torch.zeros(len(c), 68, 2)
    full[:, 48:68] = shape
    measured = mouth_opening(full)
    r = torch.corrcoef(torch.stack([measured, opening]))[0, 1]
    assert r > 0.95


def test_mouth_components_are_articulation(speaker):
    # every component of the synthetic mouth model is (up to R² 0.9) a quadratic function of the
    # true mouth controls; sampling the sharp frames directly, some follow the sub-pixel head pose instead
    model, corpus, _ = speaker
    u = torch.tensor(
        [corpus.meta["synthetic"]["controls"][n] for n in ("opening", "width", "rounding", "jaw")], dtype=torch.float64
    ).T
    x = torch.cat([torch.ones(len(u), 1, dtype=u.dtype), u, (u[:, :, None] * u[:, None]).flatten(1)], 1)

    def r2(mouth):
        c = mouth.encode(corpus.frames, corpus.landmarks)[0].double()
        return 1 - (c - x @ torch.linalg.lstsq(x, c).solution).var(0) / c.var(0)

    assert float(r2(model["mouth"]).min()) > 0.9
    assert float(r2(Hierarchy.fit(corpus, texture_sigma=0.0)["mouth"]).min()) < 0.6


def test_extract_and_synthesize_reproduce_training_frames(fitted):
    model, corpus, _ = fitted
    for node in model.nodes():
        data = node.extract(corpus.frames[:4], corpus.landmarks[:4])
        assert data["shape"].shape == (4, node.n_points, 2) and data["lum"].shape == (4, node.frame.n_pixels)
        # batch == stacked singles
        single = node.extract(corpus.frames[2:3], corpus.landmarks[2:3])
        assert torch.allclose(single["lum"][0], data["lum"][2], atol=1e-6)
        # the pose maps the landmarks onto the aligned shape, and back
        points = corpus.landmarks[:4, node.indices]
        assert torch.allclose(node.place(data["shape"], data["rotation"], data["translation"]), points, atol=1e-3)
        # the textures are those of the whole frames, low-passed (scipy's Gaussian filter, edges
        # replicated), warped to the reference frame: cropping is exact
        assert node.texture_sigma == LOWPASS_SIGMA > 0
        images = lowpass(corpus.frames[:4].permute(0, 3, 1, 2).float() / 255, node.texture_sigma)
        yiq = node.frame.vectorize(rgb_to_yiq(to_reference(images, points, node.frame)))
        assert torch.allclose(data["lum"], yiq[:, 0], atol=2e-5)
        assert torch.allclose(data["sat"], torch.hypot(yiq[:, 1], yiq[:, 2]), atol=2e-5)
        # synthesis from the frame's parameters is close to the frame's texture
        shape, texture = node.synthesize(*node.encode(corpus.frames[:4], corpus.landmarks[:4]))
        target = to_reference(images, points, node.frame)
        mse = ((texture - target) ** 2)[..., node.frame.mask].mean()
        assert float(10 * torch.log10(1 / mse)) > 22
        assert torch.allclose(shape, data["shape"], atol=0.5)
    # the mean pose places the mean shape where the area sits on average
    face = model.root
    placed = face.place(face.mean_shape[None])[0]
    assert torch.allclose(placed.mean(0), corpus.landmarks[:, :68].mean((0, 1)), atol=1e-3)


def lowpass(images: torch.Tensor, sigma: float) -> torch.Tensor:
    """(B, C, H, W) Gaussian-filtered over H, W by scipy (truncated at 3 sigma, borders replicated)."""
    return torch.from_numpy(
        ndimage.gaussian_filter(images.double().numpy(), (0, 0, sigma, sigma), mode="nearest", truncate=3.0)
    ).to(images.dtype)


def _band_frames(offsets: torch.Tensor, widths: torch.Tensor, size: int = 32) -> tuple[torch.Tensor, torch.Tensor]:
    """A dark horizontal band (a closed-to-open mouth) of each of ``widths`` px, moved down by each of
    ``offsets`` px, on grey, each pixel its box's exact coverage; and 20 landmarks on a 12 x 6 px
    ellipse around it that move with it, 0.1 px taller for each px of width (so that the shapes vary).
    Frames (O·W, 3, H, W) and landmarks (O·W, 20, 2), offsets major."""
    o, w = offsets[:, None, None], widths[None, :, None]
    rows = torch.arange(size, dtype=torch.float64)
    top, bottom = 15.7 + o - w / 2, 15.7 + o + w / 2
    cover = ((rows + 0.5).minimum(bottom) - (rows - 0.5).maximum(top)).clamp(min=0)  # (O, W, H)
    cols = torch.arange(size)
    frames = 0.7 - 0.6 * cover[..., None] * ((cols >= 8) & (cols <= 23)).double()
    angle = torch.linspace(0, 2 * math.pi, 21)[:-1]
    x, y = 15.5 + 6 * torch.cos(angle), 15.7 + o + (3 + 0.1 * w) * torch.sin(angle)  # (20,), (O, W, 20)
    ring = torch.stack([x.expand_as(y), y], -1)
    return frames.flatten(0, 1)[:, None].expand(-1, 3, -1, -1).float(), ring.flatten(0, 1).float()


def test_lowpass_makes_textures_insensitive_to_sub_pixel_shifts():
    # moving the band by fractions of a pixel (with its landmarks) should not change its texture,
    # widening it should: sharp, the shifts change the texture by a third as much as the widths
    # do (where the edges fall between pixel rows); low-passed by sigma = 1 px, by under a tenth,
    # while the widths' differences stay
    offsets = torch.linspace(0, 1, 9, dtype=torch.float64)[:-1]
    widths = torch.tensor([0.6, 1.2, 1.8, 2.4], dtype=torch.float64)
    frames, marks = _band_frames(offsets, widths)
    spread = {}
    for sigma in (0.0, LOWPASS_SIGMA):
        node = Node.fit("band", range(20), frames, marks, variance=1.0, texture_sigma=sigma)
        lum = node.extract(frames, marks)["lum"].double().unflatten(0, (offsets.numel(), widths.numel()))
        by_shift = (lum - lum.mean(0)).square().sum(-1).mean().sqrt()
        by_width = (lum.mean(0) - lum.mean((0, 1))).square().sum(-1).mean().sqrt()
        spread[sigma] = (float(by_shift), float(by_width))
    (shift0, width0), (shift1, width1) = spread[0.0], spread[LOWPASS_SIGMA]
    assert shift0 > 0.25 * width0 and shift1 < 0.1 * width1 and width1 > 0.7 * width0, spread
    with pytest.raises(InputError, match="texture_sigma"):
        Node.fit("band", range(20), frames, marks, texture_sigma=-1.0)


def test_state_dict_round_trip(fitted):
    model, corpus, _ = fitted
    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    buf.seek(0)
    state = torch.load(buf, weights_only=True)
    loaded = Hierarchy.from_state(state, json.loads(json.dumps(model.config)))
    assert loaded.config == model.config and loaded["mouth"].texture_sigma == model["mouth"].texture_sigma
    for name, value in model.state_dict().items():
        # bitwise is the contract: a round trip restores the buffers exactly (the same ops, the same bits)
        assert torch.equal(loaded.state_dict()[name], value), name
    got = loaded.encode(corpus.frames[:3], corpus.landmarks[:3])
    want = model.encode(corpus.frames[:3], corpus.landmarks[:3])
    for name in want:
        for a, b in zip(got[name], want[name], strict=True):
            assert torch.equal(a, b)
    c = want["mouth"]
    assert torch.equal(loaded["mouth"].synthesize(*c)[1], model["mouth"].synthesize(*c)[1])
    # a config from before the low-pass (no texture_sigma) samples the frames as they are
    old = json.loads(json.dumps(model.config))
    for node in (old["tree"], *old["tree"]["children"]):
        del node["texture_sigma"]
    unfiltered = Hierarchy.from_state(state, old)["mouth"]
    images = corpus.frames[:3].permute(0, 3, 1, 2).float() / 255
    points = corpus.landmarks[:3, unfiltered.indices]
    lum = unfiltered.frame.vectorize(rgb_to_yiq(to_reference(images, points, unfiltered.frame)))[:, 0]
    assert unfiltered.texture_sigma == 0 and torch.allclose(
        unfiltered.extract(corpus.frames[:3], corpus.landmarks[:3])["lum"], lum, atol=2e-5
    )


def test_synthesis_is_differentiable(fitted):
    model, _, _ = fitted
    mouth = model["mouth"].to(torch.float64)
    try:
        params = [
            torch.zeros(1, m.n_components, dtype=torch.float64, requires_grad=True)
            for m in (mouth.appearance.combined, mouth.colour.hue, mouth.colour.sat)
        ]

        # only the first pixels, to keep the numerical Jacobian small
        def fn(c, h, s):
            return mouth.synthesize(c * 0.1, h * 0.01, s * 0.01)[1][..., mouth.frame.mask][..., :40]

        assert torch.autograd.gradcheck(fn, params)
    finally:
        model["mouth"].to(torch.float32)


def test_invalid_frames_are_skipped():
    corpus, _ = _corpus(t=20, size=64)
    corpus.valid[3] = False
    corpus.landmarks[5, 50] = torch.tensor([70.0, 30.0])  # a mouth point outside the 64 px image
    corpus.landmarks[7, 10] = float("nan")
    model = Hierarchy.fit(corpus, variance=0.9)
    assert 3 not in model.training_frames and 5 not in model.training_frames and 7 not in model.training_frames
    assert model.training_frames.numel() == 17
    assert all(bool(torch.isfinite(p).all()) for p in model.state_dict().values() if p.is_floating_point())
    with pytest.raises(LandmarkError, match="outside the 64x64 image"):
        model["mouth"].extract(corpus.frames[4:6], corpus.landmarks[4:6])
    with pytest.raises(LandmarkError, match="not finite"):
        model["face"].extract(corpus.frames[7:8], corpus.landmarks[7:8])
    with pytest.raises(LandmarkError, match="needs point 67"):
        model["mouth"].extract(corpus.frames[:2], corpus.landmarks[:2, :60])


def test_fitting_and_encoding_by_rows_read_the_same_frames_without_a_copy(monkeypatch):
    # rows of a video stand for frames[rows]: the same node, the same parameters, in batches of any size
    corpus, _ = _corpus(t=20, size=64)
    rows = torch.tensor([0, 2, 3, 5, 8, 9, 11, 14, 17, 19])
    landmarks = corpus.landmarks[rows]
    monkeypatch.setattr(hierarchy, "_BATCH", 3)
    region = corpus.regions["mouth"]
    by_rows = Node.fit("mouth", region, corpus.frames, landmarks, 0.95, rows=rows)
    copied = Node.fit("mouth", region, corpus.frames[rows], landmarks, 0.95)
    state, expected = by_rows.state_dict(), copied.state_dict()
    assert state.keys() == expected.keys() and all(torch.equal(state[k], expected[k]) for k in state)
    got = by_rows.encode(corpus.frames, landmarks, rows=rows)
    monkeypatch.setattr(hierarchy, "_BATCH", 256)
    whole = by_rows.encode(corpus.frames[rows], landmarks)  # one batch, one crop of the frames
    for g, w in zip(got, whole, strict=True):
        torch.testing.assert_close(g, w, atol=1e-5, rtol=1e-5)
    with pytest.raises(InputError, match="rows"):
        by_rows.encode(corpus.frames, landmarks, rows=rows[:4])
    # the hierarchy's encode by rows: every node as if the frames were copied (the same batches, to rounding)
    model = Hierarchy.fit(corpus, variance=0.95)
    monkeypatch.setattr(hierarchy, "_BATCH", 3)
    got, copied = model.encode(corpus.frames, landmarks, rows=rows), model.encode(corpus.frames[rows], landmarks)
    assert got.keys() == copied.keys() == {"face", "mouth"}
    for name in got:
        for g, c in zip(got[name], copied[name], strict=True):
            torch.testing.assert_close(g, c, atol=1e-6, rtol=1e-6)
    with pytest.raises(InputError, match="rows"):
        model.encode(corpus.frames, landmarks, rows=rows[:4])


def test_too_few_frames_and_degenerate_shapes():
    corpus, _ = _corpus(t=6, size=64)
    corpus.valid[1:] = False
    with pytest.raises(FitError, match="1 usable frames of 6"):
        Hierarchy.fit(corpus)
    corpus.valid[:] = True
    with pytest.raises(FitError, match="no region 'ears'"):
        Hierarchy.fit(corpus, leaves=("ears",))
    flat, _ = _corpus(t=6, size=64)
    flat.landmarks[:, 48:68, 1] = 40.0  # every mouth point on one line: no triangles
    flat.landmarks[:, 48:68, 0] = torch.linspace(20, 44, 20)
    with pytest.raises(FitError, match="node 'mouth'"):
        Hierarchy.fit(flat)


def test_float64_landmarks_fit_a_float64_node_and_encode_on_a_float32_one(fitted):
    model, corpus, _ = fitted
    lm64 = corpus.landmarks.double()  # as np.load of a float64 .npy gives them
    # a float32 model takes float64 landmarks and encodes as with float32 ones
    got, want = model.encode(corpus.frames, lm64), model.encode(corpus.frames, corpus.landmarks)
    for name in want:
        for a, b in zip(got[name], want[name], strict=True):
            # bitwise: float64 landmarks are rounded to float32 first, then the same ops run
            assert a.dtype == torch.float32 and torch.equal(a, b), name
    # a node fitted on float64 landmarks is float64 throughout, encodes and decodes its own
    # training frames, and is the float32 fit to float32 precision
    fits = {
        dtype: Node.fit("mouth", range(48, 68), corpus.frames, corpus.landmarks.to(dtype), texture_sigma=LOWPASS_SIGMA)
        for dtype in (torch.float32, torch.float64)
    }
    assert {t.dtype for t in fits[torch.float64].state_dict().values() if t.is_floating_point()} == {torch.float64}
    decoded = {}
    for dtype, node in fits.items():
        c, hue, sat = node.encode(corpus.frames, corpus.landmarks.to(dtype))
        shape, texture = node.synthesize(c, hue, sat)
        assert texture.dtype == shape.dtype == dtype
        decoded[dtype] = shape, texture
    assert fits[torch.float32].appearance.n_components == fits[torch.float64].appearance.n_components
    for a, b in zip(decoded[torch.float32], decoded[torch.float64], strict=True):
        torch.testing.assert_close(a.double(), b, rtol=0, atol=1e-4)
