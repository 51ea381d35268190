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
from helpers.workflow import compose, read_metrics
from omegaconf import OmegaConf

import vimd.files
from vimd.files import WriteError, atomic_write_bytes
from vimd.workflow.runs.checkpoint_config import RUN_CONFIG_KEY
from vimd.workflow.runs.checkpoint_files import (
    CHECKSUM_KEY,
    AtomicCheckpointIO,
    load_weights,
    read_checkpoint,
    resolve_ckpt_path,
    state_dict_checksum,
)
from vimd.workflow.runs.errors import CheckpointError, UnsafeConfigError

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
from vimd.workflow.runs.checkpoint_files import AtomicCheckpointIO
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
    trained_run: Path,
) -> None:
    run = trained_run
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
    from vimd.workflow.runs.model_loader import load_model

    run, ckpt, marker = _payload_run(tmp_path)
    with pytest.raises(UnsafeConfigError) as err:
        load_model(ckpt)
    assert "model._target_='torch.load'" in str(err.value)
    assert "config_resolved.yaml" in str(err.value)
    assert not marker.exists()
    # The same payload inside the checkpoint's own config, and behind a vimd.* name.
    for target in ("torch.load", "vimd.workflow.runs.checkpoint_files.torch.load"):
        cfg = {"model": {"_target_": target, "f": str(tmp_path / "evil.pkl"), "weights_only": 0}}
        inner = _tiny_ckpt(tmp_path / "inner.ckpt", **{RUN_CONFIG_KEY: {"config": cfg}})
        with pytest.raises(UnsafeConfigError, match=f"model._target_='{target}'"):
            load_model(inner)
        assert not marker.exists()


def test_payload_in_a_run_folder_is_refused_on_resume(tmp_path: Path, cfg_factory: object) -> None:
    from vimd.workflow.runs.records import restore_run_config

    cfg = cfg_factory("train", ["ckpt_path=last"])  # type: ignore[operator]
    run, _ckpt, marker = _payload_run(tmp_path)
    nested = OmegaConf.create(OmegaConf.to_container(cfg, resolve=False))
    nested.pop("hydra", None)
    nested.callbacks = {"evil": {"_target_": "builtins.exec", "_args_": ["print(1)"]}}
    (run / "config_resolved.yaml").write_text(OmegaConf.to_yaml(nested))
    with pytest.raises(UnsafeConfigError, match=r"callbacks\.evil\._target_='builtins\.exec'"):
        restore_run_config(cfg, run)
    assert not marker.exists()


@pytest.mark.parametrize(
    "old", ["vimd.workflow.runs.AtomicCheckpointIO", "vimd.runs.AtomicCheckpointIO"]
)
def test_run_folder_naming_the_old_checkpoint_writer_resumes(
    tmp_path: Path, cfg_factory: object, old: str
) -> None:
    """A run recorded before ``vimd.workflow.runs`` split into modules names its checkpoint
    writer by the old class path: the resume upgrades it, passes the allow-list and builds
    the same writer."""
    from hydra.utils import instantiate

    from vimd.workflow.runs.records import restore_run_config

    cfg = cfg_factory("train", ["ckpt_path=last"])  # type: ignore[operator]
    recorded = OmegaConf.create(OmegaConf.to_container(cfg, resolve=False))
    recorded.pop("hydra", None)
    recorded.trainer.plugins = [{"_target_": old}]
    run = tmp_path / "run"
    run.mkdir()
    (run / "config_resolved.yaml").write_text(OmegaConf.to_yaml(recorded))
    restored = restore_run_config(cfg, run)
    target = "vimd.workflow.runs.checkpoint_files.AtomicCheckpointIO"
    assert restored.trainer.plugins[0]._target_ == target
    assert type(instantiate(restored.trainer.plugins[0])) is AtomicCheckpointIO


def test_every_moved_class_names_a_class_that_exists() -> None:
    """Each old class path of :data:`MOVED_CLASSES` (and its older ``vimd.<module>`` form)
    upgrades to a class the allow-list accepts."""
    from vimd.workflow.runs.config_safety import MOVED_CLASSES, moved_target, target_allowed

    for old, new in MOVED_CLASSES.items():
        older = "vimd." + old.removeprefix("vimd.workflow.")
        assert moved_target(old) == moved_target(older) == new
        assert target_allowed(new), new
        assert not target_allowed(old), f"{old} still resolves: the entry is not needed"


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
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    tiny_overrides: tuple[str, ...],
) -> None:
    from vimd.workflow.evaluate import evaluate

    cfg = compose("eval", [*tiny_overrides, "model=ga"], tmp_path)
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
    from vimd.workflow.report import find_runs, main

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
    from vimd.workflow.report import main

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
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    sequence_copy: Path,
) -> None:
    from vimd.workflow.inference import main

    seq = sequence_copy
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


# ---------------------------------------------------------------------------------------------
# Silent wrong results: AR Table ground truth, priors, GA fallbacks, options
# ---------------------------------------------------------------------------------------------

BAG_H, BAG_W = 48, 84
# The depth camera of the shifted-depth bag: 15 cm to the side of the colour camera (about 3 px
# of disparity at 2 m here), with the colour camera's pinhole model.
T_COLOR_DEPTH_T = (0.15, 0.0, 0.0)


def _rewrite_bag(src: Path, dst: Path, depth_topic: str, transform) -> None:  # type: ignore[no-untyped-def]
    """Copy a bag, with its depth messages passed through ``transform(depth_mm) -> depth_mm``
    under ``depth_topic``."""
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS1_NOETIC)
    with AnyReader([src]) as reader, Writer(dst) as writer:
        conns = {}
        for c in reader.connections:
            topic = depth_topic if "depth" in c.topic else c.topic
            conns[c.topic] = writer.add_connection(topic, c.msgtype, typestore=ts)
        for conn, t_ns, raw in reader.messages():
            if "depth" in conn.topic:
                msg = reader.deserialize(raw, conn.msgtype)
                d = np.frombuffer(bytes(msg.data), "<u2").reshape(msg.height, msg.width)
                out = np.ascontiguousarray(transform(d).astype("<u2"))
                msg.height, msg.width = out.shape
                msg.step = 2 * out.shape[1]
                msg.data = np.frombuffer(out.tobytes(), np.uint8)
                raw = ts.serialize_ros1(msg, conn.msgtype)
            writer.write(conns[conn.topic], t_ns, raw)


def _to_depth_camera(d_mm: np.ndarray) -> np.ndarray:
    """Colour-registered depth seen by the shifted depth camera (the inverse registration)."""
    from vimd.data.ar_table import register_depth
    from vimd.ops.geometry import invert_pose, pose_from_quat
    from vimd.synthetic.writers.bag import ar_table_intrinsics

    T_cd = pose_from_quat(np.asarray(T_COLOR_DEPTH_T), np.array([0.0, 0.0, 0.0, 1.0]))
    K = ar_table_intrinsics(*d_mm.shape)
    return np.round(register_depth(d_mm / 1000.0, K, invert_pose(T_cd), K, d_mm.shape) * 1000)


@pytest.fixture(scope="module")
def shifted_bags(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """table1: registered depth under the aligned topic (the synthetic writer's); table2: only
    the raw topic, holding a shifted depth camera's image; table3: both topics."""
    import shutil

    from vimd.synthetic.writers.bag import write_bag

    root = tmp_path_factory.mktemp("shifted_bags")
    write_bag(root / "table1.bag", seed=0, n_frames=12, height=BAG_H, width=BAG_W)
    raw = "/d455/depth/image_rect_raw"
    _rewrite_bag(root / "table1.bag", root / "table2.bag", raw, _to_depth_camera)
    shutil.copy(root / "table1_groundtruth.txt", root / "table2_groundtruth.txt")
    return root


def _ar_dm(root: Path, cache: Path, seq: str, **kw: object):  # type: ignore[no-untyped-def]
    from vimd.preparation.ar_table import ARTableDataModule

    opts: dict[str, object] = {"time_shift": 0.0, "min_translation": 0.02, "pose_source": "gt"}
    return ARTableDataModule(root=str(root), cache_root=str(cache), sequences=[seq], **(opts | kw))


def _gt_depth(dm) -> list[np.ndarray]:  # type: ignore[no-untyped-def]
    from vimd.data.io import read_depth

    frames = dm.index_split("test")
    (seq,) = frames
    return [read_depth(f.gt_path, f.gt_kind) for f in frames[seq]]


def test_ar_table_unregistered_depth_is_refused_then_registered(
    shifted_bags: Path, tmp_path: Path
) -> None:
    from vimd.data.io import DatasetError

    truth = _gt_depth(_prepared(_ar_dm(shifted_bags, tmp_path / "c1", "table1")))
    # The shifted depth camera's image only: refused, with what to configure.
    dm = _ar_dm(shifted_bags, tmp_path / "c2", "table2")
    with pytest.raises(DatasetError, match=r"table2.bag: depth topic '/d455/depth/image_rect_raw'"):
        dm.prepare_data()
    # Calibrated: registered by z-buffered reprojection, matching the aligned ground truth.
    from vimd.data.calibrations import AR_TABLE_HW, AR_TABLE_INTRINSICS

    dm = _ar_dm(
        shifted_bags,
        tmp_path / "c3",
        "table2",
        depth_intrinsics=list(AR_TABLE_INTRINSICS),
        depth_calibration_hw=list(AR_TABLE_HW),
        depth_to_color_translation=list(T_COLOR_DEPTH_T),
    )
    got = _gt_depth(_prepared(dm))
    assert len(got) == len(truth)
    for g, t in zip(got, truth, strict=True):
        both = (g > 0) & (t > 0)
        assert both.mean() > 0.8, "most of the colour frame gets depth back"
        assert ((g > 0) & (t == 0)).sum() == 0, "no depth where the truth has none"
        err = np.abs(g[both] - t[both])
        assert np.median(err) < 0.005 and np.mean(err < 0.05) > 0.95
    # Taken as registered (the old behaviour), the same image is misaligned by the shift.
    raw = _to_depth_camera(truth[0] * 1000.0) / 1000.0
    both = (raw > 0) & (truth[0] > 0)
    assert np.mean(np.abs(raw[both] - truth[0][both]) > 0.05) > 0.1


def _prepared(dm):  # type: ignore[no-untyped-def]
    dm.prepare_data()
    return dm


def test_ar_table_prefers_the_aligned_topic(shifted_bags: Path, tmp_path: Path) -> None:
    import json

    dm = _prepared(_ar_dm(shifted_bags, tmp_path / "c", "table1"))
    meta = json.loads((dm.cache_dir_for("table1") / "extract.json").read_text())
    assert meta["options"]["depth_topic"] == "auto"
    assert _gt_depth(dm)[0].shape == (BAG_H, BAG_W)


def test_truncated_bag_names_the_file(shifted_bags: Path, tmp_path: Path) -> None:
    import shutil

    from vimd.data.io import DatasetError

    root = tmp_path / "bags"
    root.mkdir()
    data = (shifted_bags / "table1.bag").read_bytes()
    (root / "table1.bag").write_bytes(data[: len(data) // 2])
    shutil.copy(shifted_bags / "table1_groundtruth.txt", root)
    with pytest.raises(DatasetError, match=r"table1\.bag: cannot read the bag.*truncated"):
        _ar_dm(root, tmp_path / "c", "table1").prepare_data()


@pytest.fixture
def sequence_copy(trained_run: Path, synthetic_root: Path, tmp_path: Path) -> Path:
    """A private copy of one test sequence of the session's synthetic world (VOID layout; the
    trained run generated it)."""
    import shutil

    src = sorted(synthetic_root.glob("*/void_release/void_*/data/*test*"))[0]
    return Path(shutil.copytree(src, tmp_path / src.name))


class _SequenceDM:
    """A VimdDataModule over one VOID-like sequence folder (both splits)."""

    @staticmethod
    def make(seq: Path, **kw: object):  # type: ignore[no-untyped-def]
        from vimd.data.datamodule import VimdDataModule
        from vimd.preparation.indexers import index_void_sequence

        class DM(VimdDataModule):
            name = "faults"

            def index_split(self, split: str):  # type: ignore[no-untyped-def]
                return index_void_sequence(seq)

        opts: dict[str, object] = {"val_split": "none", "min_translation": 0.0, "batch_size": 4}
        return DM(**(opts | kw))


@pytest.mark.parametrize(
    ("case", "match"),
    [
        ("aspect", "has another aspect than its image"),
        ("zeros", "non-positive over the whole frame"),
        ("negative", "non-positive over the whole frame"),
        ("constant", "is constant"),
    ],
)
def test_broken_priors_are_rejected_naming_the_file(
    tmp_path: Path, case: str, match: str, sequence_copy: Path
) -> None:
    from vimd.data.io import DatasetError

    seq = sequence_copy
    prior = sorted((seq / "relative_depth").glob("*.npy"))[0]
    rel = np.load(prior)
    broken = {
        "aspect": np.ones((rel.shape[0], rel.shape[0]), np.float32) + np.eye(rel.shape[0]),
        "zeros": np.zeros_like(rel),
        "negative": -np.abs(rel) - 0.1,
        "constant": np.full_like(rel, 0.5),
    }[case]
    np.save(prior, broken.astype(np.float32))
    dm = _SequenceDM.make(seq)
    dm.setup("test")
    ds = dm.datasets["test"]
    i = next(k for k, (tgt, _) in enumerate(ds.items) if tgt.rel_depth_path == str(prior))
    with pytest.raises(DatasetError, match=match) as err:
        ds[i]
    assert prior.name in str(err.value)


def test_skip_drops_bad_eval_samples_never_duplicates(tmp_path: Path, sequence_copy: Path) -> None:
    seq = sequence_copy
    bad = sorted((seq / "sparse_depth").glob("*.png"))[3]
    bad.write_bytes(b"not a png")
    dm = _SequenceDM.make(seq, on_invalid="skip")
    dm.setup("test")
    ds = dm.datasets["test"]
    n_all = len(ds.all_items)
    assert len(ds) == n_all - 1 and ds.skipped["load"] == 1
    names = [s["meta"]["image_path"] for s in (ds[i] for i in range(len(ds)))]
    assert len(set(names)) == len(names) == n_all - 1, "no sample counted twice"
    assert not any(Path(n).name == bad.name for n in names)


def test_ga_fallbacks_are_logged_and_counted(
    tmp_path: Path,
    caplog: pytest.LogCaptureFixture,
    tiny_overrides: tuple[str, ...],
    sequence_copy: Path,
) -> None:
    import cv2
    import lightning as L
    from hydra.utils import instantiate

    from vimd.data.io import read_depth

    seq = sequence_copy
    # One frame keeps a single sparse point: GA can only fit a scale.
    sparse_png = sorted((seq / "sparse_depth").glob("*.png"))[2]
    d = read_depth(sparse_png, "png256")
    v, u = np.argwhere((d > 0.5) & (d < 4.0))[0]
    one = np.zeros(d.shape, np.uint16)
    one[v, u] = int(round(d[v, u] * 256))
    assert cv2.imwrite(str(sparse_png), one)
    model = instantiate(compose("eval", [*tiny_overrides, "model=ga"], tmp_path).model)
    trainer = L.Trainer(
        accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False
    )
    with caplog.at_level("WARNING", logger="vimd.models.depth_module"):
        trainer.test(model, datamodule=_SequenceDM.make(seq), verbose=False)
    results = model.test_results()
    for method in ("ga", "scaffold"):
        assert results[method]["n_ga_scale_only"] == 1 and results[method]["n_ga_identity"] == 0
    assert any(
        sparse_png.stem in r.getMessage() and "scale-only" in r.getMessage() for r in caplog.records
    )


def test_option_errors_name_the_key(tmp_path: Path) -> None:
    from vimd.preparation.void import VoidDataModule
    from vimd.workflow.evaluate import parse_iters, parse_pose_noise, parse_reductions

    for kw, match in (
        ({"height": 0}, r"data\.height=0 must be >= 1; use null for the native size"),
        ({"width": -8}, r"data\.width=-8 must be >= 1"),
        ({"batch_size": "abc"}, r"data\.batch_size='abc' is not an integer"),
        ({"num_workers": "1.5"}, r"data\.num_workers='1\.5' is not an integer"),
    ):
        with pytest.raises(ValueError, match=match):
            VoidDataModule(root=str(tmp_path), **kw)
    with pytest.raises(ValueError, match=r"eval\.iters=\[abc\]: 'abc' is not a whole number"):
        parse_iters(["abc"])
    with pytest.raises(ValueError, match=r"eval\.reduction=\[0,100\]: 100 % is outside \[0, 100\)"):
        parse_reductions([0, 100], 0.0)
    with pytest.raises(ValueError, match=r"eval\.pose_noise"):
        parse_pose_noise([["a", 1]])
    assert parse_iters([0, "3"]) == [0, 3] and parse_reductions(None, 10.0) == [10.0]


def test_a_reduction_never_leaves_under_3_points_and_says_so(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, sequence_copy: Path
) -> None:
    """A level that would leave a frame with < 3 points keeps 3 of them (seeded), with a
    warning naming the frame: GA is never fitted on nothing, and one sparse frame does not fail
    a whole evaluation."""
    seq = sequence_copy
    dm = _SequenceDM.make(seq, reduction=99.0)
    dm.setup("test")
    with caplog.at_level("WARNING", logger="vimd.data.views"):
        a = dm.datasets["test"][0]
    b = dm.datasets["test"][0]
    assert int(a["sparse_valid"].sum()) == 3
    torch.testing.assert_close(a["sparse_valid"], b["sparse_valid"])  # seeded
    assert "reduction 99 % would leave" in caplog.text and "sparse_depth" in caplog.text


def test_tartanair_wrong_shape_depth_names_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from vimd.synthetic.writers.tartanair import write_tartanair
    from vimd.workflow.prepare_cli import main as prepare_main

    root = tmp_path / "tartan"
    write_tartanair(
        root,
        seed=1,
        envs=["room"],
        difficulties=["Easy"],
        n_trajectories=1,
        n_frames=6,
        height=24,
        width=32,
    )
    depth = sorted(root.rglob("depth_left/*.npy"))[2]
    np.save(depth, np.ones((10, 10), np.float32))
    out = tmp_path / "prepared"
    code = prepare_main(["tartanair", "--root", str(root), "--output", str(out), "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and depth.name in err and "does not match its image" in err
    assert "all input arrays" not in err


def test_truncated_dpt_weights_name_the_file(tmp_path: Path) -> None:
    from vimd.models.weights import load_weights_file

    good = tmp_path / "dpt_hybrid-midas-501f0c75.pt"
    torch.save({"w": torch.ones(256, 256)}, good)
    cut = tmp_path / "cut.pt"
    cut.write_bytes(good.read_bytes()[:70000])
    with pytest.raises(RuntimeError) as err:
        load_weights_file(cut, "DPT-Hybrid weights (model.backbone.weights_path)")
    msg = str(err.value)
    assert "cut.pt" in msg and "truncated" in msg and "model.backbone.weights_path" in msg
    assert TORCH_HINT not in msg


# ---------------------------------------------------------------------------------------------
# Concurrency and kills
# ---------------------------------------------------------------------------------------------

_GENERATE = """
import logging, sys
logging.basicConfig(level=logging.INFO, format="%(process)d %(message)s")
from vimd.preparation.void import SyntheticDataModule
gen = dict(height=24, width=32, n_frames=6, n_train_sequences=1, n_test_sequences=1,
           progress=False)
dm = SyntheticDataModule(root=sys.argv[1], generation=gen, min_translation=0.0)
dm.prepare_data()
dm.setup("test")
print("samples", len(dm.datasets["test"]))
"""


def test_two_generators_at_once_share_one_tree(tmp_path: Path) -> None:
    """Two processes prepare the same synthetic tree at the same moment: one generates, the
    other waits for the lock and reads the finished tree (none deletes the other's tree)."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", _GENERATE, str(tmp_path / "cache")],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            env=env,
        )
        for _ in range(2)
    ]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    assert sum(o.count("generating the synthetic VOID tree") for o in outs) == 1, outs
    assert not any("incomplete synthetic tree" in o for o in outs), outs
    assert all("samples" in o for o in outs)
    (tree,) = [p for p in (tmp_path / "cache").iterdir() if not p.name.startswith(".")]
    assert (tree / ".vimd_complete.json").is_file()


def _tiny_train_overrides(tiny_overrides: tuple[str, ...]) -> list[str]:
    return [
        *tiny_overrides,
        "trainer.max_epochs=2",
        "trainer.deterministic=true",
        "callbacks.image_logger.every_n_steps=0",
        "callbacks.image_logger.val_batches=0",
    ]


class KillAtEpoch:
    """A callback that SIGKILLs its own process at the first batch of ``epoch`` (no Python
    cleanup runs: as a real ``kill -9`` or an OOM kill)."""

    def __new__(cls, epoch: int):  # type: ignore[no-untyped-def]
        import lightning.pytorch as pl

        class _Kill(pl.Callback):
            def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:  # type: ignore[no-untyped-def]
                if trainer.current_epoch == epoch:
                    os.kill(os.getpid(), signal.SIGKILL)

        return _Kill()


_TRAIN_KILLED = """
import json, sys
sys.path.insert(0, sys.argv[1])
from helpers.workflow import compose_config
from omegaconf import open_dict
from vimd.workflow.train import train
cfg = compose_config("train", json.loads(sys.argv[3]), __import__("pathlib").Path(sys.argv[2]))
with open_dict(cfg):
    cfg.callbacks.kill = {"_target_": "test_faults.KillAtEpoch", "epoch": 1}
train(cfg)
"""


@pytest.mark.slow
def test_sigkill_during_training_then_resume_equals_uninterrupted(
    tmp_path_factory: pytest.TempPathFactory,
    tiny_overrides: tuple[str, ...],
) -> None:
    from vimd.workflow.train import train

    overrides = _tiny_train_overrides(tiny_overrides)
    ref_tmp = tmp_path_factory.mktemp("uninterrupted")
    ref = compose("train", overrides, ref_tmp)
    train(ref)
    expected = read_metrics(Path(ref.paths.output_dir))

    tmp = tmp_path_factory.mktemp("sigkilled")
    env = dict(os.environ, WANDB_MODE="offline", OMP_NUM_THREADS="2")
    env["PYTHONPATH"] = os.pathsep.join([str(REPO / "tests"), env.get("PYTHONPATH", "")])
    res = subprocess.run(
        [sys.executable, "-c", _TRAIN_KILLED, str(REPO / "tests"), str(tmp), json.dumps(overrides)],
        env=env,
        timeout=600,
        capture_output=True,
        text=True,
    )
    assert res.returncode == -signal.SIGKILL, res.stderr[-3000:]
    run = tmp / "run"
    assert not (run / "metrics.json").exists()
    assert read_checkpoint(run / "checkpoints" / "last.ckpt")["epoch"] == 0

    resumed = compose("train", [*overrides, "ckpt_path=last"], tmp)
    with pytest.MonkeyPatch.context() as mp:
        # The recorded kill callback is rebuilt on resume; this job allows it and disarms it.
        mp.setattr(KillAtEpoch, "__new__", lambda cls, epoch: __import__("lightning").Callback())
        from omegaconf import open_dict

        with open_dict(resumed):
            resumed.callbacks.kill = {"_target_": "test_faults.KillAtEpoch", "epoch": 1}
        train(resumed)
    got = read_metrics(run)
    final = read_checkpoint(run / "checkpoints" / "last.ckpt")
    ref_final = read_checkpoint(Path(ref.paths.output_dir) / "checkpoints" / "last.ckpt")
    assert final["global_step"] == ref_final["global_step"] == 4
    for k, v in ref_final["state_dict"].items():
        torch.testing.assert_close(final["state_dict"][k], v, msg=f"weight {k} differs")
    for method in expected:
        if method == "units":
            continue
        for k, v in expected[method]["0"].items():
            assert got[method]["0"][k] == pytest.approx(v, rel=1e-6), (method, k)


@pytest.mark.slow
def test_two_trainings_on_one_empty_cache(tmp_path: Path) -> None:
    """Two `python train.py` jobs start together on an empty cache: both finish, the world is
    generated once."""
    from helpers.workflow import CLI_TINY, cli_workdir

    cwd = cli_workdir(tmp_path)
    common = [*CLI_TINY, "logger=none", "trainer=cpu", "data.num_workers=0"]
    env = dict(os.environ, WANDB_MODE="offline", OMP_NUM_THREADS="1", COLUMNS="200")
    env.pop("VIMD_ROOT", None)
    procs = [
        subprocess.Popen(
            [sys.executable, "train.py", *common, f"hydra.run.dir=logs/job{i}"],
            cwd=cwd,
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    outs = [p.communicate(timeout=900)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[-3000:] for o in outs]
    for i in range(2):
        assert (cwd / "logs" / f"job{i}" / "metrics.json").is_file()
    logs = "".join((cwd / "logs" / f"job{i}" / "train.log").read_text() for i in range(2))
    assert logs.count("generating the synthetic VOID tree") == 1
