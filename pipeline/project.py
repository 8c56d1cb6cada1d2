"""The project folder: the one object that owns every path (stages never build paths).

    PROJECT/
      images/            photos
      sensors/           phone logs (format detected from content)
      calibration.toml   optional sensor calibration
      fusemap.toml       optional options
      out/               outputs (or --out)
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO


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


def _umask() -> int:
    old = os.umask(0)
    os.umask(old)
    return old


#: read once at import: os.umask can only be read by setting it, which would race with
#: files another thread creates meanwhile
_UMASK = _umask()


@dataclass
class Project:
    root: Path
    out_override: Path | None = None

    def __post_init__(self) -> None:
        self.root = Path(self.root)

    @property
    def images_dir(self) -> Path:
        return self.root / "images"

    @property
    def sensors_dir(self) -> Path:
        return self.root / "sensors"

    @property
    def calibration_path(self) -> Path:
        return self.root / "calibration.toml"

    @property
    def options_path(self) -> Path:
        return self.root / "fusemap.toml"

    @property
    def out_dir(self) -> Path:
        return self.out_override if self.out_override is not None else self.root / "out"

    @property
    def cache_dir(self) -> Path:
        """Cached stage results (:mod:`pipeline.cache`), inside the output folder."""
        return self.out_dir / ".cache"

    def output(self, name: str) -> Path:
        """Path of an output file (``trajectory.csv``, ``report.json``, ...)."""
        return self.out_dir / name

    def truth_dir(self) -> Path:
        """Where the simulator puts the ground truth: beside the project, not inside it."""
        return self.root.parent / f"{self.root.name}_truth"
