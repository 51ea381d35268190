"""Ray casting against analytic geometry, and multi-view consistency of rendered sequences."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vimd.ops.geometry import backproject, invert_pose, project, transform_points, warp
from vimd.synthetic.primitives import Box, Cylinder, Room, Sphere
from vimd.synthetic.render import camera_rays, render
from vimd.synthetic.scene import Light, Scene, random_scene
from vimd.synthetic.texture import Texture
from vimd.synthetic.trajectory import look_at, random_trajectory

H, W = 48, 64
K = np.array([[60.0, 0.0, 31.5], [0.0, 60.0, 23.5], [0.0, 0.0, 1.0]])


def _tex(seed: int = 0) -> Texture:
    return Texture(np.array([0.8, 0.3, 0.2]), np.array([0.2, 0.4, 0.9]), "checker", 0.2, seed=seed)


def _room() -> Room:
    return Room(np.array([-3.0, -2.5, 0.0]), np.array([3.0, 2.5, 3.0]), [_tex(i) for i in range(6)])


def _scene(*objects) -> Scene:
    return Scene([_room(), *objects], [Light(np.array([0.0, 0.0, 2.8]), np.ones(3))])


def _pose(position, target, roll: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = look_at(np.asarray(position, float), np.asarray(target, float), roll)
    T[:3, 3] = position
    return T


def _world_rays(T: np.ndarray) -> np.ndarray:
    return (camera_rays(K, H, W) @ T[:3, :3].T).reshape(H, W, 3)


def test_wall_facing_camera_has_constant_depth() -> None:
    # Camera at x=0.5 looking along +x at the wall x=3: every z-depth is exactly 2.5 m.
    T = _pose([0.5, 0.0, 1.5], [3.0, 0.0, 1.5])
    _, depth = render(_scene(), K, T, H, W)
    np.testing.assert_allclose(depth, 2.5, atol=1e-5)


def test_floor_depth_matches_ray_plane_formula() -> None:
    # Looking steeply down: pixels hit the floor z=0, where t = -c_z / d_z (d has unit cam-z).
    T = _pose([0.0, 0.0, 1.2], [0.3, 0.0, 0.0], roll=0.3)
    _, depth = render(_scene(), K, T, H, W)
    d = _world_rays(T)
    expected = -1.2 / d[..., 2]
    floor = d[..., 2] < 0
    assert floor.mean() > 0.95
    np.testing.assert_allclose(depth[floor], expected[floor], rtol=1e-5)


def test_sphere_depth_matches_geometric_solution_and_silhouette() -> None:
    c, r = np.array([2.0, 0.2, 1.4]), 0.5
    o = np.array([0.0, 0.0, 1.5])
    T = _pose(o, c)
    _, depth = render(_scene(Sphere(c, r, _tex(9))), K, T, H, W)
    d = _world_rays(T)
    length = np.linalg.norm(d, axis=-1)
    u = d / length[..., None]
    # Geometric (not algebraic) solution: closest approach along the unit ray, then the chord.
    t_ca = u @ (c - o)
    miss2 = np.sum((c - o) ** 2) - t_ca**2
    hit = miss2 < r**2 - 1e-4
    rng = t_ca - np.sqrt(np.maximum(r**2 - miss2, 0.0))
    z = rng / length  # the ray direction has unit z in the camera, so z = range / |d|
    assert 0.2 < hit.mean() < 0.9
    np.testing.assert_allclose(depth[hit], z[hit], rtol=1e-5)
    assert np.all(depth[~hit & (miss2 > r**2 + 1e-3)] > 1.5)  # beyond: the walls


def test_rotated_box_points_lie_on_its_surface_and_front_face_is_flat() -> None:
    box = Box(np.array([2.0, 0.0, 0.6]), np.array([0.4, 0.3, 0.6]), 0.0, _tex(3))
    T = _pose([0.0, 0.0, 0.6], [2.0, 0.0, 0.6])
    _, depth = render(_scene(box), K, T, H, W)
    # The front face x = 1.6 is perpendicular to the optical axis: depth exactly 1.6 m there.
    pts = T[:3, 3] + depth[..., None] * _world_rays(T)
    on_box = (depth < 2.0) & (pts[..., 2] > 1e-3)  # not the floor
    assert on_box.mean() > 0.1
    np.testing.assert_allclose(depth[on_box], 1.6, atol=1e-5)
    # Rotated by 40 degrees: every back-projected box pixel lies on the box surface.
    box = Box(np.array([2.0, 0.0, 0.6]), np.array([0.4, 0.3, 0.6]), np.deg2rad(40), _tex(3))
    _, depth = render(_scene(box), K, T, H, W)
    pts = T[:3, 3] + depth[..., None] * _world_rays(T)
    sel = (depth < 2.4) & (pts[..., 2] > 1e-3)
    assert sel.mean() > 0.1
    local = (pts[sel] - box.center) @ box.R
    np.testing.assert_allclose(np.max(np.abs(local) / box.half, axis=1), 1.0, atol=1e-4)


def test_cylinder_points_lie_on_side_or_cap() -> None:
    cyl = Cylinder(np.array([1.8, 0.0]), 0.35, 0.0, 0.9, _tex(4))
    T = _pose([0.0, 0.0, 1.4], [1.8, 0.0, 0.5])
    _, depth = render(_scene(cyl), K, T, H, W)
    pts = T[:3, 3] + depth[..., None] * _world_rays(T)
    radial = np.linalg.norm(pts[..., :2] - cyl.center_xy, axis=-1)
    on = (radial < 0.36) & (pts[..., 2] < 0.91) & (pts[..., 2] > 0.01)
    assert on.sum() > 30
    side = np.abs(radial[on] - 0.35) < 1e-4
    cap = np.abs(pts[..., 2][on] - 0.9) < 1e-4
    assert np.all(side | cap) and side.any() and cap.any()


def test_images_are_textured_and_deterministic() -> None:
    scene = random_scene(5)
    T = _pose([0.0, 0.0, 1.3], [2.0, 0.5, 0.8])
    rgb, depth = render(scene, K, T, H, W)
    rgb2, depth2 = render(random_scene(5), K, T, H, W)
    np.testing.assert_array_equal(rgb, rgb2)
    np.testing.assert_array_equal(depth, depth2)
    assert rgb.dtype == np.uint8 and rgb.shape == (H, W, 3)
    assert rgb.std() > 15  # no flat colours
    other, _ = render(random_scene(6), K, T, H, W)
    assert np.abs(other.astype(int) - rgb.astype(int)).mean() > 10  # seeds differ


def test_bad_render_inputs_raise() -> None:
    with pytest.raises(ValueError, match="K"):
        render(_scene(), np.eye(4), np.eye(4), H, W)
    with pytest.raises(ValueError, match="hi > lo"):
        Room(np.zeros(3), np.array([1.0, -1.0, 1.0]), [_tex()] * 6)


def test_multi_view_depth_and_colour_consistency() -> None:
    """Pixels of A moved by the true relative pose land on pixels of B with the same depth."""
    h, w = 72, 96
    Kc = np.array([[80.0, 0.0, 47.5], [0.0, 80.0, 35.5], [0.0, 0.0, 1.0]])
    scene = random_scene(11)
    _, T = random_trajectory(scene, 6, seed=3)
    rgb_a, depth_a = render(scene, Kc, T[0], h, w)
    rgb_b, depth_b = render(scene, Kc, T[4], h, w)
    baseline = np.linalg.norm(T[4, :3, 3] - T[0, :3, 3])
    assert baseline > 0.1  # enough motion for multi-view references
    T_b_a = invert_pose(T[4]) @ T[0]
    d_a = torch.from_numpy(depth_a)[None, None].double()
    Kt = torch.from_numpy(Kc)[None]
    pts_b = transform_points(torch.from_numpy(T_b_a)[None], backproject(d_a, Kt))
    pix, z = project(pts_b, Kt)
    u = pix[0, 0].numpy().round().astype(int)
    v = pix[0, 1].numpy().round().astype(int)
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h) & (z[0, 0].numpy() > 0.1)
    assert inside.mean() > 0.3
    z_b = z[0, 0].numpy()[inside]
    rendered = depth_b[v[inside], u[inside]]
    rel = np.abs(z_b - rendered) / rendered
    # Occlusions and depth edges under nearest-pixel rounding account for the rest.
    assert np.mean(rel < 0.02) > 0.9
    assert np.median(rel) < 0.005
    # Photometric consistency with the geometry module's warp (B sampled at A's pixels).
    img_b = torch.from_numpy(rgb_b).permute(2, 0, 1)[None].double() / 255
    warped, valid = warp(img_b, 1.0 / d_a, Kt, torch.from_numpy(T_b_a)[None])
    img_a = torch.from_numpy(rgb_a).permute(2, 0, 1)[None].double() / 255
    err = (warped - img_a).abs().mean(1)[valid[:, 0] > 0]
    assert err.median() < 0.04
    # A wrong pose (translated by 0.2 m) must be visibly worse.
    T_bad = T_b_a.copy()
    T_bad[:3, 3] += 0.2
    warped_bad, valid_bad = warp(img_b, 1.0 / d_a, Kt, torch.from_numpy(T_bad)[None])
    err_bad = (warped_bad - img_a).abs().mean(1)[valid_bad[:, 0] > 0]
    assert err_bad.median() > 2 * err.median()
