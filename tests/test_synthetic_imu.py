"""IMU simulation: body rates, gravity, integration back to the trajectory, noise statistics."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vimd.synthetic.imu import ImuNoise, integrate_imu, simulate_imu
from vimd.synthetic.scene import random_scene
from vimd.synthetic.trajectory import TrajectoryOptions, random_trajectory


def _trajectory(n: int = 12, fps: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    scene = random_scene(2)
    return random_trajectory(scene, n, seed=4, options=TrajectoryOptions(fps=fps, speed=0.8))


def test_noise_free_imu_matches_pose_derivatives() -> None:
    t, T = _trajectory()
    imu = simulate_imu(t, T, rate=200.0, noise=None)
    assert imu.rate == pytest.approx(200.0)
    # The splines interpolate: IMU poses at the frame times are the input poses.
    idx = np.round((t - t[0]) * 200.0).astype(int)
    np.testing.assert_allclose(imu.T_world_imu[idx], T, atol=1e-9)
    # Gyro is the body rate: R_k^T R_{k+1} ~ exp(w dt) (midpoint rate, central difference).
    R = imu.T_world_imu[:, :3, :3]
    dt = 1 / 200.0
    rel = Rotation.from_matrix(np.swapaxes(R[:-1], 1, 2) @ R[1:]).as_rotvec() / dt
    mid = 0.5 * (imu.gyro_true[:-1] + imu.gyro_true[1:])
    np.testing.assert_allclose(rel, mid, atol=2e-3)
    # Specific force = R^T (a + g e_z), with a from finite differences of the positions.
    p = imu.T_world_imu[:, :3, 3]
    acc = (p[2:] - 2 * p[1:-1] + p[:-2]) / dt**2
    f = np.einsum("mji,mj->mi", R[1:-1], acc + [0.0, 0.0, 9.81])
    np.testing.assert_allclose(imu.accel_true[1:-1], f, atol=2e-2)
    np.testing.assert_array_equal(imu.gyro, imu.gyro_true)


def test_static_imu_reads_gravity_up() -> None:
    t = np.linspace(0.0, 1.0, 6)
    T = np.tile(np.eye(4), (6, 1, 1))
    T[:, :3, :3] = Rotation.from_euler("x", 90, degrees=True).as_matrix()  # body y = world z
    imu = simulate_imu(t, T, rate=100.0, noise=None, gravity=9.81)
    np.testing.assert_allclose(imu.gyro_true, 0.0, atol=1e-12)
    # At rest the accelerometer reads +g along the body axis that points up (here body y).
    np.testing.assert_allclose(
        imu.accel_true, np.broadcast_to([0.0, 9.81, 0.0], imu.accel_true.shape), atol=1e-9
    )


def test_integrating_noise_free_imu_reproduces_the_trajectory() -> None:
    """Strapdown integration over a 0.5 s window: < 2 mm and < 0.05 degrees of error."""
    t, T = _trajectory()
    imu = simulate_imu(t, T, rate=200.0, noise=None)
    k0, k1 = 40, 141  # 0.2 s .. 0.7 s
    poses, vel = integrate_imu(
        imu.timestamps[k0:k1],
        imu.gyro[k0:k1],
        imu.accel[k0:k1],
        imu.T_world_imu[k0],
        imu.velocity[k0],
    )
    travelled = np.linalg.norm(imu.T_world_imu[k1 - 1, :3, 3] - imu.T_world_imu[k0, :3, 3])
    assert travelled > 0.2
    err_p = np.linalg.norm(poses[:, :3, 3] - imu.T_world_imu[k0:k1, :3, 3], axis=1).max()
    dR = np.swapaxes(poses[:, :3, :3], 1, 2) @ imu.T_world_imu[k0:k1, :3, :3]
    err_r = np.rad2deg(Rotation.from_matrix(dR).magnitude()).max()
    assert err_p < 2e-3
    assert err_r < 0.05
    np.testing.assert_allclose(vel[-1], imu.velocity[k1 - 1], atol=5e-3)
    # Integrating with gravity on the wrong axis sign must fail by metres, not millimetres.
    bad, _ = integrate_imu(
        imu.timestamps[k0:k1],
        imu.gyro[k0:k1],
        imu.accel[k0:k1],
        imu.T_world_imu[k0],
        imu.velocity[k0],
        gravity=-9.81,
    )
    assert np.linalg.norm(bad[-1, :3, 3] - imu.T_world_imu[k1 - 1, :3, 3]) > 1.0


def test_noisy_imu_statistics_match_the_densities() -> None:
    rate = 200.0
    t = np.linspace(0.0, 60.0, 7)
    T = np.tile(np.eye(4), (7, 1, 1))  # static: the truth is known exactly
    noise = ImuNoise()
    imu = simulate_imu(t, T, rate=rate, noise=noise, seed=1)
    dt = 1.0 / rate
    white_g = imu.gyro - imu.gyro_true - imu.gyro_bias
    white_a = imu.accel - imu.accel_true - imu.accel_bias
    assert white_g.std() == pytest.approx(noise.gyro_noise_density / np.sqrt(dt), rel=0.03)
    assert white_a.std() == pytest.approx(noise.accel_noise_density / np.sqrt(dt), rel=0.03)
    walk_g = np.diff(imu.gyro_bias, axis=0)
    walk_a = np.diff(imu.accel_bias, axis=0)
    assert walk_g.std() == pytest.approx(noise.gyro_random_walk * np.sqrt(dt), rel=0.03)
    assert walk_a.std() == pytest.approx(noise.accel_random_walk * np.sqrt(dt), rel=0.03)
    # Paper values are the defaults.
    assert (noise.accel_noise_density, noise.accel_random_walk) == (2.0e-3, 3.0e-3)
    assert (noise.gyro_noise_density, noise.gyro_random_walk) == (1.6968e-4, 1.9393e-5)
    # Seeded: same seed, same stream; another seed, another stream.
    again = simulate_imu(t, T, rate=rate, noise=noise, seed=1)
    np.testing.assert_array_equal(again.gyro, imu.gyro)
    assert not np.allclose(simulate_imu(t, T, rate=rate, noise=noise, seed=2).gyro, imu.gyro)


def test_bad_imu_inputs_raise() -> None:
    with pytest.raises(ValueError, match="increasing"):
        simulate_imu(np.array([0.0, 0.2, 0.1]), np.tile(np.eye(4), (3, 1, 1)))
    with pytest.raises(ValueError, match="at least 3"):
        simulate_imu(np.array([0.0, 0.1]), np.tile(np.eye(4), (2, 1, 1)))
    with pytest.raises(ValueError, match="rate"):
        simulate_imu(np.arange(3.0), np.tile(np.eye(4), (3, 1, 1)), rate=0.0)
    with pytest.raises(ValueError, match="accel_noise_density"):
        ImuNoise(accel_noise_density=-1.0)
