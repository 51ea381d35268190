"""The IMU stream: checks, GTSAM preintegration between two times, gyro-only rotation.

Preintegration (:meth:`ImuStream.preintegrate`) feeds ``gtsam.PreintegratedCombinedMeasurements``
one piece per IMU interval inside ``[t0, t1]``; each piece uses the *midpoint* of the linearly
interpolated signals (not the left sample), which halves the discretisation error on smooth
motion and lets the ends fall between samples (camera frames rarely coincide with IMU samples).

The noise densities are given to GTSAM as they are (continuous-time covariances ``sigma^2``,
which GTSAM discretises with each ``dt``), scaled by ``BackendConfig.imu_noise_scale``.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from vimd.vio.config import BackendConfig, ImuNoiseConfig
from vimd.vio.errors import VioInputError

# How far (in IMU sample periods) a frame may lie outside the IMU stream: one missing end
# sample is held, anything more is a gap or a clock mismatch.
END_TOLERANCE_SAMPLES = 1.5


@dataclass
class ImuStream:
    """``M`` IMU samples in the IMU frame.

    Attributes:
        t: ``(M,)`` seconds, strictly increasing.
        gyro: ``(M, 3)`` angular velocity (rad/s).
        accel: ``(M, 3)`` specific force (m/s^2).
        source: where the samples came from (named in errors).
    """

    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    source: str = "imu"

    @classmethod
    def from_array(cls, data: np.ndarray, source: str, max_gap_periods: float = 5.0) -> ImuStream:
        """From ``(M, 7)`` rows ``t wx wy wz ax ay az``, checked (see :meth:`check`)."""
        data = np.asarray(data, dtype=np.float64)
        if data.ndim != 2 or data.shape[1] != 7:
            raise VioInputError(
                f"{source}: IMU data must have 7 columns (t wx wy wz ax ay az), got {data.shape}"
            )
        stream = cls(data[:, 0].copy(), data[:, 1:4].copy(), data[:, 4:7].copy(), source)
        stream.check(max_gap_periods)
        return stream

    def check(self, max_gap_periods: float = 5.0) -> None:
        """Refuse streams a VIO would silently integrate wrong.

        Raises:
            VioInputError: fewer than 10 samples, non-finite values, timestamps that repeat
                or go backwards, or a gap longer than ``max_gap_periods`` median periods.
        """
        if len(self.t) < 10:
            raise VioInputError(f"{self.source}: only {len(self.t)} IMU samples")
        if not (np.all(np.isfinite(self.gyro)) and np.all(np.isfinite(self.accel))):
            row = int(np.nonzero(~np.isfinite(np.c_[self.gyro, self.accel]).all(1))[0][0])
            raise VioInputError(f"{self.source}: non-finite IMU sample at row {row}")
        dt = np.diff(self.t)
        if np.any(dt <= 0):
            k = int(np.nonzero(dt <= 0)[0][0])
            raise VioInputError(
                f"{self.source}: IMU timestamps out of order at sample {k + 1} "
                f"({self.t[k]:.6f} s then {self.t[k + 1]:.6f} s); sort or fix the recording"
            )
        period = float(np.median(dt))
        gaps = np.nonzero(dt > max_gap_periods * period)[0]
        if len(gaps):
            k = int(gaps[0])
            raise VioInputError(
                f"{self.source}: IMU gap of {dt[k]:.4f} s after t = {self.t[k]:.6f} s "
                f"({dt[k] / period:.1f} sample periods of {period * 1e3:.2f} ms; "
                f"{len(gaps)} gap(s) in all): motion cannot be integrated across it"
            )

    @property
    def rate(self) -> float:
        """Median sampling rate (Hz)."""
        return float(1.0 / np.median(np.diff(self.t)))

    def _pieces(self, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Midpoint gyro ``(P, 3)``, accel ``(P, 3)`` and ``dt (P,)`` of the pieces of [t0, t1]."""
        if t1 <= t0:
            raise ValueError(f"preintegration needs t1 > t0, got {t0} and {t1}")
        # Up to one sample period past either end is held at the end sample (np.interp clamps):
        # recorders often stop the IMU one sample before the last camera frame.
        tol = END_TOLERANCE_SAMPLES / self.rate
        if t0 < self.t[0] - tol or t1 > self.t[-1] + tol:
            raise VioInputError(
                f"{self.source}: the IMU covers [{self.t[0]:.6f}, {self.t[-1]:.6f}] s but "
                f"[{t0:.6f}, {t1:.6f}] s is needed"
            )
        inner = self.t[(self.t > t0) & (self.t < t1)]
        knots = np.concatenate([[t0], inner, [t1]])
        mid = 0.5 * (knots[1:] + knots[:-1])
        gyro = np.stack([np.interp(mid, self.t, self.gyro[:, k]) for k in range(3)], axis=1)
        accel = np.stack([np.interp(mid, self.t, self.accel[:, k]) for k in range(3)], axis=1)
        return gyro, accel, np.diff(knots)

    def preintegrate(
        self,
        t0: float,
        t1: float,
        params: gtsam.PreintegrationCombinedParams,
        bias: gtsam.imuBias.ConstantBias,
    ) -> gtsam.PreintegratedCombinedMeasurements:
        """GTSAM preintegration of the IMU between ``t0`` and ``t1`` (seconds, IMU clock)."""
        pim = gtsam.PreintegratedCombinedMeasurements(params, bias)
        gyro, accel, dt = self._pieces(t0, t1)
        for w, a, d in zip(gyro, accel, dt, strict=True):
            pim.integrateMeasurement(a, w, float(d))
        return pim

    def rotation(self, t0: float, t1: float, gyro_bias: np.ndarray | None = None) -> np.ndarray:
        """``R_imu0_imu1 (3, 3)``: the IMU orientation at ``t1`` in its frame at ``t0``."""
        gyro, _, dt = self._pieces(t0, t1)
        if gyro_bias is not None:
            gyro = gyro - gyro_bias
        R = np.eye(3)
        for step in Rotation.from_rotvec(gyro * dt[:, None]).as_matrix():
            R = R @ step
        return R

    def window(self, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
        """Gyro and accel samples ``(S, 3)`` with ``t0 <= t <= t1``."""
        m = (self.t >= t0) & (self.t <= t1)
        return self.gyro[m], self.accel[m]


def preintegration_params(
    noise: ImuNoiseConfig, backend: BackendConfig, gravity: float
) -> gtsam.PreintegrationCombinedParams:
    """GTSAM combined preintegration parameters for a z-up world with gravity ``-gravity`` z."""
    s = float(backend.imu_noise_scale)
    p = gtsam.PreintegrationCombinedParams.MakeSharedU(float(gravity))
    eye = np.eye(3)
    p.setAccelerometerCovariance(eye * (s * noise.accel_noise_density) ** 2)
    p.setGyroscopeCovariance(eye * (s * noise.gyro_noise_density) ** 2)
    p.setBiasAccCovariance(eye * (s * noise.accel_random_walk) ** 2)
    p.setBiasOmegaCovariance(eye * (s * noise.gyro_random_walk) ** 2)
    p.setIntegrationCovariance(eye * backend.integration_sigma**2)
    return p
