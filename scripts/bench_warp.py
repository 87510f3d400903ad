"""Benchmark facetorch.appearance.warp against scikit-image and OpenCV piecewise-affine warps.

Material: the three real photos with hand-made iBUG-68 landmarks in
``../shared/data/real/images`` (Einstein, Breaking Bad, Takeo), each placed in a
256 × 256 RGB frame with its face 150 px across. The reference frame is the mean of
their shapes at that scale. Both directions are timed, at batch 1 and batch 64:

* ``to_reference``: photo at its landmarks (+ 0.3 px jitter) → shape-free texture;
* ``from_reference``: texture → 256 × 256 image at landmarks = the mean shape under a
  random similarity (±8°, ×0.9–1.1, ±10 px) plus 0.3 px jitter. scikit-image
  re-triangulates the destination, so it is compared only on the pixels that both
  assign to the same three landmarks.

Peers: scikit-image ``PiecewiseAffineTransform.from_estimate`` + ``warp`` (order 1),
OpenCV per-triangle ``warpAffine`` of the bounding box + ``fillConvexPoly`` mask
(anti-aliased, as the common face-morphing recipe does), and a bare
``torch.nn.functional.grid_sample`` over as many pixels as the warp fills (the frame's P
mask pixels; for texture → image the pixels it paints), reading the same images at the
same positions, precomputed: the floor of any warp that samples bilinearly. The peers
have no batch mode: they are called frame by frame. Ours (one call on the whole batch),
OpenCV (one pass over the batch), grid_sample and scikit-image (far slower: one pass over
the first 8 frames) are timed in turn (30 rounds at batch 1, 7 at batch 64), and each keeps
its best round, divided by its number of frames: interleaving exposes all to the same load,
and the best round is the least disturbed one, so the ratios stay meaningful on a shared
machine. By default a round times one call of each, so every call follows tens of ms of
another library's work (its code and data out of the caches: what one call between other work
costs); ``--calls K`` times K calls of each back to back instead (the steady state of a loop),
except scikit-image's, whose single call (over 5 ms) is long enough to warm its own.
Agreement is the max / mean absolute difference (images in [0, 1]) over the pixels of our mask eroded by 2 px.
At batch 1, texture → image is also split into three steps of its call, each timed alone in the
same way: the scan conversion of the destination, the sampling positions built from it, and
``grid_sample`` over the destination's box (what the bare peer is spared: it reads positions
precomputed once).

Targets (issue 16): at batch 1 at least 60x scikit-image and 2.5x OpenCV, at most 4x the
bare grid_sample, in both directions; at batch 64 50x and 2x. ``--busy`` starts a second
process spinning on one core for the whole run (the first line says so, with its pid),
to show whether the figures hold when the machine is not idle.

Threads: torch and OpenCV run with ``--threads`` (default 1); when torch's own default
differs (it uses every core), ours is timed once more with that default, which is what a
user gets without calling ``torch.set_num_threads``.

Run: ``.venv/bin/python scripts/bench_warp.py [--busy] [--batch 1 64] [--threads 1] [--calls 1]`` (about a
minute on 2 idle cores).
The last line is a JSON object with the figures.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from scipy.ndimage import binary_erosion
from scipy.spatial import Delaunay
from skimage.transform import PiecewiseAffineTransform, warp

from facetorch.appearance.raster import Raster
from facetorch.appearance.warp import ReferenceFrame, _sampling_grid, from_reference, rasterize, to_reference

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real" / "images"
SIZE = 256
FACE = 150.0
DEFAULT_THREADS = torch.get_num_threads()
TARGETS = {1: (60, 2.5, 4.0), 64: (50, 2.0, 4.0)}
"""Per batch: at least this speed-up over scikit-image and OpenCV, at most this multiple of grid_sample."""


def read_pts(path: Path) -> np.ndarray:
    body = path.read_text().split("{")[1].split("}")[0]
    return np.array(body.split(), dtype=np.float64).reshape(-1, 2)


def faces() -> tuple[np.ndarray, np.ndarray]:
    """(3, 256, 256, 3) float32 RGB in [0, 1] and (3, 68, 2) landmarks, faces 150 px across."""
    images, shapes = [], []
    for stem, ext in (("einstein", "jpg"), ("breakingbad", "jpg"), ("takeo", "ppm")):
        image = cv2.cvtColor(cv2.imread(str(REAL / f"{stem}.{ext}")), cv2.COLOR_BGR2RGB)
        pts = read_pts(REAL / f"{stem}.pts")
        scale = FACE / (pts.max(0) - pts.min(0)).max()
        centre = (pts.max(0) + pts.min(0)) / 2
        affine = np.array([[scale, 0, SIZE / 2 - scale * centre[0]], [0, scale, SIZE / 2 - scale * centre[1]]])
        images.append(
            cv2.warpAffine(image, affine, (SIZE, SIZE), flags=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
        )
        shapes.append(pts * scale + affine[:, 2])
    return np.stack(images).astype(np.float32) / 255.0, np.stack(shapes)


def similarity(mean: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    angle = math.radians(rng.uniform(-8, 8))
    scale = rng.uniform(0.9, 1.1)
    rot = scale * np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    centre = mean.mean(0)
    return (mean - centre) @ rot.T + SIZE / 2 + rng.uniform(-10, 10, 2) + rng.normal(0, 0.3, mean.shape)


def skimage_warp(image: np.ndarray, src: np.ndarray, dst: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Pixels at dst ← image at src: skimage maps output coords (dst) to input coords (src)."""
    tform = PiecewiseAffineTransform.from_estimate(dst, src)
    return warp(image, tform, output_shape=shape, order=1, mode="constant", cval=0.0, preserve_range=True)


def opencv_warp(
    image: np.ndarray, src: np.ndarray, dst: np.ndarray, triangles: np.ndarray, shape: tuple[int, int]
) -> np.ndarray:
    out = np.zeros((*shape, image.shape[2]), dtype=np.float32)
    for tri in triangles:
        s, d = src[tri].astype(np.float32), dst[tri].astype(np.float32)
        sx, sy, sw, sh = cv2.boundingRect(s)
        dx, dy, dw, dh = cv2.boundingRect(d)
        # clip the destination box to the output, keep its offset for the affine map
        x0, y0, x1, y1 = max(dx, 0), max(dy, 0), min(dx + dw, shape[1]), min(dy + dh, shape[0])
        if x1 <= x0 or y1 <= y0:
            continue
        crop = image[max(sy, 0) : sy + sh, max(sx, 0) : sx + sw]
        if crop.size == 0:
            continue
        affine = cv2.getAffineTransform(s - np.float32([max(sx, 0), max(sy, 0)]), d - np.float32([x0, y0]))
        patch = cv2.warpAffine(
            crop, affine, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101
        )
        mask = np.zeros((y1 - y0, x1 - x0, 3), dtype=np.float32)
        cv2.fillConvexPoly(mask, np.int32(np.round(d - np.float32([x0, y0]))), (1.0, 1.0, 1.0), cv2.LINE_AA, 0)
        region = out[y0:y1, x0:x1]
        region *= 1.0 - mask
        region += patch * mask
    return out


def best_ms(fn, repeats: int, calls: int = 1) -> float:
    """Best of ``repeats`` timings of ``calls`` calls each (the least disturbed by other processes), per call."""
    return interleaved({"fn": fn}, repeats, calls)["fn"]


def interleaved(fns: dict, rounds: int, calls: int = 1) -> dict:
    """Best time (ms) per call of each function over ``rounds`` rounds that time them in turn, after a warm-up.

    A function is timed over ``calls`` calls back to back, unless its warm-up call took over 5 ms
    (scikit-image's): one call is then long enough to warm its own code and data.
    """
    repeat = {}
    for name, fn in fns.items():
        start = time.perf_counter()
        fn()
        repeat[name] = calls if time.perf_counter() - start < 0.005 else 1
    best = dict.fromkeys(fns, math.inf)
    for _ in range(rounds):
        for name, fn in fns.items():
            start = time.perf_counter()
            for _ in range(repeat[name]):
                fn()
            best[name] = min(best[name], 1000.0 * (time.perf_counter() - start) / repeat[name])
    return best


def agreement(ours: np.ndarray, theirs: np.ndarray, masks: np.ndarray) -> tuple[float, float]:
    inner = np.stack([binary_erosion(m, iterations=2) for m in masks])
    diff = np.abs(ours - theirs)[inner]
    return float(diff.max()), float(diff.mean())


def cover_positions(dst: torch.Tensor, frame: ReferenceFrame, size: tuple[int, int]) -> torch.Tensor:
    """``(B, 1, n, 2)`` normalised texture positions that ``from_reference`` samples for the pixels it paints.

    Brute force (barycentric coordinates of every covered pixel centre in its triangle), each
    frame's list cycled to the batch's mean count ``n``, for the bare ``grid_sample`` peer.
    """
    index = rasterize(dst, frame.triangles, size)
    h, w = frame.size
    ref = frame.points.double()
    lists = []
    for b in range(dst.shape[0]):
        ys, xs = torch.nonzero(index[b] >= 0, as_tuple=True)
        tri = frame.triangles[index[b, ys, xs]]  # (n, 3)
        v = dst[b].double()[tri]  # (n, 3, 2)
        e1, e2, q = v[:, 1] - v[:, 0], v[:, 2] - v[:, 0], torch.stack([xs, ys], 1).double() - v[:, 0]
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        l1 = (q[:, 0] * e2[:, 1] - q[:, 1] * e2[:, 0]) / det
        l2 = (e1[:, 0] * q[:, 1] - e1[:, 1] * q[:, 0]) / det
        lam = torch.stack([1 - l1 - l2, l1, l2], 1)
        pos = (lam[:, :, None] * ref[tri]).sum(1) * torch.tensor([2 / (w - 1), 2 / (h - 1)]) - 1
        lists.append(pos.float())
    n = round(sum(len(p) for p in lists) / len(lists))
    return torch.stack([p[torch.arange(n) % len(p)] for p in lists])[:, None]


def from_reference_parts(tex: torch.Tensor, dst: torch.Tensor, frame: ReferenceFrame, rounds: int, calls: int) -> dict:
    """Best ms per call of three steps inside one ``from_reference`` call, each alone (batch 1).

    The scan conversion of the destination (:class:`~facetorch.appearance.raster.Raster`), the
    sampling positions built from it, and ``grid_sample`` of the texture and its coverage over
    the destination's box: what the call does besides its checks and the paint into the image.
    """
    corners, source = frame._corners, frame._normalised_corners()
    raster = Raster(dst, corners, (SIZE, SIZE))
    grid = _sampling_grid(source, dst, frame.triangles, raster, tex.dtype)
    both = torch.cat([tex * frame._weight(tex.dtype), frame._weight(tex.dtype).expand(tex.shape[0], 1, -1, -1)], 1)
    return interleaved(
        {
            "scan_conversion": lambda: Raster(dst, corners, (SIZE, SIZE)),
            "positions": lambda: _sampling_grid(source, dst, frame.triangles, raster, tex.dtype),
            "box_sampling": lambda: torch.nn.functional.grid_sample(both, grid, align_corners=True),
        },
        rounds,
        calls,
    )


@contextlib.contextmanager
def busy_core(enabled: bool):
    """With ``enabled``, a second process spinning on one core for the duration (yields its pid)."""
    if not enabled:
        yield None
        return
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)  # let it reach the run queue before the first timing
        yield spinner.pid
    finally:
        spinner.kill()
        spinner.wait()


def main(threads: int = 1, batches: tuple[int, ...] = (1, 64), busy: bool = False, calls: int = 1) -> dict:
    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    photos, shapes = faces()
    mean = shapes.mean(0)
    frame = ReferenceFrame.from_shape(torch.tensor(mean - mean.mean(0), dtype=torch.float32))
    triangles = frame.triangles.numpy()
    h, w = frame.size
    with busy_core(busy) as spinner:
        results: dict = {
            "bench": "warp",
            "frame": [h, w],
            "pixels": frame.n_pixels,
            "triangles": len(triangles),
            "threads": {
                "torch": torch.get_num_threads(),
                "opencv": cv2.getNumThreads(),
                "torch_default": DEFAULT_THREADS,
            },
            "busy": spinner is not None,
            "calls": calls,
            "load_average": list(os.getloadavg()),
        }
        print(
            f"reference frame {h}x{w}, {frame.n_pixels} pixels, {len(triangles)} triangles; "
            f"torch threads {torch.get_num_threads()}, OpenCV threads {cv2.getNumThreads()}, "
            f"load average {os.getloadavg()[0]:.1f}"
            + (f"; busy: a second process (pid {spinner}) spins on one core throughout" if spinner else "")
        )
        for batch in batches:
            results[f"batch{batch}"] = row = bench_batch(batch, photos, shapes, mean, frame, rng, calls)
            for name, r in row.items():
                sk_cmp = r["vs_skimage_max_mean"]
                print(
                    f"batch {batch:2d} {name:14s} ours {r['ours_ms']:7.3f} ms/frame | "
                    f"skimage {r['skimage_ms']:7.2f} ({r['speedup_vs_skimage']:6.1f}x) | "
                    f"OpenCV {r['opencv_ms']:6.2f} ({r['speedup_vs_opencv']:5.1f}x) | "
                    f"grid_sample {r['grid_sample_ms']:6.3f} (ours {r['ours_over_grid_sample']:4.2f}x) | "
                    f"|diff| skimage max/mean {sk_cmp[0]:.2e}/{sk_cmp[1]:.2e}, "
                    f"OpenCV {r['vs_opencv_max_mean'][0]:.2e}/{r['vs_opencv_max_mean'][1]:.2e}"
                )
                if "parts_ms" in r:
                    parts = r["parts_ms"]
                    print(
                        f"         {name:14s} of which, each alone: scan conversion {parts['scan_conversion']:.3f}, "
                        f"positions {parts['positions']:.3f}, grid_sample over the box {parts['box_sampling']:.3f} ms "
                        f"(the first two {(parts['scan_conversion'] + parts['positions']) / r['grid_sample_ms']:.1f}x "
                        f"the bare grid_sample)"
                    )
                if "ours_ms_default_threads" in r:
                    print(
                        f"         {name:14s} ours {r['ours_ms_default_threads']:7.3f} ms/frame "
                        f"with torch's default {DEFAULT_THREADS} threads"
                    )
        results["load_average_after"] = list(os.getloadavg())
    met = []
    for batch in batches:
        for name, r in results[f"batch{batch}"].items():
            sk, cv, gs = TARGETS[1 if batch == 1 else 64]
            ok = r["speedup_vs_skimage"] >= sk and r["speedup_vs_opencv"] >= cv and r["ours_over_grid_sample"] <= gs
            met.append(ok)
            print(
                f"batch {batch:2d} {name:14s} targets >= {sk}x scikit-image, >= {cv}x OpenCV, <= {gs}x grid_sample: "
                + ("met" if ok else "NOT met")
            )
    results["targets_met"] = all(met)
    print(f"load average now {os.getloadavg()[0]:.1f}")
    print(json.dumps(results))
    return results


def bench_batch(
    batch: int, photos: np.ndarray, shapes: np.ndarray, mean: np.ndarray, frame: ReferenceFrame, rng, calls: int
) -> dict:
    """Both directions at ``batch`` frames: ours, OpenCV and ``grid_sample`` interleaved, scikit-image after."""
    ref_pts = frame.points.double().numpy()
    triangles = frame.triangles.numpy()
    h, w = frame.size
    pick = np.arange(batch) % 3
    images_np = photos[pick]
    lm_np = shapes[pick] + rng.normal(0, 0.3, (batch, 68, 2))
    dst_np = np.stack([similarity(mean, rng) for _ in range(batch)])
    images = torch.from_numpy(images_np).permute(0, 3, 1, 2).contiguous()
    lm = torch.tensor(lm_np, dtype=torch.float32)
    dst = torch.tensor(dst_np, dtype=torch.float32)
    tex = to_reference(images, lm, frame)
    tex_np = tex.permute(0, 2, 3, 1).contiguous().numpy()
    n_sk = min(batch, 8)
    rounds = 30 if batch == 1 else 7
    row: dict = {}
    sample = torch.nn.functional.grid_sample

    # image → texture; the bare grid_sample reads the same images at the same P positions
    to_grid = (frame.interpolation @ lm * torch.tensor([2 / (SIZE - 1), 2 / (SIZE - 1)]) - 1)[:, None]
    best = interleaved(
        {
            "ours": lambda: to_reference(images, lm, frame),
            "opencv": lambda: [opencv_warp(images_np[b], lm_np[b], ref_pts, triangles, (h, w)) for b in range(batch)],
            "grid_sample": lambda: sample(images, to_grid, mode="bilinear", align_corners=True),
            "skimage": lambda: [skimage_warp(images_np[b], lm_np[b], ref_pts, (h, w)) for b in range(n_sk)],
        },
        rounds,
        calls,
    )
    sk_out = np.stack([skimage_warp(images_np[b], lm_np[b], ref_pts, (h, w)) for b in range(n_sk)])
    cv_out = np.stack([opencv_warp(images_np[b], lm_np[b], ref_pts, triangles, (h, w)) for b in range(batch)])
    ref_mask = np.broadcast_to(frame.mask.numpy(), (batch, h, w))
    row["to_reference"] = figures(best, batch, n_sk)
    row["to_reference"]["vs_skimage_max_mean"] = agreement(tex_np[:n_sk], sk_out, ref_mask[:n_sk])
    row["to_reference"]["vs_opencv_max_mean"] = agreement(tex_np, cv_out, ref_mask)

    # texture → image; the bare grid_sample reads the same textures at as many positions as we paint pixels
    from_grid = cover_positions(dst, frame, (SIZE, SIZE))
    best = interleaved(
        {
            "ours": lambda: from_reference(tex, dst, frame, (SIZE, SIZE)),
            "opencv": lambda: [
                opencv_warp(tex_np[b], ref_pts, dst_np[b], triangles, (SIZE, SIZE)) for b in range(batch)
            ],
            "grid_sample": lambda: sample(tex, from_grid, mode="bilinear", align_corners=True),
            "skimage": lambda: [skimage_warp(tex_np[b], ref_pts, dst_np[b], (SIZE, SIZE)) for b in range(n_sk)],
        },
        rounds,
        calls,
    )
    out, mask = from_reference(tex, dst, frame, (SIZE, SIZE))
    out_np, mask_np = out.permute(0, 2, 3, 1).numpy(), mask[:, 0].numpy()
    # scikit-image re-triangulates the destination (scipy Delaunay of dst): compare only the
    # pixels that both assign to the same triangle (the same three landmarks)
    index = rasterize(dst[:n_sk], frame.triangles, (SIZE, SIZE)).numpy()
    same = np.zeros((n_sk, SIZE, SIZE), dtype=bool)
    yx = np.stack(np.meshgrid(np.arange(SIZE), np.arange(SIZE), indexing="ij"), -1).reshape(-1, 2)
    for b in range(n_sk):
        tess = Delaunay(dst_np[b])
        theirs = np.sort(tess.simplices[tess.find_simplex(yx[:, ::-1].astype(float))], 1)
        ours_tri = np.sort(triangles[index[b].reshape(-1)], 1)
        same[b] = ((theirs == ours_tri).all(1) & (index[b].reshape(-1) >= 0)).reshape(SIZE, SIZE)
    sk_out = np.stack([skimage_warp(tex_np[b], ref_pts, dst_np[b], (SIZE, SIZE)) for b in range(n_sk)])
    cv_out = np.stack([opencv_warp(tex_np[b], ref_pts, dst_np[b], triangles, (SIZE, SIZE)) for b in range(batch)])
    row["from_reference"] = figures(best, batch, n_sk)
    row["from_reference"]["vs_skimage_max_mean"] = agreement(out_np[:n_sk], sk_out, mask_np[:n_sk] & same)
    row["from_reference"]["vs_opencv_max_mean"] = agreement(out_np, cv_out, mask_np)
    row["from_reference"]["share_of_pixels_compared_with_skimage"] = float(
        (mask_np[:n_sk] & same).sum() / max(mask_np[:n_sk].sum(), 1)
    )
    row["from_reference"]["grid_sample_pixels"] = int(from_grid.shape[2])
    if batch == 1:
        row["from_reference"]["parts_ms"] = from_reference_parts(tex, dst, frame, rounds, calls)
    row["to_reference"]["grid_sample_pixels"] = frame.n_pixels
    if DEFAULT_THREADS != torch.get_num_threads():  # what a user gets without choosing a thread count
        threads = torch.get_num_threads()
        torch.set_num_threads(DEFAULT_THREADS)
        row["to_reference"]["ours_ms_default_threads"] = (
            best_ms(lambda: to_reference(images, lm, frame), 7, calls) / batch
        )
        row["from_reference"]["ours_ms_default_threads"] = (
            best_ms(lambda: from_reference(tex, dst, frame, (SIZE, SIZE)), 7, calls) / batch
        )
        torch.set_num_threads(threads)
    return row


def figures(best: dict, batch: int, n_skimage: int) -> dict:
    """Per-frame times of one direction (scikit-image ran on ``n_skimage`` frames a round) and our speed-ups."""
    ours, opencv, bare = (best[k] / batch for k in ("ours", "opencv", "grid_sample"))
    skimage_ms = best["skimage"] / n_skimage
    return {
        "ours_ms": ours,
        "skimage_ms": skimage_ms,
        "opencv_ms": opencv,
        "grid_sample_ms": bare,
        "speedup_vs_skimage": skimage_ms / ours,
        "speedup_vs_opencv": opencv / ours,
        "ours_over_grid_sample": ours / bare,
    }


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=1, help="torch and OpenCV threads (default 1)")
    parser.add_argument("--batch", type=int, nargs="+", default=[1, 64], help="batch sizes (default 1 64)")
    parser.add_argument("--busy", action="store_true", help="a second process keeps one core busy throughout")
    parser.add_argument(
        "--calls",
        type=int,
        default=1,
        help="calls timed back to back (the steady state of a loop); 1 (default): single calls between the peers'",
    )
    args = parser.parse_args()
    if args.calls < 1:
        parser.error(f"--calls must be at least 1, got {args.calls}")
    main(args.threads, tuple(args.batch), args.busy, args.calls)
