"""Video in and out with PyAV: RGB frames at a constant frame rate in, H.264 + AAC out.

Frames are (T, H, W, 3) uint8 RGB and frame k shows at t_0 + k / fps. A stream whose every
frame interval is within a quarter frame of 1 / fps (its nominal rate) is read as it is; a
variable-rate one, or any when a target ``fps`` is asked for, is resampled by its timestamps:
output frame k takes the decoded frame nearest to t_0 + k / fps, the earlier one on a tie.
:func:`frame_rate_plan` returns that index map, so per-frame data (landmarks) can follow.
:func:`write_video` streams chunks of frames and blocks of sound into H.264 (yuv420p, odd sizes
padded by repeating the last row / column) with an AAC mono track, encoding a chunk on a thread
while the next is made (an iterable must not overwrite a chunk it has yielded: two are held);
``lossless=True`` writes RGB H.264 at qp = 0, which decodes bit-exactly. The output is written
beside the target and renamed into place when complete. :func:`encode_frames` /
:func:`decode_frames` hold frames in memory as H.264 packets (the model file's background plates).

Example:
    >>> import torch
    >>> times = torch.tensor([0.0, 0.04, 0.12, 0.16], dtype=torch.float64)  # 0.08 s missing
    >>> index, grid, fps = frame_rate_plan(times, 25.0)
    >>> index.tolist(), fps
    ([0, 1, 1, 2, 3], 25.0)
"""

from __future__ import annotations

import itertools
import math
import numbers
import os
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from fractions import Fraction
from pathlib import Path

import av
import numpy as np
import torch
from tqdm.auto import tqdm

from ..core.rates import SAMPLE_RATE, VIDEO_FPS
from ..errors import InputError, MediaError
from .files import atomic_file, one_line, positive_int

__all__ = [
    "read_video",
    "decode_video",
    "read_image_folder",
    "frame_rate_plan",
    "write_video",
    "encode_frames",
    "decode_frames",
    "PLATE_CRF",
]

_CFR_TOLERANCE = 0.25
"""Largest deviation of a frame interval from 1 / fps, in frames, still counted as constant rate."""

_TIE = 1e-3
"""Times closer than this (in frames) to the midpoint between two frames count as a tie."""

_CHUNK = 64
"""Frames per chunk when a whole (T, H, W, 3) tensor is written."""


def frame_rate_plan(
    timestamps: torch.Tensor, nominal_fps: float, fps: float | None = None
) -> tuple[torch.Tensor | None, torch.Tensor, float]:
    """Decide how decoded frames become a constant-rate sequence.

    Args:
        timestamps: (T,) float64 presentation times of the decoded frames, increasing, s.
        nominal_fps: the stream's nominal frame rate.
        fps: a target rate; ``None`` keeps a constant-rate stream as it is and resamples
            a variable-rate one to ``nominal_fps``.

    Returns:
        (index, times, fps): ``index`` (T',) int64 decoded frame shown at each output
        frame, or ``None`` when the frames are kept as they are; ``times`` (T',) float64
        output times; ``fps`` the output rate.
    """
    intervals = torch.diff(timestamps) * nominal_fps
    if fps is None and bool(((intervals - 1).abs() <= _CFR_TOLERANCE).all()):
        return None, timestamps, float(nominal_fps)
    rate = float(fps if fps is not None else nominal_fps)
    n = int(round(float(timestamps[-1] - timestamps[0]) * rate)) + 1
    grid = timestamps[0] + torch.arange(n, dtype=torch.float64) / rate
    midpoints = (timestamps[1:] + timestamps[:-1]) / 2
    # nearest frame; a tie (a single dropped frame) goes to the earlier one, still on screen
    index = torch.searchsorted(midpoints, grid - _TIE / rate, right=True)
    return index, grid, rate


def decode_video(
    path: str | os.PathLike, *, rows: Sequence[int] | None = None, progress: bool = False
) -> tuple[torch.Tensor, torch.Tensor, float]:
    """Decode a file's first video stream, as stored.

    Args:
        path: any file FFmpeg reads.
        rows: keep only these stored frames, in this order (repeats allowed); the others are
            decoded and let go without their RGB conversion. ``None`` keeps every frame.
        progress: show a tqdm bar while decoding.

    Returns:
        (frames, timestamps, nominal_fps): frames (T, H, W, 3) uint8 RGB (``(len(rows), H, W,
        3)`` with ``rows``), timestamps (T,) float64 presentation times in s of every stored
        frame, and the stream's nominal rate.

    Raises:
        MediaError: naming the file, if it is missing, corrupt, has no video stream or
            no frames, its timestamps do not increase, or ``rows`` asks for a frame it lacks.
    """
    frames, timestamps, rate = _decode(Path(path), rows, progress)
    if rows is not None and max(rows) >= timestamps.shape[0]:
        raise MediaError(f"{path}: frame {max(rows)} asked for, the video holds {timestamps.shape[0]}")
    return frames, timestamps, rate


def _decode(path: Path, rows: Sequence[int] | None, progress: bool) -> tuple[torch.Tensor, torch.Tensor, float]:
    """:func:`decode_video` without its check that ``rows`` lie in the video (those past
    its end are left unfilled)."""
    if not path.is_file():
        raise MediaError(f"{path}: no such video file")
    slots = None if rows is None else _slots(rows)
    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise MediaError(f"{path}: has no video stream")
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            rate = stream.guessed_rate or stream.average_rate
            buf, times = None, []
            bar = tqdm(total=stream.frames or None, desc=f"decode {path.name}", unit="frame", disable=not progress)
            for frame in container.decode(stream):
                k, shape = len(times), (frame.height, frame.width, 3)
                if buf is None:
                    buf = np.empty((max(stream.frames, 1) if slots is None else len(rows), *shape), np.uint8)
                elif slots is None and k == len(buf):  # the container under-reported its frame count
                    buf = np.concatenate([buf, np.empty_like(buf)])
                if shape != buf.shape[1:]:
                    raise MediaError(f"{path}: frame size changes from {buf.shape[1:3]} to {shape[:2]}")
                if slots is None or k in slots:  # a frame not kept is let go without its RGB conversion
                    buf[k if slots is None else slots[k]] = frame.to_ndarray(format="rgb24")
                times.append(frame.time)
                bar.update()
            bar.close()
    except MediaError:
        raise
    except (av.error.FFmpegError, OSError, ValueError) as e:
        raise MediaError(f"{path}: unreadable or corrupt video file ({one_line(e)})") from None
    if not times:
        raise MediaError(f"{path}: video stream holds no frames")
    if rate is None:
        known = [t for t in times if t is not None]
        rate = 1 / float(np.median(np.diff(known))) if len(known) > 1 else VIDEO_FPS
    rate = float(rate)
    timestamps = torch.tensor([t if t is not None else i / rate for i, t in enumerate(times)], dtype=torch.float64)
    if len(times) > 1 and not bool((torch.diff(timestamps) > 0).all()):
        raise MediaError(f"{path}: video timestamps do not increase")
    return torch.from_numpy(buf if slots is not None else buf[: len(times)]), timestamps, rate


def read_video(
    path: str | os.PathLike,
    fps: float | None = None,
    *,
    rows: Sequence[int] | None = None,
    progress: bool = False,
) -> tuple[torch.Tensor, float, torch.Tensor]:
    """Read a video as constant-frame-rate RGB frames (see the module docs for VFR files).

    Args:
        path: any file FFmpeg reads.
        fps: resample to this rate; ``None`` keeps a constant-rate file's own frames and
            resamples a variable-rate file to its nominal rate.
        rows: keep only these frames of the constant-rate sequence, in this order (the rest
            are never held; a file that is resampled is decoded twice); ``None`` keeps them all.
        progress: show a tqdm bar while decoding.

    Returns:
        (frames, fps, timestamps): frames (T, H, W, 3) uint8 RGB (``(len(rows), H, W, 3)``
        with ``rows``), the frame rate, and (T,) float64 presentation times in seconds of
        every frame of the sequence.

    Raises:
        MediaError: as ``decode_video``, or if ``rows`` asks for a frame past the end.
    """
    frames, times, nominal = _decode(Path(path), rows, progress)
    index, times, rate = frame_rate_plan(times, nominal, fps)
    if rows is not None and max(rows) >= times.shape[0]:
        raise MediaError(f"{path}: frame {max(rows)} asked for, the video holds {times.shape[0]} at {rate:g} fps")
    if index is None:
        return frames, rate, times
    if rows is None:
        return frames[index], rate, times
    # resampled: the rows kept were stored frames, not the sequence's; decode the right ones
    return decode_video(path, rows=index[list(rows)].tolist())[0], rate, times


def read_image_folder(folder: str | os.PathLike, *, progress: bool = False) -> torch.Tensor:
    """(T, H, W, 3) uint8 RGB frames from a folder's images ``000000.png``, ``000001.png`` … (name order).

    Raises:
        MediaError: no images, an unreadable one, or images of different sizes.
    """
    folder = Path(folder)
    files = sorted(folder.glob("*.png"))
    if not files:
        raise MediaError(f"{folder}: no frames (expected 000000.png …)")
    images = []
    for file in tqdm(files, desc=f"read {folder}", unit="frame", disable=not progress):
        try:
            with av.open(str(file)) as container:
                images.append(next(container.decode(video=0)).to_ndarray(format="rgb24"))
        except (av.error.FFmpegError, OSError, ValueError, StopIteration) as e:
            raise MediaError(f"{file}: unreadable image ({one_line(e)})") from None
    if len({im.shape for im in images}) != 1:
        raise MediaError(f"{folder}: frames differ in size")
    return torch.from_numpy(np.stack(images))


def _slots(rows: Sequence[int]) -> dict[int, list[int]]:
    """Stored frame → its places in the output (more than one where ``rows`` repeats it)."""
    slots: dict[int, list[int]] = {}
    for j, k in enumerate(int(r) for r in rows):
        if k < 0:
            raise InputError(f"frame rows must be ≥ 0, got {k}")
        slots.setdefault(k, []).append(j)
    if not slots:
        raise InputError("no frame rows asked for")
    return slots


def write_video(
    path: str | os.PathLike,
    frames: torch.Tensor | Iterable[torch.Tensor],
    audio: torch.Tensor | Iterable[torch.Tensor] | None = None,
    fps: float = VIDEO_FPS,
    sample_rate: int = SAMPLE_RATE,
    *,
    lossless: bool = False,
    crf: int = 18,
    preset: str = "superfast",
    threads: int = 0,
    progress: bool = False,
) -> int:
    """Encode frames (and a mono soundtrack) to an H.264 + AAC file, atomically.

    Args:
        path: output file; its suffix picks the container (``.mp4``, ``.mkv``, ...).
        frames: (T, H, W, 3) uint8 RGB, or an iterable of (t, H, W, 3) uint8 chunks,
            consumed one at a time (memory bounded by a chunk).
        audio: (N,) float waveform at ``sample_rate`` in [-1, 1] (clipped to it), or an iterable of (n,)
            float blocks of it (any sizes, drawn as the video advances, on the encoding
            thread), or ``None`` for no sound.
        fps: frame rate, finite and positive; the stream stores it as a fraction of
            denominator ≤ 100 000, so it must lie in [1e-5, 2^31).
        sample_rate: audio rate, a positive integer.
        lossless: RGB H.264 at qp = 0 (decodes bit-exactly) instead of yuv420p at ``crf``.
        crf: x264 constant rate factor of the lossy path (lower is better, 18 ≈ transparent).
        preset: x264 speed preset (README's speed section compares them).
        threads: x264 threads; 0 lets x264 choose (frame threads for every core), 1 spends
            the least CPU per frame, for when other threads keep the cores busy.
        progress: show a tqdm bar.

    Returns:
        The number of frames written.

    Raises:
        InputError: frames or audio of the wrong shape, dtype or values (a tensor's at once,
            blocks' as they are drawn), no audio samples at all, or a bad fps or sample rate.
        MediaError: if the file cannot be written; no partial file is left behind.
    """
    path = Path(path)
    rate = _frame_rate(fps, path)
    sample_rate = positive_int(sample_rate, f"sample_rate for {path}")
    if threads < 0:
        raise InputError(f"threads must be 0 (x264 chooses) or a positive number, got {threads}")
    sound = _soundtrack(audio, path)
    chunks = _chunks(frames, path)
    try:
        first = next(chunks)
    except StopIteration:
        raise InputError(f"no frames to write to {path}") from None
    _, height, width, _ = first.shape
    try:
        with atomic_file(path) as tmp, _open_output(tmp, path) as out:
            video = _add_stream(out, "libx264rgb" if lossless else "libx264", rate, path)
            video.width, video.height = (width, height) if lossless else (width + width % 2, height + height % 2)
            video.pix_fmt = "rgb24" if lossless else "yuv420p"
            quality = {"qp": "0"} if lossless else {"crf": str(crf)}
            video.options = {**quality, "preset": preset, "threads": str(threads)}
            track = None
            if sound is not None:
                track = _add_stream(out, "aac", sample_rate, path)
                track.layout = "mono"
                track.options = {"aac_coder": "fast"}  # 2.5x less CPU than the default "twoloop" search
            encoder = _Encoder(out, video, track, sound, fps, sample_rate)
            bar = tqdm(
                total=frames.shape[0] if isinstance(frames, torch.Tensor) else None,
                desc=f"encode {path.name}",
                unit="frame",
                disable=not progress,
            )
            # the chunks are made (rendered) on this thread while the previous one is encoded
            # on the encoder's: PyAV lets go of the GIL in swscale and x264
            with ThreadPoolExecutor(1, thread_name_prefix="encode") as pool:
                pending: deque[Future[None]] = deque()
                for chunk in itertools.chain([first], chunks):
                    if chunk.shape[1:3] != (height, width):
                        raise InputError(
                            f"frames for {path}: chunk of size {tuple(chunk.shape[1:3])}, expected {(height, width)}"
                        )
                    images = chunk.numpy() if lossless else _pad_even(chunk).numpy()
                    pending.append(pool.submit(encoder.frames, images))
                    if len(pending) == 2:
                        pending.popleft().result()
                    bar.update(len(images))
                while pending:
                    pending.popleft().result()
            bar.close()
            encoder.finish()
    except av.error.FFmpegError as e:
        raise MediaError(f"cannot encode {path}: {one_line(e)}") from None
    return encoder.written


PLATE_CRF = 10
"""x264 constant rate factor of :func:`encode_frames` (yuv444p): visually lossless, see README."""


def encode_frames(frames: torch.Tensor, crf: int = PLATE_CRF) -> tuple[torch.Tensor, torch.Tensor]:
    """Frames as an in-memory H.264 stream: (T, H, W, 3) uint8 → ((N,) uint8 bytes, (T,) long packet sizes).

    x264 on one thread (preset ``fast`` without B-frames, yuv444p, no container), so the same
    frames are the same bytes on any machine; any size, odd or even. :func:`decode_frames` inverts it up to
    the codec's loss (``crf``; 0 is near-lossless, only the RGB ↔ YUV rounding is lost).

    Example:
        >>> frames = torch.randint(0, 256, (3, 5, 7, 3), dtype=torch.uint8)
        >>> data, sizes = encode_frames(frames, crf=0)
        >>> decode_frames(data, sizes).shape, int(sizes.sum()) == data.numel()
        (torch.Size([3, 5, 7, 3]), True)
    """
    check = torch.as_tensor(frames)
    if check.ndim != 4 or check.shape[-1] != 3 or check.dtype != torch.uint8:
        raise InputError(f"frames to encode must be (T, H, W, 3) uint8, got {tuple(check.shape)} {check.dtype}")
    if check.shape[0] == 0:
        return torch.zeros(0, dtype=torch.uint8), torch.zeros(0, dtype=torch.long)
    codec = av.CodecContext.create("libx264", "w")
    codec.width, codec.height, codec.pix_fmt = check.shape[2], check.shape[1], "yuv444p"
    codec.time_base, codec.thread_count = Fraction(1, 25), 1
    # B-frames off: with them x264's macroblock tree reads memory it never wrote, and real
    # footage came out as other bytes from run to run
    codec.options = {"crf": str(crf), "preset": "fast", "x264-params": "bframes=0"}
    packets: list[bytes] = []
    for i, image in enumerate(check.cpu().contiguous().numpy()):
        frame = av.VideoFrame.from_ndarray(image, format="rgb24").reformat(format="yuv444p")
        frame.pts = i
        packets += [bytes(p) for p in codec.encode(frame)]
    packets += [bytes(p) for p in codec.encode(None)]
    data = torch.frombuffer(bytearray(b"".join(packets)), dtype=torch.uint8)
    return data, torch.tensor([len(p) for p in packets], dtype=torch.long)


def decode_frames(data: torch.Tensor, sizes: torch.Tensor) -> torch.Tensor:
    """(N,) uint8 bytes and (K,) packet sizes of :func:`encode_frames` → (T, H, W, 3) uint8 frames.

    Raises:
        MediaError: the bytes are not such a stream (sizes that do not add up, or undecodable).
    """
    if data.ndim != 1 or sizes.ndim != 1 or int(sizes.sum()) != data.numel() or bool((sizes <= 0).any()):
        raise MediaError(f"encoded frames: {data.numel()} bytes do not split into packets of the stored sizes")
    if sizes.numel() == 0:
        return torch.zeros(0, 0, 0, 3, dtype=torch.uint8)
    codec = av.CodecContext.create("h264", "r")
    # frame and slice threads, as many as torch's (H.264 decoding is exact: the same frames on any count)
    codec.thread_count, codec.thread_type = torch.get_num_threads(), "AUTO"
    blob, images, at = data.numpy().tobytes(), [], 0
    try:
        for size in sizes.tolist():
            images += [f.to_ndarray(format="rgb24") for f in codec.decode(av.Packet(blob[at : at + size]))]
            at += size
        images += [f.to_ndarray(format="rgb24") for f in codec.decode(None)]
    except av.error.FFmpegError as e:
        raise MediaError(f"encoded frames: cannot decode ({one_line(e)})") from None
    return torch.from_numpy(np.stack(images))


_CONTAINERS = "H.264 + AAC go in .mp4, .m4v, .mov or .mkv"
"""What to say when PyAV has no container for a suffix, or the container cannot hold H.264 or AAC."""


def _open_output(tmp: Path, path: Path) -> av.container.OutputContainer:
    """Open ``tmp`` for writing in the container ``path``'s suffix names."""
    try:
        return av.open(str(tmp), "w")
    except ValueError as e:  # PyAV: no container for this suffix
        raise MediaError(f"cannot write {path}: {one_line(e)} ({_CONTAINERS})") from None


def _add_stream(out: av.container.OutputContainer, codec: str, rate: Fraction | int, path: Path) -> av.stream.Stream:
    try:
        return out.add_stream(codec, rate=rate)
    except ValueError as e:  # PyAV: the container cannot hold this codec
        raise MediaError(f"cannot write {path}: {one_line(e)} ({_CONTAINERS})") from None


def _frame_rate(fps: float, path: Path) -> Fraction:
    """``fps`` as the stream's rate: a fraction of denominator ≤ 100 000 and a 32-bit numerator, > 0."""
    finite = isinstance(fps, numbers.Real) and math.isfinite(fps)
    rate = Fraction(fps).limit_denominator(100_000) if finite else Fraction(0)
    if not 0 < rate < 2**31:
        raise InputError(f"fps for {path} must be a finite frame rate in [1e-5, 2^31), got {fps!r}")
    return rate


class _Encoder:
    """The video and audio encoders of an open container, fed chunk by chunk on one thread."""

    def __init__(
        self,
        out: av.container.OutputContainer,
        video: av.video.stream.VideoStream,
        track: av.audio.stream.AudioStream | None,
        sound: Iterator[np.ndarray] | None,
        fps: float,
        sample_rate: int,
    ) -> None:
        self.out, self.video, self.track, self.sound = out, video, track, sound
        self.fps, self.sample_rate = fps, sample_rate
        self.written = self.sent = 0
        self.held = np.zeros(0, np.float32)  # the drawn block's samples not yet encoded

    def frames(self, images: np.ndarray) -> None:
        """Encode (t, H, W, 3) uint8 RGB frames, then the sound up to their end."""
        for image in images:
            frame = av.VideoFrame.from_ndarray(image, format="rgb24")
            frame.pts = self.written
            self.out.mux(self.video.encode(frame))
            self.written += 1
        self._sound(round(self.written / self.fps * self.sample_rate))

    def finish(self) -> None:
        """Flush the video encoder, the rest of the sound, and the audio encoder."""
        self.out.mux(self.video.encode(None))
        if self.track is not None:
            self._sound(math.inf)
            self.out.mux(self.track.encode(None))

    def _sound(self, stop: float) -> None:
        """Encode the soundtrack up to sample ``stop`` (or its end), drawing blocks as needed."""
        if self.track is None:
            return
        while self.sent < stop:
            if not self.held.size:
                block = next(self.sound, None)
                if block is None:
                    return
                self.held = block
                continue  # (it may be empty)
            samples = self.held[: min(stop - self.sent, self.held.size)]
            frame = av.AudioFrame.from_ndarray(samples[None], format="flt", layout="mono")
            frame.sample_rate, frame.pts = self.sample_rate, self.sent
            self.out.mux(self.track.encode(frame))
            self.sent += samples.size
            self.held = self.held[samples.size :]


def _soundtrack(audio: torch.Tensor | Iterable[torch.Tensor] | None, path: Path) -> Iterator[np.ndarray] | None:
    """The sound as checked (n,) float32 blocks: a whole waveform checked now, blocks as drawn."""
    if audio is None:
        return None
    if isinstance(audio, (torch.Tensor, np.ndarray)):
        return iter(list(_sound_blocks([audio], path)))  # checked before the file is made
    if not isinstance(audio, Iterable):
        raise InputError(f"audio for {path} must be a (N,) float tensor or blocks of one, got {type(audio).__name__}")
    return _sound_blocks(audio, path)


def _sound_blocks(blocks: Iterable[torch.Tensor], path: Path) -> Iterator[np.ndarray]:
    """Each block checked as it is drawn, and the whole found non-empty at the end."""
    total = 0
    for block in blocks:
        block = torch.as_tensor(block)
        if block.ndim != 1 or not block.is_floating_point():
            raise InputError(f"audio for {path} must be (N,) float, got {tuple(block.shape)} {block.dtype}")
        if not bool(torch.isfinite(block).all()):
            raise InputError(f"audio for {path} holds NaN or infinite samples")
        total += block.numel()
        # clipped to full scale: AAC holds no more, and FFmpeg's encoder refuses huge samples
        yield block.detach().to("cpu", torch.float32).clamp(-1.0, 1.0).contiguous().numpy()
    if total == 0:
        raise InputError(f"audio for {path} is empty")


def _chunks(frames: torch.Tensor | Iterable[torch.Tensor], path: Path) -> Iterator[torch.Tensor]:
    """Checked (t, H, W, 3) uint8 CPU chunks of a tensor or of an iterable of tensors."""
    source = frames.split(_CHUNK) if isinstance(frames, torch.Tensor) else frames
    for chunk in source:
        chunk = torch.as_tensor(chunk)
        if chunk.ndim != 4 or chunk.shape[-1] != 3 or chunk.dtype != torch.uint8:
            raise InputError(f"frames for {path} must be (T, H, W, 3) uint8, got {tuple(chunk.shape)} {chunk.dtype}")
        if chunk.shape[0]:
            yield chunk.cpu().contiguous()


def _pad_even(chunk: torch.Tensor) -> torch.Tensor:
    """Repeat the last row / column so that H and W are even (yuv420p halves the chroma)."""
    if chunk.shape[1] % 2:
        chunk = torch.cat([chunk, chunk[:, -1:]], dim=1)
    if chunk.shape[2] % 2:
        chunk = torch.cat([chunk, chunk[:, :, -1:]], dim=2)
    return chunk.contiguous()
