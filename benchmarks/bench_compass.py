"""A phone compass turned by a field that rides with the phone (a car's body, a magnetic mount):
the fusion with the compass check (`[fuse] compass_check`, pipeline.stages.compass_check) and
without it, against the truth of fusemap's simulated drive and walk.

    python benchmarks/bench_compass.py --seeds 3 --json-out benchmarks/results/compass_latest.jsonl

Each case: the simulated log (59 Hz IMU, moving from the first sample for the drive) plus the
phone's rotation vector (Orientation.csv's stream) turned from magnetic north by the bias, with
3 degrees of white noise and, with ``--wander``, a slow wander of 2 degrees RMS.  Prints one JSON
line per case and check setting: horizontal RMSE at the rigid bodies, the heading's median
error and its median reported sigma, 2-sigma coverage of east and north, the offset measured and
whether a warning was given.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

import numpy as np
import pymap3d

from fusion_core.rotation import heading_of
from pipeline.project import Project
from pipeline.simulate.options import SimulationOptions
from pipeline.simulate.orientation import rotation_vector
from pipeline.simulate.walk import simulate
from pipeline.simulate.write import write_project
from pipeline.stages.fuse import FuseOptions, fuse_streams, load_log

NOISE_DEG = 3.0
WANDER_DEG = 2.0


def case(root: Path, scenario: str, seed: int, bias_deg: float, wander: bool):
    o = SimulationOptions(scenario=scenario, seed=seed, accel_hz=59.0, gyro_hz=59.0,
                          start_still_s=0.0 if scenario == "drive" else None)
    sim = simulate(o)
    proj = Project(root / f"{scenario}_{seed}_{bias_deg:g}_{int(wander)}")
    write_project(sim, proj)
    streams, _ = load_log(proj)
    ori = rotation_vector(sim, np.random.default_rng(1000 + seed), turn_deg=bias_deg,
                          noise_deg=NOISE_DEG, wander_deg=WANDER_DEG if wander else 0.0)
    return dataclasses.replace(streams, orientation=ori), sim


def score(res, sim) -> dict:
    t = res.t_unix_s - sim.options.start_unix_s
    idx = np.clip(np.searchsorted(sim.truth_t_s, t), 0, sim.truth_t_s.size - 1)
    # the fused ENU is about the first fix, the truth's about the simulated origin
    lat, lon, h = pymap3d.enu2geodetic(*res.enu_m.T, res.origin["lat_deg"],
                                       res.origin["lon_deg"], res.origin["h_m"])
    lat0, lon0, h0 = sim.options.origin
    d = np.column_stack(pymap3d.geodetic2enu(lat, lon, h, lat0, lon0, h0)) - sim.truth_enu_m[idx]
    dh = (heading_of(res.world_from_device) - heading_of(sim.truth_world_from_device[idx])
          + np.pi) % (2 * np.pi) - np.pi
    cov = [float(np.mean(np.abs(d[:, k]) < 2 * res.sigma_enu_m[:, k])) for k in (0, 1)]
    rep = res.report
    return {"h_rmse_m": round(float(np.sqrt(np.mean(np.sum(d[:, :2] ** 2, 1)))), 3),
            "heading_err_median_deg": round(float(np.degrees(np.median(np.abs(dh)))), 2),
            "heading_sigma_median_deg": round(float(np.degrees(np.median(res.heading_sigma_rad))),
                                              2),
            "cov2_e": round(cov[0], 3), "cov2_n": round(cov[1], 3),
            "compass_offset": rep["heading"].get("compass_offset"),
            "warned": any("motion gives" in w for w in rep["warnings"])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--json-out", type=Path, default=None)
    a = ap.parse_args()
    fh = a.json_out.open("w") if a.json_out is not None else None
    cases = [("drive", b, w) for b in (0.0, 20.0, 45.0) for w in (False, True)] + \
            [("walk", b, False) for b in (0.0, 20.0)] + [("stationary", 20.0, False)]
    with tempfile.TemporaryDirectory(prefix="fusemap-bench-compass-") as tmp:
        for scenario, bias, wander in cases:
            for seed in range(a.seeds):
                streams, sim = case(Path(tmp), scenario, seed, bias, wander)
                for check in (False, True):
                    res = fuse_streams(streams, FuseOptions(compass_check=check))
                    row = {"scenario": scenario, "seed": seed, "bias_deg": bias,
                           "wander": wander, "check": check, **score(res, sim)}
                    line = json.dumps(row)
                    print(line, flush=True)
                    if fh is not None:
                        fh.write(line + "\n")
    if fh is not None:
        fh.close()


if __name__ == "__main__":
    main()
