"""What a run writes (DESIGN "Outputs"), one module a format: :mod:`.ply` (cloud.ply,
sparse.ply), :mod:`.las` (cloud.las / cloud.laz), :mod:`.geojson` (cameras.geojson,
trajectory.geojson), :mod:`.trajectory` (trajectory.csv), :mod:`.report` (report.json,
timings.json), :mod:`.report_html` (report.html, with :mod:`.report_inputs` and
:mod:`.report_figures`), :mod:`.view` (view.png, with :mod:`.view_scene`); every file through
the one atomic writer, :mod:`.atomic`.

The list of outputs is :data:`pipeline.outputs.registry.OUTPUTS`, and
:class:`pipeline.project.Project` writes and reads them (``save_*`` / ``load_*``).  Adding an
output format: one new module here, one line in the registry (and a ``Project.save_*`` that
calls it, if a stage writes it).
"""
