"""scripts/probe_object.py: the ridge probe's R² and the numpy PointNet it runs exported encoders with.

The probe must score a target that is a linear function of the features near 1 and an unrelated one near 0 on
held-out rows; the PointNet must be DP3's (max-pooled, so the point order does not matter, and ending in a
LayerNorm: zero mean and unit variance per feature vector at its initial affine), and read an exported file with
either of DP3's and AFRO's prefixes.
"""
from __future__ import annotations

import numpy as np
import pytest

from conftest import load_script

probe_object = load_script("probe_object")


def test_ridge_scores_a_linear_target_near_one_and_noise_near_zero():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(600, 16))
    train = np.arange(600) % 4 != 0
    linear = x @ rng.normal(size=(16, 3)) + 5.0
    assert probe_object.ridge_r2(x, linear, train) > 0.99
    noise = rng.normal(size=(600, 3))
    assert abs(probe_object.ridge_r2(x, noise, train)) < 0.1
    # A constant dimension has no variance to explain and is left out of the mean.
    with_constant = np.concatenate([linear, np.ones((600, 1))], axis=1)
    assert probe_object.ridge_r2(x, with_constant, train) == pytest.approx(probe_object.ridge_r2(x, linear, train))


def test_the_pointnet_is_order_free_and_ends_layer_normalised(tmp_path):
    from safetensors.numpy import save_file

    w = probe_object.random_pointnet(3)
    clouds = np.random.default_rng(1).uniform(-1, 1, size=(5, 40, 3))
    z = probe_object.pointnet(w, "", clouds, chunk=2)
    assert z.shape == (5, 64)
    np.testing.assert_allclose(z.mean(-1), 0.0, atol=1e-9)
    np.testing.assert_allclose(z.var(-1), 1.0, rtol=1e-3)
    shuffled = clouds[:, np.random.default_rng(2).permutation(40)]
    np.testing.assert_allclose(probe_object.pointnet(w, "", shuffled), z, atol=1e-12)
    # Different random inits give different features.
    assert np.abs(probe_object.pointnet(probe_object.random_pointnet(4), "", clouds) - z).max() > 0.1
    for prefix in ("extractor.", "obs_encoder.extractor."):
        path = tmp_path / f"{prefix}safetensors"
        save_file({prefix + k: v.astype(np.float32) for k, v in w.items()}, str(path))
        loaded, found = probe_object.load_encoder(str(path))
        assert found == prefix
        np.testing.assert_allclose(probe_object.pointnet(loaded, found, clouds), z, atol=1e-4)
    save_file({"other.weight": np.zeros((2, 2), np.float32)}, str(tmp_path / "bad.safetensors"))
    with pytest.raises(SystemExit, match="no PointNet encoder"):
        probe_object.load_encoder(str(tmp_path / "bad.safetensors"))
