"""The synthetic face: analytic feature curves, their 68 iBUG landmarks, and a batched renderer.

Every feature outline is an analytic curve of the mouth controls, blink and head pose
(:func:`landmarks` gives the 68 points on them, exactly the drawn geometry); :func:`draw_face`
draws the face as signed-distance coverage, the small features supersampled, to
(T, size, size, 3) uint8 frames.

Example:
    >>> import torch
    >>> from facetorch.synthetic.speaker import make_speaker
    >>> motion = FaceMotion(torch.full((2, 4), 0.5), torch.zeros(2), torch.zeros(2, 3))
    >>> draw_face(make_speaker(0), motion, 64).shape, landmarks(make_speaker(0), motion, 64).shape
    (torch.Size([2, 64, 64, 3]), torch.Size([2, 68, 2]))
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import torch
from tqdm.auto import tqdm

from .motion import MAX_SHIFT
from .speaker import Speaker

__all__ = ["FaceMotion", "mouth_params", "landmarks", "draw_face", "SUPERSAMPLE_SIZE", "samples_per_pixel"]

SUPERSAMPLE_SIZE = 256
"""Image size whose pixel spacing the small features' samples match at every size (README: the synthetic speaker)."""
_SAMPLES = 2**21
"""Sample points evaluated at once (frames of a chunk are drawn in groups of about this many)."""

_JAW_SPAN = 0.2  # radians above the horizontal at which the jaw outline (points 0 and 16) starts
_OUTER_UPPER_S = (-1.0, -0.62, -0.28, 0.0, 0.28, 0.62, 1.0)  # points 48..54
_OUTER_LOWER_S = (0.62, 0.3, 0.0, -0.3, -0.62)  # points 55..59
_INNER_UPPER_S = (-1.0, -0.5, 0.0, 0.5, 1.0)  # points 60..64, times rho
_INNER_LOWER_S = (0.5, 0.0, -0.5)  # points 65..67, times rho
_BROW_S = (-1.0, -0.5, 0.0, 0.5, 1.0)
_NOSE_BASE_S = (-1.0, -0.5, 0.0, 0.5, 1.0)
_EYE_UPPER_S = (-1.0, -1 / 3, 1 / 3, 1.0)  # 36..39 / 42..45
_EYE_LOWER_S = (1 / 3, -1 / 3)  # 40, 41 / 46, 47


@dataclass
class FaceMotion:
    """Per-frame drive of the face.

    Attributes:
        controls: (T, 4) opening, width, rounding, jaw in [0, 1].
        blink: (T,) 0 = open, 1 = closed.
        pose: (T, 3) dx, dy (pixels), angle (degrees) of the rigid head motion.
    """

    controls: torch.Tensor
    blink: torch.Tensor
    pose: torch.Tensor

    def to(self, dtype: torch.dtype) -> FaceMotion:
        """The same motion in another floating dtype."""
        return FaceMotion(self.controls.to(dtype), self.blink.to(dtype), self.pose.to(dtype))


def _bump(s: torch.Tensor, p: float) -> torch.Tensor:
    return (1 - s * s).clamp(min=0) ** p


# ----------------------------------------------------------------------------- geometry


def mouth_params(speaker: Speaker, controls: torch.Tensor, size: int) -> dict[str, torch.Tensor]:
    """Lip-curve parameters in pixels from the mouth controls.

    Args:
        speaker: identity (rest shape).
        controls: (T, 4) opening, width, rounding, jaw.
        size: image size in pixels.

    Returns:
        dict of (T,) tensors: ``w`` half-width, ``rho`` inner half-width fraction,
        ``gu``/``gl`` upper/lower inner gaps, ``tu``/``tl`` lip thicknesses,
        ``chin`` jaw drop.
    """
    opening, width, rounding, jaw = controls.unbind(-1)
    gap = opening * (speaker.max_gap * size)
    return {
        "w": speaker.mouth_width * size * (0.85 + 0.3 * width) * (1 - 0.25 * rounding),
        "rho": 0.9 * (1 - 0.45 * rounding),
        "gu": 0.4 * gap,
        "gl": 0.6 * gap,
        "tu": speaker.upper_lip * size * (1 + 0.35 * rounding),
        "tl": speaker.lower_lip * size * (1 + 0.3 * rounding),
        "chin": jaw * (speaker.jaw_drop * size),
    }


def _lips(m: dict[str, torch.Tensor], s: torch.Tensor, bow: float) -> tuple[torch.Tensor, ...]:
    """Outer upper, inner upper, inner lower, outer lower y of the lips at abscissae ``s``."""
    inner = _bump(s / m["rho"], 0.8)
    iu, il = -m["gu"] * inner, m["gl"] * inner
    ou = iu - m["tu"] * _bump(s, 0.6) * (1 - bow * torch.exp(-((s / 0.22) ** 2)))
    ol = il + m["tl"] * _bump(s, 0.55)
    return ou, iu, il, ol


def _lids(sp: Speaker, size: int, s: torch.Tensor, blink: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Upper and lower eyelid y (relative to the eye-corner line) at ``s``."""
    closed = 0.5 * sp.eye_lower * size * _bump(s, 0.9)
    up = -sp.eye_upper * size * _bump(s, 0.75)
    lo = sp.eye_lower * size * _bump(s, 0.9)
    return closed + (up - closed) * (1 - blink), closed + (lo - closed) * (1 - blink)


def _brow(sp: Speaker, size: int, s: torch.Tensor, side: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Brow centre-line y (relative to its anchor) and thickness at ``s``; side −1 = image left."""
    centre = -sp.brow_arch * size * _bump(s + 0.15 * side, 1.0)
    thick = sp.brow_thickness * size * (0.8 - 0.2 * side * s)  # thicker at the inner end
    return centre, thick


def _nose_base(sp: Speaker, size: int, s: torch.Tensor) -> torch.Tensor:
    return sp.nose_base * size + 0.006 * size * _bump(s, 1.0)


def _head_radius(
    sp: Speaker, size: int, u: torch.Tensor, v: torch.Tensor, chin: torch.Tensor
) -> tuple[torch.Tensor, ...]:
    """Head outline function R (R = 1 on the outline, positively homogeneous in (u, v)).

    Upper half: the ellipse ``hypot(x, y)``; lower half: blended towards the square
    ``max(|x|, |y|)`` by the speaker's jaw squareness, with the chin lowered by ``chin``;
    ``x = u / a``, ``y = v / b``. Returns R, x, y and the half-axis b used.
    """
    a = sp.face_width * size
    lower = v > 0
    b = torch.where(lower, sp.face_bottom * size + chin, sp.face_top * size)
    x, y = u / a, v / b
    ellipse = torch.hypot(x, y)
    square = torch.maximum(x.abs(), y.abs())
    return ellipse + (sp.jaw_square * lower) * (square - ellipse), x, y, b


def _centre(sp: Speaker, size: int) -> tuple[float, float]:
    return sp.face_centre[0] * (size - 1), sp.face_centre[1] * (size - 1)


def landmarks(speaker: Speaker, motion: FaceMotion, size: int) -> torch.Tensor:
    """The 68 iBUG landmarks of the drawn face: points on its analytic curves.

    Curves are in the face frame (pixels, origin at the face centre, x right, y down), built from
    the bump ``β_p(s) = max(1 − s², 0)^p`` of a normalised abscissa s ∈ [−1, 1]. Lips (half-width
    w, s = x / w, inner half-width fraction ρ; all set by :func:`mouth_params`): inner upper
    ``−g_u β_.8(s/ρ)``, inner lower ``g_l β_.8(s/ρ)``, outer upper ``inner upper − t_u β_.6(s)
    (1 − bow · e^{−(s/.22)²})``, outer lower ``inner lower + t_l β_.55(s)``. Eyelids ``−h_u β_.75(s)``
    and ``h_l β_.9(s)`` close towards ``½ h_l β_.9(s)`` as the blink goes 0 → 1. Points: outer lip
    48–59, inner lip 60–67, jaw 0–16, brows' upper edges 17–26, nose bridge and base 27–35, lids
    36–47, moved by the head pose ``p = c + d + R(θ) q``.

    Args:
        speaker: identity.
        motion: per-frame controls, blink and pose (T frames).
        size: image size in pixels.

    Returns:
        (T, 68, 2) pixel x, y, dtype of ``motion.controls``.
    """
    sp, dt = speaker, motion.controls.dtype
    T = motion.controls.shape[0]
    m = {k: v[:, None] for k, v in mouth_params(sp, motion.controls, size).items()}

    def const(vals):
        return torch.tensor(vals, dtype=dt).expand(T, -1)

    pts = torch.zeros(T, 68, 2, dtype=dt)

    # jaw 0..16: rays from the face centre cut the outline at p / R(p)
    psi = torch.linspace(math.pi + _JAW_SPAN, -_JAW_SPAN, 17, dtype=dt)
    ray_u = (sp.face_width * size * torch.cos(psi)).expand(T, -1)
    ray_v = torch.sin(psi) * torch.where(psi.sin() > 0, sp.face_bottom * size + m["chin"], sp.face_top * size)
    radius = _head_radius(sp, size, ray_u, ray_v, m["chin"])[0]
    pts[:, 0:17, 0] = ray_u / radius
    pts[:, 0:17, 1] = ray_v / radius

    # brows 17..26 (upper edge), eyes 36..47
    for side, brow, eye in ((-1.0, 17, 36), (1.0, 22, 42)):
        bx, by = side * (sp.eye_x + 0.005) * size, (sp.eye_y - sp.brow_gap) * size
        s = const(_BROW_S)
        centre, thick = _brow(sp, size, s, side)
        pts[:, brow : brow + 5, 0] = bx + s * sp.brow_width * size
        pts[:, brow : brow + 5, 1] = by + centre - thick / 2
        ex, ey = side * sp.eye_x * size, sp.eye_y * size
        s = const(_EYE_UPPER_S + _EYE_LOWER_S)
        up, lo = _lids(sp, size, s, motion.blink[:, None])
        pts[:, eye : eye + 6, 0] = ex + s * sp.eye_width * size
        pts[:, eye : eye + 6, 1] = ey + torch.cat([up[:, :4], lo[:, 4:]], 1)

    # nose 27..35
    pts[:, 27:31, 1] = torch.linspace(sp.eye_y * size, sp.nose_tip * size, 4, dtype=dt)
    s = const(_NOSE_BASE_S)
    pts[:, 31:36, 0] = s * sp.nose_width * size
    pts[:, 31:36, 1] = _nose_base(sp, size, s)

    # lips 48..67
    my = sp.mouth_y * size
    s_out = const(_OUTER_UPPER_S + _OUTER_LOWER_S)
    ou, _, _, ol = _lips(m, s_out, sp.cupid_bow)
    pts[:, 48:60, 0] = s_out * m["w"]
    pts[:, 48:60, 1] = my + torch.cat([ou[:, :7], ol[:, 7:]], 1)
    s_in = const(_INNER_UPPER_S + _INNER_LOWER_S) * m["rho"]
    _, iu, il, _ = _lips(m, s_in, sp.cupid_bow)
    pts[:, 60:68, 0] = s_in * m["w"]
    pts[:, 60:68, 1] = my + torch.cat([iu[:, :5], il[:, 5:]], 1)

    return _to_image(pts, motion.pose, _centre(sp, size))


def _to_image(q: torch.Tensor, pose: torch.Tensor, centre: tuple[float, float]) -> torch.Tensor:
    """Face frame (T, N, 2) → image: p = c + d + R(θ) q."""
    a = torch.deg2rad(pose[:, 2])[:, None]
    c, s = torch.cos(a), torch.sin(a)
    x = centre[0] + pose[:, 0:1] + c * q[..., 0] - s * q[..., 1]
    y = centre[1] + pose[:, 1:2] + s * q[..., 0] + c * q[..., 1]
    return torch.stack([x, y], -1)


# ----------------------------------------------------------------------------- rendering


def _paint(img: torch.Tensor, alpha: torch.Tensor, colour: torch.Tensor) -> None:
    """In place ``img ← img + α (colour − img)``: img (B, 3, h, w), α (B, h, w), colour (3,) or (B, 3, h, w)."""
    img.lerp_(colour.view(1, 3, 1, 1) if colour.dim() == 1 else colour, alpha[:, None])


class _Grid:
    """Face-frame coordinates (u, v), each (B, n·h, n·w), of the n × n sample points of each pixel of a box.

    The samples of pixel (x, y) sit at ``x + (i + ½)/n − ½``, i = 0 … n − 1 (and likewise in y):
    the centres of the n × n equal cells of the pixel, spaced ``step = 1/n`` px.
    """

    def __init__(
        self, pose: torch.Tensor, centre: tuple[float, float], box: tuple[int, int, int, int], n: int = 1
    ) -> None:
        x0, y0, x1, y1 = box
        a = torch.deg2rad(pose[:, 2])[:, None, None]
        c, s = torch.cos(a), torch.sin(a)
        sub = (torch.arange(n, dtype=pose.dtype) + 0.5) / n - 0.5
        xs = (torch.arange(x0, x1, dtype=pose.dtype)[:, None] + sub).flatten()
        ys = (torch.arange(y0, y1, dtype=pose.dtype)[:, None] + sub).flatten()
        X = xs[None, None, :] - (centre[0] + pose[:, 0, None, None])
        Y = ys[None, :, None] - (centre[1] + pose[:, 1, None, None])
        self.u = c * X + s * Y
        self.v = c * Y - s * X
        self.step = 1.0 / n

    def sd(self, f: torch.Tensor) -> torch.Tensor:
        """First-order signed distance (pixels) of a level-set function sampled on the grid: f / |∇f|."""
        gy, gx = torch.gradient(f, dim=(1, 2))  # per sample step
        return f * self.step / torch.hypot(gx, gy).clamp(min=1e-6 * self.step)

    def cover(self, d: torch.Tensor) -> torch.Tensor:
        """Coverage of a sample's cell at signed distance ``d`` pixels (a ramp one sample spacing wide)."""
        return (0.5 - d / self.step).clamp_(0, 1)


def _box(pts: torch.Tensor, margin: float, size: int) -> tuple[int, int, int, int]:
    """Integer pixel box (x0, y0, x1, y1) around points (B, N, 2) of a chunk, clipped to the image."""
    lo = (pts.amin((0, 1)) - margin).floor().clamp(0, size - 1).long().tolist()
    hi = (pts.amax((0, 1)) + margin).ceil().clamp(0, size - 1).long().tolist()
    return lo[0], lo[1], hi[0] + 1, hi[1] + 1


def _rgb(c: tuple[float, float, float], dtype: torch.dtype) -> torch.Tensor:
    return torch.tensor(c, dtype=dtype)


def _background(sp: Speaker, size: int, dtype: torch.dtype) -> torch.Tensor:
    """(3, H, W) vertical gradient with a soft vignette."""
    y = torch.linspace(0, 1, size, dtype=dtype)
    top, bottom = _rgb(sp.background[0], dtype), _rgb(sp.background[1], dtype)
    grad = top[:, None, None] + y[None, :, None] * (bottom - top)[:, None, None]
    r2 = (y[:, None] - 0.45) ** 2 + (y[None, :] - 0.5) ** 2
    return grad * (1 - 0.25 * r2)


def _draw_head(img: torch.Tensor, g: _Grid, sp: Speaker, size: int, chin: torch.Tensor) -> None:
    """Hair behind, neck, shaded skin of the head and the front hair (the large, full-frame layers).

    These layers cover most pixels, so their distances are analytic and shared: the head
    outline function R is computed once, its gradient norm taken as that of the ellipse
    ``E = hypot(x, y)`` (``|∇E| = hypot(x/a, y/b) / E``), and the face and the two hair
    masses are the level sets R = 1, 1.03 and 1.1: ``d = (R − level) / |∇E|``.
    """
    dt = img.dtype
    u, v = g.u, g.v
    skin, hair = _rgb(sp.skin, dt).view(1, 3, 1, 1), _rgb(sp.hair, dt).view(1, 3, 1, 1)
    a = sp.face_width * size
    radius, x, y, b = _head_radius(sp, size, u, v, chin[:, None, None])
    r2 = x * x + y * y
    scale = (r2 / torch.addcmul((x / a) ** 2, y / b, y / b)).sqrt_()  # 1 / |∇E|

    def rows(lo: float, hi: float) -> slice:  # the grid rows where some v lies in [lo, hi]
        hit = torch.nonzero((v.amax((0, 2)) >= lo) & (v.amin((0, 2)) <= hi)).flatten()
        return slice(int(hit[0]), int(hit[-1]) + 1) if len(hit) else slice(0, 0)

    r = rows(-2 * size, 0.05 * size)
    _paint(
        img[..., r, :], g.cover(torch.maximum((radius[:, r] - 1.1) * scale[:, r], v[:, r] - 0.05 * size)), 0.8 * hair
    )
    r = rows(0.6 * sp.face_bottom * size, 2 * size)  # above, the face hides the neck
    _paint(img[..., r, :], g.cover(torch.maximum(u[:, r].abs() - sp.neck_width * size, -v[:, r])), 0.75 * skin)
    # Lambert shading of an ellipsoid lit from the upper left
    nz = (1 - 0.85 * r2).clamp_(min=0).sqrt_()
    light = (0.55 + 0.5 * (0.82 * nz - 0.35 * x - 0.45 * y).clamp_(min=0))[:, None]
    _paint(img, g.cover((radius - 1) * scale), light * skin)
    hairline = sp.hairline + 0.13  # lowest point of the hairline, at the temples
    r = rows(-2 * size, hairline * size)
    front = torch.maximum(
        (radius[:, r] - 1.03) * scale[:, r], v[:, r] - (sp.hairline * size + 0.12 * size * (u[:, r] / a) ** 2)
    )
    _paint(img[..., r, :], g.cover(front), light[..., r, :] * (0.75 * hair))


def _draw_cheek(img: torch.Tensor, g: _Grid, sp: Speaker, size: int) -> None:
    """A soft warm blush (no edge)."""
    r2 = ((g.u.abs() - 0.16 * size) ** 2 + (g.v - 0.08 * size) ** 2) / (0.05 * size) ** 2
    _paint(img, 0.12 * torch.exp(-r2), _rgb(sp.lip, img.dtype))


def _draw_eye(img: torch.Tensor, g: _Grid, sp: Speaker, size: int, blink: torch.Tensor, side: float) -> None:
    """Brow, eye white, iris, pupil and lash line of one eye (side −1 = image left)."""
    dt = img.dtype
    bx, by = side * (sp.eye_x + 0.005) * size, (sp.eye_y - sp.brow_gap) * size
    s = (g.u - bx) / (sp.brow_width * size)
    centre, thick = _brow(sp, size, s, side)
    brow = torch.maximum(g.sd((g.v - by - centre).abs() - thick / 2), (s.abs() - 1) * sp.brow_width * size)
    _paint(img, g.cover(brow), _rgb(sp.hair, dt) * 0.85)

    ex, ey = side * sp.eye_x * size, sp.eye_y * size
    half = sp.eye_width * size
    s = (g.u - ex) / half
    up, lo = _lids(sp, size, s, blink[:, None, None])
    v = g.v - ey
    side_limit = (g.u - ex).abs() - half
    open_ = g.cover(torch.maximum(torch.maximum(g.sd(up - v), g.sd(v - lo)), side_limit))
    _paint(img, open_, torch.tensor([0.93, 0.91, 0.88], dtype=dt))
    ir = sp.iris * size
    r = torch.hypot(g.u - ex, v + 0.15 * sp.eye_upper * size)
    _paint(img, torch.minimum(open_, g.cover(r - ir)), _rgb(sp.iris_colour, dt))
    _paint(img, torch.minimum(open_, g.cover(r - 0.45 * ir)), torch.tensor([0.05, 0.04, 0.04], dtype=dt))
    lash = torch.maximum(g.sd((v - up).abs() - 0.012 * size), side_limit)
    _paint(img, g.cover(lash), _rgb(sp.hair, dt) * 0.5)


def _draw_nose(img: torch.Tensor, g: _Grid, sp: Speaker, size: int) -> None:
    """Bridge line, nostrils and base curve."""
    skin = _rgb(sp.skin, img.dtype)
    mid, half_len = (sp.eye_y + sp.nose_tip) * size / 2, (sp.nose_tip - sp.eye_y) * size / 2
    bridge = torch.maximum(g.u.abs() - 0.004 * size, (g.v - mid).abs() - half_len)
    _paint(img, 0.35 * g.cover(bridge), skin * 0.6)
    half = sp.nose_width * size
    s = g.u / half
    base = _nose_base(sp, size, s)
    nostril = torch.hypot((g.u.abs() - 0.5 * half) / (0.012 * size), (g.v - base + 0.007 * size) / (0.006 * size)) - 1
    _paint(img, 0.8 * g.cover(g.sd(nostril)), skin * 0.25)
    stroke = torch.maximum(g.sd((g.v - base).abs() - 0.003 * size), (s.abs() - 1) * half)
    _paint(img, 0.6 * g.cover(stroke), skin * 0.5)


def _draw_mouth(img: torch.Tensor, g: _Grid, sp: Speaker, size: int, m: dict[str, torch.Tensor]) -> None:
    """Lips, the dark cavity and the teeth inside the inner-lip contour."""
    dt = img.dtype
    m = {k: x[:, None, None] for k, x in m.items()}
    s = g.u / m["w"]
    v = g.v - sp.mouth_y * size
    ou, iu, il, ol = _lips(m, s, sp.cupid_bow)
    lips = torch.maximum(torch.maximum(g.sd(ou - v), g.sd(v - ol)), g.u.abs() - m["w"])
    shade = (0.95 + 0.12 * torch.tanh(v / (0.01 * size)))[:, None]  # upper lip in shadow
    _paint(img, g.cover(lips), shade * _rgb(sp.lip, dt).view(1, 3, 1, 1))
    aperture = g.cover(torch.maximum(torch.maximum(g.sd(iu - v), g.sd(v - il)), g.u.abs() - m["rho"] * m["w"]))
    _paint(img, aperture, torch.tensor([0.2, 0.06, 0.07], dtype=dt))
    # incisor edges: shallow arcs, so the teeth show in the middle of the opening only,
    # and not at all until the lips are 2 pixels apart
    teeth, arc = torch.tensor([0.88, 0.86, 0.8], dtype=dt), (s / m["rho"]) ** 2
    aperture = aperture * ((m["gu"] + m["gl"]) / 2).clamp(max=1)
    _paint(img, torch.minimum(aperture, g.cover(g.sd(v + m["gu"] * (0.6 - 0.25 * arc)))), teeth)
    _paint(img, torch.minimum(aperture, g.cover(g.sd(m["gl"] * (0.8 + 0.1 * arc) - v))), teeth * 0.85)


def samples_per_pixel(size: int) -> int:
    """Sub-pixel samples n per pixel side of the small features at ``size`` px: ⌈SUPERSAMPLE_SIZE / size⌉.

    Example:
        >>> [samples_per_pixel(s) for s in (64, 96, 128, 256, 512)]
        [4, 3, 2, 1, 1]
    """
    return max(1, -(-SUPERSAMPLE_SIZE // size))


def _supersampled(img: torch.Tensor, g: _Grid, draw) -> None:
    """Draw onto the n × n samples of every pixel of ``img`` (B, 3, h, w) and store their means, in place."""
    n = round(1 / g.step)
    if n == 1:
        draw(img, g)
        return
    samples = img.repeat_interleave(n, -2).repeat_interleave(n, -1)
    draw(samples, g)
    img.copy_(torch.nn.functional.avg_pool2d(samples, n))


def draw_face(
    speaker: Speaker, motion: FaceMotion, size: int, chunk: int | None = None, progress: bool = False
) -> torch.Tensor:
    """Draw the face for every frame, anti-aliased.

    Each shape is a level-set function f of the face-frame point ``q = R(θ)ᵀ (p − c − d)``
    (negative inside); its coverage is ``α = clamp(½ − d / h, 0, 1)`` with the first-order signed
    distance ``d = f / |∇f|`` and the sample spacing h; regions intersect by ``max``. The small
    features (eyes and brows, nose, mouth) are drawn on n × n sub-pixel samples
    (:func:`samples_per_pixel`) and averaged; layers are composited back to front (background,
    hair, neck, skin, brows, eyes, nose, lips, mouth cavity, teeth).

    Args:
        speaker: identity.
        motion: per-frame controls, blink and pose (T frames).
        size: image height and width in pixels.
        chunk: frames rendered at once (default: about 2 million pixels' worth).
        progress: show a tqdm bar.

    Returns:
        (T, size, size, 3) uint8 RGB frames.
    """
    sp, dt = speaker, torch.float32
    T = motion.controls.shape[0]
    chunk = chunk or max(1, 2**21 // size**2)
    motion = motion.to(dt)
    pts = landmarks(sp, motion, size)
    mouth = mouth_params(sp, motion.controls, size)
    centre = _centre(sp, size)
    background = _background(sp, size, dt)
    # the head layers only where the hair, head or neck can be
    reach = 1.1 * sp.face_width * size + MAX_SHIFT + 2
    head_box = (max(int(centre[0] - reach), 0), 0, min(int(math.ceil(centre[0] + reach)) + 1, size), size)
    cheeks = torch.tensor([[-0.16, 0.08], [0.16, 0.08]]) * size
    regions = [  # (landmark indices, margin in pixels, draw)
        (
            list(range(17, 22)) + list(range(36, 42)),
            2 + 0.04 * size,
            lambda im, g, a, b: _draw_eye(im, g, sp, size, motion.blink[a:b], -1.0),
        ),
        (
            list(range(22, 27)) + list(range(42, 48)),
            2 + 0.04 * size,
            lambda im, g, a, b: _draw_eye(im, g, sp, size, motion.blink[a:b], 1.0),
        ),
        (list(range(27, 36)), 2 + 0.01 * size, lambda im, g, a, b: _draw_nose(im, g, sp, size)),
        (
            list(range(48, 68)),
            3,
            lambda im, g, a, b: _draw_mouth(im, g, sp, size, {k: x[a:b] for k, x in mouth.items()}),
        ),
    ]
    n = samples_per_pixel(size)
    frames = torch.empty(T, size, size, 3, dtype=torch.uint8)
    for a in tqdm(range(0, T, chunk), disable=not progress, desc="draw", unit="chunk"):
        b = min(a + chunk, T)
        pose = motion.pose[a:b]
        img = background.expand(b - a, -1, -1, -1).clone()
        x0, y0, x1, y1 = head_box
        _draw_head(img[..., y0:y1, x0:x1], _Grid(pose, centre, head_box), sp, size, mouth["chin"][a:b])
        cheek_pts = _to_image(cheeks.expand(b - a, -1, -1), pose, centre)
        x0, y0, x1, y1 = box = _box(cheek_pts, 0.15 * size, size)
        _draw_cheek(img[..., y0:y1, x0:x1], _Grid(pose, centre, box), sp, size)
        for idx, margin, draw in regions:
            x0, y0, x1, y1 = box = _box(pts[a:b, idx], margin, size)
            group = max(1, _SAMPLES // ((x1 - x0) * (y1 - y0) * n * n))
            for c in range(a, b, group):
                d = min(c + group, b)
                _supersampled(
                    img[c - a : d - a, :, y0:y1, x0:x1],
                    _Grid(pose[c - a : d - a], centre, box, n),
                    partial(draw, a=c, b=d),
                )
        frames[a:b] = img.mul_(255).round_().clamp_(0, 255).permute(0, 2, 3, 1).to(torch.uint8)
    return frames
