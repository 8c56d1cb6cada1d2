"""The demo: the paper's Section 4.3 case (a simulated stationary phone) through the NBP engine.

Writes ``trajectory.csv`` (the fused rigid bodies in the fused track's layout,
:mod:`pipeline.outputs.trajectory`: UTC times and geodetic positions from the simulated log's
start time and ENU origin; the heading sigma is inf, as this log resolves no heading),
``scatter.png`` (the paper's Fig. 4: X-Y and X-Z of the fused positions against the raw GNSS)
and ``report.json`` into the output folder.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fusion_core import Engine, GraphOptions, RigidBodyGraph, SolveOptions
from pipeline.outputs.trajectory import trajectory_csv_rows
from pipeline.project import atomic_write
from pipeline.simulate.walk import simulate_stationary


@dataclass
class DemoOptions:
    duration_s: float = 60.0  # length of the simulated log
    seed: int = 0  # random seed of the simulation
    threads: int = 2  # engine threads
    jerk_psd: float = 0.01  # process noise of the constant-acceleration model, (m/s^3)^2/Hz


def run(out_dir: Path, options: DemoOptions) -> dict:
    """Simulate, fuse, write the outputs; returns the summary (also in report.json)."""
    sim = simulate_stationary(options.duration_s, np.random.default_rng(options.seed))
    graph = RigidBodyGraph(GraphOptions(jerk_psd=options.jerk_psd))
    graph.add(sim.gnss, sim.accel, sim.gyro)
    engine = Engine(graph, SolveOptions(threads=options.threads))
    rep = engine.solve()
    x, s = engine.position()
    v, _ = engine.velocity()
    o = sim.options
    atomic_write(out_dir / "trajectory.csv", trajectory_csv_rows(
        graph.t_s + o.start_unix_s, x, dict(zip(("lat_deg", "lon_deg", "h_m"), o.origin,
                                                strict=True)),
        s, engine.world_from_device(), v, engine.heading_sigma()))
    raw_rmse = float(np.sqrt(np.mean(np.sum(sim.gnss.enu_m**2, axis=1))))
    fused_rmse = float(np.sqrt(np.mean(np.sum((x - sim.truth_enu_m) ** 2, axis=1))))
    up_true = sim.truth_world_from_device[:, 2, :]
    up_fused = engine.world_from_device()[:, 2, :]
    up_err = np.degrees(np.arccos(np.clip(np.sum(up_true * up_fused, axis=1), -1, 1)))
    summary = {
        "scenario": "stationary phone (paper Section 4.3, Table 1 noise)",
        "duration_s": options.duration_s,
        "rigid_bodies": graph.n_nodes,
        "sensors": graph.sensors(),
        "iterations": rep.iterations,
        "converged": rep.converged,
        "seconds": round(rep.seconds, 3),
        "node_updates_per_s": round(rep.node_updates_per_s),
        "raw_gnss_rmse_m": round(raw_rmse, 3),
        "fused_rmse_m": round(fused_rmse, 3),
        "max_up_error_deg": round(float(up_err.max()), 4),
        "heading": "unknown (uniform): no compass or motion in this log",
    }
    atomic_write(out_dir / "report.json", (json.dumps(summary, indent=2) + "\n").encode())
    _scatter(out_dir / "scatter.png", sim.gnss.enu_m, x)
    return summary


def _scatter(path: Path, gnss, fused) -> None:
    import matplotlib  # heavy: loaded only to draw the figure

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # after choosing the headless backend

    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    ax.scatter(gnss[:, 0], gnss[:, 1], marker="x", c="0.6", s=18, label="GNSS X-Y")
    ax.scatter(gnss[:, 0], gnss[:, 2], marker="+", c="0.8", s=18, label="GNSS X-Z")
    ax.scatter(fused[:, 0], fused[:, 1], marker="x", c="tab:blue", s=6, label="fused X-Y")
    ax.scatter(fused[:, 0], fused[:, 2], marker="+", c="tab:red", s=6, label="fused X-Z")
    ax.set_xlabel("x (east), m")
    ax.set_ylabel("y (north) / z (up), m")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("Stationary phone: fused positions vs raw GNSS (cf. paper Fig. 4)")
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    plt.close(fig)
    atomic_write(path, buf.getvalue())
