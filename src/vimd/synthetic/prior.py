"""A synthetic monocular depth prior: what a frozen relative-depth network would output.

Monocular networks (MiDaS / DPT) predict *affine-invariant inverse depth*: up to an unknown
global scale and shift, and, in practice, with errors that no global affine map removes. The
paper's Fig. 1 is exactly this situation: after the best global scale+shift (GA) a clear,
spatially structured error remains, which the scale-map refiner learns to correct locally.

The model, applied to the true inverse depth ``q = 1 / d`` (``d`` the metric z-depth):

1. **Range compression** ``q <- q ** gamma`` with ``gamma`` drawn from ``gamma_range``: networks
   compress or stretch the depth range non-linearly.
2. **Smooth scale field** ``q <- q * exp(s(x, y))``, where ``s`` is a low-frequency random field
   (a ``grid x grid`` Gaussian grid upsampled with bicubic interpolation) with standard deviation
   ``scale_field_std``: the locally wrong scale of whole regions (a wall seen as too near).
3. **Smooth shift field** ``q <- q + b(x, y) * mean(q)`` with std ``shift_field_std``.
4. **Blur across depth edges**: a Gaussian blur with sigma ``blur_sigma * width`` pixels, which
   smears object boundaries as networks do at their output resolution.
5. **Global scale and shift**: ``q <- a * q + c`` with ``a`` log-uniform in ``global_scale`` and
   ``c = shift * mean(q)``, ``shift`` uniform in ``global_shift`` (arbitrary units like DPT's).
6. **Noise**: i.i.d. Gaussian with std ``noise_std * mean(q)``.

Further error families, all off by default (so the default prior is unchanged) and drawn from a
second random stream so that switching one on never changes the draws of steps 1-6. They are
applied after step 3, before the blur, in this order:

* **Detail scale field** ``q <- q * exp(detail_field_std * s'(x, y))`` with a finer lattice
  ``detail_grid`` (a second frequency band, e.g. 12-24 cells across).
* **Planar tilt** ``q <- q + tilt * mean(q) * (x cos(a) + y sin(a))`` with ``x, y`` in [-1, 1]
  across the image and a random direction ``a``: a plane in inverse depth, which a *global*
  scale+shift cannot remove (the residual after the global fit is linear in the pixel
  coordinates), like a network that misjudges the camera's pitch.
* **Texture copy** ``q <- q * exp(texture_copy * g(x, y))``, ``g`` the high-passed,
  unit-std image luminance (needs ``image``): the prior mistakes albedo edges for depth
  edges, as monocular networks do on posters and tiled floors.
* **Edge bleeding**: a grey dilation of ``q`` with a disc of radius ``edge_bleed * width``
  pixels, kept where it raises ``q`` by more than 10 % (across depth edges), so near surfaces
  grow into the background (the foreground fattening of networks trained at a lower
  resolution).

Invalid pixels of the input depth (``d <= 0`` or non-finite) are filled from their neighbours
before the blur so that the output is finite everywhere. The output is ``float32 (H, W)``,
positive for the default ranges, larger = nearer.

With the defaults the best dense global scale+shift fit of the prior to ``1/d`` (0.2-5 m)
leaves an inverse-depth MAE of about 15-18 % of the mean inverse depth (mean 0.166 over the
144 frames of the demo dataset, min 0.08, max 0.29), while the Pearson correlation with ``1/d``
is about 0.8 on average (lower only for views filled by one plane, where the true inverse depth
hardly varies). ``tests/test_synthetic_prior_vio.py`` states the thresholds;
``benchmarks/bench_synth.py`` prints the figures.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class PriorOptions:
    """Parameters of :func:`monocular_prior` (see the module docstring)."""

    gamma_range: tuple[float, float] = (0.6, 1.5)
    scale_field_std: float = 0.25
    shift_field_std: float = 0.05
    grid: int = 4
    blur_sigma: float = 0.01
    global_scale: tuple[float, float] = (0.5, 2.0)
    global_shift: tuple[float, float] = (0.0, 0.3)
    noise_std: float = 0.01
    detail_field_std: float = 0.0
    detail_grid: int = 16
    tilt: float = 0.0
    texture_copy: float = 0.0
    edge_bleed: float = 0.0

    def __post_init__(self) -> None:
        if self.grid < 2 or self.detail_grid < 2:
            raise ValueError(
                f"PriorOptions.grid and detail_grid must be >= 2, got {self.grid}, "
                f"{self.detail_grid}"
            )
        if min(self.global_scale) <= 0:
            raise ValueError(f"PriorOptions.global_scale must be positive, got {self.global_scale}")
        for name in (
            "scale_field_std",
            "shift_field_std",
            "blur_sigma",
            "noise_std",
            "detail_field_std",
            "tilt",
            "texture_copy",
            "edge_bleed",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"PriorOptions.{name} must be >= 0, got {getattr(self, name)}")


def smooth_field(height: int, width: int, grid: int, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean, unit-std low-frequency random field ``(H, W)`` from a ``grid x grid`` lattice."""
    coarse = rng.normal(size=(grid, grid)).astype(np.float32)
    field = cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC).astype(np.float64)
    field -= field.mean()
    return field / (field.std() + 1e-12)


def _fill_invalid(inv: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Fill invalid pixels by normalised blurring (inpainting would be overkill here)."""
    if valid.all():
        return inv
    if not valid.any():
        raise ValueError("monocular_prior: the depth map has no valid pixel")
    out = inv.copy()
    w = valid.astype(np.float64)
    filled = np.where(valid, inv, 0.0)
    sigma = 2.0
    while True:
        num = cv2.GaussianBlur(filled, (0, 0), sigma)
        den = cv2.GaussianBlur(w, (0, 0), sigma)
        good = den > 1e-6
        if good[~valid].all() or sigma > max(inv.shape):
            break
        sigma *= 2.0
    out[~valid] = np.where(good, num / np.maximum(den, 1e-12), np.median(inv[valid]))[~valid]
    return out


def _extra_errors(
    q: np.ndarray, opt: PriorOptions, seed: int, image: np.ndarray | None
) -> np.ndarray:
    """The optional error families (detail field, tilt, texture copy, edge bleeding)."""
    if not (opt.detail_field_std or opt.tilt or opt.texture_copy or opt.edge_bleed):
        return q
    # A second stream: the draws of the default steps stay the same whatever is switched on.
    rng = np.random.default_rng([int(seed), 0x5EED])
    h, w = q.shape
    if opt.detail_field_std > 0:
        q = q * np.exp(opt.detail_field_std * smooth_field(h, w, opt.detail_grid, rng))
    if opt.tilt > 0:
        angle = rng.uniform(0.0, 2.0 * np.pi)
        y, x = np.meshgrid(np.linspace(-1, 1, h), np.linspace(-1, 1, w), indexing="ij")
        mean = q.mean()
        q = q + opt.tilt * mean * (np.cos(angle) * x + np.sin(angle) * y)
        # A strong tilt would push far regions through infinity (q < 0): floor it instead.
        q = np.maximum(q, 0.05 * mean)
    if opt.texture_copy > 0:
        if image is None:
            raise ValueError("PriorOptions.texture_copy needs the image (monocular_prior(image=))")
        img = np.asarray(image, dtype=np.float32)
        gray = img.mean(axis=2) if img.ndim == 3 else img
        high = gray - cv2.GaussianBlur(gray, (0, 0), max(1.0, 0.02 * w))
        high = np.clip(high / (high.std() + 1e-6), -3.0, 3.0).astype(np.float64)
        q = q * np.exp(opt.texture_copy * high)
    radius = int(round(opt.edge_bleed * w))
    if radius >= 1:
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        grown = cv2.dilate(q, disc)
        # Only across depth edges (a jump of more than 10 % within the radius), not along the
        # gentle slopes of floors and walls, where a dilation would also raise the values.
        q = np.where(grown > 1.1 * q, grown, q)
    return q


def monocular_prior(
    depth: np.ndarray,
    seed: int,
    options: PriorOptions | None = None,
    image: np.ndarray | None = None,
) -> np.ndarray:
    """Relative inverse depth ``(H, W) float32`` from metric depth ``(H, W)`` (see module doc).

    ``image`` (``(H, W, 3)`` or ``(H, W)``) is needed only by ``texture_copy``.
    """
    opt = options or PriorOptions()
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"monocular_prior expects an (H, W) depth map, got shape {depth.shape}")
    rng = np.random.default_rng(seed)
    h, w = depth.shape
    valid = np.isfinite(depth) & (depth > 0)
    inv = np.zeros_like(depth)
    inv[valid] = 1.0 / depth[valid]
    inv = _fill_invalid(inv, valid)
    gamma = rng.uniform(*opt.gamma_range)
    q = inv**gamma
    q = q * np.exp(opt.scale_field_std * smooth_field(h, w, opt.grid, rng))
    q = q + opt.shift_field_std * q.mean() * smooth_field(h, w, opt.grid, rng)
    q = _extra_errors(q, opt, seed, image)
    sigma = opt.blur_sigma * w
    if sigma > 0.1:
        q = cv2.GaussianBlur(q, (0, 0), sigma)
    scale = np.exp(rng.uniform(np.log(opt.global_scale[0]), np.log(opt.global_scale[1])))
    mean = q.mean()
    q = scale * (q / mean) + rng.uniform(*opt.global_shift)
    q = q + rng.normal(scale=opt.noise_std * q.mean(), size=q.shape)
    out = q.astype(np.float32)
    if not np.all(np.isfinite(out)):
        raise FloatingPointError("monocular_prior produced non-finite values")
    return out


def global_fit_error(
    prior: np.ndarray, depth: np.ndarray, min_depth: float = 0.2, max_depth: float = 5.0
) -> dict[str, float]:
    """Best dense global scale+shift fit of ``prior`` to ``1/depth`` over the valid range.

    Returns:
        ``imae`` (1/m) and ``rel_imae`` (iMAE / mean inverse depth) after the least-squares fit,
        ``pearson`` correlation of prior and inverse depth, and the fitted ``scale``, ``shift``.
    """
    valid = np.isfinite(depth) & (depth > min_depth) & (depth < max_depth)
    if valid.sum() < 2:
        raise ValueError("global_fit_error: fewer than two valid depth pixels")
    p = prior[valid].astype(np.float64)
    q = 1.0 / depth[valid].astype(np.float64)
    A = np.stack([p, np.ones_like(p)], axis=1)
    (a, b), *_ = np.linalg.lstsq(A, q, rcond=None)
    err = np.abs(a * p + b - q)
    return {
        "imae": float(err.mean()),
        "rel_imae": float(err.mean() / q.mean()),
        "pearson": float(np.corrcoef(p, q)[0, 1]),
        "scale": float(a),
        "shift": float(b),
    }
