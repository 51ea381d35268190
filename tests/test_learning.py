"""Learning works: a short CPU training run on the synthetic world beats where it started.

Both refiners start as an exact copy of their base (zero-initialised output layers), so any gain
on the held-out test room (a room never seen in training) over that base is learned.

* ``model=vimd_paper`` starts from GA: after training it must be ``MIN_GAIN`` (5 %) below GA.
* ``model=vimd_large`` (the residual recipe) starts from GA x robust scaffold: before training it
  equals the scaffold row exactly; after training it must keep that gain (no more than
  ``MAX_LOSS`` above it) and so stay far below GA.

Setting: 48x64 frames, 3 training rooms x 16 frames, the ``fullres_gru_l1`` ablation with 1 GRU
iteration, 40 AdamW steps of batch 4 at lr 2e-3 (the residual recipe at its own 1e-4), seed 0.
Measured: paper refiner GA iMAE 89.21 1/km -> vimd 76.88 (13.8 % lower) with one thread, 81.21
(9.0 %) with two (float reduction order changes the 40-step trajectory, hence the 5 % bar);
residual refiner scaffold 28.79 -> vimd 28.85 (+0.2 %). About 130 s of CPU time each.
"""

from __future__ import annotations

import lightning as L
import pytest
import torch
from hydra.utils import instantiate

# The paper refiner's test iMAE must be at least this fraction below GA's.
MIN_GAIN = 0.05
# The residual refiner may end at most this fraction above the scaffold it starts from.
MAX_LOSS = 0.03

OVERRIDES = [
    "data.generation.height=48",
    "data.generation.width=64",
    "data.generation.n_train_sequences=3",
    "data.generation.n_test_sequences=1",
    "data.generation.n_frames=16",
    "data.generation.progress=false",
    "data.batch_size=4",
    "data.val_split=none",
    "model.net.working_hw=[48,64]",
    "model.net.layout.channels_last=false",
    "model.iterations=1",
    "optim.lr=2e-3",
    "ablation=fullres_gru_l1",
]


def _fit(cfg, tmp_path, steps: int) -> tuple[L.Trainer, L.LightningModule, L.LightningDataModule]:
    """Seeded, quiet CPU training of ``cfg``'s model on its data for ``steps`` steps."""
    L.seed_everything(0, workers=True)
    datamodule = instantiate(cfg.data)
    module = instantiate(cfg.model)
    trainer = L.Trainer(
        accelerator="cpu",
        max_steps=steps,
        limit_val_batches=0,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
    )
    if steps:
        trainer.fit(module, datamodule=datamodule)
    return trainer, module, datamodule


def _train_and_test(
    cfg_factory, tmp_path, model: str, steps: int = 40, extra: tuple[str, ...] = ()
) -> dict:
    cfg = cfg_factory("train", [f"model={model}", *OVERRIDES, *extra])
    trainer, module, datamodule = _fit(cfg, tmp_path, steps)
    trainer.test(module, datamodule=datamodule, verbose=False)
    results = module.test_results()
    assert results["vimd"]["n_images"] == results["ga"]["n_images"] > 0
    assert torch.isfinite(torch.tensor(results["vimd"]["imae"]))
    return results


@pytest.mark.slow
def test_paper_refiner_learns_to_beat_ga_on_held_out_rooms(cfg_factory, tmp_path) -> None:
    results = _train_and_test(cfg_factory, tmp_path, "vimd_paper")
    ga, vimd = results["ga"]["imae"], results["vimd"]["imae"]
    print(f"held-out iMAE (1/km): GA {ga:.2f}, vimd {vimd:.2f}, gain {(ga - vimd) / ga:.1%}")
    assert vimd < (1.0 - MIN_GAIN) * ga, (
        f"vimd iMAE {vimd:.2f} not {MIN_GAIN:.0%} below GA {ga:.2f}"
    )


@pytest.mark.slow
def test_residual_refiner_starts_at_and_keeps_the_scaffold_gain(cfg_factory, tmp_path) -> None:
    # The recipe's rate (the demo's and VOID's): the refiner refines a good start.
    extra = ("optim.lr=1e-4",)
    start = _train_and_test(cfg_factory, tmp_path, "vimd_large", steps=0, extra=extra)
    for key in ("mae", "rmse", "imae", "irmse"):
        assert start["vimd"][key] == pytest.approx(start["scaffold"][key], rel=1e-5), key
    results = _train_and_test(cfg_factory, tmp_path, "vimd_large", extra=extra)
    ga, sc, vimd = (results[m]["imae"] for m in ("ga", "scaffold", "vimd"))
    print(f"held-out iMAE (1/km): GA {ga:.2f}, scaffold {sc:.2f}, vimd {vimd:.2f}")
    assert vimd <= (1.0 + MAX_LOSS) * sc, f"vimd {vimd:.2f} lost the scaffold's gain ({sc:.2f})"
    assert sc < ga and vimd < (1.0 - MIN_GAIN) * ga


@pytest.mark.slow
def test_trained_refiner_reads_its_reference_poses(cfg_factory, tmp_path) -> None:
    """After training, the refiner's prediction depends on the reference poses (by more than
    0.1 mm on average): the dead multi-view branch of the first recipe changed its depth by
    2e-7 m for a 0.5 m pose error.
    A CPU-sized refiner (patch cost, no feature encoder) is trained briefly, then the
    held-out room is predicted with its VIO poses and with poses perturbed by 0.2 m / 3 deg."""
    base = [o for o in OVERRIDES if not o.startswith(("ablation=", "model.iterations="))]
    cpu = ["model=vimd_large", "model.net.widths.hidden=64", "model.net.cost.features=null"]
    cfg = cfg_factory("train", [*base, *cpu, "model.iterations=2"])
    _, module, datamodule = _fit(cfg, tmp_path, steps=30)
    module.eval()
    datamodule.setup("test")

    def predict(noise: tuple[float, float]) -> torch.Tensor:
        datamodule.set_pose_noise(*noise)
        with torch.no_grad():
            return torch.cat(
                [
                    module.forward_batch(b).prediction.final_inv_depth
                    for b in datamodule.test_dataloader()
                ]
            )

    clean, perturbed = predict((0.0, 0.0)), predict((0.2, 3.0))
    change = (1.0 / perturbed - 1.0 / clean).abs().mean().item()
    print(f"mean depth change with perturbed poses: {change * 1000:.2f} mm")
    # Measured 0.33 mm (CI, two threads); the dead branch moved 2e-7 m. Whether the poses make the
    # depth *better* is the accuracy benchmark's pose-noise target, not a CPU test's.
    assert change > 1e-4, f"the prediction ignores the poses ({change:.2e} m)"
