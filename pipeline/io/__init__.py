"""Sensor logs: one data model, readers that detect the format from content, one writer.

Formats (DESIGN.md, "A project folder"), one module each (`pipeline.io.registry.FORMATS`):

- Sensor Logger: a folder or zip of CSVs, or its JSON export (``"sensorlogger"``,
  ``"sensorlogger-json"``; `pipeline.io.sensor_logger`);
- phyphox: a folder or zip of CSVs, optional ``meta/time.csv`` (``"phyphox"``);
- Android GnssLogger ``.txt`` (``"gnsslogger"``), GPX 1.1 tracks (``"gpx"``), NMEA 0183 GGA + RMC
  (``"nmea"``);
- GoPro GPMF telemetry in an MP4 (``"gopro-gpmf"``, `pipeline.io.gpmf`).

`read_log` / `read_logs` (`pipeline.io.registry`) detect and read them; the data model is in
`pipeline.io.model`, the row screening shared by the readers in `pipeline.io.screening`, file
sets, zips and CSV tables in `pipeline.io.files`, the writer in `pipeline.io.writer`.

Ground control points (OpenDroneMap's ``gcp_list.txt``, OpenSfM's
``ground_control_points.json``) are read by `pipeline.io.control_points`.
"""

from pipeline.io.files import ZipLimits
from pipeline.io.model import GnssFixes, SensorLog, Vector3Stream
from pipeline.io.registry import FORMATS, read_log, read_logs
from pipeline.io.writer import write_sensor_logger

__all__ = [
    "FORMATS",
    "GnssFixes",
    "SensorLog",
    "Vector3Stream",
    "ZipLimits",
    "read_log",
    "read_logs",
    "write_sensor_logger",
]
