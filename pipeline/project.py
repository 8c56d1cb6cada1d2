"""The project folder: the one object that owns every path (stages never build paths).

    PROJECT/
      images/            photos
      sensors/           phone logs (format detected from content)
      calibration.toml   optional sensor calibration
      fusemap.toml       optional options
      out/               outputs (or --out): pipeline.outputs.registry.OUTPUTS

Every output is written through ``save_*`` (read back through ``load_*``), each atomically
(:func:`atomic_open`: a temporary file beside the target, flushed to disk, renamed into place).
"""

from __future__ import annotations

import datetime
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from numpy.typing import ArrayLike

from pipeline.outputs import geojson, las, ply, report, trajectory
from pipeline.outputs.atomic import (
    atomic_copy,
    atomic_open,
    atomic_write,
    remove_path,
    remove_stale_temporaries,
)
from pipeline.outputs.registry import FROM_CLOUD, OUTPUT_NAMES, listed

#: the one atomic writer lives in pipeline.outputs.atomic; these names stay importable here
__all__ = ["Project", "atomic_copy", "atomic_open", "atomic_write", "remove_path",
           "remove_stale_temporaries"]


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
        """Path of an output file (``trajectory.csv``, ``report.json``, ...: a name of
        :data:`pipeline.outputs.registry.OUTPUTS`)."""
        if name not in OUTPUT_NAMES:
            raise ValueError(f"{name!r} is not an output (pipeline.outputs.registry.OUTPUTS)")
        return self.out_dir / name

    @staticmethod
    def outputs_listed(written: Sequence[str]) -> list[str]:
        """The outputs written, in the registry's order (report.json's ``"outputs"``)."""
        return listed(list(written))

    # --- save_* / load_*: every output, each written atomically ---------------------------------

    def save_trajectory(self, track: Any) -> list[str]:
        """trajectory.csv and trajectory.geojson of a fused track (a
        :class:`pipeline.stages.fuse.FuseResult`); returns their names."""
        atomic_write(self.output("trajectory.csv"), trajectory.trajectory_csv(track))
        atomic_write(self.output("trajectory.geojson"), geojson.trajectory_geojson(track))
        return ["trajectory.csv", "trajectory.geojson"]

    def load_trajectory(self) -> dict[str, Any]:
        """trajectory.csv read back: ``{"t", "enu", "sigma"}``."""
        return trajectory.read_trajectory_csv(self.output("trajectory.csv"))

    def save_report(self, content: dict[str, Any]) -> None:
        """report.json (without the wall-clock times) and timings.json (the times)."""
        plain, times = report.report_files(content)
        atomic_write(self.output("timings.json"), times)
        atomic_write(self.output("report.json"), plain)

    def load_report(self) -> dict[str, Any]:
        """report.json read back."""
        return report.read_json(self.output("report.json"))

    def load_timings(self) -> dict[str, Any]:
        """timings.json read back."""
        return report.read_json(self.output("timings.json"))

    def save_cloud(self, xyz_enu_m: ArrayLike, rgb: ArrayLike | None, origin: dict[str, float],
                   creation_date: datetime.date | None = None, *, heights: str = "ellipsoidal",
                   las_format: str = "las") -> dict[str, Any]:
        """cloud.ply and cloud.las (or cloud.laz) of the same points
        (:func:`pipeline.outputs.ply.write_ply`, :func:`pipeline.outputs.las.write_las`); an
        earlier run's cloud in the other LAS format is removed, being stale, and so is a mesh
        made from an earlier cloud (``fusemap mesh``).  Returns write_las's description of the
        LAS file."""
        name = las.las_file_name(las_format)
        ply.write_ply(self.output("cloud.ply"), xyz_enu_m, rgb, origin)
        info = las.write_las(self.output(name), xyz_enu_m, rgb, origin, creation_date,
                             heights=heights)
        for other in las.LAS_FORMATS:
            if las.las_file_name(other) != name:
                self.output(las.las_file_name(other)).unlink(missing_ok=True)
        for made in FROM_CLOUD:
            self.output(made).unlink(missing_ok=True)
        return info

    def load_cloud(self) -> tuple[Any, Any, dict[str, float] | None]:
        """cloud.ply read back: ``(xyz (n, 3), rgb (n, 3) or None, origin or None)``."""
        return ply.read_ply(self.output("cloud.ply"))

    def save_sparse_ply(self, xyz_enu_m: ArrayLike, rgb: ArrayLike | None,
                        origin: dict[str, float]) -> None:
        """sparse.ply: SfM's sparse points, as cloud.ply."""
        ply.write_ply(self.output("sparse.ply"), xyz_enu_m, rgb, origin)

    def save_cameras(self, names: Sequence[str], t_unix_s: ArrayLike, enu_m: ArrayLike,
                     world_from_camera: ArrayLike, sigma_enu_m: ArrayLike,
                     origin: dict[str, float]) -> None:
        """cameras.geojson (:func:`pipeline.outputs.geojson.cameras_geojson`)."""
        atomic_write(self.output("cameras.geojson"),
                     geojson.cameras_geojson(names, t_unix_s, enu_m, world_from_camera,
                                             sigma_enu_m, origin))

    def load_cameras(self) -> dict[str, Any]:
        """cameras.geojson read back (:func:`pipeline.outputs.geojson.read_cameras_geojson`)."""
        return geojson.read_cameras_geojson(self.output("cameras.geojson"))

    def truth_dir(self) -> Path:
        """Where the simulator puts the ground truth: beside the project, not inside it."""
        return self.root.parent / f"{self.root.name}_truth"
