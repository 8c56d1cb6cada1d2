"""The writer: a SensorLog as a Sensor Logger CSV export (the files and headers the app writes).

Every file is written atomically (`pipeline.project.atomic_write`: a temporary file beside it,
flushed to disk, renamed into place), so a run killed while writing leaves each file either old
or new, never half written.
"""

from __future__ import annotations

import math
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from pipeline.io.files import s_to_ns
from pipeline.io.model import SensorLog
from pipeline.io.sensor_logger import LOCATION_HEADER, METADATA_HEADER
from pipeline.project import atomic_write

__all__ = ["write_sensor_logger"]


def _quat_to_rpy(q: NDArray[np.float64]) -> NDArray[np.float64]:
    """(n, 4) wxyz -> (n, 3) roll, pitch, yaw in radians (z-y'-x'' Tait-Bryan)."""
    w, x, y, z = q.T
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.column_stack([roll, pitch, yaw])


def _num(v: float) -> str:
    return "" if not math.isfinite(v) else repr(float(v))


def _write_csv(path: Path, header: list[str], t_ns: NDArray[np.int64], start_ns: int,
               cols: list[NDArray[np.float64]]) -> None:
    lines = [",".join(header)]
    values = np.column_stack(cols).tolist() if cols else [[] for _ in t_ns]
    for tn, vals in zip(t_ns.tolist(), values, strict=True):
        lines.append(",".join([str(tn), repr((tn - start_ns) / 1e9), *map(_num, vals)]))
    atomic_write(path, ("\n".join(lines) + "\n").encode("utf-8"))


def write_sensor_logger(log: SensorLog, folder: Path, platform: str = "android") -> None:
    """Write `log` as a Sensor Logger CSV export: the files and headers the app writes.

    Files: TotalAcceleration.csv (specific force with gravity), Gravity.csv and Accelerometer.csv
    (gravity removed) when the log has gravity, Gyroscope.csv, Magnetometer.csv, Location.csv,
    Orientation.csv, Metadata.csv.  3-axis files have the header time,seconds_elapsed,z,y,x with
    `time` in UNIX ns.  With platform "ios" the accelerations and gravity are written with the
    app's native iOS sign (without "Standardise Units & Frames"), as `read_log` expects.  Each
    file is written atomically.

    Parameters
    ----------
    log : a log with UTC times (`time_is_utc`)
    folder : created if missing; existing files of the same names are replaced
    platform : "android" or "ios"
    """
    if platform not in ("android", "ios"):
        raise ValueError(f"platform must be 'android' or 'ios', not {platform!r}")
    if not log.time_is_utc:
        raise ValueError("the log's times are not UTC; Sensor Logger files need UNIX times")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    sign = -1.0 if platform == "ios" else 1.0
    starts = [s.t_s[0] for s in log.streams() if len(s)]
    if log.gnss is not None and len(log.gnss):
        starts.append(log.gnss.t_s[0])
    if log.orientation_t_s is not None and log.orientation_t_s.size:
        starts.append(log.orientation_t_s[0])
    start_ns = int(s_to_ns(np.array([min(starts)]))[0]) if starts else 0
    zyx = ["time", "seconds_elapsed", "z", "y", "x"]
    files: list[str] = []

    def vec(fname: str, t: NDArray[np.float64], xyz: NDArray[np.float64], s: float) -> None:
        _write_csv(folder / fname, zyx, s_to_ns(t), start_ns,
                   [s * xyz[:, 2], s * xyz[:, 1], s * xyz[:, 0]])
        files.append(fname.removesuffix(".csv"))

    if log.accelerometer is not None:
        a = log.accelerometer
        vec("TotalAcceleration.csv", a.t_s, a.xyz, sign)
        if log.gravity is not None:
            g = log.gravity
            g_at = np.column_stack([np.interp(a.t_s, g.t_s, g.xyz[:, k]) for k in range(3)])
            vec("Accelerometer.csv", a.t_s, a.xyz - g_at, sign)
    if log.gravity is not None:
        vec("Gravity.csv", log.gravity.t_s, log.gravity.xyz, sign)
    if log.gyroscope is not None:
        vec("Gyroscope.csv", log.gyroscope.t_s, log.gyroscope.xyz, 1.0)
    if log.magnetometer is not None:
        vec("Magnetometer.csv", log.magnetometer.t_s, log.magnetometer.xyz, 1.0)
    if log.gnss is not None:
        f = log.gnss
        unknown = -np.ones(len(f))
        _write_csv(folder / "Location.csv", LOCATION_HEADER, s_to_ns(f.t_s), start_ns,
                   [np.where(np.isfinite(f.bearing_deg), 0.0, unknown),
                    np.where(np.isfinite(f.speed_m_s), 0.0, unknown),
                    np.where(np.isfinite(f.vertical_accuracy_m), f.vertical_accuracy_m, -1.0),
                    f.horizontal_accuracy_m,
                    np.where(np.isfinite(f.speed_m_s), f.speed_m_s, -1.0),
                    np.where(np.isfinite(f.bearing_deg), f.bearing_deg, -1.0),
                    f.h_m, f.lon_deg, f.lat_deg])
        files.append("Location")
    if log.orientation_t_s is not None and log.orientation_wxyz is not None:
        q = log.orientation_wxyz
        rpy = _quat_to_rpy(q)
        _write_csv(folder / "Orientation.csv",
                   ["time", "seconds_elapsed", "qz", "qy", "qx", "qw", "roll", "pitch", "yaw"],
                   s_to_ns(log.orientation_t_s), start_ns,
                   [q[:, 3], q[:, 2], q[:, 1], q[:, 0], rpy[:, 0], rpy[:, 1], rpy[:, 2]])
        files.append("Orientation")
    start = datetime.fromtimestamp(start_ns / 1e9, tz=UTC)
    meta = [log.metadata.get("version", "3"), log.metadata.get("device", "fusemap"),
            str(start_ns // 1_000_000), start.strftime("%Y-%m-%d_%H-%M-%S"),
            log.metadata.get("timezone", "UTC"), platform,
            log.metadata.get("app_version", ""), log.metadata.get("device id", ""),
            "|".join(files), log.metadata.get("sampleRateMs", "")]
    text = ",".join(METADATA_HEADER) + "\n" + ",".join(_csv_field(v) for v in meta) + "\n"
    atomic_write(folder / "Metadata.csv", text.encode("utf-8"))


def _csv_field(v: str) -> str:
    return '"' + v.replace('"', '""') + '"' if any(c in v for c in ',"\n') else v
