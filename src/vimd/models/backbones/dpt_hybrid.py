"""MiDaS DPT-Hybrid on timm: ViT-B/16 on a ResNet-50 trunk, DPT reassemble + fusion decoder.

The module tree reproduces the official checkpoint's names exactly (docs/dpt_hybrid.md §1–4):
``pretrained.model.*`` is timm's ``vit_base_r50_s16_384``, ``pretrained.act_postprocess{1..4}``
the reassemble stages (only 3 and 4 have parameters), ``scratch.*`` the decoder, so
``dpt_hybrid-midas-501f0c75.pt`` loads strictly without renaming.

The four taps are computed explicitly in :meth:`DPTHybridBackbone.forward_features` (ResNet
stages 0 and 1, transformer blocks 8 and 11) — no forward hooks or module-global dicts, so two
models can live in one process.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import timm
import torch
import torch.nn.functional as F
from torch import nn

from vimd.models.backbones.base import DepthBackbone
from vimd.models.backbones.dpt import DPTDecoder
from vimd.models.backbones.preprocess import ImagePreprocessor, ResizeMethod
from vimd.models.weights import (
    extract_state_dict,
    load_state_dict_checked,
    load_weights_file,
    strip_common_prefix,
)

VIT_DIM = 768
PATCH = 16


class ProjectReadout(nn.Module):
    """Readout "project": concat each patch token with the class token, Linear 2C->C, GELU."""

    def __init__(self, dim: int = VIT_DIM, start_index: int = 1) -> None:
        super().__init__()
        self.start_index = start_index
        self.project = nn.Sequential(nn.Linear(2 * dim, dim), nn.GELU())

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """``(B, 1 + N, C)`` tokens incl. class token -> ``(B, N, C)`` patch features."""
        patches = tokens[:, self.start_index :]
        readout = tokens[:, :1].expand_as(patches)
        return self.project(torch.cat([patches, readout], dim=-1))


class Transpose(nn.Module):
    """``x.transpose(dim0, dim1)`` as a module (a parameter-free reassemble slot)."""

    def __init__(self, dim0: int, dim1: int) -> None:
        super().__init__()
        self.dim0, self.dim1 = dim0, dim1

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Swap two axes."""
        return x.transpose(self.dim0, self.dim1)


def _reassemble(stride2: bool) -> nn.Sequential:
    """Reassemble stage for a ViT tap: slots readout, transpose, (unflatten), 1x1 [, 3x3 s2].

    Slot 2 (MiDaS' fixed 24x24 unflatten) is a placeholder: we unflatten to the actual token
    grid in :meth:`DPTHybridBackbone.forward_features`, which makes any multiple-of-32 input work.
    """
    slots: list[nn.Module] = [
        ProjectReadout(VIT_DIM),
        Transpose(1, 2),
        nn.Identity(),
        nn.Conv2d(VIT_DIM, VIT_DIM, 1),
    ]
    if stride2:
        slots.append(nn.Conv2d(VIT_DIM, VIT_DIM, 3, stride=2, padding=1))
    return nn.Sequential(*slots)


def resize_pos_embed(pos_embed: torch.Tensor, grid_hw: tuple[int, int]) -> torch.Tensor:
    """``(1, 1 + G*G, C)`` -> ``(1, 1 + gh*gw, C)``: bilinear resize of the grid part.

    The class-token slot is kept; align_corners=False as MiDaS' ``forward_flex``.
    """
    cls_pos, grid = pos_embed[:, :1], pos_embed[:, 1:]
    g = int(round(grid.shape[1] ** 0.5))
    if g * g != grid.shape[1]:
        raise ValueError(f"position embedding grid of {grid.shape[1]} tokens is not square")
    if (g, g) == tuple(grid_hw):
        return pos_embed
    grid = grid.reshape(1, g, g, -1).permute(0, 3, 1, 2)
    grid = F.interpolate(grid, size=grid_hw, mode="bilinear", align_corners=False)
    grid = grid.permute(0, 2, 3, 1).reshape(1, grid_hw[0] * grid_hw[1], -1)
    return torch.cat([cls_pos, grid], dim=1)


class DPTHybridBackbone(DepthBackbone):
    """MiDaS DPT-Hybrid (``dpt_hybrid_384``), 123.1 M parameters, relative inverse depth.

    Args:
        weights_path: local ``dpt_hybrid-midas-501f0c75.pt``; loaded strictly. ``None`` keeps
            the random initialisation (tests, training from scratch).
        train_backbone: fine-tune instead of freezing.
        input_hw: fixed network input ``(h, w)`` (the paper's 224x384); default the MiDaS
            "minimal" rule (640x480 -> 512x384).
        resize_method, target_size, multiple_of: the MiDaS resize rule (preprocess.py).
        vit_hooks: transformer blocks tapped for levels 3 and 4 (MiDaS: 8 and 11).
        allow_pickle: permit a full unpickle of a trusted checkpoint file.
    """

    def __init__(
        self,
        weights_path: str | None = None,
        train_backbone: bool = False,
        input_hw: Sequence[int] | None = None,
        resize_method: ResizeMethod = "minimal",
        target_size: int = 384,
        multiple_of: int = 32,
        vit_hooks: Sequence[int] = (8, 11),
        features: int = 256,
        allow_pickle: bool = False,
    ) -> None:
        super().__init__(train_backbone=train_backbone)
        if multiple_of % 32:
            raise ValueError(f"multiple_of={multiple_of}: DPT-Hybrid needs a multiple of 32")
        if len(vit_hooks) != 2 or not all(0 <= h < 12 for h in vit_hooks):
            raise ValueError(f"vit_hooks {tuple(vit_hooks)} must be two block indices in 0..11")
        self.vit_hooks = (int(vit_hooks[0]), int(vit_hooks[1]))
        self.preprocess = ImagePreprocessor(
            target=target_size,
            method=resize_method,
            keep_aspect=True,
            multiple_of=multiple_of,
            mean=(0.5, 0.5, 0.5),
            std=(0.5, 0.5, 0.5),
            input_hw=input_hw,
        )
        self.pretrained = nn.Module()
        # pretrained=False: weights only ever come from the local checkpoint file.
        self.pretrained.model = timm.create_model("vit_base_r50_s16_384", pretrained=False)
        self.pretrained.act_postprocess1 = nn.Sequential(
            nn.Identity(), nn.Identity(), nn.Identity()
        )
        self.pretrained.act_postprocess2 = nn.Sequential(
            nn.Identity(), nn.Identity(), nn.Identity()
        )
        self.pretrained.act_postprocess3 = _reassemble(stride2=False)
        self.pretrained.act_postprocess4 = _reassemble(stride2=True)
        self.scratch = DPTDecoder(
            in_channels=(256, 512, VIT_DIM, VIT_DIM), widths=features, non_negative=True
        )
        if weights_path is not None:
            self.load_weights(weights_path, allow_pickle=allow_pickle)
        self.freeze_if_needed()

    def load_weights(self, path: str | Path, allow_pickle: bool = False) -> None:
        """Load the official checkpoint strictly.

        Tolerated: a ``module.``/``model.`` prefix on every key (wrappers), a VI-Depth
        ``{"optimizer", "model"}`` wrapper, and absent ``pretrained.model.head.*`` (the unused
        ImageNet classifier, dropped by some converters). Anything else is reported.
        """
        what = (
            "DPT-Hybrid checkpoint dpt_hybrid-midas-501f0c75.pt (set model.backbone.weights_path "
            "or $VIMD_WEIGHTS_DIR)"
        )
        obj = load_weights_file(path, what=what, allow_pickle=allow_pickle)
        sd = extract_state_dict(obj, source=str(path), lightning_prefix=None)
        sd = strip_common_prefix(sd, ("module.", "model."))
        load_state_dict_checked(
            self, sd, source=str(path), optional_prefixes=("pretrained.model.head.",)
        )

    def forward_features(self, x: torch.Tensor) -> list[torch.Tensor]:
        """Normalised input ``(B, 3, h, w)`` -> the four reassembled maps, finest first.

        ``(B, 256, h/4, w/4)``, ``(B, 512, h/8, w/8)``, ``(B, 768, h/16, w/16)``,
        ``(B, 768, h/32, w/32)``.
        """
        h, w = int(x.shape[-2]), int(x.shape[-1])
        if h % 32 or w % 32:
            raise ValueError(f"DPT-Hybrid input {h}x{w} must have sides divisible by 32")
        vit = self.pretrained.model
        trunk = vit.patch_embed.backbone
        y = trunk.stem(x)
        layer1 = trunk.stages[0](y)
        layer2 = trunk.stages[1](layer1)
        y = trunk.norm(trunk.stages[2](layer2))
        tokens = vit.patch_embed.proj(y).flatten(2).transpose(1, 2)  # (B, N, 768)
        gh, gw = h // PATCH, w // PATCH
        cls = vit.cls_token.expand(tokens.shape[0], -1, -1)
        tokens = torch.cat([cls, tokens], dim=1) + resize_pos_embed(vit.pos_embed, (gh, gw))
        tokens = vit.norm_pre(vit.patch_drop(vit.pos_drop(tokens)))
        taps: dict[int, torch.Tensor] = {}
        for i, block in enumerate(vit.blocks[: max(self.vit_hooks) + 1]):
            tokens = block(tokens)
            if i in self.vit_hooks:
                taps[i] = tokens
        maps = []
        for tap, post in zip(
            (taps[self.vit_hooks[0]], taps[self.vit_hooks[1]]),
            (self.pretrained.act_postprocess3, self.pretrained.act_postprocess4),
            strict=True,
        ):
            z = post[1](post[0](tap))  # (B, 768, N)
            z = z.unflatten(2, (gh, gw))
            maps.append(post[3:](z))
        return [layer1, layer2, maps[0], maps[1]]

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """``(B, 3, H, W)`` RGB in [0, 1] -> ``(B, 1, H, W)`` relative inverse depth.

        The network runs at :meth:`ImagePreprocessor.network_size`; its non-negative output is
        resized bicubically back to ``(H, W)`` (bicubic can undershoot 0 slightly at edges, as
        in MiDaS; the global alignment absorbs any affine offset).
        """
        x = self.preprocess(image)
        out = self.scratch(self.forward_features(x))
        return self.preprocess.restore(out, (int(image.shape[-2]), int(image.shape[-1])))
