"""The refiner's multi-view cost as one object, as RAFT's ``CorrBlock``.

Built once per forward from the frames' encodings, the intrinsics and the poses (and, with
``cost.patches.pose_alignment``, the poses aligned photometrically to the initial depth), then
called on every iteration's inverse depth::

    cost_fn = MultiViewCost(config, frames, K, native_hw, T_ref_tgt, initial_inv)
    cost = cost_fn(inv)                   # (B, cost_fn.out_channels, h, w)

The channels, in the order the update block's projection was trained on: the feature cost's
hypotheses (as read: :attr:`CostConfig.contrast`), its validity, its vertex; then the patch
cost's hypotheses, its validity (only without a feature cost), its vertex. The arithmetic is in
:mod:`vimd.models.cost_volume`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from vimd.models.cost_volume import (
    FEATURE_STRIDE,
    PATCH_CHANNELS,
    feature_cost_volume,
    hypothesis_contrast,
    hypothesis_vertex,
    patch_cost_volume,
    patch_descriptors,
    unpack_descriptors,
)
from vimd.models.refiner_config import CostConfig, RefinerConfigError
from vimd.ops.geometry import scale_intrinsics
from vimd.ops.pose_refinement import refine_relative_poses


@dataclass
class FrameCodes:
    """What the cost reads of the target and its references, at the working size ``(H, W)``.

    Attributes:
        features: target ``(B, C, h, w)`` and references ``(B, R, C, h, w)`` features at the
            feature cells ``(h, w) = (H / 4, W / 4)`` (``C = 0`` without a feature cost: the
            tensors then only carry the cell grid).
        patches: target ``(B, 9, H, W)`` and references ``(B, R, 9, H, W)`` patch
            descriptors (:func:`vimd.models.cost_volume.patch_descriptors`), ``None`` without
            a patch cost.
    """

    features: tuple[torch.Tensor, torch.Tensor]
    patches: tuple[torch.Tensor, torch.Tensor] | None = None

    @classmethod
    def from_packed(
        cls, f_tgt: torch.Tensor, f_refs: torch.Tensor, config: CostConfig
    ) -> FrameCodes:
        """Split the packing of :meth:`vimd.models.refiner.VIMDRefiner.encode_images`: the
        encoder's channels, then the patch descriptors space-to-depth per feature cell."""
        c = config.features.dim if config.features is not None else 0
        patches = None
        if config.patches is not None:
            patches = (unpack_descriptors(f_tgt[:, c:]), unpack_descriptors(f_refs[:, :, c:]))
        return cls((f_tgt[:, :c], f_refs[:, :, :c]), patches)


def cost_channels(config: CostConfig) -> int:
    """Channels of the cost that ``config`` describes (what the update block is built for)."""
    per_cost = len(config.hypotheses) + (2 if config.vertex else 0)
    n_costs = int(config.features is not None) + int(config.patches is not None)
    return n_costs * per_cost + int(config.validity)


def frame_patches(images: torch.Tensor, config: CostConfig) -> torch.Tensor | None:
    """``(N, 3, H_w, W_w)`` images at the working size -> their ``(N, 9, H_w, W_w)`` patch
    descriptors (``None`` without a patch cost)."""
    if config.patches is None:
        return None
    check_working_size(config, tuple(images.shape[-2:]), "images at the working size")
    return patch_descriptors(images.mean(dim=1, keepdim=True))


def check_working_size(config: CostConfig, hw: Sequence[int] | None, what: str) -> None:
    """The patch cost packs its descriptors per feature cell: the working size must be a
    multiple of the feature stride."""
    if config.patches is not None and hw is not None and any(int(x) % FEATURE_STRIDE for x in hw):
        raise RefinerConfigError(
            f"model.net.cost.patches: {what} {list(hw)} must be a multiple of {FEATURE_STRIDE} "
            "(the patch descriptors are packed per feature cell; set model.net.working_hw)"
        )


def pool_to_cells(inv_depth: torch.Tensor, cells_hw: tuple[int, int]) -> torch.Tensor:
    """``(B, 1, H, W)`` -> ``(B, 1, h, w)``: the mean over each cell, a feature pixel's
    footprint."""
    return F.interpolate(inv_depth, size=cells_hw, mode="area")


class MultiViewCost:
    """The cost of :class:`vimd.models.refiner.VIMDRefiner` for one batch of targets.

    Args:
        config: the cost's options.
        frames: the target's and references' encodings (:class:`FrameCodes`).
        K: ``(B, 3, 3)`` intrinsics at ``native_hw``.
        native_hw: the inputs' size ``(H, W)``.
        work_hw: the working size ``(H_w, W_w)`` of the patches and of :meth:`__call__`.
        T_ref_tgt: ``(B, R, 4, 4)`` target-to-reference poses (VIO); ``R`` may be 0.
        initial_inv: ``(B, 1, H_w, W_w)`` the initial inverse depth, which the pose alignment
            aligns with (needed only with ``config.patches.pose_alignment``).
    """

    def __init__(
        self,
        config: CostConfig,
        frames: FrameCodes,
        K: torch.Tensor,
        native_hw: tuple[int, int],
        work_hw: tuple[int, int],
        T_ref_tgt: torch.Tensor,
        initial_inv: torch.Tensor | None = None,
    ) -> None:
        self.config = config
        self.features = frames.features if config.features is not None else None
        self.patches = frames.patches
        if config.patches is not None and self.patches is None:
            raise ValueError("MultiViewCost: the patch cost needs the frames' patch descriptors")
        self.cells_hw = (int(frames.features[0].shape[-2]), int(frames.features[0].shape[-1]))
        self.K_work = scale_intrinsics(K, native_hw, work_hw)
        self.K_cells = scale_intrinsics(self.K_work, work_hw, self.cells_hw)
        self.T_ref_tgt = T_ref_tgt
        alignment = config.patches.pose_alignment if config.patches is not None else None
        if alignment is not None:
            if initial_inv is None:
                raise ValueError("MultiViewCost: the pose alignment needs the initial depth")
            assert self.patches is not None
            # The descriptors' centre channel (grey minus its 3x3 mean): a band-pass image that
            # ignores exposure changes between the views.
            centre = PATCH_CHANNELS // 2
            d_tgt, d_refs = self.patches
            self.T_ref_tgt = refine_relative_poses(
                d_tgt[:, centre : centre + 1],
                d_refs[:, :, centre : centre + 1],
                initial_inv.detach(),
                self.K_work,
                T_ref_tgt,
                iterations=alignment.iterations,
                prior_rotation_deg=alignment.prior_rotation_deg,
                prior_translation_m=alignment.prior_translation_m,
            )

    @property
    def out_channels(self) -> int:
        """Channels of :meth:`__call__` (:func:`cost_channels`)."""
        return cost_channels(self.config)

    def __call__(self, inv_depth: torch.Tensor) -> torch.Tensor:
        """``(B, 1, H_w, W_w)`` inverse depth at the working size -> ``(B, out_channels, h, w)``
        at the feature cells."""
        cfg = self.config
        costs = []
        if self.features is not None:
            f_tgt, f_refs = self.features
            cells = pool_to_cells(inv_depth, self.cells_hw)
            cost = feature_cost_volume(
                f_tgt, f_refs, cells, self.K_cells, self.T_ref_tgt, cfg.hypotheses,
                cfg.validity, cfg.invalid,
            )  # fmt: skip
            costs.append(self._as_read(cost))
        if self.patches is not None and cfg.patches is not None:
            d_tgt, d_refs = self.patches
            # The validity channel comes from the feature cost when there is one.
            validity = cfg.validity and self.features is None
            cost = patch_cost_volume(
                d_tgt, d_refs, inv_depth, self.K_work, self.T_ref_tgt, cfg.hypotheses,
                validity, FEATURE_STRIDE, cfg.invalid, cfg.patches.step,
            )  # fmt: skip
            costs.append(self._as_read(cost))
        return costs[0] if len(costs) == 1 else torch.cat(costs, dim=1)

    def _as_read(self, cost: torch.Tensor) -> torch.Tensor:
        """``(B, C, h, w)`` one cost's channels as the update reads them (``contrast``),
        followed by the vertex of its hypotheses (``vertex``: ``C + 2`` channels)."""
        hypotheses = self.config.hypotheses
        read = hypothesis_contrast(cost, hypotheses) if self.config.contrast else cost
        if not self.config.vertex:
            return read
        return torch.cat([read, hypothesis_vertex(cost, hypotheses)], dim=1)
