"""Ground control points: the readers by round trip and on OpenSfM's real Berlin file, the ray
intersection against exact geometry, and the triangulation in a real SfM model (whose marks'
reprojection tells OpenSfM's coordinate convention apart from its mirror images)."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pymap3d
import pytest

from pipeline.errors import BadInputError
from pipeline.io import control_points as cp
from pipeline.stages import control

BERLIN = Path(__file__).resolve().parents[2] / "data" / "real" / "mapillary_berlin"


def _points(rng: np.random.Generator, n: int = 4) -> list[cp.ControlPoint]:
    out = []
    for k in range(n):
        lat, lon, h = pymap3d.enu2geodetic(*rng.uniform(-300, 300, 3), 52.52, 13.40, 40.0)
        marks = [cp.ControlMark(f"IMG_{j:04d}.jpg", *rng.uniform(0, 4000, 2)) for j in range(2)]
        out.append(cp.ControlPoint(f"p{k}", float(lat), float(lon), float(h), marks))
    return out


@pytest.mark.parametrize("crs", ["EPSG:32633", "EPSG:4326", "EPSG:25833"])
def test_odm_file_round_trips(tmp_path, crs):
    pts = _points(np.random.default_rng(0))
    cp.write_odm(tmp_path / "gcp_list.txt", pts, crs)
    back = cp.read(tmp_path / "gcp_list.txt")
    assert [p.id for p in back.points] == [p.id for p in pts] and not back.bad_rows
    for a, b in zip(pts, back.points, strict=True):
        e, n, u = pymap3d.geodetic2enu(b.lat_deg, b.lon_deg, b.h_m, a.lat_deg, a.lon_deg, a.h_m)
        assert np.hypot(e, n) < 2e-3 and abs(u) < 1e-3  # (4 decimals of metres or 1e-10 deg)
        assert [(m.image, round(m.x, 3), round(m.y, 3)) for m in b.marks] == \
            [(m.image, round(m.x, 3), round(m.y, 3)) for m in a.marks]
        assert not any(m.normalized for m in b.marks)


def test_odm_header_forms_and_bad_rows(tmp_path):
    """ODM's "WGS84 UTM 33N" is EPSG:32633; a bad row is counted and skipped, the rest read;
    marks of one named point are one point."""
    rows = ["500000 5800000 40 10 20 a.jpg gcp1", "500000 5800000 40 30 40 b.jpg gcp1",
            "500010 5800000 41 50 60 a.jpg gcp2", "500020 oops 41 50 60 a.jpg gcp3",
            "500030 5800000 41 50 a.jpg"]
    (tmp_path / "a.txt").write_text("WGS84 UTM 33N\n" + "\n".join(rows) + "\n")
    (tmp_path / "b.txt").write_text("EPSG:32633\n" + "\n".join(rows) + "\n")
    a, b = cp.read(tmp_path / "a.txt"), cp.read(tmp_path / "b.txt")
    assert [(p.id, p.lat_deg, p.lon_deg, len(p.marks)) for p in a.points] == \
        [(p.id, p.lat_deg, p.lon_deg, len(p.marks)) for p in b.points]
    assert [p.id for p in a.points] == ["gcp1", "gcp2"] and len(a.points[0].marks) == 2
    assert [r for r, _ in a.bad_rows] == [5, 6]
    lat, lon = a.points[0].lat_deg, a.points[0].lon_deg
    assert abs(lon - 15.0) < 1e-9 and 52.3 < lat < 52.4  # the central meridian of zone 33


def test_odm_rows_placing_one_named_point_twice(tmp_path):
    """A later row that puts a named point 0.5 m from its first row is skipped and counted
    (naming the point and that row), not silently merged; 5 mm apart (rounding) is the same
    point."""
    rows = ["500000 5800000 40 10 20 a.jpg gcp1", "500000.005 5800000 40 30 40 b.jpg gcp1",
            "500000.5 5800000 40 50 60 c.jpg gcp1"]
    (tmp_path / "g.txt").write_text("EPSG:32633\n" + "\n".join(rows) + "\n")
    got = cp.read(tmp_path / "g.txt")
    assert [len(p.marks) for p in got.points] == [2]
    assert got.bad_rows == [(4, "point gcp1 placed 0.50 m from its row 2")]


def test_a_bad_header_names_the_file(tmp_path):
    (tmp_path / "gcp_list.txt").write_text("not a crs\n1 2 3 4 5 a.jpg\n")
    with pytest.raises(BadInputError, match=r"gcp_list.txt, row 1: first line .* not a CRS"):
        cp.read(tmp_path / "gcp_list.txt")
    with pytest.raises(BadInputError, match="control point file not found"):
        control.read_project(tmp_path, "missing.txt")
    assert control.read_project(tmp_path / "nowhere", "") is None
    (tmp_path / "rows.txt").write_text("EPSG:32633\n1 2 3\n")
    with pytest.raises(BadInputError, match=r"rows.txt: no control point could be read "
                                            r"\(row 2: 3 fields"):
        control.read_project(tmp_path, "rows.txt")


def test_opensfm_file_of_the_real_berlin_set():
    pts = cp.read(BERLIN / "ground_control_points.json")
    assert [p.id for p in pts.points] == ["0", "1", "3"] and not pts.bad_rows
    assert [p.has_position for p in pts.points] == [True, False, True]
    assert [len(p.marks) for p in pts.points] == [2, 2, 1]
    assert all(m.normalized for p in pts.points for m in p.marks)
    # OpenSfM's convention: the image centre at 0, the larger side 1; COLMAP's pixel centres
    # at half integers
    m = cp.ControlMark("x.jpg", 0.0, 0.0, normalized=True)
    assert m.pixel(1024, 768) == (512.0, 384.0)
    assert cp.ControlMark("x.jpg", 0.5, -0.375, True).pixel(1024, 768) == (1024.0, 0.0)


def test_intersect_rays_is_exact_and_its_covariance_long_along_the_rays():
    rng = np.random.default_rng(1)
    X = np.array([1.0, 2.0, 10.0])
    c = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [1.0, 0.2, 0.0]])
    d = (X - c) / np.linalg.norm(X - c, axis=1)[:, None]
    got, cov = control.intersect_rays(c, d, np.full(3, 0.01))
    assert np.allclose(got, X, atol=1e-9)
    w, v = np.linalg.eigh(cov)
    assert abs(v[:, -1] @ d.mean(0) / np.linalg.norm(d.mean(0))) > 0.99  # weakest along them
    assert w[-1] > 50 * w[0]
    # with noisy rays: the error within the covariance's bounds, over draws
    z = []
    for _ in range(200):
        dn = d + rng.normal(size=d.shape) * 0.001
        dn /= np.linalg.norm(dn, axis=1)[:, None]
        got, cov = control.intersect_rays(c, dn, np.linalg.norm(X - c, axis=1) * 0.001)
        z.append(float((got - X) @ np.linalg.solve(cov, got - X)))
    assert 2.0 < np.mean(z) < 4.5  # chi-square, 3 degrees of freedom (mean 3); ~2 dof here


@pytest.fixture(scope="module")
def berlin_model(tmp_path_factory):
    pycolmap = pytest.importorskip("pycolmap")
    from pipeline.stages import sfm

    pycolmap.logging.minloglevel = 2
    names = ["01.jpg", "02.jpg", "03.jpg"]
    res = sfm.run(BERLIN, names, tmp_path_factory.mktemp("berlin"),
                  sfm.SfmOptions(threads=1, mapping_attempts=1, max_image_size=1024))
    assert res.names == names
    return res


def test_berlin_control_points_triangulate_in_a_real_model(berlin_model):
    """OpenSfM's point 0, marked in 02.jpg and 03.jpg, meets within a few pixels in fusemap's
    SfM model of the real photos; its mirror images (y or x flipped, axes swapped) do not.  The
    other two are skipped with their reasons."""
    res = berlin_model
    pts = cp.read(BERLIN / "ground_control_points.json")
    origin = {"lat_deg": 52.519, "lon_deg": 13.4006, "h_m": 40.0}
    cset = control.triangulate(pts, res, origin, sigma_h_m=0.02, sigma_v_m=0.05, mark_px=1.0)
    rep = cset.report()
    assert rep["used"] == 1 and rep["listed"] == 3
    assert rep["points"][0]["id"] == "0" and rep["points"][0]["photos"] == ["02.jpg", "03.jpg"]
    assert rep["points"][0]["mark_residual_px"] < 2.0
    assert {s["id"]: s["why"] for s in rep["skipped"]} == {
        "1": "no surveyed position (a tie point)",
        "3": "marked in fewer than two registered photos"}
    assert len(cset.warnings()) == 1 and "2 of 3 control points" in cset.warnings()[0]
    p0 = pts.points[0]
    index = control._by_basename(res.names)
    for flip in ((1, -1), (-1, 1)):
        q = copy.deepcopy(p0)
        q.marks = [cp.ControlMark(m.image, flip[0] * m.x, flip[1] * m.y, True) for m in p0.marks]
        tri, why = control._triangulate(q, res, index, 1.0)
        assert tri is None and "marks disagree" in why


@pytest.mark.parametrize("with_gcps", [False, True])
def test_berlin_run_keeps_a_scale_its_geotags_allow(berlin_model, tmp_path, with_gcps):
    """The real Berlin photos (geotags ~3 m, cameras ~7-14 m apart by them): without control
    points the scale is flagged unobservable, and the ground-height rule must not take the
    flight of steps ahead (tilted ~20-40 degrees, the cameras' "heights" above it 2:1) for the
    ground under the cameras, which made the model 20x too small; the cameras' spacing stays
    within 2x of their geotags'.  With OpenSfM's control points, point 0 is used and fitted."""
    import json
    import shutil

    from pipeline import run as run_stage
    from pipeline.project import Project

    (tmp_path / "images").mkdir()
    for n in ("01.jpg", "02.jpg", "03.jpg"):
        shutil.copy(BERLIN / n, tmp_path / "images" / n)
    if with_gcps:
        shutil.copy(BERLIN / "ground_control_points.json", tmp_path)
    opts = run_stage.RunOptions(render_view=False)
    opts.dense.enabled = False
    rep = run_stage.run(Project(tmp_path), opts, sfm_result=berlin_model, use_log=False,
                        use_cache=False)
    cams = json.loads((tmp_path / "out" / "cameras.geojson").read_text())["features"]
    o = rep["enu_origin"]
    P = {f["properties"]["image"]: np.array(pymap3d.geodetic2enu(
        f["geometry"]["coordinates"][1], f["geometry"]["coordinates"][0],
        f["geometry"]["coordinates"][2], o["lat_deg"], o["lon_deg"], o["h_m"])) for f in cams}
    spacing = np.linalg.norm(P["01.jpg"] - P["03.jpg"])
    # the geotags' own spacing of 01 and 03: about 19 m
    from pipeline.photos import read_photo_meta

    g1, g3 = (read_photo_meta(BERLIN / n) for n in ("01.jpg", "03.jpg"))
    tags = np.linalg.norm(pymap3d.geodetic2enu(g1.lat_deg, g1.lon_deg, 0.0, g3.lat_deg,
                                               g3.lon_deg, 0.0)[:2])
    print(f"with_gcps={with_gcps}: cameras 01-03 {spacing:.2f} m, geotags {tags:.2f} m, "
          f"{rep['georeference']['scale_method']}")
    assert 0.5 < spacing / tags < 2.0
    assert not rep["georeference"]["scale_method"].startswith("the cameras' height")
    if with_gcps:
        cp_rep = rep["control_points"]
        assert cp_rep["used"] == 1 and cp_rep["points"][0]["normalised"] < 1.0
        assert cp_rep["residual_rms_m"] < 0.05
    else:
        assert rep["control_points"] is None
        assert rep["georeference"]["scale_observable"] is False
        assert [w for w in rep["warnings"] if "scale is not observable" in w]
