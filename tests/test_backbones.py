"""Depth backbones: resize rules, freezing, timm_dpt (NCHW + NHWC), precomputed, DPT-Hybrid.

DPT-Hybrid (123 M parameters) is built once per module; its forwards run at 224x384 or less.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import timm
import torch
from hydra.utils import instantiate
from omegaconf import DictConfig
from safetensors.torch import save_file

from vimd.models.backbones import (
    DPTHybridBackbone,
    PrecomputedBackbone,
    TimmDPTBackbone,
)
from vimd.models.backbones.dpt_hybrid import resize_pos_embed
from vimd.models.backbones.preprocess import ImagePreprocessor, compute_resize, resize_bicubic
from vimd.models.weights import count_parameters

# Copies of ../shared/reference/*_state_dict.txt (the official checkpoints' key listings).
REF_DIR = Path(__file__).resolve().parent / "data"


def read_reference(name: str) -> list[tuple[str, str, str]]:
    """``[(key, shape, dtype)]`` of a reference state-dict listing, in file order."""
    path = REF_DIR / name
    rows = []
    for line in path.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        key, shape, dtype = line.split("\t")
        rows.append((key, shape, dtype))
    return rows


def describe(sd: dict[str, torch.Tensor]) -> list[tuple[str, str, str]]:
    """Our state dict in the reference's ``(key, shape, dtype)`` notation."""
    return [
        (
            k,
            "scalar" if v.ndim == 0 else "x".join(str(s) for s in v.shape),
            str(v.dtype).removeprefix("torch."),
        )
        for k, v in sd.items()
    ]


# -- resize rules ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("hw", "method", "expected"),
    [
        ((480, 640), "minimal", (384, 512)),  # VOID/TartanAir through DPT (docs/dpt_hybrid.md §5)
        ((480, 640), "lower_bound", (384, 512)),
        ((480, 640), "upper_bound", (288, 384)),  # the SML working size (docs/sml.md §5)
        ((384, 384), "minimal", (384, 384)),
        ((640, 480), "minimal", (512, 384)),  # portrait
        ((100, 200), "minimal", (192, 384)),  # scale 1.92 is closer to 1 than 3.84
        ((100, 200), "lower_bound", (384, 768)),  # short side reaches 384
        ((1080, 1920), "minimal", (384, 672)),  # 682.7 rounds to 672
        ((1080, 1920), "upper_bound", (224, 384)),
    ],
)
def test_compute_resize_known_sizes(
    hw: tuple[int, int], method: str, expected: tuple[int, int]
) -> None:
    assert compute_resize(*hw, target=384, method=method) == expected  # type: ignore[arg-type]


def test_preprocessor_normalises_and_validates() -> None:
    pre = ImagePreprocessor(input_hw=(64, 96))
    img = torch.stack([torch.zeros(3, 48, 64), torch.full((3, 48, 64), 0.75)])
    x = pre(img)
    assert x.shape == (2, 3, 64, 96)
    # mean = std = 0.5 maps [0, 1] to [-1, 1]: 0 -> -1, 0.75 -> 0.5 (constant images stay so).
    torch.testing.assert_close(x[0], torch.full_like(x[0], -1.0))
    torch.testing.assert_close(x[1], torch.full_like(x[1], 0.5))
    with pytest.raises(ValueError, match="multiples of 32"):
        ImagePreprocessor(input_hw=(224, 380))
    with pytest.raises(ValueError, match="resize_method"):
        ImagePreprocessor(method="nearest")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        pre(torch.zeros(3, 48, 64))


# -- timm_dpt ---------------------------------------------------------------------------------


def tiny_timm(**kw: object) -> TimmDPTBackbone:
    args: dict[str, object] = dict(
        encoder="resnet18", out_indices=(1, 2, 3, 4), features=16, input_hw=(64, 96)
    )
    args.update(kw)
    return TimmDPTBackbone(**args)  # type: ignore[arg-type]


def test_timm_dpt_default_levels_are_the_last_four() -> None:
    bb = TimmDPTBackbone(encoder="resnet18", features=16, input_hw=(64, 96))
    assert bb.reductions == [4, 8, 16, 32] and bb.channels == [64, 128, 256, 512]


def test_timm_dpt_shapes_channels_from_feature_info() -> None:
    torch.manual_seed(0)
    bb = tiny_timm()
    info = timm.create_model("resnet18", features_only=True, out_indices=(1, 2, 3, 4)).feature_info
    assert bb.channels == info.channels() == [64, 128, 256, 512]
    assert bb.reductions == [4, 8, 16, 32]
    for i, c in enumerate(bb.channels):
        assert getattr(bb.scratch, f"layer{i + 1}_rn").in_channels == c
    img = torch.rand(2, 3, 48, 64)
    out = bb(img)
    assert out.shape == (2, 1, 48, 64)
    assert torch.isfinite(out).all()
    # Default preprocessing: keep aspect, short side 384, multiple of 32.
    assert tiny_timm(input_hw=None).preprocess.network_size(480, 640) == (384, 512)


def test_timm_dpt_nhwc_encoder_is_permuted() -> None:
    torch.manual_seed(0)
    bb = TimmDPTBackbone(encoder="mambaout_femto", features=16, input_hw=(64, 96))
    assert bb.nhwc, "mambaout reports NHWC feature maps"
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        raw = bb.encoder(x)
        feats = bb.forward_features(x)
    for r, f, c, s in zip(raw, feats, bb.channels, bb.reductions, strict=True):
        assert r.shape[-1] == c  # channels last from timm
        assert f.shape == (1, c, 64 // s, 96 // s)
        torch.testing.assert_close(f, r.permute(0, 3, 1, 2))
    out = bb(torch.rand(1, 3, 48, 64))
    assert out.shape == (1, 1, 48, 64) and torch.isfinite(out).all()


def test_timm_dpt_local_pretrained_weights(tmp_path: Path) -> None:
    torch.manual_seed(1)
    ref = timm.create_model("resnet18", pretrained=False)
    path = tmp_path / "resnet18.safetensors"
    save_file(ref.state_dict(), str(path))
    bb = tiny_timm(pretrained=True, weights_path=str(path))
    torch.testing.assert_close(bb.encoder.conv1.weight, ref.conv1.weight)
    torch.testing.assert_close(bb.encoder.layer4[1].bn2.running_var, ref.layer4[1].bn2.running_var)
    with pytest.raises(FileNotFoundError, match="no file given"):
        tiny_timm(pretrained=True, weights_path=None)
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        tiny_timm(pretrained=True, weights_path=str(tmp_path / "missing.pth"))
    with pytest.raises(ValueError, match="not a timm model"):
        tiny_timm(encoder="no_such_net")


def test_frozen_backbone_stays_eval_and_gets_no_gradients() -> None:
    bb = tiny_timm()
    assert not bb.trainable
    assert all(not p.requires_grad for p in bb.parameters())
    bb.train()  # what a LightningModule does at the start of an epoch
    assert not bb.training and not any(m.training for m in bb.modules())
    out = bb.predict({"image": torch.rand(1, 3, 48, 64)})
    assert not out.requires_grad


def test_trainable_backbone_gets_gradients() -> None:
    torch.manual_seed(0)
    bb = tiny_timm(train_backbone=True)
    bb.train()
    assert bb.trainable and bb.training
    out = bb.predict({"image": torch.rand(2, 3, 48, 64)})
    assert out.requires_grad
    out.mean().backward()
    # Every parameter except the coarsest fusion block's unused RCU1 receives a gradient.
    no_grad = {n for n, p in bb.named_parameters() if p.grad is None}
    assert no_grad == {
        f"scratch.refinenet4.resConfUnit1.{c}.{t}"
        for c in ("conv1", "conv2")
        for t in ("weight", "bias")
    }


# -- precomputed -------------------------------------------------------------------------------


def test_precomputed_reads_rel_depth_and_explains_missing() -> None:
    bb = PrecomputedBackbone()
    rel = torch.rand(2, 1, 8, 12)
    out = bb.predict({"image": torch.rand(2, 3, 8, 12), "rel_depth": rel})
    torch.testing.assert_close(out, rel)
    assert count_parameters(bb) == 0 and not bb.trainable
    with pytest.raises(KeyError, match="vimd-prepare cache-depth"):
        bb.predict({"image": torch.rand(2, 3, 8, 12)})
    with pytest.raises(ValueError, match="image resolution"):
        bb.predict({"image": torch.rand(2, 3, 8, 16), "rel_depth": rel})
    with pytest.raises(ValueError, match="NaN"):
        bb.predict({"rel_depth": torch.full((1, 1, 4, 4), float("nan"))})
    with pytest.raises(RuntimeError, match="rel_depth"):
        bb(torch.rand(1, 3, 8, 12))


# -- DPT-Hybrid --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def dpt() -> DPTHybridBackbone:
    torch.manual_seed(0)
    return DPTHybridBackbone(weights_path=None, input_hw=(64, 96))


def test_dpt_hybrid_state_dict_matches_official_listing(dpt: DPTHybridBackbone) -> None:
    ref = read_reference("dpt_hybrid_state_dict.txt")
    assert len(ref) == 368
    assert describe(dpt.state_dict()) == ref  # keys, shapes, dtypes and order
    assert count_parameters(dpt) == 123_146_985
    assert not dpt.trainable and all(not p.requires_grad for p in dpt.parameters())


def test_dpt_hybrid_taps_and_output_shapes(dpt: DPTHybridBackbone) -> None:
    # The verified table of docs/dpt_hybrid.md §4 at the paper's 224x384.
    with torch.no_grad():
        feats = dpt.forward_features(torch.randn(1, 3, 224, 384))
        out = dpt.scratch(feats)
    assert [tuple(f.shape[1:]) for f in feats] == [
        (256, 56, 96),
        (512, 28, 48),
        (768, 14, 24),
        (768, 7, 12),
    ]
    assert out.shape == (1, 1, 224, 384)
    assert (out >= 0).all(), "non-negative head"
    pred = dpt.predict({"image": torch.rand(2, 3, 48, 64)})
    assert pred.shape == (2, 1, 48, 64) and torch.isfinite(pred).all()


def test_resize_pos_embed() -> None:
    pos = torch.randn(1, 1 + 24 * 24, 8)
    assert resize_pos_embed(pos, (24, 24)) is pos
    const = torch.cat([torch.zeros(1, 1, 8), torch.full((1, 576, 8), 3.0)], dim=1)
    out = resize_pos_embed(const, (14, 24))
    assert out.shape == (1, 1 + 14 * 24, 8)
    torch.testing.assert_close(out[:, 1:], torch.full((1, 336, 8), 3.0))  # bilinear keeps constants
    torch.testing.assert_close(out[:, :1], const[:, :1])  # class slot untouched


def test_dpt_hybrid_loads_official_layout_strictly(dpt: DPTHybridBackbone, tmp_path: Path) -> None:
    """A file with exactly the listed keys loads strictly; so does a ``module.``-wrapped one
    without the unused classifier head."""
    names = {k for k, _, _ in read_reference("dpt_hybrid_state_dict.txt")}
    saved = {k: v.clone() for k, v in dpt.state_dict().items()}
    assert set(saved) == names
    probes = (dpt.scratch.output_conv[4].weight, dpt.pretrained.model.blocks[3].attn.qkv.bias)
    path = tmp_path / "dpt_hybrid-midas-501f0c75.pt"
    for variant in ("exact", "wrapped"):
        if variant == "exact":
            obj = saved
        else:
            obj = {
                f"module.{k}": v
                for k, v in saved.items()
                if not k.startswith("pretrained.model.head.")
            }
        torch.save(obj, path)
        del obj
        with torch.no_grad():
            for p in probes:
                p.add_(1.0)
        dpt.load_weights(path)
        for k, v in dpt.state_dict().items():
            assert torch.equal(v, saved[k]), (variant, k)
    # One key short (not the tolerated head) -> named in the error.
    bad = {k: v for k, v in saved.items() if k != "scratch.layer1_rn.weight"}
    bad["scratch.extra.weight"] = torch.zeros(1)
    torch.save(bad, tmp_path / "bad.pt")
    del bad, saved
    with pytest.raises(RuntimeError, match=r"missing keys \[scratch.layer1_rn.weight\]"):
        dpt.load_weights(tmp_path / "bad.pt")
    with pytest.raises(FileNotFoundError, match="nowhere.pt"):
        dpt.load_weights(tmp_path / "nowhere.pt")


@pytest.mark.slow
def test_dpt_hybrid_token_path_equals_timm(dpt: DPTHybridBackbone) -> None:
    """At 384x384 our explicit taps reproduce timm's own ViT forward (norm after block 11)."""
    x = torch.randn(1, 3, 384, 384)
    vit = dpt.pretrained.model
    with torch.no_grad():
        expected = vit.forward_features(x)
        tokens: dict[int, torch.Tensor] = {}
        hooks = [vit.blocks[11].register_forward_hook(lambda m, i, o: tokens.update({11: o}))]
        dpt.forward_features(x)
        for h in hooks:
            h.remove()
    torch.testing.assert_close(vit.norm(tokens[11]), expected, rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("hw", [(288, 384), (384, 512), (224, 384), (960, 1280)])
def test_resize_bicubic_matches_opencv_inter_cubic(hw: tuple[int, int]) -> None:
    """torch bicubic (align_corners=False) is the OpenCV INTER_CUBIC the references use."""
    a = np.random.default_rng(0).random((480, 640)).astype(np.float32)
    expected = cv2.resize(a, (hw[1], hw[0]), interpolation=cv2.INTER_CUBIC)
    got = resize_bicubic(torch.from_numpy(a)[None, None], hw)[0, 0].numpy()
    # OpenCV uses fixed-point coefficients when downscaling: agreement to 1e-4 of the range.
    np.testing.assert_allclose(got, expected, atol=1e-4, rtol=0)


def test_backbone_configs_compose_and_instantiate(cfg_factory: Callable[..., DictConfig]) -> None:
    """Every ``model/backbone`` option composes into the train config and builds its class."""
    cfg = cfg_factory("train", ["model/backbone=dpt_hybrid"])
    bb = cfg.model.backbone
    assert bb._target_ == "vimd.models.backbones.DPTHybridBackbone"
    assert bb.weights_path.endswith("weights/dpt_hybrid-midas-501f0c75.pt")
    assert bb.resize_method == "minimal" and bb.input_hw is None and not bb.train_backbone
    assert isinstance(instantiate(cfg_factory("train").model.backbone), PrecomputedBackbone)
    cfg = cfg_factory(
        "train",
        [
            "model=sml",
            "model/backbone=timm_dpt",
            "model.backbone.encoder=resnet18",
            "model.backbone.features=16",
            "model.backbone.input_hw=[64,96]",
            "model.backbone.train_backbone=true",
        ],
    )
    timm_bb = instantiate(cfg.model.backbone)
    assert isinstance(timm_bb, TimmDPTBackbone) and timm_bb.trainable
    assert timm_bb.preprocess.input_hw == (64, 96) and timm_bb.reductions == [4, 8, 16, 32]


BACKBONE_OPTIONS = sorted(
    p.stem for p in (Path(__file__).parents[1] / "conf" / "model" / "backbone").glob("*.yaml")
)
# Small, weight-free settings per option so the contract runs on the CPU in seconds.
SMALL = {
    "dpt_hybrid": ["model.backbone.weights_path=null", "model.backbone.target_size=64"],
    "timm_dpt": [
        "model.backbone.encoder=resnet18",
        "model.backbone.features=16",
        "model.backbone.input_hw=[64,96]",
    ],
    "precomputed": [],
}


@pytest.mark.parametrize("option", BACKBONE_OPTIONS)
def test_every_backbone_option_keeps_the_contract(
    option: str, cfg_factory: Callable[..., DictConfig]
) -> None:
    """Each ``conf/model/backbone`` option builds from its config and ``predict`` returns finite,
    positive relative inverse depth ``(B, 1, H, W)`` at the batch's size, without gradients when
    frozen (the precomputed one reads ``rel_depth``)."""
    assert option in SMALL, f"new backbone option {option!r}: give it small settings in SMALL"
    cfg = cfg_factory("train", [f"model/backbone={option}", *SMALL[option]])
    backbone = instantiate(cfg.model.backbone).eval()
    g = torch.Generator().manual_seed(0)
    batch = {
        "image": torch.rand(2, 3, 48, 64, generator=g),
        "rel_depth": torch.rand(2, 1, 48, 64, generator=g) + 0.1,
    }
    out = backbone.predict(batch)
    assert out.shape == (2, 1, 48, 64) and torch.isfinite(out).all()
    assert not out.requires_grad
    if option == "precomputed":
        torch.testing.assert_close(out, batch["rel_depth"])
