"""VIMD refiner, its parts and the GA model: shapes, ranges, gradients, options, geometry."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from helpers.views import render_pair, rendered_views

from vimd.models.cost import FrameCodes, MultiViewCost, cost_channels
from vimd.models.cost_volume import (
    NEUTRAL_COST,
    VERTEX_MAX_SPANS,
    cosine_similarity,
    feature_cost,
    feature_cost_per_reference,
    feature_cost_volume,
    hypothesis_contrast,
    hypothesis_vertex,
    mean_over_references,
    patch_cost_volume,
    patch_descriptors,
    unpack_descriptors,
)
from vimd.models.encodings import encode_knots, encode_scaffold
from vimd.models.features import FeatureEncoder
from vimd.models.ga import GlobalAlignmentModel
from vimd.models.prediction import DepthPrediction
from vimd.models.refiner import VIMDRefiner
from vimd.models.refiner_config import CostConfig, RefinerConfigError, as_config
from vimd.models.update import SepConvGRU, same_layout
from vimd.ops.geometry import relative_pose, scale_intrinsics
from vimd.ops.pose_refinement import (
    image_gradients,
    masked_median,
    refine_relative_poses,
    solve_spd,
    twist_to_pose,
)
from vimd.workflow.streaming import StreamingRefiner

H, W = 64, 96
WORK = (32, 48)


def make_inputs(b: int = 2, r: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random but plausible refiner inputs at 64x96 (GA depth 1-4 m, small baselines)."""
    g = torch.Generator().manual_seed(seed)
    K = torch.tensor([[60.0, 0.0, W / 2 - 0.5], [0.0, 60.0, H / 2 - 0.5], [0.0, 0.0, 1.0]])
    T = torch.eye(4).repeat(b, r, 1, 1)
    T[..., :3, 3] = torch.randn(b, r, 3, generator=g) * 0.05
    return {
        "image": torch.rand(b, 3, H, W, generator=g),
        "ga_inv": 1.0 / (1.0 + 3.0 * torch.rand(b, 1, H, W, generator=g)),
        "scaffold": torch.rand(b, 1, H, W, generator=g),
        "K": K.expand(b, 3, 3).clone(),
        "ref_images": torch.rand(b, r, 3, H, W, generator=g),
        "T_ref_tgt": T,
    }


def perturb_heads(model: VIMDRefiner, scale: float = 0.05) -> None:
    """Give the zero-initialised output convs random weights (as after training)."""
    g = torch.Generator().manual_seed(1)
    heads = [model.init_head] + ([model.update.head] if model.update is not None else [])
    with torch.no_grad():
        for head in heads:
            head.out.weight.copy_(torch.randn(head.out.weight.shape, generator=g) * scale)


@pytest.mark.parametrize(
    "kwargs",
    [
        {},  # paper config
        {"iterations": 0},
        {"uncertainty": False},
        {"detach": False, "num_refs": 1},
        {"widths": {"context": 64, "projection": 128, "hidden": 96}},
        {"working_hw": None, "iterations": 1, "layout": {"channels_last": False}},
    ],
    ids=["paper", "no_gru", "no_uncert", "no_detach_1ref", "code_sizes", "native"],
)
def test_refiner_shapes_range_finite(kwargs: dict) -> None:
    kwargs = {"working_hw": WORK, **kwargs}
    model = VIMDRefiner(**kwargs)
    perturb_heads(model)
    model.train()
    pred = model(**make_inputs())
    n = 1 + model.iterations
    work = (H, W) if kwargs["working_hw"] is None else WORK
    assert len(pred.inv_depth) == len(pred.inv_depth_lowres) == n
    lo, hi = model.inv_range
    for full, low in zip(pred.inv_depth, pred.inv_depth_lowres, strict=True):
        assert full.shape == (2, 1, H, W) and low.shape == (2, 1, *work)
        assert torch.isfinite(full).all() and torch.isfinite(low).all()
        # Clamped after the bicubic upsampling: nothing leaves [1/Zmax, 1/Zmin].
        assert full.min() >= lo - 1e-7 and full.max() <= hi + 1e-7
    if model.uncertainty:
        assert pred.log_var is not None and len(pred.log_var) == n
        assert all(torch.isfinite(v).all() for v in pred.log_var)
    else:
        assert pred.log_var is None and pred.log_var_lowres is None


def test_untrained_refiner_returns_ga() -> None:
    """Zero-initialised heads: ds_init = ds = 1, so every prediction equals the input GA."""
    model = VIMDRefiner(working_hw=None, iterations=2).eval()
    x = make_inputs()
    pred = model(**x)
    torch.testing.assert_close(pred.final_inv_depth, x["ga_inv"])
    torch.testing.assert_close(pred.inv_depth_lowres[0], x["ga_inv"])


RESIDUAL = {
    "inputs": {"scaffold": "log", "depth": "log_mean"},
    "init": {"base": "scaffold", "scale": "exp", "upsample": "scale"},
    "cost": {"hypotheses": (0.9, 1.0, 1.1), "validity": True},
}
# The patch cost alone (no feature encoder) at three hypotheses.
PATCHES_ONLY = {"hypotheses": (0.9, 1.0, 1.1), "features": None, "patches": {}}


def with_raw_scaffold(x: dict[str, torch.Tensor], seed: int = 3) -> dict[str, torch.Tensor]:
    """Add a plausible un-normalised scaffold (ratios 0.7-1.4) to ``make_inputs``' batch."""
    g = torch.Generator().manual_seed(seed)
    raw = torch.exp(0.35 * (2 * torch.rand(x["ga_inv"].shape, generator=g) - 1))
    return {**x, "scaffold_raw": raw}


def test_untrained_residual_refiner_returns_ga_times_scaffold_at_native_size() -> None:
    """Day one of the residual recipe: exactly the no-learning baseline, at full resolution."""
    model = VIMDRefiner(working_hw=WORK, iterations=2, **RESIDUAL).eval()
    x = with_raw_scaffold(make_inputs())
    pred = model(**x)
    lo, hi = model.inv_range
    torch.testing.assert_close(
        pred.final_inv_depth, (x["ga_inv"] * x["scaffold_raw"]).clamp(lo, hi)
    )
    # With the paper's bicubic upsampling of the depth itself the baseline is only approximate.
    paper_up = VIMDRefiner(
        working_hw=WORK,
        iterations=2,
        **{**RESIDUAL, "init": {**RESIDUAL["init"], "upsample": "depth"}},
    )
    approx = paper_up.eval()(**x).final_inv_depth
    assert not torch.allclose(approx, pred.final_inv_depth, atol=1e-4)


def test_residual_options_shapes_gradients_and_errors() -> None:
    torch.manual_seed(0)
    model = VIMDRefiner(working_hw=WORK, iterations=2, **RESIDUAL)
    assert model.update.projection.cost_stream[0].in_channels == 3 + 1  # 3 hypotheses + valid
    perturb_heads(model)
    model.train()
    pred = model(**with_raw_scaffold(make_inputs()))
    assert len(pred.inv_depth) == 3 and all(torch.isfinite(v).all() for v in pred.inv_depth)
    loss = sum(v.mean() for v in pred.inv_depth) + sum(v.mean() for v in pred.log_var)
    loss.backward()
    assert model.context.stem[0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="scaffold_raw"):
        model(**make_inputs())
    with pytest.raises(RefinerConfigError, match=r"model\.net\.init\.base='sml'"):
        VIMDRefiner(init={"base": "sml"})
    with pytest.raises(RefinerConfigError, match=r"model\.net\.cost\.hypotheses=\[\]"):
        VIMDRefiner(cost={"hypotheses": []})
    with pytest.raises(RefinerConfigError, match=r"unknown key\(s\) model\.net\.init\.bas"):
        VIMDRefiner(init={"bas": "ga"})


def test_log_scaffold_encoding_keeps_the_correction_magnitude() -> None:
    """Min-max normalisation maps a 2 % and a 40 % correction to the same input; log does not."""
    model = VIMDRefiner(working_hw=WORK, iterations=0, **RESIDUAL)
    ramp = torch.linspace(0, 1, W).view(1, 1, 1, W).expand(1, 1, H, W)
    small, large = 1.0 + 0.02 * ramp, 1.0 + 0.4 * ramp
    norm = (ramp - ramp.min()) / (ramp.max() - ramp.min())
    enc_small = encode_scaffold(model.inputs, norm, small)
    enc_large = encode_scaffold(model.inputs, norm, large)
    assert float(enc_large.abs().max()) > 10 * float(enc_small.abs().max())
    paper = VIMDRefiner(working_hw=WORK, iterations=0)
    torch.testing.assert_close(
        encode_scaffold(paper.inputs, norm, small), encode_scaffold(paper.inputs, norm, large)
    )


def test_inference_skips_intermediate_upsampling_same_final() -> None:
    torch.manual_seed(0)
    model = VIMDRefiner(working_hw=WORK, iterations=3)
    perturb_heads(model)
    model.eval()
    x = make_inputs()
    with torch.no_grad():
        fast = model(**x)
        model.layout = dataclasses.replace(model.layout, upsample_intermediate=True)
        every = model(**x)
    assert len(fast.inv_depth) == 1 and len(fast.inv_depth_lowres) == 4
    assert len(every.inv_depth) == 4
    torch.testing.assert_close(fast.final_inv_depth, every.final_inv_depth, rtol=0, atol=0)
    torch.testing.assert_close(fast.final_log_var, every.final_log_var, rtol=0, atol=0)
    # and the iterations actually change the depth (the heads are not zero any more)
    assert (every.inv_depth[0] - every.inv_depth[-1]).abs().max() > 1e-4


def test_channels_last_does_not_change_outputs() -> None:
    torch.manual_seed(0)
    a = VIMDRefiner(working_hw=WORK, iterations=2, layout={"channels_last": True})
    b = VIMDRefiner(working_hw=WORK, iterations=2, layout={"channels_last": False})
    perturb_heads(a)
    b.load_state_dict(a.state_dict())
    a.eval()
    b.eval()
    x = make_inputs()
    with torch.no_grad():
        torch.testing.assert_close(
            a(**x).final_inv_depth, b(**x).final_inv_depth, atol=1e-5, rtol=1e-4
        )


def test_gru_inputs_stay_channels_last() -> None:
    """A one-channel plane appended to channels-last maps keeps the concatenation channels-last
    (same values), so the channels-last GRU's convolutions get [h, x] without a copy."""
    like = torch.rand(1, 3, 4, 5).contiguous(memory_format=torch.channels_last)
    plane = torch.rand(1, 1, 4, 5)
    assert not torch.cat([like, plane], 1).is_contiguous(memory_format=torch.channels_last)
    kept = torch.cat([like, same_layout(plane, like)], 1)
    assert kept.is_contiguous(memory_format=torch.channels_last) and not kept.is_contiguous()
    assert torch.equal(kept, torch.cat([like, plane], 1))
    assert same_layout(plane, like.contiguous()) is plane
    model = VIMDRefiner(working_hw=WORK, iterations=1, layout={"channels_last": True}).eval()
    seen = []
    model.update.gru.zr_h.register_forward_pre_hook(lambda m, a: seen.append(a[0]))
    with torch.no_grad():
        model(**make_inputs(b=1))
    assert seen and seen[0].is_contiguous(memory_format=torch.channels_last)
    assert not seen[0].is_contiguous()


def test_batchnorm_folding_keeps_outputs() -> None:
    torch.manual_seed(0)
    model = VIMDRefiner(working_hw=WORK, iterations=2)
    perturb_heads(model)
    with torch.no_grad():  # non-trivial BN statistics, as after training
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
    model.eval()
    fused = model.fused_for_inference()
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in fused.modules())
    assert sum(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules()) > 10  # copy only
    x = make_inputs()
    with torch.no_grad():
        a, b = model(**x), fused(**x)
    torch.testing.assert_close(b.final_inv_depth, a.final_inv_depth, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(b.final_log_var, a.final_log_var, atol=1e-4, rtol=1e-4)


def test_gradients_reach_every_parameter() -> None:
    torch.manual_seed(0)
    model = VIMDRefiner(working_hw=WORK, iterations=2)
    perturb_heads(model)
    # timm zero-initialises the last BN of every residual block (zero_init_last), which makes
    # the branch's conv gradients exactly 0 at step 0; pretrained weights have non-zero ones.
    with torch.no_grad():
        for m in model.fnet.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.weight.fill_(1.0)
    model.train()
    pred = model(**make_inputs())
    loss = sum(v.mean() for v in pred.inv_depth) + sum(v.mean() for v in pred.log_var)
    loss.backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert not missing, f"no gradient for {missing}"


def test_iteration_options_and_errors() -> None:
    model = VIMDRefiner(working_hw=WORK, iterations=2).eval()
    x = make_inputs()
    with torch.no_grad():
        assert len(model(**x, iters=0).inv_depth_lowres) == 1
        assert len(model(**x, iters=4).inv_depth_lowres) == 5
    no_gru = VIMDRefiner(working_hw=WORK, iterations=0)
    assert no_gru.fnet is None and no_gru.update is None
    with pytest.raises(ValueError, match="iterations=0"):
        no_gru(**x, iters=1)
    with pytest.raises(ValueError, match="num_refs=3"):
        VIMDRefiner(working_hw=WORK, num_refs=3)(**x)
    with pytest.raises(RefinerConfigError, match="model.net.cost must be a mapping"):
        VIMDRefiner(cost="sqdiff")  # type: ignore[arg-type]
    with pytest.raises(RefinerConfigError, match="model.net.iterations=-1"):
        VIMDRefiner(iterations=-1)
    with pytest.raises(FileNotFoundError, match="no_such_weights"):
        FeatureEncoder(pretrained_path="/nonexistent/no_such_weights.pth")


def test_feature_encoder_local_weights_roundtrip(tmp_path) -> None:
    """A local weights file is loaded into the trunk (timm, weights_only); nothing downloads."""
    import timm

    full = timm.create_model("resnet18")
    with torch.no_grad():
        full.conv1.weight.fill_(0.123)
    path = tmp_path / "resnet18_local.pth"
    torch.save(full.state_dict(), path)
    enc = FeatureEncoder(pretrained_path=str(path))
    torch.testing.assert_close(enc.trunk.conv1.weight, full.conv1.weight)
    assert enc(torch.rand(1, 3, 32, 48)).shape == (1, 64, 8, 12)


def test_sepconvgru_fused_gates_match_separate_convs() -> None:
    """The fused z/r conv is exactly the two-conv GRU of RAFT (same weights split in two)."""
    torch.manual_seed(0)
    gru = SepConvGRU(hidden_dim=8, input_dim=4)
    h, x = torch.randn(1, 8, 6, 7), torch.randn(1, 4, 6, 7)

    def step(h, x, zr, q):
        wz, wr = zr.weight.chunk(2, 0)
        bz, br = zr.bias.chunk(2, 0)
        hx = torch.cat([h, x], 1)
        pad = zr.padding
        z = torch.sigmoid(torch.nn.functional.conv2d(hx, wz, bz, padding=pad))
        r = torch.sigmoid(torch.nn.functional.conv2d(hx, wr, br, padding=pad))
        qq = torch.tanh(q(torch.cat([r * h, x], 1)))
        return (1 - z) * h + z * qq

    ref = step(step(h, x, gru.zr_h, gru.q_h), x, gru.zr_v, gru.q_v)
    torch.testing.assert_close(gru(h, x), ref)


def test_parameter_budget_paper_config() -> None:
    model = VIMDRefiner()
    n = sum(p.numel() for p in model.parameters())
    assert 2e6 < n <= 10e6, n
    assert model.context.out.out_channels == 160  # 128 hidden + 32 context


# ----------------------------------------------------------------------------------------------
# geometry: on a rendered synthetic room with true poses the cost is minimal at the true depth
# ----------------------------------------------------------------------------------------------


def test_cost_is_lowest_at_true_depth() -> None:
    data = render_pair()
    h, w = data["rgb"].shape[1:3]
    torch.manual_seed(0)
    model = VIMDRefiner(working_hw=(h, w), iterations=1).eval()
    imgs = torch.from_numpy(data["rgb"]).permute(0, 3, 1, 2).float() / 255.0
    K = torch.from_numpy(data["K"]).float()[None]
    T = torch.stack(
        [
            torch.from_numpy(relative_pose(data["poses"][i], data["poses"][0])).float()
            for i in (1, 2)
        ]
    )[None]  # (1, 2, 4, 4) target-to-reference
    depth = torch.from_numpy(data["depth"][0]).float()[None, None]
    with torch.no_grad():
        feats = model.encode_images(model.prepare_image(imgs))  # (3, 64, h/4, w/4)
        f_tgt, f_refs = feats[:1], feats[1:][None]
        feat_hw = tuple(feats.shape[-2:])
        K_feat = model.feature_intrinsics(K, (h, w), (h, w), feat_hw)
        inv = torch.nn.functional.interpolate(1.0 / depth, size=feat_hw, mode="area")
        costs = {s: feature_cost(f_tgt, f_refs, inv / s, K_feat, T) for s in (1.0, 0.8, 1.25)}
    # pixels seen by both references at every hypothesis (cost 0 elsewhere means "invalid")
    valid = (costs[1.0] > 0) & (costs[0.8] > 0) & (costs[1.25] > 0)
    assert valid.float().mean() > 0.5
    better = (costs[1.0] < costs[0.8]) & (costs[1.0] < costs[1.25])
    frac = better[valid].float().mean().item()
    assert frac > 0.7, f"true depth has the lowest cost at only {frac:.2f} of the pixels"
    # and the sign convention of T matters: the inverted poses must do clearly worse
    with torch.no_grad():
        wrong = feature_cost(f_tgt, f_refs, inv, K_feat, torch.linalg.inv(T))
    assert costs[1.0][valid].mean() < 0.8 * wrong[valid].mean()


def test_feature_intrinsics_match_geometry_scaling() -> None:
    K = torch.tensor([[[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]]])
    Kf = VIMDRefiner.feature_intrinsics(K, (480, 640), (288, 384), (72, 96))
    torch.testing.assert_close(Kf, scale_intrinsics(K, (480, 640), (72, 96)))
    torch.testing.assert_close(Kf[0, 0, 2], torch.tensor(47.5))  # centre stays the centre


# ----------------------------------------------------------------------------------------------
# streaming
# ----------------------------------------------------------------------------------------------


def test_streaming_encodes_each_frame_once_and_matches_batch_forward() -> None:
    torch.manual_seed(0)
    model = VIMDRefiner(working_hw=WORK, iterations=2, num_refs=2)
    perturb_heads(model)
    model.eval()
    g = torch.Generator().manual_seed(5)
    n = 5
    frames = torch.rand(n, 1, 3, H, W, generator=g)
    poses = torch.eye(4).repeat(n, 1, 1, 1)
    poses[:, 0, 0, 3] = torch.arange(n) * 0.1
    x = make_inputs(b=1)
    stream = StreamingRefiner(model, cache_size=3)
    preds = [stream.step(frames[i], x["ga_inv"], x["scaffold"], x["K"], poses[i]) for i in range(n)]
    assert stream.num_encoded == n and len(stream.cache) == 3
    # frame 4: references are frames 3 and 2 (most recent first); the batch path must agree
    T = torch.stack([relative_pose(poses[j], poses[4]) for j in (3, 2)], dim=1)
    with torch.no_grad():
        ref = model(frames[4], x["ga_inv"], x["scaffold"], x["K"], frames[[3, 2], 0][None], T)
    torch.testing.assert_close(preds[4].final_inv_depth, ref.final_inv_depth, atol=1e-5, rtol=1e-4)
    # first frame has no reference and still gives a finite prediction
    assert torch.isfinite(preds[0].final_inv_depth).all()
    # revisiting a cached frame id does not re-encode it
    stream.features(4, frames[4])
    assert stream.num_encoded == n


# ----------------------------------------------------------------------------------------------
# GA model
# ----------------------------------------------------------------------------------------------


def test_ga_model_returns_clamped_ga_and_has_no_parameters() -> None:
    model = GlobalAlignmentModel(min_depth=0.5, max_depth=2.0, working_hw=WORK)
    x = make_inputs()
    x["ga_inv"][0, 0, 0, 0] = 100.0
    pred = model(**x)
    assert isinstance(pred, DepthPrediction) and len(pred.inv_depth) == 1
    assert pred.log_var is None
    expected = x["ga_inv"].clamp(0.5, 2.0)
    torch.testing.assert_close(pred.final_inv_depth, expected)
    assert pred.inv_depth_lowres[0].shape == (2, 1, *WORK)
    assert sum(p.numel() for p in model.parameters()) == 0
    assert model.method_name == "ga"


def test_knot_inputs_give_density_and_mean_log_ratio() -> None:
    inputs = {**RESIDUAL["inputs"], "knots": True}
    model = VIMDRefiner(working_hw=WORK, iterations=0, **{**RESIDUAL, "inputs": inputs})
    assert model.context.stem[0].in_channels == 4
    knots = torch.zeros(1, 1, H, W)
    knots[0, 0, 20, 20], knots[0, 0, 21, 21] = 1.2, 0.9  # both near working pixel (10, 10)
    density, mean_log = encode_knots(knots, WORK)
    assert float(density.sum()) == pytest.approx(2.0, rel=0.05)  # two knots in all
    assert float(density[0, 0, 10, 10]) == float(density.max()) > 0.2
    expected = (np.log(1.2) + np.log(0.9)) / 2 / 0.25
    assert float(mean_log[0, 0, 10, 10]) == pytest.approx(expected, rel=0.2)
    assert float(mean_log[0, 0, 0, 0]) == 0.0 and float(density[0, 0, 0, 0]) == 0.0
    x = with_raw_scaffold(make_inputs(b=1))
    with pytest.raises(ValueError, match="knots"):
        model(**x)
    assert torch.isfinite(model(**x, knots=knots).final_inv_depth).all()


def test_cosine_similarity_equals_normalised_dot_and_is_finite_on_flat_patches() -> None:
    # The cost's cosine (sums of squares instead of F.normalize, which is slow over NCHW
    # channels) must equal the normalised dot product, and a zero vector (a textureless
    # zero-mean patch) must give similarity 0 with finite gradients, as F.normalize does.
    g = torch.Generator().manual_seed(0)
    a = torch.randn(2, 9, 8, 12, generator=g)
    b = torch.randn(2, 9, 8, 12, generator=g)
    ref = (F.normalize(a, dim=1) * F.normalize(b, dim=1)).sum(1, keepdim=True)
    torch.testing.assert_close(cosine_similarity(a, b), ref, atol=1e-6, rtol=0)
    torch.testing.assert_close(cosine_similarity(a, a), torch.ones_like(ref), atol=1e-6, rtol=0)
    flat = torch.zeros(1, 9, 4, 4, requires_grad=True)
    other = torch.randn(1, 9, 4, 4, generator=g, requires_grad=True)
    sim = cosine_similarity(flat, other)
    assert torch.equal(sim, torch.zeros_like(sim))
    sim.sum().backward()
    assert torch.isfinite(flat.grad).all() and torch.isfinite(other.grad).all()
    packed = F.pixel_unshuffle(a, 4)  # (2, 144, 2, 3) -> back to (2, 9, 8, 12)
    assert torch.equal(unpack_descriptors(packed), a)
    assert torch.equal(unpack_descriptors(packed[:, None].expand(2, 3, -1, -1, -1))[:, 1], a)


def test_image_cost_resolves_ten_percent_of_depth() -> None:
    # The patch cost at the working resolution must tell a 10 % depth error from the truth:
    # its channel at the true inverse depth is the lowest of the 0.9 / 1.0 / 1.1 hypotheses
    # over most feature cells, and a depth that is 10 % too far moves the minimum to 1.1.
    v = rendered_views()
    h, w = v["images"].shape[-2:]
    model = VIMDRefiner(working_hw=(h, w), iterations=1, cost=PATCHES_ONLY).eval()
    with torch.no_grad():
        packed = model.encode_images(model.prepare_image(v["images"]))
        assert model.feature_dim == 0 and packed.shape == (3, 9 * 16, h // 4, w // 4)
        inv = 1.0 / v["depth"]
        frames = FrameCodes.from_packed(packed[:1], packed[1:][None], model.cost)
        assert frames.patches is not None and frames.patches[0].shape == (1, 9, h, w)

        def lowest(inv_depth: torch.Tensor, T: torch.Tensor) -> torch.Tensor:
            cost_fn = MultiViewCost(model.cost, frames, v["K"], (h, w), (h, w), T)
            cost = cost_fn(inv_depth)
            assert cost.shape == (1, cost_fn.out_channels, h // 4, w // 4)
            return cost.argmin(dim=1)[cost.amax(dim=1) > 0]

        at_truth = lowest(inv, v["T"])
        too_far = lowest(inv / 1.1, v["T"])
        inverted = lowest(inv, torch.linalg.inv(v["T"]))
    assert at_truth.numel() > 0.5 * (h // 4) * (w // 4)
    assert (at_truth == 1).float().mean() > 0.7
    assert (too_far == 2).float().mean() > 0.6
    assert (inverted == 1).float().mean() < 0.5  # the poses matter


def test_patch_descriptors_are_zero_mean_3x3_neighbourhoods() -> None:
    # Channel k of a descriptor is the k-th pixel of the 3x3 neighbourhood (row-major, the
    # border replicated) minus the neighbourhood's mean, for RGB (its grey mean) and grey input.
    g = torch.Generator().manual_seed(0)
    rgb = torch.rand(2, 3, 7, 9, generator=g)
    grey = rgb.mean(dim=1, keepdim=True)
    padded = F.pad(grey, (1, 1, 1, 1), mode="replicate")
    neighbours = torch.stack(
        [padded[0, 0, 1 + dy : 8 + dy, 1 + dx : 10 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)]
    )
    expected = neighbours - neighbours.mean(dim=0, keepdim=True)
    torch.testing.assert_close(patch_descriptors(rgb)[0], expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(patch_descriptors(grey), patch_descriptors(rgb), atol=0, rtol=0)
    assert patch_descriptors(torch.full((1, 1, 5, 5), 0.7)).abs().max() < 1e-6  # flat: zero


def _pose_errors(T: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """``(R, 4, 4)`` poses against the truth -> ``(R, 2)`` translation (cm) and rotation (deg)."""
    dt = (T[:, :3, 3] - truth[:, :3, 3]).norm(dim=1) * 100
    cos = ((T[:, :3, :3] @ truth[:, :3, :3].transpose(1, 2)).diagonal(0, 1, 2).sum(1) - 1) / 2
    return torch.stack([dt, torch.rad2deg(torch.arccos(cos.clamp(-1, 1)))], dim=1)


# A VIO-like error of each reference's pose (translation m, rotation rad): ~1.3 cm and 0.5 deg.
POSE_ERROR = torch.tensor(
    [[0.01, -0.008, 0.005, 0.006, -0.005, 0.004], [-0.01, 0.006, -0.004, -0.005, 0.006, 0.003]]
)


def test_twist_to_pose_is_the_exponential_map() -> None:
    xi = torch.tensor([[0.1, -0.2, 0.3, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.3]])
    T = twist_to_pose(xi)
    torch.testing.assert_close(T[0, :3, :3], torch.eye(3))
    torch.testing.assert_close(T[0, :3, 3], xi[0, :3])
    c, s = float(np.cos(0.3)), float(np.sin(0.3))
    torch.testing.assert_close(T[1, :3, :3], torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]))
    torch.testing.assert_close(T[:, 3], torch.tensor([[0, 0, 0, 1.0]] * 2))
    ramp = torch.arange(20.0).view(1, 1, 4, 5)  # 1 per column, 5 per row
    grads = image_gradients(ramp)[..., 1:-1, 1:-1]
    assert torch.equal(grads[:, 0], torch.ones(1, 2, 3))
    assert torch.equal(grads[:, 1], torch.full((1, 2, 3), 5.0))


@pytest.mark.parametrize("exporting", [False, True])
def test_exportable_pose_ops_equal_torch_linalg(
    exporting: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The closed forms that keep the refinement exportable (the paths taken while exporting to
    # ONNX) and the eager ones equal torch's general routines: the exp map (large, small and
    # zero rotations), an SPD solve, a masked median.
    monkeypatch.setattr(torch.onnx, "is_in_onnx_export", lambda: exporting)
    g = torch.Generator().manual_seed(0)
    xi = torch.randn(6, 6, generator=g, dtype=torch.float64)
    xi[1, 3:] *= 1e-4  # below the Taylor branch's 1e-3 rad
    xi[2, 3:] = 0.0
    hat = torch.zeros(6, 4, 4, dtype=torch.float64)
    w = xi[:, 3:]
    hat[:, 0, 1], hat[:, 0, 2], hat[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    hat[:, 1, 0], hat[:, 2, 0], hat[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    hat[:, :3, 3] = xi[:, :3]
    torch.testing.assert_close(twist_to_pose(xi), torch.linalg.matrix_exp(hat))
    A = torch.randn(3, 6, 6, generator=g, dtype=torch.float64)
    H = A @ A.transpose(1, 2) + 0.1 * torch.eye(6, dtype=torch.float64)
    b = torch.randn(3, 6, generator=g, dtype=torch.float64)
    torch.testing.assert_close(solve_spd(H, b), torch.linalg.solve(H, b))
    values = torch.randn(3, 101, generator=g)
    mask = torch.rand(3, 101, generator=g) < 0.5
    mask[2] = False
    expected = torch.where(mask, values, float("nan")).nanmedian(dim=1).values
    torch.testing.assert_close(masked_median(values, mask)[:2], expected[:2])
    assert masked_median(values, mask)[2] == 0


def test_photometric_pose_refinement_recovers_a_perturbed_pose() -> None:
    # Rendered views with their true depth: a reference pose off by ~1.3 cm and 0.5 deg (the
    # VIO error of the worlds is ~0.5 cm / 0.2 deg) comes back to within a few millimetres and
    # a tenth of a degree; where the images have no texture, nothing can be observed and the
    # poses stay exactly where VIO put them.
    v = rendered_views((192, 256))
    grey, inv = v["images"].mean(dim=1, keepdim=True), 1.0 / v["depth"]
    noisy = (twist_to_pose(POSE_ERROR) @ v["T"][0])[None]
    before = _pose_errors(noisy[0], v["T"][0])
    assert (before[:, 0] > 1.1).all() and (before[:, 1] > 0.45).all()
    refined = refine_relative_poses(grey[:1], grey[1:][None], inv, v["K"], noisy, iterations=5)
    after = _pose_errors(refined[0], v["T"][0])
    assert (after[:, 0] < 0.4).all() and (after[:, 1] < 0.12).all(), after
    flat = torch.full_like(grey, 0.5)
    kept = refine_relative_poses(flat[:1], flat[1:][None], inv, v["K"], noisy, iterations=5)
    assert torch.equal(kept, noisy)
    assert refine_relative_poses(grey[:1], grey[1:][None], inv, v["K"], noisy, 0) is noisy
    with pytest.raises(ValueError, match="prior_translation_m=0"):
        refine_relative_poses(grey[:1], grey[1:][None], inv, v["K"], noisy, prior_translation_m=0)


def test_cost_pose_alignment_aligns_the_descriptors_centre_channel() -> None:
    # model.net.cost.patches.pose_alignment aligns the references with the descriptors'
    # band-pass centre channel and the initial depth when the cost is built; every call of the
    # cost then warps with those poses.
    v = rendered_views((192, 256))
    h, w = v["images"].shape[-2:]
    cost = {"features": None, "patches": {"pose_alignment": {"iterations": 5}}}
    model = VIMDRefiner(working_hw=(h, w), iterations=1, cost=cost).eval()
    with torch.no_grad():
        features, desc = model.encode_frames(model.prepare_image(v["images"]))
        frames = FrameCodes((features[:1], features[1:][None]), (desc[:1], desc[1:][None]))
        noisy = (twist_to_pose(POSE_ERROR) @ v["T"][0])[None]
        inv = 1.0 / v["depth"]
        cost_fn = MultiViewCost(model.cost, frames, v["K"], (h, w), (h, w), noisy, inv)
        centre = desc[:, 4:5]
        expected = refine_relative_poses(centre[:1], centre[1:][None], inv, v["K"], noisy, 5)
    assert torch.equal(cost_fn.T_ref_tgt, expected)
    after = _pose_errors(cost_fn.T_ref_tgt[0], v["T"][0])
    assert (after[:, 0] < 0.5).all() and (after[:, 1] < 0.15).all(), after
    with pytest.raises(RefinerConfigError, match=r"pose_alignment\.iterations=0"):
        VIMDRefiner(cost={"patches": {"pose_alignment": {"iterations": 0}}})
    with pytest.raises(RefinerConfigError, match="unknown key.*model.net.cost.pose_alignment"):
        VIMDRefiner(cost={"pose_alignment": {"iterations": 3}})  # only inside the patch cost


def test_invalid_cost_of_references_that_cannot_see_the_pixel() -> None:
    # A reference moved 100 m sideways sees none of the target. With invalid="zero" it halves
    # the cost of every hypothesis (0 reads as a match); with "consistent" the cost is the
    # other reference's alone, and where no reference sees the pixel every hypothesis costs the
    # same (the cost of unrelated views), so no hypothesis is preferred without evidence.
    v = rendered_views()
    desc = patch_descriptors(v["images"])
    d_tgt, d_ref = desc[:1], desc[1:2][None]
    inv = 1.0 / v["depth"]
    away = torch.eye(4)[None, None].clone()
    away[..., 0, 3] = 100.0
    T_one = v["T"][:, :1]
    T_two = torch.cat([T_one, away], dim=1)
    d_two = torch.cat([d_ref, d_ref], dim=1)
    hyp = (0.9, 1.0, 1.1)
    one = patch_cost_volume(d_tgt, d_ref, inv, v["K"], T_one, hyp, invalid="consistent")
    zero_one = patch_cost_volume(d_tgt, d_ref, inv, v["K"], T_one, hyp)
    neutral_two = patch_cost_volume(d_tgt, d_two, inv, v["K"], T_two, hyp, invalid="consistent")
    zero_two = patch_cost_volume(d_tgt, d_two, inv, v["K"], T_two, hyp)
    seen = zero_one.amax(dim=1) > 0  # cells whose every pixel the reference sees
    seen &= (one == zero_one).all(dim=1)
    assert seen.float().mean() > 0.5
    torch.testing.assert_close(neutral_two[:, :, seen[0]], one[:, :, seen[0]])
    torch.testing.assert_close(zero_two, 0.5 * zero_one)
    blind = patch_cost_volume(d_tgt, d_ref, inv, v["K"], away, hyp, invalid="consistent")
    assert torch.equal(blind, torch.full_like(blind, NEUTRAL_COST))
    assert float(patch_cost_volume(d_tgt, d_ref, inv, v["K"], away, hyp).abs().amax()) == 0.0
    # a stream's first frame (no reference): the same neutral cost, validity 0
    first = patch_cost_volume(
        d_tgt, d_ref[:, :0], inv, v["K"], away[:, :0], hyp, True, 4, "consistent"
    )
    assert first.shape[1] == 4 and torch.equal(first[:, :3], torch.ones_like(first[:, :3]))
    assert float(first[:, 3].abs().amax()) == 0.0
    # the reduction itself, on known numbers: costs 0.2 / 0.6 with validity (1, 1), (1, 0), (0, 0)
    cost = torch.tensor([0.2, 0.6]).view(1, 2, 1, 1, 1).expand(1, 2, 1, 1, 3)
    valid = torch.tensor([[1.0, 1.0, 0.0], [1.0, 0.0, 0.0]]).view(1, 2, 1, 1, 3)
    assert mean_over_references(cost, valid, "consistent").flatten().tolist() == pytest.approx(
        [0.4, 0.2, 1.0]
    )
    assert mean_over_references(cost, valid).flatten().tolist() == pytest.approx([0.4, 0.1, 0.0])
    with pytest.raises(RefinerConfigError, match=r"model\.net\.cost\.invalid='neutral'"):
        VIMDRefiner(working_hw=WORK, cost={"invalid": "neutral"})


def test_consistent_invalid_cost_judges_every_hypothesis_by_the_same_references() -> None:
    # The second reference is moved sideways so that, near the image border, its warp leaves
    # the image at some hypotheses and not at others. With "zero" such a hypothesis sheds that
    # reference's cost and looks better; with "consistent" a pixel's hypotheses all average
    # the references valid at every one of them (the known answer, from the per-reference
    # costs), and the neutral cost where none is.
    v = rendered_views()
    d = patch_descriptors(v["images"])
    d_tgt, d_refs = d[:1], d[1:][None]
    inv = 1.0 / v["depth"].clamp_min(0.1)
    T = v["T"].clone()
    T[:, 1, 0, 3] += 0.4
    hyp = (0.8, 1.0, 1.25)
    per_ref = [feature_cost_per_reference(d_tgt, d_refs, inv * f, v["K"], T) for f in hyp]
    valid = torch.stack([val for _, val in per_ref])  # (3, 1, R, 1, H, W)
    every = valid.amin(dim=0)
    mixed = (valid.amax(dim=0) > every).any(dim=1)
    assert 0.02 < float(mixed.float().mean()) < 0.5  # the case this mode is for
    n = every.sum(dim=1)
    expected = torch.cat(
        [
            torch.where(n > 0, (c * every).sum(dim=1) / n.clamp_min(1), NEUTRAL_COST)
            for c, _ in per_ref
        ],
        dim=1,
    )
    got = patch_cost_volume(d_tgt, d_refs, inv, v["K"], T, hyp, True, 1, "consistent")
    torch.testing.assert_close(got[:, :3], expected)
    torch.testing.assert_close(got[:, 3:], every.mean(dim=1))
    feature = feature_cost_volume(
        d_tgt, d_refs, inv, v["K"], T, hyp, validity=True, invalid="consistent"
    )
    torch.testing.assert_close(feature, got)
    # "zero" at a mixed pixel: a hypothesis that loses a reference sheds its cost, so it is
    # cheaper than the same views judged consistently (0 where no reference is left)
    zero = patch_cost_volume(d_tgt, d_refs, inv, v["K"], T, hyp, False, 1)
    lost = (valid.sum(dim=2) == every.sum(dim=1, keepdim=True))[:, 0, 0] & mixed[0, 0]  # (3,H,W)
    lost &= valid.sum(dim=2)[:, 0, 0] < valid.sum(dim=2).amax(dim=0)[0, 0]
    assert lost.any()
    shed = zero[0, :3][lost]
    assert bool((shed < got[0, :3][lost]).all())
    pooled = patch_cost_volume(d_tgt, d_refs, inv, v["K"], T, hyp, True, 4, "consistent")
    torch.testing.assert_close(pooled, F.avg_pool2d(got, 4))
    first = patch_cost_volume(
        d_tgt, d_refs[:, :0], inv, v["K"], T[:, :0], hyp, True, 4, "consistent"
    )
    assert torch.equal(first[:, :3], torch.full_like(first[:, :3], NEUTRAL_COST))
    model = VIMDRefiner(
        working_hw=WORK, iterations=2, cost={"invalid": "consistent", "patches": {}}
    ).eval()
    perturb_heads(model)
    with torch.no_grad():
        assert torch.isfinite(model(**make_inputs(b=1)).final_inv_depth).all()


@pytest.mark.parametrize("alignment", [None, {"iterations": 3}])
def test_image_cost_refiner_starts_at_its_base_streams_and_checks_size(
    alignment: dict | None,
) -> None:
    # With the pose alignment the cached frames' descriptors are aligned the same way.
    with pytest.raises(RefinerConfigError, match=r"working_hw \[30, 48\] must be a multiple"):
        VIMDRefiner(working_hw=(30, 48), cost={"patches": {}})
    native = VIMDRefiner(working_hw=None, iterations=1, cost={"patches": {}})
    with pytest.raises(RefinerConfigError, match=r"working size \[30, 48\] must be a multiple"):
        native.encode_images(torch.rand(1, 3, 30, 48))
    torch.manual_seed(0)
    cost = {"patches": {"pose_alignment": alignment}}
    model = VIMDRefiner(working_hw=WORK, iterations=2, cost=cost).eval()
    x = make_inputs(b=1)
    with torch.no_grad():
        pred = model(**x)
    # zero-initialised update head: the iterations leave the initial prediction unchanged
    assert len(pred.inv_depth_lowres) == 3
    torch.testing.assert_close(pred.inv_depth_lowres[-1], pred.inv_depth_lowres[0])
    # update block sized for the extra channels; streaming caches the packed tensor per frame
    perturb_heads(model)
    n = 3
    poses = torch.eye(4).repeat(n, 1, 1, 1)
    poses[:, 0, 0, 3] = torch.arange(n) * 0.1
    frames = torch.rand(n, 1, 3, H, W, generator=torch.Generator().manual_seed(2))
    stream = StreamingRefiner(model, cache_size=3, fuse=False)
    preds = [stream.step(frames[i], x["ga_inv"], x["scaffold"], x["K"], poses[i]) for i in range(n)]
    T = torch.stack([relative_pose(poses[j], poses[2]) for j in (1, 0)], dim=1)
    with torch.no_grad():
        ref = model(frames[2], x["ga_inv"], x["scaffold"], x["K"], frames[[1, 0], 0][None], T)
    torch.testing.assert_close(preds[2].final_inv_depth, ref.final_inv_depth, atol=1e-5, rtol=1e-4)


@pytest.mark.parametrize("features", [None, {}], ids=["patches", "features_and_patches"])
def test_packed_frames_refine_as_the_unpacked_ones(features: dict | None) -> None:
    """refine() on encode_images' packed tensors (the exported graph's layout) gives what
    forward() gives from encode_frames' unpacked patch channels, which skip the packing."""
    torch.manual_seed(0)
    cost = {"hypotheses": (0.9, 1.0, 1.1), "features": features, "patches": {}}
    model = VIMDRefiner(working_hw=WORK, iterations=2, cost=cost)
    perturb_heads(model)
    model.eval()
    x = make_inputs(b=1)
    frames = torch.cat([x["image"][:, None], x["ref_images"]], dim=1).flatten(0, 1)
    with torch.no_grad():
        images = model.prepare_image(frames)
        features, patches = model.encode_frames(images)
        packed = model.encode_images(images)
        ref = model(**x)
        out = model.refine(
            x["ga_inv"], x["scaffold"], x["K"], packed[:1], packed[None, 1:], x["T_ref_tgt"]
        )
    assert features.shape == (3, model.feature_dim, WORK[0] // 4, WORK[1] // 4)
    assert patches is not None and patches.shape == (3, 9, *WORK)
    assert torch.equal(packed[:, model.feature_dim :], F.pixel_unshuffle(patches, 4))
    # to float rounding: the encoder's channels-last features are copied by the packing
    torch.testing.assert_close(out.final_inv_depth, ref.final_inv_depth, atol=1e-6, rtol=1e-6)


def test_training_forward_exposes_encoder_features_only() -> None:
    model = VIMDRefiner(working_hw=WORK, iterations=1, cost={"patches": {}}).train()
    pred = model(**make_inputs())
    assert pred.features is not None
    f_tgt, f_refs = pred.features
    assert f_tgt.shape == (2, model.feature_dim, WORK[0] // 4, WORK[1] // 4)
    assert f_refs.shape == (2, 2, model.feature_dim, WORK[0] // 4, WORK[1] // 4)
    assert model.eval()(**make_inputs()).features is None


def test_patch_cost_alone_needs_no_feature_encoder() -> None:
    with pytest.raises(RefinerConfigError, match="set model.net.cost.features or"):
        VIMDRefiner(working_hw=WORK, cost={"features": None})
    torch.manual_seed(0)
    model = VIMDRefiner(working_hw=WORK, iterations=2, cost={**PATCHES_ONLY, "validity": True})
    assert model.fnet is None and model.feature_dim == 0
    x = make_inputs()
    packed = model.encode_images(model.prepare_image(x["image"]))
    assert packed.shape == (2, 9 * 16, WORK[0] // 4, WORK[1] // 4)
    perturb_heads(model)
    pred = model.train()(**x)
    assert pred.features is None and len(pred.inv_depth) == 3
    sum(p.mean() for p in pred.inv_depth).backward()
    assert model.update is not None and model.update.head.out.weight.grad is not None
    # 3 hypotheses + the validity channel feed the update block
    assert model.update.projection.cost_stream[0].in_channels == 4


def test_hypothesis_contrast_is_the_level_and_the_differences_from_it() -> None:
    g = torch.Generator().manual_seed(0)
    cost = torch.rand(2, 4, 3, 5, generator=g)  # three hypotheses + validity
    out = hypothesis_contrast(cost, (0.9, 1.0, 1.1))
    torch.testing.assert_close(out[:, 0], cost[:, 1])
    torch.testing.assert_close(out[:, 1], cost[:, 0] - cost[:, 1])
    torch.testing.assert_close(out[:, 2], cost[:, 2] - cost[:, 1])
    assert torch.equal(out[:, 3], cost[:, 3])  # the channels after the hypotheses unchanged
    # a single hypothesis is its own level; the centre is the factor closest to 1
    assert torch.equal(hypothesis_contrast(cost, (1.0,)), cost)
    torch.testing.assert_close(hypothesis_contrast(cost, (1.0, 1.2))[:, 1], cost[:, 1] - cost[:, 0])
    with pytest.raises(ValueError, match="5 hypotheses for a cost with 4 channels"):
        hypothesis_contrast(cost, (0.8, 0.9, 1.0, 1.1, 1.2))


def cost_stream_inputs(model: VIMDRefiner) -> list[torch.Tensor]:
    """What the update's cost stream reads in each iteration of one forward of an untrained
    refiner, which (zero-initialised update head) still returns its start."""
    seen: list[torch.Tensor] = []
    model.update.projection.cost_stream.register_forward_pre_hook(lambda m, a: seen.append(a[0]))
    with torch.no_grad():
        pred = model(**make_inputs(b=1))
    torch.testing.assert_close(pred.inv_depth_lowres[-1], pred.inv_depth_lowres[0])
    return seen


def test_cost_contrast_feeds_the_update_normalised_differences(monkeypatch) -> None:
    cost = {**PATCHES_ONLY, "validity": True}
    torch.manual_seed(0)
    model = VIMDRefiner(working_hw=WORK, iterations=2, cost={**cost, "contrast": True}).eval()
    first = model.update.projection.cost_stream[0]
    assert isinstance(first, torch.nn.BatchNorm2d) and first.num_features == 4
    plain = VIMDRefiner(working_hw=WORK, iterations=2, cost=cost)
    assert not isinstance(plain.update.projection.cost_stream[0], torch.nn.BatchNorm2d)
    # what the update reads is the contrast of what the cost computes
    import vimd.models.cost as cost_module

    computed: list[torch.Tensor] = []

    def recording_cost(*args, **kwargs):
        computed.append(patch_cost_volume(*args, **kwargs))
        return computed[-1]

    monkeypatch.setattr(cost_module, "patch_cost_volume", recording_cost)
    seen = cost_stream_inputs(model)
    assert len(computed) == len(seen) == 2
    for cost, read in zip(computed, seen, strict=True):
        assert cost.shape[1] == 4 and torch.equal(read, hypothesis_contrast(cost, (0.9, 1, 1.1)))
    perturb_heads(model)
    with torch.no_grad():
        assert torch.isfinite(model(**make_inputs(b=1)).final_inv_depth).all()


@pytest.mark.parametrize("hypotheses", [(0.9, 1.0, 1.1), (1.1, 0.8, 1.0, 0.9, 1.25)])
def test_hypothesis_vertex_finds_the_minimum_of_a_parabola(hypotheses: tuple[float, ...]) -> None:
    # Costs sampled from a(x - x*)^2 + c in x = log factor: the step to the vertex is x* (in
    # spans of the centre's neighbours), the curvature 2a; for any texture level c and any a.
    x = torch.tensor([math.log(f) for f in hypotheses])
    below, above = (
        math.log(max(f for f in hypotheses if f < 1)),
        math.log(min(f for f in hypotheses if f > 1)),
    )
    span = 0.5 * (above - below)
    targets = torch.tensor([0.0, 0.03, -0.05, 0.12, 0.4, -0.4])
    a = torch.tensor([4.0, 2.0, 8.0, 3.0, 4.0, 4.0])
    level = torch.tensor([0.3, 0.1, 0.5, 0.2, 0.3, 0.3])
    cost = a[:, None] * (x[None] - targets[:, None]) ** 2 + level[:, None]  # (6, n)
    validity = torch.rand(6, 1)
    out = hypothesis_vertex(torch.cat([cost, validity], 1)[..., None, None], hypotheses)
    assert out.shape == (6, 2, 1, 1)
    step, curvature = out[:, 0, 0, 0], out[:, 1, 0, 0]
    expected = (targets / span).clamp(-VERTEX_MAX_SPANS, VERTEX_MAX_SPANS)
    torch.testing.assert_close(step, expected, atol=1e-4, rtol=1e-4)
    assert step[4] == VERTEX_MAX_SPANS and step[5] == -VERTEX_MAX_SPANS  # beyond: bounded
    torch.testing.assert_close(curvature, 2 * a * span**2)
    # No minimum between the neighbours (concave): a bounded step towards the lower one.
    concave = torch.tensor([0.31, 0.32, 0.30])[None, :, None, None]  # factors 0.9 / 1 / 1.1
    step = hypothesis_vertex(concave, (0.9, 1.0, 1.1))[0, 0, 0, 0]
    assert 0 < step <= VERTEX_MAX_SPANS  # 1.1 costs less than 0.9
    with pytest.raises(ValueError, match="need a factor either side"):
        hypothesis_vertex(cost[..., None, None], (1.0, 1.1, 1.2))


def test_cost_vertex_appends_each_costs_vertex_to_what_the_update_reads() -> None:
    with pytest.raises(RefinerConfigError, match="vertex=true needs .* either side"):
        VIMDRefiner(working_hw=WORK, cost={"vertex": True})
    cost = {"hypotheses": (0.9, 1.0, 1.1), "validity": True, "vertex": True, "patches": {}}
    assert cost_channels(as_config(CostConfig, cost)) == 11
    torch.manual_seed(0)
    model = VIMDRefiner(working_hw=WORK, iterations=2, cost=cost).eval()
    # feature cost 3 + 2, validity, patch cost 3 + 2: batch-normalised before the cost stream
    first = model.update.projection.cost_stream[0]
    assert isinstance(first, torch.nn.BatchNorm2d) and first.num_features == 11
    read = cost_stream_inputs(model)[0]
    feature, patch = read[:, :6], read[:, 6:]  # [3 costs, validity, 2 vertex], [3 costs, 2]
    hyp = (0.9, 1.0, 1.1)
    torch.testing.assert_close(feature[:, 4:], hypothesis_vertex(feature[:, :3], hyp))
    torch.testing.assert_close(patch[:, 3:], hypothesis_vertex(patch[:, :3], hyp))
    perturb_heads(model)
    with torch.no_grad():
        assert torch.isfinite(model(**make_inputs(b=1)).final_inv_depth).all()


@pytest.mark.parametrize("invalid", ["zero", "consistent"])
def test_patch_cost_at_every_second_pixel_is_the_mean_of_those_pixels_costs(invalid: str) -> None:
    views = rendered_views((H, W))
    gray = views["images"].mean(1, keepdim=True)
    d = patch_descriptors(gray)
    d_tgt, d_refs = d[:1], d[1:][None]
    inv, K, T = 1.0 / views["depth"].clamp_min(0.1), views["K"], views["T"]
    hyp = (0.9, 1.0, 1.1)
    per_pixel = patch_cost_volume(d_tgt, d_refs, inv, K, T, hyp, True, 1, invalid)
    sub = per_pixel[..., ::2, ::2]  # (step - 1) // 2 = 0: pixels 0 and 2 of every 4x4 cell
    expected = F.avg_pool2d(sub, 2)
    got = patch_cost_volume(d_tgt, d_refs, inv, K, T, hyp, True, 4, invalid, step=2)
    assert got.shape == (1, 4, H // 4, W // 4)
    torch.testing.assert_close(got, expected, atol=1e-6, rtol=1e-5)
    # a pixel per cell at step 4: pixel 1 of each cell's rows and columns
    one = patch_cost_volume(d_tgt, d_refs, inv, K, T, hyp, False, 4, invalid, step=4)
    torch.testing.assert_close(one, per_pixel[:, :3, 1::4, 1::4], atol=1e-6, rtol=1e-5)
    with pytest.raises(ValueError, match="step=3 must divide stride=4"):
        patch_cost_volume(d_tgt, d_refs, inv, K, T, hyp, step=3)
    with pytest.raises(RefinerConfigError, match=r"model\.net\.cost\.patches\.step=3"):
        VIMDRefiner(working_hw=WORK, cost={"patches": {"step": 3}})
    model = VIMDRefiner(working_hw=WORK, iterations=2, cost={"patches": {"step": 2}}).eval()
    perturb_heads(model)
    with torch.no_grad():
        assert torch.isfinite(model(**make_inputs(b=1)).final_inv_depth).all()
