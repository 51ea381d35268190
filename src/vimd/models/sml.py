"""VI-Depth's ScaleMapLearner (SML), state-dict compatible with its official checkpoints.

:class:`ScaleMapLearnerNet` is the network (``MidasNet_small_videpth`` with the pipeline's
defaults, docs/sml.md §1–4): ``first`` (2 -> 3 channels), a ``tf_efficientnet_lite3`` encoder from
timm sliced into ``pretrained.layer1..4`` (TF "SAME" padding, BN eps 1e-3), and a DPT-style
decoder with widths 64/128/256/512. Its state dict has exactly the 489 keys of
``sml_state_dict.txt``; ``pretrained.layer1`` keeps a parameter-free slot 2 where geffnet had
its separate activation (timm fuses ReLU6 into ``bn1``), so no key renaming is needed.

:class:`SMLModel` wraps it in the common model interface of :mod:`vimd.models.prediction`: resize to
the 288x384 working size, normalise GA and scaffold with the constants of the depth predictor
and density (docs/sml.md §7), ``scales = ReLU(1 + r)``, ``pred = GA * scales``, clamp, upsample.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import timm
import torch
import torch.nn.functional as F
from torch import nn

from vimd.models.backbones.dpt import DPTDecoder, Interpolate
from vimd.models.backbones.preprocess import compute_resize, resize_bicubic
from vimd.models.prediction import DepthPrediction
from vimd.models.weights import (
    extract_state_dict,
    load_state_dict_checked,
    load_weights_file,
    strip_common_prefix,
)

ENCODER_NAME = "tf_efficientnet_lite3"

# VI-Depth normalization.py, VOID_INTERMEDIATE (docs/sml.md §7): depth predictor -> density ->
# (mean GA inverse depth, std GA inverse depth, mean scaffold, std scaffold).
SML_NORMALIZATION: dict[str, dict[int, tuple[float, float, float, float]]] = {
    "dpt_beit_large_512": {
        150: (0.730, 0.226, 0.380, 0.102),
        500: (0.736, 0.232, 0.366, 0.099),
        1500: (0.730, 0.232, 0.355, 0.096),
    },
    "dpt_swin2_large_384": {
        150: (0.730, 0.219, 0.402, 0.107),
        500: (0.736, 0.224, 0.389, 0.106),
        1500: (0.730, 0.226, 0.377, 0.103),
    },
    "dpt_large": {
        150: (0.729, 0.213, 0.403, 0.116),
        500: (0.735, 0.219, 0.390, 0.116),
        1500: (0.730, 0.221, 0.380, 0.116),
    },
    "dpt_hybrid": {
        150: (0.729, 0.210, 0.404, 0.117),
        500: (0.735, 0.215, 0.392, 0.118),
        1500: (0.730, 0.218, 0.381, 0.117),
    },
    "dpt_swin2_tiny_256": {
        150: (0.735, 0.207, 0.419, 0.122),
        500: (0.741, 0.212, 0.406, 0.124),
        1500: (0.733, 0.213, 0.396, 0.125),
    },
    "dpt_levit_224": {
        150: (0.734, 0.198, 0.421, 0.129),
        500: (0.740, 0.202, 0.410, 0.134),
        1500: (0.734, 0.204, 0.400, 0.137),
    },
    "midas_small": {
        150: (0.723, 0.190, 0.402, 0.132),
        500: (0.731, 0.196, 0.393, 0.136),
        1500: (0.728, 0.199, 0.385, 0.140),
    },
}


def sml_normalization(depth_predictor: str, density: int) -> tuple[float, float, float, float]:
    """``(mean_d, std_d, mean_s, std_s)`` for a depth predictor and VOID density (150/500/1500)."""
    if depth_predictor not in SML_NORMALIZATION:
        raise KeyError(
            f"SML depth_predictor '{depth_predictor}' has no normalisation constants; known: "
            f"{sorted(SML_NORMALIZATION)} (or pass norm_stats=[mean_d, std_d, mean_s, std_s])"
        )
    table = SML_NORMALIZATION[depth_predictor]
    if int(density) not in table:
        raise KeyError(
            f"SML density {density} has no constants for '{depth_predictor}'; known: "
            f"{sorted(table)} (VI-Depth only defines VOID 150/500/1500)"
        )
    return table[int(density)]


def _is_tracing() -> bool:
    """True under TorchScript tracing, torch.compile or torch.export (no data-dependent raise)."""
    return torch.jit.is_tracing() or torch.compiler.is_compiling()


def check_finite(name: str, t: torch.Tensor) -> None:
    """Raise ``FloatingPointError`` if ``t`` holds NaN/inf (skipped while tracing/compiling)."""
    if not _is_tracing() and not bool(torch.isfinite(t).all()):
        raise FloatingPointError(f"{name} holds NaN or inf values")


class _OutputHead(nn.Module):
    """Wrapper whose only child is also named ``output_conv`` (the doubled checkpoint name)."""

    def __init__(self, features: int = 64, non_negative: bool = False) -> None:
        super().__init__()
        self.output_conv = nn.Sequential(
            nn.Conv2d(features, features // 2, 3, padding=1),
            # Unlike the DPT head, VI-Depth leaves align_corners at its default (False) here.
            Interpolate(2.0, "bilinear", align_corners=False),
            nn.Conv2d(features // 2, 32, 3, padding=1),
            nn.ReLU(inplace=False),
            nn.Conv2d(32, 1, 1),
            nn.ReLU(inplace=False) if non_negative else nn.Identity(),
            nn.Identity(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, 64, h, w) -> (B, 1, 2h, 2w)``."""
        return self.output_conv(x)


class ScaleMapLearnerNet(nn.Module):
    """The SML network: ``(B, 2, h, w)`` [normalised GA, normalised scaffold] -> raw ``r``.

    Args:
        features: decoder base width (64; widths 64/128/256/512 with VI-Depth's expand=True).
        in_channels: input planes (2).
        pretrained_encoder: a local timm ``tf_efficientnet_lite3`` ImageNet weights file for
            training from scratch; ``None`` leaves the encoder randomly initialised (weights
            then come from an SML checkpoint).
        non_negative: final ReLU on ``r`` (VI-Depth: False).
    """

    def __init__(
        self,
        features: int = 64,
        in_channels: int = 2,
        pretrained_encoder: str | None = None,
        non_negative: bool = False,
    ) -> None:
        super().__init__()
        self.first = nn.Sequential(
            nn.Conv2d(in_channels, 3, 3, padding=1, bias=True),
            nn.BatchNorm2d(3),
            nn.ReLU(inplace=False),
        )
        # VI-Depth's init of the input block when training from scratch (docs/sml.md §3).
        conv = self.first[0]
        n = conv.kernel_size[0] * conv.kernel_size[1] * conv.out_channels
        nn.init.normal_(conv.weight, 0.0, math.sqrt(2.0 / n))
        nn.init.zeros_(conv.bias)

        if pretrained_encoder is not None:
            if not Path(pretrained_encoder).is_file():
                raise FileNotFoundError(
                    f"SML pretrained_encoder '{pretrained_encoder}' does not exist (a local timm "
                    f"{ENCODER_NAME} weights file; vimd never downloads weights)"
                )
            enc = timm.create_model(
                ENCODER_NAME,
                pretrained=True,
                pretrained_cfg_overlay={"file": str(pretrained_encoder)},
            )
        else:
            enc = timm.create_model(ENCODER_NAME, pretrained=False)
        blocks = enc.blocks
        self.pretrained = nn.Module()
        # Slot 2 = geffnet's separate act1; timm's bn1 already applies ReLU6 (docs/sml.md §2.4).
        self.pretrained.layer1 = nn.Sequential(
            enc.conv_stem, enc.bn1, nn.Identity(), blocks[0], blocks[1]
        )
        self.pretrained.layer2 = nn.Sequential(blocks[2])
        self.pretrained.layer3 = nn.Sequential(blocks[3], blocks[4])
        self.pretrained.layer4 = nn.Sequential(blocks[5], blocks[6])

        self.scratch = DPTDecoder(
            in_channels=(32, 48, 136, 384),
            widths=(features, 2 * features, 4 * features, 8 * features),
            head=_OutputHead(features, non_negative),
            align_corners=True,
            fixed_scale=True,
            coarse_first=True,
        )
        # The shared activation of the reference (parameter-free, so no keys).
        self.scratch.activation = nn.ReLU(inplace=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, 2, h, w)`` with ``h, w`` multiples of 32 -> raw output ``r`` ``(B, 1, h, w)``."""
        if x.shape[-2] % 32 or x.shape[-1] % 32:
            raise ValueError(f"SML input {tuple(x.shape[-2:])} must have sides divisible by 32")
        y = self.first(x)
        l1 = self.pretrained.layer1(y)
        l2 = self.pretrained.layer2(l1)
        l3 = self.pretrained.layer3(l2)
        l4 = self.pretrained.layer4(l3)
        return self.scratch([l1, l2, l3, l4])


def load_sml_checkpoint(
    net: ScaleMapLearnerNet, path: str | Path, allow_pickle: bool = False
) -> None:
    """Load an SML checkpoint strictly into ``net``.

    Accepts VI-Depth's three layouts (docs/sml.md §9): (a) ``{"optimizer", "model"}``, (b) a
    Lightning checkpoint whose ``state_dict`` keys start with ``model.`` (the prefix is removed,
    other keys dropped), (c) a plain state dict; then a leading ``module.`` or ``net.`` on every
    key is removed (DataParallel; vimd's own :class:`SMLModel` inside a DepthModule). Missing
    ``num_batches_tracked`` counters are tolerated. A layer1 saved without the activation slot
    (``layer1.2`` = stage 0) is renumbered to the 5-slot layout.
    """
    what = "SML checkpoint (model.net.checkpoint)"
    obj = load_weights_file(path, what=what, allow_pickle=allow_pickle)
    sd = extract_state_dict(obj, source=str(path), lightning_prefix="model.")
    sd = strip_common_prefix(sd, ("module.", "net."))
    if "pretrained.layer1.2.0.conv_dw.weight" in sd and not any(
        k.startswith("pretrained.layer1.4.") for k in sd
    ):
        # 4-slot layer1 [stem, bn1, stage0, stage1] -> ours [stem, bn1, act, stage0, stage1].
        sd = {
            k.replace("pretrained.layer1.3.", "pretrained.layer1.4.", 1).replace(
                "pretrained.layer1.2.", "pretrained.layer1.3.", 1
            ): v
            for k, v in sd.items()
        }
    load_state_dict_checked(net, sd, source=str(path), optional_suffixes=(".num_batches_tracked",))


class SMLModel(nn.Module):
    """ScaleMapLearner in the common model interface (``vimd.models.prediction``).

    Args:
        depth_predictor: which depth network made the prior (selects the constants, §7).
        density: sparse points per frame of the training data (150 / 500 / 1500).
        min_pred, max_pred: depth range in metres; inverse depth is clamped to
            ``[1/max_pred, 1/min_pred]``.
        working_hw: SML input ``(h, w)`` (288x384, VI-Depth's size for 640x480); ``None``
            computes it per batch by VI-Depth's rule (upper_bound 384, multiple of 32).
        checkpoint: a local official (or vimd) SML checkpoint, loaded strictly.
        pretrained_encoder: local ImageNet weights for the encoder (training from scratch;
            ignored when ``checkpoint`` is given).
        norm_stats: ``(mean_d, std_d, mean_s, std_s)`` overriding the table (other priors).
        allow_pickle: permit a full unpickle of a trusted checkpoint.
    """

    method_name = "sml"

    def __init__(
        self,
        depth_predictor: str = "dpt_hybrid",
        density: int = 150,
        min_pred: float = 0.1,
        max_pred: float = 8.0,
        working_hw: Sequence[int] | None = (288, 384),
        checkpoint: str | None = None,
        pretrained_encoder: str | None = None,
        norm_stats: Sequence[float] | None = None,
        allow_pickle: bool = False,
    ) -> None:
        super().__init__()
        if not 0 < min_pred < max_pred:
            raise ValueError(f"need 0 < min_pred < max_pred, got {min_pred}, {max_pred}")
        if working_hw is not None and (
            len(working_hw) != 2 or any(int(s) % 32 or int(s) <= 0 for s in working_hw)
        ):
            raise ValueError(f"working_hw {tuple(working_hw)} must be two multiples of 32")
        if norm_stats is not None:
            if len(norm_stats) != 4 or norm_stats[1] <= 0 or norm_stats[3] <= 0:
                raise ValueError(f"norm_stats {tuple(norm_stats)} must be 4 values, stds > 0")
            stats = tuple(float(v) for v in norm_stats)
        else:
            stats = sml_normalization(depth_predictor, density)
        self.depth_predictor = depth_predictor
        self.density = int(density)
        self.mean_d, self.std_d, self.mean_s, self.std_s = stats
        self.min_pred, self.max_pred = float(min_pred), float(max_pred)
        self.working_hw = None if working_hw is None else (int(working_hw[0]), int(working_hw[1]))
        self.net = ScaleMapLearnerNet(
            pretrained_encoder=None if checkpoint is not None else pretrained_encoder
        )
        if checkpoint is not None:
            load_sml_checkpoint(self.net, checkpoint, allow_pickle=allow_pickle)

    def working_size(self, height: int, width: int) -> tuple[int, int]:
        """The SML input size for native ``(height, width)`` (480x640 -> 288x384)."""
        if self.working_hw is not None:
            return self.working_hw
        return compute_resize(height, width, 384, "upper_bound", True, 32)

    def _clamp(self, inv: torch.Tensor) -> torch.Tensor:
        return inv.clamp(1.0 / self.max_pred, 1.0 / self.min_pred)

    def forward(
        self,
        image: torch.Tensor,
        ga_inv: torch.Tensor,
        scaffold: torch.Tensor,
        K: torch.Tensor,
        ref_images: torch.Tensor,
        T_ref_tgt: torch.Tensor,
        iters: int | None = None,
        *,
        scaffold_raw: torch.Tensor | None = None,
        knots: torch.Tensor | None = None,
    ) -> DepthPrediction:
        """Dense metric inverse depth from GA inverse depth and the scaffold.

        Shapes: ``ga_inv``, ``scaffold`` ``(B, 1, H, W)``; ``image``, ``K``, ``ref_images``,
        ``T_ref_tgt`` are accepted for the common signature and unused (SML sees neither
        images nor poses); ``iters`` is ignored (no iterations). Returns ``inv_depth=[(B, 1, H,
        W)]``, ``inv_depth_lowres=[(B, 1, h, w)]`` at the working size, ``log_var=None``.
        """
        if ga_inv.ndim != 4 or ga_inv.shape[1] != 1 or scaffold.shape != ga_inv.shape:
            raise ValueError(
                f"SML needs ga_inv and scaffold of equal shape (B, 1, H, W), got "
                f"{tuple(ga_inv.shape)} and {tuple(scaffold.shape)}"
            )
        check_finite("SML input ga_inv", ga_inv)
        check_finite("SML input scaffold", scaffold)
        native = (int(ga_inv.shape[-2]), int(ga_inv.shape[-1]))
        work = self.working_size(*native)
        ga_lr = resize_bicubic(ga_inv.float(), work)
        sc_lr = resize_bicubic(scaffold.float(), work)
        x = torch.cat(
            [(ga_lr - self.mean_d) / self.std_d, (sc_lr - self.mean_s) / self.std_s], dim=1
        )
        r = self.net(x)
        scales = F.relu(1.0 + r)
        lowres = self._clamp(ga_lr * scales)
        # VI-Depth does not re-clamp after upsampling; we do, so bicubic overshoot never leaves
        # the valid range (and 1/inv stays finite).
        final = self._clamp(resize_bicubic(lowres, native))
        check_finite("SML output", final)
        return DepthPrediction(inv_depth=[final], inv_depth_lowres=[lowres], log_var=None)
