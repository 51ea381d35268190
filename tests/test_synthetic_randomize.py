"""Domain randomisation of the synthetic world: ranges, prior error families, presets, workers.

Small sizes (48x64 to 64x96, a few frames) keep every test fast; the presets are composed and
instantiated but not generated (their generation is benchmarks/bench_synth.py's job).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from hydra.utils import instantiate

from vimd.data.io import encode_depth_png
from vimd.synthetic.plan import plan_sequence
from vimd.synthetic.prior import PriorOptions, monocular_prior
from vimd.synthetic.randomize import (
    PRIOR_FAMILIES,
    SCENE_FAMILIES,
    DomainRandomization,
    horizontal_fov_deg,
)
from vimd.synthetic.render import render
from vimd.synthetic.scene import SceneOptions, random_scene
from vimd.synthetic.trajectory import TrajectoryOptions, random_trajectory
from vimd.synthetic.vio import VioErrorModel
from vimd.synthetic.world import (
    WorldOptions,
    derive_seed,
    generate_sequence,
    world_options,
)
from vimd.synthetic.writers.void import void_intrinsics, write_void

H, W = 64, 96
N_DRAWS = 300


@pytest.fixture(scope="module")
def plans() -> list:
    """Per-sequence settings of N_DRAWS sequences of the default (training) ranges."""
    base = WorldOptions(randomize=DomainRandomization())
    return [plan_sequence(base, seed, H, W, void_intrinsics(H, W)) for seed in range(N_DRAWS)]


def _inside(values: list[float], lo: float, hi: float, cover: float = 0.8) -> None:
    """All values in [lo, hi], and together they span at least ``cover`` of the range."""
    v = np.asarray(values, dtype=np.float64)
    assert v.min() >= lo - 1e-9 and v.max() <= hi + 1e-9, (v.min(), v.max(), lo, hi)
    assert v.max() - v.min() >= cover * (hi - lo), (v.min(), v.max(), lo, hi)


# -- ranges ---------------------------------------------------------------------------------------


def test_drawn_camera_motion_and_density_lie_in_their_ranges(plans: list) -> None:
    r = DomainRandomization()
    _inside([horizontal_fov_deg(p.K, W) for p in plans], *r.hfov_deg)
    fps = TrajectoryOptions().fps
    _inside([p.options.trajectory.speed / fps for p in plans], *r.step_per_frame)
    _inside([p.options.trajectory.rotation_segments for p in plans], *r.rotation_segments)
    _inside([p.options.trajectory.shake_translation for p in plans], *r.shake_translation)
    counts = [p.n_points for p in plans]
    _inside(counts, *r.density, cover=0.6)  # log-uniform: the top of the range is rarer
    assert np.median(counts) < 500  # log-uniform 50-1500 has its median near 274
    _inside([p.options.exposure for p in plans], *r.exposure, cover=0.6)
    # Every scene family is drawn, in roughly the configured proportions.
    families = [p.info["family"] for p in plans]
    for name, weight in zip(r.scene_families, r.scene_weights, strict=True):
        assert abs(families.count(name) / N_DRAWS - weight) < 0.08, (name, families.count(name))


def test_drawn_vio_errors_lie_in_their_ranges(plans: list) -> None:
    r = DomainRandomization()
    errors = [p.options.vio_error for p in plans]
    _inside([e.outlier_fraction for e in errors], *r.outlier_fraction)
    _inside([e.rel_noise for e in errors], *r.rel_noise)
    _inside([e.noise_growth_depth for e in errors], *r.noise_growth_depth)
    lo = [e.outlier_range[0] for e in errors]
    hi = [e.outlier_range[1] for e in errors]
    assert min(lo) >= r.outlier_factor[0] and max(hi) <= r.outlier_factor[1] + 1e-9
    assert all(a <= b for a, b in zip(lo, hi, strict=True)) and max(hi) > 3.0  # wide factors
    drift = [p.options.vio_drift for p in plans]
    _inside([d.translation_drift for d in drift], *r.translation_drift, cover=0.6)
    _inside([d.yaw_drift_deg for d in drift], *r.yaw_drift_deg, cover=0.6)


def test_outlier_fraction_is_realised_by_the_error_model() -> None:
    rng = np.random.default_rng(0)
    for fraction in (0.0, 0.05, 0.1):
        model = VioErrorModel(outlier_fraction=fraction, outlier_range=(1.5, 4.0))
        _, factor = model.landmark_factors(20000, rng)
        outliers = factor != 1.0
        assert abs(outliers.mean() - fraction) < 0.01
        if fraction:
            f = np.exp(np.abs(np.log(factor[outliers])))
            assert f.min() >= 1.5 - 1e-9 and f.max() <= 4.0 + 1e-9


def test_prior_families_are_drawn_and_at_least_one_is_on(plans: list) -> None:
    seen: set[str] = set()
    for p in plans:
        on = p.info["prior_families"]
        assert on, "every sequence has at least one prior error family"
        seen.update(on)
        prior = p.options.prior
        assert (prior.tilt > 0) == ("tilt" in on)
        assert (prior.edge_bleed > 0) == ("edge_bleed" in on)
        assert (prior.texture_copy > 0) == ("texture_copy" in on)
        assert (prior.scale_field_std > 0) == ("scale_field" in on)
    # Training uses every family but the fine-lattice field (kept for an out-of-distribution set).
    assert seen == set(DomainRandomization().prior_families)
    assert "detail_field" in PRIOR_FAMILIES and "detail_field" not in seen


def test_generated_sequences_follow_their_plan(tmp_path: Path) -> None:
    """FOV (K.txt), per-frame motion and tracked point counts of written sequences."""
    root = tmp_path / "void_release"
    rand = {"density": [50, 400], "scene_families": list(SCENE_FAMILIES), "scene_weights": None}
    write_void(
        root,
        seed=5,
        n_train_sequences=6,
        n_test_sequences=0,
        n_frames=8,
        height=H,
        width=W,
        densities=(150,),
        workers=1,
        randomize=rand,
    )
    for seq in sorted((root / "void_150" / "data").iterdir()):
        info = json.loads((seq / "world.json").read_text())
        K = np.loadtxt(seq / "K.txt")
        assert horizontal_fov_deg(K, W) == pytest.approx(info["hfov_deg"])
        assert 50.0 <= info["hfov_deg"] <= 90.0 and 50 <= info["n_points"] <= 400
        poses = np.stack([np.loadtxt(f) for f in sorted((seq / "absolute_pose_gt").iterdir())])
        step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        # Rotation-dominant segments move 10 % of the nominal step; the walk may speed up 30 %.
        assert 0.05 * info["step_per_frame"] <= step.mean() <= 1.5 * info["step_per_frame"]
        counts = [
            int((cv2.imread(str(f), cv2.IMREAD_UNCHANGED) > 0).sum())
            for f in sorted((seq / "validity_map").iterdir())
        ]
        assert max(counts) <= info["n_points"]


def test_scene_families_have_their_geometry() -> None:
    K = void_intrinsics(H, W)
    for family, depth_check in (
        ("corridor", lambda d: np.percentile(d, 99) > 4.0),
        ("hall", lambda d: np.percentile(d, 99) > 4.0),
        ("cluttered", lambda d: np.percentile(d[d > 0], 5) < 1.0),
    ):
        fam = SCENE_FAMILIES[family]
        scene_opt = SceneOptions(**fam["scene"])
        depths = []
        for seed in range(3):
            scene = random_scene(seed, scene_opt)
            _, T = random_trajectory(scene, 3, seed, TrajectoryOptions(**fam["trajectory"]))
            depths.append(render(scene, K, T[1], H, W)[1])
            if family == "cluttered":
                assert len(scene.primitives) > 15 and scene.camera_box is not None
        assert depth_check(np.stack(depths)), family


def test_low_texture_option_flattens_surfaces() -> None:
    """plain_fraction=1: every surface nearly uniform: weak gradients inside surfaces (away
    from depth edges) and far fewer corners for the tracker."""
    K = void_intrinsics(H, W)
    for seed in (3, 4):
        grads, corners = [], []
        for plain in (0.0, 1.0):
            scene = random_scene(seed, SceneOptions(plain_fraction=plain))
            _, T = random_trajectory(scene, 2, seed)
            rgb, depth = render(scene, K, T[0], H, W)
            gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32)
            inside = np.abs(np.diff(depth, axis=1)) / depth[:, 1:] < 0.02
            grads.append(np.abs(np.diff(gray, axis=1))[inside].mean())
            corners.append(len(cv2.goodFeaturesToTrack(gray, 500, 0.01, 3)))
        assert grads[1] < 0.5 * grads[0] and corners[1] < 0.5 * corners[0], (grads, corners)


# -- prior error families -------------------------------------------------------------------------

# Only the family under test: no compression, fields, blur, noise, global scale or shift.
_CLEAN = {
    "gamma_range": (1.0, 1.0),
    "scale_field_std": 0.0,
    "shift_field_std": 0.0,
    "blur_sigma": 0.0,
    "noise_std": 0.0,
    "global_scale": (1.0, 1.0),
    "global_shift": (0.0, 0.0),
}


@pytest.fixture(scope="module")
def frame() -> tuple[np.ndarray, np.ndarray]:
    data = generate_sequence(7, 3, void_intrinsics(H, W), H, W)
    return data.images[1], data.depths[1]


def test_planar_tilt_is_a_plane_that_a_global_fit_cannot_remove(frame: tuple) -> None:
    """With only the tilt on, 1/d is exactly a p + b + (plane in pixel coordinates), but not
    a p + b: a global scale+shift leaves a residual, global+plane leaves none."""
    _, depth = frame
    inv = (1.0 / depth).ravel()
    y, x = np.mgrid[0:H, 0:W]
    for prior_opt, plane_residual_max, global_residual_min in (
        (PriorOptions(**_CLEAN, tilt=0.2), 1e-4, 0.02),
        (PriorOptions(**_CLEAN), 1e-4, 0.0),
    ):
        p = monocular_prior(depth, 3, prior_opt).ravel().astype(np.float64)
        for basis, bound in (
            ([p, np.ones_like(p)], None),
            ([p, x.ravel(), y.ravel(), np.ones_like(p)], plane_residual_max),
        ):
            A = np.stack(basis, axis=1)
            coef, *_ = np.linalg.lstsq(A, inv, rcond=None)
            rel = np.abs(A @ coef - inv).mean() / inv.mean()
            if bound is None:
                assert rel >= global_residual_min
            else:
                assert rel < bound


def test_texture_copy_puts_image_texture_into_the_prior(frame: tuple) -> None:
    image, depth = frame
    gray = image.mean(axis=2).astype(np.float32)
    high = (gray - cv2.GaussianBlur(gray, (0, 0), 2.0)).ravel()
    corr = []
    for amount in (0.0, 0.1):
        prior = monocular_prior(depth, 3, PriorOptions(**_CLEAN, texture_copy=amount), image=image)
        corr.append(np.corrcoef(np.log(prior.ravel()) + np.log(depth.ravel()), high)[0, 1])
    assert corr[1] > 0.5 and corr[1] > corr[0] + 0.4
    with pytest.raises(ValueError, match="texture_copy needs the image"):
        monocular_prior(depth, 3, PriorOptions(texture_copy=0.1))


def test_edge_bleeding_grows_near_surfaces_across_depth_edges(frame: tuple) -> None:
    _, depth = frame
    radius = 3
    plain = monocular_prior(depth, 3, PriorOptions(**_CLEAN))
    bled = monocular_prior(depth, 3, PriorOptions(**_CLEAN, edge_bleed=radius / W))
    ratio = bled / plain  # the two differ by a constant (the mean normalisation) off the edges
    ratio /= np.median(ratio)
    changed = np.abs(ratio - 1.0) > 1e-5
    assert changed.mean() > 0.005 and (ratio[changed] > 1.1).all()  # grown by > 10 %: nearer
    inv = 1.0 / depth
    edges = cv2.dilate(
        (cv2.morphologyEx(inv, cv2.MORPH_GRADIENT, np.ones((3, 3))) > 0.05 * inv.mean()).astype(
            np.uint8
        ),
        np.ones((2 * radius + 3, 2 * radius + 3), np.uint8),
    )
    assert edges[changed].all()  # only within the bleed radius of a depth edge


def test_depth_range_compression_and_detail_field(frame: tuple) -> None:
    _, depth = frame
    prior = monocular_prior(depth, 3, PriorOptions(**{**_CLEAN, "gamma_range": (0.6, 0.6)}))
    slope = np.polyfit(np.log(1.0 / depth.ravel()), np.log(prior.ravel()), 1)[0]
    assert slope == pytest.approx(0.6, abs=1e-3)
    plain = monocular_prior(depth, 3, PriorOptions(**_CLEAN))
    fine = monocular_prior(depth, 3, PriorOptions(**_CLEAN, detail_field_std=0.3, detail_grid=16))
    log_ratio = np.log(fine / plain)
    assert np.std(log_ratio) == pytest.approx(0.3, rel=0.1)
    # A fine lattice: the field changes sign many times along a row (a 4-cell field: ~2).
    row = log_ratio[H // 2] - log_ratio[H // 2].mean()
    assert np.sum(np.diff(np.sign(row)) != 0) >= 6


def test_smooth_scale_field_and_noise_have_their_amplitudes(frame: tuple) -> None:
    _, depth = frame
    plain = monocular_prior(depth, 3, PriorOptions(**_CLEAN)).astype(np.float64)
    for grid in (2, 8):
        field = monocular_prior(
            depth, 3, PriorOptions(**{**_CLEAN, "scale_field_std": 0.3, "grid": grid})
        )
        assert np.std(np.log(field / plain)) == pytest.approx(0.3, rel=0.1)
    noisy = monocular_prior(depth, 3, PriorOptions(**{**_CLEAN, "noise_std": 0.02}))
    assert np.std(noisy - plain) == pytest.approx(0.02, rel=0.05)  # plain has mean 1


def test_default_prior_draws_are_unchanged_by_the_new_families(frame: tuple) -> None:
    """The new families draw from a second stream: switching one on keeps the default draws."""
    _, depth = frame
    base = monocular_prior(depth, 11, PriorOptions())
    tilted = monocular_prior(depth, 11, PriorOptions(tilt=1e-9))
    assert np.allclose(base, tilted, rtol=1e-6)


# -- presets, workers, the demo world ------------------------------------------------------------


@pytest.mark.parametrize("name", ["synthetic_large", "synthetic_ood_prior", "synthetic_ood_noise"])
def test_presets_compose_and_instantiate(cfg_factory, name: str) -> None:  # noqa: ANN001
    cfg = cfg_factory("train", [f"data={name}"])
    dm = instantiate(cfg.data)
    gen = dm.generation
    demo = instantiate(cfg_factory("train", ["data=synthetic"]).data)
    assert dm.key != demo.key and dm.density in gen["densities"]
    assert gen["n_test_sequences"] * gen["n_frames"] >= 80
    opt = world_options(**{k: v for k, v in gen.items() if k in ("randomize",)})
    r = opt.randomize
    assert isinstance(r, DomainRandomization)
    train = DomainRandomization()
    if name == "synthetic_large":
        assert gen["n_train_sequences"] * gen["n_frames"] >= 1000 and r == train
    elif name == "synthetic_ood_prior":  # families / amplitudes training never draws
        assert set(r.prior_families) - set(train.prior_families) == {"detail_field"}
        assert r.tilt[0] > train.tilt[1] and r.prior_family_prob == 1.0
    else:
        assert r.hfov_deg[0] > train.hfov_deg[1] and r.density is None
        assert r.outlier_fraction == (0.08, 0.08) and dm.density == 500
        assert "room" not in r.scene_families


def test_cache_key_ignores_workers_and_progress(cfg_factory) -> None:  # noqa: ANN001
    keys = {
        instantiate(cfg_factory("train", ["data=synthetic_large", *extra]).data).key
        for extra in ([], ["data.generation.workers=1"], ["data.generation.progress=false"])
    }
    assert len(keys) == 1
    other = cfg_factory("train", ["data=synthetic_large", "data.generation.revision=2"])
    assert instantiate(other.data).key not in keys


def _tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_tree_is_identical_for_any_worker_count(tmp_path: Path) -> None:
    kw = {
        "seed": 9,
        "n_train_sequences": 2,
        "n_test_sequences": 1,
        "n_frames": 4,
        "height": 48,
        "width": 64,
        "densities": (50,),
        "randomize": {},
    }
    write_void(tmp_path / "one" / "void_release", workers=1, **kw)
    write_void(tmp_path / "two" / "void_release", workers=2, **kw)
    one, two = _tree_digest(tmp_path / "one"), _tree_digest(tmp_path / "two")
    assert len(one) > 50 and one == two


def test_compiled_renderer_equals_the_numpy_reference() -> None:
    K = void_intrinsics(H, W)
    for seed, opt in ((1, SceneOptions()), (2, SceneOptions(clutter=True, plain_fraction=0.3))):
        scene = random_scene(seed, opt)
        _, T = random_trajectory(scene, 3, seed)
        for i in range(3):
            rgb_a, depth_a = render(scene, K, T[i], H, W, engine="numpy")
            rgb_b, depth_b = render(scene, K, T[i], H, W, engine="numba")
            assert np.array_equal(rgb_a, rgb_b) and np.array_equal(depth_a, depth_b)


# The first demo sequence (synth_train_000 of data=synthetic), recorded with the generator as it
# was before domain randomisation and the compiled renderer (the whole demo tree was compared
# file by file then). Values are rounded (depth as written to PNG, prior to 1e-4, poses to 1e-6)
# so that a different BLAS/libm rounding the last bit differently still matches.
DEMO_FIRST_SEQUENCE_SHA256 = "3a8793973138a35aad5600c281ba8d541ad76ccbc8516e10281aabd219f27c3c"


def _demo_digest() -> str:
    data = generate_sequence(
        derive_seed(0, "void", "train", 0), 24, void_intrinsics(240, 320), 240, 320, t0=1552097915.0
    )
    h = hashlib.sha256()
    h.update(data.images.tobytes())
    h.update(encode_depth_png(data.depths, "png256", overflow="clip").tobytes())
    h.update(np.round(data.priors.astype(np.float64) * 1e4).astype(np.int64).tobytes())
    h.update(np.round(data.T_world_cam_vio * 1e6).astype(np.int64).tobytes())
    return h.hexdigest()


def test_demo_world_is_unchanged(cfg_factory) -> None:  # noqa: ANN001
    """`data=synthetic` keeps its cache key and its first sequence, bit for bit."""
    dm = instantiate(cfg_factory("train", ["data=synthetic"]).data)
    assert dm.key == "d1a1fe985e78b300"
    assert _demo_digest() == DEMO_FIRST_SEQUENCE_SHA256


def test_a_failing_worker_raises_with_its_error() -> None:
    from vimd.synthetic.parallel import run_parallel

    assert run_parallel("vimd.synthetic.randomize:horizontal_fov_deg", [], 2) == []
    with pytest.raises(RuntimeError, match="no_such_module"):
        run_parallel("vimd.synthetic.parallel:_resolve", ["no_such_module:f"], 1)
