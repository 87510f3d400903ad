"""The synthetic talking head: determinism, identity vs speech, landmarks on the drawn face,
audio–visual coupling, head-motion bounds, phone statistics and the coarticulation model."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from matplotlib.path import Path as PolyPath

from facetorch.errors import InputError
from facetorch.io.layout import IBUG68, mouth_opening
from facetorch.synthetic import PHONE_NAMES, make_corpus, make_speaker
from facetorch.synthetic.face import FaceMotion, draw_face, landmarks
from facetorch.synthetic.motion import MAX_ANGLE, MAX_SHIFT
from facetorch.synthetic.phones import PHONES, coarticulate, sample_script

SR = 32_000


@pytest.fixture(scope="module")
def big():
    """4 s at 128 px: large enough to look at lips and eyes."""
    return make_corpus(seconds=4.0, size=128, speaker=0, seed=0)


@pytest.fixture(scope="module")
def small():
    return make_corpus(seconds=2.0, size=64, speaker=0, seed=0)


@pytest.fixture(scope="module")
def long():
    """20 s at a small size: enough speech for statistics."""
    return make_corpus(seconds=20.0, size=48, speaker=2, seed=3)


def luminance(frames: torch.Tensor) -> torch.Tensor:
    return (frames.double() / 255) @ torch.tensor([0.299, 0.587, 0.114], dtype=torch.float64)


def polygon_mask(points: torch.Tensor, size: int) -> torch.Tensor:
    """Pixel centres inside a polygon (matplotlib's point-in-polygon as the reference)."""
    yy, xx = np.mgrid[0:size, 0:size]
    inside = PolyPath(points.double().numpy()).contains_points(np.c_[xx.ravel(), yy.ravel()])
    return torch.from_numpy(inside.reshape(size, size))


def pixel(frame: torch.Tensor, xy: torch.Tensor) -> torch.Tensor:
    """RGB in [0, 1] of the pixel whose centre is nearest to ``xy``."""
    x, y = (int(round(float(c))) for c in xy)
    return frame[y, x].double() / 255


def rigid_residual(P: torch.Tensor, Q: torch.Tensor) -> float:
    """Largest point distance (pixels) between (n, 2) point sets after the best rotation + translation."""
    A, B = P.double() - P.double().mean(0), Q.double() - Q.double().mean(0)
    U, _, Vh = torch.linalg.svd(A.T @ B)
    R = U @ Vh
    return float((A @ R - B).norm(dim=-1).max())


def rms_at(audio: torch.Tensor, times: torch.Tensor, half: int = 640) -> torch.Tensor:
    """RMS of 40 ms windows centred at ``times`` (zero-padded at the ends)."""
    x = torch.nn.functional.pad(audio.double(), (half, half))
    centre = (times * SR).round().long().clamp(0, audio.numel()) + half
    win = x[centre[:, None] + torch.arange(-half, half)]
    return win.pow(2).mean(1).sqrt()


def corr(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(np.corrcoef(a.double().numpy(), b.double().numpy())[0, 1])


# ----------------------------------------------------------------------------- container


def test_shapes_types_and_meta(big):
    c = big
    T, N = round(4.0 * 25), round(4.0 * SR)
    assert c.frames.shape == (T, 128, 128, 3) and c.frames.dtype == torch.uint8
    assert c.audio.shape == (N,) and c.audio.dtype == torch.float32 and c.sample_rate == SR
    assert c.landmarks.shape == (T, 68, 2) and c.landmarks.dtype == torch.float32
    assert c.valid.dtype == torch.bool and bool(c.valid.all()) and c.fps == 25.0
    assert c.layout == "ibug68" and c.regions == {k: list(v) for k, v in IBUG68.regions.items()}
    assert bool(torch.isfinite(c.audio).all()) and 0.5 < float(c.audio.abs().max()) <= 0.9
    assert float(c.landmarks.min()) >= 0 and float(c.landmarks.max()) <= 127
    m = json.loads(json.dumps(c.meta))["synthetic"]
    assert (m["speaker"], m["seed"], m["size"]) == (0, 0, 128)
    assert 40 <= m["lead_ms"] <= 80
    assert all(len(m["controls"][k]) == T for k in ("opening", "width", "rounding", "jaw"))
    assert all(len(m["pose"][k]) == T for k in ("dx", "dy", "angle_deg")) and len(m["blink"]) == T
    assert all(0 <= v <= 1 for v in m["blink"])


def test_other_frame_rate_and_length():
    c = make_corpus(seconds=1.3, size=40, fps=30.0)
    assert c.n_frames == 39 and c.audio.numel() == round(1.3 * SR) and c.fps == 30.0
    assert c.meta["synthetic"]["phones"][-1][1] == pytest.approx(1.3)


# ----------------------------------------------------------------------------- identity and speech


def test_same_arguments_are_bit_identical(small):
    again = make_corpus(seconds=2.0, size=64, speaker=0, seed=0)
    # bitwise is the contract: the same seed draws the same corpus
    assert torch.equal(small.frames, again.frames)
    assert torch.equal(small.audio, again.audio)
    assert torch.equal(small.landmarks, again.landmarks)
    assert small.meta == again.meta


def test_seed_changes_the_speech_and_keeps_the_identity(small):
    other = make_corpus(seconds=2.0, size=64, speaker=0, seed=1)
    assert other.meta["synthetic"]["phones"] != small.meta["synthetic"]["phones"]
    assert not torch.allclose(other.audio, small.audio, atol=1e-3)
    # the rigid features (brows, nose) have the same rest shape once the head pose is undone
    rigid = list(range(17, 36))
    assert max(rigid_residual(other.landmarks[i, rigid], small.landmarks[0, rigid]) for i in range(0, 50, 7)) < 1e-3
    # and the skin is the same colour: the median colour of the face is equal
    assert torch.allclose(skin_colour(other), skin_colour(small), atol=2 / 255)


def skin_colour(c) -> torch.Tensor:
    """Median RGB inside the jaw outline's polygon of the first frame."""
    mask = polygon_mask(c.landmarks[0, 0:17], c.size[0])
    return c.frames[0][mask].double().median(0).values / 255


def test_another_speaker_differs_but_says_the_same(small):
    other = make_corpus(seconds=2.0, size=64, speaker=1, seed=0)
    assert other.meta["synthetic"]["phones"] == small.meta["synthetic"]["phones"]
    rigid = list(range(17, 36))
    assert rigid_residual(other.landmarks[0, rigid], small.landmarks[0, rigid]) > 0.5  # vs < 1e-3 above
    assert (skin_colour(other) - skin_colour(small)).abs().max() > 0.02
    assert not torch.allclose(other.audio, small.audio, atol=1e-3)


# ----------------------------------------------------------------------------- landmarks on the drawing


def test_inner_lip_region_is_dark_when_open(big):
    opening = mouth_opening(big.landmarks)
    open_frames = torch.nonzero(opening > 0.25).flatten()
    assert len(open_frames) >= 5
    lum = luminance(big.frames)
    for i in open_frames.tolist():
        inside = polygon_mask(big.landmarks[i, 60:68], 128)
        cheek = lum[i][polygon_mask(big.landmarks[i, [1, 2, 3, 31, 39]], 128)].median()
        assert int(inside.sum()) >= 10
        assert float(lum[i][inside].mean()) < 0.6 * float(cheek)


def test_lip_colour_under_the_lip_landmarks(big):
    # the middle of each lip (between an outer and the inner point above or below it)
    # is redder than the cheek in every frame
    for i in range(0, big.n_frames, 7):
        L, f = big.landmarks[i], big.frames[i]
        cheek = pixel(f, (L[3] + L[48] + L[31]) / 3)
        for outer, inner in ((51, 62), (57, 66)):
            lip = pixel(f, (L[outer] + L[inner]) / 2)
            assert lip[0] / lip[1] > 1.15 * (cheek[0] / cheek[1]), (i, outer)


def test_small_features_are_box_filtered():
    """Each pixel of the mouth and eyes is its box's coverage: it matches the same faces drawn at
    8x the size (every length, and the pose's shift, scaled) averaged over 8 x 8 blocks.
    With a one-pixel coverage ramp on the pixel grid alone, the lips, a nearly closed gap and the
    lash lines (thinner than a pixel) came out up to 60-90 grey levels off (p99 31 and 56)."""
    speaker, size, s = make_speaker(0), 64, 8
    g = torch.Generator().manual_seed(0)
    n = 8
    controls = torch.rand(n, 4, generator=g)
    controls[:, 0] = torch.tensor([0.0, 0.35, 0.5, 0.8]).repeat(2)  # closed, or teeth fully shown at both sizes
    pose = torch.rand(n, 3, generator=g) * 2 - 1  # sub-pixel shifts and rotations
    motion = FaceMotion(controls, torch.rand(n, generator=g) * 0.5, pose)
    # pixel centre x of the big image is at (x + 1/2)/s − 1/2 of the small one: scale the shift, offset the centre
    big_pose = pose.clone()
    big_pose[:, :2] = pose[:, :2] * s + (s - 1) * (0.5 - torch.tensor(speaker.face_centre))
    big = draw_face(speaker, FaceMotion(controls, motion.blink, big_pose), size * s).double()
    reference = big.unflatten(1, (size, s)).unflatten(3, (size, s)).mean((2, 4))
    out = draw_face(speaker, motion, size).double()
    marks = landmarks(speaker, motion, size)
    for idx in (slice(48, 68), slice(36, 42), slice(42, 48)):
        lo = (marks[:, idx].amin((0, 1)) - 2).long().tolist()
        hi = (marks[:, idx].amax((0, 1)) + 3).long().tolist()
        err = (out - reference)[:, lo[1] : hi[1], lo[0] : hi[0]].abs()
        assert float(err.mean()) < 0.6 and float(err.flatten().quantile(0.99)) < 8, idx


def test_eyes_close_with_the_blink(big):
    blink = torch.tensor(big.meta["synthetic"]["blink"])
    shut, open_ = int(blink.argmax()), int(blink.argmin())
    assert blink[shut] > 0.5 and blink[open_] == 0
    rgb = big.frames.double() / 255
    white = (rgb.amin(-1) > 0.7) & (rgb.amax(-1) - rgb.amin(-1) < 0.1)  # the sclera: bright and grey
    dark = luminance(big.frames) < 0.3  # iris, pupil, lashes
    for eye in (range(36, 42), range(42, 48)):
        inside = polygon_mask(big.landmarks[open_, list(eye)], 128)
        assert float(white[open_][inside].double().mean()) > 0.1
        assert float(white[shut][inside].double().mean()) < 0.02 + 0.2 * (1 - float(blink[shut]))
        assert float(dark[open_][inside].double().mean()) > 0.2
        # the lids really meet: the aperture height shrinks with the blink
        gap = (big.landmarks[:, list(eye)][:, [1, 2], 1] - big.landmarks[:, list(eye)][:, [5, 4], 1]).abs().mean(1)
        assert float(gap[shut]) < (1 - 0.8 * float(blink[shut])) * float(gap[open_]) + 1e-3


def test_jaw_follows_the_opening(long):
    opening = mouth_opening(long.landmarks)
    drop = (long.landmarks[:, 8] - long.landmarks[:, 30]).norm(dim=-1)
    assert corr(drop, opening) > 0.8
    # the recorded controls are the drawn ones
    controls = long.meta["synthetic"]["controls"]
    assert corr(torch.tensor(controls["opening"]), opening) > 0.95
    assert corr(torch.tensor(controls["jaw"]), drop) > 0.99


def test_landmarks_follow_the_recorded_head_motion(long):
    m = long.meta["synthetic"]["pose"]
    dx, dy, ang = (torch.tensor(m[k], dtype=torch.float64) for k in ("dx", "dy", "angle_deg"))
    assert float(dx.abs().max()) <= MAX_SHIFT <= 2 and float(dy.abs().max()) <= MAX_SHIFT
    assert float(ang.abs().max()) <= MAX_ANGLE <= 2
    assert float(ang.abs().max()) > 0.1  # it does move
    # Kabsch on the rigid points (brows, nose, eye corners) from frame 0 to every frame
    rigid = list(range(17, 36)) + [36, 39, 42, 45]
    P = long.landmarks[:, rigid].double()
    A, B = P[0] - P[0].mean(0), P - P.mean(1, keepdim=True)
    H = A.T @ B  # (T, 2, 2)
    est = torch.rad2deg(torch.atan2(H[:, 0, 1] - H[:, 1, 0], H[:, 0, 0] + H[:, 1, 1]))
    assert torch.allclose(est, ang - ang[0], atol=1e-3)


# ----------------------------------------------------------------------------- sound and mouth


def test_mouth_opening_follows_the_sound_energy(long):
    opening = mouth_opening(long.landmarks)
    lead = long.meta["synthetic"]["lead_ms"] / 1000
    t = torch.arange(long.n_frames, dtype=torch.float64) / long.fps
    with_lead = corr(opening, rms_at(long.audio, t + lead))
    without = corr(opening, rms_at(long.audio, t))
    assert with_lead > 0.5
    # the mouth moves first: the sound lead_ms later matches it better than the sound now
    assert with_lead > without


def test_phone_classes_sound_different(long):
    """Spectral centroid and level per class: /s/ hiss is high, /sh/ lower, vowels low; /a/ loudest."""
    x = long.audio.double()
    stats: dict[str, list[tuple[float, float]]] = {}
    for a, b, name in long.meta["synthetic"]["phones"]:
        seg = x[int((a + 0.3 * (b - a)) * SR) : int((b - 0.3 * (b - a)) * SR)]
        spec = torch.fft.rfft(seg * torch.hann_window(len(seg), dtype=torch.float64)).abs() ** 2
        f = torch.fft.rfftfreq(len(seg), 1 / SR, dtype=torch.float64)
        stats.setdefault(name, []).append((float((spec * f).sum() / spec.sum()), float(seg.pow(2).mean())))
    centroid = {k: np.mean([c for c, _ in v]) for k, v in stats.items()}
    level = {k: np.mean([e for _, e in v]) for k, v in stats.items()}
    assert centroid["s"] > 5000 > centroid["sh"] > 2500 > max(centroid[v] for v in "aeiou")
    assert level["a"] == max(level[v] for v in "aeiou") and level["a"] > 10 * level["sil"] * 1e3
    assert level["m"] < level["a"] / 10


# ----------------------------------------------------------------------------- phones and coarticulation


def test_phone_script_statistics(long):
    phones = long.meta["synthetic"]["phones"]
    start = np.array([p[0] for p in phones])
    end = np.array([p[1] for p in phones])
    assert start[0] == 0 and end[-1] == pytest.approx(20.0) and np.array_equal(start[1:], end[:-1])
    assert ((end - start) >= 0.05 - 1e-9).all() and ((end - start) <= 0.25 + 1e-9).all()
    names = [p[2] for p in phones]
    assert set(names) <= set(PHONE_NAMES) and len(set(names)) >= 10
    assert names.count("sil") >= 5  # pauses between word groups


def test_coarticulate_matches_the_full_dominance_sum():
    """The windowed sum equals the textbook sum over all segments (float64 reference)."""
    script = sample_script(6.0, seed=4)
    t = torch.linspace(-0.1, 6.1, 400, dtype=torch.float64)
    centre = torch.from_numpy((script.start + script.end) / 2)
    target = torch.tensor([PHONES[i].target for i in script.ids], dtype=torch.float64)
    a = torch.tensor([PHONES[i].alpha for i in script.ids], dtype=torch.float64)[:, [0, 1, 1, 0]]
    theta = torch.tensor([PHONES[i].theta for i in script.ids], dtype=torch.float64)
    tau = t[:, None] - centre
    rate = torch.where(tau < 0, theta[:, 0], theta[:, 1])
    spread = torch.tensor([1.0, 0.6, 0.6, 1.0], dtype=torch.float64)
    dom = a * torch.exp(-(rate * tau.abs())[..., None] * spread)
    reference = (dom * target).sum(1) / dom.sum(1)
    assert torch.allclose(coarticulate(script, t), reference, atol=1e-5)


def test_coarticulation_closes_bilabials_and_depends_on_context():
    script = sample_script(40.0, seed=5)
    centre = torch.from_numpy((script.start + script.end) / 2)
    ctl = coarticulate(script, centre)
    names = np.array(script.names)
    # lips close for /m/ and /p/
    assert float(ctl[torch.from_numpy(np.isin(names, ["m", "p"])), 0].max()) < 0.1
    # tongue consonants take the opening of their neighbours
    target = torch.tensor([PHONES[i].target[0] for i in script.ids], dtype=torch.float64)
    idx = torch.from_numpy(np.flatnonzero(np.isin(names[1:-1], ["t", "k", "n"])) + 1)
    context = (target[idx - 1] + target[idx + 1]) / 2
    assert corr(ctl[idx, 0], context) > 0.5 and float(ctl[idx, 0].std()) > 0.05
    # anticipatory rounding: a consonant before /u/ is rounder than one before /i/
    before = {v: [i for i in idx.tolist() if names[i + 1] == v] for v in ("u", "i")}
    assert float(ctl[before["u"], 2].mean()) > float(ctl[before["i"], 2].mean()) + 0.2


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "kwargs",
    [
        {"seconds": 0.0},
        {"seconds": -1.0},
        {"seconds": math.nan},
        {"seconds": 0.01},
        {"size": 16},
        {"size": 64.5},
        {"speaker": -1},
        {"seed": True},
        {"fps": 0.0},
    ],
)
def test_bad_arguments_raise_input_error(kwargs):
    args = {"seconds": 1.0, "size": 48} | kwargs
    with pytest.raises(InputError):
        make_corpus(**args)
