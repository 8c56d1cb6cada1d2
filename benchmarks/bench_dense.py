"""Dense cloud on the CPU (``pipeline/stages/dense.py``) against the rendered walk's true surfaces.

The sample walk (``sample_projects/walk``: 30 rendered photos, 640x480) is rebuilt from its
recipe (``fusemap simulate walk --photos --duration 66 --seed 3``), so the true scene (the ground
plane and the facades of ``pipeline/simulate/render.py``) is known exactly.  SfM runs once
(pycolmap, as
``fusemap run`` does), then the dense stage per method / preset asked for.

Frames.  The SfM model is mapped into the truth's ENU frame by a similarity: first from the
cameras (rotations, then scale and translation on the centres, as bench_georef does), then
refined by trimmed point-to-plane ICP of the *sparse* points onto the true surfaces.  The same
similarity is applied to the sparse and the dense points, so both are judged in one frame; the
refinement takes out the SfM model's own scale error, which is common to both clouds.  What
no similarity takes out is a focal length off the renderer's: it scales every depth against
the baselines, so facades at different distances move by different amounts.  SfM runs as
``fusemap run`` does, focal-length rule included (pipeline.photos.intrinsics): the mapper
refines these walks' focal 1-2 % short, and the rule holds it at the EXIF's.

Metrics (JSON lines):
- ``points``, ``sparse_points``, ``ratio``: dense count / sparse count (bar >= 50);
- ``median_m``, ``sparse_median_m``: median distance to the nearest true surface (bar: dense <=
  2x sparse); ``within_3x_median``: share of dense points within 3x that median (bar >= 0.9);
- ``completeness_5cm``: share of the true visible surface within 5 cm of a dense point (the
  surface: what the registered cameras' rays hit within ``--max-range`` metres, every 4th pixel,
  thinned to one sample per 5 cm voxel), also per range from the nearest camera;
- ``dense_s`` against ``sfm_s`` (bar dense <= 1.5x SfM), ``cpu_s`` (process time, the measure that
  load from other processes does not inflate);
- ``--e2e``: ``fusemap run sample_projects/walk`` end to end, wall-clock (bar < 180 s);
- ``--mesh``: a row per cloud for ``fusemap mesh``'s Poisson mesh of it (``pipeline.stages.
  mesh``): distances to the true surfaces of points spread uniformly over the mesh's area
  (median, p90, share within 3x the cloud's median), its area and time;
- ``--without-visibility``: a second row per seed, the same SfM model's cloud with nothing
  dropped by the visibility check (``visibility_check: false``), side by side.

    python benchmarks/bench_dense.py [--methods patchmatch,planesweep] [--qualities default]
                                     [--true-cameras] [--e2e] [--sgbm-epipoles]
                                     [--without-visibility] [--mesh]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.photos import list_photos, read_photo_meta
from pipeline.project import Project
from pipeline.simulate.render import SceneOptions, build_scene
from pipeline.simulate.walk import SimulationOptions, simulate
from pipeline.simulate.write import write_photos, write_project
from pipeline.stages import dense, dense_workspace, mesh, sfm

#: the checkout (its sample projects); the package itself is imported as installed
ROOT = Path(__file__).resolve().parents[1]
WALK = ROOT / "sample_projects" / "walk"
WALK_TRUTH = ROOT / "sample_projects" / "walk_truth"


# ------------------------------------------------------------------------------ the truth
#: the sample walk's seed (``sample_projects/walk``); other seeds are rendered as bench_georef
#: renders its sets (``fusemap simulate walk --photos --duration 66 --seed N``)
SAMPLE_SEED = 3


def walk_sim(seed: int = SAMPLE_SEED):
    """The simulated walk of a seed (photos bring the 20-degree turns)."""
    return simulate(SimulationOptions(scenario="walk", duration_s=66.0, seed=seed, photos=True,
                                      turn_deg=20.0))


def walk_scene(seed: int = SAMPLE_SEED, sim=None):
    """The walk's scene, rebuilt from its recipe."""
    sim = sim if sim is not None else walk_sim(seed)
    return build_scene(sim.truth_enu_m, SceneOptions(seed=seed))


def walk_project(seed: int, folder: Path) -> tuple[Path, Path, object]:
    """The images and truth folders of a seed's walk: the sample project for the sample seed,
    else a project rendered into ``folder``; and the scene."""
    if seed == SAMPLE_SEED:
        return WALK / "images", WALK_TRUTH, walk_scene(seed)
    sim = walk_sim(seed)
    proj = Project(folder / f"walk{seed}")
    write_project(sim, proj)
    write_photos(sim, proj)
    return proj.images_dir, proj.truth_dir(), walk_scene(seed, sim)


def truth_cameras(folder: Path = WALK_TRUTH) -> dict[str, dict]:
    return {c["image"]: c for c in json.loads((folder / "cameras.json").read_text())["cameras"]}


def closest_on_surface(scene, P: np.ndarray, chunk: int = 100_000):
    """For each point: the closest point of the scene's rectangles, that plane's normal, and
    the distance."""
    P = np.asarray(P, dtype=float)
    Q = np.empty_like(P)
    N = np.empty_like(P)
    dist = np.empty(len(P))
    for i in range(0, len(P), chunk):
        p = P[i:i + chunk]
        best = np.full(len(p), np.inf)
        qb = np.zeros_like(p)
        nb = np.zeros_like(p)
        for pl in scene.planes:
            r = p - pl.origin_enu_m
            a = np.clip(r @ pl.axis_a, 0.0, pl.size_a_m)
            b = np.clip(r @ pl.axis_b, 0.0, pl.size_b_m)
            q = pl.origin_enu_m + a[:, None] * pl.axis_a + b[:, None] * pl.axis_b
            d = np.linalg.norm(p - q, axis=1)
            m = d < best
            best[m] = d[m]
            qb[m] = q[m]
            nb[m] = pl.normal
        Q[i:i + chunk], N[i:i + chunk], dist[i:i + chunk] = qb, nb, best
    return Q, N, dist


def camera_similarity(rec, truth: dict[str, dict]):
    """truth = s R x + t for SfM points x: rotation from the cameras' rotations (chordal mean),
    scale and translation from their centres."""
    names, C, W = [], [], []
    for im in rec.images.values():
        if im.has_pose and im.name in truth:
            names.append(im.name)
            C.append(np.asarray(im.projection_center()))
            W.append(np.asarray(im.cam_from_world().rotation.matrix()).T)
    C, W = np.array(C), np.array(W)
    ref = np.array([truth[n]["centre_enu_m"] for n in names])
    Wt = np.array([truth[n]["world_from_camera"] for n in names])
    U, _, Vt = np.linalg.svd(np.einsum("nij,nkj->ik", Wt, W))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    c, r = C - C.mean(0), ref - ref.mean(0)
    s = float(np.sum((c @ R.T) * r) / np.sum(c * c))
    return s, R, ref.mean(0) - s * R @ C.mean(0)


def refine_icp(scene, P, s, R, t, iterations: int = 20, trim: float = 0.8):
    """Trimmed point-to-plane ICP of a similarity (small-angle Gauss-Newton steps)."""
    from scipy.spatial.transform import Rotation

    P = np.asarray(P, dtype=float)
    for _ in range(iterations):
        X = s * P @ R.T + t
        Q, N, d = closest_on_surface(scene, X)
        keep = d <= np.quantile(d, trim)
        Xk, Qk, Nk = X[keep], Q[keep], N[keep]
        c = Xk.mean(0)
        Y = Xk - c
        J = np.column_stack([np.cross(Y, Nk), Nk, np.sum(Nk * Y, axis=1)])
        x, *_ = np.linalg.lstsq(J, -np.sum(Nk * (Xk - Qk), axis=1), rcond=None)
        dR = Rotation.from_rotvec(x[:3]).as_matrix()
        s, R, t = s * (1 + x[6]), dR @ R, (1 + x[6]) * (dR @ (t - c)) + c + x[3:6]
    return s, R, t


def true_camera_model(rec, truth: dict[str, dict], focal_px: float = 500.0):
    """The SfM model with the renderer's true cameras (intrinsics and poses, ENU metres) and
    its sparse points re-triangulated from their tracks with them (linear, all observations):
    dense and sparse points then carry no SfM error, only their own."""
    import pycolmap

    with tempfile.TemporaryDirectory() as tmp:
        rec.write(tmp)
        out = pycolmap.Reconstruction(tmp)
    for cam in out.cameras.values():
        cam.params = [focal_px, cam.width / 2.0, cam.height / 2.0, 0.0][:len(cam.params)]
    P = {}
    for iid, im in out.images.items():
        tr = truth[im.name]
        R = np.asarray(tr["world_from_camera"]).T
        t = -R @ np.asarray(tr["centre_enu_m"])
        out.frames[im.frame_id].rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)
        K = np.asarray(out.cameras[im.camera_id].calibration_matrix())
        P[iid] = K @ np.column_stack([R, t])
    for p in out.points3D.values():
        rows = []
        for el in p.track.elements:
            u, v = out.images[el.image_id].points2D[el.point2D_idx].xy
            Pi = P[el.image_id]
            rows += [u * Pi[2] - Pi[0], v * Pi[2] - Pi[1]]
        _, _, Vt = np.linalg.svd(np.array(rows))
        X = Vt[-1]
        p.xyz = X[:3] / X[3]
    return out


def true_surface_samples(scene, truth: dict[str, dict], names: list[str], focal_px: float,
                         width: int, height: int, stride: int = 4, max_range_m: float = 30.0,
                         voxel_m: float = 0.05):
    """The surface the cameras see: each camera's rays (every ``stride``-th pixel) cast into
    the true scene, hits within ``max_range_m``, one sample kept per ``voxel_m`` voxel; returns
    the samples and each one's distance to the nearest camera centre."""
    jj, ii = np.meshgrid(np.arange(0, width, stride) + 0.5, np.arange(0, height, stride) + 0.5)
    d_cam = np.stack([(jj - width / 2) / focal_px, (ii - height / 2) / focal_px,
                      np.ones_like(jj)], -1).reshape(-1, 3)
    hits = []
    for n in names:
        R = np.asarray(truth[n]["world_from_camera"])
        c = np.asarray(truth[n]["centre_enu_m"])
        dw = d_cam @ R.T
        best = np.full(len(dw), np.inf)
        for pl in scene.planes:
            nd = dw @ pl.normal
            with np.errstate(divide="ignore", invalid="ignore"):
                tt = ((pl.origin_enu_m - c) @ pl.normal) / nd
            X = c + tt[:, None] * dw
            r = X - pl.origin_enu_m
            a, b = r @ pl.axis_a, r @ pl.axis_b
            hit = ((tt > 0.05) & (tt < best) & (a >= 0) & (a <= pl.size_a_m) & (b >= 0)
                   & (b <= pl.size_b_m))
            best[hit] = tt[hit]
        ok = np.isfinite(best)
        X = c + best[ok, None] * dw[ok]
        X = X[np.linalg.norm(X - c, axis=1) <= max_range_m]
        hits.append(X)
    H = np.concatenate(hits)
    _, first = np.unique(np.floor(H / voxel_m).astype(np.int64), axis=0, return_index=True)
    H = H[np.sort(first)]
    from scipy.spatial import cKDTree

    C = np.array([truth[n]["centre_enu_m"] for n in names])
    return H, cKDTree(C).query(H)[0]


def evaluate(scene, truth, rec, xyz: np.ndarray, surface=None, tol_m: float = 0.05,
             true_cameras: bool = False) -> dict:
    """Accuracy and completeness of a cloud (SfM frame) against the true scene, in the frame of
    the sparse-ICP similarity (see the module docstring), or as it is for a model on the true
    cameras."""
    from scipy.spatial import cKDTree

    sparse = np.array([p.xyz for p in rec.points3D.values()])
    if true_cameras:
        s, R, t = 1.0, np.eye(3), np.zeros(3)
    else:
        s, R, t = refine_icp(scene, sparse, *camera_similarity(rec, truth))
    d_sparse = closest_on_surface(scene, s * sparse @ R.T + t)[2]
    X = s * np.asarray(xyz, dtype=float) @ R.T + t
    d = closest_on_surface(scene, X)[2]
    med = float(np.median(d)) if len(d) else float("nan")
    out = {"points": int(len(X)), "sparse_points": int(len(sparse)),
           "ratio": round(len(X) / max(len(sparse), 1), 2),
           "median_m": round(med, 4), "sparse_median_m": round(float(np.median(d_sparse)), 4),
           "median_vs_sparse": round(med / float(np.median(d_sparse)), 3),
           "within_3x_median": round(float(np.mean(d <= 3 * med)), 4) if len(d) else 0.0,
           "p90_m": round(float(np.percentile(d, 90)), 4) if len(d) else None,
           "sparse_p90_m": round(float(np.percentile(d_sparse, 90)), 4),
           "model_to_truth_scale": round(s, 4)}
    if len(X) > 100 and not true_cameras:
        # the cloud's own best similarity (trimmed ICP from the common one): its shape alone
        sub = np.asarray(xyz, dtype=float)[::max(1, len(X) // 50_000)]
        s2, R2, t2 = refine_icp(scene, sub, s, R, t, iterations=10)
        d2 = closest_on_surface(scene, s2 * np.asarray(xyz, dtype=float) @ R2.T + t2)[2]
        m2 = float(np.median(d2))
        out["own_icp"] = {"median_m": round(m2, 4),
                          "within_3x_median": round(float(np.mean(d2 <= 3 * m2)), 4),
                          "scale_vs_common": round(s2 / s, 4)}
    if surface is not None and len(X):
        H, rng = surface
        near = cKDTree(X).query(H, distance_upper_bound=tol_m)[0] <= tol_m
        out["completeness_5cm"] = round(float(near.mean()), 4)
        out["surface_samples"] = int(len(H))
        for lo, hi in ((0, 10), (10, 20), (20, 1e9)):
            m = (rng >= lo) & (rng < hi)
            if m.any():
                label = f"completeness_5cm_{lo}_{int(hi) if hi < 1e9 else 'inf'}m"
                out[label] = round(float(near[m].mean()), 4)
        # the sparse points' completeness, for scale
        sp = s * sparse @ R.T + t
        out["sparse_completeness_5cm"] = round(float(
            (cKDTree(sp).query(H, distance_upper_bound=tol_m)[0] <= tol_m).mean()), 4)
    return out


def evaluate_mesh(scene, truth, rec, xyz: np.ndarray, dense_median_m: float,
                  samples: int = 200_000, depths: tuple[int | None, ...] = (None,)) -> list[dict]:
    """``fusemap mesh``'s Poisson mesh of a dense cloud (SfM frame), mapped by the same
    similarity as :func:`evaluate`, against the true scene: distances of points spread
    uniformly over its area (seeded) to the true surfaces, against the cloud's own median."""
    s, R, t = refine_icp(scene, np.array([p.xyz for p in rec.points3D.values()]),
                         *camera_similarity(rec, truth))
    X = s * np.asarray(xyz, dtype=float) @ R.T + t
    C = s * np.array([im.projection_center() for im in rec.images.values()]) @ R.T + t
    rows = []
    for depth in depths:
        res = mesh.mesh_cloud(X, None, C, {"lat_deg": 0.0, "lon_deg": 0.0, "h_m": 0.0}, depth)
        v, tri = res.vertices, res.triangles
        P = mesh.area_samples(v, tri, samples, np.random.default_rng(0))
        d = closest_on_surface(scene, P)[2]
        rows.append({"depth_asked": depth, "mesh_s": round(res.seconds, 2),
                     "mesh_vertices": int(len(v)), "mesh_triangles": int(len(tri)),
                     "mesh_area_m2": round(res.area_m2, 1), "octree_depth": res.depth,
                     "mesh_median_m": round(float(np.median(d)), 4),
                     "mesh_p90_m": round(float(np.percentile(d, 90)), 4),
                     "mesh_within_3x_dense_median": round(float(np.mean(
                         d <= 3 * dense_median_m)), 4)})
    return rows


# ------------------------------------------------------------------------------ SGBM check
def epipoles_inside(rec, sources: dict[str, list[str]]) -> dict:
    """Why not StereoSGBM: rectified pairs need the epipole outside the image; the share of
    (photo, source) pairs whose epipole lies inside the photo."""
    by = {im.name: im for im in rec.images.values() if im.has_pose}
    inside = total = 0
    for name, srcs in sources.items():
        im = by[name]
        cam = rec.cameras[im.camera_id]
        K = np.asarray(cam.calibration_matrix())
        R = np.asarray(im.cam_from_world().rotation.matrix())
        t = np.asarray(im.cam_from_world().translation)
        for s in srcs:
            c = np.asarray(by[s].projection_center())
            e = K @ (R @ c + t)
            total += 1
            if abs(e[2]) > 1e-12:
                u, v = e[0] / e[2], e[1] / e[2]
                inside += int(0 <= u <= cam.width and 0 <= v <= cam.height)
    return {"pairs": total, "epipole_inside_image": inside,
            "share": round(inside / max(total, 1), 3)}


# ------------------------------------------------------------------------------ runs
def run_sfm(work: Path, images: Path = WALK / "images", overrides: dict | None = None):
    """SfM as ``fusemap run`` makes it: the mapper, then the focal-length rule (the held
    model where the images do not determine the focal length); ``overrides``: SfmOptions
    fields."""
    paths, _ = list_photos(images)
    names = [p.name for p in paths]
    t0, c0 = time.perf_counter(), time.process_time()
    opts = sfm.SfmOptions(**(overrides or {}))
    res = sfm.run(images, names, work / "sfm", opts)
    res, part, _ = sfm.with_focal_rule(res, {p.name: read_photo_meta(p) for p in paths}, opts)
    return res, time.perf_counter() - t0, time.process_time() - c0, part


#: the depth-map methods compared: PatchMatch with its geometric pass (pipeline.stages.dense), the
#: same without it, and a fronto-parallel plane sweep with the same cost, views and fusion
METHODS = ("patchmatch", "patchmatch-photometric", "planesweep")


def run_dense(res, work: Path, options: dense.DenseOptions, method: str = "patchmatch",
              images: Path = WALK / "images"):
    """dense.run, or the same pipeline with another depth-map method (for the comparison);
    returns the result, wall-clock and process (CPU) seconds."""
    if method not in METHODS:
        raise SystemExit(f"unknown method {method!r}: use {', '.join(METHODS)}")
    original = dense.compute_depth_map
    presets = {k: dict(v) for k, v in dense.PRESETS.items()}
    if method != "patchmatch":
        for p in dense.PRESETS.values():
            p["geom_iterations"] = 0  # photometric maps only
    if method == "planesweep":
        def swapped(*a, **k):
            k["method"] = "planesweep"
            return original(*a, **k)

        dense.compute_depth_map = swapped
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        out = dense.run(res.reconstruction, images, work, options)
    finally:
        dense.compute_depth_map = original
        dense.PRESETS.update(presets)
    return out, time.perf_counter() - t0, time.process_time() - c0


def _load() -> float:
    """The 1-minute load average: other processes on the 2 cores stretch the wall-clock
    times (the CPU times stay)."""
    try:
        return round(float(Path("/proc/loadavg").read_text().split()[0]), 2)
    except OSError:  # pragma: no cover - not Linux
        return float("nan")


def e2e(threads: int = 2) -> dict:
    with tempfile.TemporaryDirectory(prefix="bench-dense-") as tmp:
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-m", "cli", "--quiet", "run", str(WALK),
                               "--out", tmp, "--threads", str(threads)],
                              cwd=ROOT, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        rep = json.loads((Path(tmp) / "report.json").read_text()) if proc.returncode == 0 \
            else {}
        tim = json.loads((Path(tmp) / "timings.json").read_text()) if proc.returncode == 0 \
            else {}
    return {"bench": "e2e", "exit": proc.returncode, "wall_s": round(wall, 1),
            "timings_s": tim.get("timings_s", {}), "dense": rep.get("dense"),
            "stderr_tail": proc.stderr[-500:] if proc.returncode else ""}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--methods", default="patchmatch",
                    help=f"comma-separated: {', '.join(METHODS)}")
    ap.add_argument("--qualities", default="default", help="comma-separated presets")
    ap.add_argument("--variant", action="append", default=[], metavar="KEY=VALUE[;KEY=VALUE]",
                    help="also the default preset with these keys changed, on the same SfM "
                         "model (e.g. --variant geom_iterations=1)")
    ap.add_argument("--max-range", type=float, default=30.0,
                    help="true surface farther than this from every camera is not counted, m")
    ap.add_argument("--e2e", action="store_true", help="also time fusemap run end to end")
    ap.add_argument("--without-visibility", action="store_true",
                    help="also the same model's cloud without the visibility check")
    ap.add_argument("--mesh", action="store_true",
                    help="also mesh each cloud (fusemap mesh) and score the mesh's area")
    ap.add_argument("--mesh-depths", default="auto",
                    help="with --mesh: comma-separated octree depths ('auto': fusemap's rule)")
    ap.add_argument("--true-cameras", action="store_true",
                    help="also run each method on the true cameras (no SfM error)")
    ap.add_argument("--sgbm-epipoles", action="store_true",
                    help="also count the pairs whose epipole lies inside the image")
    ap.add_argument("--seeds", default=str(SAMPLE_SEED),
                    help=f"comma-separated walk seeds ({SAMPLE_SEED}: the sample walk; others "
                         "rendered as bench_georef's sets, e.g. 0,1,2)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a [dense] option for every run, e.g. --set min_triangulation_deg=6")
    ap.add_argument("--sfm-set", action="append", default=[], metavar="KEY=VALUE",
                    help="an [sfm] option, e.g. --sfm-set refine_radial=false")
    args = ap.parse_args(argv)
    for spec in args.variant:  # presets of the comparison, named by their changes
        base = dense.PRESETS["default"]
        changes = dict(kv.split("=", 1) for kv in spec.split(";"))
        dense.PRESETS[f"default[{spec}]"] = {
            **base, **{k: type(base[k])(v) for k, v in changes.items()}}
        args.qualities += f",default[{spec}]"
    for seed in (int(s) for s in args.seeds.split(",")):
        bench_seed(seed, args)
    if args.e2e:
        print(json.dumps(e2e()), flush=True)
    return 0


def _overrides(pairs: list[str], defaults: object | None = None) -> dict:
    """``KEY=VALUE`` pairs as fields of ``defaults`` (DenseOptions unless given), typed as the
    defaults are."""
    out = {}
    defaults = dense.DenseOptions() if defaults is None else defaults
    for pair in pairs:
        k, _, v = pair.partition("=")
        cur = getattr(defaults, k)
        out[k] = (v.lower() == "true") if isinstance(cur, bool) else type(cur)(v)
    return out


def bench_seed(seed: int, args: argparse.Namespace) -> None:
    """SfM once on a seed's walk, then every method and preset asked for (JSON lines)."""
    with tempfile.TemporaryDirectory(prefix="bench-dense-") as tmp:
        work = Path(tmp)
        images, truth_dir, scene = walk_project(seed, work)
        truth = truth_cameras(truth_dir)
        res, sfm_s, sfm_cpu, focal = run_sfm(work, images,
                                             _overrides(args.sfm_set, sfm.SfmOptions()))
        print(json.dumps({"bench": "sfm", "seed": seed, "set": args.set,
                          "sfm_set": args.sfm_set, "photos": len(res.names),
                          **{k: focal.get(k) for k in ("focal_px", "focal_refined_px",
                                                       "focal_held", "focal_rule", "radial",
                                                       "radial_rule")},
                          "sfm_s": round(sfm_s, 1),
                          "cpu_s": round(sfm_cpu, 1), "stages_s": res.timings_s,
                          "sparse_points": len(res.points_xyz), "load": _load()}), flush=True)
        true_rec = true_camera_model(res.reconstruction, truth) if args.true_cameras else None
        rec = res.reconstruction
        cam = rec.cameras[next(iter(rec.cameras))]
        surface = true_surface_samples(scene, truth, res.names, 500.0, cam.width, cam.height,
                                       max_range_m=args.max_range)
        sources = None
        for method in args.methods.split(","):
            for q in args.qualities.split(","):
                opts = dense.DenseOptions(quality=q, **_overrides(args.set))
                out, wall, cpu = run_dense(res, work / f"{method}-{q}", opts, method, images)
                sources = out.sources
                row = {"bench": "dense", "seed": seed, "method": method, "quality": q,
                       "cameras": "sfm",
                       "dense_s": round(wall, 1), "cpu_s": round(cpu, 1),
                       "sfm_s": round(sfm_s, 1), "sfm_cpu_s": round(sfm_cpu, 1),
                       "dense_vs_sfm": round(wall / sfm_s, 3),
                       "dense_vs_sfm_cpu": round(cpu / sfm_cpu, 3), "load": _load(),
                       "stages_s": out.timings_s, "map_size": list(out.depth_map_size),
                       **evaluate(scene, truth, rec, out.points_xyz, surface)}
                print(json.dumps(row), flush=True)
                if args.mesh:
                    depths = tuple(None if d == "auto" else int(d)
                                   for d in args.mesh_depths.split(","))
                    for m in evaluate_mesh(scene, truth, rec, out.points_xyz, row["median_m"],
                                           depths=depths):
                        print(json.dumps({"bench": "mesh", "seed": seed, "method": method,
                                          "quality": q, "dense_median_m": row["median_m"],
                                          "dense_p90_m": row["p90_m"], **m}), flush=True)
                if args.without_visibility:  # the same model and maps, nothing dropped
                    saved = dense_workspace.OCCLUDED_PER_SEEN
                    dense_workspace.OCCLUDED_PER_SEEN = 1000  # more than any photo count
                    try:
                        out, wall, cpu = run_dense(res, work / f"{method}-{q}-all", opts,
                                                   method, images)
                    finally:
                        dense_workspace.OCCLUDED_PER_SEEN = saved
                    print(json.dumps({"bench": "dense", "seed": seed, "method": method,
                                      "quality": q, "cameras": "sfm",
                                      "visibility_check": False, "dense_s": round(wall, 1),
                                      **evaluate(scene, truth, rec, out.points_xyz, surface)}),
                          flush=True)
                if true_rec is not None:
                    class _Res:
                        reconstruction = true_rec
                    out, wall, cpu = run_dense(_Res, work / f"{method}-{q}-true", opts, method,
                                               images)
                    row = {"bench": "dense", "seed": seed, "method": method, "quality": q,
                           "cameras": "true", "dense_s": round(wall, 1), "cpu_s": round(cpu, 1),
                           **evaluate(scene, truth, true_rec, out.points_xyz, surface,
                                      true_cameras=True)}
                    print(json.dumps(row), flush=True)
        if args.sgbm_epipoles and sources is not None:
            print(json.dumps({"bench": "sgbm_epipoles", "seed": seed,
                              **epipoles_inside(rec, sources)}), flush=True)


if __name__ == "__main__":
    sys.exit(main())
