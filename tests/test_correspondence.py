"""Correspondence loss of the feature encoder: known answers on an analytic two-view scene."""

from __future__ import annotations

import pytest
import torch
from hydra.utils import instantiate

from vimd.data.sample import collate_samples
from vimd.models.correspondence import CorrespondenceLoss
from vimd.ops.geometry import warp

H, W = 24, 32
DEPTH = 2.0  # fronto-parallel plane (m)


def two_views(seed: int = 0) -> dict[str, torch.Tensor]:
    """Reference features, and target features that are exactly the reference's seen through
    a plane at ``DEPTH`` from a camera 0.3 m to the left (so every correspondence is known)."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.randn(1, 16, H // 4, W // 4, generator=g)
    fine = torch.randn(1, 16, H, W, generator=g)
    f_ref = torch.nn.functional.interpolate(coarse, size=(H, W), mode="bilinear") + 0.3 * fine
    K = torch.tensor([[[30.0, 0, W / 2 - 0.5], [0, 30.0, H / 2 - 0.5], [0, 0, 1]]])
    T = torch.eye(4)[None]
    T[0, 0, 3] = 0.3
    depth = torch.full((1, 1, H, W), DEPTH)
    f_tgt, valid = warp(f_ref, 1.0 / depth, K, T)
    return {
        "f_tgt": f_tgt,
        "f_refs": f_ref[:, None],
        "depth": depth,
        "valid": valid > 0,
        "K": K,
        "T": T[:, None],
    }


def test_true_correspondences_score_better_than_wrong_poses() -> None:
    v = two_views()
    loss = CorrespondenceLoss(weight=1.0, points=128, min_depth=0.5, max_depth=5.0)
    torch.manual_seed(0)
    right = loss(v["f_tgt"], v["f_refs"], v["depth"], v["valid"], v["K"], v["T"])
    wrong_T = v["T"].clone()
    wrong_T[..., 0, 3] = -0.3  # the sign convention of T_ref_tgt matters
    torch.manual_seed(0)
    wrong = loss(v["f_tgt"], v["f_refs"], v["depth"], v["valid"], v["K"], wrong_T)
    assert right.points > 50
    assert right.accuracy > 0.9 > 0.5 > wrong.accuracy
    assert right.loss < 0.5 * wrong.loss


def test_weight_gradient_and_degenerate_batches() -> None:
    v = two_views()
    f_refs = v["f_refs"].clone().requires_grad_(True)
    full = CorrespondenceLoss(weight=1.0, min_depth=0.5, max_depth=5.0)
    half = CorrespondenceLoss(weight=0.5, min_depth=0.5, max_depth=5.0)
    torch.manual_seed(1)
    a = full(v["f_tgt"], f_refs, v["depth"], v["valid"], v["K"], v["T"])
    torch.manual_seed(1)
    b = half(v["f_tgt"], v["f_refs"], v["depth"], v["valid"], v["K"], v["T"])
    torch.testing.assert_close(b.loss, 0.5 * a.loss)
    a.loss.backward()
    assert f_refs.grad is not None and f_refs.grad.abs().sum() > 0
    # no reference / no ground truth in range: zero loss, no point, still differentiable
    none = full(v["f_tgt"], v["f_refs"][:, :0], v["depth"], v["valid"], v["K"], v["T"][:, :0])
    far = full(v["f_tgt"], v["f_refs"], v["depth"] * 10, v["valid"], v["K"], v["T"])
    assert none.points == far.points == 0 and float(none.loss) == float(far.loss) == 0.0
    with pytest.raises(ValueError, match="radius"):
        CorrespondenceLoss(radius=(2.0, 1.0))


def test_depth_module_adds_the_loss_and_names_missing_poses(cfg_factory) -> None:
    cfg = cfg_factory(
        "train",
        [
            "model=vimd_large",
            "model/feature_loss=correspondence",
            "model.net.working_hw=[24,32]",
            "model.net.layout.channels_last=false",
            "model.iterations=1",
        ],
    )
    module = instantiate(cfg.model).train()
    assert module.feature_loss is not None
    v = two_views()
    g = torch.Generator().manual_seed(0)
    sample = {
        "image": torch.rand(3, H, W, generator=g),
        "rel_depth": 1.0 / v["depth"][0],
        "sparse_depth": v["depth"][0] * (torch.rand(1, H, W, generator=g) < 0.2),
        "gt_depth": v["depth"][0],
        "gt_valid": torch.ones(1, H, W, dtype=torch.bool),
        "K": v["K"][0],
        "ref_images": torch.rand(2, 3, H, W, generator=g),
        "T_ref_tgt": v["T"][0].repeat(2, 1, 1),
        "T_ref_tgt_gt": v["T"][0].repeat(2, 1, 1),
        "meta": {"dataset": "plane", "sequence": "s", "timestamp": "0", "image_path": "p"},
    }
    sample["sparse_valid"] = sample["sparse_depth"] > 0
    batch = collate_samples([sample, sample])
    with_corr, _ = module.model_step(batch, "train")
    depth_only = module.loss(
        module.forward_batch(batch).prediction, batch["gt_depth"], batch["gt_valid"]
    )
    assert float(with_corr.total.detach()) > float(depth_only.total.detach())  # InfoNCE is > 0
    del batch["T_ref_tgt_gt"]
    with pytest.raises(KeyError, match="T_ref_tgt_gt"):
        module.model_step(batch, "train")
