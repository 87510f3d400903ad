"""How real the rendered face looks on real footage (issue 16): reconstruction, re-animation, head motion, a picture.

For each recording the model is trained on its first part and judged on the held-out rest:

(a) **reconstruction**: each held-out frame's own face parameters rendered at its own pose
    into itself, PSNR / SSIM (kornia.metrics, 11-px window) inside the face hull and in a band
    of ±``--band`` px across its outline (the seam); ``before`` = the rigid pose and the
    feathered alpha alone, ``after`` = the pose of :func:`facetorch.animation.plates.on_plates`, the
    seam matched and the plate's detail kept (what ``--background video`` renders);
(b) **re-animation** from the held-out audio against the real held-out frames, full frame,
    over the still background and over the plates;
(c) **head motion**: the spread (norm of the per-axis standard deviation) of the nose centre
    (points 27-35) of the animation's landmarks against the recording's over the same frames,
    and the largest frame-to-frame landmark step of the plate sequence against the recording's;
    over the plates, the **jaw offset**: how far the rendered lower jaw (points 3-13) lies from the
    plate's own across the face (along the plate's jaw line, from its nose tip), in % of the plate's
    jaw width (a face too broad for a turned head shows here), also for speech of another
    recording (``--drive AUDIO``: longer speech visits more plates), there with the parent
    approximation and the gradient fit, each with its median mouth χ² (the gradient fit's leaf
    term, :func:`~facetorch.animation.parent.leaf_objective`: how far the face's mouth is from
    the generated one);
(s) **storage**: the model file's size, its plates raw (format versions 6, 7) against H.264 (version 8),
    and the plates' PSNR against the training frames they were taken from;
(d) a PNG grid (``--grid``): per recording, rows of real | reconstruction before | after |
    animation (video) | animation (still), then mouth close-ups of the same.

``--sweep`` instead measures the held-out reconstruction (a) against the kept variance and the
training length (hierarchy only), for the README's choice of defaults.

    .venv/bin/python scripts/realism_table.py                       # all three, grid in /tmp/realism_grid.png
    .venv/bin/python scripts/realism_table.py --only katie --sweep
    .venv/bin/python scripts/realism_table.py --only katie german --drive ../shared/data/real/audio/RD_Radio31_000.wav
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import kornia
import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

from facetorch.animation.parent import leaf_objective
from facetorch.animation.plates import landmark_steps, mouth_agreement, on_plates
from facetorch.animation.render import render_chunks
from facetorch.appearance.hierarchy import Hierarchy
from facetorch.appearance.warp import from_reference
from facetorch.io.audio import load_audio
from facetorch.io.corpus import SAMPLE_RATE, Corpus
from facetorch.io.video import read_video
from facetorch.model import TalkingHead
from facetorch.pipeline import DETAIL_SIGMA, animate, render_animation

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
GRID_CLIPS = ("bbaf3s", "bbbf7s", "bbbm1s", "bbbs7a", "bbbz8n", "bbifzp")
"""GRID s1 clips: the first five are concatenated for training, the last is held out."""


def _real(name: str) -> Corpus:
    real = DATA / "real"
    return Corpus.from_video(real / "video" / f"{name}.mp4", real / "landmarks" / f"{name}.dlib68.npy")


def _concatenate(parts: list[Corpus]) -> Corpus:
    """Clips one after another; each clip's first frame is marked unusable, so no training run crosses a cut."""
    valid = torch.cat([torch.cat([torch.zeros(1, dtype=torch.bool), p.valid[1:]]) for p in parts])
    return Corpus(
        torch.cat([p.frames for p in parts]),
        parts[0].fps,
        torch.cat([p.audio for p in parts]),
        torch.cat([p.landmarks for p in parts]),
        valid,
    )


def _grid_clip(clip: str) -> Corpus:
    """One GRID clip, its sound (which ends up to 50 ms early) padded with silence to the length of the video."""
    grid = DATA / "grid_s1"
    frames, fps, _ = read_video(grid / "video" / f"{clip}.mpg")
    wave, _ = load_audio(grid / "video" / f"{clip}.mpg")
    samples = round(frames.shape[0] / fps * SAMPLE_RATE)
    wave = F.pad(wave, (0, max(samples - wave.numel(), 0)))[:samples]
    landmarks = torch.from_numpy(np.load(grid / "landmarks" / f"{clip}.dlib68.npy")).float()
    return Corpus(frames, fps, wave, landmarks, torch.isfinite(landmarks).all(-1).all(-1))


def recordings(only: list[str]) -> dict[str, tuple[Corpus, Corpus]]:
    """name → (training corpus, held-out corpus)."""
    out = {}
    if "katie" in only:
        c = _real("WDA_KatieHill_000")
        out["WDA_KatieHill_000"] = (c.slice(0, 6.0), c.slice(6.0, 8.0))
    if "german" in only:
        c = _real("German_20s")
        out["German_20s"] = (c.slice(0, 15.0), c.slice(15.0, 20.0))
    if "grid" in only:
        clips = [_grid_clip(c) for c in GRID_CLIPS]
        out["GRID s1"] = (_concatenate(clips[:-1]), clips[-1])
    return out


def _masks(
    model: Hierarchy, landmarks: torch.Tensor, size: tuple[int, int], band: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, 1, H, W) the face hull at the landmarks and the band of ±band px across its outline."""
    frame = model.root.frame
    hull = (from_reference(torch.ones(landmarks.shape[0], 1, *frame.size), landmarks, frame, size)[1] > 0.5).float()
    grown = F.max_pool2d(hull, 2 * band + 1, stride=1, padding=band)
    shrunk = 1 - F.max_pool2d(1 - hull, 2 * band + 1, stride=1, padding=band)
    return hull * shrunk, grown - shrunk  # the inside (the band taken off) and the seam band


def scores(out: torch.Tensor, real: torch.Tensor, mask: torch.Tensor | None = None) -> tuple[float, float]:
    """Mean PSNR (dB) and SSIM of uint8 (B, H, W, 3) frames over a (B, 1, H, W) mask (None: the frame)."""
    a, b = (x.permute(0, 3, 1, 2).float() / 255 for x in (out, real))
    mask = torch.ones_like(a[:, :1]) if mask is None else mask
    mse = ((a - b).square() * mask).sum((1, 2, 3)) / (3 * mask.sum((1, 2, 3)))
    ssim = kornia.metrics.ssim(a, b, 11)
    return float((10 * torch.log10(1 / mse)).mean()), float(
        ((ssim * mask).sum((1, 2, 3)) / (3 * mask.sum((1, 2, 3)))).mean()
    )


def reconstruct(model: Hierarchy, frames: torch.Tensor, landmarks: torch.Tensor, after: bool) -> torch.Tensor:
    """Each frame's own parameters rendered at its own pose into itself.

    before: the rigid pose and the feathered alpha; after: as onto a plate (on_plates, seam, detail).
    """
    root = model.root
    codes = root.encode(frames, landmarks)
    if not after:
        pose = root.extract(frames, landmarks)
        return torch.cat(list(render_chunks(model, *codes, frames, pose["rotation"], pose["translation"], chunk=8)))
    points, rotation, translation = on_plates(root, root.appearance.decode_shape(codes[0]), landmarks)
    chunks = render_chunks(
        model,
        *codes,
        frames,
        rotation,
        translation,
        chunk=8,
        background_index=torch.arange(frames.shape[0]),
        blend="seam",
        detail=DETAIL_SIGMA,
        landmarks=points,
        lower_detail=mouth_agreement(points, landmarks),  # as the animation renders onto its plates
    )
    return torch.cat(list(chunks))


def spread(landmarks: torch.Tensor) -> float:
    """Norm of the per-axis standard deviation of the nose centre (points 27-35), px."""
    return float(landmarks[:, 27:36].mean(1).std(0).norm())


def jaw_offset(face: torch.Tensor, plate: torch.Tensor) -> float:
    """Mean |across-face offset| of the lower jaw (points 3-13) from the plate's, % of the plate's jaw width.

    ``face``, ``plate``: (T, 68, 2). Across = along the plate's line from point 4 to 12, measured from
    its nose tip (30); the mouth opening moves the jaw down, not across, so a calm plate's jaw is the mark.
    """
    axis = plate[:, 12] - plate[:, 4]
    width = axis.norm(dim=-1, keepdim=True)
    unit = (axis / width)[:, None]
    across = (((face[:, 3:14] - face[:, 30:31]) - (plate[:, 3:14] - plate[:, 30:31])) * unit).sum(-1)
    return float(100 * (across.abs() / width).mean())


def storage(head: TalkingHead, train: Corpus) -> str:
    """The model file's size, its plates raw against encoded, and their PSNR against their training frames."""
    plates = head.plates
    with tempfile.TemporaryDirectory() as folder:
        size = head.save(Path(folder) / "m.pt").stat().st_size
    marks = train.landmarks.nan_to_num()
    index = torch.tensor([int((marks == m).all(-1).all(-1).nonzero()[0]) for m in plates.landmarks])
    mse = (plates.frames.double() - train.frames[index].double()).square().mean((1, 2, 3))
    psnr = 10 * torch.log10(255**2 / mse)
    raw, coded = plates.frames.numel(), plates.video.numel()
    return (
        f"(s) model file {size / 1e6:.1f} MB ({(size - coded + raw) / 1e6:.1f} MB with the plates raw); "
        f"{len(plates)} plates {raw / 1e6:.1f} MB raw, {coded / 1e6:.2f} MB H.264 ({raw / coded:.0f}x), "
        f"PSNR {float(psnr.mean()):.2f} dB mean, {float(psnr.min()):.2f} dB worst"
    )


def _held(test: Corpus, every: int) -> torch.Tensor:
    return test.valid.nonzero()[:, 0][::every]


def table(name: str, train: Corpus, test: Corpus, args: argparse.Namespace, pictures: list[torch.Tensor]) -> None:
    start = time.perf_counter()
    head = TalkingHead.fit(train, states=args.states, seed=0)
    fit_s = time.perf_counter() - start
    held = _held(test, args.every)
    frames, landmarks = test.frames[held], test.landmarks[held]
    inside, band = _masks(head.hierarchy, landmarks, test.size, args.band)
    print(
        f"\n## {name}: {train.n_frames} training frames, {held.numel()} held-out, {test.size[1]}x{test.size[0]} px "
        f"(fit {fit_s:.0f} s, face model {head.hierarchy.root.appearance.n_components} components)"
    )
    print(storage(head, train))
    print("(a) reconstruction      hull PSNR  hull SSIM  seam PSNR  seam SSIM")
    recon = {}
    for label, after in (("before", False), ("after", True)):
        recon[label] = reconstruct(head.hierarchy, frames, landmarks, after)
        (hp, hs), (sp, ss) = scores(recon[label], frames, inside), scores(recon[label], frames, band)
        print(f"    {label:<18} {hp:9.2f} {hs:10.3f} {sp:10.2f} {ss:10.3f}")
    wave = test.audio
    print("(b) re-animation        full PSNR  full SSIM    (c) nose spread  ratio  max step (rec)  jaw offset")
    rec_spread = spread(test.landmarks[test.valid])
    both = test.valid[1:] & test.valid[:-1]
    rec_step = float(landmark_steps(train.landmarks.nan_to_num())[train.valid[1:] & train.valid[:-1]].max())
    animated = {}
    for background in ("still", "video"):
        anim = animate(head, wave, background=background)
        out = torch.cat(list(render_animation(head, anim, workers=max(torch.get_num_threads(), 1))))
        n = min(out.shape[0], test.n_frames)
        ok = test.valid[:n].nonzero()[:, 0]
        p, s = scores(out[ok], test.frames[ok])
        steps = landmark_steps(anim.face_landmarks)
        moved = spread(anim.face_landmarks)
        jaw = (
            ""
            if anim.plate_index is None
            else f"  {jaw_offset(anim.face_landmarks, head.plates.landmarks[anim.plate_index]):6.2f} %"
        )
        print(
            f"    {background:<18} {p:9.2f} {s:10.3f}    {moved:8.1f} px  {moved / rec_spread:5.2f}"
            f"  {float(steps.max()):6.2f} ({rec_step:.2f}){jaw}"
        )
        at = held.clamp(max=out.shape[0] - 1)
        animated[background] = (out[at], anim.face_landmarks[at])
    if args.drive is not None:
        speech, offsets = load_audio(args.drive)[0], []
        for method in ("approximation", "gradient"):
            anim = animate(head, speech, parent=method)
            offset = jaw_offset(anim.face_landmarks, head.plates.landmarks[anim.plate_index])
            miss = float(leaf_objective(head.hierarchy, anim.face_c, anim.mouth_c, prior=0.0).median())
            offsets.append(f"{offset:.2f} % ({method}, mouth χ² {miss:.1f})")
        print(
            f"    driven by {args.drive.name} ({anim.n_frames} frames) over the plates: jaw offset {', '.join(offsets)}"
        )
    print(
        f"    recording nose spread over the held-out frames {rec_spread:.1f} px; largest step within them "
        f"{float(landmark_steps(test.landmarks.nan_to_num())[both].max()):.2f} px"
    )
    pictures.append(
        _picture(
            [(frames, landmarks), (recon["before"], landmarks), (recon["after"], landmarks)]
            + [animated["video"], animated["still"]]
        )
    )


def _picture(columns: list[tuple[torch.Tensor, torch.Tensor]], rows: int = 3) -> torch.Tensor:
    """Rows of the columns' frames side by side (each (B, H, W, 3) with its (B, 68, 2) landmarks), then
    their mouths (cropped at each column's own mouth landmarks), all scaled to 256 px tall."""
    pick = torch.linspace(0, columns[0][0].shape[0] - 1, rows).round().long()
    lines = []
    for i in pick.tolist():
        whole, mouths = [], []
        for images, marks in columns:
            mouth = marks[i, 48:68]
            centre, size = mouth.mean(0), max(int(float((mouth.amax(0) - mouth.amin(0)).max()) * 1.6), 8)
            x0, y0 = (int(v) for v in (centre - size / 2).clamp_min(0).tolist())
            whole.append(_scaled(images[i], 256))
            mouths.append(_scaled(images[i][y0 : y0 + size, x0 : x0 + size], 256))
        lines.append(torch.cat(whole + mouths, 1))
    return torch.cat(lines, 0)


def _scaled(image: torch.Tensor, height: int) -> torch.Tensor:
    img = image.permute(2, 0, 1)[None].float()
    width = round(image.shape[1] * height / image.shape[0])
    return (
        F.interpolate(img, size=(height, width), mode="bilinear", align_corners=False)[0]
        .permute(1, 2, 0)
        .clamp(0, 255)
        .to(torch.uint8)
    )


def sweep(name: str, train: Corpus, test: Corpus, args: argparse.Namespace) -> None:
    """Held-out reconstruction (a) against kept variance and training length (hierarchy only)."""
    held = _held(test, args.every)
    frames, landmarks = test.frames[held], test.landmarks[held]
    print(f"\n## {name}: held-out reconstruction SSIM inside the hull (before / after), PSNR after")
    for seconds in (train.duration / 2, train.duration):
        part = train.slice(0, seconds)
        for variance in (0.95, 0.98, 0.99):
            model = Hierarchy.fit(part, leaves=("mouth",), variance=variance)
            inside, _ = _masks(model, landmarks, test.size, args.band)
            results = [scores(reconstruct(model, frames, landmarks, after), frames, inside) for after in (False, True)]
            print(
                f"    {seconds:5.1f} s  variance {variance:.2f}  {model.root.appearance.n_components:4d} components  "
                f"SSIM {results[0][1]:.3f} / {results[1][1]:.3f}  PSNR {results[1][0]:.2f} dB"
            )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", nargs="+", choices=("katie", "german", "grid"), default=["katie", "german", "grid"])
    p.add_argument("--states", type=int, default=16)
    p.add_argument("--every", type=int, default=2, help="score every n-th held-out frame")
    p.add_argument("--band", type=int, default=4, help="half-width of the seam band in px")
    p.add_argument("--grid", type=Path, default=Path("/tmp/realism_grid.png"))
    p.add_argument("--sweep", action="store_true", help="reconstruction against kept variance and training length")
    p.add_argument("--drive", type=Path, help="also the jaw offset of an animation from this speech (any audio file)")
    args = p.parse_args()
    pictures: list[torch.Tensor] = []
    for name, (train, test) in recordings(args.only).items():
        (sweep if args.sweep else table)(name, train, test, args, *([] if args.sweep else [pictures]))
    if pictures:
        width = max(pic.shape[1] for pic in pictures)
        sheet = torch.cat([F.pad(pic, (0, 0, 0, width - pic.shape[1])) for pic in pictures], 0)
        Image.fromarray(np.ascontiguousarray(sheet.numpy())).save(args.grid)
        print(f"\nwrote {args.grid}")


if __name__ == "__main__":
    main()
