"""Writing the viewer's files: an output's directory, and a file replaced whole or not at all."""

from __future__ import annotations

import errno
import os
import tempfile
from pathlib import Path


def make_parent(path: Path) -> None:
    """``path``'s directory, made where missing; an OSError naming the file in the way
    where a parent is a file (mkdir's own says "File exists" of a path that does not)."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        blocking = next(d for d in (path.parent, *path.parent.parents) if d.exists())
        raise NotADirectoryError(errno.ENOTDIR, f"{blocking} is not a directory") from None


def write_replacing(path: Path, data: bytes) -> None:
    """``path`` holds ``data`` or, if writing fails, what it held before (a temporary file
    beside it, renamed over it): a failed export leaves no truncated file over the last."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
