"""DPT decoder pieces shared by ``dpt_hybrid``, ``timm_dpt`` and the SML network.

Module and attribute names (``resConfUnit1``, ``out_conv``, ``layer1_rn``, ``refinenet1``,
``output_conv``) are those of the MiDaS/VI-Depth state dicts, so the official checkpoints load
without renaming (docs/dpt_hybrid.md §4, docs/sml.md §4).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


class Interpolate(nn.Module):
    """``F.interpolate`` by a scale factor as a module (a parameter-free slot of a head)."""

    def __init__(self, scale_factor: float, mode: str = "bilinear", align_corners: bool = True):
        super().__init__()
        self.scale_factor = scale_factor
        self.mode = mode
        self.align_corners = align_corners

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, C, H, W) -> (B, C, H*s, W*s)``."""
        return F.interpolate(
            x, scale_factor=self.scale_factor, mode=self.mode, align_corners=self.align_corners
        )


class ResidualConvUnit(nn.Module):
    """Pre-activation residual unit ``x + conv2(relu(conv1(relu(x))))`` (3x3 convs, no BN).

    The ReLU is not in-place: the skip connection must see the un-activated input.
    """

    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1, bias=True)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1, bias=True)
        self.activation = nn.ReLU(inplace=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, C, H, W) -> (B, C, H, W)``."""
        out = self.conv2(self.activation(self.conv1(self.activation(x))))
        return x + out


class FeatureFusionBlock(nn.Module):
    """DPT fusion: ``x (+ RCU1(skip))`` -> RCU2 -> bilinear upsampling -> 1x1 ``out_conv``.

    Upsampling goes to ``size`` when given (MiDaS v3.1: the next finer lateral's size, robust to
    sides that are not multiples of 32), else by a factor 2 (MiDaS v3.0 / VI-Depth).
    """

    def __init__(self, features: int, out_features: int, align_corners: bool = True) -> None:
        super().__init__()
        # Registration order = the checkpoints' key order (out_conv first).
        self.out_conv = nn.Conv2d(features, out_features, 1, bias=True)
        self.resConfUnit1 = ResidualConvUnit(features)
        self.resConfUnit2 = ResidualConvUnit(features)
        self.align_corners = align_corners

    def forward(
        self,
        x: torch.Tensor,
        skip: torch.Tensor | None = None,
        size: tuple[int, int] | None = None,
    ) -> torch.Tensor:
        """``x, skip (B, C, H, W)`` -> ``(B, C_out, *size)`` (default ``(2H, 2W)``)."""
        out = x if skip is None else x + self.resConfUnit1(skip)
        out = self.resConfUnit2(out)
        if size is None:
            out = F.interpolate(
                out, scale_factor=2.0, mode="bilinear", align_corners=self.align_corners
            )
        else:
            out = F.interpolate(out, size=size, mode="bilinear", align_corners=self.align_corners)
        return self.out_conv(out)


def make_dpt_head(features: int, non_negative: bool = True) -> nn.Sequential:
    """MiDaS DPT depth head (keys ``0``, ``2``, ``4``): ``(B, F, h, w) -> (B, 1, 2h, 2w)``.

    Conv3x3 F->F/2, bilinear x2 (align_corners=True), Conv3x3 F/2->32, ReLU, Conv1x1 32->1,
    ReLU when ``non_negative`` (relative inverse depth is never negative), Identity.
    """
    return nn.Sequential(
        nn.Conv2d(features, features // 2, 3, padding=1),
        Interpolate(2.0, "bilinear", align_corners=True),
        nn.Conv2d(features // 2, 32, 3, padding=1),
        nn.ReLU(inplace=False),
        nn.Conv2d(32, 1, 1),
        nn.ReLU(inplace=False) if non_negative else nn.Identity(),
        nn.Identity(),
    )


class DPTDecoder(nn.Module):
    """Lateral 3x3 convs (``layer{i}_rn``) + fusion blocks (``refinenet{i}``) + ``output_conv``.

    Level 1 is the finest encoder feature map. The coarsest level's fusion block receives only
    its lateral (its ``resConfUnit1`` exists for checkpoint compatibility but is unused); every
    finer block fuses the coarser path with its lateral. Each block upsamples to the next finer
    lateral's size; block 1 (and then the head) by 2.

    Args:
        in_channels: encoder channels per level, finest first.
        widths: decoder width per level (an ``int`` for the same width everywhere: DPT).
        out_widths: ``out_conv`` width per level (default: the next finer level's width, and
            level 1 keeps its width) — DPT uses the same width everywhere.
        head: maps the level-1 output to the final map; default the MiDaS DPT head.
        align_corners: of the fusion blocks' bilinear upsampling.
        fixed_scale: upsample by exactly 2 in every fusion block (VI-Depth/MiDaS v3.0) instead
            of to the lateral sizes.
        non_negative: final ReLU of the default head.
        coarse_first: register ``refinenet{n}`` .. ``refinenet1`` in that order (VI-Depth's
            state-dict order); only the key order changes.
    """

    def __init__(
        self,
        in_channels: Sequence[int],
        widths: int | Sequence[int] = 256,
        out_widths: Sequence[int] | None = None,
        head: nn.Module | None = None,
        align_corners: bool = True,
        fixed_scale: bool = False,
        non_negative: bool = True,
        coarse_first: bool = False,
    ) -> None:
        super().__init__()
        n = len(in_channels)
        if n < 2:
            raise ValueError(f"the DPT decoder needs at least 2 feature levels, got {n}")
        w = [widths] * n if isinstance(widths, int) else [int(v) for v in widths]
        if len(w) != n:
            raise ValueError(f"widths {w} must have one entry per level ({n})")
        ow = list(out_widths) if out_widths is not None else [w[0]] + w[:-1]
        self.num_levels = n
        self.fixed_scale = fixed_scale
        for i in range(n):
            self.add_module(
                f"layer{i + 1}_rn", nn.Conv2d(in_channels[i], w[i], 3, padding=1, bias=False)
            )
        for i in reversed(range(n)) if coarse_first else range(n):
            self.add_module(
                f"refinenet{i + 1}", FeatureFusionBlock(w[i], ow[i], align_corners=align_corners)
            )
        self.output_conv = head if head is not None else make_dpt_head(ow[0], non_negative)

    def forward(self, features: Sequence[torch.Tensor]) -> torch.Tensor:
        """Encoder maps finest first, ``(B, C_i, H_i, W_i)`` -> ``(B, 1, 4 H_1, 4 W_1)``."""
        if len(features) != self.num_levels:
            raise ValueError(f"expected {self.num_levels} feature maps, got {len(features)}")
        lat = [getattr(self, f"layer{i + 1}_rn")(f) for i, f in enumerate(features)]
        path: torch.Tensor | None = None
        for i in reversed(range(self.num_levels)):
            block: FeatureFusionBlock = getattr(self, f"refinenet{i + 1}")
            size = None if (i == 0 or self.fixed_scale) else tuple(lat[i - 1].shape[-2:])
            path = block(lat[i], size=size) if path is None else block(path, lat[i], size=size)
        return self.output_conv(path)
