"""Engine throughput on the paper's graph: a simulated phone (gyro 200 Hz, accelerometer 100 Hz,
GNSS 1 Hz, Table 1 noise), a rigid body per sample, 60 s and 600 s, on 1 and 2 threads.

Prints one JSON line per (duration, threads) with node_updates_per_s, seconds, nodes, iterations,
K, threads (median of ``--repeat`` runs, after a warm-up that compiles the kernels).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics

import numpy as np

from fusion_core import Engine, GraphOptions, RigidBodyGraph, SolveOptions
from pipeline.simulate import simulate_stationary


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--durations", type=float, nargs="+", default=[60.0, 600.0])
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--K", type=int, default=5)
    args = ap.parse_args()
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
