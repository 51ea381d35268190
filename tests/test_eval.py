"""eval.py's job: metrics.json with the documented keys, reduction / iteration / pose-noise
levels, weights_only checkpoint loading, uncertainty metrics and plots."""

from __future__ import annotations

from pathlib import Path

import cv2
import pytest
import torch
from hydra.utils import instantiate
from test_train_utils import METRIC_KEYS, compose, read_metrics, tiny, trained_run

from vimd.evaluate import evaluate, load_checkpoint_weights, parse_pose_noise, reduction_key


def _eval_prefix(tmp: Path) -> str:
    """`eval.` when conf/eval.yaml defines the node, else `+eval.` (adds it)."""
    return "eval." if "eval" in compose("eval", [], tmp) else "+eval."


def test_ga_eval_over_reductions_writes_documented_metrics(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    tmp = tmp_path_factory.mktemp("eval_ga")
    ev = _eval_prefix(tmp)
    cfg = compose("eval", [*tiny(tmp_path_factory), "model=ga", f"{ev}reduction=[0,80]"], tmp)
    results = evaluate(cfg)
    metrics = read_metrics(Path(cfg.paths.output_dir))
    assert metrics == results
    assert set(metrics) == {"ga"}  # GA as the model is the GA row itself
    assert list(metrics["ga"]) == ["0", "80"]
    for red in ("0", "80"):
        assert set(metrics["ga"][red]) >= METRIC_KEYS
        assert metrics["ga"][red]["n_images"] > 0
    # Removing 80 % of the sparse points changes the GA fit.
    assert metrics["ga"]["0"]["mae"] != pytest.approx(metrics["ga"]["80"]["mae"], rel=1e-6)
    md = (Path(cfg.paths.output_dir) / "metrics.md").read_text()
    assert "| ga | 80 |" in md


def test_eval_of_a_checkpoint_reproduces_the_training_test(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    run = trained_run(tmp_path_factory)
    ckpt = sorted((run / "checkpoints").glob("epoch_*.ckpt"))[0]
    tmp = tmp_path_factory.mktemp("eval_vimd")
    ev = _eval_prefix(tmp)
    cfg = compose(
        "eval",
        [
            *tiny(tmp_path_factory),
            f"ckpt_path={ckpt}",
            f"{ev}iters=[0,2]",
            f"{ev}pose_noise=[[0,0],[0.1,5]]",
        ],
        tmp,
    )
    evaluate(cfg)
    out = Path(cfg.paths.output_dir)
    got = read_metrics(out)
    assert set(got) == {
        "ga",
        "vimd[iters=0]",
        "vimd[iters=2]",
        "vimd[iters=0,pose_noise=0.1m/5deg]",
        "vimd[iters=2,pose_noise=0.1m/5deg]",
    }
    # The training run tested the best checkpoint (the only one) with 3 iterations; GA does not
    # depend on the checkpoint at all.
    trained = read_metrics(run)
    for k in METRIC_KEYS - {"n_images"}:
        assert got["ga"]["0"][k] == pytest.approx(trained["ga"]["0"][k], rel=1e-5)
    # Pose noise moves the warped references, so with iterations it changes the prediction
    # (iters=0 never warps: identical).
    it0, it0n = got["vimd[iters=0]"]["0"], got["vimd[iters=0,pose_noise=0.1m/5deg]"]["0"]
    assert it0["mae"] == pytest.approx(it0n["mae"], rel=1e-6)
    # Uncertainty quality of the Laplace head at the first setting.
    first = got["vimd[iters=0]"]["0"]
    for k in ("ause_mae", "ause_rmse", "aurg_mae", "aurg_rmse", "ece"):
        assert k in first and isinstance(first[k], float)
    assert first["ause_mae"] >= 0.0 and 0.0 <= first["ece"] <= 1.0
    for name in ("sparsification.png", "calibration.png"):
        img = cv2.imread(str(out / name))
        assert img is not None and img.shape[0] > 100


def test_eval_default_settings_match_training_metrics(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    run = trained_run(tmp_path_factory)
    ckpt = sorted((run / "checkpoints").glob("epoch_*.ckpt"))[0]
    tmp = tmp_path_factory.mktemp("eval_default")
    cfg = compose("eval", [*tiny(tmp_path_factory), f"ckpt_path={ckpt}"], tmp)
    got = evaluate(cfg)
    trained = read_metrics(run)
    assert set(got) == {"ga", "vimd"}
    for k in METRIC_KEYS:
        assert got["vimd"]["0"][k] == pytest.approx(trained["vimd"]["0"][k], rel=1e-5), k


def test_checkpoint_loading_is_weights_only_and_checked(
    tmp_path_factory: pytest.TempPathFactory, tmp_path: Path
) -> None:
    run = trained_run(tmp_path_factory)
    cfg = compose("eval", tiny(tmp_path_factory), tmp_path)
    model = instantiate(cfg.model)
    ckpt = load_checkpoint_weights(model, run / "checkpoints" / "last.ckpt")
    assert ckpt["global_step"] == 2
    # A checkpoint holding a pickled object is refused by weights_only=True, naming the file.
    bad = tmp_path / "pickled.ckpt"
    torch.save({"state_dict": {}, "obj": Path("x")}, bad)
    with pytest.raises(RuntimeError, match="pickled.ckpt"):
        load_checkpoint_weights(model, bad)
    sml_overrides = [*tiny(tmp_path_factory), "model=sml", "model.net.working_hw=[64,64]"]
    sml = instantiate(compose("eval", sml_overrides, tmp_path).model)
    with pytest.raises(RuntimeError, match="does not fit"):
        load_checkpoint_weights(sml, run / "checkpoints" / "last.ckpt")
    with pytest.raises(ValueError, match="needs ckpt_path"):
        evaluate(compose("eval", tiny(tmp_path_factory), tmp_path))


def test_option_parsing() -> None:
    assert parse_pose_noise(None) == [(0.0, 0.0)]
    assert parse_pose_noise([0.05, 2.5]) == [(0.05, 2.5)]
    assert parse_pose_noise([[0, 0], [0.1, 5]]) == [(0.0, 0.0), (0.1, 5.0)]
    with pytest.raises(ValueError, match="pose_noise"):
        parse_pose_noise([[0.1, -1]])
    assert reduction_key(10.0) == "10" and reduction_key(12.5) == "12.5"
