"""``vimd-prepare cache-depth`` on a tiny synthetic VOID tree, via the real configs and loader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hydra.utils import instantiate

from vimd.data.io import read_rgb
from vimd.data.sample import collate_samples
from vimd.models.backbones import PrecomputedBackbone
from vimd.workflow.cache_depth import compose_cache_config, main, translate_overrides


def overrides(tmp: Path) -> list[str]:
    """A tiny resnet18 DPT backbone and a 2-sequence x 4-frame 48x64 synthetic world in ``tmp``."""
    return [
        "backbone=timm_dpt",
        "backbone.encoder=resnet18",
        "backbone.features=16",
        "backbone.input_hw=[64,96]",
        "backbone.out_indices=[1,2,3,4]",
        "data=synthetic",
        "data.generation.n_train_sequences=1",
        "data.generation.n_test_sequences=1",
        "data.generation.n_frames=4",
        "data.generation.height=48",
        "data.generation.width=64",
        "data.generation.progress=false",
        f"paths.cache_dir={tmp / 'cache'}",
        f"paths.data_dir={tmp / 'data'}",
        f"paths.log_dir={tmp / 'logs'}",
        "logger=none",
    ]


def test_translate_overrides() -> None:
    assert translate_overrides(
        ["backbone=dpt_hybrid", "backbone.input_hw=[224,384]", "data=void"]
    ) == [
        "model/backbone=dpt_hybrid",
        "model.backbone.input_hw=[224,384]",
        "data=void",
    ]


def test_cache_depth_writes_skips_and_feeds_the_loader(tmp_path: Path) -> None:
    priors = tmp_path / "priors"
    args = [*overrides(tmp_path), "--cache-root", str(priors), "--no-progress"]
    assert main(args) == 0
    files = sorted(priors.rglob("relative_depth/*.npy"))
    assert len(files) == 8  # 2 sequences x 4 frames, each once

    # Known answer: the same backbone (seeded as main seeds it) applied to each image.
    cfg = compose_cache_config(
        [*translate_overrides(overrides(tmp_path)), f"data.relative_depth_root={priors}"]
    )
    torch.manual_seed(int(cfg.seed))
    backbone = instantiate(cfg.model.backbone)
    dm = instantiate(cfg.data)
    frames = [f for split in ("train", "test") for fs in dm.index_split(split).values() for f in fs]
    assert sorted(Path(f.rel_depth_path) for f in frames) == files
    for f in frames[:3]:
        # Mirrors the dataset's relative layout: <root>/void_150/data/<seq>/relative_depth/<ts>.npy
        assert Path(f.rel_depth_path).parent.name == "relative_depth"
        assert Path(f.rel_depth_path).parent.parent.name == f.sequence
        img = torch.from_numpy(read_rgb(f.image_path).transpose(2, 0, 1).copy())[None]
        with torch.no_grad():
            expected = backbone.predict({"image": img})[0, 0].numpy()
        got = np.load(f.rel_depth_path)
        assert got.dtype == np.float32 and got.shape == (48, 64)
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)

    # Finished files are skipped; --overwrite recomputes them.
    victim = files[0]
    original = np.load(victim)
    np.save(victim, np.zeros_like(original))
    stamps = {p: p.stat().st_mtime_ns for p in files}
    assert main(args) == 0
    assert {p: p.stat().st_mtime_ns for p in files} == stamps
    assert not np.load(victim).any()
    assert main([*args, "--overwrite"]) == 0
    np.testing.assert_allclose(np.load(victim), original, rtol=1e-5, atol=1e-6)
    assert not list(priors.rglob(".*.tmp")), "no temporary files left behind"

    # The data module loads the cache as rel_depth, and the precomputed backbone returns it.
    # The untrained DPT head ends in a ReLU and can output 0 over a whole frame, which the
    # loader rightly refuses as a broken prior: give the files a trained network's positive
    # range (the values stay distinct per pixel, so the comparisons below keep their meaning).
    for path in files:
        np.save(
            path,
            (np.load(path) + 1.0 + np.linspace(0, 0.1, 48 * 64).reshape(48, 64)).astype(np.float32),
        )
    dm.setup("test")
    sample = dm.datasets["test"][0]
    batch = collate_samples([sample])
    rel = PrecomputedBackbone().predict(batch)
    assert rel.shape == (1, 1, 48, 64)
    on_disk = [p for p in files if p.stem == Path(sample["meta"]["image_path"]).stem]
    assert len(on_disk) == 1
    np.testing.assert_allclose(rel[0, 0].numpy(), np.load(on_disk[0]), rtol=1e-6)
    # ... and not the synthetic world's own prior that lies beside image/.
    beside = Path(sample["meta"]["image_path"]).parent.parent / "relative_depth" / on_disk[0].name
    assert beside.is_file() and not np.allclose(np.load(beside), np.load(on_disk[0]))


def test_cache_depth_refuses_the_precomputed_backbone(tmp_path: Path) -> None:
    args = [*overrides(tmp_path)[5:], "backbone=precomputed", "--no-progress"]
    with pytest.raises(ValueError, match="runs a network"):
        main(args)
