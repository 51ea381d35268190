"""`evaluate(cfg)`: the evaluation job behind ``python eval.py`` (the paper's protocol).

``python eval.py ckpt_path=<run>/checkpoints/last.ckpt data=void`` (or ``model=ga`` without a
checkpoint) tests the test split at every requested setting and writes, in the run dir:

* ``metrics.json`` -- ``{method: {reduction %: {mae, rmse, absrel, imae, irmse, iabsrel,
  n_images[, ause_mae, ause_rmse, aurg_mae, aurg_rmse, ece]}}}``; method ``ga`` and the model's
  name, with a suffix for non-default test settings: ``vimd[iters=0]``,
  ``vimd[pose_noise=0.05m/2.5deg]``, ``vimd[runtime=openvino-bf16]``;
* ``metrics.md`` / ``metrics.csv`` -- the same as tables;
* ``uncertainty.json``, ``sparsification.png``, ``calibration.png`` -- uncertainty quality of
  models with a log-variance head (at the first reduction level, no pose noise).

Options (the ``eval`` node; each a list to sweep inside one job):
``eval.reduction=[0,10,50,80]`` (Tab. II), ``eval.pose_noise=[[0,0],[0.05,2.5]]``
(translation m, rotation deg), ``eval.iters=[0,3]`` (Tab. III), ``eval.uncertainty=true``;
``eval.runtime=torch-bf16`` runs the refiner under bf16 autocast and
``eval.runtime=onnxruntime|openvino|openvino-bf16`` from its exported graph (as ``vimd-infer
--runtime`` does), so the accuracy of a deployed runtime is measured with the
same protocol; ``eval.runtime=onnxruntime-int8|openvino-int8`` from that graph quantized to int8,
calibrated on ``eval.calibration.frames`` frames of the data's ``eval.calibration.split``
(``train``: frames the test never sees).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import lightning as L
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig, ListConfig, OmegaConf, open_dict

from vimd.data import VimdDataModule
from vimd.data.io import DatasetError
from vimd.models.depth_module import DepthModule
from vimd.models.refiner import VIMDRefiner
from vimd.ops.uncertainty import UncertaintyEvaluator
from vimd.results import (
    BASELINES,
    UNCERTAINTY_KEYS,
    Results,
    clean_metrics,
    print_results,
    reduction_key,
    uncertainty_in_mm,
    write_metrics_files,
    write_uncertainty_files,
)
from vimd.workflow.export.int8 import CALIBRATION_METHODS, calibration_inputs
from vimd.workflow.export.runtimes import INT8_RUNTIMES, RUNTIMES, use_runtime
from vimd.workflow.runs.checkpoint_files import resolve_ckpt_path
from vimd.workflow.runs.model_loader import load_model
from vimd.workflow.runs.overrides import task_overrides
from vimd.workflow.runs.records import is_fresh, remove_failed_run, write_records
from vimd.workflow.runtime import (
    OptionError,
    check_depth_ranges,
    check_seed,
    ensure_hydra_config,
    finish_wandb,
    instantiate_group,
    option_text,
    quiet_third_party,
    to_device,
)

log = logging.getLogger(__name__)


def _as_list(value: Any, default: list[Any]) -> list[Any]:
    if value is None:
        return default
    if isinstance(value, (ListConfig, list, tuple)):
        return list(OmegaConf.to_container(value) if isinstance(value, ListConfig) else value)
    return [value]


def parse_pose_noise(value: Any) -> list[tuple[float, float]]:
    """``[[t_m, r_deg], ...]``, ``[t_m, r_deg]`` or ``t_m`` (rotation 0) -> list of pairs."""
    items = _as_list(value, [[0.0, 0.0]])
    if len(items) == 2 and all(isinstance(x, (int, float)) for x in items):
        items = [items]  # a single [t, r] pair
    out = []
    for it in items:
        try:
            pair = [float(it), 0.0] if isinstance(it, (int, float)) else [float(x) for x in it]
        except (TypeError, ValueError):
            pair = []
        if len(pair) != 2 or pair[0] < 0 or pair[1] < 0:
            raise OptionError(
                "eval.pose_noise",
                value,
                f"entry {option_text(it)} is not [translation_m, rotation_deg] >= 0; use e.g. "
                "eval.pose_noise=[[0,0],[0.05,2.5]]",
            )
        out.append((pair[0], pair[1]))
    return out


def parse_reductions(value: Any, default: float) -> list[float]:
    """``eval.reduction`` as percentages in ``[0, 100)``: 100 % leaves GA no point at all (the
    fit would silently fall back to the identity), so it is refused with the key named; a level
    that leaves a frame fewer than 3 points fails on that frame (vimd.data.views.reduce_sparse)."""
    out = []
    for r in _as_list(value, [default]):
        try:
            pct = float(r)
        except (TypeError, ValueError):
            raise OptionError(
                "eval.reduction", value, f"{r!r} is not a number (percent of the sparse points)"
            ) from None
        if not 0.0 <= pct < 100.0:
            raise OptionError(
                "eval.reduction",
                value,
                f"{pct:g} % is outside [0, 100): removing every sparse point leaves GA nothing "
                "to fit; use levels such as [0,10,50,80]",
            )
        out.append(pct)
    return out


def parse_iters(value: Any) -> list[int | None]:
    """``eval.iters`` as non-negative ints (``null``: the model's own), naming the key."""
    out: list[int | None] = []
    for it in _as_list(value, [None]):
        if it is None:
            out.append(None)
            continue
        try:
            if isinstance(it, bool) or float(it) != int(float(it)) or int(float(it)) < 0:
                raise ValueError
        except (TypeError, ValueError, OverflowError):
            raise OptionError(
                "eval.iters",
                value,
                f"{it!r} is not a whole number >= 0 (refinement iterations); use e.g. "
                "eval.iters=[0,3]",
            ) from None
        out.append(int(float(it)))
    return out


def check_iters_fit(model: DepthModule, value: Any) -> None:
    """Refuse ``eval.iters`` > 0 for a refiner built without its update (``ablation=no_gru``),
    before any frame is computed."""
    net = model.net
    wanted = [it for it in parse_iters(value) if it]
    if wanted and isinstance(net, VIMDRefiner) and net.update is None:
        raise OptionError(
            "eval.iters",
            value,
            f"this {model.method_name} model was built without update iterations (iterations=0, "
            "e.g. ablation=no_gru): it runs only eval.iters=[0]",
        )


def check_references_fit(model: DepthModule, data: Any) -> None:
    """Refuse data with fewer reference frames per target (``data.references``) than the
    refiner was built for (``model.net.num_refs``), before any frame is computed."""
    net = model.net
    refs = (data or {}).get("references")
    if not isinstance(net, VIMDRefiner) or refs is None:
        return
    have = len(_as_list(refs, []))
    if have < net.num_refs:
        raise OptionError(
            "data.references",
            refs,
            f"{have} reference frame(s) per target, but this model was built for "
            f"model.net.num_refs={net.num_refs}: give as many, e.g. data.references=[-1,1]",
        )


def check_eval_options(cfg: DictConfig) -> None:
    """Every ``eval.*`` option that needs no model, checked before the data or the model is
    built: a typo fails in a second with the key named, not after a test pass."""
    ev = cfg.get("eval") or {}
    parse_reductions(ev.get("reduction"), 0.0)
    parse_pose_noise(ev.get("pose_noise"))
    parse_iters(ev.get("iters"))
    runtime = str(ev.get("runtime") or "torch")
    if runtime not in RUNTIMES:
        raise OptionError("eval.runtime", runtime, f"expected one of {', '.join(RUNTIMES)}")
    calibration_options(ev.get("calibration"))
    check_depth_ranges(cfg)


def check_test_images(results: dict[str, dict[str, float]], what: str) -> None:
    """Refuse a test pass in which no image had a valid ground-truth pixel (every metric NaN):
    an all-zero ground truth, or a range that excludes all of it."""
    counts = [int(v.get("n_images", 0)) for v in results.values()]
    if counts and max(counts) == 0:
        empty = max(int(v.get("n_empty", 0)) for v in results.values())
        raise DatasetError(
            f"{what}: none of the {empty} test images has a valid ground-truth pixel (all zero, "
            "or outside data.gt_min_depth..data.gt_max_depth and the model's "
            "eval_min_depth..eval_max_depth): check the dataset's ground-truth files and ranges"
        )


def method_key(
    method: str, iters: int | None, noise: tuple[float, float], runtime: str = "torch"
) -> str:
    """The metrics.json name of a method at a test setting (suffixes for non-defaults)."""
    tags = [] if runtime == "torch" else [f"runtime={runtime}"]
    if iters is not None:
        tags.append(f"iters={iters}")
    if noise != (0.0, 0.0):
        tags.append(f"pose_noise={noise[0]:g}m/{noise[1]:g}deg")
    return f"{method}[{','.join(tags)}]" if tags else method


def _device_for(cfg: DictConfig) -> torch.device:
    accel = str(cfg.trainer.get("accelerator", "auto"))
    if accel in ("gpu", "cuda", "auto") and torch.cuda.is_available():
        return torch.device("cuda")
    return torch.device("cpu")


@torch.no_grad()
def uncertainty_quality(
    model: DepthModule,
    dataloader: Any,
    device: torch.device,
    max_batches: int | None = None,
    num_steps: int = 20,
) -> UncertaintyEvaluator | None:
    """Sparsification and calibration of the model's final log-variance on a test loader.

    Uses the module's loss definition of the error scale (``DepthLoss.error_scale``: Laplace
    ``b``, Gaussian ``s``) and its evaluation depth range. Returns
    ``None`` for models without an uncertainty head.
    """
    distribution = "gaussian" if model.loss.kind == "gaussian" else "laplace"
    evaluator = UncertaintyEvaluator(num_steps=num_steps, distribution=distribution)
    model.eval().to(device)
    lo, hi = float(model.eval_min_depth), float(model.eval_max_depth)
    for i, batch in enumerate(dataloader):
        if max_batches is not None and i >= max_batches:
            break
        batch = to_device(batch, device)
        out = model.forward_batch(batch)
        log_var = out.prediction.final_log_var
        if log_var is None:
            return None
        scale = model.loss.error_scale(log_var.float())
        gt = batch["gt_depth"]
        valid = batch["gt_valid"].bool() & (gt > lo) & (gt < hi)
        pred = 1.0 / out.prediction.final_inv_depth
        evaluator.update(pred, gt, valid, scale)
    return evaluator if evaluator.n_images > 0 else None


def calibration_options(node: Any) -> tuple[str, int, str]:
    """``(split, frames, method)`` of ``eval.calibration`` (the int8 runtimes' calibration),
    checked before any frame is computed; an error names the key."""
    node = node or {}
    split = str(node.get("split", "train"))
    if split not in ("train", "test"):
        raise OptionError("eval.calibration.split", split, "expected train or test")
    frames = node.get("frames", 16)
    if isinstance(frames, bool) or not isinstance(frames, int) or frames < 1:
        raise OptionError("eval.calibration.frames", frames, "expected an integer >= 1")
    method = str(node.get("method", "minmax"))
    if method not in CALIBRATION_METHODS:
        raise OptionError(
            "eval.calibration.method", method, f"expected one of {', '.join(CALIBRATION_METHODS)}"
        )
    return split, frames, method


def run_evaluation(
    cfg: DictConfig,
    model: DepthModule,
    datamodule: VimdDataModule,
    trainer: L.Trainer,
) -> tuple[Results, dict[str, Any] | None]:
    """Test at every (iters, pose noise, reduction) of ``cfg.eval``; returns the results and
    the uncertainty summary (``None`` without a log-variance head or with it switched off)."""
    ev = cfg.get("eval") or {}
    base_red = float(datamodule.reduction)
    reductions = parse_reductions(ev.get("reduction"), base_red)
    noises = parse_pose_noise(ev.get("pose_noise"))
    iters_list = parse_iters(ev.get("iters"))
    runtime = str(ev.get("runtime") or "torch")
    default_iters = model.iterations
    method = model.method_name
    results: Results = {}
    for iters in iters_list:
        it = None if iters is None else int(iters)
        model.iterations = default_iters if it is None else it
        for noise in noises:
            datamodule.set_pose_noise(*noise)
            for red in reductions:
                datamodule.set_reduction(red)
                log.info(
                    "testing %s: iters=%s pose_noise=%s reduction=%s%%", method, it, noise, red
                )
                trainer.test(model, datamodule=datamodule, verbose=False)
                check_test_images(model.test_results(), "eval.py")
                for m, vals in model.test_results().items():
                    # The baselines (GA, scaffold) use neither iterations nor poses: one entry
                    # per reduction.
                    key = m if m in BASELINES else method_key(m, it, noise, runtime)
                    results.setdefault(key, {})[reduction_key(red)] = clean_metrics(vals)
    unc_summary = None
    if ev.get("uncertainty", True) and method != "ga" and model.uncertainty:
        # At the first setting of every list: the entry the summary is attached to.
        it0 = None if iters_list[0] is None else int(iters_list[0])
        model.iterations = default_iters if it0 is None else it0
        datamodule.set_pose_noise(*noises[0])
        datamodule.set_reduction(reductions[0])
        limit = cfg.trainer.get("limit_test_batches")
        max_batches = int(limit) if isinstance(limit, int) and limit > 0 else None
        evaluator = uncertainty_quality(
            model, datamodule.test_dataloader(), _device_for(cfg), max_batches
        )
        if evaluator is not None:
            unc_summary = uncertainty_in_mm(evaluator.compute())
            key = method_key(method, it0, noises[0], runtime)
            entry = results[key][reduction_key(reductions[0])]
            entry.update({k: unc_summary[k] for k in UNCERTAINTY_KEYS})
    model.iterations = default_iters
    datamodule.set_pose_noise(0.0, 0.0)
    datamodule.set_reduction(base_red)
    return results, unc_summary


def evaluate(cfg: DictConfig) -> Results:
    """Evaluate ``cfg.ckpt_path`` (or the parameter-free ``ga``) on the test split.

    A checkpoint's model is rebuilt from the checkpoint's own config plus only the model keys
    given on the command line (:func:`vimd.workflow.runs.model_loader.load_model`); the
    composed ``model`` node is used for ``model=ga`` without a checkpoint.
    """
    ensure_hydra_config(cfg)
    quiet_third_party()
    output_dir = Path(cfg.paths.output_dir)
    fresh = is_fresh(output_dir)
    loggers: list[Any] = []
    try:
        check_eval_options(cfg)
        seed = check_seed(cfg.get("seed"))
        if seed is not None:
            L.seed_everything(seed, workers=True, verbose=False)
        datamodule = instantiate(cfg.data)
        if not isinstance(datamodule, VimdDataModule):
            raise TypeError(
                f"eval.py: data must be a vimd.data.VimdDataModule, got {type(datamodule)}"
            )
        ckpt = resolve_ckpt_path(cfg.get("ckpt_path"), output_dir)
        if ckpt is not None:
            model, model_cfg = load_model(
                ckpt, composed=cfg, overrides=task_overrides(), who="eval.py"
            )
            with open_dict(cfg):
                cfg.model = model_cfg  # the record shows the model that was evaluated
            log.info("loaded %s", ckpt)
        else:
            model = instantiate(cfg.model)
        if not isinstance(model, DepthModule):
            raise TypeError(f"eval.py: model must be a vimd DepthModule, got {type(model)}")
        method = model.method_name
        ev_cfg = cfg.get("eval") or {}
        trainable = any(p.requires_grad for p in model.parameters())
        if ckpt is None and trainable and method != "ga":
            raise OptionError(
                "ckpt_path",
                None,
                f"model={method} needs ckpt_path=<file.ckpt | run dir>; only model=ga and "
                "model=scaffold evaluate without a checkpoint",
            )
        check_iters_fit(model, ev_cfg.get("iters"))
        check_references_fit(model, cfg.get("data"))
        # The refiner in another runtime (its exported graph), to measure what deployment
        # changes; GA and the scaffold stay in torch.
        runtime = str(ev_cfg.get("runtime") or "torch")
        split, frames, calib_method = calibration_options(ev_cfg.get("calibration"))
        calibration = None
        if runtime in INT8_RUNTIMES:
            calibration = calibration_inputs(
                model, datamodule.unaugmented_dataset(split), frames, model.device
            )
            log.info("%s: calibrating on %d frames of the %s split", runtime, frames, split)
        use_runtime(
            model,
            runtime,
            output_dir / ".onnx_cache",
            "eval.runtime",
            calibration=calibration,
            calibration_method=calib_method,
        )
        write_records(cfg, output_dir, extra={"ckpt_path": ckpt})
        callbacks = instantiate_group(cfg.get("callbacks"), "callback")
        loggers = instantiate_group(cfg.get("logger"), "logger")
        trainer: L.Trainer = instantiate(
            cfg.trainer,
            callbacks=callbacks,
            logger=loggers if loggers else False,
            enable_checkpointing=False,
        )
        results, unc = run_evaluation(cfg, model, datamodule, trainer)
        if trainer.is_global_zero:
            # Shown first: a failed write (a full disk) must not lose the numbers.
            print_results(results, title=f"eval: {method} ({ckpt or 'no checkpoint'})")
            written = list(write_metrics_files(results, output_dir).values())
            if unc is not None:
                written += write_uncertainty_files(unc, output_dir)
            print(f"eval.py: wrote {', '.join(p.name for p in written)} to {output_dir}")
    except BaseException:
        finish_wandb(loggers, exit_code=1)
        loggers = []
        if fresh:
            remove_failed_run(output_dir)
        raise
    finally:
        finish_wandb(loggers)
    return results
