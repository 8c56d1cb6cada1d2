"""``fusemap`` command line.  Parsing lives here; each command calls one pipeline function."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

EXIT_OK, EXIT_USAGE, EXIT_BAD_INPUT, EXIT_FAILED = 0, 1, 2, 3

DESCRIPTION = """\
fusemap: phone photos + phone sensor logs -> georeferenced, levelled 3D point clouds,
fused by non-parametric belief propagation (Hollick et al. 2016).

A project folder:
  PROJECT/images/           photos (JPEG/PNG/TIFF)
  PROJECT/sensors/          phone logs (Sensor Logger, phyphox, GnssLogger, GPX, NMEA)
  PROJECT/calibration.toml  optional sensor calibration
  PROJECT/fusemap.toml      optional options

Example:
  fusemap demo --out out/demo
"""


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fusemap", description=DESCRIPTION,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quiet", action="store_true", help="print only errors")
    p.add_argument("--verbose", action="store_true", help="print debug messages")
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
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:
        return EXIT_OK if e.code == 0 else EXIT_USAGE
    level = logging.ERROR if args.quiet else logging.DEBUG if args.verbose else logging.INFO
    logging.basicConfig(level=level, format="%(message)s")
    if args.command == "demo":
        return _demo(args)
    return EXIT_USAGE  # pragma: no cover - argparse requires a command


def _demo(args: argparse.Namespace) -> int:
    from pipeline import demo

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
    sys.exit(main())
