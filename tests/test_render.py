"""Rendering face parameters into colour frames, feathered blending, chunked streaming, leaf pasting."""

from __future__ import annotations

import math

import pytest
import scipy.ndimage
import torch

from facetorch import parent
from facetorch.animation.render import feather_mask, render_chunks, render_frames
from facetorch.appearance.hierarchy import Hierarchy
from facetorch.appearance.warp import from_reference
from facetorch.errors import InputError
from facetorch.io.video import read_video, write_video
from facetorch.synthetic import make_corpus

PSNR_FLOOR_DB = 27.0
"""Measured 33.4 dB mean, 30.2 dB worst frame, on this fixture (96 px, 40 frames, 98 % of the variance kept)."""


@pytest.fixture(scope="module")
def fitted():
    corpus = make_corpus(seconds=1.6, size=96, speaker=1, seed=4)
    model = Hierarchy.fit(corpus)
    codes = model.encode(corpus.frames, corpus.landmarks)
    pose = model.root.extract(corpus.frames, corpus.landmarks)
    return corpus, model, codes, (pose["rotation"], pose["translation"])


def _psnr_in_hull(a: torch.Tensor, b: torch.Tensor, model: Hierarchy, landmarks: torch.Tensor) -> torch.Tensor:
    """(B,) PSNR in dB of uint8 frames inside the face hull (the face triangles at the landmarks)."""
    frame = model.root.frame
    ones = torch.ones(landmarks.shape[0], 1, *frame.size)
    hull = from_reference(ones, landmarks, frame, tuple(a.shape[1:3]))[1][:, 0]
    error = (a.float() - b.float()).pow(2).mean(-1)
    mse = (error * hull).sum((1, 2)) / hull.sum((1, 2))
    return 10 * torch.log10(255.0**2 / mse)


def test_render_of_own_parameters_resembles_the_frame(fitted):
    corpus, model, codes, pose = fitted
    out = render_frames(model, *codes["face"], corpus.frames, *pose)
    assert out.dtype == torch.uint8 and out.shape == corpus.frames.shape
    psnr = _psnr_in_hull(out, corpus.frames, model, corpus.landmarks)
    assert float(psnr.min()) > PSNR_FLOOR_DB
    # at the mean pose and over another background it is still the face, not the frame
    grey = torch.full_like(corpus.frames[0], 128)
    moved = render_frames(model, *codes["face"], grey)
    assert float(_psnr_in_hull(moved, corpus.frames, model, corpus.landmarks).mean()) < float(psnr.mean())


def same_frames(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Equal uint8 frames but for float32 rounding: a matrix product's rounding depends on the batch
    it runs in (torch's portable kernels, ATEN_CPU_CAPABILITY=default, move 1 value in 1.1 million of
    this fixture across a grey level's rounding boundary; AVX2 none), so at most 1 grey level on at
    most 1 value in 10 000."""
    d = (a.int() - b.int()).abs()
    return a.shape == b.shape and int(d.max()) <= 1 and int((d > 0).sum()) <= d.numel() // 10_000


def test_batch_equals_singles_and_chunks(fitted):
    corpus, model, codes, pose = fitted
    whole = render_frames(model, *codes["face"], corpus.frames, *pose)
    for i in (0, 7):
        one = render_frames(model, *(x[i : i + 1] for x in codes["face"]), corpus.frames[i], pose[0][i], pose[1][i])
        assert same_frames(one[0], whole[i])
    chunks = list(render_chunks(model, *codes["face"], corpus.frames, *pose, chunk=16))
    assert [c.shape[0] for c in chunks] == [16, 16, 8]
    assert same_frames(torch.cat(chunks), whole)
    # chunks rendered by three threads at once come back in order, and the caller keeps its torch threads
    threads = torch.get_num_threads()
    threaded = list(render_chunks(model, *codes["face"], corpus.frames, *pose, chunk=8, workers=3))
    assert [c.shape[0] for c in threaded] == [8] * 5 and same_frames(torch.cat(threaded), whole)
    assert torch.get_num_threads() == threads


def test_an_empty_trajectory_renders_no_frames_of_the_background_size(fitted):
    corpus, model, codes, pose = fitted
    empty = {name: tuple(x[:0] for x in params) for name, params in codes.items()}
    height, width = corpus.frames.shape[1:3]
    for background in (corpus.frames[0], corpus.frames[:0]):
        out = render_frames(model, *empty["face"], background, *(x[:0] for x in pose), leaves={"mouth": empty["mouth"]})
        assert out.shape == (0, height, width, 3) and out.dtype == torch.uint8
    chunks = list(render_chunks(model, *empty["face"], corpus.frames[0], chunk=8, workers=2))
    assert [c.shape for c in chunks] == [(0, height, width, 3)]
    # and an empty trajectory is checked like any other
    with pytest.raises(InputError, match="weights"):
        render_frames(model, empty["face"][0][:, :-1], None, None, corpus.frames[0])
    with pytest.raises(InputError, match="uint8"):
        render_frames(model, *empty["face"], corpus.frames[0].float())
    with pytest.raises(InputError, match="frames"):
        render_frames(model, *empty["face"], corpus.frames[:1])


def test_feather_mask_against_scipy_erosion():
    mask = torch.zeros(1, 1, 40, 50, dtype=torch.bool)
    mask[0, 0, 5:35, 8:45] = True
    mask[0, 0, 15:20, 20:30] = False  # a hole
    assert torch.equal(feather_mask(mask, 0), mask.float())
    alpha = feather_mask(mask, 4.0)
    eroded = scipy.ndimage.binary_erosion(mask[0, 0].numpy(), structure=torch.ones(9, 9).numpy(), border_value=1)
    blurred = scipy.ndimage.gaussian_filter(eroded.astype("float64"), 2.0, mode="constant", truncate=3.0)
    torch.testing.assert_close(alpha[0, 0].double(), torch.from_numpy(blurred), atol=2e-3, rtol=0)
    assert float(alpha[~mask].max()) < 0.05  # nothing shows outside the hull
    assert float(alpha.max()) > 0.95  # and fully inside, away from edges and the hole


def test_pasting_a_leaf_changes_only_its_region_and_restores_the_mouth(fitted):
    corpus, model, codes, pose = fitted
    mouth_c = codes["mouth"]
    face = parent.approximation(model, *mouth_c)
    base = render_frames(model, *face, corpus.frames, *pose)
    pasted = render_frames(model, *face, corpus.frames, *pose, leaves={"mouth": mouth_c})
    # the mouth pixels: the frame's mouth hull, dilated by the feather's reach
    mframe = model["mouth"].frame
    hull = from_reference(torch.ones(corpus.n_frames, 1, *mframe.size), corpus.landmarks[:, 48:], mframe, corpus.size)[
        1
    ]
    near = torch.nn.functional.max_pool2d(hull.float(), 13, stride=1, padding=6)[:, 0].bool()
    assert torch.equal(pasted[~near], base[~near])

    def err(x):
        return (x.float() - corpus.frames.float())[hull[:, 0]].pow(2).mean()

    assert err(pasted) < err(base)


def test_render_chunks_stream_into_write_video(fitted, tmp_path):
    corpus, model, codes, _ = fitted
    audio = torch.zeros(round(corpus.n_frames / 25 * 32000))
    path = tmp_path / "out.mp4"
    write_video(path, render_chunks(model, *codes["face"], corpus.frames[0], chunk=8), audio, fps=25)
    frames, fps = read_video(path)[:2]
    assert frames.shape[0] == corpus.n_frames and math.isclose(fps, 25.0)


def test_bad_input(fitted):
    corpus, model, codes, pose = fitted
    c, b_hue, b_sat = codes["face"]
    with pytest.raises(InputError, match="tensor"):
        render_frames(model, c.tolist(), b_hue, b_sat, corpus.frames[0])
    with pytest.raises(InputError, match="uint8"):
        render_frames(model, c, b_hue, b_sat, corpus.frames[0].float())
    with pytest.raises(InputError, match="both"):
        render_frames(model, c, b_hue, b_sat, corpus.frames[0], rotation=pose[0])
    with pytest.raises(InputError, match="NaN"):
        render_frames(model, c.clone().fill_(float("nan")), b_hue, b_sat, corpus.frames[0])
    with pytest.raises(InputError, match="weights"):
        render_frames(model, c[:, :-1], b_hue, b_sat, corpus.frames[0])
    with pytest.raises(InputError, match="frames"):
        render_frames(model, c, b_hue, b_sat, corpus.frames[:3])
    with pytest.raises(InputError, match="eyes"):
        render_frames(model, c, b_hue, b_sat, corpus.frames[0], leaves={"eyes": codes["mouth"]})
    with pytest.raises(InputError, match="feather"):
        render_frames(model, c, b_hue, b_sat, corpus.frames[0], feather=-1.0)
    with pytest.raises(InputError, match="workers"):
        next(render_chunks(model, c, b_hue, b_sat, corpus.frames[0], workers=0))
    for weights in (torch.full((c.shape[0],), 1.5), torch.full((c.shape[0],), float("nan")), torch.ones(3)):
        with pytest.raises(InputError, match="lower_detail"):
            next(render_chunks(model, c, b_hue, b_sat, corpus.frames[0], blend="seam", lower_detail=weights))
    with pytest.raises(InputError, match="NaN"):  # a worker's error reaches the caller
        list(render_chunks(model, c.clone().fill_(float("nan")), b_hue, b_sat, corpus.frames[0], chunk=8, workers=2))
