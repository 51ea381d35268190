"""Correspondence loss that teaches the refiner's feature encoder to match across views.

The refiner's multi-view cost compares target features with reference features warped by the
current depth. Trained only through the depth loss, a randomly initialised encoder gets almost
no gradient telling it *which* reference pixel is the right one, and its features stay nearly
uniform (cosine ~0.95 to the image mean), so the cost carries no depth information and the
network learns to ignore the poses. Where ground-truth depth and relative poses are known (the
synthetic world, TartanAir, any set with ``T_ref_tgt_gt``), every target pixel has a known
reference location; an InfoNCE loss makes the feature there the nearest of a set of candidates
(nearby locations within a few feature pixels, and the other sampled points), which is exactly
the property the cosine cost needs.

The loss is added to the depth loss during training (``model.feature_loss``); it changes nothing
at inference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from vimd.ops.geometry import scale_intrinsics


@dataclass
class CorrespondenceOutput:
    """The weighted loss and its diagnostics (scalars)."""

    loss: torch.Tensor
    accuracy: torch.Tensor
    points: int


def _sample(features: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
    """Bilinear features at continuous pixel coordinates.

    Args:
        features: ``(N, C, h, w)``.
        uv: ``(N, P, 2)`` pixel coordinates ``(u, v)`` at that resolution (integer = centre).

    Returns:
        ``(N, P, C)``.
    """
    h, w = features.shape[-2:]
    grid = torch.stack(
        [2.0 * uv[..., 0] / max(w - 1, 1) - 1.0, 2.0 * uv[..., 1] / max(h - 1, 1) - 1.0], dim=-1
    )
    out = F.grid_sample(
        features, grid[:, :, None].to(features.dtype), mode="bilinear", align_corners=True
    )
    return out[..., 0].transpose(1, 2)


class CorrespondenceLoss(nn.Module):
    """InfoNCE on ground-truth correspondences between target and reference features.

    Args:
        weight: factor of the loss in the total training loss.
        points: target pixels sampled per (image, reference) pair.
        local_negatives: candidates per point at random offsets around the true location.
        radius: ``(min, max)`` offset of the local negatives in feature pixels (below ``min``
            a location is too close to the true one to be called wrong).
        temperature: softmax temperature of the cosine similarities.
        min_depth, max_depth: ground-truth range of the sampled pixels (m).
    """

    def __init__(
        self,
        weight: float = 0.1,
        points: int = 256,
        local_negatives: int = 16,
        radius: tuple[float, float] = (1.5, 8.0),
        temperature: float = 0.1,
        min_depth: float = 0.2,
        max_depth: float = 10.0,
    ) -> None:
        super().__init__()
        if weight < 0 or points < 2 or local_negatives < 0 or temperature <= 0:
            raise ValueError(
                f"CorrespondenceLoss: need weight >= 0, points >= 2, local_negatives >= 0 and "
                f"temperature > 0 (got {weight}, {points}, {local_negatives}, {temperature})"
            )
        if not 0 < radius[0] < radius[1]:
            raise ValueError(f"CorrespondenceLoss: radius={list(radius)} needs 0 < min < max")
        self.weight = float(weight)
        self.points = int(points)
        self.local_negatives = int(local_negatives)
        self.radius = (float(radius[0]), float(radius[1]))
        self.temperature = float(temperature)
        self.depth_range = (float(min_depth), float(max_depth))

    def forward(
        self,
        f_tgt: torch.Tensor,
        f_refs: torch.Tensor,
        gt_depth: torch.Tensor,
        gt_valid: torch.Tensor,
        K: torch.Tensor,
        T_ref_tgt: torch.Tensor,
    ) -> CorrespondenceOutput:
        """Loss of one batch.

        Args:
            f_tgt: ``(B, C, h, w)`` target features.
            f_refs: ``(B, R, C, h, w)`` reference features.
            gt_depth: ``(B, 1, H, W)`` ground-truth depth at the native resolution (m).
            gt_valid: ``(B, 1, H, W)`` its validity.
            K: ``(B, 3, 3)`` intrinsics at ``(H, W)``.
            T_ref_tgt: ``(B, R, 4, 4)`` ground-truth target-to-reference poses.

        Returns:
            :class:`CorrespondenceOutput` (``weight`` times the mean cross-entropy; 0 with no
            usable point).
        """
        b, r, c, h, w = f_refs.shape
        native_hw = (int(gt_depth.shape[-2]), int(gt_depth.shape[-1]))
        device, dtype = f_tgt.device, torch.float32
        zero = f_tgt.sum() * 0.0
        if r == 0:
            return CorrespondenceOutput(zero, zero.detach(), 0)
        lo, hi = self.depth_range
        valid = gt_valid.bool() & (gt_depth > lo) & (gt_depth < hi)
        # Pixel centres of the native grid, in feature coordinates (c' = (c + 0.5) s - 0.5).
        sy, sx = h / native_hw[0], w / native_hw[1]
        losses, hits, count = [], [], 0
        gen = torch.Generator(device="cpu").manual_seed(int(torch.randint(0, 2**31, (1,))))
        for i in range(b):
            idx = torch.nonzero(valid[i, 0].flatten()).flatten()
            if idx.numel() < 2:
                continue
            pick = idx[torch.randperm(idx.numel(), generator=gen)[: self.points].to(idx.device)]
            v = (pick // native_hw[1]).to(dtype)
            u = (pick % native_hw[1]).to(dtype)
            z = gt_depth[i, 0].flatten()[pick].to(dtype)
            Ki = K[i].to(dtype)
            rays = torch.linalg.inv(Ki) @ torch.stack([u, v, torch.ones_like(u)])
            pts = rays * z  # (3, P)
            uv_t = torch.stack([(u + 0.5) * sx - 0.5, (v + 0.5) * sy - 0.5], dim=-1)
            feat_t = F.normalize(_sample(f_tgt[i : i + 1], uv_t[None])[0], dim=-1)  # (P, C)
            K_feat = scale_intrinsics(Ki, native_hw, (h, w))
            for j in range(r):
                T = T_ref_tgt[i, j].to(dtype)
                cam = K_feat @ (T[:3, :3] @ pts + T[:3, 3:])
                zr = cam[2]
                uv_r = (cam[:2] / zr.clamp_min(1e-6)).T  # (P, 2)
                ok = (zr > 1e-3) & (uv_r[:, 0] >= 0) & (uv_r[:, 0] <= w - 1)
                ok &= (uv_r[:, 1] >= 0) & (uv_r[:, 1] <= h - 1)
                if int(ok.sum()) < 2:
                    continue
                ft, ur = feat_t[ok], uv_r[ok]
                p = ft.shape[0]
                m = self.local_negatives
                angle = torch.rand(p, m, generator=gen).to(device) * (2 * math.pi)
                rad = self.radius[0] + torch.rand(p, m, generator=gen).to(device) * (
                    self.radius[1] - self.radius[0]
                )
                offsets = torch.stack([rad * torch.cos(angle), rad * torch.sin(angle)], dim=-1)
                cand = torch.cat([ur[:, None], ur[:, None] + offsets], dim=1)  # (P, 1+M, 2)
                cand[..., 0] = cand[..., 0].clamp(0, w - 1)
                cand[..., 1] = cand[..., 1].clamp(0, h - 1)
                fr = _sample(f_refs[i, j : j + 1], cand.reshape(1, -1, 2))[0]
                fr = F.normalize(fr, dim=-1).reshape(p, 1 + m, c)
                local = (fr * ft[:, None]).sum(-1)  # (P, 1+M)
                # The other points' true locations are negatives too (different surfaces).
                others = ft @ fr[:, 0].T  # (P, P)
                others = others.masked_fill(torch.eye(p, dtype=torch.bool, device=device), -2.0)
                logits = torch.cat([local, others], dim=1) / self.temperature
                target = torch.zeros(p, dtype=torch.long, device=device)
                losses.append(F.cross_entropy(logits, target, reduction="sum"))
                hits.append((logits.argmax(dim=1) == 0).sum())
                count += p
        if count == 0:
            return CorrespondenceOutput(zero, zero.detach(), 0)
        loss = torch.stack(losses).sum() / count
        accuracy = torch.stack(hits).sum().to(dtype) / count
        return CorrespondenceOutput(self.weight * loss, accuracy.detach(), count)
