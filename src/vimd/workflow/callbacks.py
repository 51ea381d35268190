"""Lightning callbacks of the dashboard: depth image panels every N steps and at validation.

The panels of one sample, left to right: RGB, monocular prior, GA depth, scaffold, predicted
depth, ground truth, error map and uncertainty, coloured as :mod:`vimd.workflow.visualisation` fixes
(one colormap and one depth range for all depth tiles). They are logged to every logger that
can take images (W&B ``log_image``; TensorBoard ``add_image``) and, with ``save_dir``, written
as PNG files (``val_epoch003.png``) so ``logger=csv``/``none`` runs get pictures too.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import lightning.pytorch as pl
import numpy as np
import torch
from lightning.pytorch.utilities import rank_zero_only

from vimd.files import atomic_write_bytes
from vimd.models.losses import DepthLoss
from vimd.workflow.visualisation import (
    annotated_row,
    depth_panels,
    inverse_to_depth,
    stack_rows,
    tile_legends,
    uncertainty_range,
)


def panels_from_output(
    batch: dict[str, Any],
    out: Any,
    max_images: int = 4,
    depth_range: tuple[float, float] = (0.2, 5.0),
    error_range: float = 0.5,
    cmap: str = "turbo",
    error_scale: Callable[[torch.Tensor], torch.Tensor] | None = None,
    indices: list[int] | None = None,
    tile_width: int = 192,
) -> tuple[np.ndarray, list[str]]:
    """Render samples of a batch (``indices``, default the first ``max_images``) into one
    ``uint8 (H', W', 3)`` image, a titled row per sample with colour bars.

    Args:
        batch: a collated batch (``image (B,3,H,W)``, ``gt_depth``/``gt_valid (B,1,H,W)``).
        out: the module's ``BatchOutput`` (``rel_inv``, ``ga_inv``, ``scaffold``,
            ``prediction`` with ``final_inv_depth`` / ``final_log_var``, all ``(B,1,H,W)``).
        error_scale: log-variance -> error scale in m (the module's ``loss.error_scale``;
            ``None``: the paper's Laplace loss).

    Returns:
        the composite image and the tile names of one row (its caption).
    """
    pred = out.prediction
    pred_depth = inverse_to_depth(pred.final_inv_depth.detach())
    ga_depth = inverse_to_depth(out.ga_inv.detach()) if out.ga_inv is not None else None
    log_var = pred.final_log_var
    if error_scale is None:
        error_scale = DepthLoss().error_scale  # the paper's Laplace definition
    unc = error_scale(log_var.detach()) if log_var is not None else None
    rows, names = [], []
    n = min(max_images, batch["image"].shape[0])
    size = batch["image"].shape[0]
    chosen = list(range(n)) if indices is None else [i for i in indices if i < size]
    u_max = None if unc is None else uncertainty_range(unc[chosen])
    for b in chosen:
        tiles = depth_panels(
            {
                "image": batch["image"][b],
                "rel_inv": None if out.rel_inv is None else out.rel_inv[b],
                "ga_depth": None if ga_depth is None else ga_depth[b],
                "scaffold": None if out.scaffold is None else out.scaffold[b],
                "pred_depth": pred_depth[b],
                "gt_depth": batch["gt_depth"][b] if "gt_depth" in batch else None,
                "gt_valid": batch["gt_valid"][b] if "gt_valid" in batch else None,
                "uncertainty": None if unc is None else unc[b],
            },
            depth_range=depth_range,
            error_range=error_range,
            uncertainty_max=u_max,
            cmap=cmap,
        )
        names = list(tiles)
        legends = tile_legends(tiles, depth_range, error_range, u_max, cmap)
        rows.append(annotated_row(tiles, legends, tile_width))
    return stack_rows(rows), names


class DepthImageLogger(pl.Callback):
    """Log depth panels every ``every_n_steps`` training steps and once per validation run.

    Training panels: the first ``max_images`` samples of the (shuffled) batch. Validation
    panel ``val/panels``: one row from each of ``val_batches`` batches spread evenly over the
    validation set (first sample of each; ``0`` = no validation panel), so the rows show
    different places instead of consecutive, near-identical frames.

    The forward pass for panels runs again under ``no_grad`` in eval mode (so batch-norm
    statistics and the RNG of dropout-free models are not disturbed) and the module's mode is
    restored afterwards. Tiles are ``tile_width`` pixels wide (smaller files than the native
    size); PNG copies go to ``save_dir``.
    """

    def __init__(
        self,
        every_n_steps: int = 50,
        val_batches: int = 4,
        max_images: int = 4,
        depth_range: tuple[float, float] | list[float] = (0.2, 5.0),
        error_range: float = 0.5,
        cmap: str = "turbo",
        save_dir: str | None = None,
        tile_width: int = 192,
    ) -> None:
        super().__init__()
        if every_n_steps < 0 or val_batches < 0 or max_images < 1 or tile_width < 32:
            raise ValueError(
                "DepthImageLogger: every_n_steps and val_batches must be >= 0, max_images >= 1 "
                f"and tile_width >= 32, got {every_n_steps}, {val_batches}, {max_images}, "
                f"{tile_width}"
            )
        if len(depth_range) != 2 or depth_range[1] <= depth_range[0]:
            raise ValueError(f"DepthImageLogger: depth_range must be [min, max], got {depth_range}")
        self.every_n_steps = every_n_steps
        self.val_batches = val_batches
        self.max_images = max_images
        self.depth_range = (float(depth_range[0]), float(depth_range[1]))
        self.error_range = float(error_range)
        self.cmap = cmap
        self.tile_width = int(tile_width)
        self.save_dir = Path(save_dir) if save_dir else None
        self._last_step_logged = -1
        self._val_rows: list[np.ndarray] = []
        self._val_names: list[str] = []

    def _render(
        self, pl_module: pl.LightningModule, batch: dict[str, Any], indices: list[int] | None = None
    ) -> tuple[np.ndarray, list[str]]:
        was_training = pl_module.training
        pl_module.eval()
        try:
            with torch.no_grad():
                out = pl_module.forward_batch(batch)
        finally:
            pl_module.train(was_training)
        return panels_from_output(
            batch,
            out,
            self.max_images,
            self.depth_range,
            self.error_range,
            self.cmap,
            error_scale=pl_module.loss.error_scale,
            indices=indices,
            tile_width=self.tile_width,
        )

    @rank_zero_only
    def _log(self, trainer: pl.Trainer, key: str, image: np.ndarray, caption: str) -> None:
        step = trainer.global_step
        for logger in trainer.loggers:
            if hasattr(logger, "log_image"):  # WandbLogger
                logger.log_image(key=key, images=[image], caption=[caption], step=step)
            elif hasattr(getattr(logger, "experiment", None), "add_image"):  # TensorBoard
                logger.experiment.add_image(key, image, step, dataformats="HWC")
        if self.save_dir is not None:
            import cv2

            name = key.replace("/", "_") + f"_step{step:07d}.png"
            ok, png = cv2.imencode(".png", image[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
            if ok:
                atomic_write_bytes(self.save_dir / name, png.tobytes())

    def on_train_batch_end(
        self,
        trainer: pl.Trainer,
        pl_module: pl.LightningModule,
        outputs: Any,
        batch: dict[str, Any],
        batch_idx: int,
    ) -> None:
        step = trainer.global_step
        if self.every_n_steps <= 0 or step % self.every_n_steps != 0:
            return
        if step == self._last_step_logged:  # gradient accumulation: one panel per step
            return
        self._last_step_logged = step
        image, names = self._render(pl_module, batch)
        self._log(trainer, "train/panels", image, " | ".join(names))

    def val_plan(self, n_batches: int, batch_size: int) -> dict[int, list[int]]:
        """``{batch index: [sample indices]}`` of the validation panel's rows: ``val_batches``
        rows spread evenly over ``n_batches`` batches (several per batch only when there are
        fewer batches than rows)."""
        if self.val_batches <= 0 or n_batches <= 0:
            return {}
        per = max(batch_size, 1)
        n_rows = min(self.val_batches, n_batches * per)
        plan: dict[int, list[int]] = {}
        if n_batches >= n_rows:
            for b in np.unique(np.linspace(0, n_batches - 1, n_rows).round()).astype(int):
                plan[int(b)] = [0]
            return plan
        for f in np.unique(np.linspace(0, n_batches * per - 1, n_rows).round()).astype(int):
            plan.setdefault(int(f // per), []).append(int(f % per))
        return plan

    def on_validation_epoch_start(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        self._val_rows, self._val_names = [], []

    def on_validation_batch_end(
        self,
        trainer: pl.Trainer,
        pl_module: pl.LightningModule,
        outputs: Any,
        batch: dict[str, Any],
        batch_idx: int,
        dataloader_idx: int = 0,
    ) -> None:
        if trainer.sanity_checking or self.val_batches <= 0:
            return
        n = trainer.num_val_batches
        n_batches = int(n[dataloader_idx] if isinstance(n, (list, tuple)) else n)
        plan = self.val_plan(n_batches, int(batch["image"].shape[0]))
        if batch_idx not in plan:
            return
        image, names = self._render(pl_module, batch, indices=plan[batch_idx])
        self._val_rows.append(image)
        self._val_names = names

    def on_validation_epoch_end(self, trainer: pl.Trainer, pl_module: pl.LightningModule) -> None:
        if trainer.sanity_checking or not self._val_rows:
            return
        image = stack_rows(self._val_rows)
        self._val_rows = []
        self._log(trainer, "val/panels", image, " | ".join(self._val_names))


class RNGStateCheckpoint(pl.Callback):
    """Save the global RNG states (python, numpy, torch CPU/CUDA) in every checkpoint and
    restore them on resume.

    Lightning restores weights, optimizer, scheduler and loop counters, but not the global
    generators: the shuffle order and augmentation draws after ``ckpt_path=last`` would then
    differ from an uninterrupted run. States are stored as tensors and plain lists, so the
    checkpoint still loads with ``weights_only=True``.
    """

    def state_dict(self) -> dict[str, Any]:
        import random

        np_state = np.random.get_state()
        py_state = random.getstate()
        state: dict[str, Any] = {
            "torch": torch.get_rng_state(),
            "numpy": {
                "name": str(np_state[0]),
                "keys": torch.from_numpy(np.asarray(np_state[1], dtype=np.int64)),
                "pos": int(np_state[2]),
                "has_gauss": int(np_state[3]),
                "cached_gaussian": float(np_state[4]),
            },
            "python": [int(py_state[0]), [int(x) for x in py_state[1]], py_state[2]],
        }
        if torch.cuda.is_available():
            state["cuda"] = torch.cuda.get_rng_state_all()
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        import random

        torch.set_rng_state(state_dict["torch"])
        n = state_dict["numpy"]
        np.random.set_state(
            (
                n["name"],
                n["keys"].numpy().astype(np.uint32),
                n["pos"],
                n["has_gauss"],
                n["cached_gaussian"],
            )
        )
        version, internal, gauss = state_dict["python"]
        random.setstate((version, tuple(internal), gauss))
        if "cuda" in state_dict and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(state_dict["cuda"])


class LogHyperparams(pl.Callback):
    """Send the run's resolved config to every logger once the data is prepared (``setup``):
    a job that fails on a missing dataset never opens a W&B run."""

    def __init__(self, config: dict[str, Any]) -> None:
        super().__init__()
        self.config = config
        self._done = False

    def setup(self, trainer: pl.Trainer, pl_module: pl.LightningModule, stage: str) -> None:
        if self._done:
            return
        self._done = True
        for logger in trainer.loggers:
            logger.log_hyperparams(self.config)
