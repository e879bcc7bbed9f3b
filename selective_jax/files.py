"""Writing checkpoints and outputs so that no failure leaves a half-written file.

Every file the project writes goes to a temporary file beside its target, is flushed to
the disk and then renamed over the target: a crash, a full disk or Ctrl-C leaves the
old file or the new one, never a truncated one (and converting a checkpoint onto
itself cannot destroy it halfway). :func:`write_problem` turns the ``OSError`` of a
failed write into one line that says what to do.
"""

from __future__ import annotations

import errno
import functools
import io
import os
import tempfile
from pathlib import Path

import numpy as np

# What to do about the errors a write meets most; others get the system's message alone.
_ADVICE = {
    errno.ENOSPC: "the disk is full: free some space or write elsewhere",
    errno.EDQUOT: "the disk quota is used up: free some space or write elsewhere",
    errno.EACCES: "no permission to write there: choose another path",
    errno.EPERM: "no permission to write there: choose another path",
    errno.EROFS: "the file system is read-only: choose another path",
    errno.EISDIR: "it is a folder: give a file name",
    errno.ENOTDIR: "a part of the path is a file, not a folder: choose another path",
}


def write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file and a rename.

    An existing special file (``/dev/null``, a FIFO) is written in place: renaming over
    it would replace the device itself.
    """
    path = Path(path)
    if path.exists() and not path.is_file() and not path.is_dir():
        with open(path, "wb") as file:
            file.write(data)
        return
    mode = path.stat().st_mode & 0o777 if path.is_file() else _default_mode()
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(descriptor, "wb") as file:
            file.write(data)
            file.flush()
            os.fsync(file.fileno())
        os.chmod(temporary, mode)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def write_text(path: str | Path, text: str) -> None:
    """:func:`write_bytes` for text (UTF-8)."""
    write_bytes(path, text.encode())


def write_npy(path: str | Path, array: np.ndarray) -> None:
    """:func:`write_bytes` for a ``.npy`` array."""
    buffer = io.BytesIO()
    np.save(buffer, array)
    write_bytes(path, buffer.getvalue())


@functools.cache
def _default_mode() -> int:
    """What ``open(path, "w")`` would give a new file: 0o666 less the umask (mkstemp's
    temporary file is private, 0o600). Read once: reading the umask sets it."""
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def write_problem(path: str | Path, error: OSError) -> str:
    """One line for a failed write of ``path``: what went wrong and what to do."""
    if error.errno == errno.ENOENT:
        return f"cannot write {path}: the folder {Path(path).parent} does not exist: create it or choose another path"
    reason = error.strerror or str(error)
    advice = _ADVICE.get(error.errno)
    return f"cannot write {path}: {reason}" + (f"; {advice}" if advice else "")


def output_problem(path: str | Path, flag: str, create_folder: bool = False) -> str | None:
    """Why ``path`` cannot take a file, in one line, or None: checked before any work, so
    that a long run does not end on a bad output path. A folder, or a parent that is a
    file, is refused; a missing parent is created with ``create_folder``, else refused."""
    path = Path(path)
    if path.is_dir():
        return f"{flag} {path} is a folder: give a file name"
    parent = path.parent
    if parent.exists() and not parent.is_dir():
        return f"{flag} {path}: {parent} is a file, not a folder: choose another path"
    if not parent.exists():
        if not create_folder:
            return f"{flag} {path}: the folder {parent} does not exist: create it or choose another path"
        try:
            parent.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            return f"{flag} {write_problem(path, error)}"
    return None
