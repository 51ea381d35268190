"""vimd.ops.geometry against analytic answers: projection round trips, warping a rendered plane,
intrinsics scaling, and the pose helpers."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from vimd.ops.geometry import (
    NED_TO_OPENCV,
    backproject,
    invert_pose,
    is_rigid,
    ned_to_opencv,
    opencv_to_ned,
    perturb_pose,
    pose_from_quat,
    pose_to_quat,
    project,
    relative_pose,
    reprojection,
    rotation_angle_deg,
    scale_intrinsics,
    transform_points,
    warp,
)

H, W = 48, 64


def _K(batch: int = 1, f: float = 50.0) -> torch.Tensor:
    K = torch.tensor([[f, 0.0, (W - 1) / 2 + 0.7], [0.0, f * 1.05, (H - 1) / 2 - 0.4], [0, 0, 1]])
    return K.expand(batch, 3, 3).clone().double()


def _pose(rotvec: list[float], t: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def test_project_backproject_round_trip() -> None:
    """project(backproject(d, K), K) returns the pixel grid and the depth itself."""
    g = torch.Generator().manual_seed(0)
    depth = 0.3 + 5.0 * torch.rand(2, 1, H, W, generator=g, dtype=torch.float64)
    K = _K(2)
    pixels, z = project(backproject(depth, K), K)
    v, u = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    assert torch.allclose(pixels[:, 0], u.double().expand(2, H, W), atol=1e-9)
    assert torch.allclose(pixels[:, 1], v.double().expand(2, H, W), atol=1e-9)
    assert torch.allclose(z, depth, atol=1e-12)


def test_backproject_known_point() -> None:
    """Pixel (u, v) at depth z back-projects to ((u - cx) z / fx, (v - cy) z / fy, z)."""
    K = _K()
    depth = torch.full((1, 1, H, W), 2.0, dtype=torch.float64)
    pts = backproject(depth, K)
    cx, cy, fx = K[0, 0, 2].item(), K[0, 1, 2].item(), K[0, 0, 0].item()
    u, v = 40, 10
    expected = torch.tensor([(u - cx) / fx * 2.0, (v - cy) / K[0, 1, 1].item() * 2.0, 2.0])
    assert torch.allclose(pts[0, :, v, u], expected.double(), atol=1e-12)


def test_project_flags_points_behind_camera() -> None:
    pts = torch.zeros(1, 3, 1, 2, dtype=torch.float64)
    pts[0, :, 0, 0] = torch.tensor([0.1, 0.2, 1.0])
    pts[0, :, 0, 1] = torch.tensor([0.1, 0.2, -1.0])
    pix, z = project(pts, _K())
    assert z[0, 0, 0, 0] > 0 > z[0, 0, 0, 1]
    assert torch.isfinite(pix).all()


def test_transform_points_matches_numpy() -> None:
    T = _pose([0.1, -0.2, 0.3], [0.5, -0.1, 2.0])
    g = torch.Generator().manual_seed(1)
    pts = torch.randn(1, 3, 4, 5, generator=g, dtype=torch.float64)
    out = transform_points(torch.from_numpy(T)[None], pts)
    ref = T[:3, :3] @ pts[0].reshape(3, -1).numpy() + T[:3, 3:]
    np.testing.assert_allclose(out[0].reshape(3, -1).numpy(), ref, atol=1e-12)


# ------------------------------------------------------------------------------------------
# Warping a textured plane rendered analytically at two poses.
# ------------------------------------------------------------------------------------------

PLANE_N = np.array([0.15, -0.1, 1.0]) / np.linalg.norm([0.15, -0.1, 1.0])
PLANE_D = 3.0  # plane: n . X = d in world coordinates


def _texture(points_world: np.ndarray) -> np.ndarray:
    """Smooth texture of world points ``(..., 3)`` (low frequencies: bilinear sampling is
    accurate on it)."""
    x, y = points_world[..., 0], points_world[..., 1]
    return 0.5 + 0.2 * np.sin(3.0 * x + 1.0) * np.cos(2.5 * y) + 0.15 * np.sin(2.0 * (x + y))


def _render(T_world_cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the plane: image ``(H, W)`` and depth along the optical axis ``(H, W)``."""
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    rays_cam = np.linalg.inv(K) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])  # z = 1
    R, c = T_world_cam[:3, :3], T_world_cam[:3, 3]
    rays_world = R @ rays_cam
    # c + t * r on the plane: n . (c + t r) = d; t is the depth because r has unit z (camera).
    t = (PLANE_D - PLANE_N @ c) / (PLANE_N @ rays_world)
    assert np.all(t > 0)
    points = c[:, None] + rays_world * t
    return _texture(points.T).reshape(H, W), t.reshape(H, W)


def test_warp_reproduces_target_view_of_plane() -> None:
    """Warping the reference image with the true target depth and true relative pose gives the
    target image at valid pixels; a wrong depth scale does not."""
    K = _K()[0].numpy()
    T_world_tgt = _pose([0.02, -0.03, 0.01], [0.0, 0.0, 0.0])
    T_world_ref = _pose([-0.03, 0.05, -0.02], [0.25, -0.12, 0.1])
    img_tgt, depth_tgt = _render(T_world_tgt, K)
    img_ref, _ = _render(T_world_ref, K)
    T_ref_tgt = relative_pose(T_world_ref, T_world_tgt)

    def warped_error(depth_scale: float) -> tuple[float, float]:
        warped, valid = warp(
            torch.from_numpy(img_ref)[None, None],
            torch.from_numpy(1.0 / (depth_tgt * depth_scale))[None, None],
            torch.from_numpy(K)[None],
            torch.from_numpy(T_ref_tgt)[None],
        )
        m = valid[0, 0].bool().numpy()
        return float(np.abs(warped[0, 0].numpy() - img_tgt)[m].mean()), float(m.mean())

    err, frac_valid = warped_error(1.0)
    assert frac_valid > 0.6  # the views overlap substantially: the test means something
    assert err < 1e-3
    err_wrong, _ = warped_error(1.4)
    assert err_wrong > 20 * err and err_wrong > 0.015
    # The image differs between the views: identity warping would not pass either.
    assert np.abs(img_ref - img_tgt).mean() > 0.02


def test_warp_identity_and_validity() -> None:
    """Identity pose returns the image; a pose that moves the camera sideways by much more than
    the field of view leaves nothing valid; points behind the reference camera are invalid."""
    g = torch.Generator().manual_seed(2)
    img = torch.rand(1, 2, H, W, generator=g, dtype=torch.float64)
    inv = torch.full((1, 1, H, W), 0.5, dtype=torch.float64)
    eye = torch.eye(4, dtype=torch.float64)[None]
    warped, valid = warp(img, inv, _K(), eye)
    assert valid.all() and torch.allclose(warped, img, atol=1e-9)
    far = eye.clone()
    far[0, 0, 3] = -50.0
    _, valid_far = warp(img, inv, _K(), far)
    assert not valid_far.any()
    behind = eye.clone()
    behind[0, 2, 3] = -5.0  # target points at z = 2 end up at z = -3 in the reference
    _, valid_behind = warp(img, inv, _K(), behind)
    assert not valid_behind.any()


def test_reprojection_is_linear_in_inverse_depth() -> None:
    """``rays + q * offset`` is the reprojection of every pixel at inverse depth ``q`` (in
    grid_sample units, times ``z q``), against project(transform(backproject)) at three depths."""
    K = _K()
    T = torch.from_numpy(_pose([0.04, -0.02, 0.03], [0.2, -0.05, 0.1]))[None]
    rays, offset = reprojection(K, T, (H, W))
    for depth in (0.5, 2.0, 7.0):
        d = torch.full((1, 1, H, W), depth, dtype=torch.float64)
        pixels, z = project(transform_points(T, backproject(d, K)), K)
        cam = rays + offset / depth  # (1, 3, HW)
        zq = cam[:, 2]
        gx, gy = cam[:, 0] / zq, cam[:, 1] / zq
        assert torch.allclose(gx, 2 * pixels[:, 0].flatten(1) / (W - 1) - 1, atol=1e-10)
        assert torch.allclose(gy, 2 * pixels[:, 1].flatten(1) / (H - 1) - 1, atol=1e-10)
        assert torch.allclose(zq * depth, z.flatten(1), atol=1e-10)


# ------------------------------------------------------------------------------------------
# Intrinsics and poses
# ------------------------------------------------------------------------------------------


def test_scale_intrinsics_pixel_centre_convention() -> None:
    """Halving 480x640 maps pixel centre c to (c + 0.5) / 2 - 0.5; the same 3-D point lands on
    the correspondingly scaled pixel; numpy input stays numpy."""
    K = np.array([[514.6, 0.0, 315.3], [0.0, 518.9, 247.4], [0.0, 0.0, 1.0]])
    K2 = scale_intrinsics(K, (480, 640), (240, 320))
    assert isinstance(K2, np.ndarray)
    np.testing.assert_allclose(K2[0], [257.3, 0.0, (315.3 + 0.5) / 2 - 0.5])
    np.testing.assert_allclose(K2[1], [0.0, 259.45, (247.4 + 0.5) / 2 - 0.5])
    # The continuous image coordinate x + 0.5 scales by s: check on a projected point.
    X = np.array([0.3, -0.2, 2.0])
    p, p2 = K @ X, K2 @ X
    np.testing.assert_allclose((p[:2] / p[2] + 0.5) / 2.0, p2[:2] / p2[2] + 0.5)
    Kt = scale_intrinsics(torch.from_numpy(K)[None], (480, 640), (288, 384))
    assert isinstance(Kt, torch.Tensor) and Kt.shape == (1, 3, 3)
    assert torch.allclose(Kt[0, 0, 2], torch.tensor((315.3 + 0.5) * 0.6 - 0.5, dtype=Kt.dtype))


def test_quaternion_round_trip_and_known_rotation() -> None:
    rng = np.random.default_rng(3)
    q = Rotation.random(5, random_state=4).as_quat()
    t = rng.normal(size=(5, 3))
    T = pose_from_quat(t, q)
    assert T.shape == (5, 4, 4) and all(is_rigid(Ti) for Ti in T)
    t2, q2 = pose_to_quat(T)
    np.testing.assert_allclose(t2, t)
    # q and -q are the same rotation.
    np.testing.assert_allclose(np.abs(np.sum(q2 * q, axis=1)), 1.0, atol=1e-12)
    # 90 degrees about z (xyzw = [0, 0, sin 45, cos 45]) maps x onto y.
    Rz = pose_from_quat(np.zeros(3), np.array([0, 0, np.sqrt(0.5), np.sqrt(0.5)]))
    np.testing.assert_allclose(Rz[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)


def test_ned_to_opencv_axes() -> None:
    """A TartanAir camera moving forward (NED +x) moves along OpenCV +z; a camera yawed by 90
    degrees in NED (about down) turns about OpenCV's y (down) axis; the map inverts."""
    T_ned = np.eye(4)
    T_ned[:3, 3] = [2.0, 0.5, -1.0]  # forward 2, right 0.5, up 1
    T_cv = ned_to_opencv(T_ned)
    np.testing.assert_allclose(T_cv[:3, 3], [0.5, -1.0, 2.0])
    yaw = np.eye(4)
    yaw[:3, :3] = Rotation.from_rotvec([0, 0, np.pi / 2]).as_matrix()
    np.testing.assert_allclose(
        Rotation.from_matrix(ned_to_opencv(yaw)[:3, :3]).as_rotvec(), [0, np.pi / 2, 0], atol=1e-12
    )
    np.testing.assert_allclose(opencv_to_ned(ned_to_opencv(yaw @ T_ned)), yaw @ T_ned, atol=1e-12)
    assert is_rigid(NED_TO_OPENCV)


def test_relative_pose_and_inverse() -> None:
    """T_ref_tgt maps a point from target-camera coordinates to the same world point seen from
    the reference camera; inverse poses compose to identity (numpy and torch)."""
    T_wr = _pose([0.1, 0.2, -0.1], [1.0, 0.0, 0.5])
    T_wt = _pose([-0.2, 0.05, 0.3], [0.3, -0.4, 0.1])
    T_rt = relative_pose(T_wr, T_wt)
    X_t = np.array([0.2, -0.1, 2.0, 1.0])
    np.testing.assert_allclose(T_wr @ (T_rt @ X_t), T_wt @ X_t, atol=1e-12)
    np.testing.assert_allclose(invert_pose(T_wt) @ T_wt, np.eye(4), atol=1e-12)
    Tt = torch.from_numpy(np.stack([T_wr, T_wt]))
    assert torch.allclose(invert_pose(Tt) @ Tt, torch.eye(4, dtype=Tt.dtype).expand(2, 4, 4))
    assert not is_rigid(np.diag([1.0, 1.0, 2.0, 1.0]))
    assert not is_rigid(np.full((4, 4), np.nan))


@pytest.mark.parametrize("max_t, max_deg", [(0.1, 5.0), (0.02, 1.0)])
def test_perturb_pose_magnitudes(max_t: float, max_deg: float) -> None:
    """Perturbations stay within the requested translation and rotation magnitudes and use
    most of them (uniform magnitudes), composed on the right (camera frame)."""
    rng = np.random.default_rng(5)
    T = _pose([0.3, -0.2, 0.1], [1.0, 2.0, 3.0])
    trans, rots = [], []
    for _ in range(200):
        Tp = perturb_pose(T, max_t, max_deg, rng)
        assert is_rigid(Tp)
        dT = invert_pose(T) @ Tp
        trans.append(np.linalg.norm(dT[:3, 3]))
        rots.append(rotation_angle_deg(dT))
    assert max(trans) <= max_t + 1e-12 and max(rots) <= max_deg + 1e-9
    assert max(trans) > 0.9 * max_t and max(rots) > 0.9 * max_deg
    assert 0.35 * max_t < np.mean(trans) < 0.65 * max_t
