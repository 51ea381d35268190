"""The VIMD refiner (paper Sec. "Iterative Refinement"); its streaming mode over sequences is
:class:`vimd.workflow.streaming.StreamingRefiner`.

Pipeline of :meth:`VIMDRefiner.forward` (shapes for a 480x640 batch, working size 288x384)::

    image, refs (B,1+R,3,480,640) --resize--> (B(1+R),3,288,384) --FeatureEncoder--> (.,64,72,96)
    [GA, scaffold] (B,2,480,640) --resize, normalise--> ContextEncoder -> h0 (128), ctx (32)
    init head -> ds_init = ReLU(1 + x), log_var_init;  Z0 = clamp(Z_GA * ds_init)
    for k < K:  cost = mean_r (1 - cos(F_t, warp(F_r, Z_k, K/4, T_r))) * valid
                h = SepConvGRU(h, [Proj(Z_k, cost), ctx]);  ds = 1 + 0.5 tanh(phi(h))
                Z_{k+1} = clamp(Z_k * ds, 1/Z_max, 1/Z_min)
    every Z_k: bicubic to 480x640, clamp again (bicubic overshoots)

The final 1x1 convs of the heads start at zero, so an untrained refiner returns its base
exactly (ds = 1): training starts from the baseline it must beat.

Beyond the paper (each an option; the paper's choice is the first value):

* ``scaffold_encoding``: ``minmax`` (the min-max normalised scaffold with VOID constants) or
  ``log``: ``log(scaffold_raw)``, which keeps the magnitude of the correction the sparse points
  ask for (min-max normalisation maps a 2 % and a 40 % correction to the same [0, 1] map).
* ``depth_encoding``: ``fixed`` (``(Z - 0.729) / 0.210``, VOID's statistics) or ``log_mean``:
  ``log(Z / geometric mean of Z_GA)`` per image, which does not depend on the scene's depth
  range, so a hall at 8 m and a table at 0.5 m look alike to the network.
* ``init_base``: ``ga`` or ``scaffold`` (start from ``Z_GA * scaffold_raw``, the no-learning
  baseline, and learn the residual); ``init_scale``: ``relu`` (``ReLU(1 + x)``) or ``exp``
  (``exp(2 tanh(x / 2))``, never a dead gradient).
* ``output_upsample``: ``depth`` (bicubic of the low-resolution inverse depth) or ``scale``:
  the native base times the bilinearly upsampled scale field ``Z_k / base``, so the prior's
  full-resolution edges survive and an untrained refiner equals its base at native size.
* ``knot_inputs``: two more context inputs, the density of scaffold knots and their mean log
  ratio per working pixel, so the network knows where the scaffold is measured and where it is
  only interpolated (or filled with 1 outside the knots' hull).
* ``context_image``: the target image (grey, contrast-normalised) as one more context input:
  the context encoder of the paper sees only depth planes, so it cannot tell a depth edge of
  the prior that the image confirms from one it does not (edge bleeding, texture copy).
* ``cost_hypotheses``: inverse-depth factors at which the cost is evaluated (``[1.0]``: one
  cost at the current depth; e.g. ``[0.9, 1.0, 1.1]`` shows the GRU in which direction the
  match improves) and ``cost_validity``: append the fraction of references whose warp lands
  inside the image (an invalid warp has cost 0, which otherwise reads as a perfect match).
* ``cost_invalid``: ``zero`` (an invalid warp costs 0) or ``neutral`` (the cost averages the
  valid references only, and is the cost of unrelated views where none is valid): with
  ``zero`` a hypothesis whose warp leaves the reference looks better than one that stays in,
  which pulls near surfaces nearer under wide fields of view (:mod:`vimd.models.cost_volume`);
  or ``consistent``: ``neutral`` over only the references that see the pixel at every
  hypothesis, so all hypotheses of a pixel are judged by the same views.
* ``cost_parallax``: one more update input, how many pixels a +-10 % inverse-depth change
  moves each match (:func:`vimd.models.cost_volume.hypothesis_parallax`), so the update can
  tell a cost that is flat because the geometry cannot resolve depth (far surfaces, short
  baselines, other fields of view or working sizes) from one that is flat because it is right.
* ``cost_contrast``: the update reads each cost's hypotheses as the cost at the current depth
  and each other hypothesis's difference from it (:func:`vimd.models.cost_volume.
  hypothesis_contrast`), batch-normalised: the raw costs share a texture-dependent level ~15x
  larger than the differences that say which way the depth should move, and a randomly
  initialised projection mixes the two, so the update learns late (or never) to read the
  differences. The same information, conditioned for learning; off: the costs as computed.
* ``cost_vertex``: two more update inputs per cost, the Newton step to the minimum of the
  parabola through the centre hypothesis and its neighbours (in hypothesis spans) and that
  parabola's curvature (:func:`vimd.models.cost_volume.hypothesis_vertex`), batch-normalised
  with the costs. The step is free of the texture's contrast, the parallax and the field of
  view, which scale the raw differences, so what the update learns to read from it can carry
  over to cameras and scenes it was not trained on.
* ``image_cost``: one more cost per hypothesis from zero-mean 3x3 grey patches at the *working*
  resolution, averaged over each feature cell. At a 128x160 working size a 10 % depth error
  moves a pixel by a fraction of a stride-4 feature pixel for a 0.10 m baseline, below what the
  stride-4 features resolve; at stride 1 the patch cost's minimum lies at the true depth (the
  accuracy report measures both). The descriptors are packed space-to-depth behind the
  features (``encode_images``), so a frame is still one cached / exported tensor.
  ``feature_cost=False`` then drops the stride-4 feature cost and its encoder (the ResNet-18
  trunk is most of a training step's time): the GRU sees only the patch cost and its validity.
* ``patch_grid``: ``reference`` (each reference's own 3x3 patches are warped) or ``target``
  (the reference's grey image is warped with the whole depth map and the patches are taken in
  the target's grid, so they match at the true depth on slanted and near surfaces too; a frame
  then packs its grey image, not its nine descriptor channels: :mod:`vimd.models.cost_volume`).
* ``patch_step``: the patch cost is evaluated at every ``patch_step``-th working pixel of a
  feature cell in each direction (1: all 16): at 2 the four pixels' 3x3 patches still cover the
  cell, for a quarter of the warps and cosines (``reference`` grid only).
* ``pose_refinement``: Gauss-Newton steps of direct photometric alignment of each reference to
  the target with the initial depth, before the iterations (:mod:`vimd.ops.pose_refinement`;
  ``0``: the VIO poses as given). The cost's optimum follows the VIO pose error, not the true
  depth; the prior (``pose_prior_rotation_deg``, ``pose_prior_translation_m``: the VIO error per
  axis) keeps what the image cannot determine. Needs ``image_cost`` (the grey images travel
  packed with the features). ``pose_realign`` aligns the VIO poses again before every later
  iteration, with that iteration's depth (aligned to the true depth the poses' errors halve:
  ``benchmarks/bench_cost_resolution.py --alignment-depths``).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from vimd.models.context import ContextEncoder, NormKind
from vimd.models.cost_volume import (
    FEATURE_STRIDE,
    INVALID_COSTS,
    PATCH_CHANNELS,
    PATCH_GRIDS,
    CostKind,
    InvalidCost,
    PatchGrid,
    feature_cost,
    feature_cost_volume,
    hypothesis_contrast,
    hypothesis_parallax,
    hypothesis_vertex,
    patch_cost_volume,
    patch_descriptors,
    unpack_descriptors,
    vertex_hypotheses,
)
from vimd.models.features import FeatureEncoder
from vimd.models.prediction import DepthPrediction
from vimd.models.update import UpdateBlock, UpsampleHead
from vimd.ops.geometry import scale_intrinsics
from vimd.ops.pose_refinement import refine_relative_poses

ResizeMode = Literal["bicubic", "bilinear", "area"]
ScaffoldEncoding = Literal["minmax", "log"]
DepthEncoding = Literal["fixed", "log_mean"]
InitBase = Literal["ga", "scaffold"]
InitScale = Literal["relu", "exp"]
OutputUpsample = Literal["depth", "scale"]

# Typical spread of the log encodings (so that they enter the networks at unit scale): log
# inverse depth about the image's geometric mean varies by ~+-1 indoors, scaffold log ratios by
# ~+-0.25 (a 25 % local scale error of the prior).
LOG_DEPTH_SCALE = 1.0
LOG_RATIO_SCALE = 0.25
# Bounds of scaffold ratios fed to the log (a ratio of 0 or inf is no measurement).
RATIO_RANGE = (1e-2, 1e2)


def resize(x: torch.Tensor, size: tuple[int, int], mode: ResizeMode = "bicubic") -> torch.Tensor:
    """Resize ``(N, C, H, W)`` to ``size``; antialiased when shrinking with bicubic/bilinear."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    if mode == "area":
        return F.interpolate(x, size=size, mode="area")
    shrink = size[0] < x.shape[-2] or size[1] < x.shape[-1]
    return F.interpolate(x, size=size, mode=mode, align_corners=False, antialias=shrink)


def fold_batchnorm(module: nn.Module) -> None:
    """Fold eval-mode ``BatchNorm2d`` layers into the ``Conv2d`` feeding them, in place.

    Handles the two patterns of our encoders: ``Sequential(conv, bn, ...)`` and the attribute
    pairs ``conv1/bn1``, ``conv2/bn2`` (timm BasicBlock) and ``conv1/norm1``, ``conv2/norm2``
    (our ResidualBlock); the folded BatchNorm becomes ``Identity``.
    """
    from torch.nn.utils.fusion import fuse_conv_bn_eval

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
    """Iterative multi-view scale refiner (the paper's model; defaults are the paper's).

    Args:
        working_hw: ``(H, W)`` the network runs at (default 288x384 for 480x640 frames, as the
            reference code); ``None`` runs at the input resolution.
        iterations: GRU refinement iterations K (0 = no GRU: neither the feature encoder nor
            the update block is built, the ablation's "no GRU" rows).
        cost: ``cosine`` (paper: 1 channel) or ``sqdiff`` (per-channel squared difference).
        feature_dim: channels of the stride-4 features (paper 64).
        hidden_dim: GRU hidden channels (paper 128).
        context_dim: context channels (paper 32).
        proj_dim: projection channels (paper 32).
        num_refs: reference frames used (the first ``num_refs`` of ``ref_images``).
        detach: detach the inverse depth at the start of every iteration (RAFT/research code).
        uncertainty: predict log-variances (needed by the Laplace/Gaussian losses).
        min_depth: smallest predicted depth Z_min (m); inverse depth is clamped to 1/Z_min.
        max_depth: largest predicted depth Z_max (m).
        pretrained_path: local ImageNet weights for the ResNet-18 trunk (``None``: random).
        feature_model: timm model name of the feature trunk.
        ga_mean, ga_std, scaffold_mean, scaffold_std: input normalisation of the GA inverse
            depth and the scaffold (VI-Depth's dpt_hybrid / void_150 constants, docs/sml.md Sec. 7).
        context_norm: normalisation inside the context encoder.
        upsample_intermediate: at inference (``self.training`` False) also upsample the
            intermediate predictions to native resolution. ``False`` (default) upsamples only the
            final one, so ``inv_depth``/``log_var`` then hold one entry while the ``*_lowres``
            lists hold all; the final prediction is identical either way.
        channels_last: run the convolutions in NHWC (faster oneDNN convs on CPU).
        input_resize: interpolation of images and depth planes to the working size.
        head_dim: channels of the output heads at stride 2 and at the working resolution (the
            research code used 32; 16 halves the heads' cost - 2 instead of 4 GFLOP each at
            288x384 - where they run at full working resolution).
        context_width: channels of the context encoder's stride-2 stage (its stride-4 stage
            has twice as many): its convolutions are half the refiner's FLOPs at 48.
        pose_refinement, pose_realign, pose_prior_rotation_deg, pose_prior_translation_m: the
            photometric alignment of the VIO poses (module docstring).
        scaffold_encoding, depth_encoding, init_base, init_scale, output_upsample,
        cost_hypotheses, cost_validity, cost_contrast, cost_vertex, knot_inputs, context_image,
        patch_step: see the module docstring (paper: ``minmax``, ``fixed``, ``ga``, ``relu``,
            ``depth``, ``(1.0,)``, ``False``, ``False``, ``False``, ``False``, ``False``,
            ``1``).
    """

    method_name = "vimd"

    def __init__(
        self,
        working_hw: Sequence[int] | None = (288, 384),
        iterations: int = 3,
        cost: CostKind = "cosine",
        feature_dim: int = 64,
        hidden_dim: int = 128,
        context_dim: int = 32,
        proj_dim: int = 32,
        num_refs: int = 2,
        detach: bool = True,
        uncertainty: bool = True,
        min_depth: float = 0.1,
        max_depth: float = 8.0,
        pretrained_path: str | None = None,
        feature_model: str = "resnet18",
        ga_mean: float = 0.729,
        ga_std: float = 0.210,
        scaffold_mean: float = 0.404,
        scaffold_std: float = 0.117,
        context_norm: NormKind = "batch",
        upsample_intermediate: bool = False,
        channels_last: bool = True,
        input_resize: ResizeMode = "bicubic",
        head_dim: int = 16,
        context_width: int = 48,
        scaffold_encoding: ScaffoldEncoding = "minmax",
        depth_encoding: DepthEncoding = "fixed",
        init_base: InitBase = "ga",
        init_scale: InitScale = "relu",
        output_upsample: OutputUpsample = "depth",
        cost_hypotheses: Sequence[float] = (1.0,),
        cost_validity: bool = False,
        cost_invalid: InvalidCost = "zero",
        cost_parallax: bool = False,
        cost_contrast: bool = False,
        cost_vertex: bool = False,
        knot_inputs: bool = False,
        context_image: bool = False,
        image_cost: bool = False,
        feature_cost: bool = True,
        patch_grid: PatchGrid = "reference",
        patch_step: int = 1,
        pose_refinement: int = 0,
        pose_realign: bool = False,
        pose_prior_rotation_deg: float = 0.25,
        pose_prior_translation_m: float = 0.005,
    ) -> None:
        super().__init__()
        for name, value, allowed in (
            ("scaffold_encoding", scaffold_encoding, ("minmax", "log")),
            ("depth_encoding", depth_encoding, ("fixed", "log_mean")),
            ("init_base", init_base, ("ga", "scaffold")),
            ("init_scale", init_scale, ("relu", "exp")),
            ("output_upsample", output_upsample, ("depth", "scale")),
            ("cost_invalid", cost_invalid, INVALID_COSTS),
            ("patch_grid", patch_grid, PATCH_GRIDS),
        ):
            if value not in allowed:
                raise ValueError(f"VIMDRefiner: {name}={value!r}; expected one of {allowed}")
        hypotheses = tuple(float(h) for h in cost_hypotheses)
        if not hypotheses or min(hypotheses) <= 0:
            raise ValueError(
                f"VIMDRefiner: cost_hypotheses={list(cost_hypotheses)} must be positive factors"
            )
        if iterations < 0:
            raise ValueError(f"VIMDRefiner: iterations={iterations} must be >= 0")
        if cost not in ("cosine", "sqdiff"):
            raise ValueError(f"VIMDRefiner: cost={cost!r}; expected 'cosine' or 'sqdiff'")
        if cost_contrast and cost != "cosine" and feature_cost:
            raise ValueError(
                f"VIMDRefiner: cost_contrast=True needs cost='cosine' (got {cost!r}): the "
                "contrast is taken between one-channel hypotheses"
            )
        if cost_vertex:
            if cost != "cosine" and feature_cost:
                raise ValueError(
                    f"VIMDRefiner: cost_vertex=True needs cost='cosine' (got {cost!r}): the "
                    "vertex is fitted to one-channel hypotheses"
                )
            vertex_hypotheses(hypotheses)  # raises without a factor either side of 1
        if cost_invalid != "zero" and cost != "cosine" and feature_cost:
            raise ValueError(
                f"VIMDRefiner: cost_invalid={cost_invalid!r} needs cost='cosine' (got {cost!r}): "
                "the neutral value is the cosine cost of unrelated views"
            )
        if not 0 < min_depth < max_depth:
            raise ValueError(
                f"VIMDRefiner: need 0 < min_depth ({min_depth}) < max_depth ({max_depth})"
            )
        if num_refs < 0:
            raise ValueError(f"VIMDRefiner: num_refs={num_refs} must be >= 0")
        if patch_step not in (1, 2, 4) or (patch_step > 1 and patch_grid != "reference"):
            raise ValueError(
                f"VIMDRefiner: patch_step={patch_step} must be 1, 2 or 4, and above 1 needs "
                f"patch_grid='reference' (got {patch_grid!r})"
            )
        if pose_refinement < 0:
            raise ValueError(f"VIMDRefiner: pose_refinement={pose_refinement} must be >= 0")
        if pose_realign and not pose_refinement:
            raise ValueError(
                "VIMDRefiner: pose_realign=True needs pose_refinement > 0 (the Gauss-Newton "
                "steps of each alignment)"
            )
        if pose_refinement and not image_cost:
            raise ValueError(
                "VIMDRefiner: pose_refinement needs image_cost=True (it aligns the grey images "
                "that the patch cost packs with the features)"
            )
        if not (pose_prior_rotation_deg > 0 and pose_prior_translation_m > 0):
            raise ValueError(
                f"VIMDRefiner: pose_prior_rotation_deg={pose_prior_rotation_deg} and "
                f"pose_prior_translation_m={pose_prior_translation_m} must be > 0"
            )
        if not feature_cost and not image_cost:
            raise ValueError(
                "VIMDRefiner: feature_cost=False needs image_cost=True (the GRU needs a cost)"
            )
        if (
            image_cost
            and working_hw is not None
            and any(int(x) % FEATURE_STRIDE for x in working_hw)
        ):
            raise ValueError(
                f"VIMDRefiner(image_cost=True): working_hw={list(working_hw)} must be a multiple "
                f"of {FEATURE_STRIDE} (the patch descriptors are packed per feature cell)"
            )
        self.working_hw = None if working_hw is None else (int(working_hw[0]), int(working_hw[1]))
        self.iterations = iterations
        self.cost = cost
        self.num_refs = num_refs
        self.detach = detach
        self.uncertainty = uncertainty
        self.min_depth = min_depth
        self.max_depth = max_depth
        self.ga_norm = (ga_mean, ga_std)
        self.scaffold_norm = (scaffold_mean, scaffold_std)
        self.upsample_intermediate = upsample_intermediate
        self.channels_last = channels_last
        self.input_resize = input_resize
        self.scaffold_encoding = scaffold_encoding
        self.depth_encoding = depth_encoding
        self.init_base = init_base
        self.init_scale = init_scale
        self.output_upsample = output_upsample
        self.cost_hypotheses = hypotheses
        self.cost_validity = cost_validity
        self.cost_invalid = cost_invalid
        self.cost_parallax = cost_parallax
        self.cost_contrast = cost_contrast
        self.cost_vertex = cost_vertex
        self.patch_step = patch_step
        self.knot_inputs = knot_inputs
        self.context_image = context_image
        self.image_cost = image_cost
        self.feature_cost = feature_cost
        self.patch_grid = patch_grid
        self.pose_refinement = pose_refinement
        self.pose_realign = pose_realign
        self.pose_prior = (pose_prior_rotation_deg, pose_prior_translation_m)
        # Channels of the encoder's part of a frame's features (0 without the feature cost).
        self.feature_dim = feature_dim if feature_cost else 0

        self.context = ContextEncoder(
            2 + 2 * int(knot_inputs) + int(context_image),
            hidden_dim,
            context_dim,
            width=context_width,
            norm=context_norm,
        )
        self.init_head = UpsampleHead(hidden_dim + context_dim, 2 if uncertainty else 1, head_dim)
        self.fnet: FeatureEncoder | None = None
        self.update: UpdateBlock | None = None
        if iterations > 0:
            cost_dim = 0
            vertex_dim = 2 if cost_vertex else 0
            if feature_cost:
                self.fnet = FeatureEncoder(feature_dim, feature_model, pretrained_path)
                cost_dim = (1 if cost == "cosine" else feature_dim) * len(hypotheses) + vertex_dim
            cost_dim += 1 if cost_validity else 0
            cost_dim += 1 if cost_parallax else 0
            cost_dim += len(hypotheses) + vertex_dim if image_cost else 0
            # Normalised costs: the contrast's differences and the vertex's curvature are small
            # against the cost's level.
            cost_norm = cost_contrast or cost_vertex
            self.update = UpdateBlock(
                cost_dim, hidden_dim, context_dim, proj_dim, uncertainty, head_dim, cost_norm
            )
        # Zero-initialised output layers: ds_init = 1 (ReLU(1 + 0) or exp(0)) and
        # ds = 1 + 0.5 tanh(0) = 1, so the untrained refiner reproduces its base (Z_GA or
        # Z_GA * scaffold) and training starts from the baseline it must beat.
        heads = [self.init_head] + ([self.update.head] if self.update is not None else [])
        for head in heads:
            nn.init.zeros_(head.out.weight)
            nn.init.zeros_(head.out.bias)
        if channels_last:
            self.to(memory_format=torch.channels_last)

    # ------------------------------------------------------------------------------------------
    @property
    def inv_range(self) -> tuple[float, float]:
        """``(1/Z_max, 1/Z_min)``: the clamp range of the inverse depth."""
        return 1.0 / self.max_depth, 1.0 / self.min_depth

    def _work_hw(self, native_hw: tuple[int, int]) -> tuple[int, int]:
        return native_hw if self.working_hw is None else self.working_hw

    def _nhwc(self, x: torch.Tensor) -> torch.Tensor:
        return x.contiguous(memory_format=torch.channels_last) if self.channels_last else x

    def encode_images(self, images: torch.Tensor) -> torch.Tensor:
        """Feature maps of images already at the working resolution.

        Args:
            images: ``(N, 3, H_w, W_w)`` RGB in [0, 1].

        Returns:
            ``(N, feature_dim, ceil(H_w/4), ceil(W_w/4))``; with ``image_cost`` followed by the
            ``9 * 16`` channels of the working-resolution patch descriptors, space-to-depth
            (``patch_grid="target"``: the ``16`` of the grey image, whose patches the cost
            takes after warping).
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
            and, with ``image_cost``, ``(N, 9, H_w, W_w)`` patch descriptors (``patch_grid=
            "target"``: ``(N, 1, H_w, W_w)`` grey), else ``None``.
        """
        if self.update is None:
            raise RuntimeError("VIMDRefiner was built with iterations=0: it has no feature encoder")
        hw = images.shape[-2:]
        patches = None
        if self.image_cost:
            if any(int(x) % FEATURE_STRIDE for x in hw):
                raise ValueError(
                    f"VIMDRefiner(image_cost=True): images of {tuple(hw)} at the "
                    f"working size; it must be a multiple of {FEATURE_STRIDE} (set working_hw)"
                )
            grey = images.mean(dim=1, keepdim=True)
            patches = grey if self.patch_grid == "target" else patch_descriptors(grey)
        if self.fnet is not None:
            features = self.fnet(self._nhwc(images))
        else:
            cells = (-(-int(hw[0]) // FEATURE_STRIDE), -(-int(hw[1]) // FEATURE_STRIDE))
            features = images.new_zeros(images.shape[0], 0, *cells)
        return features, patches

    def prepare_image(self, image: torch.Tensor) -> torch.Tensor:
        """``(N, 3, H, W)`` -> ``(N, 3, H_w, W_w)`` at the working resolution, clamped to [0, 1]."""
        return resize(image, self._work_hw(tuple(image.shape[-2:])), self.input_resize).clamp(0, 1)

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
            knots: ``(B, 1, H, W)`` knot ratios at their pixels, 0 elsewhere (``knot_inputs``).

        Returns:
            :class:`DepthPrediction` with ``1 + iters`` predictions ``(B, 1, H, W)`` (native) and
            ``(B, 1, H_w, W_w)`` (``*_lowres``); see ``upsample_intermediate``.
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
            # unpack them in refine costs ~7 % of a 288x384 forward.
            feats, patches = self.encode_frames(self.prepare_image(frames))
            feats = feats.unflatten(0, (b, 1 + r))
            f_tgt, f_refs, T = feats[:, 0], feats[:, 1:], T_ref_tgt[:, :r]
            if patches is not None:
                patches = patches.unflatten(0, (b, 1 + r))
                descriptors = (patches[:, 0], patches[:, 1:])
        pred = self.refine(
            ga_inv,
            scaffold,
            K,
            f_tgt,
            f_refs,
            T,
            iters,
            scaffold_raw=scaffold_raw,
            knots=knots,
            image=image if self.context_image else None,
            descriptors=descriptors,
        )
        if self.training and self.fnet is not None and f_tgt is not None and f_refs is not None:
            c = self.feature_dim  # the encoder's part (without packed patch descriptors)
            pred.features = (f_tgt[:, :c], f_refs[:, :, :c])
        return pred

    @property
    def needs_scaffold_raw(self) -> bool:
        """Whether :meth:`refine` needs ``scaffold_raw`` (export adds it as an input)."""
        return self.scaffold_encoding == "log" or self.init_base == "scaffold"

    def _check_iters(self, iters: int) -> None:
        if iters < 0:
            raise ValueError(f"VIMDRefiner: iters={iters} must be >= 0")
        if iters > 0 and self.update is None:
            raise ValueError(
                f"VIMDRefiner: iters={iters} requested but the model was built with iterations=0"
            )

    def cost_volume(
        self,
        f_tgt: torch.Tensor,
        f_refs: torch.Tensor,
        inv_depth: torch.Tensor,
        K: torch.Tensor,
        T: torch.Tensor,
    ) -> torch.Tensor:
        """This refiner's feature cost at one inverse depth (:func:`cost_volume.feature_cost`)."""
        return feature_cost(
            f_tgt, f_refs, inv_depth, K, T, self.cost, self.cost_validity, self.cost_invalid
        )

    def _multi_cost(
        self,
        f_tgt: torch.Tensor,
        f_refs: torch.Tensor,
        inv_depth: torch.Tensor,
        K: torch.Tensor,
        T: torch.Tensor,
    ) -> torch.Tensor:
        cost = feature_cost_volume(
            f_tgt,
            f_refs,
            inv_depth,
            K,
            T,
            self.cost_hypotheses,
            self.cost,
            self.cost_validity,
            self.cost_invalid,
        )
        return self._contrast(cost)

    def _image_cost(
        self,
        d_tgt: torch.Tensor,
        d_refs: torch.Tensor,
        inv_depth: torch.Tensor,
        K: torch.Tensor,
        T: torch.Tensor,
    ) -> torch.Tensor:
        # The validity channel comes from the feature cost when there is one.
        validity = self.cost_validity and not self.feature_cost
        cost = patch_cost_volume(
            d_tgt,
            d_refs,
            inv_depth,
            K,
            T,
            self.cost_hypotheses,
            validity,
            invalid=self.cost_invalid,
            grid=self.patch_grid,
            step=self.patch_step,
        )
        return self._contrast(cost)

    def _contrast(self, cost: torch.Tensor) -> torch.Tensor:
        """``(B, C, h, w)`` one cost's channels, as the update reads them (``cost_contrast``),
        followed by the vertex of its hypotheses (``cost_vertex``: ``C + 2`` channels)."""
        read = hypothesis_contrast(cost, self.cost_hypotheses) if self.cost_contrast else cost
        if not self.cost_vertex:
            return read
        return torch.cat([read, hypothesis_vertex(cost, self.cost_hypotheses)], dim=1)

    def _refine_poses(
        self,
        d_tgt: torch.Tensor,
        d_refs: torch.Tensor,
        inv: torch.Tensor,
        K: torch.Tensor,
        T: torch.Tensor,
    ) -> torch.Tensor:
        """VIO poses ``T (B, R, 4, 4)`` aligned photometrically with the initial depth.

        ``d_tgt (B, C, H, W)`` / ``d_refs (B, R, C, H, W)``: the unpacked patch channels at the
        working size, the grey image (``patch_grid="target"``) or the descriptors, whose centre
        channel (grey minus its 3x3 mean) is a band-pass image that ignores exposure.
        """
        if self.patch_grid == "reference":
            centre = PATCH_CHANNELS // 2
            d_tgt, d_refs = d_tgt[:, centre : centre + 1], d_refs[:, :, centre : centre + 1]
        rotation_deg, translation_m = self.pose_prior
        return refine_relative_poses(
            d_tgt,
            d_refs,
            inv.detach(),
            K,
            T,
            iterations=self.pose_refinement,
            prior_rotation_deg=rotation_deg,
            prior_translation_m=translation_m,
        )

    def _encode_depth(self, inv: torch.Tensor, ref: torch.Tensor | None) -> torch.Tensor:
        """Network encoding of inverse depth ``(B, 1, h, w)`` (``ref``: ``(B, 1, 1, 1)``)."""
        if ref is None:
            return (inv - self.ga_norm[0]) / self.ga_norm[1]
        return torch.log(inv / ref) / LOG_DEPTH_SCALE

    def _encode_scaffold(self, scaffold: torch.Tensor, raw: torch.Tensor | None) -> torch.Tensor:
        if self.scaffold_encoding == "minmax":
            return (scaffold.clamp(0.0, 1.0) - self.scaffold_norm[0]) / self.scaffold_norm[1]
        assert raw is not None
        return torch.log(raw.clamp(*RATIO_RANGE)) / LOG_RATIO_SCALE

    @staticmethod
    def _encode_image(image: torch.Tensor) -> torch.Tensor:
        """``(B, 3, h, w)`` RGB -> ``(B, 1, h, w)`` grey with zero mean, unit std per image."""
        grey = image.mean(dim=1, keepdim=True)
        mean = grey.mean(dim=(2, 3), keepdim=True)
        std = grey.std(dim=(2, 3), keepdim=True).clamp_min(1e-3)
        return (grey - mean) / std

    @staticmethod
    def _encode_knots(knots: torch.Tensor, work_hw: tuple[int, int]) -> list[torch.Tensor]:
        """Knot density (knots per working pixel) and mean knot log ratio, ``(B, 1, h, w)``."""
        mask = (knots > 0).to(knots.dtype)
        log_r = torch.log(knots.clamp(*RATIO_RANGE)) * mask
        scale = knots.shape[-2] * knots.shape[-1] / (work_hw[0] * work_hw[1])
        # Antialiased bilinear (a triangle filter) rather than "area": same counts on average,
        # and it exports to ONNX for any size ratio.
        density = resize(mask, work_hw, "bilinear").clamp_min(0.0)
        mean_log = resize(log_r, work_hw, "bilinear") / density.clamp_min(1e-6)
        mean_log = torch.where(density > 1e-6, mean_log, torch.zeros_like(mean_log))
        return [density * scale, mean_log / LOG_RATIO_SCALE]

    def _initial_scale(self, x: torch.Tensor) -> torch.Tensor:
        if self.init_scale == "relu":
            return torch.relu(1.0 + x)
        return torch.exp(2.0 * torch.tanh(0.5 * x))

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
        image: torch.Tensor | None = None,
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
            image: ``(B, 3, H, W)`` target RGB in [0, 1] (needed with ``context_image``).
            descriptors: with ``image_cost``, the target's ``(B, P, H_w, W_w)`` and the
                references' ``(B, R, P, H_w, W_w)`` patch channels unpacked
                (:meth:`encode_frames`); ``f_tgt`` / ``f_refs`` then hold the encoder's
                features only. ``None``: they are packed behind the features
                (:meth:`encode_images`).

        Returns:
            :class:`DepthPrediction` (see :meth:`forward`).
        """
        iters = self.iterations if iters is None else iters
        self._check_iters(iters)
        if self.context_image and image is None:
            raise ValueError("VIMDRefiner(context_image=True) needs the target image")
        if self.knot_inputs and knots is None:
            raise ValueError("VIMDRefiner(knot_inputs=True) needs knots (SparseAligner's map)")
        if self.needs_scaffold_raw and scaffold_raw is None:
            raise ValueError(
                "VIMDRefiner: scaffold_encoding='log' / init_base='scaffold' need scaffold_raw "
                "(the un-normalised scaffold of vimd.ops.alignment.SparseAligner)"
            )
        native_hw = (int(ga_inv.shape[-2]), int(ga_inv.shape[-1]))
        work_hw = self._work_hw(native_hw)
        lo, hi = self.inv_range
        ga_w = resize(ga_inv, work_hw, self.input_resize).clamp(lo, hi)
        raw_w = None
        if scaffold_raw is not None and self.needs_scaffold_raw:
            # Bilinear: the scaffold is piecewise linear, and bicubic would overshoot its knots.
            raw_w = resize(scaffold_raw.clamp(*RATIO_RANGE), work_hw, "bilinear")
        # Per-image reference of the log encoding: the geometric mean of the GA inverse depth.
        ref = None
        if self.depth_encoding == "log_mean":
            ref = torch.exp(torch.log(ga_w).mean(dim=(2, 3), keepdim=True))
        scaffold_in = resize(scaffold, work_hw, self.input_resize)
        planes = [self._encode_depth(ga_w, ref), self._encode_scaffold(scaffold_in, raw_w)]
        if self.knot_inputs:
            assert knots is not None
            planes += self._encode_knots(knots, work_hw)
        if self.context_image:
            assert image is not None
            planes.append(self._encode_image(self.prepare_image(image)))
        ctx_in = torch.cat(planes, dim=1)
        features, hidden, context = self.context(self._nhwc(ctx_in))
        out = self.init_head(features, work_hw)
        if self.init_base == "scaffold":
            assert scaffold_raw is not None and raw_w is not None
            base_native = (ga_inv * scaffold_raw).clamp(lo, hi)
            base_w = (ga_w * raw_w).clamp(lo, hi)
        else:
            base_native, base_w = ga_inv.clamp(lo, hi), ga_w
        z = (base_w * self._initial_scale(out[:, :1])).clamp(lo, hi)
        lowres = [z]
        log_vars = [out[:, 1:2]] if self.uncertainty else None

        if iters > 0:
            assert f_tgt is not None and f_refs is not None and T_ref_tgt is not None
            feat_hw = (int(f_tgt.shape[-2]), int(f_tgt.shape[-1]))
            K_feat = self.feature_intrinsics(K, native_hw, work_hw, feat_hw)
            K_work = scale_intrinsics(K, native_hw, work_hw)
            d_tgt = d_refs = None
            T_vio, aligned_images = T_ref_tgt, None
            if self.image_cost:
                c = self.feature_dim
                if descriptors is not None:
                    d_tgt, d_refs = descriptors
                else:  # unpacked once here, not in every iteration's cost
                    d_tgt = unpack_descriptors(f_tgt[:, c:])
                    d_refs = unpack_descriptors(f_refs[:, :, c:])
                if self.pose_refinement:
                    aligned_images = (d_tgt, d_refs)
                    T_ref_tgt = self._refine_poses(d_tgt, d_refs, z, K_work, T_vio)
                if self.patch_grid == "target":  # packed grey: the target's own patches
                    d_tgt = patch_descriptors(d_tgt)
                f_tgt, f_refs = f_tgt[:, :c], f_refs[:, :, :c]
            for i in range(iters):
                z_in = z.detach() if self.detach else z
                if self.pose_realign and i > 0 and aligned_images is not None:
                    # Aligned again from the VIO poses with the refined depth: the alignment
                    # trades translation against the depth it is given, and the refined depth
                    # is nearer the truth than the initial one.
                    T_ref_tgt = self._refine_poses(*aligned_images, z_in, K_work, T_vio)
                # area = mean over each 4x4 block: the feature pixel's footprint.
                z_feat = F.interpolate(z_in, size=feat_hw, mode="area")
                costs = []
                if self.feature_cost:
                    costs.append(self._multi_cost(f_tgt, f_refs, z_feat, K_feat, T_ref_tgt))
                if d_tgt is not None and d_refs is not None:
                    costs.append(self._image_cost(d_tgt, d_refs, z_in, K_work, T_ref_tgt))
                if self.cost_parallax:
                    # In working pixels: the patch cost's (and the image's) resolution.
                    scale = work_hw[1] / feat_hw[1]
                    costs.append(hypothesis_parallax(z_feat, K_feat, T_ref_tgt, scale))
                cost = costs[0] if len(costs) == 1 else torch.cat(costs, dim=1)
                z_feat_n = self._encode_depth(z_feat, ref)
                hidden, delta, log_var = self.update(hidden, context, z_feat_n, cost, work_hw)
                z = (z_in * delta).clamp(lo, hi)
                lowres.append(z)
                if log_vars is not None:
                    log_vars.append(log_var)

        every = self.training or self.upsample_intermediate
        idx = range(len(lowres)) if every else [len(lowres) - 1]
        if self.output_upsample == "scale":
            # The learned part is a smooth scale field: upsample it, keep the base's detail.
            native = [
                (base_native * self._scale_to_native(lowres[i] / base_w, native_hw)).clamp(lo, hi)
                for i in idx
            ]
        else:
            native = [self._to_native(lowres[i], native_hw).clamp(lo, hi) for i in idx]
        native_lv = (
            None if log_vars is None else [self._to_native(log_vars[i], native_hw) for i in idx]
        )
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

    @staticmethod
    def _scale_to_native(x: torch.Tensor, native_hw: tuple[int, int]) -> torch.Tensor:
        if tuple(x.shape[-2:]) == native_hw:
            return x
        return F.interpolate(x, size=native_hw, mode="bilinear", align_corners=False)

    @staticmethod
    def _to_native(x: torch.Tensor, native_hw: tuple[int, int]) -> torch.Tensor:
        if tuple(x.shape[-2:]) == native_hw:
            return x
        return F.interpolate(x, size=native_hw, mode="bicubic", align_corners=False)
