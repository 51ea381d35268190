"""Back end: a GTSAM fixed-lag smoother over keyframe states and explicit landmarks.

Variables per keyframe ``k``: the IMU pose ``x_k`` (``Pose3``, IMU-to-world, z-up world with
gravity ``-g z``), velocity ``v_k`` and IMU bias ``b_k``; per landmark ``l_id`` its world
position (``Point3``). Factors:

* ``CombinedImuFactor(x_i, v_i, x_j, v_j, b_i, b_j)`` from
  ``PreintegratedCombinedMeasurements`` between consecutive keyframes (bias random walk
  included, noise densities from the config);
* ``GenericProjectionFactorCal3_S2(x_k, l_id)`` for every keyframe observation, with the
  camera-IMU extrinsic as ``body_P_sensor`` and a robust (Huber or Cauchy) kernel on a
  ``pixel_sigma`` isotropic noise;
* priors on the first state (pose, velocity, bias).

Explicit landmarks rather than smart factors: the fixed-lag smoother marginalises by key
timestamp, and a landmark's key can carry the index of the last keyframe that saw it, so it
is marginalised exactly when it leaves the window; its position and marginal covariance are
then read from the smoother, which is the sparse depth output.

A track becomes a landmark once two of its keyframe observations inside the window are
``min_parallax_deg`` apart (linear triangulation from the current pose estimates, checked for
positive depth, range and reprojection error).

The smoother is ``gtsam.IncrementalFixedLagSmoother`` (ISAM2 underneath) with the keyframe
index as its clock and a lag of ``window - 0.5``: it keeps ``window`` keyframes and
marginalises the rest (their information stays as a linear prior on the window).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import gtsam
import numpy as np

from vimd.vio.config import BackendConfig
from vimd.vio.errors import VioError

log = logging.getLogger(__name__)

X = gtsam.symbol_shorthand.X
V = gtsam.symbol_shorthand.V
B = gtsam.symbol_shorthand.B
L = gtsam.symbol_shorthand.L


@dataclass
class KeyframeState:
    """Estimate of one keyframe: ``T_world_imu (4, 4)``, ``velocity (3,)``, ``bias (6,)``
    (accelerometer then gyroscope, as ``gtsam.imuBias.ConstantBias.vector()``)."""

    t: float
    T_world_imu: np.ndarray
    velocity: np.ndarray
    bias: np.ndarray


@dataclass
class Landmark:
    """One landmark: its observations and, once triangulated, its estimate.

    Attributes:
        obs: ``{keyframe index: (u, v)}`` keyframe observations.
        position: ``(3,)`` world position, ``None`` until triangulated.
        covariance: ``(3, 3)`` position covariance (m^2), when computed.
        last_kf: the last keyframe that observed it (its smoother timestamp).
        in_graph: added to the smoother; ``marginalized``: left the window.
    """

    obs: dict[int, np.ndarray] = field(default_factory=dict)
    position: np.ndarray | None = None
    covariance: np.ndarray | None = None
    last_kf: int = -1
    in_graph: bool = False
    marginalized: bool = False


def triangulate_linear(T_w_c: list[np.ndarray], rays: list[np.ndarray]) -> np.ndarray:
    """DLT point ``(3,)`` from camera poses ``(4, 4)`` and normalised rays ``(3,)`` (z = 1)."""
    A = []
    for T, r in zip(T_w_c, rays, strict=True):
        P = np.linalg.inv(T)[:3]
        A.append(r[0] * P[2] - P[0])
        A.append(r[1] * P[2] - P[1])
    _, _, vt = np.linalg.svd(np.asarray(A))
    h = vt[-1]
    return h[:3] / h[3] if abs(h[3]) > 1e-12 else np.full(3, np.nan)


class SlidingWindowSmoother:
    """Keyframe states and landmarks in an ``IncrementalFixedLagSmoother``.

    Args:
        K: ``(3, 3)`` intrinsics.
        T_cam_imu: ``(4, 4)`` camera-IMU extrinsic (IMU coordinates -> camera coordinates).
        params: GTSAM preintegration parameters (noise, gravity).
        config: :class:`BackendConfig`.
    """

    def __init__(
        self,
        K: np.ndarray,
        T_cam_imu: np.ndarray,
        params: gtsam.PreintegrationCombinedParams,
        config: BackendConfig,
    ) -> None:
        self.cfg = config
        self.K = np.asarray(K, dtype=np.float64)
        self.K_inv = np.linalg.inv(self.K)
        self.cal = gtsam.Cal3_S2(K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2])
        self.T_cam_imu = np.asarray(T_cam_imu, dtype=np.float64)
        self.T_imu_cam = np.linalg.inv(self.T_cam_imu)
        self.body_P_cam = gtsam.Pose3(self.T_imu_cam)
        self.params = params
        base = gtsam.noiseModel.Isotropic.Sigma(2, config.pixel_sigma)
        kernel = (
            gtsam.noiseModel.mEstimator.Huber.Create(config.robust_k)
            if config.robust == "huber"
            else gtsam.noiseModel.mEstimator.Cauchy.Create(config.robust_k)
        )
        self.pixel_noise = gtsam.noiseModel.Robust.Create(kernel, base)
        isam = gtsam.ISAM2Params()
        isam.setRelinearizeThreshold(config.relinearize_threshold)
        isam.relinearizeSkip = 1
        self.smoother = gtsam.IncrementalFixedLagSmoother(config.window - 0.5, isam)
        self.keyframes: list[KeyframeState] = []
        self.landmarks: dict[int, Landmark] = {}
        self.n_factors = 0

    # -- helpers ------------------------------------------------------------------------------

    def T_world_cam(self, k: int) -> np.ndarray:
        """Camera-to-world pose ``(4, 4)`` of keyframe ``k`` (current estimate)."""
        return self.keyframes[k].T_world_imu @ self.T_imu_cam

    def _bias(self, k: int) -> gtsam.imuBias.ConstantBias:
        b = self.keyframes[k].bias
        return gtsam.imuBias.ConstantBias(b[:3], b[3:])

    def _projection(self, k: int, lm_id: int, uv: np.ndarray) -> gtsam.NonlinearFactor:
        return gtsam.GenericProjectionFactorCal3_S2(
            np.asarray(uv, dtype=np.float64), self.pixel_noise, X(k), L(lm_id), self.cal,
            self.body_P_cam,
        )  # fmt: skip

    def reprojection_errors(self, lm: Landmark) -> np.ndarray:
        """Pixel reprojection error of ``lm`` in each of its keyframes ``(n_obs,)``."""
        assert lm.position is not None
        out = []
        for k, uv in lm.obs.items():
            Xc = np.linalg.inv(self.T_world_cam(k)) @ np.r_[lm.position, 1.0]
            if Xc[2] <= 1e-6:
                out.append(np.inf)
                continue
            p = self.K @ (Xc[:3] / Xc[2])
            out.append(float(np.linalg.norm(p[:2] - uv)))
        return np.asarray(out)

    # -- initial window -----------------------------------------------------------------------

    def initialize(
        self,
        states: list[KeyframeState],
        preintegrated: list[gtsam.PreintegratedCombinedMeasurements],
        observations: list[tuple[np.ndarray, np.ndarray]],
        points: dict[int, np.ndarray],
        velocity_sigma: float,
    ) -> None:
        """Start the smoother with the initial keyframes, optimised as one batch first.

        Args:
            states: initial keyframe estimates (aligned and metric).
            preintegrated: ``len(states) - 1`` preintegrations between them.
            observations: per keyframe ``(track ids, pixels)``.
            points: initial world positions of triangulated tracks.
            velocity_sigma: prior std of the first velocity (m/s; small when static).
        """
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        stamps: dict[int, float] = {}
        self.keyframes = list(states)
        s0 = states[0]
        graph.add(
            gtsam.PriorFactorPose3(
                X(0),
                gtsam.Pose3(s0.T_world_imu),
                gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, 1e-3), np.full(3, 1e-3)]),
            )
        )
        graph.add(
            gtsam.PriorFactorVector(
                V(0), s0.velocity, gtsam.noiseModel.Isotropic.Sigma(3, velocity_sigma)
            )
        )
        sa, sg = self.cfg.bias_prior_sigma
        graph.add(
            gtsam.PriorFactorConstantBias(
                B(0),
                self._bias(0),
                gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, sa), np.full(3, sg)]),
            )
        )
        for k, s in enumerate(states):
            values.insert(X(k), gtsam.Pose3(s.T_world_imu))
            values.insert(V(k), np.asarray(s.velocity, dtype=np.float64))
            values.insert(B(k), self._bias(k))
            for key in (X(k), V(k), B(k)):
                stamps[key] = float(k)
        for k, pim in enumerate(preintegrated):
            graph.add(gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), pim))
        for k, (ids, uv) in enumerate(observations):
            for i, p in zip(ids, uv, strict=True):
                self.landmarks.setdefault(int(i), Landmark()).obs[k] = p
        for i, xyz in points.items():
            lm = self.landmarks.get(int(i))
            if lm is None or len(lm.obs) < 2:
                continue
            lm.position = np.asarray(xyz, dtype=np.float64)
            if np.max(self.reprojection_errors(lm)) > 3.0 * self.cfg.max_reprojection:
                lm.position = None
                continue
            values.insert(L(i), gtsam.Point3(*lm.position))
            for k, p in lm.obs.items():
                graph.add(self._projection(k, i, p))
            lm.in_graph, lm.last_kf = True, max(lm.obs)
            stamps[L(i)] = float(lm.last_kf)
        lm_params = gtsam.LevenbergMarquardtParams()
        lm_params.setMaxIterations(50)
        try:
            result = gtsam.LevenbergMarquardtOptimizer(graph, values, lm_params).optimize()
        except RuntimeError as err:
            raise VioError(f"batch optimisation of the initial window failed: {err}") from err
        self._update(graph, result, stamps)

    # -- per keyframe -------------------------------------------------------------------------

    def add_keyframe(
        self,
        t: float,
        pim: gtsam.PreintegratedCombinedMeasurements,
        ids: np.ndarray,
        uv: np.ndarray,
    ) -> None:
        """Add keyframe ``k = len(keyframes)`` at time ``t`` with its tracks, then optimise."""
        k = len(self.keyframes)
        prev = self.keyframes[-1]
        pred = pim.predict(
            gtsam.NavState(gtsam.Pose3(prev.T_world_imu), prev.velocity), self._bias(k - 1)
        )
        self.keyframes.append(
            KeyframeState(t, pred.pose().matrix(), np.asarray(pred.velocity()), prev.bias.copy())
        )
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        values.insert(X(k), pred.pose())
        values.insert(V(k), np.asarray(pred.velocity()))
        values.insert(B(k), self._bias(k - 1))
        stamps: dict[int, float] = {X(k): float(k), V(k): float(k), B(k): float(k)}
        graph.add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim))
        oldest = k - self.cfg.window + 1  # first keyframe still in the window after this update
        for i, p in zip(ids, uv, strict=True):
            i = int(i)
            lm = self.landmarks.setdefault(i, Landmark())
            if lm.marginalized:
                continue
            lm.obs[k] = p
            if lm.in_graph:
                graph.add(self._projection(k, i, p))
                lm.last_kf = k
                stamps[L(i)] = float(k)
            else:
                self._try_triangulate(i, lm, oldest, graph, values, stamps)
        self._collect_leaving(oldest)
        self._update(graph, values, stamps)

    def _try_triangulate(
        self,
        i: int,
        lm: Landmark,
        oldest: int,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        stamps: dict[int, float],
    ) -> None:
        ks = [k for k in lm.obs if k >= oldest]
        if len(ks) < 2:
            return
        poses = [self.T_world_cam(k) for k in ks]
        rays = [self.K_inv @ np.r_[lm.obs[k], 1.0] for k in ks]
        # Parallax between the first and the last ray, in the world frame.
        d0 = poses[0][:3, :3] @ rays[0]
        d1 = poses[-1][:3, :3] @ rays[-1]
        cos = float(d0 @ d1 / (np.linalg.norm(d0) * np.linalg.norm(d1)))
        if np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) < self.cfg.min_parallax_deg:
            return
        xyz = triangulate_linear(poses, rays)
        if not np.all(np.isfinite(xyz)):
            return
        for T in poses:
            z = (np.linalg.inv(T) @ np.r_[xyz, 1.0])[2]
            if not (self.cfg.min_depth <= z <= self.cfg.max_depth):
                return
        lm.position = xyz
        obs_all = lm.obs
        lm.obs = {k: obs_all[k] for k in ks}  # observations outside the window are dropped
        if np.max(self.reprojection_errors(lm)) > self.cfg.max_reprojection:
            lm.position, lm.obs = None, obs_all
            return
        values.insert(L(i), gtsam.Point3(*xyz))
        for k in ks:
            graph.add(self._projection(k, i, lm.obs[k]))
        lm.in_graph, lm.last_kf = True, max(ks)
        stamps[L(i)] = float(lm.last_kf)

    def _collect_leaving(self, oldest: int) -> None:
        """Read the landmarks the next update marginalises (last seen before ``oldest``)."""
        leaving = [
            i
            for i, lm in self.landmarks.items()
            if lm.in_graph and not lm.marginalized and lm.last_kf < oldest
        ]
        for i in leaving:
            lm = self.landmarks[i]
            lm.covariance = self._covariance(i, lm)
            lm.marginalized = True
        # Tracks never triangulated whose observations all left the window are forgotten.
        stale = [
            i
            for i, lm in self.landmarks.items()
            if not lm.in_graph and max(lm.obs, default=-1) < oldest
        ]
        for i in stale:
            del self.landmarks[i]

    def _covariance(self, i: int, lm: Landmark) -> np.ndarray:
        if self.cfg.landmark_covariance == "marginal":
            try:
                return np.asarray(self.smoother.marginalCovariance(L(i)))
            except RuntimeError:
                pass
        # Local information: sum of J^T J / sigma^2 over its projections, poses held fixed.
        assert lm.position is not None
        info = np.zeros((3, 3))
        for k in lm.obs:
            T_c_w = np.linalg.inv(self.T_world_cam(k))
            Xc = T_c_w[:3, :3] @ lm.position + T_c_w[:3, 3]
            if Xc[2] <= 1e-6:
                continue
            fx, fy = self.K[0, 0], self.K[1, 1]
            Jp = np.array(
                [
                    [fx / Xc[2], 0, -fx * Xc[0] / Xc[2] ** 2],
                    [0, fy / Xc[2], -fy * Xc[1] / Xc[2] ** 2],
                ]
            )
            J = Jp @ T_c_w[:3, :3]
            info += J.T @ J / self.cfg.pixel_sigma**2
        try:
            return np.linalg.inv(info)
        except np.linalg.LinAlgError:
            return np.full((3, 3), np.inf)

    def _update(
        self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, stamps: dict[int, float]
    ) -> None:
        try:
            self.smoother.update(graph, values, stamps)
            for _ in range(self.cfg.extra_iterations):
                self.smoother.update()
        except RuntimeError as err:
            raise VioError(
                f"GTSAM smoother update failed at keyframe {len(self.keyframes) - 1}: {err}"
            ) from err
        self.n_factors += graph.size()
        est = self.smoother.calculateEstimate()
        oldest = max(0, len(self.keyframes) - self.cfg.window)
        for k in range(oldest, len(self.keyframes)):
            if est.exists(X(k)):
                s = self.keyframes[k]
                s.T_world_imu = est.atPose3(X(k)).matrix()
                s.velocity = np.asarray(est.atVector(V(k)))
                s.bias = np.asarray(est.atConstantBias(B(k)).vector())
        for i, lm in self.landmarks.items():
            if lm.in_graph and not lm.marginalized and est.exists(L(i)):
                lm.position = np.asarray(est.atPoint3(L(i)))

    def finish(self) -> None:
        """Covariances of the landmarks still in the window (at the end of the sequence)."""
        for i, lm in self.landmarks.items():
            if lm.in_graph and not lm.marginalized:
                lm.covariance = self._covariance(i, lm)
                lm.marginalized = True
