"""DepthModule: the composed model configs, forward_batch, losses/metrics logging, optimizers."""

from __future__ import annotations

import math
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import pytest
import torch
from hydra.errors import InstantiationException
from hydra.utils import instantiate
from omegaconf import open_dict
from torch.utils.data import DataLoader

from vimd.data.sample import collate_samples
from vimd.models.depth_module import BatchOutput, DepthModule
from vimd.models.refiner import VIMDRefiner
from vimd.models.schedules import WarmupCosineLR
from vimd.workflow.callbacks import panels_from_output
from vimd.workflow.visualisation import depth_panels, inverse_to_depth

H, W = 48, 64
ABLATIONS = [
    "lowres_l1",
    "fullres_l1",
    "fullres_gru_l1",
    "full",
    "gaussian",
    "no_gru",
    "no_fullres",
    "no_uncert",
]


def make_samples(n: int = 4, seed: int = 0) -> list[dict]:
    """Samples of a tilted plane; the prior is an exact affine map of the true inverse depth."""
    g = torch.Generator().manual_seed(seed)
    v = torch.arange(H, dtype=torch.float32).view(1, H, 1).expand(1, H, W)
    samples = []
    for i in range(n):
        gt = 1.0 + 0.02 * v + 0.3 * i  # 1.0 .. 2.9 m
        sparse_valid = torch.rand(1, H, W, generator=g) < 0.05
        T = torch.eye(4).repeat(2, 1, 1)
        T[0, 0, 3], T[1, 0, 3] = 0.1, -0.1
        samples.append(
            {
                "image": torch.rand(3, H, W, generator=g),
                "rel_depth": 3.0 / gt + 0.2,  # relative inverse depth: scale 3, shift 0.2
                "sparse_depth": torch.where(sparse_valid, gt, torch.zeros_like(gt)),
                "sparse_valid": sparse_valid,
                "gt_depth": gt,
                "gt_valid": torch.ones_like(gt, dtype=torch.bool),
                "K": torch.tensor([[50.0, 0, W / 2 - 0.5], [0, 50.0, H / 2 - 0.5], [0, 0, 1]]),
                "ref_images": torch.rand(2, 3, H, W, generator=g),
                "T_ref_tgt": T,
                "meta": {
                    "dataset": "plane",
                    "sequence": "s0",
                    "timestamp": str(i),
                    "image_path": f"plane/s0/image/{i}.png",
                },
            }
        )
    return samples


def make_batch(n: int = 2) -> dict:
    return collate_samples(make_samples(n))


def build(cfg_factory, overrides: list[str]) -> DepthModule:
    cfg = cfg_factory("train", overrides)
    with open_dict(cfg):
        if "working_hw" in cfg.model.net:
            cfg.model.net.working_hw = [32, 64] if cfg.model.method_name == "sml" else [24, 32]
    torch.manual_seed(0)
    return instantiate(cfg.model)


def quiet_trainer(root: Path, **kwargs: Any) -> L.Trainer:
    """A CPU Trainer without logger, checkpoints, progress bar or summary."""
    return L.Trainer(
        accelerator="cpu",
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=root,
        **kwargs,
    )


def randomise_zero_inits(module: DepthModule) -> None:
    """Zero-initialised heads / BN gammas (timm zero_init_last) block gradients at step 0."""
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for m in module.net.modules():
            if isinstance(m, torch.nn.BatchNorm2d) and m.weight.requires_grad:
                m.weight.fill_(1.0)
        if isinstance(module.net, VIMDRefiner):
            heads = [module.net.init_head] + (
                [module.net.update.head] if module.net.update is not None else []
            )
            for head in heads:
                head.out.weight.copy_(torch.randn(head.out.weight.shape, generator=g) * 0.05)


def test_global_alignment_recovers_affine_prior(cfg_factory) -> None:
    module = build(cfg_factory, ["model=ga"]).eval()
    batch = make_batch()
    out = module.forward_batch(batch)
    assert isinstance(out, BatchOutput)
    torch.testing.assert_close(out.ga_inv, 1.0 / batch["gt_depth"], atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(out.prediction.final_inv_depth, out.ga_inv)
    assert out.scaffold.shape == (2, 1, H, W) and out.scaffold_raw.shape == (2, 1, H, W)
    assert module.method_name == "ga"


@pytest.mark.parametrize("ablation", ABLATIONS)
def test_vimd_ablations_compose_and_run(cfg_factory, ablation: str) -> None:
    module = build(cfg_factory, [f"ablation={ablation}"])
    module.train()
    batch = make_batch()
    loss, out = module.model_step(batch, "train")
    iters = module.iterations
    assert module.net.iterations == iters
    assert len(out.prediction.inv_depth) == 1 + iters
    assert (out.prediction.log_var is not None) == module.uncertainty
    assert out.prediction.final_inv_depth.shape == (2, 1, H, W)
    assert torch.isfinite(loss.total) and len(loss.per_prediction) == 1 + iters
    expected_kind = {"lowres_l1": "l1", "fullres_l1": "l1", "fullres_gru_l1": "l1"}.get(
        ablation, {"gaussian": "gaussian", "no_uncert": "l1"}.get(ablation, "laplace")
    )
    assert module.loss.kind == expected_kind
    assert module.loss.supervision == ("low" if ablation in ("lowres_l1", "no_fullres") else "full")


@pytest.mark.parametrize("model", ["sml", "ga"])
@pytest.mark.parametrize("ablation", ["full", "lowres_l1"])
def test_baselines_compose_with_ablations(cfg_factory, model: str, ablation: str) -> None:
    module = build(cfg_factory, [f"model={model}", f"ablation={ablation}"])
    module.train()
    with pytest.warns(UserWarning, match="falling back") if ablation == "full" else nullcontext():
        loss, out = module.model_step(make_batch(), "train")
    assert torch.isfinite(loss.total)
    assert out.prediction.final_inv_depth.shape == (2, 1, H, W)
    assert module.method_name == model


def test_gradients_reach_model_not_frozen_backbone(cfg_factory) -> None:
    module = build(
        cfg_factory,
        [
            "model/backbone=timm_dpt",
            "model.backbone.encoder=resnet18",
            "model.backbone.features=32",
            "model.backbone.input_hw=[32,64]",
            "model.iterations=1",
        ],
    )
    randomise_zero_inits(module)
    module.train()
    assert not module.backbone.training  # frozen backbones stay in eval mode
    loss, _ = module.model_step(make_batch(), "train")
    loss.total.backward()
    assert all(not p.requires_grad and p.grad is None for p in module.backbone.parameters())
    trainable = [(n, p) for n, p in module.net.named_parameters() if p.requires_grad]
    missing = [n for n, p in trainable if p.grad is None or p.grad.abs().sum() == 0]
    assert trainable and not missing, missing


def test_configure_optimizers_from_config(cfg_factory) -> None:
    module = build(cfg_factory, ["data=void"])
    conf = module.configure_optimizers()
    opt = conf["optimizer"]
    assert isinstance(opt, torch.optim.AdamW)
    group = opt.param_groups[0]
    assert group["lr"] == pytest.approx(1e-4) and group["weight_decay"] == pytest.approx(1e-3)
    assert tuple(group["betas"]) == (0.9, 0.999)
    sched = conf["lr_scheduler"]
    assert sched["interval"] == "epoch"
    assert sched["scheduler"].step_size == 8 and sched["scheduler"].gamma == 0.5
    n_opt = sum(p.numel() for g in opt.param_groups for p in g["params"])
    assert n_opt == sum(p.numel() for p in module.parameters() if p.requires_grad)
    assert build(cfg_factory, ["model=ga"]).configure_optimizers() is None
    stepped = build(cfg_factory, ["model.scheduler_interval=step"]).configure_optimizers()
    assert stepped["lr_scheduler"]["interval"] == "step"
    with pytest.raises(InstantiationException, match="scheduler_interval='batch'"):
        build(cfg_factory, ["model.scheduler_interval=batch"])


def test_cosine_schedule_decays_over_the_trainers_steps(cfg_factory, tmp_path) -> None:
    """`model/scheduler=cosine trainer.max_steps=N`: Lightning steps it per optimiser step, so
    step t of N runs at the cosine's rate for t (StepLR per epoch would keep the base rate
    through these two epochs)."""
    overrides = ["model/scheduler=cosine", "trainer.max_steps=4", "model.iterations=1"]
    overrides += ["model.scheduler.final_lr_ratio=0.1"]
    module = build(cfg_factory, overrides)
    conf = module.configure_optimizers()
    assert conf["lr_scheduler"]["interval"] == "step"
    assert isinstance(conf["lr_scheduler"]["scheduler"], WarmupCosineLR)
    assert conf["lr_scheduler"]["scheduler"].total_steps == 4
    used: list[float] = []

    class RecordLr(L.Callback):
        def on_train_batch_start(self, trainer, *_args) -> None:
            used.append(trainer.optimizers[0].param_groups[0]["lr"])

    trainer = quiet_trainer(tmp_path, max_steps=4, limit_val_batches=0, callbacks=[RecordLr()])
    trainer.fit(module, DataLoader(make_samples(4), batch_size=2, collate_fn=collate_samples))
    base = 1e-4  # optim.lr of the default config
    want = [base * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * t / 4))) for t in range(4)]
    assert used == pytest.approx(want, rel=1e-9)
    with pytest.raises(ValueError, match=r"total_steps=-1.*trainer\.max_steps"):
        build(cfg_factory, ["model/scheduler=cosine"]).configure_optimizers()


def test_nan_prediction_raises_with_image_paths(cfg_factory) -> None:
    module = build(cfg_factory, ["model=ga"])
    batch = make_batch()
    batch["rel_depth"][0, 0, 0, 0] = float("nan")
    with pytest.raises((FloatingPointError, ValueError), match="plane/s0/image/0.png|NaN"):
        module.model_step(batch, "train")


def test_nan_loss_raises_with_meta(cfg_factory, monkeypatch) -> None:
    module = build(cfg_factory, ["model=ga"])
    from vimd.models.losses import LossOutput

    def nan_loss(*args: object, **kwargs: object) -> LossOutput:
        return LossOutput(torch.tensor(float("nan")), [torch.tensor(float("nan"))], [1.0])

    monkeypatch.setattr(module.loss, "forward", nan_loss)
    with pytest.raises(FloatingPointError, match="plane/s0/image/1.png"):
        module.model_step(make_batch(), "train")


def test_fit_validate_test_and_results(cfg_factory, tmp_path) -> None:
    module = build(cfg_factory, ["model.iterations=1"])
    loader = DataLoader(make_samples(4), batch_size=2, collate_fn=collate_samples)
    trainer = quiet_trainer(tmp_path, max_steps=2, limit_val_batches=1)
    before = {n: p.detach().clone() for n, p in module.net.named_parameters()}
    trainer.fit(module, loader, loader)
    changed = any(not torch.equal(before[n], p) for n, p in module.net.named_parameters())
    assert changed
    logged = trainer.callback_metrics
    for key in ("train/loss", "train/loss_iter0", "train/loss_iter1", "val/loss", "val/model/imae"):
        assert key in logged, sorted(logged)
    assert "val/ga/imae" in logged and torch.isfinite(logged["val/model/imae"])
    trainer.test(module, loader, verbose=False)
    results = module.test_results()
    assert set(results) == {"ga", "scaffold", "vimd"}
    assert all(results[m]["n_images"] == 4 for m in results)
    # the prior is exact up to an affine map: GA is (almost) perfect on the plane
    assert results["ga"]["imae"] < 1.0  # 1/km


def test_ga_test_without_training(cfg_factory, tmp_path) -> None:
    module = build(cfg_factory, ["model=ga", "ablation=fullres_l1"])
    loader = DataLoader(make_samples(2), batch_size=2, collate_fn=collate_samples)
    trainer = quiet_trainer(tmp_path, max_steps=1)
    trainer.fit(module, loader)  # nothing to train: must not crash
    trainer.validate(module, loader, verbose=False)
    assert (
        "val/ga/imae" in trainer.callback_metrics and "val/model/imae" in trainer.callback_metrics
    )
    trainer.test(module, loader, verbose=False)
    res = module.test_results()
    assert set(res) == {"ga", "scaffold"} | {module.method_name}
    assert res["ga"]["n_images"] == 2 and math.isfinite(res["ga"]["imae"])
    assert res["ga"]["imae"] < 1.0  # exact affine prior


def test_dashboard_tiles_of_a_forward_pass(cfg_factory) -> None:
    """The dashboard callback's panels of the module's own output: every tile, and one colour
    scale for all metric depths (identical depth maps give identical tiles)."""
    module = build(cfg_factory, ["model=vimd_large"]).eval()  # with an uncertainty head
    randomise_zero_inits(module)
    batch = make_batch()
    out = module.forward_batch(batch)
    depth_range = (module.eval_min_depth, module.eval_max_depth)
    image, names = panels_from_output(batch, out, max_images=1, depth_range=depth_range)
    assert {"rgb", "prior", "ga", "scaffold", "pred", "gt", "error", "uncertainty"} <= set(names)
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3
    ga = inverse_to_depth(out.ga_inv[0])
    tiles = depth_panels({"ga_depth": ga, "pred_depth": ga.clone()}, depth_range)
    assert np.array_equal(tiles["pred"], tiles["ga"])


def _record_poses(module: DepthModule, monkeypatch: pytest.MonkeyPatch) -> list[torch.Tensor]:
    """The ``T_ref_tgt`` argument of every later call of ``module.net``."""
    seen: list[torch.Tensor] = []
    forward = module.net.forward

    def recording(*args: object, **kwargs: object) -> object:
        seen.append(kwargs["T_ref_tgt"])  # (B, R, 4, 4); forward_batch passes it by name
        return forward(*args, **kwargs)

    monkeypatch.setattr(module.net, "forward", recording)
    return seen


def test_training_poses_apply_to_training_steps_only(cfg_factory, monkeypatch) -> None:
    """``model.training_poses=gt`` feeds the net ``T_ref_tgt_gt`` in training steps and the VIO
    ``T_ref_tgt`` in validation; a dataset without ground-truth poses gets an error naming the
    key; ``auto`` takes them where a batch has them and VIO poses otherwise; a typo is
    refused."""
    with_gt = make_batch()
    with_gt["T_ref_tgt_gt"] = with_gt["T_ref_tgt"].clone()
    with_gt["T_ref_tgt_gt"][..., 1, 3] += 0.05  # distinguishable from the VIO poses
    vio_only = make_batch()
    module = build(cfg_factory, ["model=vimd_large", "model.training_poses=gt"])
    seen = _record_poses(module, monkeypatch)
    module.model_step(with_gt, "train")
    module.model_step(with_gt, "val")
    torch.testing.assert_close(seen[0], with_gt["T_ref_tgt_gt"])
    torch.testing.assert_close(seen[1], with_gt["T_ref_tgt"])
    with pytest.raises(KeyError, match="T_ref_tgt_gt"):
        module.model_step(vio_only, "train")
    module.model_step(vio_only, "val")  # validation never needs them
    auto = build(cfg_factory, ["model=vimd_large", "model.training_poses=auto"])
    seen = _record_poses(auto, monkeypatch)
    auto.model_step(with_gt, "train")
    auto.model_step(vio_only, "train")
    torch.testing.assert_close(seen[0], with_gt["T_ref_tgt_gt"])
    torch.testing.assert_close(seen[1], vio_only["T_ref_tgt"])
    with pytest.raises(InstantiationException, match="training_poses='GT'; use vio, gt or auto"):
        build(cfg_factory, ["model=vimd_large", "model.training_poses=GT"])


def test_training_gt_fraction_mixes_exact_and_vio_poses(cfg_factory, monkeypatch) -> None:
    """``model.training_gt_fraction=0.5`` trains about half of the steps on ``T_ref_tgt_gt`` and
    the rest on the VIO poses (seeded), validation keeps VIO poses, and a share outside [0, 1]
    is refused naming the key."""
    batch = make_batch()
    batch["T_ref_tgt_gt"] = batch["T_ref_tgt"].clone()
    batch["T_ref_tgt_gt"][..., 1, 3] += 0.05
    overrides = ["model=vimd_large", "model.training_poses=auto", "model.training_gt_fraction=0.5"]
    module = build(cfg_factory, overrides)
    seen = _record_poses(module, monkeypatch)
    torch.manual_seed(0)
    for _ in range(40):
        module.model_step(batch, "train")
    exact = sum(torch.equal(T, batch["T_ref_tgt_gt"]) for T in seen)
    vio = sum(torch.equal(T, batch["T_ref_tgt"]) for T in seen)
    assert exact + vio == 40
    assert 10 <= exact <= 30, exact  # Binomial(40, 0.5): outside this range with p < 0.2 %
    seen.clear()
    module.model_step(batch, "val")
    torch.testing.assert_close(seen[0], batch["T_ref_tgt"])
    with pytest.raises(InstantiationException, match="training_gt_fraction=1.5"):
        build(cfg_factory, [*overrides[:2], "model.training_gt_fraction=1.5"])
