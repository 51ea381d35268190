"""Context encoder of the VIMD refiner: [aligned inverse depth, scaffold] -> hidden state + context.

A small ResNet-style encoder to stride 4, trained from scratch (paper: "the remaining layers are
initialized randomly"), whose 160-channel output is split with :func:`torch.split` into the
GRU's initial hidden state (128, ``tanh``) and the context features (32, ``relu``), as in RAFT.
"""

from __future__ import annotations

from typing import Literal

import torch
from torch import nn

NormKind = Literal["batch", "instance", "group", "none"]


def make_norm(kind: NormKind, channels: int) -> nn.Module:
    """Normalisation layer by name (``group`` uses 8 groups)."""
    if kind == "batch":
        return nn.BatchNorm2d(channels)
    if kind == "instance":
        return nn.InstanceNorm2d(channels)
    if kind == "group":
        return nn.GroupNorm(8, channels)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {kind!r}; expected batch, instance, group or none")


class ResidualBlock(nn.Module):
    """ResNet basic block (two 3x3 convs) with an optional strided 1x1 shortcut."""

    def __init__(self, in_ch: int, out_ch: int, stride: int = 1, norm: NormKind = "batch") -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_ch, out_ch, 3, stride=stride, padding=1, bias=norm == "none")
        self.norm1 = make_norm(norm, out_ch)
        self.conv2 = nn.Conv2d(out_ch, out_ch, 3, padding=1, bias=norm == "none")
        self.norm2 = make_norm(norm, out_ch)
        self.relu = nn.ReLU(inplace=True)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or in_ch != out_ch:
            self.shortcut = nn.Sequential(
                nn.Conv2d(in_ch, out_ch, 1, stride=stride, bias=norm == "none"),
                make_norm(norm, out_ch),
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, in_ch, H, W) -> (N, out_ch, H/stride, W/stride)``."""
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return self.relu(y + self.shortcut(x))


class ContextEncoder(nn.Module):
    """Stride-4 encoder of the normalised [GA inverse depth, scaffold] pair.

    Args:
        in_channels: input planes (2: aligned inverse depth and scaffold).
        hidden_dim: GRU hidden channels (paper 128).
        context_dim: context channels (paper 32; the research code used 64).
        width: channels of the first stage (the second uses ``2 * width``).
        norm: normalisation in the residual blocks.
    """

    def __init__(
        self,
        in_channels: int = 2,
        hidden_dim: int = 128,
        context_dim: int = 32,
        width: int = 48,
        norm: NormKind = "batch",
    ) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        self.context_dim = context_dim
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, width, 7, stride=2, padding=3, bias=norm == "none"),
            make_norm(norm, width),
            nn.ReLU(inplace=True),
        )
        self.layer1 = ResidualBlock(width, width, 1, norm)
        self.layer2 = nn.Sequential(
            ResidualBlock(width, 2 * width, 2, norm), ResidualBlock(2 * width, 2 * width, 1, norm)
        )
        self.out = nn.Conv2d(2 * width, hidden_dim + context_dim, 3, padding=1)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Encode the depth planes.

        Args:
            x: ``(B, in_channels, H, W)`` normalised inverse depth and scaffold.

        Returns:
            ``features (B, hidden+context, H/4, W/4)`` (before the split, used by the initial
            head), ``hidden (B, hidden_dim, H/4, W/4)`` in (-1, 1) and
            ``context (B, context_dim, H/4, W/4)`` >= 0.
        """
        features = self.out(self.layer2(self.layer1(self.stem(x))))
        hidden, context = torch.split(features, [self.hidden_dim, self.context_dim], dim=1)
        return features, torch.tanh(hidden), torch.relu(context)
