"""The phone's own orientation stream for a simulated log: Android's rotation vector (Sensor
Logger's Orientation.csv), world_mag_from_device with world_mag = (east, magnetic north, up),
as :func:`pipeline.stages.headings.orientation_headings` reads it.

A real phone's stream errs in its heading mostly: white noise sample to sample, a slow wander,
and a turn by a field that rides with the phone (a car's body, a magnetic mount).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from fusion_core.rotation import quat_from_matrix, rz
from pipeline.simulate.options import SimulatedLog
from pipeline.stages.headings import declination_deg


def rotation_vector(sim: SimulatedLog, rng: np.random.Generator, *, turn_deg: float = 0.0,
                    noise_deg: float = 3.0, wander_deg: float = 0.0
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(UTC times, (n, 4) wxyz) at the accelerometer's samples: the true orientation turned
    about the vertical by the declination (the World Magnetic Model's at the log's origin and
    start), ``turn_deg``, white noise of ``noise_deg`` and a random-walk wander scaled to
    ``wander_deg`` RMS."""
    o = sim.options
    lat0, lon0, h0 = o.origin
    t = sim.accel.t_s
    R = sim.truth_world_from_device[np.clip(np.searchsorted(sim.truth_t_s, t), 0,
                                            sim.truth_t_s.size - 1)]
    turn = math.radians(declination_deg(lat0, lon0, h0, o.start_unix_s) + turn_deg) + \
        rng.normal(0.0, math.radians(noise_deg), t.size)
    if wander_deg > 0:
        w = np.cumsum(rng.normal(0.0, 1.0, t.size))
        turn = turn + math.radians(wander_deg) * (w - w.mean()) / max(float(w.std()), 1e-12)
    return t + o.start_unix_s, quat_from_matrix(np.einsum("nij,njk->nik", rz(turn), R))
