"""Monocular prior (not globally affine, but correlated), VIO sparse points and VIO poses."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import spearmanr

from vimd.synthetic.prior import PriorOptions, global_fit_error, monocular_prior
from vimd.synthetic.vio import VioDriftModel, VioErrorModel, track_sparse_points, vio_poses
from vimd.synthetic.world import WorldOptions, generate_sequence, world_options
from vimd.synthetic.writers.void import void_intrinsics

H, W = 96, 128

# Thresholds stated for the default prior, over 8 rendered sequences x 3 frames. Measured here:
# mean rel. iMAE 0.146 (min 0.088), mean Pearson 0.74, mean Spearman 0.69 (other seed sets:
# 0.17-0.18 / 0.78-0.83 / 0.73-0.77); on the 144 demo frames (bench_synth.py) mean rel. iMAE
# 0.166 and mean Pearson 0.80.
MIN_MEAN_REL_IMAE = 0.12
MIN_FRAME_REL_IMAE = 0.05
MIN_MEAN_PEARSON = 0.65
MIN_MEAN_SPEARMAN = 0.6


@pytest.fixture(scope="module")
def sequences() -> list:
    K = void_intrinsics(H, W)
    return [generate_sequence(seed, 6, K, H, W) for seed in range(100, 108)]


def test_default_prior_is_not_globally_affine_but_correlated(sequences: list) -> None:
    rel, pear, spear = [], [], []
    for seq in sequences:
        for i in (0, 3, 5):
            fit = global_fit_error(seq.priors[i], seq.depths[i])
            rel.append(fit["rel_imae"])
            pear.append(fit["pearson"])
            valid = (seq.depths[i] > 0.2) & (seq.depths[i] < 5.0)
            spear.append(spearmanr(seq.priors[i][valid], 1.0 / seq.depths[i][valid])[0])
            assert seq.priors[i].dtype == np.float32 and np.all(np.isfinite(seq.priors[i]))
            assert fit["scale"] > 0  # larger prior = nearer, like a disparity network
    assert np.mean(rel) > MIN_MEAN_REL_IMAE
    assert np.min(rel) > MIN_FRAME_REL_IMAE
    assert np.mean(pear) > MIN_MEAN_PEARSON
    assert np.mean(spear) > MIN_MEAN_SPEARMAN


def test_prior_without_distortions_is_exactly_affine(sequences: list) -> None:
    depth = sequences[0].depths[0]
    exact = PriorOptions(
        gamma_range=(1.0, 1.0),
        scale_field_std=0.0,
        shift_field_std=0.0,
        blur_sigma=0.0,
        noise_std=0.0,
    )
    fit = global_fit_error(monocular_prior(depth, 0, exact), depth)
    assert fit["rel_imae"] < 1e-5
    # The default prior is seeded and differs between seeds.
    a, b = monocular_prior(depth, 1), monocular_prior(depth, 1)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, monocular_prior(depth, 2))
    with pytest.raises(ValueError, match="grid"):
        PriorOptions(grid=1)
    with pytest.raises(ValueError, match=r"\(H, W\)"):
        monocular_prior(np.ones((2, 3, 4)), 0)


def test_prior_fills_invalid_depth(sequences: list) -> None:
    depth = sequences[1].depths[0].copy()
    depth[10:20, 10:30] = 0.0
    depth[0, 0] = np.nan
    assert np.all(np.isfinite(monocular_prior(depth, 0)))


def test_tracked_points_are_exact_without_errors_and_persist(sequences: list) -> None:
    seq = sequences[0]
    clean = VioErrorModel(rel_noise=0.0, jitter=0.0, outlier_fraction=0.0)
    sparse, valid = track_sparse_points(
        seq.images, seq.depths, 60, clean, seed=0, K=seq.K, T_world_cam=seq.T_world_cam
    )
    counts = valid.reshape(len(valid), -1).sum(1)
    assert np.all(counts <= 60) and np.all(counts >= 30)
    np.testing.assert_allclose(sparse[valid], seq.depths[valid], rtol=1e-6)
    assert np.all(sparse[~valid] == 0)
    assert np.all((seq.depths[valid] > 0.2) & (seq.depths[valid] < 5.0))
    # KLT tracking: most frame-1 points are frame-0 points moved by the true camera motion
    # (reprojected with the true depth and poses), not fresh random detections.
    K = seq.K
    ys, xs = np.nonzero(valid[0])
    rays = np.linalg.solve(K, np.stack([xs, ys, np.ones_like(xs)]).astype(float))
    p_world = seq.T_world_cam[0, :3, :3] @ (rays * sparse[0][ys, xs]) + seq.T_world_cam[0, :3, 3:]
    T1 = seq.T_world_cam[1]
    p1 = K @ (T1[:3, :3].T @ (p_world - T1[:3, 3:]))
    uv0 = (p1[:2] / p1[2]).T  # (M, 2) predicted pixels
    ys1, xs1 = np.nonzero(valid[1])
    dist = np.linalg.norm(uv0[:, None] - np.stack([xs1, ys1], 1)[None], axis=2)
    assert np.mean(dist.min(axis=0) < 1.5) > 0.6


def test_vio_error_model_statistics(sequences: list) -> None:
    seq = sequences[2]
    model = VioErrorModel(rel_noise=0.03, noise_growth_depth=3.0, jitter=0.0, outlier_fraction=0.0)
    sparse, valid = track_sparse_points(seq.images, seq.depths, 150, model, seed=1)
    d = seq.depths[valid].astype(np.float64)
    rel = (sparse[valid] - d) / d
    z = rel / (0.03 * (1 + d / 3.0))
    assert abs(z.std() - 1.0) < 0.2  # relative noise grows with depth as configured
    outl = VioErrorModel(outlier_fraction=0.5, outlier_range=(1.5, 2.0), rel_noise=0.01)
    sparse, valid = track_sparse_points(seq.images, seq.depths, 150, outl, seed=1)
    big = np.abs(np.log(sparse[valid] / seq.depths[valid])) > np.log(1.4)
    assert 0.3 < big.mean() < 0.7
    with pytest.raises(ValueError, match="outlier_fraction"):
        VioErrorModel(outlier_fraction=1.5)
    with pytest.raises(ValueError, match="disagree"):
        track_sparse_points(seq.images[:2], seq.depths[:3], 10)


def test_vio_poses_drift_in_yaw_and_translation_only(sequences: list) -> None:
    T = sequences[3].T_world_cam
    no_noise = VioDriftModel(translation_noise=0.0, rotation_noise_deg=0.0)
    V = vio_poses(T, no_noise, seed=0)
    np.testing.assert_allclose(V[0], T[0], atol=1e-12)
    assert np.linalg.norm(V[-1, :3, 3] - T[-1, :3, 3]) > 1e-4
    # Gravity-observable roll/pitch are untouched: the world-z direction seen by each camera.
    np.testing.assert_allclose(V[:, 2, :3], T[:, 2, :3], atol=1e-9)
    exact = vio_poses(T, VioDriftModel(0.0, 0.0, 0.0, 0.0))
    np.testing.assert_allclose(exact, T, atol=1e-12)
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        vio_poses(np.eye(4))


def test_world_options_accept_shortcuts_and_reject_unknown_keys() -> None:
    opt = world_options(
        fps=30, outlier_fraction=0.1, prior={"scale_field_std": 0.1}, vio_drift=None
    )
    assert isinstance(opt, WorldOptions)
    assert opt.trajectory.fps == 30 and opt.vio_error.outlier_fraction == 0.1
    assert opt.prior.scale_field_std == 0.1 and opt.vio_drift is None
    assert world_options(scene={"n_objects": [2, 3]}).scene.n_objects == (2, 3)
    with pytest.raises(TypeError, match="not_an_option"):
        world_options(not_an_option=1)
    with pytest.raises(TypeError, match="bogus"):
        world_options(prior={"bogus": 1})
    with pytest.raises(ValueError, match="room_length"):
        world_options(room_length=(6.0, 4.0))
