"""The sensor-log data model every reader returns and the writer takes, and its units.

Streams are time-sorted, in UTC unix seconds (unless `SensorLog.time_is_utc` is False), in the
Android device frame (x right, y up the screen, z out of the screen) and in SI units: m/s^2,
rad/s, uT (`UNITS`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "G0_M_S2",
    "HDOP_TO_ACCURACY_M",
    "UNITS",
    "GnssFixes",
    "SensorLog",
    "Vector3Stream",
]

#: standard gravity, m/s^2 (Sensor Logger and phyphox use it for g)
G0_M_S2 = 9.80665
#: the unit of each vector stream
UNITS = {"accelerometer": "m/s^2", "gravity": "m/s^2", "gyroscope": "rad/s",
         "magnetometer": "uT"}
#: horizontal accuracy assumed per unit of HDOP (m) for NMEA, GPX and GoPro, a common UERE-like
#: default
HDOP_TO_ACCURACY_M = 5.0


@dataclass
class Vector3Stream:
    """One 3-axis sensor in the device frame (Android: x right, y up the screen, z out of it).

    accelerometer: specific force WITH gravity, m/s^2 (+9.81 on the up axis at rest);
    gravity: m/s^2; gyroscope: rad/s; magnetometer: uT.
    """

    name: str  # "accelerometer" | "gyroscope" | "magnetometer" | "gravity"
    t_s: NDArray[np.float64]  # (n,) UTC unix seconds, strictly increasing
    xyz: NDArray[np.float64]  # (n, 3)
    unit: str  # "m/s^2" | "rad/s" | "uT"
    source: str  # the file it came from

    def __len__(self) -> int:
        return int(self.t_s.size)


@dataclass
class GnssFixes:
    """Position fixes, WGS84.  NaN marks a value the log did not give."""

    t_s: NDArray[np.float64]  # (n,) UTC unix seconds, strictly increasing
    lat_deg: NDArray[np.float64]
    lon_deg: NDArray[np.float64]
    h_m: NDArray[np.float64]  # ellipsoidal height; NaN if unknown
    horizontal_accuracy_m: NDArray[np.float64]  # NaN if unknown
    vertical_accuracy_m: NDArray[np.float64]  # NaN if unknown
    speed_m_s: NDArray[np.float64]  # NaN if unknown
    bearing_deg: NDArray[np.float64]  # clockwise from north, NaN if unknown
    source: str

    def __len__(self) -> int:
        return int(self.t_s.size)


@dataclass
class SensorLog:
    """Everything fusemap takes from one sensor log."""

    format: str  # "sensorlogger" | "sensorlogger-json" | "phyphox" | "gnsslogger" | "gpx" | "nmea"
    #              | "gopro-gpmf"
    accelerometer: Vector3Stream | None = None
    gyroscope: Vector3Stream | None = None
    magnetometer: Vector3Stream | None = None
    gravity: Vector3Stream | None = None
    gnss: GnssFixes | None = None
    # Sensor Logger's Orientation.csv, quaternions as the app logs them; GnssLogger's
    # OrientationDeg (Android's integer-degree angles) is not converted and stays None
    orientation_t_s: NDArray[np.float64] | None = None
    orientation_wxyz: NDArray[np.float64] | None = None  # (n, 4) unit quaternions w, x, y, z
    metadata: dict[str, str] = field(default_factory=dict)  # device, platform, timezone, ...
    rejected: dict[str, int] = field(default_factory=dict)  # "<file>: <reason>" -> rows skipped
    #: good rows left out by design ("<file>: <reason>" -> rows): another provider's fixes
    unused: dict[str, int] = field(default_factory=dict)
    time_is_utc: bool = True  # False when the format gave only relative time
    source: str = ""

    def streams(self) -> list[Vector3Stream]:
        """The vector streams present."""
        return [s for s in (self.accelerometer, self.gyroscope, self.magnetometer, self.gravity)
                if s is not None]
