"""The one atomic writer: every output (and every cache entry) becomes visible whole or not
at all.  A run killed at any moment leaves either the old file or the new one, never half of
one; what it left half-made is a ``.NAME.XXXX.tmp`` beside the target, which
:func:`remove_stale_temporaries` deletes on the next run.

:mod:`pipeline.project` re-exports these names (``from pipeline.project import atomic_write``).
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO


def _umask() -> int:
    old = os.umask(0)
    os.umask(old)
    return old


#: read once at import: os.umask can only be read by setting it, which would race with
#: files another thread creates meanwhile
_UMASK = _umask()


@contextlib.contextmanager
def atomic_open(path: Path) -> Iterator[IO[bytes]]:
    """A binary file that becomes ``path`` only if the ``with`` block finishes: written as a
    temporary file beside it, flushed to disk and renamed into place on success, deleted on
    any failure.  A run killed at any moment leaves either the old file or the new one, never
    half of one.  The file gets the usual permissions (0666 less the umask)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically (:func:`atomic_open`)."""
    with atomic_open(path) as f:
        f.write(data)


def atomic_copy(src: Path, dst: Path) -> None:
    """Copy a file or a folder to ``dst`` atomically: made as ``.NAME.<pid>.tmp`` beside it
    (a file through :func:`atomic_open`'s flush to disk), then renamed over ``dst`` (an
    existing ``dst`` folder is removed first)."""
    src, dst = Path(src), Path(dst)
    if not src.is_dir():
        with open(src, "rb") as f, atomic_open(dst) as out:
            shutil.copyfileobj(f, out)
        shutil.copystat(src, dst)
        return
    tmp = dst.parent / f".{dst.name}.{os.getpid()}.tmp"
    remove_path(tmp)
    shutil.copytree(src, tmp)
    remove_path(dst)
    os.replace(tmp, dst)


def remove_path(p: Path) -> None:
    """Delete a file, a symlink or a folder tree; nothing if there is none."""
    if p.is_dir() and not p.is_symlink():
        shutil.rmtree(p, ignore_errors=True)
    elif p.exists() or p.is_symlink():
        p.unlink(missing_ok=True)


def remove_stale_temporaries(folder: Path) -> int:
    """Delete the temporary files and folders a killed run left in ``folder``
    (``.NAME.XXXX.tmp``)."""
    n = 0
    if folder.is_dir():
        for p in folder.glob(".*.tmp"):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            n += 1
    return n
