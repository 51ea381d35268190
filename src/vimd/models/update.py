"""Recurrent update of the VIMD refiner: projection of [Z, cost], separable ConvGRU, output heads.

One role per class, as in RAFT:

* :class:`Projection` - separate conv streams for the cost and the current inverse depth, merged
  into ``proj_dim`` (paper: 32) channels; the (normalised) inverse depth itself is appended as
  the last channel so the GRU always sees the current hypothesis unfiltered.
* :class:`SepConvGRU` - a horizontal (1x5) then a vertical (5x1) ConvGRU step. The update and
  reset gates of each pass come from ONE fused convolution (``2 * hidden`` output channels) -
  the same maths as two convs, one kernel launch and one read of ``[h, x]`` fewer.
* :class:`UpsampleHead` - the research code's head: conv at stride 4, x2, conv, x2, conv to the
  working resolution, 1x1 to the outputs.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class Projection(nn.Module):
    """``p = Proj(Z, c)``: cost and inverse-depth streams merged into ``out_dim`` channels.

    Args:
        cost_dim: channels of the cost (1 for the cosine cost, feature width for ``sqdiff``).
        out_dim: output channels (paper 32), the last of which is the inverse depth itself.
        stream_dim: width of each stream.
        cost_norm: batch-normalise the cost channels before the cost stream.
    """

    def __init__(
        self, cost_dim: int = 1, out_dim: int = 32, stream_dim: int = 32, cost_norm: bool = False
    ) -> None:
        super().__init__()
        if out_dim < 2:
            raise ValueError(f"Projection: out_dim={out_dim} must be >= 2")
        # cost_norm: each cost channel standardised over the batch first, so differences between
        # hypotheses (~0.02) reach the first convolution at the scale of the cost's level (~0.3).
        self.cost_stream = nn.Sequential(
            *([nn.BatchNorm2d(cost_dim)] if cost_norm else []),
            nn.Conv2d(cost_dim, stream_dim, 1),
            nn.ReLU(inplace=True),
            nn.Conv2d(stream_dim, stream_dim, 3, padding=1),
            nn.ReLU(inplace=True),
        )
        self.depth_stream = nn.Sequential(
            nn.Conv2d(1, stream_dim, 7, padding=3),
            nn.ReLU(inplace=True),
            nn.Conv2d(stream_dim, stream_dim // 2, 3, padding=1),
            nn.ReLU(inplace=True),
        )
        self.merge = nn.Sequential(
            nn.Conv2d(stream_dim + stream_dim // 2, out_dim - 1, 3, padding=1),
            nn.ReLU(inplace=True),
        )

    def forward(self, inv_depth: torch.Tensor, cost: torch.Tensor) -> torch.Tensor:
        """``inv_depth (B,1,h,w)`` normalised, ``cost (B,cost_dim,h,w)`` -> ``(B,out_dim,h,w)``."""
        merged = self.merge(torch.cat([self.cost_stream(cost), self.depth_stream(inv_depth)], 1))
        return torch.cat([merged, same_layout(inv_depth, merged)], dim=1)


def same_layout(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``x`` with ``like``'s memory format (channels-last or not).

    A one-channel plane's default strides read as NCHW even when the model runs channels-last,
    and ``torch.cat`` of mixed layouts writes NCHW: the GRU's convolutions would then copy
    every ``[h, x]`` back to channels-last (12 copies of 96 channels per forward).
    ``contiguous(memory_format=...)`` keeps a one-channel plane's strides as they are, so the
    plane is copied into a channels-last buffer. Traced or compiled graphs (ONNX export,
    ``torch.compile``) choose their own layouts: ``x`` as it is.
    """
    if torch.jit.is_tracing() or torch.compiler.is_compiling():
        return x
    if like.is_contiguous() or not like.is_contiguous(memory_format=torch.channels_last):
        return x
    return torch.empty_like(x, memory_format=torch.channels_last).copy_(x)


class SepConvGRU(nn.Module):
    """Separable ConvGRU: a 1xk pass then a kx1 pass, each with fused z/r gate convolutions.

    Args:
        hidden_dim: hidden channels (paper 128).
        input_dim: input channels (projection + context).
        kernel: long side of the separable kernels (paper 5).
    """

    def __init__(self, hidden_dim: int = 128, input_dim: int = 64, kernel: int = 5) -> None:
        super().__init__()
        self.hidden_dim = hidden_dim
        pad = kernel // 2
        cat = hidden_dim + input_dim
        self.zr_h = nn.Conv2d(cat, 2 * hidden_dim, (1, kernel), padding=(0, pad))
        self.q_h = nn.Conv2d(cat, hidden_dim, (1, kernel), padding=(0, pad))
        self.zr_v = nn.Conv2d(cat, 2 * hidden_dim, (kernel, 1), padding=(pad, 0))
        self.q_v = nn.Conv2d(cat, hidden_dim, (kernel, 1), padding=(pad, 0))

    @staticmethod
    def _step(
        h: torch.Tensor, x: torch.Tensor, zr_conv: nn.Conv2d, q_conv: nn.Conv2d
    ) -> torch.Tensor:
        hx = torch.cat([h, x], dim=1)
        z, r = torch.sigmoid(zr_conv(hx)).chunk(2, dim=1)
        q = torch.tanh(q_conv(torch.cat([r * h, x], dim=1)))
        return (1 - z) * h + z * q

    def forward(self, h: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        """``h (B, hidden, h, w)``, ``x (B, input, h, w)`` -> new ``h (B, hidden, h, w)``."""
        h = self._step(h, x, self.zr_h, self.q_h)
        return self._step(h, x, self.zr_v, self.q_v)


class UpsampleHead(nn.Module):
    """Stride-4 map -> ``out_channels`` planes at the working resolution.

    conv3x3 (in -> in/2), ReLU, bilinear to stride 2, conv3x3 (-> mid), ReLU, bilinear to the
    working size, conv3x3 (mid -> mid), ReLU, 1x1 (-> out_channels). Upsampling goes to explicit
    sizes so odd working sizes work.
    """

    def __init__(self, in_dim: int, out_channels: int, mid_dim: int = 32) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(in_dim, in_dim // 2, 3, padding=1)
        self.conv2 = nn.Conv2d(in_dim // 2, mid_dim, 3, padding=1)
        self.conv3 = nn.Conv2d(mid_dim, mid_dim, 3, padding=1)
        self.out = nn.Conv2d(mid_dim, out_channels, 1)

    def forward(self, x: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
        """``x (B, in_dim, h, w)`` -> ``(B, out_channels, *size)``."""
        half = ((size[0] + 1) // 2, (size[1] + 1) // 2)
        y = F.relu(self.conv1(x), inplace=True)
        y = F.interpolate(y, size=half, mode="bilinear", align_corners=False)
        y = F.relu(self.conv2(y), inplace=True)
        y = F.interpolate(y, size=size, mode="bilinear", align_corners=False)
        y = F.relu(self.conv3(y), inplace=True)
        return self.out(y)


class UpdateBlock(nn.Module):
    """One refinement iteration's learned part: projection, GRU, heads.

    Args:
        cost_dim: cost channels.
        hidden_dim: GRU hidden channels.
        context_dim: context channels.
        proj_dim: projection output channels.
        uncertainty: predict a log-variance plane besides the scale correction.
        head_dim: ``mid_dim`` of the upsampling head.
        cost_norm: batch-normalise the cost channels (:class:`Projection`).
    """

    def __init__(
        self,
        cost_dim: int = 1,
        hidden_dim: int = 128,
        context_dim: int = 32,
        proj_dim: int = 32,
        uncertainty: bool = True,
        head_dim: int = 32,
        cost_norm: bool = False,
    ) -> None:
        super().__init__()
        self.projection = Projection(cost_dim, proj_dim, cost_norm=cost_norm)
        self.gru = SepConvGRU(hidden_dim, proj_dim + context_dim)
        # phi and psi share the head's trunk and differ in the final 1x1 channel: a second full
        # trunk at the working resolution would cost ~4 GFLOP per iteration for one plane.
        self.uncertainty = uncertainty
        self.head = UpsampleHead(hidden_dim, 2 if uncertainty else 1, head_dim)

    def forward(
        self,
        hidden: torch.Tensor,
        context: torch.Tensor,
        inv_depth: torch.Tensor,
        cost: torch.Tensor,
        size: tuple[int, int],
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Run one update.

        Args:
            hidden: ``(B, hidden_dim, h, w)``.
            context: ``(B, context_dim, h, w)``.
            inv_depth: ``(B, 1, h, w)`` normalised current inverse depth at feature resolution.
            cost: ``(B, cost_dim, h, w)``.
            size: working resolution ``(H, W)`` of the outputs.

        Returns:
            new ``hidden``, ``delta_scale (B, 1, H, W)`` = 1 + 0.5 tanh(phi(h)) in (0.5, 1.5),
            ``log_var (B, 1, H, W)`` = psi(h) (``None`` without the uncertainty head).
        """
        proj = self.projection(inv_depth, cost)
        hidden = self.gru(hidden, torch.cat([proj, context], dim=1))
        out = self.head(hidden, size)
        delta = 1.0 + 0.5 * torch.tanh(out[:, :1])
        log_var = out[:, 1:2] if self.uncertainty else None
        return hidden, delta, log_var
