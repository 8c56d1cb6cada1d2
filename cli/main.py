"""``fusemap`` command line: the parser and the dispatch.  The commands are in
:mod:`cli.commands` (each calls one pipeline function), their summaries in :mod:`cli.summary`,
the logging and progress bars in :mod:`cli.logs`."""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
from pathlib import Path

EXIT_OK, EXIT_USAGE, EXIT_BAD_INPUT, EXIT_FAILED = 0, 1, 2, 3
STRICT_HELP = ("exit 3 when the fused track disagrees with the GNSS fixes beyond their "
               "accuracy (diverged, too many fixes rejected); the outputs are still written")

DESCRIPTION = """\
fusemap: phone photos + phone sensor logs -> georeferenced, levelled 3D point clouds,
fused by non-parametric belief propagation (Hollick et al. 2016).

A project folder:
  PROJECT/images/           photos (JPEG/HEIC/PNG/TIFF)
  PROJECT/sensors/          phone logs (Sensor Logger, phyphox, GnssLogger, GPX, NMEA)
  PROJECT/calibration.toml  optional sensor calibration
  PROJECT/fusemap.toml      optional options ([run], [sfm], [fuse] sections)
  PROJECT/out/              outputs (or --out), with the stage cache in out/.cache/

Examples:
  fusemap run sample_projects/walk --out out/demo
  fusemap --log-json run sample_projects/lund --threads 1 --force
  fusemap demo --out out/demo-stationary
  fusemap simulate walk --out projects/walk --seed 1
  fusemap fuse projects/walk
  fusemap mesh out/demo
  fusemap calibrate projects/calib/sensors --out projects/walk/calibration.toml
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fusemap", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quiet", action="store_true", help="print only errors")
    p.add_argument("--verbose", action="store_true", help="print debug messages")
    p.add_argument("--log-json", action="store_true",
                   help="log as JSON lines on stderr (progress included) and print the summary "
                        "as one JSON line")
    sub = p.add_subparsers(dest="command", required=True)
    d = sub.add_parser(
        "demo", help="fuse a simulated stationary phone (the paper's Section 4.3 case)",
        description="Simulate a phone lying still (GNSS 1 Hz, accelerometer 100 Hz, gyro 200 Hz, "
                    "Table 1 noise), fuse it with a rigid body per sample, and write "
                    "trajectory.csv, scatter.png and report.json.\n\nExample:\n"
                    "  fusemap demo --out out/demo --duration 60",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    d.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder")
    d.add_argument("--duration", type=float, default=60.0, help="log length, s (default 60)")
    d.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    d.add_argument("--threads", type=int, default=2, help="engine threads (default 2)")
    sm = sub.add_parser(
        "simulate", help="write a simulated project (a real Sensor Logger export + its truth)",
        description="Simulate a phone log and write PROJECT/sensors/ as a Sensor Logger export "
                    "(Android files and headers) with the ground truth beside the project in "
                    "PROJECT_truth/.\n\nScenarios: stationary (paper Section 4.3, Table 1 noise),"
                    " walk (1.4 m/s with gait, GNSS sigma 3 m), drive (10-15 m/s), ellipse "
                    "(a 60 m x 35 m loop at a constant 1.5 m/s with gait, moving from the first "
                    "sample), cruise (a car at a constant 12 m/s from the first sample, gentle "
                    "turns, no vibration), calibration (8 static poses for fusemap calibrate), "
                    "drone (20 nadir photos of a DJI FC300S flying a lawnmower pattern 40 m "
                    "over textured ground and box buildings: EXIF geotags with 1.5 m / 2.5 m "
                    "noise and DJI XMP gimbal attitude; images/ only, no log; --gnss-sigma "
                    "sets the geotag noise; --control-points N also writes gcp_list.txt)."
                    "\n\nExamples:\n"
                    "  fusemap simulate walk --out projects/walk --seed 3 --outliers 0.1\n"
                    "  fusemap simulate ellipse --out projects/ellipse --bias-drift "
                    "--accel-hz 59 --gyro-hz 59\n"
                    "  fusemap simulate drive --out projects/car --start-still 0 "
                    "--compass-turn 25",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    sm.add_argument("scenario", choices=["stationary", "walk", "drive", "ellipse", "cruise",
                                         "calibration", "drone"])
    sm.add_argument("--out", type=Path, required=True, help="project folder to create")
    sm.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    sm.add_argument("--duration", type=float, default=None, help="log length, s")
    sm.add_argument("--outliers", type=float, default=0.0,
                    help="fraction of GNSS fixes moved 30-50 m (default 0)")
    sm.add_argument("--outlier-size", type=float, nargs=2, default=(30.0, 50.0),
                    metavar=("MIN_M", "MAX_M"), help="outlier displacement range, m")
    sm.add_argument("--gap", type=float, nargs=2, default=None, metavar=("START_S", "LENGTH_S"),
                    help="a GNSS dropout")
    sm.add_argument("--systematic", action="store_true",
                    help="distort the IMU by the paper's Table 2 scale and offsets")
    sm.add_argument("--jitter", type=float, default=0.0, help="timestamp jitter sigma, s")
    sm.add_argument("--gnss-sigma", type=float, nargs=3, default=None, metavar=("E", "N", "U"),
                    help="GNSS one-sigma per axis, m")
    sm.add_argument("--control-points", type=int, default=0, metavar="N",
                    help="drone: also write N ground control points (2 cm survey, marks to "
                         "1 px) as PROJECT/gcp_list.txt (default 0)")
    sm.add_argument("--radial-k1", type=float, default=0.0, metavar="K",
                    help="drone: the lens's radial distortion (COLMAP SIMPLE_RADIAL k, e.g. "
                         "-0.05 barrel; default 0, a pinhole)")
    sm.add_argument("--photos", action="store_true",
                    help="also render rear-camera photos (640x480, one every 2 s) into images/")
    sm.add_argument("--no-log", action="store_true",
                    help="with --photos: leave sensors/ out (a photos-only project)")
    sm.add_argument("--geotags-from-log", action="store_true",
                    help="with --photos: each photo's geotag is the log's GNSS fix nearest its "
                         "time (a camera app reading the logger's receiver)")
    sm.add_argument("--turn", type=float, default=None,
                    help="walk: turn angle, degrees (default 90; 20 with --photos)")
    sm.add_argument("--start-still", type=float, default=None, metavar="S",
                    help="standing still at the start, s; 0: moving from the first sample "
                         "(default 5 walk and drive, 0 ellipse and cruise)")
    sm.add_argument("--accel-hz", type=float, default=100.0,
                    help="accelerometer rate, Hz (default 100)")
    sm.add_argument("--gyro-hz", type=float, default=200.0, help="gyroscope rate, Hz (default 200)")
    sm.add_argument("--accel-bias", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                    help="residual accelerometer bias, device frame, m/s^2")
    sm.add_argument("--gyro-bias", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                    help="residual gyroscope bias, device frame, rad/s")
    sm.add_argument("--bias-drift", action="store_true",
                    help="add a phone's bias drift: random walks of 0.002 m/s^2 "
                         "(accelerometer) and 2e-5 rad/s (gyroscope) per sqrt(s)")
    sm.add_argument("--compass-turn", type=float, default=None, metavar="DEG",
                    help="also write the phone's rotation vector (Orientation.csv, 3 deg "
                         "noise), its heading turned DEG from magnetic north as a car's body "
                         "or a magnetic mount turns it (0: a good compass)")
    fu = sub.add_parser(
        "fuse", help="fuse a project's sensor log into a georeferenced trajectory",
        description="Read every log in PROJECT/sensors/ (Sensor Logger, phyphox, GnssLogger, "
                    "GPX, NMEA), apply PROJECT/calibration.toml, fuse accelerometer + gyroscope + "
                    "GNSS by NBP and write trajectory.csv, trajectory.geojson and report.json to "
                    "PROJECT/out/ (or --out).\n\nExample:\n  fusemap fuse projects/walk\n"
                    "  fusemap fuse projects/walk --mode paper --out /tmp/walk-paper",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    fu.add_argument("project", type=Path, help="project folder (with sensors/)")
    fu.add_argument("--out", type=Path, default=None, help="output folder (default PROJECT/out)")
    fu.add_argument("--mode", choices=["default", "blocks", "paper"], default=None,
                    help="default: one joint inertial chain (motion, IMU biases, heading "
                         "mixture); blocks: per-axis mixtures, IMU summarised; paper: per-axis "
                         "mixtures, a rigid body per sample")
    fu.add_argument("--strict", action="store_true", help=STRICT_HELP)
    fu.add_argument("--rate", type=float, default=None, help="default mode: rigid bodies per s")
    fu.add_argument("--threads", type=int, default=None, help="engine threads (default 2)")
    fu.add_argument("--force", action="store_true",
                    help="recompute every stage instead of reusing OUT/.cache")
    ru = sub.add_parser(
        "run", help="photos (+ a phone log) -> georeferenced, levelled point cloud",
        description="Structure-from-Motion on PROJECT/images/ (pycolmap, CPU), fused with the "
                    "phone log in PROJECT/sensors/ when there is one (else the photos' geotags "
                    "and orientation flags), georeferenced and levelled.  Writes cloud.ply (ENU "
                    "about report.json's enu_origin), cloud.las (UTM; cloud.laz with --laz), "
                    "cameras.geojson, sparse/ (COLMAP model), report.json, timings.json, "
                    "report.html and view.png to "
                    "PROJECT/out/ (or --out).  Stages are cached in OUT/.cache/ (--force "
                    "redoes them); --threads 1 gives the same bytes for the same inputs."
                    "\n\nInput layout:\n  PROJECT/images/       the photos (EXIF geotags, "
                    "times, orientation used when present)\n  PROJECT/sensors/      optional "
                    "phone log (Sensor Logger, phyphox, GnssLogger, GPX, NMEA)\n"
                    "  PROJECT/calibration.toml, PROJECT/fusemap.toml   optional\n"
                    "  PROJECT/gcp_list.txt  optional ground control points (see --gcp)"
                    "\n\nExample:\n  fusemap run sample_projects/lund --out out/lund",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    ru.add_argument("project", type=Path, help="project folder (with images/)")
    ru.add_argument("--out", type=Path, default=None, help="output folder (default PROJECT/out)")
    ru.add_argument("--threads", type=int, default=None, help="threads (default 2)")
    ru.add_argument("--max-image-size", type=int, default=None,
                    help="longest image side for SfM features, px (default 1024)")
    ru.add_argument("--no-view", action="store_true", help="do not render view.png")
    ru.add_argument("--timezone", default=None, metavar="ZONE",
                    help="the camera clock's time zone, for photos whose DateTimeOriginal has "
                         "no UTC offset: an IANA name (Europe/Berlin) or an offset (+02:00); "
                         "default: inferred from each photo's GPS time stamp (as [run] "
                         "timezone in fusemap.toml)")
    ru.add_argument("--laz", action="store_true",
                    help="write the cloud as cloud.laz (LAZ, compressed) instead of cloud.las "
                         "(as [run] las_format = \"laz\" in fusemap.toml)")
    ru.add_argument("--gcp", type=Path, default=None, metavar="FILE",
                    help="ground control points: OpenDroneMap's gcp_list.txt (a CRS line, then "
                         "geo_x geo_y geo_z im_x im_y image [name] per mark) or OpenSfM's "
                         "ground_control_points.json; default PROJECT/gcp_list.txt or "
                         "PROJECT/ground_control_points.json when present (as [run] "
                         "control_points in fusemap.toml)")
    ru.add_argument("--strict", action="store_true", help=STRICT_HELP)
    ru.add_argument("--force", action="store_true",
                    help="recompute every stage (features, matches, SfM, fusion) instead of "
                         "reusing OUT/.cache")
    vi = sub.add_parser(
        "view", help="show a run's cloud and cameras in open3d (or render them to a PNG)",
        description="Open OUT/cloud.ply with the cameras of OUT/cameras.geojson in an open3d "
                    "window, or with --png render them headless.\n\nExample:\n"
                    "  fusemap view out/demo --png demo-top.png --view top",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    vi.add_argument("out", type=Path, help="a run's output folder")
    vi.add_argument("--png", type=Path, default=None, help="render to this PNG instead")
    vi.add_argument("--view", choices=["panels", "perspective", "top", "side"], default="panels",
                    help="with --png: the three views in one image (as view.png), or one")
    vi.add_argument("--mesh", action="store_true",
                    help="show OUT/mesh.ply (`fusemap mesh OUT`) instead of the cloud")
    me = sub.add_parser(
        "mesh", help="a coloured triangle mesh of a run's cloud (Poisson, open3d)",
        description="Mesh OUT/cloud.ply (the dense cloud of `fusemap run`): normals turned "
                    "toward the cameras of OUT/cameras.geojson, screened Poisson surface "
                    "reconstruction (open3d) at an octree depth fitted to the cloud's spacing, "
                    "trimmed to where points are.  Writes OUT/mesh.ply (ENU metres about the "
                    "cloud's enu_origin, as cloud.ply) and OUT/mesh.png (perspective, top and "
                    "side views).\n\nExample:\n  fusemap run sample_projects/walk --out "
                    "out/demo\n  fusemap mesh out/demo",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    me.add_argument("out", type=Path, help="a run's output folder")
    me.add_argument("--depth", type=int, default=None, choices=range(5, 13), metavar="N",
                    help="Poisson octree depth, 5..12 (default: from the cloud's spacing; each "
                         "level halves the finest cell and about quadruples the time)")
    me.add_argument("--no-png", action="store_true", help="do not render mesh.png")
    ca = sub.add_parser(
        "calibrate", help="estimate accelerometer scale/offset and gyro offset (paper eq. 4)",
        description="Input: LOG, one static recording (a folder, zip or file in any format "
                    "fuse reads).  From a static recording in several orientations (hold the "
                    "phone still in >= 6 different orientations for a few seconds each), "
                    "estimate per-axis accelerometer scale and offset (|A| = 9.81) and the "
                    "gyro offsets, and write calibration.toml.\n\nExample:\n"
                    "  fusemap calibrate calib/sensors --out projects/walk/calibration.toml",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    ca.add_argument("log", type=Path, help="the static log (folder, zip or file)")
    ca.add_argument("--out", type=Path, default=Path("calibration.toml"),
                    help="calibration file to write (default ./calibration.toml)")
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:
        return EXIT_OK if e.code == 0 else EXIT_USAGE
    # the commands import the whole pipeline (numpy, scipy, numba: about a second), so they
    # are loaded once a command is parsed and `fusemap --help` or a usage error stays instant
    commands = importlib.import_module("cli.commands")
    return int(commands.dispatch(args))


def entry() -> None:
    code = main()
    # the work is done and its outputs are in place: a Ctrl-C during the interpreter's own
    # shutdown must not turn a finished run into a failed one
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.exit(code)
