"""Merging facial areas (issue 6): joint parent approximation vs pasting leaves, synthetic speaker.

A hierarchy face → (mouth, eyes) is fitted; each leaf is driven by its own ground-truth stream
(the eyes' carries the blinks). Compared against the recorded frames: (a) the face fitted
jointly from both leaves (both pasted before one projection), (b) the mouth-driven face with
each leaf's own texture warped into the rendered image with feathered masks. Prints PSNR in the
face hull and the eye area (and during blinks), the eye-opening error, writes a side-by-side
PNG (truth | mouth only | (a) | (b)) and, as the LAST line, one JSON object.

    .venv/bin/python scripts/merge_compare.py [--seconds 20] [--size 112] [--png merge.png]
"""

import argparse
import json

import numpy as np
import torch
from PIL import Image

from facetorch import parent
from facetorch.animation.render import render_frames
from facetorch.appearance.hierarchy import Hierarchy
from facetorch.appearance.warp import from_reference
from facetorch.synthetic import make_corpus

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--seconds", type=float, default=20.0)
parser.add_argument("--size", type=int, default=112)
parser.add_argument("--png", default="merge_side_by_side.png", help="side-by-side image to write")
args = parser.parse_args()
seconds, size = args.seconds, args.size
corpus = make_corpus(seconds=seconds, size=size, speaker=0, seed=0)
model = Hierarchy.fit(corpus, leaves=("mouth", "eyes"))
codes = model.encode(corpus.frames, corpus.landmarks)
face, eyes = model.root, model["eyes"]
pose = face.extract(corpus.frames, corpus.landmarks)
pose = (pose["rotation"], pose["translation"])
blink = torch.tensor(corpus.meta["synthetic"]["blink"])


def opening(points):  # (B, 12, 2) eye points 36..47 → (B,) mean lid gap / eye width over both eyes
    def one(p, a, b, c, d, left, right):
        gap = ((p[:, a] - p[:, b]).norm(dim=-1) + (p[:, c] - p[:, d]).norm(dim=-1)) / 2
        return gap / (p[:, left] - p[:, right]).norm(dim=-1)

    return (one(points, 1, 5, 2, 4, 0, 3) + one(points, 7, 11, 8, 10, 6, 9)) / 2


def hull(node_frame, points):
    ones = torch.ones(points.shape[0], 1, *node_frame.size)
    return from_reference(ones, points, node_frame, corpus.size)[1][:, 0]


face_hull = hull(face.frame, corpus.landmarks)
# the eye area: the eye landmarks' bounding box grown by 4 px (a closed eye's hull is empty)
lo = corpus.landmarks[:, 36:48].amin(1) - 4
hi = corpus.landmarks[:, 36:48].amax(1) + 4
ys, xs = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
eye_hull = (
    (xs >= lo[:, None, None, 0])
    & (xs <= hi[:, None, None, 0])
    & (ys >= lo[:, None, None, 1])
    & (ys <= hi[:, None, None, 1])
)


def psnr(out, mask, frames=None):
    frames = corpus.frames if frames is None else frames
    err = (out.float() - frames.float()).pow(2).mean(-1)
    return (10 * torch.log10(255**2 / ((err * mask).sum((1, 2)) / mask.sum((1, 2))))).mean().item()


mouth_only = parent.approximation(model, *codes["mouth"])
joint = parent.ParentApproximation(face, ("mouth", "eyes"))({"mouth": codes["mouth"], "eyes": codes["eyes"]})
eye_pos = face.positions(eyes.indices)
truth_open = opening(corpus.landmarks[:, 36:48])
variants = {
    "face c of the frame (model ceiling)": (codes["face"], None),
    "mouth-only approximation (no eyes)": (mouth_only, None),
    "(a) joint approximation mouth+eyes": (joint, None),
    "(b) mouth-only face + pasted mouth & eyes": (mouth_only, {"mouth": codes["mouth"], "eyes": codes["eyes"]}),
}
shapes = {  # eye points of each variant's geometry (aligned frames; the ratio is rigid-invariant)
    "face c of the frame (model ceiling)": face.appearance.decode(codes["face"][0])[0][:, eye_pos],
    "mouth-only approximation (no eyes)": face.appearance.decode(mouth_only.c)[0][:, eye_pos],
    "(a) joint approximation mouth+eyes": face.appearance.decode(joint.c)[0][:, eye_pos],
    "(b) mouth-only face + pasted mouth & eyes": eyes.appearance.decode(codes["eyes"][0])[0],
}
closed = blink > 0.5
results, images = {}, {}
for name, (params, leaves) in variants.items():
    out = render_frames(model, *params, corpus.frames, *pose, leaves=leaves)
    images[name] = out
    err = (opening(shapes[name]) - truth_open).abs()
    results[name] = {
        "psnr_face_db": psnr(out, face_hull),
        "psnr_eyes_db": psnr(out, eye_hull),
        "psnr_eyes_blinking_db": psnr(out[closed], eye_hull[closed], corpus.frames[closed])
        if bool(closed.any())
        else None,
        "eye_opening_abs_err": err.mean().item(),
        "eye_opening_abs_err_blinking": err[closed].mean().item() if bool(closed.any()) else None,
    }
print("eye-opening error: of each variant's geometry (for (b) the pasted leaf's own shape, which a")
print("closed eye's feathered hull may hide: see the eye-area PSNR)")
print(f"{corpus.n_frames} frames at {size} px, {int(closed.sum())} with blink > 0.5")
for name, r in results.items():
    print(
        f"{name:45s} PSNR face {r['psnr_face_db']:.2f} dB, eyes {r['psnr_eyes_db']:.2f} dB "
        f"(blinking {r['psnr_eyes_blinking_db']:.2f}), eye-opening error {r['eye_opening_abs_err']:.4f} "
        f"(blinking {r['eye_opening_abs_err_blinking']:.4f})"
    )
frame = int(blink.argmax())
row = [corpus.frames[frame]] + [images[n][frame] for n in list(variants)[1:]]
tile = np.concatenate([r.numpy() for r in row], 1)
Image.fromarray(tile).resize((tile.shape[1] * 2, tile.shape[0] * 2), Image.NEAREST).save(args.png)
print(f"side by side (frame {frame}, blink {float(blink[frame]):.2f}): truth | mouth-only | (a) joint | (b) pasted")
print(json.dumps({"bench": "merge", "frames": corpus.n_frames, "size": size, "results": results}))
