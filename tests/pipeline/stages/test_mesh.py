"""pipeline.stages.mesh (``fusemap mesh``): Poisson meshes of clouds whose true surface is known,
the normals' orientation, the octree depth rule, the PLY mesh round trip (through open3d's reader
too) and the command line."""

from __future__ import annotations

import numpy as np
import pytest
from matplotlib.image import imread

from cli.main import EXIT_BAD_INPUT, EXIT_OK, EXIT_USAGE, main
from pipeline.errors import BadInputError
from pipeline.outputs import geojson, ply
from pipeline.stages import mesh

ORIGIN = {"lat_deg": 55.7, "lon_deg": 13.19, "h_m": 70.0}
NOISE_M = 0.01
#: a street corner: ground z = 0 over x, y in [0, 20] and a facade x = 20 (0 <= z <= 8)
GROUND, FACADE_H = 20.0, 8.0


def _distance_to_truth(p: np.ndarray) -> np.ndarray:
    """Distance from points to the union of the ground square and the facade rectangle."""
    inside = np.clip(p, [0.0, 0.0, -np.inf], [GROUND, GROUND, np.inf])
    d_ground = np.linalg.norm(p - np.column_stack([inside[:, :2], np.zeros(len(p))]), axis=1)
    fac = np.column_stack([np.full(len(p), GROUND), np.clip(p[:, 1], 0, GROUND),
                           np.clip(p[:, 2], 0, FACADE_H)])
    return np.minimum(d_ground, np.linalg.norm(p - fac, axis=1))


def _street(rng, n: int = 60000):
    """Points on the ground and the facade (1 cm noise, colour by height) and 8 cameras 1.6 m
    up along x = 8, looking at the facade."""
    k = n * 5 // 7
    ground = np.column_stack([rng.uniform(0, GROUND, (k, 2)), np.zeros(k)])
    facade = np.column_stack([np.full(n - k, GROUND), rng.uniform(0, GROUND, n - k),
                              rng.uniform(0, FACADE_H, n - k)])
    xyz = np.vstack([ground, facade]) + rng.normal(0.0, NOISE_M, (n, 3))
    rgb = np.column_stack([80 + 20 * xyz[:, 2], 120 + 4 * xyz[:, 0],
                           np.full(n, 90)]).clip(0, 255).astype(np.uint8)
    cams = np.column_stack([np.full(8, 8.0), np.linspace(2, 18, 8), np.full(8, 1.6)])
    return xyz + [100.0, -40.0, 2.0], rgb, cams + [100.0, -40.0, 2.0]


@pytest.fixture
def street_out(tmp_path, rng):
    xyz, rgb, cams = _street(rng)
    ply.write_ply(tmp_path / "cloud.ply", xyz, rgb, ORIGIN)
    R = np.repeat(np.array([[[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]]), 8, axis=0)
    (tmp_path / "cameras.geojson").write_bytes(geojson.cameras_geojson(
        [f"IMG_{i}.jpg" for i in range(8)], 1.7e9 + np.arange(8), cams, R,
        np.full((8, 3), 0.5), ORIGIN))
    return tmp_path


def test_mesh_follows_the_true_surface(rng):
    xyz, rgb, cams = _street(rng)
    res = mesh.mesh_cloud(xyz, rgb, cams, ORIGIN)
    v = res.vertices - [100.0, -40.0, 2.0]
    d = _distance_to_truth(mesh.area_samples(v, res.triangles, 50000, rng))
    # over its area the mesh lies on the truth to within the points' noise; Poisson curls
    # down at open borders (the square's edges), within the trim's reach of the last points
    assert np.median(d) < NOISE_M and np.percentile(d, 90) < 2 * NOISE_M
    reach = mesh.TRIM_SPACINGS * np.median(mesh.local_spacing(xyz))
    assert _distance_to_truth(v).max() < 2 * reach
    true_area = GROUND * GROUND + GROUND * FACADE_H
    # trimmed to where the points are: no closed hull (the Poisson box would be ~10x)
    assert 0.9 * true_area < res.area_m2 < 1.1 * true_area
    assert res.trimmed_vertices > 0
    assert res.colours is not None and res.colours.shape == res.vertices.shape
    # colours follow the points': the facade's top is redder than the ground
    top = v[:, 2] > 6.0
    assert res.colours[top, 0].mean() > res.colours[v[:, 2] < 0.5, 0].mean() + 60
    assert res.triangles.shape[1] == 3 and res.triangles.max() < len(res.vertices)


def test_normals_turn_toward_the_nearest_camera():
    p = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    n = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]])
    cams = np.array([[0.0, 0.0, 5.0], [10.0, 0.0, -5.0]])
    out = mesh.orient_to_cameras(p, n, cams)
    assert np.allclose(out, [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])


def test_depth_follows_the_spacing(rng):
    coarse = rng.uniform(0, 100.0, (2000, 3))
    fine = rng.uniform(0, 10.0, (20000, 3))
    d_coarse = mesh.poisson_depth(coarse, mesh.local_spacing(coarse))
    d_fine = mesh.poisson_depth(fine, mesh.local_spacing(fine))
    assert mesh.MIN_DEPTH <= d_coarse <= d_fine <= mesh.MAX_DEPTH
    # the finest cell is no wider than DEPTH_CELL_SPACINGS median spacings (unless clipped)
    sp = mesh.local_spacing(fine)
    cell = 1.1 * np.ptp(fine, axis=0).max() / 2 ** d_fine
    assert cell <= mesh.DEPTH_CELL_SPACINGS * np.median(sp) or d_fine == mesh.MAX_DEPTH


def test_mesh_refuses_what_it_cannot_mesh(rng):
    with pytest.raises(BadInputError, match="100 or more"):
        mesh.mesh_cloud(rng.normal(size=(50, 3)), None, np.zeros((1, 3)), ORIGIN)
    with pytest.raises(BadInputError, match="no cameras"):
        mesh.mesh_cloud(rng.normal(size=(500, 3)), None, np.zeros((0, 3)), ORIGIN)


def test_mesh_ply_round_trip(tmp_path, rng):
    import open3d as o3d

    xyz = rng.normal(0.0, 100.0, (50, 3))
    rgb = rng.integers(0, 256, (50, 3)).astype(np.uint8)
    tri = rng.integers(0, 50, (80, 3)).astype(np.int32)
    path = tmp_path / "m.ply"
    ply.write_mesh_ply(path, xyz, rgb, tri, ORIGIN)
    x2, c2, t2, o2 = ply.read_mesh_ply(path)
    assert np.array_equal(x2, xyz) and np.array_equal(c2, rgb) and np.array_equal(t2, tri)
    assert o2 == pytest.approx(ORIGIN)
    assert np.array_equal(ply.read_ply(path)[0], xyz)  # the vertices read as a cloud
    other = o3d.io.read_triangle_mesh(str(path))  # another reader agrees
    assert np.allclose(np.asarray(other.vertices), xyz)
    assert np.array_equal(np.asarray(other.triangles), tri)
    with pytest.raises(ValueError, match="do not exist"):
        ply.write_mesh_ply(path, xyz, rgb, tri + 50, ORIGIN)
    cloud = tmp_path / "c.ply"
    ply.write_ply(cloud, xyz, rgb, ORIGIN)
    with pytest.raises(BadInputError, match="no 'face' element"):
        ply.read_mesh_ply(cloud)


def test_fusemap_mesh_command(street_out, capsys):
    assert main(["view", str(street_out), "--mesh", "--png", str(street_out / "x.png")]) \
        == EXIT_USAGE  # no mesh yet: says to make one
    assert "fusemap mesh OUT" in capsys.readouterr().err
    assert main(["mesh", str(street_out)]) == EXIT_OK
    out = capsys.readouterr().out
    assert "vertices" in out and "mesh.png" in out
    x, c, t, o = ply.read_mesh_ply(street_out / "mesh.ply")
    assert len(t) > 1000 and o == pytest.approx(ORIGIN)
    img = imread(street_out / "mesh.png")
    assert img.shape[:2] == (1000, 1600)
    assert (np.abs(img[:, :, :3] - 1.0).sum(axis=2) > 0.05).mean() > 0.05  # not blank
    assert main(["mesh", str(street_out / "nothing")]) == EXIT_BAD_INPUT
    assert "no cloud.ply" in capsys.readouterr().err


def test_a_new_cloud_removes_the_stale_mesh(street_out, rng):
    from pipeline.project import Project

    assert main(["mesh", str(street_out), "--no-png"]) == EXIT_OK
    assert (street_out / "mesh.ply").exists()
    project = Project(street_out / "project", street_out)
    project.save_cloud(rng.normal(size=(200, 3)), None, ORIGIN)  # what `fusemap run` does
    assert not (street_out / "mesh.ply").exists()  # made from the old cloud: gone


def test_a_mesh_of_sparse_points_says_so(street_out, capsys):
    import json

    (street_out / "report.json").write_text(json.dumps({"dense": {"enabled": False}}))
    assert main(["mesh", str(street_out), "--no-png"]) == EXIT_OK
    out = capsys.readouterr().out
    assert "sparse points (the dense stage was off)" in out
    (street_out / "report.json").write_text(json.dumps({"dense": {"enabled": True,
                                                                  "points": 60000}}))
    assert main(["mesh", str(street_out), "--no-png"]) == EXIT_OK
    assert "warning" not in capsys.readouterr().out  # a dense cloud: nothing to say
