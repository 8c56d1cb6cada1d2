"""Matching for the OpenCV front end (:mod:`pipeline.stages.sfm_frontend`): exact
nearest-neighbour matching of SIFT descriptors with COLMAP's rules, and :func:`match`, which
matches the pairs of a :class:`~pipeline.stages.sfm_options.PairPlan` and verifies them with
pycolmap.

One photo against its partners at once: one matrix product of the uint8 descriptors (as
float32) per block of up to :data:`MAX_BLOCK_CELLS` descriptor pairs, then per row and column
the best and second best score (:func:`_top2`, numba).  COLMAP's SIFT matching rules decide:
the angle ``acos(d1 . d2 / 512^2)`` at most :data:`MAX_DISTANCE`, Lowe's ratio
:data:`MAX_RATIO` both ways, a mutual check.  The integer dot products are exact in float32
(sums below 2^24), so the matches do not depend on the BLAS, its threads or the order.
"""

from __future__ import annotations

import threading
from collections import OrderedDict, deque
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray
from threadpoolctl import threadpool_limits

from pipeline.progress import progress as report_progress
from pipeline.stages import sfm_options
from pipeline.stages.sfm_options import PairPlan, SfmOptions

#: COLMAP's SIFT matching defaults (SiftMatchingOptions): angle between descriptors, ratio
MAX_DISTANCE = 0.7
MAX_RATIO = 0.8
#: COLMAP's cap on the matches of a pair (FeatureMatchingOptions.max_num_matches)
MAX_NUM_MATCHES = 32768
#: COLMAP's uint8 descriptors are round(512 x) of unit vectors: dot products scale by 512^2
DESCRIPTOR_SCALE = 512.0
#: descriptor pairs (rows x columns) of one matrix product; 16 M float32 = 64 MB per worker
MAX_BLOCK_CELLS = 1 << 24

#: pairs matched and verified between progress reports
VERIFY_BLOCK = 64
#: descriptors of this many photos are kept in memory while matching
DESCRIPTOR_CACHE = 64
#: lanes of the row search in :func:`_top2` (one AVX-512 register of float32)
_LANES = 16


@njit(cache=True, nogil=True, fastmath=True)
def _top2(S, offsets, r_best, r_second, r_idx, c_best, c_second, c_idx):  # pragma: no cover
    """Per row and partner segment (columns ``offsets[k]:offsets[k+1]``) the best and second
    best score and the best column (relative to the segment, -1 for an empty one); per column
    the best and second best score and the best row.  Ties keep the lowest index (as argmax).
    The row search runs in :data:`_LANES` interleaved lanes and the column update along the
    row, so that both vectorise."""
    n1, n2 = S.shape
    nseg = offsets.shape[0] - 1
    lb = np.empty(_LANES, np.float32)
    ls = np.empty(_LANES, np.float32)
    li = np.empty(_LANES, np.int32)  # int32 indices: the lanes vectorise as the float32 scores
    for j in range(n2):
        c_best[j] = -1.0
        c_second[j] = -1.0
        c_idx[j] = -1
    for i in range(n1):
        row = S[i]
        ii = np.int32(i)
        for j in range(n2):
            v = row[j]
            cb = c_best[j]
            c_second[j] = max(c_second[j], min(v, cb))
            c_idx[j] = ii if v > cb else c_idx[j]
            c_best[j] = max(cb, v)
        for k in range(nseg):
            lo = offsets[k]
            hi = offsets[k + 1]
            for lane in range(_LANES):
                lb[lane] = -1.0
                ls[lane] = -1.0
                li[lane] = -1
            end = lo + (hi - lo) // _LANES * _LANES
            for j0 in range(lo, end, _LANES):
                for lane in range(_LANES):
                    v = row[j0 + lane]
                    b = lb[lane]
                    ls[lane] = max(ls[lane], min(v, b))
                    li[lane] = np.int32(j0 + lane) if v > b else li[lane]
                    lb[lane] = max(b, v)
            b = np.float32(-1.0)
            s = np.float32(-1.0)
            bi = -1
            for j in range(end, hi):
                v = row[j]
                s = max(s, min(v, b))
                if v > b:
                    bi = j
                b = max(b, v)
            for lane in range(_LANES):  # merge the lanes: the lowest index among equal bests
                v = lb[lane]
                if li[lane] >= 0 and (v > b or (v == b and (bi < 0 or li[lane] < bi))):
                    s = max(s, b)
                    b = v
                    bi = li[lane]
                else:
                    s = max(s, v)
                s = max(s, ls[lane])
            r_best[k, i] = b
            r_second[k, i] = s
            r_idx[k, i] = bi - lo if bi >= 0 else -1


def _angle(dot: NDArray[np.float32]) -> NDArray[np.float64]:
    """COLMAP's descriptor distance: the angle between the unit vectors (a missing second best
    counts as orthogonal)."""
    x = np.clip(dot.astype(np.float64) / DESCRIPTOR_SCALE**2, 0.0, 1.0)
    return np.arccos(x)


def _passes(best: NDArray[np.float32], second: NDArray[np.float32]) -> NDArray[np.bool_]:
    """COLMAP's one-way test: best angle within MAX_DISTANCE and below MAX_RATIO x second."""
    d1, d2 = _angle(best), _angle(second)
    return (best >= 0) & (d1 <= MAX_DISTANCE) & (d1 < MAX_RATIO * d2)


_scratch = threading.local()


def match_block(d1: NDArray[np.float32], partners: list[NDArray[np.float32]]
                ) -> list[NDArray[np.uint32]]:
    """Matches (k, 2) of ``d1`` against each partner: exact nearest neighbours of the uint8
    descriptors (as float32), COLMAP's distance and ratio tests both ways, mutual check."""
    n1 = d1.shape[0]
    sizes = [p.shape[0] for p in partners]
    empty = np.zeros((0, 2), np.uint32)
    if n1 == 0 or sum(sizes) == 0:
        return [empty for _ in partners]
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    total = int(offsets[-1])
    # one scratch matrix per thread, reused: a fresh 64 MB array costs its page faults anew
    buf = getattr(_scratch, "buf", None)
    if buf is None or buf.size < n1 * total:
        buf = _scratch.buf = np.empty(max(n1 * total, MAX_BLOCK_CELLS), np.float32)
    S = buf[:n1 * total].reshape(n1, total)
    np.matmul(d1, np.concatenate(partners).T, out=S)  # integer dot products, exact in float32
    nseg = len(partners)
    r_best = np.empty((nseg, n1), np.float32)
    r_second = np.empty((nseg, n1), np.float32)
    r_idx = np.empty((nseg, n1), np.int64)
    c_best = np.empty(S.shape[1], np.float32)
    c_second = np.empty(S.shape[1], np.float32)
    c_idx = np.empty(S.shape[1], np.int32)
    _top2(S, offsets, r_best, r_second, r_idx, c_best, c_second, c_idx)
    col_ok = _passes(c_best, c_second)
    out = []
    for k in range(nseg):
        if sizes[k] == 0:
            out.append(empty)
            continue
        ok = _passes(r_best[k], r_second[k])
        rows = np.nonzero(ok)[0]
        cols = r_idx[k, rows]
        g = cols + offsets[k]
        mutual = col_ok[g] & (c_idx[g] == rows)
        m = np.column_stack([rows[mutual], cols[mutual]]).astype(np.uint32)
        out.append(m[:MAX_NUM_MATCHES])
    return out


def bounded_map(pool: ThreadPoolExecutor, fn: Any, items: Iterable[Any], ahead: int
                 ) -> Iterator[Any]:
    """``pool.map(fn, items)`` in order, taking the next item only when at most ``ahead``
    results wait (memory stays bounded when the consumer is slower than the workers)."""
    pending: deque[Any] = deque()
    for item in items:
        pending.append(pool.submit(fn, item))
        if len(pending) > ahead:
            yield pending.popleft().result()
    while pending:
        yield pending.popleft().result()


def image_table(db_path: Path) -> list[tuple[int, str, int, int]]:
    """(image id, name, camera width, camera height) of every image in the database."""
    import pycolmap  # heavy: imported where it is used

    db = pycolmap.Database.open(str(db_path))
    try:
        cams = {c.camera_id: c for c in db.read_all_cameras()}
        rows = [(int(im.image_id), im.name, int(cams[im.camera_id].width),
                 int(cams[im.camera_id].height)) for im in db.read_all_images()]
    finally:
        db.close()
    return sorted(rows)


class _PerImage:
    """Per image arrays read from the database as needed, the most recent ``capacity`` kept:
    descriptors as float32 (n, 128), keypoint positions as float64 (n, 2)."""

    def __init__(self, db: Any, what: str, capacity: int = DESCRIPTOR_CACHE) -> None:
        self.db = db
        self.what = what
        self.capacity = capacity
        self.items: OrderedDict[int, NDArray[Any]] = OrderedDict()

    def get(self, image_id: int) -> NDArray[Any]:
        if image_id in self.items:
            self.items.move_to_end(image_id)
            return self.items[image_id]
        if self.what == "descriptors":
            d = np.ascontiguousarray(self.db.read_descriptors(image_id).data, dtype=np.float32)
            if d.ndim != 2 or d.shape[0] == 0 or d.shape[1] != 128:
                d = np.zeros((0, 128), np.float32)
        else:
            k = np.asarray(self.db.read_keypoints(image_id))
            d = (np.ascontiguousarray(k[:, :2], dtype=np.float64) if k.ndim == 2 and len(k)
                 else np.zeros((0, 2), np.float64))
        self.items[image_id] = d
        while len(self.items) > self.capacity:
            self.items.popitem(last=False)
        return d


def _tasks(pairs: list[tuple[int, int]], sizes: dict[int, int]
           ) -> Iterator[tuple[int, list[int]]]:
    """The pairs grouped by their first photo, in order, each group cut so that one matrix
    product stays within MAX_BLOCK_CELLS."""
    i = 0
    while i < len(pairs):
        a = pairs[i][0]
        group: list[int] = []
        cells = 0
        while i < len(pairs) and pairs[i][0] == a:
            b = pairs[i][1]
            c = sizes[a] * sizes[b]
            if group and cells + c > MAX_BLOCK_CELLS:
                break
            group.append(b)
            cells += c
            i += 1
        yield a, group


def verification_options(seed: int) -> Any:
    """COLMAP's two-view geometry options (its defaults), RANSAC seeded: the verification of a
    pair does not depend on threads or on the other pairs."""
    import pycolmap  # heavy: imported where it is used

    opt = pycolmap.TwoViewGeometryOptions()
    opt.ransac.random_seed = int(seed)
    return opt


def match(db_path: Path, plan: PairPlan | list[tuple[str, str]], options: SfmOptions,
          work: Path) -> dict:
    """Match the pairs and verify them, on ``options.threads`` workers (inline on one): a task
    is one photo against its partners (:func:`match_block`), then each pair through pycolmap's
    ``estimate_two_view_geometry`` (the routine ``pycolmap.verify_matches`` runs, with its
    default options and a seeded RANSAC).  This thread reads the inputs and writes the matches
    and two-view geometries, in pair order.  Progress every :data:`VERIFY_BLOCK` pairs.

    ``plan``: the pairs, or a :class:`~pipeline.stages.sfm_options.PairPlan` whose sequential
    pairs are matched in rounds, one step of offsets each, a photo's next step only while the
    farthest pair of its last step had ``SEQUENTIAL_GO_ON_INLIERS`` inliers (a pair's result
    depends only on the pair, so which pairs are matched does not depend on threads either).
    ``work`` is unused (the pycolmap matcher's pair lists go there).  Returns counts."""
    import pycolmap  # heavy: imported where it is used

    del work
    if not isinstance(plan, PairPlan):
        plan = PairPlan("given", list(plan))
    ids = {name: image_id for image_id, name, _, _ in image_table(db_path)}

    def by_id(name_pairs: list[tuple[str, str]]) -> list[tuple[int, int]]:
        return [(min(ids[a], ids[b]), max(ids[a], ids[b]))
                for a, b in name_pairs if a in ids and b in ids and a != b]

    upper = len(set(by_id(plan.all_pairs())))
    report_progress("match photos", 0, upper, "pairs")
    vopt = verification_options(options.seed)
    stats = {"pairs": 0, "raw_matches": 0, "verified_pairs": 0, "inlier_matches": 0,
             "pairs_skipped": 0}
    inliers: dict[tuple[int, int], int] = {}
    db = pycolmap.Database.open(str(db_path))
    try:
        cameras = {c.camera_id: c for c in db.read_all_cameras()}
        camera_of = {im.image_id: cameras[im.camera_id] for im in db.read_all_images()}
        sizes = {i: db.num_keypoints_for_image(i) for i in camera_of}
        descriptors = _PerImage(db, "descriptors")
        keypoints = _PerImage(db, "keypoints")
        workers = max(1, options.threads)

        def task(a: int, bs: list[int]) -> tuple[Any, ...]:
            """A task's inputs, read here (one thread uses the database)."""
            return (a, bs, descriptors.get(a), [descriptors.get(b) for b in bs],
                    keypoints.get(a), [keypoints.get(b) for b in bs],
                    camera_of[a], [camera_of[b] for b in bs])

        def solve(t: tuple[Any, ...]) -> tuple[int, list[int], list[Any], list[Any]]:
            """Match one photo against its partners, then verify each pair (pycolmap releases
            the GIL while it estimates, so the workers verify in parallel)."""
            a, bs, d_a, d_bs, k_a, k_bs, c_a, c_bs = t
            found = match_block(d_a, d_bs)
            tvgs = [pycolmap.estimate_two_view_geometry(c_a, k_a, c_b, k_b, m, vopt)
                    for m, k_b, c_b in zip(found, k_bs, c_bs, strict=True)]
            return a, bs, found, tvgs

        def results(tasks: list[tuple[int, list[int]]]
                    ) -> Iterator[tuple[int, list[int], list[Any], list[Any]]]:
            if workers == 1:
                for a, bs in tasks:
                    yield solve(task(a, bs))
                return
            with ThreadPoolExecutor(max_workers=workers) as pool:
                yield from bounded_map(pool, solve, (task(a, bs) for a, bs in tasks),
                                        2 * workers + 2)

        def run_round(pairs: list[tuple[int, int]]) -> None:
            pairs = sorted(set(pairs) - inliers.keys())
            for a, bs, found, tvgs in results(list(_tasks(pairs, sizes))):
                with pycolmap.DatabaseTransaction(db):
                    for b, m, tvg in zip(bs, found, tvgs, strict=True):
                        db.write_matches(a, b, m)
                        db.write_two_view_geometry(a, b, tvg)
                        n_in = len(tvg.inlier_matches)
                        inliers[(a, b)] = n_in
                        stats["raw_matches"] += int(len(m))
                        stats["inlier_matches"] += n_in
                        stats["verified_pairs"] += int(n_in >= vopt.min_num_inliers)
                before = stats["pairs"]
                stats["pairs"] += len(bs)
                if stats["pairs"] // VERIFY_BLOCK > before // VERIFY_BLOCK:
                    report_progress("match photos", stats["pairs"], upper, "pairs")

        go_on_inliers = max(vopt.min_num_inliers, sfm_options.SEQUENTIAL_GO_ON_INLIERS)

        def goes_on(i: int, d: int) -> bool:
            """Whether photo ``i``'s pair ``d`` photos on was matched with enough inliers."""
            if i + d >= len(plan.sequence):
                return False
            pair = by_id([(plan.sequence[i], plan.sequence[i + d])])
            return bool(pair) and inliers.get(pair[0], 0) >= go_on_inliers

        # one BLAS thread per worker (each runs one product at a time); every BLAS in the
        # process, numpy's and scipy's being two: otherwise 2 workers ran 4 threads on 2 cores
        with threadpool_limits(limits=1, user_api="blas"):
            active = list(range(len(plan.sequence)))
            pending = plan.pairs  # the pairs matched whatever happens go with the first round
            for lo, hi in plan.steps():
                run_round(by_id(pending + [pr for i in active
                                           for pr in plan.sequential(i, lo, hi)]))
                pending = []
                active = [i for i in active if goes_on(i, hi)]
            if pending:  # no sequential steps
                run_round(by_id(pending))
        stats["pairs_skipped"] = upper - stats["pairs"]
        report_progress("match photos", stats["pairs"], stats["pairs"], "pairs")
    finally:
        db.close()
    return stats
