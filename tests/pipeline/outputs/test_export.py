"""pipeline.outputs.ply, .las, .geojson: PLY / LAS / cameras.geojson written, read back and
checked against independent oracles (open3d's PLY reader, laspy + pyproj for LAS, a quaternion
product)."""

from __future__ import annotations

import datetime
import json
import os
import struct
from pathlib import Path

import laspy
import numpy as np
import open3d as o3d
import pymap3d
import pyproj
import pyproj.enums
import pyproj.network
import pytest
from pyproj.aoi import AreaOfInterest
from pyproj.database import query_utm_crs_info

from fusion_core.rotation import exp_so3, quat_from_matrix
from pipeline.errors import BadInputError
from pipeline.outputs import geojson, ply
from pipeline.outputs import las as las_out

ply_max_error_m = 1e-9
las_max_error_m = 2e-3
camera_max_position_error_m = 1e-3
rotation_max_error = 1e-12
quaternion_max_norm_error = 1e-12

PERTH = {"lat_deg": -32.0, "lon_deg": 115.9, "h_m": 20.0}
LUND = {"lat_deg": 55.7, "lon_deg": 13.19, "h_m": 70.5}


def _cloud(rng: np.random.Generator, n: int = 2000):
    """A cloud a few hundred metres across whose coordinates need float64 (sub-nm digits)."""
    xyz = rng.uniform(-300.0, 300.0, size=(n, 3)) * [1.0, 1.0, 0.1] + 0.123456789012
    rgb = rng.integers(0, 256, size=(n, 3), dtype=np.uint8)
    return xyz, rgb


# --- PLY -----------------------------------------------------------------------------------------

def test_ply_round_trip_own_reader(tmp_path, rng):
    xyz, rgb = _cloud(rng)
    path = tmp_path / "cloud.ply"
    ply.write_ply(path, xyz, rgb, LUND)
    xyz2, rgb2, origin2 = ply.read_ply(path)
    assert xyz2.dtype == np.float64
    assert np.abs(xyz2 - xyz).max() <= ply_max_error_m
    np.testing.assert_array_equal(rgb2, rgb)
    assert origin2 == LUND
    header = path.read_bytes().split(b"end_header")[0].decode()
    assert "comment enu_origin lat=55.7 lon=13.19 h=70.5" in header
    assert "property double x" in header


def test_ply_round_trip_open3d(tmp_path, rng):
    xyz, rgb = _cloud(rng)
    path = tmp_path / "cloud.ply"
    ply.write_ply(path, xyz, rgb, PERTH)
    pcd = o3d.io.read_point_cloud(str(path))
    assert np.abs(np.asarray(pcd.points) - xyz).max() <= ply_max_error_m
    np.testing.assert_array_equal(np.round(np.asarray(pcd.colors) * 255).astype(np.uint8), rgb)


def test_ply_without_colour(tmp_path, rng):
    xyz, _ = _cloud(rng, 10)
    path = tmp_path / "cloud.ply"
    ply.write_ply(path, xyz, None, PERTH)
    xyz2, rgb2, origin2 = ply.read_ply(path)
    assert rgb2 is None and origin2 == PERTH
    assert np.abs(xyz2 - xyz).max() <= ply_max_error_m
    assert len(o3d.io.read_point_cloud(str(path)).points) == 10


def test_ply_bad_input(tmp_path, rng):
    not_ply = tmp_path / "notes.ply"
    not_ply.write_bytes(b"hello\n")
    with pytest.raises(BadInputError, match="not a PLY"):
        ply.read_ply(not_ply)
    xyz, rgb = _cloud(rng, 100)
    good = tmp_path / "cloud.ply"
    ply.write_ply(good, xyz, rgb, PERTH)
    cut = tmp_path / "cut.ply"
    cut.write_bytes(good.read_bytes()[:-50])
    with pytest.raises(BadInputError, match="truncated"):
        ply.read_ply(cut)
    with pytest.raises(ValueError, match="shape"):
        ply.write_ply(good, xyz[:, :2], None, PERTH)
    with pytest.raises(ValueError, match="-90 <= lat_deg <= 90"):
        ply.write_ply(good, xyz, rgb, {**PERTH, "lat_deg": 91.0})


# --- UTM zone ------------------------------------------------------------------------------------

def test_utm_epsg_known_places():
    assert las_out.utm_epsg(PERTH["lat_deg"], PERTH["lon_deg"]) == 32750
    assert las_out.utm_epsg(LUND["lat_deg"], LUND["lon_deg"]) == 32633
    assert las_out.utm_epsg(0.0, 180.0) == 32660
    assert las_out.utm_epsg(-0.1, -180.0) == 32701
    with pytest.raises(ValueError, match="-80 <= lat_deg <= 84"):
        las_out.utm_epsg(85.0, 0.0)


def test_utm_epsg_matches_pyproj_database():
    # every WGS84 UTM zone's EPSG area of use: points just inside its corners and at its centre
    infos = query_utm_crs_info(datum_name="WGS 84")
    assert len(infos) == 120
    for info in infos:
        a = info.area_of_use
        for lat in (a.south + 0.5, (a.south + a.north) / 2, a.north - 0.5):
            for lon in (a.west + 0.5, (a.west + a.east) / 2, a.east - 0.5):
                assert las_out.utm_epsg(lat, lon) == int(info.code), (info.name, lat, lon)
    for o, epsg in ((PERTH, 32750), (LUND, 32633)):
        aoi = AreaOfInterest(o["lon_deg"], o["lat_deg"], o["lon_deg"], o["lat_deg"])
        codes = [int(i.code) for i in query_utm_crs_info(datum_name="WGS 84",
                                                         area_of_interest=aoi)]
        assert codes == [epsg]


# --- LAS -----------------------------------------------------------------------------------------

#: LAS 1.4 R15 header: global encoding (uint16) at byte 6, its WKT bit is bit 4
GLOBAL_ENCODING_OFFSET = 6
WKT_BIT = 1 << 4
#: the synthetic geoid's undulation N (EGM2008 H = h - N), metres
SYNTHETIC_UNDULATION_M = 40.0


def _wkt_vlrs(las):
    return [v for v in las.header.vlrs if v.user_id == "LASF_Projection" and v.record_id == 2112]


def _geotiff_vlrs(las):
    return [v for v in las.header.vlrs
            if v.user_id == "LASF_Projection" and v.record_id in (34735, 34736, 34737)]


def _check_wkt_header(path, las):
    """The WKT bit is set in the file's bytes and laspy sees it; one WKT VLR, no GeoTIFF keys;
    the WKT is WKT1 (no WKT2 keywords). Returns the CRS pyproj parses from the VLR."""
    raw = path.read_bytes()
    assert raw[:4] == b"LASF"
    encoding = int.from_bytes(raw[GLOBAL_ENCODING_OFFSET:GLOBAL_ENCODING_OFFSET + 2], "little")
    assert encoding & WKT_BIT
    assert las.header.global_encoding.wkt
    (vlr,) = _wkt_vlrs(las)
    assert _geotiff_vlrs(las) == []
    wkt = vlr.string
    assert wkt.startswith(("COMPD_CS[", "PROJCS[")), wkt[:40]
    for wkt2_keyword in ("PROJCRS[", "COMPOUNDCRS[", "BASEGEOGCRS[", "ENSEMBLE["):
        assert wkt2_keyword not in wkt
    return pyproj.CRS.from_wkt(wkt), wkt


@pytest.mark.parametrize(("origin", "epsg"), [(PERTH, 32750), (LUND, 32633)])
def test_las_round_trip(tmp_path, rng, origin, epsg):
    xyz, rgb = _cloud(rng)
    path = tmp_path / "cloud.las"
    info = las_out.write_las(path, xyz, rgb, origin)
    assert info["epsg"] == epsg and info["scale"] == [0.001] * 3 and info["count"] == len(xyz)
    assert info["file"] == "cloud.las" and info["format"] == "las"
    assert info["heights"] == "ellipsoidal"

    las = laspy.read(path)
    assert str(las.header.version) == "1.4" and las.header.point_format.id == 7
    crs = las.header.parse_crs()
    assert crs.to_2d().to_epsg() == epsg
    np.testing.assert_array_equal(las.header.scales, [0.001] * 3)
    np.testing.assert_array_equal(las.header.offsets, info["offsets"])
    assert "ellipsoidal" in las.header.system_identifier
    assert len(las.points) == len(xyz)

    lat0, lon0, h0 = origin["lat_deg"], origin["lon_deg"], origin["h_m"]
    lat_ref, lon_ref, h_ref = pymap3d.enu2geodetic(xyz[:, 0], xyz[:, 1], xyz[:, 2],
                                                   lat0, lon0, h0)
    # through the file's own 3-D CRS to WGS84 3-D: Z comes back as the ellipsoidal height
    to_geo = pyproj.Transformer.from_crs(crs, "EPSG:4979", always_xy=True)
    lon, lat, h = to_geo.transform(np.asarray(las.x), np.asarray(las.y), np.asarray(las.z))
    # the difference, in metres, about each reference point
    de, dn, du = pymap3d.geodetic2enu(lat, lon, h, lat_ref, lon_ref, h_ref)
    assert np.sqrt(de**2 + dn**2 + du**2).max() <= las_max_error_m

    # offsets: floor of each axis' minimum in UTM
    utm_ref = pyproj.Transformer.from_crs("EPSG:4326", f"EPSG:{epsg}", always_xy=True
                                          ).transform(lon_ref, lat_ref)
    np.testing.assert_array_equal(info["offsets"][:2], np.floor([utm_ref[0].min(),
                                                                 utm_ref[1].min()]))
    assert info["offsets"][2] == np.floor(h_ref.min())

    rgb16 = np.column_stack([las.red, las.green, las.blue])
    np.testing.assert_array_equal(rgb16 // 257, rgb)
    np.testing.assert_array_equal(rgb16 % 257, 0)


@pytest.mark.parametrize(("origin", "epsg"), [(PERTH, 32750), (LUND, 32633)])
def test_las_crs_is_wkt1_with_ellipsoidal_heights(tmp_path, rng, origin, epsg):
    xyz, rgb = _cloud(rng, 100)
    path = tmp_path / "cloud.las"
    las_out.write_las(path, xyz, rgb, origin)
    crs, wkt = _check_wkt_header(path, laspy.read(path))
    # WKT1 has no 3-D projected CRS: GDAL's and PDAL's form, a COMPD_CS with an ellipsoidal
    # VERT_CS (datum type 2002), which PROJ reads back as the UTM zone made 3-D
    assert wkt.startswith(f'COMPD_CS["{pyproj.CRS.from_epsg(epsg).name} + Ellipsoid (metre)"')
    assert 'VERT_DATUM["Ellipsoid",2002]' in wkt
    assert crs.is_projected and not crs.is_compound
    assert len(crs.axis_info) == 3
    assert [a.direction for a in crs.axis_info] == ["east", "north", "up"]
    assert "ellipsoidal height" in crs.axis_info[2].name.lower()
    assert crs.axis_info[2].unit_name == "metre"
    geodetic = crs.geodetic_crs
    assert geodetic is not None and len(geodetic.axis_info) == 3
    assert "ellipsoidal height" in geodetic.axis_info[2].name.lower()
    assert geodetic.datum.name.startswith("World Geodetic System 1984")
    assert crs.to_2d().to_epsg() == epsg
    assert crs == pyproj.CRS.from_epsg(epsg).to_3d()
    # what PROJ writes for the CRS it read is what the file holds
    assert crs.to_wkt(pyproj.enums.WktVersion.WKT1_GDAL) == wkt
    assert las_out.las_crs(epsg) == crs


def test_laz_round_trip(tmp_path, rng):
    xyz, rgb = _cloud(rng, 5000)
    las_path, laz_path = tmp_path / "cloud.las", tmp_path / "cloud.laz"
    day = datetime.date(2024, 5, 17)
    info_las = las_out.write_las(las_path, xyz, rgb, LUND, day)
    info_laz = las_out.write_las(laz_path, xyz, rgb, LUND, day)
    assert info_laz["file"] == "cloud.laz" and info_laz["format"] == "laz"
    assert {k: v for k, v in info_laz.items() if k not in ("file", "format")} \
        == {k: v for k, v in info_las.items() if k not in ("file", "format")}
    assert laz_path.stat().st_size < 0.7 * las_path.stat().st_size
    a, b = laspy.read(las_path), laspy.read(laz_path)
    assert b.header.point_format.id == 7 and str(b.header.version) == "1.4"
    assert b.header.are_points_compressed and not a.header.are_points_compressed
    np.testing.assert_array_equal(b.points.array, a.points.array)
    np.testing.assert_array_equal(b.header.offsets, a.header.offsets)
    np.testing.assert_array_equal(b.header.scales, a.header.scales)
    crs_a, wkt_a = _check_wkt_header(las_path, a)
    crs_b, wkt_b = _check_wkt_header(laz_path, b)
    assert wkt_b == wkt_a and crs_b == crs_a
    assert b.header.system_identifier == a.header.system_identifier
    # the same bytes for the same cloud
    las_out.write_las(tmp_path / "again.laz", xyz, rgb, LUND, day)
    assert (tmp_path / "again.laz").read_bytes() == laz_path.read_bytes()


def test_las_options_checked(tmp_path, rng):
    xyz, rgb = _cloud(rng, 10)
    with pytest.raises(ValueError, match="ellipsoidal, egm2008"):
        las_out.write_las(tmp_path / "cloud.las", xyz, rgb, LUND, heights="geoid")
    with pytest.raises(ValueError, match=r"\.las or \.laz"):
        las_out.write_las(tmp_path / "cloud.xyz", xyz, rgb, LUND)
    with pytest.raises(ValueError, match="las, laz"):
        las_out.check_las_options("ellipsoidal", "copc")
    assert las_out.las_file_name("laz") == "cloud.laz" and las_out.las_file_name() == "cloud.las"
    las_out.check_las_options("ellipsoidal", "laz")
    assert list(tmp_path.iterdir()) == []


@pytest.fixture
def proj_data_dir():
    """Restores PROJ's data folder and network setting after a test that changes them."""
    original = pyproj.datadir.get_data_dir()
    network = pyproj.network.is_network_enabled()
    yield Path(original.split(os.pathsep)[0])
    pyproj.datadir.set_data_dir(original)
    pyproj.network.set_network_enabled(network)


def test_egm2008_missing_grid(tmp_path, rng, proj_data_dir):
    # PROJ sees its database and no grid; downloads are switched on, and must not be used
    data = tmp_path / "proj"
    data.mkdir()
    (data / "proj.db").symlink_to(proj_data_dir / "proj.db")
    pyproj.datadir.set_data_dir(str(data))
    pyproj.network.set_network_enabled(True)
    out = tmp_path / "out"
    out.mkdir()
    xyz, rgb = _cloud(rng, 10)
    with pytest.raises(BadInputError) as err:
        las_out.write_las(out / "cloud.las", xyz, rgb, LUND, heights="egm2008")
    text = str(err.value)
    if "needs PROJ's EGM2008" not in text:  # pragma: no cover - a grid in PROJ's user folder
        pytest.skip(f"the EGM2008 grid is installed outside PROJ_DATA here: {text}")
    assert "\n" not in text
    assert las_out.EGM2008_GRID in text and "pyproj sync" in text and "PROJ_DATA" in text
    assert 'las_heights = "egm2008"' in text and 'las_heights = "ellipsoidal"' in text
    assert pyproj.network.is_network_enabled()  # restored
    with pytest.raises(BadInputError, match=las_out.EGM2008_GRID):
        las_out.check_las_options("egm2008", "las")
    assert list(out.iterdir()) == []  # nothing half-written


def _write_constant_gtx(path, undulation_m):
    """A world-wide NOAA .gtx geoid grid (10-degree cells) of one undulation. PROJ finds
    EGM2008's grid by its old name egm08_25.gtx too, so this stands in for us_nga_egm08_25.tif."""
    rows, cols = 19, 37
    header = struct.pack(">4d2i", -90.0, -180.0, 10.0, 10.0, rows, cols)
    path.write_bytes(header + np.full(rows * cols, undulation_m, dtype=">f4").tobytes())


def test_egm2008_heights_with_a_grid(tmp_path, rng, proj_data_dir):
    grids = tmp_path / "grids"
    grids.mkdir()
    _write_constant_gtx(grids / "egm08_25.gtx", SYNTHETIC_UNDULATION_M)
    pyproj.datadir.append_data_dir(str(grids))
    xyz, rgb = _cloud(rng, 500)
    e_path, o_path = tmp_path / "ellipsoidal.las", tmp_path / "egm2008.laz"
    las_out.write_las(e_path, xyz, rgb, LUND)
    info = las_out.write_las(o_path, xyz, rgb, LUND, heights="egm2008")
    assert info["heights"] == "egm2008" and "3855" in info["crs"]
    e, o = laspy.read(e_path), laspy.read(o_path)
    np.testing.assert_array_equal(o.x, e.x)
    np.testing.assert_array_equal(o.y, e.y)
    assert np.abs(np.asarray(o.z) - (np.asarray(e.z) - SYNTHETIC_UNDULATION_M)).max() <= 1e-3
    assert "EGM2008" in o.header.system_identifier
    crs, wkt = _check_wkt_header(o_path, o)
    assert wkt.startswith("COMPD_CS[") and "VERT_CS[\"EGM2008 height\"" in wkt
    assert crs.is_compound
    horizontal, vertical = crs.sub_crs_list
    assert horizontal.to_epsg() == 32633 and vertical.to_epsg() == 3855
    assert vertical.axis_info[0].direction == "up"


# --- cameras.geojson -----------------------------------------------------------------------------

def _rotate_by_quaternion(q, v):
    """v' = q v q* by Hamilton products: an oracle independent of any matrix conversion."""
    def mul(a, b):
        aw, ax, ay, az = a
        bw, bx, by, bz = b
        return np.array([aw * bw - ax * bx - ay * by - az * bz,
                         aw * bx + ax * bw + ay * bz - az * by,
                         aw * by - ax * bz + ay * bw + az * bx,
                         aw * bz + ax * by - ay * bx + az * bw])
    conj = np.array([q[0], -q[1], -q[2], -q[3]])
    return mul(mul(q, np.r_[0.0, v]), conj)[1:]


def _cameras(rng: np.random.Generator, n: int = 12):
    names = [f"IMG_{i:04d}.jpg" for i in range(n)]
    t = 1.7e9 + np.arange(n) * 2.5
    enu = rng.normal(size=(n, 3)) * [30.0, 30.0, 2.0]
    R = exp_so3(rng.normal(size=(n, 3)) * 2.0)
    R[0] = np.diag([1.0, -1.0, -1.0])  # 180 degrees about x: w = 0
    # a level camera looking due south (x west, y down, z south): 180 degrees about (0, 1, -1)
    R[1] = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, -1.0, 0.0]])
    sig = rng.uniform(0.5, 3.0, size=(n, 3))
    return names, t, enu, R, sig


def test_cameras_geojson(tmp_path, rng):
    names, t, enu, R, sig = _cameras(rng)
    data = geojson.cameras_geojson(names, t, enu, R, sig, PERTH)
    fc = json.loads(data)
    assert fc["type"] == "FeatureCollection" and len(fc["features"]) == len(names)
    lat0, lon0, h0 = PERTH["lat_deg"], PERTH["lon_deg"], PERTH["h_m"]
    for i, f in enumerate(fc["features"]):
        p = f["properties"]
        assert f["geometry"]["type"] == "Point" and p["image"] == names[i]
        assert p["time_unix_s"] == t[i]
        lon, lat, h = f["geometry"]["coordinates"]
        assert np.linalg.norm(np.array(pymap3d.geodetic2enu(lat, lon, h, lat0, lon0, h0))
                              - enu[i]) <= camera_max_position_error_m
        q = np.array([p["qw"], p["qx"], p["qy"], p["qz"]])
        assert abs(np.linalg.norm(q) - 1.0) <= quaternion_max_norm_error
        for axis in np.eye(3):
            assert np.abs(_rotate_by_quaternion(q, axis) - R[i] @ axis).max() \
                <= rotation_max_error
        assert [p["sigma_e_m"], p["sigma_n_m"], p["sigma_u_m"]] == sig[i].tolist()

    path = tmp_path / "cameras.geojson"
    path.write_bytes(data)
    back = geojson.read_cameras_geojson(path)
    assert back["names"] == names and back["enu_origin"] == PERTH
    assert np.abs(back["world_from_camera"] - R).max() <= rotation_max_error
    np.testing.assert_array_equal(back["sigma_enu_m"], sig)


def test_quat_from_matrix_round_trip(rng):
    axes = rng.normal(size=(2000, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(0.0, np.pi, size=(2000, 1))
    angles[:200] = np.pi  # half turns, where the quaternion's sign pattern is easiest to lose
    R = exp_so3(axes * angles)
    q = quat_from_matrix(R)
    assert np.all(q[:, 0] >= 0.0)
    assert np.abs(np.linalg.norm(q, axis=1) - 1.0).max() <= quaternion_max_norm_error
    assert np.abs(geojson.matrix_from_quat(q) - R).max() <= 1e-12
    for i in (0, 1, 250):
        for axis in np.eye(3):
            assert np.abs(_rotate_by_quaternion(q[i], axis) - R[i] @ axis).max() \
                <= rotation_max_error


def test_cameras_geojson_bad_input(rng):
    names, t, enu, R, sig = _cameras(rng, 3)
    with pytest.raises(ValueError, match="rotations"):
        geojson.cameras_geojson(names, t, enu, R * 1.1, sig, PERTH)
    with pytest.raises(ValueError, match="shape"):
        geojson.cameras_geojson(names, t[:2], enu, R, sig, PERTH)


# --- atomic writes -------------------------------------------------------------------------------

def _boom(*args, **kwargs):
    raise OSError("disk full (simulated)")


def test_ply_failed_write_keeps_previous_file(tmp_path, rng, monkeypatch):
    xyz, rgb = _cloud(rng, 50)
    path = tmp_path / "cloud.ply"
    ply.write_ply(path, xyz, rgb, PERTH)
    before = path.read_bytes()
    # the header is already in the temporary file when the vertices fail
    monkeypatch.setattr(ply, "_vertex_records", _boom)
    with pytest.raises(OSError, match="simulated"):
        ply.write_ply(path, xyz + 1.0, rgb, PERTH)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["cloud.ply"]


def test_las_failed_write_keeps_previous_file(tmp_path, rng, monkeypatch):
    xyz, rgb = _cloud(rng, 50)
    path = tmp_path / "cloud.las"
    las_out.write_las(path, xyz, rgb, LUND)
    before = path.read_bytes()

    def half_write(self, destination, *args, **kwargs):
        destination.write(b"LASF" + b"\0" * 100)
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(laspy.LasData, "write", half_write)
    with pytest.raises(OSError, match="simulated"):
        las_out.write_las(path, xyz + 1.0, rgb, LUND)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["cloud.las"]


def test_failed_first_write_leaves_nothing(tmp_path, rng, monkeypatch):
    xyz, rgb = _cloud(rng, 5)
    monkeypatch.setattr(ply, "_vertex_records", _boom)
    with pytest.raises(OSError):
        ply.write_ply(tmp_path / "cloud.ply", xyz, rgb, PERTH)
    assert list(tmp_path.iterdir()) == []


# --- [run] las_heights, las_format and --laz -----------------------------------------------------

def test_las_options_in_fusemap_toml_and_cli(tmp_path):
    from cli.main import build_parser
    from pipeline.options import apply_section, option_spec
    from pipeline.run import RunOptions

    run_fields = RunOptions.__dataclass_fields__
    assert option_spec(run_fields["las_heights"], "run").choices == las_out.LAS_HEIGHTS
    assert option_spec(run_fields["las_format"], "run").choices == las_out.LAS_FORMATS
    toml = tmp_path / "fusemap.toml"
    o = apply_section(RunOptions(), {"las_heights": "egm2008", "las_format": "laz"}, toml, "run")
    assert (o.las_heights, o.las_format) == ("egm2008", "laz")
    assert (RunOptions().las_heights, RunOptions().las_format) == ("ellipsoidal", "las")
    for key, value in (("las_heights", "orthometric"), ("las_format", "copc"),
                       ("las_format", 1)):
        with pytest.raises(BadInputError, match=f"las_.* = .*{value}") as err:
            apply_section(RunOptions(), {key: value}, toml, "run")
        assert str(toml) in str(err.value)
    parser = build_parser()
    assert parser.parse_args(["run", "proj", "--laz"]).laz
    assert not parser.parse_args(["run", "proj"]).laz
