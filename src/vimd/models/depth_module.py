"""The one LightningModule of vimd: backbone -> GA -> scaffold -> model -> loss and metrics.

:meth:`DepthModule.forward_batch` is the single inference path of training, validation, test,
``vimd-infer`` and ``vimd-export``::

    rel_inv  = backbone.predict(batch)                                  (B,1,H,W) relative
    aligned  = aligner(rel_inv, sparse, sparse_valid)                   GA + scale scaffold
               -> ga_inv (B,1,H,W) 1/m, scaffold (B,1,H,W) [0,1], scaffold_raw (ratios)
    pred     = net(image, ga_inv, scaffold, K, ref_images, T_ref_tgt,
                   scaffold_raw=scaffold_raw)                           DepthPrediction

Logged keys: ``train/loss``, ``train/loss_iter{i}`` (``i = 0`` the initial prediction),
``{val,test}/loss`` and ``{val,test}/{ga|scaffold|model}/{metric}`` (e.g. ``val/model/imae``,
the checkpoint monitor). The no-learning baselines GA and GA x scaffold are computed in the
same pass, so every table has their rows.
In eval mode the refiner upsamples only its final prediction (``upsample_intermediate=False``),
so ``{val,test}/loss`` with full-resolution supervision is the loss of the final prediction,
while ``train/loss`` is the gamma-weighted sequence loss.

A ``ga`` model has no trainable parameter: :meth:`configure_optimizers` returns ``None`` and
:meth:`training_step` returns ``None`` (Lightning skips the step), so an accidental
``trainer.fit`` runs without crashing; ``train.py`` skips fitting for ``ga`` anyway.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import lightning as L
import torch
from torch import nn

from vimd.models.correspondence import CorrespondenceLoss
from vimd.models.losses import DepthLoss, LossOutput
from vimd.models.prediction import DepthModel, DepthPrediction
from vimd.ops.alignment import FIT_AFFINE, FIT_IDENTITY, FIT_SCALE, AlignedInputs, SparseAligner
from vimd.ops.metrics import DepthMetrics

METRIC_METHODS = ("ga", "scaffold", "model")
# GA fallbacks counted per test pass (metrics.json keys of every method; see vimd.ops.alignment).
FALLBACK_KEYS = {FIT_SCALE: "n_ga_scale_only", FIT_IDENTITY: "n_ga_identity"}

log = logging.getLogger(__name__)


@dataclass
class BatchOutput:
    """Everything one forward pass computes (all ``(B, 1, H, W)`` at the batch resolution)."""

    rel_inv: torch.Tensor
    ga_inv: torch.Tensor
    scaffold: torch.Tensor
    scaffold_raw: torch.Tensor
    prediction: DepthPrediction
    # (B,) GA fit codes (vimd.ops.alignment.FIT_*): which frames fell back to scale-only/identity.
    fit: torch.Tensor | None = None


class DepthModule(L.LightningModule):
    """Train / evaluate any vimd model (``vimd``, ``sml``, ``ga``) in one pipeline.

    Args:
        backbone: a ``vimd.models.backbones.DepthBackbone`` (``predict(batch) -> (B,1,H,W)``).
        net: a model with the common signature of ``vimd.models.prediction``.
        loss: the depth loss.
        optimizer: ``functools.partial`` of a torch optimizer (Hydra ``_partial_: true``),
            called with ``params=``; ``None`` for evaluation-only use.
        scheduler: partial of an LR scheduler, called with ``optimizer=``.
        scheduler_interval: ``epoch`` | ``step``: when Lightning steps the scheduler;
            ``None``: the scheduler class's own ``interval`` attribute
            (:class:`~vimd.models.schedules.WarmupCosineLR`: ``step``), else ``epoch``.
        method_name: name in result tables (``vimd``/``sml``/``ga``); default ``net.method_name``.
        iterations: refinement iterations passed to the net (``None``: the net's own). The
            ablation configs set it for every model; models without iterations ignore it.
        uncertainty: whether the net has an uncertainty head. The ``vimd`` config wires its
            net's ``uncertainty`` to this key, so ablations can switch it for every model
            (for ``sml``/``ga`` it only controls whether ``eval.py`` looks for one).
        min_depth, max_depth: prediction clamp (m); inverse depths leave the module in
            ``[1/max_depth, 1/min_depth]``.
        sparse_min_depth, sparse_max_depth: open range of sparse points used by GA/scaffold.
        eval_min_depth, eval_max_depth: GT range of the metrics (VOID protocol 0.2-5 m).
        use_gt_poses: refine with ``T_ref_tgt_gt`` instead of the VIO ``T_ref_tgt`` (everywhere:
            an oracle for evaluation).
        training_poses: ``vio``, ``gt`` or ``auto``: the reference poses of *training* steps
            only (validation, test and inference keep ``use_gt_poses``'s). ``gt`` trains the
            update on exact geometry, where the multi-view cost is informative, as the research
            code did; ``auto`` takes ground truth where a batch carries it (synthetic worlds,
            TartanAir) and the VIO poses otherwise (VOID), logged once.
        training_gt_fraction: with ``gt`` / ``auto``, the share of training steps that use the
            exact poses (drawn per step from torch's seeded generator); the others use the VIO
            poses, so the update also sees the cost as it looks at test time (1.0: every step).
        aligner: the GA + scaffold front (:class:`vimd.ops.alignment.SparseAligner`; ``None``:
            least squares, every knot, with this module's depth ranges). Its sparse and clamp
            ranges must equal ``sparse_*_depth`` / ``min_depth``, ``max_depth``.
    """

    def __init__(
        self,
        backbone: nn.Module,
        net: DepthModel,
        loss: DepthLoss,
        optimizer: Callable[..., torch.optim.Optimizer] | None = None,
        scheduler: Callable[..., Any] | None = None,
        scheduler_interval: str | None = None,
        method_name: str | None = None,
        iterations: int | None = None,
        uncertainty: bool = True,
        min_depth: float = 0.1,
        max_depth: float = 8.0,
        sparse_min_depth: float = 0.2,
        sparse_max_depth: float = 5.0,
        eval_min_depth: float = 0.2,
        eval_max_depth: float = 5.0,
        use_gt_poses: bool = False,
        training_poses: str = "vio",
        training_gt_fraction: float = 1.0,
        aligner: SparseAligner | None = None,
        feature_loss: CorrespondenceLoss | None = None,
    ) -> None:
        super().__init__()
        for name, (lo, hi) in {
            "min_depth/max_depth": (min_depth, max_depth),
            "sparse_min_depth/sparse_max_depth": (sparse_min_depth, sparse_max_depth),
            "eval_min_depth/eval_max_depth": (eval_min_depth, eval_max_depth),
        }.items():
            if not 0 <= lo < hi:
                raise ValueError(f"DepthModule: {name} = {lo}/{hi}; need 0 <= min < max")
        if min_depth <= 0:
            raise ValueError(f"DepthModule: min_depth={min_depth} must be > 0")
        if training_poses not in ("vio", "gt", "auto"):
            raise ValueError(f"DepthModule: training_poses={training_poses!r}; use vio, gt or auto")
        if scheduler_interval not in (None, "epoch", "step"):
            raise ValueError(
                f"DepthModule: scheduler_interval={scheduler_interval!r}; use epoch, step or null"
            )
        if not 0.0 <= training_gt_fraction <= 1.0:
            raise ValueError(
                f"DepthModule: training_gt_fraction={training_gt_fraction} must be in [0, 1]"
            )
        if aligner is None:
            aligner = SparseAligner("ls", sparse_min_depth, sparse_max_depth, min_depth, max_depth)
        ranges = (aligner.sparse_min_depth, aligner.sparse_max_depth)
        ranges += (aligner.min_depth, aligner.max_depth)
        if ranges != (sparse_min_depth, sparse_max_depth, min_depth, max_depth):
            raise ValueError(
                f"DepthModule: aligner ranges {ranges} differ from the module's (sparse "
                f"{sparse_min_depth}-{sparse_max_depth} m, clamp {min_depth}-{max_depth} m)"
            )
        self.aligner = aligner
        self.feature_loss = feature_loss
        self.save_hyperparameters(
            ignore=["backbone", "net", "loss", "optimizer", "scheduler", "aligner", "feature_loss"],
            logger=False,
        )
        self.backbone = backbone
        if not isinstance(net, nn.Module) or not isinstance(net, DepthModel):
            raise TypeError(
                f"DepthModule: net must be an nn.Module with the DepthModel interface "
                f"(vimd.models.prediction), got {type(net).__name__}"
            )
        self.net = net
        self.loss = loss
        self.optimizer_factory = optimizer
        self.scheduler_factory = scheduler
        self.scheduler_interval = scheduler_interval
        self._method_name = method_name
        self.iterations = iterations
        self.uncertainty = uncertainty
        self.min_depth = min_depth
        self.max_depth = max_depth
        self.sparse_min_depth = sparse_min_depth
        self.sparse_max_depth = sparse_max_depth
        self.eval_min_depth = eval_min_depth
        self.eval_max_depth = eval_max_depth
        self.use_gt_poses = use_gt_poses
        self.training_poses = training_poses
        self.training_gt_fraction = training_gt_fraction
        self.metrics = nn.ModuleDict(
            {
                f"{stage}_{method}": DepthMetrics(
                    min_gt=eval_min_depth,
                    max_gt=eval_max_depth,
                    min_pred=min_depth,
                    max_pred=max_depth,
                )
                for stage in ("val", "test")
                for method in METRIC_METHODS
            }
        )
        self._test_results: dict[str, dict[str, float]] | None = None
        self._fallbacks: dict[str, int] = dict.fromkeys(FALLBACK_KEYS.values(), 0)

    # ------------------------------------------------------------------------------------------
    @property
    def method_name(self) -> str:
        """``vimd`` | ``sml`` | ``ga`` (the config's ``method_name`` or the net's attribute)."""
        if self._method_name:
            return self._method_name
        return str(getattr(self.net, "method_name", type(self.net).__name__.lower()))

    @staticmethod
    def _meta_str(batch: dict[str, Any]) -> str:
        meta = batch.get("meta") or {}
        paths = meta.get("image_path") if isinstance(meta, dict) else None
        if paths is None:
            return repr(meta)[:300]
        return ", ".join(map(str, list(paths)[:8]))

    def forward_batch(
        self, batch: dict[str, Any], iters: int | None = None, *, gt_poses: bool | None = None
    ) -> BatchOutput:
        """Run the whole pipeline on a collated batch (``vimd.data.sample`` keys).

        Args:
            batch: needs ``image (B,3,H,W)``, ``sparse_depth``/``sparse_valid (B,1,H,W)``,
                ``K (B,3,3)``, ``ref_images (B,R,3,H,W)``, ``T_ref_tgt (B,R,4,4)`` (and
                ``rel_depth`` for the precomputed backbone, ``T_ref_tgt_gt`` with use_gt_poses).
            iters: refinement iterations (``None``: ``self.iterations``, else the net's).
            gt_poses: refine with ``T_ref_tgt_gt`` (``None``: ``use_gt_poses``).

        Returns:
            :class:`BatchOutput`; predictions clamped to ``[1/max_depth, 1/min_depth]``.
        """
        rel_inv, aligned, inputs = self.refiner_inputs(batch, gt_poses=gt_poses)
        pred = self.net(**inputs, iters=self.iterations if iters is None else iters)
        return BatchOutput(
            rel_inv,
            aligned.ga_inv,
            aligned.scaffold,
            aligned.scaffold_raw,
            self.checked_prediction(pred, batch),
            aligned.fit,
        )

    def refiner_inputs(
        self, batch: dict[str, Any], *, gt_poses: bool | None = None
    ) -> tuple[torch.Tensor, AlignedInputs, dict[str, torch.Tensor]]:
        """The backbone's prior, its alignment, and the refiner's keyword inputs for ``batch``
        exactly as :meth:`forward_batch` feeds them (``image``, ``ga_inv``, ``scaffold``,
        ``K``, ``ref_images``, ``T_ref_tgt``, ``scaffold_raw``, ``knots``; each ``(B, ...)``):
        also what an int8 graph is calibrated on (:mod:`vimd.workflow.export`).

        Args:
            gt_poses: ``T_ref_tgt`` from ``T_ref_tgt_gt`` (``None``: ``use_gt_poses``).
        """
        for key in ("ref_images", "T_ref_tgt"):
            if key not in batch:
                raise KeyError(
                    f"DepthModule.forward_batch: batch has no {key!r} (keys: {sorted(batch)})"
                )
        gt_poses = self.use_gt_poses if gt_poses is None else gt_poses
        pose_key = "T_ref_tgt_gt" if gt_poses else "T_ref_tgt"
        if pose_key not in batch:
            raise KeyError(
                f"DepthModule: refining with ground-truth poses (use_gt_poses / training_poses="
                f"gt) but the batch has no {pose_key!r}: this dataset has no ground-truth poses"
            )
        rel_inv, aligned = self.align_prior(batch)
        inputs = {
            "image": batch["image"],
            "ga_inv": aligned.ga_inv,
            "scaffold": aligned.scaffold,
            "K": batch["K"],
            "ref_images": batch["ref_images"],
            "T_ref_tgt": batch[pose_key],
            "scaffold_raw": aligned.scaffold_raw,
            "knots": aligned.knots,
        }
        return rel_inv, aligned, inputs

    def align_prior(self, batch: dict[str, Any]) -> tuple[torch.Tensor, AlignedInputs]:
        """The pipeline's front for the target frames only: the backbone's relative inverse
        depth ``(B, 1, H, W)`` and its GA + scaffold alignment to the batch's sparse points
        (shared by :meth:`forward_batch` and the streaming path, :mod:`vimd.workflow.streaming`)."""
        for key in ("image", "sparse_depth", "sparse_valid", "K"):
            if key not in batch:
                raise KeyError(f"DepthModule: batch has no {key!r} (keys: {sorted(batch)})")
        rel_inv = self.backbone.predict(batch)
        return rel_inv, self.aligner(rel_inv, batch["sparse_depth"], batch["sparse_valid"])

    def checked_prediction(self, pred: DepthPrediction, batch: dict[str, Any]) -> DepthPrediction:
        """``pred`` with its inverse depths clamped to ``[1/max_depth, 1/min_depth]``; raises
        ``FloatingPointError`` naming the batch's images when the final one is not finite."""
        lo, hi = 1.0 / self.max_depth, 1.0 / self.min_depth
        pred = DepthPrediction(
            inv_depth=[x.clamp(lo, hi) for x in pred.inv_depth],
            inv_depth_lowres=[x.clamp(lo, hi) for x in pred.inv_depth_lowres],
            log_var=pred.log_var,
            log_var_lowres=pred.log_var_lowres,
            features=pred.features,
        )
        if not torch.isfinite(pred.final_inv_depth).all():
            raise FloatingPointError(
                f"{self.method_name} predicted NaN/inf inverse depth for images: "
                f"{self._meta_str(batch)}"
            )
        return pred

    def model_step(self, batch: dict[str, Any], stage: str) -> tuple[LossOutput, BatchOutput]:
        """Forward + loss, shared by train/val/test; raises on a non-finite loss."""
        gt_poses = self._training_gt_poses(batch) if stage == "train" else None
        out = self.forward_batch(batch, gt_poses=gt_poses)
        loss = self.loss(out.prediction, batch["gt_depth"], batch["gt_valid"])
        features = out.prediction.features
        if self.feature_loss is not None and stage == "train" and features is not None:
            if "T_ref_tgt_gt" not in batch:
                raise KeyError(
                    "model.feature_loss needs ground-truth relative poses (T_ref_tgt_gt) in the "
                    "batch; this dataset has none: set model.feature_loss=null"
                )
            corr = self.feature_loss(
                features[0],
                features[1],
                batch["gt_depth"],
                batch["gt_valid"],
                batch["K"],
                batch["T_ref_tgt_gt"][:, : features[1].shape[1]],
            )
            bs = int(batch["image"].shape[0])
            self.log("train/feature_loss", corr.loss, on_step=True, on_epoch=True, batch_size=bs)
            self.log("train/feature_acc", corr.accuracy, on_step=True, on_epoch=True, batch_size=bs)
            loss = LossOutput(loss.total + corr.loss, loss.per_prediction, loss.weights)
        if not torch.isfinite(loss.total):
            raise FloatingPointError(
                f"non-finite {stage} loss {loss.total.item()} (per prediction: "
                f"{[round(float(v), 4) for v in loss.per_prediction]}) for images: "
                f"{self._meta_str(batch)}"
            )
        return loss, out

    def _training_gt_poses(self, batch: dict[str, Any]) -> bool | None:
        """Whether a training step refines with ``T_ref_tgt_gt`` (``None``: as evaluation)."""
        if self.training_poses == "vio":
            return None
        if self.training_poses == "auto":
            have = "T_ref_tgt_gt" in batch
            if getattr(self, "_auto_poses_logged", None) != have:
                self._auto_poses_logged = have
                log.info(
                    "training_poses=auto: training with %s reference poses",
                    f"ground-truth (in {self.training_gt_fraction:.0%} of the steps, VIO in the "
                    "rest)"
                    if have
                    else "VIO (the batches carry no ground truth)",
                )
            if not have:
                return None
        # No draw at 1.0, so the generator's sequence is that of a run without the option.
        if self.training_gt_fraction < 1.0 and float(torch.rand(())) >= self.training_gt_fraction:
            return None
        return True

    def training_step(self, batch: dict[str, Any], batch_idx: int) -> torch.Tensor | None:
        """Log ``train/loss`` and ``train/loss_iter{i}``; ``None`` when nothing is trainable."""
        loss, _ = self.model_step(batch, "train")
        bs = int(batch["image"].shape[0])
        self.log(
            "train/loss", loss.total, on_step=True, on_epoch=True, prog_bar=True, batch_size=bs
        )
        for i, value in enumerate(loss.per_prediction):
            self.log(f"train/loss_iter{i}", value, on_step=True, on_epoch=True, batch_size=bs)
        if not loss.total.requires_grad:  # ga: no parameter to update
            return None
        return loss.total

    def _eval_step(self, batch: dict[str, Any], stage: str) -> BatchOutput:
        loss, out = self.model_step(batch, stage)
        bs = int(batch["image"].shape[0])
        self.log(f"{stage}/loss", loss.total, on_epoch=True, sync_dist=True, batch_size=bs)
        gt, valid = batch["gt_depth"], batch["gt_valid"].bool()
        self.metrics[f"{stage}_ga"].update(1.0 / out.ga_inv.clamp_min(1e-6), gt, valid)
        lo, hi = 1.0 / self.max_depth, 1.0 / self.min_depth
        scaffold_inv = (out.ga_inv * out.scaffold_raw).clamp(lo, hi)
        self.metrics[f"{stage}_scaffold"].update(1.0 / scaffold_inv, gt, valid)
        self.metrics[f"{stage}_model"].update(1.0 / out.prediction.final_inv_depth, gt, valid)
        if stage == "test" and out.fit is not None:
            self._count_fallbacks(batch, out.fit)
        return out

    def _count_fallbacks(self, batch: dict[str, Any], fit: torch.Tensor) -> None:
        """Log every test frame whose GA fell back (scale-only / identity) and count them, so
        a broken prior or too few sparse points never passes as a normal result."""
        paths = list((batch.get("meta") or {}).get("image_path") or [])
        for i, code in enumerate(fit.tolist()):
            key = FALLBACK_KEYS.get(int(code))
            if key is None or int(code) == FIT_AFFINE:
                continue
            self._fallbacks[key] += 1
            log.warning(
                "GA fell back to %s for %s",
                "a scale-only fit" if int(code) == FIT_SCALE else "the identity (no usable point)",
                paths[i] if i < len(paths) else f"sample {i} of the batch",
            )

    def validation_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        """Loss and metrics of GA and the model on a validation batch."""
        self._eval_step(batch, "val")

    def test_step(self, batch: dict[str, Any], batch_idx: int) -> None:
        """Loss and metrics of GA and the model on a test batch."""
        self._eval_step(batch, "test")

    def _log_metrics(self, stage: str) -> dict[str, dict[str, float]]:
        results: dict[str, dict[str, float]] = {}
        for method in METRIC_METHODS:
            metric = self.metrics[f"{stage}_{method}"]
            values = metric.compute()
            for key, value in values.items():
                if key in ("n_images", "n_empty"):
                    continue
                # already reduced over ranks by the metric; sync_dist averages equal values
                self.log(f"{stage}/{method}/{key}", value.float(), sync_dist=True)
            name = self.method_name if method == "model" else method
            results[name] = {k: float(v) for k, v in values.items()}
            metric.reset()
        return results

    def on_validation_epoch_end(self) -> None:
        self._log_metrics("val")

    def on_test_epoch_start(self) -> None:
        self._fallbacks = dict.fromkeys(FALLBACK_KEYS.values(), 0)

    def on_test_epoch_end(self) -> None:
        results = self._log_metrics("test")
        counts = torch.tensor([float(v) for v in self._fallbacks.values()], device=self.device)
        counts = self.trainer.strategy.reduce(counts, reduce_op="sum")  # summed over ranks
        for values in results.values():
            values.update(zip(self._fallbacks, counts.tolist(), strict=True))
        self._test_results = results

    def test_results(self) -> dict[str, dict[str, float]]:
        """Last test epoch: ``{"ga": {metric: mean, "n_images": n, "n_ga_scale_only": k,
        "n_ga_identity": m}, "scaffold": {...}, "<method_name>": {...}}`` (GA, GA x raw
        scaffold, the model; the GA fallback counts are the same for all three)."""
        if self._test_results is None:
            raise RuntimeError(
                "DepthModule.test_results(): no test epoch has run (call trainer.test)"
            )
        return self._test_results

    def configure_optimizers(self) -> Any:
        """Optimizer over the trainable parameters + its scheduler; ``None`` for ``ga``."""
        params = [p for p in self.parameters() if p.requires_grad]
        if not params or self.optimizer_factory is None:
            return None
        optimizer = self.optimizer_factory(params=params)
        if self.scheduler_factory is None:
            return optimizer
        scheduler = self.scheduler_factory(optimizer=optimizer)
        interval = self.scheduler_interval or getattr(scheduler, "interval", "epoch")
        return {
            "optimizer": optimizer,
            "lr_scheduler": {"scheduler": scheduler, "interval": interval, "frequency": 1},
        }
