"""The README's commands are the ones that work: the demo runs, CI calls the test command."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()


def readme_commands() -> list[str]:
    block = re.search(r"## Set up and run.*?```\n(.*?)```", README, re.S)
    assert block, "README lost its set-up block"
    return [line.split("#")[0].strip() for line in block.group(1).splitlines() if line.strip()]


def test_readme_has_two_commands_and_ci_runs_the_test_one():
    cmds = readme_commands()
    assert cmds == ["make demo", "make test"]
    assert "make test" in (ROOT / ".ci" / "run").read_text()


#: the sample walk's photos, fused with its phone log, against the simulator's truth.  The up
#: error's median is 0.323 deg with --threads 1 (deterministic) and 0.16-0.32 deg over five
#: 2-thread runs (pycolmap's SfM is not bit-exact on two threads); bench_georef holds the
#: 0.3-degree bar on its own seeds (0.11-0.22).  This guard catches a levelling regression
#: without failing on the SfM's run-to-run spread.
max_demo_up_error_deg = 0.4
max_demo_camera_rmse_m = 1.0


def test_demo_command_runs(tmp_path):
    # the `demo` target runs exactly this command after set-up
    makefile = (ROOT / "Makefile").read_text()
    target = re.search(r"^demo:.*\n\t(.*)$", makefile, re.M)
    assert target
    cmd = target.group(1).split()
    assert cmd[0] == "$(BIN)/fusemap" and cmd[1] == "run"
    project = ROOT / cmd[2]
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "cli", "run", str(project), "--out", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=1800)
    assert r.returncode == 0, r.stderr
    for name in ("cloud.ply", "cloud.las", "view.png"):
        assert str(out / name) in r.stdout  # it says where the outputs are
    report = json.loads((out / "report.json").read_text())
    assert report["photos"]["registered"] >= 0.9 * report["photos"]["found"]
    truth = json.loads((project.parent / f"{project.name}_truth" / "cameras.json").read_text())
    assert abs(report["time_offset_s"] - truth["time_offset_s"]) < 0.02
    # a walk looking along its street does not pin the focal length (pycolmap refines it
    # 1-2 % short for nearly no reprojection error): it is held at the EXIF's, within 1 %
    assert abs(report["sfm"]["focal_px"] / truth["focal_px"] - 1) < 0.01
    cams = json.loads((out / "cameras.geojson").read_text())["features"]
    true_by_name = {c["image"]: c for c in truth["cameras"]}
    import numpy as np
    import pymap3d

    o = report["enu_origin"]
    to = json.loads((project.parent / f"{project.name}_truth" / "truth.json").read_text())[
        "enu_origin"]
    est, ref, ups = [], [], []
    for f in cams:
        lon, lat, h = f["geometry"]["coordinates"]
        est.append(pymap3d.geodetic2enu(lat, lon, h, o["lat_deg"], o["lon_deg"], o["h_m"]))
        tc = true_by_name[f["properties"]["image"]]
        lat_t, lon_t, h_t = pymap3d.enu2geodetic(*tc["centre_enu_m"], to["lat_deg"],
                                                 to["lon_deg"], to["h_m"])
        ref.append(pymap3d.geodetic2enu(lat_t, lon_t, h_t, o["lat_deg"], o["lon_deg"], o["h_m"]))
        p = f["properties"]
        q = np.array([p["qw"], p["qx"], p["qy"], p["qz"]])
        w, x, y, z = q
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                      [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                      [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
        Rt = np.array(tc["world_from_camera"])
        # the up direction seen from the camera, fused vs true
        a, b = R.T[:, 2], Rt.T[:, 2]
        ups.append(np.degrees(np.arccos(np.clip(a @ b, -1, 1))))
    est, ref = np.array(est), np.array(ref)
    # cameras.geojson's sigma is the georeferenced camera's own, and covers it
    sig = np.array([[f["properties"][k] for k in ("sigma_e_m", "sigma_n_m", "sigma_u_m")]
                    for f in cams])
    assert np.all(np.mean(np.abs(est - ref) <= 2 * sig, axis=0) >= 0.9), (est - ref, sig)
    rmse = np.sqrt(np.mean(np.sum((est - ref) ** 2, axis=1)))
    assert rmse < max_demo_camera_rmse_m
    assert np.median(ups) < max_demo_up_error_deg
    # the trajectory's sigmas cover the truth (2 sigma, per axis, 90 % of the time at least)
    from pipeline.outputs.trajectory import read_trajectory_csv

    got = read_trajectory_csv(out / "trajectory.csv")
    true = read_trajectory_csv(project.parent / f"{project.name}_truth" / "trajectory.csv")
    lat, lon, h = pymap3d.enu2geodetic(*true["enu"].T, to["lat_deg"], to["lon_deg"], to["h_m"])
    T = np.column_stack(pymap3d.geodetic2enu(lat, lon, h, o["lat_deg"], o["lon_deg"],
                                             o["h_m"]))
    tt, te = true["t"], got["t"]
    inside = (te >= tt[0]) & (te <= tt[-1])
    err = got["enu"][inside] - np.column_stack([np.interp(te[inside], tt, T[:, k])
                                                for k in range(3)])
    coverage = np.mean(np.abs(err) <= 2 * got["sigma"][inside], axis=0)
    assert np.all(coverage >= 0.9), coverage


def test_help_names_the_layout_and_an_example():
    r = subprocess.run([sys.executable, "-m", "cli", "--help"], cwd=ROOT, capture_output=True,
                       text=True)
    assert r.returncode == 0
    assert "PROJECT/images/" in r.stdout and "Example" in r.stdout
    # each command names what it reads and gives an example
    reads = {"run": "PROJECT/images/", "fuse": "PROJECT/sensors/", "view": "OUT/cloud.ply",
             "calibrate": "static recording", "simulate": "PROJECT/sensors/",
             "demo": "Simulate"}
    for command, layout in reads.items():
        r = subprocess.run([sys.executable, "-m", "cli", command, "--help"], cwd=ROOT,
                           capture_output=True, text=True)
        assert r.returncode == 0, command
        assert layout in r.stdout and "Example" in r.stdout, command


def test_usage_error_exit_code():
    r = subprocess.run([sys.executable, "-m", "cli", "demo", "--duration", "1"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 1
    assert "--duration" in r.stderr
