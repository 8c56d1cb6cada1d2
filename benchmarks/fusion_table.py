"""Render ``bench_fusion.py`` JSON lines as a markdown table and check fusemap default mode's bars.

    python benchmarks/fusion_table.py benchmarks/results/fusion_latest.jsonl

Bars (default mode, per row): ratio (default RMSE / better GTSAM) <= 1.1; RMSE <= raw GNSS;
heading error at the end <= 3 deg where GTSAM resolves the heading, read by GTSAM's own
marginal: its heading sigma at the end (the better of plain and Huber) <= 1.5 deg, so that its 2
sigma is within the 3 deg (rows where GTSAM's *error* is <= 3 deg but its sigma is wider, a draw
inside its own uncertainty, are listed under "listed, not bars" with both sigmas);
2-sigma coverage within [0.85, 0.99] on each axis pooled over the simulated runs; walk_600s
under 10 s; accelerometer and gyro bias at the end within 20 % of a constant true bias.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

#: GTSAM resolves the heading where its marginal sigma at the end is within this: 2 sigma
#: inside the 3-degree bar
GTSAM_RESOLVED_SIGMA_DEG = 1.5
#: the bias bar (a known simulated bias within 20 %) holds for a constant bias; a drifting bias
#: at the last rigid body and the ellipse's (no rest, constant turning) are listed, not barred
CONSTANT_BIAS_SCENARIOS = ("walk_bias_const",)
BIAS_SCENARIOS = ("walk_bias_const", "walk_bias_drift", "ellipse_bias_0.1")
D = "fusemap_default_"


def _f(x, nd=2) -> str:
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def table(rows: list[dict]) -> str:
    head = ("| scenario | seed | raw | default | blocks | GTSAM plain | GTSAM Huber | ratio | "
            "cov2 e/n/u | hdg err end (sigma) | resolved | GTSAM hdg err end p/H (its sigma) | "
            "default s |")
    lines = [head, "|" + "|".join(["---"] * (head.count("|") - 1)) + "|"]
    for r in rows:
        if "error" in r and D + "rmse_m" not in r:
            lines.append(f"| {r.get('scenario')} | {_f(r.get('seed'))} | ERROR: {r['error']} |")
            continue
        cov = "/".join(_f(r.get(D + f"cov2_{a}")) for a in "enu")
        hd = f"{_f(r.get(D + 'heading_err_end_deg'))} ({_f(r.get(D + 'heading_sigma_end_deg'))})"
        gh = (f"{_f(r.get('gtsam_plain_heading_err_end_deg'))}/"
              f"{_f(r.get('gtsam_huber_heading_err_end_deg'))}")
        gs = [r.get(f"gtsam_{k}_heading_sigma_end_deg") for k in ("plain", "huber")]
        if any(x is not None for x in gs):
            gh += f" ({_f(gs[0], 1)}/{_f(gs[1], 1)})"
        default = _f(r.get(D + "rmse_m"), 3) if D + "error" not in r else "ERROR"
        lines.append(
            f"| {r['scenario']} | {_f(r.get('seed'))} | {_f(r.get('raw_gnss_rmse_m'), 3)} | "
            f"{default} | {_f(r.get('fusemap_blocks_rmse_m'), 3)} | "
            f"{_f(r.get('gtsam_plain_rmse_m'), 3)} | {_f(r.get('gtsam_huber_rmse_m'), 3)} | "
            f"{_f(r.get('ratio'), 3)} | {cov} | {hd} | {_f(r.get(D + 'heading_resolved'))} | "
            f"{gh} | {_f(r.get(D + 's'))} |")
    return "\n".join(lines)


def failures(rows: list[dict]) -> list[str]:
    out = []
    for r in rows:
        tag = f"{r.get('scenario')} seed {r.get('seed')}"
        if "error" in r or D + "error" in r:
            out.append(f"{tag}: fusemap default raised: {r.get(D + 'error') or r.get('error')}")
            continue
        rm, raw, ratio = r.get(D + "rmse_m"), r.get("raw_gnss_rmse_m"), r.get("ratio")
        if ratio is not None and ratio > 1.1:
            out.append(f"{tag}: ratio {ratio:.3f} > 1.1 (default {rm}, better GTSAM "
                       f"{r.get('better_gtsam')})")
        if rm is not None and raw is not None and rm > raw:
            out.append(f"{tag}: RMSE {rm} > raw GNSS {raw}")
        he = r.get(D + "heading_err_end_deg")
        gs = _gtsam(r, "sigma")
        if gs and min(gs) <= GTSAM_RESOLVED_SIGMA_DEG and he is not None and he > 3.0:
            out.append(f"{tag}: heading error at end {he} deg > 3 where GTSAM's own sigma is "
                       f"{min(gs)} deg")
        if r.get("scenario") == "walk_600s" and (r.get(D + "s") or 0) >= 10.0:
            out.append(f"{tag}: default took {r.get(D + 's')} s >= 10 s")
        if r.get("scenario") in CONSTANT_BIAS_SCENARIOS:
            out += [f"{m} > 0.2" for m in _bias_misses(r, tag)]
    sims = [r for r in rows if D + "cov2_e" in r
            and not str(r.get("scenario")).startswith("independent")]
    if sims:
        for a in "enu":
            c = sum(r[D + f"cov2_{a}"] for r in sims) / len(sims)
            if not 0.85 <= c <= 0.99:
                out.append(f"2-sigma coverage {a} pooled over {len(sims)} simulated runs = "
                           f"{c:.3f} outside [0.85, 0.99]")
    return out


def notes(rows: list[dict]) -> list[str]:
    """Not bars, listed: single runs' coverage outside [0.85, 0.99] (one run's errors are
    mostly its mean GNSS error, so its coverage is near 0 or 1), the bias errors of the
    drifting and ellipse scenarios, and heading errors beyond 3 deg where GTSAM's error is
    within 3 deg but its own sigma says it had not resolved the heading."""
    out = []
    for r in rows:
        tag = f"{r.get('scenario')} seed {r.get('seed')}"
        for a in "enu":
            c = r.get(D + f"cov2_{a}")
            if c is not None and not 0.85 <= c <= 0.99 and (
                    c < 0.5 or str(r.get("scenario")).startswith("independent")):
                out.append(f"{tag}: 2-sigma coverage {a} = {c}")
        if r.get("scenario") in BIAS_SCENARIOS and r.get("scenario") not in \
                CONSTANT_BIAS_SCENARIOS:
            out += _bias_misses(r, tag)
        ge, gs, he = _gtsam(r, "err"), _gtsam(r, "sigma"), r.get(D + "heading_err_end_deg")
        if ge and min(ge) <= 3.0 and he is not None and he > 3.0 and not (
                gs and min(gs) <= GTSAM_RESOLVED_SIGMA_DEG):
            out.append(f"{tag}: heading error at end {he} deg (sigma "
                       f"{r.get(D + 'heading_sigma_end_deg')}) where GTSAM's error is "
                       f"{min(ge)} deg but its own sigma {min(gs) if gs else None} deg")
    return out


def _gtsam(r: dict, what: str) -> list[float]:
    """GTSAM's heading error or marginal sigma at the end (``what``: "err" or "sigma"),
    plain and Huber, those present."""
    return [x for x in (r.get(f"gtsam_plain_heading_{what}_end_deg"),
                        r.get(f"gtsam_huber_heading_{what}_end_deg")) if x is not None]


def _bias_misses(r: dict, tag: str) -> list[str]:
    """The row's accelerometer and gyro biases at the end more than 20 % off the truth."""
    out = []
    for k in ("accel_bias", "gyro_bias"):
        e = r.get(D + f"{k}_rel_err")
        if e is None or e > 0.2:
            out.append(f"{tag}: {k} at end {r.get(D + k + '_end')} vs truth "
                       f"{r.get(D + k + '_truth_end')}: relative error {e}")
    return out


def pooled_coverage(rows: list[dict]) -> str:
    """2-sigma coverage averaged over each scenario's seeds (and over all simulated rows): one
    run's errors are strongly correlated along the track (mostly the mean GNSS error), so a
    single run's coverage is close to 0 or 1 and only the pooled share is a calibration check."""
    groups: dict[str, list[dict]] = {}
    for r in rows:
        if D + "cov2_e" in r:
            groups.setdefault(r["scenario"], []).append(r)
    sims = [r for k, v in groups.items() if not k.startswith("independent") for r in v]
    lines = ["| scenario | runs | cov2 e | cov2 n | cov2 u |", "|---|---|---|---|---|"]
    for name, v in [*groups.items(), ("all simulated", sims)]:
        if not v:
            continue
        c = [sum(r[D + f"cov2_{a}"] for r in v) / len(v) for a in "enu"]
        lines.append(f"| {name} | {len(v)} | {c[0]:.3f} | {c[1]:.3f} | {c[2]:.3f} |")
    return "\n".join(lines)


def heading_calibration(rows: list[dict]) -> str:
    """Where fusemap reports the heading resolved: the RMS of (error at the end / its reported
    sigma) per solver, over the simulated rows (1 when a sigma is honest), and the share
    within 2 sigma."""
    lines = ["| solver | rows | RMS error/sigma | within 2 sigma |", "|---|---|---|---|"]
    for name, err, sig in (("fusemap default", D + "heading_err_end_deg",
                            D + "heading_sigma_end_deg"),
                           ("GTSAM plain", "gtsam_plain_heading_err_end_deg",
                            "gtsam_plain_heading_sigma_end_deg"),
                           ("GTSAM Huber", "gtsam_huber_heading_err_end_deg",
                            "gtsam_huber_heading_sigma_end_deg")):
        z = [r[err] / r[sig] for r in rows
             if r.get(D + "heading_resolved") and not str(r.get("scenario")).startswith(
                 "independent") and r.get(err) is not None and r.get(sig)]
        if z:
            rms = math.sqrt(sum(x * x for x in z) / len(z))
            inside = sum(abs(x) <= 2.0 for x in z) / len(z)
            lines.append(f"| {name} | {len(z)} | {rms:.2f} | {inside:.0%} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("jsonl", type=Path)
    a = ap.parse_args()
    rows = [json.loads(x) for x in a.jsonl.read_text().splitlines() if x.strip()]
    print(table(rows))
    print()
    print("## 2-sigma coverage pooled over seeds")
    print(pooled_coverage(rows))
    print()
    print("## heading at the end: error over the reported sigma (rows resolved by fusemap)")
    print(heading_calibration(rows))
    print()
    fails = failures(rows)
    print(f"## bar failures ({len(fails)})")
    for f in fails:
        print(f"- {f}")
    more = notes(rows)
    print()
    print(f"## listed, not bars ({len(more)})")
    for f in more:
        print(f"- {f}")


if __name__ == "__main__":
    main()
