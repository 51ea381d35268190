"""Learning works: a short CPU training run on the synthetic world beats global alignment.

The refiner starts as an exact copy of GA (zero-initialised output layers), so any gain over GA
on the held-out test room (a room never seen in training) is learned. Setting: 48x64 frames,
3 training rooms x 16 frames, the ``fullres_gru_l1`` ablation with 1 GRU iteration, 40 AdamW
steps of batch 4 at lr 2e-3, seed 0. Measured: GA iMAE 89.21 1/km, vimd 71.16 1/km (20.2 %
lower); the test asks for ``MIN_GAIN`` = 10 %. About 130 s of CPU time (2 threads).
"""

from __future__ import annotations

import lightning as L
import pytest
import torch
from hydra.utils import instantiate

# The refiner's test iMAE must be at least this fraction below GA's.
MIN_GAIN = 0.10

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
    "model.net.channels_last=false",
    "model.iterations=1",
    "optim.lr=2e-3",
    "ablation=fullres_gru_l1",
]


@pytest.mark.slow
def test_refiner_learns_to_beat_ga_on_held_out_rooms(cfg_factory, tmp_path) -> None:
    cfg = cfg_factory("train", OVERRIDES)
    L.seed_everything(0, workers=True)
    datamodule = instantiate(cfg.data)
    module = instantiate(cfg.model)
    trainer = L.Trainer(
        accelerator="cpu",
        max_steps=40,
        limit_val_batches=0,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        default_root_dir=tmp_path,
    )
    trainer.fit(module, datamodule=datamodule)
    trainer.test(module, datamodule=datamodule, verbose=False)
    results = module.test_results()
    ga, vimd = results["ga"]["imae"], results["vimd"]["imae"]
    print(f"held-out iMAE (1/km): GA {ga:.2f}, vimd {vimd:.2f}, gain {(ga - vimd) / ga:.1%}")
    assert results["vimd"]["n_images"] == results["ga"]["n_images"] > 0
    assert torch.isfinite(torch.tensor(vimd))
    assert vimd < (1.0 - MIN_GAIN) * ga, (
        f"vimd iMAE {vimd:.2f} not {MIN_GAIN:.0%} below GA {ga:.2f}"
    )
