"""Grayscale statistics of night frames and the real-frame reference ranges."""
import numpy as np
import pytest

from stages.datasets import realism


def test_statistics_known_values():
    g = np.zeros((40, 50))
    g[:, 25:] = 1.0
    s = realism.image_statistics(g)
    assert set(s) == set(realism.STATS)
    assert s["median"] == pytest.approx(0.5) and s["p5"] == 0.0 and s["p95"] == 1.0
    assert s["share_lt_0.05"] == s["share_lt_0.10"] == 0.5
    assert s["share_gt_0.90"] == s["share_gt_0.98"] == 0.5
    assert s["noise"] == 0.0  # a clean edge is structure, not noise
    # uint8 input is scaled to [0, 1]
    assert realism.image_statistics((g * 255).astype(np.uint8)) == s


def test_noise_measures_pixel_noise():
    rng = np.random.default_rng(0)
    sigma = 0.02
    g = 0.3 + np.linspace(0, 0.2, 200)[None, :] + sigma * rng.standard_normal((200, 200))
    # the residual of a 5x5 sigma-1 Gaussian blur keeps sqrt(1 - 2 g0 + sum g^2) ~ 0.87 of
    # white noise (g0 = 0.162 the kernel's centre weight, sum g^2 = 0.083)
    assert realism.image_statistics(g)["noise"] == pytest.approx(0.87 * sigma, rel=0.05)


def test_reference_table_and_bounds():
    for look, frames in realism.REAL_NIGHT_FRAMES.items():
        assert len(frames) == 3
        bounds = realism.reference_bounds(look)
        for stats in frames.values():
            assert all(realism.check_against_reference(stats, look).values())
        lo, hi = realism.REAL_NIGHT_REFERENCE[look]["median"]
        assert bounds["median"][0] < lo and bounds["median"][1] > hi
    assert realism.REAL_NIGHT_REFERENCE["nuscenes"]["median"] == (0.039, 0.118)
    assert realism.REAL_NIGHT_REFERENCE["robotcar"]["share_gt_0.98"] == (0.0195, 0.05)
    with pytest.raises(KeyError, match="unknown night look"):
        realism.reference_bounds("carla")
    with pytest.raises(ValueError, match="grayscale"):
        realism.image_statistics(np.zeros((4, 4, 3)))
    assert realism.summarise([{k: 1.0 for k in realism.STATS}, {k: 3.0 for k in realism.STATS}])["noise"] == 2.0
