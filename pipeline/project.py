"""The project folder: the one object that owns every path (stages never build paths).

    PROJECT/
      images/            photos
      sensors/           phone logs (format detected from content)
      calibration.toml   optional sensor calibration
      fusemap.toml       optional options
      out/               outputs (or --out)
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path


def atomic_write(path: Path, data: bytes) -> None:
    """Write to a temporary file beside ``path`` and rename it into place: a run killed at any
    moment leaves either the old file or the new one, never half of one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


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

    def output(self, name: str) -> Path:
        """Path of an output file (``trajectory.csv``, ``report.json``, ...)."""
        return self.out_dir / name

    def truth_dir(self) -> Path:
        """Where the simulator puts the ground truth: beside the project, not inside it."""
        return self.root.parent / f"{self.root.name}_truth"
