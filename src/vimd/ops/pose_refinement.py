"""Photometric refinement of VIO relative poses against a dense depth (direct image alignment).

The multi-view cost of the refiner is only as right as the relative poses it warps with. VIO
hands relative poses between keyframes ~0.1 m apart with errors of ~0.2 deg in rotation and
~2 deg in the direction of the baseline (the synthetic world's VIO model; docs/
accuracy_benchmark_2026-12-22.md, section 4): at a 160-pixel-wide working size a 0.2 deg
rotation error moves every match by ~0.3 px, the parallax that a 3 % inverse-depth change
causes at 1 m, and the iterations follow the cost to a depth that is wrong by as much.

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
bounded, is a few dozen milliseconds at the working size.

Rotation is observed by every textured pixel whatever its depth; translation only through
parallax, so a wrong depth can trade against it: the prior keeps a translation that the depth
cannot determine where VIO put it.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from vimd.ops.geometry import backproject, project, transform_points

# 1.4826 * MAD is the standard deviation of Gaussian residuals; Huber's 1.345 sigma keeps 95 %
# efficiency on Gaussian data.
_MAD_TO_SIGMA = 1.4826
_HUBER_K = 1.345


def twist_to_pose(xi: torch.Tensor) -> torch.Tensor:
    """``(N, 6)`` twists ``(translation, rotation)`` -> ``(N, 4, 4)`` rigid transforms (exp map)."""
    hat = xi.new_zeros(xi.shape[0], 4, 4)
    w = xi[:, 3:]
    hat[:, 0, 1], hat[:, 0, 2], hat[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    hat[:, 1, 0], hat[:, 2, 0], hat[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    hat[:, :3, 3] = xi[:, :3]
    return torch.linalg.matrix_exp(hat)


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
    prior_rotation_deg: float = 0.5,
    prior_translation_m: float = 0.02,
    pixel_weight: float = 1.0 / 16.0,
    max_step_rotation_deg: float = 1.0,
    max_step_translation_m: float = 0.02,
    valid: torch.Tensor | None = None,
    keep_baseline: bool = False,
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
        keep_baseline: keep the length of each reference's translation (VIO's metric scale)
            after every step, so a global depth error cannot trade against it.

    Returns:
        ``(B, R, 4, 4)`` refined poses (no gradient).
    """
    if iterations < 0:
        raise ValueError(f"refine_relative_poses: iterations={iterations} must be >= 0")
    for name, value in (
        ("prior_rotation_deg", prior_rotation_deg),
        ("prior_translation_m", prior_translation_m),
        ("pixel_weight", pixel_weight),
        ("max_step_rotation_deg", max_step_rotation_deg),
        ("max_step_translation_m", max_step_translation_m),
    ):
        if not value > 0:
            raise ValueError(f"refine_relative_poses: {name}={value} must be > 0")
    b, r = T_ref_tgt.shape[:2]
    if iterations == 0 or r == 0:
        return T_ref_tgt
    h, w = target.shape[-2:]
    dtype = target.dtype
    n = b * r
    T = T_ref_tgt.flatten(0, 1).to(dtype)
    baseline = T[:, :3, 3].norm(dim=1, keepdim=True)
    refs = references.flatten(0, 1)
    # Sampled together: the reference image and its gradients at the warped positions.
    stack = torch.cat([refs, image_gradients(refs)], dim=1)
    Kn = K.to(dtype).repeat_interleave(r, 0)
    points = backproject(1.0 / inv_depth.clamp_min(1e-6), K.to(dtype))
    points = points.repeat_interleave(r, 0).flatten(2)  # (n, 3, HW)
    tgt = target.repeat_interleave(r, 0).flatten(1)  # (n, HW)
    use = torch.isfinite(tgt) & (inv_depth > 0).flatten(1).repeat_interleave(r, 0)
    if valid is not None:
        use &= valid.flatten(1).bool().repeat_interleave(r, 0)
    fx, fy = Kn[:, 0, 0, None], Kn[:, 1, 1, None]
    prior = torch.tensor(
        [prior_translation_m**-2] * 3 + [math.radians(prior_rotation_deg) ** -2] * 3,
        dtype=dtype,
        device=target.device,
    )
    step_cap = torch.tensor(
        [max_step_translation_m] * 3 + [math.radians(max_step_rotation_deg)] * 3,
        dtype=dtype,
        device=target.device,
    )
    xi_total = target.new_zeros(n, 6)
    for _ in range(iterations):
        moved = transform_points(T, points.view(n, 3, h, w)).flatten(2)  # (n, 3, HW)
        pixels, z = project(moved.view(n, 3, h, w), Kn)
        u, v = pixels[:, 0].flatten(1), pixels[:, 1].flatten(1)
        grid = torch.stack([2 * u / max(w - 1, 1) - 1, 2 * v / max(h - 1, 1) - 1], dim=-1)
        sampled = F.grid_sample(
            stack, grid[:, None].to(dtype), mode="bilinear", align_corners=True
        )[:, :, 0]  # (n, 3, HW)
        # One pixel of margin: the gradients at the border are one-sided.
        inside = (u >= 1) & (u <= w - 2) & (v >= 1) & (v <= h - 2) & (z.flatten(1) > 1e-3)
        ok = use & inside
        res = torch.where(ok, sampled[:, 0] - tgt, torch.zeros_like(tgt))
        x, y, zz = moved[:, 0], moved[:, 1], moved[:, 2].clamp_min(1e-3)
        gu, gv = sampled[:, 1], sampled[:, 2]
        # d(intensity)/d(point in the reference camera) = grad I . d(pixel)/d(point)
        g = torch.stack([gu * fx / zz, gv * fy / zz, -(gu * fx * x + gv * fy * y) / zz**2], 1)
        J = torch.cat([g, torch.linalg.cross(moved, g, dim=1)], dim=1)  # (n, 6, HW)
        n_ok = ok.sum(dim=1).clamp_min(1)
        abs_res = torch.where(ok, res.abs(), torch.full_like(res, float("nan")))
        sigma = (_MAD_TO_SIGMA * abs_res.nanmedian(dim=1).values).nan_to_num(1.0).clamp_min(1e-4)
        k = _HUBER_K * sigma[:, None]
        weight = torch.where(ok, (k / res.abs().clamp_min(1e-12)).clamp(max=1.0), 0.0)
        weight = weight * (pixel_weight / sigma[:, None] ** 2)
        Jw = J * weight[:, None]
        H = Jw @ J.transpose(1, 2) + torch.diag_embed(prior.expand(n, 6))
        grad = (Jw * res[:, None]).sum(dim=2) + prior * xi_total
        step = -torch.linalg.solve(H, grad[..., None])[..., 0]
        # Too few pixels to say anything (a textureless or out-of-view reference): no step.
        step = torch.where((n_ok > 64)[:, None], step, torch.zeros_like(step))
        step = torch.maximum(torch.minimum(step, step_cap), -step_cap)
        T = twist_to_pose(step) @ T
        if keep_baseline:
            t = T[:, :3, 3]
            T = T.clone()
            T[:, :3, 3] = t * (baseline / t.norm(dim=1, keepdim=True).clamp_min(1e-12))
        xi_total = xi_total + step
    return T.view(b, r, 4, 4).to(T_ref_tgt.dtype)
