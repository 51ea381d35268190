"""ScaleMapLearner: official state-dict layout, checkpoint layouts, gradients, output semantics."""

from __future__ import annotations

from pathlib import Path

import pytest
import timm
import torch
from safetensors.torch import save_file
from torch import nn

from vimd.models.sml import (
    SML_NORMALIZATION,
    ScaleMapLearnerNet,
    SMLModel,
    load_sml_checkpoint,
    sml_normalization,
)
from vimd.models.weights import (
    count_parameters,
    extract_state_dict,
    load_state_dict_checked,
    load_weights_file,
    strip_common_prefix,
)

# Copies of ../shared/reference/*_state_dict.txt (the official checkpoints' key listings).
REF_DIR = Path(__file__).resolve().parent / "data"
NATIVE = (48, 64)
WORK = (64, 96)  # small working size for CPU tests (the default is 288x384)


def reference_rows() -> list[tuple[str, str, str]]:
    path = REF_DIR / "sml_state_dict.txt"
    return [
        tuple(line.split("\t"))  # type: ignore[misc]
        for line in path.read_text().splitlines()
        if line.strip() and not line.startswith("#")
    ]


def describe(sd: dict[str, torch.Tensor]) -> list[tuple[str, str, str]]:
    return [
        (
            k,
            "scalar" if v.ndim == 0 else "x".join(str(s) for s in v.shape),
            str(v.dtype).removeprefix("torch."),
        )
        for k, v in sd.items()
    ]


def randomised(net: nn.Module, seed: int) -> dict[str, torch.Tensor]:
    """Give every parameter and BN statistic random values (so a load is observable)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, t in net.state_dict().items():
            if t.dtype == torch.int64:
                t.fill_(int(torch.randint(1, 100, (1,), generator=g)))
            elif name.endswith("running_var"):
                t.copy_(torch.rand(t.shape, generator=g) + 0.5)
            else:
                t.copy_(torch.randn(t.shape, generator=g) * 0.05)
    return {k: v.clone() for k, v in net.state_dict().items()}


def common_inputs(ga: torch.Tensor, scaffold: torch.Tensor) -> tuple[torch.Tensor, ...]:
    b, _, h, w = ga.shape
    return (
        torch.rand(b, 3, h, w),
        ga,
        scaffold,
        torch.eye(3).expand(b, 3, 3),
        torch.rand(b, 2, 3, h, w),
        torch.eye(4).expand(b, 2, 4, 4),
    )


def test_state_dict_equals_official_listing() -> None:
    ref = reference_rows()
    net = ScaleMapLearnerNet()
    assert len(ref) == 489
    assert describe(net.state_dict()) == ref  # keys, shapes, dtypes and order
    assert count_parameters(net) == 21_320_608
    enc = sum(p.numel() for n, p in net.named_parameters() if n.startswith("pretrained."))
    assert enc == 6_422_016  # docs/sml.md §2.2


@pytest.mark.parametrize("layout", ["optimizer_model", "lightning", "plain"])
def test_checkpoint_layouts_load_strictly(layout: str, tmp_path: Path) -> None:
    """The three layouts of docs/sml.md §9, each with exactly the listed keys, weights_only=True."""
    names = [k for k, _, _ in reference_rows()]
    src = ScaleMapLearnerNet()
    sd = randomised(src, seed=3)
    assert list(sd) == names
    if layout == "optimizer_model":
        obj: object = {"optimizer": {"state": {}, "param_groups": []}, "model": sd}
    elif layout == "lightning":
        obj = {
            "epoch": 7,
            "global_step": 1234,
            "pytorch-lightning_version": "1.9.0",
            "state_dict": {**{f"model.{k}": v for k, v in sd.items()}, "loss.w": torch.ones(1)},
        }
    else:
        obj = sd
    path = tmp_path / f"sml_{layout}.ckpt"
    torch.save(obj, path)
    model = SMLModel(checkpoint=str(path), working_hw=WORK)
    for k, v in model.net.state_dict().items():
        assert torch.equal(v, sd[k]), k


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")
def test_checkpoint_errors_and_tolerances(tmp_path: Path) -> None:
    net = ScaleMapLearnerNet()
    sd = randomised(net, seed=5)
    # Missing num_batches_tracked and a leading module. are tolerated.
    lean = {f"module.{k}": v for k, v in sd.items() if not k.endswith("num_batches_tracked")}
    torch.save(lean, tmp_path / "lean.pt")
    other = ScaleMapLearnerNet()
    load_sml_checkpoint(other, tmp_path / "lean.pt")
    assert torch.equal(other.scratch.layer4_rn.weight, sd["scratch.layer4_rn.weight"])
    # A 4-slot layer1 (no activation placeholder) is renumbered.
    four = {}
    for k, v in sd.items():
        k = k.replace("pretrained.layer1.3.", "pretrained.layer1.2.", 1)
        four[k.replace("pretrained.layer1.4.", "pretrained.layer1.3.", 1)] = v
    torch.save(four, tmp_path / "four.pt")
    load_sml_checkpoint(other, tmp_path / "four.pt")
    key = "pretrained.layer1.4.2.conv_pwl.weight"
    assert torch.equal(other.state_dict()[key], sd[key])
    # Wrong shape and a missing key are named.
    bad = dict(sd)
    bad["first.0.weight"] = torch.zeros(3, 3, 3, 3)
    del bad["scratch.layer2_rn.weight"]
    torch.save(bad, tmp_path / "bad.pt")
    with pytest.raises(RuntimeError, match=r"scratch.layer2_rn.weight.*first.0.weight: file"):
        load_sml_checkpoint(other, tmp_path / "bad.pt")
    # A pickled object is refused by weights_only=True with a clear hint.
    torch.save({"model": sd, "optimizer": nn.ReLU()}, tmp_path / "pickled.pt")
    with pytest.raises(RuntimeError, match="allow_pickle"):
        load_sml_checkpoint(other, tmp_path / "pickled.pt")
    with pytest.raises(FileNotFoundError, match="absent.ckpt"):
        SMLModel(checkpoint=str(tmp_path / "absent.ckpt"))


def test_weight_helpers(tmp_path: Path) -> None:
    sd = {"a.w": torch.ones(2), "a.b": torch.zeros(1)}
    assert set(
        strip_common_prefix({f"module.model.{k}": v for k, v in sd.items()}, ("module.", "model."))
    ) == set(sd)
    # A prefix on only some keys is part of the names, not a wrapper.
    mixed = {"model.x": torch.ones(1), "scratch.y": torch.ones(1)}
    assert strip_common_prefix(mixed, ("model.",)) == mixed
    with pytest.raises(KeyError, match="no keys starting with 'model.'"):
        extract_state_dict({"state_dict": {"net.x": torch.ones(1)}})
    with pytest.raises(TypeError, match="not tensors"):
        extract_state_dict({"x": 3})
    save_file(sd, str(tmp_path / "w.safetensors"))
    loaded = load_weights_file(tmp_path / "w.safetensors")
    assert torch.equal(loaded["a.w"], sd["a.w"])
    lin = nn.Linear(2, 1)
    with pytest.raises(RuntimeError, match=r"unexpected keys \[extra\]"):
        load_state_dict_checked(lin, {**lin.state_dict(), "extra": torch.ones(1)})


def test_gradients_reach_every_parameter_but_unused_rcu() -> None:
    torch.manual_seed(0)
    model = SMLModel(working_hw=WORK)
    model.train()
    ga = torch.rand(2, 1, *NATIVE) * 2 + 0.3
    pred = model(*common_inputs(ga, torch.rand(2, 1, *NATIVE)))
    # Loss on the low-res output: bicubic upsampling and the final clamp keep gradients too,
    # but a clamp saturated at random init could hide some; the low-res map is what trains.
    (pred.inv_depth_lowres[0].mean() + pred.inv_depth[0].mean()).backward()
    no_grad = {n for n, p in model.named_parameters() if p.grad is None}
    assert no_grad == {
        f"net.scratch.refinenet4.resConfUnit1.{c}.{t}"
        for c in ("conv1", "conv2")
        for t in ("weight", "bias")
    }
    zero = [
        n for n, p in model.named_parameters() if p.grad is not None and p.grad.abs().sum() == 0
    ]
    assert not zero, f"parameters with all-zero gradients: {zero[:5]}"


def _set_raw_output(model: SMLModel, value: float) -> None:
    """Make the network's raw output ``r`` the constant ``value`` (last 1x1 conv)."""
    last = model.net.scratch.output_conv.output_conv[4]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(value)


def test_output_semantics_known_answers() -> None:
    model = SMLModel(working_hw=WORK, min_pred=0.1, max_pred=8.0).eval()
    ga = torch.full((1, 1, *NATIVE), 0.5)
    scaffold = torch.rand(1, 1, *NATIVE)
    with torch.no_grad():
        _set_raw_output(model, 0.0)  # scales = 1 -> prediction = GA
        p = model(*common_inputs(ga, scaffold))
        assert p.log_var is None and len(p.inv_depth) == len(p.inv_depth_lowres) == 1
        assert p.final_inv_depth.shape == (1, 1, *NATIVE)
        assert p.inv_depth_lowres[0].shape == (1, 1, *WORK)
        torch.testing.assert_close(p.final_inv_depth, ga)
        _set_raw_output(model, 1.0)  # scales = 2
        torch.testing.assert_close(model(*common_inputs(ga, scaffold)).final_inv_depth, 2 * ga)
        _set_raw_output(model, -3.0)  # ReLU(1 + r) = 0 -> clamped to 1 / max_pred
        low = model(*common_inputs(ga, scaffold)).final_inv_depth
        torch.testing.assert_close(low, torch.full_like(ga, 1 / 8.0))
        _set_raw_output(model, 0.0)
        high = model(*common_inputs(torch.full_like(ga, 25.0), scaffold)).final_inv_depth
        torch.testing.assert_close(high, torch.full_like(ga, 1 / 0.1))  # clamped to 1 / min_pred
        # A sharp GA edge: bicubic overshoot is clamped back after upsampling.
        edge = torch.full_like(ga, 9.9)
        edge[..., :, : NATIVE[1] // 2] = 0.13
        out = model(*common_inputs(edge, scaffold)).final_inv_depth
        assert out.min() >= 1 / 8.0 and out.max() <= 1 / 0.1


def test_input_normalisation_uses_table_constants() -> None:
    assert sml_normalization("dpt_hybrid", 150) == (0.729, 0.210, 0.404, 0.117)
    assert sml_normalization("midas_small", 1500) == (0.728, 0.199, 0.385, 0.140)
    assert len(SML_NORMALIZATION) == 7 and all(len(t) == 3 for t in SML_NORMALIZATION.values())
    with pytest.raises(KeyError, match="known"):
        sml_normalization("dpt_giant", 150)
    with pytest.raises(KeyError, match="only defines VOID"):
        sml_normalization("dpt_hybrid", 300)
    model = SMLModel("dpt_hybrid", 500, working_hw=WORK).eval()
    seen: list[torch.Tensor] = []
    model.net.register_forward_pre_hook(lambda m, args: seen.append(args[0]))
    mean_d, std_d, mean_s, std_s = 0.735, 0.215, 0.392, 0.118
    ga = torch.full((1, 1, *NATIVE), mean_d + 2 * std_d)
    scaffold = torch.full((1, 1, *NATIVE), mean_s - std_s)
    with torch.no_grad():
        model(*common_inputs(ga, scaffold))
    x = seen[0]
    assert x.shape == (1, 2, *WORK)
    torch.testing.assert_close(x[:, 0], torch.full_like(x[:, 0], 2.0))
    torch.testing.assert_close(x[:, 1], torch.full_like(x[:, 1], -1.0))


def test_working_size_rule_and_bad_input() -> None:
    auto = SMLModel(working_hw=None)
    assert auto.working_size(480, 640) == (288, 384)  # VI-Depth's upper_bound rule
    assert SMLModel().working_size(480, 640) == (288, 384)
    with pytest.raises(ValueError, match="multiples of 32"):
        SMLModel(working_hw=(100, 384))
    model = SMLModel(working_hw=WORK)
    ga = torch.rand(1, 1, *NATIVE)
    ga[0, 0, 3, 3] = float("nan")
    with pytest.raises(FloatingPointError, match="ga_inv"):
        model(*common_inputs(ga, torch.rand(1, 1, *NATIVE)))
    with pytest.raises(ValueError, match="equal shape"):
        model(*common_inputs(torch.rand(1, 1, *NATIVE), torch.rand(1, 1, 8, 8)))


def test_pretrained_encoder_from_local_file(tmp_path: Path) -> None:
    torch.manual_seed(2)
    enc = timm.create_model("tf_efficientnet_lite3", pretrained=False)
    path = tmp_path / "tf_efficientnet_lite3.pth"
    torch.save(enc.state_dict(), path)
    net = ScaleMapLearnerNet(pretrained_encoder=str(path))
    torch.testing.assert_close(net.pretrained.layer1[0].weight, enc.conv_stem.weight)
    torch.testing.assert_close(
        net.pretrained.layer4[1][0].conv_pwl.weight, enc.blocks[6][0].conv_pwl.weight
    )
    with pytest.raises(FileNotFoundError, match="nope.pth"):
        ScaleMapLearnerNet(pretrained_encoder=str(tmp_path / "nope.pth"))


# timm tf_efficientnet_lite3 stage -> (SML layer, slot), docs/sml.md §2.1.
STAGE_SLOTS = {
    0: ("layer1", 3),
    1: ("layer1", 4),
    2: ("layer2", 0),
    3: ("layer3", 0),
    4: ("layer3", 1),
    5: ("layer4", 0),
    6: ("layer4", 1),
}


def timm_to_sml_key(key: str) -> str | None:
    """Name of a timm tf_efficientnet_lite3 key inside the SML's ``pretrained`` module."""
    head, _, rest = key.partition(".")
    if head == "conv_stem":
        return f"layer1.0.{rest}"
    if head == "bn1":
        return f"layer1.1.{rest}"
    if head == "blocks":
        stage, _, rest = rest.partition(".")
        layer, slot = STAGE_SLOTS[int(stage)]
        return f"{layer}.{slot}.{rest}"
    return None  # conv_head, bn2, classifier: not part of the SML


def test_encoder_slices_reproduce_timm_stages() -> None:
    """layer1..4 with timm's weights compute exactly timm's stem + 7 stages (TF-SAME kept)."""
    torch.manual_seed(4)
    enc = timm.create_model("tf_efficientnet_lite3", pretrained=False).eval()
    randomised(enc, seed=9)
    mapped = {timm_to_sml_key(k): v for k, v in enc.state_dict().items()}
    mapped.pop(None, None)
    net = ScaleMapLearnerNet().eval()
    net.pretrained.load_state_dict(mapped, strict=True)
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        expected = enc.blocks(enc.bn1(enc.conv_stem(x)))
        p = net.pretrained
        got = p.layer4(p.layer3(p.layer2(p.layer1(x))))
    assert got.shape == (1, 384, 2, 3)
    torch.testing.assert_close(got, expected)
