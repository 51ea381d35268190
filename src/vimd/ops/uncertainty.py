"""Quality of predicted uncertainty: sparsification curves, AUSE, and calibration.

Two questions about a per-pixel uncertainty map, neither of which the depth metrics answer:

* **Ranking** -- does the uncertainty order pixels by their true error? Removing the most
  uncertain pixels first should lower the error of what remains as fast as removing the
  pixels with the largest *true* error (the oracle). The sparsification curve is the error of
  the remaining pixels against the fraction removed; AUSE (area under the sparsification error)
  is the area between the model's curve and the oracle's, 0 for a perfect ranking. AURG (area
  under the random gain) is the area between a random ordering (a flat line at the full
  error) and the model's curve: positive means the uncertainty is better than chance.
* **Calibration** -- are the predicted spreads the right size? The Laplace head predicts a
  scale ``b`` per pixel (the loss is ``|D - D*| / b + log b``), so the interval ``|err| <= t``
  with ``t = -b ln(1 - p)`` should contain a fraction ``p`` of the errors. Observed against
  expected coverage over a grid of ``p`` is the reliability diagram; the mean absolute gap is
  the expected calibration error (ECE).

Curves are computed per image and then averaged over images (so every image counts the same,
as the depth metrics do); coverage counts are pooled over all valid pixels.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from scipy.special import erfinv

from vimd.files import atomic_write_bytes

ErrorMetric = Literal["mae", "rmse"]
Distribution = Literal["laplace", "gaussian"]

DEFAULT_NUM_STEPS = 20
DEFAULT_LEVELS: tuple[float, ...] = tuple(np.round(np.linspace(0.05, 0.95, 19), 4).tolist())


def _as_flat_numpy(x: torch.Tensor | np.ndarray, name: str) -> np.ndarray:
    """Flatten a tensor/array to float64 numpy, for the sorting and cumulative sums below."""
    if isinstance(x, torch.Tensor):
        x = x.detach().to("cpu", torch.float64).numpy()
    return np.asarray(x, dtype=np.float64).reshape(-1)


def sparsification_fractions(num_steps: int = DEFAULT_NUM_STEPS) -> np.ndarray:
    """Fractions removed ``0, 1/n, ..., (n-1)/n`` (``(num_steps,)``); 1 itself leaves nothing."""
    if num_steps < 2:
        raise ValueError(f"num_steps must be >= 2, got {num_steps}")
    return np.arange(num_steps, dtype=np.float64) / num_steps


def _remaining_error(
    sorted_err: np.ndarray, fractions: np.ndarray, metric: ErrorMetric
) -> np.ndarray:
    """Error of the pixels kept after removing ``fractions`` from the end of ``sorted_err``.

    ``sorted_err`` ``(N,)`` is ordered from the pixel removed last to the one removed first.
    Returns ``(F,)``. Cumulative sums make every fraction O(1) after the sort.
    """
    n = sorted_err.size
    values = sorted_err**2 if metric == "rmse" else np.abs(sorted_err)
    csum = np.cumsum(values)
    # Keep at least one pixel, so the last fraction is defined for tiny images.
    n_keep = np.clip(np.round((1.0 - fractions) * n).astype(np.int64), 1, n)
    mean = csum[n_keep - 1] / n_keep
    return np.sqrt(mean) if metric == "rmse" else mean


def sparsification_curve(
    error: torch.Tensor | np.ndarray,
    uncertainty: torch.Tensor | np.ndarray,
    valid: torch.Tensor | np.ndarray | None = None,
    num_steps: int = DEFAULT_NUM_STEPS,
    metric: ErrorMetric = "mae",
) -> dict[str, np.ndarray]:
    """Sparsification curves of one image.

    Args:
        error: any shape, e.g. ``(1, H, W)``, signed or absolute error per pixel (``pred - gt``).
        uncertainty: same shape, larger = less certain (e.g. the Laplace scale ``b``).
        valid: same shape, bool; pixels to use (``None``: all finite pixels).
        num_steps: number of removal fractions, see :func:`sparsification_fractions`.
        metric: ``"mae"`` (mean absolute error of the rest) or ``"rmse"``.

    Returns:
        ``fractions``, ``model``, ``oracle`` and ``random`` curves, each ``(num_steps,)``;
        ``random`` is the expected curve of a random order (the full-image error).

    Raises:
        ValueError: shapes differ, or no valid pixel remains.
    """
    err = _as_flat_numpy(error, "error")
    unc = _as_flat_numpy(uncertainty, "uncertainty")
    if err.shape != unc.shape:
        raise ValueError(f"error has {err.size} elements but uncertainty has {unc.size}")
    mask = np.isfinite(err) & np.isfinite(unc)
    if valid is not None:
        v = _as_flat_numpy(valid, "valid") > 0.5
        if v.shape != err.shape:
            raise ValueError(f"valid has {v.size} elements but error has {err.size}")
        mask &= v
    if not mask.any():
        raise ValueError("sparsification_curve: no valid pixel with finite error and uncertainty")
    err, unc = np.abs(err[mask]), unc[mask]
    fractions = sparsification_fractions(num_steps)
    # Stable sorts: ties keep pixel order, so the result is deterministic.
    by_unc = err[np.argsort(unc, kind="stable")]
    by_err = np.sort(err, kind="stable")
    model = _remaining_error(by_unc, fractions, metric)
    oracle = _remaining_error(by_err, fractions, metric)
    full = model[0]
    return {
        "fractions": fractions,
        "model": model,
        "oracle": oracle,
        "random": np.full_like(fractions, full),
    }


def area_under(curve: np.ndarray, fractions: np.ndarray) -> float:
    """Trapezoidal area of ``curve`` ``(F,)`` over ``fractions`` ``(F,)``."""
    return float(np.trapezoid(curve, fractions))


def ause(curves: dict[str, np.ndarray]) -> float:
    """Area between the model's and the oracle's sparsification curve (0 is perfect)."""
    return area_under(curves["model"] - curves["oracle"], curves["fractions"])


def aurg(curves: dict[str, np.ndarray]) -> float:
    """Area between the random and the model's curve (> 0: better than a random order)."""
    return area_under(curves["random"] - curves["model"], curves["fractions"])


def interval_half_width(
    scale: np.ndarray, level: float, distribution: Distribution = "laplace"
) -> np.ndarray:
    """Half-width ``t`` with ``P(|err| <= t) = level`` for a zero-mean error of ``scale``.

    Laplace with scale ``b``: ``P(|err| <= t) = 1 - exp(-t / b)``, so ``t = -b ln(1 - level)``.
    Gaussian with std ``s``: ``t = s * sqrt(2) * erfinv(level)``.
    """
    if not 0.0 < level < 1.0:
        raise ValueError(f"coverage level must lie in (0, 1), got {level}")
    if distribution == "laplace":
        return -scale * math.log1p(-level)
    if distribution == "gaussian":
        return scale * math.sqrt(2.0) * float(erfinv(level))
    raise ValueError(f"unknown distribution {distribution!r}; expected 'laplace' or 'gaussian'")


def coverage(
    error: torch.Tensor | np.ndarray,
    scale: torch.Tensor | np.ndarray,
    valid: torch.Tensor | np.ndarray | None = None,
    levels: Sequence[float] = DEFAULT_LEVELS,
    distribution: Distribution = "laplace",
) -> tuple[np.ndarray, np.ndarray, int]:
    """Count errors inside the central intervals of the predicted distribution.

    Args:
        error: any shape, ``pred - gt`` per pixel.
        scale: same shape, the predicted scale (Laplace ``b`` or Gaussian std), > 0.
        valid: same shape, bool (``None``: all finite pixels).
        levels: expected coverages ``p`` in (0, 1).

    Returns:
        ``(levels (L,), inside_counts (L,), n_pixels)``.
    """
    err = np.abs(_as_flat_numpy(error, "error"))
    sc = _as_flat_numpy(scale, "scale")
    if err.shape != sc.shape:
        raise ValueError(f"error has {err.size} elements but scale has {sc.size}")
    mask = np.isfinite(err) & np.isfinite(sc)
    if valid is not None:
        mask &= _as_flat_numpy(valid, "valid") > 0.5
    err, sc = err[mask], sc[mask]
    if np.any(sc <= 0):
        raise ValueError(f"coverage: scale must be > 0, got min {sc.min():.3g}")
    lv = np.asarray(levels, dtype=np.float64)
    counts = np.array(
        [int(np.count_nonzero(err <= interval_half_width(sc, p, distribution))) for p in lv],
        dtype=np.int64,
    )
    return lv, counts, int(err.size)


@dataclass
class UncertaintyEvaluator:
    """Accumulate sparsification curves and coverage over a test set, batch by batch.

    ``update`` takes batches of predicted depth, ground truth, validity and predicted scale;
    ``compute`` returns the summary for ``metrics.json``; ``curves`` the averaged curves for
    plotting. Images with fewer than ``min_pixels`` valid pixels are skipped (a curve of three
    pixels says nothing).
    """

    num_steps: int = DEFAULT_NUM_STEPS
    levels: tuple[float, ...] = DEFAULT_LEVELS
    distribution: Distribution = "laplace"
    min_pixels: int = 10
    _curves: dict[str, list[np.ndarray]] = field(default_factory=dict, repr=False)
    _inside: np.ndarray | None = field(default=None, repr=False)
    _n_pixels: int = field(default=0, repr=False)
    _n_images: int = field(default=0, repr=False)

    def update(
        self,
        pred_depth: torch.Tensor,
        gt_depth: torch.Tensor,
        valid: torch.Tensor,
        scale: torch.Tensor,
    ) -> None:
        """Add a batch.

        Args:
            pred_depth: ``(B, 1, H, W)`` predicted depth (m).
            gt_depth: ``(B, 1, H, W)`` ground-truth depth (m).
            valid: ``(B, 1, H, W)`` bool, where the ground truth is evaluated.
            scale: ``(B, 1, H, W)`` predicted scale of the depth error (m), > 0.
        """
        if not (pred_depth.shape == gt_depth.shape == valid.shape == scale.shape):
            raise ValueError(
                "UncertaintyEvaluator.update: shapes differ: pred "
                f"{tuple(pred_depth.shape)}, gt {tuple(gt_depth.shape)}, valid "
                f"{tuple(valid.shape)}, scale {tuple(scale.shape)}"
            )
        err = (pred_depth - gt_depth).detach()
        for b in range(err.shape[0]):
            v = valid[b] & torch.isfinite(err[b]) & torch.isfinite(scale[b])
            if int(v.sum()) < self.min_pixels:
                continue
            for metric in ("mae", "rmse"):
                c = sparsification_curve(err[b], scale[b], v, self.num_steps, metric)
                for name in ("model", "oracle", "random"):
                    self._curves.setdefault(f"{metric}/{name}", []).append(c[name])
            lv, inside, n = coverage(err[b], scale[b], v, self.levels, self.distribution)
            self._inside = inside if self._inside is None else self._inside + inside
            self._n_pixels += n
            self._n_images += 1

    @property
    def n_images(self) -> int:
        return self._n_images

    def curves(self) -> dict[str, np.ndarray]:
        """Per-image-averaged curves ``{"fractions", "mae/model", "mae/oracle", ...}``."""
        if self._n_images == 0:
            raise ValueError("UncertaintyEvaluator: no image with enough valid pixels was added")
        out = {k: np.mean(np.stack(v), axis=0) for k, v in self._curves.items()}
        out["fractions"] = sparsification_fractions(self.num_steps)
        return out

    def calibration(self) -> tuple[np.ndarray, np.ndarray]:
        """``(expected (L,), observed (L,))`` coverage pooled over all pixels."""
        if self._inside is None or self._n_pixels == 0:
            raise ValueError("UncertaintyEvaluator: no image with enough valid pixels was added")
        return np.asarray(self.levels, dtype=np.float64), self._inside / self._n_pixels

    def compute(self) -> dict[str, Any]:
        """Scalars and curves for ``metrics.json`` (plain floats/lists, JSON-serialisable)."""
        curves = self.curves()
        fr = curves["fractions"]
        out: dict[str, Any] = {"n_images": self._n_images, "n_pixels": self._n_pixels}
        for metric in ("mae", "rmse"):
            c = {
                "fractions": fr,
                "model": curves[f"{metric}/model"],
                "oracle": curves[f"{metric}/oracle"],
                "random": curves[f"{metric}/random"],
            }
            out[f"ause_{metric}"] = ause(c)
            out[f"aurg_{metric}"] = aurg(c)
        expected, observed = self.calibration()
        out["ece"] = float(np.mean(np.abs(observed - expected)))
        out["distribution"] = self.distribution
        out["curves"] = {k: np.round(v, 6).tolist() for k, v in curves.items()}
        out["calibration"] = {
            "expected": expected.round(6).tolist(),
            "observed": observed.round(6).tolist(),
        }
        return out


def _agg_figure() -> Any:
    """pyplot on the non-interactive Agg backend (headless machines, test workers)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save_figure(plt: Any, fig: Any, path: str | Path) -> Path:
    """Lay out, write (creating the folder, through a temporary file and a rename) and close
    ``fig``; returns the PNG path."""
    import io

    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return atomic_write_bytes(path, buf.getvalue())


def plot_sparsification(
    curves: dict[str, np.ndarray] | dict[str, list[float]],
    path: str | Path,
    metric: ErrorMetric = "mae",
    title: str | None = None,
    unit: str = "m",
) -> Path:
    """Save the model/oracle/random sparsification curves of ``metric`` (in ``unit``) as a PNG
    at ``path``."""
    plt = _agg_figure()
    fr = np.asarray(curves["fractions"])
    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=100)
    styles = {"model": ("C0", "-"), "oracle": ("C2", "--"), "random": ("C7", ":")}
    for name, (color, ls) in styles.items():
        key = f"{metric}/{name}"
        if key in curves:
            ax.plot(fr, np.asarray(curves[key]), color=color, ls=ls, label=name)
    ax.set_xlabel("fraction of pixels removed (most uncertain first)")
    ax.set_ylabel(f"{metric.upper()} of remaining pixels [{unit}]")
    ax.set_title(title or f"sparsification ({metric.upper()})")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save_figure(plt, fig, path)


def plot_calibration(
    expected: Sequence[float],
    observed: Sequence[float],
    path: str | Path,
    title: str | None = None,
) -> Path:
    """Save the reliability diagram (observed vs expected coverage) as a PNG at ``path``."""
    plt = _agg_figure()
    e = np.asarray(expected, dtype=np.float64)
    o = np.asarray(observed, dtype=np.float64)
    fig, ax = plt.subplots(figsize=(4, 4), dpi=100)
    ax.plot([0, 1], [0, 1], color="C7", ls=":", label="ideal")
    ax.plot(e, o, "o-", color="C3", label="observed")
    ax.fill_between(e, e, o, color="C3", alpha=0.15)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("expected coverage")
    ax.set_ylabel("observed coverage")
    ax.set_title(title or f"calibration (ECE {np.mean(np.abs(o - e)):.3f})")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left")
    return _save_figure(plt, fig, path)
