"""Any timm encoder with a DPT fusion decoder: a configurable relative-depth backbone.

The encoder is ``timm.create_model(name, features_only=True, out_indices=...)``; channels and
strides come from its ``feature_info`` (no hard-coded tables), and encoders that return
channels-last maps (``output_fmt == "NHWC"``, e.g. Swin or MambaOut) are permuted to NCHW.
Local pretrained weights go through timm's own loader with
``pretrained=True, pretrained_cfg_overlay=dict(file=...)``; nothing is downloaded.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import timm
import torch
from torch import nn

from vimd.models.backbones.base import DepthBackbone
from vimd.models.backbones.dpt import DPTDecoder
from vimd.models.backbones.preprocess import ImagePreprocessor, ResizeMethod
from vimd.models.weights import resolve_weights_path


def _output_is_nhwc(encoder: nn.Module) -> bool:
    """Whether timm reports channels-last feature maps for this encoder."""
    fmt = getattr(encoder, "output_fmt", None)
    return str(getattr(fmt, "value", fmt)).upper() == "NHWC"


class TimmDPTBackbone(DepthBackbone):
    """A timm encoder + DPT decoder giving relative inverse depth at the input resolution.

    Args:
        encoder: timm model name (e.g. ``resnet50``, ``convnext_tiny``, ``mambaout_femto``).
        out_indices: encoder levels to decode, finest first (default: the encoder's last 4).
        features: decoder width.
        pretrained: load ImageNet weights from ``weights_path`` (a local file: ``.pth``,
            ``.bin`` or ``.safetensors`` in timm's format). ``pretrained=True`` without an
            existing file is an error.
        weights_path: the local encoder weights file.
        train_backbone: fine-tune instead of freezing (a randomly initialised decoder is only
            useful with ``train_backbone=True``).
        input_hw: fixed network input ``(h, w)``; default the MiDaS rule below.
        resize_method, target_size, multiple_of: MiDaS resize (default keep aspect, short side
            384, multiple of 32: 640x480 -> 512x384).
        mean, std: input normalisation (MiDaS: 0.5 / 0.5).
        non_negative: final ReLU of the depth head.
        encoder_kwargs: extra ``timm.create_model`` keyword arguments (e.g. ``img_size`` for
            ViT-like encoders that need it).
    """

    def __init__(
        self,
        encoder: str = "resnet50",
        out_indices: Sequence[int] | None = None,
        features: int = 256,
        pretrained: bool = False,
        weights_path: str | None = None,
        train_backbone: bool = False,
        input_hw: Sequence[int] | None = None,
        resize_method: ResizeMethod = "lower_bound",
        target_size: int = 384,
        multiple_of: int = 32,
        mean: Sequence[float] = (0.5, 0.5, 0.5),
        std: Sequence[float] = (0.5, 0.5, 0.5),
        non_negative: bool = True,
        encoder_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__(train_backbone=train_backbone)
        if not timm.is_model(encoder):
            raise ValueError(f"timm_dpt encoder '{encoder}' is not a timm model name")
        kwargs: dict[str, Any] = dict(encoder_kwargs or {})
        if pretrained:
            what = f"timm encoder '{encoder}' weights (model/backbone=timm_dpt weights_path=...)"
            file = resolve_weights_path(weights_path, what)
            kwargs["pretrained_cfg_overlay"] = {"file": str(file)}
        elif weights_path is not None and not Path(weights_path).is_file():
            raise FileNotFoundError(f"timm_dpt weights_path '{weights_path}' does not exist")
        if out_indices is None:
            # Probe the level count once (cheap: no weights), then decode the last four.
            probe = timm.create_model(
                encoder, pretrained=False, features_only=True, **_without_file(kwargs)
            )
            n = len(probe.feature_info)
            out_indices = tuple(range(max(0, n - 4), n))
        self.encoder = timm.create_model(
            encoder,
            pretrained=pretrained,
            features_only=True,
            out_indices=tuple(int(i) for i in out_indices),
            **kwargs,
        )
        self.channels: list[int] = list(self.encoder.feature_info.channels())
        self.reductions: list[int] = list(self.encoder.feature_info.reduction())
        self.nhwc = _output_is_nhwc(self.encoder)
        if max(self.reductions) > multiple_of:
            raise ValueError(
                f"encoder '{encoder}' reaches stride {max(self.reductions)} > multiple_of="
                f"{multiple_of}; raise multiple_of or choose other out_indices"
            )
        self.preprocess = ImagePreprocessor(
            target=target_size,
            method=resize_method,
            keep_aspect=True,
            multiple_of=multiple_of,
            mean=mean,
            std=std,
            input_hw=input_hw,
        )
        self.scratch = DPTDecoder(self.channels, widths=features, non_negative=non_negative)
        self.freeze_if_needed()

    def forward_features(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Normalised ``(B, 3, h, w)`` -> NCHW maps ``(B, C_i, h/r_i, w/r_i)``, finest first."""
        feats = list(self.encoder(x))
        out = []
        for f, c in zip(feats, self.channels, strict=True):
            # Trust timm's output_fmt, but also catch an encoder that reports NCHW wrongly.
            if self.nhwc or (f.shape[1] != c and f.shape[-1] == c):
                f = f.permute(0, 3, 1, 2)
            if f.shape[1] != c:
                raise RuntimeError(f"encoder map has shape {tuple(f.shape)}, expected {c} channels")
            out.append(f.contiguous())
        return out

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` RGB in [0, 1] -> ``(B, 1, H, W)`` relative inverse depth.

        The decoder ends at stride ``r_1 / 4`` of the network input; one bicubic resize
        (align_corners=False) takes it to the original ``(H, W)``.
        """
        x = self.preprocess(image)
        out = self.scratch(self.forward_features(x))
        return self.preprocess.restore(out, (int(image.shape[-2]), int(image.shape[-1])))


def _without_file(kwargs: dict[str, Any]) -> dict[str, Any]:
    """``kwargs`` without the pretrained-file overlay (for weight-free probing builds)."""
    return {k: v for k, v in kwargs.items() if k != "pretrained_cfg_overlay"}
