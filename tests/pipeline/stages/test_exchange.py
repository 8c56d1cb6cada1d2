"""The messages between the similarity fit and the fusion (pipeline.stages.exchange)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from pipeline.project import Project
from pipeline.stages.exchange import (
    Fusions,
    SfmHeadings,
    headings_agree,
    sfm_headings,
    sfm_positions,
)
from pipeline.stages.fuse import FuseOptions
from pipeline.stages.georef import Similarity
from pipeline.stages.timesync import (
    PHONE_CAMERA_FROM_DEVICE,
    CameraFromDeviceSource,
    OffsetSource,
    TimeSync,
)

#: rounding of the messages (6 decimals), s and m
MESSAGE_ATOL = 1e-6


def _sync(cfd: CameraFromDeviceSource) -> TimeSync:
    return TimeSync(2.0, OffsetSource.CALIBRATION, PHONE_CAMERA_FROM_DEVICE, cfd)


def test_headings_agree_within_a_share_of_their_sigma() -> None:
    a = SfmHeadings([0.0, 1.0, 2.0, 3.0], [0.1] * 4, [0.04] * 4, "x")
    assert not headings_agree(a, None)
    assert headings_agree(SfmHeadings(a.t_s, [0.1 + 1e-4] * 4, a.sigma_rad, "x"), a)
    assert not headings_agree(SfmHeadings(a.t_s, [0.2] * 4, a.sigma_rad, "x"), a)
    assert not headings_agree(SfmHeadings(a.t_s[:3], [0.1] * 3, [0.04] * 3, "x"), a)


def test_sfm_headings_need_a_known_mounting_and_a_worse_fused_heading() -> None:
    n = 5
    W = np.tile(np.eye(3), (n, 1, 1))
    sim = Similarity(1.0, np.eye(3), np.zeros(3), {"rotation_sigma_deg": [0.1, 0.1, 0.2]})
    t = np.arange(n, dtype=float) + 100.0
    fused = SimpleNamespace(report={"heading": {"sigma_deg": 5.0}})
    kw = dict(min_sigma_deg=0.5, photo_sigma_deg=1.0)
    assert sfm_headings(W, sim, _sync(CameraFromDeviceSource.PHONE_DEFAULT), t, fused,
                        **kw) is None
    h = sfm_headings(W, sim, _sync(CameraFromDeviceSource.HAND_EYE), t, fused, **kw)
    assert h is not None and h.source == "georeferenced SfM cameras (5 photos)"
    np.testing.assert_allclose(h.t_s, t - 2.0, atol=MESSAGE_ATOL)
    expected = np.sqrt(n * np.radians(0.5) ** 2 + np.radians(1.0) ** 2)
    np.testing.assert_allclose(h.sigma_rad, expected, atol=MESSAGE_ATOL)
    assert list(h.as_dict()) == ["t_s", "heading_rad", "sigma_rad", "outlier_prob", "source"]
    better = SimpleNamespace(report={"heading": {"sigma_deg": 0.1}})
    assert sfm_headings(W, sim, _sync(CameraFromDeviceSource.HAND_EYE), t, better,
                        **kw) is None


def test_sfm_positions_carry_the_fit_and_the_centre_noise() -> None:
    sim = Similarity(2.0, np.eye(3), np.array([1.0, 0.0, 0.0]), {}, cov=np.zeros((7, 7)))
    c = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0]])
    p = sfm_positions(c, sim, np.array([10.0, np.nan]), _sync(CameraFromDeviceSource.HAND_EYE),
                      {"lat_deg": 0.0, "lon_deg": 0.0, "h_m": 0.0}, sigma_m=0.05)
    assert p.t_s == [8.0] and p.enu_m == [[1.0, 0.0, 0.0]]
    np.testing.assert_allclose(p.sigma_m, [[0.05] * 3], atol=MESSAGE_ATOL)


def test_no_log_no_fusion(tmp_path) -> None:
    fuse = Fusions(Project(tmp_path), None, FuseOptions(), SimpleNamespace(folder=None), None)
    assert fuse(None, None, "fusion") is None


def test_the_trajectory_keeps_the_logs_sigma_where_the_sfm_centres_would_shrink_it() -> None:
    """The SfM centres were placed by the log's own track: the trajectory fused with them
    keeps, at every time, a sigma no smaller than the log's fusion (interpolated to its
    times), and takes a smaller one of its own nowhere; its positions stay its own."""
    from pipeline.stages.exchange import with_log_sigma
    from pipeline.stages.fuse import FuseResult

    def result(t, sigma, shift=0.0):
        n = len(t)
        return FuseResult(t_unix_s=np.asarray(t, float), enu_m=np.full((n, 3), shift),
                          sigma_enu_m=np.asarray(sigma, float), velocity_m_s=np.zeros((n, 3)),
                          world_from_device=np.broadcast_to(np.eye(3), (n, 3, 3)).copy(),
                          heading_sigma_rad=np.zeros(n), origin={}, report={"x": 1})

    fused = result([0.0, 2.0], [[1.0, 1.0, 2.0], [1.0, 3.0, 2.0]])
    track = result([0.0, 1.0, 2.0], [[0.3, 0.3, 0.4], [0.3, 2.5, 0.4], [1.5, 0.3, 0.4]], 0.7)
    out = with_log_sigma(track, fused)
    assert np.allclose(out.sigma_enu_m, [[1.0, 1.0, 2.0], [1.0, 2.5, 2.0], [1.5, 3.0, 2.0]])
    assert np.array_equal(out.enu_m, track.enu_m) and out.report["x"] == 1
    assert out.report["sigma_median_m"] == [1.0, 2.5, 2.0]
    assert "without the SfM camera centres" in out.report["sigma_from"]
    assert np.allclose(track.sigma_enu_m[0], [0.3, 0.3, 0.4])  # the input is untouched
