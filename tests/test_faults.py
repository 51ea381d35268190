"""Fault injection: crashes, full disks, corrupted and hostile files, bad options.

Each case of issue 11 is reproduced here: the behaviour must be either a correct result or an
error naming the culprit (file or key), what is wrong and what to do -- never a silent wrong
result, a lost file or code run from a run folder. Full disks are simulated by replacing the
one function through which vimd's writers reach a file (``vimd.files._write_all``) or
``torch.save``; the different-filesystem case writes to the tmpfs ``/dev/shm`` when there is one.
"""

from __future__ import annotations

import errno
import json
import os
import pickle
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from test_train_utils import compose, shared_data_root, tiny, trained_run

import vimd.files
from vimd.files import WriteError, atomic_write_bytes
from vimd.runs import (
    CHECKSUM_KEY,
    RUN_CONFIG_KEY,
    AtomicCheckpointIO,
    CheckpointError,
    UnsafeConfigError,
    load_weights,
    read_checkpoint,
    state_dict_checksum,
)
from vimd.train import resolve_ckpt_path

REPO = Path(__file__).resolve().parents[1]
TORCH_HINT = "weights_only=False"


def _enospc(*_args: object, **_kwargs: object) -> None:
    raise OSError(errno.ENOSPC, "No space left on device")


def _tiny_ckpt(path: Path, value: float = 1.0, **extra: object) -> Path:
    """A small Lightning-like checkpoint written by the atomic writer (so with a checksum)."""
    sd = {"w": torch.full((4, 4), value), "b": torch.zeros(4)}
    AtomicCheckpointIO().save_checkpoint({"state_dict": sd, "epoch": 0, **extra}, path)
    return path


# ---------------------------------------------------------------------------------------------
# Data loss: checkpoints
# ---------------------------------------------------------------------------------------------


def test_failed_checkpoint_write_keeps_the_previous_one(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    last = _tiny_ckpt(tmp_path / "last.ckpt", 1.0)

    def half_then_full(obj: object, f: object, *a: object, **k: object) -> None:
        f.write(b"PK\x03\x04" + b"\0" * 100)  # type: ignore[attr-defined]
        _enospc()

    monkeypatch.setattr(torch, "save", half_then_full)
    with pytest.raises(WriteError, match="last.ckpt.*no space left"):
        _tiny_ckpt(last, 2.0)
    monkeypatch.undo()
    assert float(read_checkpoint(last)["state_dict"]["w"][0, 0]) == 1.0
    assert not list(tmp_path.glob("*.tmp")), "the partial temporary file is removed"


_KILL_DURING_SAVE = """
import os, signal, sys, torch
from pathlib import Path
from vimd.runs import AtomicCheckpointIO
last = Path(sys.argv[1])
io = AtomicCheckpointIO()
io.save_checkpoint({"state_dict": {"w": torch.ones(64, 64)}, "epoch": 0}, last)
real_save = torch.save
def killed(obj, f, *a, **k):
    f.write(b"PK\\x03\\x04" + b"x" * 1000)   # part of the new checkpoint reached the disk
    f.flush()
    os.kill(os.getpid(), signal.SIGKILL)
torch.save = killed
io.save_checkpoint({"state_dict": {"w": torch.zeros(64, 64)}, "epoch": 1}, last)
"""


def test_sigkill_during_checkpoint_write_on_another_filesystem(tmp_path: Path) -> None:
    """The run dir on a tmpfs (``/dev/shm``), ``$TMPDIR`` on the test disk: Lightning's writer
    would stage the file in ``$TMPDIR`` and copy it over ``last.ckpt``; ours writes
    ``last.ckpt.tmp`` next to it, so a SIGKILL mid-write leaves the old ``last.ckpt``."""
    shm = Path("/dev/shm")
    base = tmp_path
    other_fs = shm.is_dir() and os.access(shm, os.W_OK)
    if other_fs and os.stat(shm).st_dev != os.stat(tmp_path).st_dev:
        base = Path(subprocess.check_output(["mktemp", "-d", "-p", str(shm)], text=True).strip())
    try:
        last = base / "checkpoints" / "last.ckpt"
        env = dict(os.environ, TMPDIR=str(tmp_path))
        res = subprocess.run(
            [sys.executable, "-c", _KILL_DURING_SAVE, str(last)], env=env, timeout=120
        )
        assert res.returncode == -signal.SIGKILL
        assert (last.parent / "last.ckpt.tmp").is_file(), "the kill hit the temporary file"
        ckpt = read_checkpoint(last)
        assert ckpt["epoch"] == 0 and torch.equal(ckpt["state_dict"]["w"], torch.ones(64, 64))
        assert resolve_ckpt_path(str(last), base) == str(last)
    finally:
        if base != tmp_path:
            import shutil

            shutil.rmtree(base, ignore_errors=True)


def test_trained_checkpoints_carry_a_verified_checksum(
    tmp_path_factory: pytest.TempPathFactory,
) -> None:
    run = trained_run(tmp_path_factory)
    ckpts = sorted((run / "checkpoints").iterdir())
    assert ckpts and not [p for p in ckpts if p.suffix == ".tmp"]
    for p in ckpts:
        ckpt = read_checkpoint(p)
        assert ckpt[CHECKSUM_KEY] == state_dict_checksum(ckpt["state_dict"])


def test_empty_last_ckpt_is_refused_and_the_good_one_named(tmp_path: Path) -> None:
    good = _tiny_ckpt(tmp_path / "checkpoints" / "epoch_000-step_000002.ckpt")
    (tmp_path / "checkpoints" / "last.ckpt").write_bytes(b"")
    with pytest.raises(CheckpointError) as err:
        resolve_ckpt_path("last", tmp_path)
    msg = str(err.value)
    assert "last.ckpt" in msg and "empty (0 bytes)" in msg and str(good) in msg
    assert TORCH_HINT not in msg and "EOFError" not in msg


def test_truncated_and_random_checkpoints_name_the_file(tmp_path: Path) -> None:
    good = _tiny_ckpt(tmp_path / "good.ckpt")
    truncated = tmp_path / "truncated.ckpt"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    random_bytes = tmp_path / "random.ckpt"
    random_bytes.write_bytes(np.random.default_rng(0).bytes(4096))
    model = torch.nn.Linear(4, 4)
    for bad in (truncated, random_bytes):
        with pytest.raises(CheckpointError) as err:
            load_weights(model, bad)
        msg = str(err.value)
        assert bad.name in msg and "not a complete PyTorch checkpoint" in msg
        assert str(good) in msg and TORCH_HINT not in msg
    # A zip that is not a checkpoint (a pickle of a foreign object): no unpickling advice.
    foreign = tmp_path / "foreign.ckpt"
    torch.save({"state_dict": {}, "obj": Path("x")}, foreign)
    with pytest.raises(CheckpointError) as err:
        load_weights(model, foreign)
    assert "foreign.ckpt" in str(err.value) and TORCH_HINT not in str(err.value)


def test_corrupted_and_non_finite_weights_are_refused(tmp_path: Path) -> None:
    ckpt_path = _tiny_ckpt(tmp_path / "last.ckpt")
    ckpt = torch.load(ckpt_path, weights_only=True)
    # Flip the exponent bits of one layer, keep the stored checksum.
    w = ckpt["state_dict"]["w"].clone()
    w.view(torch.int32).bitwise_xor_(0x3F800000)
    ckpt["state_dict"]["w"] = w
    torch.save(ckpt, ckpt_path)
    with pytest.raises(CheckpointError, match=r"last\.ckpt is corrupted.*checksum"):
        read_checkpoint(ckpt_path)
    # Non-finite weights, even with a matching checksum.
    nan = tmp_path / "nan.ckpt"
    AtomicCheckpointIO().save_checkpoint(
        {"state_dict": {"w": torch.tensor([1.0, float("nan")])}}, nan
    )
    with pytest.raises(CheckpointError, match=r"nan\.ckpt holds non-finite.*\bw\b"):
        read_checkpoint(nan)


# ---------------------------------------------------------------------------------------------
# Security: no code from a run folder
# ---------------------------------------------------------------------------------------------


class _Payload:
    """Unpickling this touches a marker file: the proof that code ran."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):  # noqa: ANN204
        return (Path.touch, (self.marker,))


def _payload_run(tmp_path: Path) -> tuple[Path, Path, Path]:
    """A run folder whose config_resolved.yaml loads a pickle with weights_only=False."""
    marker = tmp_path / "PWNED"
    evil = tmp_path / "evil.pkl"
    evil.write_bytes(pickle.dumps(_Payload(marker)))
    run = tmp_path / "run"
    cfg = {"model": {"_target_": "torch.load", "f": str(evil), "weights_only": False}}
    (run / "checkpoints").mkdir(parents=True)
    (run / "config_resolved.yaml").write_text(OmegaConf.to_yaml(OmegaConf.create(cfg)))
    ckpt = _tiny_ckpt(run / "checkpoints" / "last.ckpt")  # no embedded config: the YAML is read
    return run, ckpt, marker


def test_payload_config_next_to_a_checkpoint_is_refused(tmp_path: Path) -> None:
    from vimd.inference import load_model

    run, ckpt, marker = _payload_run(tmp_path)
    with pytest.raises(UnsafeConfigError) as err:
        load_model(ckpt)
    assert "model._target_='torch.load'" in str(err.value)
    assert "config_resolved.yaml" in str(err.value)
    assert not marker.exists()
    # The same payload inside the checkpoint's own config, and behind a vimd.* name.
    for target in ("torch.load", "vimd.runs.torch.load"):
        cfg = {"model": {"_target_": target, "f": str(tmp_path / "evil.pkl"), "weights_only": 0}}
        inner = _tiny_ckpt(tmp_path / "inner.ckpt", **{RUN_CONFIG_KEY: {"config": cfg}})
        with pytest.raises(UnsafeConfigError, match=f"model._target_='{target}'"):
            load_model(inner)
        assert not marker.exists()


def test_payload_in_a_run_folder_is_refused_on_resume(tmp_path: Path, cfg_factory: object) -> None:
    from vimd.runs import restore_run_config

    cfg = cfg_factory("train", ["ckpt_path=last"])  # type: ignore[operator]
    run, _ckpt, marker = _payload_run(tmp_path)
    nested = OmegaConf.create(OmegaConf.to_container(cfg, resolve=False))
    nested.pop("hydra", None)
    nested.callbacks = {"evil": {"_target_": "builtins.exec", "_args_": ["print(1)"]}}
    (run / "config_resolved.yaml").write_text(OmegaConf.to_yaml(nested))
    with pytest.raises(UnsafeConfigError, match=r"callbacks\.evil\._target_='builtins\.exec'"):
        restore_run_config(cfg, run)
    assert not marker.exists()


# ---------------------------------------------------------------------------------------------
# Data loss: result files
# ---------------------------------------------------------------------------------------------


def test_full_disk_keeps_the_old_file_and_names_the_new(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = atomic_write_bytes(tmp_path / "metrics.json", b'{"old": 1}')
    monkeypatch.setattr(vimd.files, "_write_all", _enospc)
    with pytest.raises(WriteError, match=r"cannot write .*metrics\.json: no space left"):
        atomic_write_bytes(target, b'{"new": 2}')
    assert target.read_bytes() == b'{"old": 1}'
    assert [p.name for p in tmp_path.iterdir()] == ["metrics.json"]


def test_eval_prints_its_table_before_a_failed_write(
    tmp_path_factory: pytest.TempPathFactory,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from vimd.evaluate import evaluate

    cfg = compose("eval", [*tiny(tmp_path_factory), "model=ga"], tmp_path)
    real = vimd.files._write_all

    def full_for_metrics(f, data):  # type: ignore[no-untyped-def]
        if "metrics" in Path(f.name).name:
            _enospc()
        real(f, data)

    monkeypatch.setattr(vimd.files, "_write_all", full_for_metrics)
    with pytest.raises(WriteError, match=r"metrics\.json"):
        evaluate(cfg)
    out = capsys.readouterr().out
    assert "mae" in out and "ga" in out, "the table was shown before the write failed"
    assert not list(Path(cfg.paths.output_dir).glob("metrics.*"))


def test_report_skips_and_lists_unreadable_runs(tmp_path: Path) -> None:
    from vimd.report import find_runs, main

    entry = {"mae": 1.0, "rmse": 2.0, "absrel": 0.1, "imae": 3.0, "irmse": 4.0, "iabsrel": 0.1}
    for i in range(2):
        d = tmp_path / str(i)
        d.mkdir()
        (d / "metrics.json").write_text(json.dumps({"ga": {"0": entry}, "vimd": {"0": entry}}))
    (tmp_path / "2").mkdir()
    (tmp_path / "2" / "metrics.json").write_bytes(b"")  # an eval that died on a full disk
    runs, skipped = find_runs(tmp_path, return_skipped=True)
    assert len(runs) == 2 and [p.parent.name for p, _ in skipped] == ["2"]
    assert main([str(tmp_path), "--out", str(tmp_path / "report")]) == 0


def test_report_counts_only_averaged_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from vimd.report import main

    entry = {"mae": 1.0, "rmse": 2.0, "absrel": 0.1, "imae": 3.0, "irmse": 4.0, "iabsrel": 0.1}
    for i, rmse in enumerate((2.0, float("nan"))):
        d = tmp_path / str(i)
        d.mkdir()
        e = dict(entry, rmse=rmse)
        (d / "metrics.json").write_text(json.dumps({"ga": {"0": entry}, "vimd": {"0": e}}))
    assert main([str(tmp_path), "--out", str(tmp_path / "report")]) == 0
    captured = capsys.readouterr()
    table = (tmp_path / "report" / "table_ablation.md").read_text()
    row = next(line for line in table.splitlines() if "| Ours |" in line)
    assert row.rstrip().endswith("| 1 of 2 (NaN dropped) |")
    assert "NaN" in captured.err and str(tmp_path / "1") in captured.err


def test_infer_on_a_full_disk_names_the_file_and_fails(
    tmp_path_factory: pytest.TempPathFactory,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from vimd.inference import main

    trained_run(tmp_path_factory)
    root = shared_data_root(tmp_path_factory)
    seq = sorted(root.glob("*/void_release/void_*/data/*test*"))[0]
    real = vimd.files._write_all

    def full_for_npy(f, data):  # type: ignore[no-untyped-def]
        if ".npy" in Path(f.name).name:
            f.write(data[: len(data) // 3])
            _enospc()
        real(f, data)

    monkeypatch.setattr(vimd.files, "_write_all", full_for_npy)
    out = tmp_path / "pred"
    code = main(["--input", str(seq), "--model", "ga", "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code != 0
    assert "depth_npy" in err and ".npy" in err and "no space left" in err
    assert not list(out.rglob("*.npy")) and not list(out.rglob("*.tmp"))
