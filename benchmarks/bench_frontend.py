"""The SfM front end: OpenCV (``pipeline.stages.sfm_frontend``) against pycolmap's own, side by
side in
one run, on the same photos.

Sets (``--sets``):

* ``walk``: the rendered sample walk, ``sample_projects/walk`` (30 photos, 640x480, geotagged),
  truth camera centres in ``sample_projects/walk_truth/cameras.json``;
* ``walk12mp``: the same photos upscaled to 4032x3024 (bicubic, JPEG quality 92, EXIF copied: the
  35 mm focal length gives the same intrinsics, scaled), the same truth;
* ``lund``: ``sample_projects/lund``, 29 real iPhone photos (1024x768), no truth: photos
  registered only;
* ``sim:SEED``: a fresh walk, ``fusemap simulate walk --photos --duration 66 --seed SEED`` (the
  sample walk is seed 3), with its truth.

Front ends (``--frontends``), each one fresh ``pipeline.stages.sfm.run`` (no cache, 2 threads,
mapper
seeds 0-2, as ``fusemap run``):

* ``colmap``: pycolmap's ``extract_features`` and ``match_image_pairs`` on its usual pairs
  (``extractor = "colmap"``, ``pairing = "auto"``: every pair, these sets having <= 40 photos),
  fusemap's front end before the OpenCV one;
* ``colmap_same_pairs``: pycolmap's extraction and matcher on the pairs the OpenCV front end
  takes (``pairing = "geotagged"``): what the fewer pairs alone buy;
* ``opencv``: the default OpenCV front end (``extractor = "opencv"``, ``pairing = "auto"``).

Per run: wall and process CPU seconds of extraction and of matching (which includes the
geometric verification in both front ends), mapping time, photos registered, camera RMSE after
a similarity (Umeyama) to the true centres, features per photo, pairs matched and verified
(>= 15 inliers).  Runs are interleaved, the front ends' order rotating with ``--repeats``;
medians are reported (with ``--vary-seed``, over [sfm] seeds 0, 10, 20, ...: the verification
and the mapper are seeded, so one seed's repeats differ only by thread timing).  The machine is
shared, so the CPU seconds are the steadier figure.

Bar (issue 12): extract + match of ``colmap`` over that of ``opencv`` >= 3, the same number of
photos registered, and the OpenCV RMSE within 5 % of pycolmap's (<= 1.05x).

    python benchmarks/bench_frontend.py [--sets walk walk12mp] [--repeats 1]

One JSON line per run and per set's summary to ``--out`` (default
``benchmarks/results/frontend_latest.jsonl``), and a table on stdout.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.photos import read_photo_meta
from pipeline.stages import sfm, sfm_frontend
from pipeline.stages.georef import umeyama

#: the checkout (its sample projects); the package itself is imported as installed
ROOT = Path(__file__).resolve().parents[1]

FRONTENDS = {
    "colmap": dict(extractor="colmap", pairing="auto"),
    "colmap_same_pairs": dict(extractor="colmap", pairing="geotagged"),
    "opencv": dict(extractor="opencv", pairing="auto"),
}
#: the bar
MIN_SPEEDUP = 3.0
MAX_RMSE_RATIO = 1.05


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


class _StageClock:
    """Wall and CPU seconds of the front end's stages, by wrapping them where sfm.run calls
    them (the wrapped functions are the pipeline's own)."""

    def __init__(self) -> None:
        self.times: dict[str, tuple[float, float]] = {}
        self._saved: list[tuple[Any, str, Any]] = []

    def wrap(self, owner: Any, name: str, stage: str) -> None:
        fn = getattr(owner, name)

        def timed(*a: Any, **k: Any) -> Any:
            t, c = time.perf_counter(), _cpu()
            try:
                return fn(*a, **k)
            finally:
                self.times[stage] = (time.perf_counter() - t, _cpu() - c)

        self._saved.append((owner, name, fn))
        setattr(owner, name, timed)

    def __enter__(self) -> _StageClock:
        self.wrap(sfm, "extract_colmap", "extract")
        self.wrap(sfm_frontend, "extract", "extract")
        self.wrap(sfm, "_match", "match")
        self.wrap(sfm_frontend, "match", "match")
        return self

    def __exit__(self, *exc: Any) -> None:
        for owner, name, fn in reversed(self._saved):
            setattr(owner, name, fn)


def _upscaled(src: Path, dst: Path, size: tuple[int, int] = (4032, 3024)) -> Path:
    """``src``'s JPEGs upscaled to ``size`` with their EXIF (pixel dimensions updated);
    made once."""
    import cv2
    import piexif

    done = dst / ".complete"
    if done.exists():
        return dst
    dst.mkdir(parents=True, exist_ok=True)
    for p in sorted(src.iterdir()):
        img = cv2.imread(str(p), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        assert img is not None, p
        big = cv2.resize(img, size, interpolation=cv2.INTER_CUBIC)
        ok, jpg = cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, 92])
        assert ok
        exif = piexif.load(str(p))
        exif["Exif"][piexif.ExifIFD.PixelXDimension] = size[0]
        exif["Exif"][piexif.ExifIFD.PixelYDimension] = size[1]
        exif["thumbnail"] = None
        out = dst / p.name
        out.write_bytes(jpg.tobytes())
        piexif.insert(piexif.dump(exif), str(out))
    done.write_text("")
    return dst


def _simulated(seed: int, work: Path) -> tuple[Path, Path]:
    proj = work / f"sim{seed}"
    if not (proj / "images").is_dir():
        subprocess.run([sys.executable, "-m", "cli", "--quiet", "simulate", "walk", "--photos",
                        "--duration", "66", "--seed", str(seed), "--out", str(proj)],
                       cwd=ROOT, check=True)
    return proj / "images", Path(str(proj) + "_truth") / "cameras.json"


def sets(names: list[str], work: Path) -> dict[str, tuple[Path, Path | None]]:
    """Each set's images folder and truth file (None: no truth)."""
    walk = ROOT / "sample_projects" / "walk" / "images"
    truth = ROOT / "sample_projects" / "walk_truth" / "cameras.json"
    out: dict[str, tuple[Path, Path | None]] = {}
    for name in names:
        if name == "walk":
            out[name] = (walk, truth)
        elif name == "walk12mp":
            out[name] = (_upscaled(walk, work / "walk12mp"), truth)
        elif name == "lund":
            out[name] = (ROOT / "sample_projects" / "lund" / "images", None)
        elif name.startswith("sim:"):
            out[name] = _simulated(int(name[4:]), work)
        else:
            raise SystemExit(f"unknown set {name!r}")
    return out


def camera_rmse(res: sfm.SfmResult, truth: Path | None) -> float | None:
    """Camera-centre RMSE (m) of the registered photos after the least-squares similarity to
    the true centres."""
    if truth is None or len(res.names) < 3:
        return None
    by = {c["image"]: c["centre_enu_m"] for c in json.loads(truth.read_text())["cameras"]}
    dst = np.array([by[n] for n in res.names], dtype=float)
    s, R, t = umeyama(res.centres, dst)
    return float(np.sqrt(np.mean(np.sum((s * res.centres @ R.T + t - dst) ** 2, axis=1))))


def _db_counts(db: Path, n_photos: int) -> dict[str, Any]:
    import pycolmap

    d = pycolmap.Database.open(str(db))
    try:
        _, inliers = d.read_two_view_geometry_num_inliers()
        return {"features_per_photo": round(d.num_keypoints() / max(1, n_photos)),
                "pairs_matched": d.num_matched_image_pairs(),
                "pairs_verified": int(sum(1 for n in inliers if n >= 15)),
                "inlier_matches": int(d.num_inlier_matches())}
    finally:
        d.close()


def run_one(set_name: str, images: Path, truth: Path | None, frontend: str, work: Path,
            threads: int, seed: int = 0) -> dict[str, Any]:
    from pipeline.photos import list_photos

    paths, _ = list_photos(images)
    names = [p.name for p in paths]
    metas = [read_photo_meta(p) for p in paths]
    geotags = [(m.lat_deg, m.lon_deg) if m.lat_deg is not None and m.lon_deg is not None
               else None for m in metas]
    opt = sfm.SfmOptions(threads=threads, seed=seed,
                         **FRONTENDS[frontend])  # type: ignore[arg-type]
    out = work / "runs" / f"{set_name.replace(':', '')}-{frontend}"
    if out.exists():
        shutil.rmtree(out)
    with _StageClock() as clock:
        t0, c0 = time.perf_counter(), _cpu()
        res = sfm.run(images, names, out, opt, geotags=geotags)
        total = (time.perf_counter() - t0, _cpu() - c0)
    ext, mat = clock.times["extract"], clock.times["match"]
    row = {"set": set_name, "frontend": frontend, "photos": len(names),
           "registered": len(res.names), "rmse_m": camera_rmse(res, truth),
           "extract_s": round(ext[0], 2), "match_s": round(mat[0], 2),
           "frontend_s": round(ext[0] + mat[0], 2),
           "extract_cpu_s": round(ext[1], 2), "match_cpu_s": round(mat[1], 2),
           "frontend_cpu_s": round(ext[1] + mat[1], 2),
           "map_s": res.timings_s.get("map"), "total_s": round(total[0], 2),
           "total_cpu_s": round(total[1], 2), "pairing": res.matching,
           "focal_px": round(float(np.median(list(res.focal_px.values()))), 2),
           "points": len(res.points_xyz), **_db_counts(out / "database.db", len(names))}
    shutil.rmtree(out / "models", ignore_errors=True)
    return row


def _median(rows: list[dict[str, Any]], key: str) -> float | None:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return float(statistics.median(vals)) if vals else None


def summarise(set_name: str, rows: list[dict[str, Any]]) -> dict[str, Any]:
    by: dict[str, dict[str, Any]] = {}
    for fe in FRONTENDS:
        rs = [r for r in rows if r["frontend"] == fe]
        if rs:
            by[fe] = {k: _median(rs, k) for k in (
                "extract_s", "match_s", "frontend_s", "extract_cpu_s", "match_cpu_s",
                "frontend_cpu_s", "map_s", "registered", "rmse_m", "features_per_photo",
                "pairs_matched", "pairs_verified")}
    out: dict[str, Any] = {"set": set_name, "summary": by}
    if "colmap" in by and "opencv" in by:
        c, o = by["colmap"], by["opencv"]
        out["speedup_wall"] = round(c["frontend_s"] / o["frontend_s"], 2)
        out["speedup_cpu"] = round(c["frontend_cpu_s"] / o["frontend_cpu_s"], 2)
        out["same_registered"] = c["registered"] == o["registered"]
        out["rmse_ratio"] = (round(o["rmse_m"] / c["rmse_m"], 3)
                             if c["rmse_m"] and o["rmse_m"] is not None else None)
        out["bar"] = {"speed": out["speedup_wall"] >= MIN_SPEEDUP,
                      "registered": out["same_registered"],
                      "rmse": None if out["rmse_ratio"] is None
                      else out["rmse_ratio"] <= MAX_RMSE_RATIO}
        if "colmap_same_pairs" in by:
            s = by["colmap_same_pairs"]
            out["speedup_wall_same_pairs"] = round(s["frontend_s"] / o["frontend_s"], 2)
            out["speedup_cpu_same_pairs"] = round(s["frontend_cpu_s"] / o["frontend_cpu_s"], 2)
            out["rmse_ratio_same_pairs"] = (round(o["rmse_m"] / s["rmse_m"], 3)
                                            if s["rmse_m"] and o["rmse_m"] is not None
                                            else None)
    return out


def table(summaries: list[dict[str, Any]]) -> str:
    lines = ["| set | front end | extract s (cpu) | match s (cpu) | front end s (cpu) | map s "
             "| registered | RMSE m | features/photo | pairs matched / verified |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for s in summaries:
        for fe, v in s["summary"].items():
            rmse = "-" if v["rmse_m"] is None else f"{v['rmse_m']:.4f}"
            lines.append(
                f"| {s['set']} | {fe} | {v['extract_s']:.1f} ({v['extract_cpu_s']:.1f}) | "
                f"{v['match_s']:.1f} ({v['match_cpu_s']:.1f}) | {v['frontend_s']:.1f} "
                f"({v['frontend_cpu_s']:.1f}) | {v['map_s']:.1f} | {v['registered']:.0f} | "
                f"{rmse} | {v['features_per_photo']:.0f} | {v['pairs_matched']:.0f} / "
                f"{v['pairs_verified']:.0f} |")
    for s in summaries:
        if "speedup_wall" in s:
            lines.append(f"\n{s['set']}: front end {s['speedup_wall']}x faster (wall), "
                         f"{s['speedup_cpu']}x (CPU); same pairs as OpenCV: "
                         f"{s.get('speedup_wall_same_pairs')}x (wall), "
                         f"{s.get('speedup_cpu_same_pairs')}x (CPU); registered equal: "
                         f"{s['same_registered']}; RMSE ratio {s['rmse_ratio']} "
                         f"(same pairs: {s.get('rmse_ratio_same_pairs')}); bar {s['bar']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", nargs="+", default=["walk", "walk12mp"])
    ap.add_argument("--frontends", nargs="+", default=list(FRONTENDS), choices=list(FRONTENDS))
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--vary-seed", action="store_true",
                    help="repeat r runs with [sfm] seed 10 r (the verification's RANSAC and the "
                         "mapper seeds tried from it): medians over seeds, not over one "
                         "seed's runs")
    ap.add_argument("--work", type=Path, default=Path("/tmp/fusemap-bench-frontend"))
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" /
                    "frontend_latest.jsonl")
    args = ap.parse_args(argv)
    sfm.quiet_pycolmap()
    args.work.mkdir(parents=True, exist_ok=True)
    found = sets(args.sets, args.work)
    rows: list[dict[str, Any]] = []
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with open(args.out, "w") as f:
        for rep in range(args.repeats):
            for set_name, (images, truth) in found.items():
                k = rep % len(args.frontends)
                for fe in args.frontends[k:] + args.frontends[:k]:
                    seed = 10 * rep if args.vary_seed else sfm.SfmOptions().seed
                    row = run_one(set_name, images, truth, fe, args.work, args.threads, seed)
                    row["repeat"] = rep
                    row["seed"] = seed
                    rows.append(row)
                    line = json.dumps(row)
                    print(line, flush=True)
                    f.write(line + "\n")
                    f.flush()
        summaries = [summarise(s, [r for r in rows if r["set"] == s]) for s in found]
        for s in summaries:
            f.write(json.dumps(s) + "\n")
    print(table(summaries))
    return 0


if __name__ == "__main__":
    sys.exit(main())
