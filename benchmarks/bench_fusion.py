"""Fusion accuracy and speed: fusemap's NBP engine against GTSAM (ImuFactor + GPSFactor, LM,
plain and Huber) on the same simulated logs.  One JSON line per scenario.

Modes: ``default`` (fusemap's default graph: rigid bodies at 20 Hz + GNSS times, IMU
preintegrated, zero-velocity updates where the phone is still, heading from motion), ``nozupt``
(the same without zero-velocity updates: the same information GTSAM gets) and ``paper`` (a
rigid body per sample).

RMSE is 3-D, evaluated at the GNSS fix times (both solvers have a node there), against the
simulator's truth.  Neither solver is given the true orientation: fusemap resolves the heading
from motion, the GTSAM baseline picks its best start among GNSS-track and 45-degree candidates.

    python benchmarks/bench_fusion.py [--quick] [--png DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # run as a script from a checkout
    sys.path.insert(0, str(ROOT))

from benchmarks import gtsam_baseline  # noqa: E402
from fusion_core.rotation import heading_of  # noqa: E402
from pipeline.fuse import FuseOptions, fuse_local  # noqa: E402
from pipeline.simulate import SimulationOptions, simulate  # noqa: E402


def _truth_at(sim, t):
    return np.column_stack([np.interp(t, sim.truth_t_s, sim.truth_enu_m[:, k]) for k in range(3)])


def _rmse(est, ref):
    return float(np.sqrt(np.mean(np.sum((est - ref) ** 2, axis=1))))


def _interp(t_src, x_src, t):
    return np.column_stack([np.interp(t, t_src, x_src[:, k]) for k in range(3)])


def run_case(name: str, sopts: SimulationOptions, modes=("default",), gtsam=True,
             png: Path | None = None) -> dict:
    sim = simulate(sopts)
    tg = sim.gnss.t_s
    ref = _truth_at(sim, tg)
    out: dict = {"scenario": name, "duration_s": sopts.resolved_duration(), "seed": sopts.seed,
                 "raw_gnss_rmse_m": round(_rmse(sim.gnss.enu_m, ref), 3)}
    for mode in modes:
        t0 = time.perf_counter()
        opts = (FuseOptions(zero_velocity=False) if mode == "nozupt"
                else FuseOptions(mode=mode))
        res = fuse_local(sim.gnss, sim.accel, sim.gyro, opts)
        secs = time.perf_counter() - t0
        est = _interp(res.t_unix_s, res.enu_m, tg)
        key = f"fusemap_{mode}"
        out[f"{key}_rmse_m"] = round(_rmse(est, ref), 3)
        out[f"{key}_s"] = round(secs, 3)
        out[f"{key}_nodes"] = int(res.t_unix_s.size)
        ti = np.clip(np.searchsorted(sim.truth_t_s, res.t_unix_s[-1]), 0, sim.truth_t_s.size - 1)
        herr = np.degrees(np.angle(np.exp(1j * (heading_of(res.world_from_device[-1])
                                                - heading_of(sim.truth_world_from_device[ti])))))
        out[f"{key}_heading_err_end_deg"] = round(float(abs(herr)), 2)
        out[f"{key}_heading"] = res.report["heading"]["source"]
        if png is not None and mode == modes[0]:
            _scatter(png / f"{name}.png", sim.gnss.enu_m, est, ref, name)
    if gtsam:
        for robust in (None, "huber"):
            g = gtsam_baseline.solve(sim.accel.t_s, sim.accel.f_m_s2, sim.gyro.t_s,
                                     sim.gyro.w_rad_s, tg, sim.gnss.enu_m, sim.gnss.sigma_m,
                                     robust=robust)
            est = _interp(g.t_s, g.enu_m, tg)
            key = "gtsam_huber" if robust else "gtsam_plain"
            out[f"{key}_rmse_m"] = round(_rmse(est, ref), 3)
            out[f"{key}_s"] = round(g.seconds, 3)
    return out


def _scatter(path: Path, gnss, fused, truth, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axs = plt.subplots(1, 2, figsize=(11, 5), dpi=100)
    for ax, (i, j, lab) in zip(axs, [(0, 1, "Y (north)"), (0, 2, "Z (up)")], strict=True):
        ax.scatter(gnss[:, i] - truth[:, i], gnss[:, j] - truth[:, j], marker="x", c="0.6",
                   s=16, label="raw GNSS")
        ax.scatter(fused[:, i] - truth[:, i], fused[:, j] - truth[:, j], marker="+",
                   c="tab:blue", s=16, label="fused")
        ax.set_xlabel("X (east) error, m")
        ax.set_ylabel(f"{lab} error, m")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(f"{title}: errors of raw GNSS and fused positions (cf. paper Fig. 4)")
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="only the 60 s / 120 s cases")
    ap.add_argument("--png", type=Path, default=None, help="write scatter plots here")
    ap.add_argument("--seeds", type=int, default=1)
    a = ap.parse_args()
    cases = [
        ("stationary_60s", dict(scenario="stationary"), ("default", "nozupt", "paper")),
        ("walk_120s", dict(scenario="walk"), ("default", "nozupt", "paper")),
        ("walk_120s_outliers10", dict(scenario="walk", outlier_fraction=0.1),
         ("default", "nozupt")),
        ("walk_120s_gap30", dict(scenario="walk", gap=(50.0, 30.0)), ("default", "nozupt")),
    ]
    if not a.quick:
        cases.append(("walk_600s", dict(scenario="walk", duration_s=600.0),
                      ("default", "paper")))
        cases.append(("drive_180s", dict(scenario="drive"), ("default", "nozupt")))
    # warm up: load the compiled kernels and start the thread pool before anything is timed
    warm = simulate(SimulationOptions(scenario="walk", duration_s=12.0, seed=99))
    for mode in ("default", "paper"):
        fuse_local(warm.gnss, warm.accel, warm.gyro, FuseOptions(mode=mode))
    for name, kw, modes in cases:
        for seed in range(a.seeds):
            print(json.dumps(run_case(name, SimulationOptions(seed=seed, **kw), modes,
                                      png=a.png)), flush=True)


if __name__ == "__main__":
    main()
