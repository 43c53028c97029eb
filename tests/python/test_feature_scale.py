"""scripts/feature_scale.py: the ridge read-out and the whitening that gives every direction the same spread."""
from __future__ import annotations

import numpy as np

from conftest import load_script

feature_scale = load_script("feature_scale")


def test_whitening_turns_a_correlated_cloud_into_unit_covariance():
    rng = np.random.default_rng(0)
    mix = np.array([[3.0, 0.0, 0.0], [1.0, 0.5, 0.0], [0.0, 0.2, 0.01]])
    z = rng.normal(size=(5000, 3)) @ mix.T
    w = feature_scale.whitening(z, eps=0.0)
    np.testing.assert_allclose(w, w.T, atol=1e-9)  # ZCA: symmetric, no rotation away from the outputs' axes
    np.testing.assert_allclose(np.cov(z @ w, rowvar=False), np.eye(3), atol=1e-8)
    # eps adds delta = eps times the mean eigenvalue: a direction of variance v comes out at v / (v + delta), so
    # the large ones stay near 1 and the smallest (variance ~0.005 against delta ~0.03) far under it
    lam = np.linalg.eigvalsh(np.cov(z, rowvar=False))
    delta = 1e-2 * lam.mean()
    lifted = np.linalg.eigvalsh(np.cov(z @ feature_scale.whitening(z, eps=1e-2), rowvar=False))
    np.testing.assert_allclose(lifted, lam / (lam + delta), rtol=1e-8)
    assert lifted[0] < 0.2 and lifted[-1] > 0.99


def test_a_small_direction_needs_large_raw_weights_and_unit_weights_once_whitened():
    # y rides on an output that moves by 0.01 beside one that moves by 1 with the arm.
    rng = np.random.default_rng(1)
    y = rng.uniform(-1, 1, size=400)
    arm = rng.normal(size=400)
    z = np.c_[arm, 0.01 * y + 1e-4 * rng.normal(size=400)]
    train = np.arange(400) % 4 != 0
    r2, beta = feature_scale.read_out(z, y, train, alpha=1e-9)
    assert r2 > 0.99 and abs(beta[1] - 100.0) < 2.0  # 1 / 0.01
    m = z.mean(0)
    r2_white, beta_white = feature_scale.read_out((z - m) @ feature_scale.whitening(z, 0.0), y, train, alpha=1e-9)
    assert r2_white > 0.99 and abs(np.linalg.norm(beta_white) - y.std()) < 0.05  # y's own spread, ~0.58
