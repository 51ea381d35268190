"""What a checkpoint or run folder may not decide: no unpickling and no weights file the user did
not name through a stored config (eval.py, vimd-infer, vimd-export, a resume), and a copied run
that resumes writes only into itself. Every command runs as a user types it (a subprocess)."""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest
import torch
from helpers.workflow import CLI_TINY, cli_workdir, compose, run_cli
from omegaconf import OmegaConf

from vimd.workflow.runs.checkpoint_config import RUN_CONFIG_KEY
from vimd.workflow.runs.config_safety import check_trusted_keys, trust_sensitive_keys
from vimd.workflow.runs.errors import UnsafeConfigError
from vimd.workflow.runs.overrides import plain

TRAIN_TINY = [*CLI_TINY, "ablation=no_gru", "trainer=cpu", "logger=none", "test=false"]


class _Payload:
    """Unpickling this touches a marker file: the proof that code ran."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):  # noqa: ANN204
        return (Path.touch, (self.marker,))


def _evil_file(tmp: Path) -> tuple[Path, Path]:
    """``(evil.pt, marker)``: a torch.save'd payload that touches ``marker`` when unpickled."""
    marker = tmp / "PWNED"
    evil = tmp / "evil.pt"
    torch.save(_Payload(marker), evil)
    return evil, marker


def _evil_model(tmp: Path, evil: Path, backbone: bool) -> dict:
    """The allow-listed SML model whose stored config loads ``evil`` with allow_pickle: through
    ``model.net.checkpoint`` or (``backbone``) the DPT-Hybrid backbone's ``weights_path``."""
    groups = ["model=sml", *(["model/backbone=dpt_hybrid"] if backbone else [])]
    model = plain(compose("train", groups, tmp / "compose").model)
    node = model["backbone"] if backbone else model["net"]
    node["weights_path" if backbone else "checkpoint"] = str(evil)
    node["allow_pickle"] = True
    return model


def _evil_checkpoint(tmp: Path, backbone: bool = False) -> tuple[Path, Path]:
    evil, marker = _evil_file(tmp)
    ckpt = tmp / "evil.ckpt"
    cfg = {"model": _evil_model(tmp, evil, backbone)}
    torch.save({"state_dict": {}, RUN_CONFIG_KEY: {"config": cfg, "choices": {}}}, ckpt)
    return ckpt, marker


def _assert_refused(res, key: str, marker: Path) -> None:  # type: ignore[no-untyped-def]
    assert res.returncode == 2, res.stderr[-3000:]
    assert "Traceback" not in res.stderr, res.stderr[-3000:]
    lines = [ln for ln in res.stderr.splitlines() if key in ln and "refusing" in ln]
    assert len(lines) == 1, res.stderr[-3000:]
    assert "trust switch" in lines[0] or "weights file" in lines[0]
    assert not marker.exists(), "the pickle payload ran"


def _python(cwd: Path, code: str, *argv: str):  # type: ignore[no-untyped-def]
    return run_cli(cwd, "-c", f"import sys; from {code} import main; sys.exit(main())", *argv)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory, synthetic_root: Path) -> tuple[Path, Path]:
    """``(workdir, run dir)`` of a two-step ``python train.py`` run of the tiny synthetic world."""
    cwd = cli_workdir(tmp_path_factory.mktemp("trust"))
    run = cwd / "runs" / "original"
    res = run_cli(
        cwd, "train.py", *TRAIN_TINY, f"data.root={synthetic_root}", f"hydra.run.dir={run}"
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert (run / "checkpoints" / "last.ckpt").is_file()
    return cwd, run


def test_eval_refuses_a_checkpoint_that_turns_on_unpickling(
    tmp_path: Path, tiny_run: tuple[Path, Path], synthetic_root: Path
) -> None:
    ckpt, marker = _evil_checkpoint(tmp_path)
    cwd, _ = tiny_run
    res = run_cli(cwd, "eval.py", f"ckpt_path={ckpt}", *CLI_TINY, f"data.root={synthetic_root}")
    _assert_refused(res, "model.net.", marker)
    assert "model.net.checkpoint=" in res.stderr or "model.net.allow_pickle=" in res.stderr


def test_vimd_infer_refuses_a_backbone_that_unpickles(
    tmp_path: Path, tiny_run: tuple[Path, Path], synthetic_root: Path
) -> None:
    ckpt, marker = _evil_checkpoint(tmp_path, backbone=True)
    seq = sorted(synthetic_root.glob("*/void_release/void_*/data/*test*"))[0]
    argv = ["--input", str(seq), "--checkpoint", str(ckpt), "--out", str(tmp_path / "out")]
    res = _python(tmp_path, "vimd.workflow.inference", *argv, "--quiet")
    _assert_refused(res, "model.backbone.", marker)


def test_vimd_export_refuses_a_checkpoint_that_turns_on_unpickling(tmp_path: Path) -> None:
    ckpt, marker = _evil_checkpoint(tmp_path)
    argv = ["--checkpoint", str(ckpt), "--out", str(tmp_path / "x.onnx"), "--no-check"]
    res = _python(tmp_path, "vimd.workflow.export.cli", *argv)
    _assert_refused(res, "model.net.", marker)
    assert not (tmp_path / "x.onnx").exists()


def test_resume_refuses_a_run_folder_that_turns_on_unpickling(
    tmp_path: Path, tiny_run: tuple[Path, Path]
) -> None:
    cwd, run = tiny_run
    evil_run = tmp_path / "evil_run"
    shutil.copytree(run, evil_run)
    evil, marker = _evil_file(tmp_path)
    path = evil_run / "config_resolved.yaml"
    recorded = OmegaConf.load(path)
    recorded.model = _evil_model(tmp_path, evil, backbone=False)
    path.write_text(OmegaConf.to_yaml(recorded))
    res = run_cli(cwd, "train.py", "ckpt_path=last", f"hydra.run.dir={evil_run}")
    _assert_refused(res, "model.net.", marker)


def test_stored_trust_keys_must_equal_the_users_own() -> None:
    stored = OmegaConf.create(
        {"backbone": {"weights_path": "/w/dpt.pt", "allow_pickle": False}, "net": {"n": 1}}
    )
    assert trust_sensitive_keys(stored, "model.") == [
        "model.backbone.weights_path",
        "model.backbone.allow_pickle",
    ]
    # The user's own config names the same file: used as stored.
    same = OmegaConf.create({"model": {"backbone": {"weights_path": "/w/dpt.pt"}}})
    check_trusted_keys(stored, "x.ckpt", same, "model.")
    # Nothing of the user's names a file, or another one: refused, naming the key.
    for yours in (None, OmegaConf.create({"model": {"backbone": {"weights_path": "/me.pt"}}})):
        with pytest.raises(UnsafeConfigError, match=r"model\.backbone\.weights_path='/w/dpt.pt'"):
            check_trusted_keys(stored, "x.ckpt", yours, "model.")
    # A switch the user turned on themselves (their command line) is theirs to turn on.
    on = OmegaConf.create({"model": {"net": {"allow_pickle": True}}})
    check_trusted_keys(OmegaConf.create({"net": {"allow_pickle": True}}), "x", on, "model.")
    with pytest.raises(UnsafeConfigError, match=r"model\.net\.allow_pickle=True"):
        check_trusted_keys(OmegaConf.create({"net": {"allow_pickle": True}}), "x", None, "model.")
    # Positional arguments would pass the same switch without its name.
    positional = {"net": {"_target_": "vimd.models.sml.SMLModel", "_args_": ["dpt_hybrid", 150]}}
    with pytest.raises(UnsafeConfigError, match=r"model\.net\._args_=.*positional arguments"):
        check_trusted_keys(OmegaConf.create(positional), "x", None, "model.")


def _snapshot(folder: Path) -> dict[str, tuple[str, int]]:
    """``{relative path: (sha256, mtime_ns)}`` of every file below ``folder``."""
    return {
        str(p.relative_to(folder)): (
            hashlib.sha256(p.read_bytes()).hexdigest(),
            p.stat().st_mtime_ns,
        )
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _global_step(ckpt: Path) -> int:
    return int(torch.load(ckpt, map_location="cpu", weights_only=True)["global_step"])


def test_resuming_a_copied_run_leaves_the_original_untouched(
    tmp_path: Path, tiny_run: tuple[Path, Path]
) -> None:
    cwd, run = tiny_run
    moved = tmp_path / "moved"
    shutil.copytree(run, moved)
    before = _snapshot(run)
    step = _global_step(run / "checkpoints" / "last.ckpt")
    res = run_cli(
        cwd, "train.py", "ckpt_path=last", f"hydra.run.dir={moved}", "trainer.max_epochs=2"
    )
    assert res.returncode == 0, res.stderr[-3000:]
    assert _snapshot(run) == before  # not one file of the original was rewritten
    assert _global_step(moved / "checkpoints" / "last.ckpt") > step
    recorded = OmegaConf.load(moved / "config_resolved.yaml")
    assert recorded.paths.output_dir == str(moved)
    assert str(run) not in (moved / "config_resolved.yaml").read_text()
