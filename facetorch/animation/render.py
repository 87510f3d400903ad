r"""Rendering: model parameters → colour video frames over a background.

For a node and parameters ``c (T, k)``, ``b_hue (T, K_hue)``, ``b_sat (T, K_sat)``, the node
synthesises its aligned shape and RGB texture (:meth:`Node.synthesize`); the shape is placed at the
node's mean pose or a given one; the texture, clamped to [0, 1], is warped onto it
(:func:`facetorch.appearance.warp.from_reference`) and blended over the uint8 background with a feathered
alpha that belongs to the texture (the reference frame's mask eroded by ``feather`` px, blurred by
σ = feather / 2: :func:`feather_mask`), warped as a fourth channel. Only the landmarks' bounding box
is touched (a pixel can differ by one level between batchings). ``leaves=`` pastes each leaf's own
texture over the parent, at its shape placed in the parent's frame (:class:`LeafRegion`).

Example:
    >>> from facetorch.appearance.hierarchy import Hierarchy
    >>> from facetorch.synthetic import make_corpus
    >>> corpus = make_corpus(seconds=0.4, size=64, seed=2)
    >>> model = Hierarchy.fit(corpus, variance=0.9)
    >>> c, b_hue, b_sat = model.encode(corpus.frames, corpus.landmarks)["face"]
    >>> render_frames(model, c, b_hue, b_sat, corpus.frames[0]).shape
    torch.Size([10, 64, 64, 3])
"""

from __future__ import annotations

import math
import sys
from collections import deque
from collections.abc import Callable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Literal

import torch
import torch.nn.functional as F
from kornia.filters import gaussian_blur2d
from tqdm.auto import tqdm

from ..appearance.hierarchy import Hierarchy, Node
from ..appearance.warp import from_reference
from ..core.checks import check_shape
from ..errors import InputError
from .blend import bilinear_matrix, coarse_offsets, detail_layer, ring_differences
from .region import LeafParameters, LeafRegion

__all__ = ["feather_mask", "render_frames", "render_chunks"]


def feather_mask(mask: torch.Tensor, feather: float) -> torch.Tensor:
    """Soft alpha of a coverage mask: eroded by ``feather`` px, blurred by σ = feather / 2.

    Args:
        mask: (B, 1, H, W) bool or {0, 1}.
        feather: width in pixels; 0 gives the hard mask.

    Returns:
        (B, 1, H, W) float alpha in [0, 1], ≈ 0 at and outside the mask's edge.
    """
    check_shape(mask, ["B", "1", "H", "W"], "mask")
    if not (math.isfinite(feather) and feather >= 0):
        raise InputError(f"feather must be a non-negative number of pixels, got {feather}")
    alpha = mask.float() if not mask.is_floating_point() else mask
    radius = int(round(feather))
    if radius == 0:
        return alpha
    eroded = 1 - F.max_pool2d(1 - alpha, 2 * radius + 1, stride=1, padding=radius)
    sigma = feather / 2
    size = 2 * math.ceil(3 * sigma) + 1
    return gaussian_blur2d(eroded, (size, size), (sigma, sigma), border_type="constant")


def _canvas(background: torch.Tensor, part: slice, batch: int, index: torch.Tensor | None = None) -> torch.Tensor:
    """(H, W, 3) or (T, H, W, 3) uint8 → a fresh (B, H, W, 3) uint8 canvas for frames ``part``
    (frame t on ``background[index[t]]`` when an index is given)."""
    if background.dtype != torch.uint8:
        raise InputError(f"background must be uint8 RGB, got {background.dtype}")
    if background.dim() == 3:
        background = background[None]
    check_shape(background, ["B", "H", "W", "3"], "background")
    if index is not None:  # index_select copies whole frames (indexing with a tensor went element by element)
        return background.index_select(0, index[part])
    if background.shape[0] == 1:
        return background.expand(batch, -1, -1, -1).clone()
    if background[part].shape[0] != batch:
        raise InputError(f"background has {background.shape[0]} frames, the parameters have {batch}")
    return background[part].clone()


def _texture_alpha(node: Node, feather: float) -> torch.Tensor:
    """(1, 1, h, w) feathered alpha of a node's reference frame (outside the frame counts as outside).

    The alpha belongs to the texture: warped with it, it is ≈ 0 at the edge of the
    shape's hull and 1 half a feather inside, whatever the frame's shape.
    """
    radius = max(int(round(feather)), 0) if math.isfinite(feather) else 0
    mask = F.pad(node.frame.mask[None, None].float(), (radius,) * 4)
    alpha = feather_mask(mask, feather)
    return alpha[..., radius : alpha.shape[-2] - radius, radius : alpha.shape[-1] - radius]


@dataclass(frozen=True)
class _Seam:
    """How a face is matched to the frame it goes into (``blend="seam"``).

    ``ring``: px inside the outline where the colour difference is read (:func:`~facetorch.animation.blend.match_seam`);
    ``detail``: σ px of the frame's detail layer kept where ``keep`` (1, 1, P), at the node's
    mask pixels — 1 outside the mouth and jaw of its reference frame — is 1 (0: no detail kept);
    ``keep_upper`` (1, 1, P): the same, 1 outside the mouth, the jaw and the nose base
    (:data:`LOWER_FACE`, :data:`NEAR_MOUTH`), the mask where a frame's ``lower_detail`` is 0.
    """

    ring: int
    detail: float
    keep: torch.Tensor
    keep_upper: torch.Tensor


LOWER_FACE = (*range(3, 14), *range(48, 68))
"""iBUG-68 points whose convex hull is the lower face the animation moves: jaw 3–13 and the mouth."""

NEAR_MOUTH = tuple(range(31, 36))
"""The nose base (31–35): with :data:`LOWER_FACE` its hull also holds the folds beside the mouth."""


def _keep_mask(node: Node, margin: float, region: Sequence[int] = LOWER_FACE) -> torch.Tensor:
    """(1, 1, h, w) 1 in the node's reference frame away from a region (the lower face).

    The region is the convex hull of the iBUG-68 points ``region`` (those of the node) in its
    mean shape, grown by ``margin`` px and blurred by σ = margin / 2; all 1 if it has none.
    """
    frame = node.frame
    lower = [i for i in region if bool((node.indices == i).any())]
    if not lower:
        return torch.ones(1, 1, *frame.size)
    points = frame.points[node.positions(lower)].double()
    hull = _convex_hull(points)
    ys, xs = torch.meshgrid(torch.arange(frame.size[0]), torch.arange(frame.size[1]), indexing="ij")
    grid = torch.stack([xs, ys], -1).double()  # (h, w, 2)
    edge = hull.roll(-1, 0) - hull
    normal = torch.stack([edge[:, 1], -edge[:, 0]], -1)
    normal = normal / torch.linalg.vector_norm(normal, dim=-1, keepdim=True)
    # signed distance outside each edge (counter-clockwise hull: outside where the cross product is negative)
    outside = ((grid[..., None, :] - hull) * normal).sum(-1).amax(-1)
    lower_face = (outside <= margin).float()[None, None]
    return 1 - feather_mask(lower_face, 0.0) if margin <= 0 else 1 - _blur(lower_face, margin / 2)


def _blur(image: torch.Tensor, sigma: float) -> torch.Tensor:
    size = 2 * math.ceil(3 * sigma) + 1
    return gaussian_blur2d(image, (size, size), (sigma, sigma), border_type="replicate")


def _convex_hull(points: torch.Tensor) -> torch.Tensor:
    """(N, 2) → (M, 2) the convex hull's vertices in clockwise image order (monotone chain)."""
    pts = sorted(set(map(tuple, points.tolist())))

    def chain(seq: list[tuple[float, float]]) -> list[tuple[float, float]]:
        out: list[tuple[float, float]] = []
        for p in seq:
            while (
                len(out) >= 2
                and ((out[-1][0] - out[-2][0]) * (p[1] - out[-2][1]) - (out[-1][1] - out[-2][1]) * (p[0] - out[-2][0]))
                <= 0
            ):
                out.pop()
            out.append(p)
        return out

    lower, upper = chain(pts), chain(pts[::-1])
    return torch.tensor(lower[:-1] + upper[:-1], dtype=points.dtype)


_PAINT_BLOCK = 8
"""Frames warped and blended together: a block's working set stays below the allocator's threshold for
fresh pages (one chunk's warped crop at 512 px ran to ~70 MB, a fresh mapping every chunk; README: Speed)."""


def _paint(
    canvas: torch.Tensor,
    under: torch.Tensor,
    node: Node,
    texture: torch.Tensor,
    alpha: torch.Tensor,
    landmarks: torch.Tensor,
    seam: _Seam | None = None,
    lower_detail: torch.Tensor | None = None,
) -> None:
    """Blend a node's texture and alpha, warped to ``landmarks``, into ``canvas``.

    ``texture`` (B, 3, P) and ``alpha`` (1, 1, P) are the node's mask pixels
    (:meth:`~facetorch.appearance.warp.ReferenceFrame.vectorize`; the warp reads no others).

    ``canvas`` (B, H, W, 3) uint8 is written in place; ``under`` (1 or B, H, W, 3) uint8
    holds the pixels blended over (one background for all, or the canvas itself). Only
    the landmarks' bounding box (over the batch) is touched: the warp paints an image of
    that size, at landmarks moved to its corner, and the blend works on that crop alone,
    :data:`_PAINT_BLOCK` frames at a time (every step is frame by frame, so the blocks give
    the batch's result). With ``seam``, the face's colour is first matched to ``under`` along
    its outline (:func:`~facetorch.animation.blend.match_seam`, on the batch's crop) and, away
    from the lower face, its detail replaced by ``under``'s (:func:`_seam_blend`), a frame at a
    time on its own landmarks' box (which keeps a frame's working set in cache); ``lower_detail``
    (B,) in [0, 1] (None: 1) is how much of it is kept beside the mouth: the keep mask is
    ``keep_upper + w · (keep − keep_upper)`` (:class:`_Seam`), mixed before the warp.
    """
    height, width = canvas.shape[1:3]
    points = landmarks.detach()
    if not points.shape[0]:  # no frames: nothing to paint (and no bounding box)
        return
    box = _box(points.amin((0, 1)), points.amax((0, 1)), height, width)
    if box is None:
        return
    x0, y0, x1, y1 = box
    corner = torch.tensor([x0, y0], dtype=texture.dtype)
    blocks: list[tuple[torch.Tensor, torch.Tensor]] = []  # per block: the warped crop, the pixels below it
    rings: list[tuple[torch.Tensor, ...]] = []
    for lo in range(0, points.shape[0], _PAINT_BLOCK):
        part = slice(lo, lo + _PAINT_BLOCK)
        n = texture[part].shape[0]
        channels = [texture[part].clamp(0, 1).mul_(255), alpha.to(texture.dtype).expand(n, -1, -1)]
        if seam is not None:
            keep = (
                seam.keep
                if lower_detail is None
                else torch.lerp(seam.keep_upper, seam.keep, lower_detail[part, None, None].to(seam.keep.dtype))
            )
            channels.append(keep.to(texture.dtype).expand(n, -1, -1))
        rgba = node.frame.unvectorize(torch.cat(channels, 1))
        image, _ = from_reference(rgba, landmarks[part].to(texture.dtype) - corner, node.frame, (y1 - y0, x1 - x0))
        colour, weight = image[:, :3], image[:, 3:4]
        below = (under[part] if under.shape[0] > 1 else under)[:, y0:y1, x0:x1].permute(0, 3, 1, 2)  # uint8
        if seam is None:
            # + 0.5: the truncating cast to uint8 then rounds
            blend = torch.lerp(below.to(image.dtype).expand_as(colour), colour, weight).add_(0.5)
            canvas[part, y0:y1, x0:x1].permute(0, 3, 1, 2).copy_(blend)
            continue
        b, y, x, diff = ring_differences(colour, below.expand_as(colour), weight, seam.ring, tolerance=0.15 * 255)
        rings.append((b + lo, y, x, diff))
        blocks.append((image, below))
    if seam is None:
        return
    # the offsets of all frames on the batch's grid at once (one multigrid solve); then a frame at a time
    crop = (y1 - y0, x1 - x0)
    coarse = coarse_offsets([torch.cat(r) for r in zip(*rings, strict=True)], (points.shape[0], 3, *crop))
    # the offset's bilinear upsampling to the crop, as two matrices (a frame reads its window's rows of them)
    resample = [bilinear_matrix(n, m, coarse.dtype) for n, m in zip(coarse.shape[-2:], crop, strict=True)]
    for t, (low, high) in enumerate(zip(points.amin(1), points.amax(1), strict=True)):
        own = _box(low, high, height, width)  # outside it the frame's weight is 0: the canvas stays
        if own is not None:
            image, below = blocks[t // _PAINT_BLOCK]
            b = t % _PAINT_BLOCK
            u0, v0, u1, v1 = own
            window = (slice(v0 - y0, v1 - y0), slice(u0 - x0, u1 - x0))
            offset = resample[0][window[0]] @ coarse[t] @ resample[1][window[1]].T
            canvas[t, v0:v1, u0:u1].permute(2, 0, 1).copy_(
                _seam_blend(image[b], below[b if below.shape[0] > 1 else 0], offset, window, seam)
            )


def _box(low: torch.Tensor, high: torch.Tensor, height: int, width: int) -> tuple[int, int, int, int] | None:
    """(2,) lowest and highest x, y → the pixel box ``(x0, y0, x1, y1)`` that holds them, clipped to the image."""
    x0, y0 = (max(int(v), 0) for v in low.floor().tolist())
    x1, y1 = (min(int(v) + 1, n) for v, n in zip(high.ceil().tolist(), (width, height), strict=True))
    return (x0, y0, x1, y1) if x1 > x0 and y1 > y0 else None


def _seam_blend(
    image: torch.Tensor, below: torch.Tensor, offset: torch.Tensor, window: tuple[slice, slice], seam: _Seam
) -> torch.Tensor:
    """One frame's composite over ``window`` of its crop: (3, h', w') float, 0.5 above the colour (to round).

    ``image`` (5, h, w): the warped colour (0 .. 255), alpha and keep; ``below`` (3, h, w) uint8;
    ``offset`` (3, h', w'): the seam offset over the window (:func:`~facetorch.animation.blend.match_seam`).
    The colour gains the offset; where keep > 0 its detail is replaced by ``below``'s: below's
    detail less that of the composite (so the outline makes no edge); the layer is linear,
    D(below) − D(lerp(below, colour, weight)) = D(weight · (below − colour)), one blur over the
    window (edges replicated).
    """
    colour = offset.add_(image[:3][(..., *window)])
    weight, keep = image[3:4][(..., *window)], image[4:5][(..., *window)]
    base = below[(..., *window)].to(image.dtype)
    if seam.detail > 0:
        colour.addcmul_(keep.clamp(0, 1), detail_layer((base - colour).mul_(weight)[None], seam.detail)[0])
    return base.lerp_(colour.clamp_(0, 255), weight).add_(0.5)


class _Renderer:
    """A node and its leaf regions, ready to render batches."""

    def __init__(
        self,
        model: Hierarchy | Node,
        leaves: Mapping[str, LeafParameters] | None,
        feather: float,
        blend: str = "alpha",
        detail: float = 0.0,
    ) -> None:
        self.node = model.root if isinstance(model, Hierarchy) else model
        if not isinstance(self.node, Node):
            raise InputError(f"expected a Hierarchy or a Node, got {type(model).__name__}")
        if blend not in ("alpha", "seam"):
            raise InputError(f"blend must be 'alpha' or 'seam', got {blend!r}")
        if not (math.isfinite(detail) and detail >= 0):
            raise InputError(f"detail must be a non-negative number of pixels, got {detail}")
        ring = max(int(round(feather)), 1) if math.isfinite(feather) else 1
        self.seam = None
        if blend == "seam":
            keep, keep_upper = (
                self.node.frame.vectorize(_keep_mask(self.node, 2.0 * ring, region))
                for region in (LOWER_FACE, LOWER_FACE + NEAR_MOUTH)
            )
            self.seam = _Seam(ring, detail, keep, keep_upper)
        self.leaves = dict(leaves or {})
        self.regions = {}
        for name in self.leaves:
            if name not in self.node.subnodes:
                raise InputError(f"node {self.node.name!r} has no child {name!r}; children: {list(self.node.subnodes)}")
            self.regions[name] = LeafRegion(self.node, self.node.subnodes[name])
        self.alpha = self.node.frame.vectorize(_texture_alpha(self.node, feather))
        self.leaf_alpha = {
            name: region.leaf.frame.vectorize(_texture_alpha(region.leaf, feather))
            for name, region in self.regions.items()
        }

    def __call__(
        self,
        part: slice,
        params: LeafParameters,
        background: torch.Tensor,
        rotation: torch.Tensor | None,
        translation: torch.Tensor | None,
        index: torch.Tensor | None = None,
        points: torch.Tensor | None = None,
        lower_detail: torch.Tensor | None = None,
    ) -> torch.Tensor:
        node = self.node
        c, b_hue, b_sat = (p[part] if p is not None else None for p in params)
        c, b_hue, b_sat = node.check_parameters(c, b_hue, b_sat)
        batch = c.shape[0]
        per_frame = rotation is not None and rotation.dim() == 3
        pose = (rotation[part], translation[part]) if per_frame else (rotation, translation)
        canvas = _canvas(background, part, batch, index)
        with torch.no_grad():
            shape, texture = node.synthesize_pixels(c, b_hue, b_sat)
            _paint(
                canvas,
                background[None] if background.dim() == 3 and index is None else canvas,
                node,
                texture,
                self.alpha,
                node.place(shape, *pose) if points is None else points[part],
                self.seam,
                None if lower_detail is None else lower_detail[part],
            )
            for name, region in self.regions.items():
                leaf_params = region.leaf.check_parameters(
                    *(p[part] if p is not None else None for p in self.leaves[name]), who=f"leaf {name!r}"
                )
                if leaf_params[0].shape[0] != batch:
                    raise InputError(f"leaf {name!r} has {leaf_params[0].shape[0]} frames, the parent has {batch}")
                leaf_shape, leaf_texture = region.leaf.synthesize_pixels(*leaf_params)
                _paint(
                    canvas,
                    canvas,
                    region.leaf,
                    leaf_texture,
                    self.leaf_alpha[name],
                    node.place(region.place_shape(leaf_shape), *pose),
                )
        return canvas


def _check_pose(rotation: torch.Tensor | None, translation: torch.Tensor | None, n_frames: int) -> None:
    if (rotation is None) != (translation is None):
        raise InputError("give both rotation and translation, or neither (the mean pose)")
    if rotation is None or translation is None:
        return
    if rotation.dim() == 3:
        check_shape(rotation, [str(n_frames), "2", "2"], "rotation")
        check_shape(translation, [str(n_frames), "2"], "translation")
    else:
        check_shape(rotation, ["2", "2"], "rotation")
        check_shape(translation, ["2"], "translation")


def render_chunks(
    model: Hierarchy | Node,
    c: torch.Tensor,
    b_hue: torch.Tensor | None,
    b_sat: torch.Tensor | None,
    background: torch.Tensor,
    rotation: torch.Tensor | None = None,
    translation: torch.Tensor | None = None,
    feather: float = 3.0,
    leaves: Mapping[str, LeafParameters] | None = None,
    chunk: int = 64,
    progress: bool = False,
    workers: int = 1,
    background_index: torch.Tensor | None = None,
    blend: Literal["alpha", "seam"] = "alpha",
    detail: float = 0.0,
    landmarks: torch.Tensor | None = None,
    lower_detail: torch.Tensor | None = None,
) -> Iterator[torch.Tensor]:
    """Render frames a chunk at a time (for :func:`facetorch.io.video.write_video`).

    Args:
        model: a hierarchy (its root is rendered) or a node.
        c: (T, k) appearance parameters of the node.
        b_hue, b_sat: (T, K_hue), (T, K_sat) colour weights (None: the mean colour).
        background: (H, W, 3) one uint8 frame for all, or (T, H, W, 3); or (P, H, W, 3)
            plates with ``background_index``.
        rotation, translation: the pose per frame, (T, 2, 2) and (T, 2), or one (2, 2)
            and (2,) for all; None: the node's mean pose. ``rotation`` may be any linear
            map, e.g. a scaled rotation (:func:`facetorch.animation.plates.plate_pose`).
        feather: width of the soft mask edge in pixels.
        leaves: leaf name → (c, b_hue, b_sat), each (T, ·), pasted over the rendered node.
        chunk: frames per chunk.
        progress: show a tqdm bar.
        workers: chunks rendered at the same time, each by its own thread with one torch
            thread (the operators release the GIL); at most ``2 · workers`` chunks are
            held. 1 renders on the calling thread with its torch threads.
        background_index: (T,) long, the plate each frame is rendered into (None: see ``background``).
        blend: ``"alpha"``, the feathered alpha alone; ``"seam"``, the face's colour matched to
            the background along its outline first (:func:`facetorch.animation.blend.match_seam`).
        detail: with ``"seam"``, σ px of the background's detail layer that replaces the
            face's away from the mouth and lower jaw (:func:`facetorch.animation.blend.detail_layer`; 0: none).
        landmarks: (T, N, 2) image points to render the node at, instead of its shape placed
            by the pose (which still places the leaves), e.g. from :func:`facetorch.animation.plates.on_plates`.
        lower_detail: (T,) in [0, 1], with ``detail``: how much of the background's detail is kept
            beside the mouth, between it and the nose base (None: all, as elsewhere away from the
            mouth and jaw; 0: none), e.g. :func:`facetorch.animation.plates.mouth_agreement` of the
            face and its plate, so that a plate's smile lines stay off a face that does not smile.

    Yields:
        (t, H, W, 3) uint8 frames, t ≤ chunk, in order; the same for any ``workers``.
        No frames (T = 0) yield one (0, H, W, 3) chunk, its inputs checked like any.

    Raises:
        InputError: on parameters of the wrong size or with NaN, a bad background or pose.
    """
    if not isinstance(c, torch.Tensor):
        raise InputError(f"c must be a tensor, got {type(c).__name__}")
    check_shape(c, ["T", "K"], "c")
    if chunk < 1:
        raise InputError(f"chunk must be a positive number of frames, got {chunk}")
    if workers < 1:
        raise InputError(f"workers must be a positive number of threads, got {workers}")
    n_frames = c.shape[0]
    _check_pose(rotation, translation, n_frames)
    if background_index is not None:
        check_shape(background_index, [str(n_frames)], "background_index")
        if background.dim() != 4 or (
            n_frames and not 0 <= int(background_index.min()) <= int(background_index.max()) < background.shape[0]
        ):
            raise InputError(
                f"background_index must index the {background.shape[0]} frames of a (P, H, W, 3) background"
            )
    elif background.dim() == 4 and background.shape[0] != n_frames:
        raise InputError(f"background has {background.shape[0]} frames, the parameters have {n_frames}")
    renderer = _Renderer(model, leaves, feather, blend, detail)
    if landmarks is not None:
        check_shape(landmarks, [str(n_frames), str(renderer.node.n_points), "2"], "landmarks")
    if lower_detail is not None:
        check_shape(lower_detail, [str(n_frames)], "lower_detail")
        if n_frames and not bool(((lower_detail >= 0) & (lower_detail <= 1)).all()):
            raise InputError("lower_detail must lie in [0, 1] (NaN does not)")
    parts = [slice(start, start + chunk) for start in range(0, n_frames, chunk)] or [slice(0, 0)]
    chunks = _ordered_map(
        lambda part: renderer(
            part, (c, b_hue, b_sat), background, rotation, translation, background_index, landmarks, lower_detail
        ),
        parts,
        workers,
    )
    yield from tqdm(chunks, total=len(parts), desc="render", disable=not progress)


def _ordered_map(fn: Callable[[Any], torch.Tensor], items: Sequence[Any], workers: int) -> Iterator[torch.Tensor]:
    """``map(fn, items)``; with ``workers`` > 1 on as many threads, one torch thread each, ``2 · workers`` ahead."""
    if workers == 1:
        yield from map(fn, items)
        return
    caller_threads = torch.get_num_threads()

    def one_thread(item: Any) -> torch.Tensor:
        torch.set_num_threads(1)  # this thread's intra-op team: two workers, not two teams of two, on two cores
        return fn(item)

    pool = ThreadPoolExecutor(workers, thread_name_prefix="render")
    try:
        pending: deque[Future[torch.Tensor]] = deque()
        for item in items:
            pending.append(pool.submit(one_thread, item))
            if len(pending) == 2 * workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    finally:
        pool.shutdown(cancel_futures=True)
        torch.set_num_threads(caller_threads)  # new threads take the last count set: give them the caller's back


def render_frames(
    model: Hierarchy | Node,
    c: torch.Tensor,
    b_hue: torch.Tensor | None,
    b_sat: torch.Tensor | None,
    background: torch.Tensor,
    rotation: torch.Tensor | None = None,
    translation: torch.Tensor | None = None,
    feather: float = 3.0,
    leaves: Mapping[str, LeafParameters] | None = None,
) -> torch.Tensor:
    """Render all frames at once: (T, H, W, 3) uint8, (0, H, W, 3) for T = 0.

    The arguments are those of :func:`render_chunks`.
    """
    (frames,) = render_chunks(
        model, c, b_hue, b_sat, background, rotation, translation, feather, leaves, chunk=sys.maxsize
    )  # one chunk: every frame
    return frames
