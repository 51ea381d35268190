"""The VIMD refiner (paper Sec. "Iterative Refinement"); its streaming mode over sequences is
:class:`vimd.workflow.streaming.StreamingRefiner`.

Pipeline of :meth:`VIMDRefiner.forward` (shapes for a 480x640 batch, working size 288x384)::

    image, refs (B,1+R,3,480,640) --resize--> (B(1+R),3,288,384) --encode_frames--> codes
    [GA, scaffold] (B,2,480,640) --resize, encode--> ContextEncoder -> h0 (hidden), ctx
    init head -> Z0 = clamp(base * initial_scale(x)), log_var_init
    cost_fn = MultiViewCost(codes, K, T, Z0)
    for k < K:  h, ds, log_var = UpdateBlock(h, ctx, Z_k, cost_fn(Z_k));  Z_{k+1} = clamp(Z_k ds)
    every Z_k: to 480x640, clamp again (bicubic overshoots)

The final 1x1 convs of the heads start at zero, so an untrained refiner returns its base
exactly (ds = 1): training starts from the baseline it must beat.

The options are a few typed parts (:mod:`vimd.models.refiner_config`): the widths of the
networks, the input encodings, the initialisation, the cost (:mod:`vimd.models.cost`) and the
runtime layout. Options that were measured and rejected are listed in docs/decisions.md.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from vimd.models.context import ContextEncoder
from vimd.models.cost import (
    FrameCodes,
    MultiViewCost,
    check_working_size,
    cost_channels,
    frame_patches,
    pool_to_cells,
)
from vimd.models.cost_volume import FEATURE_STRIDE
from vimd.models.encodings import (
    RATIO_RANGE,
    context_channels,
    depth_reference,
    encode_depth,
    encode_knots,
    encode_scaffold,
    initial_scale,
)
from vimd.models.features import FeatureEncoder
from vimd.models.prediction import DepthPrediction
from vimd.models.refiner_config import (
    CostConfig,
    InitConfig,
    InputsConfig,
    LayoutConfig,
    RefinerConfigError,
    WidthsConfig,
    as_config,
)
from vimd.models.update import UpdateBlock, UpsampleHead
from vimd.ops.geometry import scale_intrinsics
from vimd.ops.resize import resize

__all__ = ["VIMDRefiner", "fold_batchnorm", "resize"]


def fold_batchnorm(module: nn.Module) -> None:
    """Fold eval-mode ``BatchNorm2d`` layers into the ``Conv2d`` feeding them, in place.

    Handles the two patterns of our encoders: ``Sequential(conv, bn, ...)`` and the attribute
    pairs ``conv1/bn1``, ``conv2/bn2`` (timm BasicBlock) and ``conv1/norm1``, ``conv2/norm2``
    (our ResidualBlock); the folded BatchNorm becomes ``Identity``.
    """
    for child in module.children():
        fold_batchnorm(child)
    if isinstance(module, nn.Sequential):
        names = list(module._modules)
        for a, b in zip(names, names[1:], strict=False):
            conv, bn = module._modules[a], module._modules[b]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                module._modules[a] = fuse_conv_bn_eval(conv.eval(), bn.eval())
                module._modules[b] = nn.Identity()
    for conv_name, bn_name in (
        ("conv1", "bn1"),
        ("conv2", "bn2"),
        ("conv1", "norm1"),
        ("conv2", "norm2"),
    ):
        conv, bn = getattr(module, conv_name, None), getattr(module, bn_name, None)
        if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
            setattr(module, conv_name, fuse_conv_bn_eval(conv.eval(), bn.eval()))
            setattr(module, bn_name, nn.Identity())


class VIMDRefiner(nn.Module):
    """Iterative multi-view scale refiner (the paper's model; the defaults are the paper's).

    Args:
        working_hw: ``(H, W)`` the network runs at (288x384 for 480x640 frames, as the
            reference code); ``None`` runs at the input resolution.
        iterations: GRU refinement iterations K (0 = no GRU: neither the feature encoder nor
            the update block is built, the ablation's "no GRU" rows).
        num_refs: reference frames used (the first ``num_refs`` of ``ref_images``).
        detach: detach the inverse depth at the start of every iteration (RAFT/research code).
        uncertainty: predict log-variances (needed by the Laplace/Gaussian losses).
        min_depth: smallest predicted depth Z_min (m); inverse depth is clamped to 1/Z_min.
        max_depth: largest predicted depth Z_max (m).
        widths, inputs, init, cost, layout: the typed parts of :mod:`vimd.models.refiner_config`
            (each a config or a mapping of its fields; ``None``: its defaults).
    """

    method_name = "vimd"

    def __init__(
        self,
        working_hw: Sequence[int] | None = (288, 384),
        iterations: int = 3,
        num_refs: int = 2,
        detach: bool = True,
        uncertainty: bool = True,
        min_depth: float = 0.1,
        max_depth: float = 8.0,
        widths: WidthsConfig | Mapping | None = None,
        inputs: InputsConfig | Mapping | None = None,
        init: InitConfig | Mapping | None = None,
        cost: CostConfig | Mapping | None = None,
        layout: LayoutConfig | Mapping | None = None,
    ) -> None:
        super().__init__()
        if iterations < 0:
            raise RefinerConfigError(f"model.net.iterations={iterations} must be >= 0")
        if num_refs < 0:
            raise RefinerConfigError(f"model.net.num_refs={num_refs} must be >= 0")
        if not 0 < min_depth < max_depth:
            raise RefinerConfigError(
                f"need 0 < model.net.min_depth ({min_depth}) < model.net.max_depth ({max_depth})"
            )
        self.widths: WidthsConfig = as_config(WidthsConfig, widths)
        self.inputs: InputsConfig = as_config(InputsConfig, inputs)
        self.init: InitConfig = as_config(InitConfig, init)
        self.cost: CostConfig = as_config(CostConfig, cost)
        self.layout: LayoutConfig = as_config(LayoutConfig, layout)
        check_working_size(self.cost, working_hw, "model.net.working_hw")
        self.working_hw = None if working_hw is None else (int(working_hw[0]), int(working_hw[1]))
        self.iterations = iterations
        self.num_refs = num_refs
        self.detach = detach
        self.uncertainty = uncertainty
        self.min_depth = min_depth
        self.max_depth = max_depth
        self._build_networks()
        if self.channels_last:
            self.to(memory_format=torch.channels_last)

    def _build_networks(self) -> None:
        w = self.widths
        self.context = ContextEncoder(
            context_channels(self.inputs), w.hidden, w.context, w.context_stage, w.context_norm
        )
        outputs = 2 if self.uncertainty else 1
        self.init_head = UpsampleHead(w.hidden + w.context, outputs, w.head)
        self.fnet: FeatureEncoder | None = None
        self.update: UpdateBlock | None = None
        features = self.cost.features
        if self.iterations > 0:
            if features is not None:
                self.fnet = FeatureEncoder(features.dim, features.model, features.pretrained_path)
            # Normalised costs: the contrast's differences and the vertex's curvature are small
            # against the cost's level.
            cost_norm = self.cost.contrast or self.cost.vertex
            self.update = UpdateBlock(
                cost_channels(self.cost), w.hidden, w.context, w.projection,
                self.uncertainty, w.head, cost_norm,
            )  # fmt: skip
        # Zero-initialised output layers: ds_init = 1 (ReLU(1 + 0) or exp(0)) and
        # ds = 1 + 0.5 tanh(0) = 1, so the untrained refiner reproduces its base (Z_GA or
        # Z_GA * scaffold) and training starts from the baseline it must beat.
        heads = [self.init_head] + ([self.update.head] if self.update is not None else [])
        for head in heads:
            nn.init.zeros_(head.out.weight)
            nn.init.zeros_(head.out.bias)

    # ------------------------------------------------------------------------------------------
    @property
    def channels_last(self) -> bool:
        """Whether the convolutions run in NHWC (``model.net.layout.channels_last``)."""
        return self.layout.channels_last

    @property
    def knot_inputs(self) -> bool:
        """Whether :meth:`refine` reads the knots (export adds them as an input)."""
        return self.inputs.knots

    @property
    def needs_scaffold_raw(self) -> bool:
        """Whether :meth:`refine` needs ``scaffold_raw`` (export adds it as an input)."""
        return self.inputs.scaffold == "log" or self.init.base == "scaffold"

    @property
    def feature_dim(self) -> int:
        """Channels of the encoder's part of a frame's features (0 without the feature cost)."""
        return self.cost.features.dim if self.cost.features is not None else 0

    @property
    def inv_range(self) -> tuple[float, float]:
        """``(1/Z_max, 1/Z_min)``: the clamp range of the inverse depth."""
        return 1.0 / self.max_depth, 1.0 / self.min_depth

    def _work_hw(self, native_hw: tuple[int, int]) -> tuple[int, int]:
        return native_hw if self.working_hw is None else self.working_hw

    def _nhwc(self, x: torch.Tensor) -> torch.Tensor:
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x

    def _check_iters(self, iters: int) -> None:
        if iters < 0:
            raise ValueError(f"VIMDRefiner: iters={iters} must be >= 0")
        if iters > 0 and self.update is None:
            raise ValueError(
                f"VIMDRefiner: iters={iters} requested but the model was built with iterations=0"
            )

    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        """Feature maps of images already at the working resolution, as one tensor.

        Args:
            images: ``(N, 3, H_w, W_w)`` RGB in [0, 1].

        Returns:
            ``(N, feature_dim, ceil(H_w/4), ceil(W_w/4))``; with the patch cost followed by
            the ``9 * 16`` channels of the working-resolution patch descriptors, space-to-depth.
        """
        features, patches = self.encode_frames(images)
        if patches is None:
            return features
        packed = F.pixel_unshuffle(patches, FEATURE_STRIDE)
        return packed if features.shape[1] == 0 else torch.cat([features, packed], dim=1)

    def encode_frames(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """:meth:`encode_images` before the packing: the encoder's features and the patch
        channels at the working resolution, as :meth:`refine` takes them (``descriptors``).

        Args:
            images: ``(N, 3, H_w, W_w)`` RGB in [0, 1].

        Returns:
            ``features (N, feature_dim, H_w/4, W_w/4)`` (0 channels without the feature cost)
            and, with the patch cost, ``(N, 9, H_w, W_w)`` patch descriptors, else ``None``.
        """
        if self.update is None:
            raise RuntimeError("VIMDRefiner was built with iterations=0: it has no feature encoder")
        hw = images.shape[-2:]
        patches = frame_patches(images, self.cost)
        if self.fnet is not None:
            features = self.fnet(self._nhwc(images))
        else:
            cells = (-(-int(hw[0]) // FEATURE_STRIDE), -(-int(hw[1]) // FEATURE_STRIDE))
            features = images.new_zeros(images.shape[0], 0, *cells)
        return features, patches

    def prepare_image(self, image: torch.Tensor) -> torch.Tensor:
        """``(N, 3, H, W)`` -> ``(N, 3, H_w, W_w)`` at the working resolution, clamped to [0, 1]."""
        return resize(image, self._work_hw(tuple(image.shape[-2:])), self.inputs.resize).clamp(0, 1)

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
        """Refine the globally aligned inverse depth (the signature of ``vimd.models.prediction``).

        Args:
            image: ``(B, 3, H, W)`` target RGB in [0, 1].
            ga_inv: ``(B, 1, H, W)`` globally aligned inverse depth (1/m).
            scaffold: ``(B, 1, H, W)`` scale-map scaffold in [0, 1].
            K: ``(B, 3, 3)`` intrinsics at ``(H, W)``.
            ref_images: ``(B, R, 3, H, W)`` reference images, ``R >= num_refs``.
            T_ref_tgt: ``(B, R, 4, 4)`` target-to-reference poses.
            iters: iterations (``None``: ``self.iterations``).
            scaffold_raw: ``(B, 1, H, W)`` the un-normalised scaffold (ratios); required by the
                ``log`` scaffold encoding and the ``scaffold`` init base.
            knots: ``(B, 1, H, W)`` knot ratios at their pixels, 0 elsewhere (``inputs.knots``).

        Returns:
            :class:`DepthPrediction` with ``1 + iters`` predictions ``(B, 1, H, W)`` (native) and
            ``(B, 1, H_w, W_w)`` (``*_lowres``); see ``layout.upsample_intermediate``.
        """
        iters = self.iterations if iters is None else iters
        self._check_iters(iters)
        f_tgt = f_refs = T = None
        descriptors = None
        if iters > 0:
            r = self.num_refs
            if ref_images.shape[1] < r or T_ref_tgt.shape[1] < r:
                raise ValueError(
                    f"VIMDRefiner: num_refs={r} but the batch has ref_images "
                    f"{tuple(ref_images.shape)} and T_ref_tgt {tuple(T_ref_tgt.shape)}"
                )
            b = image.shape[0]
            frames = torch.cat([image[:, None], ref_images[:, :r]], dim=1).flatten(0, 1)
            # Unpacked: packing the patch channels space-to-depth (encode_images) only to
            # unpack them in refine is wasted work.
            feats, patches = self.encode_frames(self.prepare_image(frames))
            feats = feats.unflatten(0, (b, 1 + r))
            f_tgt, f_refs, T = feats[:, 0], feats[:, 1:], T_ref_tgt[:, :r]
            if patches is not None:
                patches = patches.unflatten(0, (b, 1 + r))
                descriptors = (patches[:, 0], patches[:, 1:])
        pred = self.refine(
            ga_inv, scaffold, K, f_tgt, f_refs, T, iters,
            scaffold_raw=scaffold_raw, knots=knots, descriptors=descriptors,
        )  # fmt: skip
        if self.training and self.fnet is not None and f_tgt is not None and f_refs is not None:
            pred.features = (f_tgt, f_refs)
        return pred

    def _check_inputs(self, scaffold_raw: torch.Tensor | None, knots: torch.Tensor | None) -> None:
        if self.inputs.knots and knots is None:
            raise ValueError(
                "VIMDRefiner(model.net.inputs.knots=true) needs knots (SparseAligner's map)"
            )
        if self.needs_scaffold_raw and scaffold_raw is None:
            raise ValueError(
                "VIMDRefiner: model.net.inputs.scaffold=log / model.net.init.base=scaffold need "
                "scaffold_raw (the un-normalised scaffold of vimd.ops.alignment.SparseAligner)"
            )

    def _encode_inputs(
        self,
        ga_inv: torch.Tensor,
        scaffold: torch.Tensor,
        scaffold_raw: torch.Tensor | None,
        knots: torch.Tensor | None,
        work_hw: tuple[int, int],
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """The context encoder's planes ``(B, C, H_w, W_w)``, the clamped GA inverse depth and
        the raw scaffold at the working size, and the depth encoding's per-image reference."""
        lo, hi = self.inv_range
        ga_w = resize(ga_inv, work_hw, self.inputs.resize).clamp(lo, hi)
        raw_w = None
        if scaffold_raw is not None and self.needs_scaffold_raw:
            # Bilinear: the scaffold is piecewise linear, and bicubic would overshoot its knots.
            raw_w = resize(scaffold_raw.clamp(*RATIO_RANGE), work_hw, "bilinear")
        reference = depth_reference(self.inputs, ga_w)
        scaffold_w = resize(scaffold, work_hw, self.inputs.resize)
        planes = [
            encode_depth(self.inputs, ga_w, reference),
            encode_scaffold(self.inputs, scaffold_w, raw_w),
        ]
        if self.inputs.knots:
            assert knots is not None
            planes += encode_knots(knots, work_hw)
        return torch.cat(planes, dim=1), ga_w, raw_w, reference

    def _bases(
        self,
        ga_inv: torch.Tensor,
        ga_w: torch.Tensor,
        scaffold_raw: torch.Tensor | None,
        raw_w: torch.Tensor | None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The inverse depth the refiner scales, at the native and at the working size."""
        lo, hi = self.inv_range
        if self.init.base == "scaffold":
            assert scaffold_raw is not None and raw_w is not None
            return (ga_inv * scaffold_raw).clamp(lo, hi), (ga_w * raw_w).clamp(lo, hi)
        return ga_inv.clamp(lo, hi), ga_w

    def refine(
        self,
        ga_inv: torch.Tensor,
        scaffold: torch.Tensor,
        K: torch.Tensor,
        f_tgt: torch.Tensor | None,
        f_refs: torch.Tensor | None,
        T_ref_tgt: torch.Tensor | None,
        iters: int | None = None,
        *,
        scaffold_raw: torch.Tensor | None = None,
        knots: torch.Tensor | None = None,
        descriptors: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> DepthPrediction:
        """Everything after the feature encoder (shared by :meth:`forward` and streaming).

        Args:
            ga_inv: ``(B, 1, H, W)`` GA inverse depth at native resolution.
            scaffold: ``(B, 1, H, W)`` scaffold in [0, 1].
            K: ``(B, 3, 3)`` intrinsics at ``(H, W)``.
            f_tgt: ``(B, C, h, w)`` target features at the working resolution / 4 (``None`` when
                ``iters == 0``).
            f_refs: ``(B, R, C, h, w)`` reference features (R may be 0).
            T_ref_tgt: ``(B, R, 4, 4)``.
            iters: iterations (``None``: ``self.iterations``).
            scaffold_raw: ``(B, 1, H, W)`` un-normalised scaffold (see :meth:`forward`).
            knots: ``(B, 1, H, W)`` knot ratios (see :meth:`forward`).
            descriptors: with the patch cost, the target's ``(B, 9, H_w, W_w)`` and the
                references' ``(B, R, 9, H_w, W_w)`` patch descriptors (:meth:`encode_frames`);
                ``f_tgt`` / ``f_refs`` then hold the encoder's features only. ``None``: they
                are packed behind the features (:meth:`encode_images`).

        Returns:
            :class:`DepthPrediction` (see :meth:`forward`).
        """
        iters = self.iterations if iters is None else iters
        self._check_iters(iters)
        self._check_inputs(scaffold_raw, knots)
        native_hw = (int(ga_inv.shape[-2]), int(ga_inv.shape[-1]))
        work_hw = self._work_hw(native_hw)
        lo, hi = self.inv_range
        planes, ga_w, raw_w, reference = self._encode_inputs(
            ga_inv, scaffold, scaffold_raw, knots, work_hw
        )
        features, hidden, context = self.context(self._nhwc(planes))
        out = self.init_head(features, work_hw)
        base_native, base_w = self._bases(ga_inv, ga_w, scaffold_raw, raw_w)
        z = (base_w * initial_scale(self.init.scale, out[:, :1])).clamp(lo, hi)
        lowres = [z]
        log_vars = [out[:, 1:2]] if self.uncertainty else None
        if iters > 0:
            assert f_tgt is not None and f_refs is not None and T_ref_tgt is not None
            if descriptors is None:
                frames = FrameCodes.from_packed(f_tgt, f_refs, self.cost)
            else:
                frames = FrameCodes((f_tgt, f_refs), descriptors)
            cost_fn = MultiViewCost(self.cost, frames, K, native_hw, work_hw, T_ref_tgt, z)
            for _ in range(iters):
                z_in = z.detach() if self.detach else z
                z_cells = encode_depth(
                    self.inputs, pool_to_cells(z_in, cost_fn.cells_hw), reference
                )
                hidden, delta, log_var = self.update(
                    hidden, context, z_cells, cost_fn(z_in), work_hw
                )
                z = (z_in * delta).clamp(lo, hi)
                lowres.append(z)
                if log_vars is not None:
                    log_vars.append(log_var)
        return self._at_native_size(lowres, log_vars, base_native, base_w, native_hw)

    def _at_native_size(
        self,
        lowres: list[torch.Tensor],
        log_vars: list[torch.Tensor] | None,
        base_native: torch.Tensor,
        base_w: torch.Tensor,
        native_hw: tuple[int, int],
    ) -> DepthPrediction:
        """The predictions brought to the native size (all of them while training or with
        ``layout.upsample_intermediate``, else the final one)."""
        lo, hi = self.inv_range
        every = self.training or self.layout.upsample_intermediate
        idx = range(len(lowres)) if every else [len(lowres) - 1]
        if self.init.upsample == "scale":
            # The learned part is a smooth scale field: upsample it, keep the base's detail.
            native = [
                (base_native * _bilinear_to(lowres[i] / base_w, native_hw)).clamp(lo, hi)
                for i in idx
            ]
        else:
            native = [_bicubic_to(lowres[i], native_hw).clamp(lo, hi) for i in idx]
        native_lv = None if log_vars is None else [_bicubic_to(log_vars[i], native_hw) for i in idx]
        return DepthPrediction(
            inv_depth=native, inv_depth_lowres=lowres, log_var=native_lv, log_var_lowres=log_vars
        )

    def fused_for_inference(self) -> VIMDRefiner:
        """An eval-mode copy with every BatchNorm folded into the convolution before it.

        Same outputs up to float rounding, fewer memory passes per frame (inference only: the
        copy cannot be trained). Used by the benchmark and
        :class:`vimd.workflow.streaming.StreamingRefiner`.
        """
        model = copy.deepcopy(self).eval()
        fold_batchnorm(model)
        if model.channels_last:
            model.to(memory_format=torch.channels_last)
        return model

    @staticmethod
    def feature_intrinsics(
        K: torch.Tensor,
        native_hw: tuple[int, int],
        work_hw: tuple[int, int],
        feat_hw: tuple[int, int],
    ) -> torch.Tensor:
        """``K (B, 3, 3)`` at the native size -> at the feature size (via the working size)."""
        return scale_intrinsics(scale_intrinsics(K, native_hw, work_hw), work_hw, feat_hw)


def _bilinear_to(x: torch.Tensor, native_hw: tuple[int, int]) -> torch.Tensor:
    if tuple(x.shape[-2:]) == native_hw:
        return x
    return F.interpolate(x, size=native_hw, mode="bilinear", align_corners=False)


def _bicubic_to(x: torch.Tensor, native_hw: tuple[int, int]) -> torch.Tensor:
    if tuple(x.shape[-2:]) == native_hw:
        return x
    return F.interpolate(x, size=native_hw, mode="bicubic", align_corners=False)
