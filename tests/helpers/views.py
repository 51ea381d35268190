"""Rendered views of the synthetic world with exact depth and poses, shared by the refiner and
export tests (geometry checks need a scene whose warps are consistent, not random images)."""

from __future__ import annotations

import numpy as np
import torch

from vimd.ops.geometry import relative_pose


def render_pair(hw: tuple[int, int] = (192, 256)) -> dict[str, np.ndarray]:
    from vimd.synthetic.render import render
    from vimd.synthetic.scene import random_scene
    from vimd.synthetic.trajectory import look_at

    h, w = hw
    K = np.array([[0.8 * w, 0, w / 2 - 0.5], [0, 0.8 * w, h / 2 - 0.5], [0, 0, 1.0]])
    scene = random_scene(3)
    target = np.array([2.0, 0.3, 1.0])
    poses = []
    for pos in (
        np.array([0.0, 0.0, 1.2]),
        np.array([0.05, 0.25, 1.15]),
        np.array([-0.1, -0.25, 1.3]),
    ):
        T = np.eye(4)
        T[:3, :3] = look_at(pos, target)
        T[:3, 3] = pos
        poses.append(T)
    rgbs, depths = zip(*(render(scene, K, T, h, w) for T in poses), strict=True)
    return {"K": K, "poses": np.stack(poses), "rgb": np.stack(rgbs), "depth": np.stack(depths)}


def rendered_views(hw: tuple[int, int] = (96, 128)) -> dict[str, torch.Tensor]:
    """Target + 2 references of the synthetic world as refiner tensors (ground-truth poses)."""
    data = render_pair(hw)
    imgs = torch.from_numpy(data["rgb"]).permute(0, 3, 1, 2).float() / 255.0
    T = torch.stack(
        [
            torch.from_numpy(relative_pose(data["poses"][i], data["poses"][0])).float()
            for i in (1, 2)
        ]
    )[None]
    return {
        "images": imgs,
        "K": torch.from_numpy(data["K"]).float()[None],
        "T": T,
        "depth": torch.from_numpy(data["depth"][0]).float()[None, None],
    }
