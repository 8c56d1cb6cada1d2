"""``fusemap mesh OUT``: a coloured triangle mesh of a run's cloud (Poisson surface
reconstruction, Kazhdan et al. 2006, through open3d), written as ``OUT/mesh.ply`` in the cloud's
ENU frame.

Steps, each a standard one:

1. normals from each point's ``NORMAL_NEIGHBOURS`` nearest neighbours (open3d's PCA), turned
   toward the nearest camera of ``cameras.geojson``: the side a photo saw is the outside
   (Poisson needs oriented normals; the sign a PCA gives is arbitrary);
2. screened Poisson reconstruction at an octree depth chosen from the cloud's own spacing
   (:func:`poisson_depth`), colours interpolated from the points;
3. trimming: Poisson closes every surface, so it invents sheets where no point was.  A vertex
   is kept where a point lies within ``TRIM_SPACINGS`` of the local point spacing (the distance
   from its nearest point to that point's ``SPACING_NEIGHBOUR``-th neighbour, at most
   ``MAX_SPACING_MEDIANS`` times the cloud's median), and pieces of fewer than
   ``MIN_COMPONENT_TRIANGLES`` triangles are dropped.

The mesh is as good as the cloud it is made from: its accuracy against the true surface is
measured in ``benchmarks/bench_dense.py --mesh`` (BENCHMARKS.md).
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from pipeline.errors import BadInputError
from pipeline.outputs.ply import write_mesh_ply
from pipeline.outputs.view_scene import load_scene

log = logging.getLogger(__name__)

#: neighbours of a point whose plane gives its normal
NORMAL_NEIGHBOURS = 24
#: the local spacing of a point: the distance to its this-th nearest neighbour
SPACING_NEIGHBOUR = 8
#: a mesh vertex is kept within this many local spacings of a point ...
TRIM_SPACINGS = 2.0
#: ... the local spacing taken as at most this many times the cloud's median (an isolated
#: stray point has a wide one, and Poisson spans sheets between such points)
MAX_SPACING_MEDIANS = 4.0
#: connected pieces with fewer triangles are dropped
MIN_COMPONENT_TRIANGLES = 100
#: the octree's finest cell is about this many median point spacings ...
DEPTH_CELL_SPACINGS = 2.0
#: ... within these depths (each level doubles the resolution and about quadruples the time)
MIN_DEPTH, MAX_DEPTH = 6, 11
#: the fewest points worth meshing
MIN_POINTS = 100
#: threads of open3d's Poisson solver.  More leave a thread pool that stalls open3d's
#: offscreen renderer in the same process (mesh.png hangs), and on 2 cores one thread took as
#: long (the demo walk's 153k points: 3.0 s against 3.1 s)
POISSON_THREADS = 1


@dataclass
class MeshResult:
    """The mesh (ENU metres about ``origin``) and what it took."""

    vertices: NDArray[np.float64]  # (n, 3)
    colours: NDArray[np.uint8] | None  # (n, 3)
    triangles: NDArray[np.int32]  # (m, 3)
    origin: dict[str, float]
    depth: int
    points: int
    trimmed_vertices: int
    area_m2: float
    seconds: float
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        return {"vertices": int(len(self.vertices)), "triangles": int(len(self.triangles)),
                "area_m2": round(self.area_m2, 2), "octree_depth": self.depth,
                "cloud_points": self.points, "trimmed_vertices": self.trimmed_vertices,
                "seconds": round(self.seconds, 2), "warnings": list(self.warnings)}


def sparse_cloud_warning(report_path: Path) -> str | None:
    """A warning when the run's report.json says cloud.ply holds SfM's sparse points (the dense
    stage off, failed or empty): a mesh of those is coarse blobs, not the surface."""
    try:
        part = json.loads(report_path.read_text(encoding="utf-8")).get("dense") or {}
    except (OSError, ValueError):
        return None  # no report (a cloud from elsewhere): nothing to say
    if part.get("enabled") and part.get("points"):
        return None
    why = "the dense stage was off" if not part.get("enabled") else "the dense stage made none"
    return (f"cloud.ply holds SfM's sparse points ({why}): the mesh is coarse; run with "
            "[dense] enabled = true for a dense cloud first")


def local_spacing(xyz: NDArray[np.float64], tree: cKDTree | None = None) -> NDArray[np.float64]:
    """Each point's distance to its ``SPACING_NEIGHBOUR``-th nearest neighbour, m."""
    tree = tree if tree is not None else cKDTree(xyz)
    k = min(SPACING_NEIGHBOUR, len(xyz) - 1)
    return np.asarray(tree.query(xyz, k=k + 1)[0][:, -1], dtype=float)


def area_samples(vertices: NDArray[np.float64], triangles: NDArray[np.int32], n: int,
                 rng: np.random.Generator) -> NDArray[np.float64]:
    """``n`` points spread uniformly over a mesh's area (a triangle drawn by its area, then a
    point uniform on it): what scores a mesh by area rather than by vertex."""
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    k = rng.choice(len(triangles), n, p=area / area.sum())
    r1, r2 = np.sqrt(rng.uniform(size=(n, 1))), rng.uniform(size=(n, 1))
    return (1 - r1) * a[k] + r1 * (1 - r2) * b[k] + r1 * r2 * c[k]


def poisson_depth(xyz: NDArray[np.float64], spacing: NDArray[np.float64]) -> int:
    """The octree depth whose finest cell is about ``DEPTH_CELL_SPACINGS`` median spacings
    across the cloud's bounding cube (open3d's default scale 1.1), within
    [``MIN_DEPTH``, ``MAX_DEPTH``]."""
    extent = float(np.max(np.ptp(xyz, axis=0))) * 1.1
    cell = DEPTH_CELL_SPACINGS * max(float(np.median(spacing)), 1e-9)
    return int(np.clip(math.ceil(math.log2(max(extent / cell, 1.0))), MIN_DEPTH, MAX_DEPTH))


def orient_to_cameras(points: NDArray[np.float64], normals: NDArray[np.float64],
                      cameras: NDArray[np.float64]) -> NDArray[np.float64]:
    """``normals`` flipped where they point away from each point's nearest camera."""
    near = cameras[cKDTree(cameras).query(points)[1]]
    flip = np.einsum("ij,ij->i", normals, near - points) < 0
    out = normals.copy()
    out[flip] *= -1.0
    return out


def mesh_cloud(xyz: NDArray[np.float64], rgb: NDArray[np.uint8] | None,
               cameras: NDArray[np.float64], origin: dict[str, float],
               depth: int | None = None, threads: int = POISSON_THREADS) -> MeshResult:
    """A trimmed Poisson mesh of the cloud ``xyz`` (ENU m) seen from ``cameras`` (ENU m)."""
    import open3d as o3d  # heavy: imported where it is used

    t0 = time.perf_counter()
    xyz = np.asarray(xyz, dtype=float)
    if len(xyz) < MIN_POINTS:
        raise BadInputError(f"the cloud has {len(xyz)} points; a mesh needs {MIN_POINTS} or more",
                            fix="run with the dense stage on ([dense] enabled = true)")
    if len(cameras) == 0:
        raise BadInputError("no cameras to orient the normals toward",
                            fix="mesh a run's output folder, which holds cameras.geojson")
    centre = np.median(xyz, axis=0)  # open3d works in float64, but small numbers are kinder
    p = xyz - centre
    tree = cKDTree(p)
    spacing = local_spacing(p, tree)
    depth = depth if depth is not None else poisson_depth(p, spacing)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(p))
    if rgb is not None:
        pcd.colors = o3d.utility.Vector3dVector(np.asarray(rgb, dtype=float) / 255.0)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(NORMAL_NEIGHBOURS))
    pcd.normals = o3d.utility.Vector3dVector(
        orient_to_cameras(p, np.asarray(pcd.normals), np.asarray(cameras, dtype=float) - centre))
    log.info("Poisson surface: %d points, octree depth %d", len(p), depth)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        mesh, _ = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(
            pcd, depth=depth, n_threads=threads)
    v = np.asarray(mesh.vertices)
    d, j = tree.query(v)
    reach = TRIM_SPACINGS * np.minimum(spacing, MAX_SPACING_MEDIANS * np.median(spacing))
    far = d > reach[j]
    mesh.remove_vertices_by_mask(far)
    if len(mesh.triangles):
        found = mesh.cluster_connected_triangles()
        piece, size = np.asarray(found[0]), np.asarray(found[1])
        mesh.remove_triangles_by_mask(size[piece] < MIN_COMPONENT_TRIANGLES)
        mesh.remove_unreferenced_vertices()
    verts = np.asarray(mesh.vertices) + centre
    colours = (np.clip(np.round(np.asarray(mesh.vertex_colors) * 255.0), 0, 255).astype(np.uint8)
               if rgb is not None and mesh.has_vertex_colors() else None)
    tris = np.asarray(mesh.triangles, dtype=np.int32)
    area = float(mesh.get_surface_area()) if len(tris) else 0.0
    return MeshResult(verts, colours, tris, origin, depth, len(xyz), int(far.sum()), area,
                      time.perf_counter() - t0)


def run(out_dir: Path | str, depth: int | None = None, threads: int = POISSON_THREADS,
        mesh_path: Path | str | None = None) -> MeshResult:
    """Mesh ``OUT/cloud.ply`` seen from ``OUT/cameras.geojson`` and write ``OUT/mesh.ply``
    (or ``mesh_path``), atomically."""
    out_dir = Path(out_dir)
    cloud = out_dir / "cloud.ply"
    if not cloud.exists():
        raise BadInputError("no cloud.ply here", path=str(out_dir),
                            fix="pass a run's output folder (`fusemap run PROJECT` writes it)")
    if not (out_dir / "cameras.geojson").exists():
        raise BadInputError("no cameras.geojson beside cloud.ply", path=str(out_dir),
                            fix="pass a run's output folder (`fusemap run PROJECT` writes it)")
    scene = load_scene(out_dir)
    if scene.origin is None:
        raise BadInputError("the cloud has no ENU origin", path=str(cloud),
                            fix="write it again with `fusemap run`")
    try:
        res = mesh_cloud(scene.xyz_enu_m, scene.rgb, scene.camera_enu_m, scene.origin, depth,
                         threads)
    except BadInputError as e:
        e.path = e.path or str(cloud)
        raise
    sparse = sparse_cloud_warning(out_dir / "report.json")
    if sparse:
        log.warning(sparse)
        res.warnings.append(sparse)
    write_mesh_ply(Path(mesh_path) if mesh_path else out_dir / "mesh.ply", res.vertices,
                   res.colours, res.triangles, res.origin)
    return res
