"""Global alignment (GA): metric scale and shift of a relative inverse-depth map (docs/sml.md §5.3).

A monocular network predicts inverse depth up to an unknown affine map. GA fits, per image,
``s * rel_inv + t ~ 1 / sparse_depth`` over the valid sparse points by closed-form least
squares (2x2 normal equations, float64), applies it to every pixel and clamps the result to
``[1 / max_depth, 1 / min_depth]``.

Points used by the fit: ``valid`` and ``min_depth < sparse_depth < max_depth`` (open interval,
VI-Depth's rule) and finite. By default the output clamp uses the same depth range; pass
``clamp_depth=(0.1, 8.0)`` with ``min_depth=0.2, max_depth=5.0`` for VI-Depth's evaluation
protocol, where the sparse range and the prediction range differ.

Fallbacks, reported per sample as a fit code (documented behaviour):

* :data:`FIT_AFFINE` (0): at least 2 points, a non-singular system and a positive scale;
* :data:`FIT_SCALE` (1): otherwise a scale-only fit ``s = sum(x y) / sum(x^2)``, ``t = 0``
  (at least 1 point with ``x != 0`` and a positive scale), which keeps the ordering of depths;
* :data:`FIT_IDENTITY` (2): otherwise ``s = 1, t = 0`` (no usable point): the relative map is
  taken as metric inverse depth, then clamped.

VI-Depth sets both parameters to 0 when its determinant is not positive, which yields a
constant map at the clamp; the scale-only fit keeps the prediction's structure instead.

:func:`robust_global_align` fits the same model with Huber IRLS or RANSAC so that gross
outliers (wrong VIO points) do not bias it; its fallbacks are the same.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import torch

from vimd.ops.scaffold import scale_scaffold

FIT_AFFINE = 0
FIT_SCALE = 1
FIT_IDENTITY = 2

# Relative determinant below which the 2x2 normal equations count as singular (all points at
# one relative depth cannot determine scale and shift apart).
SINGULAR_TOL = 1e-10


def _check_inputs(rel_inv: torch.Tensor, sparse_depth: torch.Tensor, valid: torch.Tensor) -> None:
    """Shapes ``(B, 1, H, W)`` alike and a finite relative map, else a clear error."""
    if rel_inv.ndim != 4 or rel_inv.shape[1] != 1:
        raise ValueError(f"rel_inv must be (B, 1, H, W), got {tuple(rel_inv.shape)}")
    for name, t in (("sparse_depth", sparse_depth), ("valid", valid)):
        if t.shape != rel_inv.shape:
            raise ValueError(
                f"{name} has shape {tuple(t.shape)}, expected {tuple(rel_inv.shape)} like rel_inv"
            )
    if not torch.isfinite(rel_inv).all():
        bad = int((~torch.isfinite(rel_inv)).sum())
        raise ValueError(f"rel_inv has {bad} non-finite values (NaN/inf); the backbone diverged")


def fit_points(
    rel_inv: torch.Tensor,
    sparse_depth: torch.Tensor,
    valid: torch.Tensor,
    min_depth: float = 0.1,
    max_depth: float = 8.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The fit's data per sample, flattened: ``x`` relative inverse depth, ``y`` metric inverse
    depth and the mask of points used (see the module docstring), all ``(B, H*W)`` float64."""
    bsz = rel_inv.shape[0]
    x = rel_inv.detach().reshape(bsz, -1).double()
    depth = sparse_depth.detach().reshape(bsz, -1).double()
    mask = valid.reshape(bsz, -1).bool() & torch.isfinite(depth)
    mask &= (depth > min_depth) & (depth < max_depth)
    y = torch.where(mask, 1.0 / depth.clamp_min(1e-12), torch.zeros_like(depth))
    return x, y, mask


def weighted_fit(
    x: torch.Tensor, y: torch.Tensor, w: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weighted least squares of ``s x + t ~ y`` per row, with the documented fallbacks.

    Args:
        x, y: ``(B, N)`` float64 data.
        w: ``(B, N)`` non-negative weights (0 excludes a point; a 0/1 mask gives plain LS).

    Returns:
        ``scale (B,)``, ``shift (B,)`` float64 and ``fit (B,)`` int64 codes.
    """
    w = w.double()
    n_pts = (w > 0).sum(dim=1)
    sw = w.sum(dim=1)
    sx = (w * x).sum(dim=1)
    sy = (w * y).sum(dim=1)
    sxx = (w * x * x).sum(dim=1)
    sxy = (w * x * y).sum(dim=1)
    det = sw * sxx - sx * sx
    safe_det = torch.where(det != 0, det, torch.ones_like(det))
    s_aff = (sw * sxy - sx * sy) / safe_det
    t_aff = (sxx * sy - sx * sxy) / safe_det
    # det is n^2 times the weighted variance of x: compare it with the scale of sum(w x^2).
    affine_ok = (n_pts >= 2) & (det > SINGULAR_TOL * sw * sxx) & (s_aff > 0)
    affine_ok &= torch.isfinite(s_aff) & torch.isfinite(t_aff)
    s_sc = sxy / torch.where(sxx > 0, sxx, torch.ones_like(sxx))
    scale_ok = (n_pts >= 1) & (sxx > 0) & (s_sc > 0) & torch.isfinite(s_sc)
    scale = torch.where(affine_ok, s_aff, torch.where(scale_ok, s_sc, torch.ones_like(s_sc)))
    shift = torch.where(affine_ok, t_aff, torch.zeros_like(t_aff))
    fit = torch.full_like(n_pts, FIT_IDENTITY)
    fit = torch.where(scale_ok, torch.full_like(fit, FIT_SCALE), fit)
    fit = torch.where(affine_ok, torch.full_like(fit, FIT_AFFINE), fit)
    return scale, shift, fit


def apply_alignment(
    rel_inv: torch.Tensor,
    scale: torch.Tensor,
    shift: torch.Tensor,
    min_depth: float = 0.1,
    max_depth: float = 8.0,
) -> torch.Tensor:
    """``clamp(scale * rel_inv + shift, 1 / max_depth, 1 / min_depth)``.

    Args:
        rel_inv: ``(B, 1, H, W)``; scale, shift: ``(B,)``.

    Returns:
        ``(B, 1, H, W)`` metric inverse depth (1/m) in ``rel_inv``'s dtype.
    """
    s = scale.to(rel_inv.dtype).view(-1, 1, 1, 1)
    t = shift.to(rel_inv.dtype).view(-1, 1, 1, 1)
    return (s * rel_inv + t).clamp(1.0 / max_depth, 1.0 / min_depth)


class GlobalAlignment(NamedTuple):
    """Result of :func:`global_align` / :func:`robust_global_align`.

    ``aligned (B, 1, H, W)`` the clamped aligned inverse depth; ``scale``/``shift (B,)`` in the
    input's dtype; ``fit (B,)`` int64 (:data:`FIT_AFFINE`, :data:`FIT_SCALE`,
    :data:`FIT_IDENTITY`).
    """

    aligned: torch.Tensor
    scale: torch.Tensor
    shift: torch.Tensor
    fit: torch.Tensor


def _finish(
    rel_inv: torch.Tensor,
    scale: torch.Tensor,
    shift: torch.Tensor,
    fit: torch.Tensor,
    clamp: tuple[float, float],
) -> GlobalAlignment:
    aligned = apply_alignment(rel_inv, scale, shift, *clamp)
    return GlobalAlignment(aligned, scale.to(rel_inv.dtype), shift.to(rel_inv.dtype), fit)


def global_align(
    rel_inv: torch.Tensor,
    sparse_depth: torch.Tensor,
    valid: torch.Tensor,
    min_depth: float = 0.1,
    max_depth: float = 8.0,
    *,
    clamp_depth: tuple[float, float] | None = None,
) -> GlobalAlignment:
    """Closed-form least-squares scale and shift in inverse depth, per sample.

    Args:
        rel_inv: ``(B, 1, H, W)`` relative inverse depth (the backbone's output).
        sparse_depth: ``(B, 1, H, W)`` sparse metric depth (m), 0 where no point.
        valid: ``(B, 1, H, W)`` bool validity of the sparse points.
        min_depth, max_depth: open depth interval (m) of the points used in the fit, and the
            output clamp unless ``clamp_depth`` is given.
        clamp_depth: ``(min, max)`` depth (m) of the output clamp.

    Returns:
        :class:`GlobalAlignment`: ``aligned (B, 1, H, W)`` clamped to ``[1 / max, 1 / min]``,
        ``scale``, ``shift`` and ``fit``, each ``(B,)``. The fit is not
        differentiated through (the parameters are computed from detached inputs), but
        ``aligned_inv`` is differentiable with respect to ``rel_inv``.
    """
    _check_inputs(rel_inv, sparse_depth, valid)
    x, y, mask = fit_points(rel_inv, sparse_depth, valid, min_depth, max_depth)
    scale, shift, fit = weighted_fit(x, y, mask)
    clamp = clamp_depth if clamp_depth is not None else (min_depth, max_depth)
    return _finish(rel_inv, scale, shift, fit, clamp)


def _masked_median(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Median of ``values (B, N)`` over ``mask`` per row (NaN for an empty row)."""
    return torch.nanmedian(torch.where(mask, values, torch.full_like(values, float("nan"))), dim=1)[
        0
    ]


def _huber(
    x: torch.Tensor,
    y: torch.Tensor,
    mask: torch.Tensor,
    delta: float,
    iters: int,
    tol: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Huber M-estimate by iteratively reweighted least squares with a MAD residual scale."""
    scale, shift, fit = weighted_fit(x, y, mask)
    # Residual-scale floor: exact inliers give MAD = 0; keep weights finite relative to |y|.
    floor = 1e-9 * _masked_median(y.abs(), mask).nan_to_num(1.0).clamp_min(1e-12)
    for _ in range(iters):
        resid = (scale[:, None] * x + shift[:, None] - y).abs()
        sigma = 1.4826 * _masked_median(resid, mask)
        sigma = torch.maximum(sigma.nan_to_num(0.0), floor)
        thresh = (delta * sigma)[:, None]
        w = torch.where(resid <= thresh, torch.ones_like(resid), thresh / resid.clamp_min(1e-300))
        w = w * mask
        new_scale, new_shift, fit = weighted_fit(x, y, w)
        change = (new_scale - scale).abs() / scale.abs().clamp_min(1e-12)
        change = torch.maximum(change, (new_shift - shift).abs() / new_scale.abs().clamp_min(1e-12))
        scale, shift = new_scale, new_shift
        if bool((change < tol).all()):
            break
    return scale, shift, fit


def _ransac(
    x: torch.Tensor,
    y: torch.Tensor,
    mask: torch.Tensor,
    threshold: float,
    hypotheses: int,
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """RANSAC over two-point hypotheses; inliers have ``|s x + t - y| <= threshold * y``; the
    best hypothesis' inliers are refitted by least squares (twice, to settle the inlier set)."""
    bsz = x.shape[0]
    counts = mask.sum(dim=1)
    # Pack each row's points first so that hypotheses index only valid points.
    order = torch.argsort(mask.to(torch.int8), dim=1, descending=True, stable=True)
    n_max = max(int(counts.max()), 1)
    xp = torch.gather(x, 1, order[:, :n_max])
    yp = torch.gather(y, 1, order[:, :n_max])
    mp = torch.gather(mask, 1, order[:, :n_max])
    n = counts.clamp_min(1).double()[:, None]
    # Draw on the CPU generator (reproducible on any device), then move to the data.
    draws = torch.rand(2, bsz, hypotheses, generator=generator, dtype=torch.float64)
    i, j = (draws.to(x.device) * n).long().unbind(0)
    x_i, x_j = torch.gather(xp, 1, i), torch.gather(xp, 1, j)
    y_i, y_j = torch.gather(yp, 1, i), torch.gather(yp, 1, j)
    dx = x_j - x_i
    good = dx.abs() > 1e-12
    s_h = torch.where(good, (y_j - y_i) / torch.where(good, dx, torch.ones_like(dx)), 0.0)
    t_h = y_i - s_h * x_i
    good &= s_h > 0
    resid = (s_h[:, :, None] * xp[:, None, :] + t_h[:, :, None] - yp[:, None, :]).abs()
    inl = (resid <= threshold * yp[:, None, :]) & mp[:, None, :]
    score = torch.where(good, inl.sum(dim=2), torch.full_like(good, -1, dtype=torch.long))
    best = score.argmax(dim=1)
    inliers = inl[torch.arange(bsz), best] & good[torch.arange(bsz), best][:, None]
    # Without a valid hypothesis (fewer than 2 distinct points) use all points.
    inliers = torch.where(inliers.any(dim=1, keepdim=True), inliers, mp)
    scale, shift, fit = weighted_fit(xp, yp, inliers)
    for _ in range(2):
        refined = ((scale[:, None] * xp + shift[:, None] - yp).abs() <= threshold * yp) & mp
        refined = torch.where(refined.sum(dim=1, keepdim=True) >= 2, refined, inliers)
        scale, shift, fit = weighted_fit(xp, yp, refined)
    return scale, shift, fit


def robust_global_align(
    rel_inv: torch.Tensor,
    sparse_depth: torch.Tensor,
    valid: torch.Tensor,
    min_depth: float = 0.1,
    max_depth: float = 8.0,
    *,
    method: Literal["huber", "ransac"] = "huber",
    huber_delta: float = 1.345,
    iters: int = 30,
    tol: float = 1e-9,
    ransac_threshold: float = 0.05,
    ransac_hypotheses: int = 256,
    seed: int = 0,
    clamp_depth: tuple[float, float] | None = None,
) -> GlobalAlignment:
    """:func:`global_align` that tolerates gross outliers among the sparse points.

    Args:
        rel_inv, sparse_depth, valid, min_depth, max_depth, clamp_depth: as in
            :func:`global_align`.
        method: ``"huber"`` (IRLS; weights ``min(1, delta * sigma / |r|)`` with ``sigma`` the
            MAD of the residuals, re-estimated every iteration) or ``"ransac"`` (two-point
            hypotheses, relative inlier threshold, least-squares refit on the inliers).
        huber_delta: Huber threshold in units of ``sigma``.
        iters, tol: IRLS iterations at most, and the relative parameter change that stops it.
        ransac_threshold: inlier threshold as a fraction of the point's inverse depth.
        ransac_hypotheses: hypotheses per sample.
        seed: seed of RANSAC's sampling (results are reproducible).

    Returns:
        As :func:`global_align`.
    """
    _check_inputs(rel_inv, sparse_depth, valid)
    x, y, mask = fit_points(rel_inv, sparse_depth, valid, min_depth, max_depth)
    if method == "huber":
        scale, shift, fit = _huber(x, y, mask, huber_delta, iters, tol)
    elif method == "ransac":
        gen = torch.Generator().manual_seed(seed)
        scale, shift, fit = _ransac(x, y, mask, ransac_threshold, ransac_hypotheses, gen)
    else:
        raise ValueError(f"robust_global_align: method must be 'huber' or 'ransac', got {method!r}")
    clamp = clamp_depth if clamp_depth is not None else (min_depth, max_depth)
    return _finish(rel_inv, scale, shift, fit, clamp)


class AlignedInputs(NamedTuple):
    """What :class:`SparseAligner` computes for a batch (all ``(B, 1, H, W)`` but ``fit``).

    Attributes:
        ga_inv: globally aligned inverse depth (1/m), clamped to the prediction range.
        scaffold: the scale scaffold min-max normalised to ``[0, 1]`` (VI-Depth's input).
        scaffold_raw: the scale scaffold itself: interpolated ratios ``sparse_inv / ga_inv``,
            1 outside the knots' hull; ``ga_inv * scaffold_raw`` hits every kept sparse point.
        fit: ``(B,)`` GA fit codes (:data:`FIT_AFFINE`, :data:`FIT_SCALE`, :data:`FIT_IDENTITY`).
        knots: the ratio of every kept knot at its pixel, 0 elsewhere (where the scaffold is
            measured rather than interpolated).
    """

    ga_inv: torch.Tensor
    scaffold: torch.Tensor
    scaffold_raw: torch.Tensor
    fit: torch.Tensor
    knots: torch.Tensor


class SparseAligner:
    """The no-learning front of every model: GA to the sparse points, then the scale scaffold.

    One configurable component (``model.aligner`` in the configs) instead of calls hard-wired
    in the LightningModule, so the robust variants are a config switch:
    ``model.aligner.method=huber|ransac`` for the global fit and
    ``model.aligner.outlier_threshold=0.15`` for the scaffold's local median test
    (:func:`vimd.ops.scaffold.outlier_knots`). The defaults are VI-Depth's: least squares and every
    knot kept.

    Args:
        method: ``ls`` (closed form, VI-Depth), ``huber`` (IRLS) or ``ransac``.
        sparse_min_depth, sparse_max_depth: open depth range (m) of usable sparse points.
        min_depth, max_depth: clamp (m) of the aligned inverse depth.
        outlier_threshold: log-ratio threshold of the scaffold's knot outlier test
            (``None``: off).
        outlier_neighbours: neighbourhood size of that test.
    """

    def __init__(
        self,
        method: Literal["ls", "huber", "ransac"] = "ls",
        sparse_min_depth: float = 0.2,
        sparse_max_depth: float = 5.0,
        min_depth: float = 0.1,
        max_depth: float = 8.0,
        outlier_threshold: float | None = None,
        outlier_neighbours: int = 8,
    ) -> None:
        if method not in ("ls", "huber", "ransac"):
            raise ValueError(f"SparseAligner: method={method!r}; expected ls, huber or ransac")
        if not 0 <= sparse_min_depth < sparse_max_depth:
            raise ValueError(
                f"SparseAligner: need 0 <= sparse_min_depth ({sparse_min_depth}) < "
                f"sparse_max_depth ({sparse_max_depth})"
            )
        if not 0 < min_depth < max_depth:
            raise ValueError(
                f"SparseAligner: need 0 < min_depth ({min_depth}) < max_depth ({max_depth})"
            )
        if outlier_threshold is not None and outlier_threshold <= 0:
            raise ValueError(
                f"SparseAligner: outlier_threshold={outlier_threshold} must be > 0 (or null)"
            )
        self.method = method
        self.sparse_min_depth = sparse_min_depth
        self.sparse_max_depth = sparse_max_depth
        self.min_depth = min_depth
        self.max_depth = max_depth
        self.outlier_threshold = outlier_threshold
        self.outlier_neighbours = outlier_neighbours

    def usable(self, sparse_depth: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """``(B, 1, H, W)`` bool: valid sparse points inside the open sparse depth range."""
        return (
            valid.bool()
            & (sparse_depth > self.sparse_min_depth)
            & (sparse_depth < self.sparse_max_depth)
        )

    def __call__(
        self, rel_inv: torch.Tensor, sparse_depth: torch.Tensor, valid: torch.Tensor
    ) -> AlignedInputs:
        """Align ``rel_inv (B, 1, H, W)`` to ``sparse_depth``/``valid (B, 1, H, W)``."""
        usable = self.usable(sparse_depth, valid)
        rng = (self.sparse_min_depth, self.sparse_max_depth)
        clamp = (self.min_depth, self.max_depth)
        if self.method == "ls":
            ga_inv, _, _, fit = global_align(rel_inv, sparse_depth, usable, *rng, clamp_depth=clamp)
        else:
            ga_inv, _, _, fit = robust_global_align(
                rel_inv,
                sparse_depth,
                usable,
                *rng,
                method=self.method,
                clamp_depth=clamp,
            )
        scaffold, scaffold_raw, knots = scale_scaffold(
            ga_inv.detach(),
            sparse_depth,
            usable,
            *rng,
            outlier_threshold=self.outlier_threshold,
            outlier_neighbours=self.outlier_neighbours,
            return_knots=True,
        )
        return AlignedInputs(ga_inv, scaffold, scaffold_raw, fit, knots)
