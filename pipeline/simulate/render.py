"""Photos of a synthetic, textured street seen by a simulated phone's rear camera.

The scene is a set of textured rectangles in ENU metres: a ground plane ``ground_u_m`` below the
phone and building facades (vertical rectangles) along both sides of the trajectory, kept clear of
the path.  Every surface carries a procedural, non-repeating texture evaluated where each ray
lands (:mod:`pipeline.simulate.texture`), Lambert-shaded and fogged with distance.

Camera: pinhole, focal ``focal_px``, principal point at the image centre, COLMAP conventions (x
right, y down, z forward; pixel (i, j) covers [i, i + 1) x [j, j + 1), so its centre is at
(i + 0.5, j + 0.5)).  ``world_from_camera`` has the camera axes in ENU as its columns.  The phone's
rear camera is ``CAMERA_FROM_DEVICE``: camera x = device x, camera y = -device y, camera z =
-device z (the Android device frame: x right, y up the screen, z out of the screen).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from fusion_core.rotation import exp_so3, interpolate_rotations
from pipeline.simulate.texture import texture_grey

#: rows = the rear camera's axes (x right, y down, z forward) in device coordinates
CAMERA_FROM_DEVICE = np.diag([1.0, -1.0, -1.0])

_NEAR_M = 0.05  # rays hit nothing closer than this depth, m
_SKY_HORIZON_RGB = np.array([205.0, 215.0, 225.0], dtype=np.float32)
_SKY_ZENITH_RGB = np.array([95.0, 140.0, 205.0], dtype=np.float32)
_FOG_RGB = np.array([190.0, 196.0, 204.0], dtype=np.float32)
_SUN_ENU = np.array([0.45, -0.35, 0.82]) / np.linalg.norm([0.45, -0.35, 0.82])


@dataclass
class SceneOptions:
    """The synthetic scene and camera (``render`` and ``build_scene``)."""

    seed: int = 0  # random seed of the layout, the textures and the sensor noise
    width: int = 640  # image width, px
    height: int = 480  # image height, px
    focal_px: float = 500.0  # pinhole focal length, px; principal point at the image centre
    extent_m: float = 200.0  # half-size of the ground plane around the trajectory, m
    ground_u_m: float = -1.4  # ENU up of the ground (the phone is held ~1.4 m above it), m
    facade_offset_m: tuple[float, float] = (4.0, 8.0)  # facade distance from the path, m
    facade_height_m: tuple[float, float] = (6.0, 15.0)  # facade height range, m
    facade_width_m: tuple[float, float] = (6.0, 15.0)  # facade width range along the path, m
    facade_gap_m: tuple[float, float] = (0.5, 4.0)  # gap between neighbouring facades, m
    clearance_m: float = 3.0  # least horizontal distance of any facade from the path, m
    fog_m: float = 70.0  # fog: a surface keeps exp(-distance / fog_m) of its contrast, m
    noise_sigma_dn: float = 1.5  # one-sigma sensor noise, 8-bit digital numbers

    def intrinsics(self) -> NDArray[np.float64]:
        """K, the 3x3 pinhole calibration matrix (COLMAP pixel convention)."""
        return np.array([[self.focal_px, 0.0, self.width / 2.0],
                         [0.0, self.focal_px, self.height / 2.0],
                         [0.0, 0.0, 1.0]])


@dataclass
class Plane:
    """A textured rectangle: origin + a * axis_a + b * axis_b for 0 <= a <= size_a_m,
    0 <= b <= size_b_m (ENU metres; the axes are orthonormal)."""

    origin_enu_m: NDArray[np.float64]
    axis_a: NDArray[np.float64]
    axis_b: NDArray[np.float64]
    size_a_m: float
    size_b_m: float
    seed: int  # texture seed (32 bit)
    tint_rgb: NDArray[np.float32]  # albedo colour, 0..1 per channel
    kind: str = "facade"  # ground | facade

    @property
    def normal(self) -> NDArray[np.float64]:
        return np.cross(self.axis_a, self.axis_b)

    def corners_enu_m(self) -> NDArray[np.float64]:
        a, b = self.axis_a * self.size_a_m, self.axis_b * self.size_b_m
        o = self.origin_enu_m
        return np.array([o, o + a, o + a + b, o + b])

    def closest_point(self, p_enu_m: NDArray[np.float64]) -> NDArray[np.float64]:
        r = p_enu_m - self.origin_enu_m
        a = np.clip(r @ self.axis_a, 0.0, self.size_a_m)
        b = np.clip(r @ self.axis_b, 0.0, self.size_b_m)
        return self.origin_enu_m + a * self.axis_a + b * self.axis_b


@dataclass
class Marker:
    """A flat-coloured disc painted on whatever surface lies within radius_m of centre_enu_m
    (for tests of the projection)."""

    centre_enu_m: NDArray[np.float64]
    radius_m: float
    rgb: tuple[int, int, int] = (255, 0, 255)


@dataclass
class Scene:
    """Textured rectangles (the ground first) and optional markers, in ENU metres."""

    planes: list[Plane]
    markers: list[Marker] = field(default_factory=list)
    seed: int = 0

    @property
    def facades(self) -> list[Plane]:
        return [p for p in self.planes if p.kind == "facade"]


# ------------------------------------------------------------------------------------ layout
def _path_by_arc_length(traj_enu_m: NDArray[np.float64], step_m: float, extend_back_m: float,
                        extend_ahead_m: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Horizontal path resampled every step_m, extended straight at both ends; returns the
    points (M, 2) and unit tangents (M, 2)."""
    xy = np.asarray(traj_enu_m, dtype=float)[:, :2]
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], np.diff(s) > 1e-9])
    s, xy = s[keep], xy[keep]
    if s[-1] < 2 * step_m:  # (nearly) standing still: any heading will do
        tangent = np.array([1.0, 0.0])
        mid = xy.mean(axis=0)
        xy = np.array([mid - tangent * step_m, mid + tangent * step_m])
        s = np.array([0.0, 2 * step_m])
    si = np.arange(0.0, s[-1] + 1e-9, step_m)
    pts = np.column_stack([np.interp(si, s, xy[:, 0]), np.interp(si, s, xy[:, 1])])
    look = max(1, int(round(1.0 / step_m)))  # tangents over ~1 m
    t0 = pts[min(look, len(pts) - 1)] - pts[0]
    t1 = pts[-1] - pts[max(0, len(pts) - 1 - look)]
    t0, t1 = t0 / np.linalg.norm(t0), t1 / np.linalg.norm(t1)
    back = pts[0] - t0 * np.arange(extend_back_m, 0.0, -step_m)[:, None]
    ahead = pts[-1] + t1 * np.arange(step_m, extend_ahead_m + 1e-9, step_m)[:, None]
    pts = np.concatenate([back, pts, ahead])
    tan = np.gradient(pts, axis=0)
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)
    return pts, tan


def _point_segment_distance(p: NDArray[np.float64], a: NDArray[np.float64],
                            b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Distances of points p (M, 2) to the segment a-b (2,)."""
    ab = b - a
    w = np.clip(((p - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(p - (a + w[:, None] * ab), axis=1)


def build_scene(traj_enu_m: ArrayLike, options: SceneOptions) -> Scene:
    """A street around a trajectory: the ground and facades on both sides of the path.

    Parameters
    ----------
    traj_enu_m : (N, 3) positions of the phone along its path, ENU metres (any sampling; only the
        horizontal path is used).
    options : the scene options; the layout and textures are deterministic in ``options.seed``.

    Facades are vertical rectangles ``facade_offset_m`` from the path, placed one after another
    along each side with gaps; a candidate that comes within ``clearance_m`` (horizontally) of
    the path or within 0.5 m of an earlier facade is shortened once and otherwise dropped, so no
    facade blocks the path (at turns the outer facades stop short of the crossing street).
    """
    traj = np.asarray(traj_enu_m, dtype=float)
    if traj.ndim != 2 or traj.shape[1] != 3 or len(traj) < 1:
        raise ValueError(f"traj_enu_m must have shape (N, 3) with N >= 1, got {traj.shape}")
    if options.extent_m <= 0 or options.focal_px <= 0 or options.width < 2 or options.height < 2:
        raise ValueError("need extent_m > 0, focal_px > 0, width >= 2 and height >= 2")
    rng = np.random.default_rng(options.seed)
    step = 0.5
    pts, tan = _path_by_arc_length(traj, step, extend_back_m=20.0, extend_ahead_m=40.0)
    s_total = step * (len(pts) - 1)
    g = options.ground_u_m
    lo = traj[:, :2].min(axis=0) - options.extent_m
    hi = traj[:, :2].max(axis=0) + options.extent_m
    ground = Plane(np.array([lo[0], lo[1], g]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]),
                   float(hi[0] - lo[0]), float(hi[1] - lo[1]),
                   seed=int(rng.integers(2**32)), tint_rgb=np.array([0.62, 0.58, 0.52],
                                                                   dtype=np.float32),
                   kind="ground")
    planes = [ground]
    segments: list[tuple[NDArray[np.float64], NDArray[np.float64]]] = []
    for side in (1.0, -1.0):  # left, right of the direction of travel
        s = float(rng.uniform(0.0, 3.0))
        while s < s_total:
            width = float(rng.uniform(*options.facade_width_m))
            gap = float(rng.uniform(*options.facade_gap_m))
            offset = float(rng.uniform(*options.facade_offset_m))
            height = float(rng.uniform(*options.facade_height_m))
            placed = None
            for w in (width, width / 2.0):
                k = min(int(round((s + w / 2.0) / step)), len(pts) - 1)
                t = tan[k]
                left = np.array([-t[1], t[0]])
                centre = pts[k] + side * offset * left
                a, b = centre - t * w / 2.0, centre + t * w / 2.0
                if _point_segment_distance(pts, a, b).min() < options.clearance_m:
                    continue
                probe = a + np.linspace(0.0, 1.0, max(2, int(w / 0.25)))[:, None] * (b - a)
                if any(_point_segment_distance(probe, p, q).min() < 0.5 for p, q in segments):
                    continue
                placed = (a, b, w)
                break
            if placed is None:
                s += 2.0
                continue
            a, b, w = placed
            segments.append((a, b))
            axis = np.array([*(b - a) / w, 0.0])
            tint = np.clip(rng.uniform(0.45, 0.95, 3) * rng.uniform(0.8, 1.1), 0.3, 1.0)
            planes.append(Plane(np.array([a[0], a[1], g]), axis, np.array([0.0, 0.0, 1.0]),
                                w, height, seed=int(rng.integers(2**32)),
                                tint_rgb=tint.astype(np.float32), kind="facade"))
            s += w + gap
    return Scene(planes=planes, seed=options.seed)


# ------------------------------------------------------------------------------- ray casting
def _visible_window(corners_cam: NDArray[np.float64], options: SceneOptions
                    ) -> tuple[int, int, int, int] | None:
    """Pixel window (row0, row1, col0, col1) that holds the image of a convex polygon (camera
    coordinates), clipped to the part in front of the near plane; None when nothing shows."""
    pts = []
    n = len(corners_cam)
    for i in range(n):  # Sutherland-Hodgman against z >= near
        p, q = corners_cam[i], corners_cam[(i + 1) % n]
        if p[2] >= _NEAR_M:
            pts.append(p)
        if (p[2] >= _NEAR_M) != (q[2] >= _NEAR_M):
            pts.append(p + (_NEAR_M - p[2]) / (q[2] - p[2]) * (q - p))
    if not pts:
        return None
    P = np.array(pts)
    f, W, H = options.focal_px, options.width, options.height
    u = f * P[:, 0] / P[:, 2] + W / 2.0
    v = f * P[:, 1] / P[:, 2] + H / 2.0
    c0, c1 = max(0, int(np.floor(u.min())) - 1), min(W, int(np.ceil(u.max())) + 1)
    r0, r1 = max(0, int(np.floor(v.min())) - 1), min(H, int(np.ceil(v.max())) + 1)
    if c0 >= c1 or r0 >= r1:
        return None
    return r0, r1, c0, c1


@dataclass
class _PlaneView:
    """A plane as one camera sees it: its pixel window and the dot products of its normal and
    axes with the camera-frame rays, d_c = (x, y, 1)."""

    index: int
    window: tuple[int, int, int, int]
    normal_cam: NDArray[np.float32]  # R^T n
    axis_a_cam: NDArray[np.float32]
    axis_b_cam: NDArray[np.float32]
    numerator: np.float32  # n . (p0 - c)
    a0: np.float32  # a . (c - p0)
    b0: np.float32


def _plane_views(scene: Scene, R: NDArray[np.float64], c: NDArray[np.float64],
                 options: SceneOptions) -> list[_PlaneView]:
    horizon = 6.0 * options.fog_m  # beyond this the fog leaves < 0.3 % of a surface
    views = []
    for k, pl in enumerate(scene.planes):
        if np.linalg.norm(pl.closest_point(c) - c) > horizon:
            continue
        window = _visible_window((pl.corners_enu_m() - c) @ R, options)
        if window is None:
            continue
        r = c - pl.origin_enu_m
        views.append(_PlaneView(k, window, (R.T @ pl.normal).astype(np.float32),
                                (R.T @ pl.axis_a).astype(np.float32),
                                (R.T @ pl.axis_b).astype(np.float32),
                                np.float32(-(pl.normal @ r)), np.float32(pl.axis_a @ r),
                                np.float32(pl.axis_b @ r)))
    return views


def _render_band(scene: Scene, views: list[_PlaneView], R: NDArray[np.float64],
                 c: NDArray[np.float64], xs: NDArray[np.float32], ys: NDArray[np.float32],
                 row0: int, options: SceneOptions) -> NDArray[np.float32]:
    """Rows row0 .. row0 + len(ys) of the image, float RGB."""
    h, W, f = ys.size, xs.size, options.focal_px
    depth = np.full((h, W), np.inf, dtype=np.float32)
    plane_id = np.full((h, W), -1, dtype=np.int32)
    coord_a = np.zeros((h, W), dtype=np.float32)
    coord_b = np.zeros((h, W), dtype=np.float32)
    n_dot_d = np.ones((h, W), dtype=np.float32)
    for v in views:
        r0, r1, c0, c1 = v.window
        r0, r1 = max(r0 - row0, 0), min(r1 - row0, h)
        if r0 >= r1:
            continue
        x, y = xs[None, c0:c1], ys[r0:r1, None]
        nc, ac, bc = v.normal_cam, v.axis_a_cam, v.axis_b_cam
        nd = (nc[0] * x + nc[2]) + nc[1] * y  # n . d, d = R d_c
        with np.errstate(divide="ignore", invalid="ignore"):
            t = v.numerator / nd  # t = n.(p0 - c) / n.d (the depth: d_c has z = 1)
        a = v.a0 + t * ((ac[0] * x + ac[2]) + ac[1] * y)
        b = v.b0 + t * ((bc[0] * x + bc[2]) + bc[1] * y)
        pl = scene.planes[v.index]
        win = (slice(r0, r1), slice(c0, c1))
        hit = ((t > _NEAR_M) & (t < depth[win]) & (a >= 0) & (a <= pl.size_a_m) & (b >= 0)
               & (b <= pl.size_b_m))
        np.copyto(depth[win], t, where=hit)
        np.copyto(plane_id[win], v.index, where=hit)
        np.copyto(coord_a[win], a, where=hit)
        np.copyto(coord_b[win], b, where=hit)
        np.copyto(n_dot_d[win], nd, where=hit)
    ray_norm = np.sqrt(xs[None, :] ** 2 + ys[:, None] ** 2 + np.float32(1.0))  # |d|
    # sky: a gradient by the elevation of the ray; below the horizon (nothing hit) fog colour
    up = (R.T @ np.array([0.0, 0.0, 1.0])).astype(np.float32)
    elevation = ((up[0] * xs[None, :] + up[2]) + up[1] * ys[:, None]) / ray_norm
    e = np.sqrt(np.clip(elevation, 0.0, 1.0))[..., None]
    band = _SKY_HORIZON_RGB + e * (_SKY_ZENITH_RGB - _SKY_HORIZON_RGB)
    band[elevation <= 0] = _FOG_RGB
    hit = np.flatnonzero(plane_id >= 0)
    if hit.size == 0:
        return band
    pid = plane_id.ravel()[hit]
    norm = ray_norm.ravel()[hit]
    dist = depth.ravel()[hit] * norm
    cos = np.abs(n_dot_d.ravel()[hit]) / norm
    # size of a pixel on the surface: the square root of its area.  The pixel subtends the
    # solid angle 1 / (f^2 |d|^3) (|d| = norm: off the axis a pixel is seen foreshortened by
    # |d|^-1 along the radius and |d|^-1 more by its distance), which lands on the surface as
    # dist^2 / (f^2 |d|^3 cos).  (Without the |d|^3, nadir photos of flat ground came out
    # blurred up to 1.8x at the corners, which biased SfM's radial term over flat ground by
    # +0.002 to +0.004: 0.2 m of flying height.)
    footprint = dist / (np.float32(f) * norm
                        * np.sqrt(norm * np.maximum(cos, np.float32(0.02))))
    seeds = np.array([p.seed for p in scene.planes], dtype=np.uint32)[pid]
    grey = texture_grey(coord_a.ravel()[hit], coord_b.ravel()[hit], seeds, footprint)
    tint = np.array([p.tint_rgb for p in scene.planes], dtype=np.float32)
    shade = np.array([0.35 + 0.65 * abs(float(p.normal @ _SUN_ENU)) for p in scene.planes],
                     dtype=np.float32)
    albedo = (np.float32(255.0) * grey * shade[pid])[:, None] * tint[pid]
    keep = np.exp(-dist / np.float32(options.fog_m))[:, None]  # fog
    colour = _FOG_RGB + keep * (albedo - _FOG_RGB)
    if scene.markers:
        rows, cols = np.divmod(hit, W)
        d_cam = np.stack([xs[cols], ys[rows], np.ones(hit.size, dtype=np.float32)])
        P = c + (depth.ravel()[hit] * (R @ d_cam)).T
        for m in scene.markers:
            on = np.sum((P - np.asarray(m.centre_enu_m)) ** 2, axis=1) < m.radius_m**2
            colour[on] = np.asarray(m.rgb, dtype=np.float32)
    band.reshape(-1, 3)[hit] = colour
    return band


def render(scene: Scene, world_from_camera: ArrayLike, centre_enu_m: ArrayLike,
           options: SceneOptions, rng: np.random.Generator | None = None) -> NDArray[np.uint8]:
    """Render one photo by casting a ray through every pixel centre.

    Parameters
    ----------
    scene : the planes (and markers) to draw.
    world_from_camera : (3, 3) rotation whose columns are the camera axes (x right, y down,
        z forward) in ENU.
    centre_enu_m : (3,) camera centre, ENU metres.
    options : image size and focal length (px), fog distance (m), sensor noise (DN).
    rng : source of the sensor noise; None: ``np.random.default_rng(options.seed)``.

    Returns an (height, width, 3) uint8 RGB image: Lambert-shaded texture, fogged with distance,
    and a sky gradient where no surface is hit.  Planes are culled by their distance and their
    clipped image window; the image is cast in bands of rows that stay in the cache.
    """
    R = np.asarray(world_from_camera, dtype=float)
    c = np.asarray(centre_enu_m, dtype=float)
    if R.shape != (3, 3) or c.shape != (3,):
        raise ValueError(f"world_from_camera must be (3, 3) and centre_enu_m (3,), got {R.shape}"
                         f" and {c.shape}")
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
        raise ValueError("world_from_camera must be a rotation matrix (orthonormal columns)")
    H, W, f = options.height, options.width, options.focal_px
    xs = ((np.arange(W) + 0.5 - W / 2.0) / f).astype(np.float32)  # d_c = (x, y, 1)
    ys = ((np.arange(H) + 0.5 - H / 2.0) / f).astype(np.float32)
    views = _plane_views(scene, R, c, options)
    img = np.empty((H, W, 3), dtype=np.float32)
    band_rows = max(1, 32768 // W)
    for r0 in range(0, H, band_rows):
        r1 = min(H, r0 + band_rows)
        img[r0:r1] = _render_band(scene, views, R, c, xs, ys[r0:r1], r0, options)
    if options.noise_sigma_dn > 0:
        rng = rng if rng is not None else np.random.default_rng(options.seed)
        img += np.float32(options.noise_sigma_dn) * rng.standard_normal(img.shape,
                                                                          dtype=np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def distort_normalized(x: ArrayLike, y: ArrayLike, k1: float
                       ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """COLMAP's SIMPLE_RADIAL model: the distorted normalised coordinates of undistorted
    ones, x (1 + k1 r^2), r^2 = x^2 + y^2."""
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
    s = 1.0 + k1 * (x * x + y * y)
    return x * s, y * s


def undistort_normalized(xd: ArrayLike, yd: ArrayLike, k1: float,
                         iterations: int = 30) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The inverse of :func:`distort_normalized`, by fixed-point iteration
    (converges for |k1| r^2 well below 1/3, any real lens's range)."""
    xd, yd = np.asarray(xd, dtype=float), np.asarray(yd, dtype=float)
    x, y = xd.copy(), yd.copy()
    for _ in range(iterations):
        s = 1.0 + k1 * (x * x + y * y)
        x, y = xd / s, yd / s
    return x, y


def render_radial(scene: Scene, world_from_camera: ArrayLike, centre_enu_m: ArrayLike,
                  options: SceneOptions, k1: float = 0.0,
                  rng: np.random.Generator | None = None) -> NDArray[np.uint8]:
    """:func:`render` through a lens with radial distortion ``k1`` (COLMAP SIMPLE_RADIAL, the
    principal point at the centre): a pinhole image on a canvas large enough for the
    undistorted rays of every pixel, resampled (bilinear) onto the distorted grid.  k1 = 0 is
    :func:`render` itself."""
    if k1 == 0.0:
        return render(scene, world_from_camera, centre_enu_m, options, rng)
    import cv2  # heavy (OpenCV): only for a distorted lens

    W, H, f = options.width, options.height, options.focal_px
    xd = (np.arange(W) + 0.5 - W / 2.0) / f
    yd = (np.arange(H) + 0.5 - H / 2.0) / f
    gx, gy = np.meshgrid(xd, yd)
    xu, yu = undistort_normalized(gx, gy, k1)
    # the canvas: the undistorted extent plus a margin for the bilinear taps
    wc = 2 * int(np.ceil(np.abs(xu).max() * f)) + 4
    hc = 2 * int(np.ceil(np.abs(yu).max() * f)) + 4
    canvas = render(scene, world_from_camera, centre_enu_m,
                    replace(options, width=wc, height=hc), rng)
    map_x = (xu * f + wc / 2.0 - 0.5).astype(np.float32)
    map_y = (yu * f + hc / 2.0 - 0.5).astype(np.float32)
    out = cv2.remap(canvas, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, dtype=np.uint8)


# ---------------------------------------------------------------------------- photo sequence
def photo_times(t0_s: float, t1_s: float, every_s: float = 2.0) -> NDArray[np.float64]:
    """Times t0_s, t0_s + every_s, ... up to but excluding t1_s (seconds, any clock)."""
    if every_s <= 0:
        raise ValueError(f"every_s must be > 0, got {every_s}")
    if t1_s < t0_s:
        raise ValueError(f"need t0_s <= t1_s, got {t0_s} > {t1_s}")
    n = int(np.ceil((t1_s - t0_s) / every_s - 1e-9))
    return t0_s + every_s * np.arange(max(n, 0), dtype=np.float64)


def _interpolate_pose(t_s: NDArray[np.float64], enu_m: NDArray[np.float64],
                      world_from_device: NDArray[np.float64], t: float
                      ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Position (linear) and orientation (geodesic, R0 exp(w log(R0^T R1))) at time t."""
    k = int(np.clip(np.searchsorted(t_s, t, side="right") - 1, 0, len(t_s) - 2))
    dt = t_s[k + 1] - t_s[k]
    w = float(np.clip((t - t_s[k]) / dt, 0.0, 1.0)) if dt > 0 else 0.0
    p = enu_m[k] + w * (enu_m[k + 1] - enu_m[k])
    return p, interpolate_rotations(t_s, world_from_device, t)[0]


def render_photos(sim: Any, scene: Scene, options: SceneOptions, every_s: float = 2.0,
                  time_offset_s: float = 0.0, t1_s: float | None = None,
                  lift_deg: float = 0.0) -> list[dict]:
    """Photos from the phone's rear camera along a simulated log's true trajectory.

    Parameters
    ----------
    sim : a :class:`pipeline.simulate.walk.SimulatedLog` (its ``truth_*`` fields are used).
    scene, options : what to render and how (see :func:`render`).
    every_s : time between photos, s.
    time_offset_s : time of the first photo after the start of the truth, s.
    t1_s : no photo at or after this time (log clock, s); None: the end of the truth.
    lift_deg : extra rotation of the phone about its own x axis for each photo, degrees (a
        user lifting the phone for the shot; positive raises the rear camera's view).  0 keeps
        the truth pose.  Anything else makes the photo poses differ from the log's truth: the
        walk's reading hold looks 35 degrees down and sees only the ground within ~9 m, which
        incremental SfM cannot chain; ``lift_deg=25`` looks 10 degrees down.

    Returns one dict per photo: ``image`` (H, W, 3) uint8, ``t_s`` (log clock, s),
    ``centre_enu_m`` (3,), ``world_from_camera`` (3, 3) = world_from_device @ CAMERA_FROM_DEVICE.T,
    ``world_from_device`` (3, 3, lift included).  The sensor noise of photo k is seeded by
    (seed, k).
    """
    t_s = np.asarray(sim.truth_t_s, dtype=float)
    if t_s.size < 2:
        raise ValueError("the simulated log needs at least two truth samples")
    end = t_s[-1] if t1_s is None else min(float(t1_s), t_s[-1])
    times = photo_times(t_s[0] + time_offset_s, end, every_s)
    lift = exp_so3(np.array([np.deg2rad(lift_deg), 0.0, 0.0]))
    photos = []
    for k, t in enumerate(times):
        c, R_wd = _interpolate_pose(t_s, sim.truth_enu_m, sim.truth_world_from_device, float(t))
        R_wd = R_wd @ lift
        R_wc = R_wd @ CAMERA_FROM_DEVICE.T
        image = render(scene, R_wc, c, options, rng=np.random.default_rng((options.seed, k)))
        photos.append({"image": image, "t_s": float(t), "centre_enu_m": c,
                       "world_from_camera": R_wc, "world_from_device": R_wd})
    return photos
