"""``fusemap`` command line.  Parsing lives here; each command calls one pipeline function."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
from pathlib import Path

EXIT_OK, EXIT_USAGE, EXIT_BAD_INPUT, EXIT_FAILED = 0, 1, 2, 3
STRICT_HELP = ("exit 3 when the fused track disagrees with the GNSS fixes beyond their "
               "accuracy (diverged, too many fixes rejected); the outputs are still written")

DESCRIPTION = """\
fusemap: phone photos + phone sensor logs -> georeferenced, levelled 3D point clouds,
fused by non-parametric belief propagation (Hollick et al. 2016).

A project folder:
  PROJECT/images/           photos (JPEG/PNG/TIFF)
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
                    "sets the geotag noise)."
                    "\n\nExamples:\n"
                    "  fusemap simulate walk --out projects/walk --seed 3 --outliers 0.1\n"
                    "  fusemap simulate ellipse --out projects/ellipse --bias-drift "
                    "--accel-hz 59 --gyro-hz 59",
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
    sm.add_argument("--photos", action="store_true",
                    help="also render rear-camera photos (640x480, one every 2 s) into images/")
    sm.add_argument("--no-log", action="store_true",
                    help="with --photos: leave sensors/ out (a photos-only project)")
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
                    "  PROJECT/calibration.toml, PROJECT/fusemap.toml   optional"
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
    _configure_logging(args)
    from pipeline.errors import BadInputError, FusemapError

    commands = {"demo": _demo, "simulate": _simulate, "fuse": _fuse, "calibrate": _calibrate,
                "run": _run, "view": _view}
    try:
        return commands[args.command](args)
    except BadInputError as e:
        print(f"fusemap {args.command}: {e}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except FusemapError as e:
        print(f"fusemap {args.command}: {e}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print(f"fusemap {args.command}: interrupted; earlier outputs are intact", file=sys.stderr)
        return 130


def _simulate(args: argparse.Namespace) -> int:
    from pipeline.project import Project
    from pipeline.simulate import walk as simulate

    project = Project(args.out)
    if project.sensors_dir.exists() and any(project.sensors_dir.iterdir()):
        print(f"fusemap simulate: {project.sensors_dir} is not empty; choose a new --out",
              file=sys.stderr)
        return EXIT_USAGE
    if args.scenario == "drone":
        return _simulate_drone(args, project)
    if args.scenario == "calibration":
        summary = simulate.write_calibration_project(project, args.seed)
    else:
        opts = simulate.SimulationOptions(
            scenario=args.scenario, duration_s=args.duration, seed=args.seed,
            outlier_fraction=args.outliers, outlier_size_m=tuple(args.outlier_size),
            gap=None if args.gap is None else tuple(args.gap), systematic=args.systematic,
            jitter_s=args.jitter,
            gnss_sigma_m=None if args.gnss_sigma is None else tuple(args.gnss_sigma),
            photos=args.photos,
            turn_deg=args.turn if args.turn is not None else (20.0 if args.photos else 90.0),
            start_still_s=args.start_still,
            accel_bias_m_s2=(0.0, 0.0, 0.0) if args.accel_bias is None else tuple(args.accel_bias),
            gyro_bias_rad_s=(0.0, 0.0, 0.0) if args.gyro_bias is None else tuple(args.gyro_bias),
            accel_bias_rw=simulate.PHONE_ACCEL_BIAS_RW if args.bias_drift else 0.0,
            gyro_bias_rw=simulate.PHONE_GYRO_BIAS_RW if args.bias_drift else 0.0,
            accel_hz=args.accel_hz, gyro_hz=args.gyro_hz)
        if not 0.0 <= opts.outlier_fraction < 1.0:
            print("fusemap simulate: --outliers must be in [0, 1)", file=sys.stderr)
            return EXIT_USAGE
        if not (opts.accel_hz > 0 and opts.gyro_hz > 0):
            print("fusemap simulate: --accel-hz and --gyro-hz must be positive", file=sys.stderr)
            return EXIT_USAGE
        if opts.start_still_s is not None and not opts.start_still_s >= 0:
            print("fusemap simulate: --start-still must be >= 0", file=sys.stderr)
            return EXIT_USAGE
        sim = simulate.simulate(opts)
        summary = simulate.write_project(sim, project, sensors=not args.no_log)
        if args.photos:
            simulate.write_photos(sim, project)
    if not args.quiet:
        print(f"wrote {project.sensors_dir} (Sensor Logger export) and the truth in "
              f"{project.truth_dir()}")
        print(f"next: fusemap fuse {project.root}")
    del summary
    return EXIT_OK


def _simulate_drone(args: argparse.Namespace, project) -> int:
    from pipeline.simulate import drone as simulate_drone

    if project.images_dir.exists() and any(project.images_dir.iterdir()):
        print(f"fusemap simulate: {project.images_dir} is not empty; choose a new --out",
              file=sys.stderr)
        return EXIT_USAGE
    opts = simulate_drone.DroneOptions(seed=args.seed)
    if args.gnss_sigma is not None:
        if not all(v >= 0 for v in args.gnss_sigma):
            print("fusemap simulate: --gnss-sigma must be >= 0", file=sys.stderr)
            return EXIT_USAGE
        opts.gps_sigma_m = tuple(args.gnss_sigma)
    summary = simulate_drone.write_drone_project(project, opts)
    if not args.quiet:
        print(f"wrote {project.images_dir} ({summary['photos']} DJI nadir photos with EXIF and "
              f"XMP) and the truth in {project.truth_dir()}")
        print(f"next: fusemap run {project.root}")
    return EXIT_OK


def _project_options(args: argparse.Namespace, command: str):
    """The command's Project and its fusemap.toml sections, or None (after saying why) when
    the project folder does not exist."""
    from pipeline.options import read_options_file
    from pipeline.project import Project

    project = Project(args.project, args.out)
    if not project.root.is_dir():
        print(f"fusemap {command}: {project.root}: no such project folder", file=sys.stderr)
        return None
    return project, read_options_file(project.options_path)


def _fuse(args: argparse.Namespace) -> int:
    import dataclasses

    from pipeline.options import apply_section
    from pipeline.stages import fuse

    loaded = _project_options(args, "fuse")
    if loaded is None:
        return EXIT_USAGE
    project, sections = loaded
    opts = apply_section(fuse.FuseOptions(), sections.get("fuse"), project.options_path, "fuse")
    over = {k: v for k, v in (("mode", args.mode), ("rate_hz", args.rate),
                              ("threads", args.threads)) if v is not None}
    opts = dataclasses.replace(opts, **over)
    with _status(args, "fusemap fuse: reading the log"):
        report = fuse.run(project, opts, force=args.force)
    _print_fuse_summary(args, report, project)
    return _strict_exit(args, report)


def _strict_exit(args: argparse.Namespace, fusion: dict | None) -> int:
    """EXIT_FAILED under --strict when the fusion's track disagrees with its fixes."""
    if getattr(args, "strict", False) and fusion and fusion.get("track_agrees_with_fixes") is \
            False:
        print("fusemap: the fused track disagrees with the GNSS fixes (--strict): see the "
              "warnings in report.json", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def _print_fuse_summary(args: argparse.Namespace, report: dict, project) -> None:
    o = report["enu_origin"]
    h = report["heading"]
    sig = report.get("sigma_median_m")
    rows = [
        ("rigid bodies", f"{report['rigid_bodies']} ({report['mode']} mode), converged: "
                         f"{report['converged']}"),
        ("sensors used", ", ".join(f"{k} {v}" for k, v in report["sensors"].items())),
        ("rows rejected", _rejected_rows(report)),
        ("GNSS fixes rejected", str(report.get("gnss_fixes_rejected_3d", 0))),
        ("status", str(report.get("status", "ok" if report["converged"] else "not converged"))),
        ("accuracy (median 1 sigma)", "n/a" if sig is None else
         f"E {sig[0]:.2f} m, N {sig[1]:.2f} m, U {sig[2]:.2f} m"),
        ("heading", h["source"] + (f" (sigma {h['sigma_deg']:.1f} deg)"
                                   if h.get("sigma_deg") else "")),
        ("ENU origin", f"{o['lat_deg']:.7f}, {o['lon_deg']:.7f}, h {o['h_m']:.2f} m "
                       "(ellipsoidal)"),
        ("cached stages reused", ", ".join(report.get("cache", {}).get("reused", [])) or "none"),
        ("time", f"{report['timings_s']['total']:.2f} s"),
    ]
    if report.get("imu_biases"):
        b = report["imu_biases"]
        rows.insert(4, ("IMU biases (end)", "accel " + " ".join(
            f"{x:+.3f}" for x in b["accelerometer"]["end_m_s2"]) + " m/s^2, gyro " + " ".join(
            f"{x:+.3f}" for x in b["gyroscope"]["end_deg_s"]) + " deg/s"))
    rows.insert(0, ("warnings", str(len(report.get("warnings", [])))))
    if not args.quiet and not args.log_json:
        for w in report.get("warnings", []):
            print(f"warning: {w}")
    _summary(args, "fusemap fuse", rows, [str(project.output(n)) for n in report["outputs"]])


class _PlainHandler(logging.StreamHandler):
    """Pipes, CI and --verbose: messages as lines; a progress task only when it finishes."""

    def __init__(self, stream) -> None:
        super().__init__(stream)
        self.finished: set[tuple[str, int]] = set()

    def emit(self, record: logging.LogRecord) -> None:
        pr = getattr(record, "progress", None)
        if pr is not None:
            if pr["total"] is None or pr["done"] < pr["total"]:
                return
            if (pr["task"], pr["total"]) in self.finished:
                return
            self.finished.add((pr["task"], pr["total"]))
        super().emit(record)


class _JsonHandler(logging.Handler):
    """--log-json: one JSON object per line on stderr (progress records included)."""

    def __init__(self, t0: float) -> None:
        super().__init__(logging.DEBUG)
        self.t0 = t0

    def emit(self, record: logging.LogRecord) -> None:
        import time

        d = {"t_s": round(time.perf_counter() - self.t0, 3), "level": record.levelname.lower(),
             "logger": record.name, "message": record.getMessage()}
        pr = getattr(record, "progress", None)
        if pr is not None:
            d["progress"] = pr
        sys.stderr.write(json.dumps(d) + "\n")
        sys.stderr.flush()


class _LiveHandler(logging.Handler):
    """An interactive terminal: the current stage on a spinner line, one bar per progress task
    (counts, elapsed, ETA), warnings printed above them."""

    def __init__(self, live) -> None:
        super().__init__(logging.INFO)
        self.live = live
        self.stage = live.add_task("starting", total=None, unit="")
        self.tasks: dict[str, int] = {}

    def emit(self, record: logging.LogRecord) -> None:
        pr = getattr(record, "progress", None)
        if pr is not None:
            tid = self.tasks.get(pr["task"])
            if tid is None:
                tid = self.tasks[pr["task"]] = self.live.add_task(
                    pr["task"], total=pr["total"], unit=pr["unit"])
            self.live.update(tid, completed=pr["done"], total=pr["total"])
            return
        if record.levelno >= logging.WARNING:
            self.live.console.print(f"[yellow]warning:[/] {record.getMessage()}",
                                    highlight=False)
            return
        self.live.update(self.stage, description=record.getMessage())


def _output_mode(args: argparse.Namespace) -> str:
    if args.log_json:
        return "json"
    if args.quiet:
        return "quiet"
    if args.verbose or not sys.stderr.isatty():
        return "plain"
    return "live"


def _configure_logging(args: argparse.Namespace) -> None:
    import time

    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    mode = _output_mode(args)
    level = logging.DEBUG if args.verbose else logging.ERROR if mode == "quiet" else logging.INFO
    root.setLevel(level)
    if mode == "json":
        root.addHandler(_JsonHandler(time.perf_counter()))
    else:
        h = _PlainHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(message)s"))
        root.addHandler(h)
    if not args.verbose:
        # per-photo EXIF fallbacks land in report.json's warnings; the summary counts them
        logging.getLogger("pipeline.photos").setLevel(logging.ERROR)
    for noisy in ("numba", "matplotlib", "PIL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


@contextlib.contextmanager
def _status(args: argparse.Namespace, first: str):
    """Live progress bars on an interactive terminal; the configured log lines otherwise."""
    if _output_mode(args) != "live":
        yield
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        SpinnerColumn,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )
    from rich.text import Text

    class Counts(MofNCompleteColumn):
        def render(self, task):  # the stage line has no count
            return Text("") if task.total is None else super().render(task)

    class Eta(TimeRemainingColumn):
        def render(self, task):
            return Text("") if task.total is None else Text.assemble(
                "eta ", super().render(task))

    console = Console(stderr=True)
    root = logging.getLogger()
    old = list(root.handlers)
    with Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), Counts(),
                  TextColumn("{task.fields[unit]}"), TimeElapsedColumn(), Eta(),
                  console=console) as live:
        handler = _LiveHandler(live)
        live.update(handler.stage, description=first)
        for h in old:
            root.removeHandler(h)
        root.addHandler(handler)
        try:
            yield
        finally:
            root.removeHandler(handler)
            for h in old:
                root.addHandler(h)
            live.update(handler.stage, description="done", total=1, completed=1)


def _summary(args: argparse.Namespace, title: str, rows: list[tuple[str, str]],
             outputs: list[str]) -> None:
    """The closing summary: a table (one JSON line with --log-json), then where the outputs
    are (full paths, one per line)."""
    if args.quiet:
        return
    if args.log_json:
        print(json.dumps({"summary": title, **dict(rows), "outputs": outputs}))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=title, show_header=False, title_justify="left", box=None,
                  padding=(0, 2))
    table.add_column(style="bold")
    table.add_column()
    for k, v in rows:
        table.add_row(k, v)
    console = Console(width=max(100, Console().width), highlight=False)
    with console.capture() as cap:
        console.print(table)
    print("\n".join(line.rstrip() for line in cap.get().splitlines()))
    print("wrote:")
    for o in outputs:
        print(f"  {o}")


def _rejected_rows(part: dict) -> str:
    rej = part.get("rows_rejected", {}) or {}
    n = sum(int(v) for v in rej.values())
    if not n:
        return "0"
    return f"{n} (" + ", ".join(f"{k} {v}" for k, v in sorted(rej.items()) if v) + ")"


def _run(args: argparse.Namespace) -> int:
    import dataclasses

    from pipeline import run as run_stage
    from pipeline.options import apply_section
    from pipeline.stages.fuse import FuseOptions
    from pipeline.stages.sfm import SfmOptions

    if args.timezone is not None:
        from pipeline.photos import parse_timezone

        try:
            parse_timezone(args.timezone)
        except ValueError as e:
            print(f"fusemap run: --timezone {args.timezone!r} {e}", file=sys.stderr)
            return EXIT_USAGE
    loaded = _project_options(args, "run")
    if loaded is None:
        return EXIT_USAGE
    project, sections = loaded
    sfm_o = apply_section(SfmOptions(), sections.get("sfm"), project.options_path, "sfm")
    fuse_o = apply_section(FuseOptions(), sections.get("fuse"), project.options_path, "fuse")
    from pipeline.stages.dense import DenseOptions

    dense_o = apply_section(DenseOptions(), sections.get("dense"), project.options_path, "dense")
    if args.threads is not None:
        sfm_o = dataclasses.replace(sfm_o, threads=args.threads)
        fuse_o = dataclasses.replace(fuse_o, threads=args.threads)
        dense_o = dataclasses.replace(dense_o, threads=args.threads)
    if args.max_image_size is not None:
        sfm_o = dataclasses.replace(sfm_o, max_image_size=args.max_image_size)
    run_o = apply_section(run_stage.RunOptions(), sections.get("run"), project.options_path,
                          "run")
    opts = dataclasses.replace(run_o, render_view=run_o.render_view and not args.no_view,
                               las_format="laz" if args.laz else run_o.las_format,
                               timezone=run_o.timezone if args.timezone is None
                               else args.timezone, sfm=sfm_o, fuse=fuse_o, dense=dense_o)
    with _status(args, "fusemap run: starting"):
        rep = run_stage.run(project, opts, force=args.force)
    _print_run_summary(args, rep, project)
    return _strict_exit(args, rep.get("log"))


def _points_row(rep: dict) -> str:
    """The cloud's point count: dense (with its density per m^2 of ground) or sparse."""
    d = rep.get("dense") or {}
    if d.get("points"):
        return (f"{rep['points']} dense, {d['density']['per_m2_occupied']:.0f} per m^2 "
                f"(sparse: {rep.get('sparse_points', 0)})")
    return f"{rep['points']} sparse" if "sparse_points" in rep else str(rep["points"])


def _print_run_summary(args: argparse.Namespace, rep: dict, project) -> None:
    g = rep["georeference"]
    ph = rep["photos"]
    lg = rep.get("log")
    rows = [
        ("images registered", f"{ph['registered']} of {ph['found']}"
                              + (f" ({ph['heic']} HEIC)" if ph.get("heic") else "")
                              + f" ({ph['matching']} matching)"
                              + (f"; other models: {ph['other_models']}"
                                 if ph["other_models"] else "")),
        ("points", _points_row(rep)),
        ("sensors used", "photos only (geotags + orientation)" if lg is None else
         ", ".join(f"{k} {v}" for k, v in lg["sensors"].items())),
        ("rows rejected", "n/a" if lg is None else _rejected_rows(lg)),
        ("georeferenced with", g["priors"]["positions"]),
        ("levelled with", g["priors"]["up"]),
        ("heading from", g["priors"].get("heading", "positions (and the log)")),
        ("camera residual", f"{g['position_residual_rms_m']:.2f} m RMS"),
    ]
    if rep["time_offset_s"] is not None:
        rows.append(("camera clock - log clock", f"{rep['time_offset_s']:+.3f} s "
                                                 f"({rep['time_offset_method']})"))
    rows += [
        ("camera_from_device", rep["camera_from_device_method"]),
        ("warnings", str(len(rep["warnings"]))),
        ("cached stages reused", ", ".join(rep.get("cache", {}).get("reused", [])) or "none"),
        ("time", f"SfM {rep['timings_s']['sfm']:.1f} s, total "
                 f"{rep['timings_s']['total']:.1f} s"),
    ]
    if not args.quiet and not args.log_json:
        for w in rep["warnings"][:10]:
            print(f"warning: {w}")
        if len(rep["warnings"]) > 10:
            print(f"... {len(rep['warnings']) - 10} more warnings in report.json")
    _summary(args, "fusemap run", rows, [str(project.output(n)) for n in rep["outputs"]])


def _view(args: argparse.Namespace) -> int:
    from pipeline.outputs import view

    if not (args.out / "cloud.ply").exists():
        print(f"fusemap view: {args.out}/cloud.ply not found; run `fusemap run PROJECT` first",
              file=sys.stderr)
        return EXIT_USAGE
    if args.png is not None:
        with view.quiet_stdout():  # the renderer's C++ start-up lines
            view.render_png(args.out, args.png, view=args.view)
        if not args.quiet:
            print(f"wrote {args.png}")
    else:
        view.show(args.out)
    return EXIT_OK


def _calibrate(args: argparse.Namespace) -> int:
    from pipeline.stages import calibrate

    rep = calibrate.run(args.log, args.out)
    if not args.quiet:
        print(f"{len(rep.static_segments)} static segments, {rep.poses_used} poses, accelerometer"
              f" residual {rep.accel_rms_residual_m_s2:.4f} m/s^2 RMS")
        for w in rep.warnings:
            print(f"warning: {w}")
        print(f"wrote {args.out}")
    return EXIT_OK


def _demo(args: argparse.Namespace) -> int:
    from pipeline.simulate import demo

    if not args.duration > 2.0:
        print("fusemap demo: --duration must be more than 2 s", file=sys.stderr)
        return EXIT_USAGE
    summary = demo.run(args.out, demo.DemoOptions(args.duration, args.seed, args.threads))
    if not args.quiet:
        print(json.dumps(summary, indent=2))
        print(f"wrote {args.out / 'trajectory.csv'}, {args.out / 'scatter.png'}, "
              f"{args.out / 'report.json'}")
    return EXIT_OK


def entry() -> None:
    import signal

    code = main()
    # the work is done and its outputs are in place: a Ctrl-C during the interpreter's own
    # shutdown must not turn a finished run into a failed one
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.exit(code)
