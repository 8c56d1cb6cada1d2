"""The ``[sfm]`` options and the pairs of photos they select for matching.

Both SfM front ends read them: pycolmap's (:mod:`pipeline.stages.sfm`) and the OpenCV one
(:mod:`pipeline.stages.sfm_frontend`); the stage picks the pairs (:func:`image_pairs`) and
hands them to either.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from pipeline.options import COUNT, NON_NEGATIVE, THREADS, Range, option

#: ``[sfm] extractor`` and ``pairing`` values
EXTRACTORS = ("opencv", "colmap")
PAIRINGS = ("auto", "exhaustive", "geotagged")


@dataclass
class SfmOptions:
    """``[sfm]`` in fusemap.toml."""

    max_image_size: int = option(
        1024, "longest image side for feature extraction, px", range=COUNT)
    max_num_features: int = option(4096, "SIFT features per image", range=COUNT)
    # the front end: "opencv" (OpenCV SIFT on a reduced JPEG decode, RootSIFT, an exact block
    # matcher; pipeline.stages.sfm_frontend) or "colmap" (pycolmap's own extraction and
    # matcher); both write a COLMAP database that pycolmap's geometric verification and mapper
    # use.  "colmap" stays the default: the OpenCV front end (COLMAP's keypoints found as
    # VLFeat finds them) is 3.3x faster on the sample walk with a 15 % lower camera RMSE, 3.0x
    # on 12 MP photos, but registers fewer real photos (Lund: 26 of 29 against 28;
    # benchmarks/bench_frontend.py)
    extractor: str = option(
        "colmap", 'feature extractor: "colmap" (pycolmap SIFT) or "opencv"', choices=EXTRACTORS)
    # the pairs matched (image_pairs): "auto" is "geotagged" for the OpenCV front end (a
    # geotagged walk longer than 2 x sequential_overlap: its sequential pairs plus spatial
    # neighbours, whatever its size) and as before for pycolmap's (every pair up to
    # exhaustive_max_images photos); or "geotagged", or "exhaustive"
    pairing: str = option(
        "auto", 'which photos are matched: "auto", "exhaustive" or "geotagged"', choices=PAIRINGS)
    exhaustive_max_images: int = option(
        40, "up to this many photos every pair is matched", range=NON_NEGATIVE)
    sequential_overlap: int = option(10, "longer sets: each photo against its next N", range=COUNT)
    spatial_neighbours: int = option(
        8, "longer geotagged sets: also each against its N nearest", range=NON_NEGATIVE)
    # a geotagged walk's sequential pairs (OpenCV front end) nearest first: a photo is matched
    # with its next partner only while its last pair had SEQUENTIAL_GO_ON_INLIERS inliers.
    # Inliers fall with the distance along the walk (sample walk, medians: 273, 127, 81, 59,
    # 45, 31, 24, 17 at 1-8 photos apart) and a pair that fails verification costs its RANSAC
    # the most (about 30 ms against 7): 224 -> 173 pairs, matching 4.8 -> 3.4 s, camera RMSE
    # 0.054 -> 0.063 m (pycolmap's own front end 0.078; benchmarks/bench_frontend.py)
    sequential_stop: bool = option(
        True,
        "geotagged walks (OpenCV front end): each photo's next photos nearest first, "
        "stopping after a weak pair (under 30 inliers)")
    threads: int = option(2, "pycolmap threads", range=THREADS)
    seed: int = option(0, "mapper random seed", range=NON_NEGATIVE)
    mapping_attempts: int = option(
        3,
        "mapper seeds tried (seed, seed + 1, ...); the best model is kept",
        range=Range(1, True, 20))
    # the mapper's own initial pair can start a model on a wrong branch: on one simulated walk
    # the first six photos land 8-39 m off in about 9 of 10 runs whatever the seed (mean
    # reprojection error 0.72 px against 0.44 px); a start further into the set does not
    init_pair_attempts: int = option(
        2,
        "also map from this many initial pairs spread over the capture order (photo k/(N+1) "
        "with its best-verified partner 2-4 photos later); the best model is kept",
        range=Range(0, True, 10))
    min_model_size: int = option(3, "smaller models are dropped", range=Range(2))
    single_camera: bool = option(
        True, "one camera for all photos (one phone); false: one per photo")
    # a walk is forward motion: COLMAP's defaults (0.95, 16 deg, 100) find no initial pair in
    # street sequences such as the Lund set; these register all 29 of its photos
    init_max_forward_motion: float = option(
        0.9999,
        "the initial pair may move this much along the view direction",
        range=Range(0.0, False, 1.0))
    init_min_tri_angle_deg: float = option(
        2.0,
        "the initial pair's least triangulation angle, degrees",
        range=Range(0.0, False, 90.0))
    init_min_num_inliers: int = option(
        30, "the initial pair's least verified matches", range=COUNT)
    # bundle adjustment refines the focal length (then pipeline.photos.intrinsics holds it at the
    # EXIF prior where the images cannot separate it from the distance); false: the focal is
    # held at the EXIF value throughout (principal point: never refined, as in COLMAP)
    refine_focal: bool = option(
        True,
        "refine the focal length where the images can tell it from the distance (else "
        "held at the EXIF value)")
    # the lens's radial distortion (COLMAP's SIMPLE_RADIAL k): refined in bundle adjustment;
    # false: held at 0, for photos whose camera removed its distortion (most phones, many
    # drones); in nadir photos of flat ground the refined term trades off against a dome
    # (pipeline.photos.intrinsics)
    refine_radial: bool = option(
        True,
        "refine the lens's radial distortion (false: hold it at 0, for photos the camera "
        "already undistorted)")


#: a walk's sequential partners are matched this many photos at a time, nearest first
SEQUENTIAL_STEP = 1
#: a photo goes on to its next step while its last step's farthest pair has this many inliers
#: (twice COLMAP's least for a verified pair: the next pair would be about 0.7 times as strong)
SEQUENTIAL_GO_ON_INLIERS = 30


@dataclass(frozen=True)
class PairPlan:
    """The pairs of photos to match (:func:`pair_plan`): ``pairs`` every time; then, when
    ``overlap`` > 0, each photo of ``sequence`` (the capture order) against its next
    ``overlap`` photos, nearest first, :data:`SEQUENTIAL_STEP` at a time: a photo's next step
    is matched only while the farthest pair of its previous step had
    :data:`SEQUENTIAL_GO_ON_INLIERS` inliers.  With ``overlap`` 0 every pair is in
    ``pairs``."""

    how: str
    pairs: list[tuple[str, str]]
    sequence: list[str] = field(default_factory=list)
    overlap: int = 0

    def steps(self) -> list[tuple[int, int]]:
        """The sequential steps: (nearest, farthest) offset of each, nearest first."""
        step = SEQUENTIAL_STEP
        return [(lo, min(lo + step - 1, self.overlap)) for lo in range(1, self.overlap + 1, step)]

    @cached_property
    def _always(self) -> frozenset[tuple[str, str]]:
        return frozenset(self.pairs)

    def sequential(self, i: int, lo: int, hi: int) -> list[tuple[str, str]]:
        """Photo ``i``'s sequential pairs at offsets ``lo``-``hi`` (those not in ``pairs``)."""
        always = self._always
        out = []
        for d in range(lo, hi + 1):
            if i + d < len(self.sequence):
                pair = (self.sequence[i], self.sequence[i + d])
                if pair not in always:
                    out.append(pair)
        return out

    def all_pairs(self) -> list[tuple[str, str]]:
        """Every pair the plan may match: the upper bound, and what pycolmap's matcher gets."""
        seq = [pr for i in range(len(self.sequence)) for pr in self.sequential(i, 1, self.overlap)]
        return self.pairs + seq

    def key(self) -> list[object]:
        """What the matches depend on (for the cache)."""
        return [self.pairs, self.sequence, self.overlap, SEQUENTIAL_STEP,
                SEQUENTIAL_GO_ON_INLIERS]


def image_pairs(names: list[str], options: SfmOptions,
                geotags: list[tuple[float, float] | None] | None = None
                ) -> tuple[str, list[tuple[str, str]]]:
    """Every pair :func:`pair_plan` may match, and how they were chosen."""
    plan = pair_plan(names, options, geotags)
    at = {name: k for k, name in enumerate(names)}
    return plan.how, sorted(plan.all_pairs(), key=lambda p: (at[p[0]], at[p[1]]))


def pair_plan(names: list[str], options: SfmOptions,
              geotags: list[tuple[float, float] | None] | None = None) -> PairPlan:
    """The pairs of photos to match and how they were chosen (``options.pairing``).  The names'
    order is taken as the capture order (a phone numbers its photos so).

    Every pair for a small set (up to ``exhaustive_max_images``); a longer set: each photo with
    its next ``sequential_overlap`` and at quadratic offsets 2^k, plus, when photos are
    geotagged, each with its ``spatial_neighbours`` nearest by geotag (a walk that comes back
    past a place).  ``"geotagged"`` (the OpenCV front end's ``"auto"``) takes fewer pairs for a
    geotagged set (at least half the photos tagged) longer than 2 x ``sequential_overlap``,
    whatever its size: the sequential pairs without the quadratic offsets plus the spatial
    neighbours, and with the OpenCV front end and ``sequential_stop`` the sequential pairs
    staged nearest first (:class:`PairPlan`).  ``"exhaustive"``: every pair."""
    n = len(names)
    tagged = [i for i, g in enumerate(geotags or []) if g is not None]
    spatial = options.spatial_neighbours > 0 and len(tagged) > options.spatial_neighbours
    walk = (options.pairing == "geotagged"
            or (options.pairing == "auto" and options.extractor == "opencv")) \
        and spatial and 2 * len(tagged) >= n and n > 2 * options.sequential_overlap
    if options.pairing == "exhaustive" or (not walk and n <= options.exhaustive_max_images):
        return PairPlan("exhaustive",
                        [(names[i], names[j]) for i in range(n) for j in range(i + 1, n)])
    staged = walk and options.sequential_stop and options.extractor == "opencv"
    offs = set(range(1, options.sequential_overlap + 1))
    how = f"sequential (overlap {options.sequential_overlap}"
    if not walk:
        offs |= {1 << k for k in range(options.sequential_overlap)}  # quadratic overlap
        how += ", quadratic"
    if staged:
        how += (f", nearest first while the last has {SEQUENTIAL_GO_ON_INLIERS} inliers"
                if SEQUENTIAL_STEP == 1 else
                f", nearest first {SEQUENTIAL_STEP} at a time while the farthest has "
                f"{SEQUENTIAL_GO_ON_INLIERS} inliers")
    how += ")"
    seq = {(i, i + d) for i in range(n) for d in offs if i + d < n}
    pairs = set() if staged else set(seq)
    if spatial:
        assert geotags is not None
        ll = np.array([geotags[i] for i in tagged], dtype=np.float64)
        lat0 = np.radians(np.mean(ll[:, 0]))
        xy = np.column_stack([np.radians(ll[:, 1]) * np.cos(lat0), np.radians(ll[:, 0])])
        xy *= 6.371e6
        k = options.spatial_neighbours + 1
        _, nb = cKDTree(xy).query(xy, k=k)
        before = len(pairs | seq)
        for a_i, row in enumerate(nb):
            for b_i in row[1:]:
                i, j = sorted((tagged[a_i], tagged[int(b_i)]))
                if i != j:
                    pairs.add((i, j))
        how += f" + spatial ({options.spatial_neighbours} nearest geotags, " \
               f"{len(pairs | seq) - before} more pairs)"
    named = [(names[i], names[j]) for i, j in sorted(pairs)]
    if staged:
        return PairPlan(how, named, list(names), options.sequential_overlap)
    return PairPlan(how, named)
