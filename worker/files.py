"""Files the CLI and the viewer write: a directory made with a clear reason when it cannot
be, and a file replaced whole or not at all (standard library only)."""

from __future__ import annotations

import errno
import os
import stat
import tempfile
from pathlib import Path


def ensure_dir(directory: Path) -> None:
    """``directory``, made where missing. Where it or a parent is a file, an OSError saying
    so ("X is not a directory"): mkdir's own says "File exists" of a path that does not."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError):
        blocking = next(d for d in (directory, *directory.parents) if d.exists())
        raise NotADirectoryError(errno.ENOTDIR, f"{blocking} is not a directory") from None


def replace_file(path: Path, data: bytes) -> None:
    """``path`` holds ``data`` or, if writing fails, what it held before (a temporary file in
    its directory, renamed over it). Its mode is the old file's, else what the umask gives a
    new file (mkstemp's own is 0600: nobody else could read a shared results directory)."""
    try:
        mode = stat.S_IMODE(path.stat().st_mode)
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        mode = 0o666 & ~umask
    fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(name, path)
    except BaseException:
        Path(name).unlink(missing_ok=True)
        raise
