"""The model file: one ``torch.save`` archive of plain tensors, a JSON config, a version and a checksum.

:func:`write_model_file` writes ``{"format": "facetorch.TalkingHead", "format_version",
"config" (JSON text), "state" (name → tensor), "sha256"}`` atomically; :func:`read_model_file`
reads it with ``torch.load(weights_only=True)`` (no pickled objects), and refuses a missing,
truncated, foreign, tampered or other-version file with a one-line
:class:`~facetorch.errors.ModelFileError` naming it. :func:`digest` is the SHA-256 of the
config text and every tensor's name, dtype, shape and bytes, in key order.
:class:`facetorch.model.TalkingHead` saves and loads through these.

Example:
    >>> import tempfile, pathlib, torch
    >>> path = pathlib.Path(tempfile.mkdtemp()) / "m.pt"
    >>> _ = write_model_file(path, "{}", {"w": torch.ones(2)})
    >>> read_model_file(path)
    ({'w': tensor([1., 1.])}, '{}')
"""

from __future__ import annotations

import hashlib
import os
import pickle
import re
import zipfile
from pathlib import Path

import torch
from torch import Tensor

from ..errors import MediaError, ModelFileError
from .files import atomic_file, one_line

__all__ = ["FORMAT_VERSION", "READABLE_VERSIONS", "digest", "read_model_file", "write_model_file"]

FORMAT_VERSION = 13
"""Version of the model-file layout written by :meth:`facetorch.model.TalkingHead.save`.

Version 13: the plates hold the face's parameters of every plate frame (``plates.face_c``,
``plates.face_hue``, ``plates.face_sat``; :meth:`facetorch.animation.plates.Plates.store_faces`);
older files' are encoded when first animated, as before. Version 12: the convolution mouth map may
average several nets: its weights ``speech.net.*`` carry a leading member axis
(:class:`facetorch.speech.mouth_net.ConvMouthMap`); older files' one net loads as an ensemble of
one. Version 11: the mouth node holds the variance per mode that the face leaves unexplained, measured on
training frames (``hierarchy.root.subnodes.mouth.unexplained``,
:func:`facetorch.animation.region.fit_noise`); older files have none, and the gradient parent fit
estimates it from the two models as before. Version 10: the mouth map may be a convolution net
(``mouth_map`` ``conv`` and ``map_dilations`` in the speech config, its weights ``speech.net.*``;
:mod:`facetorch.speech.mouth_net`); older files' maps are linear. Version 9: the speech model may
read log mel energies (``speech.kind`` ``fbank``) and hold a mouth map (``speech.map_weight``,
``speech.map_bias``, ``context`` and ``n_mels`` in its config;
:meth:`~facetorch.speech.speech_model.SpeechModel.with_mouth_map`); older files have none and give
the PCA's b_S as before. Version 8: the plates' frames are stored as an H.264 stream
(``plates.video``, ``plates.packets``; :func:`facetorch.io.video.encode_frames`), not raw; the raw
``plates.frames`` of versions 6 and 7 are encoded on loading. Version 7: the speech model holds the
speaker's silence offset for CMN (``speech.silence_offset``, :mod:`facetorch.speech.cmn`); older
files have none and keep plain CMN. Version 6: the model holds background plates
(:attr:`facetorch.model.TalkingHead.plates`: stretches of the training video with their landmarks);
older files have none and animate over the still background. Version 5: the MFCC analysis constants
(window, mel filters, DCT) are no longer stored: they follow from the config, and older files'
copies are ignored. Version 4: the speech model names its features (``speech.kind``: MFCCs, phone
classes or both, :data:`~facetorch.speech.speech_model.SPEECH_KINDS`); files of versions 1–3 are
MFCC models. Version 3: the dual HMM observes a mouth model of its own
(:attr:`facetorch.model.TalkingHead.observed`, the mouth low-passed), which older readers would
ignore. Version 2: λS may observe b_S with its deltas (``speech_deltas``,
:class:`~facetorch.speech.dual_hmm.DualHMM`). Version 1 and 2 files load and behave as before: their
λA observed the hierarchy's mouth itself, and the number of deltas is read from λS's dimension."""

READABLE_VERSIONS = (1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13)
"""Model-file versions :func:`read_model_file` (and so :meth:`facetorch.model.TalkingHead.load`) reads."""


def digest(config: str, state: dict[str, Tensor]) -> str:
    """SHA-256 of the config text and every tensor's name, dtype, shape and bytes, in key order."""
    h = hashlib.sha256(config.encode())
    for name in sorted(state):
        t = state[name].detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def write_model_file(path: str | os.PathLike, config: str, state: dict[str, Tensor]) -> Path:
    """Write ``config`` (JSON text) and ``state`` (plain tensors) to ``path`` atomically; returns ``path``.

    The same model is the same bytes, whatever the file's name.

    Raises:
        MediaError: if the folder cannot be written (nothing is left behind).
    """
    path = Path(path)
    payload = {
        "format": "facetorch.TalkingHead",
        "format_version": FORMAT_VERSION,
        "config": config,
        "state": state,
        "sha256": digest(config, state),
    }
    # into an open file: torch.save names the archive's records after a path's file name (here a
    # random temporary one), a file object's always "archive/", so the same model is the same bytes
    with atomic_file(path) as tmp, open(tmp, "wb") as f:
        try:
            torch.save(payload, f)
        except RuntimeError as err:  # the zip writer's own error for a write that failed (a full disk)
            raise MediaError(f"cannot write {path}: {one_line(err)[:120]} (disk full?)") from None
    return path


def read_model_file(path: str | os.PathLike) -> tuple[dict[str, Tensor], str]:
    """The (state, config text) of a file written by :func:`write_model_file`, checked.

    Raises:
        ModelFileError: a missing, truncated, tampered or foreign file, another format
            version, or one holding pickled objects (refused by ``weights_only=True``).
    """
    path = Path(path)
    if path.is_dir():
        raise ModelFileError(f"{path}: is a folder, not a model file")
    if not path.is_file():
        raise ModelFileError(f"{path}: no such model file")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; anything else is not ours
        raise ModelFileError(
            f"{path}: not a readable model file (no torch.save archive: another kind of file, or truncated)"
        )
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        found = re.search(r"GLOBAL ([\w.]+)", str(err))
        what = f"it needs {found.group(1)}" if found else "unsafe content"
        raise ModelFileError(f"{path}: refused, the file holds pickled objects, not plain tensors ({what})") from None
    except Exception as err:  # the unpickler of a damaged archive fails in many ways (bad UTF-8, keys, sizes)
        raise ModelFileError(
            f"{path}: not a readable model file (truncated or corrupt: {one_line(err)[:120]})"
        ) from None
    if not isinstance(payload, dict) or payload.get("format") != "facetorch.TalkingHead":
        raise ModelFileError(f"{path}: not a facetorch model file")
    version = payload.get("format_version")
    if version not in READABLE_VERSIONS:
        raise ModelFileError(
            f"{path}: model file format version {version}, this facetorch reads versions "
            f"{', '.join(map(str, READABLE_VERSIONS))}"
        )
    state, config = payload.get("state"), payload.get("config")
    if not (isinstance(state, dict) and isinstance(config, str) and all(isinstance(v, Tensor) for v in state.values())):
        raise ModelFileError(f"{path}: inconsistent model file (no state dict of tensors and config text)")
    if payload.get("sha256") != digest(config, state):
        raise ModelFileError(f"{path}: refused, the model's checksum does not match its contents (tampered or corrupt)")
    return state, config
