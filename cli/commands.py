"""The commands of ``fusemap`` (:mod:`cli.main` parses the command line and calls
:func:`dispatch`): each reads its options (:func:`pipeline.options.load_options`: fusemap.toml,
then the flags), calls one pipeline function and prints its summary (:mod:`cli.summary`)."""

from __future__ import annotations

import argparse
import json
import sys

from cli import logs
from cli import summary as summaries
from cli.main import EXIT_BAD_INPUT, EXIT_FAILED, EXIT_OK, EXIT_USAGE
from pipeline import run as run_stage
from pipeline.errors import BadInputError, FusemapError
from pipeline.options import load_options
from pipeline.outputs import view
from pipeline.project import Project
from pipeline.simulate import demo
from pipeline.simulate import drone as simulate_drone
from pipeline.simulate import walk as simulate
from pipeline.stages import calibrate, fuse, mesh
from pipeline.stages.photo_set import timezone_problem


def dispatch(args: argparse.Namespace) -> int:
    """Run the parsed command: its exit code (a bad input 2, a failure 3, Ctrl-C 130, with the
    message on stderr)."""
    logs.configure_logging(args)
    commands = {"demo": _demo, "simulate": _simulate, "fuse": _fuse, "calibrate": _calibrate,
                "run": _run, "view": _view, "mesh": _mesh}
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
            accel_hz=args.accel_hz, gyro_hz=args.gyro_hz, compass_turn_deg=args.compass_turn)
        if not 0.0 <= opts.outlier_fraction < 1.0:
            print("fusemap simulate: --outliers must be in [0, 1)", file=sys.stderr)
            return EXIT_USAGE
        if not (opts.accel_hz > 0 and opts.gyro_hz > 0):
            print("fusemap simulate: --accel-hz and --gyro-hz must be positive", file=sys.stderr)
            return EXIT_USAGE
        if opts.start_still_s is not None and not opts.start_still_s >= 0:
            print("fusemap simulate: --start-still must be >= 0", file=sys.stderr)
            return EXIT_USAGE
        if args.geotags_from_log and (not args.photos or args.no_log):
            print("fusemap simulate: --geotags-from-log needs --photos and the log (no --no-log)",
                  file=sys.stderr)
            return EXIT_USAGE
        sim = simulate.simulate(opts)
        summary = simulate.write_project(sim, project, sensors=not args.no_log)
        if args.photos:
            simulate.write_photos(sim, project, geotags_from_log=args.geotags_from_log)
    if not args.quiet:
        print(f"wrote {project.sensors_dir} (Sensor Logger export) and the truth in "
              f"{project.truth_dir()}")
        print(f"next: fusemap fuse {project.root}")
    del summary
    return EXIT_OK


def _simulate_drone(args: argparse.Namespace, project: Project) -> int:
    if project.images_dir.exists() and any(project.images_dir.iterdir()):
        print(f"fusemap simulate: {project.images_dir} is not empty; choose a new --out",
              file=sys.stderr)
        return EXIT_USAGE
    if args.control_points < 0:
        print("fusemap simulate: --control-points must be >= 0", file=sys.stderr)
        return EXIT_USAGE
    opts = simulate_drone.DroneOptions(seed=args.seed, control_points=args.control_points,
                                       radial_k1=args.radial_k1)
    if not abs(opts.radial_k1) <= 0.2:
        print("fusemap simulate: --radial-k1 must lie within -0.2 .. 0.2", file=sys.stderr)
        return EXIT_USAGE
    if args.gnss_sigma is not None:
        if not all(v >= 0 for v in args.gnss_sigma):
            print("fusemap simulate: --gnss-sigma must be >= 0", file=sys.stderr)
            return EXIT_USAGE
        opts.gps_sigma_m = tuple(args.gnss_sigma)
    summary = simulate_drone.write_drone_project(project, opts)
    if not args.quiet:
        print(f"wrote {project.images_dir} ({summary['photos']} DJI nadir photos with EXIF and "
              f"XMP) and the truth in {project.truth_dir()}")
        if summary["control_points"]:
            print(f"wrote {project.root / 'gcp_list.txt'} ({len(summary['control_points'])} "
                  "ground control points)")
        print(f"next: fusemap run {project.root}")
    return EXIT_OK


def _project(args: argparse.Namespace, command: str) -> Project | None:
    """The command's Project, or None (after saying why) when the project folder does not
    exist."""
    project = Project(args.project, args.out)
    if not project.root.is_dir():
        print(f"fusemap {command}: {project.root}: no such project folder", file=sys.stderr)
        return None
    return project


def _fuse(args: argparse.Namespace) -> int:
    project = _project(args, "fuse")
    if project is None:
        return EXIT_USAGE
    opts = load_options(fuse.FuseOptions(), project.options_path, "fuse", {"fuse": {
        "mode": args.mode, "rate_hz": args.rate, "threads": args.threads}})
    with logs.status(args, "fusemap fuse: reading the log"):
        report = fuse.run(project, opts, force=args.force)
    summaries.print_fuse_summary(args, report, project)
    return _strict_exit(args, report)


def _strict_exit(args: argparse.Namespace, fusion: dict | None) -> int:
    """EXIT_FAILED under --strict when the fusion's track disagrees with its fixes."""
    if getattr(args, "strict", False) and fusion and fusion.get("track_agrees_with_fixes") is \
            False:
        print("fusemap: the fused track disagrees with the GNSS fixes (--strict): see the "
              "warnings in report.json", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def _run(args: argparse.Namespace) -> int:
    if args.timezone is not None:
        problem = timezone_problem(args.timezone)
        if problem:
            print(f"fusemap run: --timezone {args.timezone!r} {problem}", file=sys.stderr)
            return EXIT_USAGE
    project = _project(args, "run")
    if project is None:
        return EXIT_USAGE
    threads = {"threads": args.threads}
    opts = load_options(run_stage.RunOptions(), project.options_path, "run", {
        "run": {"render_view": False if args.no_view else None,
                "las_format": "laz" if args.laz else None, "timezone": args.timezone,
                "control_points": str(args.gcp.resolve()) if args.gcp is not None else None},
        "sfm": {**threads, "max_image_size": args.max_image_size}, "fuse": threads,
        "dense": threads})
    with logs.status(args, "fusemap run: starting"):
        rep = run_stage.run(project, opts, force=args.force)
    summaries.print_run_summary(args, rep, project)
    return _strict_exit(args, rep.get("log"))


def _view(args: argparse.Namespace) -> int:
    shown = "mesh.ply" if args.mesh else "cloud.ply"
    if not (args.out / shown).exists():
        make = "fusemap mesh OUT" if args.mesh else "fusemap run PROJECT"
        print(f"fusemap view: {args.out}/{shown} not found; run `{make}` first",
              file=sys.stderr)
        return EXIT_USAGE
    if args.png is not None:
        with view.quiet_stdout():  # the renderer's C++ start-up lines
            view.render_png(args.out, args.png, view=args.view, mesh=args.mesh)
        if not args.quiet:
            print(f"wrote {args.png}")
    else:
        view.show(args.out, mesh=args.mesh)
    return EXIT_OK


def _mesh(args: argparse.Namespace) -> int:
    with logs.status(args, "fusemap mesh: starting"):
        res = mesh.run(args.out, depth=args.depth)
        outputs = [str((args.out / "mesh.ply").resolve())]
        if not args.no_png:
            png = args.out / "mesh.png"
            with view.quiet_stdout():  # the renderer's C++ start-up lines
                view.render_png(args.out, png, mesh=True)
            outputs.append(str(png.resolve()))
    summaries.print_mesh_summary(args, res, outputs)
    return EXIT_OK


def _calibrate(args: argparse.Namespace) -> int:
    rep = calibrate.run(args.log, args.out)
    if not args.quiet:
        print(f"{len(rep.static_segments)} static segments, {rep.poses_used} poses, accelerometer"
              f" residual {rep.accel_rms_residual_m_s2:.4f} m/s^2 RMS")
        for w in rep.warnings:
            print(f"warning: {w}")
        print(f"wrote {args.out}")
    return EXIT_OK


def _demo(args: argparse.Namespace) -> int:
    if not args.duration > 2.0:
        print("fusemap demo: --duration must be more than 2 s", file=sys.stderr)
        return EXIT_USAGE
    summary = demo.run(args.out, demo.DemoOptions(args.duration, args.seed, args.threads))
    if not args.quiet:
        print(json.dumps(summary, indent=2))
        print(f"wrote {args.out / 'trajectory.csv'}, {args.out / 'scatter.png'}, "
              f"{args.out / 'report.json'}")
    return EXIT_OK
