r"""Background plates: stretches of the training video that the face is rendered into, at their pose.

A still background makes a frozen head. :class:`Plates` keeps a few stretches of real
training frames (where the mouth is calmest: the rendered face covers the plate's, and a
plate's open jaw would show below a closed one) with their landmarks, and plays them so
that they continue smoothly (:meth:`Plates.sequence`): forward through a stretch, turning
back at its ends (ping-pong: the step at a turn equals the step before it), and cutting to
another stretch only where two frames' landmarks are as close as consecutive frames of the
recording mostly are (:data:`STABLE_POINTS`; :data:`CUT_QUANTILE` of its steps). So the head moves as the person's
own did, and no frame-to-frame change of the sequence exceeds the recording's.

The face is put onto each plate at the plate's pose (:func:`plate_pose`): the synthesised
face shape is mapped onto the plate's landmarks by the least-squares similarity
(:func:`facetorch.appearance.shape.similarity`) of the points the animation does not move — brows,
nose and eyes, not the mouth and jaw.

Example:
    >>> import torch
    >>> from facetorch.synthetic import make_corpus
    >>> corpus = make_corpus(seconds=2.0, size=64, seed=0)
    >>> plates = Plates.select(corpus.frames, corpus.landmarks, torch.arange(50), max_frames=20, stretch=10)
    >>> plates.frames.shape, plates.run_lengths.tolist(), plates.sequence(25).shape
    (torch.Size([20, 64, 64, 3]), [10, 10], torch.Size([25]))
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from ..appearance.hierarchy import Node
from ..appearance.shape import similarity
from ..core.checks import check_shape
from ..core.pca import BufferModule
from ..errors import InputError
from ..io.layout import IBUG68, mouth_opening
from ..io.video import decode_frames, encode_frames

__all__ = [
    "Plates",
    "STABLE_POINTS",
    "SNAP_WEIGHTS",
    "CUT_QUANTILE",
    "MOUTH_AGREEMENT",
    "landmark_steps",
    "mouth_agreement",
    "plate_pose",
    "on_plates",
]

STABLE_POINTS = IBUG68.regions["brows"] + IBUG68.regions["nose"] + IBUG68.regions["eyes"]
"""iBUG-68 points the animation does not move (brows, nose, eyes): the pose is fitted on them."""


CUT_QUANTILE = 0.9
"""A cut between stretches may change the landmarks by at most this quantile of the recording's steps."""


SNAP_WEIGHTS = torch.zeros(68)
"""How far each iBUG-68 point of the placed face moves onto the plate's own point: 1 for
:data:`STABLE_POINTS` and the upper jaw (0–2, 14–16), fading over jaw 3–4 and 12–13 to 0 on
the lower jaw and mouth, which the animation moves."""
SNAP_WEIGHTS[list(STABLE_POINTS)] = 1.0
SNAP_WEIGHTS[[0, 1, 2, 14, 15, 16]] = 1.0
SNAP_WEIGHTS[[3, 13]] = 2 / 3
SNAP_WEIGHTS[[4, 12]] = 1 / 3


MOUTH_AGREEMENT = (0.08, 0.16)
"""How far a rendered mouth corner (48 or 54) may lie from its plate's own, in plate mouth widths,
before :func:`mouth_agreement` starts to fall from 1, and where it reaches 0."""


def mouth_agreement(face: Tensor, plate: Tensor) -> Tensor:
    """How far a rendered mouth matches its plate's own: (B, 68, 2), (B, 68, 2) image landmarks → (B,) in [0, 1].

    From the farther of the two mouth corners (points 48 and 54) from the plate's, in the plate's
    mouth widths: 1 up to ``MOUTH_AGREEMENT[0]``, 0 from ``MOUTH_AGREEMENT[1]`` on, a smoothstep
    between. Where it is low the plate's expression (a smile's creases beside the corners) does
    not belong to the face rendered into it.

    Example:
        >>> plate = torch.zeros(1, 68, 2); plate[:, 54, 0] = 100.0
        >>> face = plate.clone(); face[:, 54, 0] += 20.0  # one corner 0.2 mouth widths out
        >>> mouth_agreement(plate, plate).tolist(), mouth_agreement(face, plate).tolist()
        ([1.0], [0.0])
    """
    check_shape(face, ["B", "68", "2"], "face")
    check_shape(plate, [str(face.shape[0]), "68", "2"], "plate")
    corners = [48, 54]
    moved = torch.linalg.vector_norm(face[:, corners] - plate[:, corners], dim=-1).amax(-1)
    width = torch.linalg.vector_norm(plate[:, 54] - plate[:, 48], dim=-1).clamp_min(1.0)
    lo, hi = MOUTH_AGREEMENT
    x = ((hi - moved / width) / (hi - lo)).clamp(0, 1)
    return x * x * (3 - 2 * x)


def landmark_steps(landmarks: Tensor) -> Tensor:
    """(T, 68, 2) → (T − 1,) mean displacement in pixels of the :data:`STABLE_POINTS` between consecutive frames."""
    check_shape(landmarks, ["T", "68", "2"], "landmarks")
    points = landmarks[:, list(STABLE_POINTS)]
    return torch.linalg.vector_norm(points[1:] - points[:-1], dim=-1).mean(-1)


def _distances(landmarks: Tensor) -> Tensor:
    """(P, 68, 2) → (P, P) mean distance of the stable points between every two frames."""
    points = landmarks[:, list(STABLE_POINTS)]
    return torch.linalg.vector_norm(points[:, None] - points[None], dim=-1).mean(-1)


def plate_pose(node: Node, shape: Tensor, landmarks: Tensor) -> tuple[Tensor, Tensor]:
    """The pose that puts aligned face shapes onto plates' landmarks, in :meth:`Node.place`'s convention.

    Args:
        node: the face node (68 points).
        shape: (B, 68, 2) aligned face shapes (e.g. ``node.appearance.decode_shape(c)``).
        landmarks: (B, 68, 2) the plates' landmarks.

    Returns:
        ``(linear, translation)``, (B, 2, 2) and (B, 2), such that
        ``node.place(shape, linear, translation)`` is the similarity of ``shape`` fitted on
        :data:`STABLE_POINTS` to ``landmarks`` (``linear`` is a scaled rotation, not a rotation).
    """
    check_shape(shape, ["B", "68", "2"], "shape")
    check_shape(landmarks, [str(shape.shape[0]), "68", "2"], "landmarks")
    positions = node.positions(list(STABLE_POINTS))
    linear, t = similarity(shape[:, positions], landmarks[:, list(STABLE_POINTS)].to(shape.dtype))
    # place(x, L, u) = (x − u) @ L = x @ linearᵀ + t  ⇔  L = linearᵀ, u = −t @ L⁻¹
    rotation = linear.transpose(-1, -2)
    return rotation, -(t[:, None] @ torch.linalg.inv(rotation))[:, 0]


def on_plates(node: Node, shape: Tensor, landmarks: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Aligned face shapes put onto plates: the landmarks to render the face at, and the pose.

    The shape is placed by :func:`plate_pose`; then each point moves onto the plate's own by
    :data:`SNAP_WEIGHTS` (what the model's shape cannot match of the plate's outline —
    a head turned a little, the brows' own shape — would otherwise show as a second outline).

    Args:
        node: the face node (68 points).
        shape: (B, 68, 2) aligned face shapes.
        landmarks: (B, 68, 2) the plates' landmarks.

    Returns:
        ``(points, rotation, translation)``: (B, 68, 2) image landmarks in the node's point
        order, and the pose of :func:`plate_pose` (for leaves placed by it).
    """
    rotation, translation = plate_pose(node, shape, landmarks)
    placed = node.place(shape, rotation, translation)
    weight = SNAP_WEIGHTS.to(shape.dtype)[node.indices][None, :, None]
    return torch.lerp(placed, landmarks[:, node.indices].to(shape.dtype), weight), rotation, translation


class Plates(BufferModule):
    """Stretches of training frames with their landmarks, played as a moving background.

    Buffers: ``video`` (N,) uint8 and ``packets`` (P,) long, the frames as an H.264 stream
    and its packet sizes (:func:`facetorch.io.video.encode_frames`, visually lossless: a
    model file holds them at a 25th of their raw size); ``landmarks`` (P, 68, 2) float pixel
    x, y; ``run_lengths`` (R,) long, the stretches' lengths (their concatenation is the
    frames); ``threshold`` () float, the largest landmark change (px, :func:`landmark_steps`)
    a cut between stretches may make; ``face_c`` (P, k), ``face_hue`` (P, K_hue), ``face_sat``
    (P, K_sat), the face's parameters of every plate frame as :meth:`store_faces` encoded them
    (empty if never stored: model files before version 13). :attr:`frames` (P, H, W, 3) uint8
    is the stream decoded (on first use). A state dict of format version 6 or 7 (raw
    ``frames``) loads too: its frames are encoded.
    """

    video: Tensor
    packets: Tensor
    landmarks: Tensor
    run_lengths: Tensor
    threshold: Tensor
    face_c: Tensor
    face_hue: Tensor
    face_sat: Tensor

    def __init__(self, frames: Tensor, landmarks: Tensor, run_lengths: Tensor, threshold: Tensor) -> None:
        super().__init__()
        video, packets = encode_frames(frames)
        self.register_buffer("video", video)
        self.register_buffer("packets", packets)
        self.register_buffer("landmarks", landmarks)
        self.register_buffer("run_lengths", run_lengths)
        self.register_buffer("threshold", threshold)
        for name in ("face_c", "face_hue", "face_sat"):
            self.register_buffer(name, landmarks.new_zeros(0, 0))
        self._frames: Tensor | None = None
        self._faces: tuple[Node, torch.dtype, tuple[Tensor, Tensor, Tensor]] | None = None

    @property
    def frames(self) -> Tensor:
        """(P, H, W, 3) uint8 the plate frames, decoded from :attr:`video` once."""
        if self._frames is None:
            self._frames = decode_frames(self.video, self.packets)
        return self._frames

    def faces(self, node: Node) -> tuple[Tensor, Tensor, Tensor]:
        """``node``'s parameters ``(c, b_hue, b_sat)`` of every plate frame, (P, k), (P, K_hue), (P, K_sat).

        Encoded (:meth:`Node.encode`, a batch of frames at a time) on first use for a node and dtype,
        and kept (:meth:`store_faces` and :meth:`use_stored_faces` keep them in the state); they are the
        base the video background's face is fitted into (:func:`facetorch.animation.parent.approximation`).
        """
        if len(self) == 0:
            raise InputError("the model has no background plates")
        dtype = node.mean_shape.dtype
        if self._faces is None or self._faces[0] is not node or self._faces[1] != dtype:
            rows = torch.arange(len(self))
            self._faces = (node, dtype, node.encode(self.frames, self.landmarks, rows=rows))
        return self._faces[2]

    def store_faces(self, node: Node) -> None:
        """Encode ``node``'s parameters of every plate frame (:meth:`faces`) into the buffers ``face_*``."""
        self.face_c, self.face_hue, self.face_sat = self.faces(node)

    def use_stored_faces(self, node: Node) -> None:
        """Take the buffers ``face_*`` as ``node``'s :meth:`faces` (the node they were stored for), if stored."""
        if self.face_c.shape[0] == len(self) > 0:
            self._faces = (node, node.mean_shape.dtype, (self.face_c, self.face_hue, self.face_sat))

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any) -> None:
        raw = state_dict.pop(prefix + "frames", None)  # format versions 6 and 7 held the frames raw
        if raw is not None:
            state_dict[prefix + "video"], state_dict[prefix + "packets"] = encode_frames(raw)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self._frames = self._faces = None

    @classmethod
    def empty(cls, dtype: torch.dtype = torch.float32) -> Plates:
        """No plates (a model trained before plates existed): the still background is used."""
        none = torch.zeros(0, dtype=dtype)
        frames = torch.zeros(0, 0, 0, 3, dtype=torch.uint8)
        return cls(frames, none.view(0, 68, 2), torch.zeros(0, dtype=torch.long), none.new_zeros(()))

    def __len__(self) -> int:
        return int(self.landmarks.shape[0])

    @classmethod
    def select(
        cls, frames: Tensor, landmarks: Tensor, usable: Tensor, max_frames: int = 96, stretch: int = 48
    ) -> Plates:
        """Pick calm stretches of a video, spread over its length.

        The usable frames are cut into ``max_frames // stretch`` equal parts; in each, the
        window of ``stretch`` consecutive usable frames with the smallest mean mouth opening
        (:func:`facetorch.io.layout.mouth_opening`) is kept. Spreading them over the video lets
        the head visit the places the person's did.

        Args:
            frames: (T, H, W, 3) uint8 training video.
            landmarks: (T, 68, 2) its landmarks.
            usable: (U,) sorted indices of frames with usable landmarks.
            max_frames: most frames kept (the model file holds them).
            stretch: frames per stretch (shortened to the longest run of usable frames if that is shorter).

        Raises:
            InputError: no 2 consecutive usable frames, or bad sizes.
        """
        check_shape(frames, ["T", "H", "W", "3"], "frames")
        check_shape(landmarks, [str(frames.shape[0]), "68", "2"], "landmarks")
        if max_frames < 2 or stretch < 2:
            raise InputError(f"plates need max_frames and stretch of at least 2, got {max_frames} and {stretch}")
        n = frames.shape[0]
        ok = torch.zeros(n, dtype=torch.bool)
        ok[usable.long()] = True
        ahead = torch.zeros(n + 1, dtype=torch.long)  # usable frames in a row from each frame on
        for i in range(n - 1, -1, -1):
            ahead[i] = ahead[i + 1] + 1 if ok[i] else 0
        stretch = min(stretch, max_frames, int(ahead.max()))
        if stretch < 2:
            raise InputError("plates need 2 consecutive usable frames; the video has none")
        opening = torch.full((n,), float("inf"), dtype=torch.float64)
        opening[ok] = mouth_opening(landmarks[ok].double()).nan_to_num(float("inf"))
        score = opening.unfold(0, stretch, 1).mean(-1)  # (n − stretch + 1,) window means
        score[ahead[: score.shape[0]] < stretch] = float("inf")
        parts = max(min(max_frames // stretch, n // stretch), 1)
        bounds = torch.linspace(0, score.shape[0], parts + 1).round().long().tolist()
        starts: list[int] = []
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            a = max(a, starts[-1] + stretch) if starts else a
            if a < b and torch.isfinite(score[a:b]).any():
                starts.append(a + int(score[a:b].argmin()))
        index = torch.cat([torch.arange(s, s + stretch) for s in starts])
        steps = landmark_steps(landmarks.float().nan_to_num())[ok[1:] & ok[:-1]]
        return cls(
            frames[index].clone(),
            landmarks[index].float().clone(),
            torch.full((len(starts),), stretch, dtype=torch.long),
            steps.quantile(CUT_QUANTILE).float(),
        )

    def sequence(self, n_frames: int) -> Tensor:
        """(n_frames,) plate indices that play the stretches smoothly (see the module notes).

        Within a stretch the frames play in order, turning at its ends. Once half a stretch
        has played, the first frame whose stable landmarks lie within :attr:`threshold` of a
        frame of another stretch cuts to it (the stretch visited longest ago first), which
        then plays on towards its farther end.

        Raises:
            InputError: no plates, or a negative length.
        """
        if len(self) == 0:
            raise InputError("the model has no background plates")
        if n_frames < 0:
            raise InputError(f"n_frames must be ≥ 0, got {n_frames}")
        ends = self.run_lengths.cumsum(0).tolist()
        starts = [0, *ends[:-1]]
        near = _distances(self.landmarks) <= float(self.threshold)
        visited = [-1] * len(starts)
        run, frame, direction, stay = 0, 0, 1, 0
        out = []
        for t in range(n_frames):
            out.append(frame)
            visited[run], stay = t, stay + 1
            if stay >= max(int(self.run_lengths[run]) // 2, 1):
                order = sorted((r for r in range(len(starts)) if r != run), key=visited.__getitem__)
                for r in order:
                    hits = near[frame, starts[r] : ends[r]].nonzero()[:, 0]
                    if hits.numel():
                        run, stay = r, 0
                        frame = starts[r] + int(hits[hits.numel() // 2])
                        direction = 1 if frame - starts[r] < ends[r] - frame else -1
                        break
                if stay == 0:
                    continue
            if not starts[run] <= frame + direction < ends[run]:
                direction = -direction
            frame += direction
        return torch.tensor(out, dtype=torch.long)
