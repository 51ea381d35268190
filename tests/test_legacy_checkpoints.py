"""Refiners and checkpoints written by the flat-config code of commit 3b1dba3 still load and
give the same outputs (fixtures: tests/data/legacy/make_fixtures.py, made with that commit)."""

from __future__ import annotations

import logging
from pathlib import Path

import pytest
import torch
from hydra.utils import instantiate
from omegaconf import OmegaConf
from safetensors.torch import load_file

from vimd.models.refiner import VIMDRefiner
from vimd.models.refiner_upgrade import (
    FLAT_DEFAULTS,
    is_flat_refiner_config,
    upgrade_flat_refiner_config,
)
from vimd.workflow.runs.config_safety import upgrade_moved_targets
from vimd.workflow.runs.model_loader import load_model

LEGACY = Path(__file__).parent / "data" / "legacy"
INPUTS = ("image", "ga_inv", "scaffold", "K", "ref_images", "T_ref_tgt")


def _legacy_refiner(name: str) -> tuple[VIMDRefiner, dict[str, torch.Tensor]]:
    flat = OmegaConf.to_container(OmegaConf.load(LEGACY / f"{name}.yaml"))
    assert isinstance(flat, dict) and is_flat_refiner_config(flat)
    net = instantiate(OmegaConf.create(upgrade_flat_refiner_config(flat)))
    state = {k: v.float() if v.is_floating_point() else v for k, v in load_file(
        LEGACY / f"{name}.safetensors"
    ).items()}  # fmt: skip
    net.load_state_dict(state, strict=True)
    return net.eval(), load_file(LEGACY / f"{name}_io.safetensors")


@pytest.mark.parametrize("name", ["vimd_fast", "vimd_large", "vimd_paper"])
def test_legacy_refiner_gives_its_stored_outputs(name: str) -> None:
    """The upgraded flat config + the old state dict (strict) reproduce 3b1dba3's outputs."""
    net, io = _legacy_refiner(name)
    x = {k[len("input.") :]: v for k, v in io.items() if k.startswith("input.")}
    with torch.no_grad():
        pred = net(*(x[k] for k in INPUTS), scaffold_raw=x["scaffold_raw"], knots=x["knots"])
    expected = io["output.inv_depth"]
    torch.testing.assert_close(pred.inv_depth[-1], expected, atol=1e-5, rtol=0)
    torch.testing.assert_close(
        torch.stack(pred.inv_depth_lowres), io["output.inv_depth_lowres"], atol=1e-5, rtol=0
    )
    assert (pred.log_var is None) == ("output.log_var" not in io)
    if pred.log_var is not None:
        torch.testing.assert_close(pred.log_var[-1], io["output.log_var"], atol=1e-5, rtol=0)
    # The iterations change the depth: the fixture's outputs are not the base's.
    lowres = io["output.inv_depth_lowres"]
    assert float((lowres[-1] - lowres[0]).abs().amax()) > 1e-4


def test_upgrade_maps_every_flat_key() -> None:
    """All 45 keys of the flat constructor are read; the upgrade of the defaults is the
    paper's refiner (the new defaults)."""
    assert len(FLAT_DEFAULTS) == 45
    flat = {"_target_": "vimd.models.refiner.VIMDRefiner", **FLAT_DEFAULTS}
    nested = upgrade_flat_refiner_config(flat)
    assert not is_flat_refiner_config(nested)
    default = VIMDRefiner(working_hw=(32, 48), iterations=1)
    upgraded = instantiate({**nested, "working_hw": [32, 48], "iterations": 1})
    for part in ("widths", "inputs", "init", "cost", "layout"):
        assert getattr(upgraded, part) == getattr(default, part), part


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("cost_parallax", True),
        ("pose_realign", True),
        ("context_image", True),
        ("patch_grid", "target"),
        ("cost_invalid", "neutral"),
        ("cost", "sqdiff"),
    ],
)
def test_removed_option_is_refused_with_its_commit(key: str, value: object) -> None:
    flat = {"_target_": "vimd.models.refiner.VIMDRefiner", **FLAT_DEFAULTS, key: value}
    with pytest.raises(ValueError, match=rf"model\.net\.{key}=.*removed.*commit 3b1dba3") as err:
        upgrade_flat_refiner_config(flat)
    assert "\n" not in str(err.value)
    # Through the reader of stored configs too.
    with pytest.raises(ValueError, match="3b1dba3"):
        upgrade_moved_targets(OmegaConf.create({"model": {"net": flat}}), "old.yaml")


def test_legacy_lightning_checkpoint_loads(caplog: pytest.LogCaptureFixture) -> None:
    """A tiny model=vimd_fast run trained by 3b1dba3 loads through load_model (its stored
    flat config upgraded on reading) with every weight."""
    ckpt = LEGACY / "vimd_fast_run.ckpt"
    with caplog.at_level(logging.INFO):
        module, cfg = load_model(ckpt)
    assert "flat" in caplog.text
    net = module.net
    assert isinstance(net, VIMDRefiner)
    assert net.cost.features is None and net.cost.patches is not None
    assert net.cost.patches.step == 2 and net.cost.patches.pose_alignment is not None
    assert cfg.net.widths.hidden == 16 and cfg.net.cost.invalid == "consistent"
    stored = torch.load(ckpt, weights_only=True, map_location="cpu")["state_dict"]
    for k, v in module.state_dict().items():
        torch.testing.assert_close(v, stored[k], rtol=0, atol=0)
