"""Photo geotags in the fusion: the camera's own readings against copies of the log's fixes.

A phone whose camera app and logger read one receiver writes, as each photo's geotag, the
fix the log already holds.  Fused as more fixes, they count that fix's error twice.  On the
sample walk (30 photos, its Sensor Logger log, the truth beside it) this fuses the log four
ways and scores the fused positions at the photo times against the true camera centres:

* ``own``: the photos' own geotags (the simulator's: independent 3 m / 5 m readings);
* ``copies_fused``: each geotag replaced by the log's fix nearest its time, fused anyway;
* ``copies_as_run``: the same copies through fusemap's rule
  (:func:`pipeline.stages.priors.geotags_repeat_fixes`): found and left out;
* ``none``: no geotags.

The photos' times on the log's clock are the truth's clock offset plus 10 ms, as a run's
estimate leaves them (a geotag at exactly a fix's time is not added as a second fix).
Figures: horizontal RMSE, median one-sigma per axis, 2-sigma coverage per axis, the fix
check's lag-1 autocorrelation and sigma factor.  One JSON line per route.

    python benchmarks/bench_geotags.py
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pymap3d

from fusion_core.nodes.base import nearest_node
from pipeline.cache import StageCache
from pipeline.project import Project
from pipeline.run import RunOptions
from pipeline.stages.fuse import fuse_cached, load_log
from pipeline.stages.photo_set import read_photos
from pipeline.stages.priors import GeotagFixes, geotag_fixes, geotags_repeat_fixes

WALK = Path(__file__).resolve().parents[1] / "sample_projects" / "walk"
#: what a run's clock-offset estimate leaves between a photo and the fix of its second, s
OFFSET_ERROR_S = 0.01


def main() -> None:
    project = Project(WALK, Path("/nonexistent-out"))
    cams = json.loads((WALK.parent / "walk_truth" / "cameras.json").read_text())
    origin = json.loads((WALK.parent / "walk_truth" / "truth.json").read_text())["enu_origin"]
    by = {Path(m.path).name: m for m in read_photos(project).metas}
    names = sorted(by)
    streams, _ = load_log(project)
    g = streams.gnss
    t = (np.array([by[n].time_unix_s for n in names]) - float(cams["time_offset_s"])
         + OFFSET_ERROR_S)
    opts = RunOptions()
    own = geotag_fixes(names, by, t, opts.default_geotag_accuracy_m)
    k = nearest_node(g.t_s, t)
    copies = GeotagFixes(t_s=list(t), lat_deg=list(g.lat_deg[k]), lon_deg=list(g.lon_deg[k]),
                         h_m=list(g.h_m[k]), accuracy_m=own.accuracy_m)
    truth = {c["image"]: c["centre_enu_m"] for c in cams["cameras"]}
    T = np.array([truth[n] for n in names])
    as_run = None if geotags_repeat_fixes(copies, g) is not None else copies
    for route, tags in (("own", own), ("copies_fused", copies), ("copies_as_run", as_run),
                        ("none", None)):
        f = fuse_cached(project, streams.with_extras(geotags=tags.as_dict() if tags else None),
                        opts.fuse, StageCache(None))
        P = np.column_stack([np.interp(t, f.t_unix_s, f.enu_m[:, i]) for i in range(3)])
        S = np.column_stack([np.interp(t, f.t_unix_s, f.sigma_enu_m[:, i]) for i in range(3)])
        lat, lon, h = pymap3d.enu2geodetic(P[:, 0], P[:, 1], P[:, 2], f.origin["lat_deg"],
                                           f.origin["lon_deg"], f.origin["h_m"])
        err = np.column_stack(pymap3d.geodetic2enu(lat, lon, h, origin["lat_deg"],
                                                   origin["lon_deg"], origin["h_m"])) - T
        res = f.report.get("gnss_fix_residuals", {})
        print(json.dumps({
            "route": route, "photo_geotags_fused": f.report["sensors"].get("photo_geotags", 0),
            "rmse_h_m": round(float(np.sqrt(np.mean(err[:, 0] ** 2 + err[:, 1] ** 2))), 3),
            "median_sigma_enu_m": np.round(np.median(S, axis=0), 3).tolist(),
            "cover_2sigma_enu": np.round(np.mean(np.abs(err) <= 2 * S, axis=0), 3).tolist(),
            "lag1_autocorrelation": res.get("lag1_autocorrelation"),
            "sigma_factor": res.get("sigma_factor")}), flush=True)


if __name__ == "__main__":
    main()
