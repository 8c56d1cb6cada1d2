"""Engine throughput.

* ``engine_paper_graph``: the per-axis mixture blocks on the paper's graph: a simulated phone
  (gyro 200 Hz, accelerometer 100 Hz, GNSS 1 Hz, Table 1 noise), a rigid body per sample, 60 s
  and 600 s, on 1 and 2 threads.
* ``engine_inertial``: the default joint inertial chain (15 states a rigid body: position,
  velocity, orientation, accelerometer and gyro biases) on a simulated walk, at its default 10
  rigid bodies a second and at 100 a second (a rigid body per accelerometer sample).  A node
  update is one rigid body passed once: the heading kernels' forward passes and the smoothing
  passes (forward and backward) each count one per rigid body; the IMU preintegration is
  included in the time.

Prints one JSON line per case (median of ``--repeat`` runs, after a warm-up that compiles the
kernels).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import numpy as np

from fusion_core import Engine, GraphOptions, RigidBodyGraph, SolveOptions
from fusion_core.inertial import ImuSamples, InertialEngine, InertialMeasurements, InertialOptions
from pipeline.simulate.walk import SimulationOptions, simulate, simulate_stationary


def bench_inertial(durations: list[float], rates: list[float], repeat: int) -> None:
    for dur in durations:
        sim = simulate(SimulationOptions(scenario="walk", duration_s=dur, seed=0))
        imu = ImuSamples(sim.accel.t_s, sim.accel.f_m_s2, sim.gyro.t_s, sim.gyro.w_rad_s)
        meas = InertialMeasurements(sim.gnss.t_s, sim.gnss.enu_m, sim.gnss.sigma_m)
        for rate in rates:
            opts = InertialOptions(rate_hz=rate)
            times, res = [], None
            for _ in range(repeat):
                t0 = time.perf_counter()
                res = InertialEngine(imu, meas, opts).solve()
                times.append(time.perf_counter() - t0)
            assert res is not None
            secs = statistics.median(times)
            n = res.t_s.size
            updates = n * (opts.n_headings + res.passes)
            ref = np.column_stack([np.interp(res.t_s, sim.truth_t_s, sim.truth_enu_m[:, k])
                                   for k in range(3)])
            print(json.dumps({
                "bench": "engine_inertial", "duration_s": dur, "rate_hz": rate, "nodes": n,
                "heading_kernels": opts.n_headings, "smoothing_passes": res.passes,
                "seconds": round(secs, 3), "node_updates_per_s": round(updates / secs),
                "fused_rmse_m": round(float(np.sqrt(np.mean(np.sum((res.enu_m - ref) ** 2,
                                                                    1)))), 3),
                "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
            }), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--durations", type=float, nargs="+", default=[60.0, 600.0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--K", type=int, default=5)
    ap.add_argument("--rates", type=float, nargs="+", default=[10.0, 100.0],
                    help="inertial chain: rigid bodies per second")
    ap.add_argument("--only", choices=["paper", "inertial"], default=None)
    args = ap.parse_args()
    if args.only != "paper":
        warm = simulate(SimulationOptions(scenario="walk", duration_s=10.0, seed=0))
        InertialEngine(ImuSamples(warm.accel.t_s, warm.accel.f_m_s2, warm.gyro.t_s,
                                  warm.gyro.w_rad_s),
                       InertialMeasurements(warm.gnss.t_s, warm.gnss.enu_m,
                                            warm.gnss.sigma_m)).solve()
        bench_inertial(args.durations, args.rates, args.repeat)
    if args.only == "inertial":
        return
    # warm-up: compile
    warm = simulate_stationary(5.0, np.random.default_rng(0))
    g = RigidBodyGraph(GraphOptions(K=args.K))
    g.add(warm.gnss, warm.accel, warm.gyro)
    Engine(g, SolveOptions(threads=1)).solve()
    for dur in args.durations:
        sim = simulate_stationary(dur, np.random.default_rng(1))
        for th in args.threads:
            reps = []
            for _ in range(args.repeat):
                graph = RigidBodyGraph(GraphOptions(jerk_psd=0.01, K=args.K))
                graph.add(sim.gnss, sim.accel, sim.gyro)
                eng = Engine(graph, SolveOptions(threads=th))
                reps.append(eng.solve())
            secs = statistics.median(r.seconds for r in reps)
            it = reps[0].iterations
            x, _ = eng.position()
            print(json.dumps({
                "bench": "engine_paper_graph", "duration_s": dur, "threads": th,
                "K": args.K, "nodes": graph.n_nodes, "iterations": it,
                "converged": all(r.converged for r in reps), "seconds": round(secs, 3),
                "node_updates_per_s": round(graph.n_nodes * it / secs),
                "fused_rmse_m": round(float(np.sqrt(np.mean(np.sum(x**2, 1)))), 3),
                "raw_gnss_rmse_m": round(float(np.sqrt(np.mean(np.sum(sim.gnss.enu_m**2, 1)))), 3),
                "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
            }), flush=True)


if __name__ == "__main__":
    main()
