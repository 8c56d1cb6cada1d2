"""The one list of outputs: every file a run may write, in the order report.json lists them.

report.json's ``"outputs"``, the terminal summary (which prints report.json's list) and
:class:`pipeline.project.Project` draw on :data:`OUTPUTS`.  Adding an output format: write its
module in ``pipeline/outputs/`` (bytes from the results, or a writer through
:func:`pipeline.outputs.atomic.atomic_open`), add one line here, and one ``save_*`` method to
:class:`pipeline.project.Project` if stages write it.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Output:
    """One output file: its name in the output folder, what it holds, and what writes it."""

    name: str
    description: str
    writer: str  # the Project method (or module) that writes it
    commands: tuple[str, ...] = ("run",)  # the commands that write it (when they can)


OUTPUTS: tuple[Output, ...] = (
    Output("cloud.ply", "point cloud, ENU metres about enu_origin, float64", "save_cloud"),
    Output("cloud.las", "point cloud, WGS84 / UTM, LAS 1.4", "save_cloud"),
    Output("cloud.laz", "point cloud, WGS84 / UTM, LAZ ([run] las_format = \"laz\")",
           "save_cloud"),
    Output("sparse.ply", "SfM's sparse points, as cloud.ply", "save_sparse_ply"),
    Output("cameras.geojson", "one Point per photo with its orientation", "save_cameras"),
    Output("sparse/", "the SfM model (COLMAP text)", "pipeline.run"),
    Output("trajectory.csv", "the fused trajectory, one row per rigid body",
           "save_trajectory", ("fuse", "run")),
    Output("trajectory.geojson", "the fused trajectory as a LineString", "save_trajectory",
           ("fuse", "run")),
    Output("view.png", "perspective, top and side views of the cloud", "pipeline.run"),
    Output("report.json", "what the run did (no wall-clock times)", "save_report",
           ("fuse", "run")),
    Output("timings.json", "the run's wall-clock times", "save_report", ("fuse", "run")),
    Output("report.html", "report.json for a person, with plots",
           "pipeline.outputs.report_html.write_html_report", ("fuse", "run")),
    Output("mesh.ply", "a Poisson mesh of cloud.ply, ENU as cloud.ply", "pipeline.stages.mesh",
           ("mesh",)),
    Output("mesh.png", "perspective, top and side views of the mesh", "cli.commands",
           ("mesh",)),
)
#: made from cloud.ply by another command, so stale once a run writes the cloud again
FROM_CLOUD = tuple(o.name for o in OUTPUTS if o.commands == ("mesh",))
#: every output file's name
OUTPUT_NAMES = tuple(o.name for o in OUTPUTS)
#: what every run writes last, whatever else it wrote
REPORTS = ("report.json", "timings.json", "report.html")


def outputs_of(command: str) -> list[str]:
    """The outputs ``command`` (``"fuse"``, ``"run"``, ``"mesh"``) may write, in the registry's
    order."""
    return [o.name for o in OUTPUTS if command in o.commands]


def listed(written: set[str] | list[str]) -> list[str]:
    """The outputs written (names of :data:`OUTPUTS`), in the registry's order."""
    unknown = set(written) - set(OUTPUT_NAMES)
    if unknown:
        raise ValueError(f"not in pipeline.outputs.registry.OUTPUTS: {sorted(unknown)}")
    return [n for n in OUTPUT_NAMES if n in set(written)]
