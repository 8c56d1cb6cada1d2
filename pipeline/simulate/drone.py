"""``fusemap simulate drone``: nadir photos of a survey flight, as a DJI drone writes them.

A multirotor flies a lawnmower pattern (parallel lines, alternate lines flown the other way) at
``altitude_m`` above flat, textured ground with a few box buildings, and takes a photo every
``photo_spacing_m`` with its gimbal camera pitched straight down.  The photos are rendered by
:mod:`pipeline.simulate.render` (same textures, same pinhole) and written as JPEGs with the EXIF
and XMP (:mod:`pipeline.simulate.dji_xmp`) of a DJI Phantom 3 (camera FC300S): Make/Model,
FocalLength 3.61 mm and FocalLengthIn35mmFilm 20, DateTimeOriginal (local time, no offset, as
DJI writes it), a GPS geotag with noise, and DJI's XMP packet (``drone-dji:`` attributes of one
``rdf:Description``: Gimbal/Flight Yaw/Pitch/Roll degrees, RelativeAltitude, AbsoluteAltitude).
The truth goes beside the project (``PROJECT_truth/cameras.json``, ``truth.json``).

DJI attitude convention (what :func:`world_from_camera_dji` implements)
----------------------------------------------------------------------
Angles are in degrees in the local North-East-Down frame of the gimbal, true north:

* ``GimbalYawDegree`` psi: azimuth, clockwise from true north, of the camera's forward
  direction (the optical axis when level; for a nadir camera the top of the image);
  -180..180;
* ``GimbalPitchDegree`` theta: elevation of the optical axis, 0 level, -90 straight down
  (nadir); nose up positive;
* ``GimbalRollDegree`` phi: about the forward axis, right side down positive.

They compose in the order of a 3-axis gimbal's motors, yaw then roll then pitch (intrinsic
Z-X-Y): ``ned_from_gimbal = Rz(psi) Rx(phi) Ry(theta)`` with the gimbal frame x forward, y right,
z down.  The roll axis is the yaw frame's horizontal forward axis, so a nadir camera's sideways
tilt is its roll and the angles have no gimbal lock at pitch -90 (they have it at roll +-90,
which no gimbal reaches).  Whenever roll or pitch is 0 this equals the aerospace Z-Y-X order
Rz Ry Rx, and near nadir it agrees to first order with OpenDroneMap's reading (Z-Y-X about a
nadir body, pitch + 90; tests/pipeline/test_drone.py).  DJI does not document the order; it
matters only when pitch and roll are both far from 0, and DJI gimbals hold the roll near 0
(real nadir photos read roll +0.00, pitch -89.90).  The camera (COLMAP axes: x right, y down,
z forward) sits in the gimbal frame as camera x = gimbal y, camera y = gimbal z, camera z =
gimbal x, and ENU = (N, E, D) -> (E, N, -D), so

    world_from_camera (ENU) = ENU_FROM_NED @ Rz(psi) Rx(phi) Ry(theta) @ GIMBAL_FROM_CAMERA.

Nadir (theta = -90) heading psi: camera z points down, camera -y (image top) points at azimuth
psi, camera x at psi + 90.  Two priors follow from a photo's gimbal angles:

* up: ``up_cam = world_from_camera.T @ (0, 0, 1) = (-sin phi, -cos phi cos theta,
  cos phi sin theta)`` (independent of yaw);
* heading: the camera-frame axis ``(0, sin theta, cos theta)`` (the gimbal's horizontal
  forward axis; camera -y at nadir, the optical axis when level, whatever the roll) has
  azimuth psi in the world.

Noise model (one sigma, all in :class:`DroneOptions`): the true camera is the nominal nadir
attitude off by ``gimbal_noise_deg`` (pitch -90 + |n|: a gimbal stops at -90; roll n) and
``gimbal_yaw_noise_deg`` (yaw about the line's direction).  The XMP reports the true angles
plus a reading error: a constant tilt ``attitude_bias_deg`` about a random horizontal axis (the
gimbal IMU's own levelling error) and ``attitude_error_deg`` per photo on pitch and roll; yaw
plus a constant ``yaw_bias_deg`` (compass) and ``yaw_error_deg`` per photo; a reported pitch
below -90 is written as -90 (DJI's range).  The geotag is the true centre plus white noise
``gps_sigma_m`` (E, N, U); GPSAltitude and AbsoluteAltitude are the noisy ellipsoidal height
(the walk simulator writes the same); RelativeAltitude is the true height above the take-off
point plus ``baro_sigma_m``.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pymap3d
from numpy.typing import ArrayLike, NDArray

from fusion_core.rotation import exp_so3
from pipeline.io.control_points import write_odm
from pipeline.outputs.geojson import read_cameras_geojson
from pipeline.outputs.ply import read_ply
from pipeline.photos.write import write_photo_exif
from pipeline.project import Project, atomic_write
from pipeline.simulate.control import mark_points
from pipeline.simulate.dji_xmp import DJI_MAKE, DJI_MODEL, dji_xmp_packet, insert_xmp
from pipeline.simulate.render import Plane, Scene, SceneOptions, render_radial

#: the DJI Phantom 3 Advanced / Professional camera (FC300S): 1/2.3" sensor, 3.61 mm lens
DJI_FOCAL_MM = 3.61
DJI_FOCAL_35MM = 20.0
DJI_SENSOR_WIDTH_MM = 6.17  # long side; 4000 px photos: focal 3.61 / 6.17 * 4000 = 2340 px

#: rows: ENU axes in NED coordinates (and back: the matrix is its own inverse)
ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: columns: the camera's axes (x right, y down, z forward) in the gimbal frame (x forward,
#: y right, z down)
GIMBAL_FROM_CAMERA = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def _rx(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _ry(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rz(a: float) -> NDArray[np.float64]:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def world_from_camera_dji(yaw_deg: float, pitch_deg: float, roll_deg: float
                          ) -> NDArray[np.float64]:
    """ENU world_from_camera (COLMAP camera axes as columns) of DJI gimbal angles, degrees
    (the module docstring gives the convention)."""
    y, p, r = (math.radians(float(v)) for v in (yaw_deg, pitch_deg, roll_deg))
    return ENU_FROM_NED @ _rz(y) @ _rx(r) @ _ry(p) @ GIMBAL_FROM_CAMERA


def dji_angles(world_from_camera: ArrayLike) -> tuple[float, float, float]:
    """(yaw, pitch, roll) in degrees of an ENU world_from_camera: the inverse of
    :func:`world_from_camera_dji` (yaw in (-180, 180], pitch in (-180, 180], roll in
    [-90, 90])."""
    G = ENU_FROM_NED @ np.asarray(world_from_camera, dtype=float) @ GIMBAL_FROM_CAMERA.T
    # G = Rz(y) Rx(r) Ry(p): row 3 = (-cos r sin p, sin r, cos r cos p), column 2 =
    # (-sin y cos r, cos y cos r, sin r)
    roll = math.asin(float(np.clip(G[2, 1], -1.0, 1.0)))
    pitch = math.atan2(-G[2, 0], G[2, 2])
    yaw = math.atan2(-G[0, 1], G[1, 1])
    return math.degrees(yaw), math.degrees(pitch), math.degrees(roll)


def dji_up_camera(pitch_deg: float, roll_deg: float) -> NDArray[np.float64]:
    """World up (ENU +z) in the camera frame of a photo with these gimbal pitch and roll."""
    p, r = math.radians(pitch_deg), math.radians(roll_deg)
    return np.array([-math.sin(r), -math.cos(r) * math.cos(p), math.cos(r) * math.sin(p)])


def dji_heading_axis_camera(pitch_deg: float) -> NDArray[np.float64]:
    """The camera-frame axis whose world azimuth is the gimbal yaw: the gimbal's horizontal
    forward axis, (0, sin pitch, cos pitch) (camera -y at nadir, the optical axis when level)."""
    p = math.radians(pitch_deg)
    return np.array([0.0, math.sin(p), math.cos(p)])


# ------------------------------------------------------------------------------- options
@dataclass
class DroneOptions:
    """The simulated survey flight (``fusemap simulate drone``)."""

    seed: int = 0
    width: int = 640  # photo size, px (4:3 like the FC300S's 4000 x 3000)
    height: int = 480
    altitude_m: float = 40.0  # above the take-off point (the ground)
    lines: int = 4  # flight lines
    photos_per_line: int = 5
    line_spacing_m: float = 20.0  # across track (the image's long side is across track)
    photo_spacing_m: float = 12.0  # along track
    line_azimuth_deg: float = 30.0  # the first line's direction, clockwise from north
    speed_m_s: float = 5.0
    turn_s: float = 10.0  # between lines
    buildings: int = 5  # box buildings within the surveyed area
    building_size_m: tuple[float, float] = (8.0, 16.0)  # footprint side range
    building_height_m: tuple[float, float] = (5.0, 14.0)
    gimbal_noise_deg: float = 1.0  # true camera tilt off nadir, per axis
    gimbal_yaw_noise_deg: float = 2.0  # true gimbal yaw about the line direction
    attitude_bias_deg: float = 0.2  # XMP tilt error common to the flight
    attitude_error_deg: float = 0.3  # XMP pitch / roll error per photo
    yaw_bias_deg: float = 4.0  # XMP yaw error common to the flight (compass)
    yaw_error_deg: float = 2.0  # XMP yaw error per photo
    gps_sigma_m: tuple[float, float, float] = (1.5, 1.5, 2.5)  # geotag noise (E, N, U)
    baro_sigma_m: float = 0.2  # RelativeAltitude noise
    origin: tuple[float, float, float] = (-32.00622, 115.89440, 20.0)  # take-off lat, lon, h
    start_unix_s: float = 1780000000.0  # take-off, UTC
    timezone_h: float = 8.0  # the camera clock's zone (local time, no offset written)
    noise_sigma_dn: float = 1.5  # sensor noise, 8-bit DN
    radial_k1: float = 0.0  # lens distortion (COLMAP SIMPLE_RADIAL k); 0: a pinhole
    fog_m: float = 3000.0  # clear air: 40 m keeps 99 % of the contrast
    control_points: int = 0  # ground control points written to PROJECT/gcp_list.txt
    control_survey_sigma_m: float = 0.02  # their surveyed positions' noise, per axis
    control_mark_px: float = 1.0  # their marks' noise in the photos

    @property
    def focal_px(self) -> float:
        """The true focal length in pixels: 3.61 mm on a 6.17 mm wide sensor."""
        return DJI_FOCAL_MM / DJI_SENSOR_WIDTH_MM * self.width


@dataclass
class Building:
    """A box: footprint centre (E, N), half sizes along its axes, azimuth of its a-axis
    (clockwise from north, degrees), height, all metres on ground level 0."""

    centre_en_m: tuple[float, float]
    half_size_m: tuple[float, float]
    azimuth_deg: float
    height_m: float
    planes: list[Plane] = field(default_factory=list, repr=False)

    def contains(self, en: NDArray[np.float64], margin_m: float = 0.0) -> NDArray[np.bool_]:
        """Which points (n, 2) lie within the footprint grown by margin_m."""
        a = math.radians(self.azimuth_deg)
        ax = np.array([math.sin(a), math.cos(a)])
        bx = np.array([math.cos(a), -math.sin(a)])
        d = np.asarray(en, dtype=float) - np.asarray(self.centre_en_m)
        return ((np.abs(d @ ax) <= self.half_size_m[0] + margin_m)
                & (np.abs(d @ bx) <= self.half_size_m[1] + margin_m))


# ----------------------------------------------------------------------------- the flight
def flight_plan(opts: DroneOptions) -> tuple[NDArray[np.float64], NDArray[np.float64],
                                             NDArray[np.float64]]:
    """The photo centres (n, 3) ENU m, the lines' directions (n,) degrees (azimuth of
    travel), and the photo times (n,) s after take-off, of the lawnmower pattern centred on
    the take-off point."""
    a = math.radians(opts.line_azimuth_deg)
    along = np.array([math.sin(a), math.cos(a)])
    across = np.array([math.cos(a), -math.sin(a)])  # 90 degrees clockwise
    length = opts.photo_spacing_m * (opts.photos_per_line - 1)
    width = opts.line_spacing_m * (opts.lines - 1)
    centres, yaws, times = [], [], []
    t = 30.0  # take-off and climb
    for k in range(opts.lines):
        forward = k % 2 == 0
        s = np.arange(opts.photos_per_line) * opts.photo_spacing_m - length / 2.0
        if not forward:
            s = s[::-1]
        off = k * opts.line_spacing_m - width / 2.0
        for j, sj in enumerate(s):
            en = sj * along + off * across
            centres.append([en[0], en[1], opts.altitude_m])
            yaws.append(opts.line_azimuth_deg if forward else opts.line_azimuth_deg + 180.0)
            times.append(t + j * opts.photo_spacing_m / opts.speed_m_s)
        t = times[-1] + opts.turn_s
    yaw = (np.asarray(yaws) + 180.0) % 360.0 - 180.0
    return np.asarray(centres), yaw, np.asarray(times)


def build_drone_scene(centres_enu_m: NDArray[np.float64], opts: DroneOptions,
                      rng: np.random.Generator) -> tuple[Scene, list[Building]]:
    """Flat textured ground (ENU up 0) around the flight and ``opts.buildings`` boxes (four
    walls and a flat roof) inside the photographed area, at least 6 m apart."""
    lo = centres_enu_m[:, :2].min(axis=0) - 150.0
    hi = centres_enu_m[:, :2].max(axis=0) + 150.0
    ground = Plane(np.array([lo[0], lo[1], 0.0]), np.array([1.0, 0.0, 0.0]),
                   np.array([0.0, 1.0, 0.0]), float(hi[0] - lo[0]), float(hi[1] - lo[1]),
                   seed=int(rng.integers(2**32)),
                   tint_rgb=np.array([0.55, 0.60, 0.45], dtype=np.float32), kind="ground")
    planes = [ground]
    buildings: list[Building] = []
    area_lo = centres_enu_m[:, :2].min(axis=0) - 5.0
    area_hi = centres_enu_m[:, :2].max(axis=0) + 5.0
    for _ in range(200 * max(opts.buildings, 1)):
        if len(buildings) >= opts.buildings:
            break
        half = tuple(float(v) for v in rng.uniform(*opts.building_size_m, 2) / 2.0)
        centre = rng.uniform(area_lo, area_hi)
        b = Building((float(centre[0]), float(centre[1])), (half[0], half[1]),
                     float(rng.uniform(0.0, 180.0)),
                     float(rng.uniform(*opts.building_height_m)))
        reach = math.hypot(*b.half_size_m)
        if any(math.dist(b.centre_en_m, o.centre_en_m) < reach + math.hypot(*o.half_size_m) + 6.0
               for o in buildings):
            continue
        buildings.append(b)
    for b in buildings:
        a = math.radians(b.azimuth_deg)
        ax = np.array([math.sin(a), math.cos(a), 0.0])
        bx = np.array([math.cos(a), -math.sin(a), 0.0])
        up = np.array([0.0, 0.0, 1.0])
        c = np.array([*b.centre_en_m, 0.0])
        ha, hb = b.half_size_m
        corner = c - ha * ax - hb * bx  # walls go round the footprint from this corner
        wall_tint = np.clip(rng.uniform(0.6, 0.95, 3), 0.3, 1.0).astype(np.float32)
        edges = [(corner, ax, 2 * ha), (corner + 2 * ha * ax, bx, 2 * hb),
                 (corner + 2 * ha * ax + 2 * hb * bx, -ax, 2 * ha),
                 (corner + 2 * hb * bx, -bx, 2 * hb)]
        for origin, axis, length in edges:
            b.planes.append(Plane(origin, axis, up, float(length), b.height_m,
                                  seed=int(rng.integers(2**32)), tint_rgb=wall_tint,
                                  kind="facade"))
        roof_tint = np.array([rng.uniform(0.5, 0.8), rng.uniform(0.3, 0.5),
                              rng.uniform(0.25, 0.45)], dtype=np.float32)
        b.planes.append(Plane(corner + b.height_m * up, ax, bx, 2 * ha, 2 * hb,
                              seed=int(rng.integers(2**32)), tint_rgb=roof_tint, kind="roof"))
        planes += b.planes
    return Scene(planes=planes, seed=opts.seed), buildings


def _random_tilt(rng: np.random.Generator, sigma_deg: float) -> NDArray[np.float64]:
    """A small rotation vector about a horizontal (ENU) axis, per-axis sigma_deg."""
    return np.array([*np.radians(rng.normal(0.0, sigma_deg, 2)), 0.0])


def attitudes(opts: DroneOptions, line_yaw_deg: NDArray[np.float64],
              rng: np.random.Generator) -> tuple[list[tuple[float, float, float]],
                                                 list[tuple[float, float, float]]]:
    """The true gimbal angles (yaw, pitch, roll) of each photo and those its XMP reports
    (the noise model of the module docstring)."""
    n = len(line_yaw_deg)
    true: list[tuple[float, float, float]] = []
    for k in range(n):
        yaw = float(line_yaw_deg[k] + rng.normal(0.0, opts.gimbal_yaw_noise_deg))
        pitch = -90.0 + abs(float(rng.normal(0.0, opts.gimbal_noise_deg)))
        roll = float(rng.normal(0.0, opts.gimbal_noise_deg))
        true.append((_wrap180(yaw), pitch, roll))
    bias_tilt = exp_so3(_random_tilt(rng, opts.attitude_bias_deg / math.sqrt(2.0)))
    yaw_bias = float(rng.choice([-1.0, 1.0])) * opts.yaw_bias_deg
    reported: list[tuple[float, float, float]] = []
    for yaw, pitch, roll in true:
        # the gimbal's levelling error: a world-frame tilt of the whole attitude
        R = bias_tilt @ world_from_camera_dji(yaw, pitch, roll)
        y2, p2, r2 = dji_angles(R)
        y2 += yaw_bias + float(rng.normal(0.0, opts.yaw_error_deg))
        p2 += float(rng.normal(0.0, opts.attitude_error_deg))
        r2 += float(rng.normal(0.0, opts.attitude_error_deg))
        reported.append((_wrap180(y2), max(p2, -90.0), r2))
    return true, reported


def _wrap180(deg: float) -> float:
    return (deg + 180.0) % 360.0 - 180.0


# ------------------------------------------------------------------------------ the project
def utm_epsg(lat_deg: float, lon_deg: float) -> str:
    """The WGS84 UTM zone's EPSG code of a place (the CRS a surveyor's control points of it
    would be in)."""
    zone = int((lon_deg + 180.0) // 6.0) % 60 + 1
    return f"EPSG:{(32600 if lat_deg >= 0 else 32700) + zone}"


def _write_control_points(project: Project, opts: DroneOptions, centres: NDArray[np.float64],
                          cameras: list[dict[str, Any]], scene: Any) -> list[dict[str, Any]]:
    """``opts.control_points`` ground control points on open ground (seen by three photos or
    more), marked in the photos, as PROJECT/gcp_list.txt in the take-off point's UTM zone;
    returns their truth (id, true ENU)."""
    rng = np.random.default_rng([opts.seed, 78])
    lo, hi = centres[:, :2].min(0), centres[:, :2].max(0)
    ge, gn = np.meshgrid(np.linspace(lo[0], hi[0], 9), np.linspace(lo[1], hi[1], 9))
    cand = np.column_stack([ge.ravel(), gn.ravel(), np.zeros(ge.size)])
    cand = cand[rng.permutation(len(cand))]  # spread over the area, not along one edge
    sopt = SceneOptions(width=opts.width, height=opts.height, focal_px=opts.focal_px)
    pts = mark_points(cand, [c["image"] for c in cameras],
                      np.array([c["world_from_camera"] for c in cameras]), centres,
                      sopt.intrinsics(), (opts.width, opts.height), scene.planes, opts.origin,
                      count=opts.control_points, mark_px=opts.control_mark_px, rng=rng,
                      min_photos=3, survey_sigma_m=opts.control_survey_sigma_m,
                      radial_k1=opts.radial_k1)
    write_odm(project.root / "gcp_list.txt", pts, utm_epsg(opts.origin[0], opts.origin[1]))
    truth = {f"gcp{k}": cand[k] for k in range(len(cand))}
    return [{"id": p.id, "enu_true_m": truth[p.id].tolist(), "marks": len(p.marks)}
            for p in pts]


def write_drone_project(project: Project, opts: DroneOptions | None = None) -> dict[str, Any]:
    """Render the flight's photos into ``PROJECT/images/`` (DJI JPEGs: EXIF + XMP) and write
    the truth to ``PROJECT_truth/``: ``cameras.json`` (per photo ``centre_enu_m``,
    ``world_from_camera``, the true and the reported gimbal angles; ``focal_px``; the ground
    plane and the buildings) and ``truth.json`` (the scenario summary).  Returns the
    cameras.json content."""
    import cv2  # heavy (OpenCV): loaded only to encode the photos

    opts = opts or DroneOptions()
    rng = np.random.default_rng([opts.seed, 77])
    centres, line_yaw, times = flight_plan(opts)
    scene, buildings = build_drone_scene(centres, opts, rng)
    true_att, xmp_att = attitudes(opts, line_yaw, rng)
    sopt = SceneOptions(seed=opts.seed, width=opts.width, height=opts.height,
                        focal_px=opts.focal_px, fog_m=opts.fog_m,
                        noise_sigma_dn=opts.noise_sigma_dn)
    lat0, lon0, h0 = opts.origin
    tz = dt.timezone(dt.timedelta(hours=opts.timezone_h))
    sig_gps = np.asarray(opts.gps_sigma_m, dtype=float)
    project.images_dir.mkdir(parents=True, exist_ok=True)
    tdir = project.truth_dir()
    tdir.mkdir(parents=True, exist_ok=True)
    cameras = []
    with tempfile.TemporaryDirectory(prefix="fusemap-drone-") as tmp:
        for k, (c, t, att, rep) in enumerate(zip(centres, times, true_att, xmp_att,
                                                 strict=True)):
            name = f"DJI_{k + 1:04d}.JPG"
            R = world_from_camera_dji(*att)
            image = render_radial(scene, R, c, sopt, opts.radial_k1,
                                  rng=np.random.default_rng((opts.seed, 77, k)))
            ok, buf = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR),
                                   [cv2.IMWRITE_JPEG_QUALITY, 92])
            if not ok:  # pragma: no cover - cv2 encodes any uint8 image
                raise RuntimeError("JPEG encoding failed")
            noisy = c + rng.normal(0.0, 1.0, 3) * sig_gps
            lat, lon, h = (float(v) for v in pymap3d.enu2geodetic(*noisy, lat0, lon0, h0))
            t_unix = opts.start_unix_s + float(t)
            local = dt.datetime.fromtimestamp(t_unix, tz)
            scratch = Path(tmp) / name
            write_photo_exif(buf.tobytes(), scratch, lat_deg=lat, lon_deg=lon, alt_m=h,
                             capture_time=local.replace(tzinfo=None), gps_time=False,
                             orientation=1, focal_length_mm=DJI_FOCAL_MM,
                             focal_length_35mm=DJI_FOCAL_35MM, make=DJI_MAKE, model=DJI_MODEL,
                             width=opts.width, height=opts.height)
            relative = float(c[2] + rng.normal(0.0, opts.baro_sigma_m))
            # the aircraft: nose down a few degrees flying forward, the gimbal follows its yaw
            flight = (_wrap180(rep[0] + float(rng.normal(0.0, 1.0))),
                      float(rng.normal(-4.0, 0.7)), float(rng.normal(0.0, 1.0)))
            packet = dji_xmp_packet(gimbal_deg=rep, flight_deg=flight,
                                    relative_altitude_m=relative, absolute_altitude_m=h,
                                    date=local.date())
            atomic_write(project.images_dir / name, insert_xmp(scratch.read_bytes(), packet))
            cameras.append({
                "image": name, "time_unix_s": t_unix, "camera_time_unix_s": t_unix,
                "centre_enu_m": np.asarray(c).tolist(),
                "world_from_camera": R.tolist(),
                "gimbal_true_deg": dict(zip(("yaw", "pitch", "roll"), att, strict=True)),
                "gimbal_xmp_deg": dict(zip(("yaw", "pitch", "roll"), rep, strict=True)),
                "flight_xmp_deg": dict(zip(("yaw", "pitch", "roll"), flight, strict=True)),
                "relative_altitude_m": relative,
                "geotag_enu_m": np.asarray(noisy).tolist()})
    control = _write_control_points(project, opts, centres, cameras, scene) \
        if opts.control_points > 0 else []
    summary = {
        "scenario": "drone", "photos": len(cameras), "focal_px": opts.focal_px,
        "focal_mm": DJI_FOCAL_MM, "sensor_width_mm": DJI_SENSOR_WIDTH_MM,
        "focal_35mm": DJI_FOCAL_35MM, "width": opts.width, "height": opts.height,
        "radial_k1": opts.radial_k1, "camera_from_device": None, "time_offset_s": 0.0,
        "geotag_sigma_m": list(opts.gps_sigma_m),
        "ground_plane": {"normal_enu": [0.0, 0.0, 1.0], "u_m": 0.0},
        "buildings": [{"centre_en_m": list(b.centre_en_m), "half_size_m": list(b.half_size_m),
                       "azimuth_deg": b.azimuth_deg, "height_m": b.height_m}
                      for b in buildings],
        "conventions": {
            "world": "ENU metres about enu_origin (the take-off point, on the ground)",
            "world_from_camera": "columns: camera x right, y down, z forward in ENU",
            "gimbal": "DJI degrees: yaw clockwise from true north of the camera's forward "
                      "direction, pitch -90 nadir, roll about the forward axis; "
                      "ENU_FROM_NED Rz(yaw) Rx(roll) Ry(pitch) GIMBAL_FROM_CAMERA "
                      "(pipeline/simulate/drone.py)"},
        "cameras": cameras,
        "control_points": control,
    }
    atomic_write(tdir / "cameras.json", (json.dumps(summary, indent=1) + "\n").encode())
    info = {"scenario": "drone", "seed": opts.seed,
            "enu_origin": {"lat_deg": lat0, "lon_deg": lon0, "h_m": h0},
            "start_unix_s": opts.start_unix_s, "options": asdict(opts)}
    atomic_write(tdir / "truth.json", (json.dumps(info, indent=2) + "\n").encode())
    return summary


# ------------------------------------------------------------------------------- scoring
#: ground points for the height check: further than this from every building's footprint, m
GROUND_MARGIN_M = 3.0


def score_run(out_dir: Path, truth_dir: Path) -> dict[str, Any]:
    """How a ``fusemap run`` of a ``simulate drone`` project matches the truth.

    Reads ``OUT/cameras.geojson``, ``OUT/cloud.ply`` and ``OUT/sparse/`` and the truth's
    ``cameras.json``; every estimate is taken to the simulator's ENU frame through geodetic
    coordinates.  Returns (errors signed estimate - truth where a sign means something):

    * ``flying_height_error_m``: the cameras' median height above the cloud's ground (points
      at least GROUND_MARGIN_M from every building, inside the photographed area) minus the
      true flying height: what the focal length / scale confound moves;
    * ``ground_height_error_m``: the cloud's median ground height minus the truth (0): the
      former plus whatever the geotags' vertical noise leaves in the whole model's height;
      ``geotag_mean_vertical_error_m`` is that noise's mean over the registered photos;
    * ``camera_height_error_m``: the median of the cameras' vertical errors;
    * ``up_error_deg``: the angle between the model's up and the true up (the rotation error
      common to the cameras, their chordal mean); ``heading_error_deg`` its yaw part;
    * ``camera_rmse_m``, ``scale_error_pct`` (spread of the centres about their mean);
    * ``focal_px``, ``focal_error_pct``: the SfM model's focal length against the truth.
    """
    truth = json.loads((Path(truth_dir) / "cameras.json").read_text())
    info = json.loads((Path(truth_dir) / "truth.json").read_text())
    o = info["enu_origin"]
    o3 = (o["lat_deg"], o["lon_deg"], o["h_m"])
    cams = read_cameras_geojson(Path(out_dir) / "cameras.geojson")
    by = {c["image"]: c for c in truth["cameras"]}
    names = [n for n in cams["names"] if n in by]
    idx = [cams["names"].index(n) for n in names]
    est = np.column_stack(pymap3d.geodetic2enu(cams["lat_deg"][idx], cams["lon_deg"][idx],
                                               cams["h_m"][idx], *o3))
    ref = np.array([by[n]["centre_enu_m"] for n in names])
    W_est = cams["world_from_camera"][idx]
    W_true = np.array([by[n]["world_from_camera"] for n in names])
    # the rotation error common to all cameras (true world from estimated world): chordal mean
    M = np.einsum("nij,nkj->ik", W_true, W_est)
    U, _, Vt = np.linalg.svd(M)
    R_err = U @ np.diag([1.0, 1.0, float(np.linalg.det(U @ Vt))]) @ Vt
    up_err = float(np.degrees(np.arccos(np.clip(R_err[2, 2], -1.0, 1.0))))
    heading_err = float(np.degrees(np.arctan2(R_err[1, 0] - R_err[0, 1],
                                              R_err[0, 0] + R_err[1, 1])))
    xyz, _, origin = read_ply(Path(out_dir) / "cloud.ply")
    if origin is None:
        raise ValueError("cloud.ply has no enu_origin comment")
    lat, lon, h = pymap3d.enu2geodetic(xyz[:, 0], xyz[:, 1], xyz[:, 2], origin["lat_deg"],
                                       origin["lon_deg"], origin["h_m"])
    pts = np.column_stack(pymap3d.geodetic2enu(lat, lon, h, *o3))
    buildings = [Building(tuple(b["centre_en_m"]), tuple(b["half_size_m"]), b["azimuth_deg"],
                          b["height_m"]) for b in truth["buildings"]]
    off_building = np.ones(len(pts), dtype=bool)
    for b in buildings:
        off_building &= ~b.contains(pts[:, :2], GROUND_MARGIN_M)
    lo, hi = ref[:, :2].min(axis=0) - 10.0, ref[:, :2].max(axis=0) + 10.0
    inside = np.all((pts[:, :2] >= lo) & (pts[:, :2] <= hi), axis=1)
    ground = pts[off_building & inside, 2]
    ground_u = float(np.median(ground)) if ground.size else float("nan")
    true_ground = float(truth["ground_plane"]["u_m"])
    geo = np.array([by[n]["geotag_enu_m"] for n in names])
    spread_est = float(np.sqrt(np.mean(np.sum((est - est.mean(0)) ** 2, axis=1))))
    spread_ref = float(np.sqrt(np.mean(np.sum((ref - ref.mean(0)) ** 2, axis=1))))
    focal = _model_focal_px(Path(out_dir) / "sparse")
    return {
        "registered": len(names), "photos": int(truth["photos"]), "points": int(len(pts)),
        "ground_points": int(ground.size),
        "flying_height_error_m": float(np.median(est[:, 2]) - ground_u
                                       - (np.median(ref[:, 2]) - true_ground)),
        "ground_height_error_m": ground_u - true_ground,
        "camera_height_error_m": float(np.median(est[:, 2] - ref[:, 2])),
        "geotag_mean_vertical_error_m": float(np.mean(geo[:, 2] - ref[:, 2])),
        "up_error_deg": up_err,
        "heading_error_deg": heading_err,
        "camera_rmse_m": float(np.sqrt(np.mean(np.sum((est - ref) ** 2, axis=1)))),
        "scale_error_pct": 100.0 * (spread_est / spread_ref - 1.0),
        "focal_px": focal, "focal_true_px": float(truth["focal_px"]),
        "focal_error_pct": 100.0 * (focal / float(truth["focal_px"]) - 1.0)
        if focal is not None else None,
    }


def _model_focal_px(sparse: Path) -> float | None:
    """The (first) camera's focal length in the COLMAP model, px (the mean of fx, fy)."""
    import pycolmap  # heavy: loaded only to read the model

    if not sparse.is_dir():
        return None
    rec = pycolmap.Reconstruction(str(sparse))
    for cam in rec.cameras.values():
        return float(np.mean([cam.params[i] for i in cam.focal_length_idxs()]))
    return None
