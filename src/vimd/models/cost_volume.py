"""Multi-view matching costs of the refiner: how well the references agree with a depth.

Every cost warps reference data into the target view with a candidate inverse depth and the
relative poses (:func:`vimd.ops.geometry.warp`) and compares it with the target's own:

* :func:`feature_cost` - learned stride-4 features (the paper's cosine cost, or ``sqdiff``).
* :func:`patch_cost_volume` - zero-mean 3x3 grey patches at the *working* resolution, pooled
  to the feature cells: at small working sizes a 10 % depth error moves a pixel by less than a
  stride-4 feature pixel, which the patches still resolve.

``*_volume`` evaluate a cost at several inverse-depth factors ("hypotheses"), so the update
block sees in which direction the match improves. An invalid warp (outside the reference or
behind it) costs 0; ``validity`` appends the fraction of valid references so that 0 is not read
as a perfect match.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F

from vimd.ops.geometry import warp

CostKind = Literal["cosine", "sqdiff"]

# Stride of the feature maps, and the channels of one grey-patch descriptor (3x3).
FEATURE_STRIDE = 4
PATCH_CHANNELS = 9


def patch_descriptors(images: torch.Tensor) -> torch.Tensor:
    """``(N, 3, H, W)`` RGB -> ``(N, 9, H, W)`` zero-mean 3x3 grey patches (brightness-invariant).

    With the cosine cost they compare local texture, not absolute intensity, so exposure changes
    between views do not read as a mismatch.
    """
    grey = images.mean(dim=1, keepdim=True)
    patches = F.unfold(F.pad(grey, (1, 1, 1, 1), mode="replicate"), 3)
    patches = patches.unflatten(2, tuple(grey.shape[-2:]))
    return patches - patches.mean(dim=1, keepdim=True)


def _centre(hypotheses: Sequence[float]) -> int:
    """Index of the hypothesis closest to the current depth (factor 1)."""
    return min(range(len(hypotheses)), key=lambda i: abs(hypotheses[i] - 1.0))


def feature_cost(
    f_tgt: torch.Tensor,
    f_refs: torch.Tensor,
    inv_depth: torch.Tensor,
    K: torch.Tensor,
    T: torch.Tensor,
    kind: CostKind = "cosine",
    validity: bool = False,
) -> torch.Tensor:
    """Matching cost of one inverse depth, averaged over references.

    Args:
        f_tgt: ``(B, C, h, w)`` target features.
        f_refs: ``(B, R, C, h, w)`` reference features.
        inv_depth: ``(B, 1, h, w)`` inverse depth at feature resolution.
        K: ``(B, 3, 3)`` intrinsics at feature resolution.
        T: ``(B, R, 4, 4)`` target-to-reference poses.
        kind: ``cosine`` (one channel) or ``sqdiff`` (one per feature channel).
        validity: append the fraction of references whose warp is valid.

    Returns:
        ``(B, 1, h, w)`` cosine cost ``mean_r (1 - cos) * valid`` in [0, 2], or
        ``(B, C, h, w)`` ``mean_r (F_t - F_r->t)^2 * valid`` for ``sqdiff``; with ``validity`` one
        more channel.
    """
    b, r = f_refs.shape[:2]
    c, h, w = f_tgt.shape[1:]
    out_c = 1 if kind == "cosine" else c
    if r == 0:  # first frame of a stream: no evidence; the invalid-mask value of the cost
        return f_tgt.new_zeros(b, out_c + int(validity), h, w)
    warped, valid = warp(
        f_refs.flatten(0, 1),
        inv_depth.repeat_interleave(r, 0),
        K.repeat_interleave(r, 0),
        T.flatten(0, 1).to(f_tgt.dtype),
    )
    warped = warped.unflatten(0, (b, r))
    valid = valid.unflatten(0, (b, r))
    if kind == "cosine":
        sim = (F.normalize(f_tgt, dim=1)[:, None] * F.normalize(warped, dim=2)).sum(2, keepdim=True)
        cost = (1.0 - sim) * valid
    else:
        cost = (f_tgt[:, None] - warped).square() * valid
    if validity:
        return torch.cat([cost.mean(dim=1), valid.to(cost.dtype).mean(dim=1)], dim=1)
    return cost.mean(dim=1)


def feature_cost_volume(
    f_tgt: torch.Tensor,
    f_refs: torch.Tensor,
    inv_depth: torch.Tensor,
    K: torch.Tensor,
    T: torch.Tensor,
    hypotheses: Sequence[float] = (1.0,),
    kind: CostKind = "cosine",
    validity: bool = False,
) -> torch.Tensor:
    """:func:`feature_cost` at every inverse-depth factor of ``hypotheses`` (shapes as there),
    the costs concatenated; with ``validity`` one channel, that of the current depth."""
    if tuple(hypotheses) == (1.0,):
        return feature_cost(f_tgt, f_refs, inv_depth, K, T, kind, validity)
    costs = [feature_cost(f_tgt, f_refs, inv_depth * f, K, T, kind, validity) for f in hypotheses]
    if not validity:
        return torch.cat(costs, dim=1)
    centre = _centre(hypotheses)
    return torch.cat([c[:, :-1] for c in costs] + [costs[centre][:, -1:]], dim=1)


def patch_cost_volume(
    packed_tgt: torch.Tensor,
    packed_refs: torch.Tensor,
    inv_depth: torch.Tensor,
    K: torch.Tensor,
    T: torch.Tensor,
    hypotheses: Sequence[float] = (1.0,),
    validity: bool = False,
    stride: int = FEATURE_STRIDE,
) -> torch.Tensor:
    """Patch cost at the working resolution, one channel per hypothesis, per feature cell.

    Args:
        packed_tgt: ``(B, 9 * stride^2, h, w)`` the target's descriptors
            (:func:`patch_descriptors`), space-to-depth packed per feature cell.
        packed_refs: ``(B, R, 9 * stride^2, h, w)``.
        inv_depth: ``(B, 1, h * stride, w * stride)`` inverse depth at the working resolution.
        K: ``(B, 3, 3)`` intrinsics at the working resolution.
        T: ``(B, R, 4, 4)`` target-to-reference poses.
        hypotheses: inverse-depth factors.
        validity: append the valid fraction at the hypothesis closest to 1, per cell.

    Returns:
        ``(B, len(hypotheses) [+ 1], h, w)``: the mean of ``mean_r (1 - cos) * valid`` over
        each feature cell.
    """
    b, r = packed_refs.shape[:2]
    h, w = packed_tgt.shape[-2:]
    if r == 0:
        return packed_tgt.new_zeros(b, len(hypotheses) + int(validity), h, w)
    d_tgt = F.normalize(F.pixel_shuffle(packed_tgt, stride), dim=1)
    d_refs = F.pixel_shuffle(packed_refs.flatten(0, 1), stride)
    centre = _centre(hypotheses)
    costs, centre_valid = [], None
    for i, factor in enumerate(hypotheses):
        warped, valid = warp(
            d_refs,
            (inv_depth * factor).repeat_interleave(r, 0),
            K.repeat_interleave(r, 0),
            T.flatten(0, 1).to(d_refs.dtype),
        )
        sim = (d_tgt.repeat_interleave(r, 0) * F.normalize(warped, dim=1)).sum(1, keepdim=True)
        cost = ((1.0 - sim) * valid).unflatten(0, (b, r)).mean(dim=1)
        costs.append(F.avg_pool2d(cost, stride))
        if validity and i == centre:
            centre_valid = F.avg_pool2d(valid.unflatten(0, (b, r)).mean(dim=1), stride)
    if centre_valid is not None:
        costs.append(centre_valid)
    return torch.cat(costs, dim=1)
