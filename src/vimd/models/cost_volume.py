"""Multi-view matching costs of the refiner: how well the references agree with a depth.

The arithmetic of :class:`vimd.models.cost.MultiViewCost`. Every cost warps reference data
into the target view with a candidate inverse depth and the relative poses
(:func:`vimd.ops.geometry.warp`) and compares it with the target's own, as ``1 - cos``:

* :func:`feature_cost` - learned stride-4 features (the paper's cosine cost).
* :func:`patch_cost_volume` - zero-mean 3x3 grey patches at the *working* resolution, each
  reference's own patches warped, pooled to the feature cells: at small working sizes a 10 %
  depth error moves a pixel by less than a stride-4 feature pixel, which the patches still
  resolve.

``*_volume`` evaluate a cost at several inverse-depth factors ("hypotheses"), so the update
block sees in which direction the match improves. What an invalid warp (outside the reference
or behind it) costs is ``invalid``:

* ``zero`` (the paper's code): ``mean_r cost * valid``, an invalid reference costs 0;
  ``validity`` appends the fraction of valid references so that 0 is not read as a perfect
  match. But that fraction is the current depth's only, and a hypothesis whose warp leaves the
  reference is still *cheaper* than one that stays inside: near the image border, and for near
  surfaces under a wide field of view or a large baseline, the update is pulled towards the
  hypothesis that looks least.
* ``consistent``: a reference counts for a pixel only where its warp is valid at *every*
  hypothesis, and each hypothesis's cost is the mean over those references; where none is
  left, the cost of two unrelated views (:data:`NEUTRAL_COST`: ``1 - cos`` of uncorrelated
  descriptors is 1 in expectation), so a hypothesis without evidence is neither better nor
  worse than any other. Every hypothesis of a pixel is then judged by the same views, so
  leaving a reference's image neither helps nor hurts a hypothesis; the validity channel is
  the fraction of references that count.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F

from vimd.ops.geometry import reprojection, sample_reprojected

InvalidCost = Literal["zero", "consistent"]

# Stride of the feature maps, and the channels of one grey-patch descriptor (3x3).
FEATURE_STRIDE = 4
PATCH_CHANNELS = 9
# F.normalize's floor on a vector norm.
_NORM_EPS = 1e-12
# E[1 - cos] of two uncorrelated descriptors: the cost of a view without evidence.
NEUTRAL_COST = 1.0


def mean_over_references(
    cost: torch.Tensor, valid: torch.Tensor, invalid: InvalidCost = "zero"
) -> torch.Tensor:
    """``(B, R, C, h, w)`` per-reference costs, ``(B, R, 1, h, w)`` validity -> ``(B, C, h, w)``.

    ``zero``: ``mean_r cost * valid``; ``consistent`` (``valid``: the validity at every
    hypothesis): the mean over valid references, :data:`NEUTRAL_COST` where none is valid.
    """
    valid = valid.to(cost.dtype)
    if invalid == "zero":
        return (cost * valid).mean(dim=1)
    n_valid = valid.sum(dim=1)
    mean = (cost * valid).sum(dim=1) / n_valid.clamp_min(1.0)
    return torch.where(n_valid > 0, mean, torch.full_like(mean, NEUTRAL_COST))


def no_reference_cost(
    like: torch.Tensor, n_cost: int, validity: bool, invalid: InvalidCost, hw: tuple[int, int]
) -> torch.Tensor:
    """``(B, n_cost [+ 1], h, w)`` cost of a target without references (a stream's first
    frame): what an invalid warp costs, and validity 0."""
    empty = like.new_zeros(like.shape[0], n_cost + int(validity), *hw)
    if invalid != "zero":
        empty[:, :n_cost] = NEUTRAL_COST
    return empty


def cosine_similarity(a: torch.Tensor, b: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """``<a, b> / (max(|a|, eps) max(|b|, eps))`` along ``dim``, kept as a size-1 dim.

    Equals ``(F.normalize(a, dim=dim) * F.normalize(b, dim=dim)).sum(dim, keepdim=True)`` to
    float rounding, but reduces with sums of squares: a norm over the channel dimension of an
    NCHW tensor takes a slow strided path on the CPU.
    """
    dot = (a * b).sum(dim, keepdim=True)
    # Two rsqrt, not rsqrt(sq_a * sq_b): the product of two floored squares (1e-48) underflows
    # float32 to 0, and a textureless patch then gives 0 * inf = NaN.
    return dot * inverse_norm(a, dim) * inverse_norm(b, dim)


def inverse_norm(x: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """``1 / max(|x|, eps)`` along ``dim``, kept as a size-1 dim (sums of squares, see
    :func:`cosine_similarity`)."""
    return torch.rsqrt((x * x).sum(dim, keepdim=True).clamp_min(_NORM_EPS**2))


def dot_and_square(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``<a, b>`` and ``<b, b>`` over dim 2 of ``(B, 1 | R, C, H, W)`` and ``(B, R, C, H, W)``,
    each ``(B, R, 1, H, W)``.

    The same sums as ``(a * b).sum(2, keepdim=True)`` and ``(b * b).sum(2, keepdim=True)`` to
    float rounding, accumulated one channel plane at a time: a reduction over the channels of a
    few-channel NCHW tensor is strided on the CPU, and the broadcast product materialises a
    tensor as large as ``b``.
    """
    dot = a[:, :, :1] * b[:, :, :1]
    square = b[:, :, :1].square()
    for c in range(1, b.shape[2]):
        plane = b[:, :, c : c + 1]
        dot = torch.addcmul(dot, a[:, :, c : c + 1], plane)
        square = torch.addcmul(square, plane, plane)
    return dot, square


def unit_vectors(x: torch.Tensor, dim: int = 1) -> torch.Tensor:
    """``x / max(|x|, eps)`` along ``dim``: ``cosine_similarity(a, b)`` is
    ``(unit_vectors(a) * b).sum(dim) * inverse_norm(b)``."""
    return x * inverse_norm(x, dim)


def patch_descriptors(images: torch.Tensor) -> torch.Tensor:
    """``(N, C, H, W)`` RGB (or grey, ``C = 1``) -> ``(N, 9, H, W)`` zero-mean 3x3 grey patches.

    With the cosine cost they compare local texture, not absolute intensity, so exposure changes
    between views do not read as a mismatch.
    """
    grey = images.mean(dim=1, keepdim=True)
    # Nine shifted views of the padded image: elementwise, so the values do not depend on a
    # convolution backend's kernel choice (a oneDNN conv gave a resumed training other weights
    # than an uninterrupted one in the same process; tests/test_faults.py).
    h, w = grey.shape[-2:]
    padded = F.pad(grey, (1, 1, 1, 1), mode="replicate")
    patches = torch.cat([padded[..., i : i + h, j : j + w] for i in range(3) for j in range(3)], 1)
    return patches - patches.mean(dim=1, keepdim=True)


def unpack_descriptors(packed: torch.Tensor, stride: int = FEATURE_STRIDE) -> torch.Tensor:
    """``(..., 9 * stride^2, h, w)`` space-to-depth packed descriptors -> ``(..., 9, H, W)``."""
    lead = packed.shape[:-3]
    return F.pixel_shuffle(packed.flatten(0, -4), stride).unflatten(0, lead)


def _reprojection(
    K: torch.Tensor, T: torch.Tensor, refs: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`vimd.ops.geometry.reprojection` of ``K (B, 3, 3)`` and ``T (B, R, 4, 4)`` for the
    ``B * R`` flattened references ``refs (B, R, C, h, w)``."""
    r = refs.shape[1]
    return reprojection(K.repeat_interleave(r, 0).to(refs.dtype), T.flatten(0, 1), refs.shape[-2:])


def centre_hypothesis(hypotheses: Sequence[float]) -> int:
    """Index of the hypothesis closest to the current depth (factor 1)."""
    return min(range(len(hypotheses)), key=lambda i: abs(hypotheses[i] - 1.0))


def feature_cost(
    f_tgt: torch.Tensor,
    f_refs: torch.Tensor,
    inv_depth: torch.Tensor,
    K: torch.Tensor,
    T: torch.Tensor,
    validity: bool = False,
    invalid: InvalidCost = "zero",
    reprojected: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Cosine matching cost of one inverse depth, averaged over references.

    Args:
        f_tgt: ``(B, C, h, w)`` target features.
        f_refs: ``(B, R, C, h, w)`` reference features.
        inv_depth: ``(B, 1, h, w)`` inverse depth at feature resolution.
        K: ``(B, 3, 3)`` intrinsics at feature resolution.
        T: ``(B, R, 4, 4)`` target-to-reference poses.
        validity: append the fraction of references whose warp is valid.
        invalid: what an invalid warp costs (module docstring).
        reprojected: ``(rays, offset)`` of ``K`` and ``T`` for the flattened references
            (:func:`vimd.ops.geometry.reprojection`), when the caller evaluates several depths
            with the same poses (``None``: computed here).

    Returns:
        ``(B, 1, h, w)`` cosine cost ``mean_r (1 - cos) * valid`` in [0, 2]; with ``validity``
        one more channel.
    """
    h, w = f_tgt.shape[-2:]
    if f_refs.shape[1] == 0:  # first frame of a stream: no evidence; the invalid-mask value
        return no_reference_cost(f_tgt, 1, validity, invalid, (h, w))
    cost, valid = feature_cost_per_reference(f_tgt, f_refs, inv_depth, K, T, reprojected)
    mean = mean_over_references(cost, valid, invalid)
    if validity:
        return torch.cat([mean, valid.to(cost.dtype).mean(dim=1)], dim=1)
    return mean


def feature_cost_per_reference(
    f_tgt: torch.Tensor,
    f_refs: torch.Tensor,
    inv_depth: torch.Tensor,
    K: torch.Tensor,
    T: torch.Tensor,
    reprojected: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`feature_cost` before the mean over references (arguments as there): ``(B, R, 1,
    h, w)`` costs and ``(B, R, 1, h, w)`` 0/1 validity."""
    b, r = f_refs.shape[:2]
    rays, offset = _reprojection(K, T, f_refs) if reprojected is None else reprojected
    warped, valid = sample_reprojected(
        f_refs.flatten(0, 1), rays, offset, inv_depth.repeat_interleave(r, 0)
    )
    warped = warped.unflatten(0, (b, r))
    cost = 1.0 - cosine_similarity(f_tgt[:, None], warped, dim=2)
    return cost, valid.unflatten(0, (b, r))


def seen_at_every_hypothesis(valid: Sequence[torch.Tensor]) -> torch.Tensor:
    """Per-hypothesis ``(B, R, 1, h, w)`` validities -> where a reference is valid at all of
    them (the references that count with ``invalid="consistent"``)."""
    seen = valid[0]
    for v in valid[1:]:
        seen = torch.minimum(seen, v)
    return seen


def feature_cost_volume(
    f_tgt: torch.Tensor,
    f_refs: torch.Tensor,
    inv_depth: torch.Tensor,
    K: torch.Tensor,
    T: torch.Tensor,
    hypotheses: Sequence[float] = (1.0,),
    validity: bool = False,
    invalid: InvalidCost = "zero",
) -> torch.Tensor:
    """:func:`feature_cost` at every inverse-depth factor of ``hypotheses`` (shapes as there),
    the costs concatenated; with ``validity`` one channel, that of the current depth."""
    # The poses are the same for every hypothesis: one reprojection serves them all.
    shared = _reprojection(K, T, f_refs) if f_refs.shape[1] else None
    if invalid == "consistent" and shared is not None:
        per_ref = [
            feature_cost_per_reference(f_tgt, f_refs, inv_depth * f, K, T, shared)
            for f in hypotheses
        ]
        seen = seen_at_every_hypothesis([v for _, v in per_ref])
        means = [mean_over_references(c, seen, invalid) for c, _ in per_ref]
        if validity:
            means.append(seen.to(means[0].dtype).mean(dim=1))
        return torch.cat(means, dim=1)
    costs = [
        feature_cost(f_tgt, f_refs, inv_depth * f, K, T, validity, invalid, shared)
        for f in hypotheses
    ]
    if len(costs) == 1:
        return costs[0]
    if not validity:
        return torch.cat(costs, dim=1)
    centre = centre_hypothesis(hypotheses)
    return torch.cat([c[:, :-1] for c in costs] + [costs[centre][:, -1:]], dim=1)


def patch_cost_volume(
    d_tgt: torch.Tensor,
    d_refs: torch.Tensor,
    inv_depth: torch.Tensor,
    K: torch.Tensor,
    T: torch.Tensor,
    hypotheses: Sequence[float] = (1.0,),
    validity: bool = False,
    stride: int = FEATURE_STRIDE,
    invalid: InvalidCost = "zero",
    step: int = 1,
) -> torch.Tensor:
    """Patch cost at the working resolution, one channel per hypothesis, per feature cell.

    Args:
        d_tgt: ``(B, 9, H, W)`` the target's descriptors (:func:`patch_descriptors`) at the
            working resolution.
        d_refs: ``(B, R, 9, H, W)`` the references' descriptors.
        inv_depth: ``(B, 1, H, W)`` inverse depth at the working resolution.
        K: ``(B, 3, 3)`` intrinsics at the working resolution.
        T: ``(B, R, 4, 4)`` target-to-reference poses.
        hypotheses: inverse-depth factors.
        validity: append the valid fraction at the hypothesis closest to 1, per cell (with
            ``consistent``: of the references valid at every hypothesis).
        stride: the feature cell (``H`` and ``W`` are multiples of it).
        invalid: what an invalid warp costs (module docstring).
        step: the cost is evaluated at every ``step``-th pixel of a cell in each direction
            (``step`` divides ``stride``): at 2 the 3x3 patches of the four pixels still cover
            the 4x4 cell, at a quarter of the warps.

    Returns:
        ``(B, len(hypotheses) [+ 1], H / stride, W / stride)``: the mean of
        ``mean_r (1 - cos) * valid`` (``zero``) over each feature cell's evaluated pixels.
    """
    if step < 1 or stride % step:
        raise ValueError(f"patch_cost_volume: step={step} must divide stride={stride}")
    b, r = d_refs.shape[:2]
    h, w = d_tgt.shape[-2] // stride, d_tgt.shape[-1] // stride
    if r == 0:
        return no_reference_cost(d_tgt, len(hypotheses), validity, invalid, (h, w))
    centre = centre_hypothesis(hypotheses)
    # Shared by every hypothesis: the reprojection's depth-independent part and the target's
    # unit descriptors (normalising them once halves the per-hypothesis passes over 9 channels).
    rays, offset = _reprojection(K, T, d_refs)
    if step > 1:
        # The evaluated pixels: (step - 1) // 2 + k * step in each direction of every cell.
        first = (step - 1) // 2
        rays = rays.unflatten(2, d_tgt.shape[-2:])[..., first::step, first::step].flatten(2, 3)
        d_tgt = d_tgt[..., first::step, first::step]
        inv_depth = inv_depth[..., first::step, first::step]
    pool = stride // step
    unit_tgt = unit_vectors(d_tgt)[:, None]
    d_refs = d_refs.flatten(0, 1)
    costs, centre_valid = [], None
    per_ref: list[tuple[torch.Tensor, torch.Tensor]] = []
    for i, factor in enumerate(hypotheses):
        warped, valid = sample_reprojected(
            d_refs, rays, offset, (inv_depth * factor).repeat_interleave(r, 0)
        )
        warped = warped.unflatten(0, (b, r))
        dot, square = dot_and_square(unit_tgt, warped)
        sim = dot * torch.rsqrt(square.clamp_min(_NORM_EPS**2))
        valid = valid.unflatten(0, (b, r))
        if invalid == "consistent":  # reduced once every hypothesis's validity is known
            per_ref.append((1.0 - sim, valid))
            continue
        cost = mean_over_references(1.0 - sim, valid, invalid)
        costs.append(F.avg_pool2d(cost, pool))
        if validity and i == centre:
            centre_valid = F.avg_pool2d(valid.mean(dim=1), pool)
    if per_ref:
        seen = seen_at_every_hypothesis([v for _, v in per_ref])
        costs = [F.avg_pool2d(mean_over_references(c, seen, invalid), pool) for c, _ in per_ref]
        if validity:
            centre_valid = F.avg_pool2d(seen.mean(dim=1), pool)
    if centre_valid is not None:
        costs.append(centre_valid)
    return torch.cat(costs, dim=1)


def hypothesis_contrast(cost: torch.Tensor, hypotheses: Sequence[float]) -> torch.Tensor:
    """Hypothesis channels re-expressed as the centre's cost and each other's difference from it.

    A linear, invertible change of basis: ``[c_centre, c_i - c_centre for i != centre]``, then
    the channels after the hypotheses (validity, ...) unchanged. Cosine costs of zero-mean
    patches share a level set by the texture that is much larger than the differences between
    hypotheses, which are what says in which direction the match improves.

    Args:
        cost: ``(B, C, h, w)`` whose first ``len(hypotheses)`` channels are one per hypothesis.
        hypotheses: the inverse-depth factors; the centre is the one closest to 1.

    Returns:
        ``(B, C, h, w)``.
    """
    n_hypotheses, centre = len(hypotheses), centre_hypothesis(hypotheses)
    if not 0 < n_hypotheses <= cost.shape[1]:
        raise ValueError(
            f"hypothesis_contrast: {n_hypotheses} hypotheses for a cost with {cost.shape[1]} "
            "channels"
        )
    level = cost[:, centre : centre + 1]
    others = [i for i in range(n_hypotheses) if i != centre]
    parts = [level]
    if others:
        parts.append(cost[:, others] - level)
    if n_hypotheses < cost.shape[1]:
        parts.append(cost[:, n_hypotheses:])
    return torch.cat(parts, dim=1)


# Bounds of hypothesis_vertex: the smallest curvature its Newton step divides by (cost per
# (log inverse depth)^2; a cell's cost changes by ~0.02 over one 10 % step where the cost
# resolves depth, a curvature of ~4), and the largest step, in spans of the hypotheses.
VERTEX_MIN_CURVATURE = 0.5
VERTEX_MAX_SPANS = 2.0


def vertex_hypotheses(hypotheses: Sequence[float]) -> tuple[int, int, int]:
    """Indices of the centre hypothesis and its nearest neighbours below and above it, as
    ``(below, centre, above)``, for :func:`hypothesis_vertex` (``ValueError`` without both)."""
    centre = centre_hypothesis(hypotheses)
    order = sorted(range(len(hypotheses)), key=lambda i: hypotheses[i])
    k = order.index(centre)
    if k == 0 or k == len(hypotheses) - 1:
        raise ValueError(
            f"hypothesis_vertex: hypotheses {list(hypotheses)} need a factor either side "
            f"of the centre {hypotheses[centre]}"
        )
    return order[k - 1], centre, order[k + 1]


def hypothesis_vertex(cost: torch.Tensor, hypotheses: Sequence[float]) -> torch.Tensor:
    """Where a parabola through the centre hypothesis and its two neighbours has its minimum.

    A cost's differences between hypotheses say which way the match improves, but how far
    depends on the texture (the cost's level and curvature), the parallax (how many pixels a
    10 % change moves a match: baseline, depth, focal length) and the working size, so an update
    that learned to read them in one world misreads them under another field of view or
    texture. The vertex of the parabola through the three costs, in log inverse depth, is the
    sub-hypothesis step a matcher would take (a Newton step), and it is free of all three: it
    keeps its meaning wherever the cost is locally quadratic. Its reliability is the curvature,
    returned with it.

    Newton step ``-slope / max(curvature, VERTEX_MIN_CURVATURE)`` from the centre, where slope
    and curvature are those of the parabola at the centre; with no minimum between the
    neighbours (flat or concave) that is a bounded step towards the lower neighbour; at most
    ``VERTEX_MAX_SPANS`` spans either way.

    Args:
        cost: ``(B, C, h, w)`` whose first ``len(hypotheses)`` channels are one per hypothesis.
        hypotheses: inverse-depth factors, with at least one either side of the centre (the one
            closest to 1).

    Returns:
        ``(B, 2, h, w)``: the step in spans (one span: the mean log distance from the centre to
        its neighbours, so +1 is ~ the next larger factor) and the curvature times a span
        squared (for even spacing ``c_- + c_+ - 2 c_0``, cost units).
    """
    if len(hypotheses) > cost.shape[1]:
        raise ValueError(
            f"hypothesis_vertex: {len(hypotheses)} hypotheses for a cost with {cost.shape[1]} "
            "channels"
        )
    lo, centre, hi = vertex_hypotheses(hypotheses)
    x_lo, x_c, x_hi = (math.log(hypotheses[i]) for i in (lo, centre, hi))
    h_lo, h_hi = x_c - x_lo, x_hi - x_c
    span = 0.5 * (h_lo + h_hi)
    y_lo, y_c, y_hi = cost[:, lo : lo + 1], cost[:, centre : centre + 1], cost[:, hi : hi + 1]
    right, left = (y_hi - y_c) / h_hi, (y_c - y_lo) / h_lo
    # The parabola's derivative at the centre and its (constant) second derivative.
    slope = (right * h_lo + left * h_hi) / (h_lo + h_hi)
    curvature = 2.0 * (right - left) / (h_lo + h_hi)
    step = -slope / curvature.clamp_min(VERTEX_MIN_CURVATURE) / span
    step = step.clamp(-VERTEX_MAX_SPANS, VERTEX_MAX_SPANS)
    return torch.cat([step, curvature * span**2], dim=1)
