"""Every refusal of ``python train.py`` / ``python eval.py`` is one line, never a traceback.

:data:`REFUSALS` is the table of refused command lines (issue 31's "vague" cases and the
refusals that already were one line): each is run as a user would, from a working directory
like a clone's, and must exit with its status, print ``<command>: error: <message>`` as the
only line of stderr, with the key, value or file named, and no ``Traceback``. A new refusal is
one more row. The full-disk cases test the checkpoint writer in-process (a file whose writes
fail with ``ENOSPC`` under torch's zip writer, as a real full disk does) and the message of a
training on that disk in a subprocess.
"""

from __future__ import annotations

import errno
from pathlib import Path
from typing import Any

import pytest
import torch
from helpers.workflow import cli_workdir, compose, run_cli

import vimd.files
from vimd.data.io import DatasetError
from vimd.files import WriteError
from vimd.ops.metrics import DepthMetrics
from vimd.workflow.evaluate import check_test_images
from vimd.workflow.runs.checkpoint_files import AtomicCheckpointIO, read_checkpoint

# (id, script, arguments, exit status, a substring of the one-line message). ``{ckpt}``: the
# session's trained refiner (two references, update iterations); ``{no_gru}``: a refiner
# trained without update iterations; ``{tiny}``: the tiny synthetic world's overrides.
REFUSALS: list[tuple[str, str, list[str], int, str]] = [
    ("reduction-100", "eval.py", ["{tiny}", "model=ga", "eval.reduction=100"], 2,
     "eval.reduction=100: 100 % is outside [0, 100)"),
    ("reduction-negative", "eval.py", ["{tiny}", "model=ga", "eval.reduction=-10"], 2,
     "eval.reduction=-10: -10 % is outside [0, 100)"),
    ("reduction-text", "eval.py", ["{tiny}", "model=ga", "eval.reduction=[0,abc]"], 2,
     "eval.reduction=[0,abc]: 'abc' is not a number"),
    ("iters-negative", "eval.py", ["{tiny}", "model=ga", "eval.iters=-1"], 2,
     "eval.iters=-1: -1 is not a whole number >= 0"),
    ("iters-on-no_gru", "eval.py", ["{tiny}", "ckpt_path={no_gru}", "eval.iters=[0,3]"], 2,
     "eval.iters=[0,3]: this vimd model was built without update iterations"),
    ("pose-noise-one-number", "eval.py", ["{tiny}", "model=ga", "eval.pose_noise=[[0.1]]"], 2,
     "eval.pose_noise=[[0.1]]: entry [0.1] is not [translation_m, rotation_deg]"),
    ("runtime-unknown", "eval.py", ["{tiny}", "model=ga", "eval.runtime=tensorrt"], 2,
     "eval.runtime=tensorrt: expected one of torch"),
    ("calibration-frames", "eval.py", ["{tiny}", "model=ga", "eval.calibration.frames=0"], 2,
     "eval.calibration.frames=0: expected an integer >= 1"),
    ("refiner-without-checkpoint", "eval.py", ["{tiny}", "model=vimd"], 2,
     "ckpt_path=null: model=vimd needs ckpt_path=<file.ckpt | run dir>"),
    ("checkpoint-missing", "eval.py", ["{tiny}", "ckpt_path=missing.ckpt"], 2,
     "ckpt_path=missing.ckpt does not exist"),
    ("checkpoint-of-another-shape", "eval.py",
     ["{tiny}", "ckpt_path={ckpt}", "model.net.widths.hidden=8"], 2,
     "does not fit the configured model"),
    ("one-reference-data", "eval.py", ["{tiny}", "ckpt_path={ckpt}", "data.references=[-1]"], 2,
     "data.references=[-1]: 1 reference frame(s) per target, but this model was built for "
     "model.net.num_refs=2"),
    ("ground-truth-range-inverted", "eval.py",
     ["{tiny}", "model=ga", "data.gt_min_depth=5", "data.gt_max_depth=0.2"], 2,
     "data.gt_min_depth=5: the range must satisfy 0 <= data.gt_min_depth < data.gt_max_depth=0.2"),
    ("metric-range-inverted", "eval.py",
     ["{tiny}", "model=ga", "model.eval_min_depth=5", "model.eval_max_depth=0.2"], 2,
     "model.eval_min_depth=5: the range must satisfy 0 <= model.eval_min_depth < "
     "model.eval_max_depth=0.2"),
    ("train-ground-truth-range-inverted", "train.py",
     ["{tiny}", "data.gt_min_depth=5", "data.gt_max_depth=0.2"], 2, "data.gt_min_depth=5: "),
    ("eval-seed-text", "eval.py", ["{tiny}", "model=ga", "seed=abc"], 2,
     "seed=abc: expected a whole number"),
    ("eval-missing-dataset", "eval.py", ["model=ga", "data=void"], 2, "VOID root does not exist"),
    ("lr-negative", "train.py", ["{tiny}", "optim.lr=-1"], 2,
     "optim.lr=-1: the learning rate must be >= 0"),
    ("lr-text", "train.py", ["{tiny}", "optim.lr=abc"], 2, "optim.lr=abc: not a number"),
    ("model-lr-negative", "train.py", ["{tiny}", "model.optimizer.lr=-0.5"], 2,
     "model.optimizer.lr=-0.5: the learning rate must be >= 0"),
    ("seed-text", "train.py", ["{tiny}", "seed=abc"], 2, "seed=abc: expected a whole number"),
    ("seed-negative", "train.py", ["{tiny}", "seed=-3"], 2, "seed=-3: expected a whole number"),
    ("cosine-without-max-steps", "train.py", ["{tiny}", "model/scheduler=cosine"], 2,
     "trainer.max_steps=-1: the cosine schedule decays over the run's optimiser steps"),
    ("cosine-warmup-too-long", "train.py",
     ["{tiny}", "model/scheduler=cosine", "trainer.max_steps=4",
      "model.scheduler.warmup_steps=4"], 2,
     "model.scheduler.warmup_steps=4: must be in [0, trainer.max_steps=4)"),
    ("train-missing-dataset", "train.py", ["data=void"], 2, "VOID root does not exist"),
    ("resume-without-checkpoint", "train.py", ["{tiny}", "ckpt_path=last"], 2,
     "ckpt_path=last but"),
]  # fmt: skip


LIGHTNING_DEVICE_LINES = ("GPU available: ", "TPU available: ", "HPU available: ")


@pytest.fixture(scope="module")
def no_gru_checkpoint(
    tmp_path_factory: pytest.TempPathFactory, tiny_overrides: tuple[str, ...]
) -> Path:
    """A refiner trained one step without update iterations (``ablation=no_gru``)."""
    from vimd.workflow.train import train

    overrides = [
        *tiny_overrides,
        "ablation=no_gru",
        "trainer.limit_train_batches=1",
        "callbacks.image_logger.every_n_steps=0",
        "callbacks.image_logger.val_batches=0",
        "test=false",
    ]
    cfg = compose("train", overrides, tmp_path_factory.mktemp("no_gru"))
    train(cfg)
    return Path(cfg.paths.output_dir) / "checkpoints" / "last.ckpt"


def _arguments(args: list[str], request: pytest.FixtureRequest) -> list[str]:
    out: list[str] = []
    for a in args:
        if a == "{tiny}":
            out += request.getfixturevalue("tiny_overrides")
        elif "{ckpt}" in a:
            out.append(a.replace("{ckpt}", str(request.getfixturevalue("trained_run"))))
        elif "{no_gru}" in a:
            out.append(a.replace("{no_gru}", str(request.getfixturevalue("no_gru_checkpoint"))))
        else:
            out.append(a)
    return out


def _assert_one_line_refusal(res: Any, script: str, status: int, message: str) -> str:
    assert "Traceback" not in res.stderr, res.stderr[-3000:]
    assert res.returncode == status, res.stderr[-3000:]
    # Lightning's device lines ("GPU available: ...") precede a refusal that comes from the
    # data, which is opened once the trainer exists.
    lines = [
        line
        for line in res.stderr.splitlines()
        if line.strip() and not line.startswith(LIGHTNING_DEVICE_LINES)
    ]
    assert len(lines) == 1, res.stderr[-3000:]
    assert lines[0].startswith(f"{script}: error: "), lines[0]
    assert message in lines[0], lines[0]
    return lines[0]


@pytest.mark.parametrize(
    ("script", "args", "status", "message"),
    [pytest.param(*row[1:], id=row[0]) for row in REFUSALS],
)
def test_a_refusal_is_one_line_without_traceback(
    tmp_path: Path,
    request: pytest.FixtureRequest,
    script: str,
    args: list[str],
    status: int,
    message: str,
) -> None:
    cwd = cli_workdir(tmp_path)
    res = run_cli(cwd, script, *_arguments(args, request), timeout=300)
    _assert_one_line_refusal(res, script, status, message)
    # A refused job leaves no run folder behind.
    runs = cwd / "logs" / script.removesuffix(".py") / "runs"
    assert not runs.exists() or not list(runs.iterdir())


class _FullDisk:
    """A binary file that takes ``room`` bytes, then fails every write with ``ENOSPC``."""

    def __init__(self, path: str, room: int) -> None:
        self.file = open(path, "wb")  # noqa: SIM115 - closed by the writer under test
        self.name = path
        self.room = room

    def write(self, data: bytes) -> int:
        if len(data) > self.room:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.room -= len(data)
        return self.file.write(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.file, name)


def _fill_disk(monkeypatch: pytest.MonkeyPatch, room: int = 2048) -> None:
    """Every file vimd's atomic writer opens is on a disk with ``room`` bytes left."""
    monkeypatch.setattr(vimd.files, "open", lambda p, mode: _FullDisk(p, room), raising=False)


def test_full_disk_under_torch_zip_writer_names_folder_and_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """torch's zip writer turns the disk's ``ENOSPC`` into ``[enforce fail at
    inline_container.cc]``; the checkpoint writer reports the full disk instead, removes its
    temporary file and keeps the previous checkpoint."""
    last = tmp_path / "checkpoints" / "last.ckpt"
    io = AtomicCheckpointIO()
    io.save_checkpoint({"state_dict": {"w": torch.ones(8)}, "epoch": 0}, last)
    _fill_disk(monkeypatch)
    with pytest.raises(WriteError) as err:
        io.save_checkpoint({"state_dict": {"w": torch.zeros(4096)}, "epoch": 1}, last)
    monkeypatch.undo()
    msg = err.value.strerror
    assert f"no space left on {last.parent} while writing last.ckpt" in msg
    assert "inline_container" not in msg and "previous file" in msg
    ckpt = read_checkpoint(last)
    assert ckpt["epoch"] == 0 and torch.equal(ckpt["state_dict"]["w"], torch.ones(8))
    assert sorted(p.name for p in last.parent.iterdir()) == ["last.ckpt"]


_TRAIN_ON_A_FULL_DISK = """
import errno, runpy, sys
import vimd.files

class Full:
    def __init__(self, path):
        self.file, self.name = open(path, "wb"), path
    def write(self, data):
        if self.name.endswith(".ckpt.tmp") and len(data) > 1024:
            raise OSError(errno.ENOSPC, "No space left on device")
        return self.file.write(data)
    def __getattr__(self, name):
        return getattr(self.file, name)

vimd.files.open = lambda path, mode: Full(path)
sys.argv = ["train.py", *sys.argv[1:]]
runpy.run_path("train.py", run_name="__main__")
"""


def test_training_on_a_full_disk_says_so_in_one_line(
    tmp_path: Path, tiny_overrides: tuple[str, ...]
) -> None:
    cwd = cli_workdir(tmp_path)
    args = [
        *tiny_overrides,
        "trainer.limit_train_batches=1",
        "callbacks.image_logger.every_n_steps=0",
        "callbacks.image_logger.val_batches=0",
        "hydra.run.dir=logs/full",
    ]
    res = run_cli(cwd, "-c", _TRAIN_ON_A_FULL_DISK, *args, timeout=300)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr[-3000:]
    # Lightning's notes of the started training precede it; ours is the last line and one.
    line = res.stderr.strip().splitlines()[-1]
    assert line.startswith("train.py: error: cannot write "), res.stderr[-3000:]
    checkpoints = cwd / "logs" / "full" / "checkpoints"
    assert f"no space left on {checkpoints} while writing epoch_000" in line
    assert "inline_container" not in res.stderr + res.stdout
    assert res.stderr.count("train.py: error:") == 1


def test_all_zero_ground_truth_is_refused_naming_the_cause() -> None:
    """A test pass whose ground truth is zero everywhere leaves every metric NaN: refused
    with what to check, instead of a FloatingPointError over a table of NaN."""
    metric = DepthMetrics()
    metric.update(torch.full((2, 1, 4, 4), 2.0), torch.zeros(2, 1, 4, 4))
    values = {k: float(v) for k, v in metric.compute().items()}
    assert values["n_images"] == 0 and values["n_empty"] == 2
    with pytest.raises(DatasetError, match=r"none of the 2 test images has a valid ground-truth"):
        check_test_images({"ga": values, "vimd": values}, "eval.py")
    check_test_images({"ga": dict(values, n_images=1.0)}, "eval.py")  # one image is enough


_ON_A_READ_ONLY_DISK = """
import errno, os, pathlib, runpy, sys
read_only = sys.argv[1]
real_mkdir = pathlib.Path.mkdir

def mkdir(self, *args, **kwargs):
    if str(self).startswith(read_only):
        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
    return real_mkdir(self, *args, **kwargs)

pathlib.Path.mkdir = mkdir
sys.argv = sys.argv[2:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


@pytest.mark.parametrize("script", ["train.py", "eval.py"])
def test_a_read_only_log_folder_is_one_line(tmp_path: Path, script: str) -> None:
    """``paths.log_dir`` on a read-only disk: the run folder Hydra would create is refused in
    one line naming it (it was Hydra's ``OSError`` traceback, outside the job)."""
    cwd = cli_workdir(tmp_path)
    read_only = tmp_path / "read_only"
    args = [f"paths.log_dir={read_only}", "model=ga", "logger=none"]
    res = run_cli(cwd, "-c", _ON_A_READ_ONLY_DISK, str(read_only), script, *args, timeout=120)
    line = _assert_one_line_refusal(res, script, 2, f"hydra.run.dir={read_only}/")
    assert "cannot create the run folder (Read-only file system)" in line
    assert "paths.log_dir=<dir>" in line and not read_only.exists()
