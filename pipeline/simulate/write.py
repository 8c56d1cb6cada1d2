"""A simulated log written as a project: ``PROJECT/sensors/`` as a Sensor Logger export, the
rendered photos in ``PROJECT/images/``, and the truth beside the project in ``PROJECT_truth/``
(``trajectory.csv`` in the fused track's layout, ``truth.json``, the bias and camera truths)."""

from __future__ import annotations

import datetime as dt
import io
import json
from pathlib import Path

import numpy as np
import pymap3d
from numpy.typing import NDArray

from fusion_core.nodes.base import nearest_node
from fusion_core.rotation import G
from pipeline.io import GnssFixes, SensorLog, Vector3Stream, write_sensor_logger
from pipeline.outputs.trajectory import trajectory_csv_rows
from pipeline.photos.write import write_photo_exif
from pipeline.project import Project, atomic_write
from pipeline.simulate.options import (
    HORIZONTAL_ACCURACY_PER_SIGMA,
    TABLE1_ACCEL_SIGMA_M_S2,
    TABLE1_GYRO_SIGMA_RAD_S,
    SimulatedLog,
    SimulationOptions,
)
from pipeline.simulate.orientation import rotation_vector
from pipeline.simulate.render import CAMERA_FROM_DEVICE, SceneOptions, build_scene, render_photos
from pipeline.simulate.static import simulate_static_poses

#: the simulated rotation vector's white heading noise, degrees, and its generator's seed
#: offset (its own generator: a log with the stream keeps every other draw of its seed)
ORIENTATION_NOISE_DEG = 3.0
ORIENTATION_SEED_OFFSET = 7919


def _write_bias_truth(path: Path, t_unix_s: NDArray[np.float64], bias: NDArray[np.float64],
                      constant: tuple[float, float, float], rw: float, unit: str,
                      write_csv: bool) -> dict:
    """One sensor's true residual bias for truth.json (its settings and the bias at the first
    and last sample and its mean), and its every sample as CSV (time_unix_s, bx, by, bz) when
    ``write_csv`` (a log with biases; the file is named in the summary, else None)."""
    out: dict = {"unit": unit, "constant": [float(v) for v in constant],
                 "random_walk_per_sqrt_s": float(rw), "csv": None}
    if bias.shape[0] != t_unix_s.size or not t_unix_s.size:
        return out  # a log without a bias truth (simulate_stationary)
    out.update(start=bias[0].tolist(), end=bias[-1].tolist(), mean=bias.mean(axis=0).tolist())
    if write_csv:
        buf = io.StringIO()
        np.savetxt(buf, np.column_stack([t_unix_s, bias]), delimiter=",", comments="",
                   fmt=["%.6f"] + ["%.9g"] * 3, header="time_unix_s,bx,by,bz")
        atomic_write(path, buf.getvalue().encode())
        out["csv"] = path.name
    return out


def write_project(sim: SimulatedLog, project: Project, sensors: bool = True) -> dict:
    """Write the simulated log as a real Sensor Logger export (Android: TotalAcceleration with
    gravity, Accelerometer without, Gravity, Gyroscope, Location, Metadata; Orientation, the
    phone's rotation vector, when ``compass_turn_deg`` is set) into
    ``PROJECT/sensors/`` and the truth beside the project (``PROJECT_truth/``): ``trajectory.csv``
    (100 Hz, the fused track's layout, :mod:`pipeline.outputs.trajectory`, with zero sigmas),
    ``truth.json`` (the summary, returned; ``imu_bias`` gives each sensor's residual bias: the
    constant, the random walk's intensity, and the true bias at the first and last sample and
    its mean) and, for a log with biases, ``accel_bias.csv`` and ``gyro_bias.csv`` (the true
    bias at every sample, in the device frame)."""
    o = sim.options
    t0 = o.start_unix_s
    lat0, lon0, h0 = o.origin
    g = sim.gnss
    lat, lon, h = pymap3d.enu2geodetic(g.enu_m[:, 0], g.enu_m[:, 1], g.enu_m[:, 2],
                                       lat0, lon0, h0)
    n = g.t_s.size
    gnss = GnssFixes(t_s=g.t_s + t0, lat_deg=np.asarray(lat), lon_deg=np.asarray(lon),
                     h_m=np.asarray(h),
                     horizontal_accuracy_m=g.sigma_m[:, 0] * HORIZONTAL_ACCURACY_PER_SIGMA,
                     vertical_accuracy_m=g.sigma_m[:, 2].copy(),
                     speed_m_s=np.full(n, np.nan), bearing_deg=np.full(n, np.nan),
                     source="simulated")
    # the phone's own gravity estimate: the true gravity direction in the device frame
    ti = np.clip(np.searchsorted(sim.truth_t_s, sim.accel.t_s), 0, sim.truth_t_s.size - 1)
    grav = np.einsum("nji,j->ni", sim.truth_world_from_device[ti], np.array([0.0, 0.0, G]))
    acc = Vector3Stream("accelerometer", sim.accel.t_s + t0, sim.accel.f_m_s2, "m/s^2",
                        "simulated")
    gyr = Vector3Stream("gyroscope", sim.gyro.t_s + t0, sim.gyro.w_rad_s, "rad/s", "simulated")
    gra = Vector3Stream("gravity", sim.accel.t_s + t0, grav, "m/s^2", "simulated")
    ori_t, ori_q = (None, None) if o.compass_turn_deg is None else rotation_vector(
        sim, np.random.default_rng(o.seed + ORIENTATION_SEED_OFFSET),
        turn_deg=o.compass_turn_deg, noise_deg=ORIENTATION_NOISE_DEG)
    log = SensorLog(format="sensorlogger", accelerometer=acc, gyroscope=gyr, magnetometer=None,
                    gravity=gra, gnss=gnss, orientation_t_s=ori_t, orientation_wxyz=ori_q,
                    metadata={"device name": f"fusemap simulated phone ({o.scenario})",
                              "platform": "android", "recording timezone": "UTC"},
                    rejected={}, time_is_utc=True, source="simulated")
    if sensors:
        write_sensor_logger(log, project.sensors_dir, platform="android")
    # truth at 100 Hz
    tdir = project.truth_dir()
    tdir.mkdir(parents=True, exist_ok=True)
    tt = sim.truth_t_s
    keep = np.unique(np.searchsorted(tt, np.arange(tt[0], tt[-1], 0.01)))
    vel = sim.truth_velocity_m_s[keep] if sim.truth_velocity_m_s.size else np.zeros((keep.size, 3))
    # the fusion's layout; the truth is exact: its sigmas are 0 and its heading is the true one
    atomic_write(tdir / "trajectory.csv", trajectory_csv_rows(
        tt[keep] + t0, sim.truth_enu_m[keep], {"lat_deg": lat0, "lon_deg": lon0, "h_m": h0},
        np.zeros((keep.size, 3)), sim.truth_world_from_device[keep], vel, np.zeros(keep.size)))
    summary = {
        "scenario": o.scenario, "seed": o.seed, "duration_s": o.resolved_duration(),
        "enu_origin": {"lat_deg": lat0, "lon_deg": lon0, "h_m": h0},
        "start_unix_s": t0, "gnss_sigma_m": g.sigma_m[0].tolist(),
        "gnss_outliers": int(sim.gnss_outlier.sum()),
        "gnss_outlier_times_unix_s": (g.t_s[sim.gnss_outlier] + t0).tolist(),
        "gap": o.gap, "systematic_table2": o.systematic, "jitter_s": o.jitter_s,
        "noise": {"accel_sigma_m_s2": TABLE1_ACCEL_SIGMA_M_S2,
                  "gyro_sigma_rad_s": TABLE1_GYRO_SIGMA_RAD_S},
        "rates_hz": {"gnss": o.gnss_hz, "accelerometer": o.accel_hz, "gyroscope": o.gyro_hz},
        "start_still_s": None if o.scenario == "stationary" else o.resolved_start_still(),
        "orientation_stream": None if o.compass_turn_deg is None else {
            "turn_deg": o.compass_turn_deg, "noise_deg": ORIENTATION_NOISE_DEG},
    }
    summary["imu_bias"] = {
        "frame": "device", "added_to": "the calibrated measurement (before any Table 2 errors)",
        "accelerometer": _write_bias_truth(tdir / "accel_bias.csv", sim.accel.t_s + t0,
                                           sim.truth_accel_bias_m_s2, o.accel_bias_m_s2,
                                           o.accel_bias_rw, "m/s^2", o.has_imu_bias()),
        "gyroscope": _write_bias_truth(tdir / "gyro_bias.csv", sim.gyro.t_s + t0,
                                       sim.truth_gyro_bias_rad_s, o.gyro_bias_rad_s,
                                       o.gyro_bias_rw, "rad/s", o.has_imu_bias())}
    atomic_write(tdir / "truth.json", (json.dumps(summary, indent=2) + "\n").encode())
    return summary


def write_calibration_project(project: Project, seed: int = 0) -> dict:
    """A static 8-pose recording with the paper's Table 2 errors, for ``fusemap calibrate``."""
    t0 = SimulationOptions().start_unix_s
    ta, fa, tw, fw, truth = simulate_static_poses(np.random.default_rng(seed), t0_s=t0)
    log = SensorLog(format="sensorlogger",
                    accelerometer=Vector3Stream("accelerometer", ta, fa, "m/s^2", "simulated"),
                    gyroscope=Vector3Stream("gyroscope", tw, fw, "rad/s", "simulated"),
                    magnetometer=None, gravity=None, gnss=None, orientation_t_s=None,
                    orientation_wxyz=None,
                    metadata={"device name": "fusemap simulated phone (calibration)",
                              "platform": "android", "recording timezone": "UTC"},
                    rejected={}, time_is_utc=True, source="simulated")
    write_sensor_logger(log, project.sensors_dir, platform="android")
    cal = truth["calibration"]
    summary = {"scenario": "calibration", "seed": seed, "poses": 8,
               "accel_scale": np.asarray(cal.accel_scale).tolist(),
               "accel_offset_m_s2": np.asarray(cal.accel_offset_m_s2).tolist(),
               "gyro_offset_rad_s": np.asarray(cal.gyro_offset_rad_s).tolist()}
    tdir = project.truth_dir()
    atomic_write(tdir / "truth.json", (json.dumps(summary, indent=2) + "\n").encode())
    return summary


#: the simulated photos' camera: 640x480, focal 500 px (35 mm equivalent 27 mm), clock offset
PHOTO_EVERY_S = 2.0
PHOTO_CLOCK_OFFSET_S = 0.42  # camera clock minus log clock
PHOTO_GEOTAG_SIGMA_M = (3.0, 3.0, 5.0)
PHOTO_TIMEZONE_H = 8.0  # Perth


def write_photos(sim: SimulatedLog, project: Project, every_s: float = PHOTO_EVERY_S,
                 clock_offset_s: float = PHOTO_CLOCK_OFFSET_S,
                 geotags_from_log: bool = False) -> dict:
    """Render the rear camera's photos along the true trajectory into ``PROJECT/images/`` as a
    phone writes them: JPEG with EXIF (noisy geotag with its accuracy, local time + SubSec +
    OffsetTime on the camera's clock, Orientation 1, focal length), and their truth (camera
    centres, world_from_camera, log-clock times) into the truth folder.

    ``geotags_from_log``: each geotag is the log's GNSS fix nearest the photo's time, with that
    fix's accuracy, as when the camera app reads the receiver the logger records (instead of
    a reading of its own, independent of the fixes)."""
    import cv2  # heavy (OpenCV): loaded only to encode the photos

    o = sim.options
    rng = np.random.default_rng(o.seed + 1000)
    sopt = SceneOptions(seed=o.seed)
    scene = build_scene(sim.truth_enu_m, sopt)
    # photos while walking (after the standing start), every every_s
    photos = render_photos(sim, scene, sopt, every_s=every_s, time_offset_s=6.0)
    project.images_dir.mkdir(parents=True, exist_ok=True)
    lat0, lon0, h0 = o.origin
    tz = dt.timezone(dt.timedelta(hours=PHOTO_TIMEZONE_H))
    diag = float(np.hypot(sopt.width, sopt.height))
    f35 = sopt.focal_px / diag * np.hypot(36.0, 24.0)
    truth = []
    for k, ph in enumerate(photos):
        name = f"IMG_{k + 1:04d}.jpg"
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(ph["image"], cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, 90])
        if not ok:  # pragma: no cover - cv2 encodes any uint8 image
            raise RuntimeError("JPEG encoding failed")
        noisy = ph["centre_enu_m"] + rng.normal(0, 1, 3) * np.asarray(PHOTO_GEOTAG_SIGMA_M)
        accuracy_m = PHOTO_GEOTAG_SIGMA_M[0] * HORIZONTAL_ACCURACY_PER_SIGMA
        if geotags_from_log:
            j = int(nearest_node(sim.gnss.t_s, np.array([float(ph["t_s"])]))[0])
            noisy = sim.gnss.enu_m[j]
            accuracy_m = float(sim.gnss.sigma_m[j, 0]) * HORIZONTAL_ACCURACY_PER_SIGMA
        lat, lon, h = pymap3d.enu2geodetic(*noisy, lat0, lon0, h0)
        t_log = o.start_unix_s + float(ph["t_s"])
        t_cam = t_log + clock_offset_s
        write_photo_exif(
            buf.tobytes(), project.images_dir / name, lat_deg=float(lat), lon_deg=float(lon),
            alt_m=float(h), gps_accuracy_m=accuracy_m,
            capture_time=dt.datetime.fromtimestamp(t_cam, tz), orientation=1,
            focal_length_mm=4.0, focal_length_35mm=float(round(f35)),
            make="fusemap", model="simulated phone", width=sopt.width, height=sopt.height)
        truth.append({"image": name, "time_unix_s": t_log, "camera_time_unix_s": t_cam,
                      "centre_enu_m": np.asarray(ph["centre_enu_m"]).tolist(),
                      "world_from_camera": np.asarray(ph["world_from_camera"]).tolist()})
    summary = {"photos": len(truth), "every_s": every_s, "time_offset_s": clock_offset_s,
               "camera_from_device": np.asarray(CAMERA_FROM_DEVICE).tolist(),
               "focal_px": sopt.focal_px, "geotag_sigma_m": list(PHOTO_GEOTAG_SIGMA_M),
               "geotags_from_log": geotags_from_log,
               "cameras": truth}
    atomic_write(project.truth_dir() / "cameras.json",
                 (json.dumps(summary, indent=1) + "\n").encode())
    return summary
