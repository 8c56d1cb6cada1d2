"""Ground control points in the SfM model: each point's marks triangulated from the
registered cameras, for the similarity fit (:class:`pipeline.stages.control_fit.ControlTargets`).

A point marked in k >= 2 registered photos is the weighted least-squares intersection of its k
rays (camera centre c_i, unit direction d_i through the undistorted mark): it minimises

    sum_i |(I - d_i d_i^T)(X - c_i)|^2 / sigma_i^2,   sigma_i = depth_i * sigma_mark / f_i,

the marks' pixel noise ``sigma_mark`` seen at the point's depth; (sum_i (I - d_i d_i^T) /
sigma_i^2)^-1 is its covariance in the SfM frame (large along the rays when they are nearly
parallel), which the fit adds to the survey's own sigma.  A point is skipped, with its reason,
when it has no position, fewer than two marks in registered photos, lies behind a camera, its
rays meet at less than ``MIN_RAY_ANGLE_DEG``, or its marks disagree (a reprojection beyond
``MARK_RESIDUAL_SIGMAS`` marking sigmas, or ``MARK_RESIDUAL_IMAGE_SHARE`` of the image; with
three marks or more the worst one is dropped first).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path, PurePath
from typing import Any

import numpy as np
import pymap3d
from numpy.typing import NDArray

from pipeline.errors import BadInputError
from pipeline.io import control_points
from pipeline.io.control_points import ControlPoint, ControlPoints
from pipeline.stages.control_fit import ControlTargets

#: rays meeting at less than this are no triangulation, degrees
MIN_RAY_ANGLE_DEG = 1.0
#: a mark's reprojection beyond this many times the marking sigma (or this share of the
#: image's longer side, whichever is larger) is a mismark
MARK_RESIDUAL_SIGMAS = 4.0
MARK_RESIDUAL_IMAGE_SHARE = 0.004


@dataclass
class ControlSet:
    """The triangulated control points, and what became of every point listed."""

    targets: ControlTargets | None
    listed: int
    points: list[dict[str, Any]] = field(default_factory=list)  # the used ones
    skipped: list[dict[str, str]] = field(default_factory=list)  # {"id", "why"}
    file: str = ""
    bad_rows: list[tuple[int, str]] = field(default_factory=list)  # the file's unread rows

    def warnings(self) -> list[str]:
        """One line for the file's unread rows, one for the points not used, by reason
        (with counts and the first)."""
        out = []
        if self.bad_rows:
            row, what = self.bad_rows[0]
            out.append(f"{len(self.bad_rows)} rows of {self.file} not read (first: row {row}, "
                       f"{what}): fix or delete them")
        if not self.skipped:
            return out
        why: dict[str, list[str]] = {}
        for sk in self.skipped:
            why.setdefault(sk["why"].split(" (")[0].split(":")[0], []).append(sk["id"])
        parts = "; ".join(f"{k} ({len(v)}, first {v[0]})" for k, v in why.items())
        return out + [f"{len(self.skipped)} of {self.listed} control points in {self.file} "
                      f"not used: {parts}"]

    def report(self, fit: dict[str, Any] | None = None) -> dict[str, Any]:
        """report.json's ``control_points``: the file's counts, and with ``fit`` (the
        similarity's ``control`` report) each point's residuals beside its triangulation."""
        out = self._counts()
        if fit:
            by_id = {p["id"]: p for p in fit.get("points", [])}
            out.update({k: v for k, v in fit.items() if k not in ("points", "used")})
            out["points"] = [{**p, **by_id.get(p["id"], {})} for p in out["points"]]
        return out

    @property
    def used(self) -> int:
        """The control points that join the fit."""
        return 0 if self.targets is None else len(self.targets.ids)

    def _counts(self) -> dict[str, Any]:
        return {"file": self.file, "listed": self.listed, "bad_rows": len(self.bad_rows),
                "used": self.used,
                "points": self.points, "skipped": self.skipped}


def read_project(root: Path, option: str) -> ControlPoints | None:
    """The project's control points: ``[run] control_points`` (relative to ``root``), else
    :data:`pipeline.io.control_points.PROJECT_FILE_NAMES` in ``root``; None without any.  A
    named file that is missing is an error."""
    if option:
        path = Path(option) if Path(option).is_absolute() else root / option
        if not path.is_file():
            raise BadInputError("control point file not found", path=str(path),
                                fix="give an existing gcp_list.txt or "
                                    "ground_control_points.json ([run] control_points, --gcp)")
    else:
        found = control_points.find_in(root)
        if found is None:
            return None
        path = found
    pts = control_points.read(path)
    if not pts.points:
        first = f" (row {pts.bad_rows[0][0]}: {pts.bad_rows[0][1]})" if pts.bad_rows else ""
        raise BadInputError(f"no control point could be read{first}", path=str(path),
                            fix="see the format in fusemap run --help")
    return pts


def intersect_rays(centres: NDArray[np.float64], dirs: NDArray[np.float64],
                   sigma_perp: NDArray[np.float64]) -> tuple[NDArray[np.float64],
                                                             NDArray[np.float64]]:
    """The weighted least-squares point nearest the rays (centres (k, 3), unit directions
    (k, 3), perpendicular sigmas (k,)) and its covariance."""
    P = np.eye(3)[None] - dirs[:, :, None] * dirs[:, None, :]  # projectors off each ray
    w = 1.0 / sigma_perp**2
    A = np.einsum("k,kij->ij", w, P)
    b = np.einsum("k,kij,kj->i", w, P, centres)
    cov = np.linalg.inv(A)
    return cov @ b, cov


def _by_basename(names: list[str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for k, n in enumerate(names):
        out.setdefault(n, k)
        out.setdefault(PurePath(n).name, k)
    return out


def _cameras(res: Any) -> dict[str, Any]:
    """The registered images' pycolmap cameras by image name."""
    rec = res.reconstruction
    return {img.name: rec.cameras[img.camera_id] for img in rec.images.values()
            if img.has_pose}


def _triangulate(pt: ControlPoint, res: Any, index: dict[str, int], mark_px: float,
                 cams: dict[str, Any] | None = None) -> tuple[dict[str, Any] | None, str]:
    """One point in the SfM frame: ({xyz, cov, marks, ...}, "") or (None, why); ``cams``
    (:func:`_cameras`) when the caller has them."""
    cams = cams if cams is not None else _cameras(res)
    rows = []
    for m in pt.marks:
        k = index.get(m.image, index.get(PurePath(m.image).name))
        if k is None:
            continue
        cam = cams[res.names[k]]
        u, v = m.pixel(int(cam.width), int(cam.height))
        if not (0 <= u <= cam.width and 0 <= v <= cam.height):
            continue
        xn = np.asarray(cam.cam_from_img(np.array([u, v], dtype=float)), dtype=float)
        d = res.world_from_camera[k] @ np.array([xn[0], xn[1], 1.0])
        rows.append((k, cam, np.array([u, v]), d / np.linalg.norm(d)))
    if len(rows) < 2:
        return None, "marked in fewer than two registered photos"
    limit = max(MARK_RESIDUAL_SIGMAS * mark_px,
                MARK_RESIDUAL_IMAGE_SHARE * max(max(int(r[1].width), int(r[1].height))
                                                for r in rows))
    while True:
        c = res.centres[[r[0] for r in rows]]
        d = np.array([r[3] for r in rows])
        f = np.array([res.focal_px[res.names[r[0]]] for r in rows])
        X, _ = intersect_rays(c, d, np.ones(len(rows)))
        depth = np.einsum("ki,ki->k", X - c, d)
        if np.any(depth <= 0):
            return None, "behind a camera that marks it"
        X, cov = intersect_rays(c, d, depth * mark_px / f)
        cos = np.clip(d @ d.T, -1.0, 1.0)
        angle = float(np.degrees(np.arccos(cos.min())))
        if angle < MIN_RAY_ANGLE_DEG:
            return None, (f"its rays are too parallel (they meet at {angle:.2f} deg, < "
                          f"{MIN_RAY_ANGLE_DEG:g})")
        resid = []
        for k, cam, uv, _ in rows:
            Xc = res.world_from_camera[k].T @ (X - res.centres[k])
            resid.append(float(np.linalg.norm(np.asarray(cam.img_from_cam(Xc)) - uv))
                         if Xc[2] > 0 else np.inf)
        worst = int(np.argmax(resid))
        if resid[worst] <= limit:
            break
        if len(rows) <= 2:
            return None, (f"its marks disagree ({resid[worst]:.1f} px from the ray they "
                          "should meet): check them")
        rows.pop(worst)
    return {"xyz": X, "cov": cov, "photos": [res.names[r[0]] for r in rows],
            "ray_angle_deg": round(angle, 2),
            "mark_residual_px": round(float(max(resid)), 2)}, ""


def triangulate(points: ControlPoints, res: Any, origin: dict[str, float], *,
                sigma_h_m: float, sigma_v_m: float, mark_px: float) -> ControlSet:
    """The control points of ``points`` in the SfM model ``res`` (an SfmResult with its
    reconstruction), their ENU positions about ``origin``, and every skipped point's reason."""
    index = _by_basename(list(res.names))
    cams = _cameras(res)
    ids, xyz, cov, enu, used, skipped = [], [], [], [], [], []
    for pt in points.points:
        if not pt.has_position:
            skipped.append({"id": pt.id, "why": "no surveyed position (a tie point)"})
            continue
        tri, why = _triangulate(pt, res, index, mark_px, cams)
        if tri is None:
            skipped.append({"id": pt.id, "why": why})
            continue
        ids.append(pt.id)
        xyz.append(tri["xyz"])
        cov.append(tri["cov"])
        enu.append(pymap3d.geodetic2enu(pt.lat_deg, pt.lon_deg, pt.h_m, origin["lat_deg"],
                                        origin["lon_deg"], origin["h_m"]))
        used.append({"id": pt.id, "photos": tri["photos"],
                     "ray_angle_deg": tri["ray_angle_deg"],
                     "mark_residual_px": tri["mark_residual_px"]})
    targets = None
    if ids:
        targets = ControlTargets(ids, np.array(xyz), np.array(cov), np.array(enu, dtype=float),
                                 np.tile([sigma_h_m, sigma_h_m, sigma_v_m], (len(ids), 1)),
                                 points.path.name)
    return ControlSet(targets, len(points.points), used, skipped, points.path.name,
                      list(points.bad_rows))
