"""Checkpoint files: written whole or not at all, checked on every load, and named in every error.

:class:`AtomicCheckpointIO` (the trainer's ``plugins`` in ``conf/trainer/default.yaml``) writes
every checkpoint to ``<path>.tmp`` in its own folder, syncs it and renames it over ``<path>``,
so an interrupted save keeps the previous ``last.ckpt``; it stores a SHA-256 of the state dict
under :data:`CHECKSUM_KEY`. :func:`read_checkpoint` (every load in vimd) refuses an empty,
truncated or foreign file, a checksum mismatch and non-finite weights with a
:class:`~vimd.workflow.runs.errors.CheckpointError` naming the file and the newest good
checkpoint next to it.
"""

from __future__ import annotations

import hashlib
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from vimd.files import atomic_open
from vimd.workflow.runs.errors import CheckpointError, CheckpointMismatchError

CHECKSUM_KEY = "vimd_state_dict_sha256"
CHECKPOINT_SUFFIX = ".ckpt"


def state_dict_checksum(state_dict: Mapping[str, Any]) -> str:
    """SHA-256 over every entry's name, dtype, shape and raw bytes (sorted by name).

    Stored in each checkpoint so that flipped bits (a bad disk, a broken copy) are found on
    load instead of silently changing predictions.
    """
    h = hashlib.sha256()
    for key in sorted(state_dict):
        value = state_dict[key]
        h.update(key.encode())
        if isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            h.update(f"{t.dtype}{tuple(t.shape)}".encode())
            if t.numel():
                h.update(t.reshape(-1).view(torch.uint8).numpy())
        else:
            h.update(repr(value).encode())
    return h.hexdigest()


def checkpoint_problem(path: str | Path) -> str | None:
    """``None`` for a file that looks like a complete ``torch.save`` archive, else what is
    wrong with it (cheap: the size and the zip's central directory at its end)."""
    p = Path(path)
    if not p.is_file():
        return "does not exist"
    try:
        size = p.stat().st_size
        if size == 0:
            return "is empty (0 bytes): a save was interrupted or the disk was full"
        if not zipfile.is_zipfile(p):
            return (
                f"is not a complete PyTorch checkpoint ({size} bytes, no zip archive directory "
                "at its end): truncated by an interrupted save or a full disk, or not a "
                "checkpoint at all"
            )
    except OSError as err:
        return f"cannot be read ({err.strerror or err})"
    return None


def newest_good_checkpoint(folder: str | Path, exclude: str | Path | None = None) -> Path | None:
    """The most recently written ``*.ckpt`` in ``folder`` without a :func:`checkpoint_problem`."""
    d = Path(folder)
    if not d.is_dir():
        return None
    skip = Path(exclude).resolve() if exclude is not None else None
    found = [
        p
        for p in d.glob(f"*{CHECKPOINT_SUFFIX}")
        if p.resolve() != skip and checkpoint_problem(p) is None
    ]
    return max(found, key=lambda p: p.stat().st_mtime, default=None)


def _advice(path: Path) -> str:
    good = newest_good_checkpoint(path.parent, exclude=path)
    if good is not None:
        return f"; the newest good checkpoint next to it is {good} (use ckpt_path={good})"
    return "; no other complete checkpoint is in that folder: retrain, or restore it from a copy"


def _checkpoint_error(path: Path, what: str) -> CheckpointError:
    return CheckpointError(f"checkpoint {path} {what}{_advice(path)}")


def read_checkpoint(
    path: str | Path,
    map_location: Any = "cpu",
    *,
    verify: bool = True,
    mmap: bool = False,
) -> dict[str, Any]:
    """``torch.load(weights_only=True)`` of a Lightning checkpoint, with checks that name the
    file: empty/truncated/foreign files, no ``state_dict``, a checksum that does not match
    (:data:`CHECKSUM_KEY`, written by :class:`AtomicCheckpointIO`) and non-finite weights.

    Raises:
        CheckpointError: never with torch's "re-run with weights_only=False" advice: a file
            that needs a full unpickle is not a checkpoint vimd wrote.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {p} does not exist")
    problem = checkpoint_problem(p)
    if problem is not None:
        raise _checkpoint_error(p, problem)
    try:
        ckpt = torch.load(p, map_location=map_location, weights_only=True, mmap=mmap)
    except Exception as err:  # noqa: BLE001 - torch raises many types; the message matters
        kind = type(err).__name__
        raise _checkpoint_error(
            p,
            f"cannot be read as a vimd checkpoint ({kind}: it is corrupted, or holds objects "
            "other than tensors and plain containers, which vimd never loads)",
        ) from None
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt:
        raise CheckpointError(f"{p} is not a Lightning checkpoint (no 'state_dict' key)")
    if verify:
        verify_state_dict(ckpt, p)
    return ckpt


def verify_state_dict(ckpt: Mapping[str, Any], path: str | Path) -> None:
    """Refuse a checkpoint whose stored checksum differs from its state dict, or whose
    floating-point weights hold NaN/inf (a diverged run must not be evaluated silently)."""
    p = Path(path)
    sd = ckpt["state_dict"]
    stored = ckpt.get(CHECKSUM_KEY)
    if stored is not None and stored != state_dict_checksum(sd):
        raise _checkpoint_error(
            p,
            "is corrupted: its weights do not match the checksum stored when it was written "
            f"({CHECKSUM_KEY})",
        )
    bad = [
        k
        for k, v in sd.items()
        if isinstance(v, torch.Tensor) and v.is_floating_point() and not torch.isfinite(v).all()
    ]
    if bad:
        shown = ", ".join(bad[:5]) + (f" (+{len(bad) - 5} more)" if len(bad) > 5 else "")
        raise _checkpoint_error(p, f"holds non-finite (NaN/inf) weights in {shown}")


class AtomicCheckpointIO(TorchCheckpointIO):
    """Lightning's checkpoint writer, made crash-safe and self-checking.

    ``save_checkpoint`` streams ``torch.save`` into ``<path>.tmp`` in the checkpoint's own
    folder, fsyncs it and ``os.replace``-s it over ``<path>``: the previous ``last.ckpt``
    survives a SIGKILL or a full disk whatever filesystem the run dir is on (Lightning's own
    writer stages the file in ``$TMPDIR`` and moves it, which across filesystems is a copy that
    truncates the old file first). It adds :data:`CHECKSUM_KEY`; ``load_checkpoint`` (resume,
    ``trainer.test(ckpt_path=...)``) goes through :func:`read_checkpoint`.
    """

    def save_checkpoint(
        self, checkpoint: dict[str, Any], path: Any, storage_options: Any | None = None
    ) -> None:
        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} takes no storage_options")
        target = Path(path)
        checkpoint[CHECKSUM_KEY] = state_dict_checksum(checkpoint.get("state_dict", {}))
        with atomic_open(target, tmp_path=target.with_name(target.name + ".tmp")) as f:
            try:
                torch.save(checkpoint, f)
            except RuntimeError as e:
                # A failed write inside torch's zip writer (a full disk) surfaces as its
                # "[enforce fail at inline_container.cc]"; the OSError behind it names the
                # cause, and atomic_open turns it into a WriteError naming the file.
                if isinstance(e.__context__, OSError):
                    raise e.__context__ from e
                raise

    def load_checkpoint(
        self, path: Any, map_location: Any = None, weights_only: bool | None = None
    ) -> dict[str, Any]:
        # weights_only=False is never honoured: a checkpoint that needs it is not ours.
        return read_checkpoint(path, map_location="cpu" if map_location is None else map_location)


def load_weights(model: torch.nn.Module, path: str | Path) -> dict[str, Any]:
    """Load a Lightning checkpoint's ``state_dict`` into ``model`` with ``weights_only=True``.

    Returns the checkpoint (for its epoch/global_step). Raises with the file name when the
    file is not a complete Lightning checkpoint, its checksum or finiteness check fails
    (:func:`read_checkpoint`) or its weights do not fit the model.
    """
    p = Path(path)
    ckpt = read_checkpoint(p)
    try:
        model.load_state_dict(ckpt["state_dict"], strict=True)
    except RuntimeError as e:
        msg = "; ".join(line.strip() for line in str(e).splitlines() if line.strip())
        if len(msg) > 600:
            msg = msg[:600] + " ..."
        raise CheckpointMismatchError(
            f"checkpoint {p} does not fit the configured model (a model.* override that "
            f"changes a layer, or a checkpoint of another model): {msg}"
        ) from e
    return ckpt


def resolve_ckpt_path(ckpt_path: str | None, output_dir: Path) -> str | None:
    """``None`` | ``last`` (-> ``<run dir>/checkpoints/last.ckpt``) | a run dir | a file.

    A file that is empty or not a complete ``torch.save`` archive (an interrupted save, a full
    disk) is refused here, before anything of the run is touched, with a
    :class:`~vimd.workflow.runs.errors.CheckpointError` naming it and the newest good
    checkpoint beside it.
    """
    if ckpt_path is None or str(ckpt_path) == "":
        return None
    p = Path(str(ckpt_path))
    if str(ckpt_path) == "last":
        p = output_dir / "checkpoints" / "last.ckpt"
        if not p.is_file():
            raise FileNotFoundError(
                f"ckpt_path=last but {p} does not exist; resume with the old run dir: "
                "`python train.py ckpt_path=last hydra.run.dir=<that run dir>`"
            )
    elif p.is_dir():
        candidates = [p / "checkpoints" / "last.ckpt", p / "last.ckpt"]
        found = [c for c in candidates if c.is_file()]
        if not found:
            raise FileNotFoundError(f"ckpt_path={p} is a directory without checkpoints/last.ckpt")
        p = found[0]
    elif not p.is_file():
        raise FileNotFoundError(f"ckpt_path={p} does not exist")
    problem = checkpoint_problem(p)
    if problem is not None:
        good = newest_good_checkpoint(p.parent, exclude=p)
        hint = (
            f"the newest good checkpoint there is {good}: resume with ckpt_path={good}"
            if good is not None
            else "no other complete checkpoint is in that folder: retrain, or restore a copy"
        )
        raise CheckpointError(f"ckpt_path: checkpoint {p} {problem}; {hint}")
    return str(p)
