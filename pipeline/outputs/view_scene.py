"""What the views draw (:mod:`pipeline.outputs.view`): the :class:`Scene` of an output folder
(``cloud.ply`` and the cameras of ``cameras.geojson``, in the cloud's ENU frame), the camera
frusta, sized to the scene (`Scene.frustum_depth_m`), and where a view's camera goes
(:func:`view_setup`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pymap3d
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from pipeline.errors import BadInputError
from pipeline.outputs.geojson import read_cameras_geojson
from pipeline.outputs.ply import read_mesh_ply, read_ply

#: vertical field of view of the perspective view, degrees
PERSPECTIVE_FOV_DEG = 50.0
#: the perspective view looks from the south-west, from above (east, north, up)
PERSPECTIVE_FROM = (-0.55, -1.0, 0.75)
#: margin around the scene's bounds, as a fraction of them
VIEW_MARGIN = 0.08
#: per-axis percentile of the cloud left out of the view's bounds at each end (outliers: a
#: sparse SfM cloud has stray points tens of metres out), for clouds of BOUNDS_MIN_POINTS+
BOUNDS_PERCENTILE = 2.0
BOUNDS_MIN_POINTS = 200
#: the view is fitted to at most this many cloud points
MAX_FIT_POINTS = 100_000
#: the side view looks across the cameras' long horizontal axis (`Scene.side_bearing_deg`) once
#: their spread along it is this many times that across it; else (or without two cameras) it
#: looks north
SIDE_AXIS_MIN_RATIO = 1.5
#: camera frustum depth (`Scene.frustum_depth_m`): at most these fractions of the cloud's
#: robust extent (the diagonal of its FRUSTUM_CLOUD_PERCENTILE..100-FRUSTUM_CLOUD_PERCENTILE
#: box) and of the cameras' spread (the diagonal of their centres' box) ...
FRUSTUM_CLOUD_FRACTION = 0.05
FRUSTUM_SPREAD_FRACTION = 0.1
FRUSTUM_CLOUD_PERCENTILE = 2.0
#: ... and of the median distance between neighbouring cameras, so that neighbouring frusta
#: (base width 1.07 x the depth) do not overlap ...
FRUSTUM_SPACING_FRACTION = 0.35
#: ... but at least this fraction of the larger of the two extents, so that they stay visible
FRUSTUM_MIN_FRACTION = 0.004
#: frustum aspect (width / height) and half-angle tangent of its height
FRUSTUM_ASPECT = 4.0 / 3.0
FRUSTUM_TAN_HALF_HEIGHT = 0.4


@dataclass
class Scene:
    """What to draw, in ENU metres about ``origin``."""

    xyz_enu_m: NDArray[np.float64]  # (n, 3) cloud points
    rgb: NDArray[np.uint8] | None  # (n, 3) or None
    camera_enu_m: NDArray[np.float64]  # (m, 3) camera centres, in time order
    world_from_camera: NDArray[np.float64]  # (m, 3, 3), COLMAP camera axes
    origin: dict[str, float] | None
    #: (k, 3) indices into ``xyz_enu_m`` when the scene is a mesh (its vertices), else None
    triangles: NDArray[np.int32] | None = None

    def bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(min, max) corners of the camera centres and of the cloud without its outliers (the
        ``BOUNDS_PERCENTILE`` tails on each axis are left out of clouds of ``BOUNDS_MIN_POINTS``
        or more)."""
        parts = [self.camera_enu_m]
        if len(self.xyz_enu_m) >= BOUNDS_MIN_POINTS:
            parts.append(np.percentile(self.xyz_enu_m, [BOUNDS_PERCENTILE,
                                                        100 - BOUNDS_PERCENTILE], axis=0))
        else:
            parts.append(self.xyz_enu_m)
        pts = np.vstack(parts)
        if pts.shape[0] == 0:
            return np.zeros(3), np.zeros(3)
        return pts.min(axis=0), pts.max(axis=0)

    def cloud_extent_m(self) -> float:
        """The cloud's robust extent: the diagonal of its box without the
        ``FRUSTUM_CLOUD_PERCENTILE`` tails on each axis (clouds of 50+ points; at most
        ``MAX_FIT_POINTS``, evenly strided, are looked at); 0 without a cloud."""
        xyz = self.xyz_enu_m[::max(1, len(self.xyz_enu_m) // MAX_FIT_POINTS)]
        if len(xyz) == 0:
            return 0.0
        if len(xyz) >= 50:
            lo, hi = np.percentile(xyz, [FRUSTUM_CLOUD_PERCENTILE,
                                         100 - FRUSTUM_CLOUD_PERCENTILE], axis=0)
        else:
            lo, hi = xyz.min(axis=0), xyz.max(axis=0)
        return float(np.linalg.norm(hi - lo))

    def camera_spread_m(self) -> float:
        """The diagonal of the camera centres' box (0 for fewer than two cameras)."""
        cam = self.camera_enu_m
        return float(np.linalg.norm(np.ptp(cam, axis=0))) if len(cam) > 1 else 0.0

    def camera_spacing_m(self) -> float:
        """The median distance from a camera to its nearest neighbour, cameras at the same
        place left out (0 when no two cameras are apart)."""
        cam = self.camera_enu_m
        if len(cam) < 2:
            return 0.0
        dist, _ = cKDTree(cam).query(cam, k=2)
        d = dist[:, 1]
        d = d[d > 1e-9 * self.camera_spread_m()]
        return float(np.median(d)) if len(d) else 0.0

    def frustum_depth_m(self) -> float:
        """How deep the camera frusta are drawn, sized to the scene so that they never swamp
        the cloud: the least of ``FRUSTUM_CLOUD_FRACTION`` of the cloud's robust extent,
        ``FRUSTUM_SPREAD_FRACTION`` of the cameras' spread and ``FRUSTUM_SPACING_FRACTION`` of
        their spacing (the terms that are not 0), but at least ``FRUSTUM_MIN_FRACTION`` of the
        larger extent.  Scales with the scene: the same scene in millimetres or kilometres
        looks the same."""
        cloud, spread = self.cloud_extent_m(), self.camera_spread_m()
        terms = [f * x for f, x in ((FRUSTUM_CLOUD_FRACTION, cloud),
                                    (FRUSTUM_SPREAD_FRACTION, spread),
                                    (FRUSTUM_SPACING_FRACTION, self.camera_spacing_m()))
                 if x > 0]
        if not terms:  # one camera and no cloud: nothing to compare it with
            return 1.0
        return max(min(terms), FRUSTUM_MIN_FRACTION * max(cloud, spread))

    def side_bearing_deg(self) -> float:
        """Where the side view looks, degrees clockwise from north in (-90, 90]: across the
        camera centres' long horizontal axis (their principal axis, once their spread along
        it is ``SIDE_AXIS_MIN_RATIO`` times that across), the northward of the two ways; 0
        (north) when the cameras have no long axis.  A street walked north-south is seen along
        its length, not end on.  Whole degrees, so that the label and the view agree."""
        cam = self.camera_enu_m[:, :2]
        if len(cam) < 2:
            return 0.0
        evals, evecs = np.linalg.eigh(np.cov((cam - cam.mean(axis=0)).T))
        if evals[0] <= 0 and evals[1] <= 0:
            return 0.0
        if evals[1] < SIDE_AXIS_MIN_RATIO**2 * max(evals[0], 0.0):
            return 0.0
        a_e, a_n = evecs[:, 1]  # the long axis (east, north)
        look_e, look_n = -a_n, a_e  # across it
        if look_n < 0 or (look_n == 0 and look_e < 0):
            look_e, look_n = -look_e, -look_n
        b = float(round(math.degrees(math.atan2(look_e, look_n))))
        return 90.0 if b <= -90.0 else b + 0.0

    def fit_points(self) -> NDArray[np.float64]:
        """What the view must show: cloud points within ``bounds()`` (at most ``MAX_FIT_POINTS``,
        evenly strided) and every frustum vertex."""
        lo, hi = self.bounds()
        xyz = self.xyz_enu_m[::max(1, len(self.xyz_enu_m) // MAX_FIT_POINTS)]
        xyz = xyz[np.all((xyz >= lo) & (xyz <= hi), axis=1)]
        verts, _ = frustum_lines(self.camera_enu_m, self.world_from_camera,
                                  self.frustum_depth_m())
        pts = np.vstack([xyz, verts])
        return pts if len(pts) else np.zeros((1, 3))


def _sources(source: Path | str | Sequence[Path | str], cloud_name: str = "cloud.ply"
             ) -> tuple[Path | None, Path | None]:
    """(cloud.ply, cameras.geojson) from an output folder or a list of files."""
    items = [source] if isinstance(source, str | Path) else list(source)
    cloud = cameras = None
    for item in map(Path, items):
        if item.is_dir():
            c, g = item / cloud_name, item / "cameras.geojson"
            cloud = c if c.exists() else cloud
            cameras = g if g.exists() else cameras
        elif item.suffix.lower() == ".ply":
            cloud = item
        elif item.suffix.lower() in (".geojson", ".json"):
            cameras = item
        else:
            raise BadInputError("not a cloud (.ply) or cameras (.geojson) file or a folder",
                                path=str(item), fix="pass the out/ folder or its cloud.ply")
    if cloud is None and cameras is None:
        raise BadInputError("nothing to show: no cloud.ply or cameras.geojson", path=str(items[0]),
                            fix="run the pipeline first, or pass the files themselves")
    return cloud, cameras


def load_scene(source: Path | str | Sequence[Path | str], mesh: bool = False) -> Scene:
    """Read the cloud and the cameras of an output folder (or of the files given); with
    ``mesh``, the folder's ``mesh.ply`` (or the .ply given) as a triangle mesh instead."""
    cloud, cameras = _sources(source, "mesh.ply" if mesh else "cloud.ply")
    if mesh and cloud is None:
        raise BadInputError("no mesh.ply to show", path=str(Path(
            source if isinstance(source, str | Path) else list(source)[0])),
            fix="make it first with `fusemap mesh OUT`")
    triangles = None
    if cloud is None:
        xyz, rgb, origin = np.zeros((0, 3)), None, None
    elif mesh:
        xyz, rgb, triangles, origin = read_mesh_ply(cloud)
    else:
        xyz, rgb, origin = read_ply(cloud)
    cam = np.zeros((0, 3))
    R = np.zeros((0, 3, 3))
    if cameras is not None:
        g = read_cameras_geojson(cameras)
        if origin is None:
            if cloud is not None:
                raise BadInputError("the cloud has no enu_origin comment, so the cameras cannot "
                                    "be placed in its frame", path=str(cloud),
                                    fix="write the cloud with pipeline.outputs.ply.write_ply")
            origin = g["enu_origin"]
        if origin is None and len(g["names"]):
            origin = {"lat_deg": float(g["lat_deg"][0]), "lon_deg": float(g["lon_deg"][0]),
                      "h_m": float(g["h_m"][0])}
        if len(g["names"]):
            e, n, u = pymap3d.geodetic2enu(g["lat_deg"], g["lon_deg"], g["h_m"],
                                           origin["lat_deg"], origin["lon_deg"], origin["h_m"])
            order = np.argsort(g["t_unix_s"], kind="stable")
            cam = np.column_stack([e, n, u])[order]
            R = g["world_from_camera"][order]
    return Scene(xyz, rgb, cam, R, origin, triangles)


# --- geometry ------------------------------------------------------------------------------------

#: a mesh drawn as points (`shaded_samples`) is lit by a sun from the south-west, above: the
#: direction toward it (ENU); the share of light every face gets whichever way it faces
MESH_SUN_TOWARD = (-0.45, -0.55, 0.70)
MESH_AMBIENT = 0.35


def shaded_samples(scene: Scene) -> Scene:
    """A mesh scene as a cloud that draws like its shaded surface: the vertices and each
    triangle's centroid, coloured by the vertex colours (grey without) times Lambert shading
    (``MESH_AMBIENT`` plus the rest by the cosine to ``MESH_SUN_TOWARD``, two-sided)."""
    if scene.triangles is None:
        return scene
    v, tri = scene.xyz_enu_m, scene.triangles
    face_n = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    vert_n = np.zeros_like(v)
    for k in range(3):  # area-weighted vertex normals
        np.add.at(vert_n, tri[:, k], face_n)
    sun = np.asarray(MESH_SUN_TOWARD) / np.linalg.norm(MESH_SUN_TOWARD)

    def light(n: NDArray[np.float64]) -> NDArray[np.float64]:
        cos = np.abs(n @ sun) / np.maximum(np.linalg.norm(n, axis=1), 1e-30)
        return MESH_AMBIENT + (1.0 - MESH_AMBIENT) * cos

    base = (scene.rgb.astype(float) if scene.rgb is not None
            else np.full(v.shape, 200.0))
    xyz = np.vstack([v, v[tri].mean(axis=1)])
    rgb = np.vstack([base * light(vert_n)[:, None],
                     base[tri].mean(axis=1) * light(face_n)[:, None]])
    return replace(scene, xyz_enu_m=xyz, rgb=np.clip(np.round(rgb), 0, 255).astype(
        np.uint8), triangles=None)


def frustum_lines(centres: NDArray[np.float64], world_from_camera: NDArray[np.float64],
                   depth_m: float) -> tuple[NDArray[np.float64], NDArray[np.int32]]:
    """Vertices and index pairs of one pyramid per camera: apex at the centre, base ``depth_m``
    along the camera's +z (COLMAP: x right, y down, z forward), with a tick on the base's top
    edge (camera -y) so that up is visible."""
    h = depth_m * FRUSTUM_TAN_HALF_HEIGHT
    w = h * FRUSTUM_ASPECT
    corners_cam = np.array([[0.0, 0.0, 0.0], [-w, -h, depth_m], [w, -h, depth_m],
                            [w, h, depth_m], [-w, h, depth_m], [0.0, -1.5 * h, depth_m]])
    edges = np.array([[0, 1], [0, 2], [0, 3], [0, 4], [1, 2], [2, 3], [3, 4], [4, 1],
                      [1, 5], [5, 2]], dtype=np.int32)
    # p_world = C + R_world_from_camera p_camera
    verts = centres[:, None, :] + np.einsum("mij,kj->mki", world_from_camera, corners_cam)
    idx = edges[None, :, :] + (np.arange(len(centres)) * len(corners_cam))[:, None, None]
    return verts.reshape(-1, 3), idx.reshape(-1, 2).astype(np.int32)


def point_colours(scene: Scene) -> NDArray[np.float64]:
    """Point colours 0..1: the cloud's own, or height-coloured (viridis) when it has none."""
    if scene.rgb is not None:
        return scene.rgb.astype(np.float64) / 255.0
    from matplotlib import colormaps  # heavy: only for a cloud without colours

    z = scene.xyz_enu_m[:, 2]
    span = float(np.ptp(z)) if z.size else 0.0
    t = (z - z.min()) / span if span > 0 else np.full(z.shape, 0.5)
    return colormaps["viridis"](t)[:, :3]


def bearing_words(bearing_deg: float) -> str:
    """A bearing (degrees clockwise from north) as a surveyor writes it: "north", "east",
    "N 25° W", "S 40° E"."""
    b = (float(bearing_deg) + 180.0) % 360.0 - 180.0  # (-180, 180]
    b = 180.0 if b == -180.0 else b
    named = {0.0: "north", 90.0: "east", 180.0: "south", -90.0: "west"}
    if round(b) in named:
        return named[round(b)]
    ns, off = ("N", b) if abs(b) < 90 else ("S", 180.0 - b if b > 0 else -180.0 - b)
    return f"{ns} {abs(off):.0f}° {'E' if (b > 0) else 'W'}"


def axis_words(bearing_deg: float) -> str:
    """A horizontal plot axis pointing toward a bearing: "east (m)", "toward N 65° E (m)"."""
    w = bearing_words(bearing_deg)
    return f"{w} (m)" if " " not in w else f"toward {w} (m)"


def side_axes(bearing_deg: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The side view's look direction and its image's right (ENU unit vectors) for a look
    bearing in degrees clockwise from north: right = look x up (east when looking north)."""
    b = math.radians(bearing_deg)
    look = np.array([math.sin(b), math.cos(b), 0.0])
    return look, np.cross(look, [0.0, 0.0, 1.0])


def view_axes(view: str, side_bearing_deg: float = 0.0
              ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """An orthographic view's image right and up (ENU unit vectors): east and north for
    "top", the side view's right (`side_axes`) and up for "side"."""
    if view == "top":
        return np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    return side_axes(side_bearing_deg)[1], np.array([0.0, 0.0, 1.0])


@dataclass
class ViewSetup:
    """A camera for the scene: ``eye`` looks at ``centre`` with ``up``; perspective with
    ``fov_v_deg``, or orthographic (``fov_v_deg`` 0) showing ``half_h`` metres either side."""

    centre: NDArray[np.float64]
    eye: NDArray[np.float64]
    up: NDArray[np.float64]
    fov_v_deg: float
    half_h: float
    near: float
    far: float

    def line_width(self, px: float) -> float:
        """open3d 0.20's ``unlitLine`` draws ``line_width * P[1][1] / 2`` pixels wide (P the
        projection; measured), not ``line_width``: the value that gives ``px`` pixels."""
        if self.fov_v_deg > 0:
            return px * 2.0 * math.tan(math.radians(self.fov_v_deg) / 2)  # P11 = 1/tan(fov/2)
        return px * 2.0 * self.half_h  # P11 = 1 / half_h


def view_setup(points: NDArray[np.float64], view: str, aspect: float,
               side_bearing_deg: float = 0.0) -> ViewSetup:
    """Camera placement for ``points`` (k, 3) (the scene, already shifted near the origin).

    "perspective" looks at the centre of their box from ``PERSPECTIVE_FROM`` and comes as close
    as it can with every point in the frame; "top" and "side" are orthographic and fit the box's
    footprint, the side view looking toward ``side_bearing_deg`` (degrees clockwise from north;
    `Scene.side_bearing_deg`). ``VIEW_MARGIN`` is left free around it."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre = (lo + hi) / 2
    half = np.maximum((hi - lo) / 2, 1e-3) * (1 + VIEW_MARGIN)
    if view == "perspective":
        tan_v = math.tan(math.radians(PERSPECTIVE_FOV_DEG) / 2)
        tan_h = tan_v * aspect
        d = np.asarray(PERSPECTIVE_FROM) / np.linalg.norm(PERSPECTIVE_FROM)  # toward the eye
        right = np.cross(-d, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, -d)
        m = 1 + VIEW_MARGIN
        for step in range(3):  # fit; slide the view across to centre the points; fit again
            p = points - centre
            x, y, z = p @ right, p @ up, p @ d
            # a point (x, y) across and z toward the eye fits once dist - z >= |x| / tan_h, ...
            dist = float(np.max(z + np.maximum(np.abs(x) * m / tan_h, np.abs(y) * m / tan_v)))
            depth = dist - z
            if step == 2:
                break
            u, v = x / depth, y / depth  # image-plane coordinates (tangents of view angles)
            centre = centre + dist * ((u.max() + u.min()) / 2 * right
                                      + (v.max() + v.min()) / 2 * up)
        return ViewSetup(centre, centre + dist * d, np.array([0.0, 0.0, 1.0]),
                          PERSPECTIVE_FOV_DEG, 0.0, max(float(depth.min()) * 0.5, 1e-3),
                          float(depth.max()) * 1.5 + 1.0)
    if view == "top":  # looking down, north up the image
        across, along, depth = half[0], half[1], half[2]
        toward_eye, up = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
    else:  # "side": looking toward the bearing, up up the image
        look, right = side_axes(side_bearing_deg)
        x, y = points @ right, points @ look
        m = 1 + VIEW_MARGIN
        across = max(float(np.ptp(x)) / 2, 1e-3) * m
        along = half[2]
        depth = max(float(np.ptp(y)) / 2, 1e-3) * m
        centre = ((x.max() + x.min()) / 2 * right + (y.max() + y.min()) / 2 * look
                  + np.array([0.0, 0.0, centre[2]]))
        toward_eye, up = -look, np.array([0.0, 0.0, 1.0])
    dist = 2 * depth + 1.0
    return ViewSetup(centre, centre + dist * toward_eye, up, 0.0, max(along, across / aspect),
                      dist - depth - 0.5, dist + depth + 0.5)
