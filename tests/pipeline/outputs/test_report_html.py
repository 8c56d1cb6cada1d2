"""pipeline.outputs.report_html: the self-contained report.html, built from synthetic inputs,
checked as
text (sections, every report number, escaping, no network, equal bytes) and in headless
Chromium (loads without console errors, the screenshot shows the plots and the cloud views)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pymap3d
import pytest
from matplotlib.image import imread

from fusion_core.rotation import G, exp_so3
from pipeline.io import GnssFixes
from pipeline.outputs import geojson, ply, report_figures, report_html, report_inputs, view
from pipeline.outputs.trajectory import read_trajectory_csv, trajectory_csv
from pipeline.stages.fuse import FuseResult, FusionInputs

ORIGIN = {"lat_deg": -32.0, "lon_deg": 115.9, "h_m": 20.0}
EVIL = "<script>alert(1)</script>.jpg"
T0 = 1.78e9
#: the cloud's points are this colour, found nowhere else on the page
CLOUD_RGB = (230, 0, 230)

residual_max = {"accelerometer": 1e-3, "gyroscope": 1e-6}  # consistent synthetic IMU
min_fraction_not_white = 0.06
min_distinct_colours = 400
min_track_pixels = 400
min_rejected_pixels = 40
min_cloud_pixels = 200
colour_tolerance = 40
chromium_timeout_s = 120


def _track(n_s: float = 60.0, rate_hz: float = 20.0):
    t = T0 + np.arange(0.0, n_s, 1.0 / rate_hz)
    a = (t - T0) / n_s * 1.5 * np.pi
    enu = np.column_stack([25 * np.cos(a), 18 * np.sin(a), 0.02 * (t - T0)])
    sigma = np.column_stack([0.4 + 0.2 * np.sin(a) ** 2, 0.4 + 0.2 * np.sin(a) ** 2,
                             0.8 + 0.01 * (t - T0)])
    return {"t": t, "enu": enu, "sigma": sigma}


def _inputs():
    rng = np.random.default_rng(7)
    track = _track()
    tg = T0 + np.arange(0.0, 60.0, 1.0)
    xg = np.column_stack([np.interp(tg, track["t"], track["enu"][:, k]) for k in range(3)])
    enu = xg + rng.normal(0.0, [1.5, 1.5, 3.0], size=xg.shape)
    rejected = np.zeros(tg.size, bool)
    rejected[[10, 31, 47]] = True
    enu[rejected] += [35.0, -30.0, 12.0]
    gnss = {"t": tg, "enu": enu, "sigma": np.tile([1.6, 1.6, 3.6], (tg.size, 1)),
            "rejected": rejected}
    names = [f"IMG_{i:03d}.jpg" for i in range(11)] + [EVIL]
    tc = T0 + 2.0 + 5.0 * np.arange(len(names))
    cams = np.column_stack([np.interp(tc, track["t"], track["enu"][:, k]) for k in range(3)])
    cams = cams + rng.normal(0.0, 0.3, size=cams.shape)
    geotags = {"names": names, "enu": cams + rng.normal(0.0, 4.0, size=cams.shape), "t": tc}
    tr = track["t"][:-1] + 0.025
    residuals = {
        "GNSS position": {"t": tg, "r": enu - xg, "unit": "m", "labels": ["east", "north", "up"],
                          "rejected": rejected},
        "accelerometer": {"t": tr, "r": rng.normal(0.0, 0.03, size=(tr.size, 3)),
                          "unit": "m/s^2", "labels": ["x", "y", "z"]},
        "barometer": {"t": tr[::20], "r": rng.normal(0.0, 0.5, size=tr[::20].size),
                      "unit": "m"},
    }
    return track, gnss, geotags, cams, tc, names, residuals


def _report(names):
    return {
        "enu_origin": ORIGIN,
        "photos": {"found": 13, "registered": 12, "unregistered": [EVIL.replace(".jpg", "2.jpg")],
                   "other_models": [3], "matching": "exhaustive"},
        "points": 3000,
        "georeference": {"scale": 6.9161769673631595, "rotation_sigma_deg": [0.024, 0.0223, 0.49],
                         "position_residual_rms_m": 1.2333991597880205, "collinear_track": False,
                         "priors": {"positions": "fused trajectory at the photo times"}},
        "time_offset_s": 0.420053050323005,
        "camera_from_device": [[0.999993, -0.002388, 0.00294], [-0.002391, -0.999997, 0.000862],
                               [0.002938, -0.000869, -0.999995]],
        "las": {"epsg": 32750, "offsets": [395566.0, 6458227.0, -32.0], "count": 3000},
        "warnings": [f"{EVIL}: no EXIF time", "a <b>bold</b> & odd warning"],
        "timings_s": {"sfm": 67.91, "total": 73.319},
        "log": {
            "logs": [{"format": "sensorlogger", "source": "sensors", "time_is_utc": True}],
            "rows_rejected": {"Location.csv: latitude/longitude at (0, 0)": 3},
            "files_skipped": [],
            "rigid_bodies": 1200,
            "sensors": {"gnss_fixes": 60, "accelerometer_samples": 6000,
                        "gyroscope_samples": 12000},
            "heading": {"source": "motion (accelerometer + GNSS)", "sigma_deg": 1.13,
                        "profile_chi2": [391.037, 360.485, 355.976]},
            "converged": True,
            "gnss_fixes_rejected_3d": 3,
            "status": "many fixes rejected: the track agrees with the rest",
        },
        "outputs": ["cloud.ply", "cameras.geojson", "report.json", "report.html"],
    }


def _write_outputs(out: Path, cams: np.ndarray, tc: np.ndarray, names: list[str]) -> None:
    rng = np.random.default_rng(11)
    ground = rng.uniform([-30.0, -25.0, -1.5], [30.0, 25.0, -1.0], size=(2500, 3))
    wall = rng.uniform([-28.0, 20.0, -1.0], [28.0, 21.0, 4.0], size=(1500, 3))
    xyz = np.vstack([ground, wall])
    ply.write_ply(out / "cloud.ply", xyz, np.tile(np.array(CLOUD_RGB, np.uint8),
                                                     (len(xyz), 1)), ORIGIN)
    R = []
    for c in cams:  # COLMAP axes, looking outward, level
        z = np.array([c[0], c[1], 0.0]) / max(np.hypot(c[0], c[1]), 1e-6)
        x = np.cross(z, [0.0, 0.0, 1.0])
        R.append(np.column_stack([x, np.cross(z, x), z]))
    (out / "cameras.geojson").write_bytes(geojson.cameras_geojson(
        names, tc, cams, np.array(R), np.full((len(names), 3), 0.3), ORIGIN))


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "out"
    out.mkdir()
    track, gnss, geotags, cams, tc, names, residuals = _inputs()
    _write_outputs(out, cams, tc, names)
    report = _report(names)
    kw = {"track": track, "gnss": gnss, "geotags": geotags, "residuals": residuals}
    path = report_html.write_report_html(out, report, **kw)
    return SimpleNamespace(out=out, report=report, kw=kw, path=path, page=path.read_text("utf-8"))


# --- the page as text ----------------------------------------------------------------------------

def test_page_has_its_sections(case):
    page = case.page
    assert case.path == case.out / "report.html"
    for anchor in ("warnings", "trajectory", "height", "uncertainty", "residuals", "cloud",
                   "report"):
        assert f'id="{anchor}"' in page, anchor
    labels = re.findall(r'<svg class="plot" role="img" aria-label="([^"]+)"', page)
    assert len(labels) == 7, labels  # plan, height, sigma x2, residuals, top, side
    for sensor in ("GNSS position", "accelerometer", "barometer", "SfM cameras − fused track"):
        assert f"<td>{sensor}</td>" in page, sensor
    assert "not drawn" not in page and "not rendered" not in page
    assert "fusion did not converge" not in page


def test_warnings_are_listed(case):
    box = case.page[case.page.index('id="warnings"'):case.page.index('class="cards"')]
    assert "3 of 60 GNSS fixes rejected" in box
    assert "1 of 13 photos not registered" in box
    assert "Location.csv: latitude/longitude at (0, 0)" in box
    assert "a &lt;b&gt;bold&lt;/b&gt; &amp; odd warning" in box
    assert "1 other model" in box
    assert "3 rejected GNSS fixes" in case.page  # their table
    assert "many fixes rejected: the track agrees with the rest" in case.page  # the status


def _numbers(v):
    if isinstance(v, dict):
        for x in v.values():
            yield from _numbers(x)
    elif isinstance(v, list):
        for x in v:
            yield from _numbers(x)
    elif isinstance(v, int | float) and not isinstance(v, bool):
        yield v


def test_every_report_number_is_in_the_tables(case):
    tables = case.page[case.page.index('<section id="report">'):]
    tables = tables[:tables.index("raw JSON")]
    shown = {k: v for k, v in case.report.items() if k != "timings_s"}
    for v in _numbers(shown):
        assert f'<span class="num">{json.dumps(v)}</span>' in tables, v
    assert "<th>position_residual_rms_m</th>" in tables
    assert "73.319" not in case.page  # wall-clock timings are left out


def test_user_strings_are_escaped(case):
    assert "<script" not in case.page.lower()
    assert "alert(1)" in case.page  # shown, as text
    assert "&lt;script&gt;alert(1)&lt;/script&gt;.jpg" in case.page


def test_no_network_and_unique_ids(case):
    page = case.page
    assert "http://" not in page and "https://" not in page
    refs = re.findall(r'\b(?:src|href|xlink:href)\s*=\s*"([^"]*)"', page)
    assert refs
    for r in refs:
        assert r.startswith(("#", "data:")), r[:80]
    for r in re.findall(r"url\(\s*['\"]?([^)'\"]*)", page):
        assert r.startswith(("#", "data:")), r[:80]
    assert "@import" not in page and "<link" not in page and "<iframe" not in page
    ids = re.findall(r'\bid="([^"]+)"', page)
    assert len(ids) == len(set(ids))
    assert len(page.encode()) < 900_000


def test_equal_inputs_give_equal_bytes(case, tmp_path):
    again = report_html.write_report_html(case.out, case.report, **case.kw).read_bytes()
    assert again == case.path.read_bytes()
    # without the views, the page does not depend on the folder it is written to
    here, there = tmp_path / "here", tmp_path / "there" / "out"
    shutil.copytree(case.out, here)
    shutil.copytree(case.out, there)
    a = report_html.write_report_html(here, case.report, views=False, **case.kw)
    b = report_html.write_report_html(there, case.report, views=False, **case.kw)
    assert a.read_bytes() == b.read_bytes()
    assert str(tmp_path) not in b.read_text("utf-8")


def test_a_failed_render_is_a_warning(case, tmp_path, monkeypatch):
    out = tmp_path / "out"
    shutil.copytree(case.out, out)

    def broken(*args, **kwargs):
        raise RuntimeError("no renderer here")

    monkeypatch.setattr(view, "render_png", broken)
    page = report_html.write_report_html(out, case.report, **case.kw).read_text("utf-8")
    assert "cloud top view not rendered: no renderer here" in page
    assert page.count('<svg class="plot"') == 5


def test_reads_trajectory_csv_and_cameras(tmp_path):
    tr = _track(20.0)
    n = tr["t"].size
    res = FuseResult(tr["t"], tr["enu"], tr["sigma"], np.zeros((n, 3)),
                     np.tile(np.eye(3), (n, 1, 1)), np.zeros(n), ORIGIN)
    (tmp_path / "trajectory.csv").write_bytes(trajectory_csv(res))
    back = read_trajectory_csv(tmp_path / "trajectory.csv")
    assert np.allclose(back["t"], tr["t"], atol=1e-6)
    assert np.allclose(back["enu"], tr["enu"], atol=1e-4)
    page = report_html.write_report_html(tmp_path, {"enu_origin": ORIGIN}).read_text("utf-8")
    assert 'id="trajectory"' in page and 'id="uncertainty"' in page
    assert "No warnings" in page


# --- the functions that turn a fusion into the page's inputs -------------------------------------

def test_fusion_inputs_of_a_consistent_fusion():
    """A fused state whose IMU streams agree with it exactly: the IMU residuals vanish; the GNSS
    fix moved 40 m, which the fusion rejected, is marked rejected, the others are not (the
    marks are the fusion's own, FuseResult.fix_rejected, never a second screening)."""
    w = np.array([0.02, -0.01, 0.3])  # device-frame rate, rad/s
    a_w = np.array([0.4, -0.2, 0.05])  # world acceleration, m/s^2
    t_n = T0 + np.arange(0.0, 20.0, 0.05)
    s = t_n - T0
    R = exp_so3(s[:, None] * w)
    fused = FuseResult(t_n, 0.5 * s[:, None] ** 2 * a_w, np.full((s.size, 3), 0.5),
                       s[:, None] * a_w, R, np.zeros(s.size), ORIGIN)
    ta = T0 + np.arange(0.0, 20.0, 0.01)
    Ra = exp_so3((ta - T0)[:, None] * w)
    f = np.einsum("nji,j->ni", Ra, a_w + [0.0, 0.0, G])
    tgy = T0 + np.arange(0.0, 20.0, 0.005)
    tg = T0 + np.arange(0.0, 20.0, 1.0)
    sg = tg - T0
    enu = 0.5 * sg[:, None] ** 2 * a_w
    enu[5] += [40.0, 0.0, 0.0]
    lat, lon, h = pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], enu[:, 2], ORIGIN["lat_deg"],
                                       ORIGIN["lon_deg"], ORIGIN["h_m"])
    nan = np.full(tg.size, np.nan)
    fixes = GnssFixes(tg, lat, lon, h, np.full(tg.size, 2.0), np.full(tg.size, 3.0), nan, nan,
                      "synthetic")
    streams = FusionInputs(accel=(ta, f), gyro=(tgy, np.tile(w, (tgy.size, 1))), gnss=fixes)
    # without the fusion's mask nothing is marked: the page never screens the fixes itself
    assert report_inputs.fusion_inputs(fused, streams)["gnss"]["rejected"] is None
    fused.fix_t_unix_s = tg.copy()
    fused.fix_rejected = np.arange(tg.size) == 5

    inputs = report_inputs.fusion_inputs(fused, streams)
    assert np.allclose(inputs["track"]["enu"], fused.enu_m)
    g = inputs["gnss"]
    assert np.allclose(g["enu"], enu, atol=1e-6)
    assert np.flatnonzero(g["rejected"]).tolist() == [5]
    res = inputs["residuals"]
    assert set(res) == {"GNSS position", "accelerometer", "gyroscope"}
    for name, bound in residual_max.items():
        assert res[name]["r"].shape[1] == 3
        assert np.abs(res[name]["r"]).max() < bound, name
    r_gnss = res["GNSS position"]["r"]
    assert np.allclose(r_gnss[5], [40.0, 0.0, 0.0], atol=1e-6)
    assert np.abs(np.delete(r_gnss, 5, axis=0)).max() < 1e-6

    meta = SimpleNamespace(lat_deg=lat[3], lon_deg=lon[3], alt_m=None, time_unix_s=tg[3] + 0.5)
    tags = report_inputs.geotags_from_photos({EVIL: meta, "none.jpg": SimpleNamespace(
        lat_deg=None, lon_deg=None, alt_m=None, time_unix_s=None)}, ORIGIN, time_offset_s=0.5)
    assert tags["names"] == [EVIL]
    assert np.allclose(tags["enu"][0, :2], enu[3, :2], atol=1e-6) and np.isnan(tags["enu"][0, 2])
    assert tags["t"][0] == tg[3]


# --- in a real browser ---------------------------------------------------------------------------

@pytest.fixture
def chromium() -> str:
    """The browser's executable; a skip (or, with FUSEMAP_REQUIRE_CHROMIUM, a failure) when
    there is none."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        exe = shutil.which(name)
        if exe:
            return exe
    if os.environ.get("FUSEMAP_REQUIRE_CHROMIUM"):
        pytest.fail("FUSEMAP_REQUIRE_CHROMIUM is set but no chromium is installed "
                    "(Debian: apt-get install chromium; `make test` does it)")
    pytest.skip("headless Chromium is not installed (Debian: apt-get install chromium); "
                "set FUSEMAP_REQUIRE_CHROMIUM=1 to make this a failure")


def _browser(exe: str, profile: Path, *args: str) -> subprocess.CompletedProcess:
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
           "--no-first-run", "--disable-extensions", "--hide-scrollbars",
           f"--user-data-dir={profile}", "--enable-logging=stderr", "--v=0", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=chromium_timeout_s,
                          stdin=subprocess.DEVNULL)


def _console_problems(stderr: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if "CONSOLE" in ln
            and re.search(r"Uncaught|Error|Failed|Refused|Not allowed", ln)]


def _near(rgb: np.ndarray, colour, tol: float = colour_tolerance) -> int:
    return int((np.abs(rgb - np.asarray(colour)).max(axis=2) <= tol).sum())


def _hex(c: str) -> tuple[int, int, int]:
    return int(c[1:3], 16), int(c[3:5], 16), int(c[5:7], 16)


def test_chromium_renders_the_page(chromium, case, tmp_path):
    """Loaded from file:// with no console error (scripts; the page has none and loads nothing,
    as checked above), the DOM as written, and a screenshot that shows the plots."""
    exe = chromium
    url = case.path.resolve().as_uri()

    dom = _browser(exe, tmp_path / "profile-dom", "--dump-dom", url)
    assert dom.returncode == 0, dom.stderr[-2000:]
    assert not _console_problems(dom.stderr), _console_problems(dom.stderr)
    assert "<title>fusemap report</title>" in dom.stdout
    assert dom.stdout.count('<svg class="plot"') == 7
    assert "&lt;script&gt;alert(1)&lt;/script&gt;.jpg" in dom.stdout
    assert "<script" not in dom.stdout.lower()

    shot = tmp_path / "page.png"
    r = _browser(exe, tmp_path / "profile-shot", f"--screenshot={shot}",
                 "--window-size=1200,3000", url)
    assert r.returncode == 0 and shot.exists(), r.stderr[-2000:]
    assert not _console_problems(r.stderr), _console_problems(r.stderr)
    img = imread(shot)
    assert img.shape[:2] == (3000, 1200)
    rgb = np.round(img[:, :, :3] * 255).astype(int)
    assert np.any(rgb < 245, axis=2).mean() > min_fraction_not_white
    colours = np.unique(rgb.reshape(-1, 3) // 4, axis=0)
    assert len(colours) > min_distinct_colours, len(colours)
    assert _near(rgb, _hex(report_figures.TRACK_COLOUR)) > min_track_pixels  # the fused track
    assert _near(rgb, _hex(report_figures.REJECTED_COLOUR), 25) > min_rejected_pixels  # × marks

    # the whole page: the cloud views (their points are CLOUD_RGB) decoded and drawn
    full = tmp_path / "full.png"
    r = _browser(exe, tmp_path / "profile-full", f"--screenshot={full}",
                 "--window-size=1200,12000", url)
    assert r.returncode == 0 and full.exists(), r.stderr[-2000:]
    rgb = np.round(imread(full)[:, :, :3] * 255).astype(int)
    assert _near(rgb, CLOUD_RGB, 30) > min_cloud_pixels


def test_rejected_fix_counts_come_from_the_fusion_check_and_name_what_was_fused():
    """One pair of counts: the fix check's (fixes inside the IMU's span), labelled by what the
    run fused as position fixes, and the fixes outside the track so that the counts add up;
    the page shows that same row."""
    from pipeline.outputs.report import fix_counts, fix_counts_row

    fusion = {"sensors": {"gnss_fixes": 66, "photo_geotags": 30, "sfm_camera_positions": 30},
              "constant_nodes": {"gnss_fixes": 126}, "gnss_fixes_rejected_3d": 2,
              "gnss_fix_residuals": {"fixes_checked": 125, "rejected": 2,
                                     "fixes_outside_track": 1}}
    assert fix_counts(fusion) == (2, 125)
    assert fix_counts_row(fusion) == (
        "position fixes rejected", "2 of 125 (GNSS 66, photo geotags 30, SfM cameras 30; 1 "
                                   "outside the fused track's time span, not checked)")
    plain = {"sensors": {"gnss_fixes": 120}, "gnss_fixes_rejected_3d": 18,
             "gnss_fix_residuals": {"fixes_checked": 119, "rejected": 18,
                                    "fixes_outside_track": 1}}
    assert fix_counts_row(plain) == ("GNSS fixes rejected", "18 of 119 (1 outside the fused "
                                                            "track's time span, not checked)")
    inside = {"sensors": {"gnss_fixes": 120}, "gnss_fixes_rejected_3d": 0,
              "gnss_fix_residuals": {"fixes_checked": 120, "rejected": 0,
                                     "fixes_outside_track": 0}}
    assert fix_counts_row(inside) == ("GNSS fixes rejected", "0 of 120")
    # a cached report from before the check counted: the fusion's own numbers
    old = {"sensors": {"gnss_fixes": 60}, "constant_nodes": {"gnss_fixes": 59},
           "gnss_fixes_rejected_3d": 3}
    assert fix_counts(old) == (3, 59)


def test_geotags_left_out_row_comes_from_the_log_part():
    """Geotags that repeat the log's fixes: one row, from report.json's log.photo_geotags, on
    the page and in the terminal summary alike; none when they were fused."""
    from pipeline.outputs.report import geotags_row

    left = {"photo_geotags": {"fused": False, "photos": 12, "median_distance_m": 0.04,
                              "median_accuracy_m": 4.5, "why": "..."}}
    row = geotags_row(left)
    assert row == ("photo geotags", "left out of the fusion: they repeat the log's GNSS fixes "
                                    "(median 0.04 m apart at 12 photos)")
    assert geotags_row({}) is None and geotags_row({"photo_geotags": {"fused": True}}) is None
    report = {"log": {**left, "sensors": {"gnss_fixes": 120}, "gnss_fixes_rejected_3d": 0},
              "sensors": {"gnss_fixes": 120}}
    assert row in report_html._summary(report, None, None)


def test_control_point_row_comes_from_report_json():
    """The summary's and the page's control-point row: one function of report.json's
    control_points; none without them."""
    from pipeline.outputs.report import control_row

    assert control_row({}) is None and control_row({"control_points": None}) is None
    rep = {"control_points": {"file": "gcp_list.txt", "listed": 6, "used": 5,
                              "residual_rms_m": 0.0312, "skipped": [{"id": "7", "why": "x"}]}}
    assert control_row(rep) == ("control points", "5 of 6 used (gcp_list.txt), residual "
                                                  "0.031 m RMS; 1 not used (see the warnings)")
    items = dict(report_html._summary(rep, None, None))
    assert items["control points"] == control_row(rep)[1]


def test_focal_row_says_which_focal_length_was_used():
    """The SfM camera's focal length: held at the EXIF's (with what SfM refined it to),
    self-calibrated (against the EXIF's), or without any EXIF value; on the page and in the
    terminal summary alike."""
    from pipeline.outputs.report import focal_row

    held = {"sfm": {"focal_px": 499.23, "focal_refined_px": 490.158, "focal_exif_px": 499.23,
                    "focal_change_rel": -0.01817, "focal_held": True}}
    assert focal_row(held) == ("focal length", "499.2 px, the EXIF's (SfM refined it to "
                                               "490.2 px, -1.8%; held)")
    mapper = {"sfm": {**held["sfm"], "focal_refined_px": 499.23, "focal_change_rel": 0.0}}
    assert focal_row(mapper) == ("focal length", "499.2 px, the EXIF's")
    refined = {"sfm": {"focal_px": 252.9, "focal_refined_px": 252.9, "focal_exif_px": 250.0,
                       "focal_change_rel": 0.0116, "focal_held": False}}
    assert focal_row(refined) == ("focal length",
                                  "252.9 px, self-calibrated (+1.2% from the EXIF's 250.0 px)")
    bare = {"sfm": {"focal_px": 768.0, "focal_exif_px": None, "focal_change_rel": None,
                    "focal_held": False}}
    assert focal_row(bare)[1] == "768.0 px, self-calibrated (no EXIF focal length)"
    assert focal_row({}) is None and focal_row({"sfm": {}}) is None
    assert focal_row(held) in report_html._summary(held, None, None)


def test_radial_row_says_whether_the_lens_term_was_held():
    """The lens's radial distortion: self-calibrated, held by the rule (the photos show none)
    or by the option; on the page and in the terminal summary alike."""
    from pipeline.outputs.report import radial_row

    lund = {"sfm": {"radial": [0.143022], "refine_radial": True,
                    "radial_rule": "refined: holding it at 0 raises "
                    "the RMS reprojection error 1.148% (chi^2 284.8, more than the 9.4 its "
                    "parameters must earn)"}}
    assert radial_row(lund) == ("lens distortion", "k +0.1430, self-calibrated")
    rule = {"sfm": {"radial": [0.0], "refine_radial": True,
                    "radial_rule": "held at 0: refining it lowers the RMS "
                    "reprojection error only 0.000% (chi^2 -2.0, less than the 10.1 its "
                    "parameters must earn): the images show no lens distortion"}}
    assert radial_row(rule) == ("lens distortion", "k 0, held: the photos show none")
    option = {"sfm": {"radial": [0.0], "refine_radial": False,
                      "radial_rule": "held at 0 ([sfm] refine_radial = "
                      "false; refining it would lower the RMS reprojection error 0.00%)"}}
    assert radial_row(option)[1] == "k 0, held ([sfm] refine_radial = false)"
    assert radial_row({}) is None and radial_row({"sfm": {"radial": []}}) is None
    assert radial_row(rule) in report_html._summary(rule, None, None)
