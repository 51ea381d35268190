"""IMU simulation from a pose trajectory (as the OpenVINS simulator does it, in numpy/scipy).

:func:`simulate_imu` fits splines to the given IMU poses: ``scipy.interpolate.CubicSpline`` to
the positions and ``scipy.spatial.transform.RotationSpline`` to the orientations. At the IMU
rate it evaluates

* the body angular velocity ``w_I`` (``RotationSpline(t, 1)`` is already the rate in the
  rotating, i.e. body, frame: ``[w_I]x = R^T dR/dt``, checked numerically in the tests),
* the specific force ``f_I = R^T (a_G + [0, 0, g])`` in a z-up world (at rest the accelerometer
  reads ``+g`` along the body's up axis),

where ``R = R_world_imu``. Noise (:class:`ImuNoise`, defaults = the VIMD paper's values, which
are also OpenVINS' defaults), per axis with ``n ~ N(0, 1)`` and ``dt = 1 / rate``::

    b_{k+1} = b_k + sigma_b * sqrt(dt) * n          (bias random walk)
    meas_k  = true_k + b_k + sigma / sqrt(dt) * n    (white noise of density sigma)

Units: accelerometer noise density m/s^2/sqrt(Hz), random walk m/s^3/sqrt(Hz); gyroscope
rad/s/sqrt(Hz) and rad/s^2/sqrt(Hz).

:func:`integrate_imu` is the matching strapdown integrator (used by the tests and useful as a
dead-reckoning baseline).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise densities (VIMD paper / OpenVINS defaults)."""

    accel_noise_density: float = 2.0e-3
    accel_random_walk: float = 3.0e-3
    gyro_noise_density: float = 1.6968e-4
    gyro_random_walk: float = 1.9393e-5
    initial_accel_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)
    initial_gyro_bias: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in (
            "accel_noise_density",
            "accel_random_walk",
            "gyro_noise_density",
            "gyro_random_walk",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"ImuNoise.{name} must be >= 0, got {getattr(self, name)}")


@dataclass
class ImuData:
    """Simulated IMU stream of ``M`` samples.

    Attributes:
        timestamps: ``(M,)`` seconds.
        gyro, accel: ``(M, 3)`` measured angular velocity (rad/s) and specific force (m/s^2) in
            the IMU frame.
        gyro_true, accel_true: ``(M, 3)`` the noise-free values.
        gyro_bias, accel_bias: ``(M, 3)`` the bias in effect at each sample.
        T_world_imu: ``(M, 4, 4)`` true IMU poses from the fitted splines.
        velocity: ``(M, 3)`` true world velocity (m/s).
        gravity: gravity magnitude (m/s^2) of the z-up world.
    """

    timestamps: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    gyro_true: np.ndarray
    accel_true: np.ndarray
    gyro_bias: np.ndarray
    accel_bias: np.ndarray
    T_world_imu: np.ndarray
    velocity: np.ndarray
    gravity: float

    @property
    def rate(self) -> float:
        """Sampling rate in Hz."""
        return float(1.0 / np.median(np.diff(self.timestamps)))


def fit_pose_splines(
    timestamps: np.ndarray, T_world: np.ndarray
) -> tuple[CubicSpline, RotationSpline]:
    """Position and rotation splines through poses ``(N, 4, 4)`` at ``timestamps (N,)``."""
    timestamps = np.asarray(timestamps, dtype=np.float64)
    T_world = np.asarray(T_world, dtype=np.float64)
    if T_world.ndim != 3 or T_world.shape[1:] != (4, 4) or len(timestamps) != len(T_world):
        raise ValueError(
            f"need timestamps (N,) and poses (N, 4, 4), got {timestamps.shape} and {T_world.shape}"
        )
    if len(timestamps) < 3:
        raise ValueError(f"need at least 3 poses to fit a spline, got {len(timestamps)}")
    if np.any(np.diff(timestamps) <= 0):
        raise ValueError("timestamps must be strictly increasing")
    return CubicSpline(timestamps, T_world[:, :3, 3]), RotationSpline(
        timestamps, Rotation.from_matrix(T_world[:, :3, :3])
    )


def simulate_imu(
    timestamps: np.ndarray,
    T_world_imu: np.ndarray,
    rate: float = 200.0,
    noise: ImuNoise | None = ImuNoise(),  # noqa: B008 - frozen dataclass, safe default
    gravity: float = 9.81,
    seed: int = 0,
) -> ImuData:
    """Simulate gyroscope and accelerometer readings along a pose trajectory.

    Args:
        timestamps: ``(N,)`` seconds of the poses (strictly increasing, N >= 3).
        T_world_imu: ``(N, 4, 4)`` IMU-to-world poses in a z-up world. For a camera trajectory
            pass ``T_world_cam @ T_cam_imu``.
        rate: IMU rate in Hz; samples at ``t0 + k / rate`` up to the last pose time.
        noise: noise model; ``None`` = noise-free measurements (biases zero).
        gravity: gravity magnitude in m/s^2 (world gravity is ``[0, 0, -gravity]``).
        seed: random seed of the noise.

    Returns:
        :class:`ImuData`.
    """
    if rate <= 0:
        raise ValueError(f"simulate_imu: rate must be > 0, got {rate}")
    pos, rot = fit_pose_splines(timestamps, T_world_imu)
    t0, t1 = float(timestamps[0]), float(timestamps[-1])
    n = int(np.floor((t1 - t0) * rate + 1e-9)) + 1
    t = t0 + np.arange(n) / rate
    R = rot(t).as_matrix()  # (M, 3, 3) world <- imu
    a_world = pos(t, 2)
    Rt = np.swapaxes(R, 1, 2)
    gyro_true = np.asarray(rot(t, 1), dtype=np.float64)
    accel_true = np.einsum("mij,mj->mi", Rt, a_world + np.array([0.0, 0.0, gravity]))
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = pos(t)
    if noise is None:
        zeros = np.zeros((n, 3))
        gyro, accel, bg, ba = gyro_true.copy(), accel_true.copy(), zeros, zeros.copy()
    else:
        rng = np.random.default_rng(seed)
        dt = 1.0 / rate
        # Bias at sample k is the initial bias plus k random-walk steps.
        steps_g = rng.normal(size=(n, 3)) * noise.gyro_random_walk * np.sqrt(dt)
        steps_a = rng.normal(size=(n, 3)) * noise.accel_random_walk * np.sqrt(dt)
        steps_g[0] = steps_a[0] = 0.0
        bg = np.asarray(noise.initial_gyro_bias, dtype=np.float64) + np.cumsum(steps_g, axis=0)
        ba = np.asarray(noise.initial_accel_bias, dtype=np.float64) + np.cumsum(steps_a, axis=0)
        gyro = gyro_true + bg + rng.normal(size=(n, 3)) * noise.gyro_noise_density / np.sqrt(dt)
        accel = accel_true + ba + rng.normal(size=(n, 3)) * noise.accel_noise_density / np.sqrt(dt)
    return ImuData(
        timestamps=t,
        gyro=gyro,
        accel=accel,
        gyro_true=gyro_true,
        accel_true=accel_true,
        gyro_bias=bg,
        accel_bias=ba,
        T_world_imu=T,
        velocity=pos(t, 1),
        gravity=gravity,
    )


def integrate_imu(
    timestamps: np.ndarray,
    gyro: np.ndarray,
    accel: np.ndarray,
    T0: np.ndarray,
    v0: np.ndarray,
    gravity: float = 9.81,
) -> tuple[np.ndarray, np.ndarray]:
    """Strapdown integration of IMU samples from an initial pose and velocity (z-up world).

    Rotation uses the midpoint angular velocity on SO(3); velocity and position use the
    trapezoidal rule on the world acceleration ``R f - [0, 0, g]``.

    Args:
        timestamps: ``(M,)`` seconds.
        gyro, accel: ``(M, 3)`` body angular velocity and specific force.
        T0: ``(4, 4)`` IMU-to-world pose at ``timestamps[0]``.
        v0: ``(3,)`` world velocity at ``timestamps[0]``.
        gravity: gravity magnitude.

    Returns:
        ``T_world_imu (M, 4, 4)`` and ``velocity (M, 3)``.
    """
    m = len(timestamps)
    g = np.array([0.0, 0.0, -gravity])
    T = np.tile(np.eye(4), (m, 1, 1))
    V = np.zeros((m, 3))
    R = np.asarray(T0, dtype=np.float64)[:3, :3].copy()
    p = np.asarray(T0, dtype=np.float64)[:3, 3].copy()
    v = np.asarray(v0, dtype=np.float64).copy()
    T[0, :3, :3], T[0, :3, 3], V[0] = R, p, v
    for k in range(m - 1):
        dt = timestamps[k + 1] - timestamps[k]
        R_next = R @ Rotation.from_rotvec(0.5 * (gyro[k] + gyro[k + 1]) * dt).as_matrix()
        a0 = R @ accel[k] + g
        a1 = R_next @ accel[k + 1] + g
        p = p + v * dt + (2.0 * a0 + a1) / 6.0 * dt * dt
        v = v + 0.5 * (a0 + a1) * dt
        R = R_next
        T[k + 1, :3, :3], T[k + 1, :3, 3], V[k + 1] = R, p, v
    return T, V
