"""Stride-4 feature encoder of the VIMD refiner: timm ResNet-18 trunk + small top-down decoder.

The paper extracts ``F in R^{B x 64 x H/4 x W/4}`` with "a lightweight ResNet-18 backbone with
stride 4". As in the public research code the trunk runs to ``layer3`` (stride 16) and a
top-down decoder fuses ``layer2`` (/8) and ``layer1`` (/4), so the stride-4 features see a
stride-16 receptive field. ``layer4`` and ``fc`` are never built.
"""

from __future__ import annotations

from pathlib import Path

import timm
import torch
import torch.nn.functional as F
from torch import nn

# ImageNet statistics the torchvision/timm ResNet-18 weights were trained with.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def conv_relu(in_ch: int, out_ch: int, kernel: int = 3) -> nn.Sequential:
    """``Conv(kernel, same padding) -> ReLU``."""
    return nn.Sequential(
        nn.Conv2d(in_ch, out_ch, kernel, padding=kernel // 2), nn.ReLU(inplace=True)
    )


class FeatureEncoder(nn.Module):
    """ResNet-18 (timm, ``features_only``) to stride 4 with a top-down decoder.

    Args:
        out_dim: channels of the output features (paper: 64).
        model_name: timm model name of the trunk (a ResNet-style model with stride-4/8/16 stages).
        pretrained_path: local ImageNet weights file (``.pth``/``.safetensors``) for the trunk;
            ``None`` starts from random weights. A path that does not exist is an error (no
            download ever happens).
        decoder_dim: width of the decoder at strides 8 and 4.
        normalize_input: subtract the ImageNet mean / divide by its std (what pretrained weights
            expect; the research code fed unnormalised RGB, set ``False`` for that).
    """

    def __init__(
        self,
        out_dim: int = 64,
        model_name: str = "resnet18",
        pretrained_path: str | None = None,
        decoder_dim: int = 96,
        normalize_input: bool = True,
    ) -> None:
        super().__init__()
        kwargs: dict = {"features_only": True, "out_indices": (1, 2, 3)}
        if pretrained_path:
            path = Path(pretrained_path).expanduser()
            if not path.is_file():
                raise FileNotFoundError(
                    f"FeatureEncoder: pretrained_path={pretrained_path!r} does not exist; give a "
                    "local ImageNet weights file for the timm model or set it to null"
                )
            # timm loads the file itself (torch.load with weights_only=True) and drops the
            # classifier / pruned stages; nothing is downloaded.
            kwargs.update(pretrained=True, pretrained_cfg_overlay={"file": str(path)})
        self.trunk = timm.create_model(model_name, **kwargs)
        channels = self.trunk.feature_info.channels()
        reductions = self.trunk.feature_info.reduction()
        if list(reductions) != [4, 8, 16]:
            raise ValueError(
                f"FeatureEncoder: model_name={model_name!r} has stage strides {reductions}, "
                "expected [4, 8, 16] for out_indices (1, 2, 3)"
            )
        c4, c8, c16 = channels
        self.normalize_input = normalize_input
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        # Top-down path: /16 -> /8 (add lateral of layer2) -> /4 (concat layer1) -> out conv.
        self.reduce16 = nn.Conv2d(c16, decoder_dim, 1)
        self.lateral8 = nn.Conv2d(c8, decoder_dim, 1)
        self.fuse8 = conv_relu(decoder_dim, decoder_dim)
        # At stride 4 a 1x1 conv merges [decoder, layer1] before the 3x3 output conv: a 3x3
        # there would cost ~2 GFLOP per 288x384 image for little receptive field.
        self.fuse4 = conv_relu(decoder_dim + c4, out_dim, kernel=1)
        self.out = nn.Conv2d(out_dim, out_dim, 3, padding=1)
        self.out_dim = out_dim

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Encode images.

        Args:
            images: ``(N, 3, H, W)`` RGB in [0, 1].

        Returns:
            ``(N, out_dim, ceil(H/4), ceil(W/4))`` features.
        """
        x = (images - self.mean) / self.std if self.normalize_input else images
        f4, f8, f16 = self.trunk(x)
        y = self.reduce16(f16)
        y = F.interpolate(y, size=f8.shape[-2:], mode="bilinear", align_corners=False)
        y = self.fuse8(y + self.lateral8(f8))
        y = F.interpolate(y, size=f4.shape[-2:], mode="bilinear", align_corners=False)
        y = self.fuse4(torch.cat([y, f4], dim=1))
        return self.out(y)
