"""The phone's compass (its orientation stream or magnetometer) against the heading the motion
gives: a magnetic disturbance that moves with the phone is found and taken out.

A phone's compass headings enter the fusion as constant nodes of one sigma each
(:mod:`pipeline.stages.headings`), as if their errors were independent.  A field that rides
with the phone does not average out: a car's body, a magnetic phone mount or a case magnet
turns every reading by the same angle, tens of degrees.  The 200 readings of a drive then
outvote the motion's heading (IMU + GNSS, about a degree on a drive), and the fused heading
and track follow the compass with a sigma of a degree.

So where the log's motion resolves the heading on its own, the fusion is also run without the
compass, and the compass's mean offset from that heading is measured (:func:`compass_offset`):
the circular median of the residuals at the compass times where the motion's heading sigma
is within :data:`CHECK_MAX_SIGMA_DEG`, with the sigma of the motion's heading (its error is
common to the whole track) and of the residuals' mean (counted with their lag-1
autocorrelation).  An offset beyond three of its sigmas and :data:`OFFSET_MIN_DEG` is a
disturbance: the compass is fused again with its offset taken out (its relative headings still
help) and a warning says so.  Residuals correlated from reading to reading (a slowly wandering
field) count as fewer readings: the compass nodes' sigmas are widened by
sqrt((1 + rho) / (1 - rho)), as the GNSS fixes' are (:mod:`pipeline.stages.fix_check`).

Where the motion cannot resolve the heading (a still phone, the fixes too poor), the offset
is unobservable: the compass's readings then count as one (:func:`as_one_reading`), so that
the heading's sigma is a compass's, not a compass's divided by the square root of the
readings.  The per-axis blocks (fixes too poor for the inertial chain) fuse the compass as it
reads.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from fusion_core import Headings
from fusion_core.rotation import heading_of, wrap_angle
from pipeline.stages.fix_check import CORRELATION_SIGNIFICANCE
from pipeline.stages.fuse_types import FuseResult, FusionEngine

#: the motion's heading is a reference for the compass where its sigma is within this, degrees
CHECK_MAX_SIGMA_DEG = 5.0
#: compass samples needed under such a heading to measure the offset
CHECK_MIN_SAMPLES = 20
#: an offset smaller than this is left alone (within a phone compass's own accuracy), degrees
OFFSET_MIN_DEG = 5.0
#: an offset beyond this many of its sigmas is a disturbance
OFFSET_SIGMAS = 3.0


@dataclass
class CompassOffset:
    """The compass's mean offset from the motion's heading (compass minus motion, radians,
    counter-clockwise positive as the headings are), its one sigma and the samples used."""

    offset_rad: float
    sigma_rad: float
    samples: int
    #: lag-1 autocorrelation of the residuals (their outliers left out)
    correlation: float = 0.0

    @property
    def sigma_factor(self) -> float:
        """How much wider each compass node's sigma must be for readings that are not
        independent: sqrt((1 + rho) / (1 - rho)) where the residuals' lag-1 autocorrelation
        rho exceeds 2 / sqrt(n) (as the fixes' check counts it), at most sqrt(n) (the whole
        log one reading); else 1."""
        n = max(self.samples, 1)
        rho = self.correlation
        if rho <= CORRELATION_SIGNIFICANCE / math.sqrt(n):
            return 1.0
        return min(math.sqrt((1.0 + rho) / max(1.0 - rho, 1e-12)), math.sqrt(n))

    @property
    def changes_fusion(self) -> bool:
        return self.significant or self.sigma_factor > 1.0

    @property
    def significant(self) -> bool:
        return abs(self.offset_rad) > max(OFFSET_SIGMAS * self.sigma_rad,
                                          math.radians(OFFSET_MIN_DEG))

    def report(self) -> dict[str, float | int | bool]:
        return {"offset_deg": round(math.degrees(self.offset_rad), 2),
                "sigma_deg": round(math.degrees(self.sigma_rad), 2),
                "samples": self.samples, "removed": self.significant,
                "lag1_autocorrelation": round(self.correlation, 4),
                "sigma_factor": round(self.sigma_factor, 3)}

    def warning(self, source: str) -> str:
        return (f"the {source} reads {math.degrees(self.offset_rad):+.0f} deg off the heading "
                f"the motion gives (IMU + GNSS, sigma {math.degrees(self.sigma_rad):.1f} deg) "
                "over the whole log: a magnetic field that moves with the phone (a car's body, "
                "a magnetic mount or case); its mean offset was taken out")


def compass_offset(motion: FuseResult, compass: Headings, t0: float) -> CompassOffset | None:
    """The compass's offset from ``motion`` (a fusion without the compass; compass times are
    seconds after ``t0``), or None where the motion's heading cannot serve as the reference
    (the per-axis blocks, an unresolved heading, too few samples under a tight heading)."""
    heading = motion.report.get("heading", {})
    if motion.engine is not FusionEngine.INERTIAL or not heading.get("resolved"):
        return None
    t = motion.t_unix_s - t0
    rho = np.unwrap(heading_of(motion.world_from_device))
    tc = np.asarray(compass.t_s, dtype=float)
    inside = (tc >= t[0]) & (tc <= t[-1])
    ref = np.interp(tc, t, rho)
    sig = np.interp(tc, t, motion.heading_sigma_rad)
    keep = inside & (sig <= math.radians(CHECK_MAX_SIGMA_DEG))
    if keep.sum() < CHECK_MIN_SAMPLES:
        return None
    r = wrap_angle(np.asarray(compass.heading_rad, dtype=float)[keep] - ref[keep])
    centre = float(np.angle(np.mean(np.exp(1j * r))))
    d = wrap_angle(r - centre)
    off = wrap_angle(np.array(centre + float(np.median(d))))[()]
    d = wrap_angle(r - off)
    # the residuals' spread without their outliers (a robust sigma), and their lag-1
    # autocorrelation: consecutive readings of a slowly changing field count as fewer
    spread = 1.4826 * float(np.median(np.abs(d)))
    x = d[np.abs(d) <= 3.0 * max(spread, 1e-6)]
    n = x.size
    rho1 = float(np.sum(x[1:] * x[:-1]) / max(np.sum(x * x), 1e-18)) if n > 2 else 0.0
    n_eff = n * (1.0 - max(rho1, 0.0)) / (1.0 + max(rho1, 0.0))
    se = spread / math.sqrt(max(n_eff, 1.0))
    sigma = math.hypot(float(np.median(sig[keep])), se)
    return CompassOffset(float(off), sigma, int(keep.sum()), rho1)


def corrected(compass: Headings, offset: CompassOffset) -> Headings:
    """The compass headings with their offset taken out where it is significant, and their
    sigmas widened for the readings' correlation (:attr:`CompassOffset.sigma_factor`)."""
    shift = offset.offset_rad if offset.significant else 0.0
    return Headings(compass.t_s, wrap_angle(np.asarray(compass.heading_rad) - shift),
                    np.asarray(compass.sigma_rad) * offset.sigma_factor, compass.outlier_prob)


def as_one_reading(compass: Headings) -> Headings:
    """With no reference for its offset, the compass's readings count as one: each node's
    sigma widened by sqrt(n), so that the log's compass fixes the heading to one reading's
    sigma (a phone compass's error is mostly a field that does not average out)."""
    n = max(int(np.asarray(compass.t_s).size), 1)
    return Headings(compass.t_s, compass.heading_rad,
                    np.asarray(compass.sigma_rad) * math.sqrt(n), compass.outlier_prob)


def unobservable_report(compass: Headings) -> dict[str, float | int | bool | None]:
    """report.json's ``heading.compass_offset`` when the motion gives no reference."""
    n = int(np.asarray(compass.t_s).size)
    return {"offset_deg": None, "observable": False, "samples": n, "removed": False,
            "sigma_factor": round(math.sqrt(max(n, 1)), 3)}
