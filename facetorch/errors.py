"""Typed exceptions raised by facetorch.

Every user-facing error carries a one-line message that names the offending
file (where there is one) and the problem, so that the CLI can print it as is
without a traceback.

Hierarchy::

    FacetorchError
    ├── InputError (also a ValueError)   bad data handed to the library
    │   ├── MediaError                   unreadable / corrupt / inconsistent audio or video
    │   ├── LandmarkError                landmarks of the wrong shape, count or values
    │   └── CorpusError                  a corpus folder that is incomplete or inconsistent
    ├── FitError                         a model cannot be fitted from the data given
    ├── ModelFileError                   a model file of another format, truncated or unsafe
    └── MissingExtraError (also an ImportError)  an optional extra is not installed

    FacetorchWarning (a UserWarning)     data changed on the way in (e.g. a video cut to its sound)
"""

from __future__ import annotations

__all__ = [
    "FacetorchError",
    "InputError",
    "MediaError",
    "LandmarkError",
    "CorpusError",
    "FitError",
    "ModelFileError",
    "MissingExtraError",
    "FacetorchWarning",
]


class FacetorchError(Exception):
    """Base class of every error facetorch raises on purpose."""


class InputError(FacetorchError, ValueError):
    """Data handed to the library is malformed (shape, dtype, NaN, range)."""


class MediaError(InputError):
    """An audio or video file is missing, unreadable, corrupt or inconsistent."""


class LandmarkError(InputError):
    """Landmarks have the wrong shape or count, or unusable values."""


class CorpusError(InputError):
    """A corpus folder is incomplete or inconsistent."""


class FitError(FacetorchError):
    """A model cannot be fitted from the data given (e.g. too few valid frames)."""


class ModelFileError(FacetorchError):
    """A model file is of another format version, truncated, or holds pickled objects."""


class MissingExtraError(FacetorchError, ImportError):
    """An optional dependency is not installed; the message says how to install it."""


class FacetorchWarning(UserWarning):
    """Something facetorch did to the data that the user should know of (the CLI prints it as a note)."""
