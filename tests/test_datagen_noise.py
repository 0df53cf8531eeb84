"""sim_backend.noise: the depth-noise model's statistics, seeding, and the off switch."""

from __future__ import annotations

import numpy as np
import pytest

from cell.errors import ConfigError
from sim_backend.noise import DepthNoise, apply_depth_noise, edge_mask, fractal_noise

ONLY_PIXEL = DepthNoise(perlin_std=0.0, missing_fraction=0.0, flying_prob=0.0, depth_unit=0.0)


def _plane(z: float, shape=(240, 320)) -> np.ndarray:
    return np.full(shape, z, dtype=np.float32)


def _step() -> np.ndarray:
    d = _plane(1.0)
    d[80:160, 100:220] = 0.9  # a 10 cm step: a box on a floor
    return d


def test_off_is_the_identity():
    d = _step()
    d[5, 5] = 0.0
    d[6, 6] = np.nan
    out = apply_depth_noise(d, DepthNoise.off(), np.random.default_rng(0))
    np.testing.assert_array_equal(out, d)
    assert out is not d and out.dtype == np.float32


def test_per_pixel_noise_is_zero_mean_and_grows_with_depth_squared():
    rng = np.random.default_rng(1)
    near = apply_depth_noise(_plane(0.6), ONLY_PIXEL, rng) - 0.6
    far = apply_depth_noise(_plane(1.2), ONLY_PIXEL, rng) - 1.2
    s_near, s_far = near.std(), far.std()
    assert s_near == pytest.approx(0.001 * 0.36, rel=0.05)
    assert s_far == pytest.approx(0.001 * 1.44, rel=0.05)
    assert s_far / s_near == pytest.approx(4.0, rel=0.08)
    assert abs(near.mean()) < 0.02 * s_near and abs(far.mean()) < 0.02 * s_far


def test_smooth_distortion_is_low_frequency_with_the_configured_amplitude():
    cfg = DepthNoise(pixel_std=0.0, missing_fraction=0.0, flying_prob=0.0, depth_unit=0.0, perlin_std=0.002)
    dev = apply_depth_noise(_plane(1.0, (480, 640)), cfg, np.random.default_rng(2)).astype(np.float64) - 1.0
    assert dev.std() == pytest.approx(0.002, rel=0.02)
    assert abs(dev.mean()) < 1e-4
    # neighbouring pixels almost equal: smooth, unlike white noise (whose differences are sqrt(2) x std)
    assert np.abs(np.diff(dev, axis=1)).mean() < 0.05 * dev.std()
    f = fractal_noise((120, 160), 4.0, 3, 0.5, np.random.default_rng(3))
    assert f.shape == (120, 160) and abs(f.mean()) < 1e-9 and f.std() == pytest.approx(1.0)


def test_missing_pixels_near_the_configured_fraction_and_invalid_stays_invalid():
    cfg = DepthNoise(pixel_std=0.0, perlin_std=0.0, flying_prob=0.0, missing_fraction=0.05)
    d = _plane(1.0, (400, 500))
    d[:10] = 0.0
    out = apply_depth_noise(d, cfg, np.random.default_rng(4))
    assert np.all(out[:10] == 0)
    frac = np.mean(out[10:] == 0)
    assert frac == pytest.approx(0.05, abs=0.004)
    kept = out[10:][out[10:] > 0]
    np.testing.assert_allclose(kept, 1.0, atol=0.00025)  # only quantised


def test_flying_pixels_only_at_depth_edges_and_between_the_two_surfaces():
    cfg = DepthNoise(pixel_std=0.0, perlin_std=0.0, missing_fraction=0.0, flying_prob=1.0, depth_unit=0.0)
    d = _step()
    out = apply_depth_noise(d, cfg, np.random.default_rng(5))
    changed = out != d
    edge, _, _ = edge_mask(d.astype(np.float64), d > 0, cfg.edge_jump)
    assert changed.sum() > 0.8 * edge.sum() > 0
    assert not np.any(changed & ~edge)
    # the edge band is the 1-pixel ring on each side of the step
    rows, cols = np.nonzero(changed)
    near_step = ((np.abs(rows - 80) <= 1) | (np.abs(rows - 159) <= 1)) & (cols >= 98) & (cols <= 221) \
        | ((np.abs(cols - 100) <= 1) | (np.abs(cols - 219) <= 1)) & (rows >= 78) & (rows <= 161)
    assert near_step.all()
    assert np.all((out[changed] >= 0.9) & (out[changed] <= 1.0))


def test_the_generator_decides_everything():
    d = _step()
    a = apply_depth_noise(d, DepthNoise(), np.random.default_rng(7))
    b = apply_depth_noise(d, DepthNoise(), np.random.default_rng(7))
    c = apply_depth_noise(d, DepthNoise(), np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.all(np.abs(a[a > 0] - d[a > 0]) < 0.11)


def test_bad_parameters_are_refused():
    with pytest.raises(ConfigError):
        DepthNoise(missing_fraction=1.5)
    with pytest.raises(ConfigError):
        DepthNoise(pixel_std=-1.0)
