"""Reducers against the unreduced product: integrated squared error and speed.

Messages met in the engine: the product of a K=5 belief with a 5-kernel message (25 kernels plus
uniform cross terms), for random mixtures (seeded), reduced back to K=5 by the paper's resampling
and by Runnalls' merging.  Prints one JSON line per reducer (medians over the cases).
"""

from __future__ import annotations

import json
import statistics
import time

import numpy as np

from fusion_core import BoundedGMM, integrated_squared_error, product
from fusion_core.reduce import reduce_runnalls, resample_paper


def random_mixture(rng: np.random.Generator, k: int) -> BoundedGMM:
    return BoundedGMM(rng.normal(0, 3, k), rng.uniform(0.3, 3.0, k) ** 2, rng.dirichlet(np.ones(k)),
                      0.002, -30.0, 30.0)


def main() -> None:
    rng = np.random.default_rng(2016)
    cases = [product(random_mixture(rng, 5), random_mixture(rng, 5)).normalized()
             for _ in range(200)]
    for name, fn in (("resample_paper", resample_paper), ("reduce_runnalls", reduce_runnalls)):
        ises, rel, times, kernels = [], [], [], []
        for p in cases:
            t0 = time.perf_counter()
            r = fn(p, K=5)
            times.append(time.perf_counter() - t0)
            e = integrated_squared_error(r, p)
            ises.append(e)
            rel.append(e / integrated_squared_error(p, BoundedGMM([], [], [], 0.0, -30, 30)))
            kernels.append(r.n_kernels)
        print(json.dumps({
            "bench": "reduce", "reducer": name, "cases": len(cases),
            "kernels_in": cases[0].n_kernels,
            "K": 5, "median_ise": float(f"{statistics.median(ises):.3g}"),
            "median_relative_ise": float(f"{statistics.median(rel):.3g}"),
            "p90_relative_ise": float(f"{np.percentile(rel, 90):.3g}"),
            "median_us": round(1e6 * statistics.median(times), 1),
            "mean_kernels_out": round(float(np.mean(kernels)), 2),
        }), flush=True)


if __name__ == "__main__":
    main()
