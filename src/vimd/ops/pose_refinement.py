"""Photometric refinement of VIO relative poses against a dense depth (direct image alignment).

The multi-view cost of the refiner is only as right as the relative poses it warps with. VIO
relative poses between keyframes are wrong by a fraction of a degree in rotation and a few
percent of the baseline in translation; at the refiner's working size such a rotation error
moves every match by a fraction of a pixel, as much as the parallax of a few percent change of
inverse depth at a metre, and the iterations follow the cost to a depth that is wrong by as
much.

Given the target's depth, the pose that makes a reference image agree best with the target is
the maximum-a-posteriori estimate of

    sum_p rho((I_ref(pi(T X_p)) - I_tgt(p)) / sigma) * s  +  xi^T Lambda xi,

``X_p`` the target pixel ``p`` back-projected with its depth, ``rho`` the Huber loss,
``sigma`` a robust (MAD) scale of the residuals, ``xi`` the correction of the VIO pose (a
twist, left-multiplied) and ``Lambda`` the prior precision of that correction: the VIO pose's
own uncertainty (``prior_rotation_deg``, ``prior_translation_m``). ``s`` (``pixel_weight``)
discounts the pixels for their correlation: depth errors are smooth, so neighbouring residuals
are not independent evidence. Gauss-Newton on the 6 parameters per reference, with the
Jacobian of the warped reference image (its bilinearly sampled gradients) and each step
bounded. Six parameters need a few thousand residuals: the target pixels used are a strided
grid of at most ``max_pixels`` (8192: every 2nd row and column at 128x160, every 4th at
288x384), each weighted for the pixels it stands for, so the cost does not grow with the
working size.

Rotation is observed by every textured pixel whatever its depth; translation only through
parallax, so a wrong depth can trade against it: the prior keeps a translation that the depth
cannot determine where VIO put it.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F

from vimd.ops.geometry import backproject, project, transform_points

# 1.4826 * MAD is the standard deviation of Gaussian residuals; Huber's 1.345 sigma keeps 95 %
# efficiency on Gaussian data.
_MAD_TO_SIGMA = 1.4826
_HUBER_K = 1.345


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cross product along dim 1 of ``(N, 3, ...)`` tensors (plain arithmetic: exportable)."""
    a0, a1, a2 = a[:, 0], a[:, 1], a[:, 2]
    b0, b1, b2 = b[:, 0], b[:, 1], b[:, 2]
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], dim=1)


def twist_to_pose(xi: torch.Tensor) -> torch.Tensor:
    """``(N, 6)`` twists ``(translation, rotation)`` -> ``(N, 4, 4)`` rigid transforms (exp map).

    Closed form (Rodrigues for the rotation, its left Jacobian for the translation) instead of
    ``matrix_exp``, which ONNX has no operator for; below 1e-3 rad the Taylor series of the
    coefficients (exact to float precision there) avoids their 0/0.
    """
    v, w = xi[:, :3], xi[:, 3:]
    theta2 = (w * w).sum(dim=1, keepdim=True)
    theta = theta2.clamp_min(1e-12).sqrt()
    small = theta < 1e-3
    safe = torch.where(small, torch.ones_like(theta), theta)
    a = torch.where(small, 1 - theta2 / 6, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(safe)) / safe**2)
    c = torch.where(small, 1 / 6 - theta2 / 120, (safe - torch.sin(safe)) / safe**3)
    zero = torch.zeros_like(w[:, 0])
    hat = torch.stack(
        [
            torch.stack([zero, -w[:, 2], w[:, 1]], dim=1),
            torch.stack([w[:, 2], zero, -w[:, 0]], dim=1),
            torch.stack([-w[:, 1], w[:, 0], zero], dim=1),
        ],
        dim=1,
    )  # (N, 3, 3)
    hat2 = hat @ hat
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    R = eye + a[..., None] * hat + b[..., None] * hat2
    V = eye + b[..., None] * hat + c[..., None] * hat2
    t = (V @ v[..., None])[..., 0]
    top = torch.cat([R, t[..., None]], dim=2)  # (N, 3, 4)
    bottom = torch.tensor([[[0.0, 0.0, 0.0, 1.0]]], dtype=xi.dtype, device=xi.device)
    return torch.cat([top, bottom.expand(xi.shape[0], 1, 4)], dim=1)


def solve_spd(H: torch.Tensor, g: torch.Tensor) -> torch.Tensor:
    """``H x = g`` for ``(N, n, n)`` symmetric positive-definite ``H`` and ``(N, n)`` ``g``.

    While exporting to ONNX, a Cholesky unrolled over the (small, fixed) size: plain arithmetic
    that ONNX exports, where ``torch.linalg.solve`` has no operator; eagerly LAPACK's solve,
    the same solution (to float rounding) in one call instead of a hundred tiny ones.
    """
    if not torch.onnx.is_in_onnx_export():
        return torch.linalg.solve(H, g[..., None])[..., 0]
    n = H.shape[-1]
    L: list[list[torch.Tensor | None]] = [[None] * n for _ in range(n)]
    for i in range(n):
        for j in range(i + 1):
            acc = H[:, i, j]
            for k in range(j):
                acc = acc - L[i][k] * L[j][k]  # type: ignore[operator]
            L[i][j] = acc.clamp_min(1e-20).sqrt() if i == j else acc / L[j][j]  # type: ignore[operator]
    y: list[torch.Tensor] = []
    for i in range(n):
        acc = g[:, i]
        for k in range(i):
            acc = acc - L[i][k] * y[k]  # type: ignore[operator]
        y.append(acc / L[i][i])  # type: ignore[operator]
    x: list[torch.Tensor | None] = [None] * n
    for i in reversed(range(n)):
        acc = y[i]
        for k in range(i + 1, n):
            acc = acc - L[k][i] * x[k]  # type: ignore[operator]
        x[i] = acc / L[i][i]  # type: ignore[operator]
    return torch.stack(x, dim=1)  # type: ignore[arg-type]


def masked_median(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``(N, M)`` values -> ``(N,)`` lower median of those where ``mask`` (0 where none).

    While exporting to ONNX a sort and a gather (``nanmedian`` has no ONNX operator); eagerly
    ``nanmedian``, which selects in linear time (the same lower median; the sort was a quarter
    of the alignment's time).
    """
    count = mask.sum(dim=1, keepdim=True)
    if not torch.onnx.is_in_onnx_export():
        median = torch.where(mask, values, torch.full_like(values, float("nan"))).nanmedian(1)[0]
        return torch.where(count[:, 0] > 0, median, torch.zeros_like(median))
    ordered = torch.sort(torch.where(mask, values, torch.full_like(values, float("inf"))), 1)[0]
    index = ((count - 1).clamp_min(0) // 2).long()
    median = ordered.gather(1, index)[:, 0]
    return torch.where(count[:, 0] > 0, median, torch.zeros_like(median))


def image_gradients(image: torch.Tensor) -> torch.Tensor:
    """``(N, 1, H, W)`` -> ``(N, 2, H, W)`` central differences ``(d/du, d/dv)`` per pixel."""
    padded = F.pad(image, (1, 1, 1, 1), mode="replicate")
    gu = 0.5 * (padded[..., 1:-1, 2:] - padded[..., 1:-1, :-2])
    gv = 0.5 * (padded[..., 2:, 1:-1] - padded[..., :-2, 1:-1])
    return torch.cat([gu, gv], dim=1)


@torch.no_grad()
def refine_relative_poses(
    target: torch.Tensor,
    references: torch.Tensor,
    inv_depth: torch.Tensor,
    K: torch.Tensor,
    T_ref_tgt: torch.Tensor,
    iterations: int = 5,
    prior_rotation_deg: float = 0.25,
    prior_translation_m: float = 0.005,
    pixel_weight: float = 1.0 / 16.0,
    max_step_rotation_deg: float = 1.0,
    max_step_translation_m: float = 0.02,
    valid: torch.Tensor | None = None,
    max_pixels: int = 8192,
) -> torch.Tensor:
    """Refine target-to-reference poses so the warped references match the target image.

    Args:
        target: ``(B, 1, H, W)`` target intensity (grey, or any image both views share).
        references: ``(B, R, 1, H, W)`` reference intensities.
        inv_depth: ``(B, 1, H, W)`` the target's metric inverse depth (1/m).
        K: ``(B, 3, 3)`` intrinsics at ``(H, W)``.
        T_ref_tgt: ``(B, R, 4, 4)`` initial target-to-reference poses (VIO).
        iterations: Gauss-Newton steps (0 returns the poses unchanged).
        prior_rotation_deg, prior_translation_m: standard deviation of the initial poses' error
            per axis (the prior; module docstring).
        pixel_weight: weight of one pixel's residual in the posterior (module docstring).
        max_step_rotation_deg, max_step_translation_m: bound on one step's correction.
        valid: optional ``(B, 1, H, W)`` mask of target pixels to use (e.g. a valid depth).
        max_pixels: the target pixels used are every ``s``-th row and column, ``s`` the
            smallest stride that leaves at most this many (module docstring).

    Returns:
        ``(B, R, 4, 4)`` refined poses (no gradient).
    """
    _check_arguments(
        iterations,
        prior_rotation_deg=prior_rotation_deg,
        prior_translation_m=prior_translation_m,
        pixel_weight=pixel_weight,
        max_step_rotation_deg=max_step_rotation_deg,
        max_step_translation_m=max_step_translation_m,
        max_pixels=max_pixels,
    )
    b, r = T_ref_tgt.shape[:2]
    if iterations == 0 or r == 0:
        return T_ref_tgt
    dtype = target.dtype
    T = T_ref_tgt.flatten(0, 1).to(dtype)
    refs = references.flatten(0, 1)
    problem = _strided_problem(target, refs, inv_depth, K, valid, r, max_pixels, pixel_weight)
    prior = _PosePrior.build(
        prior_rotation_deg,
        prior_translation_m,
        max_step_rotation_deg,
        max_step_translation_m,
        target,
    )
    xi_total = target.new_zeros(b * r, 6)
    for _ in range(iterations):
        step = _gauss_newton_step(problem, prior, T, xi_total)
        T = twist_to_pose(step) @ T
        xi_total = xi_total + step
    return T.view(b, r, 4, 4).to(T_ref_tgt.dtype)


def _check_arguments(iterations: int, **positive: float) -> None:
    """Raise a ValueError naming the first argument out of range."""
    if iterations < 0:
        raise ValueError(f"refine_relative_poses: iterations={iterations} must be >= 0")
    for name, value in positive.items():
        if not value > 0:
            raise ValueError(f"refine_relative_poses: {name}={value} must be > 0")


class _AlignmentProblem(NamedTuple):
    """The target pixels one Gauss-Newton step compares with the warped references; ``n`` is
    ``B * R`` (each batch item once per reference), ``P`` the number of pixels used."""

    points: torch.Tensor  # (n, 3, h_used, w_used) target pixels back-projected, target camera
    K: torch.Tensor  # (n, 3, 3) intrinsics at the full (H, W)
    stack: torch.Tensor  # (n, 3, H, W) reference intensity and its x, y gradients
    target: torch.Tensor  # (n, P) target intensity
    use: torch.Tensor  # (n, P) bool, finite intensity, positive depth, valid
    image_hw: tuple[int, int]  # (H, W)
    pixel_weight: float  # weight of one used pixel (it stands for s^2 pixels)


class _PosePrior(NamedTuple):
    """The VIO poses' prior precision and the step bound, per twist component ``(t, r)``."""

    precision: torch.Tensor  # (6,)
    matrix: torch.Tensor  # (6, 6) diag(precision)
    step_cap: torch.Tensor  # (6,)

    @classmethod
    def build(
        cls,
        prior_rotation_deg: float,
        prior_translation_m: float,
        max_step_rotation_deg: float,
        max_step_translation_m: float,
        like: torch.Tensor,
    ) -> _PosePrior:
        dtype, device = like.dtype, like.device
        precision = [prior_translation_m**-2] * 3 + [math.radians(prior_rotation_deg) ** -2] * 3
        # Built from Python numbers (a graph constant, where torch.diag would be an op to export).
        matrix = torch.tensor(
            [[p if i == j else 0.0 for j in range(6)] for i, p in enumerate(precision)],
            dtype=dtype,
            device=device,
        )
        step_cap = torch.tensor(
            [max_step_translation_m] * 3 + [math.radians(max_step_rotation_deg)] * 3,
            dtype=dtype,
            device=device,
        )
        return cls(torch.tensor(precision, dtype=dtype, device=device), matrix, step_cap)


def _strided_problem(
    target: torch.Tensor,
    refs: torch.Tensor,
    inv_depth: torch.Tensor,
    K: torch.Tensor,
    valid: torch.Tensor | None,
    r: int,
    max_pixels: int,
    pixel_weight: float,
) -> _AlignmentProblem:
    """The alignment problem on every ``s``-th target row and column.

    ``target, inv_depth (B, 1, H, W)``, ``refs (B * R, 1, H, W)``, ``K (B, 3, 3)``, ``valid``
    ``(B, 1, H, W)`` or ``None``; ``r`` is ``R``.
    """
    b = target.shape[0]
    h, w = target.shape[-2:]
    dtype = target.dtype

    def per_reference(x: torch.Tensor) -> torch.Tensor:
        """``(B, ...)`` -> ``(B * R, ...)``, each batch item once per reference."""
        return x[:, None].expand(b, r, *x.shape[1:]).flatten(0, 1)

    # Sampled together: the reference image and its gradients at the warped positions.
    stack = torch.cat([refs, image_gradients(refs)], dim=1)
    # Six parameters need a few thousand residuals, not every pixel of the working size: a
    # fixed stride keeps the cost flat in the resolution (each used pixel stands for s^2, so
    # the posterior's balance with the prior stays that of all pixels).
    s = max(1, math.ceil(math.sqrt(h * w / max_pixels)))
    inv_used = inv_depth[..., ::s, ::s]
    # Pixel (i, j) of the strided grid is pixel (s i, s j) of the image: K with f / s, c / s.
    K_used = K.to(dtype) * torch.tensor([[1.0 / s], [1.0 / s], [1.0]], dtype=dtype, device=K.device)
    points = per_reference(backproject(1.0 / inv_used.clamp_min(1e-6), K_used))
    tgt = per_reference(target[..., ::s, ::s].flatten(1))  # (n, HW used)
    use = torch.isfinite(tgt) & per_reference((inv_used > 0).flatten(1))
    if valid is not None:
        use &= per_reference(valid[..., ::s, ::s].flatten(1).bool())
    return _AlignmentProblem(
        points=points,
        K=per_reference(K.to(dtype)),
        stack=stack,
        target=tgt,
        use=use,
        image_hw=(h, w),
        pixel_weight=pixel_weight * s * s,
    )


def _gauss_newton_step(
    problem: _AlignmentProblem, prior: _PosePrior, T: torch.Tensor, xi_total: torch.Tensor
) -> torch.Tensor:
    """The bounded twist ``(n, 6)`` that lowers the robust posterior of the poses ``T (n, 4, 4)``
    whose correction so far is ``xi_total (n, 6)``."""
    res, ok, J = _warped_residuals(problem, T)
    n_ok = ok.sum(dim=1)
    sigma = (_MAD_TO_SIGMA * masked_median(res.abs(), ok)).clamp_min(1e-4)
    k = _HUBER_K * sigma[:, None]
    weight = torch.where(ok, (k / res.abs().clamp_min(1e-12)).clamp(max=1.0), 0.0)
    weight = weight * (problem.pixel_weight / sigma[:, None] ** 2)
    Jw = J * weight[:, None]
    H = Jw @ J.transpose(1, 2) + prior.matrix
    grad = (Jw * res[:, None]).sum(dim=2) + prior.precision * xi_total
    step = -solve_spd(H, grad)
    # Too few pixels to say anything (a textureless or out-of-view reference): no step.
    step = torch.where((n_ok > 64)[:, None], step, torch.zeros_like(step))
    return torch.maximum(torch.minimum(step, prior.step_cap), -prior.step_cap)


def _warped_residuals(
    problem: _AlignmentProblem, T: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Photometric residuals of the references warped by ``T (n, 4, 4)``.

    Returns ``res (n, P)`` (0 where not ``ok``), ``ok (n, P) bool`` and the Jacobian ``J (n, 6,
    P)`` of the warped intensity in the twist ``(translation, rotation)``.
    """
    h, w = problem.image_hw
    fx, fy = problem.K[:, 0, 0, None], problem.K[:, 1, 1, None]
    tgt = problem.target
    moved = transform_points(T, problem.points)
    pixels, z = project(moved, problem.K)
    moved = moved.flatten(2)  # (n, 3, HW used)
    u, v = pixels[:, 0].flatten(1), pixels[:, 1].flatten(1)
    grid = torch.stack([2 * u / max(w - 1, 1) - 1, 2 * v / max(h - 1, 1) - 1], dim=-1)
    sampled = F.grid_sample(
        problem.stack, grid[:, None].to(tgt.dtype), mode="bilinear", align_corners=True
    )[:, :, 0]  # (n, 3, HW)
    # One pixel of margin: the gradients at the border are one-sided.
    inside = (u >= 1) & (u <= w - 2) & (v >= 1) & (v <= h - 2) & (z.flatten(1) > 1e-3)
    ok = problem.use & inside
    res = torch.where(ok, sampled[:, 0] - tgt, torch.zeros_like(tgt))
    x, y, zz = moved[:, 0], moved[:, 1], moved[:, 2].clamp_min(1e-3)
    gu, gv = sampled[:, 1], sampled[:, 2]
    # d(intensity)/d(point in the reference camera) = grad I . d(pixel)/d(point)
    g = torch.stack([gu * fx / zz, gv * fy / zz, -(gu * fx * x + gv * fy * y) / zz**2], 1)
    J = torch.cat([g, _cross(moved, g)], dim=1)  # (n, 6, HW)
    return res, ok, J
