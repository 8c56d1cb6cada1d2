"""pipeline.export: PLY / LAS / cameras.geojson written, read back and checked against
independent oracles (open3d's PLY reader, laspy + pyproj for LAS, a quaternion product)."""

from __future__ import annotations

import json

import laspy
import numpy as np
import open3d as o3d
import pymap3d
import pyproj
import pytest
from pyproj.aoi import AreaOfInterest
from pyproj.database import query_utm_crs_info

from fusion_core.rotation import exp_so3
from pipeline import export
from pipeline.errors import BadInputError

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
    export.write_ply(path, xyz, rgb, LUND)
    xyz2, rgb2, origin2 = export.read_ply(path)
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
    export.write_ply(path, xyz, rgb, PERTH)
    pcd = o3d.io.read_point_cloud(str(path))
    assert np.abs(np.asarray(pcd.points) - xyz).max() <= ply_max_error_m
    np.testing.assert_array_equal(np.round(np.asarray(pcd.colors) * 255).astype(np.uint8), rgb)


def test_ply_without_colour(tmp_path, rng):
    xyz, _ = _cloud(rng, 10)
    path = tmp_path / "cloud.ply"
    export.write_ply(path, xyz, None, PERTH)
    xyz2, rgb2, origin2 = export.read_ply(path)
    assert rgb2 is None and origin2 == PERTH
    assert np.abs(xyz2 - xyz).max() <= ply_max_error_m
    assert len(o3d.io.read_point_cloud(str(path)).points) == 10


def test_ply_bad_input(tmp_path, rng):
    not_ply = tmp_path / "notes.ply"
    not_ply.write_bytes(b"hello\n")
    with pytest.raises(BadInputError, match="not a PLY"):
        export.read_ply(not_ply)
    xyz, rgb = _cloud(rng, 100)
    good = tmp_path / "cloud.ply"
    export.write_ply(good, xyz, rgb, PERTH)
    cut = tmp_path / "cut.ply"
    cut.write_bytes(good.read_bytes()[:-50])
    with pytest.raises(BadInputError, match="truncated"):
        export.read_ply(cut)
    with pytest.raises(ValueError, match="shape"):
        export.write_ply(good, xyz[:, :2], None, PERTH)
    with pytest.raises(ValueError, match="-90 <= lat_deg <= 90"):
        export.write_ply(good, xyz, rgb, {**PERTH, "lat_deg": 91.0})


# --- UTM zone ------------------------------------------------------------------------------------

def test_utm_epsg_known_places():
    assert export.utm_epsg(PERTH["lat_deg"], PERTH["lon_deg"]) == 32750
    assert export.utm_epsg(LUND["lat_deg"], LUND["lon_deg"]) == 32633
    assert export.utm_epsg(0.0, 180.0) == 32660
    assert export.utm_epsg(-0.1, -180.0) == 32701
    with pytest.raises(ValueError, match="-80 <= lat_deg <= 84"):
        export.utm_epsg(85.0, 0.0)


def test_utm_epsg_matches_pyproj_database():
    # every WGS84 UTM zone's EPSG area of use: points just inside its corners and at its centre
    infos = query_utm_crs_info(datum_name="WGS 84")
    assert len(infos) == 120
    for info in infos:
        a = info.area_of_use
        for lat in (a.south + 0.5, (a.south + a.north) / 2, a.north - 0.5):
            for lon in (a.west + 0.5, (a.west + a.east) / 2, a.east - 0.5):
                assert export.utm_epsg(lat, lon) == int(info.code), (info.name, lat, lon)
    for o, epsg in ((PERTH, 32750), (LUND, 32633)):
        aoi = AreaOfInterest(o["lon_deg"], o["lat_deg"], o["lon_deg"], o["lat_deg"])
        codes = [int(i.code) for i in query_utm_crs_info(datum_name="WGS 84",
                                                         area_of_interest=aoi)]
        assert codes == [epsg]


# --- LAS -----------------------------------------------------------------------------------------

@pytest.mark.parametrize(("origin", "epsg"), [(PERTH, 32750), (LUND, 32633)])
def test_las_round_trip(tmp_path, rng, origin, epsg):
    xyz, rgb = _cloud(rng)
    path = tmp_path / "cloud.las"
    info = export.write_las(path, xyz, rgb, origin)
    assert info["epsg"] == epsg and info["scale"] == [0.001] * 3 and info["count"] == len(xyz)

    las = laspy.read(path)
    assert str(las.header.version) == "1.4" and las.header.point_format.id == 7
    assert las.header.parse_crs().to_epsg() == epsg
    np.testing.assert_array_equal(las.header.scales, [0.001] * 3)
    np.testing.assert_array_equal(las.header.offsets, info["offsets"])
    assert "ellipsoidal" in las.header.system_identifier
    assert len(las.points) == len(xyz)

    lat0, lon0, h0 = origin["lat_deg"], origin["lon_deg"], origin["h_m"]
    lat_ref, lon_ref, h_ref = pymap3d.enu2geodetic(xyz[:, 0], xyz[:, 1], xyz[:, 2],
                                                   lat0, lon0, h0)
    to_geo = pyproj.Transformer.from_crs(las.header.parse_crs(), "EPSG:4326", always_xy=True)
    lon, lat = to_geo.transform(np.asarray(las.x), np.asarray(las.y))
    h = np.asarray(las.z)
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
    data = export.cameras_geojson(names, t, enu, R, sig, PERTH)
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
    back = export.read_cameras_geojson(path)
    assert back["names"] == names and back["enu_origin"] == PERTH
    assert np.abs(back["world_from_camera"] - R).max() <= rotation_max_error
    np.testing.assert_array_equal(back["sigma_enu_m"], sig)


def test_quat_from_matrix_round_trip(rng):
    axes = rng.normal(size=(2000, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = rng.uniform(0.0, np.pi, size=(2000, 1))
    angles[:200] = np.pi  # half turns, where the quaternion's sign pattern is easiest to lose
    R = exp_so3(axes * angles)
    q = export.quat_from_matrix(R)
    assert np.all(q[:, 0] >= 0.0)
    assert np.abs(np.linalg.norm(q, axis=1) - 1.0).max() <= quaternion_max_norm_error
    assert np.abs(export.matrix_from_quat(q) - R).max() <= 1e-12
    for i in (0, 1, 250):
        for axis in np.eye(3):
            assert np.abs(_rotate_by_quaternion(q[i], axis) - R[i] @ axis).max() \
                <= rotation_max_error


def test_cameras_geojson_bad_input(rng):
    names, t, enu, R, sig = _cameras(rng, 3)
    with pytest.raises(ValueError, match="rotations"):
        export.cameras_geojson(names, t, enu, R * 1.1, sig, PERTH)
    with pytest.raises(ValueError, match="shape"):
        export.cameras_geojson(names, t[:2], enu, R, sig, PERTH)


# --- atomic writes -------------------------------------------------------------------------------

def _boom(*args, **kwargs):
    raise OSError("disk full (simulated)")


def test_ply_failed_write_keeps_previous_file(tmp_path, rng, monkeypatch):
    xyz, rgb = _cloud(rng, 50)
    path = tmp_path / "cloud.ply"
    export.write_ply(path, xyz, rgb, PERTH)
    before = path.read_bytes()
    # the header is already in the temporary file when the vertices fail
    monkeypatch.setattr(export, "_vertex_records", _boom)
    with pytest.raises(OSError, match="simulated"):
        export.write_ply(path, xyz + 1.0, rgb, PERTH)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["cloud.ply"]


def test_las_failed_write_keeps_previous_file(tmp_path, rng, monkeypatch):
    xyz, rgb = _cloud(rng, 50)
    path = tmp_path / "cloud.las"
    export.write_las(path, xyz, rgb, LUND)
    before = path.read_bytes()

    def half_write(self, destination, *args, **kwargs):
        destination.write(b"LASF" + b"\0" * 100)
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(laspy.LasData, "write", half_write)
    with pytest.raises(OSError, match="simulated"):
        export.write_las(path, xyz + 1.0, rgb, LUND)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["cloud.las"]


def test_failed_first_write_leaves_nothing(tmp_path, rng, monkeypatch):
    xyz, rgb = _cloud(rng, 5)
    monkeypatch.setattr(export, "_vertex_records", _boom)
    with pytest.raises(OSError):
        export.write_ply(tmp_path / "cloud.ply", xyz, rgb, PERTH)
    assert list(tmp_path.iterdir()) == []
