"""Kinect-style noise: the axial model at 2 m, edge dropouts, quantisation, range, seeding."""

from __future__ import annotations

import numpy as np
import pytest

from sim_sensor.noise import KinectNoise

SHAPE = (240, 320)


def test_axial_noise_at_two_metres_follows_the_model() -> None:
    noise = KinectNoise(edge_dropout=0.0, hole_seeds=0.0, speckle=0.0)
    clean = np.full(SHAPE, 2.0, np.float32)
    noisy = noise.apply(clean, np.random.default_rng(0))
    expected = 0.0012 + 0.0019 * (2.0 - 0.4) ** 2  # 6.06 mm
    assert np.all(noisy > 0)
    assert np.std(noisy - 2.0) == pytest.approx(expected, rel=0.2)
    assert abs(float(np.mean(noisy - 2.0))) < 0.001  # unbiased
    far = noise.apply(np.full(SHAPE, 4.0, np.float32), np.random.default_rng(1))
    assert np.std(far - 4.0) == pytest.approx(0.0012 + 0.0019 * 3.6**2, rel=0.2)


def test_values_are_whole_millimetres() -> None:
    clean = np.random.default_rng(2).uniform(0.5, 4.0, SHAPE).astype(np.float32)
    noisy = KinectNoise().apply(clean, np.random.default_rng(3))
    millimetres = noisy[noisy > 0] * 1000.0
    assert np.abs(millimetres - np.round(millimetres)).max() < 1e-3


def test_edges_drop_out_and_flat_areas_mostly_survive() -> None:
    clean = np.full(SHAPE, 3.0, np.float32)
    clean[:, SHAPE[1] // 2 :] = 1.5  # a depth step down the middle
    noisy = KinectNoise().apply(clean, np.random.default_rng(4))
    lost = noisy == 0
    edge_band = lost[:, SHAPE[1] // 2 - 2 : SHAPE[1] // 2 + 2]
    flat = lost[:, 20:100]
    assert edge_band.mean() > 0.5
    assert flat.mean() < 0.03


def test_range_cut_off_and_missing_stay_missing() -> None:
    clean = np.zeros(SHAPE, np.float32)
    clean[:80] = 0.2  # too near
    clean[80:160] = 9.0  # too far
    noisy = KinectNoise().apply(clean, np.random.default_rng(5))
    assert np.all(noisy == 0)


def test_same_seed_same_noise() -> None:
    clean = np.random.default_rng(6).uniform(0.5, 4.0, SHAPE).astype(np.float32)
    first = KinectNoise().apply(clean, np.random.default_rng(7))
    again = KinectNoise().apply(clean, np.random.default_rng(7))
    other = KinectNoise().apply(clean, np.random.default_rng(8))
    np.testing.assert_array_equal(first, again)
    assert not np.array_equal(first, other)
