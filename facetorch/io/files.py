"""Writing files safely and wording errors about them: helpers shared by every reader and writer.

* :func:`atomic_file`: a temporary path beside the target, renamed onto it when the block
  succeeds and removed when it fails, so a reader never sees a half-written file;
* :func:`temporary_beside`: the hidden temporary file itself (``.{name}.xxxx{suffix}``, mode 0644);
* :func:`replace_dir`: a finished folder renamed onto another, the old one kept until the new is in place;
* :func:`positive_int`: a rate or count given as a whole number > 0 (``32000.0`` is one);
* :func:`one_line`: an exception's message on one line, for ``"{path}: ... ({reason})"`` errors.

Example:
    >>> import tempfile, pathlib
    >>> target = pathlib.Path(tempfile.mkdtemp()) / "out.txt"
    >>> with atomic_file(target) as tmp:
    ...     _ = tmp.write_text("whole")
    >>> target.read_text(), positive_int(32000.0, "sample rate")
    ('whole', 32000)
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from ..errors import InputError, MediaError

__all__ = ["atomic_file", "temporary_beside", "replace_dir", "positive_int", "one_line"]


def temporary_beside(path: Path, suffix: str) -> Path:
    """A new empty file ``.{name}.xxxx{suffix}`` in ``path``'s folder, readable as a finished file would be.

    Raises:
        OSError: if the folder cannot take a new file.
    """
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    os.chmod(name, 0o644)  # mkstemp's 0600 would otherwise survive the rename
    return Path(name)


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; rename it to ``path`` if the block succeeds.

    On any error the temporary file is removed, so a reader never sees a half-written
    ``path``. The temporary name keeps the suffix (``.out.mp4.xxxx.part.mp4``) so
    that writers which guess a format from it still work.

    Raises:
        MediaError: if the folder cannot be written.
    """
    path = Path(path)
    try:
        tmp = temporary_beside(path, f".part{path.suffix}")
    except OSError as e:
        raise MediaError(f"cannot write {path}: {e.strerror or e}") from None
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise MediaError(f"cannot write {path}: {e.strerror or e}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def replace_dir(new: Path, target: Path) -> None:
    """Rename the folder ``new`` to ``target``, replacing an existing ``target`` only once ``new`` is in place.

    Raises:
        OSError: if a rename fails (``target`` is then as it was).
    """
    if not target.exists():
        os.rename(new, target)
        return
    old = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".old"))
    os.rename(target, old / "content")
    try:
        os.rename(new, target)
    except OSError:
        os.rename(old / "content", target)
        old.rmdir()
        raise
    shutil.rmtree(old, ignore_errors=True)


def positive_int(value: float, name: str) -> int:
    """``value`` as an ``int`` if it is a whole number > 0 (``32000.0`` is, ``32000.7`` is not).

    Raises:
        InputError: ``"{name} must be a positive integer, got {value}"`` otherwise
            (zero, negative, fractional, infinite, NaN or not a number).

    Example:
        >>> positive_int(32000.0, "sample rate")
        32000
    """
    try:
        whole = math.isfinite(value) and value > 0 and int(value) == value
    except (TypeError, ValueError):
        whole = False
    if not whole:
        raise InputError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


def one_line(e: BaseException) -> str:
    """The message of ``e`` with its whitespace runs (newlines too) collapsed to single spaces.

    An error carrying its library's own message (``strerror`` of ``OSError`` and PyAV's errors,
    ``error_string`` of soundfile's) gives that message alone, without ``[Errno N]`` and the path:
    the callers name the file themselves.

    Example:
        >>> one_line(ValueError("bad\\n  header")), one_line(KeyError())
        ('bad header', 'KeyError')
        >>> one_line(FileNotFoundError(2, "No such file or directory", "/tmp/x.wav"))
        'No such file or directory'
    """
    own = [m for m in (getattr(e, "strerror", None), getattr(e, "error_string", None)) if isinstance(m, str) and m]
    text = own[0] if own else str(e)
    return " ".join(text.split()) or type(e).__name__
